"""Accuracy under the `realistic` noise profile: 20 seeded cells, offsets drawn in +-5 deg.

Each seed draws a cell (joint offsets, block position, beam squint, face position,
thermometer error) on the nominal arm (`--model-errors none`: the zero alone;
benchmarks/device_accuracy.py has the default truth, with D-H errors) and runs the whole
`uscald demo` procedure on it. Printed: the exact
method's largest joint error, the largest deviation at the 20 verification poses, the
share of errors within 2 sigma; and the paper's first-order method on the same seeds.

Usage: python benchmarks/realistic_accuracy.py [--seeds N]
"""

from __future__ import annotations

import argparse

import numpy as np

from uscald.calibration import CalibrationFailedError
from uscald.demo import DemoRequest, run_demo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args()
    errs, sig, after, before, nobs, fo_err, fo_after = [], [], [], [], [], [], []
    print(f"{'seed':>4} {'max|err| deg':>12} {'max sigma':>10} {'before mm':>10} "
          f"{'after mm':>9} {'obs':>4} | {'first-order max|err|':>20} {'after mm':>9}")
    failed: list[str] = []
    for seed in range(args.seeds):
        try:
            ex = run_demo(DemoRequest(seed=seed, noise="realistic", method="exact",
                                      model_errors="none"))
        except CalibrationFailedError as exc:
            failed.append(f"seed {seed}: {exc}")
            print(f"{seed:4d} FAILED: {exc}", flush=True)
            continue
        fo = run_demo(DemoRequest(seed=seed, noise="realistic", method="first-order"))
        e = np.array(ex["offset_error_deg"])
        errs.append(e)
        sig.append(np.array(ex["offset_sigma_deg"]))
        after.append(ex["verification"]["after_max_mm"])
        before.append(ex["verification"]["before_max_mm"])
        nobs.append(ex["n_observations"])
        fo_err.append(np.array(fo["offset_error_deg"]))
        fo_after.append(fo["verification"]["after_max_mm"])
        print(f"{seed:4d} {np.abs(e).max():12.5f} {max(ex['offset_sigma_deg']):10.5f} "
              f"{before[-1]:10.2f} {after[-1]:9.4f} {nobs[-1]:4d} | "
              f"{np.abs(fo_err[-1]).max():20.3f} {fo_after[-1]:9.3f}", flush=True)
    print(f"\nexact: {len(errs)} of {args.seeds} runs succeeded"
          + "".join(f"\n  failed: {f}" for f in failed))
    if not errs:
        return
    E, S = np.array(errs), np.array(sig)
    within = np.mean(np.abs(E) <= 2 * S)
    print()
    print(f"exact: max joint error over {len(errs)} seeds: {np.abs(E).max():.5f} deg "
          "(requirement <= 0.01)")
    print("exact: max joint error per joint, deg: "
          + " ".join(f"J{j + 1} {v:.5f}" for j, v in enumerate(np.abs(E).max(0))))
    print(f"exact: max deviation at the verification poses: {max(after):.4f} mm "
          f"(requirement <= 0.1; paper's experiment: about 3 mm); "
          f"before: up to {max(before):.1f} mm")
    print(f"exact: errors within 2 sigma: {100 * within:.1f} % of {E.size} "
          "(requirement >= 90 %)")
    rms_z = np.sqrt(np.mean((E / S) ** 2))
    print(f"exact: RMS of error / sigma: {rms_z:.2f} (1 if sigma is right)")
    print(f"exact: observations per calibration: {min(nobs)}..{max(nobs)}")
    print(f"first-order (paper), same seeds: max joint error {np.abs(np.array(fo_err)).max():.3f}"
          f" deg, max deviation after {max(fo_after):.3f} mm")


if __name__ == "__main__":
    main()
