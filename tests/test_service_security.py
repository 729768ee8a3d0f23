"""The daemon as an attacker on the shop-floor network meets it (issue 17), each finding
against a real `uscald serve`: a cross-site POST, a DNS-rebinding Host, a 400 MB body, 200
half-sent requests, a token file others can read, a spoofed X-Forwarded-For, a method a
path does not take, applying a dry run; and the token the daemon makes when none is
configured, served over its own TLS."""

from __future__ import annotations

import json
import os
import select
import socket
import sqlite3
import ssl
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_daemon import API, AUTH, ROOT, TOKEN, Daemon, free_port, write_config

from uscald.cli import EXIT_CONFLICT, EXIT_UNAUTHORIZED, EXIT_USAGE
from uscald.service.app import RefusalBudget
from uscald.service.guard import MAX_BODY_BYTES

HEADER_TIMEOUT_S = 2.0
JSON = {"Content-Type": "application/json"}


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    tmp = tmp_path_factory.mktemp("security")
    port = free_port()
    d = Daemon(write_config(tmp / "serve.toml", tmp / "state", port), port,
               env={"USCALD_SERVER__HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S)})
    try:
        d.wait_ready()
        yield d
    finally:
        d.stop()


def _runs(d: Daemon) -> list[str]:
    r = httpx.get(d.base + API + "/calibrations", headers=AUTH)
    assert r.status_code == 200, r.text
    return [x["id"] for x in r.json()]


def _audit(d: Daemon) -> list[tuple[str, str, str, int, str | None]]:
    db = sqlite3.connect(d.log.parent / "state" / "uscald.sqlite3")
    try:
        return db.execute("SELECT who, method, path, status, detail FROM audit ORDER BY id"
                          ).fetchall()
    finally:
        db.close()


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_a_cross_site_post_is_refused_and_starts_nothing(daemon: Daemon) -> None:
    before = _runs(daemon)
    # even with the token (a page cannot have it: this is the Origin check alone)
    for headers in ({"Origin": "http://evil.example"}, {"Origin": "null"},
                    {"Sec-Fetch-Site": "cross-site"}):
        r = httpx.post(daemon.base + API + "/calibrations", json={"dry_run": True},
                       headers={**AUTH, **headers})
        assert r.status_code == 403, (headers, r.text)
        assert r.json()["field"] == "Origin"
    assert _runs(daemon) == before
    # the daemon's own page (same origin) is not refused: here the field is at fault
    r = httpx.post(daemon.base + API + "/offsets/rollback", json={"version": 99},
                   headers={**AUTH, "Origin": daemon.base})
    assert r.status_code == 422, r.text


def test_a_rebinding_host_is_refused(daemon: Daemon) -> None:
    url = daemon.base + API + "/calibrations"
    for host in ("evil.example", f"evil.example:{daemon.port}", "uscald.evil.example."):
        r = httpx.get(url, headers={**AUTH, "Host": host})
        assert r.status_code == 400, (host, r.text)
        assert r.json()["field"] == "Host" and "server.allowed_hosts" in r.json()["message"]
    for host in (f"127.0.0.1:{daemon.port}", f"localhost:{daemon.port}", "[::1]",
                 f"10.1.2.3:{daemon.port}"):  # loopback, and addresses: no rebinding
        assert httpx.get(url, headers={**AUTH, "Host": host}).status_code == 200, host


def test_every_post_carries_json(daemon: Daemon) -> None:
    url = daemon.base + API + "/calibrations"
    for kw in ({"content": b"{}", "headers": {"Content-Type": "text/plain"}},
               {"data": {"apply": "auto"}}, {"content": b""}):
        r = httpx.post(url, headers={**AUTH, **kw.pop("headers", {})}, **kw)  # type: ignore[arg-type]
        assert r.status_code == 415, r.text
        assert r.json()["field"] == "Content-Type"


def _post_huge(port: int, n: int) -> tuple[bytes, int, float]:
    """An unauthenticated POST of an `n`-byte body on a raw socket: what the daemon
    answered, how many body bytes went out before it closed, and seconds to the answer."""
    s = socket.create_connection(("127.0.0.1", port))
    s.settimeout(30.0)
    s.sendall(f"POST {API}/calibrations HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
              f"Content-Type: application/json\r\nContent-Length: {n}\r\n\r\n".encode())
    t0 = time.monotonic()
    sent = [0]

    def send() -> None:
        chunk = b"0" * (1 << 20)
        try:
            while sent[0] < n:
                sent[0] += s.send(chunk[:n - sent[0]])
        except OSError:
            pass  # the daemon closed: the rest is never sent

    th = threading.Thread(target=send, daemon=True)
    th.start()
    reply, first = b"", None
    try:
        while b"\r\n\r\n" not in reply or not reply.endswith(b"}"):
            b = s.recv(65536)
            if not b:
                break
            first = first or time.monotonic()
            reply += b
    except OSError:
        pass
    th.join(60.0)
    s.close()
    return reply, sent[0], (first or time.monotonic()) - t0


def test_a_400_mb_body_is_answered_413_unread(daemon: Daemon) -> None:
    n = 400_000_000
    rss0 = _rss_kib(daemon.p.pid)
    reply, sent, answered_s = _post_huge(daemon.port, n)
    rss1 = _rss_kib(daemon.p.pid)
    assert reply.startswith(b"HTTP/1.1 413 "), reply[:200]
    assert f"over the {MAX_BODY_BYTES} bytes".encode() in reply
    # the daemon answered from the headers and closed: the client got out only what the
    # kernel's buffers took, not most of the 400 MB, and the daemon kept none of it
    assert sent < n // 20, sent
    assert rss1 - rss0 < 10 * 1024, (rss0, rss1)
    print(f"413 after {answered_s * 1e3:.1f} ms; {sent / 1e6:.1f} MB sent before the close; "
          f"RSS {rss0 / 1024:.1f} -> {rss1 / 1024:.1f} MB")
    # a body without a length (chunked) is cut at the cap as well
    r = httpx.post(daemon.base + API + "/calibrations", headers={**AUTH, **JSON},
                   content=iter([b" " * 40_000] * 3))
    assert r.status_code == 413, r.text
    assert httpx.get(daemon.base + API + "/health").status_code == 200


def _half_sent(port: int, n: int, timeout_s: float) -> list[float]:
    """`n` connections that send a request line and one header, then nothing: seconds
    until the daemon closed each (inf: still open after `timeout_s`)."""
    socks, opened = [], {}
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port))
        opened[s] = time.monotonic()  # each one's own clock starts as it opens
        s.sendall(f"GET {API}/health HTTP/1.1\r\nHost: 127.0.0.1\r\n".encode())
        socks.append(s)
    t0 = time.monotonic()
    closed: dict[socket.socket, float] = {}
    while len(closed) < n and time.monotonic() - t0 < timeout_s:
        ready, _, _ = select.select([s for s in socks if s not in closed], [], [], 0.5)
        for s in ready:
            try:
                data = s.recv(4096)
            except OSError:
                data = b""
            if not data:
                closed[s] = time.monotonic() - opened[s]
    for s in socks:
        s.close()
    return [closed.get(s, float("inf")) for s in socks]


