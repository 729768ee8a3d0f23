"""The zero check's statistics and plan (identification.check, uscald.check.plan_check)
on the geometric twin: a calibration, then checks with fresh noise, the zero changed on
one joint or not; the test's threshold is scipy's chi-square quantile. The check through
the devices and the daemon: tests/test_service_check.py."""

from __future__ import annotations

import contextlib
import itertools
from dataclasses import replace

import numpy as np
import pytest
from conftest import make_twin, teach_poses
from scipy.stats import chi2, norm

from uscald.calibration import DeviceEndpoints, close_devices, open_devices
from uscald.check import CheckSettings, _aimed, plan_check, travel_order
from uscald.errors import NoEchoError
from uscald.identification.check import (
    Verdict,
    _gls,
    aim_parameters,
    chi2_limit,
    evaluate_check,
    normal_incidence_residuals,
    prediction_zero,
    reference_model,
    significance_k,
)
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import JOINT_NAMES, Observation
from uscald.identification.sequential import predict_normal_incidence, provisional_zero
from uscald.identification.weighting import identify_weighted
from uscald.motion_time import move_duration_s
from uscald.procedure import calibrate
from uscald.search import REUSE_TOLERANCE_DEG, EchoSearch, SearchSettings
from uscald.sim.cell import EmulatedCell
from uscald.sim.echo import echo_geometry
from uscald.sim.physics import physics_profile, stated_cell
from uscald.sim.twin import GeometricTwin, noise_profile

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
    return evaluate_check(ref, _observed(robot, ref, twin, seed, change_deg), np.zeros(6),
                          false_alarm_rate=0.01)


def _observed(robot, ref, twin: GeometricTwin, seed: int, change_deg: np.ndarray):  # type: ignore[no-untyped-def]
    """The observations of _check's poses."""
    moved = GeometricTwin(robot, replace(twin.truth, offsets_deg=twin.truth.offsets_deg
                                         + change_deg), twin.noise, seed)
    # 8 poses: with the twin's search drawn at 0.01 deg (five times the devices'), 7 leave
    # the joints' fit of seed 41's 0.1 deg change at p = 1e-4, under its 0.1 % limit
    settings = CheckSettings(seed=seed, poses=8)
    arm, _ = prediction_zero(ref, np.zeros(6), settings.change_sigma_deg)
    poses = plan_check(arm, ref, np.zeros(6), settings)
    assert len(poses) == settings.poses and sum(t for _, _, t in poses) == 3
    measured = [(o.joints_deg, o.face) for o in (*ref.taught, *ref.measured)]
    for q, face, _ in poses:
        assert not robot.limit_violations(q)
        # where the calibration measured (its model fitted there, not extrapolated)
        assert any(f == face and np.array_equal(m, q) for m, f in measured)
    obs: list[Observation] = []
    for q, face, _ in poses:
        with contextlib.suppress(NoEchoError):  # skipped, as the procedure skips it
            obs.append(moved.observe(q, face))
    return obs


def test_no_change_is_unchanged_and_the_threshold_is_scipys(robot, calibrated) -> None:  # type: ignore[no-untyped-def]
    for seed, twin, ref in calibrated:
        res = _check(robot, ref, twin, 1000 + seed, np.zeros(6))
        assert res.n_observations >= 6
        assert res.dof == 3 * res.n_observations - 1  # the sound speed fitted again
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


def test_a_block_shift_the_joints_mimic_is_not_a_moved_joint(robot, calibrated) -> None:  # type: ignore[no-untyped-def]
    """A 0.1 mm shift of the block across the floor changes only the water paths, which
    small turns of J1 and J2 mimic: the joints' fit alone often passes its chi-square
    with a significant joint (a wrong `moved`, had the check fitted the joints alone).
    Counted beside the block's shift, no joint is significant."""
    seed, twin, ref = calibrated[0]
    k = significance_k(0.01)
    mimicked = 0
    for a in range(8):
        v = 0.1 * np.array([np.cos(a * np.pi / 4), np.sin(a * np.pi / 4), 0.0])
        shifted = GeometricTwin(robot, replace(twin.truth, block=replace(
            twin.truth.block, corner_mm=twin.truth.block.corner_mm + v)), twin.noise,
            100 * seed + a)
        obs = _observed(robot, ref, shifted, 4000 + a, np.zeros(6))
        res = evaluate_check(ref, obs, np.zeros(6), false_alarm_rate=0.01)
        assert res.verdict is Verdict.INCONCLUSIVE, res.reason
        assert "the block moved" in res.reason and not res.moved_joints
        assert res.block is not None and res.block.passed
        # the joints' fit alone (as the check fitted it before the block was beside it)
        model = ref.model(obs)
        r, J = model.evaluate(ref.x)
        Vinv = np.linalg.inv(np.eye(len(r)) + J @ ref.covariance @ J.T)
        alone = _gls(model, ref.x, list(range(6)), Vinv, np.full(6, np.degrees(1.0)), 0.001)
        mimicked += bool(alone.passed and np.max(np.abs(alone.change) / alone.sigma) > k)
    assert mimicked >= 1  # the case the block's shift beside the joints is for


