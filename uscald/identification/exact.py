"""Exact identification: nonlinear least squares over all observations.

`method="exact"`, uscald's default. Where the paper takes one first-order Taylor step at
one calibration pose (eqs. 8-22), this fits the exact kinematics of section 4.1 (eqs.
4-7) to every observation at once (scipy.optimize.least_squares, Levenberg-Marquardt
with the analytic Jacobian of identification.model), estimates the block and the
transducer's squint with the offsets, and reports how well each is known:

- standard errors from the covariance s^2 (J^T J)^-1 with s^2 = 2 cost / (m - n), the
  a-posteriori variance factor of the whitened residuals;
- the singular values and condition number of the column-scaled Jacobian, and the
  condition number with the columns scaled by the prior ranges instead;
- parameter pairs correlated above 0.9;
- the residuals of every observation.

It refuses, with the reason in words, rather than return an offset it cannot vouch for
(docs/method.md, section 10): when the observations cannot tell the unknowns apart or
leave an offset's sigma above a limit, judged at the solution (identification.
observability); when the beam is within a few degrees of joint 6's axis; when the
variance factor fails its chi-square test, in which case it names the observation that
explains it (a mislabelled face, an outlier) if one does; when the degrees of freedom
are too few for a sigma; when an offset is beyond the controller's correction limit.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from uscald.compliance import APPROACH_TORQUE_NM
from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.model import (
    ALL_DH,
    BLOCK_TILT_AXES,
    IdentificationOptions,
    MeasurementModel,
    ParameterLayout,
)
from uscald.identification.observability import (
    MIN_INFORMATION,
    ObservabilityReport,
    analyse,
    explain,
    explain_all,
    explain_dropped,
    identifiable_set,
)
from uscald.identification.observations import (
    BeamEstimate,
    CalibrationResult,
    GrossError,
    IdentificationError,
    Observation,
    ObservationSet,
    Parameter,
    UnobservableError,
)
from uscald.kinematics import Array, RobotModel, rotvec_to_matrix

if TYPE_CHECKING:
    from scipy.optimize import OptimizeResult

CORRELATION_REPORTED = 0.9
# A measured water path may exceed the transducer's nominal range by the sound-speed
# error and the noise (the range is on the true path); beyond this it is no reading.
WATER_PATH_MARGIN_MM = 1.0
# Gauss-Newton's stop (_fit): the step below this fraction of every unknown's a-priori
# sigma (the fits to 1e-15 before moved their estimate by up to 6e-6 sigma when their
# start moved by 1e-9: their stop was the cost's rounding, not the estimate's)
STEP_TOL_SIGMA = 1e-9
# The extended identification's first fit, of the plain model, only gives the point at
# which the set is reduced and the start of the reduced fits (which converge to
# STEP_TOL_SIGMA): within 1e-3 of its sigmas that point is the solution's for the
# reduction (its information |R_kk| moves by far less than its margin to the threshold)
# and saves two of its six evaluations; MINPACK's tolerance, should it take over.
PLAIN_STEP_TOL_SIGMA = 1e-3
PLAIN_TOL = 1e-10


def build_model(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    observations: list[Observation] | ObservationSet,
    options: IdentificationOptions,
) -> MeasurementModel:
    obs = observations if isinstance(observations, ObservationSet) else ObservationSet.of(
        list(observations)
    )
    for i, k in enumerate(obs.face):
        if k not in (0, 1, 2):
            raise IdentificationError(f"observation {i}: face {k} is not 0, 1 or 2")
    bad = ~np.isfinite(obs.joints_deg).all(axis=1) | ~np.isfinite(obs.water_path_mm)
    if bad.any():
        raise IdentificationError(
            f"observation {int(np.flatnonzero(bad)[0])}: joints or water path not a number"
        )
    outside = np.flatnonzero(~robot.within_limits(obs.joints_deg))
    if outside.size:
        i = int(outside[0])
        raise IdentificationError(
            f"observation {i}: {robot.limit_violations(obs.joints_deg[i])[0]}")
    lo = mount.water_path_min_mm - WATER_PATH_MARGIN_MM
    hi = mount.water_path_max_mm + WATER_PATH_MARGIN_MM
    beyond = np.flatnonzero(~((lo <= obs.water_path_mm) & (obs.water_path_mm <= hi)))
    if beyond.size:
        i, L = int(beyond[0]), float(obs.water_path_mm[beyond[0]])
        raise IdentificationError(
                f"observation {i}: water path {L:g} mm is outside the transducer's range "
                f"[{mount.water_path_min_mm:g}, {mount.water_path_max_mm:g}] mm"
            )
    faces = sorted({int(k) for k in obs.face})
    layout = ParameterLayout(faces, options)
    return MeasurementModel(robot, mount, block, obs, layout)


def beam_angle_deg(mount: TransducerMount) -> float:
    """Angle between the beam and joint 6's axis, 0..90 deg (either direction)."""
    s = float(np.linalg.norm(np.cross([0.0, 0.0, 1.0], mount.beam)))
    return float(np.degrees(np.arcsin(min(1.0, s))))


def check_observability(model: MeasurementModel, x: Array) -> list[str]:
    """Raise if the unknowns cannot be told apart at x (structurally: too few equations,
    a near-coaxial beam, a direction no observation sees); return warnings."""
    return _check_at(model, x)[0]


def _check_at(model: MeasurementModel, x: Array) -> tuple[list[str], tuple[Array, Array]]:
    """check_observability, and the residuals and Jacobian at x it evaluated (for the
    fit that starts there)."""
    warns = _check_structure(model)
    r, J = model.evaluate(x)
    assert J is not None
    layout = model.layout
    report = analyse(with_prior_rows(layout, J), layout.names, layout.prior())
    _raise_unobservable(report.unobservable, len(layout))
    return warns, (r, J)


