"""Write tests/data/dry_runs.json: whole dry runs of the daemon's procedure and the
daemon's solve of each, as the implementation importable returns it.

`observations`: the observations of a dry run (uscald.calibration.run_calibration
against the emulated demo cell, realistic noise, the arm with its factory D-H errors:
benchmarks/solver_timing.py's problem) for seeds 1 to 6, with the cell's extended
identification options; ~15 s a run. `results`: the daemon's solve of each
(identify_weighted with those options) and of GROSS, one reading of a run made wrong:
the GrossError it raises, and the solve with the named observation left out. Made with
the implementation before the weighted fit's warm starts (issue 21): main at 636d915,
the cold MINPACK path with the squints' priors and the lost motion (the beam-direction
and lost-motion merges), both parts rerun there when the solver branch was merged with
it; tests/test_solver_warm.py holds the current one to it. Rerun `results` only when a
change of the results is intended, and say so in the commit.

Usage: PYTHONPATH=<the implementation> python tests/data/make_dry_runs.py observations|results
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent.parent / "benchmarks")]

from solver_timing import run_observations  # noqa: E402

SEEDS = range(1, 7)
# (run, observation, joint index, deg added to its reading): found with the estimated
# sigmas only (the final fit: 0.02 deg of joint 6 turns the beam, 7 of their sigmas and
# 2 of the assumed), and found with the assumed ones (the first fit: 0.05 deg of joint
# 4, a water path 6 sigma long)
GROSS = [("1", 10, 5, 0.02), ("1", 40, 3, 0.05)]
FILE = HERE / "dry_runs.json"


def observations() -> None:
    runs: dict[str, Any] = {}
    for seed in SEEDS:
        obs, opt, truth = asyncio.run(run_observations(seed))
        runs[str(seed)] = {
            "observations": [{"joints_deg": [float(v) for v in o.joints_deg],
                              "face": int(o.face), "water_path_mm": float(o.water_path_mm),
                              "holder": int(o.holder)}
                             for o in obs],
            "true_offsets_deg": [float(v) for v in truth],
        }
        print(f"seed {seed}: {len(obs)} observations")
    options = {k: list(v) if isinstance(v, tuple) else v
               for k, v in asdict(opt.identification).items()}
    out = {"options": options, "runs": runs}
    FILE.write_text(json.dumps(out, indent=1) + "\n")


def results() -> None:
    from uscald.config import load_cell, load_robot
    from uscald.identification.model import IdentificationOptions
    from uscald.identification.observations import GrossError, Observation
    from uscald.identification.weighting import identify_weighted

    data = json.loads(FILE.read_text())
    opts = IdentificationOptions(**{k: tuple(v) if isinstance(v, list) else v
                                    for k, v in data["options"].items()})
    robot, cell = load_robot(), load_cell()
    mount, block = cell.transducer.to_mount(), cell.block.to_block()

    def solve(obs: list[Observation]) -> dict[str, Any]:
        res, used = identify_weighted(robot, mount, block, obs, opts)
        return {"offsets_deg": [float(v) for v in res.offsets_deg],
                "offset_sigma_deg": [float(v) for v in res.offset_sigma_deg],
                "parameters": [[p.name, p.value, p.sigma] for p in res.parameters],
                "identifiable": list(res.identifiable),
                "variance_factor": res.variance_factor,
                "angle_sigma_deg": used.angle_sigma_deg,
                "distance_sigma_mm": used.distance_sigma_mm}

    def observations_of(run: str) -> list[Observation]:
        return [Observation(np.array(o["joints_deg"]), o["face"], o["water_path_mm"],
                            o.get("holder", 0))
                for o in data["runs"][run]["observations"]]

    for run, entry in data["runs"].items():
        entry["result"] = solve(observations_of(run))
        print(f"run {run}: {len(entry['result']['parameters'])} unknowns")
    data["gross"] = []
    for run, i, joint, deg in GROSS:
        obs = observations_of(run)
        q = obs[i].joints_deg.copy()
        q[joint] += deg
        obs[i] = Observation(q, obs[i].face, obs[i].water_path_mm, obs[i].holder)
        try:
            identify_weighted(robot, mount, block, obs, opts)
            raise SystemExit(f"run {run}, observation {i}: no gross error")
        except GrossError as exc:
            err = exc
        assert err.observation is not None
        data["gross"].append({
            "run": run, "observation": i, "joint": joint, "deg": deg,
            "kind": err.kind, "named": err.observation,
            "variance_factor": err.variance_factor, "message": str(err),
            "without": solve(obs[:err.observation] + obs[err.observation + 1:])})
        print(f"run {run}, observation {i}: {err}")
    data["results_made_at_commit"] = subprocess.run(
        ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=HERE).stdout.strip()
    FILE.write_text(json.dumps(data, indent=1) + "\n")


if __name__ == "__main__":
    {"observations": observations, "results": results}[sys.argv[1]]()
