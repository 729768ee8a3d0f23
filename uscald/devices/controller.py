"""Typed async client of the Staubli controller (drivers/staubli_val3/PROTOCOL.md).

One place decides every timeout: `_timeout_for` (a move's from its distance and speed).
Requests carry ids and are matched to their replies, so a STOP can go out while a move
is waiting. Every uscald body and the USCALD_STATE topic carry a CRC: a corrupted reply
drops the link (its request fails with RobotConnectionError), a corrupted state message
is counted and ignored; no corrupted value is ever used. While a motion is under way the
client sends a HEARTBEAT every `heartbeat_s` (the controller stops the arm when they
lapse), and a state stream quiet for longer than `stale_after_s`, or a motion link
silent for `motion_silent_s`, stops the arm and fails the move. Being connected means
both links up: a lost link (motion or state) fails whatever is pending with
RobotConnectionError and the next call reconnects both with capped back-off. A
correction request whose link fails is decided by reconnecting and reading back.
Every motion is checked here against the joint ranges and the speed cap before
anything is sent, and every correction against the controller's limit; a path
(`move_path`, protocol 2.1) point by point, refused whole naming the point.

Protocol 2.1's USCALD_SAMPLES fills `samples` (uscald.timebase.JointSamples: the
setpoint of every receiver cycle on the controller's clock, model angles, emptied on
every new link), feeds the sync edges to `sync_listener` (uscald.timebase.ClockSync)
and says a path's progress (`path_progress`).

The wire carries the controller's angles (its own zero and direction of turn, what
`herej()` and the pendant read); this client converts at its boundary with the robot
config's `JointConvention`, so its callers see model angles only: joints read, targets
sent, the state stream and the correction values (`Correction.values_deg`; the
controller's own numbers are `Correction.controller_deg`).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from uscald.devices.retry import LinkLatency, RetryCounters, RetryPolicy, retried
from uscald.errors import (
    CorrectionNotAppliedError,
    CorrectionVerifyError,
    MotionLimitError,
    RobotConnectionError,
    RobotError,
    RobotProtocolError,
    RobotRejectedError,
    RobotStateStaleError,
    RobotTimeoutError,
)
from uscald.kinematics import CONTROLLER_CORRECTION_LIMIT_DEG, Array, RobotModel
from uscald.motion_time import SETTLE_S, move_duration_s
from uscald.protocols.simple_message import (
    PATH_MAX_POINTS,
    PROTOCOL_VERSION,
    CommType,
    CrcError,
    DecodeError,
    Frame,
    FrameDecoder,
    FramingError,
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
from uscald.timebase import JointSamples
from uscald.transport.tcp import Backoff, open_stream

log = logging.getLogger("uscald.devices.controller")

CLIENT_PROTOCOL = PROTOCOL_VERSION
PATH_MINOR = 1  # MOVE_PATH and USCALD_SAMPLES: protocol 2.1
MAX_BLEND_MM = 100.0  # the controller's bound of MOVE_PATH's blend (PROTOCOL.md)


@dataclass(frozen=True)
class PathResult:
    """A path's end: `reached` the index of the last point reached, `joints_deg` the
    settled reading (model angles)."""

    reached: int
    joints_deg: Array


@dataclass(frozen=True)
class ControllerSettings:
    host: str = "127.0.0.1"
    motion_port: int = 11000
    state_port: int = 11002
    connect_timeout_s: float = 2.0
    reconnect_window_s: float = 5.0
    request_timeout_s: float = 1.0
    move_margin_s: float = 2.0
    stale_after_s: float = 0.25
    speed_cap_pct: float = 25.0
    # HEARTBEAT period during a motion; the controller's watchdog (PROTOCOL.md, 0.5 s)
    # stops the arm when they lapse
    heartbeat_s: float = 0.1
    # a motion link with no frame for this long during a motion stops the arm
    motion_silent_s: float = 0.6
    backoff: Backoff = field(default_factory=Backoff)
    # the queries sent again when late (uscald.devices.retry); request_timeout_s: the floor
    retry: RetryPolicy = field(default_factory=RetryPolicy)


@dataclass(frozen=True)
class Correction:
    """The controller's joint correction. `values_deg` in the model's convention (true
    angle = encoder + value, as the identified offsets), `controller_deg` as the
    controller holds it (its convention: the numbers the checksum covers and the
    controller's zero adjustment takes)."""

    version: int
    checksum: int
    persisted_version: int
    values_deg: tuple[float, ...]
    controller_deg: tuple[float, ...]


def zero_adjustment_lines(c: Correction) -> list[str]:
    """For the service engineer: what the controller's own zero adjustment must take for
    the correction to live in the arm's calibration instead of the VAL3 application."""
    lines = [f"joint correction version {c.version} (persisted: version {c.persisted_version}),"
             f" checksum {c.checksum & 0xFFFFFFFF:08x}, in the controller's convention"]
    for j, v in enumerate(c.controller_deg):
        lines.append(f"  J{j + 1}: reading must change by {v:+.5f} deg "
                     "(enter in the controller's zero adjustment of this joint)")
    lines.append("after entering them, write a zero correction so that it is not applied twice")
    return lines


@dataclass(frozen=True)
class CorrectionWrite:
    previous: Correction
    written: Correction


@dataclass
class LinkCounters:
    connects: int = 0
    lost: int = 0
    garbage: int = 0
    stale_stops: int = 0
    silent_stops: int = 0
    state_lost: int = 0
    heartbeats: int = 0


class StaubliController:
    def __init__(self, robot: RobotModel, settings: ControllerSettings | None = None) -> None:
        self.robot = robot
        self.conv = robot.convention  # controller angles on the wire, model angles here
        self.settings = settings or ControllerSettings()
        self.counters = LinkCounters()
        self.joints_deg: Array | None = None
        self.status: RobotStatus | None = None
        self._state_at = 0.0
        # the connecting link's first state message (_connect_once), or its loss
        self._first_state: asyncio.Future[None] | None = None
        self._motion_rx_at = 0.0
        self._ids = itertools.count(1)
        self._pending: dict[int, tuple[MsgType, asyncio.Future[Reply]]] = {}
        self._writer: asyncio.StreamWriter | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._state_writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()
        self._connecting = asyncio.Lock()  # _ensure's: one reconnect at a time
        # correction values per version as read or written here (version 0: factory)
        self._known: dict[int, tuple[float, ...]] = {0: (0.0,) * 6}
        self.latency = LinkLatency()
        self.retries = RetryCounters()
        self.protocol: tuple[int, int] = (0, 0)  # the controller's, from VERSION
        self.samples = JointSamples()
        # (request id of the last path accepted, index of the last point it reached)
        self.path_progress: tuple[int, int] = (0, -1)
        # (edges raised, the controller time of the last one in s, arrival on
        # time.monotonic): called on every new edge (uscald.timebase.ClockSync)
        self.sync_listener: Callable[[int, float, float], None] | None = None
        self._sync_count: int | None = None

    @property
    def where(self) -> str:
        s = self.settings
        return f"controller {s.host}:{s.motion_port}"

    # ------------------------------------------------------------ link
    @property
    def connected(self) -> bool:
        """Both links up: the state link is part of being connected (staleness, joints)."""
        return all(w is not None and not w.is_closing()
                   for w in (self._writer, self._state_writer))

    async def connect(self) -> None:
        """Open both links and agree on the protocol, retrying (capped back-off) within
        `reconnect_window_s`: a controller that still serves the previous, just closed,
        connection refuses the new one for a moment (one client per port)."""
        s = self.settings
        loop = asyncio.get_running_loop()
        deadline = loop.time() + s.reconnect_window_s
        delays = iter(s.backoff.delays())
        while True:
            try:
                await self._connect_once()
                return
            except RobotProtocolError:
                raise
            except RobotError as exc:
                await self.close()
                delay = next(delays, s.backoff.max_s)
                if loop.time() + delay > deadline:
                    raise RobotConnectionError(f"{self.where}: cannot connect: {exc}") from None
                await asyncio.sleep(delay)

    async def _connect_once(self) -> None:
        s = self.settings
        try:
            r, w = await open_stream(s.host, s.motion_port, s.connect_timeout_s)
        except (ConnectionError, TimeoutError) as exc:
            raise RobotConnectionError(f"{self.where}: cannot connect: {exc}") from None
        try:
            sr, sw = await open_stream(s.host, s.state_port, s.connect_timeout_s)
        except (ConnectionError, TimeoutError) as exc:
            w.close()
            raise RobotConnectionError(
                f"controller {s.host}:{s.state_port} (state port): cannot connect: {exc}"
            ) from None
        self._writer, self._state_writer = w, sw
        # a controller restarted starts its clock at 0: no sample of the link before
        self.samples.reset()
        self._sync_count = None
        first_state = self._first_state = asyncio.get_running_loop().create_future()
        self._tasks = [asyncio.create_task(self._read_motion(r, w)),
                       asyncio.create_task(self._read_state(sr, sw))]
        major, minor, build, n = (await self._request(MsgType.VERSION, CLIENT_PROTOCOL)).fields
        if major != CLIENT_PROTOCOL[0] or n != 6:
            await self.close()
            raise RobotProtocolError(
                f"{self.where}: VERSION reply: protocol {major}.{minor} with {n} joints; "
                f"this daemon speaks {CLIENT_PROTOCOL[0]}.x with 6")
        self.protocol = (int(major), int(minor))
        # Connected once the state link has proved accepted too, by its first message: a
        # controller still serving the previous state client closes the new one at once
        # (one client per port), after the VERSION's reply may have come; taken for
        # connected, the next request's reconnect failed the others' requests on a good
        # motion link (issue 20's soak).
        try:
            await asyncio.wait_for(asyncio.shield(first_state), s.connect_timeout_s)
        except TimeoutError:
            raise RobotConnectionError(
                f"controller {s.host}:{s.state_port} (state port): no state within "
                f"{s.connect_timeout_s:g} s of connecting") from None
        self.counters.connects += 1
        log.info("%s: connected, protocol %s.%s build %s", self.where, major, minor, build)

    async def close(self) -> None:
        if self._first_state is not None and not self._first_state.done():
            self._first_state.cancel()  # (a connect given up: nobody waits for it)
        for t in self._tasks:
            t.cancel()
        for w in (self._writer, self._state_writer):
            if w is not None:
                w.close()
        self._writer = self._state_writer = None
        self._fail_pending(RobotConnectionError(f"{self.where}: link closed"))
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks = []

    async def _ensure(self) -> None:
        """Connected, or connect: one caller at a time. Callers at once after a link is
        lost (a run's request and the daemon's link check) share one reconnect: each
        connecting on its own closed the others' new links on its way, and the controller
        (one client per port) refused them in turn, for seconds (issue 20's soak)."""
        if self.connected and not self._connecting.locked():  # (links up mid-handshake:
            return  # not connected until the VERSION is agreed)
        async with self._connecting:
            if not self.connected:  # (another caller may have connected meanwhile)
                await self.close()
                await self.connect()

    def _fail_pending(self, exc: Exception) -> None:
        for _, fut in self._pending.values():
            if not fut.done():
                fut.set_exception(exc)
        self._pending.clear()

    def _lost(self, writer: asyncio.StreamWriter, why: str) -> None:
        if self._writer is writer:
            self.counters.lost += 1
            log.warning("%s: link lost: %s", self.where, why)
            writer.close()
            self._writer = None
            self._fail_pending(RobotConnectionError(f"{self.where}: link lost: {why}"))

    def _state_lost(self, writer: asyncio.StreamWriter, why: str) -> None:
        if self._state_writer is writer:
            self.counters.state_lost += 1
            log.warning("%s: state link lost: %s", self.where, why)
            writer.close()
            self._state_writer = None
            f = self._first_state
            if f is not None and not f.done():
                f.set_exception(RobotConnectionError(
                    f"controller {self.settings.host}:{self.settings.state_port} (state "
                    f"port): state link lost: {why}"))

    async def _read_motion(self, reader: asyncio.StreamReader,
                           writer: asyncio.StreamWriter) -> None:
        decoder = FrameDecoder()
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    self._lost(writer, "closed by the controller")
                    return
                self._motion_rx_at = time.monotonic()
                for frame in decoder.feed(data):
                    self._dispatch(frame)
        except (FramingError, DecodeError) as exc:
            # A reply that fails its CRC or its layout cannot be matched to its request
            # with confidence: drop the link, so that its request fails now, typed.
            self.counters.garbage += 1
            self._lost(writer, f"garbage on the motion port: {exc}")
        except (ConnectionError, OSError) as exc:
            self._lost(writer, str(exc))

    def _dispatch(self, frame: Frame) -> None:
        if frame.comm_type != CommType.SERVICE_REPLY:
            raise DecodeError(f"comm_type {frame.comm_type} on the motion port")
        if frame.reply_code == ReplyCode.FAILURE:
            if frame.body:
                raise CrcError(f"FAILURE reply to msg_type {frame.msg_type} with a body")
            # Not understood: fail the oldest request of that type (spec: FAILURE).
            for rid, (mt, fut) in sorted(self._pending.items()):
                if mt == frame.msg_type:
                    del self._pending[rid]
                    fut.set_exception(RobotRejectedError(
                        f"{self.where}: {mt.name} not understood by the controller",
                        Result.UNKNOWN_REQUEST))
                    return
            return
        reply = Reply.parse(frame)
        if reply.msg_type == MsgType.HEARTBEAT:
            return
        entry = self._pending.pop(reply.request_id, None)
        if entry is None or entry[0] != reply.msg_type:
            log.warning("%s: reply to no pending request (%s #%d) ignored", self.where,
                        reply.msg_type.name, reply.request_id)
            return
        if not entry[1].done():
            entry[1].set_result(reply)

    async def _read_state(self, reader: asyncio.StreamReader,
                          writer: asyncio.StreamWriter) -> None:
        decoder = FrameDecoder()
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    self._state_lost(writer, "closed by the controller")
                    return
                for frame in decoder.feed(data):
                    try:
                        if frame.msg_type == MsgType.USCALD_STATE:
                            self._accept_state(UscaldState.parse(frame))
                        elif frame.msg_type == MsgType.USCALD_SAMPLES:
                            self._accept_samples(UscaldSamples.parse(frame))
                        # (the standard topics carry no CRC: not used here)
                    except DecodeError as exc:
                        self.counters.garbage += 1
                        log.warning("%s: bad state message ignored: %s", self.where, exc)
        except FramingError as exc:
            self.counters.garbage += 1
            self._state_lost(writer, f"garbage on the state port: {exc}")
        except (ConnectionError, OSError) as exc:
            self._state_lost(writer, str(exc))

    def _accept_state(self, st: UscaldState) -> None:
        self.joints_deg = self.conv.to_model(np.array(st.joints_deg, dtype=float))
        self.status = st.status
        self._state_at = time.monotonic()
        f = self._first_state
        if f is not None and not f.done():
            f.set_result(None)

    def _accept_samples(self, m: UscaldSamples) -> None:
        for tick, q in m.samples:
            self.samples.add(tick, self.conv.to_model(np.array(q, dtype=float)), m.cycle_us)
        self.path_progress = (m.path_id, m.path_reached)
        if m.sync_count != self._sync_count:
            first = self._sync_count is None
            self._sync_count = m.sync_count
            # not the edge a new link finds raised: it may be a period old, and the
            # first pairing goes by arrival (uscald.timebase.ClockSync)
            if self.sync_listener is not None and self.samples.cycle_s > 0 and not first:
                t = self.samples.unwrap(m.sync_tick) * self.samples.cycle_s
                self.sync_listener(m.sync_count, t, time.monotonic())

    @property
    def state_age_s(self) -> float:
        return time.monotonic() - self._state_at if self._state_at else math.inf

    # --------------------------------------------------------- requests
    async def _request(self, mt: MsgType, fields: tuple[float | int, ...] = (),
                       timeout_s: float | None = None) -> Reply:
        writer = self._writer
        if writer is None or writer.is_closing():
            raise RobotConnectionError(f"{self.where}: not connected")
        rid = next(self._ids)
        fut: asyncio.Future[Reply] = asyncio.get_running_loop().create_future()
        self._pending[rid] = (mt, fut)
        try:
            writer.write(Request(mt, rid, fields).frame().encode())
            await writer.drain()
        except (ConnectionError, OSError) as exc:
            self._lost(writer, str(exc))
        t = timeout_s if timeout_s is not None else self.settings.request_timeout_s
        try:
            return await asyncio.wait_for(fut, t)
        except TimeoutError:
            raise RobotTimeoutError(
                f"{self.where}: no reply to {mt.name} within {t:.2f} s") from None
        finally:
            self._pending.pop(rid, None)

    def _heartbeat(self) -> None:
        """Keep the controller's watchdog fed; the reply only proves the link alive."""
        w = self._writer
        if w is not None and not w.is_closing():
            self.counters.heartbeats += 1
            w.write(Request(MsgType.HEARTBEAT, next(self._ids)).frame().encode())

    async def _call(self, mt: MsgType, fields: tuple[float | int, ...] = (),
                    timeout_s: float | None = None, ok: tuple[Result, ...] = (Result.OK,)) -> Reply:
        await self._ensure()
        reply = await self._request(mt, fields, timeout_s)
        if reply.result not in ok:
            raise RobotRejectedError(f"{self.where}: {mt.name} refused: {reply.result.name}",
                                     int(reply.result))
        return reply

    async def _query(self, mt: MsgType) -> Reply:
        """A request that changes nothing (a status, a correction read): sent again
        when its reply is late (its request id tells a late reply from the next)."""
        return await retried(mt.name, lambda t: self._call(mt, (), t), where=self.where,
                             floor_s=self.settings.request_timeout_s,
                             policy=self.settings.retry, latency=self.latency,
                             counters=self.retries, transient=(RobotTimeoutError,))

    def _timeout_for(self, target_deg: Array, speed_pct: float) -> float:
        here = self.joints_deg if self.joints_deg is not None else target_deg
        t = move_duration_s(np.asarray(target_deg) - here,
                            np.array(self.robot.speed_max_deg_s), speed_pct)
        return t + SETTLE_S + self.settings.move_margin_s

    def _check_speed(self, speed_pct: float) -> None:
        cap = self.settings.speed_cap_pct
        if not (0.0 < speed_pct <= cap):  # NaN fails too
            raise MotionLimitError(f"speed {speed_pct} % refused: allowed 0 < speed <= {cap} %")

    def check_motion(self, target_deg: Array, speed_pct: float) -> None:
        """Refuse, before anything is sent, a target outside the ranges or a speed above the cap."""
        q = np.asarray(target_deg, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise MotionLimitError(f"joint target {q.tolist()}: needs six finite values (deg)")
        bad = self.robot.limit_violations(q)
        if bad:
            ctl = ", ".join(f"{v:.4f}" for v in self.conv.to_controller(q))
            raise MotionLimitError(f"joint target refused (model angles): {'; '.join(bad)} "
                                   f"(as the controller reads it: [{ctl}] deg)")
        self._check_speed(speed_pct)

    def check_path(self, points_deg: Array, speed_pct: float, blend_mm: float) -> Array:
        """The whole path checked before anything is sent: 1..8 points of six finite
        values (model angles), each within the travel ranges, the speed within the cap,
        the blend within the controller's bound. Refused whole (MotionLimitError),
        naming the first point refused, its joint and the range."""
        q = np.asarray(points_deg, dtype=float)
        if q.ndim != 2 or q.shape[1] != 6 or not 1 <= len(q) <= PATH_MAX_POINTS:
            raise MotionLimitError(f"path of shape {list(q.shape)}: needs 1..{PATH_MAX_POINTS} "
                                   "points of six joints (deg)")
        self._check_speed(speed_pct)
        if not (0.0 <= blend_mm <= MAX_BLEND_MM):  # NaN fails too
            raise MotionLimitError(f"path blend {blend_mm} mm refused: allowed 0 <= blend "
                                   f"<= {MAX_BLEND_MM:g} mm")
        for i, row in enumerate(q):
            bad = self.robot.limit_violations(row)
            if bad:
                ctl = ", ".join(f"{v:.4f}" for v in self.conv.to_controller(row))
                raise MotionLimitError(
                    f"path refused whole, nothing moved: point {i} of {len(q)}: "
                    f"{'; '.join(bad)} (model angles; as the controller reads it: [{ctl}] deg)")
        return q

    async def move_path(self, points_deg: Array, speed_pct: float,
                        blend_mm: float = 10.0) -> PathResult:
        """A blended joint path through `points_deg` (model angles, 1..8 points), one
        speed, the controller not stopping at the points but the last (MOVE_PATH,
        protocol 2.1). Every point is checked first (`check_path`); the controller
        checks them all again before the first moves. Its progress is `path_progress`;
        a STOP, a stale state stream, a silent link or a cancelled call stop it, as for
        a move. Returns the last point reached and the settled reading."""
        q = self.check_path(points_deg, speed_pct, blend_mm)
        await self._ensure()
        if self.protocol < (CLIENT_PROTOCOL[0], PATH_MINOR):
            raise RobotProtocolError(
                f"{self.where}: the controller speaks protocol {self.protocol[0]}."
                f"{self.protocol[1]}: MOVE_PATH needs {CLIENT_PROTOCOL[0]}.{PATH_MINOR} "
                "(install the VAL3 application of this release)")
        wire = [float(v) for row in q for v in self.conv.to_controller(row)]
        wire += [0.0] * (6 * PATH_MAX_POINTS - len(wire))
        here = self.joints_deg if self.joints_deg is not None else q[0]
        vmax = np.array(self.robot.speed_max_deg_s)
        timeout = sum(move_duration_s(b - a, vmax, speed_pct)
                      for a, b in zip([here, *q[:-1]], q, strict=True))
        reply = await self._motion(MsgType.MOVE_PATH,
                                   (float(speed_pct), float(blend_mm), len(q), *wire),
                                   timeout + SETTLE_S + self.settings.move_margin_s)
        return PathResult(int(reply.fields[0]),
                          self.conv.to_model(np.array(reply.fields[1:7], dtype=float)))

    async def version(self) -> tuple[int, int, int, int]:
        f = (await self._call(MsgType.VERSION, CLIENT_PROTOCOL)).fields
        return int(f[0]), int(f[1]), int(f[2]), int(f[3])

    async def read_joints(self) -> Array:
        """The corrected reading, in model angles."""
        return self.conv.to_model(np.array((await self._call(MsgType.READ_JOINTS)).fields,
                                           dtype=float))

    async def move_joints(self, target_deg: Array, speed_pct: float) -> Array:
        """Joint move to a target in model angles; returns the settled reading (model).
        Stops the arm if the state stream goes stale, the motion link falls silent or the
        call is cancelled."""
        self.check_motion(target_deg, speed_pct)
        q = np.array(target_deg, dtype=float)
        wire = tuple(float(v) for v in self.conv.to_controller(q))
        reply = await self._motion(MsgType.MOVE_JOINTS, (float(speed_pct), *wire),
                                   self._timeout_for(q, speed_pct))
        return self.conv.to_model(np.array(reply.fields, dtype=float))

    async def rotate_tool(self, rx_deg: float, ry_deg: float, rz_deg: float,
                          speed_pct: float) -> Array:
        """Relative rotation of the tool frame about its origin (echo search)."""
        self._check_speed(speed_pct)
        r = (float(rx_deg), float(ry_deg), float(rz_deg))
        if not all(math.isfinite(v) for v in r):
            raise MotionLimitError(f"tool rotation {list(r)} deg refused: not finite")
        if max(abs(v) for v in r) > 10.0:
            raise MotionLimitError(f"tool rotation {list(r)} deg refused: more than 10 deg "
                                   "per step")
        timeout = self.settings.move_margin_s + 2.0
        reply = await self._motion(MsgType.ROTATE_TOOL, (float(speed_pct), *r), timeout)
        return self.conv.to_model(np.array(reply.fields, dtype=float))

    async def _motion(self, mt: MsgType, fields: tuple[float | int, ...],
                      timeout_s: float) -> Reply:
        s = self.settings
        await self._ensure()
        started = time.monotonic()
        task = asyncio.ensure_future(self._request(mt, fields, timeout_s))
        try:
            while not task.done():
                await asyncio.wait({task}, timeout=min(s.heartbeat_s, s.stale_after_s / 2))
                if task.done():
                    break
                self._heartbeat()
                age = self.state_age_s
                if age > s.stale_after_s:
                    self.counters.stale_stops += 1
                    await self._stop_quietly()  # a state may arrive meanwhile: said as it was
                    task.cancel()
                    raise RobotStateStaleError(
                        f"{self.where}: state stream silent for {age:.2f} s "
                        f"during {mt.name}: motion stopped")
                silent = time.monotonic() - max(started, self._motion_rx_at)
                if silent > s.motion_silent_s:
                    self.counters.silent_stops += 1
                    task.cancel()
                    await self._stop_quietly()
                    raise RobotTimeoutError(
                        f"{self.where}: motion link silent for {silent:.2f} s during "
                        f"{mt.name}: motion stopped")
            reply = task.result()
        except asyncio.CancelledError:
            await self._stop_quietly()
            raise
        except RobotTimeoutError:
            await self._stop_quietly()
            raise
        if reply.result != Result.OK:
            more = ""
            if mt == MsgType.MOVE_PATH:
                point = int(reply.fields[0])
                more = (f" at point {point}" if reply.result in (Result.OUT_OF_LIMITS,
                                                                  Result.BAD_REQUEST)
                        else f", last point reached {point}")
            raise RobotRejectedError(
                f"{self.where}: {mt.name} ended: {reply.result.name}{more}", int(reply.result))
        return reply

    async def _stop_quietly(self) -> None:
        with contextlib.suppress(RobotError):
            await self._request(MsgType.STOP)

    async def stop(self) -> None:
        await self._call(MsgType.STOP)

    async def get_status(self) -> RobotStatus:
        return RobotStatus(*(int(v) for v in (await self._query(MsgType.GET_STATUS)).fields))

    async def set_tool(self, xyz_mm: Array, rxyz_deg: Array) -> None:
        v = tuple(float(x) for x in (*xyz_mm, *rxyz_deg))
        if len(v) != 6 or not all(math.isfinite(x) for x in v):
            raise MotionLimitError(f"tool {list(v)}: needs six finite values (mm, deg)")
        await self._call(MsgType.SET_TOOL, v)

    # ------------------------------------------------------ correction
    def _correction(self, fields: tuple[float | int, ...]) -> Correction:
        held = tuple(float(v) for v in fields[3:9])
        c = Correction(int(fields[0]), int(fields[1]), int(fields[2]),
                       tuple(float(v) for v in self.conv.delta_to_model(np.array(held))), held)
        self._known[c.version] = c.values_deg
        return c

    def _check_correction(self, values_deg: Array) -> tuple[float, ...]:
        """Model-convention values -> the controller's, refused before anything is sent
        if not six finite values within the controller's limit."""
        v = tuple(float(x) for x in values_deg)
        if len(v) != 6 or not all(math.isfinite(x) for x in v):
            raise MotionLimitError(f"correction {list(v)}: needs six finite values (deg)")
        lim = CONTROLLER_CORRECTION_LIMIT_DEG
        over = [f"J{j + 1} = {x:+.4f} deg" for j, x in enumerate(v) if abs(x) > lim]
        if over:
            raise MotionLimitError(f"correction refused: {', '.join(over)} beyond the "
                                   f"controller's limit of +-{lim:g} deg")
        return tuple(float(x) for x in self.conv.delta_to_controller(np.array(v)))

    async def read_correction(self) -> Correction:
        """The controller's correction. A read changes nothing: a link lost on the way
        is retried once over a fresh link."""
        try:
            reply = await self._query(MsgType.READ_CORRECTION)
        except RobotConnectionError as exc:
            log.warning("%s: READ_CORRECTION: %s; reconnecting once", self.where, exc)
            await self.close()
            reply = await self._query(MsgType.READ_CORRECTION)
        return self._correction(reply.fields)

    async def _read_back(self, what: str, exc: Exception) -> Correction:
        """The link failed during a correction request: its outcome is unknown until
        the controller is asked again, over a fresh link."""
        log.warning("%s: %s: %s; reconnecting to read back", self.where, what, exc)
        await self.close()
        try:
            return await self.read_correction()
        except RobotError as again:
            raise RobotConnectionError(
                f"{self.where}: {what}: {exc}; outcome unknown, read-back failed: {again}"
            ) from None

    async def write_correction(self, values_deg: Array) -> CorrectionWrite:
        """Write `values_deg` (model convention, as the identified offsets; the controller
        gets them in its own), then verify by read-back. Writing the values already held is a no-op
        (no new version). A link lost on the way is decided by reconnecting and reading
        back: applied (returned as written) or not (CorrectionNotAppliedError)."""
        wire = self._check_correction(values_deg)
        async with self._lock:
            before = await self.read_correction()
            if before.controller_deg == wire:
                return CorrectionWrite(before, before)
            try:
                reply = await self._call(MsgType.WRITE_CORRECTION,
                                         (before.version, checksum(wire), *wire))
                written = self._correction(reply.fields)
                back = await self.read_correction()
            except (RobotConnectionError, RobotTimeoutError) as exc:
                back = await self._read_back("WRITE_CORRECTION", exc)
                if back.version == before.version:
                    raise CorrectionNotAppliedError(
                        f"{self.where}: WRITE_CORRECTION not applied (link lost: {exc}); "
                        f"the controller holds version {back.version} "
                        f"{list(back.values_deg)}", back.version) from None
                written = back
            if (back != written or back.controller_deg != wire
                    or back.version != before.version + 1 or back.checksum != checksum(wire)):
                raise CorrectionVerifyError(
                    f"{self.where}: correction read back as version {back.version} "
                    f"{list(back.controller_deg)}, wrote version {before.version + 1} "
                    f"{list(wire)} (the controller's convention)")
            return CorrectionWrite(before, back)

    async def rollback_correction(self, to_version: int | None = None) -> Correction:
        """Restore the values of `to_version` (default: the version before the current
        one) as a new version. The controller keeps the last 32 versions and version 0
        (factory, zeros). A lost link is decided by reading back, as for a write."""
        async with self._lock:
            before = await self.read_correction()
            target = before.version - 1 if to_version is None else int(to_version)
            want = self._known.get(target)
            try:
                reply = await self._call(MsgType.ROLLBACK_CORRECTION,
                                         (before.version, -1 if to_version is None else target))
                after = self._correction(reply.fields)
            except (RobotConnectionError, RobotTimeoutError) as exc:
                after = await self._read_back("ROLLBACK_CORRECTION", exc)
                if after.version == before.version:
                    raise CorrectionNotAppliedError(
                        f"{self.where}: ROLLBACK_CORRECTION to version {target} not applied "
                        f"(link lost: {exc}); the controller holds version {after.version}",
                        after.version) from None
            if after.version != before.version + 1 or (want is not None
                                                       and after.values_deg != want):
                expected = list(want) if want is not None else "(values unknown)"
                raise CorrectionVerifyError(
                    f"{self.where}: rollback to version {target} read back as version "
                    f"{after.version} {list(after.values_deg)}, expected version "
                    f"{before.version + 1} {expected}")
            return after

    async def persist_correction(self) -> Correction:
        """Save the current correction on the controller; verified by `persisted_version`."""
        async with self._lock:
            before = await self.read_correction()
            try:
                reply = await self._call(MsgType.PERSIST_CORRECTION, (before.version,))
                after = self._correction(reply.fields)
            except (RobotConnectionError, RobotTimeoutError) as exc:
                after = await self._read_back("PERSIST_CORRECTION", exc)
                if after.persisted_version != before.version:
                    raise CorrectionNotAppliedError(
                        f"{self.where}: PERSIST_CORRECTION of version {before.version} not "
                        f"applied (link lost: {exc}); persisted_version "
                        f"{after.persisted_version}", after.version) from None
            if after.persisted_version != before.version or after.version != before.version:
                raise CorrectionVerifyError(
                    f"{self.where}: persisted_version {after.persisted_version} after "
                    f"persisting version {before.version} (now version {after.version})")
            return after
