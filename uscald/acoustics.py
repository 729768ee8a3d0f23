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


def sound_speed_newton_laplace_m_s(
    heat_capacity_ratio: float, isothermal_bulk_modulus_pa: float, density_kg_m3: float
) -> float:
    """The paper's eq. (1): c = sqrt(gamma K_T / rho_L), the Newton-Laplace speed of sound
    of a liquid from its heat-capacity ratio gamma = c_p / c_v, isothermal bulk modulus
    K_T and density rho_L. For water at 20 degC (gamma 1.0069, K_T 2.179 GPa, rho 998.2
    kg/m^3) it gives 1482.6 m/s, Marczak's 1482.4 within 0.02 %."""
    for name, v in (("heat_capacity_ratio", heat_capacity_ratio),
                    ("isothermal_bulk_modulus_pa", isothermal_bulk_modulus_pa),
                    ("density_kg_m3", density_kg_m3)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} {v}: must be a positive finite number")
    return float(np.sqrt(heat_capacity_ratio * isothermal_bulk_modulus_pa / density_kg_m3))


def water_path_sigma_mm(
    time_of_flight_s: float, tof_sigma_s: float, temperature_c: float, temperature_sigma_k: float
) -> float:
    """Standard deviation of `water_path_mm`: the timing's and the thermometer's, the
    latter through dc/dT (about 3 m/s per K at 20 degC), independent."""
    c = float(sound_speed_water_m_s(temperature_c))
    dc_dT = (float(sound_speed_water_m_s(temperature_c + 0.01))
             - float(sound_speed_water_m_s(temperature_c - 0.01))) / 0.02
    d_time = 0.5 * c * 1e3 * tof_sigma_s
    d_temp = 0.5 * time_of_flight_s * dc_dT * 1e3 * temperature_sigma_k
    return float(np.hypot(d_time, d_temp))
