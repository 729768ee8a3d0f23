"""Time on the wire (issue 16 item 1): the controller's joint samples on its own clock,
and the digitizer's firing times brought onto that clock. Pure, no I/O.

`JointSamples` holds the controller's setpoints, one per receiver cycle, each stamped
with its cycle's tick (drivers/staubli_val3/PROTOCOL.md, Time), and interpolates the
joints at a controller time. `ClockSync` relates the digitizer's clock to the
controller's by the sync pulse (the controller raises it, the digitizer latches its own
clock on the edge: drivers/pulser/DIGITIZER.md, Time) and converts a firing time.
The error budget of both is in PROTOCOL.md (Time).
"""

from __future__ import annotations

import bisect
import logging
from collections import deque
from dataclasses import dataclass

import numpy as np

from uscald.errors import UscaldError
from uscald.kinematics import Array
from uscald.protocols.simple_message import TICK_WRAP

log = logging.getLogger("uscald.timebase")

DEVICE_WRAP = 2**32  # the digitizer's clock: 32-bit microseconds (71.6 min)
EDGE_WRAP = 2**16  # the digitizer's edge counter


class TimebaseError(UscaldError, LookupError):
    """No answer at that time: not covered by the samples (or a gap in them), or the
    clocks not related (yet)."""


def _signed(d: int, wrap: int) -> int:
    """A difference of two wrapping counters, as the nearest signed value."""
    d %= wrap
    return d - wrap if d >= wrap // 2 else d


class JointSamples:
    """The controller's joint samples (model angles), oldest first, at most `capacity`.

    Ticks wrap at 2**31 (PROTOCOL.md): each is unwrapped against the one before, so the
    times stay monotone; a tick that is not after the last one (a repeat) is dropped and
    counted. `reset()` on every new link (a restarted controller starts its clock at 0).
    """

    def __init__(self, capacity: int = 4096) -> None:
        self.capacity = capacity
        self.cycle_s = 0.0
        self.repeats = 0  # samples dropped: not after the newest
        self.gaps = 0  # cycles missing between two samples (a receiver overrun, a loss)
        self._ticks: list[int] = []  # unwrapped
        self._q: list[Array] = []
        self._raw_last = 0

    def reset(self) -> None:
        self._ticks.clear()
        self._q.clear()
        self.cycle_s = 0.0

    def __len__(self) -> int:
        return len(self._ticks)

    def unwrap(self, raw: int) -> int:
        """The unwrapped tick of a raw one near the newest sample (a sync edge's too)."""
        if not self._ticks:
            return raw
        return self._ticks[-1] + _signed(raw - self._raw_last, TICK_WRAP)

    def add(self, raw_tick: int, joints_deg: Array, cycle_us: int) -> bool:
        cycle = cycle_us * 1e-6
        if self._ticks and cycle != self.cycle_s:
            log.warning("controller samples: cycle changed from %g to %g s: restarted",
                        self.cycle_s, cycle)
            self.reset()
        self.cycle_s = cycle
        tick = self.unwrap(raw_tick)
        if self._ticks and tick <= self._ticks[-1]:
            self.repeats += 1
            return False
        if self._ticks:
            self.gaps += tick - self._ticks[-1] - 1
        self._ticks.append(tick)
        self._q.append(np.asarray(joints_deg, dtype=float))
        self._raw_last = raw_tick
        if len(self._ticks) > 2 * self.capacity:  # amortised trimming
            del self._ticks[: self.capacity]
            del self._q[: self.capacity]
        return True

    @property
    def first_s(self) -> float:
        return self._ticks[0] * self.cycle_s if self._ticks else float("nan")

    @property
    def last_s(self) -> float:
        return self._ticks[-1] * self.cycle_s if self._ticks else float("nan")

    def times_s(self) -> Array:
        out: Array = np.array(self._ticks, dtype=float) * self.cycle_s
        return out

    def joints(self) -> Array:
        out: Array = np.array(self._q, dtype=float).reshape(-1, 6)
        return out

    def at(self, t_s: float) -> Array:
        """The joints (deg) at controller time `t_s`, linear between the two samples
        around it; TimebaseError outside the samples or across a gap (a cycle missing:
        the setpoints in between are unknown)."""
        if not self._ticks or not (self.first_s <= t_s <= self.last_s):
            raise TimebaseError(
                f"controller time {t_s:.4f} s not within the samples held "
                f"({self.first_s:.4f} .. {self.last_s:.4f} s)")
        x = t_s / self.cycle_s
        i = bisect.bisect_right(self._ticks, x) - 1
        if i >= len(self._ticks) - 1:
            return self._q[-1].copy()
        k0, k1 = self._ticks[i], self._ticks[i + 1]
        if k1 - k0 != 1:
            raise TimebaseError(f"controller time {t_s:.4f} s falls in a gap of "
                                f"{k1 - k0 - 1} cycle(s) of the samples")
        f = x - k0
        out: Array = self._q[i] + f * (self._q[i + 1] - self._q[i])
        return out


@dataclass(frozen=True)
class SyncPair:
    """One sync edge seen on both sides: the controller's time of the edge at the
    digitizer (its tick's time plus the output's delay) and the digitizer's (s)."""

    controller_s: float
    device_s: float
    offset: int  # the edge counters' difference, controller - digitizer (mod 2**16)


