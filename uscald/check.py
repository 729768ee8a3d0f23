"""The zero check through the devices: has the arm's zero moved since its last
calibration? A verdict in a handful of poses, and never a write.

The check is given the last calibration (identification.check.ReferenceModel: its
fitted model, covariance and taught observations), the cell's configuration and the
three device clients. The steps:

- **pre-flight**: the calibration's own (uscald.calibration): every device answers, the
  robot is powered, in remote mode and free to move, the water within range, the pulser
  set; the controller's correction is read (the check's readings are in its frame).
- **plan**: the calibration's three taught poses and `poses - 3` more, chosen by the
  calibration's planner (uscald.planning, Ds-optimal: the offsets' information with the
  faces, squint and sound speed as nuisance, which is what tells a change of the joints'
  zero from a shift of the block) on the calibrated arm at the last model's zero, within
  the joint limits less the planner's margin.
- **measure**: each pose with the calibration's echo-peak search (uscald.search), aimed
  by the last model, its covariance widened by what a collision may have done and
  updated by the check's observations so far; a pose without an echo is skipped and
  counted.
- **verdict**: identification.check.evaluate_check: unchanged, moved (the joints, their
  change and sigma) or inconclusive (why).

Nothing is written to the controller: a check that finds the zero moved recommends a
calibration (the daemon may start one, `[check] on_moved`). Any failure and
cancellation stop the arm and leave it settled, as a calibration's do.
"""

from __future__ import annotations

import asyncio
import functools
from dataclasses import dataclass, field, replace

import numpy as np

from uscald.calibration import (
    CalibrationFailedError,
    CellDevices,
    Phase,
    ProgressSink,
    RunOptions,
    Sink,
    _leave_stopped,
    _Run,
)
from uscald.config import CellConfig
from uscald.devices.controller import Correction
from uscald.errors import DeviceError, NoEchoError
from uscald.identification.check import (
    CheckResult,
    ReferenceModel,
    aim_parameters,
    evaluate_check,
    normal_incidence_residuals,
    prediction_zero,
    reference_model,
)
from uscald.identification.observations import Observation
from uscald.identification.sequential import Prediction, ProvisionalZero, predict_normal_incidence
from uscald.identification.weighting import identify_weighted
from uscald.kinematics import Array, JointLimitError, RobotModel
from uscald.motion_time import move_duration_s
from uscald.offload import Offload, in_thread
from uscald.planning import PlanSettings, plan_poses
from uscald.search import Budget, EchoPeak, SearchSettings, tilt_targets

MIN_POSES, MAX_POSES = 6, 9


@dataclass(frozen=True)
class CheckSettings:
    """A check: `poses` (6-9, the three taught ones included), its false-alarm rate,
    the fewest echoes it tests with, the sigma (deg, per joint) of the change the
    searches allow for, and the plan's seed."""

    poses: int = 7
    false_alarm_rate: float = 0.01
    min_echoes: int = 5
    change_sigma_deg: float = 0.5
    seed: int = 0
    # the calibration's search, its travel an approach and no approach made twice
    # (SearchSettings.reuse_approach): the same measurement in fewer moves
    search: SearchSettings = field(default_factory=lambda: SearchSettings(reuse_approach=True))

    def __post_init__(self) -> None:
        if not MIN_POSES <= self.poses <= MAX_POSES:
            raise ValueError(f"check poses {self.poses}: must be within {MIN_POSES}..{MAX_POSES}")
        if not 0.0 < self.false_alarm_rate < 0.5:
            raise ValueError(f"check false_alarm_rate {self.false_alarm_rate}: must be within "
                             "(0, 0.5)")
        if not 3 <= self.min_echoes <= self.poses:
            raise ValueError(f"check min_echoes {self.min_echoes}: must be within 3..poses "
                             f"({self.poses})")
        if not self.change_sigma_deg > 0:
            raise ValueError(f"check change_sigma_deg {self.change_sigma_deg}: must be positive")


