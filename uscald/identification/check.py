"""The zero check's statistics: has the arm's zero moved since its last calibration?

Pure math. The last calibration is a fitted parameter vector x (the offsets, the faces,
the squint, the sound speed, the levelling, any D-H deltas) with its covariance C, in
the frame of the readings it was measured in (the correction the controller held then).
A check measures a handful of normal-incidence observations with the correction the
controller holds now; each reading is moved into the calibration's frame first (the
correction's change is a change of every reading: true = reading + offset).

Under "nothing moved" the whitened residuals r of the check's observations at x are
zero-mean with covariance

    V = I + J C J^T

(the measurement noise, whitened by the calibration's estimated sigmas, plus the
calibration's own uncertainty propagated through the check's Jacobian J), so that, with
the sound speed fitted again (the water's temperature, read to 0.1 K, drifts between the
calibration and the check: a nuisance of every test and fit),

    T = r^T V^-1 r  ~  chi-square with 3 m - 1 degrees of freedom

for m observations. The check fails at false-alarm rate alpha when T exceeds the chi-square
quantile 1 - alpha. When it fails, small generalised least-squares fits on top of the
last model say what moved: the block (a translation of the block frame: the three faces'
offsets) or the six joints' zero (their change d with its covariance (A^T V^-1 A)^-1, A
the offsets' columns), with the block's translation as nuisance where that alone
explains the residuals (a shift of the block changes only the water paths, which small
turns of the joints mimic). The joints' estimate is the change of the offset a new
calibration would find (true angle = reading + offset + change).

A change of joint 1's zero and a turn of the block about the vertical are the same
rotation for every observation of this kind (identification.exact's systematic
sources): the check names J1 for either.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.exact import build_model, fitted_options, prior_information
from uscald.identification.model import (
    IdentificationOptions,
    MeasurementModel,
    ParameterLayout,
    with_dh_deltas,
)
from uscald.identification.observations import (
    JOINT_NAMES,
    CalibrationResult,
    Observation,
    ObservationSet,
)
from uscald.identification.sequential import ProvisionalZero
from uscald.kinematics import Array, RobotModel


class Verdict(StrEnum):
    UNCHANGED = "unchanged"
    MOVED = "moved"
    INCONCLUSIVE = "inconclusive"


# The share of the false-alarm rate a fit on top of the last model is judged at (whether
# the joints' change, or the block's shift, explains what the first test found).
FIT_ALPHA_SHARE = 0.1
# The Prometheus encoding of a verdict (uscald_zero_check_verdict; docs/check.md).
VERDICT_CODE = {Verdict.UNCHANGED: 0, Verdict.MOVED: 1, Verdict.INCONCLUSIVE: 2}


@dataclass(frozen=True)
class ReferenceModel:
    """The last calibration as the check predicts with: the fitted parameters `x`
    (internal units: rad, mm, 1) of the layout `options` and `faces` describe, their
    covariance, and the correction (model convention, deg) its readings were taken with."""

    robot: RobotModel
    mount: TransducerMount
    block: CalibrationBlock
    options: IdentificationOptions  # the fitted layout, with the run's estimated sigmas
    faces: tuple[int, ...]
    names: tuple[str, ...]
    x: Array
    covariance: Array
    correction_deg: Array
    taught: tuple[Observation, ...]  # the calibration's taught observations (its frame)
    # its normal-incidence echo (%FSH, its first observation's), None where not known
    echo_amplitude_pct: float | None = None
    # the calibration's other observations (its frame): where the check's poses are chosen
    measured: tuple[Observation, ...] = ()

    def layout(self) -> ParameterLayout:
        return ParameterLayout(list(self.faces), self.options)

    def model(self, observations: list[Observation]) -> MeasurementModel:
        return MeasurementModel(self.robot, self.mount, self.block,
                                ObservationSet.of(observations), self.layout())

    def shift_deg(self, correction_now_deg: Array) -> Array:
        """What the correction's change since the calibration added to every reading."""
        out: Array = np.asarray(correction_now_deg, dtype=float) - self.correction_deg
        return out

    def offsets_now_deg(self, correction_now_deg: Array) -> Array:
        """The last model's offsets against the readings with the correction held now
        (zero where the calibration's correction was applied)."""
        out: Array = np.degrees(self.x[:6]) - self.shift_deg(correction_now_deg)
        return out


