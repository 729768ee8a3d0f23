"""The zero check's statistics and plan (identification.check, uscald.check.plan_check)
on the geometric twin: a calibration, then checks with fresh noise, the zero changed on
one joint or not; the test's threshold is scipy's chi-square quantile. The check through
the devices and the daemon: tests/test_service_check.py."""

from __future__ import annotations

import contextlib
from dataclasses import replace

import numpy as np
import pytest
from conftest import make_twin, teach_poses
from scipy.stats import chi2, norm

from uscald.check import CheckSettings, plan_check
from uscald.errors import NoEchoError
from uscald.identification.check import (
    Verdict,
    chi2_limit,
    evaluate_check,
    prediction_zero,
    reference_model,
    significance_k,
)
from uscald.identification.observations import JOINT_NAMES, Observation
from uscald.identification.weighting import identify_weighted
from uscald.procedure import calibrate
from uscald.sim.twin import GeometricTwin

SEEDS = (40, 41, 42)
# The twin's search is drawn at 0.01 deg per tilt axis (five times the device search's
# spread): a change it detects without fail is larger than the devices' 0.02 deg
# (benchmarks/zero_check.py has the devices' figures).
CHANGE_DEG = 0.1


@pytest.fixture(scope="module")
def calibrated(robot, block, mount, cell):  # type: ignore[no-untyped-def]
    out = []
    for seed in SEEDS:
        twin = make_twin(robot, block, mount, seed, "realistic")
        obs = calibrate(robot, mount, block, teach_poses(cell), twin).observations
        result, weights = identify_weighted(robot, mount, block, obs)
        ref = reference_model(robot, mount, block, obs, weights, result, np.zeros(6))
        out.append((seed, twin, ref))
    return out


def _check(robot, ref, twin: GeometricTwin, seed: int, change_deg: np.ndarray):  # type: ignore[no-untyped-def]
    """A check with the twin's zero changed by `change_deg`, the controller still holding
    the calibration's correction (none): the readings are the calibration's frame."""
    moved = GeometricTwin(robot, replace(twin.truth, offsets_deg=twin.truth.offsets_deg
                                         + change_deg), twin.noise, seed)
    settings = CheckSettings(seed=seed)
    arm, _ = prediction_zero(ref, np.zeros(6), settings.change_sigma_deg)
    poses = plan_check(arm, ref, np.zeros(6), settings)
    assert len(poses) == settings.poses and sum(t for _, _, t in poses) == 3
    for q, _, _ in poses:
        assert not robot.limit_violations(q)
    obs: list[Observation] = []
    for q, face, _ in poses:
        with contextlib.suppress(NoEchoError):  # skipped, as the procedure skips it
            obs.append(moved.observe(q, face))
    return evaluate_check(ref, obs, np.zeros(6), false_alarm_rate=0.01)


def test_no_change_is_unchanged_and_the_threshold_is_scipys(robot, calibrated) -> None:  # type: ignore[no-untyped-def]
    for seed, twin, ref in calibrated:
        res = _check(robot, ref, twin, 1000 + seed, np.zeros(6))
        assert res.n_observations >= 6
        assert res.dof == 3 * res.n_observations
        assert res.limit == pytest.approx(chi2.ppf(0.99, res.dof), rel=1e-12)
        assert res.verdict is Verdict.UNCHANGED, res.reason
        assert res.statistic <= res.limit
        assert res.joints is None and res.largest_change_deg == 0.0


def test_a_changed_joint_is_moved_with_that_joint_within_its_sigmas(robot, calibrated) -> None:  # type: ignore[no-untyped-def]
    for seed, twin, ref in calibrated:
        j = seed % 6
        change = np.zeros(6)
        change[j] = CHANGE_DEG if seed % 2 else -CHANGE_DEG
        res = _check(robot, ref, twin, 2000 + seed, change)
        assert res.statistic > res.limit
        assert res.verdict is Verdict.MOVED, res.reason
        assert res.moved_joints == [JOINT_NAMES[j]], res.reason
        assert res.joints is not None and res.joints.passed
        assert abs(res.changes_deg[j] - change[j]) <= 3 * res.sigma_deg[j]
        assert res.largest_change_deg == pytest.approx(abs(res.changes_deg[j]))


def test_a_shifted_block_is_not_a_moved_joint(robot, calibrated) -> None:  # type: ignore[no-untyped-def]
    seed, twin, ref = calibrated[0]
    shifted = replace(twin.truth, block=replace(
        twin.truth.block, corner_mm=twin.truth.block.corner_mm + np.array([0.3, -0.2, 0.25])))
    res = _check(robot, ref, GeometricTwin(robot, shifted, twin.noise, seed), 3000, np.zeros(6))
    assert res.verdict is Verdict.INCONCLUSIVE, res.reason
    assert "the block moved" in res.reason
    assert res.block is not None and res.block.passed


def test_too_few_echoes_is_inconclusive(calibrated) -> None:  # type: ignore[no-untyped-def]
    _, _, ref = calibrated[0]
    res = evaluate_check(ref, list(ref.taught), np.zeros(6), min_observations=5, planned=8)
    assert res.verdict is Verdict.INCONCLUSIVE and "too few echoes: 3 of 8" in res.reason


def test_readings_with_the_applied_correction_are_moved_into_the_calibrations_frame(
        calibrated) -> None:  # type: ignore[no-untyped-def]
    """After the apply every reading carries the correction: the same observations read
    that much more, and the test says the same."""
    _, _, ref = calibrated[0]
    corr = np.degrees(ref.x[:6])
    obs = [Observation(o.joints_deg + corr, o.face, o.water_path_mm) for o in ref.taught]
    a = evaluate_check(ref, list(ref.taught), np.zeros(6), min_observations=3)
    b = evaluate_check(ref, obs, corr, min_observations=3)
    assert b.statistic == pytest.approx(a.statistic, rel=1e-9)
    assert np.allclose(ref.offsets_now_deg(corr), 0.0)


def test_thresholds_are_scipys() -> None:
    for alpha, dof in ((0.01, 24), (0.05, 18), (0.001, 27)):
        assert chi2_limit(alpha, dof) == chi2.ppf(1 - alpha, dof)
    assert significance_k(0.01) == pytest.approx(norm.ppf(1 - 0.01 / 12))
    with pytest.raises(ValueError, match="check poses 10"):
        CheckSettings(poses=10)
