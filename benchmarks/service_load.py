"""The daemon under status polling during a calibration (issue 9's requirement: 200
status requests/s for 60 s during a calibration, p99 latency < 20 ms, the event loop
never blocked > 20 ms; issue 17's: idle RSS < 120 MB).

`uscald serve --config config/emulated.toml` (the emulated cell started by the daemon,
in a child process of its own; `--external`: in a `uscald sim` process) is started as
a subprocess with its loop-lag monitor on (USCALD_LOOP_LAG_MONITOR=1). Its idle RSS
is read from /proc/PID/status once it answers, before any run. Then a thread
keeps a calibration running (one after the other, each followed over its events) while
a separate process sends the status requests on an open-loop schedule: request i is due
at t0 + i/rate whatever the earlier ones are doing, and its latency is counted from
that due time, so a stall of the daemon shows in the figures instead of quietly delaying
the requests after it (coordinated omission). The requests alternate between
GET /api/v1/health and GET /api/v1/calibrations?limit=1 (the token's, through the
history). Printed: p50/p99/max latency, the achieved rate, how much of the load fell
during a run, the event loop's stalls in the load's window (the daemon's own
measurement: a 10 ms sleep's overshoot, split into computing on the loop, waiting for
a CPU, and off the CPU), the same probe's figures in a bare asyncio process beside the
load (the machine's share), the CPU used (the daemon, its worker process, the emulated
cell), and the RSS (the daemon's idle and after the load; its children's, each by its
process name: the emulated cell, the procedure's worker, the report's renderer).

Usage: python benchmarks/service_load.py [--seconds 60] [--rate 200] [--external]
       [--idle] [--asyncio-debug]
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import multiprocessing as mp
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
API = "/api/v1"
TOKEN = "bench-token-7c31-e905-b2d4"  # as strong as serve asks
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


# The daemon's children by their process names (uscald.service.children.name_process).
KINDS = {"uscald-cell": "the emulated cell", "uscald-compute": "the procedure's worker",
         "uscald-render": "the report's renderer"}


def kind_of(pid: int) -> str:
    comm = Path(f"/proc/{pid}/comm").read_text().strip()
    if comm in KINDS:
        return KINDS[comm]
    cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
    return "the resource tracker" if b"resource_tracker" in cmd else "another child"


def children_rss_mb(pid: int) -> dict[str, float]:
    """The RSS of the daemon's child processes, by what they are."""
    out: dict[str, float] = {}
    for child in children_of(pid):
        try:
            name = kind_of(child)
            out[name] = out.get(name, 0.0) + rss_mb(child)
        except (OSError, RuntimeError):
            continue
    return out


def children_of(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(stat.parent.name))
        except (OSError, ValueError, IndexError):
            continue
    return out


def steal_s() -> float:
    """The machine's steal time so far (a VM's CPUs taken by its host), all CPUs."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def cpu_s(pid: int) -> float:
    """The process's user + system CPU time so far (all its threads)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ---------------------------------------------------------------- the load process
class _Connections:
    """Keep-alive HTTP/1.1 GETs over asyncio streams: the load generator has to cost far
    less than the server it measures (httpx's async client spends ~3 ms of CPU a request
    here, as much as the daemon: at 200/s it, not the daemon, would be the bottleneck)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
        self.auth = AUTH["Authorization"]

    async def get(self, path: str) -> int:
        request = (f"GET {path} HTTP/1.1\r\nHost: {self.host}\r\n"
                   f"Authorization: {self.auth}\r\n\r\n").encode()
        while self.idle:
            # a kept-alive connection the server closed meanwhile (uvicorn's keep-alive
            # timeout) fails before any answer: try the next, as HTTP clients do
            reader, writer = self.idle.pop()
            writer.write(request)
            try:
                head = await reader.readuntil(b"\r\n\r\n")
                break
            except (asyncio.IncompleteReadError, ConnectionError):
                writer.close()
        else:
            reader, writer = await asyncio.open_connection(self.host, self.port)
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length = 0
        for line in head.split(b"\r\n"):
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
        await reader.readexactly(length)
        self.idle.append((reader, writer))
        return status

    def close(self) -> None:
        for _, w in self.idle:
            w.close()


async def _load(host: str, port: int, rate: float, seconds: float) -> list[Any]:
    n = int(rate * seconds)
    out: list[Any] = []
    conns = _Connections(host, port)
    # warm a few connections, off the clock
    for _ in range(4):
        await conns.get(f"{API}/health")

    async def one(i: int, due: float) -> None:
        path = f"{API}/health" if i % 2 == 0 else f"{API}/calibrations?limit=1"
        status: int | str
        try:
            status = await asyncio.wait_for(conns.get(path), 10.0)
        except (OSError, asyncio.IncompleteReadError, TimeoutError, ValueError) as exc:
            status = type(exc).__name__
        out.append((due - start + t0_wall, time.perf_counter() - due, status))

    # wall time for the run windows; monotonic (one clock for every process here) for
    # the daemon's per-second stall figures, which are keyed by int(time.monotonic())
    start, t0_wall, t0_mono = time.perf_counter(), time.time(), time.monotonic()
    tasks = []
    for i in range(n):
        due = start + i / rate
        delay = due - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(i, due)))
    await asyncio.gather(*tasks)
    out.append(("elapsed", time.perf_counter() - start))
    out.append(("start_monotonic", t0_mono))
    conns.close()
    return out


def control_process(seconds: float, q: Any) -> None:
    """The same 10 ms loop-lag probe in a bare asyncio process beside the load: what the
    machine itself (2 cores, shared) adds to any process's stalls."""
    import logging

    from uscald.service.daemon import LoopLagMonitor

    logging.getLogger("uscald.service.daemon").setLevel(logging.ERROR)  # the figure only

    async def run() -> tuple[float, float, float, float, int, list[float]]:
        m = LoopLagMonitor(keep_s=int(seconds) + 10)
        task = asyncio.create_task(m.run())
        await asyncio.sleep(seconds)
        task.cancel()
        snap = m.snapshot()
        return (snap.max_ms, snap.max_on_cpu_ms, snap.max_cpu_wait_ms, snap.max_gil_wait_ms,
                snap.over_20ms, snap.recent_max_ms)

    q.put(asyncio.run(run()))


