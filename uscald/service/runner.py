"""One motion job at a time (a calibration, a zero check, an apply), as an asyncio task,
and the safe write-back.

A run is `run_calibration` with RunOptions.for_cell(cell, dry_run=True): it measures,
solves, validates and predicts the verification, and writes nothing. The correction is
written only by `apply` (POST .../apply, or apply="auto" within the configured bounds): the
run must have succeeded (validated, predicted verification within the limit), the
controller must still hold the correction the run measured on top of. The apply is a job
in the run slot that moves the arm (calibration.CorrectionApply, the run's own last
phases): write, read back, the verification measured through the devices at the 20 points
(twice: compensated joints, judged; the controller's own kinematics, recorded), saved on
the controller once passed; a verification over the limit, a failure or a cancel stops
the arm and puts the previous correction back. Its outcome is recorded with the write.
Rollback and restore write, read back, compare and record (`_write_verified`).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import contextvars
import logging
import math
import time
import uuid
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from uscald.calibration import (
    CalibrationFailedError,
    CalibrationRun,
    CellDevices,
    CorrectionApply,
    MeasuredObservation,
    Phase,
    ProgressEvent,
    RunOptions,
    Verification,
    run_calibration,
)
from uscald.config import CellConfig
from uscald.devices.controller import Correction, zero_adjustment_lines
from uscald.errors import DeviceError, RobotRejectedError
from uscald.identification.observations import JOINT_NAMES, Observation
from uscald.kinematics import RobotModel
from uscald.offload import Offload, in_thread
from uscald.protocols.digitizer_can import GateConfig
from uscald.protocols.simple_message import checksum
from uscald.service.settings import ServiceSettings
from uscald.service.store import Store
from uscald.service.watch import CorrectionWatch
from uscald.verification import top_face, verification_plan

log = logging.getLogger("uscald.service.runner")

# The run id of the task a log record comes from (uscald.service.logs prints it).
current_run: contextvars.ContextVar[str] = contextvars.ContextVar("uscald_run", default="-")


class RunState(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"
    INTERRUPTED = "interrupted"


ACTIVE = (RunState.QUEUED, RunState.RUNNING)
DEVICES = ("controller", "pulser", "digitizer")


class ServiceError(Exception):
    """An API-level refusal: `status` is the HTTP status, the message names the state or
    field at fault."""

    status = 400

    def __init__(self, message: str, **context: Any) -> None:
        super().__init__(message)
        self.message = message
        self.context = context


class InvalidError(ServiceError):
    status = 422


class NotFoundError(ServiceError):
    status = 404


class ConflictError(ServiceError):
    status = 409


class WriteBackError(ServiceError):
    """The controller did not end up holding what was written (restored where possible)."""

    status = 502


class DeviceUnavailableError(ServiceError):
    status = 503


@dataclass
class ActiveRun:
    id: str
    options: dict[str, Any]
    requested_by: str
    created_at: float
    state: RunState = RunState.QUEUED
    phase: str | None = None
    progress: float = 0.0
    message: str | None = None
    observations: int = 0
    subscribers: list[asyncio.Queue[dict[str, Any] | None]] = field(default_factory=list)
    task: asyncio.Task[None] | None = None
    cancelled_by: str | None = None

    def live(self) -> dict[str, Any]:
        return {"state": self.state.value, "phase": self.phase, "progress": self.progress,
                "message": self.message, "observations": self.observations}

    def __post_init__(self) -> None:
        self.subscribers = _Replaying(self)

    def progress_event(self) -> dict[str, Any]:
        return {"event": "progress", "data": {"phase": self.phase, "progress": self.progress,
                                              "message": self.message}}

    def publish(self, event: str, data: dict[str, Any]) -> None:
        for q in self.subscribers:
            q.put_nowait({"event": event, "data": data})


class _Replaying(list[asyncio.Queue[dict[str, Any] | None]]):
    """A run's subscribers: one that joins once the run has a phase gets the current
    phase and progress first, so that no client waits for a progress event that went
    by before it connected (the stream's state snapshot says where the run is; this
    says it as the event a client following the phases waits for)."""

    def __init__(self, run: ActiveRun) -> None:
        super().__init__()
        self.run = run

    def append(self, q: asyncio.Queue[dict[str, Any] | None]) -> None:
        super().append(q)
        if self.run.phase is not None:
            q.put_nowait(self.run.progress_event())


def _floats(a: Any) -> list[float]:
    return [float(v) for v in np.asarray(a, dtype=float)]


def _number(text: str) -> float | str:
    try:
        return float(text)
    except ValueError:
        return text  # shown as the device said it


def _measured(a: Any) -> list[float | None]:
    """Heights as stored: None for a point not measured (a verification cut short)."""
    return [float(v) if math.isfinite(v) else None for v in np.asarray(a, dtype=float)]


def verification_record(v: Verification | None, limit_mm: float) -> dict[str, Any] | None:
    """An apply's measured verification as recorded (the write's record, the run's
    `applied`) and served: both passes' height errors at the 20 points (None where it did
    not get to), their maxima over the points measured, and whether it passed."""
    if v is None:
        return None
    h = _measured(v.height_error_mm)
    hn = None if v.nominal_height_error_mm is None else _measured(v.nominal_height_error_mm)

    def largest(xs: list[float | None] | None) -> float | None:
        got = [abs(x) for x in xs or [] if x is not None]
        return max(got) if got else None

    return {"measured": True, "points": v.points, "limit_mm": limit_mm,
            # the calibrated model's joints, compensated: what the pass is judged on
            "height_error_mm": h, "max_abs_height_error_mm": largest(h),
            # the controller's nominal kinematics with the correction it holds: what the
            # cell's own Cartesian programs get (not judged)
            "nominal_height_error_mm": hn, "nominal_max_abs_height_error_mm": largest(hn),
            "amplitude_ratio": _measured(v.amplitude_ratio),
            "complete": None not in h and hn is not None and None not in hn,
            "passed": bool(v.passed)}


def _correction(c: Correction) -> dict[str, Any]:
    return {"version": c.version, "values_deg": list(c.values_deg),
            "checksum": c.checksum & 0xFFFFFFFF, "persisted_version": c.persisted_version}


def verification_points(robot: RobotModel, cell: CellConfig, offsets_deg: Any,
                        height_error_mm: Any) -> dict[str, Any]:
    """The verification poses as the report's 3-D figure needs them (the paper's Fig. 6):
    each target, the tool point's deviation before the correction as this run's offsets
    say (where the arm really went with the old zero: true = reading + offset), and the
    deviation after it along the top face's normal (measured, or 2 sigma predicted)."""
    mount = cell.transducer.to_mount()
    block = cell.block.to_block()
    plan = verification_plan(robot, mount, block, np.array(cell.verification_reference_deg))
    F = robot.flange(np.radians(plan.joints_deg + np.asarray(offsets_deg)))
    went = F[..., :3, 3] + F[..., :3, :3] @ mount.face_mm
    normal = block.face_normals[top_face(block)]
    return {"targets_mm": [_floats(t) for t in plan.targets_mm],
            "before_mm": [_floats(d) for d in went - plan.targets_mm],
            "after_mm": [_floats(h * normal) for h in np.asarray(height_error_mm)],
            "normal": _floats(normal)}


