"""A truth that differs from the model: D-H errors, the extended identification with its
identifiable set, the systematic sigma of the stated tolerances, block-frame verification."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import teach_poses

from uscald.config import ConfigError, load_cell
from uscald.identification.exact import build_model, identify
from uscald.identification.model import ALL_DH, IdentificationOptions
from uscald.identification.observations import GrossError, UnobservableError
from uscald.identification.weighting import identify_weighted
from uscald.planning import EXTENDED_FINE
from uscald.procedure import ProcedureSettings, calibrate
from uscald.sim.twin import (
    MOUNT_ERRORS,
    GeometricTwin,
    HiddenTruth,
    model_errors,
    noise_profile,
    perturbed_robot,
)
from uscald.verification import block_seen_with_tool, verify

NOISE = noise_profile("realistic")
TOL = 0.005
ERRORS = MOUNT_ERRORS["levelled"].within(squint_out_of_plane_tol_deg=TOL, yaw_tol_deg=TOL)
OPTS = IdentificationOptions(squint_out_of_plane_tol_deg=TOL, block_yaw_tol_deg=TOL,
                             estimate_block_tilt=("x", "y"))
SEEDS = (0, 1, 2)


def _truth(robot, block, mount, seed, profile="factory", errors=ERRORS):  # type: ignore[no-untyped-def]
    return HiddenTruth.draw(np.random.default_rng(seed), block, mount, errors=errors,
                            noise=NOISE, robot=robot, model=model_errors(profile))


@pytest.fixture(scope="module")
def factory_runs(robot, block, mount, cell):  # type: ignore[no-untyped-def]
    """Seeded cells with factory D-H errors: (twin, observations) of the procedure."""
    runs = []
    for seed in SEEDS:
        tw = GeometricTwin(robot, _truth(robot, block, mount, seed), NOISE, seed)
        # the extended plan: its fine round chosen with the D-H deltas in the criterion
        obs = calibrate(robot, mount, block, teach_poses(cell), tw,
                        options=replace(OPTS, gross_error_alpha=0.0),
                        settings=ProcedureSettings(fine=EXTENDED_FINE)).observations
        runs.append((tw, obs))
    return runs


def test_the_truth_has_its_own_kinematics(robot, block, mount) -> None:  # type: ignore[no-untyped-def]
    """Each link's d, a, alpha and theta are drawn within the profile (link 6's d, a and
    alpha are the mount's); the offset to find is the zero plus the theta error."""
    for seed in range(5):
        t = _truth(robot, block, mount, seed, "worn")
        assert t.robot is not None
        for i, (a, b) in enumerate(zip(t.robot.links, robot.links, strict=True)):
            dl = np.array([a.d_mm - b.d_mm, a.a_mm - b.a_mm])
            da = np.degrees([a.theta_offset_rad - b.theta_offset_rad, a.alpha_rad - b.alpha_rad])
            assert np.all(np.abs(dl) <= 0.3) and np.all(np.abs(da) <= 0.02)
            if i == 5:
                assert np.all(dl == 0) and da[1] == 0
        dtheta = np.degrees([a.theta_offset_rad - b.theta_offset_rad
                             for a, b in zip(t.robot.links, robot.links, strict=True)])
        assert np.allclose(t.true_offsets_deg(robot), t.offsets_deg + dtheta)
        assert np.max(np.abs(dtheta)) > 0
    none = perturbed_robot(robot, model_errors("none"), np.random.default_rng(0))
    assert none is robot
    with pytest.raises(ValueError, match="model errors 'bent'"):
        model_errors("bent")


def test_dh_columns_of_the_jacobian_are_exact(robot, block, mount, factory_runs) -> None:  # type: ignore[no-untyped-def]
    _, obs = factory_runs[0]
    model = build_model(robot, mount, block, obs[:20], replace(OPTS, dh_parameters=ALL_DH))
    rng = np.random.default_rng(4)
    x = model.initial_guess()
    x[6:] += rng.normal(size=x.size - 6) * model.layout.prior()[6:] * 0.3
    _, J = model.evaluate(x)
    assert J is not None
    for name in ("dh_d_2", "dh_a_3", "dh_alpha_4", "dh_alpha_1", "dh_d_5"):
        i = model.layout.index[name]
        h = 1e-6 * model.layout.prior()[i]
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        num = (model.evaluate(xp, False)[0] - model.evaluate(xm, False)[0]) / (2 * h)
        assert np.max(np.abs(J[:, i] - num)) < 1e-5 * max(1.0, np.max(np.abs(num))), name