def _check_structure(model: MeasurementModel) -> list[str]:
    """check_observability's tests that need no Jacobian: the equations' count, the
    beam's angle to joint 6."""
    layout = model.layout
    opts = layout.options
    n = len(layout)
    m = len(model.obs)
    if 3 * m < n + opts.min_degrees_of_freedom:
        need = -(-(n + opts.min_degrees_of_freedom) // 3)
        raise IdentificationError(
            f"{m} observations give {3 * m} equations for {n} unknowns "
            f"({', '.join(layout.names)}); at least {need} observations are needed "
            f"({opts.min_degrees_of_freedom} degrees of freedom for the variance factor "
            "and the sigmas)"
        )
    angle = beam_angle_deg(model.mount)
    if angle < opts.min_beam_angle_deg:
        # Near-coaxial is as bad as coaxial: joint 6 then moves the beam by sin(angle)
        # only, and its offset trades against the squint and the noise.
        raise UnobservableError(
            explain(["offset_j6"], coaxial_tool=True)
            + f" (the beam is {angle:.3g} deg from joint 6's axis, below the "
            f"{opts.min_beam_angle_deg:g} deg minimum)",
            ["offset_j6"],
        )
    return []


def prior_information(layout: ParameterLayout, J: Array, variance_factor: float) -> Array:
    """The fit's information with the priors' (the squints' certificates): J^T J / s^2
    + P, the observations' (whitened J, at their variance factor s^2) plus the priors',
    known absolutely and not scaled by it (Koch, Parameter Estimation and Hypothesis
    Testing in Linear Models, 1999, section 3.4, prior information); its inverse is the
    parameters' covariance. Without priors, J^T J / s^2."""
    idx, sg = layout.prior_rows()
    Pd = np.zeros(J.shape[1])
    Pd[idx] = 1.0 / sg**2
    out: Array = J.T @ J / variance_factor + np.diag(Pd)
    return out


def with_prior_rows(layout: ParameterLayout, J: Array) -> Array:
    """J with the priors' whitened rows below it (one per parameter with a prior, 1 /
    sigma in its column): the information the fit has, for the observability analysis."""
    idx, sg = layout.prior_rows()
    if idx.size == 0:
        return J
    P = np.zeros((idx.size, J.shape[1]))
    P[np.arange(idx.size), idx] = 1.0 / sg
    return np.vstack([J, P])


def _raise_unobservable(groups: list[list[str]], n: int) -> None:
    if groups:
        raise UnobservableError(
            "degenerate pose set: " + explain_all(groups, n, coaxial_tool=False),
            sorted({p for g in groups for p in g}),
        )


def identify(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    observations: list[Observation] | ObservationSet,
    options: IdentificationOptions | None = None,
    *,
    start: CalibrationResult | None = None,
) -> CalibrationResult:
    """Joint offsets (and the block, squint, sound speed) from normal-incidence observations.

    `mount` and `block` are the nominal ones (the holder drawing, the block's nominal
    orientation); the block's position is always estimated.

    `start`: a result of these observations with the same unknowns and other sigmas
    (identification.weighting's re-estimations), where the fit starts instead of the
    nominal start; with the extended model, its identifiable set is where the reduction
    starts instead of the plain model's fit (_identify_extended). The same minimum and
    the same settled set are reached, at about a third of the cost.
    """
    return identify_with_redundancy(robot, mount, block, observations, options,
                                    start=start)[0]


def identify_with_redundancy(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    observations: list[Observation] | ObservationSet,
    options: IdentificationOptions | None = None,
    *,
    start: CalibrationResult | None = None,
) -> tuple[CalibrationResult, Array, Array]:
    """`identify`'s result, with the whitened residuals (3m,) at its solution and the
    redundancy of each, 1 - h_ii (h the hat matrix of the whitened problem, J (J^T J)^+
    J^T, the observations' J without the priors' rows, as weighting took it): what
    identification.weighting estimates the sigmas from, the fit's own (weighting
    evaluated the model there once more before, issue 21)."""
    options = options or IdentificationOptions()
    model = build_model(robot, mount, block, observations, options)
    with warnings.catch_warnings(record=True) as caught:
        # Numeric warnings (overflow in a trial step, ...) become one line of the
        # result's warnings, not numpy's text on stderr.
        warnings.simplefilter("always")
        if options.extended:
            result, fit = _identify_extended(model, start)
        else:
            result, fit = _identify(model, None if start is None
                                    else _start_vector(model, start))
    numeric = [w for w in caught if issubclass(w.category, RuntimeWarning)]
    if numeric:
        result.warnings.append(
            f"{len(numeric)} numeric warning(s) during the solve, first: {numeric[0].message}"
        )
    U, sv, _ = fit.svd
    keep = sv**2 > 1e-15 * sv[0] ** 2  # (the cutoff of pinv(J^T J), the former way)
    redundancy = 1.0 - np.einsum("ij,ij->i", U[:, keep], U[:, keep])
    return result, fit.r, redundancy


@dataclass
class _Fit:
    x: Array
    r: Array
    J: Array
    sol: OptimizeResult
    P: Array  # the priors' whitened rows (k, n), k = 0 without priors

    @property
    def dof(self) -> int:
        return int(self.J.shape[0] - self.J.shape[1])

    @property
    def variance_factor(self) -> float:
        return float(self.r @ self.r) / self.dof if self.dof > 0 else float("nan")

    @functools.cached_property
    def svd(self) -> tuple[Array, Array, Array]:
        """J = U S V^T (thin), once for the tests, the covariance and the sensitivities."""
        U, sv, Vt = np.linalg.svd(self.J, full_matrices=False)
        return U, sv, Vt

    @functools.cached_property
    def svd_with_priors(self) -> tuple[Array, Array, Array]:
        """[J; P] = U S V^T: the fit's own system, the priors' rows below J (its SVD
        without priors)."""
        if not self.P.shape[0]:
            return self.svd
        U, sv, Vt = np.linalg.svd(np.vstack([self.J, self.P]), full_matrices=False)
        return U, sv, Vt

    def solve(self, B: Array) -> Array:
        """The least-squares solution of [J; P] X = [B; 0], the fit's response to B
        (np.linalg.lstsq's, with its cutoff)."""
        U, sv, Vt = self.svd_with_priors
        keep = sv > np.finfo(float).eps * max(U.shape[0], Vt.shape[1]) * sv[0]
        out: Array = (Vt[keep].T / sv[keep]) @ (U[:B.shape[0], keep].T @ B)
        return out


def _fit(model: MeasurementModel, x0: Array, tol: float = 1e-15,
         step_tol: float = STEP_TOL_SIGMA, at_x0: tuple[Array, Array] | None = None
         ) -> _Fit:
    """The least-squares fit from x0; `at_x0`: the residuals and Jacobian there, when
    the caller has them (the observability check's)."""
    # scipy where a fit runs: the daemon imports this module but runs its fits in its
    # worker process (uscald.offload), and keeps scipy's ~75 MB out of its memory
    from scipy.optimize import least_squares

    # MINPACK asks for the Jacobian at the point it has just evaluated and accepted, and
    # the solution is one it evaluated: the residuals are evaluated with their Jacobian
    # (most of one evaluation's cost is the arm's frames, which both share) and the last
    # few points kept.
    seen: list[tuple[Array, Array, Array]] = [] if at_x0 is None else [(x0, *at_x0)]

    def evaluate(x: Array) -> tuple[Array, Array]:
        for point in seen:
            if np.array_equal(point[0], x):
                return point[1], point[2]
        r, J = model.evaluate(x)
        assert J is not None
        seen.insert(0, (np.array(x), r, J))
        del seen[3:]
        return r, J

    m3, n = 3 * len(model.obs), len(model.layout)
    # The priors (the squints' certificates): pseudo-observations x_i / sigma_i = 0 below
    # the observations' rows, in every step's residuals and Jacobian (_Fit keeps the
    # observations' alone: the tests, the variance factor and the redundancies are theirs)
    idx, sg = model.layout.prior_rows()
    P = np.zeros((idx.size, n))
    P[np.arange(idx.size), idx] = 1.0 / sg

    def with_priors(x: Array) -> tuple[Array, Array]:
        r, J = evaluate(x)
        if not idx.size:
            return r, J
        return np.concatenate([r, x[idx] / sg]), np.vstack([J, P])

    sol = _gauss_newton(with_priors, x0, step_tol) if m3 > n else None
    if sol is None:
        sol = least_squares(
            # (copies to MINPACK: the kept arrays stay the model's)
            lambda x: with_priors(x)[0].copy(), x0, jac=lambda x: with_priors(x)[1].copy(),
            method="lm" if m3 >= n else "trf", xtol=tol, ftol=tol, gtol=tol,
            max_nfev=200 * n, x_scale="jac",
        )
    x = np.array(sol.x)
    if np.any(np.abs(x[:6]) > np.pi):
        # (only then: the wrap moves the last bit of every angle, and the point is then
        # one not evaluated)
        x[:6] = _wrap_rad(x[:6])
    r, J = evaluate(x)
    return _Fit(x, r, J, sol, P)


def _gauss_newton(evaluate: Callable[[Array], tuple[Array, Array]], x0: Array,
                  step_tol: float, max_steps: int = 30) -> OptimizeResult | None:
    """Gauss-Newton steps from x0 until the step is below `step_tol` of every unknown's
    a-priori sigma (`evaluate`: the fit's whole system, the priors' rows with it, whose
    cost each step must not raise); None, for MINPACK's Levenberg-Marquardt to take over,
    when a step raises the cost, the Jacobian is rank-deficient or the steps do not
    settle. A departure from the former fits (issue 21), MINPACK's from the start with
    its tolerances at 1e-15: the same minimum (tests/test_solver_reference.py), in about
    half the evaluations, since near it (a warm start, or the nominal start of this
    mildly nonlinear model) each full step gains an order of magnitude or more and none
    is rejected."""
    from scipy.optimize import OptimizeResult  # (where used: see _fit)

    x = np.array(x0, dtype=float)
    r, J = evaluate(x)
    cost, nfev = float(r @ r), 1
    for _ in range(max_steps):
        # The normal equations of the unit-norm columns, by Cholesky (a fifth of an SVD's
        # time): their error only slows the steps, the minimum is where J^T r vanishes.
        d = np.linalg.norm(J, axis=0)
        if not np.all(d > 0):
            return None
        Js = J / d
        try:
            Linv = np.linalg.inv(np.linalg.cholesky(Js.T @ Js))
        except np.linalg.LinAlgError:
            return None
        y = Linv @ (Js.T @ r)
        dx = -(Linv.T @ y) / d
        sigma = np.sqrt(np.einsum("ki,ki->i", Linv, Linv)) / d  # diag (J^T J)^-1
        if not np.all(np.isfinite(dx)):
            return None
        if np.max(np.abs(dx) / sigma) < step_tol:
            return OptimizeResult(x=x, nfev=nfev, njev=nfev, success=True, status=1,
                                  message=f"Gauss-Newton: the step below {step_tol:g} of "
                                          "the sigmas")
        x_new = x + dx
        r, J = evaluate(x_new)
        nfev += 1
        new_cost = float(r @ r)
        # (near the minimum the cost's rounding is ~1e-12 of it: whitened residuals of
        # ~1 are differences of terms of ~1e5; whether it is reached is the step's test)
        if not new_cost <= cost * (1.0 + 1e-9):
            return None
        x, cost = x_new, new_cost
    return None


def _wrap_rad(a: Array) -> Array:
    """Angles to (-pi, pi]: an offset of 361 deg is one of 1 deg."""
    out: Array = np.pi - np.mod(np.pi - a, 2 * np.pi)
    return out


@dataclass(frozen=True)
class _Tests:
    """Chi-square tests of a fit, with the a-priori sigma (whitened residuals)."""

    variance_factor: float
    upper: float  # limit of the variance factor
    lower: float
    per_observation: Array  # r_i^T Q_i^-1 r_i, chi-square with 3 dof each
    per_observation_limit: float

    @property
    def passed(self) -> bool:
        return bool(self.variance_factor <= self.upper
                    and np.max(self.per_observation) <= self.per_observation_limit)


def _chi2_ppf(p: float, dof: float) -> float:
    """scipy.stats.chi2.ppf(p, dof), the function it calls (a hundredth of its time)."""
    from scipy.special import gammaincinv  # (where used: see _fit)

    return float(2.0 * gammaincinv(0.5 * dof, p))


def _tests(fit: _Fit, alpha: float) -> _Tests:
    dof = fit.dof
    m = fit.J.shape[0] // 3
    # The residuals' cofactor is I - H, H = U U^T (J = U S V^T); each observation's three
    # residuals tested together against their 3x3 block (Baarda's data snooping, the
    # multivariate form), at alpha / m so that the m tests share the false-alarm rate.
    U, sv, _ = fit.svd
    U = U[:, sv > sv[0] * 1e-12]
    r = fit.r.reshape(m, 3)
    Ub = U.reshape(m, 3, -1)
    Q = np.eye(3)[None] - Ub @ Ub.transpose(0, 2, 1)
    # r^T Q^+ r, Q^+ as np.linalg.pinv(Q, rcond=1e-9, hermitian=True) takes it (the
    # eigenvalues below 1e-9 of the block's largest dropped), without forming it
    w, V = np.linalg.eigh(Q)
    keep = np.abs(w) > 1e-9 * np.max(np.abs(w), axis=1, keepdims=True)
    y = np.einsum("nij,ni->nj", V, r)
    T = np.sum(np.where(keep, y * y / np.where(keep, w, 1.0), 0.0), axis=1)
    return _Tests(
        variance_factor=fit.variance_factor,
        upper=_chi2_ppf(1 - alpha, dof) / dof,
        lower=_chi2_ppf(alpha, dof) / dof,
        per_observation=T,
        per_observation_limit=_chi2_ppf(1 - alpha / m, 3),
    )


def _subset(model: MeasurementModel, keep: np.ndarray, face: np.ndarray | None = None
            ) -> MeasurementModel:
    o = model.obs
    sub = ObservationSet(o.joints_deg[keep], (o.face if face is None else face)[keep],
                         o.water_path_mm[keep])
    return build_model(model.robot, model.mount, model.block, sub, model.layout.options)


def _refit_passes(model: MeasurementModel) -> tuple[bool, _Fit | None]:
    try:
        x0 = model.initial_guess()
        f = _fit(model, x0, at_x0=_check_at(model, x0)[1])
    except IdentificationError:
        return False, None
    return _tests(f, model.layout.options.gross_error_alpha).passed, f


def _describe_outlier(model: MeasurementModel, i: int, loo: MeasurementModel, x_loo: Array,
                      x_full: Array) -> str:
    """What observation i reads against the fit without it, in deg and mm."""
    x = x_full.copy()
    for name, j in model.layout.index.items():
        if name in loo.layout.index:
            x[j] = x_loo[loo.layout.index[name]]
    res = model.physical_residuals(x)[i]
    o = model.layout.options
    parts = []
    ang = float(np.hypot(res[0], res[1]))
    if ang > 3 * o.angle_sigma_deg:
        parts.append(f"its beam is {ang:.3g} deg from normal to face {model.obs.face[i]} "
                     f"({ang / o.angle_sigma_deg:.0f} sigma)")
    if abs(res[2]) > 3 * o.distance_sigma_mm:
        # r3 = n.p - c - s L: a path read long gives a negative residual.
        parts.append(f"its water path reads {abs(res[2]):.3g} mm "
                     f"{'longer' if res[2] < 0 else 'shorter'} than the fit predicts "
                     f"({abs(res[2]) / o.distance_sigma_mm:.0f} sigma)")
    return " and ".join(parts) or "its residuals are large against the others"


def _screen(model: MeasurementModel, fit: _Fit, t: _Tests) -> GrossError:
    """Find the one observation that explains a failed test, and what is wrong with it:
    leave each out in turn (most suspect first); if the rest then pass, try it with each
    other observed face's label."""
    o = model.layout.options
    m = len(model.obs)
    dof = fit.dof
    if t.variance_factor > t.upper:
        figure = (f"variance factor {t.variance_factor:.3g} above the chi-square limit "
                  f"{t.upper:.3g} for {dof} degrees of freedom")
    else:
        worst = int(np.argmax(t.per_observation))
        figure = (f"observation {worst}'s test statistic {t.per_observation[worst]:.3g} "
                  f"above the chi-square limit {t.per_observation_limit:.3g} (3 dof)")
    faces = sorted({int(k) for k in model.obs.face})
    for i in np.argsort(-t.per_observation):
        i = int(i)
        keep = np.arange(m) != i
        loo = _subset(model, keep)
        ok, f_loo = _refit_passes(loo)
        if not ok or f_loo is None:
            continue
        label = int(model.obs.face[i])
        for k in faces:
            if k == label:
                continue
            relabelled = model.obs.face.copy()
            relabelled[i] = k
            ok_k, f_k = _refit_passes(_subset(model, np.ones(m, bool), relabelled))
            if ok_k and f_k is not None:
                return GrossError(
                    f"observation {i} is labelled face {label} but fits face {k}: a "
                    f"mislabelled face ({figure}; {f_k.variance_factor:.3g} with it "
                    f"relabelled); correct its face and solve again",
                    observation=i, kind="mislabelled face", variance_factor=t.variance_factor,
                    limit=t.upper, fits_face=k,
                )
        what = _describe_outlier(model, i, loo, f_loo.x, fit.x)
        return GrossError(
            f"observation {i} (face {label}) is an outlier: {what} ({figure}; "
            f"{f_loo.variance_factor:.3g} without it); remeasure it or leave it out",
            observation=i, kind="outlier", variance_factor=t.variance_factor, limit=t.upper,
        )
    return GrossError(
        f"the model does not fit the observations: {figure} (alpha {o.gross_error_alpha:g}),"
        " and no single observation explains it; check the cell's robot, holder and block "
        f"and the assumed sigmas (angle {o.angle_sigma_deg:g} deg, distance "
        f"{o.distance_sigma_mm:g} mm)",
        observation=None, kind="misfit", variance_factor=t.variance_factor, limit=t.upper,
    )


@dataclass
class _Fixed:
    """What the extended identification fixed at nominal (or left to the others)."""

    priors: dict[str, float] = field(default_factory=dict)  # name: prior range, internal
    sentences: list[str] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)


