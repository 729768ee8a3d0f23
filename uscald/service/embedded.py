"""The embedded mode's emulated cell, hosted off the daemon's event loop: a thread of its
own running its own asyncio loop, in which the EmulatedCell is built, started and
closed. On the daemon's loop the emulators' physics (the controller's motion and state
stream, the pulser, the digitizer's waveform synthesis and echo model) stalled the
status requests by up to ~30 ms; in their own thread they only share the interpreter's
lock. The daemon reaches them exactly as an external `uscald sim`: TCP, the pyserial
socket:// URL, and python-can's `virtual` bus (shared by the threads of one process)."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import threading
from collections.abc import Callable

from uscald.sim.cell import EmulatedCell, Endpoints

log = logging.getLogger("uscald.service.embedded")

THREAD_NAME = "uscald-emulated-cell"
_JOIN_TIMEOUT_S = 10.0


class EmbeddedCell:
    """`build` makes the EmulatedCell (called in the cell's thread, so that building its
    world does not hold the daemon's loop either). `start()` hands back its endpoints
    or raises what the cell raised (with the thread gone); `close()` closes the cell in
    its own loop and joins the thread. Both are awaited on the daemon's loop."""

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
            await asyncio.wait_for(asyncio.wrap_future(self._ended), _JOIN_TIMEOUT_S)
        except TimeoutError:
            log.error("the embedded emulated cell did not close in %.0f s", _JOIN_TIMEOUT_S)
        except Exception as exc:  # said, not raised: the daemon is stopping anyway
            log.error("closing the embedded emulated cell: %s: %s", type(exc).__name__, exc)
        # it has returned from its loop (or is hung): the join is immediate or bounded
        await asyncio.to_thread(thread.join, _JOIN_TIMEOUT_S)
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
        try:
            ends = await cell.start()
        except BaseException:
            try:  # what did start, closed; the start's error is the one to tell
                await cell.close()
            except Exception as exc:
                log.debug("closing a cell that failed to start: %s", exc)
            raise
        self._started.set_result(ends)
        try:
            await self._stop.wait()
        finally:
            await cell.close()
