"""Whole calibrations through the devices: accuracy, search and robot time.

Each run is `uscald demo` (exact method): the emulated cell's controller, pulser-receiver
and digitizer on their real transports, the real clients, the echo-peak search, the
provisional zero between searches, the exact identification, the correction written and
the verification measured on the block. The emulators hold the truth (offsets, block
placement, squint, face position, thermometer error, the arm's repeatability and
encoder resolution, the echo's noise); the run never sees it. Scored against it:

- the paper's ten offset groups (the same offset on all six joints, -5 to 5 deg, Table 2)
  with the paper's calculated offsets beside ours, and the tool point at the cell's
  reference pose before and after (Table 3's magnitudes beside ours);
- 20 seeded offset sets drawn in +-5 deg.

Truth and fit share the robot's D-H model (the emulated arm is the nominal one): the
figures are those of the zero alone; model errors in the truth are issue 8's work.

The `1st-ord` column is the paper's first-order idea on the same observations: one
linear step of the measurement model about the nominal zero
(identification.first_order.taylor_step_offsets), its largest joint error.

Usage: python benchmarks/device_accuracy.py [--seeds N] [--no-paper] [--noise realistic|none]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
from paper_protocol import paper_table  # one reader of the paper's tables

from uscald.config import load_cell, load_robot
from uscald.demo import DemoRequest, run_demo
from uscald.sim.paper import PAPER_OFFSETS_DEG


def tool_deviation(out: dict[str, Any], offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tool point at the cell's reference pose: real less commanded, before and after."""
    cell = load_cell()
    robot = load_robot()
    mount = cell.transducer.to_mount()
    q = np.array(cell.verification_reference_deg)

    def point(qq: np.ndarray) -> np.ndarray:
        F = robot.flange(np.radians(qq))
        p: np.ndarray = F[:3, 3] + F[:3, :3] @ mount.face_mm
        return p

    before = point(q + offsets) - point(q)
    est = np.array(out["estimated_offsets_deg"])
    after = point(q - est + offsets) - point(q)
    return before, after


def line(tag: str, out: dict[str, Any]) -> str:
    e = np.abs(np.array(out["offset_error_deg"]))
    s = np.array(out["offset_sigma_deg"])
    mv = out["measured_verification"]
    v = out["verification"]
    return (f"{tag:>7} {e.max():9.5f} {s.max():8.5f} {int(np.sum(e <= 2 * s)):3d}/6 "
            f"{v['before_max_mm']:8.2f} {v['after_max_mm']:8.4f} "
            f"{mv['max_abs_height_error_mm']:8.4f} {out['n_observations']:4d} "
            f"{out['moves']:5d} {out['moves_per_observation']['median']:5.1f} "
            f"{out['moves_per_observation']['median_refine_only']:5.1f} "
            f"{out['search_error_deg']['max']:7.4f} {out['robot_time_s']:7.1f} "
            f"{out['wall_time_s']:6.1f} {out['first_order']['max_abs_error_deg']:8.4f}")


HEAD = (f"{'run':>7} {'max|err|':>9} {'max sig':>8} {'2sig':>5} {'before':>8} {'after':>8} "
        f"{'height':>8} {'obs':>4} {'moves':>5} {'med':>5} {'medR':>5} {'inc max':>7} "
        f"{'robot s':>7} {'wall s':>6} {'1st-ord':>8}\n"
        f"{'':>7} {'deg':>9} {'deg':>8} {'':>5} {'mm':>8} {'mm':>8} {'mm':>8} {'':>4} "
        f"{'':>5} {'/obs':>5} {'/obs':>5} {'deg':>7} {'':>7} {'':>6} {'deg':>8}")


