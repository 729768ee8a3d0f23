"""Prometheus metrics (`GET /metrics`): a registry per app, never the global one, so that
several apps (tests, or a process serving two cells) keep their own figures.

The run, device and offset figures are read from the runner at scrape time (a custom
collector: nothing to keep in step); only the HTTP figures are counted as requests pass.
Names (docs/deploy.md lists them for the fleet's Prometheus):

    uscald_build_info{version}                          1
    uscald_calibrations_total{state}                    runs ended since the start, by state
    uscald_calibration_last_end_timestamp_seconds{state}
    uscald_calibration_running                          1 while a run is queued or running
    uscald_calibration_phase_info{run_id,phase}         1 for the active run's phase
    uscald_calibration_progress_ratio                   the active run's progress, 0..1
    uscald_calibration_observations                     the active run's observations so far
    uscald_device_up{device}                            1/0 per device at the last link check
    uscald_device_links_ok                              1/0: the last link check as a whole
    uscald_watchdog_last_ok_timestamp_seconds           the last link check that passed
    uscald_offsets_version                              the controller's correction version
    uscald_offsets_correction_degrees{joint}            the controller's correction values
    uscald_correction_alarm                             1 if the correction is not the history's
    uscald_apply_interrupted_total{outcome}             applies found cut short at the start
                                                        (the daemon killed during them), by
                                                        what it did: rolled_back,
                                                        kept_persisted, nothing_to_undo,
                                                        not_judged
    uscald_device_retries_total{device,request}         late requests sent again
    uscald_device_retries_exhausted_total{device,request}  still late after every attempt
    uscald_zero_check_verdict                           the last zero check's: 0 unchanged,
                                                        1 moved, 2 inconclusive, 3 no verdict
                                                        (failed, cancelled, interrupted)
    uscald_zero_check_largest_change_degrees            its largest estimated change of a
                                                        joint's zero (0 when none was fitted)
    uscald_zero_check_last_end_timestamp_seconds        when it ended (Unix time)
    uscald_asyncio_tasks                                the daemon's loop's tasks right now
    uscald_http_requests_total{method,route,status}
    uscald_http_request_duration_seconds{route}         to the response's start (an event
                                                        stream's duration is not its life)
    process_*, python_info                              prometheus-client's own collectors
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from uscald import __version__

if TYPE_CHECKING:
    from prometheus_client import Metric

    from uscald.service.checks import Checker
    from uscald.service.runner import Runner

ENDED_STATES = ("succeeded", "failed", "cancelled", "interrupted")
APPLY_OUTCOMES = ("rolled_back", "kept_persisted", "nothing_to_undo", "not_judged")
JOINTS = ("J1", "J2", "J3", "J4", "J5", "J6")
# to the first byte: the status page's requests take a few ms, a report seconds
BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)


class _RunnerCollector(Collector):
    def __init__(self, runner_of: Callable[[], Runner | None]) -> None:
        self.runner_of = runner_of

    def collect(self) -> Iterator[Metric]:
        r = self.runner_of()
        if r is None:  # starting: no figures yet rather than made-up ones
            return
        ended = CounterMetricFamily("uscald_calibrations", "Calibration runs ended since the "
                                    "daemon started, by final state", labels=["state"])
        last = GaugeMetricFamily("uscald_calibration_last_end_timestamp_seconds",
                                 "When a run last ended in each state (Unix time)",
                                 labels=["state"])
        for s in ENDED_STATES:
            ended.add_metric([s], float(r.ended.get(s, 0)))
            if s in r.last_ended_at:
                last.add_metric([s], r.last_ended_at[s])
        yield ended
        yield last
        a = r.active
        yield GaugeMetricFamily("uscald_calibration_running",
                                "1 while a calibration is queued or running",
                                value=0.0 if a is None else 1.0)
        phase = GaugeMetricFamily("uscald_calibration_phase_info",
                                  "The active run's phase (1 for the one it is in)",
                                  labels=["run_id", "phase"])
        if a is not None:
            phase.add_metric([a.id, a.phase or a.state.value], 1.0)
        yield phase
        yield GaugeMetricFamily("uscald_calibration_progress_ratio",
                                "The active run's progress, 0..1 (0 when none)",
                                value=0.0 if a is None else float(a.progress))
        yield GaugeMetricFamily("uscald_calibration_observations",
                                "Observations the active run has taken (0 when none)",
                                value=0.0 if a is None else float(a.observations))
        up = GaugeMetricFamily("uscald_device_up", "1 if the device answered the last link "
                               "check that reached it, 0 if it did not", labels=["device"])
        for dev, ok in r.device_up.items():
            if ok is not None:
                up.add_metric([dev], 1.0 if ok else 0.0)
        yield up
        if r.links_ok is not None:
            yield GaugeMetricFamily("uscald_device_links_ok", "1 if the last link check "
                                    "passed (the watchdog pings only then)",
                                    value=1.0 if r.links_ok else 0.0)
        if r.links_ok_at is not None:
            yield GaugeMetricFamily("uscald_watchdog_last_ok_timestamp_seconds",
                                    "When the device links last proved alive (Unix time)",
                                    value=r.links_ok_at)
        retries = CounterMetricFamily(
            "uscald_device_retries", "Requests sent again because their answer was late "
            "(uscald.devices.retry), per device and request", labels=["device", "request"])
        gave_up = CounterMetricFamily(
            "uscald_device_retries_exhausted", "Requests still late after all their "
            "attempts, per device and request", labels=["device", "request"])
        for dev, client in (("controller", r.devices.controller),
                            ("digitizer", r.devices.digitizer)):
            counters = getattr(client, "retries", None)
            if counters is not None:
                for req, n in sorted(counters.retries.items()):
                    retries.add_metric([dev, req], float(n))
                for req, n in sorted(counters.gave_up.items()):
                    gave_up.add_metric([dev, req], float(n))
        yield retries
        yield gave_up
        dropped = CounterMetricFamily(
            "uscald_digitizer_foreign_frames", "Digitizer frames dropped as not this "
            "client's: another node's ids, or this node's in another session "
            "(drivers/pulser/DIGITIZER.md)", labels=["reason"])
        bus = getattr(r.devices.digitizer, "counters", None)  # (a test's stand-in has none)
        if bus is not None:
            dropped.add_metric(["other_node"], float(bus.other_node))
            dropped.add_metric(["other_session"], float(bus.other_session))
        yield dropped
        yield GaugeMetricFamily("uscald_correction_alarm", "1 if the controller's "
                                "correction went backwards or differs from the history",
                                value=0.0 if r.watch.alarm is None else 1.0)
        cut = CounterMetricFamily("uscald_apply_interrupted", "Applies found cut short at "
                                  "this start (the daemon stopped during them), by what the "
                                  "start did", labels=["outcome"])
        for outcome in APPLY_OUTCOMES:
            cut.add_metric([outcome], float(r.applies_interrupted.get(outcome, 0)))
        yield cut
        c = r.last_correction
        if c is not None:
            yield GaugeMetricFamily("uscald_offsets_version",
                                    "The controller's joint-correction version, as last read",
                                    value=float(c.version))
            vals = GaugeMetricFamily("uscald_offsets_correction_degrees",
                                     "The controller's joint correction (deg), as last read",
                                     labels=["joint"])
            for j, v in zip(JOINTS, c.values_deg, strict=True):
                vals.add_metric([j], float(v))
            yield vals


class _CheckCollector(Collector):
    """The last zero check's figures (from the history: they survive a restart)."""

    def __init__(self, checker_of: Callable[[], Checker | None]) -> None:
        self.checker_of = checker_of

    def collect(self) -> Iterator[Metric]:
        from uscald.service.checks import verdict_code

        c = self.checker_of()
        last = None if c is None else c.last
        if last is None:  # no check yet: no figure rather than a made-up one
            return
        yield GaugeMetricFamily("uscald_zero_check_verdict", "The last zero check's verdict: "
                                "0 unchanged, 1 moved, 2 inconclusive, 3 no verdict (failed, "
                                "cancelled, interrupted)", value=float(verdict_code(last)))
        res = last.get("result") or {}
        yield GaugeMetricFamily("uscald_zero_check_largest_change_degrees",
                                "The last zero check's largest estimated change of a joint's "
                                "zero (deg; 0 when none was fitted)",
                                value=float(res.get("largest_change_deg", 0.0)))
        if last.get("finished_at") is not None:
            yield GaugeMetricFamily("uscald_zero_check_last_end_timestamp_seconds",
                                    "When the last zero check ended (Unix time)",
                                    value=float(last["finished_at"]))


