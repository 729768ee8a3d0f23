"""Acoustics of the water path. Pure math."""

from __future__ import annotations

import numpy as np

from uscald.kinematics import Array

# Marczak, W. (1997), "Water as a standard in the measurements of speed of sound in
# liquids", J. Acoust. Soc. Am. 102(5), 2776-2779: fifth-order fit for pure water at
# atmospheric pressure, 0-95 degC, speed in m/s, temperature in degC.
_MARCZAK_1997 = (1.402385e3, 5.038813, -5.799136e-2, 3.287156e-4, -1.398845e-6, 2.787860e-9)


def sound_speed_water_m_s(temperature_c: float | Array) -> float | Array:
    """Speed of sound in pure water (m/s) at `temperature_c` (Marczak 1997)."""
    t = np.asarray(temperature_c, dtype=float)
    c = np.zeros_like(t)
    for k, coef in enumerate(_MARCZAK_1997):
        c = c + coef * t**k
    return float(c) if c.ndim == 0 else c


def water_path_mm(time_of_flight_s: float | Array, temperature_c: float) -> float | Array:
    """One-way water path (mm) of a pulse-echo time of flight (s) at a water temperature."""
    c_mm_s = sound_speed_water_m_s(temperature_c) * 1e3
    out: float | Array = 0.5 * np.asarray(time_of_flight_s) * c_mm_s
    return out
