"""A truth that differs from the model (issue 8): D-H errors, levelling, tolerances.

Each seed draws a cell on the geometric twin whose arm has its own D-H table (profile
"factory": d, a within +-0.1 mm, alpha, theta within +-0.005 deg per link; "worn": +-0.3
mm, +-0.02 deg), the block levelled within +-0.05 deg, the out-of-plane squint and the
block's yaw within the demo cell's stated tolerances, realistic noise, offsets in +-5
deg. The procedure measures (coarse then fine, `--poses extended` for the extended
plan); then, on the same observations:

- the extended identification (the offsets with the identifiable D-H deltas, levelling,
  squint and sound speed), the offsets-only fit, and the paper's first-order method on
  its own protocol and twin (same truth profile);
- scored against the offsets the calibration should find (offset + the link's theta
  error): max joint error, share within 2 sigma, chi-square test passed, deviation at
  the 20 verification points against the block (and in the base frame);
- refusals: the out-of-plane squint estimated, a block yaw of 10x its tolerance
  (estimated; and not estimated: named in words?), each face alone, a holder 0.3 deg
  from coaxial, each with the extended fit: refused, flagged (a warning in words, the
  offsets within 5 sigma) or silent.

Usage: python benchmarks/model_errors.py [--seeds N] [--poses standard|extended]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from uscald.config import load_cell, load_robot
from uscald.identification.exact import identify
from uscald.identification.first_order import first_order_offsets
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import (
    CalibrationResult,
    GrossError,
    IdentificationError,
    Observation,
    UnobservableError,
)
from uscald.kinematics import InverseKinematicsError
from uscald.planning import EXTENDED_FINE
from uscald.procedure import FINE, ProcedureSettings, calibrate
from uscald.sim.layout import place_block
from uscald.sim.paper import paper_measurements
from uscald.sim.twin import MOUNT_ERRORS, GeometricTwin, HiddenTruth, model_errors, noise_profile
from uscald.verification import block_seen_with_tool, verify

sys.path.insert(0, str(Path(__file__).parent))
from gross_errors import NEAR_COAXIAL, coaxial_teach

ROBOT = load_robot()
CELL = load_cell()
MOUNT, BLOCK = CELL.transducer.to_mount(), CELL.block.to_block()
TEACH = [(np.array(t.joints_deg), t.face) for t in CELL.teach]
REF = np.array(CELL.verification_reference_deg)
NOISE = noise_profile("realistic")
SQUINT_TOL = CELL.transducer.squint_out_of_plane_tol_deg
YAW_TOL = CELL.block.yaw_tol_deg
ERRORS = MOUNT_ERRORS["levelled"].within(squint_out_of_plane_tol_deg=SQUINT_TOL,
                                          yaw_tol_deg=YAW_TOL)
# What the daemon is told (the cell config's tolerances); the fits the procedure makes on
# its way only steer the poses, so they run no chi-square test.
OPTS = IdentificationOptions(squint_out_of_plane_tol_deg=SQUINT_TOL, block_yaw_tol_deg=YAW_TOL,
                             estimate_block_tilt=("x", "y"))
EXT = replace(OPTS, extended=True)
STEER = replace(OPTS, gross_error_alpha=0.0)


@dataclass
class Tally:
    err: list[np.ndarray] = field(default_factory=list)
    sig: list[np.ndarray] = field(default_factory=list)
    block_mm: list[float] = field(default_factory=list)
    abs_mm: list[float] = field(default_factory=list)
    passed: int = 0
    refused: list[str] = field(default_factory=list)

    def add(self, err: np.ndarray, sig: np.ndarray, block_mm: float, abs_mm: float) -> None:
        self.err.append(err)
        self.sig.append(sig)
        self.block_mm.append(block_mm)
        self.abs_mm.append(abs_mm)

    def row(self, label: str, n: int) -> str:
        if not self.err:
            return f"{label:<34} {'-':>9} {'-':>7} {self.passed:>3}/{n:<3} {'-':>9} {'-':>9}"
        E, S = np.abs(np.array(self.err)), np.array(self.sig)
        within = f"{100 * np.mean(E <= 2 * S):6.1f}%" if np.all(np.isfinite(S)) else "    n/a"
        return (f"{label:<34} {E.max():9.4f} {within:>7} {self.passed:>3}/{n:<3} "
                f"{max(self.block_mm):9.4f} {max(self.abs_mm):9.4f}")


def truth(seed: int, profile: str, *, block=BLOCK, mount=MOUNT, errors=ERRORS,  # type: ignore[no-untyped-def]
          offsets=None) -> HiddenTruth:
    return HiddenTruth.draw(np.random.default_rng(seed), block, mount, offsets_deg=offsets,
                            errors=errors, noise=NOISE, robot=ROBOT,
                            model=model_errors(profile))


def measure(t: HiddenTruth, seed: int, settings: ProcedureSettings) -> tuple[GeometricTwin,
                                                                             list[Observation]]:
    tw = GeometricTwin(ROBOT, t, NOISE, seed)
    obs = calibrate(ROBOT, MOUNT, BLOCK, TEACH, tw, options=STEER, settings=settings)
    return tw, obs.observations


def score(tally: Tally, tw: GeometricTwin, res: CalibrationResult, block=BLOCK,  # type: ignore[no-untyped-def]
          ref=REF) -> None:
    t = tw.truth
    try:
        f = verify(ROBOT, MOUNT, block, res, ref, tw.true_point,
                   block_seen_with_tool(t.block, t.mount, MOUNT)).as_dict()
        bmm, amm = float(f["after_max_mm"]), float(f["after_max_abs_mm"])  # type: ignore[arg-type]
    except InverseKinematicsError:
        bmm = amm = float("nan")
    tally.add(res.offsets_deg - t.true_offsets_deg(ROBOT), res.offset_sigma_deg, bmm, amm)


def fit(tally: Tally, tw: GeometricTwin, obs: list[Observation],
        opts: IdentificationOptions) -> CalibrationResult | None:
    try:
        res = identify(ROBOT, MOUNT, BLOCK, obs, opts)
    except IdentificationError as e:
        tally.refused.append(str(e))
        return None
    tally.passed += 1
    score(tally, tw, res)
    return res


def paper(tally: Tally, seed: int, profile: str) -> None:
    """The paper's protocol at the demo cell's calibration posture, on its own twin."""
    pose = np.array(CELL.teach[-1].joints_deg)
    offsets = np.random.default_rng(seed).uniform(-5.0, 5.0, 6)
    placement = place_block(ROBOT, MOUNT, pose, offsets_deg=offsets)
    t = truth(seed, profile, block=placement.block, offsets=offsets)
    tw = GeometricTwin(ROBOT, t, NOISE, seed)
    fo = first_order_offsets(ROBOT, paper_measurements(tw, pose, placement.wrist_deg, 0.5))
    tally.passed += 1  # it has no test to fail
    score(tally, tw, fo, placement.block, pose)


def verdict(t: HiddenTruth, opts: IdentificationOptions, obs: list[Observation],
            mount=MOUNT) -> str:  # type: ignore[no-untyped-def]
    try:
        res = identify(ROBOT, mount, BLOCK, obs, opts)
    except (UnobservableError, GrossError):
        return "refused"
    except IdentificationError:
        return "refused"
    ok = np.all(np.abs(res.offsets_deg - t.true_offsets_deg(ROBOT))
                < 5 * res.offset_sigma_deg + 1e-3)
    return "flagged" if res.warnings and ok else "silent"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--poses", choices=("standard", "extended"), default="extended")
    args = ap.parse_args()
    n = args.seeds
    settings = ProcedureSettings(fine=EXTENDED_FINE if args.poses == "extended" else FINE)
    rows: dict[str, Tally] = {k: Tally() for k in (
        "factory: extended", "factory: offsets only", "factory: offsets only, no test",
        "factory: paper's first-order", "worn: extended", "worn: offsets only",
        "worn: paper's first-order")}
    cases = ["squint out of plane estimated", "block yaw 10x tol, estimated",
             "block yaw 10x tol, not estimated", "face 0 only", "face 1 only",
             "face 2 only", "0.3 deg holder"]
    counts = {c: {"refused": 0, "flagged": 0, "silent": 0} for c in cases}
    yaw_named = 0
    sys_j1: list[float] = []
    sys_j6: list[float] = []
    kept: list[int] = []
    sentences: list[str] = []
    for seed in range(n):
        for profile in ("factory", "worn"):
            t = truth(seed, profile)
            tw, obs = measure(t, seed, settings)
            res = fit(rows[f"{profile}: extended"], tw, obs, EXT)
            fit(rows[f"{profile}: offsets only"], tw, obs, OPTS)
            if profile == "factory":
                fit(rows["factory: offsets only, no test"], tw, obs,
                    replace(OPTS, gross_error_alpha=0.0))
                if res is not None:
                    kept.append(len(res.identifiable))
                    sys_j1.append(float(res.offset_sigma_systematic_deg[0]))
                    sys_j6.append(float(res.offset_sigma_systematic_deg[5]))
                    if seed == 0:
                        sentences = res.not_identifiable
                counts["squint out of plane estimated"][verdict(
                    t, replace(EXT, estimate_squint_out_of_plane=True), obs)] += 1
                for k in range(3):
                    counts[f"face {k} only"][verdict(t, EXT, [o for o in obs if o.face == k])] += 1
            paper(rows[f"{profile}: paper's first-order"], seed, profile)
        # a block turned 10x its fixture's tolerance about base z
        yaw = replace(ERRORS, block_yaw_max_deg=0.0)
        ty = truth(seed, "factory", errors=yaw)
        ty = replace(ty, block=replace(ty.block, tilt_rad=ty.block.tilt_rad + np.radians(
            [0.0, 0.0, 10 * YAW_TOL])))
        tw, obs = measure(ty, seed, settings)
        counts["block yaw 10x tol, estimated"][verdict(
            ty, replace(EXT, estimate_block_tilt=("x", "y", "z")), obs)] += 1
        counts["block yaw 10x tol, not estimated"][verdict(ty, EXT, obs)] += 1
        try:
            r = identify(ROBOT, MOUNT, BLOCK, obs, EXT)
            yaw_named += any("block's yaw" in s for s in r.not_identifiable)
        except IdentificationError:
            pass
        # a holder 0.3 deg from coaxial: its own twin and taught poses
        tc = truth(seed, "factory", mount=NEAR_COAXIAL)
        ct = GeometricTwin(ROBOT, tc, NOISE, seed)
        try:
            teach = coaxial_teach(ct)
            obs_c = calibrate(ROBOT, NEAR_COAXIAL, BLOCK, teach, ct, options=STEER).observations
            counts["0.3 deg holder"][verdict(tc, EXT, obs_c, NEAR_COAXIAL)] += 1
        except UnobservableError:
            counts["0.3 deg holder"]["refused"] += 1  # refused on the way already
        print(f"seed {seed} done", file=sys.stderr)
    print(f"{n} seeds, realistic noise, levelling +-0.05 deg, squint/yaw within "
          f"{SQUINT_TOL}/{YAW_TOL} deg, poses: {args.poses}")
    print(f"{'fit':<34} {'max|err|':>9} {'in 2sig':>7} {'test':>7} {'block mm':>9} "
          f"{'base mm':>9}")
    for label, tally in rows.items():
        print(tally.row(label, n))
    print("(max|err| deg against offset + the link's theta error; block mm: the 20 "
          "verification points against the block; base mm: in the base frame)")
    for label, tally in rows.items():
        if tally.refused:
            print(f"{label}: refused {len(tally.refused)}, first: {tally.refused[0][:160]}")
    print(f"extended: parameters kept {min(kept)}..{max(kept)}; systematic sigma J1 "
          f"{min(sys_j1):.4f}..{max(sys_j1):.4f} deg, J6 {min(sys_j6):.4f}..{max(sys_j6):.4f}")
    print("extended, seed 0, what it cannot see:")
    for s in sentences:
        print(f"  - {s}")
    print()
    print(f"{'case (' + str(n) + ' seeds, extended fit)':<36} {'refused':>8} {'flagged':>8} "
          f"{'silent':>7}")
    for c in cases:
        k = counts[c]
        print(f"{c:<36} {k['refused']:>8} {k['flagged']:>8} {k['silent']:>7}")
    print(f"block yaw 10x tol, not estimated: joint 1's dependence on the yaw named in words "
          f"in {yaw_named} of {n}")


if __name__ == "__main__":
    main()
