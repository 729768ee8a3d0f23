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
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from uscald.config import ConfigError
from uscald.kinematics import CONTROLLER_CORRECTION_LIMIT_DEG

DEFAULT_CONFIG = Path("/etc/uscald/uscald.toml")
ENV_PREFIX = "USCALD_"

Port = Annotated[int, Field(ge=0, le=65535)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ServerSettings(_Strict):
    host: str = "127.0.0.1"
    port: Port = 8080
    token: str | None = None  # the API's bearer token (prefer token_file or USCALD_API_TOKEN)
    token_file: Path | None = None
    # how long shutdown waits for open HTTP connections (event streams end at once)
    graceful_shutdown_s: Annotated[float, Field(gt=0, le=60)] = 5.0


class StateSettings(_Strict):
    # the SQLite history lives here; $STATE_DIRECTORY (systemd) takes precedence
    directory: Path = Path("/var/lib/uscald")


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


class ApplySettings(_Strict):
    """apply = "auto" writes a run's correction only within these bounds."""

    auto_max_offset_deg: Annotated[float, Field(gt=0, le=10)] = 1.0
    auto_max_sigma_deg: Annotated[float, Field(gt=0)] = 0.005


class ServiceSettings(_Strict):
    server: ServerSettings = ServerSettings()
    state: StateSettings = StateSettings()
    cell: CellSettings = CellSettings()
    devices: DevicesSettings = DevicesSettings()
    calibration: CalibrationSettings = CalibrationSettings()
    apply: ApplySettings = ApplySettings()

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
        """The bearer token: the config's, else the token file's first line."""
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
