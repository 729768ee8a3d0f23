"""The daemon's apply (issue 15, item 5): a job in the run slot that writes the run's
correction and then measures the verification through the devices (the arm at the 20
points above the block, twice: the calibrated model's joints, judged; the controller's
own kinematics, recorded), saved on the controller once passed and recorded with the
write; a verification beyond the limit (the arm's zero knocked after the calibration)
puts the previous correction back; one motion job at a time, and a cancel half-way puts
it back too.

Each test starts its daemon on a copy of a state directory holding one succeeded
SHORT_RUN calibration of its emulated cell (a seed, the arm's zero given), made once per
seed for the session (shared by xdist's workers through a lock file): the apply, not the
calibration, is under test. The emulated cell's truth is drawn from the seed and the
zero given, so that a daemon started with another zero has the same cell but for it."""

from __future__ import annotations

import contextlib
import fcntl
import json
import shutil
import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from service_daemon import API, AUTH, SHORT_RUN, Daemon, apply_run, events, free_port, write_config

SEEDS = (0, 1, 2)


def zero_deg(seed: int) -> list[float]:
    """The emulated arm's zero errors of the cell of `seed` (deg)."""
    return [round(float(v), 4) for v in np.random.default_rng(seed).uniform(-5.0, 5.0, 6)]


def _config(tmp: Path, state: Path, seed: int, knock_deg: tuple[float, ...] = (0.0,) * 6,
            real_time: bool = False) -> tuple[Path, int]:
    port = free_port()
    zero = [z + k for z, k in zip(zero_deg(seed), knock_deg, strict=True)]
    emulated = (f"[devices.emulated]\nseed = {seed}\noffsets_deg = {zero}\n"
                + ("real_time = true\n" if real_time else ""))
    return write_config(tmp / f"serve-{seed}.toml", state, port, fine_poses=SHORT_RUN,
                        devices=f'mode = "embedded"\n{emulated}[check]\nposes = 6\n'), port


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    with path.open("w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


@pytest.fixture(scope="session")
def calibrated(tmp_path_factory: pytest.TempPathFactory,
               worker_id: str) -> Callable[[int], Path]:
    """The state directory of a daemon that ran one calibration (succeeded, not applied)
    on the embedded cell of `seed`, made at the first call for that seed."""
    root = tmp_path_factory.getbasetemp()
    if worker_id != "master":
        root = root.parent  # shared by the workers
    made: dict[int, Path] = {}

    def get(seed: int) -> Path:
        if seed in made:
            return made[seed]
        where = root / f"calibrated-{seed}"
        with _locked(root / f"calibrated-{seed}.lock"):
            if not (where / "done").exists():
                shutil.rmtree(where, ignore_errors=True)
                where.mkdir()
                cfg, port = _config(where, where / "state", seed)
                d = Daemon(cfg, port)
                try:
                    d.wait_ready()
                    r = httpx.post(d.base + API + "/calibrations", json={}, headers=AUTH,
                                   timeout=30.0)
                    assert r.status_code == 202, r.text
                    end = events(d.base, r.json()["id"], timeout=600.0)[-1][1]
                    assert end["state"] == "succeeded", end["failure"]
                finally:
                    assert d.stop() == 0
                (where / "done").write_text(end["id"])
        made[seed] = where
        return where

    return get


def _daemon_on(calibrated: Callable[[int], Path], seed: int, tmp: Path,
               daemons: list[Daemon], **cell: Any) -> tuple[Daemon, httpx.Client, str]:
    """A daemon on a copy of `seed`'s calibrated state (its emulated cell as `_config`
    makes it with `cell`); its client and the run's id."""
    src = calibrated(seed)
    shutil.copytree(src / "state", tmp / "state")
    cfg, port = _config(tmp, tmp / "state", seed, **cell)
    d = Daemon(cfg, port)
    daemons.append(d)
    d.wait_ready()
    c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=30.0)
    run_id = (src / "done").read_text()
    run = c.get(f"/calibrations/{run_id}").json()
    assert run["state"] == "succeeded" and run["applied"] is None, run
    return d, c, run_id


def _history(state: Path) -> list[tuple[Any, ...]]:
    db = sqlite3.connect(state / "uscald.sqlite3")
    try:
        assert db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone() == (
            "5",)
        return db.execute("SELECT kind, ok, after_version, verification FROM offset_writes "
                          "ORDER BY id").fetchall()
    finally:
        db.close()


