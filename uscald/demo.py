"""`uscald demo`: a whole calibration of the emulated cell through its wire protocols.

`--method exact` (the default) starts the emulated cell (uscald.sim.cell: controller on
TCP, pulser-receiver on a socket:// serial URL, digitizer on a python-can bus), opens
the three real device clients on those endpoints and runs uscald.calibration on them:
the emulators hold the hidden truth and the run reaches it only through the wire. Then,
as the harness that knows the truth, it scores the result: the offsets against the true
ones, each observation's real incidence, and the paper's verification (20 points on a
plane 30 mm above the block) before and after, as 3-D deviations of the real tool point.

`--method first-order` runs the paper's own protocol on the geometric twin: it needs
the flange's posture R60 at the calibration pose, which the paper's simulation read from
the vendor's software and which no single beam measures on a real cell.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from uscald.calibration import (
    CalibrationRun,
    DeviceEndpoints,
    ProgressSink,
    RunOptions,
    close_devices,
    open_devices,
    run_calibration,
)
from uscald.check import CheckRun, CheckSettings, run_check
from uscald.config import CellConfig, load_cell, load_robot
from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.check import reference_model
from uscald.identification.exact import beam_azimuth_rad
from uscald.identification.observations import JOINT_NAMES, CalibrationResult
from uscald.kinematics import Array, RobotModel
from uscald.search import EchoPeak
from uscald.sim.cell import EmulatedCell
from uscald.sim.layout import place_block
from uscald.sim.paper import run_paper_case
from uscald.sim.physics import DEFAULT_PHYSICS, physics_profile, stated_cell
from uscald.sim.twin import MOUNT_ERRORS, GeometricTwin, HiddenTruth, noise_profile
from uscald.sim.world import CellWorld
from uscald.verification import (
    block_seen_with_tool,
    calibrated_robot,
    commanded,
    estimated_block,
    verification_plan,
    verify,
)

METHODS = ("exact", "first-order")


@dataclass(frozen=True)
class DemoRequest:
    offsets_deg: tuple[float, ...] | None = None
    seed: int = 0
    noise: str = "realistic"
    method: str = "exact"
    cell: str = "demo_cell"
    robot: str | None = None
    reteach: bool = False  # the operator re-taught the poses on the real arm (jogging)
    # the truth's D-H errors (uscald.sim.twin.MODEL_ERRORS; None: the emulators' default)
    model_errors: str | None = None
    physics: str = DEFAULT_PHYSICS  # uscald.sim.physics.PHYSICS_PROFILES
    # after the calibration and its apply, the emulated arm's zero changes by this (deg
    # per joint: a collision's), then a zero check runs (uscald.check); None: no check
    then_check_deg: tuple[float, ...] | None = None
    fine_poses: int | None = None  # the fine round's poses (None: the cell's plan)
    # both squints' tolerance, stated in the cell config and drawn within by the truth,
    # whatever the physics profile (None: the profile's cell's)
    squint_tol_deg: float | None = None


# How close the emulated operator's jog gets to normal incidence and to the face's centre.
JOG_TILT_DEG = 0.5
JOG_POSITION_MM = 5.0


def run_demo(req: DemoRequest, progress: Callable[[str], None] | None = None,
             events: ProgressSink | None = None) -> dict[str, Any]:
    """The demo; `progress` takes lines of text, `events` the run's ProgressEvents."""
    say = progress or (lambda _m: None)
    if req.method not in METHODS:
        raise ValueError(f"method {req.method!r}: expected one of {', '.join(METHODS)}")
    # the cell as the profile states it (a clear error for an unknown one, before any work)
    cell = stated_cell(load_cell(req.cell), physics_profile(req.physics))
    if req.squint_tol_deg is not None:
        cell = cell.model_copy(update={"transducer": cell.transducer.model_copy(update={
            "squint_in_plane_tol_deg": req.squint_tol_deg,
            "squint_out_of_plane_tol_deg": req.squint_tol_deg})})
    robot = load_robot(req.robot or cell.robot)
    mount = cell.transducer.to_mount()
    block = cell.block.to_block()
    prof = noise_profile(req.noise)
    offsets = None if req.offsets_deg is None else np.array(req.offsets_deg, dtype=float)
    extra: dict[str, Any] = {}

    if req.method == "exact":
        t0 = time.perf_counter()
        dev = asyncio.run(_through_devices(req, cell, robot, offsets, events))
        truth, result, run = dev.truth, dev.run.result, dev.run
        twin = GeometricTwin(robot, truth, prof, req.seed)  # the truth's kinematics only
        observations = run.observations
        err_inc = _incidence_errors_deg(robot, truth, run.peaks, dev.world)
        ver = run.verification
        lost = [dev.world.lost_motion_at(p.joints_deg) for p in run.peaks]
        lost_bias = np.mean([v for v in lost if v is not None] or [np.zeros(6)], axis=0)
        extra.update(
            # the lost motion's mean share at the observations: the zero the run finds is
            # the arm's for its approach (docs/search.md, "Lost motion")
            lost_motion_bias_deg=_floats(lost_bias),
            offset_error_as_approached_deg=_floats(
                result.offsets_deg - truth.true_offsets_deg(robot) - lost_bias),
            planned_poses=len(run.peaks) + run.missed, missed_poses=run.missed,
            notes=run.notes, robot_time_s=dev.robot_time_s, robot_time=dev.robot_time,
            moves=dev.moves,
            pulses=dev.pulses, wall_time_s=time.perf_counter() - t0,
            search_precision_deg=float(np.median([p.precision_deg for p in run.peaks])),
            search_error_deg={"median": float(np.median(err_inc)),
                              "max": float(np.max(err_inc))},
            moves_per_observation={
                "median": float(np.median([p.moves for p in run.peaks])),
                "median_refine_only": float(np.median(
                    [float(p.moves) for p in run.peaks if not p.acquired] or [math.nan])),
                "max": int(max(p.moves for p in run.peaks))},
            acquisitions=sum(1 for p in run.peaks if p.acquired),
            budget=run.budget.as_dict(),
            **({} if dev.check is None else {"check": dev.check}),
            water_temperature_c=run.water_temperature_c,
            weights={"angle_sigma_deg": run.weights.angle_sigma_deg,
                     "distance_sigma_mm": run.weights.distance_sigma_mm},
            correction={"before_version": run.correction_before.version,
                        "written_version": None if run.correction_written is None
                        else run.correction_written.version,
                        "written_deg": None if run.correction_written is None
                        else list(run.correction_written.values_deg)},
            checks=[{"name": k.name, "value": k.value, "limit": k.limit, "passed": k.passed}
                    for k in run.checks],
            first_order=_first_order(run, truth, robot),
            # the offsets for the controller's own kinematics (written by default) beside
            # the identified ones, and what each leaves over the scan volume
            deployment=None if run.deployment is None else {
                **run.deployment.as_dict(), "correction": cell.correction},
            measured_verification=None if ver is None else {
                "measured": ver.measured,
                # through the devices (heights above the top face): the calibrated
                # model's joints compensated, and the controller's own kinematics with
                # the correction written (None: nothing written, predicted)
                "max_abs_height_error_mm": ver.max_abs_height_error_mm,
                "compensated_max_abs_height_error_mm": ver.max_abs_height_error_mm
                if ver.measured else None,
                "deployed_max_abs_height_error_mm": ver.nominal_max_abs_height_error_mm,
                "min_amplitude_ratio": float(np.min(ver.amplitude_ratio)),
                "passed": ver.passed},
        )
        searches = len(run.peaks)
    else:
        calib = np.array(cell.teach[-1].joints_deg)
        say("first-order: placing the block for the calibration posture and measuring")
        offsets_fo = offsets
        if offsets_fo is None:
            offsets_fo = np.random.default_rng(req.seed).uniform(-5.0, 5.0, 6)
        paper = run_paper_case(
            robot, mount, offsets_fo, prof, req.seed, pose_deg=calib,
            errors=MOUNT_ERRORS["realistic"], run_exact=False,
        )
        truth, twin, result = paper.truth, paper.twin, paper.first_order
        observations = []
        extra.update(calibration_pose_deg=calib.tolist())
        searches = twin.searches

    if req.method != "exact":  # the run through the devices reports its own verification
        say("verifying at 20 poses on a plane 30 mm above the top face")
    # Against the block: the cell's, or the one the paper's twin placed for its posture.
    ver_block, ver_ref = block, np.array(cell.verification_reference_deg)
    if req.method != "exact":
        ver_block, ver_ref = place_block(robot, mount, calib, offsets_deg=offsets_fo).block, calib
    # the real arm: the world's (its lost motion, sag and warm-up) after a run through
    # the devices, the twin's kinematics for the paper's protocol
    true_point = dev.world.true_point if req.method == "exact" else twin.true_point
    # the controller's own kinematics with the offsets the correction took: what the
    # cell's Cartesian programs get
    written = dev.run.correction_offsets_deg if req.method == "exact" else None
    # (the compensated targets and the correction drive the configured tool's beam:
    # joint 6's offset with the squint, CalibrationResult.for_beam)
    for_beam = result.for_beam()
    figures = verify(robot, mount, ver_block, for_beam, ver_ref, true_point,
                     block_seen_with_tool(truth.block, truth.mount, mount),
                     deployed_offsets_deg=written)
    ver_out = figures.as_dict()
    if result.beam is not None:
        extra["beam"] = _beam_scores(robot, mount, block, result, truth, true_point,
                                     np.array(cell.verification_reference_deg), written)
    if written is not None:
        # today's way beside it: the identified offsets written, the nominal kinematics
        today = verify(robot, mount, ver_block, for_beam, ver_ref, true_point,
                       block_seen_with_tool(truth.block, truth.mount, mount),
                       deployed_offsets_deg=for_beam.offsets_deg).as_dict()
        ver_out["identified_on_nominal_max_mm"] = today["deployed_after_max_mm"]
        # the truth's scores of what the run measured: compensated targets are the
        # calibrated model's joints (the model's own figure, by construction)
        ver_out["compensated_after_max_mm"] = ver_out["after_max_mm"]
    err = result.offsets_deg - truth.true_offsets_deg(robot)
    out: dict[str, Any] = {
        "true_offsets_deg": _floats(truth.true_offsets_deg(robot)),
        "estimated_offsets_deg": _floats(result.offsets_deg),
        "offset_sigma_deg": _floats(result.offset_sigma_deg),
        "offset_error_deg": _floats(err),
        "verification": ver_out,
        "method": req.method,
        "noise": req.noise,
        "physics": req.physics,
        "seed": req.seed,
        "n_observations": result.n_observations,
        "condition_number": result.condition_number,
        "correlations": [[a, b, round(r, 4)] for a, b, r in result.correlations],
        "parameters": [
            {"name": p.name, "value": p.value, "sigma": p.sigma, "unit": p.unit}
            for p in result.parameters
        ],
        "warnings": result.warnings,
        "echo_searches": searches,
    }
    out.update(extra)
    out["_observations"] = observations  # for --save-observations; not part of the JSON
    return out


