"""Configuration at the boundary: robot models and cell configs, validated by pydantic.

Files are TOML (robot models, cells) or the paper's D-H CSV (`--robot FILE.csv`). Every
error names the file, the field and the value. Degrees here; radians from `to_model()` on.
"""

from __future__ import annotations

import csv
import math
import sys
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from uscald.beam import ProbeSpec
from uscald.compliance import GravityModel, PointMass
from uscald.deployment import ScanVolume
from uscald.geometry import CalibrationBlock, TransducerMount, axis_vector
from uscald.kinematics import (
    CONTROLLER_CORRECTION_LIMIT_DEG,
    DHLink,
    JointConvention,
    RobotModel,
)

DEFAULT_ROBOT = "staubli_tx90l"
DEFAULT_CELL = "demo_cell"


class ConfigError(ValueError):
    """A configuration file or value is unusable; the message says which and why."""


Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Vec6 = Annotated[list[Finite], Field(min_length=6, max_length=6)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DHRow(_Strict):
    theta_offset_deg: Finite
    d_mm: Finite
    a_mm: Finite
    alpha_deg: Finite


class JointLimits(_Strict):
    """Travel ranges and nominal speeds. In a robot file with a [convention], in the
    controller's convention (the arm manual's numbers); RobotModel gets them in the
    model's."""

    min_deg: Vec6
    max_deg: Vec6
    speed_max_deg_s: Vec6

    @model_validator(mode="after")
    def _ordered(self) -> JointLimits:
        for j, (lo, hi) in enumerate(zip(self.min_deg, self.max_deg, strict=True)):
            if not lo < hi:
                raise ValueError(f"J{j + 1}: min_deg {lo} is not below max_deg {hi}")
        for j, v in enumerate(self.speed_max_deg_s):
            if v <= 0:
                raise ValueError(f"speed_max_deg_s J{j + 1}: {v} must be positive")
        return self


# Ranges used when a bare D-H table (CSV) gives none: the TX90 family's.
_DEFAULT_LIMITS = JointLimits(
    min_deg=[-180.0, -147.5, -145.0, -270.0, -115.0, -270.0],
    max_deg=[180.0, 147.5, 145.0, 270.0, 140.0, 270.0],
    speed_max_deg_s=[400.0, 400.0, 430.0, 540.0, 475.0, 760.0],
)


class ConventionConfig(_Strict):
    """The controller's joint convention: model_deg = sign * controller_deg + offset_deg.
    Without it the controller reads the model's angles (a bare D-H table)."""

    sign: Annotated[list[Literal[1, -1]], Field(min_length=6, max_length=6)] = [1] * 6
    offset_deg: Vec6 = [0.0] * 6

    @field_validator("sign", mode="before")
    @classmethod
    def _plain_int(cls, v: Any) -> Any:
        # TOML gives ints; 1.0 or true would slip through Literal's equality.
        if isinstance(v, list):
            for j, s in enumerate(v):
                if type(s) is not int:
                    raise ValueError(f"J{j + 1}: {s!r} must be the integer 1 or -1")
        return v

    def to_convention(self) -> JointConvention:
        return JointConvention(tuple(float(s) for s in self.sign), tuple(self.offset_deg))


class PointMassConfig(_Strict):
    """A mass the arm carries: on link `link` (1-6), at `position_mm` in that link's D-H
    frame (the frame at its far end)."""

    link: Annotated[int, Field(ge=1, le=6)]
    mass_kg: Annotated[float, Field(ge=0, le=500, allow_inf_nan=False)]
    position_mm: Vec3

    def to_point_mass(self) -> PointMass:
        return PointMass(self.link, self.mass_kg, (self.position_mm[0], self.position_mm[1],
                                                   self.position_mm[2]))


class RobotConfig(_Strict):
    name: str
    links: Annotated[list[DHRow], Field(min_length=6, max_length=6)]
    convention: ConventionConfig = ConventionConfig()
    limits: JointLimits = _DEFAULT_LIMITS
    # The links' and the tool's masses (uscald.compliance): the gravity torques that twist
    # the joints; none given, the identification cannot estimate the joints' compliance.
    masses: list[PointMassConfig] = []
    # The joints' stiffness as the arm's maker states it (N m/rad, 0: not stated) and the
    # fraction within which a real arm's is known: the identification compensates the
    # nominal sag and estimates the compliance within that tolerance.
    stiffness_nm_rad: Annotated[list[Annotated[float, Field(ge=0, allow_inf_nan=False)]],
                                Field(min_length=6, max_length=6)] = [0.0] * 6
    stiffness_tol: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = 0.5

    def to_model(self) -> RobotModel:
        conv = self.convention.to_convention()
        # The ranges are the controller's; the math checks model angles: converted once.
        lo, hi = conv.limits_to_model(np.array(self.limits.min_deg),
                                      np.array(self.limits.max_deg))
        return RobotModel(
            name=self.name,
            links=tuple(
                DHLink(math.radians(r.theta_offset_deg), r.d_mm, r.a_mm, math.radians(r.alpha_deg))
                for r in self.links
            ),
            joint_min_deg=tuple(float(v) for v in lo),
            joint_max_deg=tuple(float(v) for v in hi),
            # a sign or a zero shift does not change a joint's speed
            speed_max_deg_s=tuple(self.limits.speed_max_deg_s),
            gravity=GravityModel(tuple(m.to_point_mass() for m in self.masses),
                                 tuple(self.stiffness_nm_rad), self.stiffness_tol)
            if self.masses else None,
            convention=conv,
        )


class ProbeConfig(_Strict):
    """The probe as its certificate states it ([transducer.probe]); the defaults are the
    demo cell's 5 MHz, 12.7 mm flat probe."""

    frequency_mhz: Annotated[float, Field(gt=0, le=50, allow_inf_nan=False)] = 5.0
    # -6 dB fractional bandwidth of the echo's spectrum
    bandwidth: Annotated[float, Field(gt=0, le=1.5, allow_inf_nan=False)] = 0.6
    diameter_mm: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 12.7
    # geometric focal length in water; absent (or null) for a flat probe
    focal_mm: Annotated[float | None, Field(gt=0, le=1000, allow_inf_nan=False)] = None

    def to_spec(self) -> ProbeSpec:
        return ProbeSpec(self.frequency_mhz, self.diameter_mm, self.bandwidth, self.focal_mm)


class TransducerConfig(_Strict):
    """The transducer in its holder: face centre and beam axis in the flange frame."""

    face_mm: Vec3
    beam: Vec3
    water_path_min_mm: Finite = 20.0
    water_path_max_mm: Finite = 150.0
    # The beam's squint across the plane of joint 6's axis and the beam, within which the
    # holder's certificate states it: no measurement of this kind can tell it from joint
    # 6's offset, so it enters joint 6's sigma as a systematic term (docs/method.md).
    squint_out_of_plane_tol_deg: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.0
    # The squint in the plane of joint 6's axis and the beam: the identification
    # estimates it; the certificate's tolerance bounds what the emulated truth draws.
    squint_in_plane_tol_deg: Annotated[float, Field(ge=0, le=2, allow_inf_nan=False)] = 0.3
    probe: ProbeConfig = ProbeConfig()

    @field_validator("beam")
    @classmethod
    def _nonzero(cls, v: list[float]) -> list[float]:
        if math.hypot(*v) < 1e-9:
            raise ValueError(f"beam {v}: must be a non-zero direction")
        return v

    @model_validator(mode="after")
    def _range(self) -> TransducerConfig:
        if not 0 < self.water_path_min_mm < self.water_path_max_mm:
            raise ValueError(
                f"water path range [{self.water_path_min_mm}, {self.water_path_max_mm}] mm "
                "is not an increasing positive range"
            )
        return self

    def to_mount(self) -> TransducerMount:
        return TransducerMount(
            np.array(self.face_mm), np.array(self.beam),
            self.water_path_min_mm, self.water_path_max_mm,
        )


class BlockConfig(_Strict):
    """The calibration block: three faces at right angles meeting at `corner_mm`."""

    corner_mm: Vec3
    normals: Annotated[list[str], Field(min_length=3, max_length=3)] = ["-x", "+y", "+z"]
    size_mm: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 250.0
    # The block's yaw about base z, within which its fixture holds it: no measurement of
    # this kind can tell it from joint 1's offset (a systematic term of joint 1's sigma).
    yaw_tol_deg: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.0
    # How level the block sits (about base x and y), as it was set up: above zero the
    # identification estimates the levelling with the offsets (left out, +-0.05 deg
    # costs joint 2 up to 0.05 deg: docs/method.md, section 6).
    levelling_tol_deg: Annotated[float, Field(ge=0, le=2, allow_inf_nan=False)] = 0.0
    # The faces' form as the block's certificate states it: each face's squareness to
    # the others and its flatness (peak to valley). Neither is modelled by the fit: they
    # are what the emulated cell's truth draws within.
    squareness_tol_deg: Annotated[float, Field(ge=0, le=0.5, allow_inf_nan=False)] = 0.0
    flatness_tol_mm: Annotated[float, Field(ge=0, le=0.5, allow_inf_nan=False)] = 0.0

    @field_validator("normals")
    @classmethod
    def _axes(cls, v: list[str]) -> list[str]:
        for name in v:
            axis_vector(name)
        if len({n.strip("+-") for n in v}) != 3:
            raise ValueError(f"normals {v}: need one face normal along each of x, y and z")
        return v

    def to_block(self) -> CalibrationBlock:
        return CalibrationBlock(
            np.array(self.corner_mm), np.array([axis_vector(n) for n in self.normals]),
            self.size_mm,
        )


class TeachPose(_Strict):
    """A pose, roughly taught by jogging, at which the echo of a face is found."""

    face: Annotated[int, Field(ge=0, le=2)]
    joints_deg: Vec6


class PulserConfig(_Strict):
    """The pulser-receiver settings a calibration writes and verifies by read-back
    (drivers/pulser/COMMANDS.md). `gain_db` sets the normal-incidence echo near
    `expected_echo_pct`; the echo search raises it while it acquires."""

    energy_uj: Literal[13, 26, 52, 104] = 26
    damping_ohm: Literal[15, 17, 20, 25, 34, 50, 100, 500] = 50
    prf_hz: Annotated[int, Field(ge=100, le=5000, multiple_of=100)] = 1000
    gain_db: Annotated[float, Field(ge=-20.0, le=52.0, multiple_of=0.5)] = 20.0
    high_pass_mhz: Literal[0, 1, 5] = 1
    low_pass_mhz: Literal[3, 10, 20, 35] = 10
    expected_echo_pct: Annotated[float, Field(gt=0, le=100)] = 60.0

    def commands(self) -> dict[str, str | float | int]:
        return {"EN": self.energy_uj, "DA": self.damping_ohm, "PR": self.prf_hz,
                "GN": f"{self.gain_db:.1f}", "HP": self.high_pass_mhz,
                "LP": self.low_pass_mhz, "TR": "INT"}


class RunChecks(_Strict):
    """What a calibration must satisfy before and after it solves; a failed check fails
    the run with its reason and writes nothing."""

    max_zero_error_deg: Annotated[float, Field(gt=0, le=10)] = 5.0
    water_temperature_range_c: tuple[Finite, Finite] = (10.0, 35.0)
    max_residual_rms_deg: Annotated[float, Field(gt=0)] = 0.02
    max_residual_rms_mm: Annotated[float, Field(gt=0)] = 0.05
    max_variance_factor: Annotated[float, Field(gt=0)] = 25.0
    max_condition_number: Annotated[float, Field(gt=1)] = 1000.0
    max_offset_sigma_deg: Annotated[float, Field(gt=0)] = 0.01
    # A joint whose zero these measurements see only up to a stated tolerance (the
    # beam's out-of-plane squint for joint 6, the block's yaw for joint 1): its measured
    # sigma must meet max_offset_sigma_deg, and what the tolerance leaves unknown must
    # stay within this; the run names the joint and what would observe it.
    max_tolerance_sigma_deg: Annotated[float, Field(gt=0, le=1)] = 0.3
    # the controller refuses more (PROTOCOL.md): a tighter limit only
    max_correction_deg: Annotated[float, Field(gt=0, le=CONTROLLER_CORRECTION_LIMIT_DEG)] = (
        CONTROLLER_CORRECTION_LIMIT_DEG)
    max_verification_height_mm: Annotated[float, Field(gt=0)] = 0.1

    @model_validator(mode="after")
    def _range(self) -> RunChecks:
        lo, hi = self.water_temperature_range_c
        if not lo < hi:
            raise ValueError(f"water_temperature_range_c [{lo}, {hi}]: min not below max")
        return self


class IdentificationConfig(_Strict):
    """What the calibration estimates. "extended" (the default: a real arm's D-H table is
    never the nominal one) fits the joint offsets with the D-H deltas, the block's
    levelling, the squint and the sound speed, reduced to what the observations can
    identify (the paper's "other parameters", section 5.2), on the longer fine plan
    (planning.EXTENDED_FINE); "offsets" fits the offsets with the mount's and the
    block's unknowns only, on the plain plan, for an arm whose table is known."""

    model: Literal["extended", "offsets"] = "extended"
    # With the extended model: the joints whose compliance (their twist under the gravity
    # torque of the robot model's masses) is compensated at the robot model's stated
    # stiffness and estimated within its tolerance; gravity loads joints 2 and 3 most.
    # [] (the default) for a rigid arm's model; a robot model without masses has none.
    compliance_joints: Annotated[list[Annotated[int, Field(ge=1, le=6)]],
                                 Field(max_length=6)] = []
    # With the extended model: each joint's lost motion (gear backlash), seen where the
    # gravity torque puts the gear on the other flank at some poses (every search
    # approaches from one side: uscald.compliance.lost_motion_flank); a robot model
    # without masses has none.
    lost_motion: bool = True

    @field_validator("compliance_joints")
    @classmethod
    def _distinct(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v):
            raise ValueError(f"compliance_joints {v}: a joint is named twice")
        return v


class ScanVolumeConfig(_Strict):
    """Where the cell's own programs move the tool ([scan_volume]): the deployable offsets
    (uscald.deployment) are fitted over poses drawn here. A box in the base frame that
    the tool point (the transducer's face centre) moves in, the beam within a cone about
    a direction, the tool's roll about the beam within +-roll_deg of the reference
    pose's, which also says the arm's configuration (model angles; default the cell's
    verification_reference_deg)."""

    box_min_mm: Vec3
    box_max_mm: Vec3
    beam_direction: Vec3 = [0.0, 0.0, -1.0]
    cone_half_angle_deg: Annotated[float, Field(ge=0, le=60, allow_inf_nan=False)] = 15.0
    roll_deg: Annotated[float, Field(ge=0, le=180, allow_inf_nan=False)] = 30.0
    samples: Annotated[int, Field(ge=50, le=5000)] = 200
    # the orientation's weight in the fit: the spot a turned beam moves on the part at
    # this water path (0: the tool point's position alone)
    orientation_lever_mm: Annotated[float, Field(ge=0, le=1000, allow_inf_nan=False)] = 60.0
    reference_deg: Vec6 | None = None
    seed: Annotated[int, Field(ge=0)] = 0

    @model_validator(mode="after")
    def _box(self) -> ScanVolumeConfig:
        for i, (lo, hi) in enumerate(zip(self.box_min_mm, self.box_max_mm, strict=True)):
            if not lo < hi:
                raise ValueError(f"box_min_mm[{i}] {lo} is not below box_max_mm[{i}] {hi}")
        if math.hypot(*self.beam_direction) < 1e-9:
            raise ValueError(f"beam_direction {self.beam_direction}: must be a non-zero "
                             "direction")
        return self


class CellConfig(_Strict):
    name: str
    robot: str = DEFAULT_ROBOT
    transducer: TransducerConfig
    block: BlockConfig
    water_temperature_c: Annotated[float, Field(ge=0, le=60)] = 20.0
    teach: Annotated[list[TeachPose], Field(min_length=3)]
    verification_reference_deg: Vec6
    pulser: PulserConfig = PulserConfig()
    checks: RunChecks = RunChecks()
    identification: IdentificationConfig = IdentificationConfig()
    # Where the cell's programs scan (absent: over the block's top face, between the
    # transducer's water paths, the beam down onto it).
    scan_volume: ScanVolumeConfig | None = None
    # What a run writes to the controller (and the zero adjustment prints): "deployable",
    # the offsets that make the controller's nominal kinematics best reach the scan
    # volume under the calibrated model, or "identified", the joints' own zeros (the
    # right ones for a cell that sends only compensated joint targets).
    correction: Literal["deployable", "identified"] = "deployable"

    def scan_volume_of(self) -> ScanVolume:
        """The [scan_volume] as uscald.deployment takes it, or the default over the
        block's top face."""
        v = self.scan_volume
        if v is None:
            block = self.block.to_block()
            top = int(np.argmax(block.face_normals[:, 2]))
            n = block.face_normals[top]
            t = self.transducer
            ends = [block.face_point(top, 0.0, 0.0) + t.water_path_min_mm * n,
                    block.face_point(top, block.size_mm, block.size_mm)
                    + t.water_path_max_mm * n]
            v = ScanVolumeConfig(box_min_mm=[float(x) for x in np.minimum(*ends)],
                                 box_max_mm=[float(x) for x in np.maximum(*ends)],
                                 beam_direction=[float(-x) + 0.0 for x in n])
        ref = tuple(self.verification_reference_deg)
        return ScanVolume(
            (v.box_min_mm[0], v.box_min_mm[1], v.box_min_mm[2]),
            (v.box_max_mm[0], v.box_max_mm[1], v.box_max_mm[2]),
            (v.beam_direction[0], v.beam_direction[1], v.beam_direction[2]),
            v.cone_half_angle_deg, v.roll_deg, v.samples,
            ref if v.reference_deg is None else tuple(v.reference_deg),
            v.orientation_lever_mm, v.seed)


# ---------------------------------------------------------------- loading
def _search_dirs(kind: str, top: str = "config") -> list[Path]:
    """A checkout's folder first, then where a wheel installs it (<prefix>/share/uscald)."""
    here = Path(__file__).resolve().parent.parent / top / kind
    return [here, Path(sys.prefix) / "share" / "uscald" / (kind if top == "config" else
                                                            f"{top}/{kind}")]


def driver_file(device: str, name: str) -> Path:
    """A file shipped with a driver (drivers/<device>/<name>), e.g. the digitizer's DBC."""
    for d in _search_dirs(device, top="drivers"):
        if (d / name).exists():
            return d / name
    raise ConfigError(f"driver file {device}/{name}: not found in "
                      + ", ".join(str(d) for d in _search_dirs(device, top="drivers")))


def _find(kind: str, name: str) -> Path:
    p = Path(name)
    if p.suffix and p.exists():
        return p
    for d in _search_dirs(kind):
        cand = d / f"{name}.toml"
        if cand.exists():
            return cand
    if p.suffix:
        raise ConfigError(f"{name}: no such file")
    looked = ", ".join(str(d) for d in _search_dirs(kind))
    raise ConfigError(f"{kind[:-1]} {name!r}: not found in {looked}")


def _validation_message(path: Path, err: ValidationError) -> str:
    e = err.errors()[0]
    loc = ".".join(str(x) for x in e["loc"]) or "(top level)"
    value = e.get("input")
    shown = "" if isinstance(value, dict) else f" (value: {value!r})"
    return f"{path}: {loc}: {e['msg']}{shown}"


def _load_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


_CSV_COLUMNS = ("joint", "theta_offset_deg", "d_mm", "a_mm", "alpha_deg")


def load_dh_csv(path: Path) -> RobotConfig:
    """A D-H table in the paper's CSV format (paper_table1_dh.csv); TX90 ranges apply."""
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
            fields = rows[0].keys() if rows else []
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    missing = [c for c in _CSV_COLUMNS if c not in fields]
    if missing:
        raise ConfigError(f"{path}: missing column {', '.join(missing)}")
    if len(rows) != 6:
        raise ConfigError(f"{path}: needs 6 joint rows, has {len(rows)}")
    links = []
    for i, row in enumerate(rows, start=2):
        vals: dict[str, float] = {}
        for c in _CSV_COLUMNS[1:]:
            raw = (row.get(c) or "").strip()
            try:
                v = float(raw)
            except ValueError:
                raise ConfigError(
                    f"{path}: line {i}, column {c}: {raw!r} is not a number"
                ) from None
            if not math.isfinite(v):
                raise ConfigError(f"{path}: line {i}, column {c}: {raw!r} is not a finite number")
            vals[c] = v
        links.append(DHRow(**vals))
    return RobotConfig(name=path.stem, links=links)


def load_robot(name_or_path: str = DEFAULT_ROBOT) -> RobotModel:
    path = _find("robots", name_or_path)
    if path.suffix.lower() == ".csv":
        return load_dh_csv(path).to_model()
    try:
        return RobotConfig.model_validate(_load_toml(path)).to_model()
    except ValidationError as exc:
        raise ConfigError(_validation_message(path, exc)) from None


def load_cell(name_or_path: str = DEFAULT_CELL) -> CellConfig:
    path = _find("cells", name_or_path)
    try:
        return CellConfig.model_validate(_load_toml(path))
    except ValidationError as exc:
        raise ConfigError(_validation_message(path, exc)) from None
