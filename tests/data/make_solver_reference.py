"""Write tests/data/solver_reference.json: seeded identification problems and what the
solver returned for them, the reference tests/test_solver_reference.py holds the solver
to (its estimates, sigmas and covariance, to tight tolerances).

Made once with the implementation before the vectorised model and the shared fits
(issue 21); rerun only when a change of the results is intended, and say so in the
commit. The observations are stored with the results, so that the test only solves:

- "daemon": one dry run of the daemon's procedure against the emulated demo cell (seed 1,
  the arm with its factory D-H errors), the problem benchmarks/solver_timing.py times:
  the cell's extended weighted fit and the offsets-only steering fit;
- "factory": the procedure on a twin with factory D-H errors and the extended plan
  (tests/test_model_errors.py's cells, seed 0): extended, extended weighted;
- "nominal": the procedure on a twin whose arm is the model (seed 101, realistic noise):
  the default fit and the weighted one;
- "compliance": the factory cell's observations with joints 2 and 3's compliance
  estimated (the robot model's masses).

Usage: PYTHONPATH=. python tests/data/make_solver_reference.py
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE.parent.parent / "benchmarks")]

from conftest import make_twin, teach_poses  # noqa: E402
from solver_timing import run_observations  # noqa: E402

from uscald.config import load_cell, load_robot  # noqa: E402
from uscald.identification.exact import build_model, fitted_options, identify  # noqa: E402
from uscald.identification.model import IdentificationOptions  # noqa: E402
from uscald.identification.observations import CalibrationResult, Observation  # noqa: E402
from uscald.identification.weighting import identify_weighted  # noqa: E402
from uscald.planning import EXTENDED_FINE  # noqa: E402
from uscald.procedure import ProcedureSettings, calibrate  # noqa: E402
from uscald.sim.twin import (  # noqa: E402
    MOUNT_ERRORS,
    GeometricTwin,
    HiddenTruth,
    model_errors,
    noise_profile,
)


def covariance(robot: Any, mount: Any, block: Any, obs: list[Observation],
               opts: IdentificationOptions, res: CalibrationResult) -> list[list[float]]:
    """The result's covariance s^2 (J^T J)^-1 (internal units), J at its estimate."""
    model = build_model(robot, mount, block, obs, fitted_options(opts, res))
    x = np.array([p.value / model.layout.report_scale(p.name) for p in res.parameters
                  if p.name in model.layout.index])
    _, J = model.evaluate(x)
    assert J is not None
    cov = np.linalg.pinv(J.T @ J) * res.variance_factor
    return [[float(v) for v in row] for row in cov]


def result_dict(robot: Any, mount: Any, block: Any, obs: list[Observation],
                opts: IdentificationOptions, res: CalibrationResult) -> dict[str, Any]:
    d = res.summary_dict()
    d["residuals"] = [[float(v) for v in row] for row in res.residuals]
    d["singular_values"] = [float(v) for v in res.singular_values]
    d["covariance"] = covariance(robot, mount, block, obs, opts, res)
    return d


def options_dict(o: IdentificationOptions) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(o).items()}


def main() -> None:
    robot, cell = load_robot(), load_cell()
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    problems: dict[str, tuple[list[Observation], list[tuple[str, str, IdentificationOptions]]]]
    problems = {}

    obs, opt, _ = asyncio.run(run_observations(1))
    problems["daemon"] = (obs, [("weighted", "extended", opt.identification),
                                ("identify", "steering", opt.steering)])

    noise, tol = noise_profile("realistic"), 0.005
    errors = MOUNT_ERRORS["levelled"].within(squint_out_of_plane_tol_deg=tol, yaw_tol_deg=tol)
    ext = IdentificationOptions(squint_out_of_plane_tol_deg=tol, block_yaw_tol_deg=tol,
                                estimate_block_tilt=("x", "y"), extended=True)
    truth = HiddenTruth.draw(np.random.default_rng(0), block, mount, errors=errors,
                             noise=noise, robot=robot, model=model_errors("factory"))
    tw = GeometricTwin(robot, truth, noise, 0)
    obs = calibrate(robot, mount, block, teach_poses(cell), tw,
                    options=replace(ext, extended=False, gross_error_alpha=0.0),
                    settings=ProcedureSettings(fine=EXTENDED_FINE)).observations
    problems["factory"] = (obs, [("identify", "extended", ext),
                                 ("weighted", "extended", ext)])
    problems["compliance"] = (obs, [("identify", "compliance", replace(
        ext, estimate_compliance=(2, 3)))])

    tw = make_twin(robot, block, mount, 101, "realistic")
    obs = calibrate(robot, mount, block, teach_poses(cell), tw).observations
    problems["nominal"] = (obs, [("identify", "default", IdentificationOptions()),
                                 ("weighted", "default", IdentificationOptions())])

    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                            cwd=HERE).stdout.strip()
    out: dict[str, Any] = {"made_at_commit": commit, "problems": {}}
    for name, (obs, fits) in problems.items():
        entry: dict[str, Any] = {
            "observations": [{"joints_deg": [float(v) for v in o.joints_deg],
                              "face": int(o.face), "water_path_mm": float(o.water_path_mm)}
                             for o in obs],
            "fits": [],
        }
        for call, label, opts in fits:
            if call == "weighted":
                res, used = identify_weighted(robot, mount, block, obs, opts)
            else:
                res, used = identify(robot, mount, block, obs, opts), opts
            entry["fits"].append({
                "call": call, "label": label, "options": options_dict(opts),
                "used_options": options_dict(used),
                "result": result_dict(robot, mount, block, obs, used, res),
            })
            print(f"{name} {call} {label}: {len(obs)} observations, "
                  f"{len(res.parameters)} parameters")
        out["problems"][name] = entry
    (HERE / "solver_reference.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
