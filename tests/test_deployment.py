"""Deployable offsets (uscald.deployment): the correction that makes the controller's
nominal kinematics best reach the calibrated model over the cell's scan volume."""

from __future__ import annotations

import numpy as np
import pytest
from calibrated_results import calibrated

from uscald.config import CellConfig, ScanVolumeConfig
from uscald.deployment import (
    ScanVolumeError,
    _tool_errors,
    deployable_offsets,
    sample_scan_poses,
)
from uscald.verification import calibrated_robot


@pytest.fixture(scope="module")
def scan(robot, cell) -> np.ndarray:  # type: ignore[no-untyped-def]
    return sample_scan_poses(robot, cell.transducer.to_mount(), cell.scan_volume_of())


def test_the_scan_poses_lie_in_the_volume(robot, cell, scan) -> None:  # type: ignore[no-untyped-def]
    vol = cell.scan_volume_of()
    mount = cell.transducer.to_mount()
    assert len(scan) == vol.samples
    assert np.all(robot.within_limits(scan))
    F = robot.flange(np.radians(scan))
    p = F[:, :3, 3] + F[:, :3, :3] @ mount.face_mm
    assert np.all(p >= np.array(vol.box_min_mm) - 1e-6)
    assert np.all(p <= np.array(vol.box_max_mm) + 1e-6)
    beam = F[:, :3, :3] @ mount.beam
    angle = np.degrees(np.arccos(np.clip(beam @ np.array(vol.beam_direction), -1, 1)))
    assert angle.max() <= vol.cone_half_angle_deg + 1e-6
    assert angle.max() > 0.5 * vol.cone_half_angle_deg  # the cone is spanned, not a line
    # reproducible from the volume's seed
    assert np.array_equal(scan, sample_scan_poses(robot, mount, vol))


def test_without_dh_deltas_deployable_and_identified_offsets_agree(robot, cell, scan) -> None:  # type: ignore[no-untyped-def]
    res = calibrated(1, 0.0, 0.0)
    dep = deployable_offsets(robot, res, cell.transducer.to_mount(), scan)
    assert dep.offsets_deg == pytest.approx(res.offsets_deg, abs=1e-10)
    assert dep.residual.max_mm < 1e-9 and dep.identified_residual.max_mm < 1e-9


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_the_deployable_offsets_are_the_least_squares_best(robot, cell, scan, seed) -> None:  # type: ignore[no-untyped-def]
    mount = cell.transducer.to_mount()
    res = calibrated(seed, 0.3, 0.02)  # a worn arm's D-H errors
    lever = 60.0
    dep = deployable_offsets(robot, res, mount, scan, orientation_lever_mm=lever)
    assert dep.poses == len(scan)
    arm = calibrated_robot(robot, res)

    def cost(d: np.ndarray) -> float:
        dp, dr = _tool_errors(robot, arm, mount, scan, scan + res.offsets_deg - d)
        return float(np.sum(dp**2) + lever**2 * np.sum(dr**2))

    best = cost(dep.offsets_deg)
    assert best < cost(res.offsets_deg)
    for j in range(6):
        for h in (-1e-3, 1e-3):
            d = dep.offsets_deg.copy()
            d[j] += h
            assert cost(d) > best
    # what it reports is the position error at those offsets
    dp, _ = _tool_errors(robot, arm, mount, scan, scan + res.offsets_deg - dep.offsets_deg)
    assert dep.residual.max_mm == pytest.approx(np.linalg.norm(dp, axis=1).max(), rel=1e-9)
    assert dep.residual.rms_mm < dep.identified_residual.rms_mm


def test_the_default_volume_is_over_the_top_face(cell) -> None:  # type: ignore[no-untyped-def]
    bare = cell.model_copy(update={"scan_volume": None})
    v = bare.scan_volume_of()
    top = -235.0  # the demo block's top face (corner z)
    assert v.box_min_mm[2] == pytest.approx(top + cell.transducer.water_path_min_mm)
    assert v.box_max_mm[2] == pytest.approx(top + cell.transducer.water_path_max_mm)
    assert v.beam_direction == pytest.approx((0.0, 0.0, -1.0))
    assert v.box_max_mm[0] - v.box_min_mm[0] == pytest.approx(cell.block.size_mm)


def test_a_volume_out_of_reach_is_refused_naming_it(robot, cell) -> None:  # type: ignore[no-untyped-def]
    far = cell.model_copy(update={"scan_volume": ScanVolumeConfig(
        box_min_mm=[3000.0, 0.0, 0.0], box_max_mm=[3100.0, 100.0, 100.0])})
    with pytest.raises(ScanVolumeError, match="scan_volume: only 0 of"):
        sample_scan_poses(robot, far.transducer.to_mount(), far.scan_volume_of())


def test_a_volume_the_wrong_way_round_is_a_config_error(cell) -> None:  # type: ignore[no-untyped-def]
    raw = cell.model_dump()
    raw["scan_volume"] = {"box_min_mm": [0.0, 0.0, 0.0], "box_max_mm": [1.0, -1.0, 1.0]}
    with pytest.raises(ValueError, match=r"box_min_mm\[1\] 0.0 is not below box_max_mm\[1\]"):
        CellConfig.model_validate(raw)
