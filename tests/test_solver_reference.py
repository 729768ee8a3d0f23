"""The solver's results held to a reference: the implementation before the vectorised
model and the shared fits (issue 21) solved seeded problems, stored with their
observations in tests/data/solver_reference.json (tests/data/make_solver_reference.py);
the current one must return the same estimates (within 1e-5 of their sigmas: twice the
reference's own spread when its start moves by 1e-9), sigmas and covariance (to 1e-6),
and the same identifiable set and sentences. The model's own Jacobian is checked against
central differences at random parameters, every kind of unknown included."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from uscald.identification.exact import build_model, fitted_options, identify
from uscald.identification.model import ALL_DH, IdentificationOptions
from uscald.identification.observations import Observation
from uscald.identification.weighting import identify_weighted

REFERENCE = json.loads((Path(__file__).parent / "data" / "solver_reference.json").read_text())
FITS = [(name, i) for name, p in REFERENCE["problems"].items() for i in range(len(p["fits"]))]


def _options(d: dict[str, Any]) -> IdentificationOptions:
    return IdentificationOptions(**{k: tuple(v) if isinstance(v, list) else v
                                    for k, v in d.items()})


def _observations(name: str) -> list[Observation]:
    return [Observation(np.array(o["joints_deg"]), o["face"], o["water_path_mm"])
            for o in REFERENCE["problems"][name]["observations"]]


@pytest.mark.parametrize(("problem", "k"), FITS, ids=[f"{p}-{k}" for p, k in FITS])
def test_the_fit_returns_the_reference(robot, mount, block, problem, k) -> None:  # type: ignore[no-untyped-def]
    fit = REFERENCE["problems"][problem]["fits"][k]
    ref = fit["result"]
    obs = _observations(problem)
    opts = _options(fit["options"])
    if fit["call"] == "weighted":
        res, used = identify_weighted(robot, mount, block, obs, opts)
    else:
        res, used = identify(robot, mount, block, obs, opts), opts
    # the weights estimated from the residuals, to a millionth (the reference's own start
    # moved by 1e-9 of itself moves them by up to 1.1e-7)
    ref_used = _options(fit["used_options"])
    assert used.angle_sigma_deg == pytest.approx(ref_used.angle_sigma_deg, rel=1e-6)
    assert used.distance_sigma_mm == pytest.approx(ref_used.distance_sigma_mm, rel=1e-6)
    assert [p.name for p in res.parameters] == [p["name"] for p in ref["parameters"]]
    assert res.identifiable == ref["identifiable"]
    assert res.not_identifiable == ref["not_identifiable"]
    assert [w.split(":")[0] for w in res.warnings] == [w.split(":")[0] for w in ref["warnings"]]
    # estimates: offsets and every other unknown, each within 1e-5 of its sigma (the
    # reference itself, its start moved by 1e-9 of itself, moves up to 5.8e-6 sigma on
    # these problems: the least-squares minimum is that flat along its weakest directions)
    sig = np.array([p["sigma"] for p in ref["parameters"]])
    dev = np.abs(np.array([p.value for p in res.parameters])
                 - [p["value"] for p in ref["parameters"]]) / sig
    assert dev.max() < 1e-5, res.parameters[int(np.argmax(dev))].name
    np.testing.assert_allclose([p.sigma for p in res.parameters],
                               [p["sigma"] for p in ref["parameters"]], rtol=1e-6, atol=0)
    # the sigmas' systematic part, against the whole sigma it enters in quadrature
    assert np.all(np.abs(res.offset_sigma_systematic_deg
                         - np.array(ref["offset_sigma_systematic_deg"]))
                  < 1e-7 * np.array(ref["offset_sigma_deg"]))
    assert res.variance_factor == pytest.approx(ref["variance_factor"], rel=1e-8)
    assert res.degrees_of_freedom == ref["degrees_of_freedom"]
    # the residuals within 1e-5 of their sigmas (deg, deg, mm)
    noise = np.array([used.angle_sigma_deg, used.angle_sigma_deg, used.distance_sigma_mm])
    assert np.max(np.abs(res.residuals - np.array(ref["residuals"])) / noise) < 1e-5
    np.testing.assert_allclose(res.singular_values, ref["singular_values"], rtol=1e-7)
    assert res.condition_number == pytest.approx(ref["condition_number"], rel=1e-7)
    assert res.prior_condition_number == pytest.approx(ref["prior_condition_number"], rel=1e-7)
    assert [(a, b) for a, b, _ in res.correlations] == [
        (a, b) for a, b, _ in ref["correlations"]]
    # the whole covariance (internal units), each entry against its sigmas' product
    model = build_model(robot, mount, block, obs, fitted_options(used, res))
    x = np.array([p.value / model.layout.report_scale(p.name) for p in res.parameters
                  if p.name in model.layout.index])
    _, J = model.evaluate(x)
    assert J is not None
    cov = np.linalg.pinv(J.T @ J) * res.variance_factor
    ref_cov = np.array(ref["covariance"])
    s = np.sqrt(np.diag(ref_cov))
    assert np.max(np.abs(cov - ref_cov) / np.outer(s, s)) < 1e-6


def test_the_jacobian_matches_central_differences(robot, mount, block) -> None:  # type: ignore[no-untyped-def]
    """Every kind of unknown (offsets, faces, both squints, sound speed, the block's three
    tilts, all 18 D-H deltas, two compliances) at random parameters away from nominal."""
    obs = _observations("factory")[:40]
    opts = IdentificationOptions(estimate_squint_out_of_plane=True,
                                 estimate_block_tilt=("x", "y", "z"), dh_parameters=ALL_DH,
                                 estimate_compliance=(2, 3))
    model = build_model(robot, mount, block, obs, opts)
    rng = np.random.default_rng(7)
    for _ in range(3):
        x = model.initial_guess() + rng.normal(0.0, 1.0, len(model.layout)) * np.where(
            [n.startswith(("face_", "dh_d", "dh_a_")) for n in model.layout.names], 0.5, 0.01)
        r, J = model.evaluate(x)
        assert J is not None
        assert np.array_equal(r, model.evaluate(x, want_jac=False)[0])
        h = 1e-6
        for i in range(len(model.layout)):
            dx = np.zeros_like(x)
            dx[i] = h
            num = (model.evaluate(x + dx, False)[0] - model.evaluate(x - dx, False)[0]) / (2 * h)
            scale = max(1.0, float(np.abs(num).max()))
            assert np.max(np.abs(J[:, i] - num)) < 1e-5 * scale, model.layout.names[i]
