"""Typed async client of the digitizer over CAN (drivers/pulser/digitizer.dbc).

Any python-can interface by name (`socketcan` on the cell PC, `virtual` in tests and the
demo, `udp_multicast` between processes). Frames come through python-can's own
`can.Notifier(bus, [listener], loop=loop)`, which calls the listener on the loop (see
`_Listener` for why not an AsyncBufferedReader). Each burst is a window of `count` consecutive
pulse counters: a frame is taken by the burst it belongs to, lost frames are counted,
never filled in, and nothing is carried from one burst to the next but where the
device's counter stands. python-can raises nothing when frames simply stop, so a
watchdog of our own ends a burst that goes quiet. Sends run on one worker thread, so a
full transmit queue never blocks the loop. A-scans come over ISO-TP on can-isotp's
NotifierBasedCanStack, the stack that shares the Notifier. Every frame is checked for
its node (its id) and its session (drawn when the client starts, sent in every request
and echoed by the device): another node's or another session's frames are counted and
dropped, never used (DIGITIZER.md, Node and session). A stamped burst
(`acquire(count, stamped=True)`, DBC 1.2) also takes each pulse's firing time on the
digitizer's clock (GateStamp); every sync edge the digitizer latched (SyncStamp) goes to
`sync_listener` (uscald.timebase.ClockSync), whatever its session (DIGITIZER.md, Time).
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import struct
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import can
import cantools
import isotp
import numpy as np

from uscald.devices.retry import LinkLatency, RetryCounters, RetryPolicy, retried
from uscald.errors import DeviceError
from uscald.kinematics import Array
from uscald.protocols.digitizer_can import (
    ASCAN_HEADER,
    NODES,
    SESSIONS,
    AckStatus,
    AscanHeader,
    Command,
    Control,
    GateConfig,
    GateConfigAck,
    GateResult,
    GateStamp,
    SyncStamp,
    frame_id,
    isotp_ids,
    protocol_ids,
)

log = logging.getLogger("uscald.devices.digitizer")


class DigitizerError(DeviceError):
    pass


class DigitizerTimeoutError(DigitizerError, TimeoutError):
    pass


class DigitizerQuietError(DigitizerTimeoutError):
    """The bus went quiet in the middle of a burst."""


class DigitizerBusError(DigitizerError):
    """Error frames, a failed send, or the receive thread stopped."""


class DigitizerLinkError(DigitizerBusError):
    """The link itself: a send failed (bus-off, the interface down) or the receive thread
    stopped. The next call starts a new reader; a run waits for the link to come back
    (uscald.devices.retry.link_lost)."""


@dataclass(frozen=True)
class DigitizerSettings:
    interface: str = "virtual"
    channel: str = "uscald"
    bitrate: int = 1_000_000
    node: int = 1  # the digitizer's node, as set on the device (DIGITIZER.md): its ids
    session: int | None = None  # 1..255; None: drawn when the client starts
    watchdog_s: float = 0.25
    request_timeout_s: float = 0.5  # the floor of a request's wait (uscald.devices.retry)
    error_frames_tolerated: int = 8  # per burst
    send_timeout_s: float = 0.1  # bus.send's own timeout, on the send thread
    ascan_timeout_s: float = 2.0  # an A-scan read to close a stopped burst
    retry: RetryPolicy = field(default_factory=RetryPolicy)


@dataclass
class Burst:
    results: list[GateResult]
    missing: int  # pulses fired whose GateResult never arrived
    repeated: int  # counters seen again, out of the burst's window, or of the burst before
    quiet_tail: bool = False  # the burst ended in silence: its last frames were lost
    # stamped bursts: each result's firing time on the digitizer's clock (raw 32-bit us;
    # None where its GateStamp was lost), aligned with `results`; empty when not stamped
    fire_us: list[int | None] = field(default_factory=list)


@dataclass
class BusCounters:
    frames: int = 0
    gate_results: int = 0
    missing: int = 0
    repeated: int = 0
    bad_frames: int = 0
    error_frames: int = 0
    reader_restarts: int = 0
    stale_acks: int = 0  # a GateConfigAck of another configuration than the one awaited
    other_node: int = 0  # frames with another digitizer node's ids: dropped
    other_session: int = 0  # frames of this node in another session (another host): dropped
    gate_stamps: int = 0
    sync_stamps: int = 0
    last_frame_at: float = 0.0
    bus_errors: deque[str] = field(default_factory=lambda: deque(maxlen=16))


class _Listener(can.Listener):
    """Called by python-can's Notifier on the loop (it was given loop=), frame by frame.

    Not an AsyncBufferedReader and a task reading it: that adds a queue and a task
    wake-up per frame, and measured 0.47-0.54 core (median of 3) against 0.39-0.43 for
    this at 8,000 frames/s (benchmarks/can_reader.py --reader all), at or over the 0.5
    allowed. A frame is handled the moment the Notifier delivers it: no batching delay
    on a burst. `on_error` is passed on: with a loop, the Notifier calls it on the loop
    and then its thread ends.
    """

    def __init__(self, handle: Callable[[can.Message], None],
                 failed: asyncio.Future[Exception]) -> None:
        self._handle = handle
        self.failed = failed

    def on_message_received(self, msg: can.Message) -> None:
        self._handle(msg)

    def on_error(self, exc: Exception) -> None:
        if not self.failed.done():
            self.failed.set_result(exc)


@dataclass
class _Window:
    """One burst being collected: pulse counters anchor .. anchor + count - 1."""

    count: int
    done: asyncio.Future[None]
    anchor: int | None = None
    exact: bool = False  # the anchor is the device's first pulse, not our first frame
    high: int = -1  # highest offset received
    seen: set[int] = field(default_factory=set)
    results: list[GateResult] = field(default_factory=list)
    repeated: int = 0
    last_at: float = 0.0
    stamped: bool = False
    stamps: dict[int, int] = field(default_factory=dict)  # offset -> fire time (raw us)

    def complete(self) -> bool:
        """The last pulse's frames are in: its GateResult, and its GateStamp if stamped."""
        last = self.count - 1
        return last in self.seen and (not self.stamped or last in self.stamps)


