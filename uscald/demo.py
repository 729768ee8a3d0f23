"""`uscald demo`: a whole calibration on the emulated cell, then the paper's verification.

Until the emulated devices exist (issue 3), the procedure measures on the geometric
twin directly. The output keys are kept when the demo moves onto the devices.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from uscald.config import load_cell, load_robot
from uscald.geometry import TransducerMount
from uscald.identification.observations import CalibrationResult
from uscald.kinematics import Array
from uscald.procedure import calibrate
from uscald.sim.paper import run_paper_case
from uscald.sim.twin import MOUNT_ERRORS, GeometricTwin, HiddenTruth, noise_profile
from uscald.verification import commanded, verification_plan

METHODS = ("exact", "first-order")


@dataclass(frozen=True)
class DemoRequest:
    offsets_deg: tuple[float, ...] | None = None
    seed: int = 0
    noise: str = "realistic"
    method: str = "exact"
    cell: str = "demo_cell"
    robot: str | None = None


def run_demo(req: DemoRequest, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    say = progress or (lambda _m: None)
    if req.method not in METHODS:
        raise ValueError(f"method {req.method!r}: expected one of {', '.join(METHODS)}")
    cell = load_cell(req.cell)
    robot = load_robot(req.robot or cell.robot)
    mount = cell.transducer.to_mount()
    block = cell.block.to_block()
    prof = noise_profile(req.noise)
    offsets = None if req.offsets_deg is None else np.array(req.offsets_deg, dtype=float)
    extra: dict[str, Any] = {}

    if req.method == "exact":
        rng = np.random.default_rng(req.seed)
        truth = HiddenTruth.draw(
            rng, block, mount, offsets_deg=offsets, errors=MOUNT_ERRORS["realistic"],
            noise=prof, water_temperature_c=cell.water_temperature_c,
        )
        twin = GeometricTwin(robot, truth, prof, req.seed)
        teach = [(np.array(t.joints_deg), t.face) for t in cell.teach]
        report = calibrate(robot, mount, block, teach, twin, progress=say)
        result: CalibrationResult = report.result
        observations = report.observations
        extra.update(
            planned_poses=report.planned, missed_poses=report.missed,
            plan_log_det=report.log_det, plan_o1_index=report.o1_index, notes=report.notes,
        )
    else:
        calib = np.array(cell.teach[-1].joints_deg)
        say("first-order: placing the block for the calibration posture and measuring")
        offsets_fo = offsets
        if offsets_fo is None:
            offsets_fo = np.random.default_rng(req.seed).uniform(-5.0, 5.0, 6)
        run = run_paper_case(
            robot, mount, offsets_fo, prof, req.seed, pose_deg=calib,
            errors=MOUNT_ERRORS["realistic"], run_exact=False,
        )
        truth, twin, result = run.truth, run.twin, run.first_order
        observations = []
        extra.update(calibration_pose_deg=calib.tolist())

    say("verifying at 20 poses on a plane 30 mm above the top face")
    plan = verification_plan(robot, mount, block, np.array(cell.verification_reference_deg))
    before = _deviation(twin, plan.targets_mm, commanded(robot, plan, np.zeros(6)), mount)
    after = _deviation(twin, plan.targets_mm, commanded(robot, plan, result.offsets_deg), mount)
    err = result.offsets_deg - truth.offsets_deg
    out: dict[str, Any] = {
        "true_offsets_deg": _floats(truth.offsets_deg),
        "estimated_offsets_deg": _floats(result.offsets_deg),
        "offset_sigma_deg": _floats(result.offset_sigma_deg),
        "offset_error_deg": _floats(err),
        "verification": {
            "points": len(plan.targets_mm),
            "before_max_mm": float(np.max(np.linalg.norm(before, axis=1))),
            "after_max_mm": float(np.max(np.linalg.norm(after, axis=1))),
            "before_mean_mm": _floats(before.mean(axis=0)),
            "after_mean_mm": _floats(after.mean(axis=0)),
        },
        "method": req.method,
        "noise": req.noise,
        "seed": req.seed,
        "n_observations": result.n_observations,
        "condition_number": result.condition_number,
        "correlations": [[a, b, round(r, 4)] for a, b, r in result.correlations],
        "parameters": [
            {"name": p.name, "value": p.value, "sigma": p.sigma, "unit": p.unit}
            for p in result.parameters
        ],
        "warnings": result.warnings,
        "echo_searches": twin.searches,
    }
    out.update(extra)
    out["_observations"] = observations  # for --save-observations; not part of the JSON
    return out


def _deviation(twin: GeometricTwin, targets: Array, q_cmd: Array, mount: TransducerMount) -> Array:
    """Where the configured tool point really goes, less where it was sent."""
    out: Array = twin.true_point(q_cmd, mount.face_mm) - targets
    return out


def _floats(a: Array) -> list[float]:
    return [float(v) for v in np.asarray(a)]
