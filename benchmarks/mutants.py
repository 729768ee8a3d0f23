"""Mutation testing of the modules whose mistakes move an arm or its zero, outside CI.

mutmut (the dev extras) is run in a scratch copy of the repository: uscald/, config/,
drivers/ and the tests (this checkout's, or those of a git ref with --tests-from, to
score the same modules against older tests), with a [tool.mutmut] of the run's own:
the modules to mutate and the tests to run. mutmut then runs, for each mutant, the
tests that reach the mutated function. Prints the counts by outcome and the score
(killed / all mutants tried), and lists the survivors; docs/testing.md says which
survivors are accepted and why.

The project's [tool.mutmut] (pyproject.toml) is the whole set, for `mutmut run` by hand
(hours on a shared 2-core machine). Here, one named scope (SCOPES, --scope; default
wire: the simple_message decoder, its tests and the controller's), a few minutes each;
docs/testing.md has each scope's scores and the commands.

Usage (nice it: it loads a core):
    nice -n 15 python benchmarks/mutants.py [--scope S] [--tests-from REF]
        [--max-children 1] [--budget-s B] [--show] [--module M ...] [--test T ...]
        [--only PATTERN ...]
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Scope:
    """A module, the functions of it to mutate (mutmut's names: `x_f` for a function,
    `xǁClassǁmethod` for a method) and the tests that reach them."""

    module: str
    functions: tuple[str, ...]
    tests: tuple[str, ...]
    deselect: tuple[str, ...] = ()  # slow tests of the files that reach none of them

    def patterns(self) -> list[str]:
        dotted = self.module.removesuffix(".py").replace("/", ".")
        return [f"{dotted}.{f}__mutmut_*" for f in self.functions]


_CTL = "xǁStaubliControllerǁ"
SCOPES = {
    # the decoder of the controller's wire: what accepts or refuses a received frame
    "wire": Scope("uscald/protocols/simple_message.py",
                  ("x_unseal", "x_frame_crc", "x__open", "x__known", "xǁReplyǁparse",
                   "xǁRequestǁparse", "xǁUscaldStateǁparse"),
                  ("tests/test_simple_message.py", "tests/test_controller.py")),
    # the correction's write, read-back, rollback and persist, and its limit
    "correction": Scope("uscald/devices/controller.py",
                        tuple(_CTL + f for f in (
                            "write_correction", "rollback_correction", "persist_correction",
                            "read_correction", "_read_back", "_check_correction",
                            "_correction")),
                        ("tests/test_controller.py", "tests/test_controller_faults.py",
                         "tests/test_joint_convention.py")),
    # a move's checks before anything is sent (ranges, speed cap, tool), and the stops of
    # a move whose state stream or motion link falls silent
    "motion": Scope("uscald/devices/controller.py",
                    tuple(_CTL + f for f in (
                        "check_motion", "_check_speed", "move_joints", "rotate_tool",
                        "set_tool", "_motion")),
                    ("tests/test_controller.py", "tests/test_controller_faults.py",
                     "tests/test_joint_convention.py")),
    # the digitizer's requests: a gate configuration verified, a burst's count checked
    "digitizer": Scope("uscald/devices/digitizer.py",
                       ("xǁDigitizerǁconfigure_gate", "xǁDigitizerǁ_gate_request",
                        "xǁDigitizerǁacquire", "xǁDigitizerǁ_control"),
                       # and the one seed of a stopped burst whose end is asked for
                       # again: the GateConfig request's own timeout (3 s a run)
                       ("tests/test_digitizer.py",
                        "tests/test_digitizer_faults.py::test_a_stopped_burst_whose_end_is_"
                        "not_answered_is_ended_by_the_next_call[200]")),
    # the pulser's settings: known, written, verified by query; its replies checked
    "pulser": Scope("uscald/devices/pulser.py",
                    ("xǁPulserReceiverǁset", "xǁPulserReceiverǁquery",
                     "xǁPulserReceiverǁ_known", "xǁPulserReceiverǁtransact",
                     "xǁPulserReceiverǁ_transact_blocking", "x__identity"),
                    ("tests/test_pulser.py",)),
    # the one retry policy: what is sent again, how often, how long it waits
    "retry": Scope("uscald/devices/retry.py",
                   ("xǁRetryPolicyǁ__post_init__", "xǁLinkLatencyǁtimeout_s", "x_retried",
                    "x_link_lost"),
                   ("tests/test_resilience_retry.py", "tests/test_digitizer.py"),
                   ("tests/test_resilience_retry.py::test_a_gate_ack_1_s_late",
                    "tests/test_resilience_retry.py::test_a_burst_gone_quiet")),
    # the gross-error tests: the chi-square limits, the screening's leave-one-out loop,
    # the refusal of an offset the observations leave unknown
    "exact": Scope("uscald/identification/exact.py",
                   ("x__tests", "x__screen", "x__refit_passes", "x__refuse_unknown_offsets"),
                   ("tests/test_gross_errors.py",),
                   ("tests/test_gross_errors.py::test_near_coaxial_holder_is_refused",)),
    # the API's bearer-token check
    "auth": Scope("uscald/service/app.py", ("x__authorized",),
                  ("tests/test_service_unit.py",)),
    # the run's checks before a correction is written, the write, and the correction put
    # back after a failure
    "calibration": Scope("uscald/calibration.py",
                         ("xǁ_Runǁvalidate", "xǁ_Runǁapply", "x__persist", "x__restore",
                          "x__restore_unverified"),
                         # each run a minute of CPU here: the runs that fail a check,
                         # are cancelled after the write, or fail it, and the steps alone
                         tuple(f"tests/test_calibration.py::{t}" for t in (
                             "test_a_failed_check_writes_no_offset[0]",
                             "test_cancel_after_the_write_puts_the_old_correction_back",
                             "test_a_correction_not_stored_as_written_fails_the_run",
                             "test_an_echo_lost_at_verification_puts_the_old_correction_back"
                             "[-33]",
                             "test_validate_reports_each_check_on_the_correction_as_it_will_"
                             "be_written",
                             "test_validate_passes_a_figure_at_its_limit_and_refuses_it_just"
                             "_above",
                             "test_a_joint_the_tolerances_hide_is_checked_on_both_parts_and_"
                             "named_once",
                             "test_apply_writes_the_held_correction_plus_the_offsets",
                             "test_persist_saves_or_puts_back_the_version_found",
                             "test_a_failed_run_puts_back_what_it_found_only_once_it_may_have_"
                             "written",
                             "test_restore_undoes_only_what_differs_and_says_when_it_cannot"))),
}


def _present(tests: list[str], root: Path) -> tuple[list[str], list[str]]:
    """The tests of `tests` found under `root` (a file, or a test function in it), and
    the others: an older ref may lack a file or a test."""
    kept: list[str] = []
    absent: list[str] = []
    for t in tests:
        path, _, name = t.partition("::")
        f = root / path
        base = name.split("[")[0]
        ok = f.is_file() and (not base or re.search(rf"def {re.escape(base)}\b",
                                                    f.read_text()) is not None)
        (kept if ok else absent).append(t)
    return kept, absent


def scratch(tests_from: str | None, modules: list[str], tests: list[str],
            deselect: list[str]) -> tuple[Path, list[str], list[str]]:
    tmp = Path(tempfile.mkdtemp(prefix="uscald-mutants-"))
    for d in ("uscald", "config", "drivers"):
        shutil.copytree(ROOT / d, tmp / d, ignore=shutil.ignore_patterns("__pycache__"))
    if tests_from is None:
        shutil.copytree(ROOT / "tests", tmp / "tests",
                        ignore=shutil.ignore_patterns("__pycache__"))
    else:  # the tests as they were at that ref
        archive = subprocess.run(["git", "archive", tests_from, "tests"], cwd=ROOT,
                                 check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive, check=True)
    tests, absent = _present(tests, tmp)
    text = (ROOT / "pyproject.toml").read_text()
    text = text.split("[tool.mutmut]")[0]
    args = ["-p", "no:cacheprovider", "-n", "0", "-q", "-x",
            *(a for d in deselect for a in ("--deselect", d))]
    # (a JSON list of strings is a TOML array)
    text += ("[tool.mutmut]\nsource_paths = [\"uscald\"]\n"
             f"only_mutate = {json.dumps(modules)}\n"
             'also_copy = ["tests", "config", "drivers"]\n'
             f"pytest_add_cli_args = {json.dumps(args)}\n"
             f"pytest_add_cli_args_test_selection = {json.dumps(tests)}\n")
    (tmp / "pyproject.toml").write_text(text)
    return tmp, tests, absent


def _run_within(cmd: list[str], cwd: Path, budget_s: float | None
                ) -> subprocess.CompletedProcess[str]:
    """`cmd`'s run; cut (its whole process group stopped) after `budget_s`, returncode
    None then."""
    p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    try:
        out, err = p.communicate(timeout=budget_s)
        return subprocess.CompletedProcess(cmd, p.returncode, out, err)
    except BaseException as exc:  # the budget spent, or this script stopped: mutmut too
        os.killpg(p.pid, signal.SIGTERM)
        if not isinstance(exc, subprocess.TimeoutExpired):
            raise
        try:
            out, err = p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            out, err = p.communicate()
        return subprocess.CompletedProcess(cmd, None, out, err)  # type: ignore[arg-type]


_KILLED = ("killed", "timeout")  # a timeout: the tests hung, or ran 30x their time
_UNTRIED = ("not checked", "skipped")


def _natural(name: str) -> tuple[str, int]:
    f, _, n = name.rpartition("__mutmut_")
    return f, int(n) if n.isdigit() else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scope", choices=sorted(SCOPES), default="wire",
                    help="a named set of functions and their tests (default wire)")
    ap.add_argument("--tests-from", help="a git ref: its tests/ instead of this checkout's")
    ap.add_argument("--module", action="append", help="instead of the scope's module")
    ap.add_argument("--test", action="append", help="instead of the scope's tests")
    ap.add_argument("--only", action="append", default=[],
                    help="mutant name patterns, as `mutmut run` takes them, instead of the "
                         "scope's functions")
    ap.add_argument("--deselect", action="append", default=[],
                    help="a test id left out (one the older tests' ref fails on this code)")
    ap.add_argument("--max-children", type=int, help="mutmut's workers (default: the cores)")
    ap.add_argument("--budget-s", type=float,
                    help="stop mutmut after this long; the mutants not tried by then are "
                         "left out of the score (mutmut tries those with the fastest tests "
                         "first: the cut is not a sample)")
    ap.add_argument("--show", action="store_true", help="print each survivor's diff")
    ap.add_argument("--keep", action="store_true", help="keep the scratch copy")
    args = ap.parse_args()
    # stopped (kill PID): mutmut's workers and the scratch copy go with this script
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    scope = SCOPES[args.scope]
    modules = args.module or [scope.module]
    only = args.only or ([] if args.module else scope.patterns())
    mutmut = Path(sys.executable).with_name("mutmut")
    deselect = [*(() if args.test else scope.deselect), *args.deselect]
    tmp, tests, absent = scratch(args.tests_from, modules, args.test or list(scope.tests),
                                 deselect)
    t0 = time.perf_counter()
    try:
        children = [] if args.max_children is None else ["--max-children",
                                                         str(args.max_children)]
        run = _run_within([str(mutmut), "run", *children, *only], tmp, args.budget_s)
        res = subprocess.run([str(mutmut), "results", "--all", "true"], cwd=tmp,
                             capture_output=True, text=True)
        # mutmut stops before the first mutant when no selected test reaches any
        no_tests = "could not find any test case for any mutant" in run.stdout
        cut = run.returncode is None
        if (run.returncode not in (0, None) and not no_tests) or res.returncode != 0:
            print(run.stdout[-3000:], run.stderr[-3000:], res.stderr[-2000:])
            return 1
        outcome = dict(re.findall(r"^\s+(\S+): (.+)$", res.stdout, re.M))
        if only:  # the scope's mutants (mutmut lists the module's)
            outcome = {k: v for k, v in outcome.items()
                       if any(fnmatch.fnmatch(k, p) for p in only)}
        if no_tests:
            outcome = dict.fromkeys(outcome, "no tests")
        diffs = {name: subprocess.run([str(mutmut), "show", name], cwd=tmp,
                                      capture_output=True, text=True).stdout
                 for name, status in outcome.items()
                 if args.show and status not in _KILLED + _UNTRIED}
    finally:
        if args.keep:
            print(f"kept: {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    tally = Counter(outcome.values())
    tried = sum(n for s, n in tally.items() if s not in _UNTRIED)
    killed = sum(tally.get(s, 0) for s in _KILLED)
    print(f"modules: {' '.join(modules)}\ntests ({args.tests_from or 'this checkout'}): "
          f"{' '.join(tests)}")
    if absent or deselect:
        print(f"  not at that ref: {' '.join(absent) or '-'}; deselected: "
              f"{' '.join(deselect) or '-'}")
    print(f"mutants: {len(outcome)}  " + "  ".join(f"{s}: {n}" for s, n in sorted(tally.items())))
    if cut:
        print(f"cut after {args.budget_s:g} s: {tally['not checked']} mutants not tried")
    print(f"score: {killed} killed of {tried} tried = {100 * killed / max(tried, 1):.1f} %  "
          f"(timeouts counted as killed; {time.perf_counter() - t0:.0f} s)")
    by_function: dict[str, Counter[str]] = {}
    for name, status in outcome.items():
        if status not in _UNTRIED:
            f = name.rpartition("__mutmut_")[0]
            by_function.setdefault(f, Counter())[status] += 1
    for f, c in sorted(by_function.items()):
        k = c["killed"] + c["timeout"]
        print(f"  {k:4d} of {sum(c.values()):4d}  {f}")
    for name, status in sorted(outcome.items(), key=lambda kv: _natural(kv[0])):
        if status not in _KILLED + _UNTRIED:
            print(f"  {status:10s} {name}")
            if name in diffs:
                print("".join(f"      {line}\n" for line in diffs[name].splitlines()
                              if line.startswith(("-", "+")) and line[:3] not in ("---", "+++")),
                      end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
