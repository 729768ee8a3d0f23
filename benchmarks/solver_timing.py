"""Time of the identification the daemon runs, beside the offsets-only fit, on one core.

The observations are those of one whole run of the daemon's procedure
(uscald.calibration.run_calibration, a dry run) against the emulated demo cell (seed 1,
realistic noise, the arm with its factory D-H errors): the cell config's extended
identification and its fine plan, ~78 observations. Timed, median of 50 with the
quartiles, through the same calls the procedure makes:

- the daemon's solve: `identify_weighted(robot, mount, block, observations,
  RunOptions.for_cell(cell).identification)` (the extended model: offsets, block, squint,
  sound speed, levelling and the identifiable D-H deltas; the sigmas estimated from the
  residuals, then the chi-square tests);
- the offsets-only fit on the same observations, for comparison: `identify` with
  `RunOptions.steering` (the fit that steers the run: the offsets with the block's and
  the holder's unknowns, no D-H deltas, no chi-square test, which this arm's D-H errors
  would fail).

BLAS is held to one thread before numpy loads. Each line gives the wall-clock median
and quartiles, and the median of the process's CPU time (time.process_time): on a shared
machine the wall clock mostly measures the other processes, the CPU time much less so;
the load average is printed with them.

Usage: python benchmarks/solver_timing.py [--repeat N]
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import asyncio  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from uscald.calibration import (  # noqa: E402
    DeviceEndpoints,
    RunOptions,
    close_devices,
    open_devices,
    run_calibration,
)
from uscald.config import load_cell, load_robot  # noqa: E402
from uscald.identification.exact import identify  # noqa: E402
from uscald.identification.observations import Observation  # noqa: E402
from uscald.identification.weighting import identify_weighted  # noqa: E402
from uscald.sim.cell import EmulatedCell  # noqa: E402


async def run_observations(seed: int) -> tuple[list[Observation], RunOptions, Any]:
    """One dry run of the daemon's procedure against the emulated cell."""
    robot, cell = load_robot(), load_cell()
    emu = EmulatedCell(robot, cell, seed, can_channel=f"solver-timing-{seed}")
    ends = await emu.start()
    devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
    opt = RunOptions.for_cell(cell, seed=seed, dry_run=True)
    try:
        run = await run_calibration(robot, cell, devices, opt)
    finally:
        await close_devices(devices)
        await emu.close()
    truth = emu.world.truth.true_offsets_deg(robot)
    return [p.observation() for p in run.peaks], opt, truth


def timed(f: Callable[[], Any], repeat: int) -> tuple[Any, np.ndarray, np.ndarray]:
    """The result, and the wall-clock and CPU times of each call (ms)."""
    out = f()  # warm-up
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = f()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return out, np.array(wall) * 1e3, np.array(cpu) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    robot, cell = load_robot(), load_cell()
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    obs, opt, truth = asyncio.run(run_observations(args.seed))
    print(f"one dry run of the procedure (seed {args.seed}): {len(obs)} observations; "
          f"timing, median of {args.repeat} (quartiles), one core; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    fits: list[tuple[str, Callable[[], Any]]] = [
        ("daemon's solve: identify_weighted, extended",
         lambda: identify_weighted(robot, mount, block, obs, opt.identification)[0]),
        ("offsets-only identify (the run's steering fit)",
         lambda: identify(robot, mount, block, obs, opt.steering)),
    ]
    med = {}
    for name, f in fits:
        res, t, cpu = timed(f, args.repeat)
        q1, m, q3 = np.percentile(t, [25, 50, 75])
        med[name] = m
        err = np.max(np.abs(res.offsets_deg - truth))
        print(f"  {name:45s} {m:7.1f} ms  ({q1:.1f} / {q3:.1f})  CPU {np.median(cpu):6.1f} ms"
              f"  unknowns {len(res.parameters):2d}  max joint error {err:.4f} deg")
    a, b = med[fits[0][0]], med[fits[1][0]]
    print(f"  ratio extended weighted / offsets-only: {a / b:.1f}  (goal for the daemon's "
          f"solve: <= 50 ms); load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
