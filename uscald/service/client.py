"""The daemon's REST API from another process: `DaemonClient`, what the field engineer's
CLI (`uscald calibrate | status | runs | apply | rollback | report`) talks through.

Responses are parsed into the same pydantic models the daemon answers with
(`uscald.service.models`). A refusal by the daemon is a `DaemonError` carrying its
status and one-line message; no daemon at the address is a `DaemonUnreachableError`
saying where it tried and how to start one.
"""

from __future__ import annotations

import contextlib
import json
import ssl
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel, TypeAdapter, ValidationError

from uscald.errors import UscaldError
from uscald.service.models import (
    Accepted,
    ApplyRequest,
    CalibrationRequest,
    CheckOut,
    CheckRequest,
    CompensateOut,
    CompensateRequest,
    CorrectionOut,
    Health,
    RestoreRequest,
    RollbackRequest,
    RunOut,
)
from uscald.service.settings import DEFAULT_CONFIG, load_settings

API = "/api/v1"
M = TypeVar("M", bound=BaseModel)
# what a 401 adds to the daemon's message
TOKEN_HINT = "give the daemon's token with --token or USCALD_API_TOKEN"


class ClientError(UscaldError):
    """Talking to the daemon failed; the message is one line for the user."""


class DaemonUnreachableError(ClientError):
    pass


