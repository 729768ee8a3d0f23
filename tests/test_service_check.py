"""The zero check through the daemon (one `uscald serve` on the embedded cell): refused
before any calibration; after a calibration and its apply, triggered by REST, its verdict
and observations in the history, the gauge in /metrics, the one-page report, and no
correction written."""

from __future__ import annotations

import re
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import test_service_apply
from service_daemon import (
    API,
    AUTH,
    SHORT_RUN,
    Daemon,
    apply_run,
    events,
    free_port,
    write_config,
)
from test_service_apply import _daemon_on
from test_service_cli import HANG_S, InterruptedCli
from test_service_metrics import samples, value

from uscald.cli import EXIT_RUN_CANCELLED

# the session's calibrated state directories (made once, shared with the apply's tests)
calibrated = test_service_apply.calibrated


def test_check_through_the_daemon_writes_nothing(tmp_path: Path, daemons: list[Daemon]) -> None:
    port = free_port()
    d = Daemon(write_config(tmp_path / "c.toml", tmp_path / "state", port, fine_poses=SHORT_RUN,
                            devices='mode = "embedded"\n[check]\nposes = 6\n'), port)
    daemons.append(d)
    d.wait_ready()
    c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=60.0)
    r = c.post("/checks", json={})
    assert r.status_code == 409 and r.json()["state"] == "no_calibration", r.text
    assert value(samples(httpx.get(d.base + "/metrics").text), "uscald_zero_check_verdict") is None

    run_id = c.post("/calibrations", json={}).json()["id"]
    end = events(d.base, run_id, timeout=600.0)[-1][1]
    assert end["state"] == "succeeded", end["failure"]
    applied = apply_run(d.base, run_id, "check test")[-1][1]["applied"]
    assert applied["state"] == "succeeded", applied
    before = c.get("/offsets").json()

    r = c.post("/checks", json={"why": "check test"})
    assert r.status_code == 202, r.text
    check_id = r.json()["id"]
    assert r.headers["location"] == f"{API}/checks/{check_id}"
    # the check holds the run slot: no calibration meanwhile
    assert c.post("/calibrations", json={}).status_code == 409
    deadline = time.monotonic() + 600.0
    while (row := c.get(f"/checks/{check_id}").json())["state"] in ("queued", "running"):
        assert time.monotonic() < deadline, row
        time.sleep(1.0)
    assert row["state"] == "succeeded", row["failure"]
    assert row["verdict"] == "unchanged", row["result"]["reason"]
    assert row["reference_run"] == run_id and row["trigger"] == "api"
    res = row["result"]
    assert res["poses"] == 6 and row["observations"] == 6 - res["missed_poses"] >= 5
    assert res["statistic"] <= res["limit"] and res["robot_time_s"] > 0
    assert [x["id"] for x in c.get("/checks").json()] == [check_id]
    obs = c.get(f"/checks/{check_id}/observations").json()
    assert len(obs) == row["observations"] and all(len(o["joints_deg"]) == 6 for o in obs)
    page = c.get(f"/checks/{check_id}/report")
    assert page.status_code == 200 and "unchanged" in page.text and check_id in page.text

    s = samples(httpx.get(d.base + "/metrics").text)
    assert value(s, "uscald_zero_check_verdict") == 0.0
    assert value(s, "uscald_zero_check_largest_change_degrees") == 0.0
    assert value(s, "uscald_zero_check_last_end_timestamp_seconds") == row["finished_at"]
    after = c.get("/offsets").json()
    assert (after["version"], after["values_deg"]) == (before["version"], before["values_deg"])
    assert after["writes"] == before["writes"]
    assert d.stop() == 0

    db = sqlite3.connect(tmp_path / "state" / "uscald.sqlite3")
    assert db.execute("SELECT id, verdict FROM checks").fetchall() == [(check_id, "unchanged")]
    assert db.execute("SELECT COUNT(*) FROM check_observations WHERE check_id=?",
                      (check_id,)).fetchone()[0] == row["observations"]
    assert [k for (k,) in db.execute("SELECT kind FROM offset_writes")] == ["apply"]


def test_a_check_is_cancelled_by_rest_and_by_the_clis_ctrl_c(
        tmp_path: Path, daemons: list[Daemon], calibrated: Callable[[int], Path]) -> None:
    """A check moves the arm: it is cancelled as a run is, through its own route (the
    calibrations' one says 404: no such run, and leaves it going) and by Ctrl-C on
    `uscald check` (started with SIGINT ignored, the worst case); each time the check ends
    cancelled, named so, and nothing is written. The emulated cell runs in real time, so
    that a check lasts as long as on an arm (about 40 s), far longer than the cancel's way."""
    d, c, _ = _daemon_on(calibrated, 0, tmp_path, daemons, real_time=True)
    before = c.get("/offsets").json()

    def moving(check_id: str) -> None:
        deadline = time.monotonic() + HANG_S
        while not ((row := c.get(f"/checks/{check_id}").json())["message"] or "").startswith(
                "pose "):
            assert row["state"] in ("queued", "running") and time.monotonic() < deadline, row
            time.sleep(0.05)

    chk = c.post("/checks", json={"why": "cancel test"}).json()["id"]
    moving(chk)
    r = c.post(f"/calibrations/{chk}/cancel", json={})
    assert r.status_code == 404 and "no such run" in r.text, r.text
    assert c.get(f"/checks/{chk}").json()["state"] == "running"
    r = c.post(f"/checks/{chk}/cancel", json={})
    assert r.status_code == 200, r.text
    row = r.json()
    assert row["state"] == "cancelled" and row["verdict"] is None, row
    assert row["failure"].startswith("cancelled by token@"), row
    r = c.post(f"/checks/{chk}/cancel", json={})
    assert r.status_code == 409 and r.json()["state"] == "cancelled", r.text
    assert c.get("/health").json()["active_run"] is None

    with InterruptedCli("check", url=d.base) as cli:
        cli.err.wait_for(("uscald: pose ",), "the check's arm moving")
        m = re.search(r"zero check (chk-\w+) accepted", cli.err.text())
        assert m is not None, cli.err.text()
        cli.ctrl_c()
    said = cli.said
    assert cli.code == EXIT_RUN_CANCELLED and "Traceback" not in cli.err.text(), said
    assert f"cancelling check {m.group(1)} (the arm stops)" in cli.err.text(), said
    assert f"zero check {m.group(1)}: cancelled" in cli.out, said
    assert c.get(f"/checks/{m.group(1)}").json()["state"] == "cancelled"
    after = c.get("/offsets").json()
    assert (after["version"], after["values_deg"], after["writes"]) == (
        before["version"], before["values_deg"], before["writes"])
