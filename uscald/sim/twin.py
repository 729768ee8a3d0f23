"""The geometric twin: the cell's hidden truth and what an ideal measurement reads.

The twin knows what the daemon does not: the arm's real joint offsets, where the block
really is (and how it is tilted), how the transducer really sits on the flange (beam
squint, face position) and the real water temperature. Asked for an observation at a
commanded pose, it does what an ideal echo search does (it turns the wrist until the
real beam is at normal incidence on the face) and returns what the encoders and the time
of flight would read, spoilt by a named noise profile. Every draw comes from one
numpy Generator seeded at construction: the same seed and the same calls give the same
readings.

The emulated devices (issue 3) put acoustics and wire protocols around this world; the
twin itself stays the shortcut for the math's tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from uscald.acoustics import sound_speed_water_m_s
from uscald.errors import NoEchoError
from uscald.geometry import CalibrationBlock, FaceForm, TransducerMount, turned_mount
from uscald.identification.observations import Observation
from uscald.kinematics import Array, DHLink, RobotModel, aim_wrist, rotvec_to_matrix


@dataclass(frozen=True)
class NoiseProfile:
    """Measurement noise of the cell, each a standard deviation (or a step)."""

    name: str
    incidence_angle_sigma_deg: float = 0.0  # where the echo search stops, per tangent
    distance_sigma_mm: float = 0.0  # time-of-flight reading, as a length
    repeatability_sigma_mm: float = 0.0  # the arm's position at a reading, per axis
    encoder_quantum_deg: float = 0.0  # reading resolution (0: exact)
    water_temperature_sigma_k: float = 0.0  # thermometer error, one draw per run


NOISE_PROFILES: dict[str, NoiseProfile] = {
    "none": NoiseProfile("none"),
    "realistic": NoiseProfile(
        "realistic",
        incidence_angle_sigma_deg=0.01,
        distance_sigma_mm=0.01,
        repeatability_sigma_mm=0.01,
        encoder_quantum_deg=0.0005,
        water_temperature_sigma_k=0.1,
    ),
}


def noise_profile(name: str) -> NoiseProfile:
    try:
        return NOISE_PROFILES[name]
    except KeyError:
        raise ValueError(
            f"noise profile {name!r}: expected one of {', '.join(NOISE_PROFILES)}"
        ) from None


@dataclass(frozen=True)
class ModelErrors:
    """How far the real arm's D-H table may be from the nominal one: each link's d and a
    (mm), alpha and theta (deg) drawn uniformly within these. Link 6's d, a and alpha
    are left out: with the holder they form one rigid flange-to-beam transform, whose
    errors are the mount's (face error, squint)."""

    name: str
    length_max_mm: float = 0.0
    angle_max_deg: float = 0.0


MODEL_ERRORS: dict[str, ModelErrors] = {
    "none": ModelErrors("none"),
    "factory": ModelErrors("factory", 0.1, 0.005),  # a well-made arm
    "worn": ModelErrors("worn", 0.3, 0.02),
}
# The emulated cell's arm, by default (uscald.sim.world.CellWorld): a well-made one, not
# the nominal table the daemon fits (a truth that shares the fit's model would hide a
# model error).
DEFAULT_MODEL_ERRORS = "factory"


def model_errors(name: str) -> ModelErrors:
    try:
        return MODEL_ERRORS[name]
    except KeyError:
        raise ValueError(
            f"model errors {name!r}: expected one of {', '.join(MODEL_ERRORS)}"
        ) from None


def perturbed_robot(robot: RobotModel, errors: ModelErrors,
                    rng: np.random.Generator) -> RobotModel:
    """The nominal table with each link's d, a, alpha and theta drawn within `errors`
    (none drawn for the profile "none": the nominal model itself)."""
    if errors.length_max_mm == 0 and errors.angle_max_deg == 0:
        return robot
    dl = rng.uniform(-1, 1, (6, 2)) * errors.length_max_mm
    da = np.radians(rng.uniform(-1, 1, (6, 2)) * errors.angle_max_deg)
    dl[5] = 0.0  # link 6's d, a, alpha: the mount's (ModelErrors)
    da[5, 1] = 0.0
    links = tuple(
        DHLink(lk.theta_offset_rad + float(da[i, 0]), lk.d_mm + float(dl[i, 0]),
               lk.a_mm + float(dl[i, 1]), lk.alpha_rad + float(da[i, 1]))
        for i, lk in enumerate(robot.links)
    )
    return replace(robot, name=f"{robot.name} ({errors.name} errors)", links=links)