def summarize(run: CalibrationRun, robot: RobotModel, cell: CellConfig) -> dict[str, Any]:
    """The run's result as stored (runs.result) and served: everything the report draws."""
    r = run.result
    beam = r.for_beam()  # joint 6's offset with the squint: what the configured tool needs
    res = r.residuals
    ver = run.verification
    before = run.correction_before
    written = (beam.offsets_deg if run.correction_offsets_deg is None
               else run.correction_offsets_deg)
    new = np.array(before.values_deg) + written
    dep = run.deployment
    return {
        # the joints' zeros as identified (true angle = corrected reading + offset)
        "offsets_deg": dict(zip(JOINT_NAMES, _floats(r.offsets_deg), strict=True)),
        # what the correction takes on top of the one measured on (cell.correction: the
        # deployable offsets by default, uscald.deployment)
        "correction_offsets_deg": dict(zip(JOINT_NAMES, _floats(written), strict=True)),
        "deployment": None if dep is None else {
            **dep.as_dict(), "correction": cell.correction,
            "scan_volume": _scan_volume(cell)},
        "offset_sigma_deg": dict(zip(JOINT_NAMES, _floats(r.offset_sigma_deg), strict=True)),
        # the beam's direction with the zero (docs/method.md, section 13): the offsets the
        # deployment and the compensated targets use (joint 6's with the squint), their
        # sigmas, and what the fit knows of the squint and of joint 6's mechanical zero
        "beam_offsets_deg": dict(zip(JOINT_NAMES, _floats(beam.offsets_deg), strict=True)),
        "beam_offset_sigma_deg": dict(zip(JOINT_NAMES, _floats(beam.offset_sigma_deg),
                                          strict=True)),
        "beam": None if r.beam is None else r.beam.as_dict(),
        "n_observations": r.n_observations,
        "missed_poses": run.missed,
        "residuals": {
            "rms_angle_deg": float(np.sqrt(np.mean(res[:, :2] ** 2))) if len(res) else None,
            "rms_water_path_mm": float(np.sqrt(np.mean(res[:, 2] ** 2))) if len(res) else None,
            "per_observation": [[float(x) for x in row] for row in res],
            "units": list(r.residual_units),
        },
        "variance_factor": float(r.variance_factor),
        "condition_number": float(r.condition_number),
        "parameters": [{"name": p.name, "value": p.value, "sigma": p.sigma, "unit": p.unit}
                       for p in r.parameters],
        "observability": {
            "condition_number": float(r.condition_number),
            "prior_condition_number": float(r.prior_condition_number),
            "singular_values": _floats(r.singular_values),
            "correlations": [[a, b, float(c)] for a, b, c in r.correlations],
            "weak": [w for w in r.warnings if w.startswith("weakly observed")],
            "degrees_of_freedom": r.degrees_of_freedom,
            "iterations": r.iterations,
        },
        "checks": [{"name": k.name, "value": k.value, "limit": k.limit, "passed": k.passed}
                   for k in run.checks],
        "verification": None if ver is None else {
            "measured": ver.measured, "points": ver.points,
            "max_abs_height_error_mm": ver.max_abs_height_error_mm, "passed": ver.passed,
            "limit_mm": cell.checks.max_verification_height_mm,
            "height_error_mm": _floats(ver.height_error_mm),
            "amplitude_ratio": _floats(ver.amplitude_ratio),
            # measured after a real apply: the points as the cell's own programs reach
            # them (the controller's nominal kinematics with the correction it holds)
            "nominal_max_abs_height_error_mm": ver.nominal_max_abs_height_error_mm,
            "nominal_height_error_mm": None if ver.nominal_height_error_mm is None
            else _floats(ver.nominal_height_error_mm),
            **verification_points(robot, cell, beam.offsets_deg, ver.height_error_mm)},
        "correction_before": _correction(before),
        "proposed_correction_deg": _floats(new),
        # what the controller's own zero adjustment takes for the correction to live in
        # the arm's calibration instead of the VAL3 application (devices.controller)
        "zero_adjustment": zero_adjustment_lines(_proposed(robot, before, new)),
        "water_temperature_c": run.water_temperature_c,
        "robot_time_s": run.budget.robot_time_s,
        "warnings": list(r.warnings),
        "notes": list(run.notes),
    }


