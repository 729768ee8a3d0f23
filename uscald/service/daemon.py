"""`uscald serve`: uvicorn in the same asyncio loop as the device tasks, and systemd's
notify protocol: READY=1 once the devices answered (the lifespan) and the HTTP socket
listens, WATCHDOG=1 from a loop that proves the device links alive, STOPPING=1 on
SIGTERM/SIGINT, which also ends a running calibration as cancelled (the arm stopped)."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import gc
import logging
import os
import socket
import time
import types
from collections.abc import Callable
from typing import Any

import anyio
import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from uscald.config import ConfigError
from uscald.service.app import API, create_app
from uscald.service.lock import state_lock
from uscald.service.models import LoopLag
from uscald.service.runner import Runner
from uscald.service.sdnotify import notify, watchdog_interval_s
from uscald.service.settings import ServiceSettings

log = logging.getLogger("uscald.service.daemon")


# USCALD_LOOP_LAG_MONITOR=1: measure how long the event loop is blocked (benchmarks)
LOOP_LAG_ENV = "USCALD_LOOP_LAG_MONITOR"
_LAG_INTERVAL_S = 0.010
_LAG_LOG_S = 0.020  # a stall past this is logged as it happens


def _run_queue_s() -> Callable[[], float] | None:
    """The loop thread's time spent runnable but waiting for a CPU (Linux schedstat's
    second field, ns) as a reader bound to the calling thread; None where unavailable."""
    try:
        fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
    except OSError:
        return None

    def read() -> float:
        return int(os.pread(fd, 128, 0).split()[1]) * 1e-9

    try:
        read()
    except (OSError, IndexError, ValueError):
        os.close(fd)
        return None
    return read


class LoopLagMonitor:
    """A task that sleeps 10 ms and records how late it woke: the longest time any
    callback held the loop (solver, plotting and SQLite belong off it). Seen in
    /api/v1/health's `loop_lag` and as a warning line per stall over 20 ms.

    A stall is split, over the sleep, into the loop thread's own CPU time (computing on
    the loop: a blocking call of ours), its time runnable but waiting for a CPU (the
    machine's cores taken: other processes, or our worker threads), and the rest, off
    the CPU and not runnable: waiting for the interpreter's lock that another thread
    holds (the solver's), or a blocking call; in a virtual machine also the time its
    host took the CPU from it (steal), which the guest's scheduler does not see."""

    def __init__(self, keep_s: int = 120) -> None:
        self.samples = 0
        self.max_s = 0.0
        self.max_on_cpu_s = 0.0
        self.max_cpu_wait_s = 0.0
        self.max_gil_wait_s = 0.0
        self.over = 0
        # per whole second, its longest stall and the longest of each part: a benchmark
        # reads its load's window without the start-up's stalls
        self.per_second: collections.deque[tuple[float, float, float, float]] = (
            collections.deque(maxlen=keep_s))
        self._second = int(time.monotonic())
        self._second_max = (0.0, 0.0, 0.0, 0.0)

    def snapshot(self) -> LoopLag:
        ms = [[v * 1e3 for v in col] for col in zip(*self.per_second, strict=True)] or [
            [], [], [], []]
        return LoopLag(interval_ms=_LAG_INTERVAL_S * 1e3, samples=self.samples,
                       max_ms=self.max_s * 1e3, max_on_cpu_ms=self.max_on_cpu_s * 1e3,
                       max_cpu_wait_ms=self.max_cpu_wait_s * 1e3,
                       max_gil_wait_ms=self.max_gil_wait_s * 1e3, over_20ms=self.over,
                       recent_max_ms=ms[0], recent_on_cpu_max_ms=ms[1],
                       recent_cpu_wait_max_ms=ms[2], recent_gil_wait_max_ms=ms[3])

    async def run(self) -> None:
        run_queue = _run_queue_s() or (lambda: 0.0)
        while True:
            t0, c0, r0 = time.perf_counter(), time.thread_time(), run_queue()
            await asyncio.sleep(_LAG_INTERVAL_S)
            lag = max(0.0, time.perf_counter() - t0 - _LAG_INTERVAL_S)
            on_cpu = min(lag, time.thread_time() - c0)
            cpu_wait = min(lag - on_cpu, run_queue() - r0)
            gil_wait = lag - on_cpu - cpu_wait
            self.samples += 1
            self.max_s = max(self.max_s, lag)
            self.max_on_cpu_s = max(self.max_on_cpu_s, on_cpu)
            self.max_cpu_wait_s = max(self.max_cpu_wait_s, cpu_wait)
            self.max_gil_wait_s = max(self.max_gil_wait_s, gil_wait)
            second = int(time.monotonic())
            if second != self._second:
                self.per_second.append(self._second_max)
                self._second, self._second_max = second, (0.0, 0.0, 0.0, 0.0)
            self._second_max = tuple(  # type: ignore[assignment]
                max(m, v) for m, v in zip(self._second_max, (lag, on_cpu, cpu_wait, gil_wait),
                                          strict=True))
            if lag > _LAG_LOG_S:
                self.over += 1
                log.warning("event loop blocked %.1f ms (%.1f ms of it computing on the "
                            "loop, %.1f ms waiting for a CPU, %.1f ms off the CPU: the "
                            "GIL, or a VM's CPU taken by its host)", lag * 1e3,
                            on_cpu * 1e3, cpu_wait * 1e3, gil_wait * 1e3)


async def warm_routes(app: Any) -> None:
    """FastAPI builds a router's routes (their fields, validators) at the first request
    that reaches it: ~25-35 ms computing on the loop, which came as the first stall after
    "listening". Here, before the lifespan and the socket, one in-process request for a
    path under /api/v1 that no route serves, straight to the app's router: matching it
    builds every route, and it runs no endpoint and no middleware (not counted in the
    metrics, not audited). Its 404 is the router's own (no "app" in the scope)."""
    path = f"{API}/"
    scope: dict[str, Any] = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET",
        "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"",
        "root_path": "", "headers": [], "client": ("127.0.0.1", 0), "server": None}
    status: list[int] = []

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: dict[str, Any]) -> None:
        if message["type"] == "http.response.start":
            status.append(message["status"])

    try:
        await app.router(scope, receive, send)
    except Exception as exc:  # only a warm-up: the daemon starts without it
        log.warning("warming the routes failed: %s: %s", type(exc).__name__, exc)
        return
    if status != [404]:
        log.warning("warming the routes: GET %s answered %s, not 404", path, status)


