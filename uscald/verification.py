"""Verification poses: the paper's experiment (section 5.2), as math.

20 points spread over a 200 x 200 mm plane 30 mm from the block's top face, the beam
pointing at the face. The arm is commanded to each point with the offsets it believes in
(none before calibration, the identified ones after); the deviation is where the
configured tool point really goes, less where it was sent. Tool errors do not enter:
the same configured tool is on both sides, so the figure is the arm's positioning error.

The paper's points are in the sample's frame, and so is what a UT cell needs: the
deviation against the block (`block_frame`) is the real tool point in the real block's
frame less the target in the block's frame as the calibration estimated it (the fitted
faces and levelling). Beside it, the base-frame deviation: it also carries what no
measurement of this kind sees (a base shift along z taken up by the top face's height,
the block's yaw in joint 1), which only an outside reference (a laser tracker) can
check.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.model import with_dh_deltas
from uscald.identification.observations import CalibrationResult
from uscald.kinematics import (
    CONTROLLER_CORRECTION_LIMIT_DEG,
    Array,
    InverseKinematicsError,
    RobotModel,
    aim_wrist,
    rotvec_to_matrix,
)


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
    # The beam is symmetric about its axis: where the reference's roll about the beam
    # takes a wrist joint out of its range over the plane, another roll may not. Rolls
    # whose poses keep a margin from the ranges (the correction limit: the poses are
    # commanded less the offsets) first, then any within the ranges.
    lo, hi = np.asarray(robot.joint_min_deg), np.asarray(robot.joint_max_deg)
    for margin in (CONTROLLER_CORRECTION_LIMIT_DEG, 0.0):
        for roll_deg in ROLLS_DEG:
            Rr = rotvec_to_matrix(np.radians(roll_deg) * n[None, :])[0]
            R = Rr @ F0[:3, :3]
            T = np.repeat(F0[None], len(targets), axis=0)
            T[:, :3, :3] = R
            T[:, :3, 3] = targets - R @ mount.face_mm
            q, ok = robot.inverse(T, np.repeat(q0[None], len(targets), axis=0))
            q_deg = np.degrees(q)
            if ok.all() and np.all((q_deg >= lo + margin) & (q_deg <= hi - margin)):
                return VerificationPlan(targets, q_deg)
    raise InverseKinematicsError("verification: some points are out of reach")


# Rolls of the tool about the beam tried for the verification poses, the reference first.
ROLLS_DEG = (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 180.0)


def commanded(robot: RobotModel, plan: VerificationPlan, offsets_deg: Array,
              result: CalibrationResult | None = None) -> Array:
    """Encoder commands that reach the targets if the offsets are right:
    true = reading + offset (+ the joints' sag where `result` estimated their
    compliance), so reading = nominal solution - offset - sag. Refuses (raises
    JointLimitError) any command outside the travel ranges."""
    out: Array = plan.joints_deg - np.asarray(offsets_deg)
    if result is not None:
        out = out - joint_sag_deg(robot, result, plan.joints_deg)
    robot.check_limits(out)
    return out


def joint_sag_deg(robot: RobotModel, result: CalibrationResult, q_deg: Array) -> Array:
    """Each joint's twist under gravity (deg) at true angles q (..., 6): c_j tau_j(q)
    (uscald.compliance), c_j as `result` has it (estimated, or fixed at the nominal where
    the fit could not estimate it; zero for the joints it has none of)."""
    q = np.asarray(q_deg, dtype=float)
    c = np.zeros(6)  # deg per kN m
    for p in result.parameters:
        if p.name.startswith("compliance_j"):
            c[int(p.name[len("compliance_j"):]) - 1] = p.value
    if robot.gravity is None or not np.any(c):
        return np.zeros_like(q)
    out: Array = c * robot.gravity.torques_nm(robot, np.radians(q)) * 1e-3
    return out


def estimated_block(block: CalibrationBlock, result: CalibrationResult) -> CalibrationBlock:
    """The block as the calibration estimated it: the fitted faces' offsets c_k (the
    planes n_k . x = c_k meet at the corner) and the fitted levelling; the configured
    block where a method fits none (the paper's, whose sample is placed as known)."""
    names = {p.name: p.value for p in result.parameters}
    if not all(f"face_{k}_offset" in names for k in range(3)):
        return block
    tilt = np.radians([names.get(f"block_tilt_{a}", 0.0) for a in "xyz"])
    est = CalibrationBlock(block.corner_mm, block.normals, block.size_mm, tilt)
    c = np.array([names[f"face_{k}_offset"] for k in range(3)])
    corner = np.linalg.solve(est.face_normals, c)
    return CalibrationBlock(corner, block.normals, block.size_mm, tilt)


def block_seen_with_tool(true_block: CalibrationBlock, true_mount: TransducerMount,
                         mount: TransducerMount) -> CalibrationBlock:
    """The real block as a fit with the configured tool sees it: the tool's error along
    the beam is one constant on every water path, which the faces' offsets take up
    (docs/method.md, section 6). Scoring against this leaves tool errors out of the
    block-frame deviation, as the configured tool on both sides leaves them out of the
    base-frame one."""
    along = float(true_mount.beam @ (true_mount.face_mm - mount.face_mm))
    N = true_block.face_normals
    corner = true_block.corner_mm + along * N.sum(axis=0)  # each c_k grows by `along`
    return CalibrationBlock(corner, true_block.normals, true_block.size_mm,
                            true_block.tilt_rad)


def calibrated_robot(robot: RobotModel, result: CalibrationResult) -> RobotModel:
    """The nominal model with the D-H deltas an extended identification estimated."""
    return with_dh_deltas(robot, {
        p.name: float(np.radians(p.value)) if p.unit == "deg" else p.value
        for p in result.parameters if p.name.startswith("dh_")})


def in_block_frame(block: CalibrationBlock, points_mm: Array) -> Array:
    """Base-frame points (n, 3) in the block's own frame (its corner, its axes)."""
    out: Array = (np.asarray(points_mm) - block.corner_mm) @ block.rotation
    return out


@dataclass(frozen=True)
class VerificationFigures:
    """Deviations (n, 3) at the verification points, mm: against the block and in the
    base frame, before (zero offsets, the configured block) and after calibration."""

    before_block_mm: Array
    after_block_mm: Array
    before_abs_mm: Array
    after_abs_mm: Array
    # the controller's own kinematics with the deployable offsets (uscald.deployment):
    # what the cell's programs get from its Cartesian moves (None: not scored)
    deployed_block_mm: Array | None = None
    deployed_abs_mm: Array | None = None

    @staticmethod
    def _max(d: Array) -> float:
        return float(np.max(np.linalg.norm(d, axis=1)))

    def as_dict(self) -> dict[str, object]:
        return {
            "points": len(self.after_block_mm),
            "before_max_mm": self._max(self.before_block_mm),
            "after_max_mm": self._max(self.after_block_mm),
            "before_mean_mm": [float(v) for v in self.before_block_mm.mean(axis=0)],
            "after_mean_mm": [float(v) for v in self.after_block_mm.mean(axis=0)],
            "before_max_abs_mm": self._max(self.before_abs_mm),
            "after_max_abs_mm": self._max(self.after_abs_mm),
            **({} if self.deployed_block_mm is None or self.deployed_abs_mm is None else {
                "deployed_after_max_mm": self._max(self.deployed_block_mm),
                "deployed_after_max_abs_mm": self._max(self.deployed_abs_mm)}),
            "frame": "block",
            "abs_note": "the base-frame deviation also carries what the block cannot show "
                        "(a base shift along z in the top face's height, the block's yaw "
                        "in joint 1): checking it needs an outside reference",
        }


def verify(robot: RobotModel, mount: TransducerMount, block: CalibrationBlock,
           result: CalibrationResult, reference_deg: Array,
           true_point: Callable[[Array, Array], Array], true_block: CalibrationBlock,
           *, use_model: bool = True,
           deployed_offsets_deg: Array | None = None) -> VerificationFigures:
    """The paper's 20 points before and after, against the block and in the base frame.

    `true_point(q_deg, point_flange_mm)` is where a flange point really goes at encoder
    readings q (the harness's truth), `true_block` the real block (as the configured
    tool sees it: block_seen_with_tool). Before: zero offsets, targets on the configured
    block; after: the identified offsets, targets on the block as estimated, the joints
    from the calibrated model's inverse kinematics when `use_model` and the fit estimated
    D-H deltas (a cell that sends the controller joints it computed; one whose controller
    computes them with its nominal model keeps the D-H part of the error).

    With `deployed_offsets_deg`, also the controller's own way: the nominal model's
    inverse kinematics, those offsets in the correction, no sag compensated (the
    controller knows none): the deployed figures."""
    figs = []
    after_robot = calibrated_robot(robot, result) if use_model else robot
    est = estimated_block(block, result)
    cases = [(robot, block, np.zeros(6), None),
             (after_robot, est, result.offsets_deg, result)]
    if deployed_offsets_deg is not None:
        cases.append((robot, est, np.asarray(deployed_offsets_deg), None))
    for arm, blk, offsets, res in cases:
        plan = verification_plan(arm, mount, blk, reference_deg)
        p = true_point(commanded(robot, plan, offsets, res), mount.face_mm)
        figs.append((in_block_frame(true_block, p) - in_block_frame(blk, plan.targets_mm),
                     p - plan.targets_mm))
    dep = figs[2] if len(figs) > 2 else (None, None)
    return VerificationFigures(figs[0][0], figs[1][0], figs[0][1], figs[1][1], dep[0], dep[1])
