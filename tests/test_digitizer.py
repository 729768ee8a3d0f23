"""Digitizer over CAN: the real client against the emulator on python-can virtual buses,
directly and through the faulty relay."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import threading
from collections.abc import AsyncIterator, Callable

import can
import numpy as np
import pytest
from conftest import eventually
from fakes.faulty_can import CountingVirtualBus, FaultyCanRelay, relayed_digitizer

from uscald.acoustics import water_path_mm
from uscald.devices.digitizer import (
    Burst,
    Digitizer,
    DigitizerBusError,
    DigitizerError,
    DigitizerQuietError,
    DigitizerSettings,
)
from uscald.protocols.digitizer_can import (
    AckStatus,
    Command,
    Control,
    GateConfig,
    GateConfigAck,
    GateResult,
    GateStatus,
    database,
    frame_id,
)
from uscald.sim.clock import SimClock
from uscald.sim.digitizer import DigitizerEmulator
from uscald.sim.echo import echo_geometry
from uscald.sim.world import CellWorld

_ids = itertools.count()


def at_normal(world: CellWorld, face: int = 2) -> None:
    """Put the world's arm at normal incidence on a face (as an echo search would)."""
    from uscald.sim.twin import GeometricTwin

    twin = GeometricTwin(world.robot, world.truth, world.noise, 0)
    from uscald.config import load_cell

    q = np.array(load_cell().teach[face].joints_deg)
    world.arm.encoders_deg = twin.teach(q, face)


@pytest.fixture
async def rig(robot, cell) -> AsyncIterator[tuple]:  # type: ignore[no-untyped-def,type-arg]
    n = next(_ids)
    dev, host = f"dig-dev-{n}", f"dig-host-{n}"
    relay = FaultyCanRelay(dev, host, seed=n)
    world = CellWorld.build(robot, cell, seed=2, noise="realistic")
    at_normal(world)
    dev_bus = CountingVirtualBus(dev)
    emu = DigitizerEmulator(world, dev_bus)
    await emu.start()
    # the watchdog in the device's time while frames are on their way, real time once
    # the bus is quiet (relayed_digitizer)
    host_bus = CountingVirtualBus(host)
    client = relayed_digitizer(relay, DigitizerSettings(channel=host, watchdog_s=0.3),
                               host_bus, world, dev_bus)
    await client.start()
    yield world, emu, client, relay
    # at once: each stop waits out its reader's receive timeout (0.22 s in a row)
    await asyncio.gather(client.close(), emu.close(), asyncio.to_thread(relay.close))
    emu.bus.shutdown()
    host_bus.shutdown()


