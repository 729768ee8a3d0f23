"""The controller's joint convention (config/robots/staubli_tx90l.toml, [convention]):
the model's kinematics through the map are the arm's as ROS-Industrial publishes them,
the wire carries the controller's angles and the client hands out the model's."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from uscald.config import ConfigError, _find, load_robot
from uscald.devices.controller import (
    ControllerSettings,
    StaubliController,
    zero_adjustment_lines,
)
from uscald.errors import MotionLimitError
from uscald.kinematics import JointConvention, RobotModel
from uscald.sim.controller import ControllerEmulator
from uscald.sim.paper import PAPER_POSE_CONTROLLER_DEG, PAPER_POSE_DEG
from uscald.sim.world import CellWorld

# ROS-Industrial's TX90L, as published in
# https://github.com/ros-industrial/staubli_experimental/blob/7d8173f73ca2010646eeb7ef180dee22cefdfa30/staubli_tx90_support/urdf/tx90l_macro.xacro
# (commit 7d8173f73ca2010646eeb7ef180dee22cefdfa30): joint_1..joint_6, each its origin
# (xyz in m, rpy in rad) in the parent link and its axis; the limits (deg) of the
# Staubli instruction manual that the file copies. Upright at zero, as a CS8 reads.
URDF_JOINTS = (  # (xyz_m, rpy_rad, axis)
    ((0.0, 0.0, 0.478), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    ((0.050, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ((0.0, 0.05, 0.500), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    ((0.0, 0.0, 0.550), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ((0.0, 0.0, 0.100), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
)
URDF_MIN_DEG = (-180.0, -130.0, -145.0, -270.0, -115.0, -270.0)
URDF_MAX_DEG = (180.0, 147.5, 145.0, 270.0, 140.0, 270.0)
# The file's "base" frame (Staubli world coordinates): base_link + (0, 0, 0.478) m.
URDF_BASE_XYZ_M = (0.0, 0.0, 0.478)


def _transform(xyz_mm: np.ndarray, rot: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = xyz_mm
    return t


def urdf_fk(q_rad: np.ndarray) -> np.ndarray:
    """base_link -> link_6 (mm): each joint's fixed origin (URDF rpy: fixed axes x, y, z,
    i.e. Rz(y) Ry(p) Rx(r)), then the rotation by q about its axis."""
    out = np.eye(4)
    for (xyz, rpy, axis), q in zip(URDF_JOINTS, q_rad, strict=True):
        origin = _transform(np.array(xyz) * 1000.0, Rotation.from_euler("xyz", rpy).as_matrix())
        turn = _transform(np.zeros(3), Rotation.from_rotvec(np.array(axis) * q).as_matrix())
        out = out @ origin @ turn
    return out


def rotation_error_rad(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).as_rotvec()))


def fk_disagreement(robot: RobotModel, conv: JointConvention, q_ctl_deg: np.ndarray
                    ) -> tuple[float, float, np.ndarray]:
    """The model's flange through `conv` against the URDF's link_6, at controller joints:
    the base transform is the URDF's published base frame (the model's frame 0 is the
    shoulder, Staubli's world frame), the flange transform is solved once at the zero
    reading. Returns the worst position (mm) and rotation (rad) error and the flange
    transform."""
    base = np.linalg.inv(_transform(np.array(URDF_BASE_XYZ_M) * 1000.0, np.eye(3)))
    model0 = robot.flange(np.radians(conv.to_model(np.zeros(6))))
    flange = np.linalg.inv(urdf_fk(np.zeros(6))) @ np.linalg.inv(base) @ model0
    pos = rot = 0.0
    for q in q_ctl_deg:
        m = robot.flange(np.radians(conv.to_model(q)))
        u = base @ urdf_fk(np.radians(q)) @ flange
        pos = max(pos, float(np.linalg.norm(m[:3, 3] - u[:3, 3])))
        rot = max(rot, rotation_error_rad(m, u))
    return pos, rot, flange


def random_controller_joints(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(URDF_MIN_DEG, URDF_MAX_DEG, (n, 6))


def test_model_fk_through_the_map_is_the_urdf_fk(robot: RobotModel) -> None:
    """200 random joint vectors within the controller's ranges: the model's flange pose
    through the config's map equals the URDF's up to the fixed base and flange transforms."""
    q = random_controller_joints(200, seed=8)
    pos, rot, flange = fk_disagreement(robot, robot.convention, q)
    assert pos < 1e-6 and rot < 1e-9, (pos, rot)
    # The flange transform found: Table 1's frame 6 is the URDF's link_6 turned 180 deg
    # about the flange axis and 115 mm further out along it (d6 = 215 mm against 100).
    assert np.allclose(flange[:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    assert np.allclose(flange[:3, 3], [0.0, 0.0, 115.0], atol=1e-9)
    # the CS8's zero is the model's upright pose (0, 0, -90, 0, 90, 0)
    assert np.allclose(robot.convention.to_model(np.zeros(6)), [0, 0, -90, 0, 90, 0])


def test_a_wrong_map_is_caught(robot: RobotModel) -> None:
    """The comparison can fail: no map, each sign flipped and each of joints 1-5 shifted
    by 1 deg all disagree with the URDF, by millimetres or (J6's sign: the flange's
    origin is on its axis) by degrees. (A shift of J6 is the same as a turned flange
    frame: the flange transform takes it, as its structure above says.)"""
    q = random_controller_joints(50, seed=9)
    conv = robot.convention
    wrong = [JointConvention()]
    for j in range(6):
        s = list(conv.sign)
        s[j] = -s[j]
        wrong.append(JointConvention(tuple(s), conv.offset_deg))
    for j in range(5):
        o = list(conv.offset_deg)
        o[j] += 1.0
        wrong.append(JointConvention(conv.sign, tuple(o)))
    for w in wrong:
        pos, rot, _ = fk_disagreement(robot, w, q)
        assert pos > 1.0 or rot > np.radians(1.0), w


def test_the_papers_pose_is_a_controller_reading(robot: RobotModel) -> None:
    """The paper read its calibration pose from Staubli's software: in the controller's
    convention it is inside the ranges with the flange pointing straight down; the twin's
    copy in model angles is the same pose."""
    assert np.allclose(robot.convention.to_model(PAPER_POSE_CONTROLLER_DEG), PAPER_POSE_DEG)
    assert robot.within_limits(PAPER_POSE_DEG)
    assert not robot.within_limits(PAPER_POSE_CONTROLLER_DEG)  # J3 read as a model angle
    flange = robot.flange(np.radians(PAPER_POSE_DEG))
    assert np.allclose(flange[:3, 2], [0.0, 0.0, -1.0], atol=1e-3)


def test_the_limits_are_the_controllers(robot: RobotModel) -> None:
    """The config states the ranges in the controller's convention (the URDF's, the arm
    manual's); the model holds them converted, and every controller reading inside them
    is a model angle inside the model's."""
    lo, hi = robot.convention.limits_to_controller(np.array(robot.joint_min_deg),
                                                   np.array(robot.joint_max_deg))
    assert np.allclose(lo, URDF_MIN_DEG) and np.allclose(hi, URDF_MAX_DEG)
    q = random_controller_joints(200, seed=10)
    assert np.all(robot.within_limits(robot.convention.to_model(q)))
    # J3: 90 deg apart; J5: turned round and 90 deg apart
    assert (robot.joint_min_deg[2], robot.joint_max_deg[2]) == (-235.0, 55.0)
    assert (robot.joint_min_deg[4], robot.joint_max_deg[4]) == (-50.0, 205.0)


