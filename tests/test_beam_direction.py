"""The beam's direction calibrated with the zero (issue 15 item 1; docs/method.md, section
13): joint 6's offset and the out-of-plane squint turn the beam about one axis, so the
observations determine their combination (the beam) and each alone only to the
certificate's tolerance, unless the transducer is turned in its holder (a reversal)."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import teach_poses

from uscald.calibration import CalibrationFailedError, _Run, identification_options
from uscald.deployment import deployable_offsets, sample_scan_poses
from uscald.geometry import turned_mount
from uscald.identification.exact import beam_azimuth_rad, build_model, identify
from uscald.identification.model import IdentificationOptions
from uscald.identification.observability import analyse
from uscald.identification.observations import Observation
from uscald.identification.weighting import identify_weighted
from uscald.procedure import calibrate
from uscald.sim.twin import MOUNT_ERRORS, GeometricTwin, HiddenTruth, noise_profile

NOISE = noise_profile("realistic")
SEEDS = range(5)
WIDE, TIGHT = 0.5, 0.005  # a real probe's squint (ASTM E1065: tenths of a degree), the demo's


def _cell(cell, tol):  # type: ignore[no-untyped-def]
    """The demo cell with both squints' tolerance `tol`, the offsets-only model (the
    extended one's reduction is tested through the devices: benchmarks/device_accuracy)."""
    c = cell.model_copy(update={"transducer": cell.transducer.model_copy(update={
        "squint_in_plane_tol_deg": tol, "squint_out_of_plane_tol_deg": tol})})
    return c.model_copy(update={"identification": c.identification.model_copy(
        update={"model": "offsets"})})


def _truth(block, mount, seed, tol):  # type: ignore[no-untyped-def]
    """A cell with both squints drawn within +-tol (the same draws for every tol)."""
    errors = MOUNT_ERRORS["realistic"].within(squint_out_of_plane_tol_deg=tol, yaw_tol_deg=0.0,
                                              squint_in_plane_tol_deg=tol)
    return HiddenTruth.draw(np.random.default_rng(seed), block, mount, errors=errors,
                            noise=NOISE)


def _observe(robot, block, mount, cell, truth, seed, kind=None):  # type: ignore[no-untyped-def]
    """The procedure's observations of `truth`; with `kind`, the same again with the
    holder turned (the twin's truth turned the same way), tagged holder 1."""
    opts = replace(identification_options(cell), gross_error_alpha=0.0)
    tw = GeometricTwin(robot, truth, NOISE, seed)
    obs = calibrate(robot, mount, block, teach_poses(cell), tw, options=opts).observations
    if kind is None:
        return obs
    nominal = turned_mount(mount, kind)
    teach = teach_poses(cell)
    if kind == "flange":  # the beam points the other way: joint 6 half a turn round
        teach = [(q + np.array([0, 0, 0, 0, 0, -180.0 if q[5] > 0 else 180.0]), f)
                 for q, f in teach]
    tw2 = GeometricTwin(robot, truth.turned(kind, mount), NOISE, seed + 1000)
    more = calibrate(robot, nominal, block, teach, tw2,
                     options=replace(opts, estimate_squint_out_of_plane=False)).observations
    return obs + [Observation(o.joints_deg, o.face, o.water_path_mm, 1) for o in more]


def _true_beam_j6_deg(mount, truth) -> float:  # type: ignore[no-untyped-def]
    psi, chi = np.radians(truth.squint_deg)
    return float(truth.offsets_deg[5] + np.degrees(beam_azimuth_rad(mount, psi, chi)))


def _beam_error_deg(robot, mount, truth, offsets_deg, tool_beam, q_deg) -> float:  # type: ignore[no-untyped-def]
    """Largest angle at poses q (the controller's nominal kinematics, `offsets_deg` in the
    correction) between the real beam and the one the cell believes (`tool_beam`)."""
    real = robot.flange(np.radians(q_deg - offsets_deg + truth.offsets_deg))[:, :3, :3] \
        @ truth.mount.beam
    said = robot.flange(np.radians(q_deg))[:, :3, :3] @ tool_beam
    return float(np.degrees(np.max(np.arccos(np.clip(np.einsum("ij,ij->i", real, said),
                                                     -1, 1)))))


