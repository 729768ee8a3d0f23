"""What a calibration gives the cell's programs: `uscald compensate` (targets to command)
and `uscald export` (the calibrated model as a URDF, the D-H CSV or uscald's TOML). Each
works on a run of a running daemon (the controller's correction read now), or offline
on a run's saved JSON (--result: `uscald runs --json`, `uscald calibrate --json`)."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from uscald.cli.common import Parser, UsageError, check_writable, joint_value, offsets
from uscald.config import ConfigError

# some targets could not be compensated (each named on standard error)
EXIT_TARGETS_FAILED = 18

COMPENSATE_HELP = "joint and Cartesian targets compensated with the calibrated model"
COMPENSATE_DESCRIPTION = (
    "Read targets (JSON or CSV: docs/deployment.md) and print, for each, the joints to "
    "command (the controller's convention) and the Cartesian target for the controller's "
    "own kinematics, so that the arm reaches it under the calibrated model, for the "
    "correction the controller holds. From the daemon's last applied run (or --run ID), "
    f"or offline from a saved run (--result). Exit {EXIT_TARGETS_FAILED} if a target "
    "could not be compensated (each named).")


def six(text: str) -> tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 6:
        raise argparse.ArgumentTypeError(f"needs 6 comma-separated values, got "
                                         f"{len(parts)}: {text!r}")
    return tuple(joint_value(p) for p in parts)


def _offline_arguments(p: Parser) -> None:
    p.add_argument("--result", metavar="FILE", default=None,
                   help="a saved run (JSON: a run or a list of runs as `uscald runs --json` "
                   "prints them; the newest applied one of a list) instead of the daemon")
    p.add_argument("--held", type=offsets, default=None, metavar="A,B,C,D,E,F",
                   help="with --result: the correction the controller holds (its "
                   "convention, as `uscald correction` prints it; default the run's "
                   "proposed one, as if applied)")
    p.add_argument("--cell", default="demo_cell",
                   help="with --result: the cell config (its robot and reference pose)")


def compensate_arguments(p: Parser) -> None:
    p.add_argument("targets", metavar="FILE", help="targets: .json or .csv")
    p.add_argument("--run", default=None, metavar="ID",
                   help="the run whose model compensates (default: the last applied)")
    p.add_argument("--tool", type=six, default=None, metavar="X,Y,Z,RX,RY,RZ",
                   help="the tool in the flange frame (mm, deg; overrides the file's)")
    _offline_arguments(p)


POSE_COLUMNS = ("x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg")
JOINT_COLUMNS = tuple(f"j{j}_deg" for j in range(1, 7))
SEED_COLUMNS = tuple(f"seed_j{j}_deg" for j in range(1, 7))


def _read_targets(path: Path) -> dict[str, Any]:
    """The file as a CompensateRequest's fields (not yet validated)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    if path.suffix.lower() == ".json":
        try:
            body = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: not valid JSON: {exc}") from None
        if not isinstance(body, dict):
            raise ConfigError(f"{path}: expected an object with 'targets'")
        return body
    if path.suffix.lower() != ".csv":
        raise ConfigError(f"{path}: expected a .json or .csv file")
    rows = list(csv.DictReader(text.splitlines()))
    fields = set(rows[0]) if rows else set()
    kind = ("pose" if set(POSE_COLUMNS) <= fields else "joints_deg"
            if set(JOINT_COLUMNS) <= fields else None)
    if kind is None or "name" not in fields:
        raise ConfigError(f"{path}: the header needs name and either "
                          f"{', '.join(POSE_COLUMNS)} or {', '.join(JOINT_COLUMNS)}")
    cols = POSE_COLUMNS if kind == "pose" else JOINT_COLUMNS
    targets = []
    for line, row in enumerate(rows, start=2):
        t: dict[str, Any] = {"name": row["name"]}
        for key, names in ((kind, cols), ("seed_deg", SEED_COLUMNS)):
            if key == "seed_deg" and not set(SEED_COLUMNS) <= fields:
                continue
            vals = []
            for c in names:
                try:
                    vals.append(float(row[c]))
                except (TypeError, ValueError):
                    raise ConfigError(f"{path}: line {line}, column {c}: {row[c]!r} is not "
                                      "a number") from None
            t[key] = vals
        targets.append(t)
    return {"targets": targets}


def _request(args: argparse.Namespace) -> Any:
    from uscald.service.models import CompensateRequest

    body = _read_targets(Path(args.targets))
    if args.tool is not None:
        body["tool"] = list(args.tool)
    if args.run is not None:
        body["run_id"] = args.run
    try:
        return CompensateRequest.model_validate(body)
    except ValidationError as exc:
        e = exc.errors()[0]
        loc = ".".join(str(x) for x in e["loc"])
        raise ConfigError(f"{args.targets}: {loc}: {e['msg']}") from None


