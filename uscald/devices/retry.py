"""One retry policy for the device clients (the pymodbus habit: in one place, not in each
caller): a request that is idempotent (a gate configuration, a status query, a
correction read) is sent again when its answer is late, a bounded number of times
within a time budget, each retry logged and counted (the daemon's /metrics:
uscald_device_retries_total). Nothing that moves the arm or writes a correction is
retried here.

The wait for an answer is derived from the link's measured latency, not fixed: the
round trips of the answers that came (the last 64) give the timeout as
`latency_factor` x their 90th percentile, never below the device's configured request
timeout (the floor) nor above `ceiling_s`; each retry waits `growth` times longer. On a
machine whose cores are taken by other work the answers come later, and the waits
follow them. Seen on a 2-core cell PC at load 5-6: a single GateConfigAck later than
the fixed 0.5 s failed a whole calibration at pose 59 of 66 (issue 20)."""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TypeVar

log = logging.getLogger("uscald.devices.retry")

T = TypeVar("T")


@dataclass(frozen=True)
class RetryPolicy:
    attempts: int = 3  # sends of one request, the first included
    budget_s: float = 6.0  # for all of them
    growth: float = 2.0  # each retry waits this much longer than the attempt before
    latency_factor: float = 10.0
    ceiling_s: float = 3.0

    def __post_init__(self) -> None:
        if self.attempts < 1 or self.budget_s <= 0 or self.growth < 1 or self.ceiling_s <= 0:
            raise ValueError(f"retry policy {self}: attempts >= 1, budget_s > 0, growth >= 1 "
                             "and ceiling_s > 0")


class LinkLatency:
    """The round trips of a link's answers (s), and the wait they make."""

    def __init__(self, keep: int = 64) -> None:
        self._rtt: collections.deque[float] = collections.deque(maxlen=keep)

    def record(self, rtt_s: float) -> None:
        self._rtt.append(rtt_s)

    @property
    def p90_s(self) -> float | None:
        if not self._rtt:
            return None
        s = sorted(self._rtt)
        return s[min(len(s) - 1, int(0.9 * len(s)))]

    def timeout_s(self, floor_s: float, policy: RetryPolicy) -> float:
        p90 = self.p90_s
        t = floor_s if p90 is None else max(floor_s, policy.latency_factor * p90)
        return min(max(t, floor_s), max(policy.ceiling_s, floor_s))


@dataclass
class RetryCounters:
    """Per request name: sends, retries (sends after the first), requests given up."""

    attempts: collections.Counter[str] = field(default_factory=collections.Counter)
    retries: collections.Counter[str] = field(default_factory=collections.Counter)
    gave_up: collections.Counter[str] = field(default_factory=collections.Counter)


async def retried(what: str, call: Callable[[float], Awaitable[T]], *, where: str,
                  floor_s: float, policy: RetryPolicy, latency: LinkLatency,
                  counters: RetryCounters,
                  transient: tuple[type[BaseException], ...]) -> T:
    """`call(timeout_s)` until it answers: a `transient` failure is retried while
    attempts and the budget last; the last failure is raised, its message saying how
    many attempts over how long. Only for requests that may be sent twice."""
    t_start = time.monotonic()
    deadline = t_start + policy.budget_s
    timeout = latency.timeout_s(floor_s, policy)
    attempt = 0
    while True:
        attempt += 1
        counters.attempts[what] += 1
        t0 = time.monotonic()
        try:
            answer = await call(max(min(timeout, deadline - t0), floor_s))
        except transient as exc:
            now = time.monotonic()
            if attempt >= policy.attempts or now + floor_s > deadline:
                counters.gave_up[what] += 1
                msg = f"{exc} (gave up after {attempt} attempts in {now - t_start:.2f} s)"
                try:
                    again = type(exc)(msg)
                except TypeError:  # an error that takes more than a message: as it was
                    raise exc from None
                raise again from None
            counters.retries[what] += 1
            timeout = min(timeout * policy.growth, max(policy.ceiling_s, floor_s))
            log.warning("%s: %s: %s; sending it again (attempt %d of %d, waiting %.2f s)",
                        where, what, exc, attempt + 1, policy.attempts, timeout)
            continue
        latency.record(time.monotonic() - t0)
        return answer


# A link lost and back within a run (uscald.calibration): the run waits for the device
# to answer again, up to RECONNECT_BUDGET_S per outage (RunOptions.reconnect_budget_s),
# then measures the pose it was at again; at most RECONNECTS_PER_RUN times per run (a
# link that keeps going is not a transient).
RECONNECT_BUDGET_S = 10.0
RECONNECTS_PER_RUN = 5


def link_lost(exc: BaseException) -> str | None:
    """The device whose link `exc` says is down or lost ("controller", "pulser",
    "digitizer"), None if it says something else. Not a correction request's: that is
    decided by reading back (devices.controller), never by waiting."""
    from uscald.devices.digitizer import DigitizerLinkError
    from uscald.devices.pulser import PulserLinkError
    from uscald.errors import CorrectionNotAppliedError, RobotConnectionError

    if isinstance(exc, RobotConnectionError) and not isinstance(exc, CorrectionNotAppliedError):
        return "controller"
    if isinstance(exc, PulserLinkError):
        return "pulser"
    if isinstance(exc, DigitizerLinkError):
        return "digitizer"
    return None


# A pose measured again, not a run lost (uscald.calibration): the failures of a search
# or a shot that a second try at the same pose can clear. Not a link lost, a refusal,
# a limit, no echo: those fail the run (or skip the pose) as before.
REMEASURE_BUDGET = 5  # per run


def transient(exc: BaseException) -> bool:
    """A late answer, a burst gone quiet or cut by error frames, the state stream late
    (the controller stopped the arm): worth measuring the pose again."""
    from uscald.devices.digitizer import DigitizerBusError, DigitizerTimeoutError
    from uscald.errors import RobotStateStaleError, RobotTimeoutError

    return isinstance(exc, DigitizerTimeoutError | DigitizerBusError | RobotStateStaleError
                      | RobotTimeoutError)
