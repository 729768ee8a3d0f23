"""The probe as its certificate states it, and the echo's tilt width the search can expect.
Pure math: no I/O, no asyncio.

The daemon's own estimate, independent of the emulator's beam (uscald.sim.beam: a
multi-Gaussian model across the band); nothing here calls it.

Pulse-echo from a flat face tilted by theta at water path L, one frequency f, a flat
circular piston of radius a, k = 2 pi f / c:

- **Near field** (L -> 0, the plane-wave limit): the face sends the plane wave back
  tilted by 2 theta, received as the average of its phase over the face:
  |2 J1(x) / x|, x = k a sin 2 theta; -6 dB at x = 2.2151.
- **Far field** (2 L >> N): transmit and receive directivities at theta each,
  (2 J1(x) / x)^2, x = k a sin theta; -6 dB at x = 1.6163 (wider by 1.46).
- **Between**: the full width w = w_N + (w_F - w_N) (1 - exp(-(S / 2)^1.5)) with the
  Fresnel parameter of the two-way path S = 2 L lambda / a^2 = 2 L / N (N = a^2 / lambda
  = D^2 f / 4 c, the near-field length). Its shape follows the exact CW pulse-echo
  width of a piston (the Fresnel integral of the face's echo; Schmerr, Fundamentals of
  Ultrasonic NDE, ch. 8-9): about flat to 2 L = N, most of the rise between 2 L = N and
  3 N, within 5 % of it over S = 0.1-10 (tests/test_beam.py).
- **The band**: the echo's spectrum, Gaussian about f0 with sigma = B f0 / (2 sqrt(2 ln
  2)) (B the -6 dB fractional bandwidth), leaves the water through its attenuation
  exp(-alpha0 f^2 2L) (Pinkerton), a Gaussian again, centred at f0 / (1 + 4 alpha0 L
  sigma^2): the widths are taken at that frequency (10 MHz, 60 %, 120 mm: 9.27 MHz).
- **Focused** (geometric focus F in water): no such pair of limits holds (the width is
  about 2 a / F well inside the focus, a / F at it, narrowing beyond), so the estimate
  is the same integral evaluated at the centre frequency: the Fresnel (paraxial) field
  of the focused disk at 2 L, u(rho) = (k / i 2L) int_0^a exp(i k (r^2 + rho^2) / 4L)
  J0(k rho r / 2L) r dr, received on the face, tilted by 2 theta, weighted by the
  focusing phase exp(-i k r^2 / 2F) (the image source; reciprocity, Auld).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

# -6 dB points: 2 J1(x) / x = 1/2 and (2 J1(x) / x)^2 = 1/2.
X_6DB_ONE_WAY = 2.215160
X_6DB_TWO_WAY = 1.616340
# Water's amplitude attenuation alpha = alpha0 f^2 (Np/m): Pinkerton, Proc. Phys. Soc. B
# 62 (1949) 129, 25.3e-17 s^2/cm at 20 C (0.63 Np/m at 5 MHz), held at that value.
WATER_ATTENUATION_NP_M_HZ2 = 25.3e-15
# The interpolation's crossover (Fresnel parameter) and sharpness.
CROSSOVER_S = 2.0
CROSSOVER_POWER = 1.5


@dataclass(frozen=True)
class ProbeSpec:
    """What a transducer's certificate states: centre frequency, -6 dB fractional
    bandwidth, element diameter, geometric focal length in water (None: flat)."""

    frequency_mhz: float
    diameter_mm: float
    bandwidth: float
    focal_mm: float | None = None

    def __post_init__(self) -> None:
        for name, v in (("frequency_mhz", self.frequency_mhz),
                        ("diameter_mm", self.diameter_mm), ("bandwidth", self.bandwidth)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"probe {name} {v!r}: must be a positive number")
        if self.bandwidth > 1.5:
            raise ValueError(f"probe bandwidth {self.bandwidth!r}: a -6 dB fractional "
                             "bandwidth above 1.5 is not a pulse")
        if self.focal_mm is not None and not (math.isfinite(self.focal_mm)
                                              and self.focal_mm > 0):
            raise ValueError(f"probe focal_mm {self.focal_mm!r}: must be positive (or "
                             "absent for a flat probe)")

    @property
    def radius_m(self) -> float:
        return self.diameter_mm * 0.5e-3

    @property
    def frequency_hz(self) -> float:
        return self.frequency_mhz * 1e6


# The demo cell's probe and the three issue 14 sets against it.
PROBES: dict[str, ProbeSpec] = {
    "demo": ProbeSpec(5.0, 12.7, 0.6),
    "2.25MHz-19mm": ProbeSpec(2.25, 19.0, 0.6),
    "10MHz-6.35mm": ProbeSpec(10.0, 6.35, 0.6),
    "5MHz-12.7mm-F75": ProbeSpec(5.0, 12.7, 0.6, focal_mm=75.0),
}


def near_field_length_mm(probe: ProbeSpec, sound_speed_m_s: float) -> float:
    """N = D^2 f / 4 c: the last on-axis maximum of the flat piston's field."""
    return probe.diameter_mm**2 * probe.frequency_hz / (4.0 * sound_speed_m_s * 1e3)


