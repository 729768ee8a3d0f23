"""The paper's simulation (section 5.1) reproduced on the twin: Tables 2 and 3.

The same offset on all six joints, -5 to 5 deg, at the paper's calibration pose, noise
`none` (the paper's simulation had none), no tool errors. For each case: the paper's
calculated offsets beside uscald's first-order method (the paper's, as implemented) and
the exact method; then the tool-point deviation at the calibration pose before and after
(Table 3). The improvement per axis is 1 - mean|after| / mean|before| over the ten cases,
as the paper's 96 / 88 / 94 %.

Usage: python benchmarks/paper_protocol.py [--noise none|realistic] [--step DEG]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from uscald.config import load_cell, load_robot
from uscald.sim.paper import PAPER_OFFSETS_DEG, PAPER_POSE_DEG, run_paper_case
from uscald.sim.twin import noise_profile

REF = Path(__file__).resolve().parents[2] / "shared" / "reference"


def paper_table(name: str) -> dict[float, list[float]]:
    p = REF / name
    if not p.exists():
        return {}
    with p.open() as fh:
        return {float(r[0]): [float(v) for v in r[1:]] for r in list(csv.reader(fh))[1:]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise", default="none", choices=("none", "realistic"))
    ap.add_argument("--step", type=float, default=0.5, help="first-order step, deg")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    robot = load_robot()
    mount = load_cell().transducer.to_mount()
    t2 = paper_table("paper_table2_joint_space.csv")
    t3 = paper_table("paper_table3_cartesian.csv")
    print(f"paper protocol: pose {PAPER_POSE_DEG.tolist()} deg, noise {args.noise}, "
          f"first-order step {args.step} deg")
    print("\nTable 2, joint space: calculated offset minus introduced offset, deg")
    print(f"{'offset':>6} | {'paper J1..J6':^41} | {'ours, first-order J1..J6':^41} | "
          f"{'exact max|err|':>14} {'sigma max':>9}")
    runs = []
    for a in PAPER_OFFSETS_DEG:
        seed = args.seed * 100 + int(a) + 5
        r = run_paper_case(robot, mount, float(a), noise_profile(args.noise), seed,
                           step_deg=args.step)
        runs.append(r)
        assert r.exact is not None
        fo = r.first_order.offsets_deg - a
        pe = np.array(t2.get(float(a), [np.nan] * 6)) - a
        ex = r.exact.result.offsets_deg - a
        print(f"{a:6.0f} | " + " ".join(f"{v:6.2f}" for v in pe) + " | "
              + " ".join(f"{v:6.3f}" for v in fo) + f" | {np.max(np.abs(ex)):14.2e} "
              f"{np.max(r.exact.result.offset_sigma_deg):9.1e}")
    cases = list(zip(runs, PAPER_OFFSETS_DEG, strict=True))
    fo_err = np.array([r.first_order.offsets_deg - a for r, a in cases])
    pa_err = np.array([np.array(t2[float(a)]) - a for a in PAPER_OFFSETS_DEG]) if t2 else None
    ex_err = np.array([r.exact.result.offsets_deg - a for r, a in cases if r.exact])
    print("\nmax |error| per joint, deg:       J1      J2      J3      J4      J5      J6")
    if pa_err is not None:
        print("  paper (Table 2)             "
              + " ".join(f"{v:7.3f}" for v in np.abs(pa_err).max(0)))
    print("  ours, first-order           " + " ".join(f"{v:7.3f}" for v in np.abs(fo_err).max(0)))
    print("  ours, exact                 " + " ".join(f"{v:7.0e}" for v in np.abs(ex_err).max(0)))
    if pa_err is not None:
        ratio = np.abs(fo_err).max(0) / np.abs(pa_err).max(0)
        print("  first-order / paper         " + " ".join(f"{v:7.2f}" for v in ratio))

    print("\nTable 3, tool point at the calibration pose, mm (dX dY dZ)")
    print(f"{'offset':>6} | {'paper before':^23} | {'ours before':^23} | {'paper after':^20} | "
          f"{'ours first-order after':^23} | {'ours exact after':^16}")
    for r, a in cases:
        pb = t3.get(float(a), [np.nan] * 6)
        print(f"{a:6.0f} | " + " ".join(f"{v:7.2f}" for v in pb[:3]) + " | "
              + " ".join(f"{v:7.2f}" for v in r.tcp_deviation_before_mm) + " | "
              + " ".join(f"{v:6.2f}" for v in pb[3:]) + " | "
              + " ".join(f"{v:7.3f}" for v in r.tcp_deviation_first_order_mm) + " | "
              + f"{np.max(np.abs(r.tcp_deviation_exact_mm)):16.1e}")
    before = np.array([r.tcp_deviation_before_mm for r in runs])
    fo_after = np.array([r.tcp_deviation_first_order_mm for r in runs])
    ex_after = np.array([r.tcp_deviation_exact_mm for r in runs])

    def improvement(after: np.ndarray) -> str:
        imp = 100 * (1 - np.abs(after).mean(0) / np.abs(before).mean(0))
        return " / ".join(f"{v:.2f} %" for v in imp)

    print("\nimprovement X / Y / Z:")
    print("  paper (section 5.1):   96 % / 88 % / 94 %")
    if t3:
        pb = np.array([t3[float(a)][:3] for a in PAPER_OFFSETS_DEG])
        pa = np.array([t3[float(a)][3:] for a in PAPER_OFFSETS_DEG])
        imp = 100 * (1 - np.abs(pa).mean(0) / np.abs(pb).mean(0))
        print("  paper, from Table 3:  " + " / ".join(f"{v:.1f} %" for v in imp))
    print("  ours, first-order:    " + improvement(fo_after))
    print("  ours, exact:          " + improvement(ex_after))
    print(f"\nexact method: max joint error {np.abs(ex_err).max():.2e} deg (requirement <= 1e-4), "
          f"max tool-point deviation after {np.abs(ex_after).max():.2e} mm (requirement <= 0.001)")
    print(f"exact method: observations per case "
          f"{sorted({len(r.exact.observations) for r in runs if r.exact})}")  # type: ignore[union-attr]


if __name__ == "__main__":
    main()
