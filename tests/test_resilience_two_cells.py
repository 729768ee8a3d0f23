"""Two emulated cells side by side on one machine, on one bus (the same multicast group
and port, or one virtual channel): each digitizer client sees the other cell's frames
(the situation of issue 20: one of two calibrations side by side failed, each client
taking the other cell's frames for its own). A device is who it says it is: the node
(its ids) and the session (echoed in every frame) are checked on every frame, and the
frames of another node or session are counted and dropped (drivers/pulser/DIGITIZER.md,
Node and session). And `uscald sim` takes a free udp_multicast port unless told one."""

from __future__ import annotations

import asyncio
import itertools
import json
import subprocess
import sys
from pathlib import Path

import can
import isotp
import numpy as np
import pytest
from conftest import eventually

from uscald.calibration import (
    DeviceEndpoints,
    RunOptions,
    close_devices,
    open_devices,
    run_calibration,
)
from uscald.config import CellConfig
from uscald.devices.digitizer import Digitizer, DigitizerError, DigitizerSettings
from uscald.kinematics import RobotModel
from uscald.protocols.digitizer_can import (
    AckStatus,
    AscanHeader,
    Command,
    Control,
    GateConfig,
    GateConfigAck,
    GateResult,
    GateStatus,
    frame_id,
    isotp_ids,
)
from uscald.sim import free_udp_port
from uscald.sim.digitizer import DigitizerEmulator
from uscald.sim.twin import GeometricTwin
from uscald.sim.world import CellWorld

ROOT = Path(__file__).resolve().parent.parent
_ids = itertools.count()
ECHO_GATE = GateConfig(20_000.0, 190_000.0, 10.0, 1)  # the echo at ~60 mm (81 us) inside
QUIET_GATE = GateConfig(20_000.0, 10_000.0, 10.0, 1)  # ends at 30 us: no echo in it


def _world(robot: RobotModel, cell: CellConfig, seed: int) -> CellWorld:
    """A world with its arm at normal incidence on the top face (an echo to gate)."""
    w = CellWorld.build(robot, cell, seed=seed, noise="realistic")
    t = cell.teach[2]
    w.arm.encoders_deg = GeometricTwin(w.robot, w.truth, w.noise, 0).teach(
        np.array(t.joints_deg), t.face)
    return w


