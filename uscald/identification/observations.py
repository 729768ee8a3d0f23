"""What one measurement is, and the result every identification method returns."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from uscald.kinematics import Array

JOINT_NAMES = ("J1", "J2", "J3", "J4", "J5", "J6")


@dataclass(frozen=True)
class Observation:
    """The arm at encoder reading `joints_deg`, the beam at normal incidence on block face
    `face` (index into the block's faces), `water_path_mm` along the beam (from the time of
    flight at the sound speed the daemon assumes). `holder` 1: measured with the holder
    in its second orientation (a reversal, IdentificationOptions.reversal), 0: as
    mounted."""

    joints_deg: Array
    face: int
    water_path_mm: float
    holder: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints_deg", np.asarray(self.joints_deg, dtype=float))


@dataclass(frozen=True)
class ObservationSet:
    """Observations stacked for vectorised evaluation."""

    joints_deg: Array  # (m, 6)
    face: np.ndarray  # (m,) int
    water_path_mm: Array  # (m,)
    holder: np.ndarray | None = None  # (m,) int, 0 or 1 (None: all 0)

    def __post_init__(self) -> None:
        h = (np.zeros(len(self.face), dtype=int) if self.holder is None
             else np.asarray(self.holder, dtype=int))
        object.__setattr__(self, "holder", h)

    @property
    def holders(self) -> np.ndarray:
        assert self.holder is not None
        return self.holder

    @classmethod
    def of(cls, observations: list[Observation]) -> ObservationSet:
        if not observations:
            return cls(np.zeros((0, 6)), np.zeros(0, dtype=int), np.zeros(0))
        return cls(
            np.array([o.joints_deg for o in observations], dtype=float),
            np.array([o.face for o in observations], dtype=int),
            np.array([o.water_path_mm for o in observations], dtype=float),
            np.array([o.holder for o in observations], dtype=int),
        )

    def __len__(self) -> int:
        return int(self.joints_deg.shape[0])


@dataclass(frozen=True)
class Parameter:
    """One identified quantity, in the unit it is reported in."""

    name: str
    value: float
    sigma: float
    unit: str


@dataclass(frozen=True)
class BeamEstimate:
    """The beam's direction calibrated with the zero (docs/method.md, section 13).

    Joint 6's offset and the out-of-plane squint turn the beam about the same axis: the
    observations determine their combination, the beam's azimuth, and each alone only to
    the certificate's tolerance (their prior) unless a reversal separates them.
    `j6_beam_deg` is joint 6's offset that makes the beam right with the configured tool
    beam (`mount.beam`), the squint at its estimate: joint 6's offset plus the squinted
    beam's azimuth about joint 6's axis; `tool_beam` is the beam in the flange frame that
    goes with it (the in-plane squint only, which no joint offset takes up).
    `j6_zero_*` is joint 6's mechanical zero (CalibrationResult.offsets_deg[5]) and its
    honest sigma; `zero_determined` says whether the observations determine it (its
    sigma at most a third of what the squint's tolerance alone leaves)."""

    in_plane_deg: float
    in_plane_sigma_deg: float
    out_of_plane_deg: float
    out_of_plane_sigma_deg: float
    j6_beam_deg: float
    j6_beam_sigma_deg: float
    j6_zero_deg: float
    j6_zero_sigma_deg: float
    zero_determined: bool
    beam_flange: Array  # the squinted beam in the flange frame (with j6_zero_deg)
    tool_beam: Array  # ... turned onto j6_beam_deg: what the configured tool should say
    reversal: str | None = None  # the reversal observed in, if any

    def as_dict(self) -> dict[str, object]:
        return {"in_plane_deg": self.in_plane_deg, "in_plane_sigma_deg": self.in_plane_sigma_deg,
                "out_of_plane_deg": self.out_of_plane_deg,
                "out_of_plane_sigma_deg": self.out_of_plane_sigma_deg,
                "j6_beam_deg": self.j6_beam_deg, "j6_beam_sigma_deg": self.j6_beam_sigma_deg,
                "j6_zero_deg": self.j6_zero_deg, "j6_zero_sigma_deg": self.j6_zero_sigma_deg,
                "zero_determined": self.zero_determined,
                "beam_flange": [float(v) for v in self.beam_flange],
                "tool_beam": [float(v) for v in self.tool_beam],
                "reversal": self.reversal}


@dataclass
class CalibrationResult:
    """Joint offsets with their uncertainty and the evidence behind them.

    offsets: true joint angle = encoder reading + offset (the paper's theta_A = theta_N +
    delta_theta). `offset_sigma_deg` is NaN where a method gives no uncertainty (the
    paper's first-order method).
    """

    method: str
    offsets_deg: Array
    offset_sigma_deg: Array
    parameters: list[Parameter] = field(default_factory=list)
    singular_values: Array = field(default_factory=lambda: np.zeros(0))
    condition_number: float = float("nan")
    correlations: list[tuple[str, str, float]] = field(default_factory=list)
    residuals: Array = field(default_factory=lambda: np.zeros((0, 3)))
    residual_units: tuple[str, str, str] = ("deg", "deg", "mm")
    variance_factor: float = float("nan")
    warnings: list[str] = field(default_factory=list)
    n_observations: int = 0
    iterations: int = 0
    degrees_of_freedom: int = 0
    prior_condition_number: float = float("nan")  # columns scaled by the prior ranges
    # offset_sigma_deg is the two in quadrature: the noise's part (the covariance) and
    # the systematic part, from what is known only within a tolerance (each source's
    # effect on the offsets, deg, per joint, in `systematic_sources_deg`)
    offset_sigma_random_deg: Array = field(default_factory=lambda: np.zeros(0))
    offset_sigma_systematic_deg: Array = field(default_factory=lambda: np.zeros(0))
    systematic_sources_deg: dict[str, list[float]] = field(default_factory=dict)
    # the extended identification: the parameters kept, and in words what was fixed
    identifiable: list[str] = field(default_factory=list)
    not_identifiable: list[str] = field(default_factory=list)
    # The beam's direction with the zero (both squints estimated): None where the fit
    # does not estimate the out-of-plane squint. `beam_offsets_deg` are the offsets with
    # joint 6's the beam's (BeamEstimate.j6_beam_deg), `beam_offset_sigma_deg` their
    # sigmas (joint 6's the combination's): what the deployment, the compensated targets
    # and the correction use (for_beam); empty: the offsets themselves.
    beam: BeamEstimate | None = None
    beam_offsets_deg: Array = field(default_factory=lambda: np.zeros(0))
    beam_offset_sigma_deg: Array = field(default_factory=lambda: np.zeros(0))

    def for_beam(self) -> CalibrationResult:
        """This result with the offsets the beam needs in place of the mechanical ones
        (joint 6's the combination with the squint, its sigma the combination's): what
        the cell's configured tool is driven with. Itself where there is no beam
        estimate."""
        if len(self.beam_offsets_deg) != 6:
            return self
        return replace(self, offsets_deg=np.array(self.beam_offsets_deg, dtype=float),
                       offset_sigma_deg=np.array(self.beam_offset_sigma_deg, dtype=float))

    def parameter(self, name: str) -> Parameter:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    def summary_dict(self) -> dict[str, object]:
        return {
            "method": self.method,
            "offsets_deg": [float(v) for v in self.offsets_deg],
            "offset_sigma_deg": [float(v) for v in self.offset_sigma_deg],
            "parameters": [
                {"name": p.name, "value": p.value, "sigma": p.sigma, "unit": p.unit}
                for p in self.parameters
            ],
            "condition_number": float(self.condition_number),
            "correlations": [[a, b, float(r)] for a, b, r in self.correlations],
            "variance_factor": float(self.variance_factor),
            "warnings": list(self.warnings),
            "n_observations": self.n_observations,
            "degrees_of_freedom": self.degrees_of_freedom,
            "prior_condition_number": float(self.prior_condition_number),
            "offset_sigma_random_deg": [float(v) for v in self.offset_sigma_random_deg],
            "offset_sigma_systematic_deg": [float(v) for v in self.offset_sigma_systematic_deg],
            "systematic_sources_deg": dict(self.systematic_sources_deg),
            "identifiable": list(self.identifiable),
            "not_identifiable": list(self.not_identifiable),
            "beam": None if self.beam is None else self.beam.as_dict(),
            "beam_offsets_deg": [float(v) for v in self.beam_offsets_deg],
            "beam_offset_sigma_deg": [float(v) for v in self.beam_offset_sigma_deg],
        }


class IdentificationError(ValueError):
    """The observations cannot give the offsets asked for; the message says why."""


class UnobservableError(IdentificationError):
    """Some parameters cannot be told apart by these observations."""

    def __init__(self, message: str, parameters: list[str]) -> None:
        super().__init__(message)
        self.parameters = parameters

    def __reduce__(self) -> tuple[Any, ...]:  # raised in the daemon's worker process
        return (type(self), (str(self), self.parameters))


class GrossError(IdentificationError):
    """The observations do not fit the model: the chi-square test of the variance factor
    (or of one observation) failed. `observation` is the index of the observation found
    to explain it (None if no single one does), `kind` says what is wrong with it
    ("mislabelled face", "outlier" or "misfit"), `fits_face` the face a mislabelled
    observation fits."""

    def __init__(
        self, message: str, *, observation: int | None, kind: str, variance_factor: float,
        limit: float, fits_face: int | None = None,
    ) -> None:
        super().__init__(message)
        self.observation = observation
        self.kind = kind
        self.variance_factor = variance_factor
        self.limit = limit
        self.fits_face = fits_face

    def __reduce__(self) -> tuple[Any, ...]:  # raised in the daemon's worker process
        return (functools.partial(type(self), observation=self.observation, kind=self.kind,
                                  variance_factor=self.variance_factor, limit=self.limit,
                                  fits_face=self.fits_face), (str(self),))
