"""The measurement model of normal-incidence observations, with its exact Jacobian.

Pure math. One observation (q, k, L) says three things (docs/method.md, section 5):

    r_1 = t1_k . u(q + dq)          beam component along face k's first tangent   = 0
    r_2 = t2_k . u(q + dq)          ... along its second tangent                   = 0
    r_3 = n_k . p(q + dq) - c_k - s L   signed distance of the transducer face to the
                                        plane, less the water path                  = 0

with u the beam axis and p the transducer face centre in the base frame, dq the joint
offsets, c_k the plane offset of face k and s the sound-speed scale (true / assumed).
Residuals are whitened by the measurement sigmas so that angles and lengths weigh by
their noise. This replaces the paper's first-order Taylor step (eqs. 8-11) by the exact
kinematics: nothing is linearised except inside each Gauss-Newton step.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uscald.compliance import lost_motion_flank
from uscald.geometry import (
    CalibrationBlock,
    TransducerMount,
    holder_turn,
    tilt_matrix,
    tilt_rates,
)
from uscald.identification.observations import ObservationSet
from uscald.kinematics import (
    CONTROLLER_CORRECTION_LIMIT_DEG,
    Array,
    DHLink,
    RobotModel,
    cross3,
    dh_frames,
)

BLOCK_TILT_AXES = ("x", "y", "z")
# The D-H deltas the extended identification may estimate: d, a (mm) and alpha (deg) of
# each link; a theta delta is the joint's offset itself.
DH_KINDS = ("d", "a", "alpha")
ALL_DH = tuple(f"dh_{kind}_{i}" for i in range(1, 7) for kind in DH_KINDS)


@dataclass(frozen=True)
class IdentificationOptions:
    """Which unknowns the exact method estimates, and the noise it weighs residuals by.

    The six joint offsets and the offsets of the observed faces are always estimated.
    `estimate_squint_out_of_plane` with its tolerance (`squint_out_of_plane_tol_deg` > 0)
    is estimated with it as its prior (docs/method.md, section 13); without one, it and
    a block tilt about base z are offered so that the solver can show why they cannot be
    estimated with the offsets (docs/method.md, section 6).

    `extended=True` is the paper's "other parameters" (section 5.2): the D-H deltas,
    the block's levelling, the squint and the sound speed with the offsets, reduced at
    the solution to the set these observations can identify (identification.exact).
    `dh_parameters` names D-H deltas to estimate as they are (no reduction).
    """

    estimate_squint_in_plane: bool = True
    estimate_squint_out_of_plane: bool = False
    estimate_sound_speed: bool = True
    # The block's levelling about base x and y: a block levelled to +-0.05 deg only
    # costs joint 2 up to 0.05 deg when it is left out (docs/method.md, section 6).
    estimate_block_tilt: tuple[str, ...] = ()
    extended: bool = False
    dh_parameters: tuple[str, ...] = ()
    # Joints (1-6) whose compliance is estimated against the gravity torques of the
    # robot model's masses (uscald.compliance): the link sits at q + c_j tau_j(q).
    estimate_compliance: tuple[int, ...] = ()
    # The joints' nominal compliance (deg per kN m, 6 values; empty: none stated), applied
    # to every reading (the nominal sag) and the estimate's start; its prior range is
    # `compliance_tol` of it (compliance_prior_deg_knm where none is stated).
    compliance_nominal_deg_knm: tuple[float, ...] = ()
    compliance_tol: float = 0.5
    # Joints (1-6) whose lost motion is estimated: after a unidirectional approach the
    # gear sits on the flank s_j(q) = uscald.compliance.lost_motion_flank (gravity's where
    # the robot model's torque gives one), the link at q + b_j s_j(q), b_j half the lost
    # motion. Only a joint whose flank changes between the observations sees it (a
    # constant flank is the offset's): the extended reduction drops the others.
    estimate_lost_motion: tuple[int, ...] = ()
    angle_sigma_deg: float = 0.01
    distance_sigma_mm: float = 0.015
    # Prior ranges: how far each unknown may plausibly be from nominal. They scale the
    # Jacobian for observability (identification.observability), nothing else.
    offset_prior_deg: float = 5.0  # the cell's worst zero error (RunChecks.max_zero_error_deg)
    face_prior_mm: float = 5.0  # the block's placement tolerance
    squint_prior_deg: float = 0.5  # the holder's squint tolerance
    sound_speed_prior: float = 0.01  # 1 % of the sound speed: about 3 K of thermometer error
    block_tilt_prior_deg: float = 0.5  # the block's levelling tolerance
    dh_length_prior_mm: float = 0.3  # a worn arm's D-H lengths
    dh_angle_prior_deg: float = 0.02  # ... and twists
    # a joint's twist per kN m: 0.05 deg/kNm is a stiffness of 1.1e6 N m/rad (a TX90L-class
    # arm's joints 2 and 3 are stiffer)
    compliance_prior_deg_knm: float = 0.05
    lost_motion_prior_deg: float = 0.01  # half a TX90L-class joint's lost motion
    # Known only within a tolerance (the holder's certificate, the block's fixture) and
    # invisible to these measurements: each enters the offsets' sigmas as a systematic
    # term, the fit's sensitivity times tolerance / sqrt(3) (CellConfig's
    # transducer.squint_out_of_plane_tol_deg and block.yaw_tol_deg). A squint that is
    # estimated (estimate_squint_*) takes its tolerance as its prior instead: a
    # pseudo-observation squint = 0 with the sigma tolerance / sqrt(3) (uniform within
    # it), which determines the direction the measurements leave open (joint 6 with the
    # out-of-plane squint: docs/method.md, section 13) and nothing else; 0: no prior.
    squint_out_of_plane_tol_deg: float = 0.0
    squint_in_plane_tol_deg: float = 0.0
    block_yaw_tol_deg: float = 0.0
    # The holder's second orientation the observations with holder = 1 were measured in
    # (geometry.REVERSALS): "transducer" (turned 180 deg in its holder about its axis:
    # the squint reverses, which separates it from joint 6) or "flange" (the holder
    # indexed 180 deg on the flange: it turns about joint 6's own axis and separates
    # nothing, section 13).
    reversal: str = "transducer"
    # Refusals (docs/method.md, section 10).
    max_offset_sigma_deg: float = 0.1  # an offset known worse than this is not returned
    min_beam_angle_deg: float = 5.0  # beam to joint 6's axis: below this joint 6 is blind
    max_offset_deg: float = CONTROLLER_CORRECTION_LIMIT_DEG  # the controller's limit
    min_degrees_of_freedom: int = 10  # for a variance factor and sigmas worth the name
    gross_error_alpha: float = 1e-3  # false-alarm rate of the chi-square tests


class ParameterLayout:
    """Names, units and positions of the unknowns in the parameter vector."""

    def __init__(self, faces: list[int], options: IdentificationOptions) -> None:
        for axis in options.estimate_block_tilt:
            if axis not in BLOCK_TILT_AXES:
                raise ValueError(f"estimate_block_tilt: {axis!r} is not one of x, y, z")
        self.faces = faces
        self.options = options
        names = [f"offset_j{j + 1}" for j in range(6)]
        names += [f"face_{k}_offset" for k in faces]
        if options.estimate_squint_in_plane:
            names.append("squint_in_plane")
        if options.estimate_squint_out_of_plane:
            names.append("squint_out_of_plane")
        if options.estimate_sound_speed:
            names.append("sound_speed_scale")
        names += [f"block_tilt_{a}" for a in options.estimate_block_tilt]
        for name in options.dh_parameters:
            if name not in ALL_DH:
                raise ValueError(f"dh_parameters: {name!r} is not one of dh_d_1 .. dh_alpha_6")
        names += [n for n in ALL_DH if n in options.dh_parameters]
        for j in options.estimate_compliance:
            if j not in range(1, 7):
                raise ValueError(f"estimate_compliance: joint {j!r} is not one of 1 .. 6")
        names += [f"compliance_j{j}" for j in sorted(set(options.estimate_compliance))]
        for j in options.estimate_lost_motion:
            if j not in range(1, 7):
                raise ValueError(f"estimate_lost_motion: joint {j!r} is not one of 1 .. 6")
        names += [f"lost_motion_j{j}" for j in sorted(set(options.estimate_lost_motion))]
        self.names = names
        self.index = {n: i for i, n in enumerate(names)}
        self._prior: Array | None = None

    def __len__(self) -> int:
        return len(self.names)

    def unit(self, name: str) -> str:
        if name.startswith("face_") or name.startswith(("dh_d_", "dh_a_")):
            return "mm"
        if name.startswith("compliance_"):
            return "deg/kNm"  # internally rad per kN m
        if name == "sound_speed_scale":
            return "1"
        return "deg"

    def prior(self) -> Array:
        """Each unknown's prior range in internal units (rad, mm, 1); read-only, computed
        once (the extended identification asks a dozen times a solve)."""
        if self._prior is None:
            self._prior = self._priors()
            self._prior.flags.writeable = False
        return self._prior

    def _priors(self) -> Array:
        o = self.options
        out = []
        for name in self.names:
            if name.startswith("offset_j"):
                out.append(np.radians(o.offset_prior_deg))
            elif name.startswith("face_"):
                out.append(o.face_prior_mm)
            elif name.startswith("squint_"):
                out.append(np.radians(o.squint_prior_deg))
            elif name == "sound_speed_scale":
                out.append(o.sound_speed_prior)
            elif name.startswith("dh_alpha_"):
                out.append(np.radians(o.dh_angle_prior_deg))
            elif name.startswith("dh_"):
                out.append(o.dh_length_prior_mm)
            elif name.startswith("lost_motion_"):
                out.append(np.radians(o.lost_motion_prior_deg))
            elif name.startswith("compliance_"):
                c0 = _nominal_compliance(o)[int(name[len("compliance_j"):]) - 1]
                out.append(np.radians(o.compliance_tol * c0 if c0 > 0
                                      else o.compliance_prior_deg_knm))
            else:
                out.append(np.radians(o.block_tilt_prior_deg))
        return np.array(out, dtype=float)

    def prior_rows(self) -> tuple[np.ndarray, Array]:
        """The parameters with a prior (the squints estimated with a stated tolerance):
        their columns and prior sigmas (rad); the prior's mean is nominal (0)."""
        o = self.options
        tol = {"squint_in_plane": o.squint_in_plane_tol_deg,
               "squint_out_of_plane": o.squint_out_of_plane_tol_deg}
        rows = [(self.index[n], float(np.radians(t) / np.sqrt(3.0))) for n, t in tol.items()
                if n in self.index and t > 0]
        return (np.array([i for i, _ in rows], dtype=int),
                np.array([sg for _, sg in rows], dtype=float))

    def report_scale(self, name: str) -> float:
        """Factor from the internal unit (rad, mm, 1) to the reported one."""
        return float(np.degrees(1.0)) if self.unit(name).startswith("deg") else 1.0


