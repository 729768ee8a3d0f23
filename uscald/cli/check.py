"""`uscald check`: a zero check on the running daemon (POST /api/v1/checks), followed to
its verdict. Exit 0 unchanged, 16 moved, 17 inconclusive, 10 the check failed (the
devices), 11 cancelled or interrupted, 12 refused in this state (a run active, no
calibration yet)."""

from __future__ import annotations

import argparse
import sys
import time
from typing import TYPE_CHECKING

from uscald.cli.common import EXIT_RUN_CANCELLED, EXIT_RUN_FAILED, Parser, ctrl_c_raises
from uscald.cli.daemon import CANCEL_WAIT_S, LOOK_S, cancel_confirmed
from uscald.identification.observations import JOINT_NAMES

if TYPE_CHECKING:
    from uscald.service.client import DaemonClient
    from uscald.service.models import CheckOut

EXIT_MOVED = 16
EXIT_INCONCLUSIVE = 17

CHECK_HELP = "check the arm's zero against the last calibration (no write)"
CHECK_DESCRIPTION = (
    "Run a zero check on the daemon: 6-9 poses measured with the calibration's search, "
    "tested against the last calibration (docs/check.md). Nothing is written to the "
    "controller. Ctrl-C cancels the check (the arm stops). Exit 0 unchanged, 16 moved, "
    "17 inconclusive, 10 the check failed, 11 cancelled, 12 refused (a run is active, or "
    "no calibration succeeded yet).")


def check_arguments(p: Parser) -> None:
    p.add_argument("--poses", type=int, choices=range(6, 10), default=None, metavar="N",
                   help="poses, the three taught ones included (6..9; default: the "
                   "daemon's [check] poses)")
    p.add_argument("--why", default=None, help="reason, kept in the audit log")
    p.add_argument("--no-follow", action="store_true",
                   help="print the check's id and return at once")


def _follow_check(client: DaemonClient, check_id: str,
                  cancel_wait_s: float = CANCEL_WAIT_S) -> CheckOut:
    """The check's messages to its end, on standard error; Ctrl-C cancels it (the arm
    stops) and waits for the daemon to say it has ended."""
    last = ""
    try:
        with ctrl_c_raises():
            while (c := client.check(check_id)).state in ("queued", "running"):
                if c.message and c.message != last:
                    last = c.message
                    print(f"uscald: {c.message}", file=sys.stderr)
                time.sleep(1.0)
    except KeyboardInterrupt:
        print(f"uscald: interrupted: cancelling check {check_id} (the arm stops)",
              file=sys.stderr)
        ended = cancel_confirmed(
            f"check {check_id}", lambda: client.cancel_check(check_id, timeout_s=cancel_wait_s),
            lambda: client.check(check_id, timeout_s=LOOK_S),
            lambda c: f"it is {c.state}" if c.state in ("queued", "running") else None,
            cancel_wait_s)
        c = ended if ended is not None else client.check(check_id)
    return c


def check(args: argparse.Namespace) -> int:
    from uscald.cli.daemon import _client
    from uscald.service.models import CheckRequest

    with _client(args) as client:
        acc = client.start_check(CheckRequest(poses=args.poses, why=args.why))
        if args.no_follow:
            print(acc.model_dump_json() if args.json else
                  f"check {acc.id}: {acc.state}; see GET {acc.location}")
            return 0
        print(f"uscald: zero check {acc.id} accepted", file=sys.stderr)
        c = _follow_check(client, acc.id)
    if args.json:
        print(c.model_dump_json())
    else:
        res = c.result or {}
        print(f"zero check {c.id}: {c.verdict or c.state} (against calibration "
              f"{c.reference_run}); {res.get('reason') or c.failure or ''}")
        if res.get("moved_joints") or c.verdict == "inconclusive":
            print(f"{'joint':>5} {'change deg':>11} {'sigma deg':>10}")
            for j in JOINT_NAMES:
                print(f"{j:>5} {res['changes_deg'][j]:+11.5f} {res['sigma_deg'][j]:10.5f}")
        if res:
            print(f"robot time {res['robot_time_s']:.1f} s, {res['poses']} poses "
                  f"({res['missed_poses']} without an echo); recommendation: "
                  f"{res.get('recommendation', '-')}")
            if "calibration_started" in res:
                print(f"calibration started: run {res['calibration_started']}")
    if c.state == "succeeded":
        return {"unchanged": 0, "moved": EXIT_MOVED}.get(c.verdict or "", EXIT_INCONCLUSIVE)
    return EXIT_RUN_FAILED if c.state == "failed" else EXIT_RUN_CANCELLED

