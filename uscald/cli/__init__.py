"""The `uscald` command line: the table of its commands and `main`.

Every error a user can cause ends as one line on standard error and exit code 2; no
traceback is shown unless USCALD_DEBUG=1 is set.

The commands that talk to a running daemon (calibrate, status, runs, apply, rollback,
report) exit with: 0 done (for calibrate: the run succeeded); 10 the run failed; 11 the
run was cancelled (Ctrl-C cancels it) or interrupted; 12 the daemon refused in this state
(409: another run active, not succeeded, already applied); 13 no or a wrong token (401);
14 any other refusal by the daemon (404 no such run, 422 a field at fault, 5xx); 15 no
daemon answers at the address. `check` (a zero check, uscald.cli.check) exits 0 for
unchanged, 16 moved, 17 inconclusive; `compensate` 18: a target could not be compensated
(each named).

A command is a `Command` line in COMMANDS below (its name, help, arguments and body), its
body in the module of what it talks to: `cell` (the robot model, the emulated cell, the
controller), `daemon` (running one, and a running one's REST API), `files`.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from uscald import __version__
from uscald.cli import cell, daemon, files, products
from uscald.cli import check as zero_check
from uscald.cli.common import (
    EXIT_CONFLICT,
    EXIT_REFUSED,
    EXIT_RUN_CANCELLED,
    EXIT_RUN_FAILED,
    EXIT_UNAUTHORIZED,
    EXIT_UNREACHABLE,
    EXIT_USAGE,
    MAX_OFFSET_DEG,
    Command,
    Parser,
    UsageError,
    no_arguments,
)
from uscald.config import ConfigError
from uscald.errors import UscaldError
from uscald.service.client import ClientError

__all__ = ["COMMANDS", "EXIT_CONFLICT", "EXIT_REFUSED", "EXIT_RUN_CANCELLED", "EXIT_RUN_FAILED",
           "EXIT_UNAUTHORIZED", "EXIT_UNREACHABLE", "EXIT_USAGE", "MAX_OFFSET_DEG", "main"]

# In the order `uscald --help` lists them.
COMMANDS: tuple[Command, ...] = (
    # the cell
    Command("fk", cell.FK_HELP, cell.FK_DESCRIPTION, cell.fk_arguments, cell.fk),
    Command("demo", cell.DEMO_HELP, cell.DEMO_DESCRIPTION, cell.demo_arguments, cell.demo),
    Command("sim", cell.SIM_HELP, cell.SIM_DESCRIPTION, cell.sim_arguments, cell.sim),
    Command("correction", cell.CORRECTION_HELP, cell.CORRECTION_DESCRIPTION,
            cell.correction_arguments, cell.correction),
    # files
    Command("solve", files.SOLVE_HELP, files.SOLVE_DESCRIPTION, files.solve_arguments,
            files.solve),
    # the daemon: running it
    Command("serve", daemon.SERVE_HELP, daemon.SERVE_DESCRIPTION, daemon.serve_arguments,
            daemon.serve),
    Command("check-config", daemon.CHECK_CONFIG_HELP, daemon.CHECK_CONFIG_DESCRIPTION,
            daemon.check_config_arguments, daemon.check_config),
    # the daemon: a running one, over its REST API
    Command("calibrate", daemon.CALIBRATE_HELP, daemon.CALIBRATE_DESCRIPTION,
            daemon.calibrate_arguments, daemon.calibrate, daemon=True),
    Command("status", daemon.STATUS_HELP, daemon.STATUS_DESCRIPTION, no_arguments,
            daemon.status, daemon=True),
    Command("runs", daemon.RUNS_HELP, daemon.RUNS_DESCRIPTION, daemon.runs_arguments,
            daemon.runs, daemon=True),
    Command("apply", daemon.APPLY_HELP, daemon.APPLY_DESCRIPTION, daemon.apply_arguments,
            daemon.apply, daemon=True),
    Command("rollback", daemon.ROLLBACK_HELP, daemon.ROLLBACK_DESCRIPTION,
            daemon.rollback_arguments, daemon.rollback, daemon=True),
    Command("restore", daemon.RESTORE_HELP, daemon.RESTORE_DESCRIPTION,
            daemon.restore_arguments, daemon.restore, daemon=True),
    Command("check", zero_check.CHECK_HELP, zero_check.CHECK_DESCRIPTION,
            zero_check.check_arguments, zero_check.check, daemon=True),
    Command("report", daemon.REPORT_HELP, daemon.REPORT_DESCRIPTION, daemon.report_arguments,
            daemon.report, daemon=True),
    # what a calibration gives the cell's programs (a daemon's run, or a saved one)
    Command("compensate", products.COMPENSATE_HELP, products.COMPENSATE_DESCRIPTION,
            products.compensate_arguments, products.compensate, daemon=True),
    Command("export", products.EXPORT_HELP, products.EXPORT_DESCRIPTION,
            products.export_arguments, products.export, daemon=True),
)


def build_parser() -> Parser:
    p = Parser(prog="uscald", description="Ultrasonic joint-offset calibration of robot cells.")
    p.add_argument("--version", action="version", version=f"uscald {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    client = daemon.client_arguments()
    for c in COMMANDS:
        c.arguments(sub.add_parser(c.name, help=c.help, description=c.description,
                                   parents=[client] if c.daemon else []))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return {c.name: c.run for c in COMMANDS}[args.command](args)
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    except ClientError as exc:
        if os.environ.get("USCALD_DEBUG"):
            raise
        print(f"uscald: error: {exc}".replace("\n", " "), file=sys.stderr)
        return daemon.client_exit(exc)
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
