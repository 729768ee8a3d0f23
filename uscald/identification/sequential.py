"""The provisional zero: what the observations so far say, before they say enough.

Pure math. The device procedure identifies after every observation so that it can
predict normal incidence at the next pose (the echo search then only refines). Until
there are more equations than unknowns the exact method cannot run (it refuses, as it
should), so the provisional zero is a maximum a-posteriori estimate: the whitened
residuals of identification.model plus one prior row per unknown,

    r_prior = (x - x_prior) / sigma_prior,

with the offsets centred on zero within the worst zero error the cell allows, the faces
on their configured planes within the block's placement tolerance, the squint and sound
speed on their nominal values. With few observations it returns the smallest zero that
explains them; with many the prior no longer matters and it tends to the exact result.
It is only ever used to aim the next search, never reported as a calibration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.model import IdentificationOptions, MeasurementModel, ParameterLayout
from uscald.identification.observations import Observation, ObservationSet
from uscald.kinematics import Array, RobotModel, aim_wrist


@dataclass(frozen=True)
class Prior:
    """One standard deviation of each unknown before any observation."""

    offset_deg: float = 5.0
    face_mm: float = 10.0
    squint_deg: float = 0.5
    sound_speed_scale: float = 0.003
    block_tilt_deg: float = 0.1


@dataclass(frozen=True)
class ProvisionalZero:
    """The MAP estimate and its covariance (internal units: rad, mm, 1)."""

    names: tuple[str, ...]
    x: Array
    covariance: Array
    options: IdentificationOptions
    n_observations: int

    def value(self, name: str, default: float = 0.0) -> float:
        return float(self.x[self.names.index(name)]) if name in self.names else default

    @property
    def offsets_deg(self) -> Array:
        out: Array = np.degrees(self.x[:6])
        return out

    @property
    def squint_in_plane_rad(self) -> float:
        return self.value("squint_in_plane")

    @property
    def sound_speed_scale(self) -> float:
        return self.value("sound_speed_scale", 1.0)

    def face_offset_mm(self, face: int, block: CalibrationBlock) -> float:
        return self.value(f"face_{face}_offset", float(block.face_offsets_mm[face]))


def provisional_zero(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    observations: list[Observation],
    options: IdentificationOptions | None = None,
    prior: Prior | None = None,
) -> ProvisionalZero:
    """MAP estimate of the zero (and the nuisance unknowns) from any number of
    observations, `block` and `mount` being the nominal ones."""
    options = options or IdentificationOptions()
    prior = prior or Prior()
    # Before any observation, every face is unknown alike: a model with one of each.
    layout = ParameterLayout(sorted({o.face for o in observations} | {0, 1, 2}), options)
    names = tuple(layout.names)
    centre, sig = _prior_vector(layout, block, prior)
    if not observations:
        cov0: Array = np.diag(sig**2)
        return ProvisionalZero(names, centre, cov0, options, 0)
    # scipy where the fit runs (the daemon's worker process: uscald.offload), not where
    # this module's predictions and types are imported
    from scipy.optimize import least_squares

    model = MeasurementModel(robot, mount, block, ObservationSet.of(observations), layout)
    n = len(layout)

    def fun(x: Array) -> Array:
        r = model.evaluate(x, want_jac=False)[0]
        return np.concatenate([r, (x - centre) / sig])

    def jac(x: Array) -> Array:
        J = model.evaluate(x)[1]
        assert J is not None
        return np.vstack([J, np.diag(1.0 / sig)])

    sol = least_squares(fun, centre.copy(), jac=jac, method="lm", xtol=1e-12, ftol=1e-12,
                        max_nfev=100 * n)
    A = jac(sol.x)
    cov = np.asarray(np.linalg.inv(A.T @ A), dtype=np.float64)
    return ProvisionalZero(names, sol.x, cov, options, len(observations))


def _prior_vector(layout: ParameterLayout, block: CalibrationBlock,
                  prior: Prior) -> tuple[Array, Array]:
    n = len(layout)
    centre = np.zeros(n)
    sig = np.empty(n)
    nominal_c = block.face_offsets_mm
    for i, name in enumerate(layout.names):
        if name.startswith("offset_j"):
            sig[i] = np.radians(prior.offset_deg)
        elif name.startswith("face_"):
            centre[i] = nominal_c[int(name.split("_")[1])]
            sig[i] = prior.face_mm
        elif name.startswith("squint"):
            sig[i] = np.radians(prior.squint_deg)
        elif name == "sound_speed_scale":
            centre[i] = 1.0
            sig[i] = prior.sound_speed_scale
        else:  # block tilt
            sig[i] = np.radians(prior.block_tilt_deg)
    return centre, sig


@dataclass(frozen=True)
class Prediction:
    """Where the provisional zero says normal incidence on a face is."""

    joints_deg: Array  # encoder reading
    water_path_mm: float
    beam: Array  # beam direction (base frame) the model expects there
    face_point_mm: Array  # transducer face centre (base frame)
    water_path_sigma_mm: float = 0.0  # 1 sigma, from the provisional zero's covariance
    direction_sigma_deg: float = 0.0  # 1 sigma of the beam's tilt, per tangent
    # Joint covariance of the beam's components along the face's two tangents (rad) and
    # the water path (mm) at normal incidence: the direction and the distance errors come
    # from the same zero, so where the echo turns up says how far the face is.
    covariance: Array | None = None


def predict_normal_incidence(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    zero: ProvisionalZero,
    q_deg: Array,
    face: int,
) -> Prediction | None:
    """Turn the wrist from reading `q_deg` until the model (the nominal geometry with the
    provisional zero) puts the beam at normal incidence on `face`, with how uncertain the
    prediction is: the covariance through the measurement model's own Jacobian at that
    pose (its rows are the beam's tangential components and the water path). None if
    the wrist cannot aim there."""
    dq = zero.x[:6]
    # (the out-of-plane squint where the zero has it: the check's, from the last model)
    beam = mount.squinted_beam(zero.squint_in_plane_rad, zero.value("squint_out_of_plane"))
    n = block.face_normals[face]
    t1, t2 = block.tangents(face)
    q_deg = np.asarray(q_deg, dtype=float)
    q = aim_wrist(robot, np.radians(q_deg) + dq, beam, -n, t1, t2)
    if q is None:
        return None
    F = robot.flange(q)
    p = F[:3, 3] + F[:3, :3] @ mount.face_mm
    u = F[:3, :3] @ beam
    scale = zero.sound_speed_scale
    L = (float(n @ p) - zero.face_offset_mm(face, block)) / scale
    q_enc = np.degrees(q - dq)
    q_enc[3:] = q_deg[3:] + _wrap(q_enc[3:] - q_deg[3:])
    layout = ParameterLayout([0, 1, 2], zero.options)
    model = MeasurementModel(robot, mount, block,
                             ObservationSet.of([Observation(q_enc, face, L)]), layout)
    _, J = model.evaluate(zero.x)
    assert J is not None
    Jp = J / model.w[:, None]  # unwhitened: rad, rad, mm
    C = Jp @ zero.covariance @ Jp.T
    C[2, :] /= scale  # the water-path row in mm of water path
    C[:, 2] /= scale
    var = np.diag(C)
    return Prediction(
        q_enc, L, u, p,
        water_path_sigma_mm=float(np.sqrt(max(var[2], 0.0))),
        direction_sigma_deg=float(np.degrees(np.sqrt(max(0.5 * (var[0] + var[1]), 0.0)))),
        covariance=C,
    )


def _wrap(d: Array) -> Array:
    out: Array = (d + 180.0) % 360.0 - 180.0
    return out
