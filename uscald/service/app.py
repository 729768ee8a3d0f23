"""The FastAPI app factory and its lifespan: the REST API (/api/v1, OpenAPI at /docs)."""


import asyncio
import contextlib
import functools
import json
import logging
import math
import secrets
import time
from collections.abc import AsyncIterator, Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict
from starlette.exceptions import HTTPException as StarletteHTTPException

from uscald import __version__
from uscald.calibration import (
    CellDevices,
    DeviceEndpoints,
    close_devices,
    open_devices,
)
from uscald.config import load_cell, load_robot
from uscald.errors import UscaldError
from uscald.service.checks import Checker
from uscald.service.children import Worker
from uscald.service.guard import MAX_BODY_BYTES, Guard, allowed_methods
from uscald.service.metrics import MeasureRequests, Metrics
from uscald.service.models import (
    Accepted,
    ApplyRequest,
    CalibrationRequest,
    CheckOut,
    CheckRequest,
    CorrectionOut,
    DeviceOut,
    DevicesOut,
    ErrorOut,
    Health,
    RestoreRequest,
    RollbackRequest,
    RunOut,
)
from uscald.service.page import render_page
from uscald.service.products import add_product_routes
from uscald.service.report import offsets_history_svg, render_check_report, render_report
from uscald.service.runner import (
    ACTIVE,
    DEVICES,
    ConflictError,
    InvalidError,
    Runner,
    ServiceError,
)
from uscald.service.settings import ServiceSettings
from uscald.service.store import Store

log = logging.getLogger("uscald.service")

API = "/api/v1"


_BRIEF = ("offsets_deg", "offset_sigma_deg", "proposed_correction_deg")


def _run_out(row: dict[str, Any]) -> RunOut:
    return RunOut(**{k: row[k] for k in RunOut.model_fields if k in row})


def _error(status: int, message: str, **context: Any) -> JSONResponse:
    return JSONResponse({"message": message, **context}, status_code=status)


# The report loads nothing and runs nothing: its own policy says so to the browser.
REPORT_CSP = ("default-src 'none'; style-src 'unsafe-inline'; img-src data:; "
              "base-uri 'none'; form-action 'none'")


class CancelRequest(BaseModel):
    """A cancel takes no options: its body is {} (every POST carries JSON)."""

    model_config = ConfigDict(extra="forbid")


def _said_if_failed(task: asyncio.Task[Any]) -> None:
    """A background task's failure in the log (nobody awaits it)."""
    if not task.cancelled() and task.exception() is not None:
        log.warning("%s failed: %s", task.get_name(), task.exception())


def _sse(event: str, data: Any) -> str:
    return f"event: {event}\ndata: {json.dumps(data)}\n\n"


# ---------------------------------------------------------------- the factory
async def _start_devices(settings: ServiceSettings, app: FastAPI) -> tuple[DeviceEndpoints, Any]:
    """The device endpoints; in the embedded mode, the emulated cell started here first
    (and handed back as the thing to close), whose endpoints are then used exactly as an
    external `uscald sim`'s."""
    d = settings.devices
    if d.mode == "embedded":
        import numpy as np

        from uscald.service.embedded import EmbeddedCell, emulated_cell

        cell, robot = app.state.cell, app.state.robot
        e = d.emulated
        # in a child process of its own (uscald.service.embedded): the emulators' physics
        # off the daemon's loop and its interpreter lock; the bus is the host's choice
        emu = EmbeddedCell(functools.partial(
            emulated_cell, robot, cell, e.seed, noise=e.noise, model=e.model_errors,
            physics=e.physics, can_node=d.digitizer.node,
            offsets_deg=None if e.offsets_deg is None else np.array(e.offsets_deg),
            time_scale=1.0 if e.real_time else 0.0,
            # as the VAL3 application keeps its data on the controller's
            # disk: a persisted correction survives the daemon's restart
            controller_data=settings.state_directory() / "emulated-controller.json"))
        ends = await emu.start()
        log.info("embedded emulated cell (seed %d, in a %s) on %s", e.seed, emu.hosted_in,
                 ends.as_dict())
        return DeviceEndpoints.of(ends.as_dict()), emu
    dig = d.digitizer
    opts = (("port", dig.port),) if dig.port is not None else ()
    return DeviceEndpoints(d.controller.host, d.controller.motion_port, d.controller.state_port,
                           d.pulser.url, dig.interface, dig.channel, opts, dig.node), None


