"""The commands about the daemon: running it (serve), checking its config (check-config), and
the field engineer's commands that talk to a running one over its REST API (calibrate,
status, runs, apply, rollback, report)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from uscald.cli.common import (
    EXIT_CONFLICT,
    EXIT_REFUSED,
    EXIT_RUN_CANCELLED,
    EXIT_RUN_FAILED,
    EXIT_UNAUTHORIZED,
    EXIT_UNREACHABLE,
    Parser,
    check_writable,
    ctrl_c_raises,
    limit,
    port,
    progress_bar,
    version,
)
from uscald.config import ConfigError
from uscald.identification.observations import JOINT_NAMES

if TYPE_CHECKING:
    from uscald.service.client import ClientError, DaemonClient
    from uscald.service.models import RunOut


# ---------------------------------------------------------------- the daemon itself
SERVE_HELP = "run the daemon: REST API, history, the cell's devices"
SERVE_DESCRIPTION = ("Serve the REST API (/api/v1, OpenAPI at /docs) over the cell's devices "
                     "named in the config, with the history in SQLite in the state directory.")


def serve_arguments(serve: Parser) -> None:
    serve.add_argument("--config", default=None, metavar="FILE",
                       help="daemon config (TOML; default /etc/uscald/uscald.toml)")
    serve.add_argument("--host", default=None, help="listen address (overrides the config)")
    serve.add_argument("--port", type=port, default=None,
                       help="listen port (overrides the config)")


def _service_settings(args: argparse.Namespace) -> object:
    from uscald.service.settings import load_settings

    overrides = {}
    if getattr(args, "host", None) is not None:
        overrides["USCALD_SERVER__HOST"] = json.dumps(args.host)
    if getattr(args, "port", None) is not None:
        overrides["USCALD_SERVER__PORT"] = str(args.port)
    return load_settings(Path(args.config) if args.config else None,
                         {**os.environ, **overrides})


def serve(args: argparse.Namespace) -> int:
    import asyncio

    from uscald.service.daemon import serve as serve_daemon
    from uscald.service.logs import setup_logging
    from uscald.service.settings import ServiceSettings

    settings = _service_settings(args)
    assert isinstance(settings, ServiceSettings)
    setup_logging()
    return asyncio.run(serve_daemon(settings))


CHECK_CONFIG_HELP = "validate a daemon config; report every error at once"
CHECK_CONFIG_DESCRIPTION = ("Load the daemon config as `uscald serve` would (file, then "
                            "environment overrides) and the cell and robot it names; print "
                            "every error, exit 2 if any.")


def check_config_arguments(check: Parser) -> None:
    check.add_argument("--config", default=None, metavar="FILE",
                       help="daemon config (TOML; default /etc/uscald/uscald.toml)")
    check.add_argument("--json", action="store_true",
                       help="print the effective settings as one JSON line")


def check_config(args: argparse.Namespace) -> int:
    from uscald.service.settings import ServiceSettings, check_cell

    settings = _service_settings(args)
    assert isinstance(settings, ServiceSettings)
    # the cell, and what serve refuses: a weak token, a secret's file others can read
    problems = check_cell(settings) + settings.serving_problems()
    if problems:
        raise ConfigError(f"{len(problems)} error{'s' if len(problems) > 1 else ''}: "
                          + "; ".join(problems))
    if args.json:
        print(settings.model_dump_json(exclude={"server": {"token"}}))
    else:
        print(f"{args.config or '/etc/uscald/uscald.toml'}: ok")
    return 0


# ---------------------------------------------------------------- the daemon's client
def client_arguments() -> Parser:
    """The options every command that talks to a running daemon takes (a parent parser)."""
    common = Parser(add_help=False)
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
    return common


def _client(args: argparse.Namespace) -> DaemonClient:
    from uscald.service.client import DaemonClient, resolve_target

    t = resolve_target(args.url, args.token, args.config, dict(os.environ))
    return DaemonClient(t.url, t.token, source=t.source, verify=t.verify,
                        token_hint=t.token_hint)


def client_exit(exc: ClientError) -> int:
    from uscald.service.client import DaemonError, DaemonUnreachableError

    if isinstance(exc, DaemonUnreachableError):
        return EXIT_UNREACHABLE
    if isinstance(exc, DaemonError):
        return {409: EXIT_CONFLICT, 401: EXIT_UNAUTHORIZED}.get(exc.status, EXIT_REFUSED)
    return EXIT_REFUSED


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
        # the identified zeros, and what the correction takes (the deployable offsets)
        written = res.get("correction_offsets_deg") or res["offsets_deg"]
        print(f"{'joint':>5} {'offset deg':>12} {'sigma deg':>10} {'written deg':>12} "
              f"{'correction deg':>15}")
        for j, name in enumerate(JOINT_NAMES):
            print(f"{name:>5} {res['offsets_deg'][name]:12.5f} "
                  f"{res['offset_sigma_deg'][name]:10.5f} {written[name]:12.5f} "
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
            if v.get("nominal_max_abs_height_error_mm") is not None:
                print(f"  as the cell's own kinematics reach them (measured): max height "
                      f"error {v['nominal_max_abs_height_error_mm']:.4f} mm")
    if run.failure:
        print(f"failure: {run.failure}")
    applied = run.applied or {}
    if "version" in applied:
        print(f"applied by {applied['by']}: correction version {applied['version']} "
              f"{[round(v, 6) for v in applied['values_deg']]}")
    elif "auto_refused" in applied:
        print(f"not applied automatically: {applied['auto_refused']}")
    elif applied.get("failed"):
        print(f"apply by {applied.get('by')} {applied.get('state', 'failed')}: "
              f"{applied['failed']}")
    _print_apply_verification(applied)
    if (run.state == "succeeded" and not opts.get("dry_run") and "version" not in applied
            and applied.get("state") != "running"):
        print(f"to write it to the controller: uscald apply {run.id}")


def _mm(v: float | None) -> str:
    return "-" if v is None else f"{v:.4f} mm"


def _print_apply_verification(applied: dict[str, object]) -> None:
    """The verification an apply measured after its write, as recorded."""
    v = applied.get("verification")
    if not isinstance(v, dict):
        return
    h, hn = v["height_error_mm"], v.get("nominal_height_error_mm") or []
    done = sum(x is not None for x in h) + sum(x is not None for x in hn)
    print(f"verification measured after the write ({done} of {2 * v['points']} points): max "
          f"height error {_mm(v['max_abs_height_error_mm'])} (limit {v['limit_mm']:g} mm), "
          f"{'passed' if v['passed'] else 'FAILED'}; as the cell's own kinematics reach "
          f"them {_mm(v.get('nominal_max_abs_height_error_mm'))} (not judged)")
    print(f"{'point':>5} {'height error mm':>16} {'own kinematics mm':>18}")
    for i in range(v["points"]):
        a = h[i]
        b = hn[i] if i < len(hn) else None
        print(f"{i + 1:>5} {'-' if a is None else f'{a:+.4f}':>16} "
              f"{'-' if b is None else f'{b:+.4f}':>18}")
    if v.get("rolled_back"):
        print(f"rolled back: the correction written as version {v.get('version_written')} "
              f"did not pass; the controller holds version {v.get('version_after')} "
              "(the previous values)")


# How long the CLI waits, after Ctrl-C, for the daemon to confirm the run's end (the arm
# stopped, the end recorded: about a second on a loaded 2-core machine, issue 21's
# busy_suite); past it, one look at where the run stands (LOOK_S at most), and the CLI
# returns (docs/deploy.md).
T = TypeVar("T")
CANCEL_WAIT_S = 30.0
LOOK_S = 5.0


def _follow(client: DaemonClient, run_id: str, cancel_wait_s: float = CANCEL_WAIT_S
            ) -> RunOut:
    """The run's events to its end, a bar on standard error (a line per phase when it is
    not a terminal); Ctrl-C cancels the run and waits for its end (`_cancel`)."""
    from uscald.service.models import RunOut

    bar = progress_bar()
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
            end = _cancel(client, run_id, cancel_wait_s) or end
    finally:
        bar.close()
    return end if end is not None else client.run(run_id)


def _cancel(client: DaemonClient, run_id: str, wait_s: float) -> RunOut | None:
    """POST .../cancel: the run once the daemon has ended it (the arm stopped); None when it
    had ended by itself meanwhile (409). Not confirmed within `wait_s`: the run as the
    daemon then tells it if it has ended, else a ClientError saying where it stands (never
    "cancelled" before the daemon says so)."""

    def where(run: RunOut) -> str | None:
        applying = (run.applied or {}).get("state") == "running"  # (an apply's job)
        if run.state not in ("queued", "running") and not applying:
            return None
        return (f"it is {run.state}" + (", its apply running" if applying else "")
                + (f" (phase {run.phase})" if run.phase else ""))

    return cancel_confirmed(f"run {run_id}", lambda: client.cancel(run_id, timeout_s=wait_s),
                            lambda: client.run(run_id, timeout_s=LOOK_S), where, wait_s)


def cancel_confirmed(what: str, cancel: Callable[[], T], look: Callable[[], T],
                     going: Callable[[T], str | None], wait_s: float) -> T | None:
    """A cancel through the daemon (a run's or a check's): `cancel()`'s answer once the
    daemon has ended it; None when it had ended by itself (409). Not confirmed within
    `wait_s`: `look()`'s answer if it has ended (`going` None), else a ClientError saying
    where it stands (`going`'s words), never "cancelled" before the daemon says so."""
    from uscald.service.client import ClientError, DaemonError

    try:
        return cancel()
    except DaemonError as exc:
        if exc.status == 409:
            return None
        raise
    except ClientError as exc:
        problem = exc
    try:
        seen = look()
    except ClientError:
        stands = "where it stands is unknown"
    else:
        if (going_now := going(seen)) is None:
            return seen
        stands = going_now
    raise type(problem)(f"{problem}: the cancel of {what} is not confirmed after "
                        f"{wait_s:g} s; {stands}; `uscald status` says when it has ended"
                        ) from None


CALIBRATE_HELP = "trigger a calibration on the daemon and follow it"
CALIBRATE_DESCRIPTION = (
    "Start a calibration run on the running daemon and follow its progress (a bar on "
    "standard error), then print the result. Ctrl-C cancels the run (the arm stops). Exit 0 "
    "when the run succeeded, 10 failed, 11 cancelled, 12 another run is active.")


def calibrate_arguments(cal: Parser) -> None:
    cal.add_argument("--dry-run", action="store_true",
                     help="measure and solve only: the run can never be applied")
    cal.add_argument("--apply", choices=("manual", "auto"), default="manual",
                     help="manual (default): written on `uscald apply ID`; auto: written at "
                     "the end if within the daemon's [apply] bounds")
    cal.add_argument("--why", default=None, help="reason, kept in the audit log")
    cal.add_argument("--no-follow", action="store_true",
                     help="print the run's id and return at once")


def calibrate(args: argparse.Namespace) -> int:
    from uscald.service.models import CalibrationRequest

    with ctrl_c_raises(), _client(args) as client:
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


STATUS_HELP = "the daemon, its current run and the controller's correction"
STATUS_DESCRIPTION = ("Show the daemon's health and device links, the active run and the "
                      "correction the controller holds (its version).")


def status(args: argparse.Namespace) -> int:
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


RUNS_HELP = "the last calibration runs"
RUNS_DESCRIPTION = "List the last calibration runs, newest first."


def runs_arguments(runs: Parser) -> None:
    runs.add_argument("--limit", type=limit, default=20, help="how many (1..1000)")


def runs(args: argparse.Namespace) -> int:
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


APPLY_HELP = "write a succeeded run's correction to the controller and verify it"
APPLY_DESCRIPTION = (
    "Write the run's correction to the controller and read it back, then measure the "
    "verification through the devices: THE ARM MOVES to the 20 points 30 mm above the "
    "block's top face, twice (the calibrated model's joints, judged against the limit; the "
    "controller's own kinematics, recorded). Passed: saved on the controller and recorded "
    "(the previous version kept for rollback); over the limit or failed: the previous "
    "correction put back. Follows its progress; Ctrl-C cancels it (the arm stops, the "
    "previous correction is put back). Only a succeeded run, not a dry run, once, on the "
    "correction it measured on top of. Exit 0 when verified and saved, 10 failed, 11 "
    "cancelled.")


def apply_arguments(ap: Parser) -> None:
    ap.add_argument("run_id", metavar="ID", help="run id (see `uscald runs`)")
    ap.add_argument("--why", default=None, help="reason, kept in the audit log")


def apply(args: argparse.Namespace) -> int:
    with ctrl_c_raises(), _client(args) as client:
        client.apply(args.run_id, args.why)
        print(f"uscald: applying run {args.run_id}: the arm moves to the verification points "
              "(Ctrl-C cancels: the arm stops, the previous correction is put back)",
              file=sys.stderr)
        run = _follow(client, args.run_id)
    a = run.applied or {}
    code = (0 if "version" in a else EXIT_RUN_CANCELLED if a.get("state") == "cancelled"
            else EXIT_RUN_FAILED)
    if args.json:
        print(run.model_dump_json())
        return code
    if "version" in a:
        print(f"run {run.id} applied: the controller holds correction version "
              f"{a.get('version')} {[round(v, 6) for v in a.get('values_deg', [])]} (read "
              "back, verified, saved on the controller)")
    else:
        print(f"run {run.id} NOT applied: {a.get('failed') or run.failure or 'see its record'}")
    _print_apply_verification(a)
    return code


ROLLBACK_HELP = "put a recorded earlier correction back"
ROLLBACK_DESCRIPTION = ("Write the values of a recorded earlier correction version back to "
                        "the controller (as a new version), read back and recorded.")


def rollback_arguments(rb: Parser) -> None:
    rb.add_argument("version", type=version, metavar="VERSION",
                    help="an earlier version (see `uscald status`; 0: factory zeros)")
    rb.add_argument("--why", default=None, help="reason, kept in the audit log")


def rollback(args: argparse.Namespace) -> int:
    with _client(args) as client:
        c = client.rollback(args.version, args.why)
    if args.json:
        print(c.model_dump_json(exclude={"writes"}))
        return 0
    print(f"rolled back to version {args.version}'s values: the controller holds "
          f"correction version {c.version} {[round(v, 6) for v in c.values_deg]} (read back)")
    return 0


RESTORE_HELP = "write the last recorded good correction back (after a correction alarm)"
RESTORE_DESCRIPTION = (
    "Write the correction the daemon's history last recorded as good back to the "
    "controller (as a new version), read back, saved on the controller and recorded: "
    "after the correction alarm (a controller restarted without its saved data, its "
    "version gone back or its values not the history's; see `uscald status`).")


def restore_arguments(rs: Parser) -> None:
    rs.add_argument("--why", default=None, help="reason, kept in the audit log")


def restore(args: argparse.Namespace) -> int:
    with _client(args) as client:
        c = client.restore(args.why)
    if args.json:
        print(c.model_dump_json(exclude={"writes"}))
        return 0
    print(f"restored: the controller holds correction version {c.version} "
          f"{[round(v, 6) for v in c.values_deg]} (read back)")
    return 0


REPORT_HELP = "save a run's HTML report"
REPORT_DESCRIPTION = ("Save the run's self-contained HTML report "
                      "(GET /api/v1/calibrations/ID/report).")


def report_arguments(rep: Parser) -> None:
    rep.add_argument("run_id", metavar="ID", help="run id (see `uscald runs`)")
    rep.add_argument("-o", "--output", required=True, metavar="FILE", help="where to write it")


def report(args: argparse.Namespace) -> int:
    out = check_writable(args.output, "-o")
    with _client(args) as client:
        html = client.report(args.run_id)
    out.write_bytes(html)
    if args.json:
        print(json.dumps({"run_id": args.run_id, "path": str(out), "bytes": len(html)}))
    else:
        print(f"{out}: report of run {args.run_id} ({len(html)} bytes)")
    return 0