@pytest.mark.parametrize("seed", SEEDS)
def test_an_apply_measures_the_verification_and_records_it_with_the_write(
        tmp_path: Path, daemons: list[Daemon], calibrated: Callable[[int], Path],
        seed: int) -> None:
    d, c, run_id = _daemon_on(calibrated, seed, tmp_path, daemons)
    run = c.get(f"/calibrations/{run_id}").json()
    before = c.get("/offsets").json()
    seen = apply_run(d.base, run_id, "apply test")
    progress = [data for n, data in seen if n == "progress"]
    assert [p["progress"] for p in progress] == sorted(p["progress"] for p in progress)
    msgs = [p["message"] for p in progress]
    # written, then the arm at the points (the second pass as the controller's own
    # kinematics reach them): the stream joined after the 202 sees the last pass whole
    assert msgs.index("writing the correction") < msgs.index("verification point 20 of 20")
    own = [m for m in msgs if m.endswith("(the controller's own kinematics)")]
    assert own == [f"verification point {i} of 20 (the controller's own kinematics)"
                   for i in range(1, 21)]
    assert progress[-1]["progress"] == pytest.approx(1.0)

    end = seen[-1][1]
    assert end["state"] == "succeeded" and end["id"] == run_id
    a = end["applied"]
    assert a["state"] == "succeeded" and a["version"] == before["version"] + 1, a
    v = a["verification"]
    h, hn = v["height_error_mm"], v["nominal_height_error_mm"]
    assert v["measured"] and v["complete"] and v["passed"] and v["points"] == 20
    assert len(h) == len(hn) == 20 and all(isinstance(x, float) for x in h + hn)
    assert v["max_abs_height_error_mm"] == max(abs(x) for x in h) <= v["limit_mm"] == 0.1
    assert v["nominal_max_abs_height_error_mm"] == max(abs(x) for x in hn)
    # measured through the devices, not the run's prediction (2 sigma, all positive)
    predicted = run["result"]["verification"]
    assert not predicted["measured"] and all(p > 0 for p in predicted["height_error_mm"])
    assert min(h) < 0 < max(abs(x) for x in h) and np.std(h) > 1e-4
    assert (v["version_written"], v["version_after"], v["rolled_back"]) == (
        a["version"], a["version"], False)
    print(f"seed {seed}: measured max height error {v['max_abs_height_error_mm']:.4f} mm "
          f"(compensated), {v['nominal_max_abs_height_error_mm']:.4f} mm (the controller's "
          f"own kinematics), predicted {predicted['max_abs_height_error_mm']:.4f} mm")

    # the run's correction on the controller, saved there once verified
    now = c.get("/offsets").json()
    assert now["version"] == now["persisted_version"] == a["version"]
    assert now["values_deg"] == pytest.approx(run["result"]["proposed_correction_deg"],
                                              abs=1e-12)
    w = now["writes"][-1]
    assert (w["kind"], w["ok"], w["run_id"], w["after_version"]) == (
        "apply", True, run_id, a["version"])
    assert w["verification"] == v  # recorded with the write
    assert c.get(f"/calibrations/{run_id}").json()["applied"] == a
    kind, ok, after, stored = _history(tmp_path / "state")[-1]
    assert (kind, ok, after) == ("apply", 1, a["version"])
    assert json.loads(stored)["height_error_mm"] == h
    r = c.post(f"/calibrations/{run_id}/apply", json={})
    assert r.status_code == 409 and r.json()["state"] == "applied"  # once only


