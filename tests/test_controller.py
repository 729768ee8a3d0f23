"""The controller link: the real client against the emulated CS8, directly and through
the fault-injecting proxy."""

from __future__ import annotations

import asyncio
import math
import struct
from collections.abc import AsyncIterator

import numpy as np
import pytest
from conftest import eventually
from fakes.tcp_proxy import FaultyTcpProxy

from uscald.devices.controller import ControllerSettings, StaubliController
from uscald.errors import (
    MotionLimitError,
    RobotConnectionError,
    RobotRejectedError,
    RobotStateStaleError,
    RobotTimeoutError,
)
from uscald.kinematics import CONTROLLER_CORRECTION_LIMIT_DEG
from uscald.protocols.simple_message import Frame, MsgType, Result, checksum
from uscald.sim.controller import ControllerEmulator
from uscald.sim.world import CellWorld


async def make(robot, cell, time_scale=0.0, proxy=False, **settings):  # type: ignore[no-untyped-def]
    world = CellWorld.build(robot, cell, seed=1, time_scale=time_scale)
    emu = ControllerEmulator(world)
    mport, sport = await emu.start()
    px = None
    if proxy:
        px = FaultyTcpProxy("127.0.0.1", mport, seed=3)
        mport = await px.start()
    s = ControllerSettings(motion_port=mport, state_port=sport, speed_cap_pct=100.0,
                           reconnect_window_s=1.0, **settings)
    client = StaubliController(robot, s)
    await client.connect()
    await eventually(lambda: client.joints_deg is not None, "the first state message")
    return world, emu, client, px


@pytest.fixture
async def link(robot, cell) -> AsyncIterator[tuple]:  # type: ignore[no-untyped-def,type-arg]
    world, emu, client, _ = await make(robot, cell)
    yield world, emu, client
    await client.close()
    await emu.close()


async def test_version_and_state_stream(link) -> None:  # type: ignore[no-untyped-def]
    world, emu, client = link
    assert await client.version() == (2, 1, 1, 6)
    # the stream is live: a newer state message comes (no ceiling on its age: a loaded
    # machine delays it, the client's own stale_after_s decides what is too old)
    age = client.state_age_s
    await eventually(lambda: client.state_age_s < age, "a newer state message")
    assert np.allclose(client.joints_deg, world.arm.encoders_deg, atol=1e-4)  # float32 radians
    assert np.allclose(await client.read_joints(), world.arm.encoders_deg, atol=1e-12)


async def test_move_reaches_and_times(link, robot) -> None:  # type: ignore[no-untyped-def]
    world, emu, client = link
    start = world.arm.encoders_deg.copy()
    target = start + np.array([10.0, -5.0, 3.0, 20.0, -10.0, 30.0])
    reached = await client.move_joints(target, 50.0)
    assert np.allclose(reached, target, atol=1e-12)
    # J6 is the slowest: 30 deg at 50 % of 760 deg/s never reaches full speed (a
    # triangle, 2 sqrt(d / a) with a = v / 0.25 s), then 0.08 s of settling.
    a6 = 0.5 * 760 / 0.25
    assert emu.modelled_motion_s == pytest.approx(2 * np.sqrt(30 / a6) + 0.08, rel=1e-9)


async def test_limits_refused_before_sending(link) -> None:  # type: ignore[no-untyped-def]
    world, emu, client = link
    target = world.arm.encoders_deg.copy()
    target[2] = 146.0
    with pytest.raises(MotionLimitError, match=r"J3 = 146.0000 deg is outside its range"):
        await client.move_joints(target, 10.0)
    assert emu.moves == 0
    with pytest.raises(MotionLimitError, match="speed 0 %"):
        await client.move_joints(world.arm.encoders_deg, 0)