# ---------------------------------------------------------------- the emulator
async def test_the_emulator_follows_the_node_and_session_rules(robot: RobotModel,
                                                               cell: CellConfig) -> None:
    """The emulator against DIGITIZER.md (Node and session), frames sent by hand: node 2
    answers at its own ids only; every frame it sends carries the session of the request
    behind it; during a burst another session's GateConfig is BUSY and its ACQUIRE and
    SEND_ASCAN are not acted on, while any session's STOP ends the burst; idle, any
    session's request is acted on and its session is then in force; BAD_VALUE changes
    nothing, the session neither."""
    ch = f"two-spec-{next(_ids)}"
    emu = DigitizerEmulator(_world(robot, cell, 3), can.Bus(interface="virtual", channel=ch),
                            node=2)
    await emu.start()
    host = can.Bus(interface="virtual", channel=ch)
    reader = can.AsyncBufferedReader()
    notifier = can.Notifier(host, [reader], loop=asyncio.get_running_loop())
    tx, rx = isotp_ids(2)
    stack = isotp.NotifierBasedCanStack(
        host, notifier, address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=tx,
                                              rxid=rx),
        params={"blocking_send": False, "tx_data_min_length": 8})
    stack.start()

    def send(name: str, data: bytes, node: int = 2) -> None:
        host.send(can.Message(arbitration_id=frame_id(name, node), data=data,
                              is_extended_id=False))

    async def frames(seconds: float = 0.2) -> list[can.Message]:
        out = []
        while True:
            try:
                out.append(await asyncio.wait_for(reader.get_message(), seconds))
            except TimeoutError:
                return [m for m in out if m.arbitration_id != tx]

    try:
        # node 1's ids: not this device's
        send("GateConfig", ECHO_GATE.encode(7), node=1)
        send("Control", Control(Command.ACQUIRE, 5, 7).encode(), node=1)
        assert await frames() == [] and emu.pulses == 0
        send("GateConfig", QUIET_GATE.encode(7))
        (m,) = await frames()
        assert m.arbitration_id == 0x291
        assert GateConfigAck.decode(bytes(m.data)) == GateConfigAck(AckStatus.OK, QUIET_GATE, 7)
        assert emu.session == 7
        # a burst of session 7, and session 9's frames while it runs
        send("Control", Control(Command.ACQUIRE, 60_000, 7).encode())
        first = await asyncio.wait_for(reader.get_message(), 2.0)
        assert first.arbitration_id == 0x191
        send("GateConfig", ECHO_GATE.encode(9))
        send("Control", Control(Command.ACQUIRE, 3, 9).encode())
        send("Control", Control(Command.SEND_ASCAN, 0, 9).encode())
        send("Control", Control(Command.STOP, 0, 9).encode())  # any session's STOP
        got = [first, *await frames(0.5)]
        results = [GateResult.decode(bytes(m.data)) for m in got if m.arbitration_id == 0x191]
        acks = [GateConfigAck.decode(bytes(m.data)) for m in got if m.arbitration_id == 0x291]
        assert {r.session for r in results} == {7} and 0 < len(results) < 60_000
        assert acks == [GateConfigAck(AckStatus.BUSY, QUIET_GATE, 9)]
        # the SEND_ASCAN of session 9 not acted on
        assert not any(m.arbitration_id == rx for m in got) and stack.recv(block=False) is None
        assert emu.config == QUIET_GATE and emu.session == 7 and emu.foreign_frames == 3
        assert [r.pulse_counter for r in results] == list(range(1, len(results) + 1))
        # idle: session 9 takes the device over with an ACQUIRE; its frames carry 9
        send("Control", Control(Command.ACQUIRE, 3, 9).encode())
        after = [GateResult.decode(bytes(m.data)) for m in await frames()]
        assert [(r.pulse_counter, r.session) for r in after] == [
            (len(results) + i, 9) for i in (1, 2, 3)]
        assert emu.session == 9
        # BAD_VALUE in session 11: answered in 11, nothing changes, the session neither
        bad = bytearray(ECHO_GATE.encode(11))
        bad[5] = 0  # averaging 0 (byte 5), past the DBC's range
        send("GateConfig", bytes(bad))
        (m,) = await frames()
        ack = GateConfigAck.decode(bytes(m.data))
        assert (ack.status, ack.applied, ack.session) == (AckStatus.BAD_VALUE, QUIET_GATE, 11)
        assert emu.session == 9
        # the A-scan in the session of its SEND_ASCAN, at node 2's ISO-TP id
        send("Control", Control(Command.SEND_ASCAN, 0, 9).encode())
        payload = await asyncio.to_thread(stack.recv, True, 2.0)
        assert payload is not None
        head = AscanHeader.decode(payload)
        assert (head.pulse_counter, head.session) == (emu.counter, 9)
        assert len(payload) == 12 + 2 * head.samples
    finally:
        await asyncio.to_thread(stack.stop)
        await asyncio.to_thread(notifier.stop)
        await emu.close()
        emu.bus.shutdown()
        host.shutdown()


