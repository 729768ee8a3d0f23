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

The truth is not the model the run fits: by default the emulated arm has its own D-H
table (`--model-errors factory`: d, a within +-0.1 mm, alpha, theta within +-0.005 deg per
link; `worn`: +-0.3 mm, +-0.02 deg; `none`: the nominal arm), the block is levelled
within the cell's 0.05 deg and the out-of-plane squint and the block's yaw are drawn
within the cell's stated tolerances. The run fits what the cell config asks for (the
extended identification); errors are scored against the offsets a calibration with the
nominal model should find (the offset plus the link's theta error).

Beside the run's result, on the same observations: `off-only`, the offsets-only fit
(the offsets with the mount's and the block's unknowns, sigmas estimated alike), and
`1st-ord`, the paper's first-order idea: one linear step of the measurement model about
the nominal zero (identification.first_order.taylor_step_offsets); each its largest
joint error. `after` is the deviation at the 20 verification poses against the block
(the paper's figure), `abs` the same in the base frame. `deploy` is the same poses as the
cell's Cartesian programs reach them: the controller's own nominal kinematics with the
deployable offsets written (uscald.deployment), scored against the truth's
(CellWorld.true_point), and `nom+id` with the identified offsets written instead (the
figure before deployable offsets).

The physics (`--physics`, uscald.sim.physics; realistic by default): `realistic` adds
the arm's lost motion, gravity sag and warm-up, a CS8/CS9's motion time, the water's
drift and the cell's stated tolerances (squint 0.5 deg, yaw 0.05, levelling 0.5); `ideal`
is the former cell. `--beside ideal` runs the same seeds again on another profile and
prints its summary after. Joints a stated tolerance hides (the run names them) are left
out of the "observable" error and scored apart; `robot s` is the stopwatch's (the
devices' own time on the emulated clock and the host's wait while it computed).

`--squint-tol DEG` states both squints' tolerance in the cell config and draws the
truth's within it whatever the profile (a real probe's tenths of a degree); the run
estimates both with it as their prior (docs/method.md, section 13). Beside each run's
figures: `beam` the beam's direction error at the verification points (the real beam
against the one the run says, compensated), `j6 beam` joint 6 for the beam (its offset
with the squint, what is written) less the truth's, `j6 zero` its mechanical zero's
error and sigma.

Usage: python benchmarks/device_accuracy.py [--seeds N] [--no-paper] [--noise realistic|none]
       [--model-errors none|factory|worn] [--physics P] [--beside P] [--squint-tol DEG]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from typing import Any

import numpy as np
from paper_protocol import paper_table  # one reader of the paper's tables

from uscald.calibration import CalibrationFailedError, identification_options
from uscald.config import load_cell, load_robot
from uscald.demo import DemoRequest, run_demo
from uscald.identification.observations import IdentificationError
from uscald.identification.weighting import identify_weighted
from uscald.sim.paper import PAPER_OFFSETS_DEG
from uscald.sim.physics import PHYSICS_PROFILES, physics_profile, stated_cell


def offsets_only(out: dict[str, Any]) -> dict[str, Any]:
    """The offsets-only fit on the run's own observations, scored like the run."""
    cell = stated_cell(load_cell(), physics_profile(out["physics"]))
    robot = load_robot()
    opts = replace(identification_options(cell), extended=False)
    try:
        res, _ = identify_weighted(robot, cell.transducer.to_mount(), cell.block.to_block(),
                                   out["_observations"], opts)
    except IdentificationError as exc:
        return {"refused": str(exc)}
    err = res.offsets_deg - np.array(out["true_offsets_deg"])
    return {"offset_error_deg": err, "offset_sigma_deg": res.offset_sigma_deg}


