"""The daemon's client (`uscald.service.client`) and the loop-lag monitor, without a
daemon: where the CLI finds the daemon and its token, how answers and errors are read,
the event stream, and a blocked event loop measured."""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from conftest import eventually

from uscald.cli import EXIT_UNREACHABLE
from uscald.cli.common import ctrl_c_raises
from uscald.cli.daemon import CANCEL_WAIT_S, LOOK_S, _follow, client_exit
from uscald.config import ConfigError
from uscald.service.app import create_app
from uscald.service.client import (
    ClientError,
    DaemonClient,
    DaemonError,
    DaemonUnreachableError,
    resolve_target,
)
from uscald.service.daemon import LoopLagMonitor, warm_routes
from uscald.service.models import CalibrationRequest, RunOut
from uscald.service.settings import ServiceSettings

API = "/api/v1"


def test_target_from_flags_environment_and_config(tmp_path: Path) -> None:
    cfg = tmp_path / "u.toml"
    tok = tmp_path / "token"
    tok.write_text("from-file\n")
    cfg.write_text(f'[server]\nhost = "0.0.0.0"\nport = 8123\ntoken_file = "{tok}"\n')
    # the config's address (every address -> loopback) and its token file
    t = resolve_target(None, None, str(cfg), {})
    assert (t.url, t.token, t.source) == ("http://127.0.0.1:8123", "from-file", str(cfg))
    # USCALD_API_TOKEN beats the config's, --token beats both; --url beats the config
    assert resolve_target(None, None, str(cfg), {"USCALD_API_TOKEN": "env"}).token == "env"
    t = resolve_target("http://h:1/", "flag", str(cfg), {"USCALD_API_TOKEN": "env"})
    assert (t.url, t.token, t.source) == ("http://h:1", "flag", "--url")
    # the config's environment overrides, as `uscald serve` reads them
    t = resolve_target(None, None, str(cfg), {"USCALD_SERVER__PORT": "9001"})
    assert t.url == "http://127.0.0.1:9001"
    cfg.write_text('[server]\nhost = "::"\nport = 81\ntoken = "t"\n')
    assert resolve_target(None, None, str(cfg), {}).url == "http://[::1]:81"
    cfg.write_text('[server]\nhost = "::1"\nport = 82\n')
    assert resolve_target(None, None, str(cfg), {}).url == "http://[::1]:82"
    # --url and a token: no config is read at all (a missing one is no error)
    t = resolve_target("http://x:2", "k", str(tmp_path / "absent.toml"), {})
    assert t.url == "http://x:2"
    with pytest.raises(ConfigError, match=r"absent\.toml: cannot read"):
        resolve_target("http://x:2", None, str(tmp_path / "absent.toml"), {})
    cfg.write_text('[server]\nport = "eighty"\n')
    with pytest.raises(ConfigError, match=r"server\.port"):
        resolve_target(None, "k", str(cfg), {})


def _run(**kw: Any) -> dict[str, Any]:
    return {"id": "r1", "state": "running", "options": {"apply": "manual"},
            "created_at": 1.0, **kw}


def _client(handler: Any, token: str | None = "tok") -> DaemonClient:
    return DaemonClient("http://daemon:1", token, source="test",
                        transport=httpx.MockTransport(handler))


def test_requests_carry_the_token_and_answers_parse_into_the_shared_models() -> None:
    seen: list[httpx.Request] = []

    def handler(req: httpx.Request) -> httpx.Response:
        seen.append(req)
        if req.url.path == f"{API}/calibrations" and req.method == "POST":
            return httpx.Response(202, json={"id": "r1", "state": "queued",
                                             "location": f"{API}/calibrations/r1"})
        if req.url.path == f"{API}/calibrations":
            return httpx.Response(200, json=[_run(), _run(id="r0", state="succeeded")])
        return httpx.Response(200, json=_run(state="cancelled"))

    with _client(handler) as c:
        acc = c.trigger(CalibrationRequest(dry_run=True))
        assert acc.id == "r1" and acc.location.endswith("/r1")
        assert json.loads(seen[-1].content) == {"apply": "manual", "dry_run": True}
        rows = c.runs(limit=7)
        assert [r.id for r in rows] == ["r1", "r0"] and isinstance(rows[0], RunOut)
        assert seen[-1].url.params["limit"] == "7"
        assert c.cancel("r1").state == "cancelled"
        assert seen[-1].method == "POST" and seen[-1].url.path == f"{API}/calibrations/r1/cancel"
    assert all(r.headers["authorization"] == "Bearer tok" for r in seen)
    # no token: no Authorization header at all
    with _client(handler, token=None) as c:
        c.run("r1")
    assert "authorization" not in seen[-1].headers