async def test_a_path_with_one_point_out_of_range_is_refused_whole(link) -> None:  # type: ignore[no-untyped-def]
    """Every point checked before anything is sent: the error names the point and the
    joint's range; nothing is sent, nothing moves; the controller refuses it whole too."""
    world, emu, client = link
    start = world.arm.encoders_deg.copy()
    pts = start + np.array([[5.0, 0, 0, 0, 0, 0], [10.0, 0, 0, 0, 0, 0],
                            [15.0, 0, 0, 0, 0, 0]])
    pts[1, 2] = 146.0
    with pytest.raises(MotionLimitError, match=r"point 1 of 3: J3 = 146.0000 deg is outside "
                                               r"its range"):
        await client.move_path(pts, 10.0)
    for bad, what in (((pts[[0, 2]], 110.0, 10.0), "speed 110.0 %"),
                      ((pts[[0, 2]], 10.0, 150.0), "blend 150.0 mm"),
                      ((np.repeat(pts[:1], 9, axis=0), 10.0, 10.0), "needs 1..8 points")):
        with pytest.raises(MotionLimitError, match=what):
            await client.move_path(*bad)
    assert emu.moves == 0 and emu.path_id == 0
    wire = [float(v) for q in pts for v in client.conv.to_controller(q)] + [0.0] * 30
    reply = await client._request(MsgType.MOVE_PATH, (10.0, 10.0, 3, *wire), 2.0)
    assert (reply.result, reply.fields[0]) == (Result.OUT_OF_LIMITS, 1)
    assert emu.moves == 0 and np.array_equal(world.arm.encoders_deg, start)


