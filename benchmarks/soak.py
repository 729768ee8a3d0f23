"""Calibrations back to back through `uscald serve`, beside a CPU hog and with faults
injected (issue 20): does every run succeed or fail with a persistent cause named (none
lost to a transient), how many requests and poses were taken again, is every
observation stored, how accurate is each run, and do the daemon's RSS, open file
descriptors, threads and asyncio tasks stay flat (the first runs against the last)?

Two configs. Embedded (default): the daemon starts its own emulated cell (a child
process of the daemon, uscald.service.embedded): no fault injector can sit there
without changing the product, so that config gets the hog only (`--faults` is
refused). External (`--external`): this script starts an emulated cell in a child
process of its own, as `uscald sim` does (the same defaults as the embedded cell: the
seed's truth, realistic noise, ideal physics), and with `--faults`:
- the emulated digitizer's udp_multicast bus is wrapped (DroppingBus, below: the
  emulator itself unchanged) so that `--drop` (1 %) of the CAN frames each way are
  lost, the device's to the daemon and the daemon's to the device;
- the controller's motion link runs through a FaultyTcpProxy (tests/fakes) that is cut
  once per run, at an observation drawn from 1..20 (seen on the run's event stream);
- the pulser's link runs through another that garbles one reply per run (one byte
  flipped), the n-th reply of the run, n drawn from 1..6 (the preflight's replies).
The hog (`--hog N`, default twice the cores) is N busy-looping processes.

Runs are dry runs (`dry_run: true`): nothing is applied, every run starts from the same
correction. A line per run: its state and wall time; obs, its observations as the event
stream announced them / the run counted them / the history holds them (GET
.../observations); err_deg, the identified offsets against the emulated cell's truth
(the largest joint's error); h_mm, the verification's predicted largest height error (2
sigma: a dry run measures nothing); sigma_deg, the largest offset sigma; resent, the
requests sent again (/metrics, uscald_device_retries_total); again, the poses measured
again after a transient fault, reconn the run's reconnects, ctl_conn the controller
client's own connects, pul_bad the pulser replies refused (the daemon's log, the run's
lines); cut and garbl, the faults injected; the daemon's RSS, descriptors, threads and
asyncio tasks (uscald_asyncio_tasks) after it. A failure counts as persistent when its
text names a persistent cause (PERSISTENT below); any other, as lost to a transient.
No observation is lost when the stream's, the run's, the history's and the fit's
counts (n_observations, a run that succeeded) agree.

Usage: nice -n 10 python benchmarks/soak.py [--runs 30] [--hog N] [--external]
       [--faults] [--drop 0.01] [--fine-poses 20] [--seed 0]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing as mp
import multiprocessing.connection
import os
import random
import re
import secrets
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can
import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
API = "/api/v1"
TOKEN = secrets.token_urlsafe(32)
AUTH = {"Authorization": f"Bearer {TOKEN}"}
CUT_AT_OBSERVATION = (1, 20)  # the controller's link cut at an observation drawn here
GARBLE_REPLY = (1, 6)  # the pulser's n-th reply of the run garbled, n drawn here
# The failures that name a cause the soak's faults cannot make (any other counts as
# lost to a transient): its faults are all transient, a cut link being back at once, so
# a link "not back within" its budget or lost too often is the product's failure here;
# the controller's state (an e-stop, the drives, its mode, an error), a refusal, no echo
# where one must be, the identification or the verification's prediction over the
# cell's limits (the run's accuracy, not a fault) are not.
PERSISTENT = ("an emergency stop is active", "drives are not powered", "not in remote",
              "the controller reports error", "no motion is possible", "refused",
              "rejected", "no echo", "did not settle on a peak", "the echo was lost",
              "outside the joint range", "does not meet the cell's checks",
              "the predicted height error")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _hog() -> None:
    while True:
        pass


def proc_figures(pid: int) -> dict[str, float]:
    status = Path(f"/proc/{pid}/status").read_text()
    rss = int(re.search(r"VmRSS:\s+(\d+)", status).group(1)) / 1024  # type: ignore[union-attr]
    threads = int(re.search(r"Threads:\s+(\d+)", status).group(1))  # type: ignore[union-attr]
    return {"rss_mb": rss, "fds": len(os.listdir(f"/proc/{pid}/fd")), "threads": threads}


# ------------------------------------------------------------------ the emulated cell


class DroppingBus(can.BusABC):
    """A python-can bus around another that loses `p` of the frames each way: those
    sent (not put on the bus) and those received from others (not handed on; the frames
    with `own_ids`, this side's own that udp_multicast loops back, pass uncounted). Its
    file descriptor is the inner bus's: a Notifier on a loop reads it as the inner bus.
    Each frame lost is a line in `log` (time, way, id, data)."""

    def __init__(self, inner: can.BusABC, p: float, seed: int, own_ids: set[int],
                 log: Any = None) -> None:
        self.inner, self.p, self.own_ids, self.log = inner, p, own_ids, log
        self._send_rng, self._recv_rng = random.Random(seed), random.Random(seed + 1)
        self.sent = self.sent_dropped = self.received = self.received_dropped = 0
        self.channel_info = f"dropping {p:g} of {inner.channel_info}"
        super().__init__(channel=inner.channel_info)

    def _lost(self, way: str, msg: can.Message) -> None:
        if self.log is not None:
            self.log.write(f"{time.time():.3f} {way} 0x{msg.arbitration_id:x} "
                           f"{bytes(msg.data).hex()}\n")
            self.log.flush()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent += 1
        if self._send_rng.random() < self.p:
            self.sent_dropped += 1
            self._lost("to-host", msg)
            return
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.inner.recv(timeout)
        if msg is None or msg.arbitration_id in self.own_ids:
            return msg, False
        self.received += 1
        if self._recv_rng.random() < self.p:
            self.received_dropped += 1
            self._lost("from-host", msg)
            return None, False
        return msg, False

    def fileno(self) -> int:
        return int(self.inner.fileno())

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


def _cell_child(conn: multiprocessing.connection.Connection, seed: int, drop: float,
                drop_log: str) -> None:
    """The external config's emulated cell, in a process of its own: sends its
    endpoints, runs until told to stop (or this script is gone), sends the bus's counts."""
    with open(drop_log, "w") as log:
        asyncio.run(_serve_cell(conn, seed, drop, log))


async def _serve_cell(conn: multiprocessing.connection.Connection, seed: int,
                      drop: float, log: Any) -> None:
    from uscald.config import load_cell, load_robot
    from uscald.protocols.digitizer_can import frame_id, isotp_ids
    from uscald.sim import free_udp_port
    from uscald.sim.cell import EmulatedCell
    from uscald.sim.digitizer import DigitizerEmulator

    cell = load_cell("demo_cell")
    emu = EmulatedCell(load_robot(cell.robot), cell, seed, can_interface="udp_multicast",
                       can_port=free_udp_port())
    ends = await emu.start(digitizer=False)
    # the digitizer as EmulatedCell.start builds it, on the wrapped bus
    inner = can.Bus(interface="udp_multicast", channel=emu.can_channel, port=emu.can_port)
    own = {frame_id("GateResult", emu.can_node), frame_id("GateConfigAck", emu.can_node),
           isotp_ids(emu.can_node)[1]}
    bus = DroppingBus(inner, drop, seed, own, log)
    emu.bus = bus
    emu.digitizer = DigitizerEmulator(emu.world, bus, emu.probe, node=emu.can_node)
    await emu.digitizer.start()
    conn.send(ends.as_dict())
    with contextlib.suppress(EOFError):  # EOF: this script is gone
        await asyncio.to_thread(conn.recv)
    counts = {"sent": bus.sent, "sent_dropped": bus.sent_dropped,
              "received": bus.received, "received_dropped": bus.received_dropped,
              "pulses": emu.digitizer.pulses}
    await emu.close()
    with contextlib.suppress(OSError):
        conn.send(counts)


def truth_offsets_deg(seed: int) -> Any:
    """The offsets a run should find on the emulated cell of `seed` (the embedded
    cell's defaults, the external one's here): its truth, drawn as the cell draws it."""
    from uscald.config import load_cell, load_robot
    from uscald.sim.world import CellWorld

    cell = load_cell("demo_cell")
    robot = load_robot(cell.robot)
    return CellWorld.build(robot, cell, seed).truth.true_offsets_deg(robot)


class Proxies:
    """The fault proxies in a thread of their own with its loop."""

    def __init__(self, ends: dict[str, Any], seed: int) -> None:
        from fakes.tcp_proxy import FaultyTcpProxy

        c = ends["controller"]
        pulser_port = int(ends["pulser"]["url"].rsplit(":", 1)[1])
        self.motion = FaultyTcpProxy(c["host"], int(c["motion_port"]), seed)
        self.pulser = FaultyTcpProxy("127.0.0.1", pulser_port, seed + 1)
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        asyncio.run_coroutine_threadsafe(self.motion.start(), self.loop).result()
        asyncio.run_coroutine_threadsafe(self.pulser.start(), self.loop).result()
        self.ends = json.loads(json.dumps(ends))
        self.ends["controller"]["motion_port"] = self.motion.port
        self.ends["pulser"]["url"] = f"socket://127.0.0.1:{self.pulser.port}"

    def cut_motion(self) -> None:
        self.loop.call_soon_threadsafe(self.motion.cut)

    def garble_pulser_reply(self, n: int) -> None:
        def arm() -> None:
            self.pulser.faults.garble_chunk = n

        self.loop.call_soon_threadsafe(arm)


# ------------------------------------------------------------------ the daemon


def follow(base: str, run_id: str, on_observation: Any = None,
           timeout_s: float = 1800.0) -> tuple[dict[str, Any], int]:
    """The run's end event, and the observation events seen before it."""
    end: dict[str, Any] = {}
    seen = 0
    with httpx.stream("GET", f"{base}{API}/calibrations/{run_id}/events", headers=AUTH,
                      timeout=httpx.Timeout(timeout_s)) as r:
        name = None
        for line in r.iter_lines():
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: ") and name == "observation":
                seen += 1
                if on_observation is not None:
                    on_observation(seen)
            elif line.startswith("data: ") and name == "end":
                end = json.loads(line[6:])
                break
    return end, seen


def scrape(base: str) -> tuple[float, float]:
    """The requests sent again so far (all devices and requests), the loop's tasks."""
    retried = tasks = 0.0
    for line in httpx.get(f"{base}/metrics", timeout=10).text.splitlines():
        if line.startswith("uscald_device_retries_total"):
            retried += float(line.rsplit(" ", 1)[1])
        elif line.startswith("uscald_asyncio_tasks "):
            tasks = float(line.rsplit(" ", 1)[1])
    return retried, tasks


def retry_lines(base: str) -> list[str]:
    return [line for line in httpx.get(f"{base}/metrics", timeout=10).text.splitlines()
            if line.startswith("uscald_device_retries") and not line.startswith("#")]


def persistent(failure: str | None) -> bool:
    return failure is not None and any(p in failure for p in PERSISTENT)


def accuracy(end: dict[str, Any], truth_deg: Any) -> dict[str, float | None]:
    res = end.get("result") or {}
    if not res:
        return {"offset_err_deg": None, "height_mm": None, "sigma_deg": None}
    est = list(res["offsets_deg"].values())
    ver = res.get("verification") or {}
    return {"offset_err_deg": max(abs(e - t) for e, t in zip(est, truth_deg, strict=True)),
            "height_mm": ver.get("max_abs_height_error_mm"),
            "sigma_deg": max(res["offset_sigma_deg"].values())}


def _f(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--hog", type=int, default=2 * (os.cpu_count() or 1))
    ap.add_argument("--external", action="store_true")
    ap.add_argument("--faults", action="store_true")
    ap.add_argument("--drop", type=float, default=0.01,
                    help="with --faults: the CAN frames lost each way (default 0.01)")
    ap.add_argument("--fine-poses", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.faults and not a.external:
        ap.error("--faults needs --external: the embedded cell is the daemon's own child, "
                 "no injector can sit between it and the daemon")
    rng = random.Random(a.seed)
    truth = truth_offsets_deg(a.seed)
    tmp = Path(tempfile.mkdtemp(prefix="uscald-soak-"))
    port = free_port()
    cell_proc = cell_conn = proxies = None
    if a.external:
        ctx = mp.get_context("spawn")
        cell_conn, theirs = ctx.Pipe()
        cell_proc = ctx.Process(target=_cell_child,
                                args=(theirs, a.seed, a.drop if a.faults else 0.0,
                                      str(tmp / "can-drops.log")),
                                daemon=True)
        cell_proc.start()
        theirs.close()
        ends = cell_conn.recv()
        if a.faults:
            proxies = Proxies(ends, a.seed)
            ends = proxies.ends
        c, dg = ends["controller"], ends["digitizer"]
        devices = (f'mode = "external"\n[devices.controller]\nhost = "{c["host"]}"\n'
                   f'motion_port = {c["motion_port"]}\nstate_port = {c["state_port"]}\n'
                   f'[devices.pulser]\nurl = "{ends["pulser"]["url"]}"\n'
                   f'[devices.digitizer]\ninterface = "udp_multicast"\n'
                   f'channel = "{dg["channel"]}"\nport = {dg["port"]}\nnode = {dg["node"]}\n')
    else:
        devices = f'mode = "embedded"\n[devices.emulated]\nseed = {a.seed}\n'
    cfg = tmp / "soak.toml"
    cfg.write_text(f'[server]\nhost = "127.0.0.1"\nport = {port}\n[state]\n'
                   f'directory = "{tmp / "state"}"\n[calibration]\n'
                   f'fine_poses = {a.fine_poses}\n[devices]\n{devices}')
    env = {k: v for k, v in os.environ.items() if not k.startswith("USCALD_")}
    env["USCALD_API_TOKEN"] = TOKEN
    log_path = tmp / "serve.log"
    log = log_path.open("wb")
    daemon = subprocess.Popen([sys.executable, "-m", "uscald", "serve", "--config", str(cfg)],
                              env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    hogs: list[Any] = []
    rows: list[dict[str, Any]] = []
    bus_counts: dict[str, int] = {}
    try:
        deadline = time.monotonic() + 300
        while True:
            try:
                if httpx.get(f"{base}{API}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if daemon.poll() is not None or time.monotonic() > deadline:
                print(f"the daemon did not start: see {log_path}")
                return 1
            time.sleep(0.2)
        hogs = [mp.get_context("spawn").Process(target=_hog, daemon=True)
                for _ in range(a.hog)]
        for h in hogs:
            h.start()
        faults = (f"on: {a.drop:.0%} of CAN frames lost each way, the controller's link cut "
                  f"at an observation of {CUT_AT_OBSERVATION[0]}..{CUT_AT_OBSERVATION[1]}, "
                  f"the pulser's reply {GARBLE_REPLY[0]}..{GARBLE_REPLY[1]} garbled, per run"
                  if a.faults else "off")
        print(f"soak: {a.runs} dry runs, fine_poses {a.fine_poses}, "
              f"{'external' if a.external else 'embedded'}, seed {a.seed}, hog {a.hog} "
              f"processes on {os.cpu_count()} cores, faults {faults}; log {log_path}",
              flush=True)
        print("run state        time_s obs:seen/run/stored  err_deg     h_mm  sigma_deg  "
              "resent again reconn ctl_conn pul_bad cut garbl  RSS_MB fds thr tasks",
              flush=True)
        for i in range(a.runs):
            retried0, _ = scrape(base)
            cuts0 = garbled0 = 0
            cut_at: int | None = None
            if proxies is not None:
                cuts0, garbled0 = proxies.motion.cuts, proxies.pulser.garbled_replies
                cut_at = rng.randint(*CUT_AT_OBSERVATION)
                proxies.garble_pulser_reply(rng.randint(*GARBLE_REPLY))
            t0 = time.monotonic()
            run_id = httpx.post(f"{base}{API}/calibrations", headers=AUTH, timeout=30,
                                json={"dry_run": True}).json()["id"]

            def at(n: int, cut_at: int | None = cut_at) -> None:
                if proxies is not None and n == cut_at:
                    proxies.cut_motion()

            end, seen = follow(base, run_id, at)
            elapsed = time.monotonic() - t0
            stored = len(httpx.get(f"{base}{API}/calibrations/{run_id}/observations",
                                   headers=AUTH, timeout=30).json())
            retried1, tasks = scrape(base)
            mine = [line for line in log_path.read_text(errors="replace").splitlines()
                    if f"run={run_id}:" in line]

            def count(text: str, mine: list[str] = mine) -> int:
                return sum(text in line for line in mine)

            row = {"run": i, "state": end.get("state"), "s": elapsed, "seen": seen,
                   "observations": end.get("observations"), "stored": stored,
                   "fitted": (end.get("result") or {}).get("n_observations"),
                   **accuracy(end, truth), "sent_again": retried1 - retried0,
                   "poses_again": count("measured again after a transient fault"),
                   "reconnects": count("the arm stopped meanwhile; the pose measured again"),
                   "ctl_connects": count("connected, protocol"),
                   "pulser_refused": sum("pulser-receiver" in line and "(attempt " in line
                                         for line in mine),
                   "cut": None if proxies is None else proxies.motion.cuts - cuts0,
                   "garbled": None if proxies is None
                   else proxies.pulser.garbled_replies - garbled0,
                   "failure": end.get("failure"), "tasks": tasks,
                   **proc_figures(daemon.pid)}
            rows.append(row)
            obs = f"{seen}/{row['observations']}/{stored}"
            print(f"{i:3d} {row['state']:<10} {elapsed:6.1f}     {obs:<14} "
                  f"{_f(row['offset_err_deg'], '8.4f')} {_f(row['height_mm'], '8.4f')} "
                  f"{_f(row['sigma_deg'], '9.4f')}  {row['sent_again']:6g} "
                  f"{row['poses_again']:5d} {row['reconnects']:6d} {row['ctl_connects']:8d} "
                  f"{row['pulser_refused']:7d} {_f(row['cut'], '3d')} "
                  f"{_f(row['garbled'], '5d')}  {row['rss_mb']:6.1f} {row['fds']:3d} "
                  f"{row['threads']:3d} {tasks:5g}"
                  + (f"\n    failure: {row['failure']}" if row["failure"] else ""), flush=True)
        print("requests sent again, by device and request (/metrics):")
        for line in retry_lines(base):
            print(f"  {line}")
    finally:
        for h in hogs:
            h.kill()
        daemon.terminate()
        daemon.wait(timeout=60)
        if cell_conn is not None and cell_proc is not None:
            try:
                cell_conn.send("stop")
                if cell_conn.poll(30):
                    bus_counts = cell_conn.recv()
            except (OSError, EOFError):
                pass
            cell_proc.join(timeout=30)
    if not rows:
        return 1
    if bus_counts:
        b = bus_counts
        print(f"CAN frames lost (the emulated digitizer's bus): {b['sent_dropped']} of "
              f"{b['sent']} to the daemon, {b['received_dropped']} of {b['received']} from "
              f"it ({b['pulses']} pulses fired)")
    ok = [r for r in rows if r["state"] == "succeeded"]
    failed = [r for r in rows if r["state"] != "succeeded"]
    lost = [r for r in failed if not persistent(r["failure"])]
    print(f"succeeded {len(ok)} of {len(rows)}; failed with a persistent cause "
          f"{len(failed) - len(lost)}; lost to a transient {len(lost)}")
    gone = [r["run"] for r in rows if not r["seen"] == r["observations"] == r["stored"]
            or r["fitted"] not in (None, r["stored"])]
    print("observations: the stream's, the run's, the history's and (a run that succeeded) "
          "the fit's counts agree in every run" if not gone
          else f"observations lost in runs {gone}")
    print(f"retries: requests sent again {sum(r['sent_again'] for r in rows):g}, poses "
          f"measured again {sum(r['poses_again'] for r in rows)}, reconnects "
          f"{sum(r['reconnects'] for r in rows)} (the run's), controller connects "
          f"{sum(r['ctl_connects'] for r in rows)} (its client's own), pulser replies refused "
          f"{sum(r['pulser_refused'] for r in rows)}"
          + ("" if proxies is None else
             f"; injected: {sum(r['cut'] for r in rows)} cuts, "
             f"{sum(r['garbled'] for r in rows)} garbled replies"))

    def med(key: str, of: list[dict[str, Any]]) -> str:
        vals = [r[key] for r in of if r[key] is not None]
        return "-" if not vals else f"{statistics.median(vals):.4g}"

    print(f"medians over the {len(ok)} succeeded: time {med('s', ok)} s, offset error "
          f"{med('offset_err_deg', ok)} deg, predicted height error {med('height_mm', ok)} "
          f"mm, offset sigma {med('sigma_deg', ok)} deg")
    k = max(1, min(5, len(rows) // 2))
    for f in ("rss_mb", "fds", "threads", "tasks"):
        first = statistics.median(r[f] for r in rows[:k])
        last = statistics.median(r[f] for r in rows[-k:])
        print(f"{f}: median of the first {k} runs {first:.4g}, of the last {k} {last:.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