def run(req: DemoRequest, failures: list[str]) -> dict[str, Any] | None:
    try:
        out = run_demo(req)
    except CalibrationFailedError as exc:
        failures.append(f"seed {req.seed}: {exc}")
        print(f"{req.seed:>7} FAILED: {exc}", flush=True)
        return None
    out["offsets_only"] = offsets_only(out)
    return out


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
    oo = out["offsets_only"]
    oo_txt = ("refused" if "refused" in oo
              else f"{np.abs(oo['offset_error_deg']).max():8.4f}")
    b = out.get("beam")
    beam_txt = ("" if b is None else
                f" {b['direction_error_compensated_deg']:7.4f} {b['j6_beam_error_deg']:+8.5f} "
                f"{b['j6_beam_sigma_deg']:7.5f} {b['j6_zero_error_deg']:+7.4f} "
                f"{b['j6_zero_sigma_deg']:6.4f}")
    return (f"{tag:>7} {e.max():9.5f} {s.max():8.5f} {int(np.sum(e <= 2 * s)):3d}/6 "
            f"{v['before_max_mm']:8.2f} {v['after_max_mm']:8.4f} {v['after_max_abs_mm']:7.4f} "
            f"{v.get('deployed_after_max_mm', np.nan):7.4f} "
            f"{v.get('identified_on_nominal_max_mm', np.nan):7.4f} "
            f"{mv['max_abs_height_error_mm']:8.4f} {out['n_observations']:4d} "
            f"{out['moves']:5d} {out['moves_per_observation']['median']:5.1f} "
            f"{out['moves_per_observation']['median_refine_only']:5.1f} "
            f"{out['search_error_deg']['max']:7.4f} {out['robot_time_s']:7.1f} "
            f"{out['wall_time_s']:6.1f} {oo_txt:>8} "
            f"{out['first_order']['max_abs_error_deg']:8.4f}{beam_txt}")


HEAD = (f"{'run':>7} {'max|err|':>9} {'max sig':>8} {'2sig':>5} {'before':>8} {'after':>8} "
        f"{'abs':>7} {'deploy':>7} {'nom+id':>7} {'height':>8} {'obs':>4} {'moves':>5} "
        f"{'med':>5} {'medR':>5} "
        f"{'inc max':>7} {'robot s':>7} {'wall s':>6} {'off-only':>8} {'1st-ord':>8} "
        f"{'beam':>7} {'j6 beam':>8} {'sig':>7} {'j6 zero':>7} {'sig':>6}\n"
        f"{'':>7} {'deg':>9} {'deg':>8} {'':>5} {'mm':>8} {'mm':>8} {'mm':>7} {'mm':>7} "
        f"{'mm':>7} {'mm':>8} "
        f"{'':>4} {'':>5} {'/obs':>5} {'/obs':>5} {'deg':>7} {'':>7} {'':>6} {'deg':>8} "
        f"{'deg':>8} {'deg':>7} {'deg':>8} {'deg':>7} {'deg':>7} {'deg':>6}")