async def test_a_path_runs_blended_and_a_stop_ends_it(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """In real time: the path's progress counts up in the state stream and its reply
    names the last point; a STOP mid-path ends it STOPPED, where the arm then stands."""
    world, emu, client, _ = await make(robot, cell, time_scale=1.0)
    try:
        here = world.arm.encoders_deg.copy()
        steps = np.array([[4.0, 0, 0, 0, 0, 0], [8.0, 2.0, 0, 0, 0, 0], [12.0, 2.0, 0, 0, 0, 2.0]])
        done = await client.move_path(here + steps, 20.0)
        assert done.reached == 2 and np.allclose(done.joints_deg, here + steps[-1], atol=1e-9)
        first = client.path_progress
        assert first[1] == 2 and emu.path_moves == 1
        far = here + steps[-1] + np.array([[10.0, 0, 0, 0, 0, 0], [20.0, 0, 0, 0, 0, 0],
                                            [30.0, 0, 0, 0, 0, 0]])
        task = asyncio.ensure_future(client.move_path(far, 10.0))
        await eventually(lambda: client.path_progress[0] not in (0, first[0])
                         and client.path_progress[1] >= 0, "the second path past point 0")
        await client.stop()
        with pytest.raises(RobotRejectedError, match=r"STOPPED, last point reached [01]$"):
            await task
        assert not world.arm.moving and world.arm.encoders_deg[0] < far[-1][0]
    finally:
        await client.close()
        await emu.close()


async def test_a_path_is_refused_by_a_2_0_controller_before_sending(link, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from uscald.errors import RobotProtocolError

    world, emu, client = link
    client.protocol = (2, 0)  # as a 2.0 controller's VERSION says
    monkeypatch.setattr(client, "_ensure", _connected)
    with pytest.raises(RobotProtocolError, match=r"protocol 2.0: MOVE_PATH needs 2.1"):
        await client.move_path(world.arm.encoders_deg[None, :] + 1.0, 10.0)
    assert emu.moves == 0


async def _connected() -> None:
    return None


async def test_emulator_enforces_limits_itself(link) -> None:  # type: ignore[no-untyped-def]
    """Even a client that skips its own checks cannot drive the arm out of range."""
    world, emu, client = link
    target = world.arm.encoders_deg.copy()
    target[4] = 141.0
    reply = await client._request(MsgType.MOVE_JOINTS, (10.0, *target), 2.0)
    assert reply.result == Result.OUT_OF_LIMITS
    assert emu.moves == 0


async def test_correction_write_readback_rollback(link) -> None:  # type: ignore[no-untyped-def]
    world, emu, client = link
    c0 = await client.read_correction()
    assert c0.version == 0 and c0.values_deg == (0.0,) * 6
    new = np.array([0.5, -0.25, 1.0, -2.0, 0.125, 3.0])
    w = await client.write_correction(new)
    assert w.previous == c0 and w.written.version == 1 and w.written.values_deg == tuple(new)
    # applied to readings and to moves
    assert np.allclose(await client.read_joints(), world.arm.encoders_deg + new, atol=1e-12)
    target = world.arm.encoders_deg + new + 1.0
    await client.move_joints(target, 20.0)
    assert np.allclose(world.arm.encoders_deg, target - new, atol=1e-12)
    # persisted, then rolled back to version 0's values as version 2
    assert (await client.persist_correction()).persisted_version == 1
    back = await client.rollback_correction()
    assert back.version == 2 and back.values_deg == (0.0,) * 6
    # the history keeps every version: back to version 1's values, then to the factory
    again = await client.rollback_correction(to_version=1)
    assert again.version == 3 and again.values_deg == tuple(new)
    assert (await client.rollback_correction(to_version=0)).values_deg == (0.0,) * 6
    with pytest.raises(RobotRejectedError, match="NOTHING_TO_ROLL_BACK"):
        await client.rollback_correction(to_version=4)  # not below the current version


async def test_correction_guards(link) -> None:  # type: ignore[no-untyped-def]
    world, emu, client = link
    # refused by the client before anything is sent, and by the controller too
    with pytest.raises(MotionLimitError, match=r"J1 = \+11.0000 deg beyond the controller"):
        await client.write_correction(np.array([11.0, 0, 0, 0, 0, 0]))
    over = (0.0, 0.0, -10.5, 0.0, 0.0, 0.0)
    reply = await client._request(MsgType.WRITE_CORRECTION, (0, checksum(over), *over))
    assert reply.result == Result.OUT_OF_LIMITS
    reply = await client._request(MsgType.WRITE_CORRECTION, (5, 0, *([0.1] * 6)))
    assert reply.result == Result.VERSION_MISMATCH
    reply = await client._request(MsgType.WRITE_CORRECTION, (0, 12345, *([0.1] * 6)))
    assert reply.result == Result.CHECKSUM_MISMATCH
    assert (await client.read_correction()).version == 0


@pytest.mark.parametrize("values", [
    [0.1] * 5, [0.1] * 7, [0.1, 0.1, math.nan, 0.1, 0.1, 0.1],
    [0.1, 0.1, 0.1, math.inf, 0.1, 0.1], [-math.inf, 0.0, 0.0, 0.0, 0.0, 0.0],
], ids=["five", "seven", "nan", "inf", "minus-inf"])
async def test_a_correction_not_six_finite_values_is_refused_before_sending(link, values) -> None:  # type: ignore[no-untyped-def]
    world, emu, client = link
    with pytest.raises(MotionLimitError, match=r"needs six finite values \(deg\)"):
        await client.write_correction(np.array(values))
    assert emu.version == 0


async def test_a_correction_at_the_controllers_limit_is_written_beyond_it_refused(link) -> None:  # type: ignore[no-untyped-def]
    """The limit is the largest correction allowed, either sign (the controller's own
    check is the same: PROTOCOL.md); the next float above it is refused before sending."""
    world, emu, client = link
    lim = CONTROLLER_CORRECTION_LIMIT_DEG
    at = np.array([0.0, -lim, 0.0, lim, 0.0, 0.0])
    w = await client.write_correction(at)
    assert w.written.values_deg == tuple(at) and emu.version == 1
    beyond = at.copy()
    beyond[3] = math.nextafter(lim, math.inf)
    with pytest.raises(MotionLimitError, match=r"J4 = \+10\.0000 deg beyond the controller"):
        await client.write_correction(beyond)
    assert emu.version == 1


async def test_a_rollback_restores_the_version_before_the_current(link) -> None:  # type: ignore[no-untyped-def]
    world, emu, client = link
    a = np.array([0.5, -0.25, 1.0, -2.0, 0.125, 3.0])
    await client.write_correction(a)
    await client.write_correction(a + 1.0)
    back = await client.rollback_correction()
    assert back.version == 3 and back.values_deg == tuple(a)
    assert tuple(client.conv.delta_to_model(emu.correction)) == tuple(a)


async def test_unknown_and_malformed_requests(link) -> None:  # type: ignore[no-untyped-def]
    world, emu, client = link
    assert client._writer is not None
    client._writer.write(Frame(MsgType.MOVE_JOINTS, 2, 0, b"\x00" * 7).encode())  # short body
    await eventually(lambda: emu.garbage > 0, "the frame refused")
    assert emu.garbage == 1
    assert np.allclose(await client.read_joints(), world.arm.encoders_deg)  # link still fine


async def test_stop_mid_move_real_time(robot, cell) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, _ = await make(robot, cell, time_scale=1.0)
    try:
        target = world.arm.encoders_deg + 40.0 * np.array([1, 0, 0, 0, 0, 0])
        move = asyncio.create_task(client.move_joints(target, 5.0))  # ~2.3 s
        # mid-move, as a state: the arm on its way (not a wall-clock instant)
        await eventually(lambda: world.arm.encoders_deg[0] > target[0] - 39.0, "the arm moving")
        await client.stop()
        with pytest.raises(RobotRejectedError, match="STOPPED"):
            await move
        assert not world.arm.moving
        assert 0.0 < world.arm.encoders_deg[0] - (target[0] - 40.0) < 40.0
    finally:
        await client.close()
        await emu.close()


async def test_cut_mid_move_stops_arm_and_reconnects(robot, cell) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, px = await make(robot, cell, time_scale=1.0, proxy=True)
    try:
        target = world.arm.encoders_deg + np.array([40.0, 0, 0, 0, 0, 0])
        move = asyncio.create_task(client.move_joints(target, 5.0))  # ~2.3 s
        await eventually(lambda: world.arm.encoders_deg[0] > target[0] - 39.0, "the arm moving")
        px.cut()
        with pytest.raises(RobotConnectionError, match="link lost"):
            await move
        # the controller stops it: no listening client
        await eventually(lambda: not world.arm.moving, "the arm stopped")
        stopped_at = world.arm.encoders_deg.copy()
        await asyncio.sleep(0.1)
        assert np.array_equal(world.arm.encoders_deg, stopped_at)
        # the link returns: the next call reconnects
        assert np.allclose(await client.read_joints(), stopped_at, atol=1e-12)
        assert client.counters.connects == 2
    finally:
        await client.close()
        await px.close()
        await emu.close()


async def test_silent_link_times_out_a_request_and_the_next_call_reconnects(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """A silent link (no FIN) fails a request typed; the arm stopping on a silent link
    mid-move is test_controller_faults.test_a_silent_link_mid_move_stops_the_arm."""
    world, emu, client, px = await make(robot, cell, proxy=True, request_timeout_s=0.2)
    try:
        px.faults.blackhole = True
        with pytest.raises(RobotTimeoutError, match=r"no reply to READ_JOINTS within 0.20 s"):
            await client.read_joints()
        px.faults.blackhole = False
        px.cut()  # the caller's remedy: the next call reconnects
        await asyncio.sleep(0.05)
        assert np.array_equal(await client.read_joints(),
                              emu.conv.to_model(emu.reported_deg()))
    finally:
        await client.close()
        await px.close()
        await emu.close()


# Corruption and a cut during a correction write: swept over seeds and over every byte
# in test_controller_faults.py.


async def test_split_frames_are_reassembled(robot, cell) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, px = await make(robot, cell, proxy=True)
    try:
        px.faults.split = True
        assert np.allclose(await client.read_joints(), world.arm.encoders_deg, atol=1e-12)
        w = await client.write_correction(np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]))
        assert w.written.version == 1
    finally:
        await client.close()
        await px.close()
        await emu.close()


async def test_stale_state_stream_stops_motion(robot, cell) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, _ = await make(robot, cell, time_scale=1.0)
    try:
        target = world.arm.encoders_deg + np.array([30.0, 0, 0, 0, 0, 0])
        move = asyncio.create_task(client.move_joints(target, 10.0))
        await eventually(lambda: world.arm.moving, "the move going")
        # the stream goes quiet mid-move (closed before the move, the link is connected
        # again first: a connect waits for the state link's first message)
        assert client._state_writer is not None
        client._state_writer.close()
        with pytest.raises(RobotStateStaleError, match="motion stopped"):
            await move
        await eventually(lambda: not world.arm.moving, "the arm stopped")
        assert world.arm.encoders_deg[0] < target[0]
    finally:
        await client.close()
        await emu.close()


def test_reply_layouts_match_the_spec_sizes() -> None:
    """PROTOCOL.md lists the body sizes on the wire (CRC included); the codec must agree,
    for every request the spec lists and no other."""
    import re
    from pathlib import Path

    from uscald.protocols.simple_message import LAYOUTS, UscaldState, wire_sizes

    text = (Path(__file__).resolve().parents[1] / "drivers" / "staubli_val3"
            / "PROTOCOL.md").read_text()
    spec = {m[0]: (int(m[1]), int(m[2]))
            for m in re.findall(r"^\| ([A-Z_]+) \| (\d+) \| (\d+) \|$", text, re.M)}
    assert set(spec) == {mt.name for mt in LAYOUTS}
    for mt in LAYOUTS:
        assert wire_sizes(mt) == spec[mt.name], mt.name
    assert struct.calcsize("<i10f") == 44
    assert UscaldState.FORMAT.size + 4 == int(re.findall(r"`crc` i \(below\): (\d+) bytes",
                                                         text)[0])


async def test_rotate_tool_turns_about_the_tool_origin(link, robot) -> None:  # type: ignore[no-untyped-def]
    """ROTATE_TOOL: the tool frame turns by Rx Ry Rz about its own origin, which stays."""
    from uscald.kinematics import xyz_rotation

    world, emu, client = link
    await client.set_tool(np.array([30.0, 0.0, 120.0]), np.array([0.0, 90.0, 0.0]))

    def tool_pose(q_deg: np.ndarray) -> np.ndarray:
        T = robot.flange(np.radians(q_deg))
        tool = np.eye(4)
        tool[:3, :3] = xyz_rotation(np.radians([0.0, 90.0, 0.0]))
        tool[:3, 3] = [30.0, 0.0, 120.0]
        return T @ tool

    before = tool_pose(await client.read_joints())
    after = tool_pose(await client.rotate_tool(2.0, -1.5, 0.5, 20.0))
    assert np.allclose(after[:3, 3], before[:3, 3], atol=1e-6)
    want = before[:3, :3] @ xyz_rotation(np.radians([2.0, -1.5, 0.5]))
    assert np.allclose(after[:3, :3], want, atol=1e-9)
    with pytest.raises(MotionLimitError, match="more than 10 deg"):
        await client.rotate_tool(12.0, 0.0, 0.0, 20.0)


async def test_target_rotation_tool_not_finite_or_over_bound_refused_before_sending(link) -> None:  # type: ignore[no-untyped-def]
    """Each refused by the client, nothing sent (mutation testing, issue 21: these
    refusals had no test; a rotation's bound only above 12 deg)."""
    world, emu, client = link
    here = world.arm.encoders_deg.copy()
    for target in (here[:5], np.append(here[:5], math.nan)):
        with pytest.raises(MotionLimitError, match=r"needs six finite values \(deg\)"):
            await client.move_joints(target, 10.0)
    for r in ((10.5, 0.0, 0.0), (0.0, -10.000001, 0.0)):
        with pytest.raises(MotionLimitError, match=r"more than 10 deg per step"):
            await client.rotate_tool(*r, 20.0)
    for r in ((math.nan, 0.0, 0.0), (0.0, 0.0, -math.inf)):
        with pytest.raises(MotionLimitError, match=r"deg refused: not finite"):
            await client.rotate_tool(*r, 20.0)
    tool = emu.tool.copy()
    for xyz, rxyz in ((np.array([30.0, 0.0]), np.zeros(3)),
                      (np.array([30.0, 0.0, 120.0]), np.array([0.0, math.nan, 0.0]))):
        with pytest.raises(MotionLimitError, match=r"needs six finite values \(mm, deg\)"):
            await client.set_tool(xyz, rxyz)
    assert emu.moves == 0 and np.array_equal(emu.tool, tool)
    assert np.array_equal(world.arm.encoders_deg, here)
    await client.rotate_tool(10.0, 0.0, -10.0, 20.0)  # the bound itself is allowed
    assert emu.moves == 1


async def test_a_persisted_correction_survives_a_restart(robot, cell, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """PERSIST_CORRECTION saves the library's data (libSave), the application loads it at
    start (libLoad): a restarted controller holds the persisted version and its history;
    what was written after the last save is gone, as on the real controller. A failed
    save leaves the file as it was."""
    data = tmp_path / "ctl.json"

    async def started() -> tuple[ControllerEmulator, StaubliController]:
        emu = ControllerEmulator(CellWorld.build(robot, cell, seed=1), data_file=data)
        m, s = await emu.start()
        client = StaubliController(robot, ControllerSettings(motion_port=m, state_port=s))
        await client.connect()
        return emu, client

    emu, client = await started()
    try:
        await client.write_correction(np.array([0.5, -0.25, 0.0, 1.0, 0.0, -2.0]))
        saved = await client.persist_correction()
        await client.write_correction(np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0]))  # not saved
        emu.disk_full = True
        with pytest.raises(RobotRejectedError, match="MOTION_FAILED"):
            await client.persist_correction()
    finally:
        await client.close()
        await emu.close()
    emu, client = await started()
    try:
        now = await client.read_correction()
        assert (now.version, now.values_deg, now.persisted_version) == (
            saved.version, saved.values_deg, saved.version)
        back = await client.rollback_correction(to_version=0)  # the history came back too
        assert back.values_deg == (0.0,) * 6 and back.version == saved.version + 1
    finally:
        await client.close()
        await emu.close()
