"""Where the procedure's CPU-heavy calls run: `await offload(fn, *args)`.

The fits (provisional zero, identification, the first-order step), the planning, the
verification's plan and prediction, and the search's inverse kinematics take from a few
ms to seconds of CPU each. On the event loop they would stall the device links and a
service's requests; in a thread of the same interpreter they still hold its lock, for
which the loop waited up to ~30 ms. So the procedure (uscald.calibration, uscald.search)
hands every such call to an `Offload`:

- by default `asyncio.to_thread` (`uscald demo`, the tests: nothing to start);
- in the daemon a worker process of its own (uscald.service.children.Worker), whose
  interpreter is not the daemon's.

Hence the rule for what is offloaded: a module-level function and plain data (robot
model, geometry, observations, options: dataclasses, numpy arrays, pydantic models),
never a device client or a bound method of an object holding one; and any exception it
raises must pickle (an __init__ of its own needs a __reduce__). The results come back
by value: the caller keeps no reference into the worker.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Protocol, TypeVar, TypeVarTuple

R = TypeVar("R")
Ts = TypeVarTuple("Ts")


class Offload(Protocol):
    """`await offload(fn, *args)`: fn(*args) run off the event loop, its result."""

    def __call__(self, fn: Callable[[*Ts], R], /, *args: *Ts) -> Awaitable[R]: ...


async def in_thread(fn: Callable[[*Ts], R], /, *args: *Ts) -> R:
    """The default Offload: a worker thread of this interpreter (asyncio.to_thread)."""
    return await asyncio.to_thread(fn, *args)