def _beam_scores(robot: RobotModel, mount: TransducerMount, block: CalibrationBlock,
                 result: CalibrationResult, truth: HiddenTruth,
                 true_point: Callable[[Array, Array], Array], reference_deg: Array,
                 written: Array | None) -> dict[str, Any]:
    """The beam's direction and joint 6 against the truth: the estimate of each with its
    sigma and error; the beam's direction error (deg) at the verification points, the
    real beam against the one the run says it is (the calibrated model, joint 6 for the
    beam, BeamEstimate.tool_beam), compensated (the calibrated model's joints) and
    deployed (the controller's kinematics with the correction written)."""
    b = result.beam
    assert b is not None
    psi, chi = np.radians(truth.squint_deg)
    true_zero = float(truth.true_offsets_deg(robot)[5])
    true_beam = true_zero + float(np.degrees(beam_azimuth_rad(mount, psi, chi)))
    for_beam = result.for_beam()
    arm = calibrated_robot(robot, for_beam)
    est = estimated_block(block, for_beam)

    def errors(plan_arm: RobotModel, offsets: Array, res: CalibrationResult | None) -> float:
        plan = verification_plan(plan_arm, mount, est, reference_deg)
        q = commanded(robot, plan, offsets, res)
        # the real beam: two points of it, the real face and 100 mm along the real beam
        p0 = true_point(q, truth.mount.face_mm)
        real = true_point(q, truth.mount.face_mm + 100.0 * truth.mount.beam) - p0
        # where the model the joints were planned with (calibrated, or the controller's
        # nominal one) says the beam is at the plan's joints
        said = plan_arm.flange(np.radians(plan.joints_deg))[:, :3, :3] @ b.tool_beam
        cos = np.einsum("ij,ij->i", real / np.linalg.norm(real, axis=1)[:, None], said)
        return float(np.degrees(np.max(np.arccos(np.clip(cos, -1.0, 1.0)))))

    out: dict[str, Any] = {
        **b.as_dict(),
        "true_in_plane_deg": float(truth.squint_deg[0]),
        "true_out_of_plane_deg": float(truth.squint_deg[1]),
        "true_j6_zero_deg": true_zero, "true_j6_beam_deg": true_beam,
        "j6_zero_error_deg": b.j6_zero_deg - true_zero,
        "j6_beam_error_deg": b.j6_beam_deg - true_beam,
        "direction_error_compensated_deg": errors(arm, for_beam.offsets_deg, for_beam)}
    if written is not None:
        out["direction_error_deployed_deg"] = errors(robot, np.asarray(written), None)
    return out


