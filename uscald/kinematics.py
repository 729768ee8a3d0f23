"""Serial-arm kinematics in standard Denavit-Hartenberg form (paper eqs. 4-7).

Pure math: numpy only, no I/O, no asyncio. Angles are radians in this module; the
boundaries (config, CLI, wire) speak degrees and convert once.

Each link transform is (eq. 4)

    T(i-1 -> i) = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i),   theta_i = q_i + offset_i

where q_i is the joint reading and offset_i the constant of Table 1 (theta2 - 90,
theta5 - 90). The flange pose is the product of the six (eqs. 6-7). Every function
takes a leading batch dimension so that a whole pose set is one numpy call.

Joint angles here are the model's; `JointConvention` maps them to and from the
controller's readings (its own zero and direction per joint), at the device boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from uscald.compliance import GravityModel

Array = NDArray[np.float64]


@dataclass(frozen=True)
class DHLink:
    """One standard D-H row: Rz(theta) Tz(d) Tx(a) Rx(alpha)."""

    theta_offset_rad: float
    d_mm: float
    a_mm: float
    alpha_rad: float


# The VAL3 application refuses a joint correction beyond this, per joint (PROTOCOL.md,
# WRITE_CORRECTION): the one number the client, the emulator, the run's checks and the
# identification's refusal all use. A sign does not change it (|c| in either convention).
CONTROLLER_CORRECTION_LIMIT_DEG = 10.0


@dataclass(frozen=True)
class JointConvention:
    """The controller's joint convention against the model's:
    model_deg = sign * controller_deg + offset_deg, joint by joint.

    The controller reads and commands joints from its own zero and direction of turn; the
    D-H model (Table 1) has its own. A difference of angles (a correction, an offset)
    maps by the sign alone. The one conversion, used by the device client and the
    emulated controller; everything inside uscald speaks model angles.
    """

    sign: tuple[float, ...] = (1.0,) * 6
    offset_deg: tuple[float, ...] = (0.0,) * 6
    _s: Array = field(init=False, repr=False, compare=False)
    _o: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.sign) != 6 or len(self.offset_deg) != 6:
            raise ValueError(f"joint convention: needs 6 signs and 6 offsets, got "
                             f"{len(self.sign)} and {len(self.offset_deg)}")
        for j, s in enumerate(self.sign):
            if s not in (1, -1):
                raise ValueError(f"joint convention: sign J{j + 1} = {s} is not +1 or -1")
        for j, o in enumerate(self.offset_deg):
            if not np.isfinite(o):
                raise ValueError(f"joint convention: offset_deg J{j + 1} = {o} is not finite")
        object.__setattr__(self, "_s", np.array(self.sign, dtype=float))
        object.__setattr__(self, "_o", np.array(self.offset_deg, dtype=float))

    @property
    def is_identity(self) -> bool:
        return bool(np.all(self._s == 1.0) and np.all(self._o == 0.0))

    # + 0.0 turns a negated zero into 0.0: -0.0 would print, and hash as bytes, apart.
    def to_model(self, controller_deg: Array) -> Array:
        """Joint angles (..., 6), controller reading -> model angle."""
        out: Array = self._s * np.asarray(controller_deg, dtype=float) + self._o + 0.0
        return out

    def to_controller(self, model_deg: Array) -> Array:
        """Joint angles (..., 6), model angle -> controller reading (sign is its own inverse)."""
        out: Array = self._s * (np.asarray(model_deg, dtype=float) - self._o) + 0.0
        return out

    def delta_to_model(self, controller_delta_deg: Array) -> Array:
        """A difference of angles (a correction, an offset): by the sign only."""
        out: Array = self._s * np.asarray(controller_delta_deg, dtype=float) + 0.0
        return out

    def delta_to_controller(self, model_delta_deg: Array) -> Array:
        out: Array = self._s * np.asarray(model_delta_deg, dtype=float) + 0.0
        return out

    def limits_to_model(self, min_deg: Array, max_deg: Array) -> tuple[Array, Array]:
        """A travel range [min, max] per joint, controller -> model (a sign swaps ends)."""
        a, b = self.to_model(min_deg), self.to_model(max_deg)
        return np.minimum(a, b), np.maximum(a, b)

    def limits_to_controller(self, min_deg: Array, max_deg: Array) -> tuple[Array, Array]:
        a, b = self.to_controller(min_deg), self.to_controller(max_deg)
        return np.minimum(a, b), np.maximum(a, b)


class JointLimitError(ValueError):
    """A joint reading lies outside the configured travel range."""


class InverseKinematicsError(ValueError):
    """No joint solution reaches the requested pose within the limits."""


@dataclass(frozen=True)
class RobotModel:
    """A 6-axis arm: D-H links, travel ranges and nominal joint speeds, in the model's
    angles; `convention` maps them to and from the controller's readings."""

    name: str
    links: tuple[DHLink, ...]
    joint_min_deg: tuple[float, ...]
    joint_max_deg: tuple[float, ...]
    speed_max_deg_s: tuple[float, ...]
    convention: JointConvention = field(default_factory=JointConvention)
    # the links' masses (uscald.compliance.GravityModel), for the joints' gravity torques
    gravity: GravityModel | None = None
    _d: Array = field(init=False, repr=False, compare=False)
    _a: Array = field(init=False, repr=False, compare=False)
    _ca: Array = field(init=False, repr=False, compare=False)
    _sa: Array = field(init=False, repr=False, compare=False)
    _off: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = len(self.links)
        if n != 6:
            raise ValueError(f"links: a 6-axis arm needs 6 D-H rows, got {n}")
        for name in ("joint_min_deg", "joint_max_deg", "speed_max_deg_s"):
            if len(getattr(self, name)) != 6:
                raise ValueError(f"{name}: needs 6 values, got {len(getattr(self, name))}")
        object.__setattr__(self, "_d", np.array([lk.d_mm for lk in self.links]))
        object.__setattr__(self, "_a", np.array([lk.a_mm for lk in self.links]))
        object.__setattr__(self, "_ca", np.cos([lk.alpha_rad for lk in self.links]))
        object.__setattr__(self, "_sa", np.sin([lk.alpha_rad for lk in self.links]))
        object.__setattr__(self, "_off", np.array([lk.theta_offset_rad for lk in self.links]))

    # ------------------------------------------------------------------ forward
    def frames(self, q_rad: Array) -> Array:
        """All frames T0_i, i = 0..6, for joint readings q (..., 6): shape (..., 7, 4, 4)."""
        return dh_frames(q_rad, self._off, self._d, self._a, self._ca, self._sa)

    def flange(self, q_rad: Array) -> Array:
        """Flange pose T0_6 (..., 4, 4)."""
        return self.frames(q_rad)[..., 6, :, :]

    def jacobian(self, q_rad: Array, point_flange_mm: Array | None = None) -> Array:
        """Geometric Jacobian (..., 6, 6) of a point fixed in the flange frame.

        Rows 0-2: d(position)/dq in mm/rad, rows 3-5: angular velocity per joint rate.
        Column j is (z_j x (p - o_j), z_j) with z_j, o_j of frame j (revolute joints).
        """
        F = self.frames(q_rad)
        p = F[..., 6, :3, 3]
        if point_flange_mm is not None:
            p = p + np.einsum("...ij,j->...i", F[..., 6, :3, :3], np.asarray(point_flange_mm))
        z = F[..., :6, :3, 2]
        o = F[..., :6, :3, 3]
        J = np.empty((*F.shape[:-3], 6, 6))
        J[..., :3, :] = np.swapaxes(np.cross(z, p[..., None, :] - o), -1, -2)
        J[..., 3:, :] = np.swapaxes(z, -1, -2)
        return J

    # ------------------------------------------------------------------ limits
    def limit_violations(self, q_deg: Array) -> list[str]:
        """Human-readable violations of the travel ranges, empty when q is inside."""
        q = np.asarray(q_deg, dtype=float).reshape(-1, 6)
        msgs: list[str] = []
        for row in q:
            for j in range(6):
                v = row[j]
                if not np.isfinite(v):
                    msgs.append(f"J{j + 1} = {v}: not a number")
                elif v < self.joint_min_deg[j] or v > self.joint_max_deg[j]:
                    msgs.append(
                        f"J{j + 1} = {v:.4f} deg is outside its range "
                        f"[{self.joint_min_deg[j]}, {self.joint_max_deg[j]}] deg"
                    )
        return msgs

    def check_limits(self, q_deg: Array) -> None:
        msgs = self.limit_violations(q_deg)
        if msgs:
            raise JointLimitError("; ".join(msgs))

    def within_limits(self, q_deg: Array) -> NDArray[np.bool_]:
        q = np.asarray(q_deg, dtype=float)
        lo = np.asarray(self.joint_min_deg)
        hi = np.asarray(self.joint_max_deg)
        ok: NDArray[np.bool_] = np.all((q >= lo) & (q <= hi), axis=-1)
        return ok

    # ----------------------------------------------------------------- inverse
    def inverse(
        self,
        target: Array,
        q_seed_rad: Array,
        *,
        tol_mm: float = 1e-9,
        tol_rad: float = 1e-11,
        max_iter: int = 100,
    ) -> tuple[Array, NDArray[np.bool_]]:
        """Numerical inverse kinematics, batched: flange poses (..., 4, 4) from seeds (..., 6).

        Damped Newton on the 6-d pose error (position in mm, orientation as a rotation
        vector), started from the seed, so the solution is the branch next to the seed:
        the way to command "the same configuration, slightly moved". Works for any D-H
        table; it is tested for convergence on the TX90L over its workspace. Returns the
        solutions and a mask of the ones that converged.
        """
        T = np.asarray(target, dtype=float)
        q = np.array(q_seed_rad, dtype=float, copy=True)
        batch = q.shape[:-1]
        Tf = T.reshape(-1, 4, 4)
        qf = q.reshape(-1, 6)
        n = qf.shape[0]

        def pose_error(qq: Array) -> Array:
            F = self.flange(qq)
            e = np.empty((qq.shape[0], 6))
            e[:, :3] = Tf[:, :3, 3] - F[:, :3, 3]
            Rerr = Tf[:, :3, :3] @ np.swapaxes(F[:, :3, :3], -1, -2)
            e[:, 3:] = matrix_to_rotvec(Rerr)
            return e

        # Levenberg-Marquardt per sample: the damping grows where a step fails (near a
        # singularity) and shrinks where it succeeds. Orientation is weighted as mm at
        # 500 mm so that both parts of the error count alike.
        wrot = 500.0
        lam = np.full(n, 1e-3)
        e = pose_error(qf)
        done = np.zeros(n, dtype=bool)
        for _ in range(max_iter):
            done = (np.linalg.norm(e[:, :3], axis=1) < tol_mm) & (
                np.linalg.norm(e[:, 3:], axis=1) < tol_rad
            )
            if np.all(done):
                break
            J = self.jacobian(qf)
            J[:, 3:, :] *= wrot
            ew = e.copy()
            ew[:, 3:] *= wrot
            JT = np.swapaxes(J, -1, -2)
            H = JT @ J
            diag = np.maximum(np.diagonal(H, 0, 1, 2), 1e-9)
            H = H + lam[:, None, None] * (np.eye(6) * diag[:, None, :])
            dq = np.linalg.solve(H, np.einsum("nij,nj->ni", JT, ew)[..., None])[..., 0]
            step = np.max(np.abs(dq), axis=1, keepdims=True)
            dq = np.where(step > 0.3, dq * (0.3 / np.maximum(step, 1e-300)), dq)
            q_try = np.where(done[:, None], qf, qf + dq)
            e_try = pose_error(q_try)
            cost = np.sum(e[:, :3] ** 2, 1) + wrot**2 * np.sum(e[:, 3:] ** 2, 1)
            cost_try = np.sum(e_try[:, :3] ** 2, 1) + wrot**2 * np.sum(e_try[:, 3:] ** 2, 1)
            better = cost_try < cost
            qf = np.where(better[:, None], q_try, qf)
            e = np.where(better[:, None], e_try, e)
            lam = np.where(better, np.maximum(lam / 3.0, 1e-9), np.minimum(lam * 10.0, 1e9))
        return qf.reshape(*batch, 6), done.reshape(batch)


