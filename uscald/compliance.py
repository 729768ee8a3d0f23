"""Gravity torques of the arm's joints: the regressor of its joint compliance. Pure math.

A joint's gearbox and drive twist under load: the link sits at q_link = q_encoder +
c_j tau_j(q) with tau_j the joint's gravity torque and c_j = 1 / K_j its compliance
(rad per N m). For the arm's links and payload as point masses m_i at p_i (base frame),
joint j (about z_j through o_j, standard D-H frame j - 1) carries every mass beyond it:

    tau_j = z_j . sum_(i beyond j) (p_i - o_j) x (m_i g),   g = (0, 0, -9.81) m/s^2

(the static part of the Newton-Euler recursion; e.g. Siciliano et al., Robotics:
Modelling, Planning and Control, section 7.2; elastostatic calibration with it: Dumas,
Caro, Garnier and Furet, Robotics and Computer-Integrated Manufacturing 27, 2011). The
identification estimates c_j for the joints gravity loads (identification.model) with
these torques computed from the robot config's nominal masses; the emulated cell's
truth has masses and a stiffness of its own (uscald.sim.physics).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uscald.kinematics import Array, RobotModel

GRAVITY_M_S2 = 9.81
# Below this gravity torque (N m) a joint is approached upwards whatever its sign: the
# robot model's masses cannot tell its sign reliably.
APPROACH_TORQUE_NM = 1.0


@dataclass(frozen=True)
class PointMass:
    """A mass (kg) carried by link `link` (1-6), at `position_mm` in that link's D-H
    frame (the frame at the link's far end)."""

    link: int
    mass_kg: float
    position_mm: tuple[float, float, float]

    def __post_init__(self) -> None:
        if not 1 <= self.link <= 6:
            raise ValueError(f"point mass link {self.link}: must be 1 to 6")
        if not (np.isfinite(self.mass_kg) and self.mass_kg >= 0):
            raise ValueError(f"point mass {self.mass_kg} kg: must be zero or more")


@dataclass(frozen=True)
class GravityModel:
    """The arm's links and payload as point masses (the base's z axis points up), and
    its joints' nominal stiffness (N m/rad; 0: not stated) with the fraction within which
    a real arm's is known (`stiffness_tol`)."""

    masses: tuple[PointMass, ...]
    stiffness_nm_rad: tuple[float, ...] = (0.0,) * 6
    stiffness_tol: float = 0.5

    def nominal_compliance_deg_knm(self) -> Array:
        """c = 1 / K per joint, in deg per kN m (0 where no stiffness is stated)."""
        k = np.asarray(self.stiffness_nm_rad, dtype=float)
        with np.errstate(divide="ignore"):
            out: Array = np.where(k > 0, np.degrees(1e3 / np.where(k > 0, k, 1.0)), 0.0)
        return out

    def torques_nm(self, robot: RobotModel, q_rad: Array) -> Array:
        """Gravity torque of each joint (N m) at joint angles q (..., 6): (..., 6)."""
        F = robot.frames(q_rad)  # (..., 7, 4, 4)
        g = np.array([0.0, 0.0, -GRAVITY_M_S2])
        tau = np.zeros((*F.shape[:-3], 6))
        z = F[..., :6, :3, 2]
        o = F[..., :6, :3, 3]
        for pm in self.masses:
            T = F[..., pm.link, :, :]
            p = T[..., :3, 3] + np.einsum("...ij,j->...i", T[..., :3, :3],
                                          np.asarray(pm.position_mm, dtype=float))
            force = pm.mass_kg * g
            # joints 1..link carry it: tau_j += z_j . ((p - o_j) x F), lengths in m
            arm_m = (p[..., None, :] - o[..., : pm.link, :]) * 1e-3
            tau[..., : pm.link] += np.einsum("...ij,...ij->...i", z[..., : pm.link, :],
                                             np.cross(arm_m, force))
        return tau

    def scaled(self, factors: Array, shift_mm: Array | None = None) -> GravityModel:
        """The same masses times `factors` (one per mass), moved by `shift_mm` (n, 3)."""
        out = []
        for i, pm in enumerate(self.masses):
            pos = np.asarray(pm.position_mm, dtype=float)
            if shift_mm is not None:
                pos = pos + shift_mm[i]
            out.append(PointMass(pm.link, float(pm.mass_kg * factors[i]),
                                 (float(pos[0]), float(pos[1]), float(pos[2]))))
        return GravityModel(tuple(out), self.stiffness_nm_rad, self.stiffness_tol)


def approach_direction(robot: RobotModel, q_rad: Array, tau_nm: Array | None = None
                       ) -> Array:
    """(..., 6): the direction (+1 / -1) each joint's last motion takes at q in a
    unidirectional approach (metrology's, uscald.search): against its gravity torque where
    the robot model's masses give one (the motor then leaves the gear on the flank
    gravity holds it against, whatever the gear's friction: one flank, not two), else
    upwards. Upwards everywhere for a robot model without masses. `tau_nm`: the gravity
    torques at q, where the caller has them."""
    q = np.asarray(q_rad, dtype=float)
    if robot.gravity is None:
        return np.ones(q.shape)
    tau = robot.gravity.torques_nm(robot, q) if tau_nm is None else tau_nm
    out: Array = np.where(np.abs(tau) > APPROACH_TORQUE_NM, -np.sign(tau), 1.0)
    return out


def lost_motion_flank(robot: RobotModel, q_rad: Array, tau_nm: Array | None = None
                      ) -> Array:
    """(..., 6): the flank (+1 / -1) each joint's gear sits on after that approach: the
    link trails its motor by half the lost motion, q_link = q_encoder + (b / 2) s with
    s = -direction (the regressor of a joint's lost motion, identification.model)."""
    out: Array = -approach_direction(robot, q_rad, tau_nm)
    return out
