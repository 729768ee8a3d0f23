"""Emulated CS8/CS9 running uscald's VAL3 application: the executable twin of
drivers/staubli_val3/uscald/, speaking drivers/staubli_val3/PROTOCOL.md on TCP.

It keeps the joint correction exactly as the VAL3 application does (commanded targets
minus the correction go to the encoders, readings plus the correction are reported),
enforces the travel ranges, times every move with the TX90L's joint speeds
(uscald.sim.motion) on the world's clock, stops the arm when the motion client goes
away, and answers garbage by dropping the connection, as the spec says.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct

import numpy as np

from uscald.kinematics import Array, xyz_rotation
from uscald.motion_time import SETTLE_S, move_duration_s, profile_fraction
from uscald.protocols.simple_message import (
    LAYOUTS,
    CommType,
    DecodeError,
    Frame,
    FrameDecoder,
    FramingError,
    JointPosition,
    MsgType,
    Reply,
    ReplyCode,
    Request,
    Result,
    RobotStatus,
    checksum,
)
from uscald.sim.world import CellWorld

log = logging.getLogger("uscald.sim.controller")

PROTOCOL_VERSION = (1, 0)
BUILD = 1
MAX_CORRECTION_DEG = 10.0
STATE_PERIOD_S = 0.02
Fields = tuple[float | int, ...]
Outcome = tuple[Result, Fields]
MOTION_STEP_S = 0.01


class ControllerEmulator:
    def __init__(self, world: CellWorld, host: str = "127.0.0.1") -> None:
        self.world = world
        self.host = host
        self.correction = np.zeros(6)
        self.version = 0
        self.previous: Array | None = None
        self.persisted_version = 0
        self.tool = np.eye(4)
        self.garbage = 0
        self.moves = 0
        self.modelled_motion_s = 0.0
        self._stop = asyncio.Event()
        self._motion: asyncio.Task[Result] | None = None
        self._servers: list[asyncio.Server] = []
        self._clients: set[asyncio.StreamWriter] = set()
        self._handlers: set[asyncio.Task[object]] = set()

    # ------------------------------------------------------------ lifecycle
    async def start(self, motion_port: int = 0, state_port: int = 0) -> tuple[int, int]:
        m = await asyncio.start_server(self._motion_client, self.host, motion_port)
        s = await asyncio.start_server(self._state_client, self.host, state_port)
        self._servers = [m, s]
        return m.sockets[0].getsockname()[1], s.sockets[0].getsockname()[1]

    async def close(self) -> None:
        for srv in self._servers:
            srv.close()
        for w in list(self._clients):
            w.close()
        await self._abort_motion()
        for t in list(self._handlers):
            t.cancel()
        for t in list(self._handlers):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        for srv in self._servers:
            with contextlib.suppress(Exception):
                await srv.wait_closed()

    def _track(self) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
            task.add_done_callback(self._handlers.discard)

    # ------------------------------------------------------------ state port
    def reported_deg(self) -> Array:
        out: Array = self.world.arm.encoders_deg + self.correction
        return out

    def status(self) -> RobotStatus:
        a = self.world.arm
        possible = a.drives_powered and not a.e_stopped and a.mode_auto and not a.moving
        return RobotStatus(int(a.drives_powered), int(a.e_stopped), 0, int(a.e_stopped),
                           int(a.moving), 2 if a.mode_auto else 1, int(possible))

    async def _state_client(self, reader: asyncio.StreamReader,
                            writer: asyncio.StreamWriter) -> None:
        self._clients.add(writer)
        self._track()
        try:
            while not writer.is_closing():
                jp = JointPosition(tuple(np.radians(self.reported_deg())))
                writer.write(jp.frame().encode() + self.status().frame().encode())
                await writer.drain()
                await asyncio.sleep(STATE_PERIOD_S)
        except (ConnectionError, OSError, asyncio.CancelledError):
            pass
        finally:
            self._clients.discard(writer)
            writer.close()

    # ----------------------------------------------------------- motion port
    async def _motion_client(self, reader: asyncio.StreamReader,
                             writer: asyncio.StreamWriter) -> None:
        self._clients.add(writer)
        self._track()
        decoder = FrameDecoder()
        tasks: set[asyncio.Task[None]] = set()
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    break
                try:
                    frames = list(decoder.feed(data))
                except FramingError as exc:
                    self.garbage += 1
                    log.warning("motion port: %s; dropping the connection", exc)
                    break
                for frame in frames:
                    t = asyncio.create_task(self._serve(frame, writer))
                    tasks.add(t)
                    t.add_done_callback(tasks.discard)
        except (ConnectionError, OSError, asyncio.CancelledError):
            pass
        finally:
            # No listening client, no motion (spec: Transport).
            await self._abort_motion()
            self._clients.discard(writer)
            writer.close()
            for t in list(tasks):
                t.cancel()

    async def _serve(self, frame: Frame, writer: asyncio.StreamWriter) -> None:
        if frame.comm_type != CommType.SERVICE_REQUEST:
            if frame.comm_type != CommType.TOPIC:
                self.garbage += 1
            return
        try:
            req = Request.parse(frame)
        except DecodeError as exc:
            self.garbage += 1
            log.warning("motion port: %s", exc)
            fail = Frame(frame.msg_type, CommType.SERVICE_REPLY, ReplyCode.FAILURE, b"")
            writer.write(fail.encode())
            return
        reply = await self._handle(req)
        if not writer.is_closing():
            with contextlib.suppress(ConnectionError, OSError):
                writer.write(reply.frame().encode())
                await writer.drain()

    async def _handle(self, req: Request) -> Reply:
        mt, f = req.msg_type, req.fields
        handler = {
            MsgType.VERSION: self._version,
            MsgType.READ_JOINTS: self._read_joints,
            MsgType.MOVE_JOINTS: self._move_joints,
            MsgType.ROTATE_TOOL: self._rotate_tool,
            MsgType.STOP: self._stop_motion,
            MsgType.GET_STATUS: self._get_status,
            MsgType.READ_CORRECTION: self._read_correction,
            MsgType.WRITE_CORRECTION: self._write_correction,
            MsgType.ROLLBACK_CORRECTION: self._rollback,
            MsgType.PERSIST_CORRECTION: self._persist,
            MsgType.SET_TOOL: self._set_tool,
        }[mt]
        result, fields = await handler(f)
        if result != Result.OK and not fields:
            fields = _zeros(mt)
        return Reply(mt, req.request_id, result, fields)

    # ------------------------------------------------------------ handlers
    async def _version(self, f: Fields) -> Outcome:
        return Result.OK, (*PROTOCOL_VERSION, BUILD, 6)

    async def _read_joints(self, f: Fields) -> Outcome:
        if self.world.arm.moving:
            return Result.BUSY, ()
        return Result.OK, tuple(float(v) for v in self.reported_deg())

    def _ready(self) -> bool:
        a = self.world.arm
        return a.drives_powered and not a.e_stopped and a.mode_auto

    async def _move_joints(self, f: Fields) -> Outcome:
        speed = float(f[0])
        target = np.array(f[1:7], dtype=float)
        return await self._move_to(target, speed)

    async def _move_to(self, target_reported: Array, speed: float) -> Outcome:
        if not (0.0 < speed <= 100.0) or not np.all(np.isfinite(target_reported)):
            return Result.BAD_REQUEST, ()
        if not self._ready():
            return Result.NOT_READY, ()
        if self.world.arm.moving:
            return Result.BUSY, ()
        enc_target = target_reported - self.correction
        if not self.world.robot.within_limits(enc_target):
            return Result.OUT_OF_LIMITS, ()
        self._stop.clear()
        self._motion = asyncio.create_task(self._execute(enc_target, speed))
        result = await self._motion
        return result, tuple(float(v) for v in self.reported_deg())

    async def _execute(self, enc_target: Array, speed: float) -> Result:
        arm, clock = self.world.arm, self.world.clock
        start = arm.encoders_deg.copy()
        total = move_duration_s(enc_target - start, np.array(self.world.robot.speed_max_deg_s),
                                speed)
        arm.moving = True
        self.moves += 1
        try:
            if clock.time_scale == 0:
                await clock.sleep(total + SETTLE_S)
                self.modelled_motion_s += total + SETTLE_S
                arm.encoders_deg = enc_target.copy()
                return Result.OK
            t0 = clock.now()
            while True:
                t = clock.now() - t0
                arm.encoders_deg = start + (enc_target - start) * profile_fraction(t, total)
                if self._stop.is_set():
                    return Result.STOPPED
                if not self._ready():
                    return Result.MOTION_FAILED
                if t >= total:
                    break
                await clock.sleep(MOTION_STEP_S)
            await clock.sleep(SETTLE_S)
            self.modelled_motion_s += total + SETTLE_S
            return Result.OK
        finally:
            arm.moving = False

    async def _abort_motion(self) -> None:
        self._stop.set()
        if self._motion is not None and not self._motion.done():
            with contextlib.suppress(asyncio.CancelledError):
                await self._motion

    async def _rotate_tool(self, f: Fields) -> Outcome:
        speed = float(f[0])
        r = np.radians(np.array(f[1:4], dtype=float))
        if not np.all(np.isfinite(r)):
            return Result.BAD_REQUEST, ()
        robot = self.world.robot
        q = np.radians(self.reported_deg())
        F = robot.flange(q)
        Rel = np.eye(4)
        Rel[:3, :3] = xyz_rotation(r)
        target = F @ self.tool @ Rel @ np.linalg.inv(self.tool)
        q_new, ok = robot.inverse(target, q)
        if not ok or np.max(np.abs(q_new - q)) > math.radians(90):
            return Result.NOT_REACHABLE, ()
        return await self._move_to(np.degrees(q_new), speed)

    async def _stop_motion(self, f: Fields) -> Outcome:
        await self._abort_motion()
        return Result.OK, ()

    async def _get_status(self, f: Fields) -> Outcome:
        return Result.OK, self.status().values()

    def _correction_fields(self) -> Fields:
        c = tuple(float(v) for v in self.correction)
        return (self.version, checksum(c), self.persisted_version, *c)

    async def _read_correction(self, f: Fields) -> Outcome:
        return Result.OK, self._correction_fields()

    async def _write_correction(self, f: Fields) -> Outcome:
        expected, crc = int(f[0]), int(f[1])
        values = tuple(float(v) for v in f[2:8])
        if self.world.arm.moving:
            return Result.BUSY, self._correction_fields()
        if expected != self.version:
            return Result.VERSION_MISMATCH, self._correction_fields()
        if crc != checksum(values):
            return Result.CHECKSUM_MISMATCH, self._correction_fields()
        if not all(math.isfinite(v) and abs(v) <= MAX_CORRECTION_DEG for v in values):
            return Result.OUT_OF_LIMITS, self._correction_fields()
        self.previous = self.correction.copy()
        self.correction = np.array(values)
        self.version += 1
        return Result.OK, self._correction_fields()

    async def _rollback(self, f: Fields) -> Outcome:
        if self.world.arm.moving:
            return Result.BUSY, self._correction_fields()
        if int(f[0]) != self.version:
            return Result.VERSION_MISMATCH, self._correction_fields()
        if self.previous is None:
            return Result.NOTHING_TO_ROLL_BACK, self._correction_fields()
        self.correction, self.previous = self.previous, None
        self.version += 1
        return Result.OK, self._correction_fields()

    async def _persist(self, f: Fields) -> Outcome:
        if int(f[0]) != self.version:
            return Result.VERSION_MISMATCH, self._correction_fields()
        self.persisted_version = self.version
        return Result.OK, self._correction_fields()

    async def _set_tool(self, f: Fields) -> Outcome:
        v = np.array(f[:6], dtype=float)
        if not np.all(np.isfinite(v)):
            return Result.BAD_REQUEST, ()
        r = np.radians(v[3:])
        T = np.eye(4)
        T[:3, :3] = xyz_rotation(r)
        T[:3, 3] = v[:3]
        self.tool = T
        return Result.OK, ()


def _zeros(mt: MsgType) -> Fields:
    """The reply's fields all zero (a refused request reports nothing valid)."""
    st: struct.Struct = LAYOUTS[mt][1]
    return tuple(st.unpack(bytes(st.size))[2:])
