"""The digitizer client under bus faults, swept over seeds: the real client against the
emulator through the faulty relay (drops, repeats, error frames), and on a virtual bus
whose controller fails (CanOperationError on send, on receive)."""

from __future__ import annotations

import asyncio
import itertools
import random
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass

import can
import pytest
from fakes.faulty_can import (
    CountingVirtualBus,
    FailingVirtualBus,
    FaultyCanRelay,
    relayed_digitizer,
)
from test_digitizer import at_normal

from uscald.devices.digitizer import (
    Digitizer,
    DigitizerBusError,
    DigitizerQuietError,
    DigitizerSettings,
)
from uscald.protocols.digitizer_can import GateConfig
from uscald.sim.digitizer import DigitizerEmulator
from uscald.sim.world import CellWorld

_ids = itertools.count()
SEEDS = range(200, 220)


@dataclass
class Rig:
    world: CellWorld
    emu: DigitizerEmulator
    client: Digitizer
    relay: FaultyCanRelay
    host_bus: FailingVirtualBus


@asynccontextmanager
async def rig(robot, cell, seed: int) -> AsyncIterator[Rig]:  # type: ignore[no-untyped-def]
    n = next(_ids)
    dev, host = f"digf-dev-{n}", f"digf-host-{n}"
    relay = FaultyCanRelay(dev, host, seed=seed)
    world = CellWorld.build(robot, cell, seed=2, noise="realistic")
    at_normal(world)
    dev_bus = CountingVirtualBus(dev)
    emu = DigitizerEmulator(world, dev_bus)
    await emu.start()
    host_bus = FailingVirtualBus(host)
    # the watchdog in the device's time while frames are on their way, real time once
    # the bus is quiet (relayed_digitizer): a loaded machine delays frames, loses none
    client = relayed_digitizer(relay, DigitizerSettings(channel=host, watchdog_s=0.25),
                               host_bus, world, dev_bus)
    await client.start()
    try:
        yield Rig(world, emu, client, relay, host_bus)
    finally:
        # at once: each stop waits out its reader's receive timeout (0.22 s in a row)
        await asyncio.gather(client.close(), emu.close(), asyncio.to_thread(relay.close))
        emu.bus.shutdown()
        host_bus.shutdown()