def reference_model(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    observations: list[Observation],
    weights: IdentificationOptions,
    result: CalibrationResult,
    correction_deg: Array,
    taught: int = 3,
    echo_amplitude_pct: float | None = None,
) -> ReferenceModel:
    """The reference of a check from a calibration: its observations (the first `taught`
    of them the taught poses), the options with the sigmas it estimated
    (identify_weighted's) and its result. The covariance is the fit's, the noise's part:
    s^2 (J^T J)^-1, or with the squints' priors (J^T J / s^2 + P)^-1 as the fit took them
    (exact.prior_information). Without the priors the direction joint 6 and the
    out-of-plane squint share is unbounded, and the aim's estimate (prediction_zero)
    wandered along it by degrees, its searches started that far off. What is known only
    within a tolerance and not estimated (the block's yaw) biases the check's predictions
    as it biases the calibration's readings, and cancels."""
    opts = fitted_options(weights, result)
    model = build_model(robot, mount, block, observations, opts)
    names = tuple(model.layout.names)
    if list(names) != [p.name for p in result.parameters]:
        raise ValueError("reference_model: the observations are not the result's")
    x = np.array([p.value / model.layout.report_scale(p.name) for p in result.parameters])
    _, J = model.evaluate(x)
    assert J is not None
    # (a pseudo-inverse: without priors, J^T J / s^2 may be singular)
    cov: Array = np.asarray(np.linalg.pinv(prior_information(
        model.layout, J, float(result.variance_factor))), dtype=np.float64)
    return ReferenceModel(robot, mount, block, opts, tuple(model.layout.faces), names, x,
                          cov, np.asarray(correction_deg, dtype=float),
                          tuple(observations[:taught]), echo_amplitude_pct,
                          tuple(observations[taught:]))


def _aim_columns(ref: ReferenceModel) -> list[int]:
    """The reference's parameters the check's aim re-estimates: all but the D-H deltas,
    the compliance and the lost motion (held at the calibration's values)."""
    return [i for i, n in enumerate(ref.names)
            if not n.startswith(("dh_", "compliance_", "lost_motion_"))]


def aim_parameters(ref: ReferenceModel, zero: ProvisionalZero) -> Array:
    """The last model in full (the reference's layout) with the aim's estimate
    (prediction_zero's) in its place: the parameters normal_incidence_residuals takes."""
    x = ref.x.copy()
    x[_aim_columns(ref)] = zero.x
    return x


def normal_incidence_residuals(ref: ReferenceModel, x: Array, q_deg: Array,
                               face: int) -> Array:
    """(k, 3): at readings q_deg (k, 6) on `face`, the full model's (`x`, the reference's
    layout) beam components along the face's tangents (rad; zero at normal incidence)
    and the transducer face's distance to the plane (mm: the water path times the sound
    speed's scale)."""
    model = ref.model([Observation(q, face, 0.0) for q in np.atleast_2d(q_deg)])
    r, _ = model.evaluate(x, want_jac=False)
    out: Array = r.reshape(-1, 3) / model.w
    return out


