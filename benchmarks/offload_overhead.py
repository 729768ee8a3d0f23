"""What handing the procedure's CPU-heavy calls to the daemon's worker process costs
(uscald.offload, uscald.service.children.Worker): a dry run against the emulated cell
(in this process, python-can's virtual bus), every offloaded call sent to a Worker, and
per kind of call: how many, the bytes pickled there and back, the pickling's time
(dumps and loads, both ways, measured here on the same objects), the CPU the call took
in the worker, and the round trip's wall time beyond it (pipe, the worker's wake-up,
the pickling). Medians and totals per run.

Usage: python benchmarks/offload_overhead.py [--seed 3] [--fine-poses 20]
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import pickle
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from uscald.calibration import (
    DeviceEndpoints,
    RunOptions,
    close_devices,
    open_devices,
    run_calibration,
)
from uscald.config import load_cell, load_robot
from uscald.service.children import Worker
from uscald.service.runner import summarize
from uscald.sim.cell import EmulatedCell


def timed(fn: Any, *args: Any) -> tuple[Any, float]:
    """In the worker: fn(*args) and the CPU it took there."""
    t = time.thread_time()
    out = fn(*args)
    return out, time.thread_time() - t


def pickling_s(obj: Any) -> tuple[int, float]:
    t = time.perf_counter()
    b = pickle.dumps(obj)
    pickle.loads(b)
    return len(b), time.perf_counter() - t


class Measured:
    def __init__(self, worker: Worker) -> None:
        self.worker = worker
        self.rows: dict[str, list[tuple[int, int, float, float, float]]] = (
            collections.defaultdict(list))

    async def __call__(self, fn: Any, *args: Any) -> Any:
        name = getattr(fn, "func", fn).__qualname__
        sent, p_out = pickling_s((fn, args))
        t = time.perf_counter()
        out, cpu = await self.worker.run(timed, fn, *args)
        wall = time.perf_counter() - t
        back, p_back = pickling_s(out)
        self.rows[name].append((sent, back, p_out + p_back, cpu, wall - cpu))
        return out


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--fine-poses", type=int, default=20)
    args = ap.parse_args()
    robot, cell = load_robot(), load_cell()
    worker = Worker("uscald-bench")
    offload = Measured(worker)
    await worker.run(time.time)  # the worker started, off the clock
    emu = EmulatedCell(robot, cell, args.seed, can_channel=f"offload-{args.seed}")
    ends = await emu.start()
    devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
    try:
        t = time.perf_counter()
        run = await run_calibration(
            robot, cell, devices, RunOptions.for_cell(cell, seed=args.seed, dry_run=True,
                                                      fine_poses=args.fine_poses),
            offload=offload)
        elapsed = time.perf_counter() - t
        await offload(summarize, run, robot, cell)
    finally:
        await close_devices(devices)
        await emu.close()
        worker.close()
    print(f"a dry run of {len(run.peaks)} observations in {elapsed:.0f} s, its heavy calls "
          "in a Worker process (medians per call; totals per run)")
    print(f"{'call':28s} {'n':>5s} {'sent kB':>8s} {'back kB':>8s} {'pickle ms':>10s} "
          f"{'cpu ms':>9s} {'beyond ms':>10s} {'total beyond s':>15s}")
    tot_p = tot_b = tot_c = 0.0
    for name, rows in sorted(offload.rows.items(), key=lambda kv: -len(kv[1])):
        a = np.array(rows)
        tot_p += a[:, 2].sum()
        tot_c += a[:, 3].sum()
        tot_b += a[:, 4].sum()
        print(f"{name:28s} {len(a):5d} {np.median(a[:, 0]) / 1e3:8.1f} "
              f"{np.median(a[:, 1]) / 1e3:8.1f} {np.median(a[:, 2]) * 1e3:10.2f} "
              f"{np.median(a[:, 3]) * 1e3:9.1f} {np.median(a[:, 4]) * 1e3:10.2f} "
              f"{a[:, 4].sum():15.2f}")
    print(f"per run: pickling {tot_p:.2f} s (of it in the daemon's threads: the sending "
          f"and the results), CPU in the worker {tot_c:.1f} s, round trips beyond the CPU "
          f"{tot_b:.1f} s (pickling, pipe, waiting for a core)")


if __name__ == "__main__":
    asyncio.run(main())
