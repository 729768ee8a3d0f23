"""Weights from the data: the angle and distance sigmas estimated with the offsets.

Pure math. The exact method (identification.exact) whitens the two kinds of residual by
assumed sigmas (IdentificationOptions.angle_sigma_deg, distance_sigma_mm) and scales the
covariance by one variance factor. When the assumed ratio is wrong, one kind is
over-trusted: the estimate is not the best one and its sigmas are wrong in both
directions (through the devices the echo search is about four times better than the
default 0.01 deg, while the water paths carry the arm's repeatability). This estimates
one variance component per kind (Helmert's estimation in Foerstner's form, 1979: each
group's squared whitened residuals over its redundancy, the sum of 1 - h_ii of its rows)
and refits with the new sigmas until they settle, so that each group's variance factor
is one. Not in the paper, which
weighs nothing (one Taylor step, eqs. 8-11).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.exact import identify_with_redundancy
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import CalibrationResult, GrossError, Observation
from uscald.kinematics import RobotModel

# Floors: below these the estimate would say more than the measurement can; they keep a
# lucky small residual from taking over. Angles: the echo search's resolution, its
# refinement stopping within search.SearchSettings.refine_tolerance_deg (0.004 deg), a
# uniform error of tolerance / sqrt(12); on a noise-free cell the amplitude's
# quantisation and the gate's sub-sample ripple leave errors of that size, which are not
# gross errors. Distances: a digitizer's timing.
MIN_ANGLE_SIGMA_DEG = 0.004 / np.sqrt(12.0)
MIN_DISTANCE_SIGMA_MM = 0.001


def identify_weighted(
    robot: RobotModel,
    mount: TransducerMount,
    block: CalibrationBlock,
    observations: list[Observation],
    options: IdentificationOptions | None = None,
    *,
    iterations: int = 4,
    warm: bool = True,
) -> tuple[CalibrationResult, IdentificationOptions]:
    """`identify` with the angle and distance sigmas estimated from the residuals; the
    result and the options (with those sigmas) it was computed with.

    `warm`: each fit after the first starts from the previous one's result (`identify`'s
    `start`: its estimate and, extended, its identifiable set), where the former path
    (`warm=False`, kept for tests/test_solver_warm.py to hold the two to each other)
    solved each afresh from the nominal start: the same results within the fits' own
    noise, a re-estimation's fit in 5 to 10 model evaluations instead of 16 (issue 21)."""
    final = options or IdentificationOptions()
    # A single bad observation (an outlier, a mislabelled face) is named with the assumed
    # sigmas, before it could inflate the estimated ones; a misfit of the whole set may
    # be the assumed sigmas' own, which is what the estimation decides.
    opts = replace(final, gross_error_alpha=0.0)
    try:
        result, r, red = identify_with_redundancy(robot, mount, block, observations, final)
    except GrossError as exc:
        if exc.kind != "misfit":
            raise
        # The fits that estimate the sigmas run no chi-square test (alpha 0); the final
        # fit, with the sigmas estimated, runs them all. (When the assumed sigmas pass,
        # the fit without the tests is this one: the tests change no estimate.)
        result, r, red = identify_with_redundancy(robot, mount, block, observations, opts)
    for _ in range(iterations):
        # The whitened residuals at the solution and the redundancy of each row, 1 - h_ii
        # (h the hat matrix of the whitened problem): each group's share of the degrees
        # of freedom, exactly. (The fit's own: the model was evaluated there once more
        # before, issue 21.)
        red = red.reshape(-1, 3)
        rr = r.reshape(-1, 3) ** 2
        r_ang, r_mm = float(red[:, :2].sum()), float(red[:, 2].sum())
        if r_ang <= 1.0 or r_mm <= 1.0:
            break
        f_ang = float(rr[:, :2].sum()) / r_ang  # variance factor of each group
        f_mm = float(rr[:, 2].sum()) / r_mm
        s_ang = max(opts.angle_sigma_deg * np.sqrt(f_ang), MIN_ANGLE_SIGMA_DEG)
        s_mm = max(opts.distance_sigma_mm * np.sqrt(f_mm), MIN_DISTANCE_SIGMA_MM)
        done = abs(f_ang - 1.0) < 0.02 and abs(f_mm - 1.0) < 0.02
        opts = replace(opts, angle_sigma_deg=float(s_ang), distance_sigma_mm=float(s_mm))
        if done:
            break
        result, r, red = identify_with_redundancy(robot, mount, block, observations, opts,
                                                  start=result if warm else None)
    opts = replace(opts, gross_error_alpha=final.gross_error_alpha)
    return identify_with_redundancy(robot, mount, block, observations, opts,
                                    start=result if warm else None)[0], opts
