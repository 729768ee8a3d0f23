"""Measurement-pose planning: D-optimal poses around the taught ones.

Pure math. The operator teaches, for each face, one pose at which its echo is found (the
paper's calibration pose, section 4.3). Candidates are normal-incidence poses of the
same face around it: the hit point moved across the face, the water path changed, the
tool turned about the beam, each within bounds that leave margins for the model's error
before calibration; their joints are a perturbation of the taught pose's, found by
inverse kinematics seeded there. From them a
greedy selection picks, one pose at a time, the candidate that most increases the
Ds-optimality criterion

    log det(M_oo - M_on M_nn^-1 M_no) = log det M - log det M_nn,   M = J^T J

of the whitened identification Jacobian J at the current parameters, where o are the
six joint offsets and n the nuisance unknowns (faces, squint, sound speed, block tilt):
the volume of the offsets' confidence ellipsoid, with the nuisance parameters estimated
alongside, shrinks as it grows (criterion "D" takes every unknown alike). Neither
depends on the parameters' units. The O1 index of Borm and Menq, (prod s_i)^(1/n)/sqrt(m)
of the column-scaled Jacobian, is reported beside it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.exact import build_model
from uscald.identification.model import ALL_DH, IdentificationOptions
from uscald.identification.observability import scaled_jacobian
from uscald.identification.observations import Observation, ObservationSet
from uscald.kinematics import Array, RobotModel, aim_wrist, rotvec_to_matrix

SINGULAR_COS_J5 = 0.25  # keep |cos J5| above this: away from the wrist singularity
# The D-H deltas whose information an extended plan values (PlanSettings.extended): all
# but those no pose of this kind can see (link 6's d, a and alpha; link 1's d, in the top
# face; link 2's d, one with link 3's; link 4's d, the length scale with the sound
# speed), which would only leave the planner's information matrix singular.
PLAN_DH = tuple(n for n in ALL_DH
                if n not in ("dh_d_6", "dh_a_6", "dh_alpha_6", "dh_d_1", "dh_d_2", "dh_d_4"))


@dataclass(frozen=True)
class PlanSettings:
    """How far candidates may move from the taught pose of their face."""

    n_poses: int = 24
    candidates_per_face: int = 150
    hit_shift_mm: float = 90.0  # largest move of the hit point across the face
    water_path_change_mm: float = 60.0  # largest change of water path
    roll_deg: float = 90.0  # largest turn about the beam
    hit_margin_mm: float = 25.0  # kept from the face's edges
    water_path_margin_mm: float = 10.0  # kept inside the transducer's range
    min_per_face: int = 4
    limit_margin_deg: float = 5.0  # kept from the travel ranges, room for the echo search
    seed: int = 0
    # "Ds": information on the six offsets only, the block and tool being nuisance
    # parameters; "D": on every unknown.
    criterion: str = "Ds"
    # Value the information with the D-H deltas estimated alongside (as nuisance): the
    # poses the extended identification needs (more postures of the wrist and arm).
    extended: bool = False


@dataclass(frozen=True)
class PlannedPose:
    joints_deg: Array
    face: int
    predicted_water_path_mm: float
    taught: bool = False


@dataclass
class PosePlan:
    poses: list[PlannedPose]
    log_det: float
    o1_index: float
    condition_number: float
    candidates: int
    criterion: str = "Ds-optimal: max log det of the offsets' information (nuisance estimated)"


def _candidates_around(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    taught: Observation,
    settings: PlanSettings,
    rng: np.random.Generator,
    prior_rad: Array,
) -> list[PlannedPose]:
    """Random normal-incidence poses of the taught pose's face, reached from it.

    Each candidate moves the hit point across the face, changes the water path and
    turns about the beam, relative to the taught pose (which the operator put near the
    face's centre); the joints come from inverse kinematics seeded at the taught pose,
    so they are a perturbation of it on the same branch.
    """
    k = taught.face
    n = block.face_normals[k]
    t1, t2 = block.tangents(k)
    q_t = aim_wrist(robot, np.radians(taught.joints_deg) + prior_rad, mount.beam, -n, t1, t2)
    if q_t is None:
        return []
    F_t = robot.flange(q_t)
    p_t = F_t[:3, 3] + F_t[:3, :3] @ mount.face_mm
    # Hit points within hit_shift_mm of the taught one and on the face, hit_margin_mm
    # from its edges: the taught hit is where the operator (or the first search) found
    # the echo, not necessarily the face's centre.
    depth_t = np.array([-(t @ (p_t - block.corner_mm)) for t in (t1, t2)])
    lo_d = np.maximum(-settings.hit_shift_mm, settings.hit_margin_mm - depth_t)
    hi_d = np.minimum(settings.hit_shift_mm, block.size_mm - settings.hit_margin_mm - depth_t)
    lo = max(mount.water_path_min_mm + settings.water_path_margin_mm,
             taught.water_path_mm - settings.water_path_change_mm)
    hi = min(mount.water_path_max_mm - settings.water_path_margin_mm,
             taught.water_path_mm + settings.water_path_change_mm)
    m = settings.candidates_per_face
    # Depth grows along -t, so a move du along +t is a depth change of -du.
    du = rng.uniform(-hi_d, -np.minimum(lo_d, hi_d), (m, 2))
    L = rng.uniform(lo, hi, m) if hi > lo else np.full(m, taught.water_path_mm)
    roll = np.radians(rng.uniform(-settings.roll_deg, settings.roll_deg, m))
    T = np.repeat(F_t[None], m, axis=0)
    R_roll = rotvec_to_matrix(roll[:, None] * (-n)[None, :])
    R = R_roll @ F_t[:3, :3]
    p = p_t + du[:, :1] * t1 + du[:, 1:] * t2 + (L - taught.water_path_mm)[:, None] * n
    T[:, :3, :3] = R
    T[:, :3, 3] = p - R @ mount.face_mm
    q, ok = robot.inverse(T, np.repeat(q_t[None], m, axis=0))
    lo_q = np.asarray(robot.joint_min_deg) + settings.limit_margin_deg
    hi_q = np.asarray(robot.joint_max_deg) - settings.limit_margin_deg
    out: list[PlannedPose] = []
    for i in np.flatnonzero(ok):
        q_deg = np.degrees(q[i] - prior_rad)  # back to encoder readings
        inside = bool(np.all((q_deg >= lo_q) & (q_deg <= hi_q)))
        if not inside or abs(np.cos(q[i, 4])) < SINGULAR_COS_J5:
            continue
        if np.max(np.abs(q[i] - q_t)) > np.radians(150.0):  # another branch: not a neighbour
            continue
        out.append(PlannedPose(q_deg, k, float(L[i])))
    return out


def plan_poses(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    taught: list[Observation],
    settings: PlanSettings | None = None,
    options: IdentificationOptions | None = None,
    *,
    measured: tuple[Observation, ...] = (),
    prior_offsets_deg: Array | None = None,
    candidates: tuple[Observation, ...] = (),
) -> PosePlan:
    """Choose `settings.n_poses` new measurement poses.

    The taught observations anchor the predictions (hit point, water path) of each
    face. `measured` observations already taken count towards the information, and
    `prior_offsets_deg` (a coarse identification) makes the predictions good enough for
    larger perturbations: the coarse-then-fine scheme of the procedure. `candidates`
    (readings with their water paths) are chosen from instead of poses drawn around the
    taught ones: the zero check's, a calibration's own observations.
    """
    settings = settings or PlanSettings()
    options = replace(options or IdentificationOptions(), extended=False,
                      estimate_lost_motion=())  # (a step in the readings, not a slope)
    if settings.extended:
        options = replace(options, dh_parameters=PLAN_DH)
    faces = {o.face for o in taught}
    if faces != {0, 1, 2}:
        raise ValueError(f"taught poses: need one per face 0, 1, 2; got faces {sorted(faces)}")
    rng = np.random.default_rng(settings.seed)
    prior = np.radians(np.zeros(6) if prior_offsets_deg is None else prior_offsets_deg)
    cands = [PlannedPose(np.asarray(o.joints_deg, dtype=float), o.face, o.water_path_mm)
             for o in candidates]
    if not candidates:
        for t in taught:
            cands += _candidates_around(robot, mount, block, t, settings, rng, prior)
    fixed = [
        PlannedPose(o.joints_deg, o.face, o.water_path_mm, True)
        for o in [*taught, *measured]
    ]
    allp = fixed + cands
    obs = _as_observations(allp)
    model = build_model(robot, mount, block, obs, options)
    x0 = model.initial_guess()
    x0[:6] = prior
    _, J = model.evaluate(x0)
    assert J is not None
    nparam = J.shape[1]
    rows = J.reshape(len(allp), 3, nparam)

    chosen = list(range(len(fixed)))
    M = np.einsum("kai,kaj->ij", rows[chosen], rows[chosen])
    ridge = 1e-9 * max(float(np.trace(M)), 1.0) / nparam
    free = np.ones(len(allp), dtype=bool)
    free[chosen] = False
    counts = {f: sum(1 for i in chosen if allp[i].face == f) for f in range(3)}
    target = min(len(fixed) + settings.n_poses, len(allp))
    if settings.criterion not in ("D", "Ds"):
        raise ValueError(f"criterion {settings.criterion!r}: expected 'D' or 'Ds'")
    nuis = rows[:, :, 6:]  # everything but the six offsets
    while len(chosen) < target and free.any():
        gain = _gain(rows, M, ridge)
        if settings.criterion == "Ds":
            # Ds: log det of the offsets' information, M_oo - M_on M_nn^-1 M_no, which is
            # log det M - log det M_nn.
            gain = gain - _gain(nuis, M[6:, 6:], ridge)
        short = [f for f in range(3) if counts[f] < settings.min_per_face]
        allowed = free.copy()
        if short:
            allowed &= np.isin(obs.face, short)
            if not allowed.any():
                allowed = free.copy()
        gain = np.where(allowed, gain, -np.inf)
        best = int(np.argmax(gain))
        chosen.append(best)
        free[best] = False
        counts[allp[best].face] += 1
        M = M + rows[best].T @ rows[best]
    Jsel = rows[chosen].reshape(-1, nparam)
    Js, _ = scaled_jacobian(Jsel)
    sv = np.linalg.svd(Js, compute_uv=False)
    o1 = float(np.exp(np.mean(np.log(np.maximum(sv, 1e-300)))) / np.sqrt(Jsel.shape[0]))
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    order = _motion_order([allp[i] for i in chosen[len(fixed):]], start=taught[0].joints_deg)
    return PosePlan(order, float(np.linalg.slogdet(M)[1]), o1, cond, len(cands))


def _as_observations(poses: list[PlannedPose]) -> ObservationSet:
    """Planned poses as the observations they are predicted to give."""
    return ObservationSet(
        np.array([p.joints_deg for p in poses]),
        np.array([p.face for p in poses]),
        np.array([p.predicted_water_path_mm for p in poses]),
    )


def _gain(rows: Array, M: Array, ridge: float) -> Array:
    """log det(M + Jc^T Jc) - log det M = log det(I3 + Jc M^-1 Jc^T), for every candidate."""
    Minv = np.linalg.inv(M + ridge * np.eye(M.shape[0]))
    S = np.einsum("kai,ij,kbj->kab", rows, Minv, rows) + np.eye(rows.shape[1])
    out: Array = np.linalg.slogdet(S)[1]
    return out


def _motion_order(poses: list[PlannedPose], start: Array) -> list[PlannedPose]:
    """Nearest-neighbour tour in joint space, starting next to `start`."""
    left = list(poses)
    tour: list[PlannedPose] = []
    while left:
        last = tour[-1].joints_deg if tour else start
        i = int(np.argmin([np.max(np.abs(p.joints_deg - last)) for p in left]))
        tour.append(left.pop(i))
    return tour


def information_log_det(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    poses: list[PlannedPose],
    options: IdentificationOptions | None = None,
    criterion: str = "D",
) -> float:
    """The D-criterion of any pose set (to compare a plan against, say, random poses), or
    with criterion "Ds" the planner's own: the offsets' information, nuisance estimated."""
    model = build_model(robot, mount, block, _as_observations(poses),
                        options or IdentificationOptions())
    _, J = model.evaluate(model.initial_guess())
    assert J is not None
    M = J.T @ J
    d = float(np.linalg.slogdet(M)[1])
    if criterion == "Ds":
        d -= float(np.linalg.slogdet(M[6:, 6:])[1])
    return d


# The fine round of the extended identification: twice the poses of the plain one (its
# 20-odd unknowns, against 13), over the same face and water-path ranges and the full
# roll, chosen with the D-H deltas in the information.
EXTENDED_FINE = PlanSettings(n_poses=90, candidates_per_face=300, roll_deg=150.0,
                             min_per_face=16, extended=True)
