"""`uscald serve` as a subprocess, through real HTTP: each emulated config (the embedded
cell; a `uscald sim` subprocess reached over TCP, the serial URL and udp_multicast), a
run followed over server-sent events to success, applied, read back, rolled back;
systemd's notify protocol against a datagram socket of the test's own; kill -9 in the
middle of a run; the bearer token; one run at a time."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import arm_moving
from service_daemon import (
    API,
    AUTH,
    ROOT,
    SHORT_RUN,
    Daemon,
    apply_run,
    events,
    free_port,
    write_config,
)

from uscald.config import load_robot
from uscald.service.store import Store


def calibrate_apply_rollback(base: str, full: bool) -> dict[str, Any]:
    """The must-show sequence: trigger, follow to success, apply, read back, roll back."""
    c = httpx.Client(base_url=base + API, headers=AUTH, timeout=30.0)
    before = c.get("/offsets").json()
    r = c.post("/calibrations", json={"apply": "manual"})
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    assert r.headers["location"] == f"{API}/calibrations/{run_id}"

    seen = events(base, run_id)
    names = [n for n, _ in seen]
    assert names[0] == "state" and names[-1] == "end"
    assert seen[-1][1]["state"] == "succeeded", seen[-1][1]["failure"]
    progress = [d["progress"] for n, d in seen if n == "progress"]
    assert progress == sorted(progress) and progress[-1] == pytest.approx(1.0)
    phases = {d["phase"] for n, d in seen if n == "progress"}
    # joined after the 202: on a loaded machine the stream may open once the short coarse
    # round is over, never after the fine poses
    assert {"fine", "solve", "validate", "verify"} <= phases
    end = seen[-1][1]
    assert end["state"] == "succeeded", end["failure"]
    # the snapshot counts those stored before the stream began, the events carry the rest
    indices = set(range(seen[0][1]["observations"])) | {
        d["index"] for n, d in seen if n == "observation"}
    n_obs = end["observations"]
    assert indices == set(range(n_obs)) and n_obs == end["result"]["n_observations"]
    if full:
        assert n_obs >= 33  # 3 taught + 9 coarse + 24 fine, a few may be skipped

    run = c.get(f"/calibrations/{run_id}").json()
    res = run["result"]
    assert res["verification"]["passed"] and not res["verification"]["measured"]
    assert all(k["passed"] for k in res["checks"])
    assert all(s < 0.01 for s in res["offset_sigma_deg"].values())
    # a dry run: nothing written yet
    assert c.get("/offsets").json()["version"] == before["version"]

    applied = apply_run(base, run_id, "e2e")[-1][1]["applied"]
    assert applied["state"] == "succeeded" and applied["verification"]["passed"], applied
    after = c.get("/offsets").json()
    assert after["version"] == before["version"] + 1 == applied["version"]
    # what goes to the controller: the deployable offsets (the controller's nominal
    # kinematics' best over the scan volume), the identified ones beside them
    assert list(res["correction_offsets_deg"].values()) == res["deployment"]["offsets_deg"]
    # (the identified ones with joint 6's for the beam: docs/method.md, section 13)
    assert res["deployment"]["identified_offsets_deg"] == list(
        res["beam_offsets_deg"].values())
    want = [b + o for b, o in zip(before["values_deg"], res["correction_offsets_deg"].values(),
                                  strict=True)]
    assert after["values_deg"] == pytest.approx(want, abs=1e-12)
    assert res["proposed_correction_deg"] == pytest.approx(want, abs=1e-12)
    assert after["values_deg"] != before["values_deg"]
    assert c.post(f"/calibrations/{run_id}/apply", json={}).status_code == 409  # once only

    r = c.post("/offsets/rollback", json={"version": before["version"]})
    assert r.status_code == 200, r.text
    back = c.get("/offsets").json()
    assert back["values_deg"] == before["values_deg"]
    assert back["version"] == after["version"] + 1
    kinds = [(w["kind"], w["ok"]) for w in back["writes"]]
    assert kinds[-2:] == [("apply", True), ("rollback", True)]
    assert c.post("/offsets/rollback", json={"version": 999}).status_code == 422
    # any recorded earlier version: the applied one again
    r = c.post("/offsets/rollback", json={"version": after["version"]})
    assert r.status_code == 200, r.text
    again = r.json()
    assert again["values_deg"] == after["values_deg"] and again["version"] == back["version"] + 1
    return again  # type: ignore[no-any-return]


def test_embedded_config_full_run_apply_rollback(tmp_path: Path, daemons: list[Daemon]) -> None:
    """config/emulated.toml as shipped (the embedded cell) but for its fine round: 24
    poses, not the 45 of the cell's plan (the whole 45-pose procedure is
    tests/test_calibration.py's run through the wire; each pose is seconds of CPU). With
    20, joints 2 and 3's sigmas sat at the 0.01 deg check's limit (0.01004 once, beside
    busy loops: the emulated water and warm-up drift on with the host's time)."""
    port = free_port()
    d = Daemon(ROOT / "config" / "emulated.toml", port,
               env={"USCALD_SERVER__PORT": str(port), "STATE_DIRECTORY": str(tmp_path),
                    "USCALD_CALIBRATION__FINE_POSES": "24"},
               log=tmp_path / "serve.log")
    daemons.append(d)
    d.wait_ready()
    # the event loop stays responsive during the run: /health answered all along
    lat: list[float] = []
    done = threading.Event()

    def poll() -> None:
        with httpx.Client(timeout=10.0) as h:
            while not done.is_set():
                t = time.perf_counter()
                assert h.get(d.base + API + "/health").status_code == 200
                lat.append(time.perf_counter() - t)
                time.sleep(0.05)

    th = threading.Thread(target=poll, daemon=True)
    th.start()
    try:
        calibrate_apply_rollback(d.base, full=True)
    finally:
        done.set()
        th.join()
    lat.sort()
    # answered all along; how fast is benchmarks/service_load.py's figure, not a threshold
    print(f"/health during a full run: {len(lat)} requests, median "
          f"{lat[len(lat) // 2] * 1e3:.1f} ms, max {lat[-1] * 1e3:.0f} ms")
    assert len(lat) > 20
    assert d.stop() == 0
    db = sqlite3.connect(tmp_path / "uscald.sqlite3")
    assert db.execute("SELECT state FROM runs").fetchall() == [("succeeded",)]
    assert db.execute("SELECT COUNT(*) FROM observations").fetchone()[0] >= 20
    audited = db.execute("SELECT method, path, status FROM audit ORDER BY id").fetchall()
    assert ("POST", f"{API}/offsets/rollback", 200) in audited
    assert [a for a in audited if a[1] == f"{API}/calibrations"] == [
        ("POST", f"{API}/calibrations", 202)]


@pytest.fixture
def sim() -> Iterator[dict[str, Any]]:
    can_port = 43113 + 300 + os.getpid() % 1000  # a bus of this test's own
    p = subprocess.Popen(
        [sys.executable, "-m", "uscald", "sim", "--seed", "5", "--can-port", str(can_port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None
        line = p.stdout.readline()
        assert line, p.stderr.read() if p.stderr else ""
        yield {**json.loads(line), "_pid": p.pid}
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()


def external_daemon(tmp_path: Path, port: int, sim: dict[str, Any]) -> Daemon:
    """config/emulated-external.toml as shipped, on the test's `uscald sim` (its ports and
    CAN port given as the environment overrides a cell integrator would use)."""
    c, pu, g = sim["controller"], sim["pulser"], sim["digitizer"]
    assert g["interface"] == "udp_multicast"
    env = {"USCALD_SERVER__PORT": str(port), "STATE_DIRECTORY": str(tmp_path / "state"),
           "USCALD_DEVICES__CONTROLLER__MOTION_PORT": str(c["motion_port"]),
           "USCALD_DEVICES__CONTROLLER__STATE_PORT": str(c["state_port"]),
           "USCALD_DEVICES__PULSER__URL": pu["url"],
           "USCALD_DEVICES__DIGITIZER__PORT": str(g["port"]),
           # the links, not the run's accuracy, under test: a short fine round
           "USCALD_CALIBRATION__FINE_POSES": str(SHORT_RUN)}
    return Daemon(ROOT / "config" / "emulated-external.toml", port, env=env,
                  log=tmp_path / "serve.log")


def sim_correction(sim: dict[str, Any]) -> dict[str, Any]:
    """The sim's controller's correction read by `uscald correction` (no daemon holding
    its ports: it serves one client per port)."""
    c = sim["controller"]
    out = subprocess.run(
        [sys.executable, "-m", "uscald", "correction", "--motion-port", str(c["motion_port"]),
         "--state-port", str(c["state_port"]), "--json"],
        capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)  # type: ignore[no-any-return]


def test_external_sim_over_tcp_serial_and_can(tmp_path: Path, daemons: list[Daemon],
                                              sim: dict[str, Any]) -> None:
    """config/emulated-external.toml as shipped: the daemon reaches a separate `uscald
    sim` only through the endpoints in its config (this test's own ports and CAN port
    given as the environment overrides a cell integrator would use)."""
    port = free_port()
    d = external_daemon(tmp_path, port, sim)
    daemons.append(d)
    d.wait_ready()
    last = calibrate_apply_rollback(d.base, full=False)
    # the external sim's controller holds what the daemon wrote last (the rollback); it
    # serves one client per port: the daemon holds it, so stop the daemon first
    assert d.stop() == 0
    corr = sim_correction(sim)
    assert corr["version"] == last["version"] == 3
    assert corr["correction_deg"] == last["values_deg"] != [0.0] * 6
    # the controller holds it in its own convention: a sign per joint
    conv = load_robot().convention
    assert corr["controller_deg"] == [float(v) for v in
                                      conv.delta_to_controller(np.array(last["values_deg"]))]


def test_watchdog_pings_stop_when_the_device_links_die(tmp_path: Path, daemons: list[Daemon],
                                                      sim: dict[str, Any]) -> None:
    c, pu, g = sim["controller"], sim["pulser"], sim["digitizer"]
    devices = (f'mode = "external"\n[devices.controller]\nmotion_port = {c["motion_port"]}\n'
               f'state_port = {c["state_port"]}\n[devices.pulser]\nurl = "{pu["url"]}"\n'
               f'[devices.digitizer]\ninterface = "udp_multicast"\n'
               f'channel = "{g["channel"]}"\nport = {g["port"]}\n')
    port = free_port()
    cfg = write_config(tmp_path / "w.toml", tmp_path / "state", port, devices=devices)
    sock_path = tmp_path / "notify.sock"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(sock_path))
    ns.settimeout(30.0)
    d = Daemon(cfg, port, env={"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "400000"})
    daemons.append(d)
    try:
        assert ns.recv(4096).decode().startswith("READY=1")
        assert [ns.recv(4096).decode() for _ in range(2)] == ["WATCHDOG=1"] * 2
        os.kill(sim["_pid"], signal.SIGKILL)  # the cell goes away
        ns.settimeout(3.0)
        got = []
        with contextlib.suppress(TimeoutError):
            while True:  # at most the ping of a check already past the controller
                got.append(ns.recv(4096).decode())
        assert got.count("WATCHDOG=1") <= 1, got
        h = httpx.get(d.base + API + "/health", timeout=5.0).json()
        assert h["status"] == "degraded" and h["devices_ok"] is False
        assert "controller" in h["devices_problem"]
    finally:
        ns.close()


def test_sd_notify_ready_watchdog_stopping_and_sigterm_cancels(
        tmp_path: Path, daemons: list[Daemon]) -> None:
    sock_path = tmp_path / "notify.sock"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(sock_path))
    # a deadline for a hang only (as Daemon.wait_ready's): a loaded 2-core machine starts
    # the daemon in 20-40 s, and beside busy loops and a suite once in more than 30
    ns.settimeout(180.0)
    port = free_port()
    cfg = write_config(tmp_path / "n.toml", tmp_path / "state", port, fine_poses=None)
    d = Daemon(cfg, port, env={"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "400000"})
    daemons.append(d)
    try:
        msg = ns.recv(4096).decode()
        # READY first, and the HTTP socket already listens when it arrives
        assert msg.startswith("READY=1"), msg
        assert httpx.get(d.base + API + "/health", timeout=2.0).json()["devices_ok"] is True
        pings = 0
        t0 = time.monotonic()
        while pings < 3:
            m = ns.recv(4096).decode()
            assert m == "WATCHDOG=1", m
            pings += 1
        assert time.monotonic() - t0 < 5.0  # every 0.2 s, half of WatchdogSec

        c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=10.0)
        run_id = c.post("/calibrations", json={}).json()["id"]
        # the run going (the arm moving; the stream replays the phase to a late
        # subscriber, and the whole fine round is still ahead): SIGTERM
        seen = events(d.base, run_id, until=arm_moving)
        assert seen[-1][0] == "progress", seen  # the run going, not ended
        d.p.send_signal(signal.SIGTERM)
        got = []
        while "STOPPING=1" not in got:
            got.append(ns.recv(4096).decode())
        assert d.p.wait(timeout=120) == 0  # (a hang: the stop itself is the run cancelled)
    finally:
        ns.close()
    db = sqlite3.connect(tmp_path / "state" / "uscald.sqlite3")
    state, failure = db.execute("SELECT state, failure FROM runs WHERE id=?",
                                (run_id,)).fetchone()
    assert state == "cancelled" and "SIGTERM" in failure
    assert "calibration cancelled" in d.log.read_text()


def test_token_and_one_run_at_a_time(tmp_path: Path, daemons: list[Daemon]) -> None:
    port = free_port()
    # the whole fine round: the run must outlast the checks below, cancelled at their end
    cfg = write_config(tmp_path / "a.toml", tmp_path / "state", port, fine_poses=None)
    d = Daemon(cfg, port)
    daemons.append(d)
    d.wait_ready()
    base = d.base + API
    assert httpx.get(base + "/health").status_code == 200  # open
    for method, path in (("POST", "/calibrations"), ("GET", "/calibrations"),
                         ("GET", "/offsets"), ("POST", "/offsets/rollback")):
        r = httpx.request(method, base + path, json={})
        assert r.status_code == 401, (path, r.text)
        assert "Authorization" in r.json()["message"]
        r = httpx.request(method, base + path, json={}, headers={"Authorization": "Bearer x"})
        assert r.status_code == 401

    async def ten() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=base, headers=AUTH, timeout=30.0) as ac:
            return list(await asyncio.gather(
                *(ac.post("/calibrations", json={"apply": "manual"}) for _ in range(10))))

    rs = asyncio.run(ten())
    codes = sorted(r.status_code for r in rs)
    assert codes == [202] + [409] * 9, [r.text for r in rs]
    winner = next(r.json()["id"] for r in rs if r.status_code == 202)
    for r in rs:
        if r.status_code == 409:
            assert winner in r.json()["message"] and r.json()["state"] in ("queued", "running")

    c = httpx.Client(base_url=base, headers=AUTH, timeout=30.0)
    spec = httpx.get(d.base + "/openapi.json").json()
    assert {"/api/v1/calibrations", "/api/v1/calibrations/{run_id}/events",
            "/api/v1/calibrations/{run_id}/apply", "/api/v1/offsets/rollback",
            "/api/v1/health"} <= set(spec["paths"])
    assert httpx.get(d.base + "/docs").status_code == 200
    r = c.get("/calibrations", params={"limit": 0})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "query.limit"
    assert c.get("/nowhere").json() == {"message": "Not Found"}
    # a field at fault is named
    r = c.post("/calibrations", json={"apply": "sometimes"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "apply"
    # not appliable while running, cancellable
    assert c.post(f"/calibrations/{winner}/apply", json={}).status_code == 409
    r = c.post(f"/calibrations/{winner}/cancel", json={})
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    assert c.post(f"/calibrations/{winner}/cancel", json={}).status_code == 409
    r = c.post(f"/calibrations/{winner}/apply", json={})
    assert r.status_code == 409 and "cancelled" in r.json()["message"]
    assert c.get("/calibrations/nope").status_code == 404
    assert c.post("/calibrations", json={}).status_code == 202  # the slot is free again


def test_kill_9_mid_run_leaves_it_interrupted_with_its_observations(
        tmp_path: Path, daemons: list[Daemon]) -> None:
    port = free_port()
    state = tmp_path / "state"
    cfg = write_config(tmp_path / "k.toml", state, port, fine_poses=None)
    # The controller holds a correction it saved before (its persisted library data).
    state.mkdir()
    held = [0.25, -0.5, 0.125, 1.0, -0.75, 0.5]
    (state / "emulated-controller.json").write_text(json.dumps(
        {"correction": held, "version": 3, "persisted_version": 3,
         "history": {"0": [0.0] * 6, "3": held}}))
    d = Daemon(cfg, port)
    daemons.append(d)
    d.wait_ready()
    c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=10.0)
    before = c.get("/offsets").json()
    assert before["version"] == 3 and before["persisted_version"] == 3
    run_id = c.post("/calibrations", json={}).json()["id"]
    seen = events(d.base, run_id,
                  until=lambda n, data: n == "observation" and data["index"] >= 9)
    d.p.kill()  # SIGKILL: no shutdown at all
    d.p.wait()
    taken = {data["index"]: data for n, data in seen if n == "observation"}
    assert len(taken) >= 10

    d2 = Daemon(cfg, port)
    daemons.append(d2)
    d2.wait_ready()
    c = httpx.Client(base_url=d2.base + API, headers=AUTH, timeout=10.0)
    run = c.get(f"/calibrations/{run_id}").json()
    assert run["state"] == "interrupted", run
    assert "kept" in run["failure"]
    stored = {o["index"]: o for o in c.get(f"/calibrations/{run_id}/observations").json()}
    assert set(taken) <= set(stored)
    for i, o in taken.items():
        assert stored[i]["joints_deg"] == o["joints_deg"]
        assert stored[i]["water_path_mm"] == o["water_path_mm"]
    # the controller's correction is the one it held before the run
    after = c.get("/offsets").json()
    assert {k: after[k] for k in ("version", "values_deg", "persisted_version")} == {
        k: before[k] for k in ("version", "values_deg", "persisted_version")}
    # an interrupted run is never applied; a new one can start
    assert c.post(f"/calibrations/{run_id}/apply", json={}).status_code == 409
    assert c.post("/calibrations", json={}).status_code == 202


def test_kill_9_mid_apply_rolls_the_unverified_correction_back_at_the_next_start(
        tmp_path: Path, daemons: list[Daemon], sim: dict[str, Any]) -> None:
    """The daemon killed (-9: a crash, the PC's power lost) after the apply wrote the
    correction and before the verification passed: the controller (a `uscald sim` of its
    own, which outlives the daemon) holds it unverified, not saved. The next start rolls
    it back to the values the apply started from, as a new version, and records it."""
    port = free_port()
    d = external_daemon(tmp_path, port, sim)
    daemons.append(d)
    d.wait_ready()
    c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=30.0)
    before = c.get("/offsets").json()
    run_id = c.post("/calibrations", json={}).json()["id"]
    end = events(d.base, run_id)[-1][1]
    assert end["state"] == "succeeded", end["failure"]
    apply_run(d.base, run_id, "to be cut short", until=lambda n, data: (
        n == "progress" and data["message"].startswith("verification point 3 of 20")))
    d.p.kill()  # SIGKILL: no shutdown, no rollback by the apply itself
    d.p.wait()
    # the written correction live on the controller, neither verified nor saved
    cut = sim_correction(sim)
    written = before["version"] + 1
    assert cut["version"] == written, cut
    assert cut["persisted_version"] == before["persisted_version"]
    assert cut["correction_deg"] != before["values_deg"]

    d2 = external_daemon(tmp_path, port, sim)
    daemons.append(d2)
    d2.wait_ready()
    c = httpx.Client(base_url=d2.base + API, headers=AUTH, timeout=30.0)
    now = c.get("/offsets").json()
    # the values the apply started from, as a new version; the one on disk unchanged
    assert now["version"] == written + 1, now
    assert now["values_deg"] == before["values_deg"]
    assert now["persisted_version"] == before["persisted_version"] != written
    w = now["writes"][-1]
    assert (w["kind"], w["ok"], w["run_id"]) == ("rollback", True, run_id), w
    assert (w["before_version"], w["after_version"]) == (written, written + 1)
    applied = c.get(f"/calibrations/{run_id}").json()["applied"]
    assert applied["state"] == "interrupted", applied
    assert (f"rolled back at the next start to version {before['version']}'s values as "
            f"version {written + 1}") in applied["failed"]
    assert (applied["version_written"], applied["version_after"]) == (written, written + 1)
    assert applied["rolled_back"] is True
    # the unverified version seen is recorded as not good; the alarm it raised is over
    db = sqlite3.connect(tmp_path / "state" / "uscald.sqlite3")
    seen = db.execute("SELECT good FROM correction_log WHERE version=?", (written,)).fetchall()
    db.close()
    assert seen and not any(g for (g,) in seen), seen
    h = c.get("/health").json()
    assert h["status"] == "ok" and h["correction_alarm"] is None, h
    m = httpx.get(d2.base + "/metrics", timeout=10.0).text
    assert 'uscald_apply_interrupted_total{outcome="rolled_back"} 1.0' in m
    # the run, measured on top of the version back on the controller's values, is not
    # applied again blindly: the controller's version moved on
    assert c.post(f"/calibrations/{run_id}/apply", json={}).status_code == 409
    assert d2.stop() == 0  # (before its cell goes: no links lost on the way out)


def test_auto_apply_writes_within_bounds(tmp_path: Path, daemons: list[Daemon]) -> None:
    port = free_port()
    cfg = write_config(tmp_path / "auto.toml", tmp_path / "state", port, fine_poses=SHORT_RUN)
    with cfg.open("a") as fh:
        # the bounds, not the precision of a short run, under test
        fh.write("[apply]\nauto_max_offset_deg = 6.0\nauto_max_sigma_deg = 0.02\n")
    d = Daemon(cfg, port)
    daemons.append(d)
    d.wait_ready()
    c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=30.0)
    assert c.post("/calibrations", json={"apply": "auto", "dry_run": True}).status_code == 422
    run_id = c.post("/calibrations", json={"apply": "auto"}).json()["id"]
    end = events(d.base, run_id)[-1][1]
    assert end["state"] == "succeeded", end["failure"]
    assert end["applied"]["by"] == "auto" and end["applied"]["version"] == 1
    now = c.get("/offsets").json()
    assert now["version"] == 1
    assert now["values_deg"] == pytest.approx(
        list(end["result"]["correction_offsets_deg"].values()), abs=1e-12)
    assert now["writes"][-1]["who"] == "auto"
    assert now["persisted_version"] == 1  # saved on the controller, not only held
    # the daemon (and the embedded controller with it) restarted: the correction it wrote
    # is the one the controller loads from its disk
    assert d.stop() == 0
    d2 = Daemon(cfg, port)
    daemons.append(d2)
    d2.wait_ready()
    again = httpx.get(d2.base + API + "/offsets", headers=AUTH, timeout=30.0).json()
    assert (again["version"], again["values_deg"], again["persisted_version"]) == (
        1, now["values_deg"], 1)


def test_devices_that_do_not_answer_fail_the_start(tmp_path: Path) -> None:
    """... and an apply cut short at the last stop stays to judge at the next start,
    said with the reason the start failed."""
    port, dead = free_port(), free_port()
    devices = (f'mode = "external"\n[devices.controller]\nmotion_port = {dead}\n'
               f'state_port = {dead}\n')
    cfg = write_config(tmp_path / "dead.toml", tmp_path / "state", port, devices=devices)

    async def an_apply_cut_short() -> None:
        s = Store(tmp_path / "state")
        await s.open()
        await s.insert_run({"id": "r1", "state": "succeeded", "options": {},
                            "created_at": 1.0})
        await s.update_run("r1", applied={"state": "running", "by": "test", "at": 2.0,
                                          "from_version": 3, "from_values_deg": [0.0] * 6})
        await s.close()

    asyncio.run(an_apply_cut_short())
    d = Daemon(cfg, port)
    code = d.p.wait(timeout=60)
    d.stop()
    assert code != 0
    log = d.log.read_text()
    assert f"cannot start: preflight: controller 127.0.0.1:{dead}: cannot connect" in log
    assert ("; the apply of run r1 was cut short at a stop, not judged: the controller may "
            "hold its correction unverified") in log
    assert "Traceback" not in log
    with pytest.raises(httpx.ConnectError):
        httpx.get(d.base + API + "/health", timeout=1.0)
    db = sqlite3.connect(tmp_path / "state" / "uscald.sqlite3")
    applied = json.loads(db.execute("SELECT applied FROM runs WHERE id='r1'").fetchone()[0])
    db.close()
    assert applied["state"] == "interrupted" and applied["unchecked"] is True, applied