angles = st.floats(-1000.0, 1000.0, allow_nan=False)
conventions = st.builds(
    JointConvention,
    st.tuples(*[st.sampled_from([1.0, -1.0])] * 6),
    st.tuples(*[st.floats(-360.0, 360.0, allow_nan=False)] * 6),
)


@settings(max_examples=200, deadline=None)
@given(conventions, st.lists(angles, min_size=6, max_size=6),
       st.lists(st.floats(-10.0, 10.0, allow_nan=False), min_size=6, max_size=6))
def test_the_map_round_trips(conv: JointConvention, q: list[float], d: list[float]) -> None:
    """model -> controller -> model is the identity (to rounding); a difference of
    angles maps by the sign alone, consistently with the angles' map."""
    m = np.array(q)
    assert np.allclose(conv.to_model(conv.to_controller(m)), m, rtol=0, atol=1e-9)
    assert np.allclose(conv.to_controller(conv.to_model(m)), m, rtol=0, atol=1e-9)
    dd = np.array(d)
    assert np.allclose(conv.to_model(m + dd) - conv.to_model(m), conv.delta_to_model(dd),
                       rtol=0, atol=1e-9)
    assert np.array_equal(conv.delta_to_controller(conv.delta_to_model(dd)), dd)
    lo, hi = conv.limits_to_model(m - 1.0, m + 1.0)
    assert np.all(lo < hi)
    back = conv.limits_to_controller(lo, hi)
    assert np.allclose(back[0], m - 1.0, atol=1e-9) and np.allclose(back[1], m + 1.0, atol=1e-9)


def _robot_file(tmp_path: Path, sign_line: str) -> Path:
    text = _find("robots", "staubli_tx90l").read_text()
    assert "sign = [1, 1, 1, -1, -1, 1]" in text
    f = tmp_path / "arm.toml"
    f.write_text(text.replace("sign = [1, 1, 1, -1, -1, 1]", sign_line))
    return f


