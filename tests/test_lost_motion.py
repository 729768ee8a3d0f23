"""The joints' lost motion in the identification (identification.model's lost_motion_jN,
uscald.compliance.lost_motion_flank): the regressor against the emulated arm's own
physics, the Jacobian's columns, and the reduction's handling of a flank that never
changes."""

from __future__ import annotations

import numpy as np
import pytest

from uscald.compliance import APPROACH_TORQUE_NM, approach_direction, lost_motion_flank
from uscald.config import load_cell, load_robot
from uscald.identification.exact import identify
from uscald.identification.model import IdentificationOptions, MeasurementModel, ParameterLayout
from uscald.identification.observations import Observation, ObservationSet
from uscald.planning import PlannedPose, PlanSettings, plan_poses
from uscald.sim.physics import DrawnArm, physics_profile

ROBOT = load_robot()
CELL = load_cell()


def _poses(n: int, seed: int) -> np.ndarray:
    """Joint vectors around the cell's taught poses (deg), spread as a fine plan's."""
    rng = np.random.default_rng(seed)
    base = np.array([t.joints_deg for t in CELL.teach])
    return base[rng.integers(0, len(base), n)] + rng.normal(0.0, 15.0, (n, 6))


@pytest.mark.parametrize("seed", range(20))
def test_the_flank_the_fit_assumes_is_the_one_the_emulated_gear_sits_on(seed: int) -> None:
    """After the search's unidirectional approach the emulated arm's gear (its own masses,
    within +-15 % and 20 mm of the robot model's, its own preload: uscald.sim.physics)
    sits on the flank the fit's regressor says, at every pose and joint where the robot
    model's torque is clear of the approach's threshold."""
    arm = DrawnArm.draw(physics_profile("realistic").arm, np.random.default_rng(seed),
                        ROBOT.gravity)
    q = np.radians(_poses(200, seed))
    truth = np.array([arm.lost_motion_flank(arm.gravity_torque_nm(ROBOT, qi),
                                            approach_direction(ROBOT, qi)) for qi in q])
    assert ROBOT.gravity is not None
    tau_model = ROBOT.gravity.torques_nm(ROBOT, q)
    clear = np.abs(tau_model) > 3 * APPROACH_TORQUE_NM
    np.testing.assert_array_equal(lost_motion_flank(ROBOT, q)[clear], truth[clear])
    # and near the threshold at least 95 %: the masses' error turns few signs
    assert np.mean(lost_motion_flank(ROBOT, q) == truth) >= 0.95


def test_the_lost_motion_columns_of_the_jacobian_are_exact() -> None:
    obs = ObservationSet.of([Observation(q, i % 3, 60.0) for i, q in enumerate(_poses(30, 1))])
    layout = ParameterLayout([0, 1, 2], IdentificationOptions(estimate_lost_motion=(3, 5)))
    model = MeasurementModel(ROBOT, CELL.transducer.to_mount(), CELL.block.to_block(), obs,
                             layout)
    x = model.initial_guess()
    x[layout.index["lost_motion_j3"]] = np.radians(0.004)
    x[layout.index["lost_motion_j5"]] = np.radians(-0.006)
    _, J = model.evaluate(x)
    assert J is not None
    for name in ("lost_motion_j3", "lost_motion_j5"):
        i = layout.index[name]
        h = 1e-7
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        num = (model.evaluate(xp, False)[0] - model.evaluate(xm, False)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, i], num, rtol=1e-5, atol=1e-6 * np.abs(num).max())
    assert model.flank.shape == (30, 6) and set(np.unique(model.flank)) <= {-1.0, 1.0}
    with pytest.raises(ValueError, match="estimate_lost_motion"):
        ParameterLayout([0, 1, 2], IdentificationOptions(estimate_lost_motion=(7,)))


