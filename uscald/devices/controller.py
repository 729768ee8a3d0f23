"""Typed async client of the Staubli controller (drivers/staubli_val3/PROTOCOL.md).

One place decides every timeout: `_timeout_for` (a move's from its distance and speed).
Requests carry ids and are matched to their replies, so a STOP can go out while a move
is waiting. The state stream must stay fresh: while a motion is under way a stream
quiet for longer than `stale_after_s` stops the arm and fails the move. A lost link
fails whatever is pending with RobotConnectionError; the next call reconnects with
capped back-off. Every motion is checked here against the joint ranges and the speed
cap before anything is sent.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from uscald.errors import (
    CorrectionVerifyError,
    MotionLimitError,
    RobotConnectionError,
    RobotError,
    RobotRejectedError,
    RobotStateStaleError,
    RobotTimeoutError,
)
from uscald.kinematics import Array, RobotModel
from uscald.motion_time import SETTLE_S, move_duration_s
from uscald.protocols.simple_message import (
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
from uscald.transport.tcp import Backoff, open_stream, open_with_retry

log = logging.getLogger("uscald.devices.controller")

CLIENT_PROTOCOL = (1, 0)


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
    backoff: Backoff = field(default_factory=Backoff)


@dataclass(frozen=True)
class Correction:
    version: int
    checksum: int
    persisted_version: int
    values_deg: tuple[float, ...]


def zero_adjustment_lines(c: Correction) -> list[str]:
    """For the service engineer: what the controller's own zero adjustment must take for
    the correction to live in the arm's calibration instead of the VAL3 application."""
    lines = [f"joint correction version {c.version} (persisted: version {c.persisted_version}),"
             f" checksum {c.checksum & 0xFFFFFFFF:08x}"]
    for j, v in enumerate(c.values_deg):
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


