"""Walk PROTOCOL.md's behaviour table against the emulator with raw frames: every row
(request, state) has a scenario here that sets the state up, sends the request and
checks the reply and the side effect; a row without a scenario, or a scenario without
a row, fails. The VAL3 application follows the same table (tests/test_val3_app.py)."""

from __future__ import annotations

import asyncio
import re
from collections.abc import Awaitable, Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import eventually

from uscald.protocols.simple_message import (
    PATH_MAX_POINTS,
    CommType,
    Frame,
    FrameDecoder,
    MsgType,
    Reply,
    ReplyCode,
    Request,
    Result,
    checksum,
    sealed,
)
from uscald.sim import controller as emu_mod
from uscald.sim.controller import ControllerEmulator
from uscald.sim.world import CellWorld

SPEC = Path(__file__).resolve().parents[1] / "drivers" / "staubli_val3" / "PROTOCOL.md"
ZEROS = (0.0,) * 6


def table_rows() -> list[tuple[str, str, str]]:
    text = SPEC.read_text().split("## Behaviour", 1)[1].split("`result`:", 1)[0]
    rows = []
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0] not in ("request",) and not cells[0].startswith("-"):
            rows.append((cells[0], cells[1], cells[2]))
    return rows


class Raw:
    """A motion-port client that speaks frames and nothing else."""

    def __init__(self, emu: ControllerEmulator, world: CellWorld, port: int) -> None:
        self.emu, self.world, self.port = emu, world, port
        self.ids = iter(range(1, 10**6))
        self.decoder = FrameDecoder()
        self.frames: list[Frame] = []

    async def open(self) -> None:
        self.r, self.w = await asyncio.open_connection("127.0.0.1", self.port)

    def send(self, mt: MsgType, fields: tuple[float | int, ...] = ()) -> int:
        rid = next(self.ids)
        self.w.write(Request(mt, rid, fields).frame().encode())
        return rid

    def send_raw(self, data: bytes) -> None:
        self.w.write(data)

    async def frame(self, timeout_s: float = 3.0) -> Frame | None:
        """The next frame, or None at EOF."""
        while not self.frames:
            data = await asyncio.wait_for(self.r.read(4096), timeout_s)
            if not data:
                return None
            self.frames += list(self.decoder.feed(data))
        return self.frames.pop(0)

    async def reply(self, timeout_s: float = 3.0) -> Reply:
        f = await self.frame(timeout_s)
        assert f is not None
        return Reply.parse(f)

    async def ask(self, mt: MsgType, fields: tuple[float | int, ...] = ()) -> Reply:
        rid = self.send(mt, fields)
        rep = await self.reply()
        assert (rep.msg_type, rep.request_id) == (mt, rid)
        return rep

    def reading(self) -> tuple[float, ...]:
        return tuple(float(v) for v in self.emu.reported_deg())

    def close(self) -> None:
        self.w.close()


async def make_raw(robot, cell, time_scale: float = 0.0) -> Raw:  # type: ignore[no-untyped-def]
    world = CellWorld.build(robot, cell, seed=2, time_scale=time_scale)
    emu = ControllerEmulator(world)
    port, _ = await emu.start()
    raw = Raw(emu, world, port)
    await raw.open()
    return raw


def corr(raw: Raw) -> tuple[float | int, ...]:
    c = tuple(float(v) for v in raw.emu.correction)
    return (raw.emu.version, checksum(c), raw.emu.persisted_version, *c)


Scenario = Callable[[Raw], Awaitable[None]]
SCENARIOS: dict[tuple[str, str], tuple[Scenario, float]] = {}


def row(request: str, state: str, time_scale: float = 0.0) -> Callable[[Scenario], Scenario]:
    def deco(f: Scenario) -> Scenario:
        SCENARIOS[(request, state)] = (f, time_scale)
        return f
    return deco


# ------------------------------------------------------------------ framing
@row("any", "`crc` wrong, unknown msg_type or body size")
async def _failure(raw: Raw) -> None:
    good = Request(MsgType.READ_JOINTS, 7).frame()
    bad_crc = Frame(good.msg_type, good.comm_type, good.reply_code,
                    good.body[:-1] + bytes([good.body[-1] ^ 1]))
    unknown = sealed(65119, CommType.SERVICE_REQUEST, 0, b"\x01\x00\x00\x00")
    short = sealed(MsgType.MOVE_JOINTS, CommType.SERVICE_REQUEST, 0, bytes(12))
    for n, f in enumerate((bad_crc, unknown, short), start=1):
        raw.send_raw(f.encode())
        got = await raw.frame()
        assert got is not None and got.reply_code == ReplyCode.FAILURE and got.body == b""
        assert got.msg_type == f.msg_type and raw.emu.garbage == n
    assert (await raw.ask(MsgType.READ_JOINTS)).result == Result.OK  # link still fine