# The plan's candidates: the fine round's spread, fewer of them (a check plans in a
# second), each face at least once beyond its taught pose.
CHECK_PLAN = PlanSettings(n_poses=5, candidates_per_face=120, roll_deg=150.0, min_per_face=2)


@dataclass
class CheckRun:
    result: CheckResult
    peaks: list[EchoPeak]
    budget: Budget
    correction: Correction  # the controller's, read at the start (and never written)
    water_temperature_c: float
    planned: int
    missed: int
    notes: list[str] = field(default_factory=list)

    @property
    def observations(self) -> list[Observation]:
        return [p.observation() for p in self.peaks]

    @property
    def robot_time_s(self) -> float:
        return self.budget.robot_time_s

    def summary(self) -> dict[str, object]:
        """As stored (checks.result) and served."""
        out = self.result.as_dict()
        out.update(poses=self.planned, missed_poses=self.missed,
                   robot_time_s=self.robot_time_s, budget=self.budget.as_dict(),
                   water_temperature_c=self.water_temperature_c,
                   correction={"version": self.correction.version,
                               "values_deg": list(self.correction.values_deg)},
                   notes=list(self.notes))
        return out


def reference_from_observations(robot: RobotModel, cell: CellConfig,
                                observations: list[Observation],
                                correction_deg: Array,
                                echo_amplitude_pct: float | None = None) -> ReferenceModel:
    """The reference of a check from a calibration's stored observations (the first
    three its taught poses): the calibration's own identification run again on them
    (identify_weighted with the cell's options: the same result, its sigmas and its
    covariance, deterministically). `echo_amplitude_pct`: its first observation's (the
    run's normal-incidence echo)."""
    from uscald.calibration import identification_options

    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    result, weights = identify_weighted(robot, mount, block, observations,
                                        identification_options(cell))
    return reference_model(robot, mount, block, observations, weights, result, correction_deg,
                           taught=len(cell.teach), echo_amplitude_pct=echo_amplitude_pct)


class _CheckRun(_Run):
    """The calibration's run machinery (pre-flight, the search, the arm left stopped)
    aimed by the last model instead of a provisional zero from nothing."""

    def __init__(self, ref: ReferenceModel, cell: CellConfig, devices: CellDevices,
                 settings: CheckSettings, sink: Sink | None, progress: ProgressSink | None,
                 offload: Offload) -> None:
        opt = RunOptions.for_cell(cell, dry_run=True, seed=settings.seed, search=settings.search)
        arm, _ = prediction_zero(ref, ref.correction_deg, settings.change_sigma_deg)
        super().__init__(arm, cell, devices, opt, sink, progress, offload)
        self.ref = ref
        self.check = settings
        self.total = settings.poses
        self.profile_first = False  # the beam was measured by the calibration
        self.correction_now: Array = ref.correction_deg

    async def zero(self) -> ProvisionalZero:
        return (await self.offload(prediction_zero, self.ref, self.correction_now,
                                   self.check.change_sigma_deg, tuple(self.observations())))[1]

    async def aim(self, q_deg: Array, face: int) -> tuple[ProvisionalZero, Prediction | None]:
        return await self.offload(_aimed, self.ref, self.robot, self.correction_now,
                                  self.check.change_sigma_deg, tuple(self.observations()),
                                  q_deg, face)


def _aimed(ref: ReferenceModel, arm: RobotModel, correction_now_deg: Array,
           change_sigma_deg: float, observations: tuple[Observation, ...], q_deg: Array,
           face: int) -> tuple[ProvisionalZero, Prediction | None]:
    """The check's aim (`_CheckRun.aim`): the last model's zero updated by the check's
    observations so far, and where it predicts normal incidence (one offloaded call):
    the provisional prediction, then moved to where the full model puts it."""
    z = prediction_zero(ref, correction_now_deg, change_sigma_deg, observations)[1]
    pred = predict_normal_incidence(arm, ref.mount, ref.block, z, q_deg, face)
    return z, None if pred is None else on_normal(ref, arm, z, pred, face)


