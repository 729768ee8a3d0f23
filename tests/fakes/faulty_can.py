"""A CAN relay between two python-can virtual channels that drops frames, repeats them
(repeated pulse counters), raises error frames, stalls (frames held back, in order) and
goes bus-off; a virtual bus whose controller fails as a real one does
(CanOperationError on send or receive); and the digitizer client's watchdog clock for
a test, which stands still while frames are on their way (BusQuietClock). Seeded."""

from __future__ import annotations

import asyncio
import random
import threading
import time
from collections.abc import Callable
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from uscald.devices.digitizer import BusCounters, Digitizer, DigitizerSettings
from uscald.protocols.digitizer_can import Command, Control, frame_id
from uscald.sim.world import CellWorld

_GATE_ID = frame_id("GateResult")
_ACK_ID = frame_id("GateConfigAck")
_CONTROL_ID = frame_id("Control")


class CountingVirtualBus(VirtualBus):
    """A virtual bus that counts the frames it puts on its channel (from any thread)."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.sent = 0
        self._count_lock = threading.Lock()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        with self._count_lock:  # counted before it is on its way: never seen uncounted
            self.sent += 1
        try:
            super().send(msg, timeout)
        except BaseException:
            with self._count_lock:
                self.sent -= 1
            raise


class FaultyCanRelay:
    def __init__(self, device_channel: str, host_channel: str, seed: int = 0) -> None:
        self.device_side = CountingVirtualBus(device_channel)
        self.host_side = CountingVirtualBus(host_channel)
        self.rng = random.Random(seed)
        self.drop_probability = 0.0
        self.repeat_probability = 0.0
        self.error_probability = 0.0  # an error frame before a forwarded frame
        self.bus_off = False
        # Once, after that many error frames: the path to the host stalls for stall_s, the
        # device's frames waiting in order (a loaded host reading late, a full socket buffer)
        self.stall_after_error_frames: int | None = None
        self.stall_s: float | None = 0.0
        # Once: the next GateConfigAck (and all behind it, in order) held back this long,
        # as a host too busy to read its socket (a late answer, not a lost one)
        self.hold_next_ack_s = 0.0
        self.acks_held = 0
        # The next that many bursts (True: one): every GateResult dropped from an ACQUIRE
        # to the STOP after it (a burst that goes quiet: the client's watchdog ends it and
        # sends STOP)
        self.lose_next_burst: int = 0
        self.bursts_lost = 0
        # The next that many ACQUIREs dropped on their way to the device (it never fires)
        self.lose_next_acquire = 0
        self.acquires_lost = 0
        self._losing = False
        self.dropped = 0
        self.repeated = 0
        self.error_frames_sent = 0
        # pulse counters of the GateResults passed to the host, and of those dropped
        self.forwarded: list[int] = []
        self.lost: list[int] = []
        # the bus's work in hand, for busy(): the host's frames taken (relayed or not), and
        # the GateResults still due of the last ACQUIRE relayed (none after a STOP)
        self.from_host = 0
        self.from_device = 0
        self.pulses_due = 0
        # a stall held until release_stall() (stall_s None): an event that comes late by
        # the test's doing, not by a time that a loaded machine may outlast
        self._stall_released = threading.Event()
        self._lock = threading.Lock()
        self._notifiers = [
            can.Notifier(self.device_side, [self._to_host], timeout=0.05),
            can.Notifier(self.host_side, [self._to_device], timeout=0.05),
        ]

    def _to_host(self, msg: can.Message) -> None:
        gate = msg.arbitration_id == _GATE_ID and len(msg.data) >= 2
        with self._lock:
            try:
                self._relay_to_host(msg, gate)
            finally:
                self.from_device += 1
                if gate and self.pulses_due > 0:
                    self.pulses_due -= 1  # relayed or not, it is no longer due

    def _relay_to_host(self, msg: can.Message, gate: bool) -> None:
        """Under self._lock."""
        if self.bus_off:
            return
        counter = int.from_bytes(msg.data[:2], "little") if gate else -1
        if gate and self._losing:
            self.dropped += 1
            self.lost.append(counter)
            return
        if self.rng.random() < self.drop_probability:
            self.dropped += 1
            if gate:
                self.lost.append(counter)
            return
        if msg.arbitration_id == _ACK_ID and self.hold_next_ack_s > 0:
            hold, self.hold_next_ack_s = self.hold_next_ack_s, 0.0
            self.acks_held += 1
            time.sleep(hold)  # this thread forwards all: the rest wait
        if self.rng.random() < self.error_probability:
            self._error_frame()
            if self.error_frames_sent == self.stall_after_error_frames:
                self._stall()  # this thread forwards all: the rest wait
        self.host_side.send(msg)
        if gate:
            self.forwarded.append(counter)
        if self.rng.random() < self.repeat_probability:
            self.repeated += 1
            self.host_side.send(msg)

    def _to_device(self, msg: can.Message) -> None:
        try:
            if msg.arbitration_id == _CONTROL_ID:
                with self._lock:
                    ctl = Control.decode(bytes(msg.data))
                    if ctl.command == Command.ACQUIRE and self.lose_next_acquire:
                        self.lose_next_acquire -= 1
                        self.acquires_lost += 1
                        return  # (counted in from_host: taken, not relayed)
                    if ctl.command == Command.ACQUIRE and self.lose_next_burst:
                        self.lose_next_burst, self._losing = self.lose_next_burst - 1, True
                        self.bursts_lost += 1
                    elif ctl.command == Command.STOP:
                        self._losing = False
                    if not self.bus_off and ctl.command in (Command.ACQUIRE, Command.STOP):
                        self.pulses_due = ctl.count if ctl.command == Command.ACQUIRE else 0
            if not self.bus_off:
                self.device_side.send(msg)
        finally:
            self.from_host += 1  # once it is relayed: in hand until then

    def _stall(self) -> None:
        if self.stall_s is None:
            self._stall_released.wait(30.0)  # the deadline only catches a test that hangs
        else:
            time.sleep(self.stall_s)

    def release_stall(self) -> None:
        self._stall_released.set()

    def in_flight(self, host_bus: CountingVirtualBus, device_bus: CountingVirtualBus,
                  host: BusCounters) -> bool:
        """Frames on their way between the client (on `host_bus`, `host` its counters)
        and the device (on `device_bus`): sent, and not yet taken here, or not yet
        handled by the client (counters.frames counts every frame it handles)."""
        return (host_bus.sent > self.from_host or device_bus.sent > self.from_device
                or self.host_side.sent > host.frames)

    def _error_frame(self) -> None:
        self.error_frames_sent += 1
        self.host_side.send(can.Message(is_error_frame=True, arbitration_id=0, data=b""))

    def error_frames(self, n: int) -> None:
        with self._lock:
            for _ in range(n):
                self._error_frame()

    def go_bus_off(self) -> None:
        """Nothing passes any more, after one last error frame, as a controller going
        bus-off looks from the other nodes."""
        self.error_frames(1)
        self.bus_off = True

    def close(self) -> None:
        self.release_stall()
        for n in self._notifiers:
            n.stop(timeout=0.2)
        self.device_side.shutdown()
        self.host_side.shutdown()


class FailingVirtualBus(CountingVirtualBus):
    """A virtual bus whose controller fails as socketcan's does: with `send_error` set,
    send raises it (bus-off is ENETDOWN, a full queue ENOBUFS: CanOperationError); with
    `queue_full`, send waits its whole timeout for room, then fails (ENOBUFS); with
    `fail_recv`, the receive after the next `after` frames raises (the interface went
    down), which ends the Notifier's thread. With `witness` (a loop) set, a send waiting
    for room also waits for that loop to run a callback it hands it, which notes whether
    the send was still waiting then (`loop_ran_while_waiting`): a send made on the loop
    would let it run only after it failed."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        super().__init__(channel, **kwargs)
        self.send_error: can.CanError | None = None
        self.queue_full = False
        self.witness: asyncio.AbstractEventLoop | None = None
        self.loop_ran_while_waiting: bool | None = None
        self._waiting = False
        self.recv_error: can.CanError | None = None
        self._frames_before_error = 0

    def fail_recv(self, exc: can.CanError, after: int = 0) -> None:
        self._frames_before_error = after
        self.recv_error = exc

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.send_error is not None:
            raise self.send_error
        if self.queue_full:
            self._waiting = True
            try:
                if self.witness is not None:
                    ran = threading.Event()
                    self.witness.call_soon_threadsafe(self._note_waiting, ran)
                    ran.wait(30.0)  # the deadline only catches a hang
                time.sleep(timeout or 0.0)  # socketcan: select() for room, up to the timeout
            finally:
                self._waiting = False
            raise can.CanOperationError("Transmit buffer full", 105)
        super().send(msg, timeout)

    def _note_waiting(self, ran: threading.Event) -> None:
        self.loop_ran_while_waiting = self._waiting
        ran.set()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.recv_error is not None and self._frames_before_error <= 0:
            exc, self.recv_error = self.recv_error, None
            raise exc
        msg, filtered = super()._recv_internal(timeout)
        if msg is not None:
            self._frames_before_error -= 1
        return msg, filtered