def test_extended_fit_finds_the_offsets_where_offsets_only_is_refused(  # type: ignore[no-untyped-def]
        robot, block, mount, factory_runs) -> None:
    """Factory D-H errors: the offsets-only fit fails its chi-square test (no offsets),
    the extended one passes it and finds every offset within 0.01 deg and 3 sigma."""
    for tw, obs in factory_runs:
        with pytest.raises(GrossError):
            identify(robot, mount, block, obs, OPTS)
        res = identify(robot, mount, block, obs, replace(OPTS, extended=True))
        err = res.offsets_deg - tw.truth.true_offsets_deg(robot)
        assert np.max(np.abs(err)) < 0.01
        assert np.all(np.abs(err) < 3 * res.offset_sigma_deg)
        assert any(n.startswith("dh_") for n in res.identifiable)
        assert np.allclose(res.offset_sigma_deg, np.hypot(res.offset_sigma_random_deg,
                                                          res.offset_sigma_systematic_deg))


def test_weights_estimated_with_the_extended_fit(robot, block, mount, factory_runs) -> None:  # type: ignore[no-untyped-def]
    """The variance components run on the extended fit's identifiable set: each group's
    variance factor settles near one and the offsets stay within the bound."""
    tw, obs = factory_runs[0]
    res, w = identify_weighted(robot, mount, block, obs, replace(OPTS, extended=True))
    assert res.identifiable and abs(res.variance_factor - 1.0) < 0.05
    assert 0.005 < w.angle_sigma_deg < 0.02 and 0.005 < w.distance_sigma_mm < 0.03
    assert np.max(np.abs(res.offsets_deg - tw.truth.true_offsets_deg(robot))) < 0.01


def test_the_identifiable_set_names_what_cannot_be_seen(robot, block, mount, factory_runs) -> None:  # type: ignore[no-untyped-def]
    _, obs = factory_runs[0]
    res = identify(robot, mount, block, obs, replace(OPTS, extended=True))
    words = res.not_identifiable
    assert any("base along z" in s and "top face" in s for s in words)
    assert any("along the beam" in s and "faces' positions" in s for s in words)
    assert any("length scale with the sound speed" in s for s in words)
    assert any("joints 2 and 3 are parallel" in s for s in words)
    for name in ("dh_d_1", "dh_a_6", "dh_d_6", "dh_alpha_6"):
        assert name not in res.identifiable
    assert res.identifiable[:6] == [f"offset_j{j}" for j in range(1, 7)]


def test_systematic_sigma_grows_with_the_tolerance(robot, block, mount, factory_runs) -> None:  # type: ignore[no-untyped-def]
    """The block's yaw is joint 1's offset: its share of joint 1's sigma is tol / sqrt(3),
    and the squint's of joint 6's."""
    _, obs = factory_runs[1]
    ext = replace(OPTS, extended=True)
    prev = 0.0
    for tol in (0.002, 0.02, 0.2):
        res = identify(robot, mount, block, obs, replace(ext, block_yaw_tol_deg=tol,
                                                         squint_out_of_plane_tol_deg=tol))
        j1 = abs(res.systematic_sources_deg["block_tilt_z"][0])
        j6 = abs(res.systematic_sources_deg["squint_out_of_plane"][5])
        assert j1 == pytest.approx(tol / np.sqrt(3), rel=0.05)
        assert j6 == pytest.approx(tol / np.sqrt(3), rel=0.05)
        assert res.offset_sigma_systematic_deg[0] > prev
        prev = res.offset_sigma_systematic_deg[0]
    plain = identify(robot, mount, block, obs, replace(ext, block_yaw_tol_deg=0.0,
                                                       squint_out_of_plane_tol_deg=0.0))
    assert "block_tilt_z" not in plain.systematic_sources_deg


