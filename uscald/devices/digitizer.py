"""Typed async client of the digitizer over CAN (drivers/pulser/digitizer.dbc).

Any python-can interface (`socketcan` on the cell PC, `virtual` in tests and the demo).
Frames arrive through python-can's Notifier; the listener is a plain callback that
hands each frame to the event loop (call_soon_threadsafe), because python-can 4.6.1
does not keep references to the tasks of coroutine listeners, which may then be
collected before they run. Missing pulse counters are counted and reported, never
filled in. python-can raises nothing when frames simply stop, so a watchdog of our own
fails a burst that goes quiet. A-scans come over ISO-TP on can-isotp's
NotifierBasedCanStack, the stack that shares the bus with the Notifier.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import cantools
import isotp
import numpy as np

from uscald.errors import DeviceError
from uscald.kinematics import Array
from uscald.protocols.digitizer_can import (
    ISOTP_RX_ID,
    ISOTP_TX_ID,
    AckStatus,
    Command,
    Control,
    GateConfig,
    GateConfigAck,
    GateResult,
    frame_id,
)

log = logging.getLogger("uscald.devices.digitizer")


class DigitizerError(DeviceError):
    pass


class DigitizerTimeoutError(DigitizerError, TimeoutError):
    pass


class DigitizerQuietError(DigitizerTimeoutError):
    """The bus went quiet in the middle of a burst."""


class DigitizerBusError(DigitizerError):
    """Error frames or bus-off on the CAN bus."""


@dataclass(frozen=True)
class DigitizerSettings:
    interface: str = "virtual"
    channel: str = "uscald"
    bitrate: int = 1_000_000
    watchdog_s: float = 0.25
    request_timeout_s: float = 0.5
    error_frames_tolerated: int = 8


@dataclass
class Burst:
    results: list[GateResult]
    missing: int  # pulses fired whose GateResult never arrived
    repeated: int  # counters seen again or out of order
    quiet_tail: bool = False  # the burst ended in silence: its last frames were lost


@dataclass
class BusCounters:
    frames: int = 0
    gate_results: int = 0
    missing: int = 0
    repeated: int = 0
    bad_frames: int = 0
    error_frames: int = 0
    last_frame_at: float = 0.0
    bus_errors: list[str] = field(default_factory=list)


class _Handoff(can.Listener):
    """Runs in the Notifier's thread: hand frames to the loop, do nothing else.

    Frames go into a deque; the loop is woken only when it is not already due to drain
    it, and drains BATCH_S after the first frame of a batch, so a saturated bus costs a
    wake-up every BATCH_S (about 16 frames at 8,000 frames/s), not one per frame.
    """

    BATCH_S = 0.002

    def __init__(self, loop: asyncio.AbstractEventLoop,
                 drain: Callable[[list[can.Message | Exception]], None]) -> None:
        self.loop = loop
        self.drain = drain
        self.pending: deque[can.Message | Exception] = deque()
        self._scheduled = False
        self._lock = threading.Lock()

    def _push(self, item: can.Message | Exception) -> None:
        with self._lock:
            self.pending.append(item)
            if self._scheduled:
                return
            self._scheduled = True
        self.loop.call_soon_threadsafe(self.loop.call_later, self.BATCH_S, self._run)

    def _run(self) -> None:
        with self._lock:
            items = list(self.pending)
            self.pending.clear()
            self._scheduled = False
        self.drain(items)

    def on_message_received(self, msg: can.Message) -> None:
        self._push(msg)

    def on_error(self, exc: Exception) -> None:
        self._push(exc)


class Digitizer:
    def __init__(self, settings: DigitizerSettings | None = None,
                 bus: can.BusABC | None = None) -> None:
        self.settings = settings or DigitizerSettings()
        self._own_bus = bus is None
        self.bus = bus
        self.counters = BusCounters()
        self._notifier: can.Notifier | None = None
        self._results: asyncio.Queue[GateResult] = asyncio.Queue()
        self._acks: asyncio.Queue[GateConfigAck] = asyncio.Queue()
        self._last_counter: int | None = None
        self._gate_id = frame_id("GateResult")
        self._ack_id = frame_id("GateConfigAck")

    @property
    def where(self) -> str:
        return f"digitizer on {self.settings.interface}:{self.settings.channel}"

    async def start(self) -> None:
        s = self.settings
        if self.bus is None:
            try:
                self.bus = can.Bus(interface=s.interface, channel=s.channel, bitrate=s.bitrate)
            except (can.CanError, OSError, ValueError) as exc:
                raise DigitizerError(f"{self.where}: cannot open the bus: {exc}") from None
        loop = asyncio.get_running_loop()
        self._notifier = can.Notifier(self.bus, [_Handoff(loop, self._drain)], timeout=0.1,
                                      loop=loop)

    async def close(self) -> None:
        if self._notifier is not None:
            # Notifier.stop() joins its thread for up to its timeout (1 s): off the loop.
            await asyncio.to_thread(self._notifier.stop)
        if self._own_bus and self.bus is not None:
            self.bus.shutdown()

    # ------------------------------------------------------------ frames
    def _drain(self, items: list[can.Message | Exception]) -> None:
        for item in items:
            if isinstance(item, Exception):
                self.counters.bus_errors.append(str(item))
                log.warning("%s: bus error: %s", self.where, item)
                continue
            try:
                self.handle(item)
            except Exception:  # the reader must outlive any frame: log it, keep reading
                self.counters.bad_frames += 1
                log.exception("%s: frame handling failed", self.where)

    def handle(self, msg: can.Message) -> None:
        c = self.counters
        c.frames += 1
        c.last_frame_at = time.monotonic()
        if msg.is_error_frame:
            c.error_frames += 1
            return
        try:
            if msg.arbitration_id == self._gate_id:
                self._gate_result(GateResult.decode(bytes(msg.data)))
            elif msg.arbitration_id == self._ack_id:
                self._acks.put_nowait(GateConfigAck.decode(bytes(msg.data)))
        except (ValueError, KeyError, struct.error, cantools.database.DecodeError) as exc:
            c.bad_frames += 1
            log.warning("%s: bad frame 0x%x %s: %s", self.where, msg.arbitration_id,
                        bytes(msg.data).hex(), exc)

    def _gate_result(self, r: GateResult) -> None:
        c = self.counters
        c.gate_results += 1
        if self._last_counter is not None:
            gap = (r.pulse_counter - self._last_counter - 1) & 0xFFFF
            if gap >= 0x8000:  # behind the last one: repeated or out of order
                c.repeated += 1
                return
            c.missing += gap
        self._last_counter = r.pulse_counter
        self._results.put_nowait(r)

    def _send(self, name: str, data: bytes) -> None:
        assert self.bus is not None
        try:
            self.bus.send(can.Message(arbitration_id=frame_id(name), data=data,
                                      is_extended_id=False), timeout=0.1)
        except can.CanError as exc:
            raise DigitizerBusError(f"{self.where}: cannot send {name}: {exc}") from None

    def _check_bus(self) -> None:
        c = self.counters
        if c.error_frames > self.settings.error_frames_tolerated or c.bus_errors:
            raise DigitizerBusError(
                f"{self.where}: {c.error_frames} error frames"
                + (f", {c.bus_errors[-1]}" if c.bus_errors else "") + ": bus not healthy")

    # ---------------------------------------------------------- requests
    async def configure_gate(self, cfg: GateConfig) -> GateConfig:
        """Send the gate set-up and check that the digitizer applied exactly that."""
        try:
            raw = cfg.encode()
        except cantools.database.EncodeError as exc:
            raise DigitizerError(f"{self.where}: gate configuration: {exc}") from None
        while not self._acks.empty():
            self._acks.get_nowait()
        self._send("GateConfig", raw)
        try:
            ack = await asyncio.wait_for(self._acks.get(), self.settings.request_timeout_s)
        except TimeoutError:
            raise DigitizerTimeoutError(
                f"{self.where}: no GateConfigAck within {self.settings.request_timeout_s} s"
            ) from None
        if ack.status != AckStatus.OK:
            raise DigitizerError(f"{self.where}: gate configuration refused: {ack.status.name}")
        want = GateConfig.decode(raw)  # the values as the DBC's scaling carries them
        if ack.applied != want:
            raise DigitizerError(f"{self.where}: gate applied as {ack.applied}, sent {want}")
        return ack.applied

    async def acquire(self, count: int) -> Burst:
        """Fire `count` pulses and collect their gate results.

        Lost frames are counted, never filled in: inside the burst by the gaps of the
        pulse counter, at its end by the count asked for (a burst whose last frames are
        lost ends in silence: `quiet_tail`, and `missing` includes them). A burst in
        which no frame at all arrives within the watchdog time fails.
        """
        if not 0 < count <= 65535:
            raise DigitizerError(f"pulse count {count}: must be 1..65535")
        self._check_bus()
        while not self._results.empty():
            self._results.get_nowait()
        missing0, repeated0 = self.counters.missing, self.counters.repeated
        self._send("Control", Control(Command.ACQUIRE, count).encode())
        got: list[GateResult] = []
        while len(got) + (self.counters.missing - missing0) < count:
            try:
                got.append(await asyncio.wait_for(self._results.get(), self.settings.watchdog_s))
            except TimeoutError:
                with contextlib.suppress(DigitizerError):
                    self._send("Control", Control(Command.STOP).encode())
                if not got:
                    raise DigitizerQuietError(
                        f"{self.where}: bus quiet for {self.settings.watchdog_s} s after "
                        f"0 of {count} gate results") from None
                tail = count - len(got) - (self.counters.missing - missing0)
                self.counters.missing += tail
                log.warning("%s: burst ended quiet, last %d of %d gate results lost",
                            self.where, tail, count)
                return Burst(got, count - len(got), self.counters.repeated - repeated0, True)
            self._check_bus()
        return Burst(got, self.counters.missing - missing0, self.counters.repeated - repeated0)

    async def read_ascan(self, timeout_s: float = 2.0) -> tuple[int, float, Array]:
        """The last A-scan: (pulse counter, time of its first sample in ns, samples)."""
        assert self.bus is not None and self._notifier is not None
        # The ISO-TP stack listens only while an A-scan is read: its threads see every
        # frame on the bus, which would cost the gate-result reader a tenth of a core.
        stack = isotp.NotifierBasedCanStack(
            self.bus, self._notifier,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=ISOTP_TX_ID,
                                  rxid=ISOTP_RX_ID),
            params={"blocking_send": False, "tx_data_min_length": 8},
        )
        stack.start()
        try:
            self._send("Control", Control(Command.SEND_ASCAN).encode())
            payload = await asyncio.to_thread(stack.recv, True, timeout_s)
        finally:
            await asyncio.to_thread(stack.stop)
        if payload is None:
            raise DigitizerTimeoutError(f"{self.where}: no A-scan within {timeout_s} s")
        counter, n, t0 = struct.unpack_from("<IHf", payload)
        samples = np.frombuffer(payload, dtype="<i2", count=n, offset=10).astype(float)
        return counter, float(t0), samples
