"""The calibration procedure: teach, plan coarse, measure, identify, plan fine, measure,
identify.

Coarse then fine: before calibration the model is off by up to the offsets, so the
first poses are small perturbations of the taught ones (their hit points and water
paths are predictable even with 5 deg offsets); a first identification then makes the
model good enough to predict large perturbations, which carry most of the information.
A pose whose echo is not found is skipped and counted, never guessed.

The procedure talks to a `MeasurementSource`: the geometric twin here, the emulated or
real devices through the same calls later.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

from uscald.errors import NoEchoError
from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.exact import identify
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import CalibrationResult, Observation
from uscald.kinematics import Array, RobotModel
from uscald.planning import PlanSettings, plan_poses


class MeasurementSource(Protocol):
    def teach(self, q_guess_deg: Array, face: int) -> Array: ...

    def observe(self, q_cmd_deg: Array, face: int) -> Observation: ...


# Coarse: small moves around the taught poses, predictable before calibration.
COARSE = PlanSettings(
    n_poses=9, hit_shift_mm=25.0, water_path_change_mm=15.0, roll_deg=15.0, min_per_face=3
)
# Fine: most of the face and of the water-path range, up to 150 deg about the beam.
FINE = PlanSettings(n_poses=45, candidates_per_face=200, roll_deg=150.0, min_per_face=8)


@dataclass(frozen=True)
class ProcedureSettings:
    coarse: PlanSettings = COARSE
    fine: PlanSettings = FINE
    seed: int = 0


@dataclass
class ProcedureReport:
    result: CalibrationResult
    observations: list[Observation]
    coarse: CalibrationResult
    missed: int = 0
    planned: int = 0
    log_det: float = float("nan")
    o1_index: float = float("nan")
    notes: list[str] = field(default_factory=list)


Progress = Callable[[str], None]


def _measure(
    source: MeasurementSource, poses: list[tuple[Array, int]],
    miss_types: tuple[type[Exception], ...],
) -> tuple[list[Observation], int]:
    got: list[Observation] = []
    missed = 0
    for q, face in poses:
        try:
            got.append(source.observe(q, face))
        except miss_types:
            missed += 1
    return got, missed


def calibrate(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    teach_poses: list[tuple[Array, int]],
    source: MeasurementSource,
    *,
    options: IdentificationOptions | None = None,
    settings: ProcedureSettings | None = None,
    miss_types: tuple[type[Exception], ...] = (NoEchoError,),
    progress: Progress | None = None,
) -> ProcedureReport:
    options = options or IdentificationOptions()
    settings = settings or ProcedureSettings()
    say = progress or (lambda _m: None)

    say("teaching: finding the echo of each face")
    taught = [source.observe(source.teach(q, face), face) for q, face in teach_poses]

    coarse_plan = plan_poses(
        robot, mount, block, taught,
        replace(settings.coarse, seed=settings.seed), options,
    )
    say(f"coarse: measuring {len(coarse_plan.poses)} poses")
    got, missed = _measure(source, [(p.joints_deg, p.face) for p in coarse_plan.poses], miss_types)
    obs = taught + got
    coarse = identify(robot, mount, block, obs, options)

    fine_plan = plan_poses(
        robot, mount, block, taught,
        replace(settings.fine, seed=settings.seed + 1), options,
        measured=tuple(got), prior_offsets_deg=coarse.offsets_deg,
    )
    say(f"fine: measuring {len(fine_plan.poses)} poses")
    got2, missed2 = _measure(source, [(p.joints_deg, p.face) for p in fine_plan.poses], miss_types)
    obs = obs + got2
    say(f"identifying from {len(obs)} observations")
    result = identify(robot, mount, block, obs, options)
    report = ProcedureReport(
        result=result,
        observations=obs,
        coarse=coarse,
        missed=missed + missed2,
        planned=len(coarse_plan.poses) + len(fine_plan.poses),
        log_det=fine_plan.log_det,
        o1_index=fine_plan.o1_index,
    )
    if report.missed:
        report.notes.append(f"{report.missed} planned poses found no echo and were skipped")
    return report
