"""The zero check (uscald.check) on the emulated cell: false alarms, detection, the
estimate's sigma, a knocked block, robot time.

Three scenarios, each checked `--seeds` times after a calibration of the demo cell
through its devices (uscald.demo's: calibrated, applied, verified):

- **none**: nothing changed; a verdict other than `unchanged` is a false alarm (the design
  rate is `--false-alarm-rate`, 1 %);
- **joint**: one joint's zero changed by `--change-deg` (0.02 deg; the joint cycles J1..J6,
  the sign alternates); detected when the verdict is `moved` naming that joint; the
  estimate within 2 sigma when |estimated - true change| <= 2 sigma on that joint;
- **block**: the block moved by `--block-shift-mm` (0.1 mm, a direction drawn on the
  sphere) and the arm did not; any `moved` is wrong.

To keep it affordable, one calibration (one drawn cell: arm, block, noise) serves
`--checks-per-calibration` checks of each scenario, each with its own plan seed and the
emulated cell's noise drawing on (the truth is put back after each); so the N checks of a
scenario are ceil(N / K) cells times K noise draws, not N independent cells (a cell
whose calibration fails is replaced by the next seed's, and said). Robot time
is the stopwatch's (uscald.demo): the emulated devices' clock plus the host's share (the
wall time this loaded PC spent planning, fitting and talking), printed apart.

Usage: python benchmarks/zero_check.py [--seeds N] [--physics ideal|realistic]
       [--checks-per-calibration K] [--poses 6..9] [--wall-budget-s S]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import time
from dataclasses import dataclass

import numpy as np

from uscald.calibration import (
    CalibrationFailedError,
    DeviceEndpoints,
    RunOptions,
    close_devices,
    open_devices,
    run_calibration,
)
from uscald.check import CheckSettings
from uscald.config import load_cell, load_robot
from uscald.demo import check_emulated, shift_block, shift_zero
from uscald.identification.observations import JOINT_NAMES
from uscald.sim.cell import EmulatedCell
from uscald.sim.physics import PHYSICS_PROFILES, physics_profile, stated_cell

SCENARIOS = ("none", "joint", "block")


@dataclass
class Outcome:
    scenario: str
    cell_seed: int
    verdict: str
    moved: list[str]
    joint: int | None  # the joint changed
    change_deg: float
    estimate_deg: float
    sigma_deg: float
    robot_time_s: float
    device_time_s: float
    reason: str
    moves: int


async def one_cell(seed: int, k: int, args: argparse.Namespace) -> list[Outcome]:
    cell = stated_cell(load_cell("demo_cell"), physics_profile(args.physics))
    robot = load_robot(cell.robot)
    emu = EmulatedCell(robot, cell, seed, physics=args.physics)
    ends = await emu.start()
    out: list[Outcome] = []
    try:
        devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
        try:
            run = await run_calibration(robot, cell, devices,
                                        RunOptions.for_cell(cell, seed=seed))
            rng = np.random.default_rng([seed, 18])
            truth = emu.world.truth
            for i in range(k):
                for scen in SCENARIOS:
                    joint, change = None, 0.0
                    if scen == "joint":
                        joint = (seed * k + i) % 6
                        change = args.change_deg * (1 if i % 2 == 0 else -1)
                        d = np.zeros(6)
                        d[joint] = change
                        shift_zero(emu.world, d)
                    elif scen == "block":
                        v = rng.normal(size=3)
                        shift_block(emu.world, args.block_shift_mm * v / np.linalg.norm(v))
                    clock0 = emu.world.clock.now()
                    checked, rt = await check_emulated(
                        emu, robot, cell, devices, run,
                        CheckSettings(poses=args.poses, seed=1000 * seed + 10 * i
                                      + SCENARIOS.index(scen),
                                      false_alarm_rate=args.false_alarm_rate))
                    emu.world.truth = truth
                    r = checked.result
                    j = 0 if joint is None else joint
                    out.append(Outcome(scen, seed, r.verdict.value, list(r.moved_joints), joint,
                                       change, float(r.changes_deg[j]), float(r.sigma_deg[j]),
                                       rt, emu.world.clock.now() - clock0, r.reason,
                                       checked.budget.moves))
                    o = out[-1]
                    what = "" if joint is None else f" {JOINT_NAMES[joint]} {change:+.3f}"
                    print(f"cell {seed:3d} check {i:2d} {scen:5s}{what:13s} {o.verdict:12s} "
                          f"{','.join(o.moved) or '-':8s} est {o.estimate_deg:+.4f} "
                          f"sigma {o.sigma_deg:.4f} robot {rt:5.1f} s {o.moves:3d} moves",
                          flush=True)
        finally:
            await close_devices(devices)
    finally:
        await emu.close()
    return out


def rate(hits: int, n: int) -> str:
    return f"{hits}/{n} = {100.0 * hits / n:.1f} %" if n else "n/a"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100, help="checks per scenario")
    ap.add_argument("--checks-per-calibration", type=int, default=10)
    ap.add_argument("--physics", choices=tuple(PHYSICS_PROFILES), default="realistic")
    ap.add_argument("--poses", type=int, default=CheckSettings().poses)
    ap.add_argument("--false-alarm-rate", type=float, default=0.01)
    ap.add_argument("--change-deg", type=float, default=0.02)
    ap.add_argument("--block-shift-mm", type=float, default=0.1)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--wall-budget-s", type=float, default=math.inf,
                    help="no new cell after this much wall time (the figures say how many)")
    args = ap.parse_args()
    k = max(1, min(args.checks_per_calibration, args.seeds))
    t0 = time.perf_counter()
    rows: list[Outcome] = []
    failed: list[str] = []
    seed, cells = args.first_seed, 0
    # a cell whose calibration fails is replaced by the next seed's (it has nothing to
    # check against), at most as many again as the checks need
    while (done := len(rows) // len(SCENARIOS)) < args.seeds \
            and seed < args.first_seed + 2 * math.ceil(args.seeds / k) \
            and time.perf_counter() - t0 < args.wall_budget_s:
        try:
            rows += asyncio.run(one_cell(seed, min(k, args.seeds - done), args))
            cells += 1
        except CalibrationFailedError as exc:
            failed.append(f"cell {seed}: {exc}")
            print(f"cell {seed}: FAILED: {exc}", flush=True)
        seed += 1
    print(f"\nzero check, physics {args.physics}, {args.poses} poses, false-alarm rate "
          f"{args.false_alarm_rate:g}: {len(rows) // len(SCENARIOS)} checks per scenario of "
          f"{args.seeds} asked, {cells} calibrated cells x up to {k} checks "
          f"({time.perf_counter() - t0:.0f} s wall)")
    for f in failed:
        print(f"  calibration failed: {f}")
    none = [o for o in rows if o.scenario == "none"]
    joint = [o for o in rows if o.scenario == "joint"]
    block = [o for o in rows if o.scenario == "block"]
    print(f"no change: false alarms (verdict not unchanged) "
          f"{rate(sum(o.verdict != 'unchanged' for o in none), len(none))}, of which moved "
          f"{sum(o.verdict == 'moved' for o in none)} (requirement <= 2 %)")
    detected = [o for o in joint if o.verdict == "moved" and o.joint is not None
                and JOINT_NAMES[o.joint] in o.moved]
    within = [o for o in joint if np.isfinite(o.sigma_deg)
              and abs(o.estimate_deg - o.change_deg) <= 2 * o.sigma_deg]
    print(f"{args.change_deg:g} deg on one joint: detected (moved, that joint) "
          f"{rate(len(detected), len(joint))} (requirement >= 95 %); estimate within 2 sigma "
          f"{rate(len(within), len(joint))} (requirement >= 90 %)")
    for j in range(6):
        js = [o for o in joint if o.joint == j]
        if js:
            print(f"  {JOINT_NAMES[j]}: detected {sum(o in detected for o in js)}/{len(js)}, "
                  f"median sigma {np.nanmedian([o.sigma_deg for o in js]):.4f} deg, median |error| "
                  f"{np.median([abs(o.estimate_deg - o.change_deg) for o in js]):.4f} deg")
    verdicts = {v: sum(o.verdict == v for o in block) for v in ("unchanged", "inconclusive",
                                                                "moved")}
    print(f"{args.block_shift_mm:g} mm block shift: not moved "
          f"{rate(len(block) - verdicts['moved'], len(block))} (requirement >= 95 %); "
          f"verdicts {verdicts}")
    if rows:
        rt = np.array([o.robot_time_s for o in rows])
        dt = np.array([o.device_time_s for o in rows])
        print(f"robot time per check: median {np.median(rt):.1f} s (max {rt.max():.1f}; "
              f"requirement <= 60 s, moonshot 30 s), of which the devices' clock median "
              f"{np.median(dt):.1f} s, the host's median {np.median(rt - dt):.1f} s; moves "
              f"median {np.median([o.moves for o in rows]):.0f}")
    odd = [o for o in rows if (o.scenario == "none" and o.verdict != "unchanged")
           or (o.scenario == "joint" and o not in detected)
           or (o.scenario == "block" and o.verdict == "moved")]
    for o in odd[:10]:
        print(f"  cell {o.cell_seed} {o.scenario}: {o.verdict}: {o.reason}")


if __name__ == "__main__":
    main()