@pytest.mark.parametrize("seed", SEEDS)
async def test_every_burst_accounts_for_every_pulse_and_keeps_every_frame_it_got(
        robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    """Drops, repeats and error frames at once. Each burst: received + missing = fired;
    its results are exactly the frames of its own pulses that the bus delivered (none
    lost on the host, none of another burst); repeats and error frames all counted."""
    rng = random.Random(seed)
    async with rig(robot, cell, seed) as r:
        r.relay.drop_probability = 0.1
        r.relay.repeat_probability = 0.1
        r.relay.error_probability = 0.05
        repeated = 0
        for i in range(9):
            if i == 8:  # the last burst repeats nothing: every repeat is seen before it ends
                r.relay.repeat_probability = 0.0
            count = rng.choice([4, 8, 12, 16, 30])
            first = r.emu.counter + 1
            fired = {(first + k) & 0xFFFF for k in range(count)}
            burst = await r.client.acquire(count)
            got = [x.pulse_counter for x in burst.results]
            assert r.emu.counter == (first + count - 1) & 0xFFFF
            assert len(got) + burst.missing == count
            assert len(set(got)) == len(got) and set(got) <= fired
            assert set(got) == fired & set(r.relay.forwarded)
            assert burst.missing == len(fired & set(r.relay.lost))
            repeated += burst.repeated
        c = r.client.counters
        assert c.repeated == r.relay.repeated  # in a burst, or between two
        assert repeated <= c.repeated
        assert c.error_frames == r.relay.error_frames_sent


@pytest.mark.parametrize("seed", SEEDS)
async def test_a_lost_tail_is_counted_once_and_the_next_burst_keeps_all_its_frames(
        robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    """Drops only, small bursts as the procedure fires them: the tail a burst loses is
    missing in that burst alone, never again in the next."""
    async with rig(robot, cell, seed) as r:
        r.relay.drop_probability = 0.15
        for _ in range(12):
            dropped0, first = r.relay.dropped, r.emu.counter + 1
            burst = await r.client.acquire(8)
            assert len(burst.results) + burst.missing == 8
            assert burst.missing == r.relay.dropped - dropped0
            assert all((x.pulse_counter - first) & 0xFFFF < 8 for x in burst.results)


async def test_a_burst_whose_acquire_is_lost_is_fired_again(
        robot, cell) -> None:  # type: ignore[no-untyped-def]
    """An ACQUIRE lost on its way (1 % of the frames lost: one burst in a hundred) fires
    nothing: the burst is fired again (the arm holds still, nothing of it was taken),
    counted, and comes back whole; lost on every attempt, it fails as before, saying
    how many attempts (issue 20's soak: such bursts used the run's re-measures up)."""
    async with rig(robot, cell, 200) as r:
        r.relay.lose_next_acquire = 1
        pulses = r.emu.pulses
        burst = await r.client.acquire(8)
        assert r.relay.acquires_lost == 1  # the fault happened
        assert len(burst.results) == 8 and burst.missing == 0
        assert r.emu.pulses - pulses == 8  # fired once: the lost one never fired
        assert r.client.retries.retries["burst"] == 1
        attempts = r.client.settings.retry.attempts
        r.relay.lose_next_acquire = attempts
        with pytest.raises(DigitizerQuietError,
                           match=f"0 of 8 gate results.*gave up after {attempts} attempts"):
            await r.client.acquire(8)
        assert r.client.retries.gave_up["burst"] == 1
        assert len((await r.client.acquire(8)).results) == 8  # and the next one works


async def error_frames(r: Rig, n: int) -> None:
    """n error frames on the bus, and seen by the client (its reader is asynchronous)."""
    seen = r.client.counters.error_frames + n
    r.relay.error_frames(n)
    while r.client.counters.error_frames < seen:
        await asyncio.sleep(0.005)


@pytest.mark.parametrize("seed", SEEDS)
async def test_error_frames_fail_only_the_burst_they_fall_in(
        robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    """More error frames than tolerated fail one burst; the count starts again with the
    next one, which works."""
    rng = random.Random(seed)
    async with rig(robot, cell, seed) as r:
        tolerated = r.client.settings.error_frames_tolerated
        for _ in range(3):
            n = rng.randint(tolerated + 1, 3 * tolerated)
            await error_frames(r, n)
            with pytest.raises(DigitizerBusError, match=f"{n} error frames"):
                await r.client.acquire(rng.randint(4, 16))
            await error_frames(r, rng.randint(0, tolerated))  # within the tolerance
            count = rng.randint(4, 16)
            burst = await r.client.acquire(count)
            assert len(burst.results) == count and burst.missing == 0


@pytest.mark.parametrize("seed", SEEDS)
async def test_a_burst_failed_midway_leaves_none_of_its_frames_to_the_next(
        robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    """Error frames pile up in the middle of a burst: it fails and is stopped; its frames
    still on the way are not taken by the next burst, which gets exactly its own."""
    rng = random.Random(seed)
    async with rig(robot, cell, seed) as r:
        r.relay.error_probability = 0.8
        with pytest.raises(DigitizerBusError, match="error frames since the last burst"):
            await r.client.acquire(200)
        r.relay.error_probability = 0.0
        for _ in range(3):
            count = rng.randint(4, 16)
            burst = await r.client.acquire(count)
            last = r.emu.counter
            fired = {(last - k) & 0xFFFF for k in range(count)}
            assert {x.pulse_counter for x in burst.results} == fired
            assert burst.missing == 0 and not burst.quiet_tail


@pytest.mark.parametrize("gate_known", [False, True], ids=["gate-unknown", "gate-known"])
@pytest.mark.parametrize("seed", SEEDS)
async def test_frames_of_a_failed_burst_held_back_on_the_way_are_not_taken_by_the_next(
        robot, cell, seed: int, gate_known: bool) -> None:  # type: ignore[no-untyped-def]
    """The path to the host stalls (in order) right after the error frame that fails a
    burst, as a loaded host's reading does: the stopped burst's last frames reach the
    host well after it stopped, after any quiet time a timer would wait. The next bursts
    still get exactly their own pulses: the stopped burst's end is marked by the device's
    answer after the STOP (a GateConfigAck when the gate in force is known, else the
    A-scan and its counter), not by a silence."""
    rng = random.Random(seed)
    async with rig(robot, cell, seed) as r:
        if gate_known:
            await r.client.configure_gate(GateConfig(20_000.0, 190_000.0, 10.0, 1))
        r.relay.error_probability = 0.8
        r.relay.stall_after_error_frames = r.client.settings.error_frames_tolerated + 1
        r.relay.stall_s = 0.1
        with pytest.raises(DigitizerBusError, match="error frames since the last burst"):
            await r.client.acquire(200)
        r.relay.error_probability = 0.0
        for _ in range(3):
            count = rng.randint(4, 16)
            burst = await r.client.acquire(count)
            last = r.emu.counter
            fired = {(last - k) & 0xFFFF for k in range(count)}
            assert {x.pulse_counter for x in burst.results} == fired
            assert burst.missing == 0 and not burst.quiet_tail


@pytest.mark.parametrize("seed", SEEDS[:10])
async def test_a_stopped_burst_whose_end_is_not_answered_is_ended_by_the_next_call(
        robot, cell, seed: int, caplog: pytest.LogCaptureFixture) -> None:  # type: ignore[no-untyped-def]
    """The stall outlasts the request timeout (it lasts until the test ends it): the
    failing burst raises its own error without knowing where its frames end (a warning
    says so). The next acquire stops and asks again first, and its bursts still get
    exactly their own pulses."""
    rng = random.Random(seed)
    async with rig(robot, cell, seed) as r:
        await r.client.configure_gate(GateConfig(20_000.0, 190_000.0, 10.0, 1))
        r.relay.error_probability = 0.8
        r.relay.stall_after_error_frames = r.client.settings.error_frames_tolerated + 1
        r.relay.stall_s = None  # the answer held back until release_stall()
        with pytest.raises(DigitizerBusError, match="error frames since the last burst"):
            await r.client.acquire(200)
        r.relay.release_stall()
        assert "the stopped burst is not known to be over: " in caplog.text
        # the wait follows the link's latency, never below the floor (0.5 s)
        waited = re.search(r"no GateConfigAck within ([\d.]+) s", caplog.text)
        assert waited and float(waited[1]) >= r.client.settings.request_timeout_s
        r.relay.error_probability = 0.0
        for _ in range(3):
            count = rng.randint(4, 16)
            burst = await r.client.acquire(count)
            last = r.emu.counter
            fired = {(last - k) & 0xFFFF for k in range(count)}
            assert {x.pulse_counter for x in burst.results} == fired
            assert burst.missing == 0 and not burst.quiet_tail


async def test_bus_off_on_send_fails_the_burst_naming_it_then_recovers(
        robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The host's controller goes bus-off: send raises CanOperationError (socketcan:
    ENETDOWN). The burst fails at once with a DigitizerBusError naming the digitizer,
    the frame and the error; when the controller is back, the next burst works."""
    async with rig(robot, cell, 0) as r:
        r.host_bus.send_error = can.CanOperationError("Transmit failed: bus-off", 100)
        with pytest.raises(DigitizerBusError,
                           match=r"digitizer node 1 on virtual:digf-host-\d+: cannot send Control "
                                 r"\(ACQUIRE 8\): Transmit failed: bus-off"):
            await r.client.acquire(8)
        r.host_bus.send_error = None
        assert len((await r.client.acquire(8)).results) == 8


async def test_a_send_waiting_for_room_does_not_block_the_loop(
        robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The transmit queue is full: bus.send waits its timeout, then fails. The loop keeps
    running meanwhile (the bus's witness: a callback the waiting send hands the loop runs
    while it still waits), and the failure names the frame."""
    async with rig(robot, cell, 0) as r:
        r.host_bus.queue_full = True
        r.host_bus.witness = asyncio.get_running_loop()
        with pytest.raises(DigitizerBusError, match=r"cannot send Control \(ACQUIRE 4\): "
                                                    r"Transmit buffer full"):
            await r.client.acquire(4)
        assert r.host_bus.loop_ran_while_waiting is True
        r.host_bus.queue_full = False
        assert len((await r.client.acquire(4)).results) == 4


# python-can's Notifier re-raises the error in its thread after passing it on: expected.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
async def test_a_dead_receive_thread_fails_the_burst_and_the_next_call_restarts_it(
        robot, cell) -> None:  # type: ignore[no-untyped-def]
    """bus.recv raises in the Notifier's thread (the interface went down): the thread
    ends. The burst in progress fails with the cause, not a silent watchdog, and the next
    call starts a new reader."""
    async with rig(robot, cell, 0) as r:
        assert len((await r.client.acquire(4)).results) == 4
        r.host_bus.fail_recv(can.CanOperationError("Error receiving: Network is down", 100),
                             after=5)
        with pytest.raises(DigitizerBusError, match=r"receive thread stopped: .*Network is down"):
            await r.client.acquire(16)
        assert r.client.counters.reader_restarts == 0
        assert len((await r.client.acquire(16)).results) == 16
        assert r.client.counters.reader_restarts == 1