@row("any", "prefix `length` < 12 or > 512")
async def _garbage(raw: Raw) -> None:
    raw.send_raw(b"\x58\x02\x00\x00" + bytes(40))  # 600
    assert await raw.frame() is None and raw.emu.garbage == 1


# ------------------------------------------------------------- at once
@row("VERSION", "-")
async def _version(raw: Raw) -> None:
    rep = await raw.ask(MsgType.VERSION, (2, 1))
    assert (rep.result, rep.fields) == (Result.OK, (2, 1, 1, 6))


@row("HEARTBEAT", "-")
async def _heartbeat(raw: Raw) -> None:
    raw.world.arm.moving = True  # in any state
    assert (await raw.ask(MsgType.HEARTBEAT)).result == Result.OK


@row("GET_STATUS", "a synchronous task overran its period since start")
async def _status_overrun(raw: Raw) -> None:
    raw.emu.rx_overruns = 1
    rep = await raw.ask(MsgType.GET_STATUS)
    assert rep.fields == (1, 0, emu_mod.ERR_RX_OVERRUN, 0, 0, 2, 1)  # a warning: in_error 0
    raw.emu.rx_overruns, raw.emu.state_overruns = 0, 3
    assert (await raw.ask(MsgType.GET_STATUS)).fields[2] == emu_mod.ERR_STATE_OVERRUN


@row("GET_STATUS", "the motion task not running")
async def _status_dead(raw: Raw) -> None:
    raw.emu.kill_motion_task(task_status=42)  # its runtime error, as taskStatus returns it
    rep = await raw.ask(MsgType.GET_STATUS)
    assert rep.fields == (1, 0, emu_mod.ERR_MOTION_TASK + 42 * emu_mod.ERR_TASK_CODE, 1, 0,
                          2, 0)


@row("GET_STATUS", "-")
async def _status(raw: Raw) -> None:
    rep = await raw.ask(MsgType.GET_STATUS)
    assert rep.result == Result.OK and rep.fields == (1, 0, 0, 0, 0, 2, 1)
    raw.world.arm.moving = True
    assert (await raw.ask(MsgType.GET_STATUS)).fields == (1, 0, 0, 0, 1, 2, 0)
    raw.world.arm.moving = False
    raw.emu.local_mode = True  # local automatic: mode automatic, but no uscald motion
    assert (await raw.ask(MsgType.GET_STATUS)).fields == (1, 0, 0, 0, 0, 2, 0)
    raw.emu.local_mode, raw.world.arm.mode_auto = False, False
    assert (await raw.ask(MsgType.GET_STATUS)).fields == (1, 0, 0, 0, 0, 1, 0)


@row("READ_CORRECTION", "-")
async def _read_corr(raw: Raw) -> None:
    rep = await raw.ask(MsgType.READ_CORRECTION)
    assert (rep.result, rep.fields) == (Result.OK, (0, checksum(ZEROS), 0, *ZEROS))


@row("READ_JOINTS", "busy")
async def _read_joints_busy(raw: Raw) -> None:
    raw.world.arm.moving = True
    rep = await raw.ask(MsgType.READ_JOINTS)
    assert (rep.result, rep.fields) == (Result.BUSY, raw.reading())


@row("READ_JOINTS", "settled")
async def _read_joints(raw: Raw) -> None:
    raw.emu.correction = np.array([0.5, 0, 0, 0, 0, -0.5])
    rep = await raw.ask(MsgType.READ_JOINTS)
    assert (rep.result, rep.fields) == (Result.OK, raw.reading())
    assert rep.fields[0] == raw.world.arm.encoders_deg[0] + 0.5


# ------------------------------------------------------------- motions
def move(raw: Raw, delta: float = 1.0, speed: float = 20.0) -> tuple[float, ...]:
    return (speed, *(np.array(raw.reading()) + delta))


@row("MOVE_JOINTS, ROTATE_TOOL", "busy")
async def _motion_busy(raw: Raw) -> None:
    raw.world.arm.moving = True
    for mt, f in ((MsgType.MOVE_JOINTS, move(raw)), (MsgType.ROTATE_TOOL, (20.0, 1.0, 0, 0))):
        rep = await raw.ask(mt, f)
        assert (rep.result, rep.fields) == (Result.BUSY, raw.reading())
    assert raw.emu.moves == 0


@row("MOVE_JOINTS, ROTATE_TOOL", "the motion task not running")
async def _motion_dead(raw: Raw) -> None:
    raw.emu.kill_motion_task()
    for mt, f in ((MsgType.MOVE_JOINTS, move(raw)), (MsgType.ROTATE_TOOL, (20.0, 1.0, 0, 0))):
        rep = await raw.ask(mt, f)  # at once: not BUSY for good
        assert (rep.result, rep.fields) == (Result.MOTION_FAILED, raw.reading())
    assert raw.emu.moves == 0