@pytest.mark.parametrize("seed", SEEDS)
def test_a_verification_beyond_the_limit_puts_the_previous_correction_back(
        tmp_path: Path, daemons: list[Daemon], calibrated: Callable[[int], Path],
        seed: int) -> None:
    """J2's zero knocked by 0.05 deg after the calibration (a collision; the emulated
    cell otherwise the one calibrated): written, both passes measured, beyond the limit:
    the correction rolled back, the failure and what was measured recorded with the
    write, the apply answered as failed."""
    d, c, run_id = _daemon_on(calibrated, seed, tmp_path, daemons,
                              knock_deg=(0.0, 0.05, 0.0, 0.0, 0.0, 0.0))
    before = c.get("/offsets").json()
    seen = apply_run(d.base, run_id, "apply test")
    end = seen[-1][1]
    assert end["state"] == "succeeded"  # the calibration did: its apply did not
    a = end["applied"]
    assert a["state"] == "failed" and "version" not in a, a
    v0, n = before["version"], before["version"] + 2
    v = a["verification"]
    h, hn = v["height_error_mm"], v["nominal_height_error_mm"]
    assert v["complete"] and len(h) == len(hn) == 20
    assert all(isinstance(x, float) for x in h + hn)
    assert v["max_abs_height_error_mm"] == max(abs(x) for x in h) > v["limit_mm"] == 0.1
    assert v["nominal_max_abs_height_error_mm"] == max(abs(x) for x in hn) > 0.1
    assert not v["passed"] and v["rolled_back"]
    assert (v["version_written"], v["version_after"]) == (v0 + 1, n)
    assert a["failed"] == (
        f"verify: the height error at the verification points reached "
        f"{v['max_abs_height_error_mm']:.3f} mm (limit 0.1 mm): the correction was rolled "
        f"back to version {v0}'s values as version {n}")
    print(f"seed {seed}, J2's zero knocked 0.05 deg: measured max height error "
          f"{v['max_abs_height_error_mm']:.4f} mm (compensated), "
          f"{v['nominal_max_abs_height_error_mm']:.4f} mm (own kinematics): rolled back")

    # the previous correction holds again, as saved; the write and its failure recorded
    now = c.get("/offsets").json()
    assert (now["version"], now["values_deg"], now["persisted_version"]) == (
        n, before["values_deg"], before["persisted_version"])
    w = now["writes"][-1]
    assert (w["kind"], w["ok"], w["after_version"]) == ("apply", False, v0 + 1)
    assert w["after_deg"] != before["values_deg"]  # what was written, and verified out
    assert w["why"] == f"apply test; FAILED: {a['failed']}" and w["verification"] == v
    assert c.get(f"/calibrations/{run_id}").json()["applied"] == a
    kind, ok, after, stored = _history(tmp_path / "state")[-1]
    assert (kind, ok, after, json.loads(stored)) == ("apply", 0, v0 + 1, v)
    health = c.get("/health").json()
    assert health["active_run"] is None and health["correction_alarm"] is None
    # measured on a version the controller no longer holds: never applied now
    r = c.post(f"/calibrations/{run_id}/apply", json={})
    assert r.status_code == 409 and r.json()["state"] == "stale"


def test_one_motion_job_at_a_time_and_a_cancelled_apply_puts_the_correction_back(
        tmp_path: Path, daemons: list[Daemon], calibrated: Callable[[int], Path]) -> None:
    # in real time: the apply's 40 moves take as long as the arm's (tens of seconds),
    # which the requests below are made within
    d, c, run_id = _daemon_on(calibrated, 0, tmp_path, daemons, real_time=True)
    before = c.get("/offsets").json()
    # a run holds the slot: no apply (nothing moves, nothing is written)
    other = c.post("/calibrations", json={}).json()["id"]
    r = c.post(f"/calibrations/{run_id}/apply", json={})
    assert r.status_code == 409 and r.json()["run_id"] == other, r.text
    assert r.json()["state"] in ("queued", "running")
    assert c.post(f"/calibrations/{other}/cancel", json={}).json()["state"] == "cancelled"
    # a zero check holds it: no apply
    check = c.post("/checks", json={}).json()["id"]
    r = c.post(f"/calibrations/{run_id}/apply", json={})
    assert r.status_code == 409 and r.json()["run_id"] == check, r.text
    r = c.post(f"/checks/{check}/cancel", json={})
    assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
    assert c.get("/offsets").json()["writes"] == []

    # the apply holds it while it moves the arm: no run, no check, no second apply
    seen = apply_run(d.base, run_id, "apply test", until=lambda n, data: n == "progress"
                     and data["message"] == "verification point 1 of 20")
    assert seen[0][0] == "state" and seen[-1][1]["phase"] == "verify"
    assert c.get("/health").json()["active_run"] == run_id
    for path in ("/calibrations", "/checks", f"/calibrations/{run_id}/apply"):
        r = c.post(path, json={})
        assert r.status_code == 409, (path, r.text)
        assert run_id in r.json()["message"], r.text
    live = c.get(f"/calibrations/{run_id}").json()
    assert (live["state"], live["phase"]) == ("running", "verify"), live
    # cancelled half-way: the arm stopped, the correction it wrote put back
    r = c.post(f"/calibrations/{run_id}/cancel", json={})
    assert r.status_code == 200, r.text
    a = r.json()["applied"]
    assert r.json()["state"] == "succeeded" and a["state"] == "cancelled", a
    assert a["failed"].startswith("cancelled by token@")
    assert f"version {before['version']}'s values restored" in a["failed"], a["failed"]
    now = c.get("/offsets").json()
    assert now["values_deg"] == before["values_deg"]
    assert now["version"] == before["version"] + 2 and now["persisted_version"] == 0
    w = now["writes"][-1]
    assert (w["kind"], w["ok"], w["after_version"]) == ("apply", False, before["version"] + 1)
    v = w["verification"]  # as far as it got: None where it did not
    assert v["rolled_back"] and not v["complete"] and not v["passed"]
    assert v == a["verification"] and None in v["nominal_height_error_mm"]
    assert all(x is None or abs(x) <= 0.1 for x in v["height_error_mm"])
    assert c.post("/calibrations", json={}).status_code == 202  # the slot is free again