@dataclass
class _DeviceRun:
    run: CalibrationRun
    truth: HiddenTruth
    moves: int
    pulses: int
    robot_time: dict[str, float]  # the stopwatch's reading, split (_stopwatch)
    world: CellWorld  # the emulated cell's truth, to score the run against
    check: dict[str, Any] | None = None  # the zero check after the run (--then-check)

    @property
    def robot_time_s(self) -> float:
        return self.robot_time["robot_time_s"]


async def _through_devices(req: DemoRequest, cell: CellConfig, robot: RobotModel,
                           offsets: Array | None,
                           events: ProgressSink | None) -> _DeviceRun:
    emu = EmulatedCell(robot, cell, req.seed, offsets_deg=offsets, noise=req.noise,
                       model=req.model_errors, physics=req.physics,
                       squint_tol_deg=req.squint_tol_deg)
    ends = await emu.start()
    wall0, clock0 = time.perf_counter(), emu.world.clock.now()
    if req.reteach:
        cell = _reteach(robot, cell, emu, req.seed)
    try:
        devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
        try:
            run = await run_calibration(robot, cell, devices,
                                        RunOptions.for_cell(cell, seed=req.seed,
                                                            fine_poses=req.fine_poses),
                                        progress=events)
            watch = _stopwatch(emu, time.perf_counter() - wall0, emu.world.clock.now() - clock0)
            truth, moves = emu.world.truth, emu.controller.moves
            assert emu.digitizer is not None
            pulses = emu.digitizer.pulses
            check = None
            if req.then_check_deg is not None:
                change = np.zeros(6)
                change[:len(req.then_check_deg)] = req.then_check_deg
                shift_zero(emu.world, change)
                checked, seconds = await check_emulated(
                    emu, robot, cell, devices, run, CheckSettings(seed=req.seed))
                check = check_figures(checked, seconds, change)
        finally:
            await close_devices(devices)
        return _DeviceRun(run, truth, moves, pulses, watch, emu.world, check)
    finally:
        await emu.close()