@row("MOVE_JOINTS, ROTATE_TOOL",
     "speed not 0 < speed <= 50, a ROTATE_TOOL turn beyond 15 deg, or a field NaN or infinite")
async def _motion_bad(raw: Raw) -> None:
    nan, inf = float("nan"), float("inf")
    cases = [(MsgType.MOVE_JOINTS, move(raw, speed=s)) for s in (0.0, -1.0, 50.5, 100.0, nan)]
    q = list(move(raw))
    q[3] = nan
    cases.append((MsgType.MOVE_JOINTS, tuple(q)))
    q[3] = inf
    cases.append((MsgType.MOVE_JOINTS, tuple(q)))
    cases += [(MsgType.ROTATE_TOOL, f) for f in ((51.0, 1.0, 0, 0), (nan, 1.0, 0, 0),
                                                 (20.0, nan, 0, 0), (20.0, 0, inf, 0),
                                                 (20.0, 15.5, 0, 0), (20.0, 0, 0, -16.0))]
    for mt, f in cases:
        rep = await raw.ask(mt, f)
        assert (rep.result, rep.fields) == (Result.BAD_REQUEST, raw.reading()), f
    raw.world.arm.drives_powered = False  # BAD_REQUEST is checked before NOT_READY
    assert (await raw.ask(MsgType.MOVE_JOINTS, move(raw, speed=60.0))).result == \
        Result.BAD_REQUEST
    assert raw.emu.moves == 0
    assert (await raw.ask(MsgType.MOVE_JOINTS, move(raw, speed=50.0))).result == \
        Result.NOT_READY


@row("MOVE_JOINTS, ROTATE_TOOL", "not ready")
async def _motion_not_ready(raw: Raw) -> None:
    arm = raw.world.arm
    for attr, value in (("drives_powered", False), ("e_stopped", True), ("mode_auto", False)):
        setattr(arm, attr, value)
        for mt, f in ((MsgType.MOVE_JOINTS, move(raw)), (MsgType.ROTATE_TOOL, (20.0, 1, 0, 0))):
            rep = await raw.ask(mt, f)
            assert (rep.result, rep.fields) == (Result.NOT_READY, raw.reading())
        setattr(arm, attr, not value)
    assert raw.emu.moves == 0


@row("ROTATE_TOOL", "no inverse solution next to the reading, or a joint would turn more "
     "than 30 deg")
async def _not_reachable(raw: Raw) -> None:
    arm = raw.world.arm
    # folded, with a 1 m tool: 15 deg about x has no solution
    arm.encoders_deg = np.array([0.0, -60.0, -120.0, 0.0, 10.0, 0.0])
    assert (await raw.ask(MsgType.SET_TOOL, (0, 0, 1000.0, 0, 0, 0))).result == Result.OK
    rep = await raw.ask(MsgType.ROTATE_TOOL, (20.0, 15.0, 0, 0))
    assert (rep.result, rep.fields) == (Result.NOT_REACHABLE, raw.reading())
    # 0.5 m tool: 15 deg about x is solved, but J4 and J6 would turn 54 deg (> 30)
    arm.encoders_deg = np.array([0.0, -20.0, 10.0, 0.0, 60.0, 0.0])
    assert (await raw.ask(MsgType.SET_TOOL, (0, 0, 500.0, 0, 0, 0))).result == Result.OK
    rep = await raw.ask(MsgType.ROTATE_TOOL, (20.0, 15.0, 0, 0))
    assert (rep.result, rep.fields) == (Result.NOT_REACHABLE, raw.reading())
    assert raw.emu.moves == 0
    assert (await raw.ask(MsgType.ROTATE_TOOL, (20.0, 0, 0, 15.0))).result == Result.OK


@row("MOVE_JOINTS, ROTATE_TOOL", "encoder target (target - correction) outside a travel range")
async def _out_of_limits(raw: Raw) -> None:
    hi = raw.emu.joint_max_deg[4]  # the controller's range, in its convention
    raw.emu.correction = np.array([0, 0, 0, 0, -1.0, 0])
    q = list(raw.reading())
    q[4] = hi - 0.5  # inside as commanded, outside once the correction is taken off
    rep = await raw.ask(MsgType.MOVE_JOINTS, (20.0, *q))
    assert (rep.result, rep.fields) == (Result.OUT_OF_LIMITS, raw.reading())
    raw.world.arm.encoders_deg = raw.emu.conv.to_model(np.array([0.0, 45.0, 110.0, 0.0,
                                                                 hi - 0.01, 0.0]))
    rep = await raw.ask(MsgType.ROTATE_TOOL, (20.0, 0, -5.0, 0))  # tilts J5 past its range
    assert rep.result == Result.OUT_OF_LIMITS
    assert raw.emu.moves == 0