@pytest.mark.parametrize("seed", range(5))
def test_the_extended_fit_finds_the_lost_motion_where_the_flank_changes(seed: int) -> None:
    """Observations made with the model (the math's test: truth and fit share it) of an
    arm whose every joint has lost motion: where the regressor changes sign between the
    observations the fit finds each half-width within 3 sigma and the offsets within 3
    sigma; a joint on one flank throughout is the offset's (the reduction drops its lost
    motion and says so; where gravity holds it there, the zero is the one the arm works
    at)."""
    rng = np.random.default_rng(100 + seed)
    mount, block = CELL.transducer.to_mount(), CELL.block.to_block()
    opts = IdentificationOptions(extended=True, estimate_lost_motion=(1, 2, 3, 4, 5, 6),
                                 angle_sigma_deg=0.002, distance_sigma_mm=0.005)
    plan = _plan(seed)
    obs = ObservationSet.of([Observation(p.joints_deg, p.face, p.predicted_water_path_mm)
                             for p in plan])
    layout = ParameterLayout([0, 1, 2], opts)
    model = MeasurementModel(ROBOT, mount, block, obs, layout)
    # the truth: offsets, lost motion, the faces where the readings put them
    x = model.initial_guess()
    x[:6] = np.radians(rng.uniform(-0.5, 0.5, 6))
    half = rng.uniform(0.003, 0.01, 6)
    for j in range(6):
        x[layout.index[f"lost_motion_j{j + 1}"]] = np.radians(half[j])
    # each observation at its own normal incidence for that truth: the readings moved
    # until the residuals vanish (Gauss-Newton on the joints, the water path read)
    readings = []
    for p in plan:
        readings.append(_at_normal_incidence(p.joints_deg, p.face, p.predicted_water_path_mm,
                                             x, opts, rng))
    obs = ObservationSet.of(readings)
    res = identify(ROBOT, mount, block, obs, opts)
    kept = set(res.identifiable)
    flank = lost_motion_flank(ROBOT, np.radians(obs.joints_deg))
    values = {p.name: p for p in res.parameters}
    for j in range(6):
        name = f"lost_motion_j{j + 1}"
        if len(set(flank[:, j])) == 1:
            assert name not in kept
            assert any(f"joint {j + 1}'s lost motion is one constant with its offset" in w
                       for w in res.not_identifiable), res.not_identifiable
            continue
        if name in kept:
            p = values[name]
            assert abs(p.value - half[j]) <= 3 * p.sigma + 1e-4, (name, p, half[j])
    # a joint gravity holds on one flank at every pose: the zero found is the one the arm
    # works at, half its lost motion from the middle, with no term for it in the sigma;
    # one the approach holds there: its middle, the lost motion in its sigma
    assert ROBOT.gravity is not None
    tau = ROBOT.gravity.torques_nm(ROBOT, np.radians(obs.joints_deg))
    held = np.all(np.abs(tau) > APPROACH_TORQUE_NM, axis=0) & (
        np.all(tau > 0, axis=0) | np.all(tau < 0, axis=0))
    as_worked = np.degrees(x[:6]) + np.where(held, half * flank[0], 0.0)
    err = np.asarray(res.offsets_deg) - as_worked
    sig = np.asarray(res.offset_sigma_deg)
    assert np.all(np.abs(err) <= 3 * sig + 1e-4), (err, sig)


def _plan(seed: int) -> list[PlannedPose]:
    """A fine plan's poses (planning.plan_poses, the extended one) from the cell's taught
    poses, at the nominal model's normal incidence."""
    mount, block = CELL.transducer.to_mount(), CELL.block.to_block()
    taught = [Observation(np.array(t.joints_deg), t.face, 60.0) for t in CELL.teach]
    plan = plan_poses(ROBOT, mount, block, taught,
                      PlanSettings(n_poses=78, seed=seed, extended=True))
    return [PlannedPose(o.joints_deg, o.face, o.water_path_mm, True) for o in taught] + plan.poses


def _at_normal_incidence(q0_deg: np.ndarray, face: int, water_path_mm: float, x: np.ndarray,
                         opts: IdentificationOptions, rng: np.random.Generator) -> Observation:
    """The reading at which the model with parameters x sees normal incidence on `face`
    near q0 (the least turn of the joints), with the search's noise."""
    mount, block = CELL.transducer.to_mount(), CELL.block.to_block()
    q = q0_deg.astype(float).copy()
    L = water_path_mm
    for _ in range(60):
        m = MeasurementModel(ROBOT, mount, block,
                             ObservationSet.of([Observation(q, face, L)]),
                             ParameterLayout([0, 1, 2], opts))
        r, J = m.evaluate(x)
        assert J is not None
        # the tilt residuals by the least turn of the joints (their columns: the offsets')
        A = J[:2, :6]
        step = -np.linalg.lstsq(A, r[:2], rcond=None)[0]
        step *= min(1.0, np.radians(2.0) / max(float(np.max(np.abs(step))), 1e-300))
        q += np.degrees(step)
        # the water path closes the distance residual: r_d = w (n.p - face - s L)
        L += r[2] / m.w[2]
        if np.max(np.abs(step)) < 1e-11 and abs(r[2]) < 1e-9:
            break
    q += rng.normal(0.0, 0.0005, 6)
    return Observation(q, face, L + rng.normal(0.0, 0.002))
