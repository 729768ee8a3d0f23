"""Forward, differential and inverse kinematics of the D-H model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uscald.kinematics import JointLimitError, RobotModel, matrix_to_rotvec, rotvec_to_matrix

# Table 1 of the paper, written out here on purpose: an independent transcription to
# check the TOML model against.
TABLE1 = [  # theta_offset_deg, d_mm, a_mm, alpha_deg
    (0, 0, 50, -90),
    (-90, 50, 500, 0),
    (0, 0, 0, 90),
    (0, -550, 0, 90),
    (-90, 0, 0, 90),
    (0, 215, 0, 0),
]


def independent_fk(q_deg: np.ndarray) -> np.ndarray:
    """Standard D-H as four elementary transforms multiplied one by one."""

    def rz(t: float) -> np.ndarray:
        c, s = np.cos(t), np.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])

    def rx(t: float) -> np.ndarray:
        c, s = np.cos(t), np.sin(t)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])

    def tz(d: float) -> np.ndarray:
        m = np.eye(4)
        m[2, 3] = d
        return m

    def tx(a: float) -> np.ndarray:
        m = np.eye(4)
        m[0, 3] = a
        return m

    T = np.eye(4)
    for q, (off, d, a, alpha) in zip(q_deg, TABLE1, strict=True):
        T = T @ rz(np.radians(q + off)) @ tz(d) @ tx(a) @ rx(np.radians(alpha))
    return T


joint_strategy = st.lists(
    st.floats(-170, 170, allow_nan=False), min_size=6, max_size=6
).map(np.array)


@settings(max_examples=200, deadline=None)
@given(joint_strategy)
def test_fk_matches_independent_table1(robot: RobotModel, q: np.ndarray) -> None:
    T = robot.flange(np.radians(q))
    Ti = independent_fk(q)
    assert np.max(np.abs(T[:3, 3] - Ti[:3, 3])) < 1e-6
    assert np.max(np.abs(T[:3, :3] - Ti[:3, :3])) < 1e-12


def test_zero_pose_by_hand(robot: RobotModel) -> None:
    # At zero: upper arm up 500, forearm out 550 along x, flange 215 down; shoulder y 50.
    T = robot.flange(np.zeros(6))
    assert T[:3, 3] == pytest.approx([600.0, 50.0, 285.0], abs=1e-9)
    assert T[:3, 2] == pytest.approx([0.0, 0.0, -1.0], abs=1e-12)


def test_frames_batch_equals_single(robot: RobotModel) -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(-2, 2, (7, 6))
    batch = robot.frames(q)
    for i in range(7):
        assert np.allclose(batch[i], robot.frames(q[i]), atol=1e-12)


def test_jacobian_matches_finite_differences(robot: RobotModel) -> None:
    rng = np.random.default_rng(2)
    point = np.array([30.0, 0.0, 120.0])
    for _ in range(5):
        q = rng.uniform(-2, 2, 6)
        J = robot.jacobian(q, point)
        h = 1e-7
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            Fp, Fm = robot.flange(q + dq), robot.flange(q - dq)
            dp = ((Fp[:3, 3] + Fp[:3, :3] @ point) - (Fm[:3, 3] + Fm[:3, :3] @ point)) / (2 * h)
            dR = (Fp[:3, :3] - Fm[:3, :3]) / (2 * h) @ robot.flange(q)[:3, :3].T
            w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
            assert np.allclose(J[:3, j], dp, atol=1e-4)
            assert np.allclose(J[3:, j], w, atol=1e-7)


def test_inverse_converges_over_workspace(robot: RobotModel) -> None:
    """From a seed 10 deg away on every joint, IK returns to the pose: every sample."""
    rng = np.random.default_rng(3)
    lo, hi = np.array(robot.joint_min_deg) * 0.8, np.array(robot.joint_max_deg) * 0.8
    q = rng.uniform(lo, hi, (300, 6))
    q = q[np.abs(np.cos(np.radians(q[:, 4]))) > 0.2]  # away from the wrist singularity
    q_rad = np.radians(q)
    target = robot.flange(q_rad)
    seed = q_rad + np.radians(rng.choice([-10.0, 10.0], q.shape))
    sol, ok = robot.inverse(target, seed)
    assert ok.all()
    err = robot.flange(sol)[:, :3, 3] - target[:, :3, 3]
    assert np.max(np.abs(err)) < 1e-6
    assert np.allclose(robot.flange(sol)[:, :3, :3], target[:, :3, :3], atol=1e-9)


def test_limits_name_the_joint(robot: RobotModel) -> None:
    with pytest.raises(JointLimitError, match=r"J3 = 200.0000 deg is outside its range"):
        robot.check_limits([0, 0, 200, 0, 0, 0])
    with pytest.raises(JointLimitError, match="J5 = nan"):
        robot.check_limits([0, 0, 0, 0, float("nan"), 0])
    robot.check_limits([0, 0, 0, 0, 0, 0])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3))
def test_xyz_rotation_is_the_product_of_the_three_elementary_rotations(abc: list[float]) -> None:
    """The written-out product (the emulator's fast path) against scipy's rotations."""
    from scipy.spatial.transform import Rotation

    from uscald.kinematics import xyz_rotation

    want = Rotation.from_euler("XYZ", abc).as_matrix()  # intrinsic x, then new y, new z
    assert np.allclose(xyz_rotation(np.array(abc)), want, atol=1e-13)


@pytest.mark.parametrize("angle_rad", [0.0, 1e-9, 1e-4, 1e-3, 2e-3, 0.3, 2.0, 3.1, 3.14159])
def test_rotations_agree_with_scipy_at_every_angle(angle_rad: float) -> None:
    # numpy's own maps (the daemon does without scipy): scipy's Rotation as the reference,
    # the series near zero and the quaternion branches near pi included
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(int(angle_rad * 1e6))
    axes = rng.normal(size=(200, 3))
    rv = angle_rad * axes / np.linalg.norm(axes, axis=1, keepdims=True)
    R = Rotation.from_rotvec(rv).as_matrix()
    assert np.abs(rotvec_to_matrix(rv) - R).max() < 1e-15 * max(1.0, 4 * angle_rad)
    assert np.abs(matrix_to_rotvec(R) - rv).max() < 1e-14
    assert np.abs(matrix_to_rotvec(R) - Rotation.from_matrix(R).as_rotvec()).max() < 1e-14
    # batches keep their shape
    assert rotvec_to_matrix(rv.reshape(4, 50, 3)).shape == (4, 50, 3, 3)
    assert matrix_to_rotvec(R.reshape(4, 50, 3, 3)).shape == (4, 50, 3)
