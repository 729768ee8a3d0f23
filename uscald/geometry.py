"""The cell's geometry: the transducer on the flange and the calibration block.

Pure math, no I/O. Lengths in mm, angles in radians (the config layer converts).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from uscald.kinematics import Array, cross3, rotvec_to_matrix, unit, xyz_rotation

_AXES = {"x": 0, "y": 1, "z": 2}
COAXIAL_TOLERANCE = 1e-6


def axis_vector(name: str) -> Array:
    """'+x', '-y', 'z' ... as a unit vector of the base frame."""
    s = name.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in _AXES:
        raise ValueError(f"face normal {name!r}: expected one of +x, -x, +y, -y, +z, -z")
    v = np.zeros(3)
    v[_AXES[s]] = sign
    return v


@dataclass(frozen=True)
class TransducerMount:
    """Where the transducer sits on the flange: its face centre and its beam axis.

    The beam is described in the flange frame (z along joint 6's axis). The squint
    axes split a small tilt of the beam in two: *in plane* tilts the beam within the
    plane of joint 6's axis and the beam (it changes the holder angle), *out of plane*
    tilts it across that plane (it looks like a rotation about joint 6's axis, which is
    why it cannot be told apart from joint 6's offset: docs/method.md, section 6).
    """

    face_mm: Array
    beam: Array
    water_path_min_mm: float = 20.0
    water_path_max_mm: float = 150.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "face_mm", np.asarray(self.face_mm, dtype=float))
        b = np.asarray(self.beam, dtype=float)
        if b.shape != (3,) or not np.all(np.isfinite(b)) or np.linalg.norm(b) < 1e-9:
            raise ValueError(f"beam direction {self.beam!r}: needs a non-zero 3-vector")
        object.__setattr__(self, "beam", unit(b))

    @property
    def coaxial(self) -> bool:
        """True when the beam lies along joint 6's axis (a straight holder)."""
        return bool(np.linalg.norm(np.cross([0.0, 0.0, 1.0], self.beam)) < COAXIAL_TOLERANCE)

    @cached_property
    def squint_axes(self) -> tuple[Array, Array]:
        """Rotation axes (flange frame) of the in-plane and the out-of-plane squint
        (computed once: the identification asks at every model evaluation)."""
        z = np.array([0.0, 0.0, 1.0])
        a = cross3(z, self.beam)
        if np.linalg.norm(a) < COAXIAL_TOLERANCE:
            a = cross3(self.beam, np.array([1.0, 0.0, 0.0]))
        a = unit(a)
        b = unit(cross3(self.beam, a))
        a.flags.writeable = b.flags.writeable = False
        return a, b

    def squinted_beam(self, in_plane_rad: float, out_of_plane_rad: float) -> Array:
        """The beam axis after a squint (flange frame): the in-plane tilt first, then the
        out-of-plane one, u = R_b(out) R_a(in) u0. (u0, a, b) is right-handed and
        orthonormal (a x u0 = -b, b x u0 = a), so the two rotations are, exactly,
        u = cos(in) (cos(out) u0 + sin(out) a) - sin(in) b."""
        a, b = self.squint_axes
        ci, si = np.cos(in_plane_rad), np.sin(in_plane_rad)
        co, so = np.cos(out_of_plane_rad), np.sin(out_of_plane_rad)
        out: Array = ci * (co * self.beam + so * a) - si * b
        return out

    def squint_rates(self, out_of_plane_rad: float) -> tuple[Array, Array]:
        """Axes w with du/d(in) = w_in x u and du/d(out) = w_out x u, exactly: w_in is
        R_b(out) a = cos(out) a - sin(out) u0 (b x a = -u0)."""
        a, b = self.squint_axes
        w: Array = np.cos(out_of_plane_rad) * a - np.sin(out_of_plane_rad) * self.beam
        return w, b

    def with_errors(
        self, in_plane_rad: float, out_of_plane_rad: float, face_error_mm: Array
    ) -> TransducerMount:
        """The same holder with a squinted beam and a displaced face (the twin's truth)."""
        return TransducerMount(
            face_mm=self.face_mm + np.asarray(face_error_mm, dtype=float),
            beam=self.squinted_beam(in_plane_rad, out_of_plane_rad),
            water_path_min_mm=self.water_path_min_mm,
            water_path_max_mm=self.water_path_max_mm,
        )


# The second holder orientations a run may measure in (a reversal, docs/method.md section
# 13), each a rigid turn of the holder, transducer and all, by 180 deg in the flange:
# "flange", the holder indexed 180 deg on the flange (about joint 6's axis, through the
# flange's origin); "transducer", the transducer turned 180 deg in its holder about its
# own axis (the nominal beam through the face centre).
REVERSALS = ("flange", "transducer")


def holder_turn(mount: TransducerMount, kind: str) -> tuple[Array, Array]:
    """The rigid turn (R, c) of a reversal `kind` in the flange frame: a point x of the
    holder goes to c + R (x - c), a direction v to R v. The squint turns with the holder
    (it is the transducer's, in the holder's own frame): the turned beam is R times the
    squinted one."""
    if kind == "flange":
        axis, centre = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    elif kind == "transducer":
        axis, centre = mount.beam, mount.face_mm
    else:
        raise ValueError(f"reversal {kind!r}: expected one of {', '.join(REVERSALS)}")
    R: Array = rotvec_to_matrix(np.pi * axis[None, :])[0]
    return R, np.array(centre, dtype=float)


def turned_mount(mount: TransducerMount, kind: str, nominal: TransducerMount | None = None
                 ) -> TransducerMount:
    """`mount` (a real one, squint and face error included) turned by the reversal
    `kind` of the nominal holder `nominal` (default: `mount` itself): what the emulated
    truth is once the operator has re-indexed the holder."""
    R, c = holder_turn(nominal or mount, kind)
    return TransducerMount(face_mm=c + R @ (mount.face_mm - c), beam=R @ mount.beam,
                           water_path_min_mm=mount.water_path_min_mm,
                           water_path_max_mm=mount.water_path_max_mm)


def _frozen(a: Array) -> Array:
    a.setflags(write=False)  # a cached value: shared by every caller
    return a


def tilt_matrix(tilt_rad: Array) -> Array:
    """The block's small rotation from its nominal orientation: Rx(tx) Ry(ty) Rz(tz)
    about base axes (so that each angle has an exact, simple derivative)."""
    return xyz_rotation(tilt_rad)


def tilt_rates(tilt_rad: Array) -> Array:
    """Rows w_i with dR/dt_i = [w_i]x R for R = tilt_matrix(t): x, Rx y, Rx Ry z."""
    tx, ty, _ = (float(v) for v in tilt_rad)
    cx, sx, cy, sy = np.cos(tx), np.sin(tx), np.cos(ty), np.sin(ty)
    return np.array([[1.0, 0.0, 0.0], [0.0, cx, sx], [sy, -sx * cy, cx * cy]])


@dataclass(frozen=True)
class FaceForm:
    """Each face's departure from a plane (mm, positive out of the block), smooth over
    the face: the low-order modes of a lapped face (a bow and a saddle in each
    direction, no plane terms: those are the face's position and squareness), scaled so
    that the peak-to-valley height stays within `flatness_mm` (ISO 1101 flatness)."""

    size_mm: float
    coefficients: Array  # (3, 4): per face, the bow u, bow v, saddle, twist modes

    @classmethod
    def draw(cls, rng: np.random.Generator, flatness_mm: float, size_mm: float) -> FaceForm:
        c = rng.uniform(-1, 1, (3, 4))
        # the modes' peak-to-valley over the unit square is at most 2 each: scaled to fit
        c *= flatness_mm / (2.0 * np.abs(c).sum(axis=1, keepdims=True))
        return cls(size_mm, c)

    def height_mm(self, face: int, u_mm: float, v_mm: float) -> float:
        s, t = 2 * u_mm / self.size_mm - 1, 2 * v_mm / self.size_mm - 1  # -1..1
        modes = np.array([2 * s * s - 1, 2 * t * t - 1, s * t, s * t * (s * s - t * t)])
        return float(self.coefficients[face] @ modes)


@dataclass(frozen=True)
class CalibrationBlock:
    """A block with three mutually perpendicular flat faces meeting at one corner.

    `normals` are the outward normals of the three faces (rows, base frame), nominally
    along base axes as the paper requires. Face k is the plane n_k . x = n_k . corner;
    the block lies behind each face, so face k spans `size_mm` from the corner along
    -n_j for the two other faces j. `tilt_rad` is a small rotation (rotation vector,
    about the corner) of the real block away from its nominal orientation.

    A real block (the emulated cell's truth) also has `face_errors_rad`, each face's
    normal turned by a small rotation vector (its squareness), and `form`, each face's
    departure from a plane (its flatness); the daemon's model of the block has neither.
    """

    corner_mm: Array
    normals: Array
    size_mm: float = 150.0
    tilt_rad: Array = field(default_factory=lambda: np.zeros(3))
    face_errors_rad: Array | None = None
    form: FaceForm | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "corner_mm", np.asarray(self.corner_mm, dtype=float))
        N = np.asarray(self.normals, dtype=float)
        if N.shape != (3, 3) or not np.allclose(N @ N.T, np.eye(3), atol=1e-9):
            raise ValueError("block normals: need three mutually perpendicular unit vectors")
        object.__setattr__(self, "normals", N)
        object.__setattr__(self, "tilt_rad", np.asarray(self.tilt_rad, dtype=float))

    # cached (read-only): the block is frozen and the emulator asks at every pulse
    @cached_property
    def rotation(self) -> Array:
        return _frozen(tilt_matrix(self.tilt_rad))

    @cached_property
    def face_normals(self) -> Array:
        """Actual outward normals (rows), tilt (and squareness errors) included."""
        out: Array = self.normals @ self.rotation.T
        if self.face_errors_rad is not None:
            out = np.array([unit(rotvec_to_matrix(e) @ n)
                            for e, n in zip(self.face_errors_rad, out, strict=True)])
        return _frozen(out)

    def form_height_mm(self, face: int, point_mm: Array) -> float:
        """How far face `face` stands out of its plane at a point of it (0: a flat
        face)."""
        if self.form is None:
            return 0.0
        t1, t2 = self.tangents(face)
        rel = np.asarray(point_mm, dtype=float) - self.corner_mm
        return self.form.height_mm(face, -float(t1 @ rel), -float(t2 @ rel))

    @cached_property
    def face_offsets_mm(self) -> Array:
        """c_k of the planes n_k . x = c_k."""
        return _frozen(self.face_normals @ self.corner_mm)

    def tangents(self, face: int) -> tuple[Array, Array]:
        """Two unit vectors spanning face `face` (the other two normals)."""
        N = self.face_normals
        others = [j for j in range(3) if j != face]
        return N[others[0]], N[others[1]]

    def on_face(self, face: int, point_mm: Array, margin_mm: float = 0.0) -> bool:
        """Whether a point of face k's plane lies on the face (with a margin inside)."""
        N = self.face_normals
        rel = np.asarray(point_mm, dtype=float) - self.corner_mm
        for j in range(3):
            if j == face:
                continue
            depth = -float(N[j] @ rel)
            if depth < margin_mm or depth > self.size_mm - margin_mm:
                return False
        return True

    def face_point(self, face: int, u_mm: float, v_mm: float) -> Array:
        """The point of face k at depths (u, v) from the corner along its two spans."""
        t1, t2 = self.tangents(face)
        out: Array = self.corner_mm - u_mm * t1 - v_mm * t2
        return out

    def face_name(self, face: int) -> str:
        n = self.normals[face]
        j = int(np.argmax(np.abs(n)))
        return ("+" if n[j] > 0 else "-") + "xyz"[j]