def _check_half_sent(d: Daemon) -> None:
    times = _half_sent(d.port, 200, HEADER_TIMEOUT_S + 20.0)
    still_open = sum(t == float("inf") for t in times)
    assert still_open == 0, f"{still_open} of 200 half-sent requests still open"
    # none closed before its time (they were waited for), all soon after it
    assert min(times) >= HEADER_TIMEOUT_S * 0.9, min(times)
    print(f"200 half-sent requests closed {min(times):.2f}..{max(times):.2f} s after "
          f"they opened (header timeout {HEADER_TIMEOUT_S} s)")
    assert httpx.get(d.base + API + "/health").status_code == 200


def test_half_sent_requests_are_closed_at_the_header_timeout(daemon: Daemon) -> None:
    _check_half_sent(daemon)  # httptools' parser


def test_half_sent_requests_are_closed_with_h11_too(tmp_path: Path,
                                                    daemons: list[Daemon]) -> None:
    port = free_port()
    d = Daemon(write_config(tmp_path / "h11.toml", tmp_path / "state", port), port,
               env={"USCALD_SERVER__HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S),
                    "USCALD_SERVER__HTTP_PARSER": '"h11"'})
    daemons.append(d)
    d.wait_ready()
    _check_half_sent(d)


def test_a_spoofed_forwarded_for_is_not_recorded(daemon: Daemon) -> None:
    r = httpx.post(daemon.base + API + "/offsets/rollback", json={"version": 99},
                   headers={**AUTH, "X-Forwarded-For": "10.9.8.7"})
    assert r.status_code == 422
    # (the audit row is written once the answer is sent: waited for, not raced)
    deadline = time.monotonic() + 30.0
    while not (rows := [row for row in _audit(daemon) if row[2] == f"{API}/offsets/rollback"]):
        assert time.monotonic() < deadline, "no audit row for the rollback"
        time.sleep(0.05)
    assert rows[-1][0] == "token@127.0.0.1", rows[-1]  # the peer, no proxy is trusted
    assert not any("10.9.8.7" in row[0] for row in rows)


