"""`uscald fk` against an independent evaluation of the paper's Table 1.

The independent side reads ../shared/reference/paper_table1_dh.csv (or the table below
when shared/ is absent) and multiplies the four elementary D-H transforms in plain
Python floats, no numpy; the uscald side is the command itself (`uscald fk --model
--json`: Table 1's own angles; the subprocess run gives the paper's pose as the
controller reads it, so that the robot config's joint convention is crossed too).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import random
import subprocess
import sys
from pathlib import Path

from uscald.cli import main
from uscald.config import load_robot
from uscald.sim.paper import PAPER_POSE_CONTROLLER_DEG, PAPER_POSE_DEG

CSV = Path(__file__).resolve().parents[2] / "shared" / "reference" / "paper_table1_dh.csv"
FALLBACK = [(0, 0, 50, -90), (-90, 50, 500, 0), (0, 0, 0, 90), (0, -550, 0, 90),
            (-90, 0, 0, 90), (0, 215, 0, 0)]


def table1() -> tuple[list[tuple[float, float, float, float]], str]:
    if CSV.exists():
        with CSV.open() as fh:
            rows = [(float(r["theta_offset_deg"]), float(r["d_mm"]), float(r["a_mm"]),
                     float(r["alpha_deg"])) for r in csv.DictReader(fh)]
        return rows, str(CSV)
    return [tuple(map(float, r)) for r in FALLBACK], "the table in this script"  # type: ignore[misc]


def matmul(A: list[list[float]], B: list[list[float]]) -> list[list[float]]:
    return [[sum(A[i][k] * B[k][j] for k in range(4)) for j in range(4)] for i in range(4)]


Rows = list[tuple[float, float, float, float]]


def independent(q_deg: list[float], rows: Rows) -> list[list[float]]:
    T = [[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)]
    for q, (off, d, a, alpha) in zip(q_deg, rows, strict=True):
        t, al = math.radians(q + off), math.radians(alpha)
        rz = [[math.cos(t), -math.sin(t), 0, 0], [math.sin(t), math.cos(t), 0, 0],
              [0, 0, 1, 0], [0, 0, 0, 1]]
        tz = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, d], [0, 0, 0, 1]]
        tx = [[1, 0, 0, a], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
        rx = [[1, 0, 0, 0], [0, math.cos(al), -math.sin(al), 0],
              [0, math.sin(al), math.cos(al), 0], [0, 0, 0, 1]]
        for M in (rz, tz, tx, rx):
            T = matmul(T, M)
    return T


def uscald_fk(q: list[float]) -> dict[str, list]:  # type: ignore[type-arg]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["fk", *[repr(v) for v in q], "--model", "--json"])
    assert rc == 0
    return json.loads(buf.getvalue())  # type: ignore[no-any-return]


def main_bench(n: int = 500) -> None:
    rows, source = table1()
    rng = random.Random(0)
    robot = load_robot()  # its travel ranges, in the model's angles
    lo, hi = robot.joint_min_deg, robot.joint_max_deg
    poses = [[float(v) for v in PAPER_POSE_DEG], [0.0] * 6]
    poses += [[rng.uniform(a, b) for a, b in zip(lo, hi, strict=True)] for _ in range(n)]
    dp = dr = 0.0
    for q in poses:
        out = uscald_fk(q)
        T = independent(q, rows)
        dp = max(dp, max(abs(out["position_mm"][i] - T[i][3]) for i in range(3)))
        dr = max(dr, max(abs(out["rotation"][i][j] - T[i][j]) for i in range(3) for j in range(3)))
    # and the installed command itself, as a user runs it, on the paper's pose
    p = subprocess.run([sys.executable, "-m", "uscald", "fk",
                        *map(str, PAPER_POSE_CONTROLLER_DEG), "--json"],
                       capture_output=True, text=True, check=True)
    T = independent(poses[0], rows)
    dsub = max(abs(json.loads(p.stdout)["position_mm"][i] - T[i][3]) for i in range(3))
    print(f"reference: {source}")
    print(f"poses compared:                 {len(poses)} (in-process) + 1 (subprocess)")
    print(f"max position difference:        {dp:.3e} mm   (requirement <= 1e-6 mm)")
    print(f"max rotation entry difference:  {dr:.3e}")
    print(f"subprocess, paper's pose read as the controller's: {dsub:.3e} mm")
    print(f"paper's calibration pose flange: {[round(T[i][3], 4) for i in range(3)]} mm")


if __name__ == "__main__":
    main_bench()
