"""Refusal at the solution and gross-error screening, swept over seeded realistic cells.

Every case here was returned silently before (issue 8): with realistic noise the
out-of-plane squint was estimated with joint 6 tens of degrees off, one face gave joint 1
8 deg off, a 0.3 deg holder passed the coaxial check, a mislabelled face or a 5 mm
outlier gave offsets with exit 0.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from conftest import make_twin, teach_poses
from scipy.optimize import brentq
from scipy.stats import chi2

from uscald.errors import NoEchoError
from uscald.geometry import TransducerMount
from uscald.identification import exact
from uscald.identification.exact import identify
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import (
    GrossError,
    IdentificationError,
    Observation,
    UnobservableError,
)
from uscald.procedure import calibrate

SEEDS = range(300, 306)


def coaxial_teach(twin):  # type: ignore[no-untyped-def]
    """Teach guesses for a straight holder (beam along z6; the demo cell's are for a
    90 deg one): the operator's jog, tried from a grid of wrist postures."""
    poses = []
    for face in range(3):
        for j4, j5 in itertools.product(range(-180, 181, 45), range(-120, 121, 30)):
            q = np.array([0.0, 45.0, 20.0, j4, j5, 0.0])
            try:
                twin.observe(twin.teach(q, face), face)
            except NoEchoError:
                continue
            poses.append((q, face))
            break
    assert len(poses) == 3
    return poses


@pytest.fixture(scope="module")
def runs(robot, block, mount, cell):  # type: ignore[no-untyped-def]
    out = []
    for seed in SEEDS:
        twin = make_twin(robot, block, mount, seed, "realistic")
        out.append((seed, twin, calibrate(robot, mount, block, teach_poses(cell), twin)))
    return out


def test_clean_runs_pass_the_chi_square_test(runs) -> None:  # type: ignore[no-untyped-def]
    for _, twin, rep in runs:
        res = rep.result
        assert res.degrees_of_freedom == 3 * len(rep.observations) - len(res.parameters)
        assert 0.5 < res.variance_factor < 1.5
        assert not res.warnings
        assert np.max(np.abs(res.offsets_deg - twin.truth.offsets_deg)) < 0.01


