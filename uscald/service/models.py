"""The REST API's wire models (/api/v1), shared by the daemon (`app`) and its client
(`client`, the CLI): pydantic only, so the CLI loads them without the daemon's stack."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator


class _In(BaseModel):
    # strict: a JSON 0 is not false, "1" not a version (the request says what it means)
    model_config = ConfigDict(extra="forbid", strict=True)


class CalibrationRequest(_In):
    # the one combination refused, in the schema too: a client (or a fuzzer) reads it
    # there instead of meeting it as a 422 of a request the schema allowed
    model_config = ConfigDict(json_schema_extra={
        "not": {"required": ["dry_run", "apply"],
                "properties": {"dry_run": {"const": True}, "apply": {"const": "auto"}}}})

    apply: Literal["manual", "auto"] = Field(
        "manual", description="manual: written only on POST .../apply; auto: written at "
        "once if the offsets are within the configured bounds")
    dry_run: bool = Field(False, description="measure and solve only; never applied (with "
                          "apply auto: refused, 422)")
    why: str | None = Field(None, max_length=500, description="recorded in the audit log")


class ApplyRequest(_In):
    why: str | None = Field(None, max_length=500)


def _integral(v: Any) -> Any:
    """A JSON number with no fraction (3.0) as the integer it is: JSON Schema's integer
    admits it; a string or a bool stays refused (strict)."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


class RollbackRequest(_In):
    # (the constraint first: after the validator it would not reach the schema)
    version: Annotated[int, Field(ge=0), BeforeValidator(_integral)]
    why: str | None = Field(None, max_length=500)


class RestoreRequest(_In):
    why: str | None = Field(None, max_length=500)


class RunOut(BaseModel):
    id: str
    state: str
    phase: str | None = None
    progress: float = 0.0
    message: str | None = None
    observations: int = 0
    options: dict[str, Any]
    requested_by: str | None = None
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None
    result: dict[str, Any] | None = None
    failure: str | None = None
    applied: dict[str, Any] | None = None


class Accepted(BaseModel):
    id: str
    state: str
    location: str


class CorrectionOut(BaseModel):
    version: int
    values_deg: list[float]
    checksum: int
    persisted_version: int
    recorded_versions: list[int]
    writes: list[dict[str, Any]]


class DeviceOut(BaseModel):
    name: str
    up: bool | None = Field(description="the last link check's word; None: not checked yet")
    where: str
    reports: dict[str, Any] = Field(description="what the device said at that check")


class DevicesOut(BaseModel):
    devices: list[DeviceOut]
    links_ok: bool | None
    links_checked_at: float | None
    links_ok_at: float | None
    links_problem: str | None


class LoopLag(BaseModel):
    """The daemon's event-loop lag monitor (on with USCALD_LOOP_LAG_MONITOR=1): how late
    a 10 ms sleep woke, i.e. how long the loop was blocked."""

    interval_ms: float
    samples: int
    max_ms: float  # since the daemon started
    # of a stall, the time the loop's thread was computing (not waiting for a CPU/GIL)
    max_on_cpu_ms: float
    # ... runnable but waiting for a CPU (the machine's cores taken; 0 without schedstat)
    max_cpu_wait_ms: float = 0.0
    # ... the rest, off the CPU: waiting for the GIL another thread holds, a blocking
    # call, or (in a VM) its host holding the CPU
    max_gil_wait_ms: float = 0.0
    over_20ms: int
    recent_max_ms: list[float]  # the longest stall of each of the last whole seconds
    recent_on_cpu_max_ms: list[float]  # and of each part
    recent_cpu_wait_max_ms: list[float] = []
    recent_gil_wait_max_ms: list[float] = []


class Health(BaseModel):
    status: Literal["ok", "degraded", "starting"]
    version: str
    devices_ok: bool | None
    devices_checked_at: float | None
    devices_problem: str | None
    active_run: str | None
    loop_lag: LoopLag | None = None
    # the controller's correction not what the history recorded (uscald.service.watch)
    correction_alarm: str | None = None


class ErrorOut(BaseModel):
    """Every error: a message naming the field or the state at fault."""

    message: str
    field: str | None = None
    state: str | None = None
    errors: list[dict[str, Any]] | None = None


Finite = Annotated[float, Field(allow_inf_nan=False)]
Six = Annotated[list[Finite], Field(min_length=6, max_length=6)]


class CompensateTarget(_In):
    """One target: a pose of the tool in the base frame (x, y, z mm, rx, ry, rz deg,
    VAL3's trsf) or the controller's joints as the program would command them."""

    name: str = Field(min_length=1, max_length=100)
    pose: Six | None = None
    joints_deg: Six | None = None
    seed_deg: Six | None = Field(None, description="the controller's joints next to which "
                                 "a pose is solved (default: the cell's reference pose)")

    @model_validator(mode="after")
    def _one(self) -> CompensateTarget:
        if (self.pose is None) == (self.joints_deg is None):
            raise ValueError(f"target {self.name!r}: give either pose or joints_deg")
        return self


class CompensateRequest(_In):
    run_id: str | None = Field(None, max_length=64, description="the run whose calibrated "
                               "model compensates (default: the last one applied)")
    tool: Six | None = Field(None, description="the tool in the flange frame (x, y, z mm, "
                             "rx, ry, rz deg); default the flange")
    targets: list[CompensateTarget] = Field(min_length=1, max_length=1000)


class CompensateOut(BaseModel):
    run_id: str
    correction_version: int | None = Field(description="the correction the targets are "
                                           "compensated for (the controller's, read now)")
    zero_deg: list[float] = Field(description="what the controller's joints miss of the "
                                  "calibrated model's with that correction (model angles)")
    reached: int
    failed: int
    results: list[dict[str, Any]]


class CheckRequest(_In):
    poses: Annotated[int, Field(ge=6, le=9)] | None = Field(
        None, description="poses of the zero check, the three taught ones included "
        "(default: the daemon's [check] poses)")
    why: str | None = Field(None, max_length=500, description="recorded in the audit log")


class CheckOut(BaseModel):
    """A zero check (docs/check.md): `verdict` unchanged, moved or inconclusive once it
    succeeded; `result` its figures (changes_deg, sigma_deg, reason, robot_time_s, ...)."""

    id: str
    state: str
    trigger: str
    requested_by: str | None = None
    reference_run: str | None = None
    created_at: float
    finished_at: float | None = None
    phase: str | None = None
    progress: float = 0.0
    message: str | None = None
    observations: int = 0
    verdict: str | None = None
    result: dict[str, Any] | None = None
    failure: str | None = None