def summary(name: str, runs: list[dict[str, Any]], failures: list[str]) -> None:
    print(f"\n{name}: {len(runs)} runs succeeded, {len(failures)} failed")
    for f in failures:
        print(f"  failed: {f}")
    if not runs:
        return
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
    # joints a stated tolerance hides: the run checks their measured sigma apart
    hidden = np.array([[any(k["name"] in (f"J{j + 1} offset sigma (deg), measured",
                                          f"J{j + 1} offset for the beam sigma (deg), with "
                                          "the squint")
                            for k in r["checks"]) for j in range(6)] for r in runs])
    z = err / sig
    seen = ~hidden
    vf = np.array([next(k["value"] for k in r["checks"] if k["name"] == "variance factor")
                   for r in runs])
    print(f"  max joint error, observable  {np.abs(err[seen]).max():.5f} deg   (requirement "
          f"<= 0.01 on every joint the run calls observable; {int(seen.sum())} of {err.size})")
    if hidden.any():
        names = sorted({f"J{j + 1}" for j in np.flatnonzero(hidden.any(axis=0))})
        n_hid = int(hidden.any(axis=1).sum())
        print(f"  joints a tolerance hides     {', '.join(names)} in {n_hid} "
              f"runs: max error {np.abs(err[hidden]).max():.4f} deg, sigma median "
              f"{np.median(sig[hidden]):.4f} deg")
    appr = np.array([r["offset_error_as_approached_deg"] for r in runs])
    za = appr / sig
    print(f"  ... as the arm is approached {np.abs(appr[seen]).max():.5f} deg, error / sigma RMS "
          f"{np.sqrt(np.mean(za[seen] ** 2)):.2f}, within 2 sigma "
          f"{100 * np.mean(np.abs(za) <= 2):.1f} % (the zero for the search's approach: "
          "less the lost motion's mean share at the observations)")
    print(f"  error / sigma                RMS {np.sqrt(np.mean(z[seen] ** 2)):.2f} on the "
          f"observable joints (honest: 0.8-1.25), per joint "
          + " ".join(f"J{j + 1} {np.sqrt(np.mean(z[:, j] ** 2)):.2f}" for j in range(6)))
    oo = [r["offsets_only"] for r in runs]
    oo_err = np.array([o["offset_error_deg"] for o in oo if "refused" not in o])
    oo_sig = np.array([o["offset_sigma_deg"] for o in oo if "refused" not in o])
    if len(oo_err):
        print(f"  offsets-only fit beside it   max {np.abs(oo_err).max():.4f} deg, "
              f"{100 * np.mean(np.abs(oo_err) <= 2 * oo_sig):.1f} % within 2 sigma, refused "
              f"{len(oo) - len(oo_err)} of {len(oo)} (same observations)")
    else:
        print(f"  offsets-only fit beside it   refused in all {len(oo)} runs")
    fo = np.array([r["first_order"]["offset_error_deg"] for r in runs])
    print(f"  first-order step beside it   max {np.abs(fo).max():.4f} deg, median of runs "
          f"{np.median(np.abs(fo).max(axis=1)):.4f} deg (the paper's Taylor step, same data)")
    abs_mm = np.array([r["verification"]["after_max_abs_mm"] for r in runs])
    print(f"  max deviation, 20 poses      {after.max():.4f} mm against the block "
          f"(requirement <= 0.1; 3-D, real tool point, from the truth); {abs_mm.max():.4f} mm "
          "in the base frame")
    print(f"  variance factor test         passed in {len(runs)} of {len(runs)} runs that "
          f"identified (the chi-square test of every identification; factor median "
          f"{np.median(vf):.2f}, max {vf.max():.2f}; a failed run says why above)")
    dep = np.array([r["verification"].get("deployed_after_max_mm", np.nan) for r in runs])
    nom = np.array([r["verification"].get("identified_on_nominal_max_mm", np.nan)
                    for r in runs])
    scan = np.array([r["deployment"]["residual"]["max_mm"] if r.get("deployment") else np.nan
                     for r in runs])
    print(f"  deployed, 20 poses           {np.max(dep):.4f} mm max (median of runs "
          f"{np.median(dep):.4f}) against the block: the controller's own kinematics with "
          f"the deployable offsets written; the identified ones instead: max "
          f"{np.max(nom):.4f} mm (median {np.median(nom):.4f}); over the scan volume the "
          f"model predicts max {np.max(scan):.4f} mm")
    comp = np.array([r["verification"]["after_max_mm"] for r in runs])
    print(f"  compensated / deployed       median {np.median(comp):.4f} / {np.median(dep):.4f} "
          f"mm, max {comp.max():.4f} / {dep.max():.4f} mm (20 poses, block frame: the "
          "calibrated model's joints / the controller's kinematics with the correction)")
    ident = np.array([[next((k["passed"] for k in r["checks"]
                             if k["name"].startswith(f"J{j + 1} offset") and "sigma" in k["name"]
                             and "tolerances" not in k["name"]), False) for j in range(6)]
                      for r in runs])
    print(f"  joints identified            {int(ident.sum())} of {ident.size} "
          f"({100 * ident.mean():.1f} %: sigma within the run's 0.01 deg check; joint 6 for "
          "the beam where its zero alone is prior-limited)")
    beams = [r["beam"] for r in runs if r.get("beam")]
    if beams:
        def col(k: str) -> np.ndarray:
            return np.array([b[k] for b in beams])
        bd = col("direction_error_compensated_deg")
        dd = np.array([b.get("direction_error_deployed_deg", np.nan) for b in beams])
        jb, sb = col("j6_beam_error_deg"), col("j6_beam_sigma_deg")
        jz, sz = col("j6_zero_error_deg"), col("j6_zero_sigma_deg")
        det = col("zero_determined").astype(bool)
        print(f"  beam direction error         median {np.median(bd):.4f}, max {bd.max():.4f} "
              f"deg compensated; deployed median {np.nanmedian(dd):.4f}, max "
              f"{np.nanmax(dd):.4f} deg (20 poses: the real beam against the run's)")
        print(f"  joint 6 for the beam         |error| median {np.median(np.abs(jb)):.5f}, max "
              f"{np.abs(jb).max():.5f} deg, sigma median {np.median(sb):.5f}; within 2 sigma "
              f"{int(np.sum(np.abs(jb) <= 2 * sb))} of {len(jb)}")
        print(f"  joint 6's mechanical zero    |error| median {np.median(np.abs(jz)):.4f}, max "
              f"{np.abs(jz).max():.4f} deg, sigma median {np.median(sz):.4f} (prior-limited "
              f"in {int(np.sum(~det))} of {len(det)}); within 2 sigma "
              f"{int(np.sum(np.abs(jz) <= 2 * sz))} of {len(jz)}")
    print(f"  max measured height error    {height.max():.4f} mm    (through the devices)")
    print(f"  errors within 2 sigma        {100 * within:.1f} % of {err.size} "
          "(requirement >= 95 %)")
    print(f"  real incidence at the peaks  median {np.median(inc_med):.4f}, max "
          f"{inc_max.max():.4f} deg (requirement <= 0.01; a side lobe would be ~1.1)")
    print(f"  moves per observation, refine only: median of runs {np.median(med_r):.1f}, "
          f"max {med_r.max():.1f} (requirement: median <= 20)")
    watch = np.array([[r["robot_time"][k] for k in ("motion_s", "pulses_and_transfers_s",
                                                    "host_s")] for r in runs])
    print(f"  robot time (stopwatch)       median {np.median(robot):.1f} s, max "
          f"{robot.max():.1f} s: motion {np.median(watch[:, 0]):.1f}, pulses and A-scans "
          f"{np.median(watch[:, 1]):.1f}, the host's wait {np.median(watch[:, 2]):.1f} "
          "(medians; the host's on this machine, as loaded)")
    print("  the daemon's own estimate    travel {:.1f}, search {:.1f}, settle {:.1f}, "
          "pulses {:.1f} (median s)".format(*np.median(budget, axis=0)))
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
    ap.add_argument("--model-errors", default=None, choices=("none", "factory", "worn"),
                    help="the emulated arm's D-H errors (default: factory)")
    ap.add_argument("--physics", default="realistic", choices=tuple(PHYSICS_PROFILES))
    ap.add_argument("--beside", default=None, choices=tuple(PHYSICS_PROFILES),
                    help="the same seeds again on this profile, its summary after")
    ap.add_argument("--squint-tol", type=float, default=None,
                    help="both squints' tolerance, deg: stated and drawn within")
    args = ap.parse_args()
    truth = args.model_errors or ("factory" if args.noise == "realistic" else "none")
    squint = ("the cell's tolerances" if args.squint_tol is None
              else f"+-{args.squint_tol:g} deg (both, stated and drawn)")
    print(f"truth: {truth} D-H errors, block levelled within the cell's tolerance, squint "
          f"within {squint}, yaw within the cell's tolerance; fit: "
          f"{load_cell().identification.model}")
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
        paper_failed: list[str] = []
        rows = []
        for i, a in enumerate(PAPER_OFFSETS_DEG):
            out = run(DemoRequest(offsets_deg=(float(a),) * 6, seed=100 + i, noise=args.noise,
                                  reteach=True, model_errors=args.model_errors,
                                  physics=args.physics, squint_tol_deg=args.squint_tol),
                      paper_failed)
            if out is None:
                continue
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
        summary("paper groups", paper_runs, paper_failed)
    for physics in (args.physics, args.beside):
        if physics is None:
            continue
        print(f"\n{args.seeds} seeded offset sets in +-5 deg, noise {args.noise}, physics "
              f"{physics}\n" + HEAD)
        runs = []
        failed: list[str] = []
        for seed in range(args.seeds):
            out = run(DemoRequest(seed=seed, noise=args.noise, model_errors=args.model_errors,
                                  physics=physics, squint_tol_deg=args.squint_tol), failed)
            if out is None:
                continue
            runs.append(out)
            print(line(str(seed), out), flush=True)
        summary(f"seeded sets, physics {physics}", runs, failed)
    print(f"\n(benchmark wall time {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