def create_app(settings: ServiceSettings) -> FastAPI:
    """The daemon's app for `settings` (no global state: everything hangs off app.state).
    Loads the cell and robot now (a ConfigError is raised here) and the token (the
    configured one, else the one made at the first start: there is always one); the
    lifespan opens the store and the devices."""
    cell = load_cell(settings.cell.config)
    robot = load_robot(settings.cell.robot or cell.robot)
    token = settings.serving_token()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = Store(settings.state.directory)
        cut = await store.open()
        for run_id in cut:
            log.warning("run %s was cut short at the last stop: marked interrupted", run_id)
        cut_applies = await store.unchecked_applies()
        for row in cut_applies:
            log.warning("the apply of run %s was cut short at a stop: the controller's "
                        "correction is judged once the devices answer", row["id"])
        emu = None
        devices: CellDevices | None = None

        async def close() -> None:
            checker_ = getattr(app.state, "checker", None)
            if checker_ is not None:
                await checker_.stop()
            runner_ = getattr(app.state, "runner", None)
            if runner_ is not None:
                await runner_.shutdown()
            if devices is not None:
                await close_devices(devices)
            if emu is not None:
                await emu.close()
            renderer.close()
            compute.close()
            await store.close()
            log.info("stopped")

        try:
            ends, emu = await _start_devices(settings, app)
            devices = await open_devices(robot, ends)
            runner = Runner(settings, robot, cell, devices, store, offload=compute.run)
            # (before the link check's first read of the correction: the watch judges an
            # apply's unverified write as such)
            runner.load_cut_short(cut_applies)
            if not await runner.check_links():
                raise ServiceError(f"the devices do not answer: {runner.links_problem}")
            c = await runner.read_correction()
            log.info("devices answer; the controller holds correction version %d %s",
                     c.version, list(c.values_deg))
            await runner.recover_applies()
            runner.ended["interrupted"] += len(cut)
            app.state.runner = runner
            checker = Checker(runner)
            await checker.load()
            app.state.checker = checker
            checker.start_schedule()
        except (UscaldError, ServiceError, ValueError, OSError) as exc:
            # an apply cut short stays to judge (its record `unchecked`): said with why
            app.state.startup_error = str(exc) + "".join(
                f"; the apply of run {row['id']} was cut short at a stop, not judged: the "
                "controller may hold its correction unverified, not saved (uscald "
                "correction)" for row in cut_applies)
            log.error("cannot start: %s", app.state.startup_error)
            await close()
            raise
        # The history drawn now, in the background: the renderer's process started and
        # matplotlib imported (seconds) before the status page first asks for the plot
        drawing = asyncio.create_task(history_svg(runner), name="history-at-start")
        drawing.add_done_callback(_said_if_failed)
        history_cache["drawing"] = drawing
        try:
            yield
        finally:
            drawing.cancel()
            await close()

    app = FastAPI(title="uscald", version=__version__, lifespan=lifespan, docs_url=None,
                  redoc_url=None,
                  description="Calibration daemon of robotic ultrasonic testing cells. "
                  "Every route but /health and /metrics takes the bearer token; every "
                  "POST a JSON body (at most 64 KiB).")
    app.state.settings = settings
    app.state.cell = cell
    app.state.robot = robot
    app.state.runner = None
    app.state.checker = None
    app.state.startup_error = None
    app.state.loop_lag = None

    @app.exception_handler(ServiceError)
    async def _service_error(_r: Request, exc: ServiceError) -> JSONResponse:
        return _error(exc.status, exc.message, **exc.context)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        r = _error(exc.status_code, str(exc.detail))
        if exc.status_code == 405:
            r.headers["Allow"] = ", ".join(sorted(allowed_methods(app.router.routes,
                                                                  request.scope)))
        return r

    @app.exception_handler(RequestValidationError)
    async def _invalid(_r: Request, exc: RequestValidationError) -> JSONResponse:
        errors = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e["loc"] if x != "body") or "body"
            errors.append({"field": loc, "message": e["msg"]})
        msg = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
        return _error(422, msg, errors=errors)

    # inside the audit (its refusals are audited, rate-limited) and the metrics
    app.add_middleware(Guard, allowed=frozenset(settings.server.allowed_hosts)
                       | ({settings.server.host.lower()} if settings.server.host else set()),
                       router=app.router)
    app.add_middleware(_Audit, app_of=app)
    metrics = Metrics(lambda: app.state.runner, lambda: app.state.checker)
    app.state.metrics = metrics
    app.add_middleware(MeasureRequests, metrics=metrics)
    # The figures (report, history plot) in a worker process of their own, one at a
    # time. Not a thread: matplotlib holds the interpreter's lock for long stretches, and
    # in a thread of the daemon a render delayed its other requests by hundreds of ms
    # (benchmarks/report_render.py); a burst of report requests queues, it does not take
    # both cores from the device links and the solver. Niced below the procedure's
    # worker: the device links, then the solver, then a picture.
    renderer = Worker("uscald-render", niceness=10)
    # the procedure's fits, plans and inverse kinematics (uscald.offload)
    compute = Worker("uscald-compute", niceness=5)
    history_cache: dict[str, Any] = {"key": None, "svg": "", "drawing": None}

    async def history_svg(runner: Runner) -> str:
        """The offsets-history plot, drawn again only when a run succeeded or a version
        was seen since it was last drawn (what it draws: a run that failed or was
        cancelled changes nothing in it); the one drawn at the start first waited for."""
        drawing = history_cache["drawing"]
        if drawing not in (None, asyncio.current_task()) and not drawing.done():
            with contextlib.suppress(Exception):
                await asyncio.shield(drawing)
        rows = await runner.store.list_runs(200)
        seen = await runner.store.corrections()
        key = json.dumps([r["id"] for r in rows if r["state"] == "succeeded"]
                         + [s["version"] for s in seen])
        if history_cache["key"] != key:
            history_cache["svg"] = await renderer.run(offsets_history_svg, rows, seen)
            history_cache["key"] = key
        return str(history_cache["svg"])

    # async (as runner_of): FastAPI runs a plain-def dependency in a worker thread, a
    # thread hop per request that stalls the loop when the machine is busy
    async def authorized(request: Request) -> str:
        return _authorized(request, token)

    Who = Annotated[str, Depends(authorized)]

    async def runner_of() -> Runner:
        r: Runner | None = app.state.runner
        if r is None:
            raise ServiceError("the daemon is starting: the devices are not connected yet")
        return r

    R = Annotated[Runner, Depends(runner_of)]

    async def checker_of() -> Checker:
        c: Checker | None = app.state.checker
        if c is None:
            raise ServiceError("the daemon is starting: the devices are not connected yet")
        return c

    C = Annotated[Checker, Depends(checker_of)]
    # the errors as the handlers above send them (not FastAPI's default 422 body)
    def described(*pairs: tuple[int, str]) -> dict[int | str, dict[str, Any]]:
        return {s: {"model": ErrorOut, "description": d} for s, d in pairs}

    host_error = (400, "a malformed request, a Host that is not one of the daemon's "
                  "names, or the daemon is starting")
    errors = described(
        host_error, (401, "no or a wrong bearer token"), (404, "no such run or version"),
        (405, "not a method of this path (Allow names them)"),
        (409, "not in this state (another run active, not succeeded, a dry run, ...)"),
        (422, "a field at fault"),
        (502, "a correction write not read back as written (restored)"),
        (503, "the controller does not answer"))
    # an HTML route's refusals are JSON all the same (FastAPI would document them in the
    # route's own media type)
    html_errors = {s: {"description": r["description"], "content": {"application/json": {
        "schema": {"$ref": "#/components/schemas/ErrorOut"}}}} for s, r in errors.items()}
    # what a POST may be refused with besides
    posting = described(
        (403, "from another site's page (Origin)"),
        (413, f"a body over {MAX_BODY_BYTES} bytes (not read; the connection closed)"),
        (415, "not a JSON body (Content-Type: application/json)"))
    api = APIRouter(prefix=API, responses=errors)

    @api.get("/health", response_model=Health)
    async def health() -> Health:
        r: Runner | None = app.state.runner
        lag = app.state.loop_lag  # uscald.service.daemon's monitor, when turned on
        loop_lag = None if lag is None else lag.snapshot()
        if r is None:
            return Health(status="starting", version=__version__, devices_ok=None,
                          devices_checked_at=None, devices_problem=None, active_run=None,
                          loop_lag=loop_lag)
        ok = r.links_ok and r.watch.alarm is None
        return Health(status="ok" if ok else "degraded", version=__version__,
                      devices_ok=r.links_ok, devices_checked_at=r.links_checked_at,
                      devices_problem=r.links_problem,
                      active_run=None if r.active is None else r.active.id,
                      loop_lag=loop_lag, correction_alarm=r.watch.alarm)

    @api.post("/calibrations", status_code=202, response_model=Accepted, responses={
        **posting, **described((409, "another run is active"),
                               (422, "a field at fault, or dry_run with apply: auto"))})
    async def trigger(request: Request, response: Response, who: Who, runner: R,
                      body: CalibrationRequest) -> Accepted:
        # every POST carries its JSON body ({} for the defaults): required in the schema
        request.state.audit = body.model_dump()
        if body.dry_run and body.apply == "auto":
            raise InvalidError("apply: 'auto' contradicts dry_run: true", field="apply")
        run = await runner.start(body.model_dump(), who)
        loc = f"{API}/calibrations/{run.id}"
        response.headers["Location"] = loc
        return Accepted(id=run.id, state=run.state.value, location=loc)

    @api.get("/calibrations", response_model=list[RunOut])
    async def list_runs(who: Who, runner: R, limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                        brief: Annotated[bool, Query(
                            description="each result trimmed to the offsets and their "
                            "sigmas (the status page's list)")] = False) -> list[RunOut]:
        rows = await runner.store.list_runs(limit)
        if brief:
            for row in rows:
                if row["result"]:
                    row["result"] = {k: row["result"][k] for k in _BRIEF if k in row["result"]}
        if runner.active is not None:
            for row in rows:
                if row["id"] == runner.active.id:
                    row.update(runner.active.live())
        return [_run_out(r) for r in rows]

    @api.get("/calibrations/{run_id}", response_model=RunOut)
    async def get_run(run_id: str, who: Who, runner: R) -> RunOut:
        return _run_out(await runner.get(run_id))

    @api.get("/calibrations/{run_id}/observations")
    async def observations(run_id: str, who: Who, runner: R) -> list[dict[str, Any]]:
        await runner.get(run_id)
        return await runner.store.observations(run_id)

    @api.get("/calibrations/{run_id}/events", response_class=StreamingResponse,
             responses={200: {"content": {"text/event-stream": {}},
                              "description": "state, progress, observation, end"}})
    async def events(run_id: str, who: Who, runner: R) -> StreamingResponse:
        # subscribe first, then read the snapshot: an observation stored in between is
        # in both (the snapshot counts them, the events carry their index), never in none
        run = runner.recent.get(run_id)
        q: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue()
        live = run is not None and run.state in ACTIVE
        if live:
            assert run is not None
            run.subscribers.append(q)
        try:
            row = await runner.get(run_id)
        except ServiceError:
            if run is not None and q in run.subscribers:
                run.subscribers.remove(q)
            raise

        async def stream() -> AsyncIterator[str]:
            try:
                yield _sse("state", _run_out(row).model_dump(exclude={"result"}))
                while live:
                    try:
                        item = await asyncio.wait_for(q.get(), 15.0)
                    except TimeoutError:
                        yield ": keep-alive\n\n"
                        continue
                    if item is None:
                        break
                    yield _sse(item["event"], item["data"])
                yield _sse("end", _run_out(await runner.get(run_id)).model_dump())
            finally:
                if run is not None and q in run.subscribers:
                    run.subscribers.remove(q)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache"})

    @api.post("/calibrations/{run_id}/cancel", response_model=RunOut, responses=posting)
    async def cancel(run_id: str, request: Request, who: Who, runner: R,
                     body: CancelRequest) -> RunOut:
        await runner.get(run_id)  # (404 for a check: POST /checks/{id}/cancel)
        await runner.cancel(run_id, who)
        return _run_out(await runner.get(run_id))

    @api.post("/calibrations/{run_id}/apply", status_code=202, response_model=Accepted,
              responses={**posting, **described(
                  (409, "not a succeeded run, a dry run, applied already, another run, "
                        "check or apply active, the controller's correction changed since "
                        "the run, or a correction alarm"))})
    async def apply(run_id: str, request: Request, response: Response, who: Who, runner: R,
                    body: ApplyRequest) -> Accepted:
        """Start the apply: the run's correction written, then the verification measured
        through the devices (the arm moves to the 20 points above the block), its
        progress on the run's events; a verification over the limit rolls the correction
        back. How it ended: the run's `applied` (GET /calibrations/{run_id})."""
        why = body.why or "applied through the API"
        request.state.audit = {"why": why}
        row = await runner.get(run_id)
        if row["options"].get("dry_run"):
            raise ConflictError(f"run {run_id} was a dry run: it is never applied",
                                state="dry_run")
        job = await runner.apply(run_id, who, why)
        loc = f"{API}/calibrations/{run_id}"
        response.headers["Location"] = loc
        return Accepted(id=job.id, state=job.state.value, location=loc)

    @api.get("/offsets", response_model=CorrectionOut)
    async def offsets(who: Who, runner: R) -> CorrectionOut:
        c = await runner.read_correction()
        seen = await runner.store.corrections()
        return CorrectionOut(version=c.version, values_deg=list(c.values_deg),
                             checksum=c.checksum & 0xFFFFFFFF,
                             persisted_version=c.persisted_version,
                             recorded_versions=[s["version"] for s in seen],
                             writes=await runner.store.offset_writes())

    @api.post("/offsets/rollback", response_model=CorrectionOut, responses=posting)
    async def rollback(body: RollbackRequest, request: Request, who: Who,
                       runner: R) -> CorrectionOut:
        request.state.audit = body.model_dump()
        await runner.rollback(body.version, who, body.why or "rollback through the API")
        return await offsets(who, runner)

    @api.post("/offsets/restore", response_model=CorrectionOut, responses=posting)
    async def restore(request: Request, who: Who, runner: R,
                      body: RestoreRequest) -> CorrectionOut:
        """Write the history's last good correction back (after a correction alarm)."""
        why = body.why or "restore through the API"
        request.state.audit = {"why": why}
        await runner.restore(who, why)
        return await offsets(who, runner)

    @api.get("/devices", response_model=DevicesOut)
    async def devices(who: Who, runner: R) -> DevicesOut:
        """What the last link check saw (the watchdog's, every few seconds): no device
        is asked on a caller's behalf."""
        d = runner.devices
        where = {"controller": d.controller.where, "pulser": d.pulser.where,
                 "digitizer": d.digitizer.where}
        return DevicesOut(
            devices=[DeviceOut(name=k, up=runner.device_up[k], where=where[k],
                               reports=runner.device_report[k]) for k in DEVICES],
            links_ok=runner.links_ok, links_checked_at=runner.links_checked_at,
            links_ok_at=runner.links_ok_at, links_problem=runner.links_problem)

    @api.get("/calibrations/{run_id}/report", response_class=HTMLResponse,
             responses={**html_errors,
                        200: {"content": {"text/html": {}},
                              "description": "the run's self-contained HTML report"},
                        404: {**html_errors[404], "description": "no such run"}})
    async def report(run_id: str, who: Who, runner: R) -> Response:
        row = await runner.get(run_id)
        obs = await runner.store.observations(run_id)
        try:
            page = await renderer.run(render_report, row, obs)
        except Exception as exc:
            log.exception("report of run %s failed", run_id)
            return _error(500, f"report of run {run_id}: internal error: "
                          f"{type(exc).__name__}: {exc}", run_id=run_id)
        return HTMLResponse(page, headers={
            "Content-Security-Policy": REPORT_CSP,
            "Content-Disposition": f'inline; filename="uscald-run-{row["id"]}.html"'})

    @api.get("/offsets/history.svg", response_class=Response,
             responses={200: {"content": {"image/svg+xml": {}},
                              "description": "each succeeded run's offsets over time, and "
                              "the controller's correction by version"}})
    async def offsets_history(who: Who, runner: R) -> Response:
        return Response(await history_svg(runner), media_type="image/svg+xml",
                        headers={"Cache-Control": "no-store"})

    # compensated targets and the exported model (uscald.service.products)
    add_product_routes(api, Who, R, posting, described(
        (409, "no calibration applied yet, or the run named not succeeded")))
    _check_routes(api, Who, C, posting, described, html_errors)
    app.include_router(api)

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    async def status_page() -> HTMLResponse:
        # open: the shell holds no data and no token (uscald.service.page)
        page, csp = render_page()
        return HTMLResponse(page, headers={"Content-Security-Policy": csp,
                                           "Cache-Control": "no-store",
                                           "X-Content-Type-Options": "nosniff"})

    @app.get("/metrics", response_class=Response, responses={
        200: {"content": {"text/plain": {}}, "description": "Prometheus text exposition"},
        **described(host_error, (405, "not a method of this path (Allow names them)"))})
    async def prometheus() -> Response:
        """Open, like /health: read-only figures, no secret (docs/deploy.md)."""
        return Response(metrics.exposition(), media_type=metrics.content_type)

    _offline_docs(app)

    @app.exception_handler(_UnauthorizedError)
    async def _unauth(_r: Request, exc: _UnauthorizedError) -> JSONResponse:
        return JSONResponse({"message": str(exc), "field": "Authorization"}, status_code=401,
                            headers={"WWW-Authenticate": "Bearer"})

    return app