def shift_zero(world: CellWorld, change_deg: Array) -> None:
    """A collision: the emulated arm's zero changes by `change_deg` (true angle = reading
    + offset: the offsets a new calibration would find change by as much)."""
    t = world.truth
    world.truth = replace(t, offsets_deg=np.asarray(t.offsets_deg, dtype=float) + change_deg)


def shift_block(world: CellWorld, shift_mm: Array) -> None:
    """The block knocked: the emulated block's corner moves by `shift_mm` (base frame)."""
    t = world.truth
    world.truth = replace(t, block=replace(t.block, corner_mm=t.block.corner_mm + shift_mm))


async def check_emulated(emu: EmulatedCell, robot: RobotModel, cell: CellConfig,
                         devices: Any, run: CalibrationRun,
                         settings: CheckSettings) -> tuple[CheckRun, float]:
    """A zero check on the emulated cell against the calibration `run` (its own model
    and covariance), with the robot time a stopwatch beside the cell reads (_stopwatch)."""
    ref = reference_model(robot, cell.transducer.to_mount(), cell.block.to_block(),
                          run.observations, run.weights, run.result,
                          np.array(run.correction_before.values_deg), taught=len(cell.teach),
                          echo_amplitude_pct=run.peaks[0].amplitude_pct if run.peaks else None)
    assert emu.digitizer is not None
    wall0, clock0, compute0 = time.perf_counter(), emu.world.clock.now(), emu.digitizer.compute_s
    checked = await run_check(ref, cell, devices, settings)
    host = max(time.perf_counter() - wall0 - (emu.digitizer.compute_s - compute0), 0.0)
    return checked, emu.world.clock.now() - clock0 + host