def fresnel_parameter(probe: ProbeSpec, water_path_mm: float, sound_speed_m_s: float) -> float:
    """S = 2 L / N of the two-way path."""
    return 2.0 * water_path_mm / near_field_length_mm(probe, sound_speed_m_s)


def echo_frequency_hz(probe: ProbeSpec, water_path_mm: float) -> float:
    """The centre of the echo's spectrum after the water's attenuation (module docstring)."""
    sigma = probe.bandwidth * probe.frequency_hz / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    return probe.frequency_hz / (
        1.0 + 4.0 * WATER_ATTENUATION_NP_M_HZ2 * water_path_mm * 1e-3 * sigma**2)


def _ka(probe: ProbeSpec, sound_speed_m_s: float) -> float:
    return 2.0 * math.pi * probe.frequency_hz / sound_speed_m_s * probe.radius_m


def near_field_width_deg(probe: ProbeSpec, sound_speed_m_s: float) -> float:
    """Full -6 dB tilt width of the plane-wave limit, |2 J1(k a sin 2 theta) / ...|."""
    x = X_6DB_ONE_WAY / _ka(probe, sound_speed_m_s)
    return math.degrees(math.asin(min(x, 1.0)))  # sin 2 theta = x: 2 theta is the full width


def far_field_width_deg(probe: ProbeSpec, sound_speed_m_s: float) -> float:
    """Full -6 dB tilt width of the far field, (2 J1(k a sin theta) / ...)^2."""
    x = X_6DB_TWO_WAY / _ka(probe, sound_speed_m_s)
    return 2.0 * math.degrees(math.asin(min(x, 1.0)))


def tilt_width_6db_deg(probe: ProbeSpec, water_path_mm: float, sound_speed_m_s: float) -> float:
    """The echo's full -6 dB tilt width (deg) of a plane face at `water_path_mm`, at the
    centre frequency of the echo's spectrum (module docstring)."""
    if not (math.isfinite(water_path_mm) and water_path_mm > 0):
        raise ValueError(f"water_path_mm {water_path_mm!r}: must be positive")
    probe = replace(probe, frequency_mhz=echo_frequency_hz(probe, water_path_mm) * 1e-6)
    if probe.focal_mm is not None:
        return _focused_width_deg(probe, water_path_mm, sound_speed_m_s)
    wn = near_field_width_deg(probe, sound_speed_m_s)
    wf = far_field_width_deg(probe, sound_speed_m_s)
    s = fresnel_parameter(probe, water_path_mm, sound_speed_m_s)
    return wn + (wf - wn) * (1.0 - math.exp(-((s / CROSSOVER_S) ** CROSSOVER_POWER)))