@row("MOVE_JOINTS, ROTATE_TOOL", "accepted")
async def _accepted(raw: Raw) -> None:
    raw.emu.correction = np.array([0.25, 0, 0, 0, 0, 0])
    f = move(raw)
    rep = await raw.ask(MsgType.MOVE_JOINTS, f)
    assert (rep.result, rep.fields) == (Result.OK, raw.reading()) and rep.fields == f[1:]
    assert np.allclose(raw.emu.encoder_reading_deg(), np.array(f[1:]) - raw.emu.correction)
    rep = await raw.ask(MsgType.ROTATE_TOOL, (20.0, 0.5, 0, 0))
    assert (rep.result, rep.fields) == (Result.OK, raw.reading()) and raw.emu.moves == 2


# ------------------------------------------------------------- paths
def path(raw: Raw, steps: list[tuple[float, ...]], speed: float = 20.0, blend: float = 10.0,
         count: int | None = None) -> tuple[float | int, ...]:
    """MOVE_PATH's fields: points at the reading plus each step (deg, joint by joint)."""
    here = np.array(raw.reading())
    pts = [tuple(float(v) for v in here + np.array(d + (0.0,) * (6 - len(d))))
           for d in steps]
    flat = [v for q in pts for v in q] + [0.0] * (6 * (PATH_MAX_POINTS - len(pts)))
    return (speed, blend, len(pts) if count is None else count, *flat)


def point(rep: Reply) -> int:
    return int(rep.fields[0])


async def fed_until(raw: Raw, cond: Callable[[], bool]) -> None:
    """Wait for a state of the emulator, the watchdog fed meanwhile (a HEARTBEAT each
    poll): a loaded machine is slower, never stopped by the watchdog. (The path's reply
    comes only at its end, after the state waited for.)"""
    while not cond():
        raw.send(MsgType.HEARTBEAT)
        assert (await raw.reply()).msg_type == MsgType.HEARTBEAT
        await asyncio.sleep(0.005)


@row("MOVE_PATH", "busy")
async def _path_busy(raw: Raw) -> None:
    raw.world.arm.moving = True
    rep = await raw.ask(MsgType.MOVE_PATH, path(raw, [(1.0,)]))
    assert (rep.result, rep.fields) == (Result.BUSY, (-1, *raw.reading()))
    assert raw.emu.moves == 0


@row("MOVE_PATH", "the motion task not running")
async def _path_dead(raw: Raw) -> None:
    raw.emu.kill_motion_task()
    rep = await raw.ask(MsgType.MOVE_PATH, path(raw, [(1.0,)]))
    assert (rep.result, rep.fields) == (Result.MOTION_FAILED, (-1, *raw.reading()))


@row("MOVE_PATH", "speed not 0 < speed <= 50, count not 1..8, blend_mm not 0..100, or a "
     "value of the first count points NaN or infinite")
async def _path_bad(raw: Raw) -> None:
    nan, inf = float("nan"), float("inf")
    steps = [(1.0,), (2.0,), (3.0,)]
    for f in (path(raw, steps, speed=0.0), path(raw, steps, speed=50.5),
              path(raw, steps, speed=nan), path(raw, steps, blend=-1.0),
              path(raw, steps, blend=100.5), path(raw, steps, blend=nan),
              path(raw, steps, count=0), path(raw, steps, count=PATH_MAX_POINTS + 1)):
        rep = await raw.ask(MsgType.MOVE_PATH, f)
        assert (rep.result, rep.fields) == (Result.BAD_REQUEST, (-1, *raw.reading())), f[:3]
    for bad_point, value in ((1, nan), (2, inf), (0, -inf)):
        f = list(path(raw, steps))
        f[3 + 6 * bad_point + 4] = value
        rep = await raw.ask(MsgType.MOVE_PATH, tuple(f))
        assert (rep.result, point(rep)) == (Result.BAD_REQUEST, bad_point), value
    assert raw.emu.moves == 0
    f = list(path(raw, steps))
    f[3 + 6 * 5] = nan  # a slot beyond count: not a point, not looked at
    assert (await raw.ask(MsgType.MOVE_PATH, tuple(f))).result == Result.OK


@row("MOVE_PATH", "not ready")
async def _path_not_ready(raw: Raw) -> None:
    arm = raw.world.arm
    for attr, value in (("drives_powered", False), ("e_stopped", True), ("mode_auto", False)):
        setattr(arm, attr, value)
        rep = await raw.ask(MsgType.MOVE_PATH, path(raw, [(1.0,), (2.0,)]))
        assert (rep.result, rep.fields) == (Result.NOT_READY, (-1, *raw.reading())), attr
        setattr(arm, attr, not value)
    assert raw.emu.moves == 0