def load_process(port: int, rate: float, seconds: float, q: Any) -> None:
    q.put(asyncio.run(_load("127.0.0.1", port, rate, seconds)))


# ---------------------------------------------------------------- the runs
class Calibrations(threading.Thread):
    """Keeps a calibration running until told to stop; records each run's window."""

    def __init__(self, base: str) -> None:
        super().__init__(daemon=True)
        self.base = base
        self.stop = threading.Event()
        self.running = threading.Event()
        self.windows: list[tuple[float, float, str]] = []  # (start, end, state), wall
        self.error: str | None = None

    def run(self) -> None:
        c = httpx.Client(base_url=self.base + API, headers=AUTH, timeout=60.0)
        try:
            while not self.stop.is_set():
                r = c.post("/calibrations", json={"dry_run": True})
                r.raise_for_status()
                run_id = r.json()["id"]
                t_start = time.time()
                with c.stream("GET", f"/calibrations/{run_id}/events",
                              timeout=httpx.Timeout(60.0, read=120.0)) as ev:
                    for line in ev.iter_lines():
                        if line.startswith("event: progress"):
                            self.running.set()
                        if self.stop.is_set():
                            c.post(f"/calibrations/{run_id}/cancel", json={})
                            break
                state = c.get(f"/calibrations/{run_id}").json()["state"]
                self.windows.append((t_start, time.time(), state))
        except httpx.HTTPError as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            self.running.set()
        finally:
            c.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the load")
    ap.add_argument("--rate", type=float, default=200.0, help="status requests per second")
    ap.add_argument("--idle", action="store_true",
                    help="no calibration during the load (the baseline)")
    ap.add_argument("--asyncio-debug", action="store_true",
                    help="the daemon in asyncio's debug mode, which names every single "
                    "callback that held its loop over 20 ms (slower: its figures are an "
                    "upper bound)")
    ap.add_argument("--external", action="store_true",
                    help="the emulated cell in a `uscald sim` process of its own (as a real "
                    "cell is outside the daemon) instead of inside the daemon")
    args = ap.parse_args()

    port = free_port()
    base = f"http://127.0.0.1:{port}"
    state = tempfile.mkdtemp(prefix="uscald-bench-")
    log_path = Path(state) / "serve.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("USCALD_")
           and k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    env.update(USCALD_SERVER__PORT=str(port), STATE_DIRECTORY=state,
               USCALD_API_TOKEN=TOKEN, USCALD_LOOP_LAG_MONITOR="1")
    if args.asyncio_debug:
        env["PYTHONASYNCIODEBUG"] = "1"  # the daemon only, not the load or the control
    config = ROOT / "config" / "emulated.toml"
    sim = None
    if args.external:
        sim = subprocess.Popen([sys.executable, "-m", "uscald", "sim", "--seed", "0",
                                "--can-port", str(43113 + 500 + os.getpid() % 1000)],
                               stdout=subprocess.PIPE, text=True, cwd=ROOT)
        assert sim.stdout is not None
        ends = json.loads(sim.stdout.readline())
        c, pu, g = ends["controller"], ends["pulser"], ends["digitizer"]
        config = Path(state) / "external.toml"
        config.write_text(
            f'[cell]\nconfig = "demo_cell"\n[devices]\nmode = "external"\n'
            f'[devices.controller]\nhost = "{c["host"]}"\nmotion_port = {c["motion_port"]}\n'
            f'state_port = {c["state_port"]}\n[devices.pulser]\nurl = "{pu["url"]}"\n'
            f'[devices.digitizer]\ninterface = "{g["interface"]}"\n'
            f'channel = "{g["channel"]}"\nport = {g["port"]}\n')
    with log_path.open("wb") as log:
        daemon = subprocess.Popen([sys.executable, "-m", "uscald", "serve", "--config",
                                   str(config)],
                                  env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60.0
        while True:
            if daemon.poll() is not None or time.monotonic() > deadline:
                sys.exit(f"the daemon did not come up: {log_path.read_text()}")
            try:
                if httpx.get(base + API + "/health", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        time.sleep(2.0)  # settled: the first link check done
        idle_rss = rss_mb(daemon.pid)
        idle_children = children_rss_mb(daemon.pid)

        runs = Calibrations(base)
        if not args.idle:
            runs.start()
            runs.running.wait(120.0)
        if runs.error:
            sys.exit(f"calibration: {runs.error}")
        q: Any = mp.get_context("spawn").Queue()
        loader = mp.get_context("spawn").Process(target=load_process,
                                                 args=(port, args.rate, args.seconds, q))
        cq: Any = mp.get_context("spawn").Queue()
        control = mp.get_context("spawn").Process(target=control_process,
                                                  args=(args.seconds, cq))
        control.start()
        # the emulated cell's process(es) and the daemon's worker (started at the first
        # run's first fit: maybe only after this, then all its CPU counts)
        kids = {p: kind_of(p) for p in children_of(daemon.pid)}
        cell_pids = [p for p, k in kids.items() if k == KINDS["uscald-cell"]]
        cpu0 = {p: cpu_s(p) for p in [daemon.pid, *kids, *([sim.pid] if sim else [])]}
        t_cpu0, steal0 = time.monotonic(), steal_s()
        loader.start()
        results = q.get(timeout=args.seconds + 120.0)
        # at once: the daemon's per-second figures reach back 120 s
        lag = httpx.get(base + API + "/health").json()["loop_lag"]
        t_lag_mono = time.monotonic()
        worker_pids = [p for p in children_of(daemon.pid)
                       if kind_of(p) == KINDS["uscald-compute"]]
        cpu_used = {pid: cpu_s(pid) - cpu0.get(pid, 0.0)
                    for pid in {*cpu0, *worker_pids}}
        stolen_s = steal_s() - steal0
        loader.join()
        (control_max_ms, control_cpu_ms, control_wait_ms, control_gil_ms, control_over,
         control_seconds) = cq.get(timeout=60.0)
        control.join()
        busy_rss = rss_mb(daemon.pid)
        busy_children = children_rss_mb(daemon.pid)
        runs.stop.set()
        if not args.idle:
            runs.join(120.0)
    finally:
        for proc, sig in ((daemon, signal.SIGTERM), (sim, signal.SIGINT)):
            if proc is not None and proc.poll() is None:
                proc.send_signal(sig)
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    proc.kill()

    elapsed = next(r[1] for r in results if r[0] == "elapsed")
    start_mono = next(r[1] for r in results if r[0] == "start_monotonic")
    rows = [r for r in results if r[0] not in ("elapsed", "start_monotonic")]
    lat_ms = np.array([r[1] for r in rows]) * 1e3
    ok = [r for r in rows if r[2] == 200]
    errors = collections.Counter(str(r[2]) for r in rows if r[2] != 200)
    during = sum(1 for r in rows if any(a <= r[0] <= b for a, b, _ in runs.windows))
    # the completed seconds of the daemon's monitor from the load's first one on
    window_s = int(t_lag_mono) - int(start_mono)
    recent = lag["recent_max_ms"][-window_s:]
    recent_cpu = lag["recent_on_cpu_max_ms"][-window_s:]
    recent_wait = lag["recent_cpu_wait_max_ms"][-window_s:]
    recent_gil = lag["recent_gil_wait_max_ms"][-window_s:]
    p50, p99 = np.percentile(lat_ms, [50, 99])
    states = [s for _, _, s in runs.windows]
    where = ("a `uscald sim` process" if args.external
             else "a child process of the daemon (embedded)")
    during_what = "no calibration (--idle)" if args.idle else "calibrations back to back"
    print(f"emulated cell in {where}; {during_what}")
    print(f"load: {len(rows)} status requests in {elapsed:.1f} s, open loop at "
          f"{args.rate:g}/s (scheduled); achieved {len(ok) / elapsed:.1f}/s, "
          f"{sum(errors.values())} errors {dict(errors) or ''}")
    print(f"calibrations during the load: {len(states)} ({', '.join(states)}); "
          f"{100 * during / max(len(rows), 1):.0f} % of the requests fell during a run")
    print(f"latency from the scheduled time: p50 {p50:.2f} ms, p99 {p99:.2f} ms, max "
          f"{lat_ms.max():.1f} ms (requirement: p99 < 20 ms) -> "
          f"{'PASS' if p99 < 20.0 else 'FAIL'}")
    worst, worst_cpu = max(recent, default=float("nan")), max(recent_cpu, default=float("nan"))
    print(f"event loop, in the load's {len(recent)} s (the daemon's monitor, a 10 ms sleep's "
          f"overshoot):")
    print(f"  longest stall, all causes: {worst:.1f} ms; seconds with one over 20 ms: "
          f"{sum(1 for v in recent if v > 20.0)} of {len(recent)}; each second's longest: "
          f"median {np.median(recent):.1f} ms, p90 {np.percentile(recent, 90):.1f} ms")
    print(f"  longest part of a stall computing on the loop's thread (our own blocking): "
          f"{worst_cpu:.1f} ms, seconds over 20 ms: "
          f"{sum(1 for v in recent_cpu if v > 20.0)} of {len(recent_cpu)}; waiting for a CPU "
          f"(the machine's cores taken): {max(recent_wait, default=float('nan')):.1f} ms; off "
          f"the CPU (the GIL held by another thread, or the host's steal): "
          f"{max(recent_gil, default=float('nan')):.1f} ms")
    print(f"  control, a bare asyncio process with the same probe beside the load: longest "
          f"stall {control_max_ms:.1f} ms (parts: {control_cpu_ms:.1f} computing, "
          f"{control_wait_ms:.1f} waiting for a CPU, {control_gil_ms:.1f} off the CPU), "
          f"{control_over} over 20 ms; each second's longest: median "
          f"{np.median(control_seconds):.1f} ms, p90 {np.percentile(control_seconds, 90):.1f} "
          f"ms (the machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f})")
    print(f"  requirement 'the event loop never blocked > 20 ms', judged on the longest "
          f"stall (all causes): {'PASS' if worst <= 20.0 else 'FAIL'}; on the part "
          f"computing on the loop: {'PASS' if worst_cpu <= 20.0 else 'FAIL'}")
    print(f"  since the daemon's start (start-up included): {lag['over_20ms']} stalls over "
          f"20 ms, longest {lag['max_ms']:.1f} ms ({lag['max_on_cpu_ms']:.1f} ms computing)")
    span_s = t_lag_mono - t_cpu0
    emu_cpu = sum(cpu_used[p] for p in cell_pids) + (0.0 if sim is None else cpu_used[sim.pid])
    work_cpu = sum(cpu_used[p] for p in worker_pids)
    print(f"CPU over the load ({span_s:.0f} s): the daemon {cpu_used[daemon.pid]:.1f} s "
          f"({100 * cpu_used[daemon.pid] / span_s:.0f} % of one core), its worker process "
          f"{work_cpu:.1f} s ({100 * work_cpu / span_s:.0f} %), the emulated cell's "
          f"process(es) {emu_cpu:.1f} s ({100 * emu_cpu / span_s:.0f} %); the machine's "
          f"steal time (its CPUs taken by the VM's host) {stolen_s:.2f} s")
    print(f"daemon RSS: idle {idle_rss:.1f} MB (requirement < 120 MB) -> "
          f"{'PASS' if idle_rss < 120.0 else 'FAIL'}; after the load {busy_rss:.1f} MB")
    print("  its children (each its own RSS): idle "
          + (", ".join(f"{k} {v:.1f} MB" for k, v in sorted(idle_children.items())) or "none")
          + "; after the load "
          + (", ".join(f"{k} {v:.1f} MB" for k, v in sorted(busy_children.items()))
             or "none"))
    if args.asyncio_debug:
        text = log_path.read_text()
        served = text[text.find("listening on"):]
        slow = [(float(m.group(2)) * 1e3, m.group(1)) for m in re.finditer(
            r"Executing (.*?) took (\d+\.\d+) seconds", served)]
        longest = max(slow, default=(0.0, ""))
        print(f"asyncio debug: single callbacks that held the loop over 20 ms after "
              f"listening: {len(slow)}, longest {longest[0]:.1f} ms {longest[1][:160]}")
    print(f"daemon log: {log_path}")
    stalls = [ln for ln in log_path.read_text().splitlines() if "event loop blocked" in ln]
    if stalls:
        print(f"last stalls logged by the daemon ({len(stalls)} in all):")
        for ln in stalls[-5:]:
            print("  " + ln)


if __name__ == "__main__":
    main()
