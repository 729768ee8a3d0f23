"""The emulated cell's one world: the hidden truth and the arm's state, shared by the
three emulators (controller, pulser-receiver, digitizer)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uscald.config import CellConfig
from uscald.kinematics import Array, RobotModel
from uscald.protocols.pulser_ascii import FACTORY
from uscald.sim.clock import SimClock
from uscald.sim.twin import MOUNT_ERRORS, HiddenTruth, NoiseProfile, noise_profile


@dataclass
class ArmState:
    encoders_deg: Array
    drives_powered: bool = True
    e_stopped: bool = False
    mode_auto: bool = True
    moving: bool = False


@dataclass
class CellWorld:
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
    ) -> CellWorld:
        rng = np.random.default_rng(seed)
        prof = noise_profile(noise)
        truth = HiddenTruth.draw(
            rng, cell.block.to_block(), cell.transducer.to_mount(), offsets_deg=offsets_deg,
            errors=MOUNT_ERRORS["realistic" if noise == "realistic" else "none"], noise=prof,
            water_temperature_c=cell.water_temperature_c,
        )
        start = np.array(cell.teach[0].joints_deg)
        return cls(robot, truth, prof, SimClock(time_scale), rng, ArmState(start))

    def true_joints_rad(self) -> Array:
        out: Array = np.radians(self.arm.encoders_deg + self.truth.offsets_deg)
        return out
