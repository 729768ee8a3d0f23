"""One daemon per state directory (uscald.service.lock): a second `uscald serve` on the
same state directory exits 2 naming the first's pid and changes nothing; the first's
run goes on to succeed."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import httpx
import pytest
from service_daemon import (
    API,
    AUTH,
    ROOT,
    SHORT_RUN,
    TOKEN,
    Daemon,
    events,
    free_port,
    write_config,
)

from uscald.errors import UscaldError
from uscald.service.lock import StateLockedError, state_lock

# `uscald serve` with its imports done beforehand, started on a line on its standard
# input: the second daemon reaches its state directory at a moment the test chooses
# (while the first's run is measuring), not after an import time that a loaded machine
# stretches past the run's end
_PRIMED = textwrap.dedent("""
    import sys
    import uscald.cli, uscald.service.daemon, uscald.service.app  # noqa: F401
    print("primed", flush=True)
    sys.stdin.readline()
    sys.exit(uscald.cli.main(sys.argv[1:]))
""")


def test_the_lock_names_its_holder_and_is_released_with_it(tmp_path: Path) -> None:
    with state_lock(tmp_path) as path:
        assert path.read_text().strip() == str(os.getpid())
        with pytest.raises(StateLockedError) as e, state_lock(tmp_path):
            pass
        assert e.value.pid == os.getpid() and f"pid {os.getpid()}" in str(e.value)
        assert isinstance(e.value, UscaldError)  # the CLI's one line and exit 2
    with state_lock(tmp_path):  # released at the block's end
        pass


def test_a_second_daemon_on_the_state_directory_exits_2_and_the_first_run_succeeds(
        tmp_path: Path) -> None:
    state = tmp_path / "state"
    port = free_port()
    first = Daemon(write_config(tmp_path / "a.toml", state, port, fine_poses=SHORT_RUN), port)
    second = None
    try:
        first.wait_ready(timeout=120)
        env = {k: v for k, v in os.environ.items()
               if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "STATE_DIRECTORY")}
        env["USCALD_API_TOKEN"] = TOKEN
        port2 = free_port()
        second = subprocess.Popen(
            [sys.executable, "-c", _PRIMED, "serve", "--config",
             str(write_config(tmp_path / "b.toml", state, port2, fine_poses=SHORT_RUN))],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, env=env, cwd=ROOT)
        assert second.stdout is not None and second.stdin is not None
        assert second.stdout.readline().strip() == "primed"
        run_id = httpx.post(f"{first.base}{API}/calibrations", headers=AUTH,
                            json={"dry_run": True}, timeout=10).json()["id"]
        # the run is measuring: its first observation is stored
        events(first.base, run_id, until=lambda name, _d: name == "observation")
        second.stdin.write("go\n")
        second.stdin.flush()
        _, err = second.communicate(timeout=60)
        assert second.returncode == 2, err
        assert err.startswith("uscald: error: state.directory: ") and err.count("\n") == 1
        assert f"pid {first.p.pid}" in err and "Traceback" not in err
        end = events(first.base, run_id)[-1][1]
        assert end["state"] == "succeeded" and end["failure"] is None, end
        # nothing of the second one's in the history or on a port
        row = httpx.get(f"{first.base}{API}/calibrations/{run_id}", headers=AUTH).json()
        assert row["state"] == "succeeded" and row["failure"] is None
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"http://127.0.0.1:{port2}{API}/health", timeout=2)
    finally:
        if second is not None and second.poll() is None:
            second.kill()
            second.wait()
        first.stop()