def _transfer(src: MeasurementModel, x: Array, dst: MeasurementModel) -> Array:
    """A parameter vector of `src` in `dst`'s layout (nominal where src has none)."""
    same_faces = all(f"face_{k}_offset" in src.layout.index for k in dst.layout.faces)
    y = dst.nominal() if same_faces else dst.initial_guess()
    y[:6] = x[:6]
    for name, j in dst.layout.index.items():
        if name.startswith("dh_") or name.startswith(("block_tilt", "squint_")):
            y[j] = 0.0
        i = src.layout.index.get(name)
        if i is not None:
            y[j] = x[i]
    return y


def _start_vector(model: MeasurementModel, start: CalibrationResult) -> Array:
    """`start`'s estimate in `model`'s layout (internal units)."""
    values = {p.name: p.value for p in start.parameters}
    names = model.layout.names
    if not set(names) <= set(values):
        raise ValueError(f"start: the result has no {sorted(set(names) - set(values))}")
    return np.array([values[n] / model.layout.report_scale(n) for n in names])


def _reduce(model: MeasurementModel, full: MeasurementModel, x_full: Array
            ) -> tuple[IdentificationOptions, _Fixed]:
    """The identifiable set at x_full: offsets first, then the block, tool and water
    (faces, squint, sound speed, levelling), then the D-H deltas."""
    names = full.layout.names
    # a parameter with a prior is always estimated (its prior determines what the
    # observations leave open): not pivoted, never fixed
    with_prior = {full.layout.names[i] for i in full.layout.prior_rows()[0]}
    stages = [names[:6], [n for n in names[6:] if not n.startswith("dh_")
                          and n not in with_prior],
              [n for n in names if n.startswith("dh_")]]
    _, J = full.evaluate(x_full)
    assert J is not None
    ident = identifiable_set(J, names, full.layout.prior(), stages)
    opts = _kept_options(model, full, set(ident.kept))
    prior = dict(zip(names, full.layout.prior(), strict=True))
    top = int(np.argmax(model.block.normals[:, 2]))
    fixed = _Fixed(kept=ident.kept)
    for name, info, partners in ident.dropped:
        if name.startswith("face_"):
            continue  # never dropped in practice: a face is the only one seeing its plane
        fixed.sentences.append(explain_dropped(name, info, partners, top))
        if name.startswith("lost_motion_j") and _gravity_held(model, int(name[-1]) - 1):
            # gravity holds the gear on one flank at every reading: the zero found is the
            # arm's under its own load, which the cell's own motions see too (no term)
            fixed.sentences[-1] += ("; gravity holds the gear on that flank at every "
                                    "pose: the zero found is the one the arm works at")
            continue
        fixed.priors[name] = float(prior[name])
    return opts, fixed


