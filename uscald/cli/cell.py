"""The commands that talk to the cell itself, no daemon between: the robot model (fk), the
emulated cell (demo, sim) and the controller's correction (correction)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from uscald.cli.common import (
    MAX_OFFSET_DEG,
    Parser,
    UsageError,
    can_node,
    check_writable,
    joint_value,
    offsets,
    port,
    progress_bar,
    seed,
)
from uscald.config import load_robot
from uscald.errors import UscaldError
from uscald.identification.observations import JOINT_NAMES
from uscald.kinematics import JointLimitError
from uscald.sim import UDP_MULTICAST_PORT
from uscald.sim.physics import DEFAULT_PHYSICS, PHYSICS_PROFILES

FK_HELP = "flange pose at joint readings (deg)"
FK_DESCRIPTION = ("Print the flange pose of the robot model at J1..J6 (deg), read as the "
                  "controller reads them (its zero and directions: the pendant's numbers), "
                  "or in the model's angles with --model.")


def fk_arguments(fk: Parser) -> None:
    for j in JOINT_NAMES:
        fk.add_argument(j, type=joint_value, help=f"{j} reading, deg")
    fk.add_argument("--model", action="store_true",
                    help="the joints are in the model's convention (the D-H table's zero)")
    fk.add_argument("--robot", default="staubli_tx90l",
                    help="robot model: a name in config/robots, a .toml or a D-H .csv file")
    fk.add_argument("--json", action="store_true", help="one JSON line on standard output")


def fk(args: argparse.Namespace) -> int:
    robot = load_robot(args.robot)
    conv = robot.convention
    q = np.array([getattr(args, j) for j in JOINT_NAMES])
    if args.model:
        bad = robot.limit_violations(q)
        if bad:
            raise JointLimitError("; ".join(bad) + " (the model's convention)")
        q_model = q
    else:  # checked against the ranges as the controller states them
        lo, hi = conv.limits_to_controller(np.array(robot.joint_min_deg),
                                           np.array(robot.joint_max_deg))
        bad = [f"J{j + 1} = {v:.4f} deg is outside its range [{float(lo[j])}, "
               f"{float(hi[j])}] deg" for j, v in enumerate(q) if not lo[j] <= v <= hi[j]]
        if bad:
            raise JointLimitError("; ".join(bad) + " (the controller's convention)")
        q_model = conv.to_model(q)
    T = robot.flange(np.radians(q_model))
    if args.json:
        print(json.dumps({
            "joints_controller_deg": [float(v) for v in conv.to_controller(q_model)],
            "joints_model_deg": [float(v) for v in q_model],
            "position_mm": [float(v) for v in T[:3, 3]],
            "rotation": [[float(v) for v in row] for row in T[:3, :3]],
        }))
    else:
        x, y, z = T[:3, 3]
        print(f"robot: {robot.name}")
        print("joints (controller's convention, deg): "
              + " ".join(f"{v:g}" for v in conv.to_controller(q_model)))
        print("joints (model's convention, deg): " + " ".join(f"{v:g}" for v in q_model))
        print(f"position_mm: {x:.6f} {y:.6f} {z:.6f}")
        print("rotation (base frame, rows):")
        for row in np.round(T[:3, :3], 9) + 0.0:  # + 0.0: no "-0.000000000"
            print("  " + " ".join(f"{v: .9f}" for v in row))
    return 0


DEMO_HELP = "calibrate the emulated cell and verify"
DEMO_DESCRIPTION = ("Run a calibration on the emulated cell (hidden joint offsets), then "
                    "measure the positioning error at 20 verification poses before and after.")


PHYSICS_HELP = ("how hard the emulated cell is (uscald.sim.physics): ideal, the former "
                "cell (a plane-wave beam, an arm with repeatability only, tight tolerances, "
                "motion without latency); realistic, an arm with lost motion, gravity sag and "
                "warm-up, a CS8/CS9's motion time, the water drifting, the cell's stated "
                "tolerances; harsh, more of each (default: %(default)s)")


def truth_arguments(p: Parser) -> None:
    """What the emulated cell's truth is (uscald demo and uscald sim alike)."""
    p.add_argument("--noise", choices=("none", "realistic"), default="realistic")
    p.add_argument("--model-errors", choices=("none", "factory", "worn"), default=None,
                   help="the emulated arm's D-H errors, the truth's own kinematics (default: "
                   "factory with realistic noise, none without)")
    p.add_argument("--physics", choices=tuple(PHYSICS_PROFILES), default=DEFAULT_PHYSICS,
                   help=PHYSICS_HELP)
    p.add_argument("--cell", default="demo_cell", help="cell config name or file")