class _UnauthorizedError(Exception):
    pass


def _authorized(request: Request, token: str) -> str:
    """Who made `request`, if it carries the daemon's `token` as its bearer token; else
    _UnauthorizedError (a 401). At module level, not in create_app: mutation testing
    (benchmarks/mutants.py) reaches a module's functions, not the ones nested in them."""
    # the peer's address, or the client's a trusted proxy names (uvicorn's proxy
    # headers, only from server.trusted_proxies)
    client = request.client.host if request.client else "?"
    auth = request.headers.get("authorization", "")
    scheme, _, given = auth.partition(" ")
    if scheme.lower() != "bearer" or not given:
        raise _UnauthorizedError("Authorization: missing; send 'Authorization: Bearer <token>'")
    if not secrets.compare_digest(given.strip().encode(), token.encode()):
        raise _UnauthorizedError("Authorization: the bearer token is not the daemon's")
    request.state.who = f"token@{client}"
    return request.state.who  # type: ignore[no-any-return]


def _check_routes(api: APIRouter, Who: Any, C: Any, posting: dict[int | str, Any],
                  described: Callable[..., dict[int | str, Any]],
                  html_errors: dict[int | str, Any]) -> None:
    """The zero check's routes (uscald.service.checks; docs/check.md)."""

    @api.post("/checks", status_code=202, response_model=Accepted, responses={
        **posting, **described((409, "a run or check is active, or no calibration has "
                                     "succeeded yet"), (422, "a field at fault"))})
    async def start_check(request: Request, response: Response, who: Who, checker: C,
                          body: CheckRequest) -> Accepted:
        request.state.audit = body.model_dump()
        run = await checker.start(body.model_dump(), who)
        loc = f"{API}/checks/{run.id}"
        response.headers["Location"] = loc
        return Accepted(id=run.id, state=run.state.value, location=loc)

    @api.get("/checks", response_model=list[CheckOut])
    async def list_checks(who: Who, checker: C,
                          limit: Annotated[int, Query(ge=1, le=1000)] = 20) -> list[CheckOut]:
        rows = await checker.runner.store.list_checks(limit)
        return [CheckOut(**await checker.get(r["id"])) for r in rows]

    @api.get("/checks/{check_id}", response_model=CheckOut)
    async def get_check(check_id: str, who: Who, checker: C) -> CheckOut:
        return CheckOut(**await checker.get(check_id))

    @api.post("/checks/{check_id}/cancel", response_model=CheckOut, responses=posting)
    async def cancel_check(check_id: str, request: Request, who: Who, checker: C,
                           body: CancelRequest) -> CheckOut:
        """Cancel a queued or running check: answered once the arm has stopped and the
        end is recorded (409 when it has ended)."""
        row = await checker.get(check_id)  # (404 for a calibration run)
        a = checker.runner.active
        if a is None or a.id != check_id:
            raise ConflictError(f"check {check_id} is {row['state']}: only a queued or "
                                "running check can be cancelled", state=row["state"])
        await checker.runner.cancel(check_id, who)
        return CheckOut(**await checker.get(check_id))

    @api.get("/checks/{check_id}/observations")
    async def check_observations(check_id: str, who: Who, checker: C) -> list[dict[str, Any]]:
        await checker.get(check_id)
        rows: list[dict[str, Any]] = await checker.runner.store.check_observations(check_id)
        return rows

    @api.get("/checks/{check_id}/report", response_class=HTMLResponse,
             responses={**html_errors,
                        200: {"content": {"text/html": {}},
                              "description": "the check's one-page HTML report"},
                        404: {**html_errors[404], "description": "no such check"}})
    async def check_report(check_id: str, who: Who, checker: C) -> Response:
        row = await checker.get(check_id)
        obs = await checker.runner.store.check_observations(check_id)
        page = render_check_report(row, obs)  # tables only: no figure to render apart
        return HTMLResponse(page, headers={
            "Content-Security-Policy": REPORT_CSP,
            "Content-Disposition": f'inline; filename="uscald-check-{check_id}.html"'})


