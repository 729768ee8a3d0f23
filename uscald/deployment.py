"""Deployable offsets: the joint correction that makes the controller's own kinematics
reach the cell's scan volume best (docs/deployment.md).

Pure math: numpy only, no I/O, no asyncio. Angles are degrees at this module's edges.

The calibrated model is the nominal D-H table with the deltas an extended fit
estimated, the identified offsets o and the joints' sag (true link angle = corrected
reading + o + sag). The controller holds only a joint correction and computes every
Cartesian move with its nominal table: commanded q (what it believes the true angles
are), the arm goes to FK_cal(q + o - d + sag) for a written offset d, where the
controller believes it at FK_nom(q). With no D-H deltas and no sag d = o is exact; with
them, no d makes the two agree everywhere, and the d that makes them agree best where
the cell works is not o. `deployable_offsets` is that d: a Gauss-Newton least squares
of the tool point's position (and, weighted by a lever, the tool's orientation) over
poses sampled in the scan volume (`sample_scan_poses`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uscald.geometry import TransducerMount
from uscald.identification.observations import CalibrationResult
from uscald.kinematics import (
    Array,
    RobotModel,
    aim_wrist,
    matrix_to_rotvec,
    rotvec_to_matrix,
    unit,
)
from uscald.verification import calibrated_robot, joint_sag_deg

# Fewer poses inside the volume than this: the fit would describe a few poses, not the
# volume (a box out of reach, a cone the wrist cannot turn through).
MIN_SCAN_POSES = 24


class ScanVolumeError(ValueError):
    """The scan volume gives too few reachable poses; the message says which part."""


@dataclass(frozen=True)
class ScanVolume:
    """Where the cell scans, in the base frame: a box the tool point (the transducer's
    face centre) moves in, the beam within `cone_half_angle_deg` of `beam_direction`,
    the tool rolled about the beam within +-`roll_deg` of the reference pose's roll.
    `reference_deg` (model angles) seeds the inverse kinematics: the arm's configuration
    (shoulder, elbow, wrist) the cell scans in. `samples` poses are drawn from `seed`.
    `orientation_lever_mm` weighs the tool's orientation error in the fit as the spot
    it moves on the part at that water path (0: the position alone)."""

    box_min_mm: tuple[float, float, float]
    box_max_mm: tuple[float, float, float]
    beam_direction: tuple[float, float, float]
    cone_half_angle_deg: float
    roll_deg: float
    samples: int
    reference_deg: tuple[float, ...]
    orientation_lever_mm: float = 60.0
    seed: int = 0


@dataclass(frozen=True)
class Residual:
    """The controller's nominal kinematics against the calibrated model over the scan
    poses: the tool point's position (mm) and orientation (deg) errors."""

    max_mm: float
    rms_mm: float
    max_deg: float
    rms_deg: float

    def as_dict(self) -> dict[str, float]:
        return {"max_mm": self.max_mm, "rms_mm": self.rms_mm,
                "orientation_max_deg": self.max_deg, "orientation_rms_deg": self.rms_deg}


@dataclass(frozen=True)
class Deployment:
    """The offsets to write (model angles, relative to the correction measured on, as
    the identified ones are) and what each choice leaves over the scan volume."""

    offsets_deg: Array
    identified_offsets_deg: Array
    residual: Residual  # with the deployable offsets
    identified_residual: Residual  # with the identified offsets written instead
    poses: int

    def as_dict(self) -> dict[str, object]:
        return {"offsets_deg": [float(v) for v in self.offsets_deg],
                "identified_offsets_deg": [float(v) for v in self.identified_offsets_deg],
                "residual": self.residual.as_dict(),
                "identified_residual": self.identified_residual.as_dict(),
                "poses": self.poses}


