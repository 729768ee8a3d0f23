"""The paper's method, faithfully: `method="first-order"` (paper section 4.2).

Arm (joints 1-3), from the displacement of the wrist centre W under small joint steps,
through the first-order deviation model (eqs. 8-11):

    eq. 12  delta_W(+d3) = d4 d3 (c1 s23, s1 s23, c23)
    eq. 13  theta1  = atan2(dWy, dWx)              (signs taken so that d4 d3 s23 > 0)
    eq. 16  theta23 = atan2(rho3 / (d4 d3), dWz / (d4 d3)),  rho3 = c1 dWx + s1 dWy
    eq. 14  delta_W(+d2) = d2 (c1 (a2 c2 + d4 s23), s1 (a2 c2 + d4 s23), -a2 s2 + d4 c23)
    eq. 15  theta2  = atan2(s2, c2),  a2 c2 = rho2/d2 - d4 s23,  a2 s2 = d4 c23 - dWz/d2
            with d4 s23 and d4 c23 taken from eq. 12, as the paper says
    eq. 17  theta3  = theta23 - theta2

Wrist (joints 4-6), from the posture (eqs. 18-22): R63 = (R30)^-1 R60 with R30 from the
calibrated joints 1-3, then, for Table 1's wrist (r_ij the entries of R63),

    eq. 20  theta5 = atan2(-r33, +-sqrt(r13^2 + r23^2))   (sign of cos theta5 nominal)
    eq. 21  theta4 = atan2(-r23 / c5, -r13 / c5)
    eq. 22  theta6 = atan2(r32 / c5, -r31 / c5)

and delta_theta_i = theta_i(actual) - theta_i(reading) (the paper's theta_A - theta_N).
docs/method.md derives each line from Table 1. Where the paper is silent:

- the step size is not given: `step_deg` (0.5 deg by default). The chord of a finite step
  is read as the tangent of eq. 11, which biases theta23 and theta2 by about step/2;
  that is the method's own approximation error, kept on purpose;
- the displacement of W is measured as the paper's section 4.3 says: at each arm
  posture the wrist re-aims the beam at each face (W does not move when only the wrist
  turns), and the change of water path on face k is n_k . delta_W;
- R60 is measured as in the paper's simulation, which read it from the vendor software:
  the twin's `read_posture`. No single beam gives a full posture on a real cell, which
  is one reason the exact method is uscald's default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.exact import build_model
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import (
    CalibrationResult,
    IdentificationError,
    Observation,
)
from uscald.kinematics import Array, RobotModel

_TABLE1_ALPHA_DEG = (-90.0, 0.0, 90.0, 90.0, 90.0, 0.0)
_TABLE1_OFFSET_DEG = (0.0, -90.0, 0.0, 0.0, -90.0, 0.0)


@dataclass(frozen=True)
class PaperMeasurements:
    """What the paper's protocol measures at one calibration pose."""

    calibration_pose_deg: Array  # theta_N: encoder reading where R60 is read
    step_deg: float  # delta_theta of the joint 3 and joint 2 steps
    wrist_displacement_j3_mm: Array  # delta_W after +step on joint 3 (eq. 12)
    wrist_displacement_j2_mm: Array  # delta_W after +step on joint 2 (eq. 14)
    posture: Array  # R60 at the calibration pose (eq. 18)


def wrist_displacement(normals: Array, water_path_before_mm: Array,
                       water_path_after_mm: Array) -> Array:
    """delta_W from the change of water path on the three faces (section 4.3).

    With the beam at normal incidence on face k the water path is n_k . p - c_k, and p
    moves as W does when only the wrist re-aims; with orthonormal face normals,
    delta_W = sum_k n_k delta_L_k.
    """
    dL = np.asarray(water_path_after_mm) - np.asarray(water_path_before_mm)
    out: Array = np.asarray(normals).T @ dL
    return out


def _check_structure(robot: RobotModel) -> None:
    alpha = np.degrees([lk.alpha_rad for lk in robot.links])
    off = np.degrees([lk.theta_offset_rad for lk in robot.links])
    a = [lk.a_mm for lk in robot.links]
    d = [lk.d_mm for lk in robot.links]
    ok = (
        np.allclose(alpha, _TABLE1_ALPHA_DEG, atol=1e-9)
        and np.allclose(off, _TABLE1_OFFSET_DEG, atol=1e-9)
        and a[2] == a[3] == a[4] == a[5] == 0.0
        and d[2] == d[4] == 0.0
    )
    if not ok:
        raise IdentificationError(
            "first-order method: eqs. 11-22 are derived for the D-H structure of the "
            f"paper's Table 1; robot {robot.name!r} differs (use --method exact)"
        )


