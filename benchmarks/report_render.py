"""The run's report: what rendering it costs, and what that does to the daemon's other
requests.

`uscald serve` on the embedded emulated cell (a subprocess, loopback only), one whole
calibration (the cell's full plan, 45 fine poses), then:

- the report fetched `--reports` times: the median and the spread of the response time
  and the page's size;
- meanwhile a client thread asks `/api/v1/health` every 20 ms: the latency of those
  requests while reports render (median, p99, max) against the same figures with no
  render going on. The render runs in a worker thread (asyncio.to_thread), so the loop
  only shares the interpreter's lock with it.

Usage: python benchmarks/report_render.py [--reports N] [--fine-poses N]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from service_daemon import API, AUTH, Daemon, events, free_port, write_config


def latencies(base: str, stop: threading.Event, out: list[float]) -> None:
    with httpx.Client(timeout=10.0) as h:
        while not stop.is_set():
            t = time.perf_counter()
            h.get(base + API + "/health")
            out.append(time.perf_counter() - t)
            time.sleep(0.02)


def summary(xs: list[float]) -> str:
    xs = sorted(xs)
    p99 = xs[min(len(xs) - 1, int(0.99 * len(xs)))]
    return (f"n={len(xs)} median {1e3 * statistics.median(xs):.1f} ms, p99 "
            f"{1e3 * p99:.1f} ms, max {1e3 * xs[-1]:.1f} ms")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reports", type=int, default=5)
    ap.add_argument("--fine-poses", type=int, default=None, help="default: the cell's plan")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        cfg = write_config(Path(tmp) / "b.toml", Path(tmp) / "state", port,
                           fine_poses=a.fine_poses)
        d = Daemon(cfg, port)
        try:
            d.wait_ready()
            c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=300.0)
            run_id = c.post("/calibrations", json={}).json()["id"]
            end = events(d.base, run_id, timeout=600.0)[-1][1]
            print(f"run {run_id}: {end['state']}, {end['observations']} observations")
            c.get(f"/calibrations/{run_id}/report")  # matplotlib's import and font cache

            idle: list[float] = []
            stop = threading.Event()
            th = threading.Thread(target=latencies, args=(d.base, stop, idle))
            th.start()
            time.sleep(3.0)
            stop.set()
            th.join()

            busy: list[float] = []
            stop = threading.Event()
            th = threading.Thread(target=latencies, args=(d.base, stop, busy))
            th.start()
            took, size = [], 0
            for _ in range(a.reports):
                t = time.perf_counter()
                r = c.get(f"/calibrations/{run_id}/report")
                took.append(time.perf_counter() - t)
                size = len(r.content)
            stop.set()
            th.join()
        finally:
            d.stop()
    print(f"report: {a.reports} renders, median {statistics.median(took):.2f} s "
          f"(min {min(took):.2f}, max {max(took):.2f}), {size / 1024:.0f} KiB")
    print(f"/health, no render:       {summary(idle)}")
    print(f"/health, during renders:  {summary(busy)}")


if __name__ == "__main__":
    main()
