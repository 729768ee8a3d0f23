"""The `uscald` command line.

Every error a user can cause ends as one line on standard error and exit code 2; no
traceback is shown unless USCALD_DEBUG=1 is set.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

import numpy as np

from uscald import __version__
from uscald.config import ConfigError, load_robot
from uscald.errors import UscaldError
from uscald.identification.observations import JOINT_NAMES
from uscald.kinematics import CONTROLLER_CORRECTION_LIMIT_DEG, JointLimitError
from uscald.sim import UDP_MULTICAST_PORT

EXIT_USAGE = 2
# The controller's correction limit (RunChecks.max_correction_deg's ceiling): an emulated
# offset beyond it could not be corrected, and one of 1000 deg is one of -80.
MAX_OFFSET_DEG = CONTROLLER_CORRECTION_LIMIT_DEG


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message}")


def _no_underscore(text: str, what: str) -> None:
    # Python's float() and int() read "1_0" as 10; on a command line it is a typo.
    if "_" in text:
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}")


def _joint_value(text: str) -> float:
    _no_underscore(text, "a number")
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _seed(text: str) -> int:
    _no_underscore(text, "a whole number")
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} must be 0 or more")
    return v


def _port(text: str) -> int:
    _no_underscore(text, "a port number")
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{v} is not a port number (0..65535)")
    return v


def _offsets(text: str) -> tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 6:
        raise argparse.ArgumentTypeError(
            f"needs 6 comma-separated values (J1..J6, deg), got {len(parts)}: {text!r}"
        )
    values = tuple(_joint_value(p) for p in parts)
    for j, v in enumerate(values):
        if abs(v) > MAX_OFFSET_DEG:
            raise argparse.ArgumentTypeError(
                f"J{j + 1} = {v:g} deg is beyond the controller's correction limit of "
                f"+-{MAX_OFFSET_DEG:g} deg"
            )
    return values


def _wrap_deg(v: float) -> float:
    """An angle difference in (-180, 180]."""
    return 180.0 - (180.0 - v) % 360.0


def _check_writable(name: str, option: str) -> Path:
    """Fail before a run, not after it, when its output cannot be written."""
    path = Path(name)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise ConfigError(f"{option} {name}: is a directory")
    if not parent.is_dir():
        raise ConfigError(f"{option} {name}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ConfigError(f"{option} {name}: not writable")
    return path


def _build_parser() -> _Parser:
    p = _Parser(prog="uscald", description="Ultrasonic joint-offset calibration of robot cells.")
    p.add_argument("--version", action="version", version=f"uscald {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    fk = sub.add_parser("fk", help="flange pose at joint readings (deg)",
                        description="Print the flange pose of the robot model at J1..J6 (deg), "
                        "read as the controller reads them (its zero and directions: the "
                        "pendant's numbers), or in the model's angles with --model.")
    for j in JOINT_NAMES:
        fk.add_argument(j, type=_joint_value, help=f"{j} reading, deg")
    fk.add_argument("--model", action="store_true",
                    help="the joints are in the model's convention (the D-H table's zero)")
    fk.add_argument("--robot", default="staubli_tx90l",
                    help="robot model: a name in config/robots, a .toml or a D-H .csv file")
    fk.add_argument("--json", action="store_true", help="one JSON line on standard output")

    demo = sub.add_parser(
        "demo", help="calibrate the emulated cell and verify",
        description="Run a calibration on the emulated cell (hidden joint offsets), then "
        "measure the positioning error at 20 verification poses before and after.",
    )
    demo.add_argument("--offsets", type=_offsets, default=None, metavar="A,B,C,D,E,F",
                      help="the cell's true joint offsets, deg (default: drawn from the seed "
                      "in +-5 deg)")
    demo.add_argument("--seed", type=_seed, default=0, help="seed of every random draw (>= 0)")
    demo.add_argument("--noise", choices=("none", "realistic"), default="realistic")
    demo.add_argument("--method", choices=("exact", "first-order"), default="exact")
    demo.add_argument("--cell", default="demo_cell", help="cell config name or file")
    demo.add_argument("--reteach", action="store_true",
                      help="the operator re-taught the poses by jogging the real arm after the "
                      "zero was lost (default: the cell config's poses, taught before)")
    demo.add_argument("--json", action="store_true", help="one JSON line on standard output")
    demo.add_argument("--save-observations", metavar="FILE", default=None,
                      help="write the measured observations to FILE (JSON) for `uscald solve`")

    sim = sub.add_parser(
        "sim", help="run the emulated cell's three devices",
        description="Run the emulated cell's controller (simple_message on TCP), "
        "pulser-receiver (pyserial socket:// URL) and digitizer (python-can "
        "udp_multicast, reachable from any process on this machine) on 127.0.0.1 until "
        "interrupted; print their endpoints as one JSON line.",
    )
    sim.add_argument("--controller-port", type=_port, default=0, help="motion port (0: any)")
    sim.add_argument("--state-port", type=_port, default=0, help="state port (0: any)")
    sim.add_argument("--pulser-port", type=_port, default=0, help="pulser TCP port (0: any)")
    sim.add_argument("--can-port", type=_port, default=UDP_MULTICAST_PORT,
                     help="udp_multicast port of the digitizer's bus (one per emulated cell)")
    sim.add_argument("--seed", type=_seed, default=0, help="seed of the hidden truth")
    sim.add_argument("--offsets", type=_offsets, default=None, metavar="A,B,C,D,E,F",
                     help="the arm's true joint offsets, deg (default: drawn from the seed)")
    sim.add_argument("--noise", choices=("none", "realistic"), default="realistic")
    sim.add_argument("--cell", default="demo_cell", help="cell config name or file")
    sim.add_argument("--real-time", action="store_true",
                     help="move in real time (default: modelled time, as fast as possible)")

    corr = sub.add_parser(
        "correction", help="show the controller's joint correction",
        description="Read the joint correction held by uscald's VAL3 application and print "
        "the values for the controller's own zero adjustment.",
    )
    corr.add_argument("--host", default="127.0.0.1", help="controller address")
    corr.add_argument("--motion-port", type=_port, default=11000)
    corr.add_argument("--state-port", type=_port, default=11002)
    corr.add_argument("--json", action="store_true", help="one JSON line on standard output")

    solve = sub.add_parser(
        "solve", help="identify the joint offsets from an observation file",
        description="Exact identification from recorded observations (JSON, as written by "
        "`uscald demo --save-observations`), with uncertainty and observability.",
    )
    solve.add_argument("observations", help="observation file (JSON)")
    solve.add_argument("--cell", default=None,
                       help="cell config name or file (default: the one the file names)")
    solve.add_argument("--json", action="store_true", help="one JSON line on standard output")

    serve = sub.add_parser(
        "serve", help="run the daemon: REST API, history, the cell's devices",
        description="Serve the REST API (/api/v1, OpenAPI at /docs) over the cell's devices "
        "named in the config, with the history in SQLite in the state directory.",
    )
    serve.add_argument("--config", default=None, metavar="FILE",
                       help="daemon config (TOML; default /etc/uscald/uscald.toml)")
    serve.add_argument("--host", default=None, help="listen address (overrides the config)")
    serve.add_argument("--port", type=_port, default=None,
                       help="listen port (overrides the config)")

    check = sub.add_parser(
        "check-config", help="validate a daemon config; report every error at once",
        description="Load the daemon config as `uscald serve` would (file, then environment "
        "overrides) and the cell and robot it names; print every error, exit 2 if any.",
    )
    check.add_argument("--config", default=None, metavar="FILE",
                       help="daemon config (TOML; default /etc/uscald/uscald.toml)")
    check.add_argument("--json", action="store_true",
                       help="print the effective settings as one JSON line")
    return p


def _cmd_fk(args: argparse.Namespace) -> int:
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


def _cmd_demo(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from uscald.calibration import ProgressEvent
    from uscald.demo import DemoRequest, run_demo

    save = (None if args.save_observations is None
            else _check_writable(args.save_observations, "--save-observations"))
    req = DemoRequest(args.offsets, args.seed, args.noise, args.method, args.cell,
                      reteach=args.reteach)
    # Progress on standard error: a bar where it is a terminal, a line per phase elsewhere.
    bar = tqdm(total=1000, file=sys.stderr, unit="", leave=False, disable=None,
               bar_format="{desc:<34.34}|{bar}| {percentage:3.0f}% [{elapsed}]")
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
    for w in out["warnings"]:
        print(f"warning: {w}")
    for n in out.get("notes", []):
        print(f"note: {n}")
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from uscald.config import load_cell
    from uscald.sim.cell import EmulatedCell

    cell = load_cell(args.cell)
    robot = load_robot(cell.robot)
    offsets = None if args.offsets is None else np.array(args.offsets)

    async def run() -> None:
        emu = EmulatedCell(robot, cell, args.seed, offsets_deg=offsets, noise=args.noise,
                           time_scale=1.0 if args.real_time else 0.0,
                           can_interface="udp_multicast", can_port=args.can_port)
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


def _cmd_correction(args: argparse.Namespace) -> int:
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


def _cmd_solve(args: argparse.Namespace) -> int:
    from uscald.config import load_cell
    from uscald.identification.weighting import identify_weighted
    from uscald.records import load_observations

    cell_name, observations = load_observations(Path(args.observations))
    cell = load_cell(args.cell or cell_name)
    robot = load_robot(cell.robot)
    with warnings.catch_warnings(record=True) as caught:
        # numpy/scipy warnings are no text for a field engineer: one line, below.
        warnings.simplefilter("always")
        result, _ = identify_weighted(robot, cell.transducer.to_mount(),
                                      cell.block.to_block(), observations)
    if caught:
        result.warnings.append(f"{len(caught)} numeric warning(s) during the solve, "
                               f"first: {str(caught[0].message).splitlines()[0]}")
    out = result.summary_dict()
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"exact identification from {result.n_observations} observations "
          f"({result.degrees_of_freedom} degrees of freedom), condition number "
          f"{result.condition_number:.1f}, variance factor {result.variance_factor:.3g}")
    print(f"{'parameter':>20} {'value':>12} {'sigma':>10}  unit")
    for p in result.parameters:
        print(f"{p.name:>20} {p.value:12.5f} {p.sigma:10.5f}  {p.unit}")
    for a, b, r in result.correlations:
        print(f"correlated: {a} ~ {b}: {r:+.3f}")
    for w in result.warnings:
        print(f"warning: {w}")
    return 0


def _service_settings(args: argparse.Namespace) -> object:
    from uscald.service.settings import load_settings

    overrides = {}
    if getattr(args, "host", None) is not None:
        overrides["USCALD_SERVER__HOST"] = json.dumps(args.host)
    if getattr(args, "port", None) is not None:
        overrides["USCALD_SERVER__PORT"] = str(args.port)
    return load_settings(Path(args.config) if args.config else None,
                         {**os.environ, **overrides})


def _cmd_serve(args: argparse.Namespace) -> int:
    import asyncio

    from uscald.service.daemon import serve
    from uscald.service.logs import setup_logging
    from uscald.service.settings import ServiceSettings

    settings = _service_settings(args)
    assert isinstance(settings, ServiceSettings)
    setup_logging()
    return asyncio.run(serve(settings))


def _cmd_check_config(args: argparse.Namespace) -> int:
    from uscald.service.settings import ServiceSettings, check_cell

    settings = _service_settings(args)
    assert isinstance(settings, ServiceSettings)
    problems = check_cell(settings)
    try:
        settings.api_token()
    except ConfigError as exc:
        problems.append(str(exc))
    if problems:
        raise ConfigError(f"{len(problems)} error{'s' if len(problems) > 1 else ''}: "
                          + "; ".join(problems))
    if args.json:
        print(settings.model_dump_json(exclude={"server": {"token"}}))
    else:
        print(f"{args.config or '/etc/uscald/uscald.toml'}: ok")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command == "fk":
            return _cmd_fk(args)
        if args.command == "solve":
            return _cmd_solve(args)
        if args.command == "sim":
            return _cmd_sim(args)
        if args.command == "correction":
            return _cmd_correction(args)
        if args.command == "serve":
            return _cmd_serve(args)
        if args.command == "check-config":
            return _cmd_check_config(args)
        return _cmd_demo(args)
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    except (UsageError, ConfigError, UscaldError, ValueError) as exc:
        if os.environ.get("USCALD_DEBUG"):
            raise
        msg = str(exc) if isinstance(exc, UsageError) else f"uscald: error: {exc}"
        print(msg.replace("\n", " "), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("uscald: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug of ours: say so in one line, keep the trace for -debug
        if os.environ.get("USCALD_DEBUG"):
            raise
        print(f"uscald: internal error: {type(exc).__name__}: {exc} "
              "(run again with USCALD_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
