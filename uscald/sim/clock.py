"""The emulated cell's clock: modelled time, slept or only accounted.

time_scale 0: as fast as possible (tests, demo): `sleep` advances modelled time at
once and yields to the loop; time_scale 1: real time; any other value: that many times
slower than real time (0.1 runs ten times faster than real time).
"""

from __future__ import annotations

import asyncio
import time


class SimClock:
    def __init__(self, time_scale: float = 0.0) -> None:
        if time_scale < 0:
            raise ValueError(f"time_scale {time_scale}: must be 0 (as fast as possible) or more")
        self.time_scale = time_scale
        self._modelled = 0.0
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Modelled seconds since the clock started."""
        if self.time_scale == 0:
            return self._modelled
        return self._modelled + (time.monotonic() - self._t0) / self.time_scale

    async def sleep(self, dt: float) -> None:
        if dt <= 0:
            await asyncio.sleep(0)
            return
        if self.time_scale == 0:
            self._modelled += dt
            await asyncio.sleep(0)
        else:
            await asyncio.sleep(dt * self.time_scale)