# ---------------------------------------------------------------- the client
@pytest.mark.parametrize("seed", range(6))
async def test_frames_of_another_node_or_session_are_counted_and_dropped(
        robot: RobotModel, cell: CellConfig, seed: int, tmp_path: Path) -> None:
    """Frames of another node, and of this node in another session, interleaved with a
    client's bursts (drawn from the seed, with values no echo has: 99 %FSH at 1 us):
    every burst is exactly its own pulses, every foreign frame is counted once where
    the spec says and none is used (nor the last ack, nor the watchdog fed by them); the
    counters are in /metrics. An OK ack of another session on this node (another host
    set the gate) fails the next burst until the gate is configured again."""
    from uscald.calibration import CellDevices
    from uscald.service.metrics import Metrics
    from uscald.service.runner import Runner
    from uscald.service.settings import ServiceSettings
    from uscald.service.store import Store

    rng = np.random.default_rng(seed)
    ch = f"two-foreign-{next(_ids)}"
    emu = DigitizerEmulator(_world(robot, cell, seed), can.Bus(interface="virtual", channel=ch))
    await emu.start()
    client = Digitizer(DigitizerSettings(channel=ch, watchdog_s=0.5))
    await client.start()
    rogue = can.Bus(interface="virtual", channel=ch)
    other = int(rng.integers(1, 255))
    other += other >= client.session  # any session but the client's
    fake = GateResult(1, 99.0, 1000.0, GateStatus.ECHO, 0)
    want = {"other_node": 0, "other_session": 0}

    def inject(k: int) -> None:
        for _ in range(k):
            kind = rng.integers(4)
            node = 1 if kind >= 2 else int(rng.integers(2, 9))
            session = other if node == 1 else int(rng.integers(1, 256))
            counter = int(emu.counter + rng.integers(0, 40))  # inside the burst's window
            data = (GateResult(counter, fake.amplitude_pct, fake.time_of_flight_ns,
                               fake.status, session).encode() if kind % 2 == 0 else
                    GateConfigAck(AckStatus.BUSY, QUIET_GATE, session).encode())
            name = "GateResult" if kind % 2 == 0 else "GateConfigAck"
            rogue.send(can.Message(arbitration_id=frame_id(name, node), data=data,
                                   is_extended_id=False))
            want["other_node" if node != 1 else "other_session"] += 1

    try:
        assert await client.configure_gate(ECHO_GATE) == ECHO_GATE
        inject(int(rng.integers(1, 6)))  # between bursts
        for _ in range(4):
            n = int(rng.integers(8, 40))
            task = asyncio.create_task(client.acquire(n))
            await asyncio.sleep(0)
            inject(int(rng.integers(1, 12)))  # during the burst
            burst = await task
            first = burst.results[0].pulse_counter
            assert [r.pulse_counter for r in burst.results] == list(range(first, first + n))
            assert burst.missing == 0 and burst.repeated == 0
            assert {r.session for r in burst.results} == {client.session}
            assert not any(r.amplitude_pct == fake.amplitude_pct for r in burst.results)
        c = client.counters
        await eventually(lambda: (c.other_node, c.other_session) == (want["other_node"],
                                                                 want["other_session"]),
                     f"counted {c.other_node}/{c.other_session}, sent {want}")
        assert client.last_ack is not None and client.last_ack.session == client.session
        runner = Runner(ServiceSettings(), robot, cell, CellDevices(
            None, None, client), Store(tmp_path))  # type: ignore[arg-type]
        text = Metrics(lambda: runner).exposition().decode()
        assert (f'uscald_digitizer_foreign_frames_total{{reason="other_session"}} '
                f'{float(want["other_session"])}') in text
        assert (f'uscald_digitizer_foreign_frames_total{{reason="other_node"}} '
                f'{float(want["other_node"])}') in text
        # another host set the gate on this node: the next burst is refused, not gated by
        # a configuration that is not this client's
        rogue.send(can.Message(arbitration_id=frame_id("GateConfigAck"), is_extended_id=False,
                               data=GateConfigAck(AckStatus.OK, QUIET_GATE, other).encode()))
        await eventually(lambda: c.other_session == want["other_session"] + 1, "the foreign ack")
        with pytest.raises(DigitizerError, match=rf"another host \(session {other}\) set the "
                           "gate"):
            await client.acquire(4)
        assert await client.configure_gate(ECHO_GATE) == ECHO_GATE
        assert len((await client.acquire(4)).results) == 4
    finally:
        await client.close()
        await emu.close()
        emu.bus.shutdown()
        rogue.shutdown()


async def test_host_frames_of_this_node_count_only_in_another_session() -> None:
    """A host's frames on its node: its own, looped back by the bus (udp_multicast does),
    are not counted; another host's (another session) are; another node's host frames
    are another node's."""
    ch = f"two-host-{next(_ids)}"
    client = Digitizer(DigitizerSettings(channel=ch, session=40))
    await client.start()
    bus = can.Bus(interface="virtual", channel=ch)

    def send(name: str, data: bytes, node: int = 1) -> None:
        bus.send(can.Message(arbitration_id=frame_id(name, node), data=data,
                             is_extended_id=False))

    try:
        send("GateConfig", ECHO_GATE.encode(40))
        send("Control", Control(Command.ACQUIRE, 8, 40).encode())
        send("GateConfig", ECHO_GATE.encode(41))
        send("Control", Control(Command.STOP, 0, 39).encode())
        send("Control", Control(Command.STOP, 0, 40).encode(), node=3)
        c = client.counters
        await eventually(lambda: c.frames == 5, "five frames")
        assert (c.other_session, c.other_node, c.bad_frames) == (2, 1, 0)
    finally:
        await client.close()
        bus.shutdown()