def test_refused_requests_are_audited_within_a_budget(daemon: Daemon) -> None:
    before = [r for r in _audit(daemon) if r[0] == "unauthenticated"]
    for _ in range(60):
        assert httpx.post(daemon.base + API + "/calibrations", json={}).status_code == 401
    refused = [r for r in _audit(daemon) if r[0] == "unauthenticated"][len(before):]
    # a budget a minute (this may straddle two): most of the 60 left out
    assert 1 <= len(refused) <= 2 * RefusalBudget().rows, len(refused)


def test_the_refusal_budget_counts_what_it_left_out() -> None:
    b = RefusalBudget(rows=3, window_s=60.0)
    assert [b.take(t) for t in (0.0, 1.0, 2.0, 3.0, 4.0)] == [0, 0, 0, None, None]
    assert b.take(61.0) == 2  # the next window's first row says how many were left out
    assert b.take(62.0) == 0


def test_405_names_the_methods_the_path_takes(daemon: Daemon) -> None:
    for method, path, allow in (("DELETE", f"{API}/calibrations", "GET, POST"),
                                ("PUT", f"{API}/health", "GET"),
                                ("GET", f"{API}/offsets/rollback", "POST"),
                                ("POST", "/metrics", "GET")):
        r = httpx.request(method, daemon.base + path, headers={**AUTH, **JSON},
                          content=b"{}")
        assert r.status_code == 405, (method, path, r.text)
        assert r.headers["Allow"] == allow, (method, path, r.headers)


def test_applying_a_dry_run_is_a_conflict(daemon: Daemon) -> None:
    r = httpx.post(daemon.base + API + "/calibrations", json={"dry_run": True}, headers=AUTH)
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    try:
        r = httpx.post(f"{daemon.base}{API}/calibrations/{run_id}/apply", json={},
                       headers=AUTH)
        assert r.status_code == 409 and r.json()["state"] == "dry_run", r.text
        p = subprocess.run([sys.executable, "-m", "uscald", "apply", run_id, "--url",
                            daemon.base, "--token", TOKEN], capture_output=True, text=True,
                           timeout=60, cwd=ROOT)
        assert p.returncode == EXIT_CONFLICT and "dry run" in p.stderr, p.stderr
    finally:
        httpx.post(f"{daemon.base}{API}/calibrations/{run_id}/cancel", json={},
                   headers=AUTH)


def test_a_401_says_how_to_give_the_token(daemon: Daemon) -> None:
    env = {k: v for k, v in os.environ.items() if k != "USCALD_API_TOKEN"}
    for args in (["--url", daemon.base], ["--url", daemon.base, "--token", "wrong"]):
        p = subprocess.run([sys.executable, "-m", "uscald", "status", *args],
                           capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
        assert p.returncode == EXIT_UNAUTHORIZED, p.stderr
        assert "--token" in p.stderr and "USCALD_API_TOKEN" in p.stderr, p.stderr
        if not Path("/etc/uscald/uscald.toml").exists():  # no config cited that is not there
            assert "/etc/uscald/uscald.toml" not in p.stderr, p.stderr


def test_the_openapi_states_every_refusal(daemon: Daemon) -> None:
    paths = httpx.get(daemon.base + "/openapi.json").json()["paths"]
    for path, ops in paths.items():
        for method, op in ops.items():
            codes = set(op["responses"])
            assert {"400", "405"} <= codes, (method, path, codes)
            if path != f"{API}/health" and path != "/metrics":
                assert {"401", "404", "409", "422"} <= codes, (method, path, codes)
            if method == "post":
                assert {"403", "413", "415"} <= codes, (method, path, codes)
    trigger = paths[f"{API}/calibrations"]["post"]["responses"]
    assert "dry_run" in trigger["422"]["description"]


def test_docs_load_nothing_from_elsewhere(daemon: Daemon) -> None:
    html = httpx.get(daemon.base + "/docs").text
    assert "cdn" not in html.lower() and "https://" not in html
    for asset in ("swagger-ui-bundle.js", "swagger-ui.css"):
        assert f'"/docs/assets/{asset}"' in html
        r = httpx.get(f"{daemon.base}/docs/assets/{asset}")
        assert r.status_code == 200 and len(r.content) > 10_000


def _serve(cfg: Path, *args: str, env: dict[str, str] | None = None
           ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "uscald", *args, "--config", str(cfg)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT,
                          env={"PATH": "/usr/bin:/bin", **(env or {})})


def test_a_token_file_others_can_read_is_refused(tmp_path: Path) -> None:
    tok = tmp_path / "token"
    tok.write_text(TOKEN + "\n")
    tok.chmod(0o644)
    cfg = tmp_path / "u.toml"
    cfg.write_text(f'[server]\ntoken_file = "{tok}"\n[state]\ndirectory = "{tmp_path}/s"\n')
    for cmd in ("serve", "check-config"):
        r = _serve(cfg, cmd)
        assert r.returncode == EXIT_USAGE, (cmd, r.stderr)
        assert "mode 0644" in r.stderr and f"`chmod 600 {tok}`" in r.stderr, r.stderr
        assert r.stderr.count("\n") == 1
    tok.chmod(0o600)
    assert _serve(cfg, "check-config").returncode == 0


def test_a_weak_token_is_refused(tmp_path: Path) -> None:
    cfg = tmp_path / "u.toml"
    cfg.write_text(f'[state]\ndirectory = "{tmp_path}/s"\n')
    for token in ("t", "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaa", "0123456789abcdefghi"):
        for cmd in ("serve", "check-config"):
            r = _serve(cfg, cmd, env={"USCALD_API_TOKEN": token})
            assert r.returncode == EXIT_USAGE, (token, cmd, r.stderr)
            assert "too weak" in r.stderr and "secrets.token_urlsafe" in r.stderr
    assert _serve(cfg, "check-config", env={"USCALD_API_TOKEN": TOKEN}).returncode == 0


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    cert, key = tmp / "cert.pem", tmp / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
                    "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1",
                    "-keyout", str(key), "-out", str(cert)], check=True,
                   capture_output=True, timeout=60)
    key.chmod(0o600)
    return cert, key