def _offline_docs(app: FastAPI) -> None:
    """Swagger UI at /docs from the daemon itself (the swagger-ui-bundle package's
    assets under /docs/assets): the cell PC has no internet for a CDN."""
    from swagger_ui_bundle import swagger_ui_path

    app.mount("/docs/assets", StaticFiles(directory=str(swagger_ui_path)), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json", title="uscald: API",
            swagger_js_url="/docs/assets/swagger-ui-bundle.js",
            swagger_css_url="/docs/assets/swagger-ui.css",
            swagger_favicon_url="/docs/assets/favicon-32x32.png")


_CHANGING = ("POST", "PUT", "PATCH", "DELETE")


class RefusalBudget:
    """At most `rows` audit rows a `window_s` for refused requests (no valid token, or
    stopped by the guard): a flood from the network cannot fill the disk. What was left
    out is counted, and said in the next row recorded."""

    def __init__(self, rows: int = 20, window_s: float = 60.0) -> None:
        self.rows = rows
        self.window_s = window_s
        self._start = -math.inf
        self._used = 0
        self.left_out = 0

    def take(self, now: float) -> int | None:
        """None: leave this one out; else how many were left out before it."""
        if now - self._start >= self.window_s:
            self._start, self._used = now, 0
        if self._used >= self.rows:
            self.left_out += 1
            return None
        self._used += 1
        n, self.left_out = self.left_out, 0
        return n


class _Audit:
    """Every API call that may change anything, in the audit log: who, what, the status
    and the request's options (pure ASGI, so event streams pass untouched); refused
    ones within a RefusalBudget."""

    def __init__(self, app: Any, app_of: FastAPI) -> None:
        self.app = app
        self.app_of = app_of
        self.refusals = RefusalBudget()

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope["method"] not in _CHANGING:
            await self.app(scope, receive, send)
            return
        status = [500]

        async def send_(m: Any) -> None:
            if m["type"] == "http.response.start":
                status[0] = m["status"]
            await send(m)

        try:
            await self.app(scope, receive, send_)
        finally:
            runner: Runner | None = self.app_of.state.runner
            state = scope.get("state") or {}
            who = state.get("who")
            detail = state.get("audit")
            if runner is not None and who is None:
                left_out = self.refusals.take(time.monotonic())
                if left_out is None:
                    runner = None
                elif left_out:
                    detail = {**(detail or {}), "refused_not_recorded_before": left_out}
            if runner is not None:
                with contextlib.suppress(Exception):
                    await runner.store.audit(
                        who or "unauthenticated", scope["method"], scope["path"],
                        status[0], None if detail is None else json.dumps(detail))
