"""Compensated targets: what to command so that the arm reaches a target under the
calibrated model (docs/deployment.md, "Compensated targets").

Pure math: numpy only, no I/O, no asyncio. Poses are VAL3's: x, y, z (mm) and rx, ry,
rz (deg), the rotation Rx(rx) Ry(ry) Rz(rz) (kinematics.xyz_rotation), of the tool in
the robot model's base frame; the tool is a pose in its flange frame (SET_TOOL's).
Joints are the controller's (its zero and directions, the pendant's numbers).

The controller commanded q (corrected: its reading plus the correction it holds), the
calibrated model says the links are at q + zero + sag(q + zero), zero = the correction
the run measured on + the identified offsets - the correction held now (the deployable
offsets, once written, leave a small zero: that is their point). For each target:

- the flange pose it asks for (a pose: the pose times the tool's inverse; a joint
  target: where the nominal model puts the flange at those joints, the pose the
  program meant);
- the controller's own solution (the nominal model's inverse kinematics next to the
  seed: the configuration the program uses), and from it the calibrated model's
  (true link angles u); the joints to command are u - zero - sag(u);
- checked: the calibrated model's forward kinematics at them reaches the pose, and the
  encoders' target (commanded less the correction) inside the travel ranges;
- the Cartesian target pre-distorted for the nominal controller: where the nominal
  model puts the tool at the compensated joints (commanded as a Cartesian move, the
  controller's inverse kinematics gives those joints back, in the same configuration).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from uscald.identification.observations import CalibrationResult, Parameter
from uscald.kinematics import Array, RobotModel, matrix_to_rotvec, xyz_rotation
from uscald.verification import calibrated_robot, joint_sag_deg

# A compensated target must reach its pose under the calibrated model to this (its
# inverse kinematics checked by its forward kinematics).
REACH_TOL_MM = 1e-6
REACH_TOL_DEG = 1e-7


def pose_matrix(pose: Array) -> Array:
    """x, y, z mm, rx, ry, rz deg (VAL3's trsf) -> a 4x4 pose."""
    p = np.asarray(pose, dtype=float)
    T = np.eye(4)
    T[:3, :3] = xyz_rotation(np.radians(p[3:6]))
    T[:3, 3] = p[:3]
    return T


def pose_values(T: Array) -> Array:
    """A 4x4 pose -> x, y, z mm, rx, ry, rz deg (VAL3's trsf, rx, ry, rz in (-180, 180])."""
    # scipy where it is used: the daemon imports this module (uscald.offload's reasons)
    from scipy.spatial.transform import Rotation

    out = np.empty(6)
    out[:3] = T[:3, 3]
    out[3:] = Rotation.from_matrix(T[:3, :3]).as_euler("XYZ", degrees=True)
    return out


@dataclass(frozen=True)
class CalibratedCell:
    """What compensation needs of a calibration: the nominal model, the run's result
    (offsets relative to the correction it measured on, D-H deltas, compliance), that
    correction and the one the controller holds now (model angles, both)."""

    nominal: RobotModel
    result: CalibrationResult
    measured_on_deg: Array
    held_deg: Array

    @classmethod
    def of_run(cls, nominal: RobotModel, result: dict[str, Any],
               held_deg: Array | None = None) -> CalibratedCell:
        """From a run's stored result (uscald.service.runner.summarize); `held_deg` the
        correction the controller holds (model angles; None: the one the run proposed,
        as if it was written). Raises ValueError naming what a result lacks."""
        try:
            # the offsets the beam needs (joint 6's with the squint, docs/method.md
            # section 13) where the run has them, else the identified ones
            key = "beam_offsets_deg" if result.get("beam_offsets_deg") else "offsets_deg"
            sig_key = "beam_offset_sigma_deg" if key == "beam_offsets_deg" else "offset_sigma_deg"
            names = list(result[key])
            offsets = np.array([float(result[key][j]) for j in names])
            sigmas = np.array([float(v) for v in result[sig_key].values()])
            params = [Parameter(str(p["name"]), float(p["value"]), float(p["sigma"]),
                                str(p["unit"])) for p in result["parameters"]]
            before = np.array(result["correction_before"]["values_deg"], dtype=float)
            proposed = np.array(result["proposed_correction_deg"], dtype=float)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a calibration result: {type(exc).__name__} {exc}") from None
        if len(offsets) != 6 or before.shape != (6,) or proposed.shape != (6,):
            raise ValueError("not a calibration result: needs 6 offsets and corrections")
        res = CalibrationResult("stored", offsets, sigmas, params)
        held = proposed if held_deg is None else np.asarray(held_deg, dtype=float)
        return cls(nominal, res, before, held)

    @property
    def arm(self) -> RobotModel:
        return calibrated_robot(self.nominal, self.result)

    @property
    def zero_deg(self) -> Array:
        """True link angle = commanded + zero (+ sag): what the correction held misses."""
        out: Array = (np.asarray(self.measured_on_deg, dtype=float) + self.result.offsets_deg
                      - np.asarray(self.held_deg, dtype=float))
        return out


@dataclass(frozen=True)
class Target:
    """A pose (x, y, z mm, rx, ry, rz deg of the tool, base frame) or joint target
    (controller's joints, deg, as the program would command them with the nominal
    model); `seed_deg` (controller's joints) picks the configuration for a pose."""

    name: str
    pose: Array | None = None
    joints_deg: Array | None = None
    seed_deg: Array | None = None


@dataclass(frozen=True)
class Compensated:
    name: str
    joints_deg: Array | None  # what to command, controller's joints
    pose: Array | None  # the Cartesian target for the nominal controller, tool, VAL3 trsf
    nominal_joints_deg: Array | None  # the controller's own solution of the target
    reached_mm: float  # calibrated FK at the joints less the target (position)
    reached_deg: float  # ... orientation
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    def as_dict(self) -> dict[str, object]:
        def f(a: Array | None) -> list[float] | None:
            return None if a is None else [float(v) for v in a]

        return {"name": self.name, "ok": self.ok, "error": self.error,
                "joints_deg": f(self.joints_deg), "pose": f(self.pose),
                "nominal_joints_deg": f(self.nominal_joints_deg),
                "reached_mm": self.reached_mm, "reached_deg": self.reached_deg}


def compensate(cell: CalibratedCell, targets: list[Target], tool: Array | None = None,
               reference_deg: Array | None = None) -> list[Compensated]:
    """Each target compensated, or its error (named) where it cannot be: batched (one
    numpy call for all the targets). `tool` is the tool's pose in the flange (VAL3
    trsf; None: the flange itself); `reference_deg` (model angles) seeds a pose target
    that names no seed of its own."""
    robot, arm = cell.nominal, cell.arm
    conv = robot.convention
    tool_T = np.eye(4) if tool is None else pose_matrix(tool)
    tool_inv = np.linalg.inv(tool_T)
    ref = np.zeros(6) if reference_deg is None else np.asarray(reference_deg, dtype=float)
    n = len(targets)
    if n == 0:
        return []
    flange_T = np.empty((n, 4, 4))
    seed = np.empty((n, 6))
    for i, t in enumerate(targets):
        if t.joints_deg is not None:
            q = conv.to_model(np.asarray(t.joints_deg, dtype=float))
            flange_T[i] = robot.flange(np.radians(q))  # the pose the program meant
            seed[i] = q
        else:
            assert t.pose is not None
            flange_T[i] = pose_matrix(t.pose) @ tool_inv
            seed[i] = ref if t.seed_deg is None else conv.to_model(np.asarray(t.seed_deg))
    q_nom, ok_nom = robot.inverse(flange_T, np.radians(seed))
    u, ok_cal = arm.inverse(flange_T, q_nom)
    u_deg = np.degrees(u)
    cmd = u_deg - cell.zero_deg - joint_sag_deg(robot, cell.result, u_deg)
    # the check, independent of the solver's own test: the calibrated FK at the joints
    true = cmd + cell.zero_deg + joint_sag_deg(robot, cell.result, u_deg)
    F = arm.flange(np.radians(true))
    dp = np.linalg.norm(F[:, :3, 3] - flange_T[:, :3, 3], axis=1)
    dr = np.degrees(np.linalg.norm(matrix_to_rotvec(
        F[:, :3, :3] @ np.swapaxes(flange_T[:, :3, :3], -1, -2)), axis=1))
    pre = robot.flange(np.radians(cmd)) @ tool_T
    held = np.asarray(cell.held_deg, dtype=float)
    lo, hi = conv.limits_to_controller(np.array(robot.joint_min_deg),
                                       np.array(robot.joint_max_deg))
    out = []
    for i, t in enumerate(targets):
        err = None
        if not ok_nom[i]:
            err = ("no joint solution of the controller's kinematics reaches it next to "
                   "the seed (out of reach, or another configuration: give seed_deg)")
        elif not ok_cal[i] or dp[i] > REACH_TOL_MM or dr[i] > REACH_TOL_DEG:
            err = (f"the calibrated model's inverse kinematics did not converge (off by "
                   f"{dp[i]:.3g} mm, {dr[i]:.3g} deg): near a singularity")
        else:
            # what the controller checks: the encoders' target, the command less the
            # correction held (model angles: the ranges are held in them)
            enc = conv.to_controller(cmd[i] - held)
            bad = [f"J{j + 1} = {enc[j]:.4f} deg outside [{lo[j]:g}, {hi[j]:g}] deg"
                   for j in range(6) if not lo[j] <= enc[j] <= hi[j]]
            if bad:
                err = ("the encoders' target (the command less the correction held) is "
                       "outside the travel ranges: " + "; ".join(bad))
        if err is not None:
            out.append(Compensated(t.name, None, None, None, float(dp[i]), float(dr[i]),
                                   f"target {t.name!r}: {err}"))
            continue
        out.append(Compensated(t.name, conv.to_controller(cmd[i]), pose_values(pre[i]),
                               conv.to_controller(np.degrees(q_nom[i])), float(dp[i]),
                               float(dr[i])))
    return out