def sample_scan_poses(robot: RobotModel, mount: TransducerMount, volume: ScanVolume) -> Array:
    """Joint angles (n, 6) in model degrees, the nominal model's inverse kinematics of
    poses drawn uniformly in the volume (the tool point in the box, the beam in the cone,
    the roll in its range), next to the reference pose and within the travel ranges.
    Raises ScanVolumeError if fewer than MIN_SCAN_POSES are reachable."""
    rng = np.random.default_rng(volume.seed)
    lo, hi = np.asarray(volume.box_min_mm, float), np.asarray(volume.box_max_mm, float)
    axis = unit(np.asarray(volume.beam_direction, float))
    t1 = unit(np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0]))
    t2 = np.cross(axis, t1)
    q0 = aim_wrist(robot, np.radians(volume.reference_deg), mount.beam, axis, t1, t2)
    if q0 is None:
        raise ScanVolumeError(f"scan_volume: the reference pose {list(volume.reference_deg)} "
                              f"cannot aim the beam along beam_direction {list(axis)}")
    R0 = robot.flange(q0)[:3, :3]
    n = 3 * volume.samples  # drawn with room for the ones out of reach
    points = lo + rng.uniform(0.0, 1.0, (n, 3)) * (hi - lo)
    # directions uniform over the cone's solid angle, then a roll about the beam
    cos_max = np.cos(np.radians(volume.cone_half_angle_deg))
    c = 1.0 - rng.uniform(0.0, 1.0, n) * (1.0 - cos_max)
    az = rng.uniform(0.0, 2.0 * np.pi, n)
    tilt_axis = np.cos(az)[:, None] * t1 + np.sin(az)[:, None] * t2  # normal to `axis`
    tilt = rotvec_to_matrix(np.arccos(c)[:, None] * np.cross(axis, tilt_axis))
    beams = np.einsum("nij,j->ni", tilt, axis)
    roll = rotvec_to_matrix(np.radians(rng.uniform(-1.0, 1.0, n) * volume.roll_deg)[:, None]
                            * beams)
    R = roll @ tilt @ R0
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, :3] = R
    T[:, :3, 3] = points - R @ mount.face_mm
    q, ok = robot.inverse(T, np.repeat(q0[None], n, axis=0))
    q_deg = np.degrees(q)
    keep = ok & robot.within_limits(q_deg)
    got = q_deg[keep][: volume.samples]
    if len(got) < MIN_SCAN_POSES:
        raise ScanVolumeError(
            f"scan_volume: only {len(got)} of {n} poses drawn in the box {list(lo)} .. "
            f"{list(hi)} mm with the beam within {volume.cone_half_angle_deg:g} deg of "
            f"{list(axis)} are within reach and the travel ranges from the reference pose "
            f"(needs {MIN_SCAN_POSES}): check the box, the cone and reference_deg")
    return got


def _tool_errors(nominal: RobotModel, arm: RobotModel, mount: TransducerMount, q_deg: Array,
                 true_deg: Array) -> tuple[Array, Array]:
    """Position (n, 3, mm) and orientation (n, 3, rad rotation vector) of the tool at the
    true angles under the calibrated arm, less where the nominal model puts it at q."""
    Fn = nominal.flange(np.radians(q_deg))
    Fc = arm.flange(np.radians(true_deg))
    dp = (Fc[:, :3, 3] + Fc[:, :3, :3] @ mount.face_mm) - (Fn[:, :3, 3] + Fn[:, :3, :3]
                                                             @ mount.face_mm)
    dr = matrix_to_rotvec(Fc[:, :3, :3] @ np.swapaxes(Fn[:, :3, :3], -1, -2))
    return dp, dr


def _residual(dp: Array, dr: Array) -> Residual:
    e = np.linalg.norm(dp, axis=1)
    a = np.degrees(np.linalg.norm(dr, axis=1))
    return Residual(float(e.max()), float(np.sqrt(np.mean(e**2))), float(a.max()),
                    float(np.sqrt(np.mean(a**2))))


def deployable_offsets(robot: RobotModel, result: CalibrationResult, mount: TransducerMount,
                       q_deg: Array, *, orientation_lever_mm: float = 60.0,
                       iterations: int = 8) -> Deployment:
    """The offsets d that make the nominal model with d best reach what the calibrated
    model (`result`'s D-H deltas, offsets and sag) says, at the scan poses q (n, 6,
    the commanded model angles, e.g. sample_scan_poses): minimises the sum over the
    poses of |dp|^2 + (lever |dr|)^2 for the tool point (mount.face_mm)."""
    q = np.asarray(q_deg, dtype=float)
    arm = calibrated_robot(robot, result)
    o = np.asarray(result.offsets_deg, dtype=float)
    sag = joint_sag_deg(robot, result, q + o)  # at the true angles; d moves them by far less
    delta = np.zeros(6)  # o - d: what the commanded angles miss of the true ones
    lever = float(orientation_lever_mm)
    for _ in range(iterations):
        true = q + delta + sag
        dp, dr = _tool_errors(robot, arm, mount, q, true)
        J = arm.jacobian(np.radians(true), mount.face_mm)  # per rad
        A = np.concatenate([J[:, :3, :], lever * J[:, 3:, :]], axis=1).reshape(-1, 6)
        r = np.concatenate([dp, lever * dr], axis=1).reshape(-1)
        step = np.linalg.lstsq(A, -r, rcond=None)[0]
        delta = delta + np.degrees(step)
        if np.max(np.abs(step)) < 1e-13:
            break
    deployed = _residual(*_tool_errors(robot, arm, mount, q, q + delta + sag))
    identified = _residual(*_tool_errors(robot, arm, mount, q, q + sag))
    return Deployment(o - delta, o, deployed, identified, len(q))
