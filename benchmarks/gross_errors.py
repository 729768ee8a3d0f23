"""Refusal and gross-error screening over seeded cells with realistic noise (issue 8).

Each seed draws a cell (realistic noise and tool errors, offsets in +-5 deg, the geometric
twin as in tests/conftest.py) and runs the procedure; then, on its 57 observations:

- estimate the out-of-plane squint; estimate the block's yaw (estimate_block_tilt=z);
  each face alone; a holder 0.3 deg from coaxial (its own twin and calibration):
  counted as refused (an UnobservableError), flagged (returned with a warning in words
  and the offsets within 5 sigma of the truth) or silently wrong (anything else);
- one observation's face label changed; one water path read 5 mm long: counted as named
  when the GrossError names that observation (and, for the label, the face it fits);
- the untouched observations: counted as passed when returned without a warning.

Usage: python benchmarks/gross_errors.py [--seeds N]
"""

from __future__ import annotations

import argparse
import itertools
import time
from collections.abc import Callable

import numpy as np

from uscald.config import load_cell, load_robot
from uscald.errors import NoEchoError
from uscald.geometry import TransducerMount
from uscald.identification.exact import identify
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import (
    CalibrationResult,
    GrossError,
    Observation,
    UnobservableError,
)
from uscald.procedure import calibrate
from uscald.sim.twin import MOUNT_ERRORS, GeometricTwin, HiddenTruth, noise_profile

ROBOT = load_robot()
CELL = load_cell()
MOUNT, BLOCK = CELL.transducer.to_mount(), CELL.block.to_block()
TEACH = [(np.array(t.joints_deg), t.face) for t in CELL.teach]
NOISE = noise_profile("realistic")
_A = np.radians(0.3)
NEAR_COAXIAL = TransducerMount([0.0, 0.0, 150.0], [np.sin(_A), 0.0, np.cos(_A)])


def twin(seed: int, mount: TransducerMount) -> GeometricTwin:
    truth = HiddenTruth.draw(np.random.default_rng(seed), BLOCK, mount,
                             errors=MOUNT_ERRORS["realistic"], noise=NOISE)
    return GeometricTwin(ROBOT, truth, NOISE, seed)


def coaxial_teach(t: GeometricTwin) -> list[tuple[np.ndarray, int]]:
    poses = []
    for face in range(3):
        for j4, j5 in itertools.product(range(-180, 181, 45), range(-120, 121, 30)):
            q = np.array([0.0, 45.0, 20.0, j4, j5, 0.0])
            try:
                t.observe(t.teach(q, face), face)
            except NoEchoError:
                continue
            poses.append((q, face))
            break
    return poses


def verdict(truth: np.ndarray, run: Callable[..., CalibrationResult], *args: object,
            **kw: object) -> str:
    try:
        res = run(*args, **kw)
    except UnobservableError:
        return "refused"
    ok = np.all(np.abs(res.offsets_deg - truth) < 5 * res.offset_sigma_deg + 1e-3)
    return "flagged" if res.warnings and ok else "silent"


def calibrated(*args: object) -> CalibrationResult:
    return calibrate(*args).result  # type: ignore[arg-type]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args()
    cases = ["squint out of plane", "block yaw", "face 0 only", "face 1 only", "face 2 only",
             "0.3 deg holder"]
    counts = {c: {"refused": 0, "flagged": 0, "silent": 0} for c in cases}
    named = {"mislabelled face": 0, "5 mm outlier": 0, "clean, passed": 0}
    vf: list[float] = []
    cond: list[float] = []
    screen_s: list[float] = []
    for seed in range(args.seeds):
        tw = twin(seed, MOUNT)
        obs = calibrate(ROBOT, MOUNT, BLOCK, TEACH, tw).observations
        truth = tw.truth.offsets_deg
        clean = identify(ROBOT, MOUNT, BLOCK, obs)
        vf.append(clean.variance_factor)
        cond.append(clean.prior_condition_number)
        named["clean, passed"] += not clean.warnings
        squint = IdentificationOptions(estimate_squint_out_of_plane=True)
        yaw = IdentificationOptions(estimate_block_tilt=("z",))
        counts["squint out of plane"][verdict(truth, identify, ROBOT, MOUNT, BLOCK, obs,
                                              squint)] += 1
        counts["block yaw"][verdict(truth, identify, ROBOT, MOUNT, BLOCK, obs, yaw)] += 1
        for k in range(3):
            counts[f"face {k} only"][verdict(truth, identify, ROBOT, MOUNT, BLOCK,
                                             [o for o in obs if o.face == k])] += 1
        ct = twin(seed, NEAR_COAXIAL)
        counts["0.3 deg holder"][verdict(ct.truth.offsets_deg, calibrated, ROBOT,
                                         NEAR_COAXIAL, BLOCK, coaxial_teach(ct), ct)] += 1
        rng = np.random.default_rng(seed)
        i = int(rng.integers(len(obs)))
        o = obs[i]
        wrong = (o.face + 1 + int(rng.integers(2))) % 3
        for label, bad_obs, kind, fits in (
            ("mislabelled face", Observation(o.joints_deg, wrong, o.water_path_mm),
             "mislabelled face", o.face),
            ("5 mm outlier", Observation(o.joints_deg, o.face, o.water_path_mm + 5.0),
             "outlier", None),
        ):
            bad = [*obs[:i], bad_obs, *obs[i + 1:]]
            t0 = time.perf_counter()
            try:
                identify(ROBOT, MOUNT, BLOCK, bad)
            except GrossError as e:
                screen_s.append(time.perf_counter() - t0)
                if e.observation == i and e.kind == kind and e.fits_face == fits:
                    named[label] += 1
                    if seed == 0:
                        print(f"seed 0, {label}: {e}")
    n = args.seeds
    print()
    print(f"{'case (' + str(n) + ' seeds)':<22} {'refused':>8} {'flagged':>8} {'silent':>7}")
    for c in cases:
        k = counts[c]
        print(f"{c:<22} {k['refused']:>8} {k['flagged']:>8} {k['silent']:>7}")
    print()
    for label, v in named.items():
        print(f"{label}: named (or passed) in {v} of {n}")
    print(f"variance factor of the clean runs: {min(vf):.3f} .. {max(vf):.3f}")
    print(f"condition number (prior-range scaling) of the clean runs: {min(cond):.0f} .. "
          f"{max(cond):.0f}")
    print(f"screening time of a gross error: median {1e3 * np.median(screen_s):.0f} ms, "
          f"max {1e3 * max(screen_s):.0f} ms")


if __name__ == "__main__":
    main()
