"""Children die with the daemon (uscald.service.children): after `kill -9` of `uscald
serve` nothing it started is left: not the report worker, not the embedded cell's
process, not multiprocessing's resource tracker. Swept over seeded kill moments: at
start-up (the embedded cell starting), during a run, while a report renders."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import threading
import time
import uuid
from pathlib import Path

import httpx
import pytest
from service_daemon import API, AUTH, Daemon, events, free_port, write_config

_TAG = "USCALD_TEST_PROCESS_TAG"


def _tagged(tag: str) -> list[tuple[int, str]]:
    """Every live process whose environment carries `tag` (a child inherits it: spawned
    ones too), with its command line."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            env = (d / "environ").read_bytes()
            if f"{_TAG}={tag}".encode() in env.split(b"\0"):
                state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
                if state != "Z":  # a zombie is dead (its parent has not reaped it yet)
                    out.append((int(d.name), (d / "cmdline").read_bytes()
                                .replace(b"\0", b" ").decode(errors="replace")[:120]))
        except OSError:
            continue
    return out


def _gone(tag: str, within_s: float) -> list[tuple[int, str]]:
    deadline = time.monotonic() + within_s
    left = _tagged(tag)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = _tagged(tag)
    return left


@pytest.mark.parametrize("seed", range(10))
def test_after_kill_9_of_the_daemon_no_child_of_it_is_left(tmp_path: Path, seed: int) -> None:
    rng = random.Random(seed)
    tag = uuid.uuid4().hex
    port = free_port()
    # the shortest run (3 fine poses; it may fail its checks, its report renders either
    # way): the kill moments, not the run, are under test
    d = Daemon(write_config(tmp_path / "serve.toml", tmp_path / "state", port,
                            fine_poses=3), port, env={_TAG: tag})
    try:
        if seed % 3 == 0:
            # at start-up: once the embedded cell's process has started (the tracker too)
            deadline = time.monotonic() + 120
            while len(_tagged(tag)) < 3 and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(rng.uniform(0.0, 1.0))
        else:
            d.wait_ready(timeout=120)
            run_id = httpx.post(f"{d.base}{API}/calibrations", headers=AUTH,
                                json={"dry_run": True}, timeout=30).json()["id"]
            if seed % 3 == 2:  # the run ended, its report rendering (the worker started)
                events(d.base, run_id)

                def report() -> None:
                    # (the daemon killed under it)
                    with contextlib.suppress(httpx.HTTPError):
                        httpx.get(f"{d.base}{API}/calibrations/{run_id}/report",
                                  headers=AUTH, timeout=120)

                threading.Thread(target=report, daemon=True).start()
                deadline = time.monotonic() + 60
                while len(_tagged(tag)) < 4 and time.monotonic() < deadline:
                    time.sleep(0.05)
            time.sleep(rng.uniform(0.0, 2.0))
        started = _tagged(tag)
        assert len(started) >= 3, started  # the daemon, the cell, the tracker at least
        os.kill(d.p.pid, signal.SIGKILL)
        d.p.wait(timeout=10)
        # (a child killed under while importing ends once its imports are done: on this
        # shared machine, tens of seconds)
        left = _gone(tag, within_s=90.0)
        assert left == [], f"left after kill -9 of the daemon (seed {seed}): {left}"
    finally:
        d.stop()
        for pid, _ in _tagged(tag):  # only what this test started
            os.kill(pid, signal.SIGKILL)