def prediction_zero(ref: ReferenceModel, correction_now_deg: Array, change_sigma_deg: float,
                    observations: tuple[Observation, ...] = ()
                    ) -> tuple[RobotModel, ProvisionalZero]:
    """The arm (the nominal one with the calibration's D-H deltas) and the zero the check's
    searches are aimed with, in the frame of the readings now: the last model, its
    covariance widened by `change_sigma_deg` on each offset (what a collision may have
    done), updated by the check's observations so far (a maximum a-posteriori estimate
    with that prior, through the full model: the D-H deltas and the compliance held at
    the calibration's values), so that after a large change the later searches only
    refine."""
    keep = _aim_columns(ref)
    dh = {n: float(ref.x[i]) for i, n in enumerate(ref.names) if n.startswith("dh_")}
    arm = with_dh_deltas(ref.robot, dh)
    opts = replace(ref.options, dh_parameters=(), estimate_compliance=(),
                   estimate_lost_motion=())
    layout = ParameterLayout(list(ref.faces), opts)
    assert list(layout.names) == [ref.names[i] for i in keep]
    x0 = ref.x[keep].copy()
    x0[:6] = np.radians(ref.offsets_now_deg(correction_now_deg))
    P = ref.covariance[np.ix_(keep, keep)].copy()
    P[:6, :6] += np.eye(6) * np.radians(change_sigma_deg) ** 2
    if observations:
        model = ref.model(list(observations))
        full = ref.x.copy()
        L = np.linalg.cholesky(np.linalg.inv(P))  # prior rows: L^T (x - x0)

        def at(x: Array) -> Array:
            full[keep] = x
            return full

        def fun(x: Array) -> Array:
            return np.concatenate([model.evaluate(at(x), want_jac=False)[0],
                                   L.T @ (x - x0)])

        def jac(x: Array) -> Array:
            J = model.evaluate(at(x))[1]
            assert J is not None
            return np.vstack([J[:, keep], L.T])

        from scipy.optimize import least_squares  # (the daemon keeps scipy out: offload)

        sol = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12,
                            max_nfev=50 * len(x0))
        A = jac(sol.x)
        x0, P = np.array(sol.x), np.asarray(np.linalg.inv(A.T @ A), dtype=np.float64)
    return arm, ProvisionalZero(tuple(layout.names), x0, P, opts, len(observations))


@dataclass(frozen=True)
class JointFit:
    """A small fit on top of the last model: the parameters' change, its sigma, and the
    chi-square of what is left with its limit."""

    change: Array  # deg for the joints, mm for the block's faces
    sigma: Array
    statistic: float
    limit: float
    dof: int

    @property
    def passed(self) -> bool:
        return bool(self.statistic <= self.limit)


@dataclass
class CheckResult:
    verdict: Verdict
    reason: str
    statistic: float  # T = r^T V^-1 r
    limit: float  # chi2.ppf(1 - alpha, dof)
    dof: int
    false_alarm_rate: float
    n_observations: int
    # the offsets' change (deg), when the test failed; the block's shift fitted beside it
    # (as nuisance) where that alone explains the residuals (`block.passed`)
    joints: JointFit | None = None
    block: JointFit | None = None  # the faces' offsets' change (mm), when the test failed
    moved_joints: list[str] = field(default_factory=list)
    residuals: Array = field(default_factory=lambda: np.zeros((0, 3)))  # deg, deg, mm

    @property
    def changes_deg(self) -> Array:
        return np.zeros(6) if self.joints is None else self.joints.change

    @property
    def sigma_deg(self) -> Array:
        return np.full(6, np.nan) if self.joints is None else self.joints.sigma

    @property
    def largest_change_deg(self) -> float:
        """The largest estimated change of any joint's zero (0 when none was fitted)."""
        return float(np.max(np.abs(self.changes_deg)))

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "verdict": self.verdict.value, "reason": self.reason,
            "statistic": float(self.statistic), "limit": float(self.limit),
            "degrees_of_freedom": self.dof, "false_alarm_rate": self.false_alarm_rate,
            "n_observations": self.n_observations,
            "changes_deg": dict(zip(JOINT_NAMES, _floats(self.changes_deg), strict=True)),
            "sigma_deg": dict(zip(JOINT_NAMES, _floats(self.sigma_deg), strict=True)),
            "moved_joints": list(self.moved_joints),
            "largest_change_deg": self.largest_change_deg,
            "residuals": [_floats(r) for r in self.residuals],
        }
        if self.block is not None:
            out["block_shift_mm"] = _floats(self.block.change)
            out["block_fit"] = {"statistic": self.block.statistic,
                                "limit": self.block.limit, "passed": self.block.passed}
        if self.joints is not None:
            out["joint_fit"] = {"statistic": self.joints.statistic,
                                "limit": self.joints.limit, "passed": self.joints.passed}
        return out


