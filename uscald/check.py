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
    evaluate_check,
    prediction_zero,
    reference_model,
)
from uscald.identification.observations import Observation
from uscald.identification.sequential import Prediction, ProvisionalZero, predict_normal_incidence
from uscald.identification.weighting import identify_weighted
from uscald.kinematics import Array, JointLimitError, RobotModel
from uscald.offload import Offload, in_thread
from uscald.planning import PlanSettings, plan_poses
from uscald.search import Budget, EchoPeak, SearchSettings

MIN_POSES, MAX_POSES = 6, 9


@dataclass(frozen=True)
class CheckSettings:
    """A check: `poses` (6-9, the three taught ones included), its false-alarm rate,
    the fewest echoes it tests with, the sigma (deg, per joint) of the change the
    searches allow for, and the plan's seed."""

    poses: int = 8
    false_alarm_rate: float = 0.01
    min_echoes: int = 5
    change_sigma_deg: float = 0.5
    seed: int = 0
    search: SearchSettings = field(default_factory=SearchSettings)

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
                                correction_deg: Array) -> ReferenceModel:
    """The reference of a check from a calibration's stored observations (the first
    three its taught poses): the calibration's own identification run again on them
    (identify_weighted with the cell's options: the same result, its sigmas and its
    covariance, deterministically)."""
    from uscald.calibration import identification_options

    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    result, weights = identify_weighted(robot, mount, block, observations,
                                        identification_options(cell))
    return reference_model(robot, mount, block, observations, weights, result, correction_deg,
                           taught=len(cell.teach))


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
    observations so far, and where it predicts normal incidence (one offloaded call)."""
    z = prediction_zero(ref, correction_now_deg, change_sigma_deg, observations)[1]
    return z, predict_normal_incidence(arm, ref.mount, ref.block, z, q_deg, face)


def plan_check(arm: RobotModel, ref: ReferenceModel, correction_now_deg: Array,
               settings: CheckSettings) -> list[tuple[Array, int, bool]]:
    """(reading, face, taught) of every pose of a check, the calibration's taught poses
    first (their readings moved by the correction's change since), then the planner's:
    Ds-optimal on `arm` (the calibrated one) at the last model's zero, the offsets'
    information with the faces, the squint and the sound speed as nuisance (what tells
    the joints from the block), within the joint limits less the planner's margin."""
    shift = ref.shift_deg(correction_now_deg)
    taught = [Observation(o.joints_deg + shift, o.face, o.water_path_mm) for o in ref.taught]
    opts = replace(ref.options, dh_parameters=(), estimate_compliance=(),
                   estimate_block_tilt=(), extended=False)
    plan = plan_poses(arm, ref.mount, ref.block, taught,
                      replace(CHECK_PLAN, n_poses=settings.poses - len(taught),
                              seed=settings.seed),
                      opts, prior_offsets_deg=ref.offsets_now_deg(correction_now_deg))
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
        run.phase = Phase.CHECK
        run.progress("planning the check's poses")
        poses = await offload(plan_check, run.robot, ref, run.correction_now, settings)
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