def summary(name: str, runs: list[dict[str, Any]]) -> None:
    err = np.array([r["offset_error_deg"] for r in runs])
    sig = np.array([r["offset_sigma_deg"] for r in runs])
    after = np.array([r["verification"]["after_max_mm"] for r in runs])
    height = np.array([r["measured_verification"]["max_abs_height_error_mm"] for r in runs])
    inc_max = np.array([r["search_error_deg"]["max"] for r in runs])
    inc_med = np.array([r["search_error_deg"]["median"] for r in runs])
    med_r = np.array([r["moves_per_observation"]["median_refine_only"] for r in runs])
    robot = np.array([r["robot_time_s"] for r in runs])
    wall = np.array([r["wall_time_s"] for r in runs])
    budget = np.array([[r["budget"][k] for k in ("travel_s", "search_s", "settle_s", "pulse_s")]
                       for r in runs])
    within = float(np.mean(np.abs(err) <= 2 * sig))
    print(f"\n{name}: {len(runs)} runs")
    print(f"  max joint error              {np.abs(err).max():.5f} deg   (requirement <= 0.01)")
    fo = np.array([r["first_order"]["offset_error_deg"] for r in runs])
    print(f"  first-order step beside it   max {np.abs(fo).max():.4f} deg, median of runs "
          f"{np.median(np.abs(fo).max(axis=1)):.4f} deg (the paper's Taylor step, same data)")
    print(f"  max deviation, 20 poses      {after.max():.4f} mm    (requirement <= 0.1; "
          "3-D, real tool point, from the truth)")
    print(f"  max measured height error    {height.max():.4f} mm    (through the devices)")
    print(f"  errors within 2 sigma        {100 * within:.1f} % of {err.size} "
          "(requirement >= 90 %)")
    print(f"  real incidence at the peaks  median {np.median(inc_med):.4f}, max "
          f"{inc_max.max():.4f} deg (requirement <= 0.01; a side lobe would be ~1.1)")
    print(f"  moves per observation, refine only: median of runs {np.median(med_r):.1f}, "
          f"max {med_r.max():.1f} (requirement: median <= 20)")
    print(f"  modelled robot time          median {np.median(robot):.1f} s, max "
          f"{robot.max():.1f} s (requirement <= 300, aim 180)")
    print("  robot time split (median s)  travel {:.1f}, search {:.1f}, settle {:.1f}, "
          "pulses {:.1f}".format(*np.median(budget, axis=0)))
    print(f"  wall time                    median {np.median(wall):.1f} s, max "
          f"{wall.max():.1f} s")
    ang = np.array([r["weights"]["angle_sigma_deg"] for r in runs])
    dist = np.array([r["weights"]["distance_sigma_mm"] for r in runs])
    print(f"  estimated sigmas (median)    angles {np.median(ang):.4f} deg, water paths "
          f"{np.median(dist):.4f} mm (assumed before the fit: 0.01 deg, 0.015 mm)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--no-paper", action="store_true")
    ap.add_argument("--noise", default="realistic", choices=("realistic", "none"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    if not args.no_paper:
        t2 = paper_table("paper_table2_joint_space.csv")
        t3 = paper_table("paper_table3_cartesian.csv")
        print("The paper's offset groups (the same offset on all six joints), through the "
              f"devices, noise {args.noise}; the poses re-taught by the operator's jog on the "
              "real arm,\nas the paper's calibration pose was (a same-sign 5 deg on every joint "
              "puts the old teach poses 13-17 deg off\nnormal and the transducer inside the "
              "block)\n" + HEAD)
        paper_runs = []
        rows = []
        for i, a in enumerate(PAPER_OFFSETS_DEG):
            out = run_demo(DemoRequest(offsets_deg=(float(a),) * 6, seed=100 + i,
                                       noise=args.noise, reteach=True))
            paper_runs.append(out)
            print(line(f"{a:+.0f} deg", out), flush=True)
            rows.append((a, out))
        print("\nTable 2: calculated offset less introduced, deg (paper | ours)")
        for a, out in rows:
            pe = np.array(t2.get(float(a), [np.nan] * 6)) - a
            print(f"  {a:+3.0f} | " + " ".join(f"{v:6.2f}" for v in pe) + " | "
                  + " ".join(f"{v:8.5f}" for v in out["offset_error_deg"]))
        print("\nTable 3: tool point deviation, mm, dX dY dZ (paper at its pose | ours at the "
              "cell's reference pose)")
        for a, out in rows:
            b, af = tool_deviation(out, np.full(6, float(a)))
            p = t3.get(float(a), [np.nan] * 6)
            print(f"  {a:+3.0f} | before " + " ".join(f"{v:7.2f}" for v in p[:3]) + " | "
                  + " ".join(f"{v:7.2f}" for v in b) + " || after "
                  + " ".join(f"{v:5.2f}" for v in p[3:]) + " | "
                  + " ".join(f"{v:7.4f}" for v in af))
        summary("paper groups", paper_runs)
    print(f"\n{args.seeds} seeded offset sets in +-5 deg, noise {args.noise}\n" + HEAD)
    runs = []
    for seed in range(args.seeds):
        out = run_demo(DemoRequest(seed=seed, noise=args.noise))
        runs.append(out)
        print(line(str(seed), out), flush=True)
    summary("seeded sets", runs)
    print(f"\n(benchmark wall time {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
