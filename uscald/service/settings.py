"""The daemon's settings: TOML (/etc/uscald/uscald.toml by default) into pydantic models
with extra="forbid", then environment overrides, every error reported at once.

Environment: `USCALD_<SECTION>__<KEY>=value` overrides a key (the value read as TOML when
it parses, else as a string: `USCALD_SERVER__PORT=8081`, `USCALD_DEVICES__MODE=external`);
`USCALD_API_TOKEN` the API token; `STATE_DIRECTORY` (as systemd's StateDirectory= sets it)
the state directory.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import stat
import sys
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    IPvAnyNetwork,
    ValidationError,
    field_validator,
    model_validator,
)

from uscald.config import ConfigError
from uscald.kinematics import CONTROLLER_CORRECTION_LIMIT_DEG

DEFAULT_CONFIG = Path("/etc/uscald/uscald.toml")
ENV_PREFIX = "USCALD_"
# the token the daemon makes at its first start when none is configured, in its state
# directory (0600)
GENERATED_TOKEN_FILE = "api-token"
# A token is a secret someone on the network must not guess: this many characters at
# least, this many of them different (secrets.token_urlsafe(32) makes 43).
MIN_TOKEN_CHARS = 20
MIN_TOKEN_DISTINCT = 8
MAKE_TOKEN = "python3 -c 'import secrets; print(secrets.token_urlsafe(32))'"

Port = Annotated[int, Field(ge=0, le=65535)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ServerSettings(_Strict):
    host: str = "127.0.0.1"
    port: Port = 8080
    token: str | None = None  # the API's bearer token (prefer token_file or USCALD_API_TOKEN)
    token_file: Path | None = None  # readable by the daemon's user only (0600 or 0400)
    # The names browsers reach the daemon by (the Host header), beyond loopback and IP
    # addresses: any other name is refused (a DNS-rebinding page's).
    allowed_hosts: list[str] = []
    # X-Forwarded-For (and -Proto) honoured only from these (a reverse proxy's address)
    trusted_proxies: list[IPvAnyNetwork] = []
    # HTTPS served by the daemon itself (both, PEM; the key readable by its user only)
    tls_cert: Path | None = None
    tls_key: Path | None = None
    # connections at once (the 200 event streams of operators' pages fit), idle
    # keep-alive, and how long a client may take to send a request's headers
    limit_concurrency: Annotated[int, Field(ge=8, le=4096)] = 512
    timeout_keep_alive_s: Annotated[int, Field(ge=1, le=300)] = 5
    header_timeout_s: Annotated[float, Field(gt=0, le=300)] = 10.0
    # uvicorn's HTTP parser: httptools where installed, else h11
    http_parser: Literal["auto", "h11", "httptools"] = "auto"
    # how long shutdown waits for open HTTP connections (event streams end at once)
    graceful_shutdown_s: Annotated[float, Field(gt=0, le=60)] = 5.0

    @field_validator("allowed_hosts")
    @classmethod
    def _names(cls, v: list[str]) -> list[str]:
        for name in v:
            if not name or any(c in name for c in "/:@ ") or name != name.strip():
                raise ValueError(f"{name!r} is not a host name (no port, no scheme)")
        return [n.lower() for n in v]

    @model_validator(mode="after")
    def _tls_pair(self) -> ServerSettings:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together: set both or neither")
        return self


class StateSettings(_Strict):
    # the SQLite history lives here (made 0700); $STATE_DIRECTORY (systemd) takes
    # precedence; "~" is the user's home
    directory: Path = Path("/var/lib/uscald")

    @field_validator("directory")
    @classmethod
    def _home(cls, v: Path) -> Path:
        return v.expanduser()


class CellSettings(_Strict):
    config: str = "demo_cell"  # a cell config name (config/cells) or a .toml file
    robot: str | None = None  # default: the one the cell names


class EmulatedSettings(_Strict):
    """The emulated cell the daemon starts and owns (devices.mode = "embedded"): in a
    child process of its own (uscald.service.embedded), ended with the daemon."""

    seed: Annotated[int, Field(ge=0)] = 0
    # the controller could not correct more (PROTOCOL.md), so neither is emulated
    offsets_deg: Annotated[list[Annotated[float, Field(
        ge=-CONTROLLER_CORRECTION_LIMIT_DEG, le=CONTROLLER_CORRECTION_LIMIT_DEG)]],
        Field(min_length=6, max_length=6)] | None = None
    noise: Literal["none", "realistic"] = "realistic"
    # the emulated arm's D-H errors (uscald.sim.twin.MODEL_ERRORS); None: "factory" with
    # realistic noise, "none" without
    model_errors: Literal["none", "factory", "worn"] | None = None
    # how hard the emulated cell is (uscald.sim.physics: ideal, realistic, harsh)
    physics: Literal["ideal", "realistic", "harsh"] = "ideal"
    # its moves and pulses in real time (as `uscald sim --real-time`), not as fast as it
    # computes them: a run or an apply that takes as long as on a real arm
    real_time: bool = False


class ControllerEndpoint(_Strict):
    host: str = "127.0.0.1"
    motion_port: Port = 11000
    state_port: Port = 11002


class PulserEndpoint(_Strict):
    url: str = "/dev/ttyUSB0"  # a pyserial URL: a device, or socket://host:port


class DigitizerEndpoint(_Strict):
    interface: str = "socketcan"
    channel: str = "can0"
    port: Port | None = None  # udp_multicast only: the bus's port
    # the node set on the digitizer (drivers/pulser/DIGITIZER.md): its frames' ids; the
    # embedded cell's digitizer is set to it too
    node: Annotated[int, Field(ge=1, le=8)] = 1


class DevicesSettings(_Strict):
    """Where the cell is: "external" reaches the three devices at the endpoints below
    (a real cell, or `uscald sim`); "embedded" starts the emulated cell in the daemon
    and connects to it through the same endpoints' kind."""

    mode: Literal["external", "embedded"] = "external"
    emulated: EmulatedSettings = EmulatedSettings()
    controller: ControllerEndpoint = ControllerEndpoint()
    pulser: PulserEndpoint = PulserEndpoint()
    digitizer: DigitizerEndpoint = DigitizerEndpoint()
    # how often the watchdog loop checks the links when systemd asks for none (s)
    check_interval_s: Annotated[float, Field(gt=0, le=3600)] = 10.0