async def warm_anyio() -> None:
    """anyio imports its asyncio backend (and its sockets, streams and TLS modules) at
    its first task group: starlette's first streaming response (a run's event stream)
    took ~11-14 ms of computing on the loop for those imports, the longest stall of a
    run under load (benchmarks/service_load.py). One empty task group here, before the
    socket listens."""
    async with anyio.create_task_group():
        pass


class _HeaderTimeout:
    """A connection that has not sent a request's headers `header_timeout_s` after it
    opened (or after its last response) is closed: uvicorn's keep-alive timeout ends an
    idle connection, not one that sends a header line and then nothing (200 such held
    200 of the daemon's connections for good)."""

    header_timeout_s = 10.0
    _header_timer: asyncio.TimerHandle | None = None
    loop: asyncio.AbstractEventLoop
    transport: asyncio.Transport

    def _arm(self) -> None:
        self._disarm()
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._expired)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _expired(self) -> None:
        self._header_timer = None
        if not self.transport.is_closing():
            self.transport.close()


class _H11(_HeaderTimeout, H11Protocol):
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def handle_events(self) -> None:
        super().handle_events()
        if self.conn.their_state is not h11.IDLE:  # a request's headers are in
            self._disarm()

    def on_response_complete(self) -> None:
        self._arm()  # for the next request's headers
        super().on_response_complete()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)


def _protocol(parser: str, header_timeout_s: float) -> type[asyncio.Protocol]:
    """uvicorn's HTTP protocol with the header timeout: httptools' where it is installed
    (and not turned off), else h11's."""
    base: type[asyncio.Protocol] = _H11
    if parser != "h11":
        try:
            from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
        except ImportError:
            if parser == "httptools":
                raise ConfigError("server.http_parser 'httptools': the httptools package "
                                  "is not installed") from None
        else:
            class _HttpTools(_HeaderTimeout, HttpToolsProtocol):
                def connection_made(  # type: ignore[override]
                        self, transport: asyncio.Transport) -> None:
                    super().connection_made(transport)
                    self._arm()

                def on_headers_complete(self) -> None:
                    self._disarm()
                    super().on_headers_complete()

                def on_response_complete(self) -> None:
                    if not self.pipeline:  # a pipelined request's headers are in
                        self._arm()
                    super().on_response_complete()

                def connection_lost(self, exc: Exception | None) -> None:
                    self._disarm()
                    super().connection_lost(exc)

            base = _HttpTools
    return type(base.__name__, (base,), {"header_timeout_s": header_timeout_s})


def _private_state(settings: ServiceSettings) -> None:
    """Everything the daemon writes is its user's only (the history, the token, the
    emulated controller's data): umask 077, and a state directory made 0700."""
    os.umask(0o077)
    d = settings.state_directory()
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    with contextlib.suppress(OSError):  # not ours to change (systemd's StateDirectory=)
        if d.stat().st_uid == os.getuid():
            d.chmod(0o700)


