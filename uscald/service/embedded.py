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

Where udp_multicast cannot work (a machine with no multicast route: only a loopback
interface up), the cell falls back to a thread of the daemon with its own loop and
python-can's `virtual` bus, said in a warning: off the loop still, but sharing the lock.

The child ends with the daemon: when told to (close()), on SIGTERM (systemd stops the
whole control group), and when the daemon dies without a word (kill -9): its end of the
pipe then reads end-of-file. Ctrl-C at a terminal reaches the child too: it leaves the
stop to the daemon."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import logging
import multiprocessing
import multiprocessing.connection
import os
import secrets
import signal
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import can

from uscald.service.children import die_with_parent, name_process
from uscald.sim import Endpoints, free_udp_port

if TYPE_CHECKING:
    from uscald.sim.cell import EmulatedCell

log = logging.getLogger("uscald.service.embedded")

PROCESS_NAME = THREAD_NAME = "uscald-emulated-cell"
_STOP_TIMEOUT_S = 10.0
_START_TIMEOUT_S = 60.0  # the child imports numpy, scipy and the emulators first


def emulated_cell(*args: Any, **kwargs: Any) -> EmulatedCell:
    """EmulatedCell(*args, **kwargs), its module imported where the cell is built: in
    the child, so that the daemon keeps the emulators and scipy (~75 MB) out of its
    memory (a functools.partial of EmulatedCell itself would import them to pickle it)."""
    from uscald.sim.cell import EmulatedCell

    return EmulatedCell(*args, **kwargs)


class EmbeddedCell:
    """The embedded mode's emulated cell: `build` makes it given the bus (a picklable
    functools.partial of `emulated_cell` without `can_*` arguments). `start()` hands back
    its endpoints or raises what the cell raised (with nothing left running); `close()`
    closes it and waits for its process or thread to end. `hosted_in` says which."""

    def __init__(self, build: Callable[..., EmulatedCell]) -> None:
        self._build = build
        self._host: CellProcess | CellThread | None = None
        self.hosted_in: str | None = None

    @property
    def alive(self) -> bool:
        return self._host is not None and self._host.alive

    async def start(self) -> Endpoints:
        if self._host is not None:
            raise RuntimeError("the embedded cell was started already")
        proc = CellProcess(functools.partial(self._build, can_interface="udp_multicast",
                                             can_port=free_udp_port()))
        try:
            ends = await proc.start()
            self._host, self.hosted_in = proc, "process"
            return ends
        except can.CanInitializationError as exc:
            log.warning("the emulated cell's bus cannot be udp_multicast here (%s): the "
                        "cell runs in a thread of the daemon instead, on a virtual bus "
                        "(sharing the daemon's interpreter lock)", exc)
        thread = CellThread(functools.partial(
            self._build, can_interface="virtual",
            can_channel=f"uscald-embedded-{secrets.token_hex(4)}"))
        ends = await thread.start()
        self._host, self.hosted_in = thread, "thread"
        return ends

    async def close(self) -> None:
        if self._host is not None:
            await self._host.close()
            self._host = None


class CellProcess:
    """The first choice: a child process (spawned). `build` makes the EmulatedCell in
    the child, so it must pickle (a functools.partial of `emulated_cell` and its
    arguments). The waits run in worker threads."""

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
        self._proc = ctx.Process(target=_child_main, args=(self._build, theirs, os.getpid()),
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



class CellThread:
    """The fallback host: a thread of the daemon with its own asyncio loop (python-can's
    `virtual` bus, shared by the threads of one process). Off the daemon's loop, but
    sharing its interpreter lock. `build` is called in the thread."""

    def __init__(self, build: Callable[[], EmulatedCell]) -> None:
        self._build = build
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._started: concurrent.futures.Future[Endpoints] = concurrent.futures.Future()
        self._ended: concurrent.futures.Future[None] = concurrent.futures.Future()
        self.cell: EmulatedCell | None = None

    async def start(self) -> Endpoints:
        if self._thread is not None:
            raise RuntimeError("the embedded cell was started already")
        # daemon=True only as a last resort: close() always joins it; a thread hung in
        # the cell must not also keep the process from exiting
        self._thread = threading.Thread(target=self._main, name=THREAD_NAME, daemon=True)
        self._thread.start()
        try:
            return await asyncio.wrap_future(self._started)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        thread = self._thread
        if thread is None:
            return
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not self._ended.done():
            # the loop may have ended meanwhile (a start that failed): nothing to tell it
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop.set)
        try:
            await asyncio.wait_for(asyncio.wrap_future(self._ended), _STOP_TIMEOUT_S)
        except TimeoutError:
            log.error("the embedded emulated cell did not close in %.0f s", _STOP_TIMEOUT_S)
        except Exception as exc:  # said, not raised: the daemon is stopping anyway
            log.error("closing the embedded emulated cell: %s: %s", type(exc).__name__, exc)
        # it has returned from its loop (or is hung): the join is immediate or bounded
        await asyncio.to_thread(thread.join, _STOP_TIMEOUT_S)
        self._thread = None

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------ in the cell's thread
    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:
            if not self._started.done():
                self._started.set_exception(exc)
            if not self._ended.done():
                self._ended.set_exception(exc)
        else:
            if not self._started.done():  # cannot happen: _serve sets one or raises
                self._started.set_exception(RuntimeError("the embedded cell did not start"))
            self._ended.set_result(None)

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        cell = self.cell = self._build()
        ends = await _start(cell)
        self._started.set_result(ends)
        try:
            await self._stop.wait()
        finally:
            await cell.close()


async def _start(cell: EmulatedCell) -> Endpoints:
    """The cell started; on a failed start, what did start closed (the start's error is
    the one to tell)."""
    try:
        return await cell.start()
    except BaseException:
        try:
            await cell.close()
        except Exception as exc:
            log.debug("closing a cell that failed to start: %s", exc)
        raise


# ------------------------------------------------------------------ in the child
def _child_main(build: Callable[[], EmulatedCell],
                conn: multiprocessing.connection.Connection, parent_pid: int) -> None:
    # a backstop to the pipe (a cell hung in its start); not the kernel's death signal:
    # started from a worker thread of the daemon, whose end would fire it
    die_with_parent(parent_pid, deathsig=False)
    name_process("uscald-cell")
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
        ends = await _start(cell)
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