def demo_arguments(demo: Parser) -> None:
    demo.add_argument("--offsets", type=offsets, default=None, metavar="A,B,C,D,E,F",
                      help="the cell's true joint offsets, deg (default: drawn from the seed "
                      "in +-5 deg)")
    demo.add_argument("--seed", type=seed, default=0, help="seed of every random draw (>= 0)")
    demo.add_argument("--method", choices=("exact", "first-order"), default="exact")
    truth_arguments(demo)
    demo.add_argument("--reteach", action="store_true",
                      help="the operator re-taught the poses by jogging the real arm after the "
                      "zero was lost (default: the cell config's poses, taught before)")
    demo.add_argument("--fine-poses", type=fine_poses, default=None, metavar="N",
                      help="poses of the fine round (3-200; default: the cell's identification "
                      "plan): fewer for a quick look, at the accuracy's expense")
    demo.add_argument("--json", action="store_true", help="one JSON line on standard output")
    demo.add_argument("--save-observations", metavar="FILE", default=None,
                      help="write the measured observations to FILE (JSON) for `uscald solve`")
    demo.add_argument("--then-check", type=joint_changes, default=None, metavar="J1=A,J2=B",
                      help="after the calibration and its apply, change the emulated arm's "
                      "zero by these (deg; a collision's; J1=0 for none) and run a zero check "
                      "(docs/check.md): `check` in the JSON")


