"""A controller that does not store what it was asked to: a frame-aware TCP proxy on the
motion port, between the client and the emulated controller, that tampers with
WRITE_CORRECTION on the wire (the emulator itself stays as the spec says).

- `other_values`: the request's values are shifted before the controller sees them (its
  checksum recomputed, so the controller accepts and stores the shifted values);
- `extra_version`: once the controller has applied the write, another WRITE_CORRECTION of
  the same values reaches it before the client's read-back (another writer: the
  controller then holds one version more than the client made). Its reply is swallowed.
- `lose_reply`: the write's reply (once the controller has applied it, and after the
  other writer's write if `extra_version`) is swallowed and the client's link cut: the
  client must decide the write's outcome by reading back.

One-shot unless `every` is set; `tampered` counts the writes spoiled."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence

from uscald.protocols.simple_message import (
    CommType,
    FrameDecoder,
    MsgType,
    Reply,
    Request,
    Result,
    checksum,
)

INJECTED_ID = -0x5EED  # the request id of the proxy's own write (its reply is dropped)


class CorrectionTamperingProxy:
    def __init__(self, target_host: str, target_port: int) -> None:
        self.target = (target_host, target_port)
        self.port = 0
        self.other_values: Sequence[float] | None = None  # added to the written values
        self.extra_version = False
        self.lose_reply = False
        self.every = False
        self.tampered = 0
        self._server: asyncio.Server | None = None
        self._writers: list[asyncio.StreamWriter] = []

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._accept, "127.0.0.1", 0)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    async def close(self) -> None:
        for w in self._writers:
            w.close()
        self._writers.clear()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    def _armed(self) -> bool:
        return self.every or self.tampered == 0

    async def _accept(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            tr, tw = await asyncio.open_connection(*self.target)
        except OSError:
            w.close()
            return
        self._writers += [w, tw]
        await asyncio.gather(self._upstream(r, tw), self._downstream(tr, w, tw),
                             return_exceptions=True)

    async def _upstream(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        dec = FrameDecoder()
        try:
            while data := await r.read(4096):
                for frame in dec.feed(data):
                    if (self.other_values is not None and self._armed()
                            and frame.msg_type == MsgType.WRITE_CORRECTION
                            and frame.comm_type == CommType.SERVICE_REQUEST):
                        req = Request.parse(frame)
                        values = tuple(float(v) + float(d) for v, d in
                                       zip(req.fields[2:8], self.other_values, strict=True))
                        frame = Request(req.msg_type, req.request_id,
                                        (req.fields[0], checksum(values), *values)).frame()
                        self.tampered += 1
                    w.write(frame.encode())
                await w.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            with contextlib.suppress(Exception):
                w.close()

    async def _downstream(self, r: asyncio.StreamReader, w: asyncio.StreamWriter,
                          up: asyncio.StreamWriter) -> None:
        dec = FrameDecoder()
        try:
            while data := await r.read(4096):
                for frame in dec.feed(data):
                    if (frame.msg_type == MsgType.WRITE_CORRECTION
                            and frame.comm_type == CommType.SERVICE_REPLY):
                        reply = Reply.parse(frame)
                        if reply.request_id == INJECTED_ID:
                            continue
                        armed = self._armed()
                        if self.extra_version and armed and reply.result == Result.OK:
                            # TCP keeps the order: this reaches the controller before
                            # the read-back the client sends once it has the reply
                            # reply fields: version, checksum, persisted_version, values
                            f = reply.fields
                            up.write(Request(MsgType.WRITE_CORRECTION, INJECTED_ID,
                                             (f[0], f[1], *f[3:9])).frame().encode())
                            await up.drain()
                            self.tampered += 1
                        if self.lose_reply and armed and reply.result == Result.OK:
                            if not self.extra_version:  # (counted there already)
                                self.tampered += 1
                            w.close()  # (the controller's side stays up: it applied it)
                            return
                    w.write(frame.encode())
                await w.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            with contextlib.suppress(Exception):
                w.close()