def dh_frames(q_rad: Array, theta_offset_rad: Array, d_mm: Array, a_mm: Array,
              cos_alpha: Array, sin_alpha: Array) -> Array:
    """RobotModel.frames of the D-H rows given as arrays (6,) each: the identification
    evaluates arms whose rows it changes at every step, without building a model."""
    q = np.asarray(q_rad, dtype=float)
    th = q + theta_offset_rad
    ct, st = np.cos(th), np.sin(th)
    batch = q.shape[:-1]
    A = np.zeros((*batch, 6, 4, 4))
    A[..., 0, 0] = ct
    A[..., 0, 1] = -st * cos_alpha
    A[..., 0, 2] = st * sin_alpha
    A[..., 0, 3] = a_mm * ct
    A[..., 1, 0] = st
    A[..., 1, 1] = ct * cos_alpha
    A[..., 1, 2] = -ct * sin_alpha
    A[..., 1, 3] = a_mm * st
    A[..., 2, 1] = sin_alpha
    A[..., 2, 2] = cos_alpha
    A[..., 2, 3] = d_mm
    A[..., 3, 3] = 1.0
    out = np.empty((*batch, 7, 4, 4))
    out[..., 0, :, :] = np.eye(4)
    for i in range(6):
        out[..., i + 1, :, :] = out[..., i, :, :] @ A[..., i, :, :]
    return out