def test_the_null_space_is_joint6_against_the_squint(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    """The math: with the squint estimated and no prior, the one direction the observations
    do not see is (delta_6, chi) = (1, -1) rad (the beam at right angles to joint 6's
    axis: the squint turns it about that axis, and the face centre, on the beam's line
    through the axis, moves across the beam only). A holder indexed 180 deg on the flange
    keeps it (a turn about joint 6's axis commutes with joint 6); the transducer turned
    in its holder removes it (the squint reverses, joint 6 does not)."""
    truth = _truth(block, mount, 0, WIDE)
    wide = _cell(cell, WIDE)
    opts = IdentificationOptions(estimate_squint_out_of_plane=True)
    for kind, seen in ((None, False), ("flange", False), ("transducer", True)):
        obs = _observe(robot, block, mount, wide, truth, 0, kind)
        m = build_model(robot, mount, block, obs, replace(opts, reversal=kind or "transducer"))
        x = m.initial_guess()
        x[:6] = np.radians(truth.offsets_deg)
        _, J = m.evaluate(x)
        assert J is not None
        prior = m.layout.prior()
        _, sv, Vt = np.linalg.svd(J * prior, full_matrices=False)
        v = Vt[-1] * prior  # the weakest direction, in rad and mm
        v /= v[m.layout.index["squint_out_of_plane"]]
        report = analyse(J, m.layout.names, prior)
        if seen:
            assert sv[-1] / sv[0] > 1e-3, kind
            assert not report.weak or all("offset_j6" not in g for g in report.weak)
        else:
            assert sv[-1] / sv[0] < 1e-5, kind
            assert v[5] == pytest.approx(-1.0, abs=1e-3), kind
            others = np.delete(v, [5, m.layout.index["squint_out_of_plane"]])
            faces = np.array([n.startswith("face_") for n in m.layout.names
                              if n not in ("offset_j6", "squint_out_of_plane")])
            # the other angles by < 1e-3 rad per rad, the faces by < 1 mm per rad (0.01 mm
            # at 0.5 deg: the beam a little off normal at this point)
            assert np.all(np.abs(others[~faces]) < 1e-3) and np.all(np.abs(others[faces]) < 1), kind


def test_beam_direction_with_a_real_squint(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    """Both squints within +-0.5 deg, 5 seeds (and the same cells with +-0.005 deg):
    joint 6 for the beam within 2 sigma of the truth's combination (in the median, none
    beyond 4; sigma < 0.005 deg), joint 6's mechanical zero with a sigma that
    covers its error (the certificate's), the in-plane squint within 2 sigma; and the
    deployable offsets put the beam as right over the scan volume as with a tight squint
    (the beam as the run says it is, BeamEstimate.tool_beam), over the seeds."""
    scan = sample_scan_poses(robot, mount, cell.scan_volume_of())
    errors: dict[float, list[float]] = {WIDE: [], TIGHT: []}
    z_beam: list[float] = []  # joint 6 for the beam: |error| / sigma
    z_zero: list[float] = []  # joint 6's mechanical zero: the same
    for seed in SEEDS:
        for tol in (WIDE, TIGHT):
            c = _cell(cell, tol)
            truth = _truth(block, mount, seed, tol)
            obs = _observe(robot, block, mount, c, truth, seed)
            res, _ = identify_weighted(robot, mount, block, obs, identification_options(c))
            b = res.beam
            assert b is not None and not b.zero_determined
            z_beam.append(abs(b.j6_beam_deg - _true_beam_j6_deg(mount, truth))
                          / b.j6_beam_sigma_deg)
            assert b.j6_beam_sigma_deg < 0.005
            z_zero.append(abs(b.j6_zero_deg - truth.offsets_deg[5]) / b.j6_zero_sigma_deg)
            # the certificate's (uniform: tol / sqrt(3)) with the beam's in quadrature
            assert b.j6_zero_sigma_deg == pytest.approx(
                np.hypot(tol / np.sqrt(3), b.j6_beam_sigma_deg), rel=0.05)
            assert abs(b.in_plane_deg - truth.squint_deg[0]) <= 2 * b.in_plane_sigma_deg + 1e-4
            assert any("joint 6's mechanical zero alone" in s for s in res.not_identifiable)
            dep = deployable_offsets(robot, res.for_beam(), mount, scan)
            errors[tol].append(_beam_error_deg(robot, mount, truth, dep.offsets_deg,
                                               b.tool_beam, scan))
    # (each seed's pose plans, hence its noise, differ with the squint: compared over
    # the seeds; the error is the other joints' noise, a few thousandths of a degree)
    # honest sigmas: 95 % within 2 sigma (here at least 8 of the 10), none beyond 3
    # joint 6's zero: honest sigmas (95 % within 2 sigma; here at least 8 of the 10)
    assert max(z_zero) < 3 and np.mean(np.array(z_zero) <= 2) >= 0.8, z_zero
    # joint 6 for the beam: within 2 sigma in the median; seeds 3 and 4 reach 2.2-3.3
    # sigma with either squint (the combination's sigma is the former fit's joint 6
    # sigma, optimistic on this twin by the same amount: not the squint's doing)
    assert np.median(z_beam) <= 2 and max(z_beam) < 4, z_beam
    assert max(z_zero[::2]) < np.sqrt(3) + 0.1  # +-0.5 deg: the certificate's, uniform
    assert max(errors[WIDE]) < 0.01, errors
    assert np.median(errors[WIDE]) <= 1.5 * np.median(errors[TIGHT]) + 0.002, errors


@pytest.mark.parametrize("kind", ["transducer", "flange"])
def test_a_reversal_separates_joint6_from_the_squint(robot, block, mount, cell, kind) -> None:  # type: ignore[no-untyped-def]
    """Observations with the transducer turned 180 deg in its holder as well: joint 6's
    mechanical zero and the squint each determined to their sigmas (a few thousandths of
    a degree). The holder indexed 180 deg on the flange instead separates nothing, and
    the result says so."""
    c = _cell(cell, WIDE)
    for seed in (0, 1):
        truth = _truth(block, mount, seed, WIDE)
        obs = _observe(robot, block, mount, c, truth, seed, kind)
        res = identify(robot, mount, block, obs, replace(identification_options(c),
                                                         reversal=kind))
        b = res.beam
        assert b is not None and b.reversal == kind
        assert abs(b.j6_beam_deg - _true_beam_j6_deg(mount, truth)) <= 3 * b.j6_beam_sigma_deg
        zero_err = b.j6_zero_deg - truth.offsets_deg[5]
        chi_err = b.out_of_plane_deg - truth.squint_deg[1]
        assert abs(zero_err) <= 3 * b.j6_zero_sigma_deg
        assert abs(chi_err) <= 3 * b.out_of_plane_sigma_deg + 1e-4
        if kind == "transducer":
            assert b.zero_determined and b.j6_zero_sigma_deg < 0.005
            assert res.offset_sigma_deg[5] < 0.005
        else:
            assert not b.zero_determined and b.j6_zero_sigma_deg > 0.2
            assert any("cannot separate them" in s for s in res.not_identifiable)


def _validate(cell, result):  # type: ignore[no-untyped-def]
    run = SimpleNamespace(cell=cell, notes=[], phase=None, progress=lambda *_a: None)
    before = SimpleNamespace(values_deg=(0.0,) * 6)  # the correction measured on
    return _Run.validate(run, result, before,  # type: ignore[arg-type]
                         result.for_beam().offsets_deg), run.notes


def test_validation_checks_the_beam_not_joint6s_zero_alone(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    """A squint certificate of 0.55 deg leaves joint 6's zero alone at 0.32 deg (1 sigma),
    beyond max_tolerance_sigma_deg (0.3): the run was refused and wrote nothing. The beam
    (joint 6 with the squint) is determined: the run passes on it and says what it knows
    of each; where the beam itself is not determined within the check, it is refused."""
    c = _cell(cell, 0.55)
    truth = _truth(block, mount, 2, 0.55)
    obs = _observe(robot, block, mount, c, truth, 2)
    res, _ = identify_weighted(robot, mount, block, obs, identification_options(c))
    assert res.offset_sigma_deg[5] > c.checks.max_tolerance_sigma_deg
    checks, notes = _validate(c, res)
    j6 = [k for k in checks if k.name.startswith("J6 offset")]
    assert [k.name for k in j6] == ["J6 offset for the beam sigma (deg), with the squint"]
    assert j6[0].passed and j6[0].value < 0.005
    assert any("joint 6's mechanical zero alone is known to 0.32 deg" in n for n in notes)
    strict = c.model_copy(update={"checks": c.checks.model_copy(
        update={"max_offset_sigma_deg": j6[0].value / 2})})
    with pytest.raises(CalibrationFailedError, match="J6 offset for the beam sigma"):
        _validate(strict, res)