class _LoopCollector(Collector):
    """The daemon's event loop: its tasks not yet done (a run's, a request's, the
    watchdog's...), read where the scrape is served, on the loop: a count that grows run
    after run is a task leaked (benchmarks/soak.py). No figure off a loop."""

    def collect(self) -> Iterator[Metric]:
        try:
            tasks = asyncio.all_tasks()
        except RuntimeError:  # no running loop in this thread
            return
        yield GaugeMetricFamily("uscald_asyncio_tasks", "Tasks of the daemon's event loop "
                                "not yet done, at the scrape", value=float(len(tasks)))


class Metrics:
    """The app's registry, the HTTP counters and the exposition."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self, runner_of: Callable[[], Runner | None],
                 checker_of: Callable[[], Checker | None] | None = None) -> None:
        self.registry = CollectorRegistry()
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        Gauge("uscald_build_info", "The daemon's version", ["version"],
              registry=self.registry).labels(__version__).set(1.0)
        self.requests = Counter("uscald_http_requests", "HTTP requests answered",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("uscald_http_request_duration_seconds",
                                 "Time to the response's start", ["route"],
                                 buckets=BUCKETS_S, registry=self.registry)
        self.registry.register(_RunnerCollector(runner_of))
        self.registry.register(_LoopCollector())
        if checker_of is not None:
            self.registry.register(_CheckCollector(checker_of))

    def exposition(self) -> bytes:
        return generate_latest(self.registry)


class MeasureRequests:
    """Pure ASGI middleware: each HTTP request counted by its route's template (a run id
    never becomes a label), timed to the response's start."""

    def __init__(self, app: Any, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        seen = [False]

        def done(status: int) -> None:
            seen[0] = True
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(scope["method"], path, str(status)).inc()
            self.metrics.latency.labels(path).observe(time.perf_counter() - t0)

        async def send_(m: Any) -> None:
            if m["type"] == "http.response.start" and not seen[0]:
                done(int(m["status"]))
            await send(m)

        try:
            await self.app(scope, receive, send_)
        finally:
            if not seen[0]:
                done(500)
