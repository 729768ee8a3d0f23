"""`uscald serve` as a subprocess for the service tests: a config of the test's own, the
daemon started with a known token, waited for, stopped; a run's server-sent events."""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

TOKEN = "test-token-5f2c-9d41-a7e3"  # as strong as serve asks (settings.MIN_TOKEN_CHARS)
AUTH = {"Authorization": f"Bearer {TOKEN}"}
API = "/api/v1"
ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A free port for a daemon to listen on, below the kernel's ephemeral range: the
    daemon binds it only after its lifespan, in which the embedded cell's emulators bind
    ports the kernel picks from that range (an ephemeral port found free here could be
    handed to them in between, as a configured 8080 never is)."""
    lo = 32768
    with contextlib.suppress(OSError, ValueError):
        lo = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(max(1024, lo - 12000), lo)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port below the ephemeral range")


# The fine round of a daemon's run for tests that need "a succeeded run", not its
# accuracy (each pose is seconds of the suite's CPU). 6 poses, the procedure's shortest,
# passed its checks on the embedded cell by a hair (the predicted verification error
# 0.097-0.113 mm against 0.1 from one numpy release to the next): SHORT_RUN keeps a margin.
SHORT_RUN = 10


def write_config(path: Path, state: Path, port: int, *, fine_poses: int | None = 20,
                 devices: str = 'mode = "embedded"\n') -> Path:
    fine = "" if fine_poses is None else f"[calibration]\nfine_poses = {fine_poses}\n"
    path.write_text(f'[server]\nhost = "127.0.0.1"\nport = {port}\n[state]\n'
                    f'directory = "{state}"\n{fine}[devices]\n{devices}')
    return path


class Daemon:
    def __init__(self, config: Path, port: int, env: dict[str, str] | None = None,
                 log: Path | None = None) -> None:
        self.port = port
        self.base = f"http://127.0.0.1:{port}"
        e = {k: v for k, v in os.environ.items()
             if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "STATE_DIRECTORY")}
        e.update({"USCALD_API_TOKEN": TOKEN, **(env or {})})
        self.log = log or config.with_suffix(".log")
        self._logf = self.log.open("ab")
        self.p = subprocess.Popen([sys.executable, "-m", "uscald", "serve", "--config",
                                   str(config)], env=e, stdout=self._logf,
                                  stderr=subprocess.STDOUT, cwd=ROOT)

    def wait_ready(self, timeout: float = 180.0) -> None:
        # a deadline for a hang only: a loaded 2-core machine starts the daemon in 20-40 s
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.p.poll() is not None:
                raise AssertionError(f"serve exited {self.p.returncode}: {self.log.read_text()}")
            try:
                if httpx.get(self.base + API + "/health", timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise AssertionError(f"serve not up in {timeout} s: {self.log.read_text()}")

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self._logf.close()
        return self.p.returncode


def events(base: str, run_id: str, until: Any = None, timeout: float = 120.0
           ) -> list[tuple[str, Any]]:
    """Server-sent events of a run, to its `end` (or until `until(event, data)`)."""
    out: list[tuple[str, Any]] = []
    with httpx.stream("GET", f"{base}{API}/calibrations/{run_id}/events", headers=AUTH,
                      timeout=httpx.Timeout(timeout)) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        name = None
        for line in r.iter_lines():
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: "):
                assert name is not None
                out.append((name, json.loads(line[6:])))
                if name == "end" or (until is not None and until(name, out[-1][1])):
                    break
    return out


def strict_cell(path: Path, **checks: float) -> Path:
    """The demo cell with some of its checks replaced (to make a run fail on purpose)."""
    text = (ROOT / "config" / "cells" / "demo_cell.toml").read_text()
    lines = "".join(f"{k} = {v}\n" for k, v in checks.items())
    path.write_text(f"{text}\n[checks]\n{lines}")
    return path


def artifacts_dir() -> Path:
    """Where tests keep what a person looks at (screenshots, reports):
    $USCALD_TEST_ARTIFACTS, else test-artifacts/ in the checkout (ignored by git)."""
    d = Path(os.environ.get("USCALD_TEST_ARTIFACTS") or ROOT / "test-artifacts")
    d.mkdir(parents=True, exist_ok=True)
    return d


@contextlib.contextmanager
def running_daemon(tmp: Path, fine_poses: int | None) -> Iterator[Daemon]:
    """A `uscald serve` on the embedded cell in `tmp`, ready, stopped afterwards (for a
    module's fixture: one daemon shared by its tests)."""
    port = free_port()
    d = Daemon(write_config(tmp / "serve.toml", tmp / "state", port, fine_poses=fine_poses),
               port)
    try:
        d.wait_ready()
        yield d
    finally:
        d.stop()


def apply_run(base: str, run_id: str, why: str | None = None, until: Any = None
              ) -> list[tuple[str, Any]]:
    """POST .../apply (202: a job that writes the run's correction and measures the
    verification through the devices, the arm moving) and the run's events to the job's
    end (or `until`); the last, `end`, is the run with its `applied`."""
    r = httpx.post(f"{base}{API}/calibrations/{run_id}/apply",
                   json={} if why is None else {"why": why}, headers=AUTH, timeout=30.0)
    assert r.status_code == 202, r.text
    assert r.headers["location"] == f"{API}/calibrations/{run_id}"
    return events(base, run_id, until)
