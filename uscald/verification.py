"""Verification poses: the paper's experiment (section 5.2), as math.

20 points spread over a 200 x 200 mm plane 30 mm from the block's top face, the beam
pointing at the face. The arm is commanded to each point with the offsets it believes in
(none before calibration, the identified ones after); the deviation is where the
configured tool point really goes, less where it was sent. Tool errors do not enter:
the same configured tool is on both sides, so the figure is the arm's positioning error
from its zero alone, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.kinematics import Array, InverseKinematicsError, RobotModel, aim_wrist


@dataclass(frozen=True)
class VerificationPlan:
    targets_mm: Array  # (n, 3) tool-point targets, base frame
    joints_deg: Array  # (n, 6) nominal inverse kinematics of each target


def top_face(block: CalibrationBlock) -> int:
    return int(np.argmax(block.face_normals[:, 2]))


def verification_plan(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    reference_deg: Array,
    *,
    grid: tuple[int, int] = (4, 5),
    span_mm: float = 200.0,
    height_mm: float = 30.0,
) -> VerificationPlan:
    k = top_face(block)
    n = block.face_normals[k]
    t1, t2 = block.tangents(k)
    centre = block.face_point(k, block.size_mm / 2, block.size_mm / 2) + height_mm * n
    us = np.linspace(-span_mm / 2, span_mm / 2, grid[0])
    vs = np.linspace(-span_mm / 2, span_mm / 2, grid[1])
    targets = np.array([centre + u * t1 + v * t2 for u in us for v in vs])
    q0 = aim_wrist(robot, np.radians(reference_deg), mount.beam, -n, t1, t2)
    if q0 is None:
        raise InverseKinematicsError("verification: the reference pose cannot aim at the face")
    F0 = robot.flange(q0)
    R = F0[:3, :3]
    T = np.repeat(F0[None], len(targets), axis=0)
    T[:, :3, 3] = targets - R @ mount.face_mm
    q, ok = robot.inverse(T, np.repeat(q0[None], len(targets), axis=0))
    q_deg = np.degrees(q)
    if not ok.all() or not robot.within_limits(q_deg).all():
        raise InverseKinematicsError("verification: some points are out of reach")
    return VerificationPlan(targets, q_deg)


def commanded(robot: RobotModel, plan: VerificationPlan, offsets_deg: Array) -> Array:
    """Encoder commands that reach the targets if the offsets are right:
    true = reading + offset, so reading = nominal solution - offset. Refuses (raises
    JointLimitError) any command outside the travel ranges."""
    out: Array = plan.joints_deg - np.asarray(offsets_deg)
    robot.check_limits(out)
    return out