def check_figures(checked: CheckRun, robot_time_s: float, change_deg: Array) -> dict[str, Any]:
    """The check as the demo's JSON says it: the verdict, the estimated change and its
    sigma per joint, the robot time, the poses; beside them the change made."""
    r = checked.result
    return {"verdict": r.verdict.value, "reason": r.reason,
            "changes_deg": dict(zip(JOINT_NAMES, _floats(r.changes_deg), strict=True)),
            "sigma_deg": dict(zip(JOINT_NAMES, _floats(r.sigma_deg), strict=True)),
            "moved_joints": list(r.moved_joints),
            "true_change_deg": dict(zip(JOINT_NAMES, _floats(change_deg), strict=True)),
            "robot_time_s": robot_time_s, "poses": checked.planned,
            "missed_poses": checked.missed, "statistic": r.statistic, "limit": r.limit,
            "degrees_of_freedom": r.dof}


def _stopwatch(emu: EmulatedCell, wall_s: float, device_s: float) -> dict[str, float]:
    """What a stopwatch beside the cell reads, split: the devices' own time on the
    emulated cell's clock (the controller's moves, the pulses at the pulse rate, the
    A-scans' transfers) and the host's: the run's wall time less what the emulators
    themselves computed, the time the arm waits while the daemon plans and fits (on
    this PC, as loaded as it is)."""
    assert emu.digitizer is not None
    motion = emu.controller.modelled_motion_s
    host = max(wall_s - emu.digitizer.compute_s, 0.0)
    return {"robot_time_s": device_s + host, "motion_s": motion,
            "pulses_and_transfers_s": device_s - motion, "host_s": host}


def _first_order(run: CalibrationRun, truth: HiddenTruth,
                 robot: RobotModel) -> dict[str, Any] | None:
    """The paper's one Taylor step on the run's own observations, scored beside the
    exact result (the JSON's `offset_error_deg`)."""
    if run.first_order_offsets_deg is None:
        return None
    err = run.first_order_offsets_deg - truth.true_offsets_deg(robot)
    return {"estimated_offsets_deg": _floats(run.first_order_offsets_deg),
            "offset_error_deg": _floats(err), "max_abs_error_deg": float(np.abs(err).max())}


def _reteach(robot: RobotModel, cell: CellConfig, emu: EmulatedCell, seed: int) -> CellConfig:
    """The operator's jog after the zero was lost: on the real arm, the beam brought to
    each face's centre at 60 mm (GeometricTwin.teach, which knows the truth as the
    operator's eyes on the A-scan do), stopped within JOG_TILT_DEG and JOG_POSITION_MM.
    The run is given only the joint readings, as it would be the operator's."""
    twin = GeometricTwin(robot, emu.world.truth, noise_profile("none"), seed)
    rng = np.random.default_rng([seed, 7])
    teach = []
    for t in cell.teach:
        q = twin.teach(np.array(t.joints_deg), t.face)
        q[3:] += rng.uniform(-1.0, 1.0, 3) * JOG_TILT_DEG / np.sqrt(3.0)
        q[:3] += rng.uniform(-1.0, 1.0, 3) * np.degrees(JOG_POSITION_MM / 800.0) / np.sqrt(3.0)
        teach.append(t.model_copy(update={"joints_deg": [float(v) for v in q]}))
    emu.world.arm.encoders_deg = np.array(teach[0].joints_deg)
    return cell.model_copy(update={"teach": teach})


def _incidence_errors_deg(robot: RobotModel, truth: HiddenTruth,
                          peaks: list[EchoPeak], world: CellWorld | None = None) -> Array:
    """The real angle between the beam and each face's normal at each observation: at
    the real joints (the world's, where it fired there: the arm's own errors included),
    else the reading plus the true zero."""
    rows = []
    for p in peaks:
        true = None if world is None else world.true_joints_at(p.joints_deg)
        rows.append(p.joints_deg + truth.offsets_deg if true is None else true)
    q = np.radians(np.array(rows))
    R = truth.kinematics(robot).flange(q)[:, :3, :3]
    u = R @ truth.mount.beam
    n = truth.block.face_normals[[p.face for p in peaks]]
    cos = np.clip(-np.einsum("ij,ij->i", u, n), -1.0, 1.0)
    out: Array = np.degrees(np.arccos(cos))
    return out


def _floats(a: Array) -> list[float]:
    return [float(v) for v in np.asarray(a)]