class CalibrationSettings(_Strict):
    seed: Annotated[int, Field(ge=0)] = 0  # of the pose plans
    fine_poses: Annotated[int, Field(ge=3, le=200)] | None = None  # default: procedure.FINE
    # a device link lost during a search: how long the run waits for it (per outage)
    # before it fails, naming it (uscald.devices.retry.RECONNECT_BUDGET_S)
    reconnect_budget_s: Annotated[float, Field(gt=0, le=300)] = 10.0


class ApplySettings(_Strict):
    """apply = "auto" writes a run's correction only within these bounds."""

    auto_max_offset_deg: Annotated[float, Field(gt=0, le=10)] = 1.0
    auto_max_sigma_deg: Annotated[float, Field(gt=0)] = 0.005


class CheckSettings(_Strict):
    """The zero check (uscald.check; docs/check.md): its poses and false-alarm rate, when
    the daemon runs one by itself (at its start, every day at a local time "HH:MM"), and
    what a `moved` verdict does: recommend a calibration, or start one (a run like any
    other: its correction is applied only as [apply] and the API say)."""

    poses: Annotated[int, Field(ge=6, le=9)] = 7
    false_alarm_rate: Annotated[float, Field(gt=0, lt=0.5)] = 0.01
    at_start: bool = False
    daily_at: str | None = None
    on_moved: Literal["recommend", "calibrate"] = "recommend"

    @field_validator("daily_at")
    @classmethod
    def _clock(cls, v: str | None) -> str | None:
        if v is None:
            return v
        hh, sep, mm = v.partition(":")
        if not (sep and hh.isdigit() and mm.isdigit() and len(mm) == 2
                and 0 <= int(hh) <= 23 and 0 <= int(mm) <= 59):
            raise ValueError(f"{v!r} is not a local time HH:MM (00:00 .. 23:59)")
        return f"{int(hh):02d}:{mm}"


class ServiceSettings(_Strict):
    server: ServerSettings = ServerSettings()
    state: StateSettings = StateSettings()
    cell: CellSettings = CellSettings()
    devices: DevicesSettings = DevicesSettings()
    calibration: CalibrationSettings = CalibrationSettings()
    apply: ApplySettings = ApplySettings()
    check: CheckSettings = CheckSettings()

    @model_validator(mode="after")
    def _token_beyond_loopback(self) -> ServiceSettings:
        if not _is_loopback(self.server.host) and not (self.server.token
                                                       or self.server.token_file):
            raise ValueError(
                f"server.host {self.server.host!r} is beyond loopback: set server.token, "
                "server.token_file or USCALD_API_TOKEN (the daemon refuses to listen "
                "there without one)")
        return self

    def api_token(self) -> str | None:
        """The configured bearer token: the config's, else the token file's first line."""
        if self.server.token:
            return self.server.token
        if self.server.token_file is not None:
            try:
                text = self.server.token_file.read_text().strip()
            except OSError as exc:
                raise ConfigError(
                    f"server.token_file {self.server.token_file}: cannot read: "
                    f"{exc.strerror}") from None
            if not text:
                raise ConfigError(f"server.token_file {self.server.token_file}: empty")
            return text
        return None

    def state_directory(self) -> Path:
        return self.state.directory

    def generated_token_file(self) -> Path:
        return self.state_directory() / GENERATED_TOKEN_FILE

    def serving_problems(self) -> list[str]:
        """What `uscald serve` refuses to start with and `check-config` reports: a weak
        token, a token file or TLS key others can read, TLS files missing."""
        problems = []
        if self.server.token_file is not None:
            problems += private_file_problems("server.token_file", self.server.token_file)
        try:
            token = self.api_token()
        except ConfigError as exc:
            problems.append(str(exc))
        else:
            where = "server.token_file" if self.server.token_file and not self.server.token \
                else "server.token (or USCALD_API_TOKEN)"
            if token is not None and (p := weak_token(token)):
                problems.append(f"{where}: {p}")
        for name, path in (("server.tls_cert", self.server.tls_cert),
                           ("server.tls_key", self.server.tls_key)):
            if path is not None and not path.is_file():
                problems.append(f"{name} {path}: no such file")
        if self.server.tls_key is not None and self.server.tls_key.is_file():
            problems += private_file_problems("server.tls_key", self.server.tls_key)
        return problems

    def serving_token(self) -> str:
        """The token the daemon serves with: the configured one, else the one it made at
        its first start in the state directory (made now, 0600, and said once on
        standard error with where it lives)."""
        token = self.api_token()
        if token is not None:
            return token
        path = self.generated_token_file()
        if path.exists():
            problems = private_file_problems("the generated token file", path)
            if problems:
                raise ConfigError("; ".join(problems))
            text = path.read_text().strip()
            if not weak_token(text):
                return text
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        token = secrets.token_urlsafe(32)
        tmp = path.with_name(path.name + ".new")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(token + "\n")
        os.replace(tmp, path)
        print(f"uscald: no API token configured: made one, kept in {path} (readable by "
              f"this user only; `uscald status` on this machine reads it there, others "
              f"give it with --token or USCALD_API_TOKEN): {token}", file=sys.stderr,
              flush=True)
        return token


