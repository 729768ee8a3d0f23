"""The `uscald` command line.

Every error a user can cause ends as one line on standard error and exit code 2; no
traceback is shown unless USCALD_DEBUG=1 is set.

The commands that talk to a running daemon (calibrate, status, runs, apply, rollback,
report) exit with: 0 done (for calibrate: the run succeeded); 10 the run failed; 11 the
run was cancelled (Ctrl-C cancels it) or interrupted; 12 the daemon refused in this state
(409: another run active, not succeeded, already applied); 13 no or a wrong token (401);
14 any other refusal by the daemon (404 no such run, 422 a field at fault, 5xx); 15 no
daemon answers at the address.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import numpy as np

from uscald import __version__
from uscald.config import ConfigError, load_robot
from uscald.errors import UscaldError
from uscald.identification.observations import JOINT_NAMES
from uscald.kinematics import CONTROLLER_CORRECTION_LIMIT_DEG, JointLimitError
from uscald.service.client import ClientError
from uscald.sim import UDP_MULTICAST_PORT

if TYPE_CHECKING:
    from uscald.service.client import DaemonClient
    from uscald.service.models import RunOut

EXIT_USAGE = 2
EXIT_RUN_FAILED = 10
EXIT_RUN_CANCELLED = 11  # cancelled or interrupted
EXIT_CONFLICT = 12  # 409
EXIT_UNAUTHORIZED = 13  # 401
EXIT_REFUSED = 14  # any other error status from the daemon
EXIT_UNREACHABLE = 15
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
    demo.add_argument("--model-errors", choices=("none", "factory", "worn"), default=None,
                      help="the emulated arm's D-H errors, the truth's own kinematics (default: "
                      "factory with realistic noise, none without)")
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
    sim.add_argument("--model-errors", choices=("none", "factory", "worn"), default=None,
                     help="the emulated arm's D-H errors, the truth's own kinematics (default: "
                     "factory with realistic noise, none without)")
    sim.add_argument("--cell", default="demo_cell", help="cell config name or file")
    sim.add_argument("--state-dir", default=None, metavar="DIR",
                     help="where the emulated controller persists its correction "
                     "(PERSIST_CORRECTION; loaded at start), as the real one keeps it on its "
                     "disk (default: in memory only)")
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
    _add_client_commands(sub)
    return p


def _version(text: str) -> int:
    _no_underscore(text, "a version number")
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a version number") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} must be 0 or more")
    return v


def _limit(text: str) -> int:
    _no_underscore(text, "a whole number")
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= v <= 1000:
        raise argparse.ArgumentTypeError(f"{v} is not in 1..1000")
    return v


def _add_client_commands(sub: argparse._SubParsersAction[_Parser]) -> None:
    """The field engineer's commands: a running daemon, over its REST API."""
    common = _Parser(add_help=False)
    g = common.add_argument_group("daemon")
    g.add_argument("--url", default=None,
                   help="the daemon (default: http://HOST:PORT from the config's [server])")
    g.add_argument("--token", default=None,
                   help="API token (default: USCALD_API_TOKEN, else the config's token or "
                   "token_file)")
    g.add_argument("--config", default=None, metavar="FILE",
                   help="daemon config to take the address and token from (default "
                   "/etc/uscald/uscald.toml)")
    common.add_argument("--json", action="store_true",
                        help="machine-readable output: one JSON line on standard output")

    def add(name: str, help_: str, description: str) -> _Parser:
        return sub.add_parser(name, help=help_, description=description, parents=[common])

    cal = add("calibrate", "trigger a calibration on the daemon and follow it",
              "Start a calibration run on the running daemon and follow its progress (a "
              "bar on standard error), then print the result. Ctrl-C cancels the run (the "
              "arm stops). Exit 0 when the run succeeded, 10 failed, 11 cancelled, 12 "
              "another run is active.")
    cal.add_argument("--dry-run", action="store_true",
                     help="measure and solve only: the run can never be applied")
    cal.add_argument("--apply", choices=("manual", "auto"), default="manual",
                     help="manual (default): written on `uscald apply ID`; auto: written at "
                     "the end if within the daemon's [apply] bounds")
    cal.add_argument("--why", default=None, help="reason, kept in the audit log")
    cal.add_argument("--no-follow", action="store_true",
                     help="print the run's id and return at once")

    add("status", "the daemon, its current run and the controller's correction",
        "Show the daemon's health and device links, the active run and the correction "
        "the controller holds (its version).")

    runs = add("runs", "the last calibration runs", "List the last calibration runs, "
               "newest first.")
    runs.add_argument("--limit", type=_limit, default=20, help="how many (1..1000)")

    ap = add("apply", "write a succeeded run's correction to the controller",
             "Write the run's correction to the controller, read it back and record it (the "
             "previous version is kept for rollback). Only a succeeded run, not a dry run, "
             "once, on the correction it measured on top of.")
    ap.add_argument("run_id", metavar="ID", help="run id (see `uscald runs`)")
    ap.add_argument("--why", default=None, help="reason, kept in the audit log")

    rb = add("rollback", "put a recorded earlier correction back",
             "Write the values of a recorded earlier correction version back to the "
             "controller (as a new version), read back and recorded.")
    rb.add_argument("version", type=_version, metavar="VERSION",
                    help="an earlier version (see `uscald status`; 0: factory zeros)")
    rb.add_argument("--why", default=None, help="reason, kept in the audit log")

    rep = add("report", "save a run's HTML report",
              "Save the run's self-contained HTML report (GET /api/v1/calibrations/ID/report).")
    rep.add_argument("run_id", metavar="ID", help="run id (see `uscald runs`)")
    rep.add_argument("-o", "--output", required=True, metavar="FILE", help="where to write it")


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
                      reteach=args.reteach, model_errors=args.model_errors)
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

    if args.state_dir is not None:
        try:
            Path(args.state_dir).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"--state-dir {args.state_dir}: {exc.strerror or exc}") from None

    async def run() -> None:
        emu = EmulatedCell(robot, cell, args.seed, offsets_deg=offsets, noise=args.noise,
                           time_scale=1.0 if args.real_time else 0.0,
                           model=args.model_errors,
                           can_interface="udp_multicast", can_port=args.can_port,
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
    from uscald.calibration import identification_options
    from uscald.config import load_cell
    from uscald.identification.weighting import identify_weighted
    from uscald.records import load_observations

    cell_name, observations = load_observations(Path(args.observations))
    cell = load_cell(args.cell or cell_name)
    robot = load_robot(cell.robot)
    with warnings.catch_warnings(record=True) as caught:
        # numpy/scipy warnings are no text for a field engineer: one line, below.
        warnings.simplefilter("always")
        # what the cell config asks for, as a run through the devices solves
        result, _ = identify_weighted(robot, cell.transducer.to_mount(),
                                      cell.block.to_block(), observations,
                                      identification_options(cell))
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


# ---------------------------------------------------------------- the daemon's client
def _client(args: argparse.Namespace) -> DaemonClient:
    from uscald.service.client import DaemonClient, resolve_target

    t = resolve_target(args.url, args.token, args.config, dict(os.environ))
    return DaemonClient(t.url, t.token, source=t.source)


def _when(t: float | None) -> str:
    import time

    return "-" if t is None else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def _run_exit(state: str) -> int:
    return {"succeeded": 0, "failed": EXIT_RUN_FAILED, "cancelled": EXIT_RUN_CANCELLED,
            "interrupted": EXIT_RUN_CANCELLED}.get(state, 0)


def _print_run(run: RunOut) -> None:
    opts = run.options
    kind = "dry run" if opts.get("dry_run") else f"apply {opts.get('apply', 'manual')}"
    print(f"run {run.id}: {run.state} ({kind})   phase: {run.phase or '-'}   "
          f"observations: {run.observations}")
    res = run.result
    if res:
        print(f"{'joint':>5} {'offset deg':>12} {'sigma deg':>10} {'correction deg':>15}")
        for j, name in enumerate(JOINT_NAMES):
            print(f"{name:>5} {res['offsets_deg'][name]:12.5f} "
                  f"{res['offset_sigma_deg'][name]:10.5f} "
                  f"{res['proposed_correction_deg'][j]:15.5f}")
        failed = [k["name"] for k in res["checks"] if not k["passed"]]
        print(f"checks: {len(res['checks']) - len(failed)}/{len(res['checks'])} passed"
              + (f" (failed: {', '.join(failed)})" if failed else ""))
        v = res.get("verification")
        if v:
            print(f"verification ({'measured' if v['measured'] else 'predicted'}, "
                  f"{v['points']} points): max height error "
                  f"{v['max_abs_height_error_mm']:.4f} mm, "
                  f"{'passed' if v['passed'] else 'FAILED'}")
    if run.failure:
        print(f"failure: {run.failure}")
    applied = run.applied or {}
    if "version" in applied:
        print(f"applied by {applied['by']}: correction version {applied['version']} "
              f"{[round(v, 6) for v in applied['values_deg']]}")
    elif "auto_refused" in applied:
        print(f"not applied automatically: {applied['auto_refused']}")
    if run.state == "succeeded" and not opts.get("dry_run") and "version" not in applied:
        print(f"to write it to the controller: uscald apply {run.id}")


def _follow(client: DaemonClient, run_id: str) -> RunOut:
    """The run's events to its end, a bar on standard error (a line per phase when it is
    not a terminal); Ctrl-C cancels the run and waits for it to end."""
    from tqdm import tqdm

    from uscald.service.client import DaemonError
    from uscald.service.models import RunOut

    bar = tqdm(total=1000, file=sys.stderr, unit="", leave=False, disable=None,
               bar_format="{desc:<34.34}|{bar}| {percentage:3.0f}% [{elapsed}]")
    phase = [""]
    end: RunOut | None = None
    try:
        try:
            for name, data in client.events(run_id):
                if name == "progress":
                    if data["phase"] != phase[0]:
                        phase[0] = data["phase"]
                        if bar.disable:
                            print(f"uscald: {data['phase']}: {data['message']}",
                                  file=sys.stderr)
                    bar.set_description_str(f"{data['phase']}: {data['message']}",
                                            refresh=False)
                    bar.update(max(0, round(1000 * data["progress"]) - bar.n))
                elif name == "end":
                    end = RunOut.model_validate(data)
        except KeyboardInterrupt:
            bar.write(f"uscald: interrupted: cancelling run {run_id} (the arm stops)",
                      file=sys.stderr)
            try:
                end = client.cancel(run_id)  # returns once the run has ended
            except DaemonError as exc:
                if exc.status != 409:  # 409: it had ended by itself meanwhile
                    raise
    finally:
        bar.close()
    return end if end is not None else client.run(run_id)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from uscald.service.models import CalibrationRequest

    with _client(args) as client:
        acc = client.trigger(CalibrationRequest(apply=args.apply, dry_run=args.dry_run,
                                                why=args.why))
        if args.no_follow:
            print(acc.model_dump_json() if args.json else
                  f"run {acc.id}: {acc.state}; follow it with `uscald status`")
            return 0
        print(f"uscald: run {acc.id} accepted", file=sys.stderr)
        run = _follow(client, acc.id)
    if args.json:
        print(run.model_dump_json())
    else:
        _print_run(run)
    return _run_exit(run.state)


def _cmd_status(args: argparse.Namespace) -> int:
    with _client(args) as client:
        h = client.health()
        active = client.run(h.active_run) if h.active_run else None
        offsets = client.offsets()
    if args.json:
        print(json.dumps({"url": client.url, "health": h.model_dump(),
                          "active_run": None if active is None else active.model_dump(),
                          "offsets": offsets.model_dump(exclude={"writes"})}))
        return 0
    links = ("answering" if h.devices_ok else "not checked yet" if h.devices_ok is None
             else f"DOWN: {h.devices_problem}")
    print(f"daemon: {client.url} (uscald {h.version}), {h.status}; devices: {links}")
    if active is None:
        print("run: none active")
    else:
        print(f"run: {active.id} {active.state}, phase {active.phase or '-'} "
              f"{100 * active.progress:.0f}%, {active.observations} observations")
    print(f"correction: version {offsets.version} "
          f"{[round(v, 6) for v in offsets.values_deg]} (persisted version "
          f"{offsets.persisted_version}); recorded versions {offsets.recorded_versions}")
    return 0


def _cmd_runs(args: argparse.Namespace) -> int:
    with _client(args) as client:
        rows = client.runs(args.limit)
    if args.json:
        print(json.dumps([r.model_dump() for r in rows]))
        return 0
    if not rows:
        print("no runs yet")
        return 0
    print(f"{'id':<12}  {'state':<11} {'phase':<9} {'created':<19} {'obs':>4}  "
          f"{'kind':<12} applied")
    for r in rows:
        kind = "dry run" if r.options.get("dry_run") else f"apply {r.options.get('apply')}"
        applied = (r.applied or {}).get("version")
        print(f"{r.id:<12}  {r.state:<11} {r.phase or '-':<9} {_when(r.created_at):<19} "
              f"{r.observations:>4}  {kind:<12} "
              f"{'-' if applied is None else f'version {applied}'}")
    return 0


def _cmd_apply(args: argparse.Namespace) -> int:
    with _client(args) as client:
        run = client.apply(args.run_id, args.why)
    if args.json:
        print(run.model_dump_json())
        return 0
    a = run.applied or {}
    print(f"run {run.id} applied: the controller holds correction version "
          f"{a.get('version')} {[round(v, 6) for v in a.get('values_deg', [])]} (read back)")
    return 0


def _cmd_rollback(args: argparse.Namespace) -> int:
    with _client(args) as client:
        c = client.rollback(args.version, args.why)
    if args.json:
        print(c.model_dump_json(exclude={"writes"}))
        return 0
    print(f"rolled back to version {args.version}'s values: the controller holds "
          f"correction version {c.version} {[round(v, 6) for v in c.values_deg]} (read back)")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    out = _check_writable(args.output, "-o")
    with _client(args) as client:
        html = client.report(args.run_id)
    out.write_bytes(html)
    if args.json:
        print(json.dumps({"run_id": args.run_id, "path": str(out), "bytes": len(html)}))
    else:
        print(f"{out}: report of run {args.run_id} ({len(html)} bytes)")
    return 0


CLIENT_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "calibrate": _cmd_calibrate, "status": _cmd_status, "runs": _cmd_runs,
    "apply": _cmd_apply, "rollback": _cmd_rollback, "report": _cmd_report}


def _client_exit(exc: ClientError) -> int:
    from uscald.service.client import DaemonError, DaemonUnreachableError

    if isinstance(exc, DaemonUnreachableError):
        return EXIT_UNREACHABLE
    if isinstance(exc, DaemonError):
        return {409: EXIT_CONFLICT, 401: EXIT_UNAUTHORIZED}.get(exc.status, EXIT_REFUSED)
    return EXIT_REFUSED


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
        if args.command in CLIENT_COMMANDS:
            return CLIENT_COMMANDS[args.command](args)
        return _cmd_demo(args)
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    except ClientError as exc:
        if os.environ.get("USCALD_DEBUG"):
            raise
        print(f"uscald: error: {exc}".replace("\n", " "), file=sys.stderr)
        return _client_exit(exc)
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