# on_normal: the finite-difference tilt (deg) for the residuals' slope, and the largest
# tilt (deg) it moves a prediction by (further, the provisional prediction is kept: the
# two models cannot disagree by that much, so something else is wrong)
AIM_STEP_DEG = 0.05
AIM_MAX_TILT_DEG = 0.5


def on_normal(ref: ReferenceModel, arm: RobotModel, zero: ProvisionalZero, pred: Prediction,
              face: int, iterations: int = 3) -> Prediction:
    """`pred` (predict_normal_incidence's: the nominal geometry, the offsets, the faces,
    the squint in plane and the sound speed) moved by the tilt, about the face centre
    and the search's axes, at which the last model in full (aim_parameters: the
    compliance, the levelling and the rest it leaves out, a few hundredths of a degree
    on a realistic arm) puts the beam normal to the face, with the water path it predicts
    there. A start that good lets the search's refinement end after one round."""
    x = aim_parameters(ref, zero)
    s = float(x[ref.names.index("sound_speed_scale")]) if "sound_speed_scale" in ref.names \
        else 1.0
    zero_deg = zero.offsets_deg
    h = AIM_STEP_DEG
    q, ok = tilt_targets(arm, ref.block, pred, zero_deg, np.array([[0.0, 0.0], [h, 0.0],
                                                                  [0.0, h]]))
    if not ok.all():
        return pred
    r = normal_incidence_residuals(ref, x, q, face)
    G = (r[1:, :2] - r[0, :2]).T / h  # d(tangential components)/d(tilt deg)
    if abs(np.linalg.det(G)) < 1e-12:
        return pred
    t, qt, rt = np.zeros(2), q[:1], r[0]
    for _ in range(iterations):
        t = t - np.linalg.solve(G, rt[:2])
        if float(np.hypot(*t)) > AIM_MAX_TILT_DEG:
            return pred
        qt, ok = tilt_targets(arm, ref.block, pred, zero_deg, t[None])
        if not ok[0]:
            return pred
        rt = normal_incidence_residuals(ref, x, qt, face)[0]
        if float(np.max(np.abs(rt[:2]))) < 1e-7:  # rad
            break
    F = arm.flange(np.radians(qt[0] + zero_deg))
    beam = ref.mount.squinted_beam(zero.squint_in_plane_rad,
                                     zero.value("squint_out_of_plane"))
    return replace(pred, joints_deg=qt[0], water_path_mm=float(rt[2]) / s,
                   beam=F[:3, :3] @ beam, face_point_mm=F[:3, 3] + F[:3, :3] @ ref.mount.face_mm)


def travel_order(poses: list[tuple[Array, int, bool]], start_deg: Array | None,
                 robot: RobotModel, speed_pct: float) -> list[tuple[Array, int, bool]]:
    """`poses` in the order that takes the least travel from `start_deg` (the arm's
    reading; the planned order where unknown), each leg timed by the motion model
    (uscald.motion_time); an exact search over the orders (Held-Karp: 9 poses, 2^9 x 81
    steps). The order changes nothing a pose measures: every search is aimed by the
    model and approaches its points from one side wherever it comes from."""
    n = len(poses)
    if start_deg is None or n < 3:
        return poses
    vmax = np.array(robot.speed_max_deg_s)
    pts = [np.asarray(start_deg, dtype=float)] + [np.asarray(q, dtype=float) for q, _, _ in poses]
    T = np.array([[move_duration_s(b - a, vmax, speed_pct) for b in pts[1:]] for a in pts])
    # best[mask][j]: the least time visiting the poses in mask, ending at j
    best = np.full((1 << n, n), np.inf)
    prev = np.full((1 << n, n), -1, dtype=int)
    for j in range(n):
        best[1 << j, j] = T[0, j]
    for mask in range(1, 1 << n):
        for j in range(n):
            if not mask >> j & 1 or not np.isfinite(best[mask, j]):
                continue
            for k in range(n):
                if mask >> k & 1:
                    continue
                m2 = mask | 1 << k
                t = best[mask, j] + T[j + 1, k]
                if t < best[m2, k]:
                    best[m2, k], prev[m2, k] = t, j
    full = (1 << n) - 1
    j = int(np.argmin(best[full]))
    order = []
    mask = full
    while j >= 0:
        order.append(j)
        mask, j = mask & ~(1 << j), int(prev[mask, j])
    return [poses[i] for i in reversed(order)]