@row("MOVE_PATH", "a point's encoder target (point - correction) outside a travel range")
async def _path_out_of_limits(raw: Raw) -> None:
    """One point out of range refuses the path whole: nothing moves, the first point
    refused is named (its neighbours in range, the last too)."""
    hi = raw.emu.joint_max_deg[4]
    raw.emu.correction = np.array([0, 0, 0, 0, -1.0, 0])
    start = raw.world.arm.encoders_deg.copy()
    here = raw.reading()
    steps = [(1.0,), (2.0, 0, 0, 0, hi - 0.5 - here[4]), (3.0,), (4.0, 0, 0, 0, 500.0)]
    rep = await raw.ask(MsgType.MOVE_PATH, path(raw, steps))
    # point 1: inside as commanded, outside once the correction is taken off
    assert (rep.result, rep.fields) == (Result.OUT_OF_LIMITS, (1, *raw.reading()))
    assert raw.emu.moves == 0 and np.array_equal(raw.world.arm.encoders_deg, start)
    assert raw.emu.path_id == 0


@row("MOVE_PATH", "accepted")
async def _path_accepted(raw: Raw) -> None:
    raw.emu.correction = np.array([0.25, 0, 0, 0, 0, 0])
    f = path(raw, [(2.0,), (4.0, 1.0), (6.0, 1.0, -1.0)])
    rid = raw.send(MsgType.MOVE_PATH, f)
    rep = await raw.reply()
    assert (rep.request_id, rep.result, point(rep)) == (rid, Result.OK, 2)
    assert rep.fields[1:] == raw.reading() and rep.fields[1:] == f[3 + 12 : 3 + 18]
    assert (raw.emu.path_id, raw.emu.path_reached, raw.emu.moves) == (rid, 2, 1)


LONG_PATH = [(6.0,), (12.0,), (18.0,), (24.0,)]  # J1, collinear: 0.85 s at 10 %


@row("(path in progress)", "STOP, motion client gone, or watchdog lapsed", 1.0)
async def _path_stopped(raw: Raw) -> None:
    """Stopped within one receiver cycle of the STOP (the cycle that reads it), of the
    lapse of the watchdog (no frame for 0.5 s), of the link's loss: the reply names the
    last point reached, and the arm stands where the trajectory was at that cycle."""
    emu, arm = raw.emu, raw.world.arm
    cycle = emu.stream.cycle_s
    # STOP, once the path has passed its first point
    rid = raw.send(MsgType.MOVE_PATH, path(raw, LONG_PATH, speed=10.0))
    await fed_until(raw, lambda: emu.path_id == rid and emu.path_reached >= 0)
    traj = emu.trajectory
    sid = raw.send(MsgType.STOP)
    rep = await raw.reply()
    assert (rep.request_id, rep.result) == (rid, Result.STOPPED)
    assert 0 <= point(rep) < len(LONG_PATH) - 1 and point(rep) == emu.path_reached
    assert (await raw.reply()).request_id == sid
    assert emu.last_stop is not None and traj is not None
    received, frozen = emu.last_stop
    assert 0 <= received - frozen < cycle
    assert np.array_equal(arm.encoders_deg, traj.at(frozen)) and not arm.moving
    assert rep.fields[1:] == raw.reading()
    # the watchdog: nothing sent after the path
    raw.send(MsgType.MOVE_PATH, path(raw, LONG_PATH, speed=10.0))
    rep = await raw.reply()
    assert rep.result == Result.STOPPED and emu.watchdog_stops == 1
    assert emu.last_watchdog is not None
    lapse, frozen = emu.last_watchdog
    assert 0 <= frozen - lapse < cycle and point(rep) < len(LONG_PATH) - 1
    # the client goes away mid-path
    start = arm.encoders_deg.copy()
    rid = raw.send(MsgType.MOVE_PATH, path(raw, [(-6.0,), (-12.0,), (-18.0,)], speed=10.0))
    await fed_until(raw, lambda: emu.path_id == rid and emu.path_reached >= 0)
    stops = emu.last_stop
    raw.close()
    await eventually(lambda: emu.last_stop != stops and not arm.moving, "the path stopped")
    received, frozen = emu.last_stop
    assert 0 <= received - frozen < cycle and -18.0 < arm.encoders_deg[0] - start[0] < 0


@row("(path in progress)", "held: drives off, e-stop or a mode change, while moving or "
     "settling", 1.0)
async def _path_held(raw: Raw) -> None:
    emu, arm = raw.emu, raw.world.arm
    for owner, attr, value in HOLDS:
        obj = arm if owner == "world" else emu
        rid = raw.send(MsgType.MOVE_PATH, path(raw, [(5.0,), (10.0,), (15.0,)], speed=10.0))
        await fed_until(raw, lambda r=rid: emu.path_id == r and emu.path_reached >= 0)
        setattr(obj, attr, value)
        rep = await raw.reply()
        assert (rep.request_id, rep.result) == (rid, Result.MOTION_FAILED), attr
        assert 0 <= point(rep) < 2 and rep.fields[1:] == raw.reading(), attr
        stopped_at = arm.encoders_deg.copy()
        setattr(obj, attr, not value)  # the drives come back: nothing moves
        assert (await raw.ask(MsgType.HEARTBEAT)).result == Result.OK
        assert np.array_equal(arm.encoders_deg, stopped_at) and not arm.moving, attr


