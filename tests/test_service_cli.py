"""The field engineer's CLI (`uscald calibrate | status | runs | apply | rollback |
report`) as a user runs it: subprocesses against a real `uscald serve` on the embedded
emulated cell, through real HTTP; the exit codes and the one-line errors."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, ClassVar

import httpx
import pytest
from conftest import MOVING
from service_daemon import (
    API,
    AUTH,
    SHORT_RUN,
    TOKEN,
    Daemon,
    free_port,
    running_daemon,
    write_config,
)

from uscald.calibration import Phase
from uscald.cli import (
    EXIT_CONFLICT,
    EXIT_REFUSED,
    EXIT_RUN_CANCELLED,
    EXIT_UNAUTHORIZED,
    EXIT_UNREACHABLE,
    EXIT_USAGE,
)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    with running_daemon(tmp_path_factory.mktemp("cli"), fine_poses=SHORT_RUN) as d:
        yield d


def _env(**extra: str) -> dict[str, str]:
    e = {k: v for k, v in os.environ.items() if not k.startswith("USCALD_")}
    return {**e, **extra}


def uscald(*args: str, url: str | None, token: str | None = TOKEN,
           timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "uscald", *args]
    if url is not None:
        cmd += ["--url", url]
    env = _env(**({"USCALD_API_TOKEN": token} if token else {}))
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


def one_line_error(r: subprocess.CompletedProcess[str]) -> str:
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("uscald: error: "), r.stderr
    assert "Traceback" not in r.stderr
    return r.stderr


def calibrate_in_a_terminal(url: str, *args: str) -> tuple[int, str, str]:
    """`uscald calibrate` with its standard error on a pseudo-terminal, as a person sees
    it: the progress bar is drawn only there."""
    master, slave = pty.openpty()
    # a terminal 100 columns wide (a new pty has none: tqdm would draw an empty bar)
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    p = subprocess.Popen([sys.executable, "-m", "uscald", "calibrate", "--url", url, *args],
                         stdout=subprocess.PIPE, stderr=slave, text=True,
                         env=_env(USCALD_API_TOKEN=TOKEN))
    os.close(slave)
    screen = b""
    while True:
        ready, _, _ = select.select([master], [], [], 120.0)
        if not ready:
            p.kill()
            raise AssertionError(f"no output for 120 s: {screen!r}")
        try:
            chunk = os.read(master, 65536)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        screen += chunk
    os.close(master)
    assert p.stdout is not None
    out = p.stdout.read()
    return p.wait(timeout=30), out, screen.decode(errors="replace")


def test_calibrate_follow_runs_apply_status_rollback(daemon: Daemon) -> None:
    url = daemon.base
    # a dry run, followed to success with the bar drawn on the terminal
    code, out, screen = calibrate_in_a_terminal(url, "--dry-run")
    assert code == 0, screen
    bars = re.findall(r"(coarse|fine|teach): [^|\r\n]*\|[^|\r\n]*\| +(\d+)%", screen)
    # the bars in the run's order; the fine round's always (the stream may open once
    # the short coarse round is over on a loaded machine, never after the fine poses)
    drawn = [b[0] for b in bars]
    assert "fine" in drawn and drawn == sorted(drawn, key=list(MOVING).index), screen
    pct = [int(b[1]) for b in bars]
    assert pct == sorted(pct) and pct[-1] > pct[0]  # it moved, forwards
    dry_id = re.search(r"run (\w+): succeeded \(dry run\)", out)
    assert dry_id is not None, out
    assert "checks: " in out and "passed" in out and "uscald apply" not in out
    dry_id_s = dry_id.group(1)

    # a run to apply, machine-readable; off a terminal, one line per phase instead
    r = uscald("calibrate", "--json", "--why", "cli test", url=url)
    assert r.returncode == 0, r.stderr
    run = json.loads(r.stdout)
    assert run["state"] == "succeeded" and run["options"]["why"] == "cli test"
    assert run["result"]["n_observations"] == run["observations"] > 0
    phases = re.findall(r"^uscald: (\w+): ", r.stderr, re.M)
    assert {"fine", "solve", "validate", "verify"} <= set(phases), r.stderr
    assert len(phases) == len(set(phases))  # once each
    order = [ph.value for ph in Phase]
    assert phases == sorted(phases, key=order.index), r.stderr  # in the run's order

    r = uscald("runs", "--json", url=url)
    assert r.returncode == 0, r.stderr
    listed = json.loads(r.stdout)
    assert [x["id"] for x in listed[:2]] == [run["id"], dry_id_s]  # newest first
    text = uscald("runs", "--limit", "1", url=url).stdout
    assert run["id"] in text and dry_id_s not in text

    before = json.loads(uscald("status", "--json", url=url).stdout)["offsets"]
    # a dry run is never applied: refused (409, a state conflict), one line naming it
    r = uscald("apply", dry_id_s, url=url)
    assert r.returncode == EXIT_CONFLICT and "dry run" in one_line_error(r)

    # written, then the verification measured (the arm at the 20 points, twice), printed
    r = uscald("apply", run["id"], url=url)
    assert r.returncode == 0, r.stderr
    assert "the arm moves to the verification points" in r.stderr, r.stderr
    assert f"run {run['id']} applied: the controller holds correction version" in r.stdout
    assert "verification measured after the write (40 of 40 points)" in r.stdout, r.stdout
    assert "passed" in r.stdout and "own kinematics" in r.stdout, r.stdout
    applied = json.loads(uscald("runs", "--json", url=url).stdout)[0]["applied"]
    v = applied["verification"]
    assert f"max height error {v['max_abs_height_error_mm']:.4f} mm" in r.stdout, r.stdout
    for i, (h, hn) in enumerate(zip(v["height_error_mm"], v["nominal_height_error_mm"],
                                    strict=True)):
        row = rf"^ +{i + 1} +{re.escape(f'{h:+.4f}')} +{re.escape(f'{hn:+.4f}')}$"
        assert re.search(row, r.stdout, re.M), (row, r.stdout)
    assert applied["version"] == before["version"] + 1
    want = [b + o for b, o in zip(before["values_deg"],
                                  run["result"]["correction_offsets_deg"].values(), strict=True)]
    assert applied["values_deg"] == pytest.approx(want, abs=1e-12)
    r = uscald("apply", run["id"], url=url)  # once only: 409
    assert r.returncode == EXIT_CONFLICT and "already applied" in one_line_error(r)

    st = uscald("status", "--json", url=url)
    assert st.returncode == 0, st.stderr
    status = json.loads(st.stdout)
    assert status["offsets"]["version"] == applied["version"]
    assert status["offsets"]["values_deg"] == applied["values_deg"]
    assert status["health"]["devices_ok"] is True and status["active_run"] is None
    assert f"correction: version {applied['version']} " in uscald("status", url=url).stdout

    r = uscald("rollback", str(before["version"]), url=url)
    assert r.returncode == 0, r.stderr
    assert f"version {applied['version'] + 1}" in r.stdout
    after = json.loads(uscald("status", "--json", url=url).stdout)["offsets"]
    assert after["values_deg"] == before["values_deg"]
    assert after["version"] == applied["version"] + 1
    r = uscald("rollback", "99", url=url)  # the daemon names the field
    assert r.returncode == EXIT_REFUSED and "version: 99" in one_line_error(r)


# Deadlines for a hang only, no measure of the product: the CLI bounds its own wait after
# Ctrl-C (CANCEL_WAIT_S, then LOOK_S) and exits 15 past it, which this test would report.
HANG_S = 300.0


class _Lines:
    """A subprocess's standard error read as it comes, by a thread (the child never blocks
    on a full pipe), kept whole for the assertion messages."""

    def __init__(self, stream: Any) -> None:
        self.seen: list[str] = []
        self._more = threading.Condition()
        self._ended = False
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            with self._more:
                self.seen.append(line)
                self._more.notify_all()
        with self._more:
            self._ended = True
            self._more.notify_all()

    def text(self) -> str:
        with self._more:
            return "".join(self.seen)

    def wait_for(self, prefixes: tuple[str, ...], what: str) -> None:
        with self._more:
            ok = self._more.wait_for(
                lambda: self._ended or any(ln.startswith(prefixes) for ln in self.seen),
                HANG_S)
            assert any(ln.startswith(prefixes) for ln in self.seen), (
                f"{what}: {'the CLI ended first' if ok else f'not within {HANG_S:g} s'}; it "
                f"printed: {''.join(self.seen)!r}")


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """Children started inside inherit SIGINT ignored, as a shell without job control
    starts `cmd &` (and so every child of a test run started that way)."""
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


class InterruptedCli:
    """`uscald <args> --url URL` started with SIGINT inherited ignored (the worst case: a
    shell without job control starts `cmd &` so), its standard error read as it comes;
    `ctrl_c()` interrupts it and waits for its end (None: it hung). Killed on the way out
    if still running; `out` and `said` (for assertion messages) once it has ended."""

    def __init__(self, *args: str, url: str) -> None:
        with sigint_ignored():
            self.p = subprocess.Popen([sys.executable, "-m", "uscald", *args, "--url", url],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, env=_env(USCALD_API_TOKEN=TOKEN))
        assert self.p.stderr is not None and self.p.stdout is not None
        self.err = _Lines(self.p.stderr)
        self.code: int | None = None
        self.out = ""

    def __enter__(self) -> InterruptedCli:
        return self

    def ctrl_c(self, said_first: tuple[str, ...] = ()) -> None:
        self.p.send_signal(signal.SIGINT)
        if said_first:
            self.err.wait_for(said_first, "the CLI saying it cancels")
        try:
            self.code = self.p.wait(timeout=HANG_S)
        except subprocess.TimeoutExpired:
            self.code = None  # a hang: said with what the CLI printed

    def __exit__(self, *exc: object) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait()
        assert self.p.stdout is not None
        self.out = self.p.stdout.read()

    @property
    def said(self) -> str:
        return (f"exit {self.code}; standard error: {self.err.text()!r}; standard output: "
                f"{self.out!r}")


def test_ctrl_c_cancels_the_run_and_a_second_trigger_is_refused(
        tmp_path: Path, daemons: list[Daemon]) -> None:
    # a daemon of its own with the longest fine round the config allows: the run outlasts
    # the second trigger's start-up on a loaded machine, and is cancelled long before its end
    port = free_port()
    daemon = Daemon(write_config(tmp_path / "cli.toml", tmp_path / "state", port,
                                 fine_poses=200), port)
    daemons.append(daemon)
    daemon.wait_ready()
    # started with SIGINT ignored, the worst case (issue 21: a suite run in the background
    # started every CLI so, and the Ctrl-C was never seen): Ctrl-C must cancel all the same
    with InterruptedCli("calibrate", url=daemon.base) as cli:
        # the arm moving (the daemon replays the current phase to the CLI's stream)
        cli.err.wait_for(tuple(f"uscald: {ph}: " for ph in MOVING), "the arm moving")
        run_id = re.search(r"run (\w+) accepted", cli.err.text())
        assert run_id is not None, cli.err.text()
        # one run at a time: a second trigger is refused with 409's code, in one line
        r = uscald("calibrate", url=daemon.base)
        assert r.returncode == EXIT_CONFLICT and run_id.group(1) in one_line_error(r)
        cli.ctrl_c(said_first=("uscald: interrupted: cancelling run",))
    said = cli.said
    assert cli.code == EXIT_RUN_CANCELLED and "Traceback" not in cli.err.text(), said
    assert f"cancelling run {run_id.group(1)} (the arm stops)" in cli.err.text(), said
    assert f"run {run_id.group(1)}: cancelled" in cli.out, said
    row = httpx.get(f"{daemon.base}{API}/calibrations/{run_id.group(1)}", headers=AUTH).json()
    assert row["state"] == "cancelled" and "token@" in row["failure"]
    assert httpx.get(f"{daemon.base}{API}/health").json()["active_run"] is None


def test_wrong_or_missing_token_is_one_line_and_its_own_exit_code(daemon: Daemon,
                                                                   tmp_path: Path) -> None:
    r = uscald("status", "--token", "wrong", url=daemon.base)
    assert r.returncode == EXIT_UNAUTHORIZED
    err = one_line_error(r)
    assert "401" in err and "token is not the daemon's" in err and daemon.base in err
    # no token anywhere: the address from a config of its own, and no token in it
    cfg = tmp_path / "notoken.toml"
    cfg.write_text(f'[server]\nport = {daemon.port}\n')
    r = uscald("runs", "--config", str(cfg), url=None, token=None)
    assert r.returncode == EXIT_UNAUTHORIZED and "Authorization: missing" in one_line_error(r)
    # the token from the config's token file
    tok = tmp_path / "token"
    tok.write_text(TOKEN + "\n")
    cfg.write_text(f'[server]\nport = {daemon.port}\ntoken_file = "{tok}"\n')
    r = uscald("runs", "--config", str(cfg), "--json", url=None, token=None)
    assert r.returncode == 0, r.stderr
    assert isinstance(json.loads(r.stdout), list)


def test_no_daemon_says_where_it_tried_and_how_to_start_one(tmp_path: Path) -> None:
    port = free_port()  # nothing listens there
    for cmd in (["status"], ["calibrate", "--dry-run"], ["runs"], ["apply", "x"],
                ["rollback", "0"]):
        r = uscald(*cmd, url=f"http://127.0.0.1:{port}")
        assert r.returncode == EXIT_UNREACHABLE, (cmd, r.stderr)
        err = one_line_error(r)
        assert f"no daemon answers at http://127.0.0.1:{port}" in err
        assert "systemctl start uscald" in err and "uscald serve" in err
    cfg = tmp_path / "u.toml"
    cfg.write_text(f'[server]\nhost = "0.0.0.0"\nport = {port}\ntoken = "t"\n')
    r = uscald("status", "--config", str(cfg), url=None, token=None)
    assert r.returncode == EXIT_UNREACHABLE
    assert f"http://127.0.0.1:{port} (from {cfg})" in one_line_error(r)
    # a config that does not load: one line naming the field, the usage code
    cfg.write_text("[server]\nport = 99999\n")
    r = uscald("status", "--config", str(cfg), url=None, token=None)
    assert r.returncode == EXIT_USAGE and "server.port" in one_line_error(r)


class _FakeReports(BaseHTTPRequestHandler):
    """The report endpoint only, as documented: GET /api/v1/calibrations/ID/report."""

    html = b"<!doctype html><title>run abc</title><svg></svg>"
    seen: ClassVar[list[tuple[str, str | None]]] = []

    def do_GET(self) -> None:
        self.seen.append((self.path, self.headers.get("Authorization")))
        if self.path == f"{API}/calibrations/abc/report":
            body, status, ctype = self.html, 200, "text/html; charset=utf-8"
        else:
            body, status, ctype = b'{"message": "run nope: no such run"}', 404, "application/json"
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *_a: Any) -> None:
        pass


def test_report_saves_the_endpoints_html(tmp_path: Path) -> None:
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _FakeReports)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    url = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        out = tmp_path / "r.html"
        r = uscald("report", "abc", "-o", str(out), "--json", url=url)
        assert r.returncode == 0, r.stderr
        assert out.read_bytes() == _FakeReports.html
        assert json.loads(r.stdout) == {"run_id": "abc", "path": str(out),
                                        "bytes": len(_FakeReports.html)}
        assert _FakeReports.seen[-1] == (f"{API}/calibrations/abc/report", f"Bearer {TOKEN}")
        r = uscald("report", "nope", "-o", str(tmp_path / "n.html"), url=url)
        assert r.returncode == EXIT_REFUSED and "run nope: no such run" in one_line_error(r)
        assert not (tmp_path / "n.html").exists()
        # an output that cannot be written: said before asking the daemon
        n = len(_FakeReports.seen)
        r = uscald("report", "abc", "-o", str(tmp_path / "no" / "r.html"), url=url)
        assert r.returncode == EXIT_USAGE and "does not exist" in one_line_error(r)
        assert len(_FakeReports.seen) == n
    finally:
        srv.shutdown()
        srv.server_close()
