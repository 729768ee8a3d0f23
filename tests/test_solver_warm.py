"""The daemon's weighted solve, fast (issue 21), held to the former implementation.

identify_weighted estimates the sigmas by refitting until they settle; each refit now
starts from the previous result (its estimate and identifiable set) instead of afresh,
and each fit is Gauss-Newton's instead of MINPACK's. The results of the former
implementation (main at commit 636d915, its squints' priors and lost motion with it) on
six whole dry runs of the daemon's procedure
and on two of them with one reading made wrong (a gross error named, then the solve
without it) are stored in tests/data/dry_runs.json (tests/data/make_dry_runs.py); the
current one must return the same: the offsets within 1e-6 deg, every other unknown
within 1e-5 of its sigma (the former solver's own spread when its start moves by 1e-9
is up to 5.8e-6 sigma, tests/test_solver_reference.py), the sigmas, the estimated
weights and the variance factor within 1e-6 relative, the same identifiable set, and
the same gross error. The cold path (warm=False) is held to the warm one the same way.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import uscald.identification.exact as exact
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import CalibrationResult, GrossError, Observation
from uscald.identification.weighting import identify_weighted

DATA = json.loads((Path(__file__).parent / "data" / "dry_runs.json").read_text())
OPTIONS = IdentificationOptions(**{k: tuple(v) if isinstance(v, list) else v
                                   for k, v in DATA["options"].items()})
OFFSET_TOL_DEG = 1e-6
VALUE_TOL_SIGMA = 1e-5
SIGMA_RTOL = 1e-6


def _observations(run: str) -> list[Observation]:
    return [Observation(np.array(o["joints_deg"]), o["face"], o["water_path_mm"],
                        o.get("holder", 0))
            for o in DATA["runs"][run]["observations"]]


def _summary(res: CalibrationResult, used: IdentificationOptions) -> dict[str, Any]:
    return {"offsets_deg": list(res.offsets_deg),
            "offset_sigma_deg": list(res.offset_sigma_deg),
            "parameters": [[p.name, p.value, p.sigma] for p in res.parameters],
            "identifiable": list(res.identifiable),
            "variance_factor": res.variance_factor,
            "angle_sigma_deg": used.angle_sigma_deg,
            "distance_sigma_mm": used.distance_sigma_mm}


def _assert_same(got: dict[str, Any], ref: dict[str, Any]) -> None:
    assert [p[0] for p in got["parameters"]] == [p[0] for p in ref["parameters"]]
    assert got["identifiable"] == ref["identifiable"]
    np.testing.assert_allclose(got["offsets_deg"], ref["offsets_deg"], rtol=0,
                               atol=OFFSET_TOL_DEG)
    value = np.array([p[1] for p in got["parameters"]])
    ref_value, ref_sigma = (np.array([p[k] for p in ref["parameters"]]) for k in (1, 2))
    dev = np.abs(value - ref_value) / ref_sigma
    assert dev.max() < VALUE_TOL_SIGMA, got["parameters"][int(np.argmax(dev))][0]
    np.testing.assert_allclose([p[2] for p in got["parameters"]], ref_sigma,
                               rtol=SIGMA_RTOL, atol=0)
    np.testing.assert_allclose(got["offset_sigma_deg"], ref["offset_sigma_deg"],
                               rtol=SIGMA_RTOL, atol=0)
    for key in ("angle_sigma_deg", "distance_sigma_mm", "variance_factor"):
        assert got[key] == pytest.approx(ref[key], rel=SIGMA_RTOL), key


def _solve(robot, mount, block, obs, warm=True):  # type: ignore[no-untyped-def]
    return _summary(*identify_weighted(robot, mount, block, obs, OPTIONS, warm=warm))


@pytest.mark.parametrize("run", sorted(DATA["runs"]))
def test_the_warm_solve_is_the_former_one(robot, mount, block, run) -> None:  # type: ignore[no-untyped-def]
    obs = _observations(run)
    ref = DATA["runs"][run]["result"]
    warm = _solve(robot, mount, block, obs)
    _assert_same(warm, ref)
    _assert_same(_solve(robot, mount, block, obs, warm=False), warm)
    # the re-estimation moved the weights far from the assumed ones (0.01 deg): the warm
    # starts were tested on a real change, not on the assumed sigmas passing
    assert ref["angle_sigma_deg"] < 0.5 * OPTIONS.angle_sigma_deg


@pytest.mark.parametrize("case", DATA["gross"],
                         ids=lambda c: f"run{c['run']}-obs{c['observation']}")
def test_a_gross_error_is_named_as_before_and_its_removal_solves_as_before(  # type: ignore[no-untyped-def]
        robot, mount, block, case) -> None:
    obs = _observations(case["run"])
    i = case["observation"]
    q = obs[i].joints_deg.copy()
    q[case["joint"]] += case["deg"]
    obs[i] = Observation(q, obs[i].face, obs[i].water_path_mm, obs[i].holder)
    for warm in (True, False):
        with pytest.raises(GrossError) as exc:
            identify_weighted(robot, mount, block, obs, OPTIONS, warm=warm)
        assert exc.value.kind == case["kind"]
        assert exc.value.observation == case["named"] == i
        assert exc.value.variance_factor == pytest.approx(case["variance_factor"],
                                                          rel=SIGMA_RTOL)
    rest = obs[:i] + obs[i + 1:]
    _assert_same(_solve(robot, mount, block, rest), case["without"])


def test_gauss_newton_solves_every_fit_with_the_priors_rows(  # type: ignore[no-untyped-def]
        robot, mount, block, monkeypatch) -> None:
    # MINPACK's fallback gives the same results (the tests above pass without the priors'
    # rows in Gauss-Newton's steps: joint 6 with the out-of-plane squint then makes the
    # Jacobian rank-deficient and MINPACK takes over every fit, at twice the cost)
    settled = []
    real = exact._gauss_newton

    def spy(*a, **k):  # type: ignore[no-untyped-def]
        out = real(*a, **k)
        settled.append(out is not None)
        return out

    monkeypatch.setattr(exact, "_gauss_newton", spy)
    identify_weighted(robot, mount, block, _observations("1"), OPTIONS)
    assert OPTIONS.squint_out_of_plane_tol_deg > 0 and OPTIONS.estimate_squint_out_of_plane
    assert settled and all(settled), settled