@pytest.mark.parametrize(("path", "status", "text"), [
    ("conflict", 409, "http://daemon:1: 409 Conflict: run r1 is running: one run at a time"),
    ("plain", 502, "http://daemon:1: 502 Bad Gateway: Bad gateway"),
    ("empty", 503, "http://daemon:1: 503 Service Unavailable: Service Unavailable"),
])
def test_errors_are_one_line_with_the_daemons_message_and_status(path: str, status: int,
                                                                 text: str) -> None:
    bodies = {"conflict": httpx.Response(409, json={"message": "run r1 is running: one run "
                                                    "at a time", "state": "running"}),
              "plain": httpx.Response(502, text="Bad gateway\nsecond line"),
              "empty": httpx.Response(503)}
    with _client(lambda req: bodies[path]) as c, pytest.raises(DaemonError) as e:
        c.run(path)
    assert e.value.status == status and str(e.value) == text
    assert "\n" not in str(e.value)
    if path == "conflict":
        assert e.value.body["state"] == "running"


def test_an_answer_that_is_not_uscalds_is_named() -> None:
    with _client(lambda req: httpx.Response(200, json={"not": "a run"})) as c, \
            pytest.raises(ClientError, match=r"/api/v1/calibrations/x: not a uscald answer"):
        c.run("x")


def test_a_missing_report_route_is_told_from_a_missing_run() -> None:
    def handler(req: httpx.Request) -> httpx.Response:
        if "/gone/" in req.url.path:
            return httpx.Response(404, json={"message": "run gone: no such run"})
        return httpx.Response(404, json={"message": "Not Found"})  # no such route

    with _client(handler) as c:
        with pytest.raises(DaemonError, match="run gone: no such run"):
            c.report("gone")
        with pytest.raises(DaemonError, match="serves no reports"):
            c.report("r1")


