"""The emulator as the spec's controller: one client per port, requests served one
after the other (no task per frame), STOP overtaking a motion."""

from __future__ import annotations

import asyncio

import numpy as np

from uscald.devices.controller import ControllerSettings, StaubliController
from uscald.protocols.simple_message import FrameDecoder, MsgType, Reply, Request, Result
from uscald.sim.controller import ControllerEmulator
from uscald.sim.world import CellWorld


async def test_one_client_per_port(robot, cell) -> None:  # type: ignore[no-untyped-def]
    world = CellWorld.build(robot, cell, seed=1)
    emu = ControllerEmulator(world)
    mport, sport = await emu.start()
    client = StaubliController(robot, ControllerSettings(motion_port=mport, state_port=sport))
    await client.connect()
    try:
        for port in (mport, sport):
            r, w = await asyncio.open_connection("127.0.0.1", port)
            assert await asyncio.wait_for(r.read(4096), 1.0) == b""  # closed at once
            w.close()
        assert emu.refused_clients == 2
        assert np.array_equal(await client.read_joints(),
                              emu.conv.to_model(emu.reported_deg()))
        assert client.state_age_s < 0.1
    finally:
        await client.close()
        await emu.close()


async def test_a_burst_of_requests_is_served_in_order_without_a_task_per_frame(robot, cell) -> None:  # type: ignore[no-untyped-def]
    world = CellWorld.build(robot, cell, seed=1)
    emu = ControllerEmulator(world)
    mport, _ = await emu.start()
    r, w = await asyncio.open_connection("127.0.0.1", mport)
    loop = asyncio.get_running_loop()
    created = 0

    def counting_factory(loop, coro, **kw):  # type: ignore[no-untyped-def]
        nonlocal created
        created += getattr(coro, "__qualname__", "").startswith("ControllerEmulator.")
        return asyncio.Task(coro, loop=loop, **kw)

    try:
        await asyncio.sleep(0.01)
        loop.set_task_factory(counting_factory)
        n = 300
        w.write(b"".join(Request(MsgType.READ_JOINTS, i).frame().encode() for i in range(n)))
        dec = FrameDecoder()
        ids: list[int] = []
        while len(ids) < n:
            data = await asyncio.wait_for(r.read(65536), 2.0)
            for f in dec.feed(data):
                rep = Reply.parse(f)
                assert rep.result == Result.OK
                ids.append(rep.request_id)
        assert ids == list(range(n))
        assert created == 0, f"the emulator created {created} tasks to serve {n} frames"
    finally:
        loop.set_task_factory(None)
        w.close()
        await emu.close()
