"""What a joint move through the emulated controller adds to the modelled motion time.

The emulator runs as fast as possible (modelled time is accounted, not slept), so the
wall time of `StaubliController.move_joints` is all overhead: framing, TCP on 127.0.0.1,
the emulator's handling, the reply, the client's checks (CRCs included). Printed: the
median over repeated moves, with quartiles, and the modelled time those moves stand for;
then the same for 0.01 deg rotate_tool steps (the echo-peak search), which also pay the
emulator's inverse kinematics.

Usage: python benchmarks/move_roundtrip.py [--moves N]
"""

from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np

from uscald.config import load_cell, load_robot
from uscald.devices.controller import ControllerSettings, StaubliController
from uscald.sim.controller import ControllerEmulator
from uscald.sim.world import CellWorld


async def run(n: int) -> None:
    robot, cell = load_robot(), load_cell()
    world = CellWorld.build(robot, cell, seed=0, time_scale=0.0)
    emu = ControllerEmulator(world)
    mport, sport = await emu.start()
    client = StaubliController(robot, ControllerSettings(motion_port=mport, state_port=sport,
                                                         speed_cap_pct=100.0))
    await client.connect()
    await asyncio.sleep(0.05)
    home = world.arm.encoders_deg.copy()
    rng = np.random.default_rng(0)
    wall = []
    for _ in range(n):
        target = home + rng.uniform(-2.0, 2.0, 6)
        t0 = time.perf_counter()
        await client.move_joints(target, 20.0)
        wall.append(time.perf_counter() - t0)
    modelled_s = emu.modelled_motion_s
    steps = []
    for k in range(n):
        t0 = time.perf_counter()
        await client.rotate_tool(0.01 if k % 2 == 0 else -0.01, 0.0, 0.0, 10.0)
        steps.append(time.perf_counter() - t0)
    await client.close()
    await emu.close()
    q1, med, q3 = np.percentile(np.array(wall) * 1e3, [25, 50, 75])
    print(f"moves: {n} joint moves + {n} rotate_tool steps (exact count on the emulator: "
          f"{emu.moves})")
    print(f"modelled motion time of the joint moves: {modelled_s:.2f} s "
          f"({modelled_s / n * 1e3:.0f} ms per move)")
    print(f"round-trip overhead per move, median: {med:.2f} ms (quartiles {q1:.2f} / "
          f"{q3:.2f} ms; requirement < 5 ms)")
    s1, smed, s3 = np.percentile(np.array(steps) * 1e3, [25, 50, 75])
    print(f"rotate_tool 0.01 deg step, wall time per step, median: {smed:.2f} ms (quartiles "
          f"{s1:.2f} / {s3:.2f} ms; emulator IK included)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", type=int, default=500)
    asyncio.run(run(ap.parse_args().moves))


if __name__ == "__main__":
    main()