@dataclass(frozen=True)
class MountErrors:
    """How far the real transducer mounting may be from the holder drawing."""

    squint_in_plane_max_deg: float = 0.3
    squint_out_of_plane_max_deg: float = 0.0
    face_error_max_mm: float = 1.0
    block_position_error_max_mm: float = 5.0
    block_tilt_max_deg: float = 0.0  # about base x and y: how level the block sits
    block_yaw_max_deg: float = 0.0  # about base z
    squareness_max_deg: float = 0.0  # each face's normal off its nominal, per axis
    flatness_max_mm: float = 0.0  # each face's height error (peak), smooth over the face

    def within(self, *, squint_out_of_plane_tol_deg: float, yaw_tol_deg: float,
               levelling_tol_deg: float | None = None,
               squint_in_plane_tol_deg: float | None = None,
               squareness_tol_deg: float = 0.0, flatness_mm: float = 0.0) -> MountErrors:
        """The same, with the unobservable errors drawn within the cell's stated
        tolerances (the holder's certificate, the block's fixture) and, given, the
        block's levelling, the in-plane squint, the faces' squareness and flatness
        within theirs."""
        out = replace(self, squint_out_of_plane_max_deg=squint_out_of_plane_tol_deg,
                      block_yaw_max_deg=yaw_tol_deg, squareness_max_deg=squareness_tol_deg,
                      flatness_max_mm=flatness_mm)
        if levelling_tol_deg is not None:
            out = replace(out, block_tilt_max_deg=levelling_tol_deg)
        if squint_in_plane_tol_deg is not None:
            out = replace(out, squint_in_plane_max_deg=squint_in_plane_tol_deg)
        return out