# ------------------------------------------------------------------ focused probes
def _focused_response(probe: ProbeSpec, water_path_mm: float, sound_speed_m_s: float,
                      sin_2tilt: np.ndarray) -> np.ndarray:
    """|received| of a focused disk against a face at L tilted by theta (rows: sin 2 theta),
    by quadrature of the Fresnel integrals of the module docstring."""
    # scipy where a focused probe is configured only: the daemon imports this module
    from scipy.special import j0

    a = probe.radius_m
    z = 2.0 * water_path_mm * 1e-3
    k = 2.0 * math.pi * probe.frequency_hz / sound_speed_m_s
    F = float(probe.focal_mm) * 1e-3  # type: ignore[arg-type]
    # Enough samples across the face for the focusing phase and the tilt's: 12 a period.
    phase_span = k * a * a * (abs(1.0 / z - 1.0 / F) + 1.0 / F) + k * a * float(
        np.max(sin_2tilt)) * 2.0
    nr = int(min(400, max(64, 8 * phase_span / (2 * math.pi))))
    r = (np.arange(nr) + 0.5) * (a / nr)
    w_r = r * (a / nr)
    # The image field on a radial grid out to 2 a + the largest shift (2 L tan 2 theta).
    shift = z / 2.0 * float(np.max(sin_2tilt)) * 1.05
    rho = np.linspace(0.0, a + shift + a, 2 * nr + 1)
    kern = j0(np.outer(rho, r) * (k / z))
    src = np.exp(1j * k * r * r * (1.0 / (2.0 * z) - 1.0 / (2.0 * F))) * w_r
    u = (k / (1j * z)) * (kern @ src)  # without exp(ik(z + rho^2/2z)): added below
    # The receiving face: polar grid, the focusing phase, the image beam shifted by
    # x_c = L tan 2 theta and tilted by 2 theta (linear phase k sin 2 theta x').
    nphi = max(48, nr // 2)
    phi = (np.arange(nphi) + 0.5) * (2.0 * math.pi / nphi)
    X = np.outer(r, np.cos(phi))
    Y = np.outer(r, np.sin(phi))
    weight = np.outer(w_r * np.exp(-1j * k * r * r / (2.0 * F)), np.full(nphi, 2 * math.pi / nphi))
    out = np.empty(len(sin_2tilt))
    for i, s2 in enumerate(sin_2tilt):
        xc = water_path_mm * 1e-3 * s2 / math.sqrt(max(1e-12, 1.0 - s2 * s2))
        xp = X - xc
        rr = np.hypot(xp, Y)
        ui = np.interp(rr, rho, u.real) + 1j * np.interp(rr, rho, u.imag)
        field = ui * np.exp(1j * k * (rr * rr / (2.0 * z) + s2 * xp))
        out[i] = abs(np.sum(field * weight)) / (math.pi * a * a)
    return out


def _focused_width_deg(probe: ProbeSpec, water_path_mm: float, sound_speed_m_s: float) -> float:
    """Steps of a tenth of a / F out from normal incidence to the first below -6 dB, then
    bisection to 0.1 % of a / F."""
    c = sound_speed_m_s
    step = 0.1 * probe.radius_m / (float(probe.focal_mm) * 1e-3)  # type: ignore[arg-type]

    def rel(tilt: float) -> float:
        r = _focused_response(probe, water_path_mm, c, np.array([0.0, math.sin(2 * tilt)]))
        return float(r[1] / r[0])

    lo, hi = 0.0, step
    while rel(hi) >= 0.5:
        lo, hi = hi, hi + step
        if hi > 60 * step:  # 6 a / F: a wider echo has no -6 dB point worth the name
            return 2.0 * math.degrees(hi)
    while hi - lo > 0.01 * step:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rel(mid) >= 0.5 else (lo, mid)
    return 2.0 * math.degrees(0.5 * (lo + hi))
