"""Emulated CS8/CS9 running uscald's VAL3 application: the executable twin of
drivers/staubli_val3/uscald/, speaking drivers/staubli_val3/PROTOCOL.md on TCP.

It follows the behaviour table of PROTOCOL.md row by row (request, state, reply, side
effect), as the VAL3 application does: one client per port; the requests of the motion
client served one after the other (the VAL3 receiver task), motions executed one at a
time (the VAL3 motion task) so that a STOP can overtake them; the correction applied
exactly as the VAL3 application applies it, with its version history; the travel
ranges and the speed cap enforced; every move timed with the TX90L's joint speeds
(uscald.motion_time) on the world's clock; the arm stopped when the motion client goes
away or falls silent (watchdog); a held move (e-stop, power-off, mode change) failed,
never resumed; PERSIST_CORRECTION refused while busy and saved to two files (backup
first), as the application's corrSave; garbage answered by dropping the connection;
Nagle off on both ports, as the application sets it (asyncio's TCP transports set
TCP_NODELAY themselves; tests/test_controller_emulator.py holds it).

Time (PROTOCOL.md, Time): the receiver's cycles are emulated on the world's clock
(`_receiver_cycles`, `StreamTiming`): in each, in order, the watchdog, the setpoint
sampled with its tick on the controller's clock (the trajectory is a function of the
world's time, so a sample is exact whenever the emulator gets to it), the sync pulse
(an edge every sync period on the world's `SyncWire`, with the output's delay and
jitter). USCALD_SAMPLES goes out behind USCALD_STATE with every sample taken since the
last one (a loaded host sends late, never fewer), after a random send delay. A STOP, a
lost client, the watchdog or a hold freeze the trajectory at a receiver cycle: the arm
stops within one cycle. MOVE_PATH runs a blended joint path through its points without
stopping at them (the emulated blend passes them exactly, within any blend_mm).

What a VAL3 controller does and a Python process cannot (a synchronous task overrunning
its period, the motion task dying of a runtime error, the pendant's mode selector in
local automatic) are fault knobs: `rx_overruns`, `state_overruns`, `kill_motion_task`,
`local_mode`; STATUS reports them as the application's fetchStatus does.

Like the real controller it speaks its own joint convention: every joint and correction
on the wire is the controller's (the VAL3 application sends `herej()` as it is). The
world's arm is described in the model's angles (`ArmState.encoders_deg`), so the
emulator converts where the controller's encoders meet that arm, with the robot
config's `JointConvention` (`encoder_reading_deg`, `_move_to`), and for ROTATE_TOOL's
kinematics (the controller's own model of the arm, here the D-H model).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import math
import os
import struct
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uscald.kinematics import CONTROLLER_CORRECTION_LIMIT_DEG, Array, xyz_rotation
from uscald.motion_time import profile_fraction
from uscald.protocols.simple_message import (
    LAYOUTS,
    PATH_MAX_POINTS,
    PROTOCOL_VERSION,
    SAMPLES_PER_MESSAGE,
    TICK_WRAP,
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
    UscaldSamples,
    UscaldState,
    checksum,
)
from uscald.sim.world import CellWorld

log = logging.getLogger("uscald.sim.controller")

BUILD = 1
MAX_CORRECTION_DEG = CONTROLLER_CORRECTION_LIMIT_DEG
SPEED_CAP_PCT = 50.0  # the controller's own cap (PROTOCOL.md); the daemon caps lower
WATCHDOG_S = 0.5  # a motion with no valid frame from the client for this long is stopped
HISTORY_DEPTH = 32  # correction versions kept for ROLLBACK_CORRECTION (and version 0)
MAX_ROTATE_DEG = 15.0  # ROTATE_TOOL: at most this turn about each axis (BAD_REQUEST)
MAX_ROTATE_JOINT_STEP_DEG = 30.0  # ROTATE_TOOL: a bigger joint jump is a branch flip
MAX_TOOL_OFFSET_MM = 1000.0  # SET_TOOL: |x|, |y|, |z| (BAD_REQUEST beyond)
MAX_TOOL_ANGLE_DEG = 180.0  # SET_TOOL: |rx|, |ry|, |rz|
SEQUENCE_MAX = 2**31 - 1  # USCALD_STATE.sequence wraps to 0 after it (int32)
# STATUS.error_code bits (PROTOCOL.md, Topics; the application's fetchStatus)
ERR_RX_OVERRUN = 1  # the receiver task overran its 4 ms (since start)
ERR_STATE_OVERRUN = 2  # the state task overran its 20 ms
ERR_MOTION_TASK = 4  # uscaldMotion not running
ERR_TASK_CODE = 256  # x the taskStatus() of the first task not running (when > 0)
STATE_PERIOD_S = 0.02
Fields = tuple[float | int, ...]
Outcome = tuple[Result, Fields]
MOTION_STEP_S = 0.01
MOTIONS = (MsgType.MOVE_JOINTS, MsgType.ROTATE_TOOL, MsgType.MOVE_PATH)
MAX_BLEND_MM = 100.0  # MOVE_PATH: 0 <= blend_mm <= this (mdesc leave / reach)
SAMPLE_BACKLOG = 256  # receiver cycles the emulator keeps for the state port (1 s)


@dataclass(frozen=True)
class StreamTiming:
    """The emulated controller's clock and link (PROTOCOL.md, Time). `cycle_s`: the
    receiver task's period (one sample each); `clock_offset_s`: the controller's clock()
    when the world's clock starts; `sync_period_s`: an edge of the sync output every
    this long; `sync_delay_s` +- `sync_jitter_s` (uniform): from the receiver's cycle to
    the edge at the digitizer; `send_jitter_s`: a state message leaves 0..this late."""

    cycle_s: float = 0.004
    clock_offset_s: float = 1000.0
    sync_period_s: float = 1.0
    sync_delay_s: float = 0.0005
    sync_jitter_s: float = 0.0001
    send_jitter_s: float = 0.002


class _Trajectory:
    """Commanded encoders (model angles) against the world's time, from `t0_s`: the
    polyline start -> points, the path coordinate s (cruise seconds, `knots`) on a
    trapezoid (speed 1, full speed after `ramp_s`), or for a single move the former
    profile (`profile_fraction` over `total_s`). `stop_at` freezes it."""

    def __init__(self, start: Array, points: list[Array], knots: Array, t0_s: float,
                 total_s: float, ramp_s: float, single: bool) -> None:
        self.nodes = np.vstack([start, *points])
        self.knots = knots  # cumulative, knots[0] = 0
        self.t0_s = t0_s
        self.total_s = total_s
        self.ramp_s = ramp_s
        self.single = single
        self.stopped_at: float | None = None

    @property
    def end_s(self) -> float:
        return self.t0_s + self.total_s

    def _s(self, t: float) -> float:
        if self.stopped_at is not None:
            t = min(t, self.stopped_at)
        u, c = t - self.t0_s, float(self.knots[-1])
        if u <= 0 or c <= 0:
            return 0.0
        if u >= self.total_s:
            return c
        if self.single:
            return c * profile_fraction(u, self.total_s)
        ta = min(self.ramp_s, 0.5 * self.total_s)  # accelerating for ta, as long braking
        a = 1.0 / self.ramp_s
        v = a * ta
        if u < ta:
            return 0.5 * a * u * u
        if u > self.total_s - ta:
            w = self.total_s - u
            return c - 0.5 * a * w * w
        return 0.5 * a * ta * ta + v * (u - ta)

    def at(self, t: float) -> Array:
        s = self._s(t)
        i = int(np.searchsorted(self.knots, s, side="right")) - 1
        if i >= len(self.knots) - 1:
            out: Array = self.nodes[-1].copy()
            return out
        span = float(self.knots[i + 1] - self.knots[i])
        f = (s - float(self.knots[i])) / span if span > 0 else 1.0
        res: Array = self.nodes[i] + f * (self.nodes[i + 1] - self.nodes[i])
        return res

    def reached(self, t: float) -> int:
        """The index of the last point passed (-1: none yet)."""
        return int(np.searchsorted(self.knots[1:], self._s(t) + 1e-12, side="right")) - 1

    def stop_at(self, t: float) -> None:
        if self.stopped_at is None:
            self.stopped_at = t


class ControllerEmulator:
    """`data_file`: where PERSIST_CORRECTION saves the persisted correction (the VAL3
    application's `corrSave` into Disk://usData: correction, version, checksum,
    history), with its backup beside it (`backup_file`), loaded at start as the
    application's `corrLoad` does; None keeps it in memory (a controller that is never
    restarted)."""

    def __init__(self, world: CellWorld, host: str = "127.0.0.1",
                 data_file: Path | None = None, stream: StreamTiming | None = None) -> None:
        self.world = world
        self.stream = stream or StreamTiming()
        self.host = host
        self.data_file = data_file
        self.conv = world.robot.convention
        # the travel ranges as the controller holds them (its convention)
        self.joint_min_deg, self.joint_max_deg = self.conv.limits_to_controller(
            np.array(world.robot.joint_min_deg), np.array(world.robot.joint_max_deg))
        self.correction = np.zeros(6)  # the controller's convention, as on the wire
        self.version = 0
        self.history: dict[int, Array] = {0: np.zeros(6)}
        self.persisted_version = 0
        if data_file is not None and (data_file.exists()
                                      or self.backup_file(data_file).exists()):
            self._load(data_file)
        self.tool = np.eye(4)
        self.garbage = 0
        self.moves = 0
        self.modelled_motion_s = 0.0
        self.watchdog_stops = 0
        self.refused_clients = 0
        self.disk_full = False  # fault knob: libSave fails (PERSIST_CORRECTION)
        # fault knobs for what only a VAL3 controller does (module docstring)
        self.rx_overruns = 0
        self.state_overruns = 0
        self.motion_task_error: int | None = None  # taskStatus of a dead motion task
        self.local_mode = False  # automatic, but local: mode 2, no uscald motion
        self._stop = asyncio.Event()
        self._motion: asyncio.Task[None] | None = None
        self._last_rx = time.monotonic()
        self._servers: list[asyncio.Server] = []
        self._motion_writer: asyncio.StreamWriter | None = None
        self._state_writer: asyncio.StreamWriter | None = None
        self._handlers: set[asyncio.Task[object]] = set()
        self._seq = 0
        # the receiver's cycles (PROTOCOL.md, Time): the last one emulated, the samples
        # not yet sent (raw tick, corrected joints), the sync output, the path's progress
        self._tick_done: int | None = None
        self._pending: deque[tuple[int, tuple[float, ...]]] = deque(maxlen=SAMPLE_BACKLOG)
        self._traj: _Trajectory | None = None
        self._traj_is_path = False
        self._sync_idx: int | None = None
        self.sync_count = 0
        self.sync_tick = 0
        self.path_id = 0
        self.path_reached = -1
        self.path_moves = 0
        # (world time a STOP / lost client arrived, world time the trajectory froze);
        # the watchdog's (its lapse, the freeze): for the tests of "within one cycle"
        self.last_stop: tuple[float, float] | None = None
        self.last_watchdog: tuple[float, float] | None = None
        self._rng = np.random.default_rng(7)

    # ------------------------------------------------------------ lifecycle
    async def start(self, motion_port: int = 0, state_port: int = 0) -> tuple[int, int]:
        m = await asyncio.start_server(self._motion_client, self.host, motion_port)
        s = await asyncio.start_server(self._state_client, self.host, state_port)
        self._servers = [m, s]
        return m.sockets[0].getsockname()[1], s.sockets[0].getsockname()[1]

    async def close(self) -> None:
        for srv in self._servers:
            srv.close()
        for w in (self._motion_writer, self._state_writer):
            if w is not None:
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
    def encoder_reading_deg(self) -> Array:
        """The controller's encoder reading (its convention) of the world's arm."""
        return self.conv.to_controller(self.world.arm.encoders_deg)

    def reported_deg(self) -> Array:
        """The corrected reading, in the controller's convention: what goes on the wire."""
        out: Array = self.encoder_reading_deg() + self.correction
        return out

    def error_code(self) -> int:
        """STATUS.error_code as the application's fetchStatus builds it."""
        code = (ERR_RX_OVERRUN if self.rx_overruns else 0) | (
            ERR_STATE_OVERRUN if self.state_overruns else 0)
        if self.motion_task_error is not None:
            code |= ERR_MOTION_TASK + ERR_TASK_CODE * max(self.motion_task_error, 0)
        return code

    def status(self) -> RobotStatus:
        a = self.world.arm
        moving = self._busy()
        dead = self.motion_task_error is not None
        possible = self._ready() and not moving and not dead
        return RobotStatus(int(a.drives_powered), int(a.e_stopped), self.error_code(),
                           int(a.e_stopped or dead), int(moving), 2 if a.mode_auto else 1,
                           int(possible))

    def kill_motion_task(self, task_status: int = 0) -> None:
        """Fault knob: the motion task dies (a runtime error; `task_status` is what
        taskStatus() then returns). The receiver fails its job (MOTION_FAILED, the arm
        stopped) and every later one; STATUS says in_error."""
        self.motion_task_error = task_status
        self._stop.set()

    # ----------------------------------------------------- receiver cycles
    def _tick_of(self, t_world_s: float) -> int:
        """The last receiver cycle at or before a world time (controller ticks)."""
        st = self.stream
        return math.floor((t_world_s + st.clock_offset_s) / st.cycle_s + 1e-9)

    def _tick_time(self, k: int) -> float:
        st = self.stream
        return k * st.cycle_s - st.clock_offset_s

    def _lapse_s(self, now: float) -> float | None:
        """The world time the watchdog lapses (0.5 s after the last valid frame, on the
        wall clock the client's heartbeats keep), while a motion runs; None otherwise
        or in modelled time (a move is one step there)."""
        scale = self.world.clock.time_scale
        if self._traj is None or scale == 0:
            return None
        wall_left = self._last_rx + WATCHDOG_S - time.monotonic()
        return now + wall_left / scale

    def _receiver_cycles(self) -> None:
        """The receiver task's cycles since the last emulated, up to now, in order
        (PROTOCOL.md, Time; the VAL3 receiver): the watchdog (a lapse freezes the
        trajectory at the first cycle after it), the setpoint sampled with its tick, the
        sync output's edge at the first cycle of each sync period."""
        st, now = self.stream, self.world.clock.now()
        k_now = self._tick_of(now)
        # modelled time jumps a whole move at once: its last cycle only (nobody waits
        # for the samples of a move that took no time; each costs the emulator 15 us)
        k0 = k_now - (SAMPLE_BACKLOG if self.world.clock.time_scale > 0 else 1) + 1
        if self._tick_done is not None:
            k0 = max(k0, self._tick_done + 1)
        lapse = self._lapse_s(now)
        sync_cycles = max(1, round(st.sync_period_s / st.cycle_s))
        for k in range(k0, k_now + 1):
            t = self._tick_time(k)
            tr = self._traj
            if tr is not None and tr.stopped_at is None and lapse is not None and t >= lapse:
                tr.stop_at(t)
                self.last_watchdog = (lapse, t)
                self.watchdog_stops += 1
                log.warning("motion port: no frame for %.2f s during a motion: stopped",
                            WATCHDOG_S)
            if tr is not None:
                q = tr.at(t)
                if self._traj_is_path:
                    self.path_reached = max(self.path_reached, tr.reached(t))
            else:
                q = self.world.arm.encoders_deg
            reading = self.conv.to_controller(q) + self.correction
            self._pending.append((k % TICK_WRAP, tuple(float(v) for v in reading)))
            idx = k // sync_cycles
            if self._sync_idx is None:
                self._sync_idx = idx
            elif idx != self._sync_idx:
                self._sync_idx = idx
                self.sync_count = (self.sync_count + 1) % 65536  # as the VAL3 packs it
                self.sync_tick = k % TICK_WRAP
                jitter = float(self._rng.uniform(-st.sync_jitter_s, st.sync_jitter_s))
                self.world.sync_wire.edge(t + st.sync_delay_s + jitter)
        self._tick_done = k_now if self._tick_done is None else max(self._tick_done, k_now)

    def _freeze(self) -> float | None:
        """Stop the trajectory at the receiver cycle in progress (the one that reads the
        STOP, sees the client gone or the hold); its world time, None if none runs."""
        self._receiver_cycles()
        tr = self._traj
        if tr is None or tr.stopped_at is not None or self._tick_done is None:
            return None
        t = self._tick_time(self._tick_done)
        tr.stop_at(t)
        return t

    def samples_frames(self) -> list[Frame]:
        """The USCALD_SAMPLES messages of this state cycle: every sample not yet sent, 8
        a message (one message, maybe empty, at least: progress and sync)."""
        pend = list(self._pending)
        self._pending.clear()
        chunks = [pend[i:i + SAMPLES_PER_MESSAGE]
                  for i in range(0, len(pend), SAMPLES_PER_MESSAGE)] or [[]]
        return [UscaldSamples(self._seq, round(self.stream.cycle_s * 1e6), self.path_id,
                              self.path_reached, self.sync_count, self.sync_tick,
                              tuple(c)).frame() for c in chunks]

    async def _state_client(self, reader: asyncio.StreamReader,
                            writer: asyncio.StreamWriter) -> None:
        if self._state_writer is not None:  # one client per port (spec: Transport)
            self.refused_clients += 1
            writer.close()
            return
        self._state_writer = writer
        self._track()
        self._receiver_cycles()
        self._pending.clear()  # a new client: from the newest samples on
        try:
            while not writer.is_closing():
                self._receiver_cycles()
                q = self.reported_deg()
                st = self.status()
                self._seq = self._seq + 1 if self._seq < SEQUENCE_MAX else 0
                out = (JointPosition(tuple(np.radians(q))).frame().encode()
                       + st.frame().encode()
                       + UscaldState(self._seq, tuple(float(v) for v in q), st)
                       .frame().encode())
                out += b"".join(f.encode() for f in self.samples_frames())
                jitter = self.stream.send_jitter_s
                if jitter > 0:  # the state task's schedule and the way out
                    await asyncio.sleep(float(self._rng.uniform(0.0, jitter)))
                writer.write(out)
                await writer.drain()
                await asyncio.sleep(STATE_PERIOD_S)
        except (ConnectionError, OSError, asyncio.CancelledError):
            pass
        finally:
            self._state_writer = None
            writer.close()

    # ----------------------------------------------------------- motion port
    async def _motion_client(self, reader: asyncio.StreamReader,
                             writer: asyncio.StreamWriter) -> None:
        if self._motion_writer is not None:  # one client per port (spec: Transport)
            self.refused_clients += 1
            writer.close()
            return
        self._motion_writer = writer
        self._track()
        decoder = FrameDecoder()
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
                # One request after the other, as the VAL3 receiver task: no task per
                # frame; only a motion runs on (in its own task, one at a time).
                for frame in frames:
                    await self._serve(frame, writer)
        except (ConnectionError, OSError, asyncio.CancelledError):
            pass
        finally:
            # No listening client, no motion (spec: Transport).
            t = self._freeze()
            if t is not None:
                self.last_stop = (self.world.clock.now(), t)
            await self._abort_motion()
            self._motion_writer = None
            writer.close()

    def _send(self, writer: asyncio.StreamWriter, reply: Reply | Frame) -> None:
        if not writer.is_closing():
            frame = reply.frame() if isinstance(reply, Reply) else reply
            with contextlib.suppress(ConnectionError, OSError):
                writer.write(frame.encode())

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
            self._send(writer, Frame(frame.msg_type, CommType.SERVICE_REPLY,
                                     ReplyCode.FAILURE, b""))
            return
        # the cycles before this frame first: a lapse of the watchdog before it stands
        self._receiver_cycles()
        self._last_rx = time.monotonic()  # the watchdog counts valid frames only
        mt = req.msg_type
        if mt in MOTIONS:
            if self._busy():
                self._send(writer, self._reply(req, Result.BUSY, ()))
                return
            if self.motion_task_error is not None:  # no task to run it
                self._send(writer, self._reply(req, Result.MOTION_FAILED, ()))
                return
            self._stop.clear()
            self._motion = asyncio.create_task(self._run_motion(req, writer))
            return
        if mt == MsgType.STOP:
            # Frozen at the cycle that reads it (within one cycle), the queued points of a
            # path cancelled; the motion's own reply (STOPPED) goes first, then STOP's.
            t = self._freeze()
            if t is not None:
                self.last_stop = (self.world.clock.now(), t)
            await self._abort_motion()
            self._send(writer, self._reply(req, Result.OK, ()))
            return
        handler = {
            MsgType.VERSION: self._version,
            MsgType.READ_JOINTS: self._read_joints,
            MsgType.GET_STATUS: self._get_status,
            MsgType.READ_CORRECTION: self._read_correction,
            MsgType.WRITE_CORRECTION: self._write_correction,
            MsgType.ROLLBACK_CORRECTION: self._rollback,
            MsgType.PERSIST_CORRECTION: self._persist,
            MsgType.SET_TOOL: self._set_tool,
            MsgType.HEARTBEAT: self._heartbeat,
        }[mt]
        result, fields = handler(req.fields)
        self._send(writer, self._reply(req, result, fields))
        with contextlib.suppress(ConnectionError, OSError):
            await writer.drain()

    def _reply(self, req: Request, result: Result, fields: Fields) -> Reply:
        if req.msg_type == MsgType.MOVE_PATH and len(fields) < 7:
            # (point, reading): the point a refusal names, or the last one reached
            fields = (int(fields[0]) if fields else -1, *self._reading_fields())
        elif not fields:
            fields = self._reading_fields() if _has_joints(req.msg_type) else _zeros(req.msg_type)
        return Reply(req.msg_type, req.request_id, result, fields)

    def _reading_fields(self) -> Fields:
        """A joint reply always carries the current corrected reading (also a refusal)."""
        return tuple(float(v) for v in self.reported_deg())

    async def _run_motion(self, req: Request, writer: asyncio.StreamWriter) -> None:
        fields: Fields = ()
        if req.msg_type == MsgType.MOVE_JOINTS:
            result = await self._move_joints(req.fields)
        elif req.msg_type == MsgType.MOVE_PATH:
            result, point = await self._move_path(req.request_id, req.fields)
            fields = (point,)
        else:
            result = await self._rotate_tool(req.fields)
        self._send(writer, self._reply(req, result, fields))
        with contextlib.suppress(ConnectionError, OSError):
            await writer.drain()

    def _busy(self) -> bool:
        """A motion accepted and not yet replied, or the arm not settled."""
        outstanding = self._motion is not None and not self._motion.done()
        return outstanding or self.world.arm.moving

    # ------------------------------------------------------------ handlers
    def _version(self, f: Fields) -> Outcome:
        return Result.OK, (*PROTOCOL_VERSION, BUILD, 6)

    def _read_joints(self, f: Fields) -> Outcome:
        return (Result.BUSY if self._busy() else Result.OK), ()

    def _heartbeat(self, f: Fields) -> Outcome:
        return Result.OK, ()

    def _ready(self) -> bool:
        """Drives on, no e-stop, remote automatic mode (workingMode() 4)."""
        a = self.world.arm
        return a.drives_powered and not a.e_stopped and a.mode_auto and not self.local_mode

    @staticmethod
    def _bad_speed(speed: float) -> bool:
        return not (0.0 < speed <= SPEED_CAP_PCT)  # NaN fails too

    async def _move_joints(self, f: Fields) -> Result:
        speed = float(f[0])
        target = np.array(f[1:7], dtype=float)
        if self._bad_speed(speed) or not np.all(np.isfinite(target)):
            return Result.BAD_REQUEST
        if not self._ready():
            return Result.NOT_READY
        return await self._move_to(target - self.correction, speed)

    async def _rotate_tool(self, f: Fields) -> Result:
        speed = float(f[0])
        turn = np.array(f[1:4], dtype=float)
        if self._bad_speed(speed) or not np.all(np.abs(turn) <= MAX_ROTATE_DEG):  # NaN too
            return Result.BAD_REQUEST
        r = np.radians(turn)
        if not self._ready():
            return Result.NOT_READY
        # FK and IK at the corrected reading (the arm's true angles once calibrated):
        # the tool turns about its real origin. VAL3: jointToPoint / pointToJoint, on the
        # controller's own kinematics; here the D-H model, in its angles.
        robot = self.world.robot
        q = np.radians(self.conv.to_model(self.reported_deg()))
        rel = np.eye(4)
        rel[:3, :3] = xyz_rotation(r)
        target = robot.flange(q) @ self.tool @ rel @ np.linalg.inv(self.tool)
        q_new, ok = robot.inverse(target, q)
        step = np.degrees(np.abs(q_new - q))
        if not ok or not np.all(step <= MAX_ROTATE_JOINT_STEP_DEG):
            return Result.NOT_REACHABLE
        return await self._move_to(self.conv.to_controller(np.degrees(q_new))
                                   - self.correction, speed)

    async def _move_to(self, enc_target: Array, speed: float) -> Result:
        """Move the encoders to `enc_target` (the controller's convention: target -
        correction), refused outside the controller's travel ranges (VAL3 isInRange)."""
        if not np.all((enc_target >= self.joint_min_deg) & (enc_target <= self.joint_max_deg)):
            return Result.OUT_OF_LIMITS
        return await self._execute(self.conv.to_model(enc_target), speed)

    async def _execute(self, enc_target: Array, speed: float) -> Result:
        """Drive the world's arm (model angles) to `enc_target` (model angles)."""
        arm, clock = self.world.arm, self.world.clock
        start = arm.encoders_deg.copy()
        # the controller's time for it (the physics profile's ControllerTiming): the
        # command's way in, the trajectory, settling and the reply's way out
        before, total, after = self.world.move_time_s(enc_target - start, speed)
        self.moves += 1
        traj = _Trajectory(start, [enc_target], np.array([0.0, 1.0]), clock.now() + before,
                           total, self.world.physics.timing.ramp_s, single=True)
        return await self._drive(traj, before, after, path=False)

    def _path_trajectory(self, start: Array, points: list[Array],
                         speed: float) -> tuple[_Trajectory, float, float]:
        """A blended path: each segment at the slowest joint's cruise speed (speed % of
        its nominal), never stopping at a point; one ramp up, one down (the physics'
        ramp_s). (before, after): the command's way in, the way out and settling."""
        v = np.array(self.world.robot.speed_max_deg_s) * speed / 100.0
        nodes = [start, *points]
        seg = [float(np.max(np.abs(b - a) / v)) for a, b in itertools.pairwise(nodes)]
        knots = np.concatenate([[0.0], np.cumsum(seg)])
        c, ramp = float(knots[-1]), self.world.physics.timing.ramp_s
        total = c + ramp if c >= ramp else 2.0 * math.sqrt(c * ramp)
        before, after = self.world.physics.timing.overhead_s(points[-1] - points[-2]
                                                             if len(points) > 1
                                                             else points[-1] - start,
                                                             self.world.timing_rng)
        traj = _Trajectory(start, points, knots, self.world.clock.now() + before, total,
                           ramp, single=False)
        return traj, before, after

    async def _move_path(self, request_id: int, f: Fields) -> tuple[Result, int]:
        """MOVE_PATH's rows of the behaviour table, in their order; (result, point)."""
        speed, blend, n = float(f[0]), float(f[1]), int(f[2])
        pts = np.array(f[3:], dtype=float).reshape(PATH_MAX_POINTS, 6)
        if self._bad_speed(speed) or not (0.0 <= blend <= MAX_BLEND_MM) or not (
                1 <= n <= PATH_MAX_POINTS):  # NaN fails too
            return Result.BAD_REQUEST, -1
        for i in range(n):
            if not np.all(np.isfinite(pts[i])):
                return Result.BAD_REQUEST, i
        if not self._ready():
            return Result.NOT_READY, -1
        # every point checked before the first one moves: refused whole, naming it
        enc = pts[:n] - self.correction
        for i in range(n):
            if not np.all((enc[i] >= self.joint_min_deg) & (enc[i] <= self.joint_max_deg)):
                return Result.OUT_OF_LIMITS, i
        start = self.world.arm.encoders_deg.copy()
        traj, before, after = self._path_trajectory(
            start, [self.conv.to_model(q) for q in enc], speed)
        self.path_id, self.path_reached = request_id, -1
        self.moves += 1
        self.path_moves += 1
        result = await self._drive(traj, before, after, path=True)
        return result, self.path_reached

    async def _drive(self, traj: _Trajectory, before: float, after: float,
                     path: bool) -> Result:
        """Run a trajectory on the world's arm, as the motion task with the receiver:
        stopped (frozen at a receiver cycle) by STOP, a lost client or the watchdog;
        failed when held or when the motion task dies."""
        arm, clock = self.world.arm, self.world.clock
        arm.moving = True
        self._traj, self._traj_is_path = traj, path
        try:
            if clock.time_scale == 0:
                # modelled time: the move is one step, no wall time passes, so neither
                # STOP nor the watchdog can land inside it
                await clock.sleep(before + traj.total_s + after)
                self.modelled_motion_s += before + traj.total_s + after
                arm.encoders_deg = traj.nodes[-1].copy()
                if path:
                    self.path_reached = len(traj.nodes) - 2
                return Result.OK
            await clock.sleep(before)
            while True:
                self._receiver_cycles()
                t = clock.now()
                arm.encoders_deg = traj.at(t)
                if self.motion_task_error is not None:  # the receiver's resetMotion
                    self._freeze()
                    arm.encoders_deg = traj.at(t)
                    return Result.MOTION_FAILED
                if traj.stopped_at is not None or self._stop.is_set():
                    self._freeze()  # STOP, the client gone, or the watchdog
                    arm.encoders_deg = traj.at(t)
                    return Result.STOPPED
                if not self._ready():
                    # the move is held: cancelled (resetMotion), it never resumes
                    self._freeze()
                    arm.encoders_deg = traj.at(t)
                    return Result.MOTION_FAILED
                if t >= traj.end_s:
                    break
                await clock.sleep(MOTION_STEP_S)
            if path:
                self.path_reached = len(traj.nodes) - 2
            await clock.sleep(after)
            self.modelled_motion_s += before + traj.total_s + after
            # held while it settled: failed too (the application's test after its loop)
            return Result.OK if self._ready() else Result.MOTION_FAILED
        finally:
            self._receiver_cycles()  # the cycles up to its end see the trajectory
            arm.moving = False
            self._traj = None

    @property
    def trajectory(self) -> _Trajectory | None:
        """The motion in progress: its `at(t)` (the world's time) is the commanded
        encoders (model angles) that a sample of that time holds; it stays valid after
        the motion ends (frozen where it stopped)."""
        return self._traj

    def controller_time_s(self, t_world_s: float) -> float:
        """The controller's clock (s) at a world time: a tick's time is k x cycle_s."""
        return t_world_s + self.stream.clock_offset_s

    async def _abort_motion(self) -> None:
        self._stop.set()
        if self._motion is not None and not self._motion.done():
            with contextlib.suppress(asyncio.CancelledError):
                await self._motion

    def _get_status(self, f: Fields) -> Outcome:
        return Result.OK, self.status().values()

    # ------------------------------------------------------------ correction
    def _correction_fields(self) -> Fields:
        c = tuple(float(v) for v in self.correction)
        return (self.version, checksum(c), self.persisted_version, *c)

    def _read_correction(self, f: Fields) -> Outcome:
        return Result.OK, self._correction_fields()

    def _new_version(self, values: Array) -> None:
        self.correction = np.array(values, dtype=float)
        self.version += 1
        self.history[self.version] = self.correction.copy()
        # the VAL3 ring keeps the last HISTORY_DEPTH versions; version 0 is always zeros
        self.history.pop(self.version - HISTORY_DEPTH, None)
        self.history[0] = np.zeros(6)

    def _write_correction(self, f: Fields) -> Outcome:
        expected, crc = int(f[0]), int(f[1])
        values = tuple(float(v) for v in f[2:8])
        if self._busy():
            return Result.BUSY, self._correction_fields()
        if expected != self.version:
            return Result.VERSION_MISMATCH, self._correction_fields()
        if crc != checksum(values):
            return Result.CHECKSUM_MISMATCH, self._correction_fields()
        if not all(abs(v) <= MAX_CORRECTION_DEG for v in values):  # NaN fails too
            return Result.OUT_OF_LIMITS, self._correction_fields()
        self._new_version(np.array(values))
        return Result.OK, self._correction_fields()

    def _rollback(self, f: Fields) -> Outcome:
        expected, to_version = int(f[0]), int(f[1])
        if self._busy():
            return Result.BUSY, self._correction_fields()
        if expected != self.version:
            return Result.VERSION_MISMATCH, self._correction_fields()
        target = self.version - 1 if to_version == -1 else to_version
        if not (0 <= target < self.version) or target not in self.history:
            return Result.NOTHING_TO_ROLL_BACK, self._correction_fields()
        self._new_version(self.history[target])
        return Result.OK, self._correction_fields()

    def _persist(self, f: Fields) -> Outcome:
        # the flash write runs as a job of the motion task: refused while busy, failed
        # when that task is dead
        if self._busy():
            return Result.BUSY, self._correction_fields()
        if int(f[0]) != self.version:
            return Result.VERSION_MISMATCH, self._correction_fields()
        if self.motion_task_error is not None:
            return Result.MOTION_FAILED, self._correction_fields()
        previous = self.persisted_version
        self.persisted_version = self.version
        try:
            if self.disk_full:
                raise OSError("disk full (fault knob)")
            if self.data_file is not None:
                self._save(self.data_file)
        except OSError as exc:
            log.warning("PERSIST_CORRECTION: saving failed: %s", exc)
            self.persisted_version = previous
            return Result.MOTION_FAILED, self._correction_fields()
        return Result.OK, self._correction_fields()

    @staticmethod
    def backup_file(path: Path) -> Path:
        """The backup of the persisted correction (the application's usData/usCorrBak)."""
        return path.with_name(path.name + ".bak")

    def _save(self, path: Path) -> None:
        """The persisted correction as the application's corrSave writes it (the
        controller's convention): values, version, their checksum and the history, to
        the backup first, then to the primary, so that a write torn by a power cut
        leaves one whole file (`_load` takes the other)."""
        c = [float(v) for v in self.correction]
        data = json.dumps({"correction": c, "version": self.version, "crc": checksum(tuple(c)),
                           "history": {str(k): [float(x) for x in v]
                                       for k, v in self.history.items()}})
        for target in (self.backup_file(path), path):
            with open(target, "w") as out:  # not atomic, as libSave: torn by a crash
                out.write(data)
                out.flush()
                os.fsync(out.fileno())

    def _load(self, path: Path) -> None:
        """The primary file, or the backup when the primary is missing or torn (it does
        not parse, or its checksum does not match its values), as corrLoad. Neither
        whole: a clear error, never a silent zero correction."""
        for source in (path, self.backup_file(path)):
            try:
                data = json.loads(source.read_text())
                c = tuple(float(v) for v in data["correction"])
                # (a file saved before the checksum was kept has none: taken as it is)
                if len(c) != 6 or int(data.get("crc", checksum(c))) != checksum(c):
                    raise ValueError("checksum does not match the values")
                history = {int(k): np.array(v, dtype=float)
                           for k, v in data["history"].items()}
            except (OSError, ValueError, KeyError, TypeError) as exc:
                log.warning("persisted correction %s unusable: %s", source, exc)
                continue
            self.correction = np.array(c)
            self.version = self.persisted_version = int(data["version"])
            self.history = history
            return
        raise ValueError(f"no whole persisted correction in {path} or "
                         f"{self.backup_file(path)}: the application would not start")

    def _set_tool(self, f: Fields) -> Outcome:
        v = np.array(f[:6], dtype=float)
        if self._busy():
            return Result.BUSY, ()
        # a tool, not a typo in m or rad: offsets within 1 m, angles within 180 deg
        if not (np.all(np.abs(v[:3]) <= MAX_TOOL_OFFSET_MM)
                and np.all(np.abs(v[3:]) <= MAX_TOOL_ANGLE_DEG)):  # NaN fails too
            return Result.BAD_REQUEST, ()
        r = np.radians(v[3:])
        T = np.eye(4)
        T[:3, :3] = xyz_rotation(r)
        T[:3, 3] = v[:3]
        self.tool = T
        return Result.OK, ()


def _has_joints(mt: MsgType) -> bool:
    return mt in (MsgType.READ_JOINTS, MsgType.MOVE_JOINTS, MsgType.ROTATE_TOOL,
                  MsgType.MOVE_PATH)


def _zeros(mt: MsgType) -> Fields:
    """All-zero fields for a reply that carries nothing (STOP, SET_TOOL, HEARTBEAT)."""
    st: struct.Struct = LAYOUTS[mt][1]
    return tuple(st.unpack(bytes(st.size))[2:])