class StaubliController:
    def __init__(self, robot: RobotModel, settings: ControllerSettings | None = None) -> None:
        self.robot = robot
        self.settings = settings or ControllerSettings()
        self.counters = LinkCounters()
        self.joints_deg: Array | None = None
        self.status: RobotStatus | None = None
        self._state_at = 0.0
        self._ids = itertools.count(1)
        self._pending: dict[int, tuple[MsgType, asyncio.Future[Reply]]] = {}
        self._writer: asyncio.StreamWriter | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._state_writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()

    @property
    def where(self) -> str:
        s = self.settings
        return f"controller {s.host}:{s.motion_port}"

    # ------------------------------------------------------------ link
    @property
    def connected(self) -> bool:
        return self._writer is not None and not self._writer.is_closing()

    async def connect(self) -> None:
        s = self.settings
        try:
            r, w = await open_with_retry(s.host, s.motion_port, s.connect_timeout_s,
                                         s.reconnect_window_s, s.backoff)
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
        self.counters.connects += 1
        self._tasks = [asyncio.create_task(self._read_motion(r)),
                       asyncio.create_task(self._read_state(sr))]
        major, minor, build, n = (await self._request(MsgType.VERSION, CLIENT_PROTOCOL)).fields
        if major != CLIENT_PROTOCOL[0] or n != 6:
            await self.close()
            raise RobotError(f"{self.where}: protocol {major}.{minor} with {n} joints; "
                             f"this daemon speaks {CLIENT_PROTOCOL[0]}.x with 6")
        log.info("%s: connected, protocol %s.%s build %s", self.where, major, minor, build)

    async def close(self) -> None:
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
        if not self.connected:
            await self.close()
            await self.connect()

    def _fail_pending(self, exc: Exception) -> None:
        for _, fut in self._pending.values():
            if not fut.done():
                fut.set_exception(exc)
        self._pending.clear()

    def _lost(self, why: str) -> None:
        if self._writer is not None:
            self.counters.lost += 1
            log.warning("%s: link lost: %s", self.where, why)
            self._writer.close()
            self._writer = None
        self._fail_pending(RobotConnectionError(f"{self.where}: link lost: {why}"))

    async def _read_motion(self, reader: asyncio.StreamReader) -> None:
        decoder = FrameDecoder()
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    self._lost("closed by the controller")
                    return
                for frame in decoder.feed(data):
                    self._dispatch(frame)
        except FramingError as exc:
            self.counters.garbage += 1
            self._lost(f"garbage on the motion port: {exc}")
        except (ConnectionError, OSError) as exc:
            self._lost(str(exc))

    def _dispatch(self, frame: Frame) -> None:
        if frame.comm_type != CommType.SERVICE_REPLY:
            return
        if frame.reply_code == ReplyCode.FAILURE:
            # Not understood: fail the oldest request of that type (spec: FAILURE).
            for rid, (mt, fut) in sorted(self._pending.items()):
                if mt == frame.msg_type:
                    del self._pending[rid]
                    fut.set_exception(RobotRejectedError(
                        f"{self.where}: {mt.name} not understood by the controller",
                        Result.UNKNOWN_REQUEST))
                    return
            return
        try:
            reply = Reply.parse(frame)
        except DecodeError as exc:
            self.counters.garbage += 1
            log.warning("%s: bad reply ignored: %s", self.where, exc)
            return
        entry = self._pending.pop(reply.request_id, None)
        if entry is None or entry[0] != reply.msg_type:
            log.warning("%s: reply to no pending request (%s #%d) ignored", self.where,
                        reply.msg_type.name, reply.request_id)
            return
        if not entry[1].done():
            entry[1].set_result(reply)

    async def _read_state(self, reader: asyncio.StreamReader) -> None:
        decoder = FrameDecoder()
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    return
                for frame in decoder.feed(data):
                    try:
                        if frame.msg_type == MsgType.JOINT_POSITION:
                            jp = JointPosition.parse(frame.body)
                            self.joints_deg = np.degrees(np.array(jp.joints_rad))
                            self._state_at = time.monotonic()
                        elif frame.msg_type == MsgType.STATUS:
                            self.status = RobotStatus.parse(frame.body)
                    except DecodeError as exc:
                        self.counters.garbage += 1
                        log.warning("%s: bad state message ignored: %s", self.where, exc)
        except FramingError as exc:
            self.counters.garbage += 1
            log.warning("%s: garbage on the state port: %s", self.where, exc)
        except (ConnectionError, OSError):
            return

    @property
    def state_age_s(self) -> float:
        return time.monotonic() - self._state_at if self._state_at else math.inf

    # --------------------------------------------------------- requests
    async def _request(self, mt: MsgType, fields: tuple[float | int, ...] = (),
                       timeout_s: float | None = None) -> Reply:
        if not self.connected:
            raise RobotConnectionError(f"{self.where}: not connected")
        rid = next(self._ids)
        fut: asyncio.Future[Reply] = asyncio.get_running_loop().create_future()
        self._pending[rid] = (mt, fut)
        assert self._writer is not None
        try:
            self._writer.write(Request(mt, rid, fields).frame().encode())
            await self._writer.drain()
        except (ConnectionError, OSError) as exc:
            self._lost(str(exc))
        t = timeout_s if timeout_s is not None else self.settings.request_timeout_s
        try:
            return await asyncio.wait_for(fut, t)
        except TimeoutError:
            self._pending.pop(rid, None)
            raise RobotTimeoutError(
                f"{self.where}: no reply to {mt.name} within {t:.2f} s") from None

    async def _call(self, mt: MsgType, fields: tuple[float | int, ...] = (),
                    timeout_s: float | None = None, ok: tuple[Result, ...] = (Result.OK,)) -> Reply:
        await self._ensure()
        reply = await self._request(mt, fields, timeout_s)
        if reply.result not in ok:
            raise RobotRejectedError(f"{self.where}: {mt.name} refused: {reply.result.name}",
                                     int(reply.result))
        return reply

    def _timeout_for(self, target_deg: Array, speed_pct: float) -> float:
        here = self.joints_deg if self.joints_deg is not None else target_deg
        t = move_duration_s(np.asarray(target_deg) - here,
                            np.array(self.robot.speed_max_deg_s), speed_pct)
        return t + SETTLE_S + self.settings.move_margin_s

    def check_motion(self, target_deg: Array, speed_pct: float) -> None:
        """Refuse, before anything is sent, a target outside the ranges or a speed above the cap."""
        q = np.asarray(target_deg, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise MotionLimitError(f"joint target {q.tolist()}: needs six finite values (deg)")
        bad = self.robot.limit_violations(q)
        if bad:
            raise MotionLimitError(f"joint target refused: {'; '.join(bad)}")
        cap = self.settings.speed_cap_pct
        if not (0.0 < speed_pct <= cap):
            raise MotionLimitError(f"speed {speed_pct} % refused: allowed 0 < speed <= {cap} %")

    async def version(self) -> tuple[int, int, int, int]:
        f = (await self._call(MsgType.VERSION, CLIENT_PROTOCOL)).fields
        return int(f[0]), int(f[1]), int(f[2]), int(f[3])

    async def read_joints(self) -> Array:
        return np.array((await self._call(MsgType.READ_JOINTS)).fields, dtype=float)

    async def move_joints(self, target_deg: Array, speed_pct: float) -> Array:
        """Joint move; returns the settled reading. Stops the arm if the state stream
        goes stale or the call is cancelled."""
        self.check_motion(target_deg, speed_pct)
        q = tuple(float(v) for v in target_deg)
        return await self._motion(MsgType.MOVE_JOINTS, (float(speed_pct), *q),
                                  self._timeout_for(np.array(q), speed_pct))

    async def rotate_tool(self, rx_deg: float, ry_deg: float, rz_deg: float,
                          speed_pct: float) -> Array:
        """Relative rotation of the tool frame about its origin (echo search)."""
        cap = self.settings.speed_cap_pct
        if not (0.0 < speed_pct <= cap):
            raise MotionLimitError(f"speed {speed_pct} % refused: allowed 0 < speed <= {cap} %")
        if max(abs(rx_deg), abs(ry_deg), abs(rz_deg)) > 10.0:
            raise MotionLimitError("tool rotation refused: more than 10 deg per step")
        timeout = self.settings.move_margin_s + 2.0
        return await self._motion(MsgType.ROTATE_TOOL, (float(speed_pct), rx_deg, ry_deg, rz_deg),
                                  timeout)

    async def _motion(self, mt: MsgType, fields: tuple[float | int, ...],
                      timeout_s: float) -> Array:
        await self._ensure()
        task = asyncio.ensure_future(self._request(mt, fields, timeout_s))
        try:
            while not task.done():
                await asyncio.wait({task}, timeout=self.settings.stale_after_s / 2)
                if not task.done() and self.state_age_s > self.settings.stale_after_s:
                    self.counters.stale_stops += 1
                    await self._stop_quietly()
                    task.cancel()
                    raise RobotStateStaleError(
                        f"{self.where}: state stream silent for {self.state_age_s:.2f} s "
                        f"during {mt.name}: motion stopped")
            reply = task.result()
        except asyncio.CancelledError:
            await self._stop_quietly()
            raise
        except RobotTimeoutError:
            await self._stop_quietly()
            raise
        if reply.result != Result.OK:
            raise RobotRejectedError(f"{self.where}: {mt.name} ended: {reply.result.name}",
                                     int(reply.result))
        return np.array(reply.fields, dtype=float)

    async def _stop_quietly(self) -> None:
        with contextlib.suppress(RobotError):
            await self._request(MsgType.STOP)

    async def stop(self) -> None:
        await self._call(MsgType.STOP)

    async def get_status(self) -> RobotStatus:
        return RobotStatus(*(int(v) for v in (await self._call(MsgType.GET_STATUS)).fields))

    async def set_tool(self, xyz_mm: Array, rxyz_deg: Array) -> None:
        await self._call(MsgType.SET_TOOL, tuple(float(v) for v in (*xyz_mm, *rxyz_deg)))

    # ------------------------------------------------------ correction
    @staticmethod
    def _correction(fields: tuple[float | int, ...]) -> Correction:
        return Correction(int(fields[0]), int(fields[1]), int(fields[2]),
                          tuple(float(v) for v in fields[3:9]))

    async def read_correction(self) -> Correction:
        return self._correction((await self._call(MsgType.READ_CORRECTION)).fields)

    async def write_correction(self, values_deg: Array) -> CorrectionWrite:
        """Write, then verify by read-back; the previous correction stays on the
        controller for `rollback_correction`."""
        v = tuple(float(x) for x in values_deg)
        if len(v) != 6 or not all(math.isfinite(x) for x in v):
            raise MotionLimitError(f"correction {list(v)}: needs six finite values (deg)")
        async with self._lock:
            before = await self.read_correction()
            reply = await self._call(MsgType.WRITE_CORRECTION,
                                     (before.version, checksum(v), *v))
            written = self._correction(reply.fields)
            back = await self.read_correction()
            if back != written or back.values_deg != v or back.version != before.version + 1:
                raise CorrectionVerifyError(
                    f"{self.where}: correction read back as version {back.version} "
                    f"{list(back.values_deg)}, wrote version {before.version + 1} {list(v)}")
            return CorrectionWrite(before, back)

    async def rollback_correction(self) -> Correction:
        async with self._lock:
            before = await self.read_correction()
            return self._correction(
                (await self._call(MsgType.ROLLBACK_CORRECTION, (before.version,))).fields)

    async def persist_correction(self) -> Correction:
        async with self._lock:
            before = await self.read_correction()
            return self._correction(
                (await self._call(MsgType.PERSIST_CORRECTION, (before.version,))).fields)