@pytest.mark.parametrize(("line", "value"), [("sign = [1, 1, 1, 2, -1, 1]", "2"),
                                             ("sign = [1, 1, 1, -1, 1.0, 1]", "1.0"),
                                             ("sign = [1, 1, 1, -1, 0, 1]", "0")])
def test_a_bad_sign_is_a_clear_error(tmp_path: Path, line: str, value: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_robot(str(_robot_file(tmp_path, line)))
    msg = str(err.value)
    assert "convention.sign" in msg and value in msg and "1 or -1" in msg, msg
    with pytest.raises(ValueError, match=r"sign J2 = 0.5 is not \+1 or -1"):
        JointConvention((1.0, 0.5, 1.0, 1.0, 1.0, 1.0), (0.0,) * 6)


async def test_the_wire_carries_controller_angles_the_client_model_angles(
        robot: RobotModel, cell) -> None:  # type: ignore[no-untyped-def]
    """The emulator on a loopback socket reports the controller's convention; the client
    turns it into the model's, both ways: readings, the state stream, a move's target,
    the correction."""
    conv = robot.convention
    world = CellWorld.build(robot, cell, seed=4)
    emu = ControllerEmulator(world)
    mport, sport = await emu.start()
    client = StaubliController(robot, ControllerSettings(motion_port=mport, state_port=sport,
                                                         speed_cap_pct=50.0))
    try:
        await client.connect()
        await asyncio.sleep(0.05)
        here = world.arm.encoders_deg.copy()  # the world's arm: model angles
        wire = emu.reported_deg()
        assert np.allclose(wire, conv.to_controller(here), atol=1e-12)
        assert abs(wire[2] - here[2] - 90.0) < 1e-9 and abs(wire[4] - (90.0 - here[4])) < 1e-9
        assert np.allclose(await client.read_joints(), here, atol=1e-12)
        assert client.joints_deg is not None and np.allclose(client.joints_deg, here, atol=1e-9)

        target = here + np.array([1.0, -2.0, 3.0, -4.0, 5.0, -6.0])
        settled = await client.move_joints(target, 20.0)
        assert np.allclose(settled, target, atol=1e-9)
        assert np.allclose(world.arm.encoders_deg, target, atol=1e-9)
        assert np.allclose(emu.encoder_reading_deg(), conv.to_controller(target), atol=1e-9)

        new = np.array([0.5, -0.25, 1.0, -2.0, 0.125, 3.0])  # model convention
        w = await client.write_correction(new)
        held = np.array([0.5, -0.25, 1.0, 2.0, -0.125, 3.0])  # J4 and J5 turn the other way
        assert np.array_equal(emu.correction, held)
        assert w.written.values_deg == tuple(new) and w.written.controller_deg == tuple(held)
        assert np.allclose(await client.read_joints(), target + new, atol=1e-9)
        assert "J5: reading must change by -0.12500 deg" in "\n".join(
            zero_adjustment_lines(w.written))
        # the controller's limit (10 deg) is refused here, before anything is sent
        with pytest.raises(MotionLimitError, match=r"J4 = -10\.5000 deg beyond"):
            await client.write_correction(np.array([0, 0, 0, -10.5, 0, 0]))
        assert emu.version == 1
        # a target outside the ranges is refused here too, named in both conventions
        bad = target.copy()
        bad[2] = 60.0  # model J3 above 55: the controller's 150 above 145
        with pytest.raises(MotionLimitError, match=r"J3 = 60.0000.*150.0000"):
            await client.move_joints(bad, 20.0)
        assert emu.moves == 1
    finally:
        await client.close()
        await emu.close()


def test_one_correction_limit_everywhere() -> None:
    """The controller's correction limit (PROTOCOL.md, 10 deg) is one number: the
    emulator refuses beyond it, the run's checks and the emulated offsets cannot exceed
    it, the identification refuses beyond it by default, the VAL3 data holds it."""
    from pydantic import ValidationError

    from uscald import cli
    from uscald.config import RunChecks
    from uscald.identification.model import IdentificationOptions
    from uscald.kinematics import CONTROLLER_CORRECTION_LIMIT_DEG as LIMIT
    from uscald.service.settings import EmulatedSettings
    from uscald.sim import controller as emu

    assert LIMIT == 10.0
    assert emu.MAX_CORRECTION_DEG == LIMIT == cli.MAX_OFFSET_DEG
    assert IdentificationOptions().max_offset_deg == LIMIT == RunChecks().max_correction_deg
    with pytest.raises(ValidationError, match="max_correction_deg"):
        RunChecks(max_correction_deg=LIMIT + 0.5)
    with pytest.raises(ValidationError, match=r"offsets_deg\.3"):
        EmulatedSettings(offsets_deg=[0.0, 0.0, 0.0, -(LIMIT + 0.5), 0.0, 0.0])
    assert EmulatedSettings(offsets_deg=[LIMIT, 0, 0, 0, 0, -LIMIT]).offsets_deg is not None