@row("(motion in progress)", "STOP, motion client gone, or watchdog lapsed", 1.0)
async def _stopped(raw: Raw) -> None:
    arm = raw.world.arm
    # STOP
    rid = raw.send(MsgType.MOVE_JOINTS, move(raw, 20.0, 10.0))
    await asyncio.sleep(0.2)
    sid = raw.send(MsgType.STOP)
    rep = await raw.reply()
    assert (rep.request_id, rep.result, rep.fields) == (rid, Result.STOPPED, raw.reading())
    assert (await raw.reply()).request_id == sid
    # the watchdog: no frame for 0.5 s
    raw.send(MsgType.MOVE_JOINTS, move(raw, 20.0, 10.0))
    rep = await raw.reply()
    assert rep.result == Result.STOPPED and raw.emu.watchdog_stops == 1
    # the client goes away (J1 alone: the other joints are near their ranges by now)
    start = arm.encoders_deg.copy()
    here = raw.reading()
    raw.send(MsgType.MOVE_JOINTS, (10.0, here[0] + 20.0, *here[1:]))
    await asyncio.sleep(0.2)
    raw.close()
    await asyncio.sleep(0.1)
    assert not arm.moving and 0 < arm.encoders_deg[0] - start[0] < 20.0


HOLDS: tuple[tuple[str, str, bool], ...] = (
    ("world", "e_stopped", True), ("world", "drives_powered", False),
    ("world", "mode_auto", False), ("emu", "local_mode", True))


@row("(motion in progress)", "held: drives off, e-stop or a mode change, while moving or "
     "settling", 1.0)
async def _motion_held(raw: Raw) -> None:
    """Each hold fails the move at once, and the move never resumes when the cause goes
    (the application cancels it; waitEndMove would have waited and resumed it)."""
    arm = raw.world.arm
    for owner, attr, value in HOLDS:
        obj = arm if owner == "world" else raw.emu
        start = arm.encoders_deg.copy()
        here = raw.reading()
        rid = raw.send(MsgType.MOVE_JOINTS, (10.0, here[0] + 15.0, *here[1:]))
        await asyncio.sleep(0.2)
        setattr(obj, attr, value)
        rep = await raw.reply(timeout_s=0.5)
        assert (rep.request_id, rep.result, rep.fields) == (
            rid, Result.MOTION_FAILED, raw.reading()), attr
        stopped_at = arm.encoders_deg.copy()
        setattr(obj, attr, not value)  # the drives come back: nothing moves
        await asyncio.sleep(0.3)
        assert np.array_equal(arm.encoders_deg, stopped_at) and not arm.moving, attr
        assert 0 < stopped_at[0] - start[0] < 15.0, attr
    # held while settling (the move done, the arm not yet still): failed too
    here = raw.reading()
    target = raw.emu.conv.to_model(np.array([here[0] + 0.5, *here[1:]]))
    rid = raw.send(MsgType.MOVE_JOINTS, (50.0, here[0] + 0.5, *here[1:]))
    while not (arm.moving and np.allclose(arm.encoders_deg, target, rtol=0, atol=1e-9)):
        await asyncio.sleep(0.001)  # until the profile has ended: settling now
    arm.drives_powered = False
    rep = await raw.reply(timeout_s=0.5)
    assert (rep.request_id, rep.result) == (rid, Result.MOTION_FAILED)


@row("(motion in progress)", "the motion task dies (runtime error)", 1.0)
async def _motion_task_dies(raw: Raw) -> None:
    arm = raw.world.arm
    here = raw.reading()
    rid = raw.send(MsgType.MOVE_JOINTS, (10.0, here[0] + 15.0, *here[1:]))
    await asyncio.sleep(0.2)
    raw.emu.kill_motion_task(task_status=42)
    rep = await raw.reply(timeout_s=0.5)
    assert (rep.request_id, rep.result, rep.fields) == (rid, Result.MOTION_FAILED, raw.reading())
    assert not arm.moving
    st = await raw.ask(MsgType.GET_STATUS)
    assert st.fields[3] == 1 and st.fields[6] == 0  # in_error, no motion possible


@row("STOP", "-", 1.0)
async def _stop(raw: Raw) -> None:
    rep = await raw.ask(MsgType.STOP)  # nothing moving: at once
    assert rep.result == Result.OK
    raw.send(MsgType.MOVE_JOINTS, move(raw, 20.0, 10.0))
    await asyncio.sleep(0.2)
    sid = raw.send(MsgType.STOP)
    first, second = await raw.reply(), await raw.reply()
    assert first.msg_type == MsgType.MOVE_JOINTS and first.result == Result.STOPPED
    assert (second.request_id, second.result) == (sid, Result.OK)
    assert not raw.world.arm.moving


