"""Children that end with the daemon, also when it is killed without a word (kill -9,
the out-of-memory killer): left behind, the report worker (matplotlib, ~100-160 MB) and
multiprocessing's resource tracker lived on with parent 1. `Worker` is the daemon's
process pool of one: the report's renderer, and the procedure's CPU-heavy calls (an
Offload: uscald.offload).

`die_with_parent`, called first in a child, asks Linux to SIGKILL it when its parent
dies (prctl(2) PR_SET_PDEATHSIG). The kernel ties that to the parent *thread* that
created the child: a child must be started from a thread that lives as long as the
daemon (the event loop's, as the report worker's pool starts its worker at a submit
from the loop). A watcher thread is the backstop where prctl is not available (not
Linux) and for a parent gone before the call: it polls the parent pid.

The resource tracker needs nothing of its own: it ends when the last holder of its pipe
(the daemon and each spawned child) has gone. The embedded cell's child watches its own
pipe (uscald.service.embedded) and, as a backstop, its parent pid. Neither acts before a
spawned child has imported what its target needs (numpy, scipy, the emulators: seconds
on a loaded machine): killed during those, the daemon leaves it to end once they are
done."""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar, TypeVarTuple

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_PR_SET_NAME = 15
_POLL_S = 0.5

R = TypeVar("R")
Ts = TypeVarTuple("Ts")


def _prctl(option: int, arg: Any) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        return int(libc.prctl(option, arg, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _prctl_deathsig(sig: int) -> bool:
    return _prctl(_PR_SET_PDEATHSIG, sig)


def die_with_parent(parent_pid: int, niceness: int = 0, *, deathsig: bool = True) -> None:
    """In the child, first (a ProcessPoolExecutor's initializer): end when `parent_pid`
    ends; then os.nice(niceness). `parent_pid` is the daemon's pid as the parent saw it
    (os.getpid() there): a child whose parent is already gone ends at once. `deathsig`
    False: the watcher thread only (a child started from a worker thread, whose end
    would fire the signal while the daemon lives)."""
    armed = deathsig and _prctl_deathsig(signal.SIGKILL)
    if os.getppid() != parent_pid:  # died before the prctl: no signal will come
        os._exit(1)
    if not armed:
        def watch() -> None:
            while os.getppid() == parent_pid:
                threading.Event().wait(_POLL_S)
            os._exit(1)

        threading.Thread(target=watch, name="uscald-die-with-parent", daemon=True).start()
    if niceness:
        # a unit's SystemCallFilter may refuse setpriority (EPERM): the child then runs at
        # the daemon's priority, it is not refused
        with contextlib.suppress(OSError):
            os.nice(niceness)


def name_process(name: str) -> None:
    """This process's name as ps, top and the benchmarks show it (its comm: 15 characters
    at most), instead of the python of every spawned child."""
    _prctl(_PR_SET_NAME, name.encode()[:15])


def start_worker(parent_pid: int, niceness: int, name: str) -> None:
    """A Worker's process, first: die with the daemon, niced, and named."""
    die_with_parent(parent_pid, niceness)
    name_process(name)


class Worker:
    """A process of the daemon's own for CPU-heavy calls, so that they hold neither its
    event loop nor its interpreter's lock: `await worker.run(fn, *args)` (an Offload,
    uscald.offload: fn and args must pickle). A ProcessPoolExecutor of one process,
    spawned (the daemon has threads: no fork) at the first call, which comes from the
    event loop's thread, so that the death signal is tied to a thread living as long as
    the daemon; niced `niceness` (the device links come first) and named `name`. One
    call at a time: the others wait here, so that a caller cancelled meanwhile (a run
    cancelled, a client gone) leaves nothing queued in the process. A process that died
    (killed, out of memory) fails its call with BrokenProcessPool, and the next call
    starts a new one."""

    def __init__(self, name: str, niceness: int = 0) -> None:
        self.name = name
        self.niceness = niceness
        self._pool: ProcessPoolExecutor | None = None
        self._one = asyncio.Semaphore(1)

    async def run(self, fn: Callable[[*Ts], R], /, *args: *Ts) -> R:
        async with self._one:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                    initializer=start_worker, initargs=(os.getpid(), self.niceness, self.name))
            try:
                return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)
            except BrokenProcessPool:
                self._pool = None  # a new process at the next call
                raise

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