@pytest.mark.parametrize("seed", range(20))
async def test_two_cells_on_one_bus_each_client_gets_its_own_frames(
        robot: RobotModel, cell: CellConfig, seed: int) -> None:
    """Two digitizers (nodes 1 and 2) and their clients on one bus, the gate exchanges
    and bursts of both at once: cell A gates its echo, cell B a window without one, so
    a result of the other cell's would show (its status, its pulse counters). Each
    client sees the other cell's frames (counted, dropped) and gets its own, all of
    them."""
    ch = f"two-bus-{next(_ids)}"
    rng = np.random.default_rng(100 + seed)
    emus = [DigitizerEmulator(_world(robot, cell, 2 * seed + k),
                              can.Bus(interface="virtual", channel=ch), node=k + 1)
            for k in (0, 1)]
    clients = [Digitizer(DigitizerSettings(channel=ch, node=k + 1)) for k in (0, 1)]
    try:
        for x in (*emus, *clients):
            await x.start()
        gates = await asyncio.gather(clients[0].configure_gate(ECHO_GATE),
                                     clients[1].configure_gate(QUIET_GATE))
        assert gates == [ECHO_GATE, QUIET_GATE]
        fired = [0, 0]
        for _ in range(2):
            counts = [int(n) for n in rng.integers(8, 32, size=2)]
            bursts = await asyncio.gather(*(c.acquire(n) for c, n in zip(clients, counts,
                                                                         strict=True)))
            for k, (b, n) in enumerate(zip(bursts, counts, strict=True)):
                assert len(b.results) == n and b.missing == 0 and b.repeated == 0
                assert [r.pulse_counter for r in b.results] == list(
                    range(fired[k] + 1, fired[k] + n + 1))
                fired[k] += n
            assert {r.status for r in bursts[0].results} == {GateStatus.ECHO}
            assert {r.status for r in bursts[1].results} == {GateStatus.NO_ECHO}
        scans = await asyncio.gather(*(c.read_ascan() for c in clients))
        assert [s[0] for s in scans] == [e.counter for e in emus] == fired
        for k, c in enumerate(clients):
            assert c.counters.other_node > 0  # it did see the other cell's frames
            assert c.counters.other_session == 0 and c.counters.bad_frames == 0
            assert emus[k].pulses == fired[k] and emus[k].foreign_frames == 0
    finally:
        for c in clients:
            await c.close()
        for e in emus:
            await e.close()
            e.bus.shutdown()


# ---------------------------------------------------------------- uscald sim
def _sim(seed: int, *extra: str) -> tuple[subprocess.Popen[str], dict]:  # type: ignore[type-arg]
    p = subprocess.Popen([sys.executable, "-m", "uscald", "sim", "--seed", str(seed), *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    assert p.stdout is not None
    line = p.stdout.readline()
    assert line, p.stderr.read() if p.stderr else ""
    return p, json.loads(line)


def test_uscald_sim_takes_a_free_can_port_unless_told_one() -> None:
    procs = []
    try:
        (pa, a), (pb, b) = _sim(1), _sim(2)
        procs = [pa, pb]
        assert a["digitizer"]["port"] != b["digitizer"]["port"]  # each its own bus
        assert a["digitizer"]["node"] == b["digitizer"]["node"] == 1
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=20)


async def test_two_uscald_sim_on_one_can_port_and_both_calibrations_succeed(
        robot: RobotModel, cell: CellConfig) -> None:
    """The two cells of issue 20 on one multicast group and port (one told the other's
    port), their digitizers at nodes 1 and 2, both calibrations at once: both run to
    the end, each client having dropped the other cell's frames."""
    procs = []
    port = str(free_udp_port())
    try:
        (pa, a), (pb, b) = (_sim(10, "--can-port", port),
                            _sim(20, "--can-port", port, "--can-node", "2"))
        procs = [pa, pb]
        assert a["digitizer"]["port"] == b["digitizer"]["port"] == int(port)
        assert (a["digitizer"]["node"], b["digitizer"]["node"]) == (1, 2)
        devs = [await open_devices(robot, DeviceEndpoints.of(e)) for e in (a, b)]
        try:
            runs = await asyncio.gather(*(
                run_calibration(robot, cell, d, RunOptions.for_cell(cell, seed=0,
                                                                   fine_poses=6, dry_run=True))
                for d in devs))
        finally:
            for d in devs:
                await close_devices(d)
        # both ran to the end (a short fine round: not the accuracy under test; a run
        # that took the other cell's frames failed its search, issue 20)
        for r, d in zip(runs, devs, strict=True):
            assert r.missed == 0 and r.result.n_observations == len(r.peaks) > 10
            assert d.digitizer.counters.other_node > 0
            assert d.digitizer.counters.other_session == 0
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=20)