# ------------------------------------------------------------- SET_TOOL
@row("SET_TOOL", "busy")
async def _tool_busy(raw: Raw) -> None:
    raw.world.arm.moving = True
    assert (await raw.ask(MsgType.SET_TOOL, (0, 0, 100.0, 0, 0, 0))).result == Result.BUSY
    assert np.array_equal(raw.emu.tool, np.eye(4))


@row("SET_TOOL", "a field NaN or infinite, an offset beyond 1000 mm or an angle beyond 180 "
     "deg")
async def _tool_bad(raw: Raw) -> None:
    nan, inf = float("nan"), float("inf")
    for bad in ((0, 0, nan, 0, 0, 0), (0, 0, inf, 0, 0, 0), (0, 0, 0, 0, nan, 0),
                (0, 0, 1000.5, 0, 0, 0), (-1200.0, 0, 0, 0, 0, 0), (0, 0, 0, 0, 0, 181.0),
                (0, 0, 100000.0, 0, 0, 0)):  # 100 m: a value in the wrong unit
        assert (await raw.ask(MsgType.SET_TOOL, bad)).result == Result.BAD_REQUEST, bad
    assert np.array_equal(raw.emu.tool, np.eye(4))
    assert (await raw.ask(MsgType.SET_TOOL, (0, 0, 1000.0, 0, 0, 180.0))).result == Result.OK


@row("SET_TOOL", "-")
async def _tool(raw: Raw) -> None:
    assert (await raw.ask(MsgType.SET_TOOL, (1.0, 2.0, 3.0, 0, 0, 0))).result == Result.OK
    assert np.array_equal(raw.emu.tool[:3, 3], [1.0, 2.0, 3.0])


# ------------------------------------------------------------- correction
V = (0.5, -0.25, 1.0, -2.0, 0.125, 3.0)


def write_fields(expected: int, values: tuple[float, ...] = V) -> tuple[float | int, ...]:
    return (expected, checksum(values), *values)


@row("WRITE_CORRECTION", "busy")
async def _w_busy(raw: Raw) -> None:
    raw.world.arm.moving = True
    rep = await raw.ask(MsgType.WRITE_CORRECTION, write_fields(0))
    assert (rep.result, rep.fields) == (Result.BUSY, corr(raw)) and raw.emu.version == 0


@row("WRITE_CORRECTION", "expected_version != version")
async def _w_version(raw: Raw) -> None:
    rep = await raw.ask(MsgType.WRITE_CORRECTION, write_fields(3))
    assert (rep.result, rep.fields) == (Result.VERSION_MISMATCH, corr(raw))


@row("WRITE_CORRECTION", "checksum does not match the values")
async def _w_crc(raw: Raw) -> None:
    rep = await raw.ask(MsgType.WRITE_CORRECTION, (0, checksum(V) ^ 1, *V))
    assert (rep.result, rep.fields) == (Result.CHECKSUM_MISMATCH, corr(raw))


@row("WRITE_CORRECTION", "a value not within -10 <= c <= 10 deg (NaN too)")
async def _w_limits(raw: Raw) -> None:
    for bad in (10.5, -11.0, float("nan"), float("inf")):
        values = (bad, 0.0, 0.0, 0.0, 0.0, 0.0)
        rep = await raw.ask(MsgType.WRITE_CORRECTION, write_fields(0, values))
        assert (rep.result, rep.fields) == (Result.OUT_OF_LIMITS, corr(raw)), bad
    assert raw.emu.version == 0


@row("WRITE_CORRECTION", "-")
async def _w_ok(raw: Raw) -> None:
    rep = await raw.ask(MsgType.WRITE_CORRECTION, write_fields(0, (10.0, -10.0, 0, 0, 0, 0)))
    assert rep.result == Result.OK and rep.fields == corr(raw) and raw.emu.version == 1
    assert tuple(raw.emu.history[1]) == (10.0, -10.0, 0, 0, 0, 0)


@row("ROLLBACK_CORRECTION", "busy")
async def _r_busy(raw: Raw) -> None:
    await raw.ask(MsgType.WRITE_CORRECTION, write_fields(0))
    raw.world.arm.moving = True
    rep = await raw.ask(MsgType.ROLLBACK_CORRECTION, (1, -1))
    assert (rep.result, rep.fields) == (Result.BUSY, corr(raw)) and raw.emu.version == 1


@row("ROLLBACK_CORRECTION", "expected_version != version")
async def _r_version(raw: Raw) -> None:
    await raw.ask(MsgType.WRITE_CORRECTION, write_fields(0))
    rep = await raw.ask(MsgType.ROLLBACK_CORRECTION, (0, -1))
    assert (rep.result, rep.fields) == (Result.VERSION_MISMATCH, corr(raw))