def _wrap_deg(x: Array) -> Array:
    out: Array = (np.asarray(x) + 180.0) % 360.0 - 180.0
    return out


def first_order_offsets(robot: RobotModel, m: PaperMeasurements) -> CalibrationResult:
    """Joint offsets by the paper's first-order method (eqs. 12-22)."""
    _check_structure(robot)
    a2 = robot.links[1].a_mm
    d4 = robot.links[3].d_mm
    qN = np.radians(np.asarray(m.calibration_pose_deg, dtype=float))
    step = np.radians(m.step_deg)
    if step == 0:
        raise IdentificationError("first-order method: step_deg must not be 0")
    dW3 = np.asarray(m.wrist_displacement_j3_mm, dtype=float)
    dW2 = np.asarray(m.wrist_displacement_j2_mm, dtype=float)

    # eq. 13: W moves in the arm's vertical plane, along (c1, s1) and z.
    s23_nominal = np.sin(qN[1] + qN[2])
    sign = np.sign(d4 * step * s23_nominal) or 1.0
    th1 = np.arctan2(sign * dW3[1], sign * dW3[0])
    c1, s1 = np.cos(th1), np.sin(th1)
    # eq. 16: theta2 + theta3 from the same displacement.
    rho3 = c1 * dW3[0] + s1 * dW3[1]
    th23 = np.arctan2(rho3 / (d4 * step), dW3[2] / (d4 * step))
    # eq. 15, with d4 s23 and d4 c23 from eq. 12 ("-s23 d4 can be calculated from (12)").
    d4s23 = rho3 / step
    d4c23 = dW3[2] / step
    rho2 = c1 * dW2[0] + s1 * dW2[1]
    c2 = (rho2 / step - d4s23) / a2
    s2 = (d4c23 - dW2[2] / step) / a2
    th2 = np.arctan2(s2, c2)
    th3 = th23 - th2  # eq. 17

    # eqs. 18-19: R63 = (R30)^-1 R60 with R30 from the calibrated arm joints.
    q_arm = np.array([th1, th2, th3, 0.0, 0.0, 0.0])
    R30 = robot.frames(q_arm)[3, :3, :3]
    R63 = R30.T @ np.asarray(m.posture, dtype=float)
    sign5 = np.sign(np.cos(qN[4])) or 1.0
    c5 = sign5 * np.hypot(R63[0, 2], R63[1, 2])
    if abs(c5) < 1e-6:
        raise IdentificationError(
            "first-order method: the calibration pose is at the wrist singularity "
            "(joints 4 and 6 aligned, eq. 20); choose another pose"
        )
    th5 = np.arctan2(-R63[2, 2], c5)  # eq. 20
    th4 = np.arctan2(-R63[1, 2] / c5, -R63[0, 2] / c5)  # eq. 21
    th6 = np.arctan2(R63[2, 1] / c5, -R63[2, 0] / c5)  # eq. 22

    actual = np.degrees([th1, th2, th3, th4, th5, th6])
    offsets = _wrap_deg(actual - np.degrees(qN))
    return CalibrationResult(
        method="first-order",
        offsets_deg=offsets,
        offset_sigma_deg=np.full(6, np.nan),
        n_observations=9,
        warnings=["first-order method: no uncertainty, no observability check (paper method)"],
    )


def taylor_step_offsets(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    observations: list[Observation],
    options: IdentificationOptions,
) -> Array:
    """The paper's first-order idea applied to uscald's own observations: the joint
    offsets from one linear least-squares step of the measurement model about the
    nominal zero (the first-order deviation model of eqs. 8-11: residual ~ J delta),
    with the faces started on the data (MeasurementModel.initial_guess) and the same
    weights as the exact fit. The exact method iterates this step to convergence; the
    difference between the two is the linearisation error that the paper's Table 2
    shows growing with the offsets (second order in them). Unlike `first_order_offsets`
    it needs no posture R60, so it is measurable through the devices."""
    model = build_model(robot, mount, block, observations, options)
    x0 = model.initial_guess()
    r, J = model.evaluate(x0)
    assert J is not None
    step, *_ = np.linalg.lstsq(J, -r, rcond=None)
    out: Array = _wrap_deg(np.degrees(x0[:6] + step[:6]))
    return out
