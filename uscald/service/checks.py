"""The daemon's zero checks (uscald.check): one at a time, in the run slot, recorded with
their observations, on request (POST /api/v1/checks) or on the `[check]` schedule.

A check holds the runner's one run slot while it measures (Runner.active, its id
`chk-...`): no calibration starts and no correction is written meanwhile, a check is
cancelled like a run (POST /api/v1/calibrations/{id}/cancel, SIGTERM), and the link
check leaves the pulser and digitizer to it. Its reference is the last succeeded
calibration in the history: that run's stored observations solved again by the
calibration's own identification (deterministic: the same result, its sigmas and its
covariance), cached per run. A check never writes a correction; a `moved` verdict
recommends a calibration, or with `on_moved = "calibrate"` starts one (a run like any
other: applied only as the API and [apply] say).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import time
import uuid
from typing import Any

import numpy as np

from uscald.calibration import CalibrationFailedError, MeasuredObservation, ProgressEvent
from uscald.check import CheckSettings, reference_from_observations, run_check
from uscald.identification.check import VERDICT_CODE, ReferenceModel, Verdict
from uscald.identification.observations import Observation
from uscald.service.models import CalibrationRequest
from uscald.service.runner import (
    ActiveRun,
    ConflictError,
    NotFoundError,
    Runner,
    RunState,
    ServiceError,
    current_run,
)

log = logging.getLogger("uscald.service.checks")

# uscald_zero_check_verdict's value for a check that could not give a verdict (the
# devices failed, it was cancelled or cut short); the verdicts' own are VERDICT_CODE's.
FAILED_CODE = 3


def verdict_code(row: dict[str, Any]) -> int:
    """The gauge's encoding of a check's outcome: 0 unchanged, 1 moved, 2 inconclusive,
    3 no verdict (failed, cancelled, interrupted)."""
    v = row.get("verdict")
    return VERDICT_CODE[Verdict(v)] if v else FAILED_CODE


def seconds_until(hhmm: str, now: dt.datetime) -> float:
    """From `now` (local) to the next local time HH:MM (a whole day when it is now)."""
    h, m = (int(x) for x in hhmm.split(":"))
    nxt = now.replace(hour=h, minute=m, second=0, microsecond=0)
    if nxt <= now:
        nxt += dt.timedelta(days=1)
    return (nxt - now).total_seconds()


class Checker:
    def __init__(self, runner: Runner) -> None:
        self.runner = runner
        self.settings = runner.settings.check
        self.last: dict[str, Any] | None = None  # the last check that ended (the gauge's)
        self.ended_at: float | None = None
        self._reference: tuple[str, ReferenceModel] | None = None
        self._schedule: asyncio.Task[None] | None = None

    async def load(self) -> None:
        """The last ended check from the history (the gauge survives a restart)."""
        for row in await self.runner.store.list_checks(20):
            if row["state"] not in ("queued", "running"):
                self.last = row
                break

    # ------------------------------------------------------------ the schedule
    def start_schedule(self) -> None:
        s = self.settings
        if s.at_start or s.daily_at:
            self._schedule = asyncio.create_task(self._scheduled(), name="zero-check-schedule")

    async def stop(self) -> None:
        if self._schedule is not None:
            self._schedule.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._schedule

    async def _scheduled(self) -> None:
        if self.settings.at_start:
            await self._start_scheduled("at the daemon's start")
        while self.settings.daily_at:
            await asyncio.sleep(seconds_until(self.settings.daily_at, dt.datetime.now()))
            await self._start_scheduled(f"daily at {self.settings.daily_at}")

    async def _start_scheduled(self, when: str) -> None:
        try:
            await self.start({}, who="schedule", trigger="schedule")
            log.info("zero check started by the schedule (%s)", when)
        except ServiceError as exc:
            log.warning("scheduled zero check (%s) not started: %s", when, exc.message)

    # ------------------------------------------------------------ checks
    async def start(self, options: dict[str, Any], who: str, trigger: str = "api") -> ActiveRun:
        r = self.runner
        ref = await r.store.last_succeeded_run()
        if ref is None:
            raise ConflictError("no succeeded calibration in the history to check the zero "
                                "against: calibrate first", state="no_calibration")
        # the run slot, reserved with no await between the test and the taking
        if r.active is not None:
            raise ConflictError(f"run {r.active.id} is {r.active.state.value}: one run or "
                                "check at a time; wait for it to end",
                                state=r.active.state.value, run_id=r.active.id)
        if r._offsets_lock.locked():
            raise ConflictError("a correction write (apply or rollback) is in progress: try "
                                "again when it has ended", state="writing")
        run = ActiveRun(f"chk-{uuid.uuid4().hex[:10]}", options, who, time.time())
        r.active = run
        try:
            await r.store.insert_check({"id": run.id, "state": run.state.value,
                                        "requested_by": who, "trigger": trigger,
                                        "reference_run": ref["id"],
                                        "created_at": run.created_at})
        except BaseException:
            r.active = None
            raise
        r.recent[run.id] = run
        run.task = asyncio.create_task(self._check(run, ref), name=f"zero-check-{run.id}")
        return run

    async def get(self, check_id: str) -> dict[str, Any]:
        row = await self.runner.store.get_check(check_id)
        if row is None:
            raise NotFoundError(f"check {check_id}: no such check")
        a = self.runner.active
        if a is not None and a.id == check_id:
            row.update(state=a.state.value, phase=a.phase, progress=a.progress,
                       message=a.message)
        return row

    async def reference(self, run: dict[str, Any]) -> ReferenceModel:
        """The reference model of calibration run `run` (cached per run)."""
        if self._reference is not None and self._reference[0] == run["id"]:
            return self._reference[1]
        rows = await self.runner.store.observations(run["id"])
        obs = [Observation(np.array(o["joints_deg"]), int(o["face"]), float(o["water_path_mm"]))
               for o in rows]
        before = run["result"]["correction_before"]["values_deg"]
        r = self.runner
        ref = await r.offload(reference_from_observations, r.robot, r.cell, obs,
                              np.array(before, dtype=float),
                              float(rows[0]["amplitude_pct"]) if rows else None)
        self._reference = (run["id"], ref)
        return ref

    def _sink(self, run: ActiveRun) -> Any:
        store = self.runner.store

        def sink(m: MeasuredObservation) -> None:
            p = m.peak
            run.observations += 1
            store.submit(store.add_check_observation, run.id, {
                "index": m.index, "face": p.face,
                "joints_deg": [float(v) for v in p.joints_deg],
                "water_path_mm": p.water_path_mm, "water_path_sigma_mm": p.water_path_sigma_mm,
                "amplitude_pct": p.amplitude_pct, "precision_deg": p.precision_deg,
                "moves": p.moves, "pulses": p.pulses, "taken_at": time.time()})

        return sink

    @staticmethod
    def _progress(run: ActiveRun) -> Any:
        def progress(e: ProgressEvent) -> None:
            run.phase, run.progress, run.message = e.phase.value, e.fraction, e.message
            run.publish("progress", {"phase": run.phase, "progress": run.progress,
                                     "message": run.message})
        return progress

    async def _check(self, run: ActiveRun, ref_run: dict[str, Any]) -> None:
        current_run.set(run.id)
        r = self.runner
        fields: dict[str, Any] = {}
        verdict: str | None = None
        try:
            run.state = RunState.RUNNING
            await r.store.update_check(run.id, state=run.state.value)
            log.info("zero check started by %s against calibration %s", run.requested_by,
                     ref_run["id"])
            async with r._idle_devices:
                pass  # a link check that began before the check ends first
            settings = CheckSettings(poses=run.options.get("poses") or self.settings.poses,
                                     false_alarm_rate=self.settings.false_alarm_rate,
                                     seed=r.settings.calibration.seed)
            try:
                ref = await self.reference(ref_run)
                checked = await run_check(ref, r.cell, r.devices, settings,
                                          sink=self._sink(run), progress=self._progress(run),
                                          offload=r.offload)
            except asyncio.CancelledError:
                outcome = RunState.CANCELLED
                fields["failure"] = f"cancelled by {run.cancelled_by or 'the daemon'}"
            except CalibrationFailedError as exc:
                outcome = RunState.FAILED
                fields["failure"] = str(exc)
                log.error("zero check failed: %s", exc)
            except Exception as exc:
                outcome = RunState.FAILED
                fields["failure"] = f"internal error: {type(exc).__name__}: {exc}"
                log.exception("zero check failed with an internal error")
            else:
                outcome = RunState.SUCCEEDED
                run.progress = 1.0
                summary = checked.summary()
                verdict = checked.result.verdict.value
                summary["recommendation"] = (
                    "calibrate again" if verdict == Verdict.MOVED else
                    "check the cell, then calibrate" if verdict == Verdict.INCONCLUSIVE
                    else "none: the zero is the last calibration's")
                fields.update(verdict=verdict, result=summary)
                log.info("zero check: %s: %s", verdict, checked.result.reason)
            fields.update(state=outcome.value, finished_at=time.time())
            # the record first: until it holds the outcome, a reader (get(), which lays the
            # active check over its record) must not see the end state without its verdict
            await asyncio.shield(r.store.update_check(run.id, **fields))
            run.state = outcome
        finally:
            if r.active is run:
                r.active = None
            for q in run.subscribers:
                q.put_nowait(None)
            self.ended_at = time.time()
            row = await r.store.get_check(run.id)
            if row is not None:
                self.last = row
        if verdict == Verdict.MOVED and self.settings.on_moved == "calibrate":
            await self._calibrate(run)

    async def _calibrate(self, run: ActiveRun) -> None:
        """on_moved = "calibrate": a calibration run, started as the API starts one."""
        why = f"zero check {run.id}: the zero moved"
        try:
            started = await self.runner.start(CalibrationRequest(why=why).model_dump(),
                                              who=f"check {run.id}")
        except ServiceError as exc:
            log.warning("on_moved = calibrate: no calibration started: %s", exc.message)
            return
        log.info("on_moved = calibrate: calibration %s started", started.id)
        row = await self.runner.store.get_check(run.id)
        if row is not None and row["result"] is not None:
            result = dict(row["result"], calibration_started=started.id)
            await self.runner.store.update_check(run.id, result=result)
            self.last = await self.runner.store.get_check(run.id)