@row("ROLLBACK_CORRECTION", "target (to_version, or version - 1 for -1) not in the history "
     "or not below version")
async def _r_nothing(raw: Raw) -> None:
    rep = await raw.ask(MsgType.ROLLBACK_CORRECTION, (0, -1))  # version 0: nothing below
    assert (rep.result, rep.fields) == (Result.NOTHING_TO_ROLL_BACK, corr(raw))
    values = V
    for k in range(40):  # past the 32-version ring
        values = (k / 10, *V[1:])
        await raw.ask(MsgType.WRITE_CORRECTION, write_fields(k, values))
    for to in (40, 41, -5, 8):  # the current one, the future, nonsense, evicted
        rep = await raw.ask(MsgType.ROLLBACK_CORRECTION, (40, to))
        assert (rep.result, rep.fields) == (Result.NOTHING_TO_ROLL_BACK, corr(raw)), to
    assert (await raw.ask(MsgType.ROLLBACK_CORRECTION, (40, 9))).result == Result.OK
    assert raw.emu.correction[0] == 0.8  # version 9 held k = 8


@row("ROLLBACK_CORRECTION", "-")
async def _r_ok(raw: Raw) -> None:
    await raw.ask(MsgType.WRITE_CORRECTION, write_fields(0))
    w2 = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    await raw.ask(MsgType.WRITE_CORRECTION, write_fields(1, w2))
    rep = await raw.ask(MsgType.ROLLBACK_CORRECTION, (2, -1))
    assert rep.result == Result.OK and rep.fields == corr(raw) and rep.fields[3:] == V
    rep = await raw.ask(MsgType.ROLLBACK_CORRECTION, (3, 0))
    assert rep.fields[0] == 4 and rep.fields[3:] == ZEROS
    rep = await raw.ask(MsgType.ROLLBACK_CORRECTION, (4, 2))
    assert rep.fields[0] == 5 and rep.fields[3:] == w2


@row("PERSIST_CORRECTION", "busy")
async def _p_busy(raw: Raw) -> None:
    await raw.ask(MsgType.WRITE_CORRECTION, write_fields(0))
    raw.world.arm.moving = True  # the flash write would stall STOP behind it
    rep = await raw.ask(MsgType.PERSIST_CORRECTION, (1,))
    assert (rep.result, rep.fields) == (Result.BUSY, corr(raw)) and raw.emu.persisted_version == 0


@row("PERSIST_CORRECTION", "expected_version != version")
async def _p_version(raw: Raw) -> None:
    rep = await raw.ask(MsgType.PERSIST_CORRECTION, (1,))
    assert (rep.result, rep.fields) == (Result.VERSION_MISMATCH, corr(raw))


@row("PERSIST_CORRECTION", "saving fails, or the motion task not running")
async def _p_fails(raw: Raw) -> None:
    await raw.ask(MsgType.WRITE_CORRECTION, write_fields(0))
    raw.emu.disk_full = True
    rep = await raw.ask(MsgType.PERSIST_CORRECTION, (1,))
    assert (rep.result, rep.fields) == (Result.MOTION_FAILED, corr(raw))
    raw.emu.disk_full = False
    raw.emu.kill_motion_task()  # the task that writes the flash
    rep = await raw.ask(MsgType.PERSIST_CORRECTION, (1,))
    assert (rep.result, rep.fields) == (Result.MOTION_FAILED, corr(raw))
    assert raw.emu.persisted_version == 0


@row("PERSIST_CORRECTION", "-")
async def _p_ok(raw: Raw) -> None:
    await raw.ask(MsgType.WRITE_CORRECTION, write_fields(0))
    rep = await raw.ask(MsgType.PERSIST_CORRECTION, (1,))
    assert rep.result == Result.OK and rep.fields == corr(raw) and rep.fields[2] == 1


def test_every_row_has_a_scenario_and_every_scenario_a_row() -> None:
    rows = {(r, s) for r, s, _ in table_rows()}
    assert rows == set(SCENARIOS)
    assert len(rows) == len(table_rows())  # no duplicate rows


@pytest.mark.parametrize("key", sorted(SCENARIOS), ids=lambda k: f"{k[0]} | {k[1]}"[:60])
async def test_row(robot, cell, key) -> None:  # type: ignore[no-untyped-def]
    scenario, time_scale = SCENARIOS[key]
    raw = await make_raw(robot, cell, time_scale)
    try:
        await scenario(raw)
    finally:
        raw.close()
        await raw.emu.close()


def test_the_results_named_in_the_table_exist() -> None:
    for _, _, result in table_rows():
        name = re.split(r"[ ,]", result)[0]
        assert name in Result.__members__ or name in ("FAILURE", "(none)"), result
