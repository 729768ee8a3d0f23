"""One conformance suite, run against each emulator through its real driver.

Each device gets an adapter with the same four abilities: a request through the real
driver, garbage on its link, a client that goes away and comes back, and a second cell
built from the same seed. The same tests then hold for all three: the emulators answer
as their specs say, count and survive garbage, serve the next client, and are
reproducible from the seed.
"""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import AsyncIterator
from typing import Any

import can
import numpy as np
import pytest

from uscald.devices.controller import ControllerSettings, StaubliController
from uscald.devices.digitizer import Digitizer, DigitizerSettings
from uscald.devices.pulser import PulserReceiver, PulserSettings
from uscald.protocols.digitizer_can import GateResult, GateStatus
from uscald.protocols.pulser_ascii import SETTINGS
from uscald.sim.cell import EmulatedCell
from uscald.sim.echo import gate

_n = itertools.count()


class ControllerAdapter:
    name = "controller"

    def __init__(self, cell: EmulatedCell, ends: Any, robot: Any) -> None:
        self.cell, self.ends, self.robot = cell, ends, robot
        self.client: StaubliController | None = None
        self.target: tuple[float, ...] = ()

    async def connect(self) -> None:
        self.client = StaubliController(self.robot, ControllerSettings(
            motion_port=self.ends.motion_port, state_port=self.ends.state_port,
            speed_cap_pct=50.0, reconnect_window_s=1.0))
        await self.client.connect()

    async def request(self) -> Any:
        assert self.client is not None
        q = await self.client.read_joints()
        self.target = tuple(np.round(q + 1.0, 9))
        reached = await self.client.move_joints(q + 1.0, 20.0)
        return tuple(np.round(reached, 9))

    def held(self, answer: Any) -> tuple[Any, Any]:
        """(what the driver said, what the emulator holds): the reading it reports in
        the model's convention, which is the target moved to."""
        emu = self.cell.controller
        now = tuple(np.round(emu.conv.to_model(emu.reported_deg()), 9))
        assert now == self.target
        return answer, now

    async def garbage(self) -> int:
        # one client per port: the real client steps aside for the garbage sender
        assert self.client is not None
        await self.client.close()
        await asyncio.sleep(0.05)
        r, w = await asyncio.open_connection("127.0.0.1", self.ends.motion_port)
        w.write(b"\xff\xff\xff\x7f" + bytes(30))
        await w.drain()
        await asyncio.sleep(0.05)
        w.close()
        await self.client.connect()
        return self.cell.controller.garbage

    async def disconnect(self) -> None:
        assert self.client is not None
        await self.client.close()


class PulserAdapter:
    name = "pulser"

    def __init__(self, cell: EmulatedCell, ends: Any, robot: Any) -> None:
        self.cell, self.ends = cell, ends
        self.client: PulserReceiver | None = None

    async def connect(self) -> None:
        self.client = PulserReceiver(PulserSettings(self.ends.pulser_url, timeout_s=0.3))
        await self.client.open()

    async def request(self) -> Any:
        assert self.client is not None
        return (await self.client.set("GN", 33.5), await self.client.query("PR"))

    def held(self, answer: Any) -> tuple[Any, Any]:
        """The gain as set (33.5 dB in the device's format) and the PRF it holds."""
        p = self.cell.world.pulser
        assert p["GN"] == SETTINGS["GN"].parse_value("33.5")
        return answer, (p["GN"], p["PR"])

    async def garbage(self) -> int:
        host, port = self.ends.pulser_url.removeprefix("socket://").split(":")
        r, w = await asyncio.open_connection(host, int(port))
        w.write(b"\x80\x81garbage\r" + b"Q" * 200 + b"\r")
        await w.drain()
        await asyncio.sleep(0.05)
        w.close()
        return self.cell.pulser.errors

    async def disconnect(self) -> None:
        assert self.client is not None
        await self.client.close()