def _scan_volume(cell: CellConfig) -> dict[str, Any]:
    v = cell.scan_volume_of()
    return {"box_min_mm": list(v.box_min_mm), "box_max_mm": list(v.box_max_mm),
            "beam_direction": list(v.beam_direction),
            "cone_half_angle_deg": v.cone_half_angle_deg, "roll_deg": v.roll_deg,
            "samples": v.samples, "orientation_lever_mm": v.orientation_lever_mm}


def correction_offsets(result: dict[str, Any]) -> np.ndarray:
    """The offsets a stored run's correction takes on top of the one it measured on (a
    run stored before deployable offsets existed: its identified offsets, as it proposed)."""
    return np.array(list(result.get("correction_offsets_deg", result["offsets_deg"]).values()),
                    dtype=float)


def _proposed(robot: RobotModel, before: Correction, new_deg: Any) -> Correction:
    """The correction the run proposes, as the controller would hold it."""
    held = tuple(float(v) for v in robot.convention.delta_to_controller(new_deg))
    return Correction(before.version + 1, checksum(held), before.persisted_version,
                      tuple(float(v) for v in new_deg), held)


class Runner:
    def __init__(self, settings: ServiceSettings, robot: RobotModel, cell: CellConfig,
                 devices: CellDevices, store: Store, offload: Offload = in_thread) -> None:
        self.settings = settings
        # the run's CPU-heavy calls and its summary (uscald.offload): in the daemon, its
        # worker process
        self.offload = offload
        self.robot = robot
        self.cell = cell
        self.devices = devices
        self.store = store
        self.active: ActiveRun | None = None
        self.recent: dict[str, ActiveRun] = {}  # this session's runs, for their streams
        self._offsets_lock = asyncio.Lock()
        # the link check's pulser and digitizer traffic, never during a run's own
        self._idle_devices = asyncio.Lock()
        self.links_ok: bool | None = None
        self.links_checked_at: float | None = None
        self.links_problem: str | None = None
        # for /metrics and the status page: the last check's word per device, and what
        # the devices last reported (no device is asked on a page's or a scrape's behalf)
        self.links_ok_at: float | None = None
        self.device_up: dict[str, bool | None] = dict.fromkeys(DEVICES)
        self.device_report: dict[str, dict[str, Any]] = {k: {} for k in DEVICES}
        self.last_correction: Correction | None = None
        self.watch = CorrectionWatch(store)  # the correction against the history
        self.ended: collections.Counter[str] = collections.Counter()  # this process's runs
        self.last_ended_at: dict[str, float] = {}

    # ------------------------------------------------------------ runs
    def run_options(self) -> RunOptions:
        """The procedure's options: always a dry run in the daemon, whose apply (manual or
        auto, after the run's record is kept) is the service's own step."""
        c = self.settings.calibration
        return RunOptions.for_cell(self.cell, dry_run=True, seed=c.seed,
                                   fine_poses=c.fine_poses,
                                   reconnect_budget_s=c.reconnect_budget_s)

    async def start(self, options: dict[str, Any], who: str) -> ActiveRun:
        """Reserve the one run slot (before any await: no two requests can both get it),
        record the run, start its task."""
        if self.active is not None:
            raise ConflictError(f"run {self.active.id} is {self.active.state.value}: one run at "
                                "a time; cancel it or wait for it to end",
                                state=self.active.state.value, run_id=self.active.id)
        if self._offsets_lock.locked():
            raise ConflictError("a correction write (apply or rollback) is in progress: try "
                                "again when it has ended", state="writing")
        run = ActiveRun(uuid.uuid4().hex[:12], options, who, time.time())
        self.active = run
        try:
            await self.store.insert_run({"id": run.id, "state": run.state.value,
                                         "options": options, "requested_by": who,
                                         "created_at": run.created_at})
        except BaseException:
            self.active = None
            raise
        self.recent[run.id] = run
        run.task = asyncio.create_task(self._run(run), name=f"calibration-{run.id}")
        return run

    def _sink(self, run: ActiveRun) -> Any:
        loop = asyncio.get_running_loop()

        def sink(m: MeasuredObservation) -> None:
            p = m.peak
            obs = {"index": m.index, "phase": m.phase.value, "face": p.face,
                   "joints_deg": _floats(p.joints_deg), "water_path_mm": p.water_path_mm,
                   "water_path_sigma_mm": p.water_path_sigma_mm,
                   "amplitude_pct": p.amplitude_pct, "precision_deg": p.precision_deg,
                   "moves": p.moves, "pulses": p.pulses, "taken_at": time.time(),
                   "acquired": p.acquired,
                   "offset_from_prediction_deg": p.offset_from_prediction_deg,
                   "amplitude_map": [list(t) for t in p.amplitude_map]}
            fut = self.store.submit(self.store.add_observation, run.id, obs)

            def stored(f: Any) -> None:
                # announced once committed: what a client has seen is in the database
                if f.exception() is not None:
                    log.error("observation %d not stored: %s", m.index, f.exception())
                    return
                loop.call_soon_threadsafe(self._stored, run, obs)

            fut.add_done_callback(stored)

        return sink

    def _stored(self, run: ActiveRun, obs: dict[str, Any]) -> None:
        run.observations += 1
        run.publish("observation", {"index": obs["index"], "phase": obs["phase"],
                                    "face": obs["face"], "joints_deg": obs["joints_deg"],
                                    "water_path_mm": obs["water_path_mm"]})

    def _progress(self, run: ActiveRun, record: bool = True) -> Any:
        """Progress events to the run's stream; with `record`, each new phase in its row
        too (an apply's phases are not its run's)."""
        def progress(e: ProgressEvent) -> None:
            changed = e.phase.value != run.phase
            run.phase, run.progress, run.message = e.phase.value, e.fraction, e.message
            run.publish("progress", {"phase": run.phase, "progress": run.progress,
                                     "message": run.message})
            if changed:
                log.info("phase %s: %s", run.phase, e.message)
            if changed and record:
                self.store.submit(self.store._update_run, run.id,
                                  {"phase": run.phase, "progress": run.progress,
                                   "message": run.message})
        return progress

    async def _run(self, run: ActiveRun) -> None:
        current_run.set(run.id)
        fields: dict[str, Any] = {}
        try:
            run.state = RunState.RUNNING
            await self.store.update_run(run.id, state=run.state.value, started_at=time.time())
            run.publish("state", run.live())
            log.info("calibration started by %s, options %s", run.requested_by, run.options)
            async with self._idle_devices:
                pass  # a link check that began before the run ends first
            try:
                result = await run_calibration(
                    self.robot, self.cell, self.devices, self.run_options(),
                    sink=self._sink(run), progress=self._progress(run), offload=self.offload)
            except asyncio.CancelledError:
                run.state = RunState.CANCELLED
                fields["failure"] = f"cancelled by {run.cancelled_by or 'the daemon'}"
                log.warning("calibration cancelled by %s", run.cancelled_by or "the daemon")
            except CalibrationFailedError as exc:
                run.state, run.phase = RunState.FAILED, exc.phase.value
                fields["failure"] = str(exc)
                log.error("calibration failed: %s", exc)
            except Exception as exc:
                run.state = RunState.FAILED
                fields["failure"] = f"internal error: {type(exc).__name__}: {exc}"
                log.exception("calibration failed with an internal error")
            else:
                summary = await self.offload(summarize, result, self.robot, self.cell)
                fields["result"] = summary
                ver = result.verification
                if ver is not None and not ver.passed:
                    run.state, run.phase = RunState.FAILED, Phase.VERIFY.value
                    fields["failure"] = (
                        f"verify: the predicted height error at the verification points "
                        f"reaches {ver.max_abs_height_error_mm:.3f} mm (limit "
                        f"{self.cell.checks.max_verification_height_mm} mm): not applicable")
                else:
                    run.state = RunState.SUCCEEDED
                    run.progress = 1.0
                    log.info("calibration succeeded: offsets %s deg",
                             summary["proposed_correction_deg"])
            fields.update(state=run.state.value, phase=run.phase, progress=run.progress,
                          message=run.message, finished_at=time.time())
            # the run's slot frees only once its end is recorded
            await asyncio.shield(self.store.update_run(run.id, **fields))
            if run.state is RunState.SUCCEEDED and run.options.get("apply") == "auto":
                await self._auto_apply(run)
        finally:
            if self.active is run:
                self.active = None
            if run.state not in ACTIVE:
                self.ended[run.state.value] += 1
                self.last_ended_at[run.state.value] = time.time()
            for q in run.subscribers:
                q.put_nowait(None)

    async def _auto_apply(self, run: ActiveRun) -> None:
        try:
            await self.apply(run.id, who="auto", why="apply=auto within the configured bounds",
                             auto=True)
        except ServiceError as exc:
            log.warning("auto apply not done: %s", exc.message)
            row = await self.store.get_run(run.id)
            if row is not None and row["applied"] is None:
                await self.store.update_run(run.id, applied={"auto_refused": exc.message})

    async def cancel(self, run_id: str, who: str) -> ActiveRun:
        run = self.active
        if run is None or run.id != run_id:
            row = await self.store.get_run(run_id)
            if row is None:
                raise NotFoundError(f"run {run_id}: no such run")
            raise ConflictError(f"run {run_id} is {row['state']}: only a queued or running run can "
                           "be cancelled", state=row["state"])
        run.cancelled_by = who
        assert run.task is not None
        run.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.shield(run.task)
        return run

    async def shutdown(self) -> None:
        """SIGTERM: end a running calibration as cancelled (the arm stopped)."""
        run = self.active
        if run is not None and run.task is not None:
            run.cancelled_by = run.cancelled_by or "shutdown (SIGTERM)"
            run.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await run.task
        else:
            with contextlib.suppress(DeviceError, OSError):
                await self.devices.controller.stop()

    async def get(self, run_id: str) -> dict[str, Any]:
        row = await self.store.get_run(run_id)
        if row is None:
            raise NotFoundError(f"run {run_id}: no such run")
        a = self.active
        # the live figures of a run going; once it has ended, its record (written before
        # the slot frees) says how, with its result: never the end without its result
        if a is not None and a.id == run_id and a.state in ACTIVE:
            row.update(a.live())
        return row

    # ------------------------------------------------------------ offsets
    async def read_correction(self) -> Correction:
        try:
            c = await self.devices.controller.read_correction()
        except DeviceError as exc:
            raise DeviceUnavailableError(f"controller: {exc}") from None
        self.last_correction = c
        await self.watch.observe(c)
        return c

    async def apply(self, run_id: str, who: str, why: str, auto: bool = False) -> ActiveRun:
        """Start the apply of succeeded run `run_id`, refused (ServiceError) before
        anything moves when it may not be: a job in the run slot (one motion job at a
        time) that writes the run's correction and measures the verification through the
        devices (calibration.CorrectionApply), its progress on the run's event stream, its
        outcome in the run's `applied` and in the write's record. With `auto` (the run's
        own end, apply="auto"): in the run's own task and slot, returning once ended."""
        row = await self.store.get_run(run_id)
        if row is None:
            raise NotFoundError(f"run {run_id}: no such run")
        if row["state"] != RunState.SUCCEEDED:
            raise ConflictError(f"run {run_id} is {row['state']}: only a succeeded, validated run "
                           "can be applied", state=row["state"])
        if row["applied"] and "version" in row["applied"]:
            raise ConflictError(f"run {run_id} was already applied as version "
                           f"{row['applied']['version']}", state="applied")
        result = row["result"]
        offsets = correction_offsets(result)  # as written: the deployable offsets
        if auto:
            a = self.settings.apply
            # the sigmas of what is written: joint 6's for the beam (with the squint),
            # not its mechanical zero's, which the squint's certificate limits
            sig = np.array(list(result.get("beam_offset_sigma_deg",
                                           result["offset_sigma_deg"]).values()))
            over = [f"{j} offset {o:+.4f} deg beyond +-{a.auto_max_offset_deg:g}"
                    for j, o in zip(JOINT_NAMES, offsets, strict=True)
                    if abs(o) > a.auto_max_offset_deg]
            over += [f"{j} sigma {s:.4g} deg beyond {a.auto_max_sigma_deg:g}"
                     for j, s in zip(JOINT_NAMES, sig, strict=True) if s > a.auto_max_sigma_deg]
            if over:
                raise ConflictError("apply=auto refused, outside the configured bounds "
                               "(apply.auto_max_offset_deg, apply.auto_max_sigma_deg): "
                               + "; ".join(over) + "; apply it by hand if intended",
                               state="out_of_bounds")
        measured_on = result["correction_before"]
        if auto:  # its own run, at its end, holds the slot
            job = self.active
            assert job is not None and job.id == run_id
        else:
            # the slot, reserved with no await between the test and the taking
            if self.active is not None:
                raise ConflictError(f"run {self.active.id} is {self.active.state.value}: no "
                                    "correction is written while a run measures",
                                    state=self.active.state.value, run_id=self.active.id)
            if self._offsets_lock.locked():
                raise ConflictError("a correction write (apply or rollback) is in progress: "
                                    "try again when it has ended", state="writing")
            job = ActiveRun(run_id, row["options"], who, time.time())
            job.observations = row["observations"]  # (the run's, shown while it applies)
            self.active = job
        try:
            async with self._offsets_lock:
                before = await self.read_correction()
                if self.watch.alarm is not None:
                    raise ConflictError(f"not applied: {self.watch.alarm}",
                                        state="correction_alarm")
                if before.version != measured_on["version"]:
                    raise ConflictError(
                        f"the controller holds correction version {before.version}; run "
                        f"{run_id} measured on top of version {measured_on['version']}: run "
                        "again", state="stale")
        except BaseException:
            if not auto:
                self.active = None
            raise
        if auto:
            job.state = RunState.RUNNING  # (its record says succeeded: the run did)
            try:
                await self._applying(job, row, before, who, why)
            finally:
                job.state = RunState.SUCCEEDED
            return job
        self.recent[run_id] = job
        job.task = asyncio.create_task(self._apply_job(job, row, before, who, why),
                                       name=f"apply-{run_id}")
        return job

    async def _apply_job(self, job: ActiveRun, row: dict[str, Any], before: Correction,
                         who: str, why: str) -> None:
        current_run.set(job.id)
        try:
            job.state = RunState.RUNNING
            job.publish("state", job.live())
            job.state = await self._applying(job, row, before, who, why)
        except asyncio.CancelledError:
            job.state = RunState.CANCELLED
            raise
        finally:
            if job.state in ACTIVE:
                job.state = RunState.FAILED
            if self.active is job:
                self.active = None
            for q in job.subscribers:
                q.put_nowait(None)

    async def _applying(self, job: ActiveRun, row: dict[str, Any], before: Correction,
                        who: str, why: str) -> RunState:
        """The apply itself (in the slot): the correction written and verified through
        the devices, the outcome recorded with the write; the run's record says how it
        ended before the slot frees. Re-raises cancellation once recorded."""
        run_id, result = row["id"], row["result"]
        applier: CorrectionApply | None = None
        async with self._offsets_lock:  # the link check reads no correction meanwhile
            try:
                async with self._idle_devices:
                    pass  # a link check that began before the apply ends first
                log.info("apply of run %s by %s: writing the correction, then measuring the "
                         "verification at its points", run_id, who)
                await self.store.update_run(run_id, applied={"state": "running", "by": who,
                                                             "at": time.time()})
                rows = await self.store.observations(run_id)
                applier = CorrectionApply(
                    self.robot, self.cell, self.devices, self.run_options(),
                    [Observation(np.array(o["joints_deg"]), int(o["face"]),
                                 float(o["water_path_mm"])) for o in rows],
                    correction_offsets(result), np.array(list(result["offsets_deg"].values())),
                    reference_amplitude_pct=float(rows[0]["amplitude_pct"]) if rows else None,
                    progress=self._progress(job, record=False), offload=self.offload)
                saved, _ = await applier(before)
            except asyncio.CancelledError:
                await asyncio.shield(self._record_apply(
                    row, before, applier, None,
                    f"cancelled by {job.cancelled_by or 'the daemon'}", who, why,
                    cancelled=True))
                raise
            except CalibrationFailedError as exc:
                failure = str(exc)
            except Exception as exc:
                log.exception("apply of run %s failed with an internal error", run_id)
                failure = f"internal error: {type(exc).__name__}: {exc}"
            else:
                await asyncio.shield(self._record_apply(row, before, applier, saved, None,
                                                        who, why))
                return RunState.SUCCEEDED
            await asyncio.shield(self._record_apply(row, before, applier, None, failure, who,
                                                    why))
            return RunState.FAILED

    async def _record_apply(self, row: dict[str, Any], before: Correction,
                            applier: CorrectionApply | None, saved: Correction | None,
                            failure: str | None, who: str, why: str,
                            cancelled: bool = False) -> None:
        """The apply's outcome in the history: the write's record (what was written,
        what the controller holds now, the measured verification) and the run's
        `applied`; the correction watch told of the daemon's own writes."""
        run_id = row["id"]
        written = None if applier is None else applier.written
        ver = verification_record(None if applier is None else applier.verification,
                                  self.cell.checks.max_verification_height_mm)
        now: Correction | None = saved
        if now is None:
            try:
                now = await self.devices.controller.read_correction()
            except (DeviceError, OSError) as exc:
                log.error("apply of run %s: the controller's correction cannot be read after "
                          "it: %s", run_id, exc)
        if now is not None:
            self.last_correction = now
        if written is not None:
            await self.watch.observe(written, written=True)
        if now is not None:
            # its own write, or its own rollback after it (a version before it: judged)
            await self.watch.observe(now, written=written is not None
                                     and now.version >= written.version)
        rolled_back = (saved is None and written is not None and now is not None
                       and now.version > written.version)
        if ver is not None:
            ver.update(version_written=None if written is None else written.version,
                       version_after=None if now is None else now.version,
                       rolled_back=rolled_back)
        if cancelled and now is not None:
            # (a failure's reason says what was put back already; a cancel's does not)
            if rolled_back:
                failure = (f"{failure}; version {before.version}'s values restored as "
                           f"version {now.version}")
            elif written is not None and now.values_deg != before.values_deg:
                failure = (f"{failure}; the controller holds the correction written "
                           f"(version {now.version}), not verified: check it")
        at = time.time()
        if saved is not None:
            applied = {"state": "succeeded", "version": saved.version,
                       "values_deg": list(saved.values_deg), "at": at, "by": who,
                       "verification": ver}
        else:
            applied = {"state": "cancelled" if cancelled else "failed", "failed": failure,
                       "at": at, "by": who,
                       "version_written": None if written is None else written.version,
                       "version_after": None if now is None else now.version,
                       "verification": ver}
        if written is not None or (applier is not None
                                   and applier.phase in (Phase.APPLY, Phase.VERIFY)):
            after = written or (now if now is not None and now.version != before.version
                                else None)
            await self.store.offset_write(
                kind="apply", run_id=run_id, before_version=before.version,
                before_deg=list(before.values_deg),
                after_version=None if after is None else after.version,
                after_deg=None if after is None else list(after.values_deg),
                ok=saved is not None, who=who,
                why=why if saved is not None else f"{why}; FAILED: {failure}",
                verification=ver)
        await self.store.update_run(run_id, applied=applied)
        if saved is not None:
            log.info("run %s applied by %s: correction version %d %s, verified: max height "
                     "error %.4f mm (%.4f mm as the controller's own kinematics reach the "
                     "points)", run_id, who, saved.version, list(saved.values_deg),
                     ver["max_abs_height_error_mm"] if ver else math.nan,
                     (ver or {}).get("nominal_max_abs_height_error_mm") or math.nan)
        else:
            log.error("apply of run %s by %s failed: %s", run_id, who, failure)

    async def _write_verified(self, before: Correction, new: list[float], *, kind: str,
                              run_id: str | None, who: str, why: str,
                              rollback_to: int | None = None) -> Correction:
        """Write (or roll back to a version holding `new`), read back, compare, record; on
        any mismatch restore `before` and raise WriteBackError."""
        ctl = self.devices.controller
        problem: str | None = None
        after: Correction | None = None
        try:
            if rollback_to is not None:
                try:
                    await ctl.rollback_correction(to_version=rollback_to)
                except RobotRejectedError:
                    # the controller no longer holds it (it keeps the last 32): write values
                    await ctl.write_correction(np.array(new))
            else:
                await ctl.write_correction(np.array(new))
            after = await ctl.read_correction()
            self.last_correction = after
            if list(after.values_deg) != new:
                problem = (f"read back version {after.version} {list(after.values_deg)}, "
                           f"wrote {new}")
            else:
                # saved on the controller (its libSave), so that it survives a restart
                try:
                    after = await ctl.persist_correction()
                    self.last_correction = after
                except DeviceError as exc:
                    problem = (f"version {after.version} written and read back, but not "
                               f"saved on the controller: {exc}")
        except DeviceError as exc:
            problem = str(exc)
        if problem is None and after is not None:
            await self.watch.observe(after, written=True)
            await self.store.offset_write(kind=kind, run_id=run_id,
                                          before_version=before.version,
                                          before_deg=list(before.values_deg),
                                          after_version=after.version,
                                          after_deg=list(after.values_deg), ok=True, who=who,
                                          why=why)
            return after
        # fail loudly, and put the previous correction back
        log.error("%s: the controller's correction does not match what was written: %s",
                  kind, problem)
        restored = "not restored"
        try:
            now = await ctl.read_correction()
            if now.values_deg != before.values_deg:
                back = await ctl.rollback_correction(to_version=before.version)
                if back.values_deg != before.values_deg:
                    back = (await ctl.write_correction(np.array(before.values_deg))).written
                restored = f"restored as version {back.version}"
                self.last_correction = back
                await self.watch.observe(back)
            else:
                restored = f"the controller still holds version {now.version}'s values"
        except DeviceError as exc:
            restored = f"NOT restored ({exc})"
        await self.store.offset_write(kind=kind, run_id=run_id, before_version=before.version,
                                      before_deg=list(before.values_deg),
                                      after_version=None if after is None else after.version,
                                      after_deg=None if after is None else list(after.values_deg),
                                      ok=False, who=who, why=f"{why}; FAILED: {problem}; "
                                      f"version {before.version} {restored}")
        raise WriteBackError(f"{kind} failed: {problem}; previous correction (version "
                             f"{before.version}) {restored}", state="write_back_failed")

    async def rollback(self, version: int, who: str, why: str) -> Correction:
        async with self._offsets_lock:
            if self.active is not None:
                raise ConflictError(f"run {self.active.id} is {self.active.state.value}: no "
                                    "correction is written while a run measures",
                                    state=self.active.state.value)
            before = await self.read_correction()
            if version >= before.version:
                raise InvalidError(f"version: {version} is not an earlier version (the "
                                   f"controller holds version {before.version})",
                                   field="version")
            values = await self.store.correction(version)
            if values is None and version == 0:
                values = [0.0] * 6  # factory: zeros
            if values is None:
                raise NotFoundError(f"version: {version} is not a recorded version",
                                    field="version")
            after = await self._write_verified(before, values, kind="rollback", run_id=None,
                                               who=who, why=why, rollback_to=version)
            log.info("rolled back by %s to version %d's values as version %d", who, version,
                     after.version)
            return after

    async def restore(self, who: str, why: str) -> Correction:
        """Write the history's last good correction back (after the watch's alarm: a
        controller that lost its data): validated by the controller client, read back,
        saved on the controller, recorded as kind "restore"."""
        async with self._offsets_lock:
            if self.active is not None:
                raise ConflictError(f"run {self.active.id} is {self.active.state.value}: no "
                                    "correction is written while a run measures",
                                    state=self.active.state.value)
            good = await self.store.last_good_correction()
            if good is None:
                raise NotFoundError("no correction recorded yet: nothing to restore",
                                    state="no_history")
            before = await self.read_correction()
            values = [float(v) for v in good["values_deg"]]
            what = f"version {good['version']}'s values {values} (history record {good['id']})"
            if list(before.values_deg) == values:
                # nothing to write (a rewrite of the same values makes no version): the
                # controller holds them, under whatever version it counts now
                await self.watch.observe(before, written=True)
                await self.store.offset_write(
                    kind="restore", run_id=None, before_version=before.version,
                    before_deg=list(before.values_deg), after_version=before.version,
                    after_deg=list(before.values_deg), ok=True, who=who,
                    why=f"{why}; the controller already holds {what}")
                log.info("restore by %s: the controller already holds %s", who, what)
                return before
            after = await self._write_verified(before, values, kind="restore", run_id=None,
                                               who=who, why=f"{why}; {what}")
            log.warning("restored by %s: %s written back as version %d", who, what,
                        after.version)
            return after

    # ------------------------------------------------------------ links
    async def check_links(self, timeout_s: float = 2.0) -> bool:
        """The device links alive: the controller answers (always); when no run is
        using them, the pulser answers and the digitizer acknowledges a gate. During a
        run, its own traffic exercises them; the controller's status is asked anyway."""
        d = self.devices
        where, which = d.controller.where, "controller"
        checked: list[str] = []
        try:
            async with asyncio.timeout(timeout_s):
                st = await d.controller.get_status()
                checked.append(which)
                self.device_report["controller"] = {
                    "where": d.controller.where, "drives_powered": st.drives_powered,
                    "e_stopped": st.e_stopped, "in_error": st.in_error,
                    "error_code": st.error_code, "in_motion": st.in_motion,
                    "mode": {1: "manual", 2: "remote (auto)"}.get(st.mode, str(st.mode)),
                    "motion_possible": st.motion_possible}
                if not self._offsets_lock.locked():  # (a write reads back itself)
                    c = await d.controller.read_correction()
                    self.last_correction = c
                    await self.watch.observe(c)
                if self.last_correction is not None:
                    self.device_report["controller"]["correction_version"] = (
                        self.last_correction.version)
                async with self._idle_devices:
                    if self.active is None:
                        where, which = d.pulser.where, "pulser"
                        temp = await d.pulser.query("WT")
                        checked.append(which)
                        self.device_report["pulser"] = {"where": d.pulser.where,
                                                        "water_temperature_c": _number(temp)}
                        where, which = d.digitizer.where, "digitizer"
                        await d.digitizer.configure_gate(
                            GateConfig(20_000.0, 190_000.0, 10.0, 1))
                        checked.append(which)
                        self.device_report["digitizer"] = {"where": d.digitizer.where,
                                                           "gate": "acknowledged"}
            ok, problem = True, None
        except TimeoutError:
            ok, problem = False, f"{where}: no answer within {timeout_s:g} s"
        except (DeviceError, OSError) as exc:
            ok, problem = False, str(exc) or f"{where}: {type(exc).__name__}"
        for k in checked:  # a device not checked this time (a run uses it) keeps its word
            self.device_up[k] = True
        if not ok:
            self.device_up[which] = False
        if ok != self.links_ok:
            (log.info if ok else log.error)("device links %s%s", "alive" if ok else "DOWN",
                                            "" if ok else f": {problem}")
        self.links_ok, self.links_problem = ok, problem
        if ok:
            self.links_ok_at = time.time()
        self.links_checked_at = time.time()
        return ok