def test_a_token_is_made_when_none_is_configured_and_served_over_tls(
        tmp_path: Path, daemons: list[Daemon]) -> None:
    cert, key = _self_signed(tmp_path)
    port = free_port()
    state = tmp_path / "state"
    cfg = tmp_path / "tls.toml"
    cfg.write_text(f'[server]\nhost = "127.0.0.1"\nport = {port}\ntls_cert = "{cert}"\n'
                   f'tls_key = "{key}"\n[state]\ndirectory = "{state}"\n'
                   '[devices]\nmode = "embedded"\n')
    trust = ssl.create_default_context(cafile=cert)
    d = Daemon(cfg, port, env={"USCALD_API_TOKEN": ""})  # no token configured
    d.base = f"https://127.0.0.1:{port}"
    daemons.append(d)
    deadline = time.monotonic() + 120
    while True:  # wait_ready's, over https
        assert d.p.poll() is None, d.log.read_text()
        try:
            if httpx.get(d.base + API + "/health", verify=trust, timeout=1).is_success:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, d.log.read_text()
        time.sleep(0.2)
    made = state / "api-token"
    assert made.stat().st_mode & 0o777 == 0o600 and state.stat().st_mode & 0o777 == 0o700
    token = made.read_text().strip()
    assert len(token) >= 40
    log = d.log.read_text()
    assert log.count(token) == 1 and f"kept in {made}" in log  # said once, with where
    for f in state.iterdir():
        assert f.stat().st_mode & 0o077 == 0, f
    r = httpx.get(d.base + API + "/offsets", verify=trust)
    assert r.status_code == 401
    assert httpx.get(d.base + API + "/offsets", verify=trust,
                     headers={"Authorization": f"Bearer {token}"}).status_code == 200
    with pytest.raises(httpx.HTTPError):  # no clear text
        httpx.get(f"http://127.0.0.1:{port}{API}/health", timeout=5)
    # the CLI on this machine: https and the token from the config and the state directory
    env = {k: v for k, v in os.environ.items() if k != "USCALD_API_TOKEN"}
    p = subprocess.run([sys.executable, "-m", "uscald", "status", "--json", "--config",
                        str(cfg)], capture_output=True, text=True, timeout=60, cwd=ROOT,
                       env=env)
    assert p.returncode == 0, p.stderr
    out: dict[str, Any] = json.loads(p.stdout)
    assert out["url"] == d.base and out["health"]["status"] == "ok"
    # a second start keeps the token it made, and does not say it again
    d.stop()
    d2 = Daemon(cfg, port, env={"USCALD_API_TOKEN": ""}, log=tmp_path / "second.log")
    daemons.append(d2)
    deadline = time.monotonic() + 120
    while "listening on" not in d2.log.read_text():
        assert d2.p.poll() is None and time.monotonic() < deadline, d2.log.read_text()
        time.sleep(0.2)
    assert made.read_text().strip() == token and token not in d2.log.read_text()