class ClockSync:
    """The digitizer's clock related to the controller's by the sync edges
    (DIGITIZER.md, Time): controller_s = a + b * device_s, least squares over the last
    `window` edges seen on both sides.

    Pairing: the edge counters of both sides differ by a constant (each counts from its
    own start); once it is known the counters pair the edges, else (first, or a device
    restarted) an edge of each side whose arrivals at the host lie within a quarter of
    the sync period of each other are the same edge. A pair that says another difference
    (an edge lost, a device restarted) or that the fit does not predict within
    `tolerance_s` starts the relation again (`resets`). `delay_s`: the sync output's
    delay, from the controller's cycle to the edge at the digitizer (PROTOCOL.md, Time)."""

    def __init__(self, period_s: float = 1.0, delay_s: float = 0.0005, window: int = 8,
                 tolerance_s: float = 0.001) -> None:
        self.period_s = period_s
        self.delay_s = delay_s
        self.window = window
        self.tolerance_s = tolerance_s
        self.pairs: deque[SyncPair] = deque(maxlen=window)
        self.resets = 0
        self._offset: int | None = None
        # unpaired edges: (count, time s, arrival s); the controller's already unwrapped
        self._ctl: deque[tuple[int, float, float]] = deque(maxlen=8)
        self._dev: deque[tuple[int, float, float]] = deque(maxlen=8)
        self._ref: tuple[int, float] | None = None  # (raw us, unwrapped s): device unwrap
        self._fit: tuple[float, float, float, float] | None = None  # a, b, dev0, ctl0
        self._last_ctl: int | None = None  # the controller's count of the last pair

    # ------------------------------------------------------------ edges
    def controller_edge(self, count: int, controller_s: float, arrival_s: float) -> None:
        """An edge the controller raised (its count, its cycle's time); a repeat (every
        state message reports the last edge) is ignored."""
        if count == self._last_ctl or any(c == count for c, _, _ in self._ctl):
            return
        self._ctl.append((count, controller_s + self.delay_s, arrival_s))
        self._pair()

    def digitizer_edge(self, count: int, device_us: int, arrival_s: float) -> None:
        """An edge the digitizer latched (its count, its clock's raw microseconds)."""
        self._dev.append((count, self._unwrap(device_us), arrival_s))
        self._pair()

    def _unwrap(self, raw_us: int) -> float:
        if self._ref is None:
            s = raw_us * 1e-6
        else:
            s = self._ref[1] + _signed(raw_us - self._ref[0], DEVICE_WRAP) * 1e-6
        self._ref = (raw_us, s)
        return s

    def _pair(self) -> None:
        for d in list(self._dev):
            match = None
            if self._offset is not None:  # by the counters, once their difference is known
                match = next((c for c in self._ctl
                              if (c[0] - d[0]) % EDGE_WRAP == self._offset), None)
            if match is None:  # by arrival: the same edge (a restarted device's too)
                match = next((c for c in self._ctl
                              if abs(c[2] - d[2]) < self.period_s / 4), None)
            if match is None:
                continue
            self._dev.remove(d)
            self._ctl.remove(match)
            self._accept(SyncPair(match[1], d[1], (match[0] - d[0]) % EDGE_WRAP))
            self._last_ctl = match[0]

    def _accept(self, p: SyncPair) -> None:
        why = ""
        if self._offset is not None and p.offset != self._offset:
            why = f"edge counters now differ by {p.offset}, were {self._offset}"
        elif self._fit is not None and len(self.pairs) >= 2:
            miss = p.controller_s - self._predict(p.device_s)
            if abs(miss) > self.tolerance_s:
                why = f"edge {miss * 1e3:+.3f} ms off the relation"
        if why:
            log.warning("clock sync: %s: relation started again", why)
            self.resets += 1
            self.pairs.clear()
            self._fit = None
        self._offset = p.offset
        self.pairs.append(p)
        self._refit()

    def _refit(self) -> None:
        dev = np.array([p.device_s for p in self.pairs])
        ctl = np.array([p.controller_s for p in self.pairs])
        d0, c0 = float(dev[-1]), float(ctl[-1])
        x, y = dev - d0, ctl - c0
        if len(dev) >= 2 and np.ptp(x) > 0:
            b = float(np.dot(x - x.mean(), y - y.mean()) / np.dot(x - x.mean(), x - x.mean()))
            a = float(y.mean() - b * x.mean())
        else:
            a, b = float(y.mean() - x.mean()), 1.0
        self._fit = (a, b, d0, c0)

    def _predict(self, device_s: float) -> float:
        assert self._fit is not None
        a, b, d0, c0 = self._fit
        return c0 + a + b * (device_s - d0)

    # ------------------------------------------------------------ answers
    @property
    def ready(self) -> bool:
        """Two edges or more on both sides: offset and rate known."""
        return len(self.pairs) >= 2

    @property
    def residual_s(self) -> float:
        """The largest distance of a pair from the relation (s): the edges' jitter."""
        if not self.ready:
            return float("inf")
        return float(max(abs(p.controller_s - self._predict(p.device_s)) for p in self.pairs))

    def to_controller_s(self, device_us: int) -> float:
        """The controller time (s) of a digitizer time (its clock's raw microseconds,
        within half a wrap of the last edge). TimebaseError unless `ready`, or beyond
        three sync periods after the last edge (the sync pulse stopped)."""
        if not self.ready or self._ref is None:
            raise TimebaseError(f"digitizer clock not related to the controller's: "
                                f"{len(self.pairs)} sync edge(s) seen on both sides, 2 needed")
        s = self._ref[1] + _signed(device_us - self._ref[0], DEVICE_WRAP) * 1e-6
        last = self.pairs[-1].device_s
        if s > last + 3 * self.period_s:
            raise TimebaseError(f"digitizer time {s:.6f} s: {s - last:.2f} s after the last "
                                "sync edge (the sync pulse stopped?)")
        return self._predict(s)