def _floats(a: Array) -> list[float]:
    return [float(v) for v in np.asarray(a, dtype=float)]


def chi2_limit(alpha: float, dof: int) -> float:
    """The test's threshold: the chi-square quantile 1 - alpha for `dof` degrees of freedom."""
    from scipy.stats import chi2

    return float(chi2.ppf(1.0 - alpha, dof))


def significance_k(alpha: float, n: int = 6) -> float:
    """How many sigmas a joint's change must reach to count: the two-sided normal
    quantile at alpha shared by the n joints (Bonferroni)."""
    from scipy.stats import norm

    return float(norm.ppf(1.0 - alpha / (2.0 * n)))


def _fitted(model: MeasurementModel, x: Array, cols: list[int], Vinv: Array,
            iterations: int = 8) -> Array:
    """x with the parameters `cols` fitted to the check's residuals, weighted by V^-1
    (Gauss-Newton: a collision's change of a degree is not small for the kinematics)."""
    y = x.copy()
    for _ in range(iterations):
        r, J = model.evaluate(y)
        assert J is not None
        A = J[:, cols]
        step = -np.linalg.solve(A.T @ Vinv @ A, A.T @ Vinv @ r)
        y[cols] += step
        if np.max(np.abs(step)) < 1e-9:  # rad, mm, 1
            break
    return y


def _gls(model: MeasurementModel, x: Array, cols: list[int], Vinv: Array, scale: Array,
         alpha: float, nuisance: tuple[int, ...] = ()) -> JointFit:
    """The parameters `cols` (and `nuisance`, fitted beside them, not reported) changed
    from x to fit the check's residuals, weighted by V^-1; reported in the layout's units
    times `scale`, with their sigma and the chi-square of what is left."""
    every = list(cols) + list(nuisance)
    y = _fitted(model, x, every, Vinv)
    r, J = model.evaluate(y)
    assert J is not None
    A = J[:, every]
    k = len(cols)
    cov = np.linalg.inv(A.T @ Vinv @ A)[:k, :k]
    dof = len(r) - len(every)
    stat = float(r @ Vinv @ r)
    return JointFit((y[cols] - x[cols]) * scale, np.sqrt(np.diag(cov)) * scale, stat,
                    chi2_limit(alpha, dof), dof)