def _kept_options(model: MeasurementModel, full: MeasurementModel, kept: set[str]
                  ) -> IdentificationOptions:
    """The plain options of the extended model's unknowns reduced to `kept` (a squint
    with a prior is kept whatever the pivoting: _reduce does not pivot it)."""
    o = full.layout.options
    with_prior = {full.layout.names[i] for i in full.layout.prior_rows()[0]}
    return replace(
        model.layout.options, extended=False,
        dh_parameters=tuple(n for n in ALL_DH if n in kept),
        estimate_block_tilt=tuple(a for a in o.estimate_block_tilt if f"block_tilt_{a}" in kept),
        estimate_squint_in_plane=o.estimate_squint_in_plane and (
            "squint_in_plane" in kept or "squint_in_plane" in with_prior),
        estimate_sound_speed=o.estimate_sound_speed and "sound_speed_scale" in kept,
        estimate_compliance=tuple(j for j in o.estimate_compliance
                                  if f"compliance_j{j}" in kept),
        estimate_lost_motion=tuple(j for j in o.estimate_lost_motion
                                   if f"lost_motion_j{j}" in kept),
    )


def _gravity_held(model: MeasurementModel, j: int) -> bool:
    """Whether the robot model's gravity torque holds joint j's gear on one flank at
    every observation (uscald.compliance.APPROACH_TORQUE_NM and more, one sign)."""
    if model.robot.gravity is None:
        return False
    tau = model.gravity_torques_nm()[:, j]
    return bool(np.all(np.abs(tau) > APPROACH_TORQUE_NM)
                and (np.all(tau > 0) or np.all(tau < 0)))