def _saved_run(path: Path) -> tuple[str, dict[str, Any]]:
    """The run id and result of a saved run (or the newest applied of a list of runs)."""
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"--result {path}: cannot read: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--result {path}: not valid JSON: {exc}") from None
    if isinstance(data, list):
        applied = [r for r in data if isinstance(r, dict)
                   and (r.get("applied") or {}).get("version") is not None]
        if not applied:
            raise ConfigError(f"--result {path}: none of its {len(data)} runs was applied "
                              "(no calibration yet): name a run's own file")
        data = applied[0]
    if not isinstance(data, dict) or not isinstance(data.get("result"), dict):
        raise ConfigError(f"--result {path}: not a run with a result (a succeeded run, as "
                          "`uscald runs --json` prints it)")
    return str(data.get("id", path.stem)), data["result"]


def _offline_cell(args: argparse.Namespace) -> tuple[str, Any, Any]:
    from uscald.compensation import CalibratedCell
    from uscald.config import load_cell, load_robot

    cell = load_cell(args.cell)
    robot = load_robot(cell.robot)
    run_id, result = _saved_run(Path(args.result))
    held = None if args.held is None else (
        robot.convention.delta_to_model(np.array(args.held)))
    try:
        return run_id, cell, CalibratedCell.of_run(robot, result, held)
    except ValueError as exc:
        raise ConfigError(f"--result {args.result}: {exc}") from None


def compensate_offline(args: argparse.Namespace, req: Any) -> dict[str, Any]:
    """What POST /compensate answers, computed here from a saved run."""
    from uscald.compensation import Target, compensate

    run_id, cell, cc = _offline_cell(args)
    targets = [Target(t.name, None if t.pose is None else np.array(t.pose),
                      None if t.joints_deg is None else np.array(t.joints_deg),
                      None if t.seed_deg is None else np.array(t.seed_deg))
               for t in req.targets]
    out = compensate(cc, targets, None if req.tool is None else np.array(req.tool),
                     np.array(cell.verification_reference_deg))
    ok = sum(1 for c in out if c.ok)
    return {"run_id": run_id, "correction_version": None,
            "zero_deg": [float(v) for v in cc.zero_deg], "reached": ok,
            "failed": len(out) - ok, "results": [c.as_dict() for c in out]}


def compensate(args: argparse.Namespace) -> int:
    import sys

    req = _request(args)
    if args.result is not None:
        out = compensate_offline(args, req)
    else:
        from uscald.cli.daemon import _client

        with _client(args) as client:
            out = client.compensate(req).model_dump()
    if args.json:
        print(json.dumps(out))
    else:
        version = out["correction_version"]
        print(f"run {out['run_id']}, for the correction "
              f"{'proposed (offline)' if version is None else f'version {version}'}: "
              f"{out['reached']} of {out['reached'] + out['failed']} targets compensated")
        print(f"{'target':<16} {'joints to command (deg, controller)':<62} "
              "Cartesian target (mm, deg)")
        for r in out["results"]:
            if r["ok"]:
                print(f"{r['name']:<16} " + " ".join(f"{v:9.4f}" for v in r["joints_deg"])
                      + "   " + " ".join(f"{v:9.4f}" for v in r["pose"]))
    for r in out["results"]:
        if not r["ok"]:
            print(f"uscald: error: {r['error']}", file=sys.stderr)
    return 0 if out["failed"] == 0 else EXIT_TARGETS_FAILED


EXPORT_HELP = "the calibrated model as a URDF, the D-H CSV or uscald's TOML robot model"
EXPORT_DESCRIPTION = (
    "Write the run's calibrated model (its D-H deltas, the zero the controller's joints "
    "miss with the correction it holds folded into the joints' offsets): urdf (joint "
    "variables the controller's readings, m and rad), dh-csv (the paper's columns, the "
    "deltas beside) or toml (config/robots/'s format, loadable with --robot).")


def export_arguments(p: Parser) -> None:
    p.add_argument("run_id", metavar="ID", nargs="?", default=None,
                   help="run id (see `uscald runs`; not needed with --result)")
    p.add_argument("--format", choices=("urdf", "dh-csv", "toml"), required=True)
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="where to write it")
    _offline_arguments(p)


def export(args: argparse.Namespace) -> int:
    out = check_writable(args.output, "-o")
    if args.result is not None:
        from uscald.export import export as export_text

        run_id, _, cc = _offline_cell(args)
        text = export_text(cc, args.format, f"{run_id}, the correction proposed")
    else:
        if args.run_id is None:
            raise UsageError("uscald export: give a run ID (see `uscald runs`) or --result")
        from uscald.cli.daemon import _client

        run_id = args.run_id
        with _client(args) as client:
            text = client.export(run_id, args.format)
    out.write_text(text)
    if args.json:
        print(json.dumps({"run_id": run_id, "format": args.format, "path": str(out),
                          "bytes": len(text.encode())}))
    else:
        print(f"{out}: the calibrated model of run {run_id} ({args.format})")
    return 0