def rotvec_to_matrix(rotvec: Array) -> Array:
    """Rotation matrices (..., 3, 3) from rotation vectors (..., 3) in radians.

    Rodrigues' formula R = I + A K + B K^2 (K the cross-product matrix of the vector),
    with A = sin t / t and B = (1 - cos t) / t^2 = A(t/2)^2 / 2 written so that neither
    loses digits at small angles; numpy only, as fast for one vector as for many (the
    identification evaluates a few per model evaluation)."""
    rv = np.asarray(rotvec, dtype=float)
    t = np.sqrt(np.einsum("...i,...i->...", rv, rv))
    A = np.sinc(t / np.pi)[..., None, None]
    B = 0.5 * np.sinc(t / (2.0 * np.pi))[..., None, None] ** 2
    K = np.zeros((*rv.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -rv[..., 2], rv[..., 1], -rv[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = rv[..., 2], -rv[..., 1], rv[..., 0]
    m: Array = np.eye(3) + A * K + B * (K @ K)
    return m


def matrix_to_rotvec(matrix: Array) -> Array:
    """Rotation vectors (..., 3) in radians, of angle in [0, pi], from rotation matrices
    (..., 3, 3): through the unit quaternion, taken from the largest of the diagonal and
    the trace (Markley's choice: no cancellation at any angle), normalised: a product of
    many rotations, a little off orthonormal, still gives a rotation's."""
    M = np.asarray(matrix, dtype=float)
    m = M.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    choice = np.argmax(np.column_stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr]), axis=1)
    q = np.empty((len(m), 4))  # x, y, z, w
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        s = choice == i
        q[s, i] = 1.0 - tr[s] + 2.0 * m[s, i, i]
        q[s, j] = m[s, j, i] + m[s, i, j]
        q[s, k] = m[s, k, i] + m[s, i, k]
        q[s, 3] = m[s, k, j] - m[s, j, k]
    s = choice == 3
    q[s, 0] = m[s, 2, 1] - m[s, 1, 2]
    q[s, 1] = m[s, 0, 2] - m[s, 2, 0]
    q[s, 2] = m[s, 1, 0] - m[s, 0, 1]
    q[s, 3] = 1.0 + tr[s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0  # the angle in [0, pi]
    v = np.linalg.norm(q[:, :3], axis=1)
    angle = 2.0 * np.arctan2(v, q[:, 3])
    small = angle <= _SMALL_ANGLE_RAD
    a2 = angle * angle
    scale = np.where(small, 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0,
                     angle / np.sin(0.5 * np.where(small, 1.0, angle)))
    out: Array = (scale[:, None] * q[:, :3]).reshape(*M.shape[:-2], 3)
    return out


# Below this angle (rad) matrix_to_rotvec's t / sin(t/2) is taken from its series: the
# quotient loses its precision near zero. (numpy, not scipy's Rotation, for both maps:
# the daemon imports this module, and scipy would take 40 MB of its memory.)
_SMALL_ANGLE_RAD = 1e-3


def cross3(a: Array, b: Array) -> Array:
    """a x b over the last axis of 3, broadcast like np.cross (which spends several
    times the arithmetic's time on moving axes, for the identification's small batches)."""
    out: Array = a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]
    return out


_NEXT, _PREV = [1, 2, 0], [2, 0, 1]  # cross3's component order


def xyz_rotation(angles_rad: Array) -> Array:
    """Rx(a) Ry(b) Rz(c): successive rotations about x, then the new y, then the new z
    (VAL3's trsf convention, and the block tilt's)."""
    ca, cb, cc = np.cos(angles_rad)
    sa, sb, sc = np.sin(angles_rad)
    out: Array = np.array([
        [cb * cc, -cb * sc, sb],
        [ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb],
        [sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb],
    ])
    return out


def unit(v: Array) -> Array:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    out: Array = v / n
    return out


WRIST_JOINTS = (3, 4, 5)


def aim_wrist(
    robot: RobotModel,
    q_rad: Array,
    beam_flange: Array,
    direction: Array,
    t1: Array,
    t2: Array,
    *,
    max_iter: int = 60,
) -> Array | None:
    """Joint angles after turning the wrist (joints 4-6, minimum-norm motion) until a beam
    fixed in the flange points along `direction`; t1, t2 span the plane normal to it.

    The arm joints 1-3 stay put, so the wrist centre does not move: the motion the
    paper's arm step relies on (section 4.3). Returns None if it does not converge.
    """
    q = np.array(q_rad, dtype=float, copy=True)
    idx = list(WRIST_JOINTS)
    for _ in range(max_iter):
        F = robot.frames(q)
        u = F[6, :3, :3] @ beam_flange
        f = np.array([t1 @ u, t2 @ u])
        if np.max(np.abs(f)) < 1e-14 and u @ direction > 0:
            return q
        du = np.cross(F[idx, :3, 2], u)  # d u / d q_j for the wrist joints
        A = np.stack([du @ t1, du @ t2])
        if u @ direction < 0:  # facing away: aim through the opposite half first
            f = f + np.array([t1 @ direction, t2 @ direction])
        step = -np.linalg.pinv(A) @ f
        s = float(np.max(np.abs(step)))
        if s > 0.2:
            step *= 0.2 / s
        q[idx] += step
    return None
