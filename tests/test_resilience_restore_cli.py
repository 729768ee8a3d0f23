"""`uscald restore` as a user runs it: a correction applied, the daemon and its embedded
controller restarted with the controller's saved data gone (back at version 0, zeros):
health says "degraded" with the reason, /metrics has the alarm, `uscald restore` writes
the applied values back (read back, saved) and health is "ok" again."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
from service_daemon import API, AUTH, SHORT_RUN, TOKEN, Daemon, events, free_port, write_config


def _uscald(*args: str, url: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("USCALD_")}
    env["USCALD_API_TOKEN"] = TOKEN
    return subprocess.run([sys.executable, "-m", "uscald", *args, "--url", url],
                          capture_output=True, text=True, timeout=120, env=env)


def test_a_controller_restarted_without_its_data_is_an_alarm_and_restore_fixes_it(
        tmp_path: Path) -> None:
    state = tmp_path / "state"
    port = free_port()
    config = write_config(tmp_path / "serve.toml", state, port, fine_poses=SHORT_RUN)
    d = Daemon(config, port)
    try:
        d.wait_ready(timeout=120)
        run_id = httpx.post(f"{d.base}{API}/calibrations", headers=AUTH, timeout=30,
                            json={"dry_run": False}).json()["id"]
        assert events(d.base, run_id)[-1][1]["state"] == "succeeded"
        r = _uscald("apply", run_id, url=d.base)
        assert r.returncode == 0, r.stderr
        applied = httpx.get(f"{d.base}{API}/offsets", headers=AUTH).json()
        assert applied["version"] == 1 and any(v != 0 for v in applied["values_deg"])
    finally:
        assert d.stop() == 0
    # the controller's saved data gone: the primary and its backup (the VAL3 application
    # loads the backup when the primary alone is missing, which is no alarm)
    for saved in ("emulated-controller.json", "emulated-controller.json.bak"):
        (state / saved).unlink()

    d = Daemon(config, port)
    try:
        d.wait_ready(timeout=120)
        h = httpx.get(f"{d.base}{API}/health").json()
        assert h["status"] == "degraded" and h["devices_ok"] is True, h
        assert "went back to version 0" in h["correction_alarm"]
        assert "uscald_correction_alarm 1.0" in httpx.get(f"{d.base}/metrics").text
        r = _uscald("restore", "--why", "the controller lost its data", url=d.base)
        assert r.returncode == 0, r.stderr
        assert r.stdout.startswith("restored: the controller holds correction version 1 ")
        now = httpx.get(f"{d.base}{API}/offsets", headers=AUTH).json()
        assert now["values_deg"] == applied["values_deg"] and now["persisted_version"] == 1
        assert now["writes"][-1]["kind"] == "restore" and now["writes"][-1]["ok"]
        h = httpx.get(f"{d.base}{API}/health").json()
        assert h["status"] == "ok" and h["correction_alarm"] is None, h
        assert "uscald_correction_alarm 0.0" in httpx.get(f"{d.base}/metrics").text
    finally:
        d.stop()