class Digitizer:
    STOP_ATTEMPTS = 3  # STOPs sent before a device still BUSY fails the call

    def __init__(self, settings: DigitizerSettings | None = None,
                 bus: can.BusABC | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """`clock`: the watchdog's seconds (a burst's quiet time); the tests' stands still
        while frames are on their way (tests/fakes/faulty_can.py's BusQuietClock)."""
        self.settings = settings or DigitizerSettings()
        self._clock = clock
        s = self.settings
        if s.node not in NODES:
            raise DigitizerError(f"digitizer node {s.node!r}: must be {NODES.start}.."
                                 f"{NODES.stop - 1} (the node set on the device)")
        if s.session is not None and s.session not in SESSIONS:
            raise DigitizerError(f"digitizer session {s.session!r}: must be "
                                 f"{SESSIONS.start}..{SESSIONS.stop - 1}")
        self.session = s.session or 0  # drawn at start() unless configured
        self._own_bus = bus is None
        self.bus = bus
        self.counters = BusCounters()
        self.last_ack: GateConfigAck | None = None
        self.latency = LinkLatency()
        # a burst waits for its frames by the watchdog, not by a measured latency: its
        # own (unused) record keeps whole bursts out of the requests' latency
        self._burst_latency = LinkLatency()
        self.retries = RetryCounters()
        self._want: GateConfig | None = None  # the configuration an awaited ack must carry
        self._notifier: can.Notifier | None = None
        self._listener: _Listener | None = None
        self._sender: ThreadPoolExecutor | None = None
        self._window: _Window | None = None
        self._ack: asyncio.Future[GateConfigAck] | None = None
        self._next: int | None = None  # the counter of the device's next pulse, when known
        self._prev: tuple[int, int] | None = None  # last burst: (anchor, highest offset)
        self._errors = 0  # error frames since the last burst ended
        # A burst was stopped midway and the device's answer marking the end of its frames
        # has not come yet (see _close_stopped_burst): the next call waits for it first.
        self._stopped_open = False
        # Another host's GateConfigAck OK on this node: the gate in force is its (the next
        # burst fails until the gate is configured again); that host's session.
        self._gate_taken: int | None = None
        self._gate_id = frame_id("GateResult", s.node)
        self._ack_id = frame_id("GateConfigAck", s.node)
        self._stamp_id = frame_id("GateStamp", s.node)
        self._sync_id = frame_id("SyncStamp", s.node)
        self._ids = protocol_ids()
        # (edge counter, the digitizer's raw us at the edge, arrival on time.monotonic)
        self.sync_listener: Callable[[int, int, float], None] | None = None

    @property
    def where(self) -> str:
        s = self.settings
        return f"digitizer node {s.node} on {s.interface}:{s.channel}"

    async def start(self) -> None:
        s = self.settings
        # a new value each start: the frames of a client before (late ones, a burst it
        # left running) are not taken for this one's
        self.session = s.session or secrets.randbelow(len(SESSIONS)) + SESSIONS.start
        if self.bus is None:
            try:
                self.bus = can.Bus(interface=s.interface, channel=s.channel, bitrate=s.bitrate)
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                raise DigitizerError(f"{self.where}: cannot open the bus: {exc}") from None
        # One thread, so frames go out in the order they were sent.
        self._sender = ThreadPoolExecutor(max_workers=1, thread_name_prefix="digitizer-send")
        self._start_reader()

    def _start_reader(self) -> None:
        assert self.bus is not None
        loop = asyncio.get_running_loop()
        self._listener = _Listener(self._handle_safely, loop.create_future())
        self._listener.failed.add_done_callback(self._reader_failed)
        # timeout: how long the Notifier's thread blocks in recv, hence how long stop() takes
        self._notifier = can.Notifier(self.bus, [self._listener], timeout=0.1, loop=loop)

    async def _stop_reader(self) -> None:
        if self._notifier is not None:
            # Notifier.stop() joins its thread for up to its timeout: off the loop.
            await asyncio.to_thread(self._notifier.stop)
            self._notifier = None

    async def _ready(self) -> None:
        """Before each call: started, and a reader that stopped is started again."""
        if self.bus is None or self._listener is None or self._sender is None:
            raise DigitizerError(f"{self.where}: not started")
        if self._listener.failed.done():
            await self._stop_reader()
            self._start_reader()
            self.counters.reader_restarts += 1
            log.warning("%s: receive thread started again", self.where)

    async def close(self) -> None:
        await self._stop_reader()
        if self._sender is not None:
            # waits for a send in progress (at most its timeout): off the loop
            await asyncio.to_thread(self._sender.shutdown, True)
            self._sender = None
        if self._own_bus and self.bus is not None:
            self.bus.shutdown()

    # ------------------------------------------------------------ frames
    def _reader_failed(self, fut: asyncio.Future[Exception]) -> None:
        if fut.cancelled():
            return
        exc = fut.result()
        self.counters.bus_errors.append(f"{type(exc).__name__}: {exc}")
        log.error("%s: receive thread stopped: %s", self.where, exc)
        self._fail(DigitizerLinkError(
            f"{self.where}: receive thread stopped: {type(exc).__name__}: {exc}"))

    def _fail(self, exc: DigitizerError) -> None:
        """Fail the call waiting for frames, if any."""
        for fut in (self._window.done if self._window else None, self._ack):
            if fut is not None and not fut.done():
                fut.set_exception(exc)

    def _handle_safely(self, msg: can.Message) -> None:
        try:
            self.handle(msg)
        except Exception:  # the reader (and the ISO-TP listener after it) must outlive
            self.counters.bad_frames += 1  # any frame: log it, keep reading
            log.exception("%s: frame handling failed", self.where)

    def handle(self, msg: can.Message) -> None:
        c = self.counters
        c.frames += 1
        c.last_frame_at = self._clock()
        if msg.is_error_frame:
            c.error_frames += 1
            self._errors += 1
            w = self._window
            if (w is not None and not w.done.done()
                    and self._errors > self.settings.error_frames_tolerated):
                self._fail(self._bus_error())  # not once failed: its STOP's answer is awaited
            return
        aid = msg.arbitration_id
        try:
            if aid == self._gate_id:
                r = GateResult.decode(bytes(msg.data))
                if r.session != self.session:
                    c.other_session += 1  # another host's burst, or a client's before
                    return
                self._gate_result(r)
            elif aid == self._stamp_id:
                st = GateStamp.decode(bytes(msg.data))
                if st.session != self.session:
                    c.other_session += 1
                    return
                self._gate_stamp(st)
            elif aid == self._sync_id:
                # an edge is an edge: taken whatever the session in force
                sy = SyncStamp.decode(bytes(msg.data))
                c.sync_stamps += 1
                if self.sync_listener is not None:
                    self.sync_listener(sy.edge_counter, sy.edge_us, time.monotonic())
            elif aid == self._ack_id:
                ack = GateConfigAck.decode(bytes(msg.data))
                if ack.session != self.session:
                    c.other_session += 1
                    if ack.status == AckStatus.OK:
                        self._gate_taken = ack.session
                    return
                self.last_ack = ack
                if (self._ack is not None and ack.status == AckStatus.OK
                        and self._want is not None and ack.applied != self._want):
                    # a late answer to an earlier request (one retried, or one given
                    # up on): not this request's
                    c.stale_acks += 1
                elif self._ack is not None and not self._ack.done():
                    self._ack.set_result(ack)
            elif aid in self._ids:
                name, node = self._ids[aid]
                if node != self.settings.node:
                    c.other_node += 1
                elif name in ("GateConfig", "Control"):  # a host's frame on this node: its
                    # own that the bus loops back (udp_multicast does), or another host's
                    data = bytes(msg.data)
                    session = (GateConfig.decode_frame(data)[1] if name == "GateConfig"
                               else Control.decode(data).session)
                    if session != self.session:
                        c.other_session += 1
                # (this node's ISO-TP frames are the ISO-TP stack's: read_ascan)
        except (ValueError, KeyError, struct.error, cantools.database.DecodeError) as exc:
            c.bad_frames += 1
            log.warning("%s: bad frame 0x%x %s: %s", self.where, msg.arbitration_id,
                        bytes(msg.data).hex(), exc)

    def _gate_result(self, r: GateResult) -> None:
        c = self.counters
        c.gate_results += 1
        w = self._window
        if w is None:  # between bursts: a late repeat of the last burst's frames
            c.repeated += 1
            return
        w.last_at = c.last_frame_at
        pc = r.pulse_counter
        if w.anchor is None:
            if self._next is not None and (pc - self._next) & 0xFFFF < w.count:
                w.anchor, w.exact = self._next, True  # frames before it were lost
            elif self._prev is not None and (pc - self._prev[0]) & 0xFFFF <= self._prev[1]:
                w.repeated += 1  # a repeat of the burst before, arriving late
                c.repeated += 1
                return
            else:
                if self._next is not None:
                    log.warning("%s: pulse counter %d, expected %d..%d: the device's counter "
                                "moved; burst anchored at %d", self.where, pc, self._next,
                                (self._next + w.count - 1) & 0xFFFF, pc)
                w.anchor = pc  # losses before it can only show as a quiet tail
        off = (pc - w.anchor) & 0xFFFF
        if off >= w.count or off in w.seen:
            w.repeated += 1
            c.repeated += 1
            return
        w.seen.add(off)
        w.results.append(r)
        w.high = max(w.high, off)
        if w.complete() and not w.done.done():
            w.done.set_result(None)

    def _gate_stamp(self, st: GateStamp) -> None:
        """A pulse's firing time: kept for its GateResult (which comes first: its id wins
        the bus and the device sends it first) in a stamped burst's window."""
        self.counters.gate_stamps += 1
        w = self._window
        if w is None or not w.stamped or w.anchor is None:
            return
        off = (st.pulse_counter - w.anchor) & 0xFFFF
        if off not in w.seen or off in w.stamps:
            return
        w.stamps[off] = st.fire_us
        w.last_at = self._clock()
        if w.complete() and not w.done.done():
            w.done.set_result(None)

    def _bus_error(self) -> DigitizerBusError:
        return DigitizerBusError(
            f"{self.where}: {self._errors} error frames since the last burst (tolerated "
            f"{self.settings.error_frames_tolerated}): bus not healthy")

    def _control(self, command: Command, count: int = 0) -> bytes:
        return Control(command, count, self.session).encode()

    async def _send(self, name: str, data: bytes, what: str = "") -> None:
        assert self.bus is not None and self._sender is not None
        msg = can.Message(arbitration_id=frame_id(name, self.settings.node), data=data,
                          is_extended_id=False)
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(self._sender, self.bus.send, msg,
                                       self.settings.send_timeout_s)
        except can.CanError as exc:
            label = f"{name} ({what})" if what else name
            raise DigitizerLinkError(f"{self.where}: cannot send {label}: {exc}") from None

    # ---------------------------------------------------------- requests
    async def configure_gate(self, cfg: GateConfig) -> GateConfig:
        """Send the gate set-up and check that the digitizer applied exactly that."""
        await self._ready()
        try:
            raw = cfg.encode(self.session)
        except cantools.database.EncodeError as exc:
            raise DigitizerError(f"{self.where}: gate configuration {cfg}: {exc}") from None
        want = GateConfig.decode(raw)  # the values as the DBC's scaling carries them
        if self._stopped_open:  # a burst cut short: STOP it, so that this is not BUSY
            await self._stop_burst()
        # idempotent: the same configuration sent again changes nothing
        ack = await retried(
            "gate configuration", lambda t: self._gate_request(raw, t, want),
            where=self.where, floor_s=self.settings.request_timeout_s,
            policy=self.settings.retry, latency=self.latency, counters=self.retries,
            transient=(DigitizerTimeoutError,))
        if ack.status != AckStatus.OK:
            raise DigitizerError(f"{self.where}: gate configuration {cfg} refused: "
                                 f"{ack.status.name}")
        self._stopped_open = False  # not BUSY: a burst stopped before is over, frames too
        self._gate_taken = None  # the gate in force is this one, in this session
        if ack.applied != want:
            raise DigitizerError(f"{self.where}: gate applied as {ack.applied}, sent {want}")
        return ack.applied

    async def _gate_request(self, raw: bytes, timeout_s: float | None = None,
                            want: GateConfig | None = None) -> GateConfigAck:
        """Send a GateConfig and wait for its GateConfigAck (`timeout_s`: by default the
        link's measured latency's, uscald.devices.retry); an OK ack of a configuration
        other than `want` is an earlier request's, not awaited."""
        t = (timeout_s if timeout_s is not None
             else self.latency.timeout_s(self.settings.request_timeout_s, self.settings.retry))
        self._ack = asyncio.get_running_loop().create_future()
        self._want = want
        try:
            await self._send("GateConfig", raw)
            try:
                return await asyncio.wait_for(self._ack, t)
            except TimeoutError:
                raise DigitizerTimeoutError(
                    f"{self.where}: no GateConfigAck within {t:.3g} s") from None
        finally:
            self._ack = None
            self._want = None

    async def acquire(self, count: int, stamped: bool = False) -> Burst:
        """Fire `count` pulses and collect their gate results (`_burst`). A burst from
        which no frame at all came (DigitizerQuietError: its ACQUIRE lost on the way, or
        the device not firing) is fired again by the retry policy (uscald.devices.retry,
        counted as "burst"): nothing of it was taken and the arm holds still while it
        fires, so a second one measures the same; at 1 % of the frames lost, one burst
        in a hundred (issue 20's soak). `stamped`: ACQUIRE_STAMPED (DBC 1.2), each
        result with its firing time on the digitizer's clock (`Burst.fire_us`)."""
        if not 0 < count <= 65535:
            raise DigitizerError(f"{self.where}: pulse count {count}: must be 1..65535")
        return await retried(
            "burst", lambda _t: self._burst(count, stamped), where=self.where,
            floor_s=self.settings.watchdog_s, policy=self.settings.retry,
            latency=self._burst_latency, counters=self.retries,
            transient=(DigitizerQuietError,))

    async def _burst(self, count: int, stamped: bool = False) -> Burst:
        """Fire `count` pulses and collect their gate results.

        The burst's pulses carry `count` consecutive counters from where the device's
        counter stands (known after a burst whose last frame arrived). Lost frames are
        counted, never filled in: `missing` = count - received, always. A burst whose
        last frames are lost ends after the watchdog time in silence (`quiet_tail`). A
        burst in which no frame at all arrives fails (DigitizerQuietError); so does one
        with more error frames since the last burst than tolerated (DigitizerBusError),
        and the count then starts again. A burst failed midway is stopped, and its frames
        end at the device's answer to a request after the STOP (_close_stopped_burst).
        """
        await self._ready()
        if self._window is not None:  # one window at a time: frames could not be told apart
            raise DigitizerError(f"{self.where}: acquire({count}) while a burst of "
                                 f"{self._window.count} is running")
        if self._gate_taken is not None:
            raise DigitizerError(
                f"{self.where}: another host (session {self._gate_taken}) set the gate on "
                f"this node: the gate in force is not this run's; configure the gate again "
                f"(and give each digitizer on a bus its own node)")
        if self._errors > self.settings.error_frames_tolerated:
            exc = self._bus_error()
            self._errors = 0
            raise exc
        if self._stopped_open:
            try:
                await self._close_stopped_burst()
            except DigitizerError as exc:
                raise DigitizerError(f"{self.where}: acquire({count}): the burst stopped "
                                     f"before is not known to be over ({exc}); configuring "
                                     f"the gate ends it") from None
        loop = asyncio.get_running_loop()
        w = _Window(count, loop.create_future(), last_at=self._clock(), stamped=stamped)
        self._window = w
        # or "complete" (the last pulse's frame arrived), "quiet", or "stopped" (failed
        # midway, then closed by the device's answer: _next is set by that)
        ended = "failed"
        sent = False
        try:
            command = Command.ACQUIRE_STAMPED if stamped else Command.ACQUIRE
            await self._send("Control", self._control(command, count),
                             f"{command.name} {count}")
            sent = True
            w.last_at = self._clock()
            wait = self.settings.watchdog_s
            # Only the watchdog's end wakes this loop, never a frame: it sleeps again for
            # what is left of the watchdog time after the last frame.
            while True:
                done, _ = await asyncio.wait([w.done], timeout=wait)
                if done:
                    try:
                        w.done.result()  # raises the error the dispatch set
                    except DigitizerError:
                        if await self._after_failure():
                            ended = "stopped"
                        raise
                    ended = "complete"
                    break
                wait = w.last_at + self.settings.watchdog_s - self._clock()
                if wait <= 0:
                    ended = "quiet"
                    break
        finally:
            self._window = None
            self._errors = 0
            if not w.done.done():
                w.done.cancel()
            if ended == "failed" and sent:
                # cut short (cancelled: the run stopped mid-burst) with the device perhaps
                # still firing: the next call stops it and waits for its end first, as
                # after a failure (a GateConfig now would be answered BUSY)
                self._stopped_open = True
            self._prev = (w.anchor, w.high) if w.anchor is not None else None
            # The device's next pulse is known after a burst whose last frame arrived, or
            # whose first pulse was known and which went quiet (the device fires them
            # all); not after a failure, when a STOP may have cut the burst short.
            known = ended == "complete" or (ended == "quiet" and w.exact)
            if ended != "stopped":
                self._next = ((w.anchor + count) & 0xFFFF if known and w.anchor is not None
                              else None)
        missing = count - len(w.results)
        self.counters.missing += missing
        fire = ([w.stamps.get((r.pulse_counter - w.anchor) & 0xFFFF) for r in w.results]
                if stamped and w.anchor is not None else [])
        if ended == "complete":
            return Burst(w.results, missing, w.repeated, fire_us=fire)
        await self._stop_burst()
        if not w.results:
            raise DigitizerQuietError(
                f"{self.where}: bus quiet for {self.settings.watchdog_s} s after "
                f"0 of {count} gate results")
        log.warning("%s: burst ended quiet, %d of %d gate results lost", self.where, missing,
                    count)
        return Burst(w.results, missing, w.repeated, True, fire_us=fire)

    async def _after_failure(self) -> bool:
        """A burst failed midway (its window still open, so that the frames still on
        their way stay with it): close it; True if closed. If not (no reader, no answer),
        the next acquire closes it first; the burst's own error is the one raised."""
        self._stopped_open = True
        if self._listener is None or self._listener.failed.done():
            await self._stop_burst()  # the reader is down: the next call starts one
            return False
        try:
            await self._close_stopped_burst()
        except DigitizerError as exc:
            log.warning("%s: the stopped burst is not known to be over: %s", self.where, exc)
            return False
        return True

    async def _close_stopped_burst(self) -> None:
        """STOP, then a request the device answers only after that STOP: its answer marks
        the end of the stopped burst's frames, however late they come. Frames reach the
        host in the order the device sent them, and a GateResult (0x181) wins the bus over
        the answer (0x281, 0x781) if both wait. Not a quiet time: a host that reads late
        (a loaded machine) would take the stopped burst's last frames for the next one's.

        With the gate in force known (the last GateConfigAck), it is sent again: an `OK`
        says no burst runs (`BUSY`: STOP again), nothing changes, and the next burst
        starts at its first frame. Otherwise the A-scan is asked for: its pulse counter is
        the stopped burst's last pulse, so the next burst's window is known exactly."""
        for _ in range(self.STOP_ATTEMPTS):
            await self._send("Control", self._control(Command.STOP), "STOP")
            if self.last_ack is None:
                counter, _, _ = await self.read_ascan(self.settings.ascan_timeout_s)
                self._next = (counter + 1) & 0xFFFF
            else:
                ack = await self._gate_request(self.last_ack.applied.encode(self.session),
                                               want=self.last_ack.applied)
                if ack.status == AckStatus.BUSY:
                    continue
                if ack.status != AckStatus.OK:
                    raise DigitizerError(f"{self.where}: gate in force {self.last_ack.applied}"
                                         f" sent again, refused: {ack.status.name}")
                self._next = None
            self._stopped_open = False
            return
        raise DigitizerError(f"{self.where}: still BUSY after {self.STOP_ATTEMPTS} STOPs")

    async def _stop_burst(self) -> None:
        """STOP, in case the device is still firing; a failure to send it is logged only,
        the burst's own error is the one to report."""
        try:
            await self._send("Control", self._control(Command.STOP), "STOP")
        except DigitizerError as exc:
            log.warning("%s", exc)

    async def read_ascan(self, timeout_s: float = 2.0) -> tuple[int, float, Array]:
        """The last A-scan: (pulse counter, time of its first sample in ns, samples). An
        A-scan of another session (another host's) is counted and not taken."""
        await self._ready()
        assert self.bus is not None and self._notifier is not None
        host_id, device_id = isotp_ids(self.settings.node)
        # The ISO-TP stack listens only while an A-scan is read: its threads see every
        # frame on the bus, which would cost the gate-result reader a tenth of a core.
        stack = isotp.NotifierBasedCanStack(
            self.bus, self._notifier,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=host_id,
                                  rxid=device_id),
            params={"blocking_send": False, "tx_data_min_length": 8},
        )
        stack.start()
        deadline = time.monotonic() + timeout_s
        try:
            await self._send("Control", self._control(Command.SEND_ASCAN), "SEND_ASCAN")
            while True:
                left = deadline - time.monotonic()
                payload = (await asyncio.to_thread(stack.recv, True, left) if left > 0
                           else None)
                if payload is None:
                    raise DigitizerTimeoutError(f"{self.where}: no A-scan within {timeout_s} s")
                try:
                    head = AscanHeader.decode(payload)
                except struct.error:
                    self.counters.bad_frames += 1
                    continue
                if head.session == self.session:
                    break
                self.counters.other_session += 1
        finally:
            await asyncio.to_thread(stack.stop)
        samples = np.frombuffer(payload, dtype="<i2", count=head.samples,
                                offset=ASCAN_HEADER.size).astype(float)
        return head.pulse_counter, head.first_sample_ns, samples