def test_out_of_plane_squint_with_noise_is_refused(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    opts = IdentificationOptions(estimate_squint_out_of_plane=True)
    for _, _, rep in runs:
        with pytest.raises(UnobservableError, match=r"joint 6's offset.*out-of-plane squint"):
            identify(robot, mount, block, rep.observations, opts)


def test_block_yaw_with_noise_is_refused(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    opts = IdentificationOptions(estimate_block_tilt=("z",))
    for _, _, rep in runs:
        with pytest.raises(UnobservableError, match="cannot be told apart from joint 1's"):
            identify(robot, mount, block, rep.observations, opts)


def test_one_face_is_refused_or_flagged_never_silently_wrong(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    for _, twin, rep in runs:
        for k in range(3):
            obs = [o for o in rep.observations if o.face == k]
            try:
                res = identify(robot, mount, block, obs)
            except UnobservableError as exc:
                assert "not determined by these observations" in str(exc)
                continue
            assert f"only face {k} was observed" in " ".join(res.warnings)
            err = res.offsets_deg - twin.truth.offsets_deg
            assert np.all(np.abs(err) < 5 * res.offset_sigma_deg + 1e-3)
        # The top face alone cannot see joint 1 (it turns about the face's normal).
        with pytest.raises(UnobservableError, match=r"joint 1's offset \(sigma"):
            identify(robot, mount, block, [o for o in rep.observations if o.face == 2])


@pytest.mark.parametrize("seed", [310, 311, 312])
def test_near_coaxial_holder_is_refused(robot, block, seed) -> None:  # type: ignore[no-untyped-def]
    a = np.radians(0.3)
    holder = TransducerMount([0.0, 0.0, 150.0], [np.sin(a), 0.0, np.cos(a)])
    twin = make_twin(robot, block, holder, seed, "realistic")
    with pytest.raises(UnobservableError, match=r"0\.3 deg from joint 6's axis, below the "
                       r"5 deg minimum") as exc:
        calibrate(robot, holder, block, coaxial_teach(twin), twin)
    assert exc.value.parameters == ["offset_j6"]


def test_mislabelled_face_is_found_and_named(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    for seed, _, rep in runs:
        rng = np.random.default_rng(seed)
        obs = list(rep.observations)
        i = int(rng.integers(len(obs)))
        true_face = obs[i].face
        wrong = (true_face + 1 + int(rng.integers(2))) % 3
        obs[i] = Observation(obs[i].joints_deg, wrong, obs[i].water_path_mm)
        with pytest.raises(GrossError, match=rf"observation {i} is labelled face {wrong} but "
                           rf"fits face {true_face}: a mislabelled face \(variance factor") as exc:
            identify(robot, mount, block, obs)
        assert exc.value.observation == i and exc.value.kind == "mislabelled face"
        assert exc.value.fits_face == true_face
        assert exc.value.variance_factor > exc.value.limit


def test_5mm_outlier_is_found_and_named(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    for seed, _, rep in runs:
        rng = np.random.default_rng(seed)
        obs = list(rep.observations)
        i = int(rng.integers(len(obs)))
        o = obs[i]
        obs[i] = Observation(o.joints_deg, o.face, o.water_path_mm + 5.0)
        with pytest.raises(GrossError, match=rf"observation {i} \(face {o.face}\) is an "
                           r"outlier: its water path reads (4\.9\d|5|5\.0\d) mm longer") as exc:
            identify(robot, mount, block, obs)
        assert exc.value.observation == i and exc.value.kind == "outlier"


def test_small_outlier_caught_by_the_per_observation_test(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    """0.15 mm (10 sigma) on one path barely moves the variance factor; the observation's
    own test finds it."""
    for seed, _, rep in runs:
        obs = list(rep.observations)
        i = 7 + seed % 40
        o = obs[i]
        obs[i] = Observation(o.joints_deg, o.face, o.water_path_mm - 0.15)
        with pytest.raises(GrossError, match=rf"observation {i} .*is an outlier: its water "
                           r"path reads 0\.1\d* mm shorter"):
            identify(robot, mount, block, obs)


def test_optimistic_sigmas_are_a_misfit_naming_no_observation(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    _, _, rep = runs[0]
    opts = IdentificationOptions(angle_sigma_deg=0.004, distance_sigma_mm=0.006)
    with pytest.raises(GrossError, match=r"the model does not fit the observations: variance "
                       r"factor [\d.]+ above the chi-square limit") as exc:
        identify(robot, mount, block, rep.observations, opts)
    assert exc.value.observation is None and exc.value.kind == "misfit"
    # the figures it carries are the fit's: the variance factor and its limit
    _, t = _fit_tests(robot, mount, block, rep.observations, opts)
    assert exc.value.variance_factor == pytest.approx(t.variance_factor, rel=1e-9)
    assert exc.value.limit == pytest.approx(t.upper, rel=1e-12)
    assert exc.value.variance_factor > exc.value.limit


def test_pessimistic_sigmas_only_warn(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    for _, twin, rep in runs:
        opts = IdentificationOptions(angle_sigma_deg=0.03, distance_sigma_mm=0.045)
        res = identify(robot, mount, block, rep.observations, opts)
        assert res.variance_factor < 0.2
        assert any("below the chi-square bound" in w for w in res.warnings)
        assert np.max(np.abs(res.offsets_deg - twin.truth.offsets_deg)) < 0.01


def test_range_and_limit_checks(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    _, twin, rep = runs[0]
    obs = list(rep.observations)
    o = obs[3]
    bad = [*obs[:3], Observation(np.array([1e6, *o.joints_deg[1:]]), o.face, o.water_path_mm),
           *obs[4:]]
    with pytest.raises(IdentificationError, match=r"observation 3: J1 = 1000000\.0000 deg is "
                       r"outside its range"):
        identify(robot, mount, block, bad)
    bad = [*obs[:3], Observation(o.joints_deg, o.face, 400.0), *obs[4:]]
    with pytest.raises(IdentificationError, match=r"observation 3: water path 400 mm is "
                       r"outside the transducer's range \[20, 150\] mm"):
        identify(robot, mount, block, bad)
    j = int(np.flatnonzero(np.abs(twin.truth.offsets_deg) > 1.01)[0])
    with pytest.raises(IdentificationError, match=rf"joint {j + 1}'s offset .* beyond the "
                       "controller's correction limit of 1 deg"):
        identify(robot, mount, block, obs, IdentificationOptions(max_offset_deg=1.0))


# The limits, just above and just below: issue 21's mutants (the variance factor's limit
# x1.5, the per-observation limit x2) passed every test above, whose errors are 10 sigma
# and more. The limits here are scipy's chi-square quantiles, computed by the test.
MARGIN = 0.02  # 2 % either side of a limit


def _fit_tests(robot, mount, block, obs, opts):  # type: ignore[no-untyped-def]
    """The fit identify() makes of these observations and its chi-square statistics."""
    model = exact.build_model(robot, mount, block, obs, opts)
    fit = exact._fit(model, model.initial_guess())
    return fit, exact._tests(fit, opts.gross_error_alpha)


def test_the_limits_are_the_chi_square_quantiles(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    for _, _, rep in runs[:2]:
        for alpha in (1e-3, 0.05):
            opts = IdentificationOptions(gross_error_alpha=alpha)
            fit, t = _fit_tests(robot, mount, block, rep.observations, opts)
            m, n = len(rep.observations), fit.J.shape[1]
            dof = 3 * m - n
            assert fit.dof == dof
            assert t.upper == pytest.approx(chi2.ppf(1 - alpha, dof) / dof, rel=1e-12)
            assert t.lower == pytest.approx(chi2.ppf(alpha, dof) / dof, rel=1e-12)
            assert t.per_observation_limit == pytest.approx(chi2.ppf(1 - alpha / m, 3),
                                                            rel=1e-12)


def test_variance_factor_just_above_its_limit_fails_below_passes(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    """Every sigma scaled by k scales the variance factor by 1/k^2 and leaves the fit
    where it was: k puts it 2 % above, then 2 % below chi2.ppf(1 - alpha, dof) / dof."""
    for _, _, rep in runs[:3]:
        base = IdentificationOptions()
        fit, t = _fit_tests(robot, mount, block, rep.observations, base)
        upper = chi2.ppf(1 - base.gross_error_alpha, fit.dof) / fit.dof
        limit_obs = chi2.ppf(1 - base.gross_error_alpha / len(rep.observations), 3)
        # the per-observation test stays passed at both: only the variance factor decides
        assert (np.max(t.per_observation) / limit_obs) * (1 + MARGIN) < (
            t.variance_factor / upper)
        for side in (+1, -1):
            k = np.sqrt(t.variance_factor / (upper * (1 + side * MARGIN)))
            opts = IdentificationOptions(angle_sigma_deg=base.angle_sigma_deg * k,
                                         distance_sigma_mm=base.distance_sigma_mm * k)
            if side > 0:
                with pytest.raises(GrossError, match="variance factor") as exc:
                    identify(robot, mount, block, rep.observations, opts)
                assert exc.value.variance_factor == pytest.approx(upper * (1 + MARGIN),
                                                                  rel=1e-6)
                assert exc.value.limit == pytest.approx(upper, rel=1e-12)
            else:
                res = identify(robot, mount, block, rep.observations, opts)
                assert res.variance_factor == pytest.approx(upper * (1 - MARGIN), rel=1e-6)


def _shifted(obs: list[Observation], i: int, d_mm: float) -> list[Observation]:
    o = obs[i]
    return [*obs[:i], Observation(o.joints_deg, o.face, o.water_path_mm + d_mm), *obs[i + 1:]]


def test_one_path_just_above_its_limit_is_an_outlier_below_not(robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    """One water path moved until its observation's statistic is 2 % above, then 2 %
    below chi2.ppf(1 - alpha / m, 3) (the shift found by Brent's method): named at the
    first, accepted at the second."""
    opts = IdentificationOptions()
    for seed, _, rep in runs[:3]:
        obs = list(rep.observations)
        limit = chi2.ppf(1 - opts.gross_error_alpha / len(obs), 3)
        i = 5 + seed % 40

        def excess(d_mm: float, target: float, obs: list[Observation] = obs, i: int = i
                   ) -> float:
            t = _fit_tests(robot, mount, block, _shifted(obs, i, d_mm), opts)[1]
            return float(t.per_observation[i]) - target

        for side in (+1, -1):
            target = limit * (1 + side * MARGIN)
            assert excess(0.0, target) < 0.0 < excess(1.0, target)  # 1 mm: 67 sigma
            d = brentq(excess, 0.0, 1.0, args=(target,), xtol=1e-9)
            assert excess(d, target) == pytest.approx(0.0, abs=1e-3 * target)
            if side > 0:
                with pytest.raises(GrossError, match=rf"observation {i}'s test statistic "
                                   rf"[\d.]+ above the chi-square limit {limit:.3g}") as exc:
                    identify(robot, mount, block, _shifted(obs, i, d), opts)
                assert exc.value.observation == i and exc.value.kind == "outlier"
            else:
                identify(robot, mount, block, _shifted(obs, i, d), opts)


def test_each_observations_statistic_weighs_its_residuals_by_their_own_cofactor(
        robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    """Baarda's statistic, computed here from the hat matrix H = J (J^T J)^-1 J^T:
    T_i = r_i^T (I - H_ii)^-1 r_i, H_ii observation i's 3x3 block. The leverage raises it
    above |r_i|^2 (a point the fit leans on hides part of its error in the fit): without
    it, a gross error just above its limit would pass."""
    for _, _, rep in runs[:2]:
        fit, t = _fit_tests(robot, mount, block, rep.observations, IdentificationOptions())
        J, r = fit.J, fit.r
        H = J @ np.linalg.solve(J.T @ J, J.T)
        want = []
        for i in range(len(rep.observations)):
            b = slice(3 * i, 3 * i + 3)
            want.append(r[b] @ np.linalg.solve(np.eye(3) - H[b, b], r[b]))
        np.testing.assert_allclose(t.per_observation, want, rtol=1e-6)
        assert np.all(t.per_observation > (r.reshape(-1, 3) ** 2).sum(axis=1))


def test_the_screening_tries_each_suspect_until_one_explains_the_failure(
        robot, block, mount, runs) -> None:  # type: ignore[no-untyped-def]
    """The observations are left out in turn, most suspect first: when the first suspect
    is not the one (here an innocent observation's statistic is made the largest), the
    next are tried, and the 5 mm outlier is still found and named."""
    _, _, rep = runs[0]
    obs = list(rep.observations)
    i = 11
    obs[i] = Observation(obs[i].joints_deg, obs[i].face, obs[i].water_path_mm + 5.0)
    opts = IdentificationOptions()
    model = exact.build_model(robot, mount, block, obs, opts)
    fit = exact._fit(model, model.initial_guess())
    t = exact._tests(fit, opts.gross_error_alpha)
    assert int(np.argmax(t.per_observation)) == i and not t.passed
    per = t.per_observation.copy()
    per[3] = 2 * per.max()  # an innocent one, first in the screening's order
    err = exact._screen(model, fit, dataclasses.replace(t, per_observation=per))
    assert err.observation == i and err.kind == "outlier", err


# _refuse_unknown_offsets on a cofactor of our own: joint 3's sigma at a chosen share of
# the limit, the others well within it.
NAMES = [f"offset_j{j + 1}" for j in range(6)] + ["dh_a_2", "face_0_offset"]
LIMIT_DEG = 0.01


def _cofactor(j3_share: float) -> np.ndarray:
    """The a-priori cofactor giving joint 3 a sigma of `j3_share` x the limit at a
    variance factor of 1 (rad^2, the fit's internal units)."""
    d = np.full(len(NAMES), np.radians(0.1 * LIMIT_DEG) ** 2)
    d[2] = np.radians(j3_share * LIMIT_DEG) ** 2
    return np.diag(d)


def _at(cofactor: np.ndarray, s2: float) -> np.ndarray:
    """The covariance the refusal is judged on, as the identification scales it."""
    return cofactor * exact.refusal_variance_factor(s2)


def _report(weak: list[list[str]]) -> object:
    from uscald.identification.observability import ObservabilityReport

    return ObservabilityReport(np.ones(len(NAMES)), 1.0, weak=weak,
                               weak_fraction=[0.5] * len(weak))


@pytest.mark.parametrize(("share", "s2", "refused"), [
    (0.9, 0.25, False),  # a variance factor below 1 counts as 1: not below, not above
    (1.1, 0.25, True),   # ...so luck of the draw does not pass an offset the design leaves
    (0.9, 1.0, False),
    (0.6, 4.0, True),    # above 1, it scales the sigma: 0.6 x 2 = 1.2 x the limit
    (0.45, 4.0, False),  # 0.9 x the limit
])
def test_an_offset_is_refused_on_its_sigma_at_a_variance_factor_of_at_least_one(
        share: float, s2: float, refused: bool) -> None:
    report = _report([])
    if not refused:
        exact._refuse_unknown_offsets(NAMES, _at(_cofactor(share), s2), report, LIMIT_DEG)  # type: ignore[arg-type]
        return
    sigma = share * LIMIT_DEG * np.sqrt(max(s2, 1.0))
    with pytest.raises(UnobservableError, match=rf"joint 3's offset \(sigma {sigma:.3g} deg\), "
                       rf"above the limit of {LIMIT_DEG:g} deg") as err:
        exact._refuse_unknown_offsets(NAMES, _at(_cofactor(share), s2), report, LIMIT_DEG)  # type: ignore[arg-type]
    assert err.value.parameters == ["offset_j3"]


def test_an_offset_at_its_limit_is_accepted() -> None:
    """The limit is the largest sigma allowed: a sigma equal to it passes."""
    c = _cofactor(1.0)
    at = float(np.degrees(np.sqrt(c[2, 2])))  # joint 3's sigma, as the refusal computes it
    exact._refuse_unknown_offsets(NAMES, _at(c, 1.0), _report([]), at)  # type: ignore[arg-type]
    with pytest.raises(UnobservableError):
        exact._refuse_unknown_offsets(NAMES, _at(c, 1.0), _report([]), at * (1 - 1e-12))  # type: ignore[arg-type]


def test_a_refused_offset_is_explained_by_its_own_weak_group_only() -> None:
    """The refusal names the parameters the refused offset goes with and says why, not
    those of another weak group."""
    from uscald.identification.observability import explain

    own, other = ["offset_j3", "dh_a_2"], ["offset_j5", "face_0_offset"]
    with pytest.raises(UnobservableError) as err:
        exact._refuse_unknown_offsets(NAMES, _at(_cofactor(1.5), 1.0),  # type: ignore[arg-type]
                                      _report([other, own]), LIMIT_DEG)
    assert err.value.parameters == ["dh_a_2", "offset_j3"]
    assert explain(own, coaxial_tool=False) in str(err.value)
    assert explain(other, coaxial_tool=False) not in str(err.value)
