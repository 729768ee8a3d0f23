"""A TCP proxy that spoils the link: delays, drops, splits and corrupts bytes, swallows
everything (a silent link, both ways), and cuts the connection on demand (mid-move, say)
or after exactly n bytes of the exchange. Seeded: the same seed spoils the same bytes."""

from __future__ import annotations

import asyncio
import contextlib
import random
from dataclasses import dataclass


@dataclass
class Faults:
    delay_s: float = 0.0  # added to every chunk, both ways
    split: bool = False  # forward byte by byte
    drop_probability: float = 0.0  # per chunk, controller -> client
    corrupt_probability: float = 0.0  # per byte, controller -> client
    corrupt_upstream: bool = False  # corrupt client -> controller bytes too
    blackhole: bool = False  # swallow everything, both ways (a silent link, no FIN)
    # cut every connection once this many bytes (both ways together) have passed since
    # it was set; the bytes beyond are not forwarded. One-shot: None again after the cut.
    cut_after_bytes: int | None = None
    # garble one reply: the n-th chunk controller -> client from when it is set gets one
    # byte flipped, not its last (a reply garbled, not cut short). One-shot: None after.
    garble_chunk: int | None = None


class FaultyTcpProxy:
    def __init__(self, target_host: str, target_port: int, seed: int = 0) -> None:
        self.target = (target_host, target_port)
        self.faults = Faults()
        self.rng = random.Random(seed)
        self.port = 0
        self._server: asyncio.Server | None = None
        self._pairs: list[tuple[asyncio.StreamWriter, asyncio.StreamWriter]] = []
        self.refuse = False  # the link is "down": new connections are closed at once
        self.forwarded = 0  # bytes forwarded, both ways (counts toward cut_after_bytes)
        self.garbled_replies = 0  # replies garbled (garble_chunk)
        self.cuts = 0  # cut() with a connection to cut

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._accept, "127.0.0.1", 0)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    async def close(self) -> None:
        self.cut()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    def cut_after(self, n: int) -> None:
        """Cut once exactly n more bytes (both ways) have been forwarded."""
        self.forwarded = 0
        self.faults.cut_after_bytes = n

    def cut(self) -> None:
        """Cut every connection now, both sides."""
        if self._pairs:
            self.cuts += 1
        for a, b in self._pairs:
            a.close()
            b.close()
        self._pairs.clear()

    async def _accept(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        if self.refuse:
            w.close()
            return
        try:
            tr, tw = await asyncio.open_connection(*self.target)
        except OSError:
            w.close()
            return
        self._pairs.append((w, tw))
        await asyncio.gather(self._pipe(r, tw, upstream=True), self._pipe(tr, w, upstream=False),
                             return_exceptions=True)

    async def _pipe(self, r: asyncio.StreamReader, w: asyncio.StreamWriter, upstream: bool) -> None:
        try:
            while True:
                data = await r.read(4096)
                if not data:
                    break
                f = self.faults
                if f.delay_s:
                    await asyncio.sleep(f.delay_s)
                if f.blackhole:
                    continue
                if not upstream and f.drop_probability and self.rng.random() < f.drop_probability:
                    continue
                if not upstream and f.garble_chunk is not None:
                    f.garble_chunk -= 1
                    if f.garble_chunk <= 0:
                        f.garble_chunk = None
                        self.garbled_replies += 1
                        i = self.rng.randrange(max(len(data) - 1, 1))
                        data = data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:]
                if f.corrupt_probability and (not upstream or f.corrupt_upstream):
                    data = bytes(b ^ 0xFF if self.rng.random() < f.corrupt_probability else b
                                 for b in data)
                cut = False
                if f.cut_after_bytes is not None:
                    left = f.cut_after_bytes - self.forwarded
                    if len(data) >= left:
                        data, cut = data[:left], True
                self.forwarded += len(data)
                if cut:
                    if data:
                        w.write(data)
                        with contextlib.suppress(ConnectionError, OSError):
                            await w.drain()
                    f.cut_after_bytes = None
                    self.cut()
                    break
                if f.split:
                    for i in range(len(data)):
                        w.write(data[i : i + 1])
                        await w.drain()
                else:
                    w.write(data)
                    await w.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            with contextlib.suppress(Exception):
                w.close()
