"""A made-up calibration result for the deployment, compensation and export tests."""

from __future__ import annotations

import numpy as np

from uscald.identification.observations import CalibrationResult, Parameter


def calibrated(seed: int, dh_mm: float, dh_deg: float) -> CalibrationResult:
    """A result with offsets in +-5 deg and D-H deltas within the given sizes."""
    rng = np.random.default_rng(seed)
    params = [Parameter(f"dh_{k}_{i}", float(rng.uniform(-dh_mm, dh_mm)), 0.0, "mm")
              for i in range(1, 7) for k in ("d", "a")]
    params += [Parameter(f"dh_alpha_{i}", float(rng.uniform(-dh_deg, dh_deg)), 0.0, "deg")
               for i in range(1, 7)]
    return CalibrationResult("test", rng.uniform(-5.0, 5.0, 6), np.full(6, 1e-3), params)
