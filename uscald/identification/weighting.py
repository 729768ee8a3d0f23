"""Weights from the data: the angle and distance sigmas estimated with the offsets.

Pure math. The exact method (identification.exact) whitens the two kinds of residual by
assumed sigmas (IdentificationOptions.angle_sigma_deg, distance_sigma_mm) and scales the
covariance by one variance factor. When the assumed ratio is wrong, one kind is
over-trusted: the estimate is not the best one and its sigmas are wrong in both
directions (through the devices the echo search is about four times better than the
default 0.01 deg, while the water paths carry the arm's repeatability). This estimates
one variance component per kind (Helmert's estimation, with each group's redundancy
taken as its share of the rows: Foerstner 1979) and refits with the new sigmas until
they settle, so that each group's variance factor is one. Not in the paper, which
weighs nothing (one Taylor step, eqs. 8-11).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.exact import identify
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import CalibrationResult, Observation
from uscald.kinematics import RobotModel

# Floors: below these the estimate would say more than the measurement can (an encoder's
# resolution, a digitizer's timing); they keep a lucky small residual from taking over.
MIN_ANGLE_SIGMA_DEG = 0.0005
MIN_DISTANCE_SIGMA_MM = 0.001


def identify_weighted(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    observations: list[Observation],
    options: IdentificationOptions | None = None,
    *,
    iterations: int = 4,
) -> tuple[CalibrationResult, IdentificationOptions]:
    """`identify` with the angle and distance sigmas estimated from the residuals; the
    result and the options (with those sigmas) it was computed with."""
    opts = options or IdentificationOptions()
    result = identify(robot, mount, block, observations, opts)
    for _ in range(iterations):
        res = result.residuals  # deg, deg, mm
        m = len(res)
        n = len(result.parameters)
        share = (3 * m - n) / (3 * m)  # each row's mean redundancy
        if share <= 0:
            return result, opts
        s_ang = max(float(np.sqrt(np.sum(res[:, :2] ** 2) / (2 * m * share))),
                    MIN_ANGLE_SIGMA_DEG)
        s_mm = max(float(np.sqrt(np.sum(res[:, 2] ** 2) / (m * share))), MIN_DISTANCE_SIGMA_MM)
        done = (abs(s_ang / opts.angle_sigma_deg - 1.0) < 0.02
                and abs(s_mm / opts.distance_sigma_mm - 1.0) < 0.02)
        opts = replace(opts, angle_sigma_deg=s_ang, distance_sigma_mm=s_mm)
        result = identify(robot, mount, block, observations, opts)
        if done:
            break
    return result, opts