def _nominal_compliance(o: IdentificationOptions) -> Array:
    """The stated compliance per joint, deg per kN m (zeros where none is stated)."""
    c = np.zeros(6)
    c[: len(o.compliance_nominal_deg_knm)] = o.compliance_nominal_deg_knm
    return c


def _index_columns(rows: list[tuple[int, int, int]]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame, axis, column) triples as three index arrays."""
    a = np.array(rows, dtype=int).reshape(-1, 3)
    return a[:, 0], a[:, 1], a[:, 2]


def with_dh_deltas(robot: RobotModel, deltas: dict[str, float]) -> RobotModel:
    """`robot` with D-H deltas added ({"dh_a_2": mm, "dh_alpha_3": rad, ...})."""
    if not deltas:
        return robot
    links = [[lk.theta_offset_rad, lk.d_mm, lk.a_mm, lk.alpha_rad] for lk in robot.links]
    for name, v in deltas.items():
        _, kind, link = name.split("_")
        links[int(link) - 1][1 + DH_KINDS.index(kind)] += v
    return replace(robot, links=tuple(DHLink(*v) for v in links))


class MeasurementModel:
    """Residuals and Jacobian of an observation set for a parameter vector."""

    def __init__(
        self,
        robot: RobotModel,
        mount: TransducerMount,
        block: CalibrationBlock,
        obs: ObservationSet,
        layout: ParameterLayout,
        *,
        torques_nm: Array | None = None,
    ) -> None:
        """`torques_nm`: the robot model's gravity torques at these readings, where the
        caller has them (another layout's model of the same observations)."""
        self.robot = robot
        self.mount = mount
        self.block = block
        self.obs = obs
        self.layout = layout
        self.q_rad = np.radians(obs.joints_deg)
        self.known_torques_nm = torques_nm
        self.dh = [(i, layout.index[f"dh_{kind}_{i + 1}"], kind) for i in range(6)
                   for kind in DH_KINDS if f"dh_{kind}_{i + 1}" in layout.index]
        # the nominal D-H rows as arrays, and where each estimated delta adds to them
        # (row 0 d, 1 a, 2 alpha): with_dh_deltas' sums, without building a model
        self._theta_off = np.array([lk.theta_offset_rad for lk in robot.links])
        self._dh_rows = np.array([[lk.d_mm for lk in robot.links],
                                  [lk.a_mm for lk in robot.links],
                                  [lk.alpha_rad for lk in robot.links]])
        self._dh_at = (np.array([DH_KINDS.index(kind) for _, _, kind in self.dh], dtype=int),
                       np.array([i for i, _, _ in self.dh], dtype=int),
                       np.array([col for _, col, _ in self.dh], dtype=int))
        face_cols = np.array([layout.index.get(f"face_{k}_offset", -1) for k in range(3)])
        self.face_col = face_cols[obs.face]
        if np.any(self.face_col < 0):
            raise ValueError(f"faces {sorted(set(obs.face.tolist()))}: the layout has "
                             f"{layout.faces}")
        # each observation's two other faces (their normals are its face's tangents), then
        # its own
        faces3 = np.array([[j for j in range(3) if j != f] + [f] for f in range(3)])
        self._faces3 = faces3[obs.face]
        self._rows = np.arange(len(obs))
        # the Jacobian's columns by kind (evaluate): rotations (frame, axis column of
        # it, parameter column): the joints about z_j, the D-H twists about x_(i+1); and
        # translations: the D-H d along z_i, a along x_(i+1)
        rot = [(j, 2, j) for j in range(6)] + [(i + 1, 0, col) for i, col, kind in self.dh
                                               if kind == "alpha"]
        trans = [(i, 2, col) if kind == "d" else (i + 1, 0, col)
                 for i, col, kind in self.dh if kind != "alpha"]
        self._rot, self._trans = _index_columns(rot), _index_columns(trans)
        self._squint = any(n.startswith("squint_") for n in layout.names)
        # a second holder orientation (a reversal): each observation's holder turn in the
        # flange, R_k and the face centre c_k + R_k (f - c_k) (geometry.holder_turn)
        h = obs.holders
        self.turned = bool(np.any(h))
        self._Rk = np.repeat(np.eye(3)[None], len(obs), axis=0)
        self._face_k = np.repeat(np.asarray(mount.face_mm, dtype=float)[None], len(obs), axis=0)
        if self.turned:
            R, c = holder_turn(mount, layout.options.reversal)
            self._Rk[h == 1] = R
            self._face_k[h == 1] = c + R @ (mount.face_mm - c)
        self._tilt = [(i, layout.index[f"block_tilt_{a}"]) for i, a in enumerate(BLOCK_TILT_AXES)
                      if f"block_tilt_{a}" in layout.index]
        o = layout.options
        # compliance: (joint index, column) and the gravity torques (kN m) at the
        # readings (at the offsets' scale, a torque moves by far less than its error)
        self.compliance = [(j - 1, layout.index[f"compliance_j{j}"])
                           for j in sorted(set(o.estimate_compliance))]
        self.tau_knm = np.zeros((len(obs), 6))
        # the nominal sag of every joint with a stated compliance, the estimated ones' at
        # their estimate instead (rad per kN m)
        self.c0 = np.radians(_nominal_compliance(o))
        for j, _ in self.compliance:
            self.c0[j] = 0.0
        if self.compliance or np.any(self.c0):
            if robot.gravity is None:
                raise ValueError(f"estimate_compliance {o.estimate_compliance}: the robot "
                                 f"model {robot.name!r} has no masses ([[masses]])")
            self.tau_knm = self.gravity_torques_nm() * 1e-3
        # lost motion: (joint index, column) and the flank at each reading
        self.lost_motion = [(j - 1, layout.index[f"lost_motion_j{j}"])
                            for j in sorted(set(o.estimate_lost_motion))]
        self.flank = np.zeros((len(obs), 6))
        if self.lost_motion:
            self.flank = lost_motion_flank(robot, self.q_rad, None if robot.gravity is None
                                           else self.gravity_torques_nm())
        self.w = np.array(
            [1.0 / np.radians(o.angle_sigma_deg), 1.0 / np.radians(o.angle_sigma_deg),
             1.0 / o.distance_sigma_mm]
        )

    # --------------------------------------------------------------- helpers
    def _get(self, x: Array, name: str, default: float) -> float:
        i = self.layout.index.get(name)
        return default if i is None else float(x[i])

    def unpack(self, x: Array) -> tuple[Array, float, float, float, Array]:
        dq = x[:6]
        psi = self._get(x, "squint_in_plane", 0.0)
        chi = self._get(x, "squint_out_of_plane", 0.0)
        s = self._get(x, "sound_speed_scale", 1.0)
        tilt = np.array([self._get(x, f"block_tilt_{a}", 0.0) for a in BLOCK_TILT_AXES])
        return dq, psi, chi, s, tilt

    def arm(self, x: Array) -> RobotModel:
        """The nominal model with the estimated D-H deltas (itself when none are)."""
        if not self.dh:
            return self.robot
        return with_dh_deltas(self.robot, {self.layout.names[col]: float(x[col])
                                           for _, col, _ in self.dh})

    def _frames(self, x: Array, q: Array) -> Array:
        """The frames of the arm with the estimated D-H deltas (self.arm(x).frames(q))."""
        if not self.dh:
            return self.robot.frames(q)
        rows = self._dh_rows.copy()
        kind, link, col = self._dh_at
        rows[kind, link] += x[col]
        return dh_frames(q, self._theta_off, rows[0], rows[1], np.cos(rows[2]),
                         np.sin(rows[2]))

    def gravity_torques_nm(self) -> Array:
        """The robot model's gravity torques (N m) at the readings (m, 6), computed once
        (a third of an extended solve's time when each rebuilt model took them again)."""
        if self.known_torques_nm is None:
            assert self.robot.gravity is not None
            self.known_torques_nm = self.robot.gravity.torques_nm(self.robot, self.q_rad)
        return self.known_torques_nm

    def nominal(self) -> Array:
        """Zero offsets, unit sound speed, no squint or tilt, the compliance at its stated
        value, the faces at zero."""
        x = np.zeros(len(self.layout))
        if "sound_speed_scale" in self.layout.index:
            x[self.layout.index["sound_speed_scale"]] = 1.0
        c_nom = np.radians(_nominal_compliance(self.layout.options))
        for j, col in self.compliance:
            x[col] = c_nom[j]
        return x

    def initial_guess(self) -> Array:
        """The nominal values with the faces fitted to the data."""
        x = self.nominal()
        F = self.robot.flange(self.q_rad)
        p = F[:, :3, 3] + np.einsum("mij,mj->mi", F[:, :3, :3], self._face_k)
        n = self.block.face_normals[self.obs.face]
        d = np.einsum("ij,ij->i", n, p) - self.obs.water_path_mm
        for k in self.layout.faces:
            x[self.layout.index[f"face_{k}_offset"]] = float(np.median(d[self.obs.face == k]))
        return x

    # ------------------------------------------------------------ evaluation
    def evaluate(self, x: Array, want_jac: bool = True) -> tuple[Array, Array | None]:
        """Whitened residuals (3m,) and, if asked, their Jacobian (3m, n).

        One batch over the observations, a handful of numpy calls whatever the layout.
        Each residual is a dot product b . a: (t1, u), (t2, u), (n, p). A rotation w
        about an axis through o turns u by w x u and p by w x (p - o), so its column is
        w . (u x t1), w . (u x t2), w . (p x n) - w . (o x n) (triple products): the
        joint offsets (z_j at o_j) and the D-H twists (x_(i+1) at o_(i+1)) in one call;
        a D-H length moves p along its axis v only: n . v."""
        dq, psi, chi, s, tilt = self.unpack(x)
        q = self.q_rad + dq + self.c0 * self.tau_knm
        for j, col in self.compliance:
            q[:, j] += x[col] * self.tau_knm[:, j]
        for j, col in self.lost_motion:
            q[:, j] += x[col] * self.flank[:, j]
        F = self._frames(x, q)
        R6 = F[:, 6, :3, :3]
        beam_f = self.mount.squinted_beam(psi, chi)
        if self.turned:
            R6 = R6 @ self._Rk  # the holder's frame: the squint turns with it
            u = R6 @ beam_f
            p = F[:, 6, :3, 3] + np.einsum("mij,mj->mi", F[:, 6, :3, :3], self._face_k)
        else:
            u = R6 @ beam_f
            p = F[:, 6, :3, 3] + R6 @ self.mount.face_mm
        # nominal normals, tilted by the estimate
        N = self.block.normals @ tilt_matrix(tilt).T if self._tilt else self.block.normals
        B = N[self._faces3]  # (m, 3, 3): t1, t2, n
        A = np.stack((u, u, p), axis=1)
        r = np.einsum("mrj,mrj->mr", B, A)
        r[:, 2] -= x[self.face_col] + s * self.obs.water_path_mm
        r *= self.w
        if not want_jac:
            return r.reshape(-1), None

        m, nparam = len(self.obs), len(self.layout)
        J = np.zeros((m, 3, nparam))
        # u x t1, u x t2, p x n, whitened: every column below is whitened as it is made
        G = cross3(A, B) * self.w[:, None]
        w2 = self.w[2]
        n = B[:, 2]
        fr, ax, cols = self._rot
        W = F[:, fr, :3, ax]  # (k, m, 3): the rotation axes, at the points O
        Jr = G @ W.transpose(1, 2, 0)  # (einsum takes 30 times as long here)
        Jr[:, 2] -= w2 * np.einsum("kmj,kmj->mk", W, cross3(F[:, fr, :3, 3], n))
        J[:, :, cols] = Jr
        fr, ax, cols = self._trans
        if len(cols):
            J[:, 2, cols] = w2 * np.einsum("kmj,mj->mk", F[:, fr, :3, ax], n)
        J[self._rows, 2, self.face_col] = -w2
        for j, col in self.compliance:  # d(link angle)/dc_j = tau_j
            J[:, :, col] = J[:, :, j] * self.tau_knm[:, j, None]
        for j, col in self.lost_motion:  # d(link angle)/db_j = s_j
            J[:, :, col] = J[:, :, j] * self.flank[:, j, None]
        idx = self.layout.index
        if self._squint:
            # the beam turns about R6 w (squint_rates' exact axes), the face stays
            for name, w in zip(("squint_in_plane", "squint_out_of_plane"),
                               self.mount.squint_rates(chi), strict=True):
                if name in idx:
                    J[:, :2, idx[name]] = np.einsum("mrj,mj->mr", G[:, :2], R6 @ w)
        if "sound_speed_scale" in idx:
            J[:, 2, idx["sound_speed_scale"]] = -w2 * self.obs.water_path_mm
        if self._tilt:
            # the normals turn by e x N: (e x b) . a = -e . (a x b)
            ax_i = [i for i, _ in self._tilt]
            J[:, :, [c for _, c in self._tilt]] = -G @ tilt_rates(tilt)[ax_i].T
        return r.reshape(-1), J.reshape(3 * m, nparam)

    def physical_residuals(self, x: Array) -> Array:
        """Residuals (m, 3) in deg, deg, mm."""
        r, _ = self.evaluate(x, want_jac=False)
        return self.physical(r)

    def physical(self, r: Array) -> Array:
        """Whitened residuals (3m,) as residuals (m, 3) in deg, deg, mm."""
        out: Array = r.reshape(-1, 3) / self.w
        out[:, :2] = np.degrees(out[:, :2])
        return out