class BusQuietClock:
    """The digitizer client's watchdog clock in a test (`Digitizer(clock=)`). It stands
    still while frames are on their way (`in_flight()`); while none is but the device is
    still firing (`firing()`: pulses of the burst due), it follows the emulated cell's
    modelled time (`modelled()`: a pulse period per pulse, as a real digitizer takes);
    once the bus is quiet, real time. A loaded machine delays frames, so a burst ends
    quiet only once nothing more can come, after the watchdog's time as on an idle
    machine; and a watchdog counted from the burst's start still sees a long burst's
    modelled time go by. Only the loop calls it. Held at most `hang_s` in a row: a
    miscount fails the test instead of hanging it."""

    def __init__(self, modelled: Callable[[], float],
                 in_flight: Callable[[], bool] = lambda: False,
                 firing: Callable[[], bool] = lambda: False, hang_s: float = 30.0) -> None:
        self.modelled = modelled
        self.in_flight = in_flight
        self.firing = firing
        self.hang_s = hang_s
        self.held_s = 0.0  # wall time not counted, less the modelled time counted
        self._last = time.monotonic()
        self._last_modelled = modelled()
        self._since: float | None = None  # when the present busy spell began

    def __call__(self) -> float:
        t, m = time.monotonic(), self.modelled()
        flying = self.in_flight()
        if flying or self.firing():
            if self._since is None:
                self._since = self._last
            if t - self._since < self.hang_s:
                # since the last reading: nothing counts while frames are on their way,
                # the device's own time while it fires
                counted = 0.0 if flying else max(m - self._last_modelled, 0.0)
                self.held_s += (t - self._last) - counted
        else:
            self._since = None
        self._last, self._last_modelled = t, m
        return t - self.held_s


def relayed_digitizer(relay: FaultyCanRelay, settings: DigitizerSettings,
                      bus: CountingVirtualBus, world: CellWorld,
                      device_bus: CountingVirtualBus) -> Digitizer:
    """The client on the relay's host side (`bus`; the emulator on `device_bus`), its
    watchdog on a BusQuietClock on `world`'s modelled time."""
    clock = BusQuietClock(lambda: world.clock.now())
    client = Digitizer(settings, bus=bus, clock=clock)
    clock.in_flight = lambda: relay.in_flight(bus, device_bus, client.counters)
    clock.firing = lambda: relay.pulses_due > 0
    return client