def test_unreachable_says_where_and_how_to_start_it() -> None:
    def refuse(req: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("refused", request=req)

    def slow(req: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("slow", request=req)

    with _client(refuse) as c, pytest.raises(DaemonUnreachableError) as e:
        c.health()
    msg = str(e.value)
    assert msg.startswith("no daemon answers at http://daemon:1 (from test)")
    assert "systemctl start uscald" in msg and "uscald serve" in msg
    with _client(slow) as c, pytest.raises(DaemonUnreachableError, match="did not answer"):
        c.offsets()


def test_the_event_stream_is_read_to_its_end() -> None:
    body = ("event: state\ndata: {\"state\": \"running\"}\n\n"
            ": keep-alive\n\n"
            "event: progress\ndata: {\"phase\": \"coarse\", \"progress\": 0.25, "
            "\"message\": \"pose 1 of 9\"}\n\n"
            "event: end\ndata: {\"state\": \"succeeded\"}\n\n"
            "event: progress\ndata: {\"after\": \"the end\"}\n\n")

    def handler(req: httpx.Request) -> httpx.Response:
        assert req.url.path == f"{API}/calibrations/r1/events"
        return httpx.Response(200, text=body, headers={"content-type": "text/event-stream"})

    with _client(handler) as c:
        got = list(c.events("r1"))
    assert got == [("state", {"state": "running"}),
                   ("progress", {"phase": "coarse", "progress": 0.25,
                                 "message": "pose 1 of 9"}),
                   ("end", {"state": "succeeded"})]
    with _client(lambda req: httpx.Response(404, json={"message": "run r9: no such run"})
                 ) as c, pytest.raises(DaemonError, match="run r9: no such run"):
        list(c.events("r9"))


def test_ctrl_c_raises_in_a_cli_started_with_sigint_ignored_and_is_put_back() -> None:
    # a shell without job control starts `cmd &` with SIGINT ignored, and Python keeps that:
    # `uscald calibrate` started so never saw the operator's Ctrl-C (issue 21)
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with pytest.raises(KeyboardInterrupt), ctrl_c_raises():
            signal.raise_signal(signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


class _CtrlC(httpx.SyncByteStream):
    """A run's event stream on which the operator presses Ctrl-C after the first event."""

    def __iter__(self) -> Any:
        yield (b'event: progress\ndata: {"phase": "fine", "progress": 0.5, '
               b'"message": "pose 1 of 200"}\n\n')
        raise KeyboardInterrupt


def _ctrl_c_daemon(cancel: Any, **run: Any) -> tuple[DaemonClient, list[httpx.Request]]:
    seen: list[httpx.Request] = []

    def handler(req: httpx.Request) -> httpx.Response:
        seen.append(req)
        if req.url.path.endswith("/events"):
            return httpx.Response(200, stream=_CtrlC(),
                                  headers={"content-type": "text/event-stream"})
        if req.url.path.endswith("/cancel"):
            return cancel(req)  # type: ignore[no-any-return]
        return httpx.Response(200, json=_run(phase="fine", **run))

    return _client(handler), seen


def test_ctrl_c_cancels_the_run_and_waits_for_the_daemon_to_end_it(
        capsys: pytest.CaptureFixture[str]) -> None:
    c, seen = _ctrl_c_daemon(lambda req: httpx.Response(200, json=_run(state="cancelled")))
    with c:
        assert _follow(c, "r1").state == "cancelled"
    assert "uscald: interrupted: cancelling run r1 (the arm stops)" in capsys.readouterr().err
    post = [r for r in seen if r.method == "POST"]
    assert [r.url.path for r in post] == [f"{API}/calibrations/r1/cancel"]
    # the CLI's bound on the wait (docs/deploy.md), the request's own timeout
    assert post[0].extensions["timeout"]["read"] == CANCEL_WAIT_S


@pytest.mark.parametrize(("run", "where"), [
    ({"state": "running"}, "it is running (phase fine)"),
    # an apply's job (uscald apply): the run succeeded, its apply goes on
    ({"state": "succeeded", "applied": {"state": "running"}},
     "it is succeeded, its apply running (phase fine)"),
    ({"state": "cancelled"}, None),  # ended meanwhile: said as the daemon records it
])
def test_a_cancel_not_confirmed_in_time_says_where_the_run_stands(
        run: dict[str, Any], where: str | None) -> None:
    def slow(req: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("slow", request=req)

    c, seen = _ctrl_c_daemon(slow, **run)
    with c:
        if where is None:
            assert _follow(c, "r1").state == "cancelled"
            return
        with pytest.raises(DaemonUnreachableError) as e:
            _follow(c, "r1")
    msg = str(e.value)
    assert "did not answer in time" in msg and client_exit(e.value) == EXIT_UNREACHABLE
    assert (f"the cancel of run r1 is not confirmed after {CANCEL_WAIT_S:g} s; {where}; "
            "`uscald status` says when it has ended") in msg
    look = seen[-1]
    assert look.method == "GET" and look.extensions["timeout"]["read"] == LOOK_S


def test_loop_lag_monitor_measures_a_blocked_loop_and_what_blocked_it() -> None:
    async def main() -> tuple[Any, Any]:
        m = LoopLagMonitor()
        task = asyncio.create_task(m.run())

        async def sampled(more: int) -> None:
            # a state, not a window: the monitor's next samples taken (the stall's among
            # them), however late a busy machine lets it run
            n = m.snapshot().samples
            await eventually(lambda: m.snapshot().samples >= n + more, "the monitor's samples")

        await sampled(1)
        time.sleep(0.08)  # the loop held, but off the CPU (as when the machine is busy)
        await sampled(2)
        waited = m.snapshot()
        c0 = time.thread_time()
        while time.thread_time() - c0 < 0.08:  # the loop held computing, as a solver would
            pass
        await sampled(2)
        task.cancel()
        return waited, m.snapshot()

    waited, computed = asyncio.run(main())
    assert waited.interval_ms == 10.0
    assert waited.max_ms >= 70.0 and waited.over_20ms >= 1, waited
    # a wait, not our own blocking: the sleep is the stall's largest part, whatever a
    # busy machine adds (its CPU wait, lower bounds only: no wall-clock ceiling)
    assert waited.max_gil_wait_ms >= 40.0, waited
    assert waited.max_on_cpu_ms < waited.max_gil_wait_ms, waited
    assert computed.max_on_cpu_ms >= 70.0 and computed.max_ms >= computed.max_on_cpu_ms
    assert computed.over_20ms >= waited.over_20ms + 1
    for snap in (waited, computed):  # each second's parts, none longer than its stall
        assert len(snap.recent_max_ms) == len(snap.recent_gil_wait_max_ms)
        for total, *parts in zip(snap.recent_max_ms, snap.recent_on_cpu_max_ms,
                                 snap.recent_cpu_wait_max_ms, snap.recent_gil_wait_max_ms,
                                 strict=True):
            assert all(0.0 <= p <= total + 1e-9 for p in parts)


def test_loop_lag_monitor_tells_a_thread_holding_the_gil_from_computing_on_the_loop(
        ) -> None:
    """Another thread of the process running Python with a long switch interval: the
    loop's thread waits for the interpreter's lock, off the CPU."""
    async def main() -> Any:
        m = LoopLagMonitor()
        task = asyncio.create_task(m.run())
        await asyncio.sleep(0.05)

        def hold_the_gil() -> None:
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < 0.3:
                pass

        before = sys.getswitchinterval()
        sys.setswitchinterval(0.1)  # the holder keeps the lock ~100 ms at a time
        try:
            holder = threading.Thread(target=hold_the_gil)
            holder.start()
            await asyncio.sleep(0.35)
            holder.join()
        finally:
            sys.setswitchinterval(before)
        await asyncio.sleep(0.03)
        task.cancel()
        return m.snapshot()

    snap = asyncio.run(main())
    assert snap.max_ms >= 50.0, snap
    assert snap.max_gil_wait_ms >= 40.0, snap
    # the loop itself computed nothing: its stall is the lock's wait, not its own CPU
    assert snap.max_on_cpu_ms < snap.max_gil_wait_ms, snap


async def test_the_routes_are_warmed_before_serving_without_being_counted(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """warm_routes: one in-process request straight to the router, answered 404 by it
    (no endpoint run, no middleware: the metrics do not count it, nothing is audited)."""
    app = create_app(ServiceSettings.model_validate(
        {"state": {"directory": str(tmp_path / "state")}}))
    with caplog.at_level(logging.WARNING, logger="uscald.service.daemon"):
        await warm_routes(app)
    assert "warming the routes" not in caplog.text  # it answered 404 and raised nothing
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                 base_url="http://127.0.0.1") as c:
        before = (await c.get("/metrics")).text
        assert (await c.get("/api/v1/health")).status_code == 200
        after = (await c.get("/metrics")).text
    assert "uscald_http_requests_total{" not in before  # the warm-up was not counted
    assert 'route="/api/v1/health",status="200"} 1.0' in after  # a real request is


def test_anyio_s_backend_is_imported_before_serving() -> None:
    """warm_anyio: the imports of anyio's asyncio backend (starlette's first streaming
    response, a run's event stream: ~11-14 ms on the loop) done before the socket
    listens. In a fresh interpreter: pytest's own plugins may have imported it here."""
    script = ("import asyncio, sys\n"
              "import uscald.service.daemon as d\n"
              "backend = 'anyio._backends._asyncio'\n"
              "print(backend in sys.modules)\n"
              "asyncio.run(d.warm_anyio())\n"
              "print(backend in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False", "True"]


TOKEN = "s3cret-Token-of-the-daemon"


@pytest.mark.parametrize("given", [
    TOKEN + "x", TOKEN[:-1], "x" + TOKEN, TOKEN[1:], TOKEN.swapcase(), TOKEN.upper(),
    TOKEN[:-1] + TOKEN[-1].upper(), TOKEN[:4] + "-WRONG", TOKEN + " " + TOKEN, "",
], ids=["suffix-added", "suffix-cut", "prefix-added", "prefix-cut", "swapcase", "upper",
        "last-letter-case", "first-4-bytes", "twice", "empty"])
async def test_only_the_whole_token_byte_for_byte_is_authorized(tmp_path: Path, given: str) -> None:
    """Through the real app: a token that differs from the daemon's by a suffix, a
    prefix or a letter's case is refused 401; the daemon's own passes authorization
    (and reaches the runner, absent here)."""
    app = create_app(ServiceSettings.model_validate(
        {"state": {"directory": str(tmp_path / "state")}, "server": {"token": TOKEN}}))
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                 base_url="http://127.0.0.1") as c:
        wrong = await c.get("/api/v1/calibrations", headers={"Authorization": f"Bearer {given}"})
        right = await c.get("/api/v1/calibrations", headers={"Authorization": f"Bearer {TOKEN}"})
    assert wrong.status_code == 401, (given, wrong.text)
    assert wrong.json()["field"] == "Authorization"
    if given:  # a token given and not the daemon's: said so, not "missing"
        assert "token" in wrong.json()["message"] and "missing" not in wrong.json()["message"]
    # authorized: on to the runner (absent: the app was not started)
    assert right.status_code != 401 and "devices are not connected yet" in right.text


@pytest.mark.parametrize("header", [
    None, "", "Bearer", "Bearer ", TOKEN, "Basic " + TOKEN, "Token " + TOKEN,
    "Bearer" + TOKEN,
], ids=["no-header", "empty", "scheme-alone", "scheme-and-space", "token-alone",
        "basic-scheme", "token-scheme", "no-space"])
async def test_the_token_under_another_scheme_or_none_is_refused(tmp_path: Path,
                                                                 header: str | None) -> None:
    """Only the Bearer scheme carries the token: the daemon's own token under another
    scheme, or without one, and a request without the header at all are refused 401
    (never a 500), saying what to send."""
    app = create_app(ServiceSettings.model_validate(
        {"state": {"directory": str(tmp_path / "state")}, "server": {"token": TOKEN}}))
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                 base_url="http://127.0.0.1") as c:
        r = await c.get("/api/v1/calibrations",
                        headers={} if header is None else {"Authorization": header})
    assert r.status_code == 401, (header, r.text)
    assert r.headers["www-authenticate"] == "Bearer"
    assert r.json()["field"] == "Authorization"
    assert "Authorization: Bearer <token>" in r.json()["message"], r.text


@pytest.mark.parametrize("header", ["bearer " + TOKEN, "BEARER " + TOKEN, "Bearer  " + TOKEN,
                                    "Bearer " + TOKEN + " "],
                         ids=["lower-case-scheme", "upper-case-scheme", "two-spaces",
                              "trailing-space"])
async def test_the_scheme_in_any_case_and_spaces_after_it_are_the_standards(
        tmp_path: Path, header: str) -> None:
    """RFC 7235: the scheme's name is case-insensitive; RFC 6750: one or more spaces
    after it (`"Bearer" 1*SP b64token`). A client that sends either is authorized."""
    app = create_app(ServiceSettings.model_validate(
        {"state": {"directory": str(tmp_path / "state")}, "server": {"token": TOKEN}}))
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                 base_url="http://127.0.0.1") as c:
        r = await c.get("/api/v1/calibrations", headers={"Authorization": header})
    assert r.status_code != 401 and "devices are not connected yet" in r.text, r.text


@pytest.mark.parametrize("client", [("10.1.2.3", 50123), None], ids=["peer", "no-peer"])
def test_who_the_audit_records_is_the_token_at_the_peers_address(
        client: tuple[str, int] | None) -> None:
    """An authorized request's who (the audit log's column, request.state.who) names the
    token and the address it came from; "?" where the server knows none (a Unix socket)."""
    from starlette.requests import Request

    from uscald.service.app import _authorized

    request = Request({"type": "http", "method": "GET", "path": "/", "client": client,
                       "headers": [(b"authorization", f"Bearer {TOKEN}".encode())]})
    who = _authorized(request, TOKEN)
    assert who == request.state.who == ("token@10.1.2.3" if client else "token@?")


async def test_a_subscriber_joining_mid_run_gets_the_current_phase_first() -> None:
    """The event bus replays where the run is to a late subscriber: a client waiting for
    the arm to move never misses a phase that began before it connected."""
    from uscald.service.runner import ActiveRun

    run = ActiveRun("r1", {}, "test", 0.0)
    early: asyncio.Queue[Any] = asyncio.Queue()
    run.subscribers.append(early)
    assert early.empty()  # no phase yet: nothing to replay
    run.phase, run.progress, run.message = "coarse", 0.25, "coarse pose 3 of 9"
    run.publish("progress", {"phase": "coarse", "progress": 0.25,
                             "message": "coarse pose 3 of 9"})
    late: asyncio.Queue[Any] = asyncio.Queue()
    run.subscribers.append(late)
    replayed = {"event": "progress", "data": {"phase": "coarse", "progress": 0.25,
                                              "message": "coarse pose 3 of 9"}}
    assert late.get_nowait() == replayed and late.empty()
    assert early.get_nowait() == replayed and early.empty()  # live, once
    run.publish("observation", {"index": 4})
    assert late.get_nowait() == early.get_nowait() == {"event": "observation",
                                                       "data": {"index": 4}}
    run.subscribers.remove(late)
    assert run.subscribers == [early]