def test_a_change_of_the_waters_sound_speed_is_not_a_change(robot, calibrated) -> None:  # type: ignore[no-untyped-def]
    """The thermometer reads 0.5 K off since the calibration (five times its resolution):
    every water path 0.1 % long, which the last calibration's sound speed does not
    predict (its chi-square is twice the limit and more); the check fits the sound speed
    again and finds nothing changed."""
    seed, twin, ref = calibrated[1]
    warmer = GeometricTwin(robot, replace(twin.truth, thermometer_error_k=twin.truth
                                          .thermometer_error_k + 0.5), twin.noise, seed)
    obs = _observed(robot, ref, warmer, 5000, np.zeros(6))
    res = evaluate_check(ref, obs, np.zeros(6), false_alarm_rate=0.01)
    assert res.verdict is Verdict.UNCHANGED, res.reason
    model = ref.model(obs)
    r, J = model.evaluate(ref.x)
    Vinv = np.linalg.inv(np.eye(len(r)) + J @ ref.covariance @ J.T)
    assert float(r @ Vinv @ r) > 2 * chi2_limit(0.01, len(r))  # at the calibration's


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


def test_the_aim_is_where_the_full_model_puts_normal_incidence(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    """A block levelled 0.05 deg off, which the calibration estimated: the provisional
    prediction (no levelling) misses normal incidence by that much, the check's aim
    (the full model: uscald.check.on_normal) by the calibration's own error."""
    twin = make_twin(robot, block, mount, 40, "realistic")
    truth = replace(twin.truth, block=replace(twin.truth.block,
                                              tilt_rad=np.radians([0.04, -0.03, 0.0])))
    twin = GeometricTwin(robot, truth, twin.noise, 40)
    opts = IdentificationOptions(estimate_block_tilt=("x", "y"))
    obs = calibrate(robot, mount, block, teach_poses(cell), twin, options=opts).observations
    result, weights = identify_weighted(robot, mount, block, obs, opts)
    ref = reference_model(robot, mount, block, obs, weights, result, np.zeros(6))
    exact = GeometricTwin(robot, truth, noise_profile("none"), 40)  # the true normal
    arm, _ = prediction_zero(ref, np.zeros(6), 0.5)

    def beam(q: np.ndarray, zero_deg: np.ndarray) -> np.ndarray:
        return arm.flange(np.radians(q + zero_deg))[:3, :3] @ mount.beam

    for q, face, _ in plan_check(arm, ref, np.zeros(6), CheckSettings(seed=40)):
        z, aimed = _aimed(ref, arm, np.zeros(6), 0.5, (), q, face)
        provisional = predict_normal_incidence(arm, mount, block, z, q, face)
        assert aimed is not None and provisional is not None
        r = normal_incidence_residuals(ref, aim_parameters(ref, z),
                                       np.array([aimed.joints_deg, provisional.joints_deg]), face)
        assert np.degrees(np.abs(r[0, :2]).max()) < 1e-6  # normal in the full model
        assert np.degrees(np.abs(r[1, :2]).max()) > 0.02  # ... which the provisional is not
        # the water path: the full model's at the aimed pose
        assert aimed.water_path_mm == pytest.approx(r[0, 2] / float(
            aim_parameters(ref, z)[ref.names.index("sound_speed_scale")]), abs=1e-9)
        true = beam(exact.observe(q, face).joints_deg, z.offsets_deg)

        def off(p: np.ndarray, zero: np.ndarray = z.offsets_deg, true: np.ndarray = true
                ) -> float:
            return float(np.degrees(np.arccos(min(1.0, float(beam(p, zero) @ true)))))

        assert off(aimed.joints_deg) < 0.006 < 0.02 < off(provisional.joints_deg)


def test_the_poses_are_taken_in_the_order_of_least_travel(robot) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(3)
    base = np.array([0.0, 20.0, 90.0, 0.0, 45.0, 0.0])
    poses = [(base + rng.uniform(-60, 60, 6), int(f), bool(f == 0))
             for f in rng.integers(0, 3, 6)]
    start = base + rng.uniform(-60, 60, 6)
    vmax = np.array(robot.speed_max_deg_s)

    def travel(order: list[tuple[np.ndarray, int, bool]]) -> float:
        pts = [start] + [q for q, _, _ in order]
        return sum(move_duration_s(b - a, vmax, 25.0) for a, b in itertools.pairwise(pts))

    best = min(travel(list(p)) for p in itertools.permutations(poses))
    got = travel_order(poses, start, robot, 25.0)
    assert sorted(id(p) for p in got) == sorted(id(p) for p in poses)  # the same poses
    assert travel(got) == pytest.approx(best, rel=1e-12) and best < travel(poses)
    assert travel_order(poses, None, robot, 25.0) == poses  # the arm's place unknown


async def test_the_checks_search_approaches_each_reading_once_from_one_side(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """SearchSettings.reuse_approach (the check's) on an arm with lost motion: the
    calibration's search approaches its peak's target twice in a row (the side-lobe test
    and the reading), the check's once, and its reading is still approached from one
    side: every joint's last motion in its approach direction, at normal incidence."""
    cell = stated_cell(cell, physics_profile("realistic"))
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    for reuse in (False, True):
        emu = EmulatedCell(robot, cell, 7, physics="realistic",
                           can_channel=f"check-reuse-{int(reuse)}")
        ends = await emu.start()
        devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
        try:
            await devices.pulser.configure(cell.pulser.commands())
            search = EchoSearch(robot, mount, block, devices.controller, devices.pulser,
                                devices.digitizer, settings=SearchSettings(reuse_approach=reuse),
                                water_temperature_c=20.0, gain_db=cell.pulser.gain_db,
                                prf_hz=1000.0)
            targets: list[np.ndarray] = []
            move = devices.controller.move_joints

            async def record(q, speed, _move=move, _to=targets):  # type: ignore[no-untyped-def]
                _to.append(np.array(q, dtype=float))
                return await _move(q, speed)

            devices.controller.move_joints = record  # type: ignore[method-assign]
            z = provisional_zero(robot, mount, block, [])
            exact = replace(z, x=np.concatenate([np.radians(emu.world.truth.offsets_deg),
                                                 z.x[6:]]))
            pred = predict_normal_incidence(robot, mount, block, exact,
                                            np.array(cell.teach[2].joints_deg), 2)
            assert pred is not None
            peak = await search.find_peak(2, pred, exact.offsets_deg)
            # an approach made twice in a row: pre, target, pre, target
            twice = any(np.abs(a - c).max() <= REUSE_TOLERANCE_DEG
                        and np.abs(b - d).max() <= REUSE_TOLERANCE_DEG
                        for a, b, c, d in zip(targets, targets[1:], targets[2:], targets[3:],
                                              strict=False))
            assert twice is not reuse
            assert peak.moves == len(targets)
            w = emu.world
            assert np.array_equal(w.arm.direction, search.approach_direction(peak.joints_deg))
            g = echo_geometry(w.truth_robot, w.truth.mount, w.truth.block, w.true_joints_rad())
            assert g is not None and g.face == 2 and np.degrees(g.incidence_rad) < 0.01
        finally:
            await close_devices(devices)
            await emu.close()


def test_the_aim_does_not_wander_along_joint_6_and_the_out_of_plane_squint(  # type: ignore[no-untyped-def]
        robot, block, mount, cell) -> None:
    """Joint 6 and the out-of-plane squint turn this holder's beam alike: the observations
    leave their difference to the squint's prior (the certificate's tolerance). The
    check's aim, the last model updated by each observation, must keep that prior:
    without it (the reference's covariance without the priors' information) the aim's
    estimate wandered along the difference by degrees, and the next searches started
    that far from the echo (the realistic cell's side faces went without an echo)."""
    from uscald.calibration import identification_options

    opts = identification_options(cell)
    assert opts.estimate_squint_out_of_plane and opts.squint_out_of_plane_tol_deg > 0
    prior_deg = opts.squint_out_of_plane_tol_deg / np.sqrt(3.0)
    for seed in SEEDS:
        twin = make_twin(robot, block, mount, seed, "realistic")
        obs = calibrate(robot, mount, block, teach_poses(cell), twin).observations
        result, weights = identify_weighted(robot, mount, block, obs, opts)
        ref = reference_model(robot, mount, block, obs, weights, result, np.zeros(6))
        i6, iq = ref.names.index("offset_j6"), ref.names.index("squint_out_of_plane")
        checked = _observed(robot, ref, twin, 6000 + seed, np.zeros(6))
        for k in range(1, len(checked) + 1):
            z = prediction_zero(ref, np.zeros(6), CheckSettings().change_sigma_deg,
                                tuple(checked[:k]))[1]
            assert abs(np.degrees(z.x[iq] - ref.x[iq])) <= 3 * prior_deg, (seed, k)
            # joint 6 within the change the aim allows for (0.5 deg), far closer in fact
            assert abs(np.degrees(z.x[i6] - ref.x[i6])) <= 0.05, (seed, k)


def test_the_poses_are_the_calibrations_readings_in_the_frame_now(calibrated) -> None:  # type: ignore[no-untyped-def]
    """After an apply (the controller holding another correction) the check's poses are
    still the calibration's observed poses, their readings moved by the correction's
    change; distinct, each face at least twice."""
    _, _, ref = calibrated[0]
    now = np.array([0.01, -0.02, 0.03, 0.0, 0.05, -0.04])
    settings = CheckSettings(seed=7, poses=9)
    arm, _ = prediction_zero(ref, now, settings.change_sigma_deg)
    poses = plan_check(arm, ref, now, settings)
    assert len(poses) == 9
    seen = {(tuple(np.round(q, 9)), f) for q, f, _ in poses}
    assert len(seen) == 9
    moved = [(o.joints_deg + ref.shift_deg(now), o.face) for o in (*ref.taught, *ref.measured)]
    for q, face, _ in poses:
        assert any(f == face and np.allclose(m, q, atol=1e-12) for m, f in moved)
    assert all(sum(f == face for _, f, _ in poses) >= 2 for face in range(3))
