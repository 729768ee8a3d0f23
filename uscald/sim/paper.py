"""The paper's simulation (section 5.1), on the geometric twin.

Calibration pose theta = (30.53, 31.15, 109.49, 0, 39.36, 30.54) deg as the controller
reads it (in the model's angles (30.53, 31.15, 19.49, 0, 50.64, 30.54)), the same offset on
all six joints, the block placed where the real arm sees its three faces from that
posture, no tool errors (the paper's simulation had none). Both methods run on the same
twin: the paper's first-order method with its own protocol, and the exact method with
the coarse-then-fine procedure from the same taught posture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uscald.geometry import TransducerMount
from uscald.identification.first_order import (
    PaperMeasurements,
    first_order_offsets,
    wrist_displacement,
)
from uscald.identification.observations import CalibrationResult
from uscald.kinematics import Array, RobotModel
from uscald.procedure import ProcedureReport, calibrate
from uscald.sim.layout import place_block
from uscald.sim.twin import (
    MOUNT_ERRORS,
    GeometricTwin,
    HiddenTruth,
    MountErrors,
    NoiseProfile,
)

# The paper's calibration pose, "read from" Staubli's SRS: the controller's convention
# (the flange points straight down there). The twin speaks the model's angles: the same
# pose through config/robots/staubli_tx90l.toml's [convention] (model = sign * reading +
# offset; tests/test_joint_convention.py checks the two agree). Read as model angles, J3
# would be 199 deg on the controller, beyond its 145.
PAPER_POSE_CONTROLLER_DEG = np.array([30.53, 31.15, 109.49, 0.0, 39.36, 30.54])
PAPER_POSE_DEG = np.array([30.53, 31.15, 19.49, 0.0, 50.64, 30.54])
PAPER_OFFSETS_DEG = (-5, -4, -3, -2, -1, 1, 2, 3, 4, 5)


@dataclass
class PaperRun:
    truth: HiddenTruth
    twin: GeometricTwin
    first_order: CalibrationResult
    exact: ProcedureReport | None
    tcp_deviation_before_mm: Array  # Table 3, "before": real minus nominal tool point
    tcp_deviation_first_order_mm: Array
    tcp_deviation_exact_mm: Array


def paper_measurements(
    twin: GeometricTwin, pose_deg: Array, wrists_deg: Array, step_deg: float
) -> PaperMeasurements:
    """The first-order protocol: water paths on the three faces at the calibration
    posture, after +step on joint 3, after +step on joint 2; R60 at the pose."""
    normals = twin.truth.block.normals

    def paths(arm_step: Array) -> Array:
        out = []
        for k in range(3):
            q = np.concatenate([pose_deg[:3] + arm_step, wrists_deg[k]])
            out.append(twin.observe(q, k).water_path_mm)
        return np.array(out)

    base = paths(np.zeros(3))
    j3 = paths(np.array([0.0, 0.0, step_deg]))
    j2 = paths(np.array([0.0, step_deg, 0.0]))
    return PaperMeasurements(
        calibration_pose_deg=pose_deg,
        step_deg=step_deg,
        wrist_displacement_j3_mm=wrist_displacement(normals, base, j3),
        wrist_displacement_j2_mm=wrist_displacement(normals, base, j2),
        posture=twin.read_posture(pose_deg),
    )


def run_paper_case(
    robot: RobotModel,
    mount: TransducerMount,
    offset_deg: float | Array,
    noise: NoiseProfile,
    seed: int,
    *,
    step_deg: float = 0.5,
    pose_deg: Array = PAPER_POSE_DEG,
    errors: MountErrors = MOUNT_ERRORS["none"],
    run_exact: bool = True,
) -> PaperRun:
    offsets = np.broadcast_to(np.asarray(offset_deg, dtype=float), (6,)).copy()
    placement = place_block(robot, mount, pose_deg, offsets_deg=offsets)
    rng = np.random.default_rng(seed)
    truth = HiddenTruth.draw(
        rng, placement.block, mount, offsets_deg=offsets, errors=errors,
        noise=noise,
    )
    twin = GeometricTwin(robot, truth, noise, seed)
    meas = paper_measurements(twin, pose_deg, placement.wrist_deg, step_deg)
    fo = first_order_offsets(robot, meas)
    teach = [(np.concatenate([pose_deg[:3], placement.wrist_deg[k]]), k) for k in range(3)]
    ex = calibrate(robot, mount, placement.block, teach, twin) if run_exact else None

    tool = mount.face_mm
    F = robot.flange(np.radians(pose_deg))
    nominal = F[:3, 3] + F[:3, :3] @ tool

    def dev(est: Array) -> Array:
        out: Array = twin.true_point(pose_deg - est, tool) - nominal
        return out

    return PaperRun(
        truth, twin, fo, ex, dev(np.zeros(6)), dev(fo.offsets_deg),
        dev(ex.result.offsets_deg) if ex else np.full(3, np.nan),
    )