class DigitizerAdapter:
    name = "digitizer"

    def __init__(self, cell: EmulatedCell, ends: Any, robot: Any) -> None:
        self.cell, self.ends = cell, ends
        self.client: Digitizer | None = None

    async def connect(self) -> None:
        # no frame is lost on this bus: a watchdog that a loaded machine cannot outlast
        # (the watchdog is test_digitizer.py's)
        self.client = Digitizer(DigitizerSettings(channel=self.ends.can_channel,
                                                  watchdog_s=10.0))
        await self.client.start()

    async def request(self) -> Any:
        assert self.client is not None
        burst = await self.client.acquire(8)
        return tuple((round(r.amplitude_pct, 3), round(r.time_of_flight_ns, 3))
                     for r in burst.results)

    def held(self, answer: Any) -> tuple[Any, Any]:
        """The burst's last result against the emulator's last A-scan, gated as the
        spec says and through the frame's resolution; eight pulses fired."""
        emu = self.cell.digitizer
        assert emu is not None and emu.last_scan is not None
        counts, t0 = emu.last_scan
        amp, tof, found, _ = gate(counts, t0, emu.config.threshold_pct)
        assert found and len(answer) == 8
        wire = GateResult.decode(GateResult(0, min(amp, 102.375), tof,
                                            GateStatus.ECHO).encode())
        return answer[-1], (round(wire.amplitude_pct, 3), round(wire.time_of_flight_ns, 3))

    async def garbage(self) -> int:
        bus = can.Bus(interface="virtual", channel=self.ends.can_channel)
        bus.send(can.Message(arbitration_id=0x202, data=b"\xff\xff\xff", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x201, data=b"\x01", is_extended_id=False))
        await asyncio.sleep(0.1)
        bus.shutdown()
        assert self.cell.digitizer is not None
        return self.cell.digitizer.bad_frames

    async def disconnect(self) -> None:
        assert self.client is not None
        await self.client.close()


ADAPTERS = [ControllerAdapter, PulserAdapter, DigitizerAdapter]


async def build(robot, cell_cfg, seed: int, adapter_cls):  # type: ignore[no-untyped-def]
    from uscald.config import load_cell

    cell = EmulatedCell(robot, cell_cfg or load_cell(), seed, noise="realistic",
                        can_channel=f"conf-{next(_n)}")
    ends = await cell.start()
    # put the arm over the top face so that the digitizer has an echo
    from uscald.sim.twin import GeometricTwin

    twin = GeometricTwin(cell.world.robot, cell.world.truth, cell.world.noise, 0)
    t = cell_cfg.teach[2]
    cell.world.arm.encoders_deg = twin.teach(np.array(t.joints_deg), t.face)
    a = adapter_cls(cell, ends, robot)
    await a.connect()
    return cell, a


@pytest.fixture(params=ADAPTERS, ids=lambda c: c.name)
async def device(request, robot, cell) -> AsyncIterator[tuple]:  # type: ignore[no-untyped-def,type-arg]
    emu, a = await build(robot, cell, 5, request.param)
    yield emu, a
    await a.disconnect()
    await emu.close()


async def test_answers_through_the_real_driver(device) -> None:  # type: ignore[no-untyped-def]
    emu, a = device
    said, held = a.held(await a.request())
    assert said == held


async def test_garbage_is_counted_and_survived(device) -> None:  # type: ignore[no-untyped-def]
    emu, a = device
    assert await a.garbage() > 0
    said, held = a.held(await a.request())  # the device still serves the real client
    assert said == held


async def test_next_client_is_served(device) -> None:  # type: ignore[no-untyped-def]
    emu, a = device
    await a.request()
    await a.disconnect()
    await a.connect()
    said, held = a.held(await a.request())
    assert said == held


@pytest.mark.parametrize("adapter_cls", ADAPTERS, ids=lambda c: c.name)
async def test_reproducible_from_seed(robot, cell, adapter_cls) -> None:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(2):
        emu, a = await build(robot, cell, 9, adapter_cls)
        out.append(await a.request())
        await a.disconnect()
        await emu.close()
    assert out[0] == out[1]
