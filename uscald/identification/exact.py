"""Exact identification: nonlinear least squares over all observations.

`method="exact"`, uscald's default. Where the paper takes one first-order Taylor step at
one calibration pose (eqs. 8-22), this fits the exact kinematics of section 4.1 (eqs.
4-7) to every observation at once (scipy.optimize.least_squares, Levenberg-Marquardt
with the analytic Jacobian of identification.model), estimates the block and the
transducer's squint with the offsets, and reports how well each is known:

- standard errors from the covariance s^2 (J^T J)^-1 with s^2 = 2 cost / (m - n), the
  a-posteriori variance factor of the whitened residuals;
- the singular values and condition number of the column-scaled Jacobian;
- parameter pairs correlated above 0.9;
- the residuals of every observation.

It refuses, with the reason in words, when the observations cannot tell the unknowns
apart (identification.observability), rather than return an offset it cannot observe.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.model import IdentificationOptions, MeasurementModel, ParameterLayout
from uscald.identification.observability import analyse, explain, explain_all
from uscald.identification.observations import (
    CalibrationResult,
    IdentificationError,
    Observation,
    ObservationSet,
    Parameter,
    UnobservableError,
)
from uscald.kinematics import Array, RobotModel

CORRELATION_REPORTED = 0.9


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
    faces = sorted({int(k) for k in obs.face})
    layout = ParameterLayout(faces, options)
    return MeasurementModel(robot, mount, block, obs, layout)


def check_observability(model: MeasurementModel, x: Array) -> list[str]:
    """Raise UnobservableError if the unknowns cannot be told apart at x; return warnings."""
    layout = model.layout
    n = len(layout)
    m = len(model.obs)
    if 3 * m < n:
        need = -(-n // 3)
        raise IdentificationError(
            f"{m} observations give {3 * m} equations for {n} unknowns "
            f"({', '.join(layout.names)}); at least {need} observations are needed"
        )
    if model.mount.coaxial:
        raise UnobservableError(
            explain(["offset_j6"], coaxial_tool=True), ["offset_j6"]
        )
    _, J = model.evaluate(x)
    assert J is not None
    report = analyse(J, layout.names)
    _raise_unobservable(report.unobservable, n)
    return [
        "weakly observed: " + explain(g, coaxial_tool=False) for g in report.weak
    ]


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
) -> CalibrationResult:
    """Joint offsets (and the block, squint, sound speed) from normal-incidence observations.

    `mount` and `block` are the nominal ones (the holder drawing, the block's nominal
    orientation); the block's position is always estimated.
    """
    options = options or IdentificationOptions()
    model = build_model(robot, mount, block, observations, options)
    layout = model.layout
    x0 = model.initial_guess()
    warnings = check_observability(model, x0)

    def fun(x: Array) -> Array:
        return model.evaluate(x, want_jac=False)[0]

    def jac(x: Array) -> Array:
        J = model.evaluate(x)[1]
        assert J is not None
        return J

    m3, n = 3 * len(model.obs), len(layout)
    sol = least_squares(
        fun, x0, jac=jac, method="lm" if m3 >= n else "trf", xtol=1e-15, ftol=1e-15,
        gtol=1e-15, max_nfev=200 * n, x_scale="jac",
    )
    x = sol.x
    r, J = model.evaluate(x)
    assert J is not None
    report = analyse(J, layout.names)
    _raise_unobservable(report.unobservable, n)
    dof = m3 - n
    cost = 0.5 * float(r @ r)
    s2 = 2.0 * cost / dof if dof > 0 else float("nan")
    _, sv, Vt = np.linalg.svd(J, full_matrices=False)
    cov = (Vt.T / sv**2) @ Vt * s2
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sigma, sigma)
    pairs: list[tuple[str, str, float]] = []
    for i in range(n):
        for j in range(i + 1, n):
            if np.isfinite(corr[i, j]) and abs(corr[i, j]) > CORRELATION_REPORTED:
                pairs.append((layout.names[i], layout.names[j], float(corr[i, j])))
    if not sol.success:
        warnings.append(f"solver stopped without converging: {sol.message}")
    params = [
        Parameter(name, float(x[i] * layout.report_scale(name)),
                  float(sigma[i] * layout.report_scale(name)), layout.unit(name))
        for i, name in enumerate(layout.names)
    ]
    return CalibrationResult(
        method="exact",
        offsets_deg=np.degrees(x[:6]),
        offset_sigma_deg=np.degrees(sigma[:6]),
        parameters=params,
        singular_values=report.singular_values,
        condition_number=report.condition_number,
        correlations=pairs,
        residuals=model.physical_residuals(x),
        variance_factor=s2,
        warnings=warnings,
        n_observations=len(model.obs),
        iterations=int(sol.nfev),
    )