def _identify_extended(model: MeasurementModel, start: CalibrationResult | None = None
                       ) -> tuple[CalibrationResult, _Fit]:
    """The offsets with every D-H delta, the levelling, the squint and the sound speed,
    reduced to what these observations identify (docs/method.md, section 11): a first
    fit of the plain model gives the point; there the prior-scaled Jacobian of the whole
    set is pivoted (identification.observability.identifiable_set); the kept set is
    fitted, and the reduction repeated once at that solution.

    With `start` (a result of an extended identification of these observations: the
    weights' re-estimation), its identifiable set and estimate replace the plain fit's
    set and point: the reduction is then judged at the solution of that set, as the
    cold path's second reduction is, and the set refitted only if it changes. A
    departure from the cold path (issue 21): that one's plain fit and first reduced fit
    only lead to the settled set; the weights' re-estimations move the minimum little
    (a few of its sigmas), so the previous set's fit from the previous estimate is
    already the settled one's (tests/test_solver_warm.py holds the two to each other).
    The plain model's observability check is then not repeated (these observations
    passed it; the reduced set's is checked at its solution, _identify).
    """
    o = model.layout.options
    tilt = tuple(a for a in ("x", "y") if a not in o.estimate_block_tilt)
    full_opts = replace(o, extended=False, dh_parameters=ALL_DH,
                        estimate_block_tilt=o.estimate_block_tilt + tilt)
    full = _rebuild(model, full_opts)
    if start is None or not start.identifiable:
        # (the plain model without the lost motion: a joint approached on one flank
        # throughout makes it the offset's, which only the reduction can tell)
        plain = _rebuild(model, replace(o, extended=False, estimate_lost_motion=()))
        x0 = plain.initial_guess()
        x = _fit(plain, x0, PLAIN_TOL, PLAIN_STEP_TOL_SIGMA, _check_at(plain, x0)[1]).x
        src = plain
        opts, fixed = _reduce(model, full, _transfer(src, x, full))
    else:
        # (the previous set: its lost motions and its squints with their priors)
        opts = _kept_options(model, full, set(start.identifiable))
        src = _rebuild(model, opts)
        x = _start_vector(src, start)
    fit: _Fit | None = None
    for _ in range(2):
        reduced = _rebuild(model, opts)
        fit = _fit(reduced, _transfer(src, x, reduced))
        x = fit.x
        src = reduced
        opts2, fixed = _reduce(model, full, _transfer(src, x, full))
        if opts2 == opts:
            break
        opts = opts2
        fit = None
    # the set settled: its fit is the solution (fitting it again from there moved the
    # estimate by 1e-10 of a sigma, and cost a tenth of the solve)
    if fit is None:
        reduced = _rebuild(model, opts)
    return _identify(reduced, _transfer(src, x, reduced), fixed, fit)


def fitted_options(options: IdentificationOptions, result: CalibrationResult
                   ) -> IdentificationOptions:
    """The options of the layout `result` was computed with: an extended result's
    identifiable set as plain options (for a model of the same parameters)."""
    if not result.identifiable:
        return options
    kept = set(result.identifiable)
    return replace(
        options, extended=False,
        dh_parameters=tuple(n for n in ALL_DH if n in kept),
        estimate_block_tilt=tuple(a for a in BLOCK_TILT_AXES if f"block_tilt_{a}" in kept),
        estimate_squint_in_plane="squint_in_plane" in kept,
        estimate_squint_out_of_plane="squint_out_of_plane" in kept,
        estimate_sound_speed="sound_speed_scale" in kept,
        estimate_compliance=tuple(j for j in options.estimate_compliance
                                  if f"compliance_j{j}" in kept),
        estimate_lost_motion=tuple(j for j in options.estimate_lost_motion
                                   if f"lost_motion_j{j}" in kept),
    )


def _rebuild(model: MeasurementModel, options: IdentificationOptions) -> MeasurementModel:
    # (the gravity torques at the readings, for the lost motion's flanks and the sag:
    # once for all the layouts of one solve)
    tau = None if model.robot.gravity is None else model.gravity_torques_nm()
    return MeasurementModel(model.robot, model.mount, model.block, model.obs,
                            ParameterLayout(model.layout.faces, options), torques_nm=tau)