class DaemonError(ClientError):
    """The daemon answered with an error: `status`, and its message (naming the field
    or the state at fault)."""

    def __init__(self, status: int, message: str, body: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.body = body or {}


@dataclass(frozen=True)
class Target:
    """Where the daemon is, the token to send, and where both came from (for messages);
    `verify`: the certificate to trust for https (the config's tls_cert), else the
    system's."""

    url: str
    token: str | None
    source: str
    verify: str | None = None
    token_hint: str = TOKEN_HINT


def _connect_host(host: str) -> str:
    # a daemon listening on every address is reached on loopback
    if host in ("0.0.0.0", ""):
        return "127.0.0.1"
    if host == "::":
        return "[::1]"
    return f"[{host}]" if ":" in host else host


def resolve_target(url: str | None, token: str | None, config: str | None,
                   env: dict[str, str]) -> Target:
    """The daemon's address and token: `--url` and `--token` first, then
    USCALD_API_TOKEN, then the daemon's config (`--config`, else /etc/uscald/uscald.toml,
    read as `uscald serve` reads it: its host/port, its token or token file)."""
    token = token or env.get("USCALD_API_TOKEN") or None
    if url is not None and token is not None:
        return Target(url.rstrip("/"), token, "--url")
    path = Path(config) if config else None
    settings = load_settings(path, env)  # a missing default file means the defaults
    # never a config that is not there
    source = str(path) if path else (str(DEFAULT_CONFIG) if DEFAULT_CONFIG.exists()
                                     else "the default address")
    s = settings.server
    if url is None:
        url = f"{'https' if s.tls_cert else 'http'}://{_connect_host(s.host)}:{s.port}"
    else:
        source = "--url"
    token = token or settings.api_token()
    made = settings.generated_token_file()
    if token is None:
        # the one the daemon made at its first start, where this user may read it
        with contextlib.suppress(OSError):
            token = made.read_text().strip() or None
    hint = (TOKEN_HINT
            + (", or name its config with --config (server.token or token_file)"
               if path is None else "")
            + (f"; a daemon with none configured makes one in its state directory "
               f"({made} for this config)" if not (s.token or s.token_file) else ""))
    return Target(url.rstrip("/"), token, source,
                  None if s.tls_cert is None else str(s.tls_cert), hint)


def _trust(cert: str | None) -> ssl.SSLContext | bool:
    """The system's CAs, and the daemon's own certificate when the config names it (a
    self-signed one: trusted as it is, no chain to a CA needed)."""
    if cert is None:
        return True
    ctx = ssl.create_default_context()
    try:
        ctx.load_verify_locations(cafile=cert)
    except (OSError, ssl.SSLError) as exc:
        raise ClientError(f"server.tls_cert {cert}: cannot read: {exc}") from None
    ctx.verify_flags |= ssl.VERIFY_X509_PARTIAL_CHAIN
    return ctx


class DaemonClient:
    """The REST API, typed. `transport` is for tests (httpx.MockTransport)."""

    def __init__(self, url: str, token: str | None = None, *, timeout_s: float = 30.0,
                 source: str | None = None, verify: str | None = None,
                 token_hint: str = TOKEN_HINT,
                 transport: httpx.BaseTransport | None = None) -> None:
        self.url = url.rstrip("/")
        self.source = source
        self.token_hint = token_hint
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url + API, headers=headers,
                                  timeout=timeout_s, transport=transport,
                                  verify=_trust(verify))

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> DaemonClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ plumbing
    def _unreachable(self, exc: httpx.TransportError) -> DaemonUnreachableError:
        where = self.url + (f" (from {self.source})" if self.source else "")
        if isinstance(exc, httpx.TimeoutException):
            return DaemonUnreachableError(
                f"the daemon at {where} did not answer in time ({type(exc).__name__})")
        return DaemonUnreachableError(
            f"no daemon answers at {where}: start it with `systemctl start uscald` (or "
            "`uscald serve --config FILE`), or name another with --url")

    def _raise_for(self, r: httpx.Response) -> None:
        if r.is_success:
            return
        body: dict[str, Any] | None = None
        try:
            parsed = r.json()
            body = parsed if isinstance(parsed, dict) else None
        except ValueError:
            pass
        msg = str(body.get("message")) if body and body.get("message") else (
            r.text.strip().splitlines()[0] if r.text.strip() else r.reason_phrase)
        if r.status_code == 401 and self.token_hint:
            msg = f"{msg}; {self.token_hint}"
        raise DaemonError(r.status_code, f"{self.url}: {r.status_code} {r.reason_phrase}: {msg}",
                          body)

    def _request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        try:
            r = self._http.request(method, path, **kw)
        except httpx.TransportError as exc:
            raise self._unreachable(exc) from None
        self._raise_for(r)
        return r

    def _model(self, model: type[M], r: httpx.Response) -> M:
        try:
            return model.model_validate_json(r.content)
        except ValidationError as exc:
            raise ClientError(f"{self.url}{r.request.url.path}: not a uscald answer "
                              f"({exc.error_count()} fields at fault)") from None

    # ------------------------------------------------------------ endpoints
    def health(self) -> Health:
        return self._model(Health, self._request("GET", "/health"))

    def trigger(self, options: CalibrationRequest) -> Accepted:
        return self._model(Accepted, self._request(
            "POST", "/calibrations", json=options.model_dump(exclude_none=True)))

    def runs(self, limit: int = 100) -> list[RunOut]:
        r = self._request("GET", "/calibrations", params={"limit": limit})
        try:
            return TypeAdapter(list[RunOut]).validate_json(r.content)
        except ValidationError as exc:
            raise ClientError(f"{self.url}{API}/calibrations: not a uscald answer "
                              f"({exc.error_count()} fields at fault)") from None

    def run(self, run_id: str, timeout_s: float | None = None) -> RunOut:
        kw: dict[str, Any] = {} if timeout_s is None else {"timeout": timeout_s}
        return self._model(RunOut, self._request("GET", f"/calibrations/{run_id}", **kw))

    def cancel(self, run_id: str, timeout_s: float | None = None) -> RunOut:
        """The run once it has ended cancelled (the daemon answers after the arm stopped
        and the end is recorded); `timeout_s`: how long to wait for that answer (default
        the client's)."""
        kw: dict[str, Any] = {} if timeout_s is None else {"timeout": timeout_s}
        return self._model(RunOut, self._request("POST", f"/calibrations/{run_id}/cancel",
                                                 json={}, **kw))

    def apply(self, run_id: str, why: str | None = None) -> Accepted:
        """Start the run's apply (its progress on `events(run_id)`, its outcome in the
        run's `applied`)."""
        body = ApplyRequest(why=why).model_dump(exclude_none=True)
        return self._model(Accepted, self._request("POST", f"/calibrations/{run_id}/apply",
                                                   json=body))

    def offsets(self) -> CorrectionOut:
        return self._model(CorrectionOut, self._request("GET", "/offsets"))

    def rollback(self, version: int, why: str | None = None) -> CorrectionOut:
        body = RollbackRequest(version=version, why=why).model_dump(exclude_none=True)
        return self._model(CorrectionOut, self._request("POST", "/offsets/rollback",
                                                        json=body))

    def restore(self, why: str | None = None) -> CorrectionOut:
        body = RestoreRequest(why=why).model_dump(exclude_none=True)
        return self._model(CorrectionOut, self._request("POST", "/offsets/restore",
                                                        json=body))

    def compensate(self, request: CompensateRequest) -> CompensateOut:
        return self._model(CompensateOut, self._request(
            "POST", "/compensate", json=request.model_dump(exclude_none=True)))

    def export(self, run_id: str, fmt: str) -> str:
        """The run's calibrated model as a file's text (urdf, dh-csv or toml)."""
        return self._request("GET", f"/calibrations/{run_id}/export",
                             params={"format": fmt}).text

    def report(self, run_id: str) -> bytes:
        """The run's self-contained HTML report."""
        try:
            return self._request("GET", f"/calibrations/{run_id}/report").content
        except DaemonError as exc:
            if exc.status == 404 and exc.body.get("message") == "Not Found":
                # the route itself is missing, not the run
                raise DaemonError(404, f"{self.url}: this daemon serves no reports (GET "
                                  f"{API}/calibrations/ID/report): an older uscald?",
                                  exc.body) from None
            raise

    def start_check(self, options: CheckRequest) -> Accepted:
        """A zero check (POST /checks)."""
        return self._model(Accepted, self._request(
            "POST", "/checks", json=options.model_dump(exclude_none=True)))

    def check(self, check_id: str, timeout_s: float | None = None) -> CheckOut:
        kw: dict[str, Any] = {} if timeout_s is None else {"timeout": timeout_s}
        return self._model(CheckOut, self._request("GET", f"/checks/{check_id}", **kw))

    def cancel_check(self, check_id: str, timeout_s: float | None = None) -> CheckOut:
        """The check once it has ended cancelled (the arm stopped, the end recorded)."""
        kw: dict[str, Any] = {} if timeout_s is None else {"timeout": timeout_s}
        return self._model(CheckOut, self._request("POST", f"/checks/{check_id}/cancel",
                                                   json={}, **kw))

    def events(self, run_id: str, read_timeout_s: float = 60.0
               ) -> Iterator[tuple[str, dict[str, Any]]]:
        """The run's server-sent events, (event, data), to its `end` (the daemon sends a
        keep-alive comment every 15 s, so a silent `read_timeout_s` means it is gone)."""
        timeout = httpx.Timeout(self._http.timeout.connect, read=read_timeout_s)
        try:
            with self._http.stream("GET", f"/calibrations/{run_id}/events",
                                   timeout=timeout) as r:
                if not r.is_success:
                    r.read()
                    self._raise_for(r)
                name: str | None = None
                for line in r.iter_lines():
                    if line.startswith("event:"):
                        name = line[6:].strip()
                    elif line.startswith("data:") and name is not None:
                        yield name, json.loads(line[5:])
                        if name == "end":
                            return
                    elif not line:
                        name = None
        except httpx.TransportError as exc:
            if isinstance(exc, httpx.RemoteProtocolError | httpx.ReadError):
                raise ClientError(f"{self.url}: the event stream of run {run_id} broke off "
                                  f"({type(exc).__name__}): is the daemon still running?"
                                  ) from None
            raise self._unreachable(exc) from None