def fine_poses(text: str) -> int:
    """A fine round's pose count, as the daemon's [calibration] fine_poses takes it."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number of poses") from None
    if not 3 <= n <= 200:
        raise argparse.ArgumentTypeError(f"{n} poses: the fine round takes 3 to 200")
    return n


def joint_changes(text: str) -> tuple[float, ...]:
    """`J2=0.02,J5=-0.01`: a change per named joint (deg), the others 0."""
    out = [0.0] * 6
    for part in (p.strip() for p in text.split(",")):
        name, sep, value = part.partition("=")
        j = name.strip().upper()
        if not sep or j not in JOINT_NAMES:
            raise argparse.ArgumentTypeError(
                f"{part!r}: expected JOINT=DEG with JOINT one of {', '.join(JOINT_NAMES)}")
        v = joint_value(value.strip())
        if abs(v) > MAX_OFFSET_DEG:
            raise argparse.ArgumentTypeError(
                f"{j} = {v:g} deg is beyond the controller's correction limit of "
                f"+-{MAX_OFFSET_DEG:g} deg")
        out[JOINT_NAMES.index(j)] = v
    return tuple(out)


def _wrap_deg(v: float) -> float:
    """An angle difference in (-180, 180]."""
    return 180.0 - (180.0 - v) % 360.0


def demo(args: argparse.Namespace) -> int:
    from uscald.calibration import ProgressEvent
    from uscald.demo import DemoRequest, run_demo

    save = (None if args.save_observations is None
            else check_writable(args.save_observations, "--save-observations"))
    req = DemoRequest(args.offsets, args.seed, args.noise, args.method, args.cell,
                      reteach=args.reteach, model_errors=args.model_errors,
                      physics=args.physics, then_check_deg=args.then_check,
                      fine_poses=args.fine_poses)
    # Progress on standard error: a bar where it is a terminal, a line per phase elsewhere.
    bar = progress_bar()
    phase = [""]

    def event(e: ProgressEvent) -> None:
        if e.phase != phase[0]:
            phase[0] = e.phase
            if bar.disable:
                print(f"uscald: {e.phase}: {e.message}", file=sys.stderr)
        bar.set_description_str(f"{e.phase}: {e.message}", refresh=False)
        bar.update(max(0, round(1000 * e.fraction) - bar.n))

    try:
        out = run_demo(req, progress=lambda m: bar.write(f"uscald: {m}", file=sys.stderr),
                       events=event)
    finally:
        bar.close()
    observations = out.pop("_observations")
    if save is not None:
        from uscald.records import save_observations

        save_observations(save, args.cell, observations)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"method: {out['method']}   noise: {out['noise']}   seed: {out['seed']}   "
          f"observations: {out['n_observations']}")
    print(f"{'joint':>5} {'true deg':>11} {'estimated':>11} {'error':>10} {'sigma':>9}")
    for j, name in enumerate(JOINT_NAMES):
        t, e = out["true_offsets_deg"][j], out["estimated_offsets_deg"][j]
        s = out["offset_sigma_deg"][j]
        s_txt = "   n/a" if math.isnan(s) else f"{s:9.5f}"
        print(f"{name:>5} {t:11.5f} {e:11.5f} {_wrap_deg(e - t):10.5f} {s_txt}")
    v = out["verification"]
    print(f"verification, {v['points']} poses 30 mm above the block: max deviation "
          f"{v['before_max_mm']:.3f} mm before, {v['after_max_mm']:.4f} mm after")
    if v.get("deployed_after_max_mm") is not None:
        # what the cell's own programs get: the controller's nominal kinematics with the
        # correction written, beside today's identified offsets written the same way
        today = v.get("identified_on_nominal_max_mm")
        print(f"  as the cell's own kinematics reach them with the correction written: "
              f"{v['deployed_after_max_mm']:.4f} mm"
              + ("" if today is None else
                 f" (the identified offsets written instead: {today:.4f} mm)"))
    mv = out.get("measured_verification") or {}
    if mv.get("deployed_max_abs_height_error_mm") is not None:
        print(f"  measured through the devices, height above the top face: "
              f"{mv['compensated_max_abs_height_error_mm']:.4f} mm with compensated joints, "
              f"{mv['deployed_max_abs_height_error_mm']:.4f} mm as the cell's own "
              "kinematics reach them")
    if "check" in out:
        c = out["check"]
        print(f"zero check, {c['poses']} poses, {c['robot_time_s']:.1f} s of robot time: "
              f"{c['verdict']}: {c['reason']}")
    for w in out["warnings"]:
        print(f"warning: {w}")
    for n in out.get("notes", []):
        print(f"note: {n}")
    return 0


SIM_HELP = "run the emulated cell's three devices"
SIM_DESCRIPTION = ("Run the emulated cell's controller (simple_message on TCP), "
                   "pulser-receiver (pyserial socket:// URL) and digitizer (python-can "
                   "udp_multicast, reachable from any process on this machine) on 127.0.0.1 "
                   "until interrupted; print their endpoints as one JSON line.")


def sim_arguments(sim: Parser) -> None:
    sim.add_argument("--controller-port", type=port, default=0, help="motion port (0: any)")
    sim.add_argument("--state-port", type=port, default=0, help="state port (0: any)")
    sim.add_argument("--pulser-port", type=port, default=0, help="pulser TCP port (0: any)")
    sim.add_argument("--can-port", type=port, default=0,
                     help="udp_multicast port of the digitizer's bus, one per emulated cell "
                     f"(0, the default: a free one, printed; config/emulated-external.toml "
                     f"expects {UDP_MULTICAST_PORT})")
    sim.add_argument("--can-node", type=can_node, default=1,
                     help="the digitizer's node, 1..8 (its CAN ids, drivers/pulser/DIGITIZER.md;"
                     " the daemon's [devices.digitizer] node must match): cells sharing a "
                     "--can-port need distinct nodes")
    sim.add_argument("--seed", type=seed, default=0, help="seed of the hidden truth")
    sim.add_argument("--offsets", type=offsets, default=None, metavar="A,B,C,D,E,F",
                     help="the arm's true joint offsets, deg (default: drawn from the seed)")
    truth_arguments(sim)
    sim.add_argument("--state-dir", default=None, metavar="DIR",
                     help="where the emulated controller persists its correction "
                     "(PERSIST_CORRECTION; loaded at start), as the real one keeps it on its "
                     "disk (default: in memory only)")
    sim.add_argument("--real-time", action="store_true",
                     help="move in real time (default: modelled time, as fast as possible)")


def sim(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from uscald.config import load_cell
    from uscald.sim import free_udp_port
    from uscald.sim.cell import EmulatedCell

    cell = load_cell(args.cell)
    robot = load_robot(cell.robot)
    offsets = None if args.offsets is None else np.array(args.offsets)

    if args.state_dir is not None:
        try:
            Path(args.state_dir).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"--state-dir {args.state_dir}: {exc.strerror or exc}") from None

    async def run() -> None:
        # a port of its own unless told one: two cells on one port take each other's frames
        can_port = args.can_port or free_udp_port()
        emu = EmulatedCell(robot, cell, args.seed, offsets_deg=offsets, noise=args.noise,
                           time_scale=1.0 if args.real_time else 0.0,
                           model=args.model_errors, physics=args.physics,
                           can_interface="udp_multicast", can_port=can_port,
                           can_node=args.can_node,
                           controller_data=None if args.state_dir is None
                           else Path(args.state_dir) / "emulated-controller.json")
        try:
            ends = await emu.start(args.controller_port, args.state_port, args.pulser_port)
        except OSError as exc:
            raise UscaldError(f"cannot listen: {exc.strerror or exc}") from None
        print(json.dumps({**ends.as_dict(), "seed": args.seed,
                          "time_scale": emu.world.clock.time_scale}), flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await stop.wait()
        await emu.close()

    asyncio.run(run())
    return 0


CORRECTION_HELP = "show the controller's joint correction"
CORRECTION_DESCRIPTION = ("Read the joint correction held by uscald's VAL3 application and "
                          "print the values for the controller's own zero adjustment.")


def correction_arguments(corr: Parser) -> None:
    corr.add_argument("--host", default="127.0.0.1", help="controller address")
    corr.add_argument("--motion-port", type=port, default=11000)
    corr.add_argument("--state-port", type=port, default=11002)
    corr.add_argument("--json", action="store_true", help="one JSON line on standard output")


def correction(args: argparse.Namespace) -> int:
    import asyncio

    from uscald.devices.controller import (
        ControllerSettings,
        StaubliController,
        zero_adjustment_lines,
    )

    async def read() -> object:
        c = StaubliController(load_robot(), ControllerSettings(
            host=args.host, motion_port=args.motion_port, state_port=args.state_port,
            reconnect_window_s=1.0))
        await c.connect()
        try:
            return await c.read_correction()
        finally:
            await c.close()

    corr = asyncio.run(read())
    from uscald.devices.controller import Correction

    assert isinstance(corr, Correction)
    if args.json:
        print(json.dumps({"version": corr.version, "checksum": corr.checksum,
                          "persisted_version": corr.persisted_version,
                          "correction_deg": list(corr.values_deg),  # the model's convention
                          "controller_deg": list(corr.controller_deg)}))
    else:
        print("\n".join(zero_adjustment_lines(corr)))
    return 0