def _systematic(model: MeasurementModel, fit: _Fit, sources: dict[str, float]
                ) -> dict[str, Array]:
    """Each source's effect on the parameters (rad, mm, 1: all of the layout's; the
    offsets are the first six) when it sits at its tolerance's standard deviation
    (uniform: tolerance / sqrt(3)): the fit's sensitivity -(J^T J + P)^-1 J^T j_p, with
    j_p the source's column at the solution and P the priors' information (the fit's
    own response: without it a direction the priors alone determine, joint 6 with the
    squint, would carry an arbitrary share)."""
    if not sources:
        return {}
    o = model.layout.options
    names = list(sources)
    axes = tuple(a for a in BLOCK_TILT_AXES
                 if a in o.estimate_block_tilt or f"block_tilt_{a}" in names)
    joints = {int(n[len("compliance_j"):]) for n in names if n.startswith("compliance_j")}
    lost = {int(n[len("lost_motion_j"):]) for n in names if n.startswith("lost_motion_j")}
    sup = _rebuild(model, replace(
        o, estimate_squint_out_of_plane=True, estimate_block_tilt=axes,
        dh_parameters=tuple(n for n in ALL_DH if n in o.dh_parameters or n in names),
        estimate_compliance=tuple(sorted(set(o.estimate_compliance) | joints)),
        estimate_lost_motion=tuple(sorted(set(o.estimate_lost_motion) | lost))))
    _, Js = sup.evaluate(_transfer(model, fit.x, sup))
    assert Js is not None
    cols = Js[:, [sup.layout.index[n] for n in names]]
    sens = -fit.solve(cols)  # d(parameters)/d(source), the priors' rows with it
    return {n: sens[:, i] * sources[n] / np.sqrt(3.0) for i, n in enumerate(names)}


def _identify(model: MeasurementModel, x0: Array | None = None,
              fixed: _Fixed | None = None, fit: _Fit | None = None
              ) -> tuple[CalibrationResult, _Fit]:
    """The result of the fit from x0 (or of `fit`, one of this layout ending at x0), and
    that fit."""
    layout = model.layout
    o = layout.options
    n = len(layout)
    x0 = model.initial_guess() if x0 is None else x0
    if fit is None:
        warns, at_x0 = _check_at(model, x0)
        fit = _fit(model, x0, at_x0=at_x0)
    else:
        # a given fit ends at x0: the check at x0 is the one at the solution below
        warns = _check_structure(model)
    x, J, sol = fit.x, fit.J, fit.sol
    # Observability where it matters: at the solution, with the prior ranges (and the
    # priors' information).
    report = analyse(with_prior_rows(layout, J), layout.names, layout.prior())
    _raise_unobservable(report.unobservable, n)
    dof = fit.dof
    s2 = fit.variance_factor
    t = _tests(fit, o.gross_error_alpha)
    if not t.passed:
        raise _screen(model, fit, t)
    if s2 < t.lower:
        # Only pessimistic sigmas (the device search stops ~3x finer than 0.01 deg): the
        # sigmas below are scaled by s^2, so they are right; the test is still sound.
        warns.append(
            f"variance factor {s2:.3g} below the chi-square bound {t.lower:.3g} for {dof} "
            f"degrees of freedom: the observations are better than the assumed sigmas "
            f"(angle {o.angle_sigma_deg:g} deg, distance {o.distance_sigma_mm:g} mm)"
        )
    idx, sg = layout.prior_rows()
    # With priors (the squints' tolerances): the information of the observations, at
    # their variance factor, plus the priors' (known absolutely, not scaled by it):
    # C = (J^T J / s^2 + P)^-1 (Koch, Parameter Estimation and Hypothesis Testing in
    # Linear Models, 1999, section 3.4, prior information). Without: s^2 (J^T J)^-1,
    # from the SVD the tests took.
    info: Array | None = None
    if idx.size:
        info = prior_information(layout, J, s2)
        cov: Array = np.asarray(np.linalg.inv(info), dtype=float)
        cov_ref: Array = np.asarray(np.linalg.inv(
            prior_information(layout, J, refusal_variance_factor(s2))), dtype=float)
    else:
        _, sv, Vt = fit.svd
        cov_unit = (Vt.T / sv**2) @ Vt  # a-priori (whitened) cofactor
        cov = cov_unit * s2
        cov_ref = cov_unit * refusal_variance_factor(s2)
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    # Prior-limited: a parameter the observations narrow less than MIN_INFORMATION-fold
    # below its prior (the out-of-plane squint beside joint 6, without a reversal). The
    # offsets' measured part is then their sigma with it held at its estimate (what the
    # observations determine: the combination), the rest its prior's share.
    limited = [int(i) for i, s_p in zip(idx, sg, strict=True)
               if sigma[i] > s_p / MIN_INFORMATION]
    sigma_measured, prior_effects = _prior_split(cov, info, limited, layout.names)
    # (the prior-limited columns held: the design's condition for what it determines)
    free = [i for i in range(n) if i not in limited]
    unit_norm = analyse(J[:, free], [layout.names[i] for i in free])
    cond_ref = _conditional(cov_ref, np.asarray(np.linalg.inv(cov_ref), dtype=float)
                            if limited else None, limited)
    # The systematic part: what is known only within a tolerance (the cell's stated
    # ones, the parameters the extended reduction fixed at nominal) moves the offsets by
    # the fit's sensitivity; added to the noise's sigma in quadrature.
    sources = {}
    if o.squint_out_of_plane_tol_deg > 0 and "squint_out_of_plane" not in layout.index:
        sources["squint_out_of_plane"] = float(np.radians(o.squint_out_of_plane_tol_deg))
    if o.block_yaw_tol_deg > 0 and "block_tilt_z" not in layout.index:
        sources["block_tilt_z"] = float(np.radians(o.block_yaw_tol_deg))
    if fixed is not None:
        sources.update(fixed.priors)
    full_effects = _systematic(model, fit, sources)
    effects = {k: v[:6] for k, v in full_effects.items()}
    effects.update(prior_effects)
    sys_rad = np.sqrt(sum((e**2 for e in effects.values()), np.zeros(6)))
    sigma_random = sigma_measured
    sigma[:6] = np.hypot(sigma_random, sys_rad)
    _refuse_unknown_offsets(layout.names, cond_ref, report, o.max_offset_sigma_deg)
    for g, frac in zip(report.weak, report.weak_fraction, strict=True):
        warns.append(f"weakly observed (a-priori sigma {100 * frac:.0f} % of its prior "
                     "range): " + explain(g, coaxial_tool=False))
    if len(layout.faces) == 1:
        warns.append(f"only face {layout.faces[0]} was observed: the offsets rest on one "
                     "plane; the paper's protocol (section 4.3) uses all three faces")
    offsets = np.degrees(x[:6])
    beyond = np.flatnonzero(np.abs(offsets) > o.max_offset_deg)
    if beyond.size:
        j = int(beyond[0])
        raise IdentificationError(
            f"joint {j + 1}'s offset {offsets[j]:.3f} deg is beyond the controller's "
            f"correction limit of {o.max_offset_deg:g} deg: check the robot model and the "
            "taught poses"
        )
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sigma, sigma)
    iu, ju = np.triu_indices(n, 1)  # (row by row, as the pairs are listed)
    c = corr[iu, ju]
    high = np.isfinite(c) & (np.abs(c) > CORRELATION_REPORTED)
    pairs = [(layout.names[i], layout.names[j], float(v))
             for i, j, v in zip(iu[high], ju[high], c[high], strict=True)]
    if not sol.success:
        warns.append(f"solver stopped without converging: {sol.message}")
    params = [
        Parameter(name, float(x[i] * layout.report_scale(name)),
                  float(sigma[i] * layout.report_scale(name)), layout.unit(name))
        for i, name in enumerate(layout.names)
    ]
    beam = _beam_estimate(model, x, cov, sigma, limited, full_effects)
    beam_offsets = np.zeros(0)
    beam_sigma = np.zeros(0)
    if beam is not None:
        beam_offsets = np.degrees(x[:6])
        beam_offsets[5] = beam.j6_beam_deg
        beam_sigma = np.degrees(sigma[:6])
        beam_sigma[5] = beam.j6_beam_sigma_deg
    # a compliance the reduction fixed at its nominal value: reported at it, with its
    # prior's sigma (the sag the verification commands against is the fit's)
    nominal = np.asarray(o.compliance_nominal_deg_knm, dtype=float)
    for name, prior in ({} if fixed is None else fixed.priors).items():
        if name.startswith("compliance_j"):
            j = int(name[len("compliance_j"):]) - 1
            params.append(Parameter(name, float(nominal[j]) if j < len(nominal) else 0.0,
                                    float(np.degrees(prior) / np.sqrt(3.0)), "deg/kNm"))
    return CalibrationResult(
        method="exact",
        offsets_deg=offsets,
        offset_sigma_deg=np.degrees(sigma[:6]),
        parameters=params,
        # The reported condition number keeps its unit-norm scaling: the cells' checks
        # (RunChecks.max_condition_number) are set on it; the prior-scaled one decides.
        singular_values=unit_norm.singular_values,
        condition_number=unit_norm.condition_number,
        prior_condition_number=report.condition_number,
        correlations=pairs,
        residuals=model.physical(fit.r),  # (the fit's: those at x)
        variance_factor=s2,
        warnings=warns,
        n_observations=len(model.obs),
        iterations=int(sol.nfev),
        degrees_of_freedom=dof,
        offset_sigma_random_deg=np.degrees(sigma_random),
        offset_sigma_systematic_deg=np.degrees(sys_rad),
        systematic_sources_deg={k: [float(v) for v in np.degrees(e)]
                                for k, e in effects.items()},
        identifiable=[] if fixed is None else list(layout.names),
        not_identifiable=_tolerance_sentences(o, effects, beam)
        + ([] if fixed is None else list(fixed.sentences)),
        beam=beam,
        beam_offsets_deg=beam_offsets,
        beam_offset_sigma_deg=beam_sigma,
    ), fit


