"""The calibrated model exported (uscald.export): the URDF through a standard parser
(yourdfpy), the TOML through uscald's own loader, the D-H CSV through the paper
format's, each the calibrated model's forward kinematics at the controller's joints."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import yourdfpy
from calibrated_results import calibrated

from uscald.compensation import CalibratedCell
from uscald.config import load_dh_csv, load_robot
from uscald.export import export
from uscald.verification import joint_sag_deg


@pytest.fixture(scope="module")
def cell_model(robot) -> CalibratedCell:  # type: ignore[no-untyped-def]
    res = calibrated(5, 0.3, 0.02)  # a worn arm's deltas, offsets in +-5 deg
    before = np.array([0.4, -0.3, 0.2, 0.1, -0.2, 0.3])
    held = before + res.offsets_deg + np.array([0.01, -0.02, 0.015, -0.03, 0.02, 0.01])
    return CalibratedCell(robot, res, before, held)


def random_joints(robot, n: int, seed: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Controller readings within the travel ranges."""
    lo, hi = robot.convention.limits_to_controller(np.array(robot.joint_min_deg),
                                                   np.array(robot.joint_max_deg))
    return np.random.default_rng(seed).uniform(lo, hi, (n, 6))


def calibrated_flange(cell: CalibratedCell, q_controller_deg: np.ndarray) -> np.ndarray:
    """Where the calibrated model puts the flange at the controller's readings (the
    zero the correction held misses added; no sag: the result estimated none)."""
    conv = cell.nominal.convention
    assert not np.any(joint_sag_deg(cell.nominal, cell.result, np.zeros(6)))
    q = conv.to_model(q_controller_deg) + cell.zero_deg
    return cell.arm.flange(np.radians(q))


def test_the_urdf_through_yourdfpy_is_the_calibrated_model(robot, cell_model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "tx90l_calibrated.urdf"
    path.write_text(export(cell_model, "urdf", "abc"))
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True)
    names = [f"joint_{j}" for j in range(1, 7)]
    assert urdf.actuated_joint_names == names
    q = random_joints(robot, 200, 1)
    want = calibrated_flange(cell_model, q)
    worst = 0.0
    for row, W in zip(q, want, strict=True):
        urdf.update_cfg(dict(zip(names, np.radians(row), strict=True)))
        T = urdf.get_transform("link_6", "base_link")
        worst = max(worst, float(np.abs(T[:3, 3] * 1000.0 - W[:3, 3]).max()))
        assert np.abs(T[:3, :3] - W[:3, :3]).max() < 1e-12
    assert worst < 1e-6  # mm
    # and its ranges are the controller's
    lo, _ = robot.convention.limits_to_controller(np.array(robot.joint_min_deg),
                                                  np.array(robot.joint_max_deg))
    assert np.degrees([urdf.joint_map[n].limit.lower for n in names]) == pytest.approx(lo)


def test_the_toml_loads_back_with_the_same_kinematics(robot, cell_model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "calibrated.toml"
    path.write_text(export(cell_model, "toml", "abc"))
    back = load_robot(str(path))
    q = random_joints(robot, 200, 2)
    got = back.flange(np.radians(back.convention.to_model(q)))
    assert np.abs(got - calibrated_flange(cell_model, q)).max() < 1e-9
    assert back.joint_min_deg == pytest.approx(robot.joint_min_deg)
    assert back.gravity is not None and robot.gravity is not None
    assert back.gravity.masses == robot.gravity.masses
    # a calibrated model is not the nominal one
    assert np.abs(robot.flange(np.radians(robot.convention.to_model(q))) - got).max() > 0.1


def test_the_dh_csv_is_the_calibrated_table_with_its_deltas(robot, cell_model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    text = export(cell_model, "dh-csv")
    path = Path(tmp_path / "dh.csv")
    path.write_text(text)
    back = load_dh_csv(path).to_model()  # model angles: a bare table has no convention
    q = random_joints(robot, 50, 3)
    got = back.flange(np.radians(robot.convention.to_model(q)))
    assert np.abs(got - calibrated_flange(cell_model, q)).max() < 1e-9
    rows = np.genfromtxt(io.StringIO(text), delimiter=",", names=True)
    d = {p.name: p.value for p in cell_model.result.parameters}
    assert rows["a_delta_mm"] == pytest.approx([d[f"dh_a_{i}"] for i in range(1, 7)])
    assert rows["zero_deg"] == pytest.approx(cell_model.zero_deg)


def test_an_unknown_format_is_refused_naming_it(cell_model) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="format 'step': expected one of urdf, dh-csv, toml"):
        export(cell_model, "step")
