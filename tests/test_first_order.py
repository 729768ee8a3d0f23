"""The paper's first-order method (eqs. 12-22) on the twin."""

from __future__ import annotations

import numpy as np
import pytest

from uscald.identification.first_order import first_order_offsets
from uscald.identification.observations import IdentificationError
from uscald.kinematics import DHLink, RobotModel
from uscald.sim.layout import place_block
from uscald.sim.paper import PAPER_POSE_DEG, paper_measurements
from uscald.sim.twin import MOUNT_ERRORS, GeometricTwin, HiddenTruth, noise_profile


def _twin(robot, mount, offsets):  # type: ignore[no-untyped-def]
    placement = place_block(robot, mount, PAPER_POSE_DEG, offsets_deg=offsets)
    truth = HiddenTruth.draw(np.random.default_rng(0), placement.block, mount,
                             offsets_deg=offsets, errors=MOUNT_ERRORS["none"])
    return GeometricTwin(robot, truth, noise_profile("none"), 0), placement


@pytest.fixture(scope="module")
def setup(robot, mount):  # type: ignore[no-untyped-def]
    offsets = np.array([2.0, -1.5, 1.0, -2.5, 3.0, 1.5])
    return offsets, *_twin(robot, mount, offsets)


def test_vanishing_step_gives_the_offsets(robot, setup) -> None:  # type: ignore[no-untyped-def]
    """With a tiny step the chord is the tangent of eq. 11 and the method is exact."""
    offsets, twin, placement = setup
    m = paper_measurements(twin, PAPER_POSE_DEG, placement.wrist_deg, step_deg=1e-4)
    res = first_order_offsets(robot, m)
    assert np.max(np.abs(res.offsets_deg - offsets)) < 1e-3


def test_finite_step_bias_is_half_the_step(robot, setup) -> None:  # type: ignore[no-untyped-def]
    """The paper's own approximation: theta23 and theta2 read the chord, off by step/2;
    joints 1 and 3 stay exact (W moves in the arm's plane; the biases cancel in J3)."""
    offsets, twin, placement = setup
    m = paper_measurements(twin, PAPER_POSE_DEG, placement.wrist_deg, step_deg=0.5)
    err = first_order_offsets(robot, m).offsets_deg - offsets
    assert abs(err[0]) < 1e-6 and abs(err[2]) < 1e-3
    assert err[1] == pytest.approx(0.25, abs=0.01)


def test_first_order_refuses_other_structures(robot, setup) -> None:  # type: ignore[no-untyped-def]
    _, twin, placement = setup
    links = list(robot.links)
    links[3] = DHLink(0.0, -550.0, 10.0, np.radians(90))
    other = RobotModel("other", tuple(links), robot.joint_min_deg, robot.joint_max_deg,
                       robot.speed_max_deg_s)
    m = paper_measurements(twin, PAPER_POSE_DEG, placement.wrist_deg, step_deg=0.5)
    with pytest.raises(IdentificationError, match="derived for the D-H structure"):
        first_order_offsets(other, m)


@pytest.mark.parametrize("seed", range(3))
def test_one_taylor_step_errs_to_second_order(robot, block, mount, cell, seed) -> None:  # type: ignore[no-untyped-def]
    """The paper's first-order step on uscald's own observations: exact to first order,
    so its error shrinks with the square of the offsets (a tenth of the offsets, a
    hundredth of the error), while the iterated exact fit recovers them all."""
    from conftest import make_twin, teach_poses

    from uscald.identification.first_order import taylor_step_offsets
    from uscald.identification.model import IdentificationOptions
    from uscald.procedure import calibrate

    direction = np.random.default_rng(seed).uniform(-1.0, 1.0, 6)
    errs = []
    for scale in (5.0, 0.5):
        offsets = scale * direction
        twin = make_twin(robot, block, mount, seed, "none", "none", offsets_deg=offsets)
        report = calibrate(robot, mount, block, teach_poses(cell), twin)
        assert np.max(np.abs(report.result.offsets_deg - offsets)) < 1e-6
        step = taylor_step_offsets(robot, mount, block, report.observations,
                                   IdentificationOptions())
        errs.append(float(np.max(np.abs(step - offsets))))
    big, small = errs
    assert big > 0.01  # the linearisation error is real at 5 deg ...
    assert 30.0 < big / small < 300.0  # ... and second order: about 100 for 10x