def weak_token(token: str) -> str | None:
    """Why a token is too weak to guard the API, or None."""
    if len(token) < MIN_TOKEN_CHARS or len(set(token)) < MIN_TOKEN_DISTINCT:
        return (f"a token of {len(token)} characters ({len(set(token))} different) is too "
                f"weak: at least {MIN_TOKEN_CHARS} ({MIN_TOKEN_DISTINCT} different); make "
                f"one with {MAKE_TOKEN}")
    return None


def private_file_problems(name: str, path: Path) -> list[str]:
    """A secret's file that its group or others may read, with the chmod that fixes it."""
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        return [f"{name} {path}: cannot read: {exc.strerror}"]
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        return [f"{name} {path}: mode {stat.S_IMODE(mode):04o}: its group or others can "
                f"read it; `chmod 600 {path}`"]
    return []


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _env_value(raw: str) -> Any:
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _apply_env(data: dict[str, Any], env: Mapping[str, str]) -> list[str]:
    """Environment overrides into `data`; returns the names of unusable variables."""
    bad = []
    for name, raw in env.items():
        if not name.startswith(ENV_PREFIX) or "__" not in name:
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX):].split("__")]
        if not all(path):
            bad.append(name)
            continue
        node = data
        for key in path[:-1]:
            child = node.setdefault(key, {})
            if not isinstance(child, dict):
                bad.append(name)
                break
            node = child
        else:
            node[path[-1]] = _env_value(raw)
    if env.get("USCALD_API_TOKEN"):
        data.setdefault("server", {})["token"] = env["USCALD_API_TOKEN"]
    if env.get("STATE_DIRECTORY"):
        # systemd may pass several, colon-separated: the first is ours
        data.setdefault("state", {})["directory"] = env["STATE_DIRECTORY"].split(":")[0]
    return bad


def validation_messages(source: str, err: ValidationError) -> list[str]:
    """Every error of a validation, one per field: `source: a.b: message (value: v)`."""
    out = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(top level)"
        value = e.get("input")
        shown = "" if isinstance(value, dict) or e["type"] == "missing" else (
            f" (value: {value!r})")
        msg = e["msg"].removeprefix("Value error, ")
        out.append(f"{source}: {loc}: {msg}{shown}")
    return out


def load_settings(path: Path | None = None, env: Mapping[str, str] | None = None
                  ) -> ServiceSettings:
    """The settings from `path` (default /etc/uscald/uscald.toml; a missing default file
    means the defaults) and the environment. A ConfigError lists every bad field."""
    env = os.environ if env is None else env
    source = str(path or DEFAULT_CONFIG)
    data: dict[str, Any] = {}
    p = path or DEFAULT_CONFIG
    if path is not None or p.exists():
        try:
            with p.open("rb") as fh:
                data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
        except OSError as exc:
            raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    bad = _apply_env(data, env)
    problems = [f"environment {n}: does not name a setting" for n in bad]
    try:
        settings = ServiceSettings.model_validate(data)
    except ValidationError as exc:
        problems += validation_messages(source, exc)
        settings = None
    if problems:
        raise ConfigError(f"{len(problems)} error{'s' if len(problems) > 1 else ''}: "
                          + "; ".join(problems))
    assert settings is not None
    return settings


def check_cell(settings: ServiceSettings) -> list[str]:
    """The cell and robot the settings name load (their own errors, if not)."""
    from uscald.config import load_cell, load_robot

    problems = []
    try:
        cell = load_cell(settings.cell.config)
        load_robot(settings.cell.robot or cell.robot)
    except ConfigError as exc:
        problems.append(f"cell.config: {exc}")
    return problems
