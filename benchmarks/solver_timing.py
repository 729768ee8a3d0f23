"""Time of the exact identification of 60 observations, on one core.

The observations come from a realistic-noise calibration of the demo cell (3 taught,
9 coarse and 48 fine poses). The identification (`uscald.identification.exact.identify`,
observability checks and covariance included) is timed 50 times; the median is printed
with the quartiles. BLAS is held to one thread before numpy loads.

Usage: python benchmarks/solver_timing.py [--repeat N]
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from uscald.config import load_cell, load_robot  # noqa: E402
from uscald.identification.exact import identify  # noqa: E402
from uscald.procedure import FINE, ProcedureSettings, calibrate  # noqa: E402
from uscald.sim.twin import MOUNT_ERRORS, GeometricTwin, HiddenTruth, noise_profile  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=50)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    robot = load_robot()
    cell = load_cell()
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    prof = noise_profile("realistic")
    truth = HiddenTruth.draw(np.random.default_rng(1), block, mount,
                             errors=MOUNT_ERRORS["realistic"], noise=prof)
    twin = GeometricTwin(robot, truth, prof, 1)
    teach = [(np.array(t.joints_deg), t.face) for t in cell.teach]
    settings = ProcedureSettings(fine=dataclasses.replace(FINE, n_poses=48))
    obs = calibrate(robot, mount, block, teach, twin, settings=settings).observations
    assert len(obs) == 60, len(obs)
    identify(robot, mount, block, obs)  # warm-up
    t = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = identify(robot, mount, block, obs)
        t.append(time.perf_counter() - t0)
    q1, med, q3 = np.percentile(np.array(t) * 1e3, [25, 50, 75])
    print(f"observations: {len(obs)}   unknowns: {len(res.parameters)}   "
          f"function evaluations: {res.iterations}")
    print(f"identification time, median of {args.repeat}: {med:.1f} ms "
          f"(quartiles {q1:.1f} / {q3:.1f} ms; requirement <= 50 ms on one core)")
    print(f"max joint error of this run: {np.max(np.abs(res.offsets_deg - truth.offsets_deg)):.5f}"
          " deg")


if __name__ == "__main__":
    main()
