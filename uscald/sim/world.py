"""The emulated cell's one world: the hidden truth and the arm's state, shared by the
three emulators (controller, pulser-receiver, digitizer)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from uscald.config import CellConfig
from uscald.kinematics import Array, RobotModel
from uscald.motion_time import move_duration_s
from uscald.protocols.pulser_ascii import FACTORY
from uscald.sim.clock import SimClock
from uscald.sim.physics import (
    DEFAULT_PHYSICS,
    IDEAL_TOLERANCES,
    DrawnArm,
    PhysicsProfile,
    Tolerances,
    physics_profile,
)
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
        # each joint's last direction of motion (+1 / -1): where its lost motion sits
        self.direction = np.ones(6)
        self.settles = 0  # how often the encoders were set (a cache key for the pose)

    @property
    def encoders_deg(self) -> Array:
        return self._enc

    @encoders_deg.setter
    def encoders_deg(self, value: Array) -> None:
        new = np.asarray(value, dtype=float).copy()
        step = new - self._enc
        moved = np.abs(step) > 1e-9
        self.direction = np.where(moved, np.sign(step), self.direction)
        self._enc = new
        self.settles += 1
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
    physics: PhysicsProfile = field(default_factory=lambda: physics_profile("ideal"))
    drawn_arm: DrawnArm | None = None  # the arm's lost motion, compliance, warm-up
    timing_rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    _imperfection: tuple[int, Array] | None = field(default=None, repr=False)
    _fired_at: dict[bytes, tuple[Array, Array]] = field(default_factory=dict, repr=False)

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
        physics: str = DEFAULT_PHYSICS,
        squint_tol_deg: float | None = None,
    ) -> CellWorld:
        """The truth differs from the model the daemon fits, as a real cell does: with
        realistic noise, by default, the arm has D-H errors (`model`, a twin.MODEL_ERRORS
        profile; None: DEFAULT_MODEL_ERRORS, "factory"), the block sits within the cell's
        stated levelling tolerance and the out-of-plane squint and the block's yaw (which
        no measurement of this kind sees) within its stated tolerances
        (`within_tolerances`; False: those three at zero). With noise "none" the cell is
        ideal unless `model` says otherwise: the nominal arm, levelled, no squint.

        `physics` (uscald.sim.physics) adds what real cells have: the arm's lost motion,
        compliance and warm-up (drawn last, from a generator of their own, so that the
        rest of the cell is the one `ideal` draws), the water's drift, the controller's
        motion time; and it says which tolerances the unseen errors are drawn within:
        `ideal` the former cell's tight ones (IDEAL_TOLERANCES), the others the cell's
        stated ones (its [transducer] and [block] tolerances). `squint_tol_deg` draws both
        squints within it whatever the profile (a real probe's tenths of a degree on the
        ideal profile's cell: benchmarks/device_accuracy.py --squint-tol)."""
        rng = np.random.default_rng(seed)
        prof = noise_profile(noise)
        phys = physics_profile(physics)
        realistic = noise == "realistic"
        errors = MOUNT_ERRORS["realistic" if realistic else "none"]
        if within_tolerances and realistic:
            tol = IDEAL_TOLERANCES if phys.tight_tolerances else cell_tolerances(cell)
            if squint_tol_deg is not None:
                tol = replace(tol, squint_in_plane_deg=squint_tol_deg,
                              squint_out_of_plane_deg=squint_tol_deg)
            errors = errors.within(
                squint_out_of_plane_tol_deg=tol.squint_out_of_plane_deg,
                yaw_tol_deg=tol.block_yaw_deg,
                levelling_tol_deg=tol.block_levelling_deg,
                squint_in_plane_tol_deg=tol.squint_in_plane_deg,
                squareness_tol_deg=tol.squareness_deg,
                flatness_mm=tol.flatness_mm)
        if model is None:
            model = DEFAULT_MODEL_ERRORS if realistic else "none"
        truth = HiddenTruth.draw(
            rng, cell.block.to_block(), cell.transducer.to_mount(), offsets_deg=offsets_deg,
            errors=errors, noise=prof, water_temperature_c=cell.water_temperature_c,
            robot=robot, model=model_errors(model),
        )
        start = np.array(cell.teach[0].joints_deg)
        arm = ArmState(start, noise=prof, rng=np.random.default_rng([seed, 1]))
        drawn = DrawnArm.draw(phys.arm, np.random.default_rng([seed, 2]), robot.gravity)
        return cls(robot, truth, prof, SimClock(time_scale), rng, arm, physics=phys,
                   drawn_arm=None if drawn.ideal else drawn,
                   timing_rng=np.random.default_rng([seed, 3]))

    @property
    def truth_robot(self) -> RobotModel:
        """The real arm's kinematics (the nominal model when the truth has no errors)."""
        return self.truth.kinematics(self.robot)

    def true_joints_rad(self) -> Array:
        """Where the joints really are: encoders, the zero's offsets, the arm's own error
        (repeatability and resolution; lost motion, gravity sag and warm-up where the
        physics has them)."""
        q = self.arm.encoders_deg + self.truth.offsets_deg + self.arm.error_deg
        true_deg = q + self.joint_imperfection_deg(q)
        lost = (np.zeros(6) if self.drawn_arm is None else self.drawn_arm.lost_motion_part_deg(
            self.truth_robot, np.radians(q), self.arm.direction))
        self._fired_at[_reading_key(self.arm.encoders_deg)] = (true_deg, lost)
        out: Array = np.radians(true_deg)
        return out

    def true_joints_at(self, encoders_deg: Array) -> Array | None:
        """For the scoring harness: where the joints really were (deg) when the echo was
        last measured at this encoder reading (None: never fired there)."""
        hit = self._fired_at.get(_reading_key(encoders_deg))
        return None if hit is None else hit[0]

    def lost_motion_at(self, encoders_deg: Array) -> Array | None:
        """For the scoring harness: the lost motion's share (deg) of where the joints were
        when the echo was last measured at this encoder reading."""
        hit = self._fired_at.get(_reading_key(encoders_deg))
        return None if hit is None else hit[1]

    def joint_imperfection_deg(self, q_deg: Array) -> Array:
        """Lost motion, gravity sag and warm-up drift at true angles `q_deg` (held for a
        settled pose: computed once per setting of the encoders and warm-up step)."""
        if self.drawn_arm is None:
            return np.zeros(6)
        key = self.arm.settles
        if self._imperfection is not None and self._imperfection[0] == key:
            return self._imperfection[1]
        err = self.drawn_arm.joint_error_deg(self.truth_robot, np.radians(q_deg),
                                             self.arm.direction, self.clock.now())
        self._imperfection = (key, err)
        return err

    def true_point(self, q_deg: Array, point_flange_mm: Array) -> Array:
        """Where a point fixed in the flange really goes at encoder readings q (..., 6),
        the arm's lost motion, sag and warm-up included as at the end of the run: each
        row approached from the one before it (the first from the arm's last motion)."""
        q = np.asarray(q_deg, dtype=float)
        rows = q.reshape(-1, 6) + self.truth.offsets_deg
        if self.drawn_arm is not None:
            out = np.empty_like(rows)
            direction, prev = self.arm.direction.copy(), None
            for i, r in enumerate(rows):
                if prev is not None:
                    step = r - prev
                    direction = np.where(np.abs(step) > 1e-9, np.sign(step), direction)
                out[i] = r + self.drawn_arm.joint_error_deg(
                    self.truth_robot, np.radians(r), direction, self.clock.now())
                prev = r
            rows = out
        F = self.truth_robot.flange(np.radians(rows))
        p: Array = F[:, :3, 3] + F[:, :3, :3] @ np.asarray(point_flange_mm, dtype=float)
        return p.reshape(*q.shape[:-1], 3)

    def move_time_s(self, delta_deg: Array, speed_pct: float) -> tuple[float, float, float]:
        """What a move costs the controller (s): before the arm moves (the command's way
        in), the trajectory, after it stops (the reply's way out, settling until
        isSettled()): the physics' ControllerTiming."""
        tm = self.physics.timing
        traj = move_duration_s(delta_deg, np.array(self.robot.speed_max_deg_s), speed_pct,
                               ramp_s=tm.ramp_s)
        before, after = tm.overhead_s(delta_deg, self.timing_rng)
        return before, traj, after

    def water_temperature_c(self) -> float:
        """The water's true temperature now: the cell's, drifting at the physics' rate."""
        return float(self.truth.water_temperature_c
                     + self.physics.water_drift_k_per_s * self.clock.now())


def _reading_key(encoders_deg: Array) -> bytes:
    return np.round(np.asarray(encoders_deg, dtype=float), 7).tobytes()


def cell_tolerances(cell: CellConfig) -> Tolerances:
    """What the cell config states: the holder's certificate and the block's fixture."""
    t, b = cell.transducer, cell.block
    return Tolerances(
        squint_in_plane_deg=t.squint_in_plane_tol_deg,
        squint_out_of_plane_deg=t.squint_out_of_plane_tol_deg,
        block_yaw_deg=b.yaw_tol_deg, block_levelling_deg=b.levelling_tol_deg,
        squareness_deg=b.squareness_tol_deg, flatness_mm=b.flatness_tol_mm)