def evaluate_check(
    ref: ReferenceModel,
    observations: list[Observation],
    correction_now_deg: Array,
    *,
    false_alarm_rate: float = 0.01,
    min_observations: int = 5,
    planned: int | None = None,
) -> CheckResult:
    """The verdict on the check's observations (readings with the correction held now).

    - fewer than `min_observations` echoes: inconclusive (too few to test);
    - T <= chi2.ppf(1 - alpha, 3 m - 1), the sound speed fitted again: unchanged;
    - else: the block's fit and the joints' fit on top of the last model, the joints'
      with the block's shift beside them where the block's alone explains the residuals.
      Moved when the joints' fit explains them and at least one joint's change exceeds
      significance_k sigmas; else the block moved (inconclusive: the arm's zero cannot
      be judged against a block that moved) when a shift of the block explains them;
      otherwise inconclusive, saying which."""
    alpha = false_alarm_rate
    m = len(observations)
    if m < min_observations:
        what = f"of {planned} planned poses " if planned is not None else ""
        return CheckResult(Verdict.INCONCLUSIVE,
                           f"too few echoes: {m} {what}found one, at least {min_observations} "
                           "are needed for the test", float("nan"), float("nan"), 3 * m,
                           alpha, m)
    shift = ref.shift_deg(correction_now_deg)
    obs = [Observation(o.joints_deg - shift, o.face, o.water_path_mm) for o in observations]
    model = ref.model(obs)
    r, J = model.evaluate(ref.x)
    assert J is not None
    V = np.eye(len(r)) + J @ ref.covariance @ J.T
    Vinv: Array = np.asarray(np.linalg.inv(V), dtype=np.float64)
    # The sound speed is fitted again in every test and fit (a nuisance): the water's
    # temperature is read to 0.1 K (0.02 % of the sound speed, 0.01-0.02 mm of water
    # path, the size of a water path's noise, on every observation alike) and drifts
    # between the calibration's reading and the check's.
    water = tuple(model.layout.index[n] for n in ("sound_speed_scale",)
                  if n in model.layout.index)
    x = _fitted(model, ref.x, list(water), Vinv) if water else ref.x
    r = model.evaluate(x, want_jac=False)[0]
    stat = float(r @ Vinv @ r)
    dof = len(r) - len(water)
    limit = chi2_limit(alpha, dof)
    res = model.physical_residuals(x)
    if stat <= limit:
        return CheckResult(Verdict.UNCHANGED,
                           f"the {m} observations agree with the last calibration: chi-square "
                           f"{stat:.1f} <= {limit:.1f} ({dof} degrees of freedom, false-alarm "
                           f"rate {alpha:g})", stat, limit, dof, alpha, m, residuals=res)
    deg = np.full(6, np.degrees(1.0))
    # each fit is refused only for a clear misfit: its chi-square at FIT_ALPHA_SHARE of
    # the rate (the verdict's false alarm is the first test's, not theirs)
    fit_alpha = alpha * FIT_ALPHA_SHARE
    faces = [model.layout.index[f"face_{k}_offset"] for k in ref.faces]
    block = _gls(model, x, faces, Vinv, np.ones(len(faces)), fit_alpha, water)
    if block.passed:
        # A shift of the block explains what the test found. It changes only the water
        # paths, which small turns of the joints mimic (0.1 mm at a metre is 0.006 deg of
        # J1 or J2), so the joints' fit alone would often explain it too, with more
        # parameters: a joint counts as moved beside it only where no shift of the block
        # explains its change (the joints' fit with the block's shift as nuisance; the
        # angles, which no shift changes, still see a real turn).
        both = _gls(model, x, list(range(6)) + faces, Vinv,
                    np.concatenate([deg, np.ones(len(faces))]), fit_alpha, water)
        joints = JointFit(both.change[:6], both.sigma[:6], both.statistic, both.limit,
                          both.dof)
    else:
        joints = _gls(model, x, list(range(6)), Vinv, deg, fit_alpha, water)
    k = significance_k(alpha)
    z = np.abs(joints.change) / joints.sigma
    moved = [JOINT_NAMES[j] for j in range(6) if z[j] > k]
    failed = (f"chi-square {stat:.1f} > {limit:.1f} ({dof} degrees of freedom, false-alarm "
              f"rate {alpha:g})")
    out = CheckResult(Verdict.INCONCLUSIVE, "", stat, limit, dof, alpha, m, joints, block,
                      moved, res)
    beside = " beside a shift of the block" if block.passed else ""
    if joints.passed and moved:
        out.verdict = Verdict.MOVED
        out.reason = (f"{failed}; the zero moved{beside}: " + ", ".join(
            f"{JOINT_NAMES[j]} {joints.change[j]:+.4f} deg (sigma {joints.sigma[j]:.4f})"
            for j in range(6) if JOINT_NAMES[j] in moved) + "; calibrate again")
    elif block.passed:
        shift_mm = np.linalg.norm(block.change)
        out.reason = (f"the block moved rather than the arm: {failed}, explained by a "
                      f"{shift_mm:.3f} mm shift of the block (chi-square {block.statistic:.1f}"
                      f" <= {block.limit:.1f}), no joint's change significant beside it; "
                      "check the block's fixture, then calibrate")
    elif joints.passed:
        out.reason = (f"{failed}, but no joint's change is significant (each below "
                      f"{k:.2f} sigma); check again, or calibrate")
    else:
        out.reason = (f"{failed}, and neither a change of the joints' zero (chi-square "
                      f"{joints.statistic:.1f} > {joints.limit:.1f}) nor a shift of the block "
                      f"({block.statistic:.1f} > {block.limit:.1f}) explains it; check the "
                      "cell (water, transducer, block), then calibrate")
    if out.verdict is not Verdict.MOVED:
        out.moved_joints = []
    return out