def beam_azimuth_rad(mount: TransducerMount, in_plane_rad: float, out_of_plane_rad: float
                     ) -> float:
    """The squinted beam's azimuth about joint 6's axis (flange z) less the nominal
    beam's: the turn of joint 6 that the squint amounts to (exactly the out-of-plane
    squint for a beam at right angles to the axis)."""
    u = mount.squinted_beam(in_plane_rad, out_of_plane_rad)
    u0 = mount.beam
    d = np.arctan2(u[1], u[0]) - np.arctan2(u0[1], u0[0])
    return float(np.pi - np.mod(np.pi - d, 2 * np.pi))


def _beam_estimate(model: MeasurementModel, x: Array, cov: Array, sigma: Array,
                   limited: list[int], effects: dict[str, Array]) -> BeamEstimate | None:
    """The beam's direction with the zero (docs/method.md, section 13): joint 6's offset
    for the beam, delta_6 + az(psi, chi), and its sigma, g^T C g from the whole
    covariance (g its gradient in delta_6, psi, chi: central differences of the
    azimuth) with the stated tolerances' effects on it (g . e, `effects` on all the
    parameters) in quadrature; None where the out-of-plane squint is not estimated."""
    idx = model.layout.index
    if "squint_out_of_plane" not in idx:
        return None
    i_chi = idx["squint_out_of_plane"]
    i_psi = idx.get("squint_in_plane")
    psi = float(x[i_psi]) if i_psi is not None else 0.0
    chi = float(x[i_chi])
    mount = model.mount
    az = beam_azimuth_rad(mount, psi, chi)
    h = 1e-7
    g = np.zeros(len(x))
    g[5] = 1.0
    g[i_chi] = (beam_azimuth_rad(mount, psi, chi + h) - beam_azimuth_rad(mount, psi, chi - h)
                ) / (2 * h)
    if i_psi is not None:
        g[i_psi] = (beam_azimuth_rad(mount, psi + h, chi)
                    - beam_azimuth_rad(mount, psi - h, chi)) / (2 * h)
    beam_var = max(float(g @ cov @ g), 0.0) + sum(float(g @ e) ** 2 for e in effects.values())
    beam_sigma = float(np.sqrt(beam_var))
    u = mount.squinted_beam(psi, chi)
    tool = rotvec_to_matrix(np.array([[0.0, 0.0, -az]]))[0] @ u
    deg = float(np.degrees(1.0))
    return BeamEstimate(
        in_plane_deg=psi * deg,
        in_plane_sigma_deg=float(sigma[i_psi]) * deg if i_psi is not None else 0.0,
        out_of_plane_deg=chi * deg, out_of_plane_sigma_deg=float(sigma[i_chi]) * deg,
        j6_beam_deg=float(x[5] + az) * deg, j6_beam_sigma_deg=beam_sigma * deg,
        j6_zero_deg=float(x[5]) * deg, j6_zero_sigma_deg=float(sigma[5]) * deg,
        zero_determined=i_chi not in limited, beam_flange=u, tool_beam=tool,
        reversal=model.layout.options.reversal if model.turned else None)


def _tolerance_sentences(o: IdentificationOptions, effects: dict[str, Array],
                         beam: BeamEstimate | None = None) -> list[str]:
    """What the stated tolerances stand for, in words, with their share of the sigmas."""
    out = []
    if beam is not None:
        out.append(beam_sentence(beam))
    elif "squint_out_of_plane" in effects:
        e = float(np.degrees(np.max(np.abs(effects["squint_out_of_plane"]))))
        out.append("the beam's out-of-plane squint is joint 6's offset to every reading: "
                   "joint 6 is found relative to the beam's azimuth; the holder's "
                   f"certificate ({o.squint_out_of_plane_tol_deg:g} deg) adds {e:.2g} deg "
                   "to its sigma")
    if "block_tilt_z" in effects:
        e = float(np.degrees(np.max(np.abs(effects["block_tilt_z"]))))
        out.append("the block's yaw is joint 1's offset to every reading: joint 1 is found "
                   f"relative to the block; the fixture's tolerance ({o.block_yaw_tol_deg:g} "
                   f"deg) adds {e:.2g} deg to its sigma")
    return out


