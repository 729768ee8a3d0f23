"""`uscald compensate` on 1,000 targets: the time per target, and every target reached
to the calibrated model's own accuracy (its inverse kinematics checked by its forward
kinematics, independently of the solver's own test).

The calibration is a saved run (the fields the daemon stores) with a worn arm's D-H
deltas (+-0.3 mm, +-0.02 deg) and offsets in +-5 deg, the correction held its deployable
offsets plus 0.02 deg: compensation for a correction that is not the identified zero.
The targets are poses of the demo cell's transducer drawn in its scan volume (the box
over the block, the beam within 15 deg of down, the roll within +-30 deg).

Printed: the whole command (a subprocess: start, read, solve, print), the batched solve
per target, and one target at a time (median of 1,000 calls, each one numpy batch of
one: what a program asking target by target gets); the largest FK miss.

Usage: python benchmarks/compensate.py [--targets N] [--seed S]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from uscald.compensation import CalibratedCell, Target, compensate, pose_matrix, pose_values
from uscald.config import load_cell, load_robot
from uscald.deployment import deployable_offsets, sample_scan_poses
from uscald.identification.observations import JOINT_NAMES, CalibrationResult, Parameter

ROOT = Path(__file__).resolve().parent.parent
TOOL = np.array([30.0, 0.0, 120.0, 0.0, 90.0, 0.0])  # the demo's transducer face, x the beam


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cell = load_cell()
    robot = load_robot(cell.robot)
    mount = cell.transducer.to_mount()
    rng = np.random.default_rng(args.seed)
    params = [Parameter(f"dh_{k}_{i}", float(rng.uniform(-0.3, 0.3)), 0.0, "mm")
              for i in range(1, 7) for k in ("d", "a")]
    params += [Parameter(f"dh_alpha_{i}", float(rng.uniform(-0.02, 0.02)), 0.0, "deg")
               for i in range(1, 7)]
    res = CalibrationResult("bench", rng.uniform(-5.0, 5.0, 6), np.full(6, 1e-3), params)
    vol = cell.scan_volume_of()
    dep = deployable_offsets(robot, res, mount, sample_scan_poses(robot, mount, vol))
    held = dep.offsets_deg + 0.02
    cc = CalibratedCell(robot, res, np.zeros(6), held)
    result = {
        "offsets_deg": dict(zip(JOINT_NAMES, map(float, res.offsets_deg), strict=True)),
        "offset_sigma_deg": dict.fromkeys(JOINT_NAMES, 1e-3),
        "parameters": [{"name": p.name, "value": p.value, "sigma": p.sigma, "unit": p.unit}
                       for p in params],
        "correction_before": {"version": 0, "values_deg": [0.0] * 6},
        "proposed_correction_deg": [float(v) for v in held]}
    q = sample_scan_poses(robot, mount, replace(vol, samples=args.targets, seed=args.seed + 1))
    poses = robot.flange(np.radians(q)) @ pose_matrix(TOOL)
    body = {"tool": [float(v) for v in TOOL],
            "targets": [{"name": f"t{i}", "pose": [float(v) for v in pose_values(T)]}
                        for i, T in enumerate(poses)]}
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "run.json").write_text(json.dumps({"id": "bench", "state": "succeeded",
                                                        "result": result}))
        (Path(tmp) / "targets.json").write_text(json.dumps(body))
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "uscald", "compensate",
                            str(Path(tmp) / "targets.json"), "--result",
                            str(Path(tmp) / "run.json"), "--json"], capture_output=True,
                           text=True, cwd=ROOT, check=False)
        whole_s = time.perf_counter() - t0
    if p.returncode != 0:
        sys.exit(f"uscald compensate exited {p.returncode}: {p.stderr}")
    out = json.loads(p.stdout)
    got = np.array([r["joints_deg"] for r in out["results"]])
    # the check: the calibrated model's FK at the joints commanded (plus the zero the
    # held correction misses) against each target, computed here
    F = cc.arm.flange(np.radians(robot.convention.to_model(got) + cc.zero_deg))
    want = poses @ np.linalg.inv(pose_matrix(TOOL))
    miss_mm = np.linalg.norm(F[:, :3, 3] - want[:, :3, 3], axis=1)
    targets = [Target(t["name"], pose=np.array(t["pose"])) for t in body["targets"]]
    ref = np.array(cell.verification_reference_deg)
    t0 = time.perf_counter()
    compensate(cc, targets, TOOL, ref)
    batched_s = time.perf_counter() - t0
    one = []
    for t in targets:
        t0 = time.perf_counter()
        compensate(cc, [t], TOOL, ref)
        one.append(time.perf_counter() - t0)
    print(f"{len(targets)} targets in the demo cell's scan volume, a worn arm's calibration, "
          "held correction 0.02 deg off its deployable offsets")
    print(f"  reached                 {out['reached']} of {len(targets)} (failed "
          f"{out['failed']}); FK miss max {miss_mm.max():.2e} mm, median "
          f"{np.median(miss_mm):.2e} mm (the calibrated model's own accuracy against the "
          "arm, 0.03-0.09 mm, is 10^7 times larger)")
    print(f"  uscald compensate       {whole_s:.2f} s for the whole command "
          f"({1e3 * whole_s / len(targets):.2f} ms per target, start and I/O included)")
    print(f"  batched solve           {1e3 * batched_s / len(targets):.2f} ms per target")
    print(f"  one target at a time    median {1e3 * np.median(one):.2f} ms per target "
          f"(max {1e3 * np.max(one):.2f})")
    if out["failed"] or miss_mm.max() > 1e-6:
        sys.exit("a target was not reached to 1e-6 mm")


if __name__ == "__main__":
    main()