def test_block_frame_verification_removes_a_pure_block_shift(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    """The block 3 mm off where the cell thinks it is, the arm's zero right: in the base
    frame nothing is wrong, against the block the shift is all there is before, and
    after calibration (the block estimated) it is gone."""
    shift = np.array([3.0, -2.0, 4.0])
    shifted = replace(block, corner_mm=block.corner_mm + shift)
    t = HiddenTruth(np.zeros(6), shifted, mount)
    tw = GeometricTwin(robot, t, noise_profile("none"), 0)
    res = calibrate(robot, mount, block, teach_poses(cell), tw).result
    f = verify(robot, mount, block, res, np.array(cell.verification_reference_deg),
               tw.true_point, block_seen_with_tool(t.block, t.mount, mount)).as_dict()
    assert f["before_max_abs_mm"] < 1e-6
    assert f["before_max_mm"] == pytest.approx(float(np.linalg.norm(shift)), abs=1e-6)
    assert f["after_max_mm"] < 1e-4
    assert f["after_max_abs_mm"] < 1e-4


def test_worn_arm_within_the_worn_bound(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    tw = GeometricTwin(robot, _truth(robot, block, mount, 5, "worn"), NOISE, 5)
    obs = calibrate(robot, mount, block, teach_poses(cell), tw,
                    options=replace(OPTS, gross_error_alpha=0.0)).observations
    res = identify(robot, mount, block, obs, replace(OPTS, extended=True))
    err = res.offsets_deg - tw.truth.true_offsets_deg(robot)
    assert np.max(np.abs(err)) < 0.02
    f = verify(robot, mount, block, res, np.array(cell.verification_reference_deg),
               tw.true_point, block_seen_with_tool(tw.truth.block, tw.truth.mount, mount))
    assert f.as_dict()["after_max_mm"] < 0.2


def test_the_unobservable_stay_refused_in_the_extended_fit(  # type: ignore[no-untyped-def]
        robot, block, mount, factory_runs) -> None:
    _, obs = factory_runs[2]
    ext = replace(OPTS, extended=True)
    # (the squint estimated without a certificate: with one it is its prior, and the beam
    # is determined, tests/test_beam_direction.py)
    for opts, words in ((replace(ext, estimate_squint_out_of_plane=True,
                                 squint_out_of_plane_tol_deg=0.0), "squint"),
                        (replace(ext, estimate_block_tilt=("x", "y", "z")), "about base z")):
        with pytest.raises(UnobservableError, match=words):
            identify(robot, mount, block, obs, opts)
    with pytest.raises(UnobservableError):
        identify(robot, mount, block, [o for o in obs if o.face == 2], ext)


def test_the_cell_states_its_tolerances(tmp_path) -> None:  # type: ignore[no-untyped-def]
    cell = load_cell()
    assert cell.transducer.squint_out_of_plane_tol_deg == 0.005
    assert cell.block.yaw_tol_deg == 0.005
    demo = Path(__file__).parent.parent / "config" / "cells" / "demo_cell.toml"
    text = demo.read_text().replace("yaw_tol_deg = 0.005", "yaw_tol_deg = -1")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match="yaw_tol_deg"):
        load_cell(str(bad))


def test_the_emulated_cell_differs_from_the_model_by_default(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """What `uscald demo`, `uscald sim` and the embedded daemon run: with realistic noise
    the arm has factory D-H errors, the block is levelled within the cell's tolerance and
    the squint and yaw no measurement sees are within the cell's stated tolerances; the
    nominal arm only when asked for (or without noise)."""
    from uscald.sim.world import CellWorld

    lev, yaw = cell.block.levelling_tol_deg, cell.block.yaw_tol_deg
    sq = cell.transducer.squint_out_of_plane_tol_deg
    assert lev > 0 and yaw > 0 and sq > 0
    tilts, yaws, squints = [], [], []
    for seed in range(12):
        t = CellWorld.build(robot, cell, seed).truth
        assert t.robot is not None  # its own D-H table
        d = [a.d_mm - b.d_mm for a, b in zip(t.robot.links, robot.links, strict=True)]
        assert 0 < np.max(np.abs(d)) <= 0.1
        tilt = np.degrees(t.block.tilt_rad)
        tilts.append(np.abs(tilt[:2]).max())
        yaws.append(abs(tilt[2]))
        squints.append(abs(t.squint_deg[1]))
    assert 0 < max(tilts) <= lev and max(tilts) > lev / 2
    assert 0 < max(yaws) <= yaw and 0 < max(squints) <= sq
    assert CellWorld.build(robot, cell, 0, model="none").truth.robot is None
    ideal = CellWorld.build(robot, cell, 0, noise="none").truth
    assert ideal.robot is None and not np.any(ideal.block.tilt_rad)


def test_a_run_fits_what_the_cell_config_asks_for(cell) -> None:  # type: ignore[no-untyped-def]
    from uscald.calibration import EXTENDED_FINE_POSES, RunOptions, identification_options
    from uscald.procedure import FINE

    o = identification_options(cell)
    assert o.extended and o.estimate_block_tilt == ("x", "y")
    assert o.squint_out_of_plane_tol_deg == cell.transducer.squint_out_of_plane_tol_deg
    assert o.block_yaw_tol_deg == cell.block.yaw_tol_deg
    run = RunOptions.for_cell(cell, seed=3)
    assert run.fine.extended and run.fine.n_poses == EXTENDED_FINE_POSES and run.seed == 3
    assert not run.steering.extended and run.steering.gross_error_alpha == 0.0
    assert RunOptions.for_cell(cell, fine_poses=7).fine.n_poses == 7
    plain = cell.model_copy(update={"identification": cell.identification.model_copy(
        update={"model": "offsets"})})
    assert not identification_options(plain).extended
    assert RunOptions.for_cell(plain).fine == FINE