class _Server(uvicorn.Server):
    def __init__(self, config: uvicorn.Config, app: Any) -> None:
        super().__init__(config)
        self.app = app
        self.watchdog: asyncio.Task[None] | None = None
        self.stopping: asyncio.Task[None] | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.lag_task: asyncio.Task[None] | None = None

    def runner(self) -> Runner | None:
        r: Runner | None = self.app.state.runner
        return r

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        self.loop = asyncio.get_running_loop()
        if self.loop.get_debug():
            # PYTHONASYNCIODEBUG=1: asyncio logs the handle of each callback that holds
            # the loop past what the lag monitor warns of (finding a stall's cause)
            self.loop.slow_callback_duration = _LAG_LOG_S
        if os.environ.get(LOOP_LAG_ENV, "") not in ("", "0"):
            monitor = LoopLagMonitor()
            self.app.state.loop_lag = monitor
            self.lag_task = asyncio.create_task(monitor.run(), name="loop-lag")
        await warm_routes(self.app)
        await warm_anyio()
        # What the imports and the app made (numpy, scipy, pydantic, FastAPI's routes) out
        # of the cyclic collector's reach: a full collection walked it all, 63-87 ms on
        # the loop about once a minute (benchmarks/service_load.py; py-spy showed the loop
        # thread held inside a trivial call). Collected once here, before the socket listens.
        gc.collect()
        gc.freeze()
        await super().startup(sockets)
        if self.started and not self.should_exit:
            gc.freeze()  # and what the lifespan made (the device clients): no walk, a splice
            port = self.servers[0].sockets[0].getsockname()[1] if self.servers else None
            log.info("listening on %s:%s", self.config.host, port)
            notify(f"READY=1\nSTATUS=serving on {self.config.host}:{port}")
            self.watchdog = asyncio.create_task(self._watchdog(), name="watchdog")

    async def _watchdog(self) -> None:
        interval = watchdog_interval_s()
        settings: ServiceSettings = self.app.state.settings
        every = interval if interval is not None else settings.devices.check_interval_s
        while not self.should_exit:
            r = self.runner()
            alive = r is not None and await r.check_links(timeout_s=max(min(every, 2.0), 0.5))
            if alive and interval is not None:
                notify("WATCHDOG=1")
            await asyncio.sleep(every)

    def handle_exit(self, sig: int, frame: types.FrameType | None) -> None:
        # Not recorded for re-raising after the shutdown: a stop by signal is a clean exit.
        if self.should_exit:
            self.force_exit = True
            return
        notify("STOPPING=1")
        log.info("signal %d: stopping (any motion stopped, a running calibration "
                 "cancelled)", sig)
        self.should_exit = True
        r = self.runner()
        if r is not None and self.loop is not None:
            self.loop.call_soon_threadsafe(self._stop_runner, r)

    def _stop_runner(self, r: Runner) -> None:
        self.stopping = asyncio.create_task(r.shutdown(), name="stop-runner")

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        for task in (self.watchdog, self.lag_task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        await super().shutdown(sockets)


async def serve(settings: ServiceSettings) -> int:
    """The daemon, holding its state directory's lock from before the history is
    opened to after it is closed (a second daemon there: StateLockedError, nothing
    changed)."""
    problems = settings.serving_problems()
    if problems:
        raise ConfigError(f"{len(problems)} error{'s' if len(problems) > 1 else ''}: "
                          + "; ".join(problems))
    _private_state(settings)
    with state_lock(settings.state_directory()):
        return await _serve(settings)


async def _serve(settings: ServiceSettings) -> int:
    app = create_app(settings)
    s = settings.server
    trusted = [str(n) for n in s.trusted_proxies]
    config = uvicorn.Config(
        app, host=s.host, port=s.port, log_config=None, lifespan="on", access_log=False,
        timeout_graceful_shutdown=int(s.graceful_shutdown_s),
        http=_protocol(s.http_parser, s.header_timeout_s),
        limit_concurrency=s.limit_concurrency, timeout_keep_alive=s.timeout_keep_alive_s,
        # X-Forwarded-For only from a configured proxy (uvicorn trusts loopback's)
        proxy_headers=bool(trusted), forwarded_allow_ips=trusted or None,
        ssl_certfile=None if s.tls_cert is None else str(s.tls_cert),
        ssl_keyfile=None if s.tls_key is None else str(s.tls_key))
    server = _Server(config, app)

    def one_line(record: logging.LogRecord) -> bool:
        # a start that failed was said in one line (the lifespan); not again as a trace
        return not (app.state.startup_error and str(record.msg).startswith("Traceback"))

    logging.getLogger("uvicorn.error").addFilter(one_line)
    await server.serve()
    return 0 if server.started else 1
