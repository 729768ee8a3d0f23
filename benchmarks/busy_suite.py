"""The tests beside a busy machine: given tests (or the whole suite) run N times in a row
under `pytest -n auto`, with a busy loop per core running beside them the whole time.
Prints each run's outcome and time, and the tally. A suite that fails only when the
machine is slow fails here (issue 21: the formerly racing tests pass 20 times, the
suite 3 times).

Usage (from the repository's root; nice it, it loads every core):
    nice -n 10 python benchmarks/busy_suite.py -n 20 tests/test_calibration.py::test_x ...
    nice -n 10 python benchmarks/busy_suite.py -n 3 --suite
Options: --workers (pytest-xdist's -n, default auto), --no-busy (the same runs on an idle
machine, for comparison); any other option (-k EXPR, ...) goes to pytest. Exit status 1
if any run failed.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def spin() -> None:
    while True:
        pass


def summary(out: str) -> str:
    """pytest's last line: '3 passed, 1 failed in 12.3s' -> '3 passed, 1 failed'."""
    lines = [ln for ln in out.strip().splitlines() if re.search(r"\d+ (passed|failed|error)", ln)]
    return re.sub(r"\s+in [\d.]+s.*$", "", lines[-1].strip("= ")) if lines else "no summary"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tests", nargs="*", help="test files or node ids")
    ap.add_argument("-n", "--times", type=int, default=20)
    ap.add_argument("--suite", action="store_true", help="the whole suite (testpaths)")
    ap.add_argument("--workers", default="auto")
    ap.add_argument("--no-busy", action="store_true")
    args, extra = ap.parse_known_args()  # the rest (-k EXPR, ...) goes to pytest
    if not args.tests and not args.suite:
        ap.error("name the tests, or --suite")
    # Started in the background by a shell without job control, this process (and so its
    # children) would ignore SIGINT, and the tests that send a CLI Ctrl-C would fail: a
    # handler here is reset to the default at each child's exec, an ignored signal is not.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    cores = os.cpu_count() or 1
    busy = [] if args.no_busy else [mp.Process(target=spin, daemon=True) for _ in range(cores)]
    for p in busy:
        p.start()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "pytest", "-n", args.workers, "-p", "no:cacheprovider", "-q",
           *([] if args.suite else args.tests), *extra]
    print(f"{'whole suite' if args.suite else ' '.join(args.tests + extra)}: {args.times} runs of "
          f"pytest -n {args.workers}, {len(busy)} busy loop(s) on {cores} core(s)", flush=True)
    times, failed = [], []
    try:
        for i in range(args.times):
            t0 = time.perf_counter()
            r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
            dt = time.perf_counter() - t0
            times.append(dt)
            line = summary(r.stdout)
            print(f"  run {i + 1:2d}: exit {r.returncode}  {line}  ({dt:.0f} s)", flush=True)
            if r.returncode != 0:
                failed.append(i + 1)
                log = Path(tempfile.gettempdir()) / f"busy_suite_run{i + 1}.log"
                log.write_text(r.stdout + r.stderr)
                print(f"          pytest's output: {log}")
                fails = [ln for ln in r.stdout.splitlines() if ln.startswith(("FAILED", "ERROR"))]
                for ln in fails[:10]:
                    print(f"          {ln}")
    finally:
        for p in busy:
            p.terminate()
            p.join()
    print(f"{args.times - len(failed)} of {args.times} runs green"
          + (f" (failed: runs {failed})" if failed else "")
          + f"; time per run median {statistics.median(times):.0f} s, max {max(times):.0f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
