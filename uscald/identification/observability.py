"""What a pose set can and cannot tell apart.

The identification Jacobian J (whitened residuals by parameters) is scaled column by
column by each parameter's prior range (how far it may plausibly be from its nominal
value: the cell's worst zero error for an offset, the block's placement tolerance for a
face, ...). A singular value s of the scaled J is then the information on a direction of
the parameters in units of that prior: 1/s is its a-priori standard deviation as a
fraction of the prior range. Column-norm scaling (the former choice, still used by the
planner) made every parameter look seen as soon as its column was non-zero: a column
2e-5 of the largest one passed. A singular value that vanishes (relative to the largest)
is a direction no observation sees; one whose 1/s is a sizeable share of the prior range
is seen poorly. The right singular vector names the parameters involved.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uscald.kinematics import Array

# Below this ratio to the largest singular value a direction is not observable (the
# exact degeneracies of this problem sit at 1e-13 and below in double precision).
UNOBSERVABLE_RATIO = 1e-8
# Below this ratio the direction is observed, but poorly: worth a warning (column-norm
# scaling only).
WEAK_RATIO = 1e-4
# With prior ranges: a direction known a priori to worse than this share of its prior
# range is weakly observed (the data narrow it less than tenfold).
WEAK_PRIOR_FRACTION = 0.1
PARTICIPATION = 0.15


@dataclass
class ObservabilityReport:
    singular_values: Array
    condition_number: float
    unobservable: list[list[str]] = field(default_factory=list)
    weak: list[list[str]] = field(default_factory=list)
    # per weak group: its a-priori sigma as a share of the prior range (prior scaling)
    weak_fraction: list[float] = field(default_factory=list)

    @property
    def observable(self) -> bool:
        return not self.unobservable


def scaled_jacobian(J: Array) -> tuple[Array, Array]:
    """J with unit-norm columns, and the column norms (0 for a parameter nothing sees)."""
    norms = np.linalg.norm(J, axis=0)
    safe = np.where(norms > 0, norms, 1.0)
    return J / safe, norms


def analyse(J: Array, names: list[str], prior: Array | None = None) -> ObservabilityReport:
    """Observability of J; `prior` (one range per parameter, internal units) scales the
    columns by the prior ranges, else they are scaled to unit norm."""
    if prior is None:
        Js, norms = scaled_jacobian(J)
    else:
        Js = J * prior
        norms = np.linalg.norm(J, axis=0)
    _, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    smax = float(sv[0]) if sv.size else 0.0
    smin = float(sv[-1]) if sv.size else 0.0
    cond = smax / smin if smin > 0 else float("inf")
    report = ObservabilityReport(singular_values=sv, condition_number=cond)
    blind = [names[i] for i in np.flatnonzero(norms == 0)]
    if blind:
        report.unobservable.extend([[b] for b in blind])
    for i, s in enumerate(sv):
        ratio = s / smax if smax > 0 else 0.0
        fraction = 1.0 / s if s > 0 else float("inf")
        weak = fraction > WEAK_PRIOR_FRACTION if prior is not None else ratio < WEAK_RATIO
        if not weak and ratio >= UNOBSERVABLE_RATIO:
            continue
        v = np.abs(Vt[i])
        if prior is not None:
            # Name parameters by what they move in the residuals (column norm times the
            # step), not by prior units: a 5 deg prior on J1 against 0.5 deg on the
            # block's yaw would hide J1 from the pair that trade one for one.
            v = v * prior * norms
        group = [names[j] for j in np.flatnonzero(v > PARTICIPATION * v.max()) if norms[j] > 0]
        if not group:
            continue
        if ratio < UNOBSERVABLE_RATIO:
            report.unobservable.append(group)
        else:
            report.weak.append(group)
            report.weak_fraction.append(fraction)
    return report


# The identifiable set (exact.identify with extended=True): a parameter is kept when, with
# the parameters before it in the pivot order estimated too, the data determine it at
# least this many times better than its prior range (|R_kk| of the prior-scaled J: its
# conditional a-priori sigma is 1 / |R_kk| of the range). Below it, estimating it would
# add more noise to the offsets than its tolerance adds bias, which the systematic term
# then carries. The structural degeneracies sit at 1e-10 and below.
MIN_INFORMATION = 3.0


@dataclass
class IdentifiableSet:
    kept: list[str]
    # a dropped parameter, its information |R_kk| and the kept ones its column is a
    # combination of (coefficient per unit of its own prior range, in prior units)
    dropped: list[tuple[str, float, dict[str, float]]]


def identifiable_set(J: Array, names: list[str], prior: Array,
                     stages: list[list[str]], min_information: float = MIN_INFORMATION
                     ) -> IdentifiableSet:
    """QR with column pivoting of the prior-scaled J, stage by stage: each stage's
    columns, projected off the columns kept before, are pivoted (scipy.linalg.qr) and
    kept while |R_kk| >= min_information; the stages give the preference (the joint
    offsets first: they are what the controller takes)."""
    from scipy.linalg import qr

    Js = J * prior
    col = {n: i for i, n in enumerate(names)}
    kept: list[str] = []
    dropped_names: list[tuple[str, float]] = []
    Q = np.zeros((J.shape[0], 0))
    for stage in stages:
        idx = [col[n] for n in stage if n in col]
        if not idx:
            continue
        A = Js[:, idx] - Q @ (Q.T @ Js[:, idx])
        Qs, R, piv = qr(A, mode="economic", pivoting=True)
        diag = np.abs(np.diag(R))
        k = 0
        while k < len(diag) and diag[k] >= min_information:
            k += 1
        kept += [names[idx[p]] for p in piv[:k]]
        dropped_names += [(names[idx[p]], float(diag[i]) if i < len(diag) else 0.0)
                          for i, p in enumerate(piv[k:], start=k)]
        Q = np.hstack([Q, Qs[:, :k]])
    out = IdentifiableSet(kept, [])
    if not dropped_names:
        return out
    JK = Js[:, [col[n] for n in kept]]
    D = Js[:, [col[n] for n, _ in dropped_names]]
    # every dropped column against the kept ones, in one solve
    betas = np.linalg.lstsq(JK, D, rcond=None)[0]
    # each kept parameter's share of a dropped one's column (the null vector's entries
    # weighed by what they move in the residuals), all at once
    d_norms = np.linalg.norm(D, axis=0)
    shares = (np.abs(betas) * np.linalg.norm(JK, axis=0)[:, None]
              / np.maximum(d_norms, 1e-300))
    for d, (name, info) in enumerate(dropped_names):
        partners = {kept[i]: float(betas[i, d])
                    for i in np.flatnonzero(shares[:, d] > PARTICIPATION)}
        if d_norms[d] < 1.0:
            partners = {}  # at its whole prior range it moves the readings by < 1 sigma
        out.dropped.append((name, info, partners))
    return out


_NICE = {
    "sound_speed_scale": "the sound-speed scale",
    "squint_in_plane": "the beam's in-plane squint",
    "squint_out_of_plane": "the beam's out-of-plane squint",
}


def nice(name: str) -> str:
    if name.startswith("offset_j"):
        return f"joint {name[-1]}'s offset"
    if name.startswith("face_"):
        return f"face {name.split('_')[1]}'s position"
    if name.startswith("block_tilt_"):
        return f"the block's rotation about base {name[-1]}"
    if name.startswith("dh_"):
        _, kind, link = name.split("_")
        return f"link {link}'s {kind}"
    if name.startswith("lost_motion_j"):
        return f"joint {name[-1]}'s lost motion"
    return _NICE.get(name, name)


def explain_dropped(name: str, info: float, partners: dict[str, float],
                    top_face: int | None, invisible_below: float = 1.0) -> str:
    """One sentence on a parameter the reduction fixed at nominal: what this kind of
    measurement cannot see, read off the null vector (the parameter against the kept
    ones its column is a combination of)."""
    g = set(partners)
    faces = {n for n in g if n.startswith("face_")}
    invisible = info < invisible_below
    if "sound_speed_scale" in g and name.startswith(("dh_d_", "dh_a_")):
        what = ("one length scale with the sound speed: every length of the arm, the "
                "block's distance and the water paths scaled together read the same")
    elif name == "dh_d_1" and top_face is not None and f"face_{top_face}_offset" in g:
        what = ("a shift of the base along z (link 1's d) is the top face's height: the "
                "face's position takes it up")
    elif name == "dh_a_6" and faces:
        what = ("the tool offset along the beam (link 6's a) is one constant on every water "
                "path: the faces' positions take it up")
    elif name == "dh_d_6" and not g:
        what = ("link 6's d moves the transducer across the beam: at normal incidence the "
                "distance to a plane does not depend on where the beam lands")
    elif name == "dh_alpha_6" and not g:
        what = "link 6's alpha turns the holder about the beam, which no reading sees"
    elif name in ("dh_d_2", "dh_d_3") and g & {"dh_d_2", "dh_d_3"}:
        what = ("joints 2 and 3 are parallel: their d move the arm along the same axis, so "
                "only their sum is seen")
    elif name.startswith("lost_motion_j") and g == {f"offset_j{name[-1]}"}:
        what = (f"{nice(name)} is one constant with its offset: every reading approached "
                "the joint with its gear on the same flank")
    elif not g:
        what = f"{nice(name)} moves no reading"
    else:
        what = (f"{nice(name)} cannot be told from "
                + ", ".join(nice(n) for n in sorted(g)))
    tail = ("not seen: fixed at nominal" if invisible else
            f"seen {info:.2g} times better than its prior range only: fixed at nominal, its "
            "tolerance in the offsets' sigmas")
    return f"{what} ({tail})"


def explain(group: list[str], *, coaxial_tool: bool) -> str:
    """One sentence, in the field's words, on why these parameters go together."""
    g = set(group)
    if "offset_j6" in g and coaxial_tool:
        return (
            "joint 6's offset is not observable: the beam lies along (or close to) joint 6's "
            "axis, so turning joint 6 changes (almost) no measurement; mount the transducer "
            "in an angled holder"
        )
    if {"offset_j1", "block_tilt_z"} <= g:
        return (
            "the block's rotation about base z cannot be told apart from joint 1's offset "
            "(both turn the arm against the block about the same axis); give the block's "
            "yaw as known and leave block_tilt_z out"
        )
    if {"offset_j6", "squint_out_of_plane"} <= g:
        return (
            "joint 6's offset and the beam's out-of-plane squint are one and the same "
            "rotation about joint 6's axis; give the squint as known (transducer "
            "certificate) and leave squint_out_of_plane out"
        )
    if "sound_speed_scale" in g and all(
        n == "sound_speed_scale" or n.startswith("face_") for n in g
    ):
        return (
            "the sound-speed scale cannot be told from the faces' positions: the water "
            "path hardly varies on each face; vary it, or leave sound_speed_scale out"
        )
    if len(g) == 1:
        return f"{nice(group[0])} is not seen by any of these observations"
    return (
        "these observations cannot tell apart " + ", ".join(nice(n) for n in group)
        + "; add poses that move the joints involved and use all three faces"
    )


def explain_all(groups: list[list[str]], n_unknowns: int, *, coaxial_tool: bool) -> str:
    """One line for every unobserved direction at once."""
    if len(groups) == 1:
        return explain(groups[0], coaxial_tool=coaxial_tool)
    involved = sorted({p for g in groups for p in g}, key=lambda n: (not n.startswith("o"), n))
    return (
        f"only {n_unknowns - len(groups)} of {n_unknowns} unknowns can be told apart; "
        f"not observed: {', '.join(nice(p) for p in involved)}; add poses that move the "
        "joints involved and use all three faces"
    )