def plan_check(arm: RobotModel, ref: ReferenceModel, correction_now_deg: Array,
               settings: CheckSettings) -> list[tuple[Array, int, bool]]:
    """(reading, face, taught) of every pose of a check, the calibration's taught poses
    first (their readings moved by the correction's change since), then the planner's:
    Ds-optimal on `arm` (the calibrated one) at the last model's zero, the offsets'
    information with the faces, the squint and the sound speed as nuisance (what tells
    the joints from the block), within the joint limits less the planner's margin."""
    shift = ref.shift_deg(correction_now_deg)
    taught = [Observation(o.joints_deg + shift, o.face, o.water_path_mm) for o in ref.taught]
    measured = tuple(Observation(o.joints_deg + shift, o.face, o.water_path_mm)
                     for o in ref.measured)
    opts = replace(ref.options, dh_parameters=(), estimate_compliance=(),
                   estimate_block_tilt=(), extended=False, estimate_lost_motion=())
    plan = plan_poses(arm, ref.mount, ref.block, taught,
                      replace(CHECK_PLAN, n_poses=settings.poses - len(taught),
                              seed=settings.seed),
                      opts, prior_offsets_deg=ref.offsets_now_deg(correction_now_deg),
                      candidates=measured)
    return ([(o.joints_deg, o.face, True) for o in taught]
            + [(p.joints_deg, p.face, False) for p in plan.poses])


async def run_check(
    ref: ReferenceModel,
    cell: CellConfig,
    devices: CellDevices,
    settings: CheckSettings | None = None,
    *,
    sink: Sink | None = None,
    progress: ProgressSink | None = None,
    offload: Offload = in_thread,
) -> CheckRun:
    """A zero check through the devices. Raises CalibrationFailedError (with the phase
    and the reason) when the devices fail, after stopping the arm; re-raises
    cancellation after stopping the arm. Never writes a correction."""
    settings = settings or CheckSettings()
    run = _CheckRun(ref, cell, devices, settings, sink, progress, offload)
    try:
        temp, now = await run.preflight()
        run.correction_now = np.array(now.values_deg)
        assert run.search is not None
        # the calibration's normal-incidence echo: what a weak echo (a climb, a side lobe)
        # is judged against from the first pose on, as at a calibration's later poses
        run.search.reference_amplitude_pct = ref.echo_amplitude_pct
        run.phase = Phase.CHECK
        run.progress("planning the check's poses")
        poses = await offload(plan_check, run.robot, ref, run.correction_now, settings)
        poses = await offload(travel_order, poses, devices.controller.joints_deg, run.robot,
                              run.opt.search.speed_pct)
        for i, (q, face, taught) in enumerate(poses):
            run.progress(f"pose {i + 1} of {len(poses)}")
            await run.measure(q, face, required=False, taught=taught)
        run.progress("testing the observations against the last calibration", 1.0)
        result = await offload(functools.partial(
            evaluate_check, ref, run.observations(), run.correction_now,
            false_alarm_rate=settings.false_alarm_rate, min_observations=settings.min_echoes,
            planned=len(poses)))
    except asyncio.CancelledError:
        await _leave_stopped(devices.controller)
        raise
    except CalibrationFailedError:
        await _leave_stopped(devices.controller)
        raise
    except (DeviceError, NoEchoError, JointLimitError) as exc:
        await _leave_stopped(devices.controller)
        raise CalibrationFailedError(run.phase, f"{exc}") from None
    assert run.search is not None
    if run.missed:
        run.notes.append(f"{run.missed} of {len(poses)} poses found no echo and were skipped")
    return CheckRun(result, run.peaks, run.search.budget, now, temp, len(poses), run.missed,
                    run.notes)