async def test_gate_config_round_trip(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    cfg = GateConfig(30_000.0, 150_000.0, 12.5, 4)
    assert await client.configure_gate(cfg) == cfg
    assert emu.config == cfg
    with pytest.raises(DigitizerError, match=r'"Averaging" value greater than or equal to 1'):
        await client.configure_gate(GateConfig(30_000.0, 150_000.0, 12.5, 0))
    # the device checks too: a frame built without the DBC's range check is refused (sent
    # in the client's session, so that the client takes the answer for its own)
    m = database().get_message_by_name("GateConfig")
    raw = m.encode({"GateStart": 30_000.0, "GateWidth": 150_000.0, "Threshold": 12.5,
                    "Averaging": 0, "Session": client.session}, strict=False)
    other_host = can.Bus(interface="virtual", channel=client.settings.channel)
    other_host.send(can.Message(arbitration_id=m.frame_id, data=raw, is_extended_id=False))
    other_host.shutdown()
    # an ack nobody waits for is kept as the last one, not queued
    await eventually(lambda: client.last_ack is not None
                     and client.last_ack.status != AckStatus.OK, "the device's answer")
    assert client.last_ack is not None and client.last_ack.status == AckStatus.BAD_VALUE
    assert emu.config == cfg
    # the gate in force is the one this client configured: its bursts run
    assert len((await client.acquire(5)).results) == 5


async def test_burst_measures_the_water_path(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    burst = await client.acquire(64)
    assert len(burst.results) == 64 and burst.missing == 0 and burst.repeated == 0
    assert {r.status for r in burst.results} == {GateStatus.ECHO}
    counters = [r.pulse_counter for r in burst.results]
    assert counters == list(range(counters[0], counters[0] + 64))
    geo = echo_geometry(world.truth_robot, world.truth.mount, world.truth.block,
                        world.true_joints_rad())
    assert geo is not None
    tof_s = np.array([r.time_of_flight_ns for r in burst.results]) * 1e-9
    L = water_path_mm(tof_s, world.truth.water_temperature_c)
    # 40 dB SNR and 0.3 ns of jitter: a few micrometres per pulse, no bias
    assert abs(L.mean() - geo.water_path_mm) < 0.003  # mm
    assert L.std() < 0.01


async def test_echo_falls_6_db_at_half_a_degree(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    a0 = np.mean([r.amplitude_pct for r in (await client.acquire(16)).results])
    world.arm.encoders_deg = world.arm.encoders_deg + np.array([0, 0, 0, 0, 0.5, 0])
    a1 = np.mean([r.amplitude_pct for r in (await client.acquire(16)).results])
    drop_db = 20 * np.log10(a0 / a1)
    assert 4.0 < drop_db < 9.0


async def test_gain_comes_from_the_pulser(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    a0 = np.mean([r.amplitude_pct for r in (await client.acquire(8)).results])
    world.pulser["GN"] = "14.0"
    a1 = np.mean([r.amplitude_pct for r in (await client.acquire(8)).results])
    assert 20 * np.log10(a0 / a1) == pytest.approx(6.0, abs=0.3)


async def test_ascan_over_isotp(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    r = (await client.acquire(1)).results[0]
    counter, t0, samples = await client.read_ascan()
    assert counter == r.pulse_counter and len(samples) == 2000
    t_peak = t0 + np.argmax(np.abs(samples)) * 10.0
    assert abs(t_peak - r.time_of_flight_ns) < 100.0  # within half a period of 5 MHz


async def test_dropped_frames_are_counted_not_filled(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    relay.drop_probability = 0.1
    for _ in range(5):  # some bursts lose their last frames too: counted all the same
        dropped0 = relay.dropped
        burst = await client.acquire(200)
        assert len(burst.results) + burst.missing == 200
        assert burst.missing == relay.dropped - dropped0 > 0
        assert len({r.pulse_counter for r in burst.results}) == len(burst.results)


async def test_repeated_counters_are_counted(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    relay.repeat_probability = 0.2
    burst = await client.acquire(100)
    assert burst.repeated == relay.repeated > 0
    assert len(burst.results) == 100 and burst.missing == 0


async def test_error_frames_fail_the_burst_then_the_count_starts_again(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    relay.error_frames(10)
    while client.counters.error_frames < 10:
        await asyncio.sleep(0.005)
    with pytest.raises(DigitizerBusError, match="10 error frames"):
        await client.acquire(10)
    assert len((await client.acquire(10)).results) == 10


async def test_a_silent_bus_fails_the_burst_by_the_watchdog_then_recovers(rig) -> None:  # type: ignore[no-untyped-def]
    """Another node goes bus-off: nothing passes, nothing is raised, only the watchdog
    can tell. (A bus-off of our own controller, CanOperationError on send, is in
    test_digitizer_faults.py.)"""
    world, emu, client, relay = rig
    relay.go_bus_off()
    with pytest.raises(DigitizerQuietError, match=r"bus quiet for 0\.3 s after 0 of 10"):
        await client.acquire(10)
    relay.bus_off = False  # the bus recovers: the next burst works
    assert len((await client.acquire(10)).results) == 10


async def test_no_frame_lost_in_a_long_burst(rig) -> None:  # type: ignore[no-untyped-def]
    """Frames reach the loop through python-can's own Notifier(loop=), which calls a
    plain listener there (no coroutine listener whose task could be collected)."""
    world, emu, client, relay = rig
    assert client._notifier is not None and client._notifier._loop is not None
    (listener,) = client._notifier.listeners
    assert isinstance(listener, can.Listener)
    burst = await client.acquire(3000)
    assert len(burst.results) == 3000 and burst.missing == 0


async def test_garbage_frames_are_counted_and_survived(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    gate_id = database().get_message_by_name("GateResult").frame_id
    relay.host_side.send(can.Message(arbitration_id=gate_id, data=b"\x01", is_extended_id=False))
    relay.host_side.send(can.Message(arbitration_id=0x281, data=b"\x07" * 8,
                                     is_extended_id=False))
    await eventually(lambda: client.counters.frames == 2, "the two frames handled")
    assert client.counters.bad_frames == 2
    assert len((await client.acquire(5)).results) == 5


async def test_a_second_burst_while_one_runs_is_refused(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, relay = rig
    first = asyncio.create_task(client.acquire(64))
    await asyncio.sleep(0)
    with pytest.raises(DigitizerError, match=r"acquire\(8\) while a burst of 64 is running"):
        await client.acquire(8)
    assert len((await first).results) == 64


async def test_a_burst_cancelled_midway_is_stopped_before_the_next_request(rig) -> None:  # type: ignore[no-untyped-def]
    """A run cancelled while a burst fires (the operator's Ctrl-C, a check cancelled) leaves
    the device firing: the next gate configuration is not refused BUSY, and the next burst
    takes none of the cancelled one's frames (its pulses consecutive, all of them)."""
    world, emu, client, relay = rig
    cfg = GateConfig(30_000.0, 150_000.0, 12.5, 1)
    await client.configure_gate(cfg)
    first = asyncio.create_task(client.acquire(5000))
    await eventually(lambda: client.counters.frames >= 10, "the burst firing")
    first.cancel()
    with pytest.raises(asyncio.CancelledError):
        await first
    assert await client.configure_gate(cfg) == cfg
    burst = await client.acquire(20)
    assert len(burst.results) == 20 and burst.missing == 0 and burst.repeated == 0
    counters = [r.pulse_counter for r in burst.results]
    assert counters == list(range(counters[0], counters[0] + 20))
    # and an acquire right after a cancel, with no gate configured in between
    second = asyncio.create_task(client.acquire(5000))
    await eventually(lambda: emu.counter > counters[-1] + 10, "the second burst firing")
    second.cancel()
    with pytest.raises(asyncio.CancelledError):
        await second
    again = await client.acquire(20)
    assert len(again.results) == 20 and again.missing == 0


async def test_gate_refused_or_applied_otherwise_fails_count_out_of_range_refused(rig) -> None:  # type: ignore[no-untyped-def]
    """configure_gate's checks of the device's answer, and acquire's bounds on the count
    (16 bits on the wire), each with the request's answer stood in for (mutation testing,
    issue 21: none had a test; the emulator never answers so)."""
    world, emu, client, relay = rig
    cfg = GateConfig(30_000.0, 150_000.0, 12.5, 4)
    other = GateConfig(30_000.0, 150_000.0, 12.5, 8)
    for ack, what in ((GateConfigAck(AckStatus.BUSY, cfg, client.session),
                       r"gate configuration .* refused: BUSY"),
                      (GateConfigAck(AckStatus.OK, other, client.session),
                       r"gate applied as .*averaging=8.*, sent .*averaging=4")):
        async def answer(raw: bytes, timeout_s: float | None = None,
                         want: GateConfig | None = None,
                         ack: GateConfigAck = ack) -> GateConfigAck:
            return ack

        client._gate_request = answer
        with pytest.raises(DigitizerError, match=what):
            await client.configure_gate(cfg)
    for count in (0, 65536):
        with pytest.raises(DigitizerError, match=rf"pulse count {count}: must be 1\.\.65535"):
            await client.acquire(count)
    fired: list[tuple[int, bool]] = []

    async def burst(count: int, stamped: bool = False) -> Burst:
        fired.append((count, stamped))
        return Burst([], count, 0)

    client._burst = burst
    assert (await client.acquire(65535, stamped=True)).missing == 65535
    assert fired == [(65535, True)]


def test_cantools_choices_are_not_strings() -> None:
    """The trap our decoder avoids: cantools' choice values are NamedSignalValue."""
    raw = GateResult(1, 50.0, 1000.0, GateStatus.ECHO).encode()
    plain = database().get_message_by_name("GateResult").decode(raw)
    assert not isinstance(plain["GateStatus"], str)
    assert GateResult.decode(raw).status is GateStatus.ECHO


class _LoopWitnessBus(CountingVirtualBus):
    """A bus whose reader, once `witness` is set, returns from its receive only after the
    loop has run a callback it hands the loop; the callback notes whether the reader's
    Notifier was still stopping then (still registered: python-can unregisters it as
    stop() returns). Stopping joins this reader, so a close() that stopped it on the
    loop would let the loop run only after the join gave up, with the Notifier gone."""

    def __init__(self, channel: str) -> None:
        super().__init__(channel)
        self.witness: asyncio.AbstractEventLoop | None = None
        self.ran_while_stopping: bool | None = None
        self._ran = threading.Event()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        got = super()._recv_internal(timeout)
        if self.witness is not None and not self._ran.is_set():
            self.witness.call_soon_threadsafe(self._note)
            self._ran.wait(30.0)  # the deadline only catches a hang
        return got

    def _note(self) -> None:
        self.ran_while_stopping = bool(can.Notifier.find_instances(self))
        self._ran.set()


async def test_close_does_not_block_the_loop() -> None:
    """Notifier.stop() joins its receive thread (up to its receive timeout, 0.1 s); the
    client keeps that off the loop: the loop runs while the reader is being stopped.
    The mutant (`self._notifier.stop()` on the loop) blocks the loop until the join
    gives up (5 s), and the witness sees the Notifier already gone. A state, not a time:
    no threshold a loaded machine can cross."""
    bus = _LoopWitnessBus(f"close-{next(_ids)}")
    client = Digitizer(DigitizerSettings(channel=bus.channel_id), bus=bus)
    await client.start()
    bus.witness = asyncio.get_running_loop()
    await client.close()
    bus.shutdown()
    assert bus.ran_while_stopping is True


async def test_over_udp_multicast(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The interface the procedure uses between processes, chosen by name: python-can
    reads it in the loop (a file descriptor, no thread). Needs msgpack (python-can's
    `multicast` extra)."""
    pytest.importorskip("msgpack")
    from can.interfaces.udp_multicast import UdpMulticastBus

    group = UdpMulticastBus.DEFAULT_GROUP_IPv4
    world = CellWorld.build(robot, cell, seed=2, noise="realistic")
    at_normal(world)
    emu = DigitizerEmulator(world, can.Bus(interface="udp_multicast", channel=group))
    await emu.start()
    # nothing lost on the loopback: a watchdog a loaded machine cannot outlast
    client = Digitizer(DigitizerSettings(interface="udp_multicast", channel=group,
                                         watchdog_s=10.0))
    await client.start()
    try:
        for n in (4, 16, 8):
            burst = await client.acquire(n)
            assert len(burst.results) == n and burst.missing == 0
        cfg = GateConfig(30_000.0, 150_000.0, 12.5, 4)
        assert await client.configure_gate(cfg) == cfg
        counter, t0, samples = await client.read_ascan()
        assert counter == emu.counter and len(samples) == 2000
    finally:
        await client.close()
        await emu.close()
        emu.bus.shutdown()


@contextlib.asynccontextmanager
async def raw_frames(robot, cell, seed: int = 2, real_time: bool = False  # type: ignore[no-untyped-def]
                     ) -> AsyncIterator[tuple[DigitizerEmulator, Callable[[str, bytes], None],
                                              can.AsyncBufferedReader]]:
    """The emulator on a virtual bus and a host that sends frames by hand: (emulator,
    send(message name, data), the host's reader of every frame on the bus)."""
    ch = f"dig-raw-{next(_ids)}"
    world = CellWorld.build(robot, cell, seed=seed, noise="realistic")
    if real_time:
        world.clock = SimClock(1.0)  # a pulse period is 1 ms of the wall's
    at_normal(world)
    emu = DigitizerEmulator(world, can.Bus(interface="virtual", channel=ch))
    await emu.start()
    host = can.Bus(interface="virtual", channel=ch)
    reader = can.AsyncBufferedReader()
    notifier = can.Notifier(host, [reader], loop=asyncio.get_running_loop())

    def send(name: str, data: bytes) -> None:
        host.send(can.Message(arbitration_id=frame_id(name), data=data, is_extended_id=False))

    try:
        yield emu, send, reader
    finally:
        await asyncio.to_thread(notifier.stop)
        await emu.close()
        emu.bus.shutdown()
        host.shutdown()


async def test_stop_ends_a_burst_at_once_and_its_frames_come_before_the_answer_behind_it(
        robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The emulator against DIGITIZER.md, frames sent by hand: STOP, GateConfig and
    ACQUIRE back to back in a running burst. The GateConfig is answered OK (not BUSY),
    every GateResult of the stopped burst comes before that answer, and the ACQUIRE fires
    its pulses, consecutive from where the stopped burst ended."""
    HANG_S = 30.0  # the waits only catch a hang: the frames come, however late
    gate_id, ack_id = frame_id("GateResult"), frame_id("GateConfigAck")
    async with raw_frames(robot, cell) as (emu, send, reader):
        send("Control", Control(Command.ACQUIRE, 1000).encode())
        first = await asyncio.wait_for(reader.get_message(), HANG_S)
        assert first.arbitration_id == gate_id
        send("Control", Control(Command.STOP).encode())
        send("GateConfig", emu.config.encode())
        send("Control", Control(Command.ACQUIRE, 5).encode())
        before, after, ack = [GateResult.decode(bytes(first.data))], [], None
        while len(after) < 5:
            msg = await asyncio.wait_for(reader.get_message(), HANG_S)
            if msg.arbitration_id == ack_id:
                ack = GateConfigAck.decode(bytes(msg.data))
            elif msg.arbitration_id == gate_id:
                (before if ack is None else after).append(GateResult.decode(bytes(msg.data)))
        assert ack is not None and ack.status == AckStatus.OK
        counters = [r.pulse_counter for r in before + after]
        assert counters == list(range(1, len(counters) + 1))
        assert len(before) < 1000 and emu.counter == len(counters)


@pytest.mark.parametrize("seed", range(20))
async def test_a_burst_ends_with_its_last_gate_result(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    """The emulator against DIGITIZER.md, in real time: a GateConfig sent the moment a
    burst's last GateResult arrives is answered OK, not BUSY (it slept a pulse period
    after the last pulse, and a check's next gate, set at once, was refused)."""
    HANG_S = 30.0  # the waits only catch a hang
    gate_id, ack_id = frame_id("GateResult"), frame_id("GateConfigAck")
    async with raw_frames(robot, cell, seed, real_time=True) as (emu, send, reader):
        for _ in range(3):
            send("Control", Control(Command.ACQUIRE, 4).encode())
            got = 0
            while got < 4:
                msg = await asyncio.wait_for(reader.get_message(), HANG_S)
                got += msg.arbitration_id == gate_id
            send("GateConfig", emu.config.encode())
            while (msg := await asyncio.wait_for(reader.get_message(), HANG_S)
                   ).arbitration_id != ack_id:
                pass
            assert GateConfigAck.decode(bytes(msg.data)).status == AckStatus.OK