MOUNT_ERRORS: dict[str, MountErrors] = {
    "none": MountErrors(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    # The out-of-plane squint and the block's yaw are left at zero here: the first cannot
    # be told from joint 6's offset, the second from joint 1's (docs/method.md, section
    # 6), so they must be known from the transducer's certificate and the block's
    # fixture; MountErrors.within draws them inside a cell's stated tolerances.
    # benchmarks/mount_errors.py shows what they do when they are not.
    "realistic": MountErrors(),
    # A block levelled to +-0.05 deg only: the fit must estimate the levelling
    # (IdentificationOptions.estimate_block_tilt, on in the extended identification).
    "levelled": MountErrors(block_tilt_max_deg=0.05),
}


@dataclass(frozen=True)
class HiddenTruth:
    """What the cell really is; the daemon never sees it.

    `robot` is the real arm's kinematics (None: the nominal model). A D-H theta error of
    link i is the same rotation as joint i's zero offset, so the offset a calibration
    should find is `true_offsets_deg` = offsets_deg + the theta errors."""

    offsets_deg: Array
    block: CalibrationBlock
    mount: TransducerMount
    squint_deg: tuple[float, float] = (0.0, 0.0)
    face_error_mm: Array = field(default_factory=lambda: np.zeros(3))
    water_temperature_c: float = 20.0
    thermometer_error_k: float = 0.0
    robot: RobotModel | None = None

    def kinematics(self, nominal: RobotModel) -> RobotModel:
        """The real arm's kinematics (the nominal model when the truth has no errors)."""
        return nominal if self.robot is None else self.robot

    def true_offsets_deg(self, nominal: RobotModel) -> Array:
        """The joint offsets a calibration with the nominal model should find."""
        if self.robot is None:
            return np.asarray(self.offsets_deg, dtype=float)
        d = [a.theta_offset_rad - b.theta_offset_rad
             for a, b in zip(self.robot.links, nominal.links, strict=True)]
        out: Array = np.asarray(self.offsets_deg, dtype=float) + np.degrees(d)
        return out

    def turned(self, kind: str, nominal: TransducerMount) -> HiddenTruth:
        """The same cell with the real holder turned by the reversal `kind` of the
        nominal holder (geometry.turned_mount): the squint turns with it."""
        return replace(self, mount=turned_mount(self.mount, kind, nominal))

    @classmethod
    def draw(
        cls,
        rng: np.random.Generator,
        block: CalibrationBlock,
        mount: TransducerMount,
        *,
        offsets_deg: Array | None = None,
        offset_range_deg: float = 5.0,
        errors: MountErrors = MOUNT_ERRORS["realistic"],
        noise: NoiseProfile = NOISE_PROFILES["none"],
        water_temperature_c: float = 20.0,
        robot: RobotModel | None = None,
        model: ModelErrors = MODEL_ERRORS["none"],
    ) -> HiddenTruth:
        """A random cell around the nominal block, holder and (given `robot`) arm,
        reproducible from `rng`. The D-H errors are drawn last, so that a cell drawn
        without them is the one drawn before they existed."""
        if offsets_deg is None:
            offsets = rng.uniform(-offset_range_deg, offset_range_deg, 6)
        else:
            offsets = np.asarray(offsets_deg, dtype=float)
        sq = (
            float(rng.uniform(-1, 1) * errors.squint_in_plane_max_deg),
            float(rng.uniform(-1, 1) * errors.squint_out_of_plane_max_deg),
        )
        face_err = _in_ball(rng, errors.face_error_max_mm)
        corner = block.corner_mm + rng.uniform(-1, 1, 3) * errors.block_position_error_max_mm
        tilt = np.radians(np.array([
            rng.uniform(-1, 1) * errors.block_tilt_max_deg,
            rng.uniform(-1, 1) * errors.block_tilt_max_deg,
            rng.uniform(-1, 1) * errors.block_yaw_max_deg,
        ]))
        true_mount = mount.with_errors(np.radians(sq[0]), np.radians(sq[1]), face_err)
        therm = float(rng.normal(0.0, noise.water_temperature_sigma_k))
        true_robot = None if robot is None else perturbed_robot(robot, model, rng)
        if true_robot is robot:
            true_robot = None
        # The faces' form last, and only when asked for: a square, flat block draws
        # nothing, so that its cell is the one drawn before they existed.
        square = flat = None
        if errors.squareness_max_deg > 0:
            square = np.radians(rng.uniform(-1, 1, (3, 3)) * errors.squareness_max_deg)
        if errors.flatness_max_mm > 0:
            flat = FaceForm.draw(rng, errors.flatness_max_mm, block.size_mm)
        true_block = CalibrationBlock(corner, block.normals, block.size_mm, tilt,
                                      face_errors_rad=square, form=flat)
        return cls(offsets, true_block, true_mount, sq, face_err, water_temperature_c, therm,
                   true_robot)


def _in_ball(rng: np.random.Generator, radius: float) -> Array:
    if radius == 0:
        return np.zeros(3)
    v = rng.normal(size=3)
    out: Array = v / np.linalg.norm(v) * radius * rng.uniform() ** (1 / 3)
    return out


class GeometricTwin:
    """The hidden truth behind an ideal echo search and time-of-flight reading."""

    def __init__(
        self,
        robot: RobotModel,
        truth: HiddenTruth,
        noise: NoiseProfile,
        seed: int,
    ) -> None:
        self.robot = robot  # the nominal model: travel ranges only
        self.truth = truth
        self.arm = truth.kinematics(robot)  # the real arm, for everything physical
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self._dq = np.radians(truth.offsets_deg)
        self.sound_speed_ratio = sound_speed_water_m_s(
            truth.water_temperature_c + truth.thermometer_error_k
        ) / sound_speed_water_m_s(truth.water_temperature_c)
        self.searches = 0

    # ----------------------------------------------------------- echo search
    def _noisy_direction(self, face: int) -> tuple[Array, Array, Array]:
        n = self.truth.block.face_normals[face]
        t1, t2 = self.truth.block.tangents(face)
        sig = np.radians(self.noise.incidence_angle_sigma_deg)
        if sig > 0:
            e = self.rng.normal(0.0, sig, 2)
            R = rotvec_to_matrix(e[0] * t1 + e[1] * t2)
            return R @ (-n), R @ t1, R @ t2
        return -n, t1, t2

    def observe(self, q_cmd_deg: Array, face: int) -> Observation:
        """Command the pose, search the echo of face `face`, read encoders and water path."""
        q_cmd = np.asarray(q_cmd_deg, dtype=float)
        self.robot.check_limits(q_cmd)
        d, t1, t2 = self._noisy_direction(face)
        q = aim_wrist(self.arm, np.radians(q_cmd) + self._dq, self.truth.mount.beam, d, t1, t2)
        if q is None:
            raise NoEchoError("echo search did not converge: the beam cannot reach normal")
        q_enc = np.degrees(q - self._dq)
        outside = self.robot.limit_violations(q_enc)
        if outside:  # the search stops at the range: no normal incidence within it
            raise NoEchoError(f"echo search stopped at the joint range: {outside[0]}")
        self.searches += 1
        L = self.water_path_true(q_enc, face)
        L_meas = L * self.sound_speed_ratio
        if self.noise.distance_sigma_mm > 0:
            L_meas += self.rng.normal(0.0, self.noise.distance_sigma_mm)
        reading = q_enc
        qz = self.noise.encoder_quantum_deg
        if qz > 0:
            reading = np.round(q_enc / qz) * qz
        return Observation(reading, face, float(L_meas))

    def water_path_true(self, q_enc_deg: Array, face: int) -> float:
        """Distance along the real beam from the real transducer face to face `face`."""
        F = self.arm.flange(np.radians(q_enc_deg) + self._dq)
        u = F[:3, :3] @ self.truth.mount.beam
        p = F[:3, 3] + F[:3, :3] @ self.truth.mount.face_mm
        if self.noise.repeatability_sigma_mm > 0:
            p = p + self.rng.normal(0.0, self.noise.repeatability_sigma_mm, 3)
        block = self.truth.block
        n = block.face_normals[face]
        c = block.face_offsets_mm[face]
        cos_inc = -float(n @ u)
        if cos_inc < 0.5:
            raise NoEchoError(f"face {block.face_name(face)}: the beam does not face it")
        L = (float(n @ p) - float(c)) / cos_inc
        hit = p + L * u
        lo, hi = self.truth.mount.water_path_min_mm, self.truth.mount.water_path_max_mm
        if not lo <= L <= hi:
            raise NoEchoError(
                f"face {block.face_name(face)}: water path {L:.1f} mm outside the "
                f"transducer's range [{lo}, {hi}] mm"
            )
        if not block.on_face(face, hit):
            raise NoEchoError(f"face {block.face_name(face)}: the beam misses the face")
        return L - block.form_height_mm(face, hit) / cos_inc

    def teach(self, q_guess_deg: Array, face: int, water_path_mm: float = 60.0) -> Array:
        """The operator's jog: from a rough pose, find the echo of `face` and bring the
        beam to the face's centre at `water_path_mm`. Returns the encoder reading."""
        block, mount = self.truth.block, self.truth.mount
        n = block.face_normals[face]
        t1, t2 = block.tangents(face)
        q = aim_wrist(self.arm, np.radians(q_guess_deg) + self._dq, mount.beam, -n, t1, t2)
        if q is None:
            raise NoEchoError(f"teach face {block.face_name(face)}: cannot aim the beam")
        F = self.arm.flange(q)
        p = F[:3, 3] + F[:3, :3] @ mount.face_mm
        goal = block.face_point(face, block.size_mm / 2, block.size_mm / 2) + water_path_mm * n
        F[:3, 3] += goal - p
        q_new, ok = self.arm.inverse(F, q)
        q_enc = np.degrees(q_new - self._dq)
        if not ok or not self.robot.within_limits(q_enc):
            raise NoEchoError(f"teach face {block.face_name(face)}: the face is out of reach")
        return q_enc

    # -------------------------------------------------- paper's simulation
    def read_posture(self, q_deg: Array) -> Array:
        """The flange's real orientation R60 at an encoder reading.

        This is the paper's simulation (section 5.1), which read the posture from the
        vendor's software; a real cell has no such reading, which is why only the
        first-order method uses it. Spoilt by the incidence-angle noise on each axis.
        """
        R = self.arm.flange(np.radians(np.asarray(q_deg, dtype=float)) + self._dq)[:3, :3]
        sig = np.radians(self.noise.incidence_angle_sigma_deg)
        if sig > 0:
            R = rotvec_to_matrix(self.rng.normal(0.0, sig, 3)) @ R
        out: Array = R
        return out

    # ---------------------------------------------------------- verification
    def true_point(self, q_deg: Array, point_flange_mm: Array) -> Array:
        """Where a point fixed in the flange really is at encoder readings q (..., 6)."""
        F = self.arm.flange(np.radians(np.asarray(q_deg, dtype=float)) + self._dq)
        out: Array = F[..., :3, 3] + F[..., :3, :3] @ np.asarray(point_flange_mm)
        return out
