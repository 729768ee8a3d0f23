"""The emulated cell's one world: the hidden truth and the arm's state, shared by the
three emulators (controller, pulser-receiver, digitizer)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uscald.config import CellConfig
from uscald.kinematics import Array, RobotModel
from uscald.protocols.pulser_ascii import FACTORY
from uscald.sim.clock import SimClock
from uscald.sim.twin import (
    DEFAULT_MODEL_ERRORS,
    MOUNT_ERRORS,
    HiddenTruth,
    NoiseProfile,
    model_errors,
    noise_profile,
)

# Lever arm turning the tool point's repeatability (mm) into joint angles: about the
# TX90L's reach at the demo cell's poses.
REPEATABILITY_LEVER_MM = 800.0


class ArmState:
    """The arm's encoders and drives. The encoders are held in the model's angles (the
    world's truth is the model's); the emulated controller reads and drives them through
    the robot config's joint convention, as its own. The real joints differ from what
    the encoders read by the arm's repeatability and the encoders' resolution: a new
    draw each time the encoders are set (each settled pose), from the world's generator."""

    def __init__(self, encoders_deg: Array, *, drives_powered: bool = True,
                 e_stopped: bool = False, mode_auto: bool = True, moving: bool = False,
                 noise: NoiseProfile | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.drives_powered = drives_powered
        self.e_stopped = e_stopped
        self.mode_auto = mode_auto
        self.moving = moving
        self._noise = noise
        self._rng = rng
        self.error_deg = np.zeros(6)
        self._enc = np.asarray(encoders_deg, dtype=float).copy()

    @property
    def encoders_deg(self) -> Array:
        return self._enc

    @encoders_deg.setter
    def encoders_deg(self, value: Array) -> None:
        self._enc = np.asarray(value, dtype=float).copy()
        n, rng = self._noise, self._rng
        if n is None or rng is None:
            return
        rep = np.degrees(n.repeatability_sigma_mm / REPEATABILITY_LEVER_MM)
        self.error_deg = (rng.normal(0.0, rep, 6) if rep > 0 else np.zeros(6)) + (
            rng.uniform(-0.5, 0.5, 6) * n.encoder_quantum_deg)


@dataclass
class CellWorld:
    """`robot` is the nominal model (the controller's own, for its travel ranges and its
    tool moves); the physics runs on `truth_robot`, the real arm's."""

    robot: RobotModel
    truth: HiddenTruth
    noise: NoiseProfile
    clock: SimClock
    rng: np.random.Generator
    arm: ArmState = field(default_factory=lambda: ArmState(np.zeros(6)))
    pulser: dict[str, str] = field(default_factory=lambda: dict(FACTORY))

    @classmethod
    def build(
        cls,
        robot: RobotModel,
        cell: CellConfig,
        seed: int,
        *,
        offsets_deg: Array | None = None,
        noise: str = "realistic",
        time_scale: float = 0.0,
        model: str | None = None,
        within_tolerances: bool = True,
    ) -> CellWorld:
        """The truth differs from the model the daemon fits, as a real cell does: with
        realistic noise, by default, the arm has D-H errors (`model`, a twin.MODEL_ERRORS
        profile; None: DEFAULT_MODEL_ERRORS, "factory"), the block sits within the cell's
        stated levelling tolerance and the out-of-plane squint and the block's yaw (which
        no measurement of this kind sees) within its stated tolerances
        (`within_tolerances`; False: those three at zero). With noise "none" the cell is
        ideal unless `model` says otherwise: the nominal arm, levelled, no squint."""
        rng = np.random.default_rng(seed)
        prof = noise_profile(noise)
        realistic = noise == "realistic"
        errors = MOUNT_ERRORS["realistic" if realistic else "none"]
        if within_tolerances and realistic:
            errors = errors.within(
                squint_out_of_plane_tol_deg=cell.transducer.squint_out_of_plane_tol_deg,
                yaw_tol_deg=cell.block.yaw_tol_deg,
                levelling_tol_deg=cell.block.levelling_tol_deg)
        if model is None:
            model = DEFAULT_MODEL_ERRORS if realistic else "none"
        truth = HiddenTruth.draw(
            rng, cell.block.to_block(), cell.transducer.to_mount(), offsets_deg=offsets_deg,
            errors=errors, noise=prof, water_temperature_c=cell.water_temperature_c,
            robot=robot, model=model_errors(model),
        )
        start = np.array(cell.teach[0].joints_deg)
        arm = ArmState(start, noise=prof, rng=np.random.default_rng([seed, 1]))
        return cls(robot, truth, prof, SimClock(time_scale), rng, arm)

    @property
    def truth_robot(self) -> RobotModel:
        """The real arm's kinematics (the nominal model when the truth has no errors)."""
        return self.truth.kinematics(self.robot)

    def true_joints_rad(self) -> Array:
        """Where the joints really are: encoders, the zero's offsets, the arm's own error."""
        out: Array = np.radians(self.arm.encoders_deg + self.truth.offsets_deg
                                + self.arm.error_deg)
        return out