def _conditional(cov: Array, info: Array | None, fixed: list[int]) -> Array:
    """The covariance with the parameters `fixed` held at their estimate: the inverse of
    the information's block of the others (a zero row and column for the fixed ones)."""
    if not fixed or info is None:
        return cov
    keep = np.setdiff1d(np.arange(cov.shape[0]), fixed)
    out: Array = np.zeros_like(cov)
    out[np.ix_(keep, keep)] = np.linalg.inv(info[np.ix_(keep, keep)])
    return out


def _prior_split(cov: Array, info: Array | None, limited: list[int], names: list[str]
                 ) -> tuple[Array, dict[str, Array]]:
    """The offsets' measured sigma (rad: with the prior-limited parameters held) and each
    such parameter's share of their variance (rad, per joint: what it adds to the
    measured part, the sigma with it alone held)."""
    total = np.clip(np.diag(cov)[:6], 0.0, None)
    if not limited or info is None:
        return np.sqrt(total), {}
    measured = np.clip(np.diag(_conditional(cov, info, limited))[:6], 0.0, None)
    shares = {names[i]: np.sqrt(np.clip(
        total - np.diag(_conditional(cov, info, [i]))[:6], 0.0, None)) for i in limited}
    return np.sqrt(measured), shares


def beam_sentence(beam: BeamEstimate) -> str:
    """What the fit knows of the beam and of joint 6's zero, in words."""
    head = (f"the beam's direction is determined: joint 6 for the beam (its offset with the "
            f"out-of-plane squint, {beam.out_of_plane_deg:+.4f} deg) {beam.j6_beam_deg:+.4f} "
            f"+- {beam.j6_beam_sigma_deg:.2g} deg; ")
    if beam.zero_determined:
        how = f" (the {beam.reversal} reversal separates them)" if beam.reversal else ""
        return head + (f"joint 6's mechanical zero {beam.j6_zero_deg:+.4f} +- "
                       f"{beam.j6_zero_sigma_deg:.2g} deg and the squint "
                       f"{beam.out_of_plane_deg:+.4f} +- {beam.out_of_plane_sigma_deg:.2g} deg "
                       f"each determined{how}")
    if beam.reversal == "flange":
        fix = ("the holder indexed 180 deg on the flange turns about joint 6's own axis and "
               "cannot separate them: turn the transducer 180 deg in its holder instead "
               "(reversal \"transducer\")")
    else:
        fix = ("to separate them, measure again with the transducer turned 180 deg in its "
               "holder (a reversal: the squint reverses, joint 6 does not), or state a "
               "tighter certificate (transducer.squint_out_of_plane_tol_deg)")
    return head + (f"joint 6's mechanical zero alone is known to {beam.j6_zero_sigma_deg:.2g} "
                   "deg only (1 sigma: the squint's certificate, which these observations "
                   f"cannot tell from joint 6); {fix}")


def refusal_variance_factor(s2: float) -> float:
    """The variance factor the refusal of an offset on its sigma is judged at: at least 1
    (one below 1 may be luck of the draw, and must not pass an offset the design cannot
    determine); above 1 the estimate's own."""
    return max(float(s2), 1.0)


def _refuse_unknown_offsets(names: list[str], cov_ref: Array,
                            report: ObservabilityReport, limit_deg: float) -> None:
    """Refuse an offset whose sigma exceeds the limit. The sigma is taken at a variance
    factor of at least 1 (`cov_ref`): one below 1 may be luck of the draw, and must not
    pass an offset the design cannot determine. With the prior-limited parameters held
    (`cov_ref` conditional): joint 6's is then the beam's (its combination with the
    out-of-plane squint), refused where that is undetermined."""
    sig = np.degrees(np.sqrt(np.clip(np.diag(cov_ref)[:6], 0, None)))
    bad = [j for j in range(6) if not sig[j] <= limit_deg]
    if not bad:
        return
    offs = [f"offset_j{j + 1}" for j in bad]
    groups = [g for g in report.weak if set(g) & set(offs)]
    why = "; ".join(explain(g, coaxial_tool=False) for g in groups) or (
        "add poses that move the joints involved and use all three faces")
    listed = ", ".join(f"joint {j + 1}'s offset (sigma {sig[j]:.3g} deg)" for j in bad)
    raise UnobservableError(
        f"not determined by these observations: {listed}, above the limit of "
        f"{limit_deg:g} deg; {why}",
        sorted(set(offs) | {p for g in groups for p in g}),
    )


def predicted_height_sigma_mm(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    observations: list[Observation],
    options: IdentificationOptions,
    result: CalibrationResult,
    readings_deg: Array,
    face: int,
) -> Array:
    """1 sigma of the transducer face's height above face `face` (n . p - c, the distance
    residual's geometric part, eq. 6's plane) at new encoder readings (n, 6), from the
    fit's whole covariance: the offsets with every other parameter it estimated (D-H
    deltas, the face's position, the levelling) and their correlations. `options` are
    those the result was computed with (identify_weighted's). The offsets' sigmas alone
    leave the correlations out: with an extended fit they overstate the height's sigma."""
    opts = fitted_options(options, result)
    q = np.atleast_2d(np.asarray(readings_deg, dtype=float))
    # the reading's own water path does not enter the height (any value within range)
    L = 0.5 * (mount.water_path_min_mm + mount.water_path_max_mm)
    new = [Observation(row, face, L) for row in q]
    model = build_model(robot, mount, block, [*observations, *new], opts)
    names = [p.name for p in result.parameters]
    if list(model.layout.names) != names:
        raise ValueError("predicted_height_sigma_mm: the observations are not the result's")
    x = np.array([p.value / model.layout.report_scale(p.name) for p in result.parameters])
    _, J = model.evaluate(x)
    assert J is not None
    n_fit = 3 * len(observations)
    Jf = J[:n_fit]
    cov = np.linalg.pinv(Jf.T @ Jf) * result.variance_factor
    g = J[n_fit:].reshape(len(new), 3, -1)[:, 2, :] * opts.distance_sigma_mm  # un-whitened
    if "sound_speed_scale" in model.layout.index:
        g[:, model.layout.index["sound_speed_scale"]] = 0.0  # the -s L term: the reading's
    out: Array = np.sqrt(np.einsum("ni,ij,nj->n", g, cov, g))
    return out
