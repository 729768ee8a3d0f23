"""The echo-peak search against a plain grid search, on the same emulated cell.

For each case (a seed and a face) the emulated cell is built with its hidden zero, and a
prediction of normal incidence is made as the procedure would once its provisional zero
exists: the true zero, then a start error of `--start-deg` in a seeded direction (a
typical error of the first predictions; later ones are better). From that same start:

- uscald's search (uscald.search.EchoSearch.find_peak: three-point log-amplitude fits,
  recentred until the step is within its noise);
- a plain grid: step and shoot over a square of +-`--grid-span-deg` at `--grid-step-deg`,
  the same pulses per point, then the pose of the largest amplitude is read.

Printed: moves, pulses, modelled robot time per observation, and the real incidence
(from the emulator's truth) where each ended, median and max over the cases.

Usage: python benchmarks/search_vs_grid.py [--cases N] [--start-deg D]
"""

from __future__ import annotations

import argparse
import asyncio
import math
from dataclasses import replace

import numpy as np

from uscald.calibration import DeviceEndpoints, close_devices, open_devices
from uscald.config import load_cell, load_robot
from uscald.identification.sequential import predict_normal_incidence, provisional_zero
from uscald.search import EchoSearch, SearchSettings, tilt_targets
from uscald.sim.cell import EmulatedCell
from uscald.sim.echo import echo_geometry


def incidence_deg(emu: EmulatedCell) -> float:
    w = emu.world
    g = echo_geometry(w.robot, w.truth.mount, w.truth.block, w.true_joints_rad())
    return math.degrees(g.incidence_rad) if g is not None else float("nan")


async def one_case(seed: int, face: int, start_deg: float, span: float,
                   step: float) -> tuple[dict[str, float], dict[str, float]]:
    robot, cell = load_robot(), load_cell()
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    emu = EmulatedCell(robot, cell, seed, can_channel=f"grid-{seed}-{face}")
    ends = await emu.start()
    devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
    try:
        await devices.pulser.configure(cell.pulser.commands())
        search = EchoSearch(robot, mount, block, devices.controller, devices.pulser,
                            devices.digitizer, settings=SearchSettings(),
                            water_temperature_c=20.0, gain_db=20.0, prf_hz=1000.0)
        search.reference_amplitude_pct = 60.0
        z0 = provisional_zero(robot, mount, block, [])
        z = replace(z0, x=np.concatenate([np.radians(emu.world.truth.offsets_deg), z0.x[6:]]),
                    covariance=z0.covariance * 1e-6)
        exact = predict_normal_incidence(robot, mount, block, z,
                                         np.array(cell.teach[face].joints_deg), face)
        assert exact is not None
        a = np.random.default_rng([seed, face]).uniform(0, 2 * math.pi)
        q, _ = tilt_targets(robot, block, exact, z.offsets_deg,
                            np.array([[start_deg * math.cos(a), start_deg * math.sin(a)]]))
        start = replace(search.prediction_at(q[0], z.offsets_deg, exact),
                        water_path_mm=exact.water_path_mm)
        b0 = replace(search.budget)
        await search.find_peak(face, start, z.offsets_deg)
        ours = {"moves": search.budget.moves - b0.moves,
                "pulses": search.budget.pulses - b0.pulses,
                "robot_s": search.budget.robot_time_s - b0.robot_time_s,
                "incidence_deg": incidence_deg(emu)}
        # The plain grid from the same start.
        b1 = replace(search.budget)
        await search.move(start.joints_deg, travel=True)
        n = round(span / step)
        grid = [(i * step, j * step) for i in range(-n, n + 1) for j in range(-n, n + 1)]
        qs, oks = tilt_targets(robot, block, start, z.offsets_deg, np.array(grid))
        best = (-1.0, start.joints_deg)
        for qi, oki in zip(qs, oks, strict=True):
            if not oki:
                continue
            await search.move(qi)
            shot = await search.shoot(search.settings.refine_pulses)
            if shot.amplitude_pct > best[0]:
                best = (shot.amplitude_pct, qi)
        await search.move(best[1])
        await search.shoot(search.settings.final_pulses)
        grid_out = {"moves": search.budget.moves - b1.moves,
                    "pulses": search.budget.pulses - b1.pulses,
                    "robot_s": search.budget.robot_time_s - b1.robot_time_s,
                    "incidence_deg": incidence_deg(emu)}
        return ours, grid_out
    finally:
        await close_devices(devices)
        await emu.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--start-deg", type=float, default=0.3)
    ap.add_argument("--grid-span-deg", type=float, default=0.6)
    ap.add_argument("--grid-step-deg", type=float, default=0.05)
    args = ap.parse_args()
    res: dict[str, list[dict[str, float]]] = {"uscald search": [], "plain grid": []}
    for k in range(args.cases):
        ours, grid = asyncio.run(one_case(k // 3, k % 3, args.start_deg, args.grid_span_deg,
                                          args.grid_step_deg))
        res["uscald search"].append(ours)
        res["plain grid"].append(grid)
        print(f"case {k:2d} (seed {k // 3}, face {k % 3}): ours {ours['moves']:4.0f} moves, "
              f"{ours['incidence_deg']:.4f} deg | grid {grid['moves']:4.0f} moves, "
              f"{grid['incidence_deg']:.4f} deg", flush=True)
    print(f"\n{args.cases} cases, start {args.start_deg} deg off normal; grid +-"
          f"{args.grid_span_deg} deg at {args.grid_step_deg} deg")
    print(f"{'method':>14} {'moves':>7} {'pulses':>7} {'robot s':>8} {'incidence deg':>22}")
    print(f"{'':>14} {'median':>7} {'median':>7} {'median':>8} {'median':>10} {'max':>11}")
    for name, rows in res.items():
        m = {k: np.array([r[k] for r in rows]) for k in rows[0]}
        print(f"{name:>14} {np.median(m['moves']):7.0f} {np.median(m['pulses']):7.0f} "
              f"{np.median(m['robot_s']):8.2f} {np.median(m['incidence_deg']):10.4f} "
              f"{np.max(m['incidence_deg']):11.4f}")


if __name__ == "__main__":
    main()
