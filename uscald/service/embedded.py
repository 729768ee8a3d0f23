"""The embedded mode's emulated cell, hosted off the daemon's event loop and out of its
interpreter: a child process of its own (spawned) running its own asyncio loop, in
which the EmulatedCell is built, started and closed. The daemon reaches it exactly as
an external `uscald sim`: TCP, the pyserial socket:// URL, and python-can's
`udp_multicast` bus (between processes of this machine; a port of its own per cell).

Why a process: on the daemon's loop the emulators' physics (the controller's motion and
state stream, the pulser, the digitizer's waveform synthesis and echo model) stalled
the status requests by up to ~30 ms; in a thread of the daemon they still held the
interpreter's lock, and the loop waited for it by up to ~100 ms (a lower
sys.setswitchinterval did not help: docs/deploy.md, "Load and event-loop lag").

The child ends with the daemon: when told to (close()), on SIGTERM (systemd stops the
whole control group), and when the daemon dies without a word (kill -9): its end of the
pipe then reads end-of-file. Ctrl-C at a terminal reaches the child too: it leaves the
stop to the daemon."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import multiprocessing.connection
import signal
import socket
from collections.abc import Callable
from typing import Any

from uscald.sim.cell import EmulatedCell, Endpoints

log = logging.getLogger("uscald.service.embedded")

PROCESS_NAME = "uscald-emulated-cell"
_START_TIMEOUT_S = 60.0  # the child imports numpy, scipy and the emulators first
_STOP_TIMEOUT_S = 10.0


def free_udp_port() -> int:
    """A UDP port nothing on this machine has bound right now: the embedded cell's
    udp_multicast bus, apart from any other cell's (and `uscald sim`'s default)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))
        return int(s.getsockname()[1])


class EmbeddedCell:
    """`build` makes the EmulatedCell in the child, so it must pickle (a
    functools.partial of EmulatedCell and its arguments). `start()` hands back its
    endpoints or raises what the cell raised (with the child gone); `close()` closes
    the cell in the child and waits for it to end. Both are awaited on the daemon's
    loop; the waits run in worker threads."""

    def __init__(self, build: Callable[[], EmulatedCell]) -> None:
        self._build = build
        self._proc: Any = None  # multiprocessing's SpawnProcess
        self._conn: multiprocessing.connection.Connection | None = None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else int(self._proc.pid)

    @property
    def alive(self) -> bool:
        return self._proc is not None and bool(self._proc.is_alive())

    async def start(self) -> Endpoints:
        if self._proc is not None:
            raise RuntimeError("the embedded cell was started already")
        ctx = multiprocessing.get_context("spawn")  # the daemon has threads: no fork
        ours, theirs = ctx.Pipe()
        # daemon=True: a last resort, multiprocessing stops it when the daemon exits
        self._proc = ctx.Process(target=_child_main, args=(self._build, theirs),
                                 name=PROCESS_NAME, daemon=True)
        self._conn = ours
        try:
            await asyncio.to_thread(self._proc.start)
            theirs.close()
            kind, value = await asyncio.to_thread(self._first_message)
            if kind == "error":
                raise value
            assert isinstance(value, Endpoints)
            return value
        except BaseException:
            await self.close()
            raise

    def _first_message(self) -> tuple[str, Any]:
        assert self._conn is not None
        if not self._conn.poll(_START_TIMEOUT_S):
            return "error", TimeoutError(
                f"the emulated cell's process did not start in {_START_TIMEOUT_S:g} s")
        try:
            msg: tuple[str, Any] = self._conn.recv()
            return msg
        except EOFError:
            self._proc.join(_STOP_TIMEOUT_S)
            return "error", RuntimeError(
                f"the emulated cell's process ended at start (exit code "
                f"{self._proc.exitcode})")

    async def close(self) -> None:
        proc, conn = self._proc, self._conn
        if proc is None:
            return
        if conn is not None:
            conn.close()  # the child reads end-of-file: it closes the cell and ends
            self._conn = None
        if proc.pid is not None:  # started (a failed spawn leaves nothing to wait for)
            await asyncio.to_thread(proc.join, _STOP_TIMEOUT_S)
            if proc.is_alive():
                log.error("the embedded emulated cell did not end in %.0f s: killed",
                          _STOP_TIMEOUT_S)
                proc.kill()
                await asyncio.to_thread(proc.join, _STOP_TIMEOUT_S)
            elif proc.exitcode != 0:
                log.error("the embedded emulated cell ended with exit code %s",
                          proc.exitcode)
            with contextlib.suppress(ValueError):  # still running after the kill
                proc.close()
        self._proc = None


# ------------------------------------------------------------------ in the child
def _child_main(build: Callable[[], EmulatedCell],
                conn: multiprocessing.connection.Connection) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon stops it, through the pipe
    from uscald.service.logs import setup_logging

    setup_logging()
    asyncio.run(_child_serve(build, conn))


async def _child_serve(build: Callable[[], EmulatedCell],
                       conn: multiprocessing.connection.Connection) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    loop.add_reader(conn.fileno(), stop.set)  # end-of-file: the daemon closed it, or died
    try:
        cell = build()
        try:
            ends = await cell.start()
        except BaseException:
            try:  # what did start, closed; the start's error is the one to tell
                await cell.close()
            except Exception as exc:
                log.debug("closing a cell that failed to start: %s", exc)
            raise
    except Exception as exc:
        _send(conn, ("error", exc))
        return
    _send(conn, ("ready", ends))
    try:
        await stop.wait()
    finally:
        loop.remove_reader(conn.fileno())
        await cell.close()


def _send(conn: multiprocessing.connection.Connection, msg: tuple[str, Any]) -> None:
    try:
        conn.send(msg)
    except (OSError, ValueError):
        pass  # the daemon is gone: nobody to tell
    except Exception as exc:  # an error that does not pickle: told as text
        with contextlib.suppress(OSError, ValueError):
            conn.send(("error", RuntimeError(f"{type(msg[1]).__name__}: {msg[1]}")))
        log.debug("could not send %r: %s", msg[0], exc)
