"""Time of flight from A-scans, and the distance it gives. Pure numpy.

The digitizer reports one time of flight per pulse (the peak of the echo's envelope,
found on board). Where asked, the host refines it from the A-scan itself:

- **Cross-correlation** against a reference echo (the A-scan taken at the first normal
  incidence of the run): the lag of the correlation peak is the delay between the two
  echoes, at every sample the waveform's shape contributes, not only its envelope.
- **Sub-sample refinement by a cosine fit** through the correlation's three samples
  around its peak: y = A cos(w (t - d)). A band-pass echo correlates into a modulated
  cosine, which a cosine follows to far below a sample, while a parabola through the
  same three samples is biased towards the nearest sample (tests/test_tof.py measures
  both; benchmarks/tof_precision.py prints the figures).
- **Envelope peak** (analytic signal, scipy.signal.hilbert) as the fallback when there
  is no reference yet or the correlation is poor: coarser, but needs no reference.

The precision is stated against the Cramer-Rao bound of a delay in white Gaussian noise,
var(d) >= sigma^2 / sum_i s'(t_i)^2, with s the noiseless echo and sigma the noise of
one sample (`cramer_rao_tof_s`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uscald.kinematics import Array

# Below this normalised correlation the reference and the echo are not the same
# waveform (another face, a side lobe, noise): fall back to the envelope.
MIN_CORRELATION = 0.8


@dataclass(frozen=True)
class TimeOfFlight:
    """A two-way time of flight and how it was found."""

    value_s: float
    sigma_s: float
    method: str  # "gate" (the digitizer's), "xcorr" (A-scan, cosine fit), "envelope"


@dataclass(frozen=True)
class ReferenceEcho:
    """The echo at the first normal incidence: samples (counts), the time of its first
    sample and its sample period, and the time of flight of its envelope peak."""

    samples: Array
    t0_s: float
    dt_s: float
    tof_s: float

    @classmethod
    def from_ascan(cls, samples: Array, t0_s: float, dt_s: float) -> ReferenceEcho:
        x = np.asarray(samples, dtype=float)
        return cls(x, t0_s, dt_s, envelope_peak_s(x, t0_s, dt_s))


def cosine_peak(y_m1: float, y_0: float, y_p1: float) -> float:
    """Offset (samples, in [-0.5, 0.5]) of the peak of A cos(w (t - d)) through three
    samples at -1, 0, +1 around the largest one."""
    if y_0 <= 0:
        return 0.0
    c = (y_m1 + y_p1) / (2.0 * y_0)
    if not -1.0 < c < 1.0:  # not a cosine (flat or noisy top): no refinement
        return 0.0
    w = float(np.arccos(c))
    d = float(np.arctan2(y_p1 - y_m1, 2.0 * y_0 * np.sin(w))) / w
    return float(np.clip(d, -0.5, 0.5))


def parabola_peak(y_m1: float, y_0: float, y_p1: float) -> float:
    """The plain parabolic interpolation, kept to measure its bias against."""
    den = y_m1 - 2.0 * y_0 + y_p1
    return 0.0 if den == 0 else float(np.clip(0.5 * (y_m1 - y_p1) / den, -0.5, 0.5))


def envelope_peak_s(samples: Array, t0_s: float, dt_s: float) -> float:
    """Time of the envelope's peak (analytic signal): `envelope_fit`'s estimate."""
    return envelope_fit(samples, t0_s, dt_s)[0]


def envelope_fit(samples: Array, t0_s: float, dt_s: float) -> tuple[float, float]:
    """(time, standard deviation) of the envelope's peak: a parabola fitted by least
    squares to the log-envelope over its top half, its sigma from the fit's residuals.
    The envelope spans tens of samples, so three samples around its largest one would
    see mostly noise."""
    from scipy.signal import hilbert  # (where used: see tof_from_ascan)

    env = np.abs(hilbert(np.asarray(samples, dtype=float)))
    i = int(np.argmax(env))
    lo, hi = i, i
    while lo > 0 and env[lo - 1] >= 0.5 * env[i]:
        lo -= 1
    while hi < len(env) - 1 and env[hi + 1] >= 0.5 * env[i]:
        hi += 1
    if hi - lo < 4:
        return t0_s + i * dt_s, dt_s
    k = np.arange(lo, hi + 1) - i
    (a, b, _), cov = np.polyfit(k, np.log(env[lo : hi + 1]), 2, cov=True)
    if a >= 0:
        return t0_s + i * dt_s, dt_s
    frac = float(np.clip(-b / (2.0 * a), -(i - lo), hi - i))
    # Delta method for -b / 2a.
    g = np.array([b / (2.0 * a * a), -1.0 / (2.0 * a)])
    var = float(g @ cov[:2, :2] @ g)
    return t0_s + (i + frac) * dt_s, float(np.sqrt(max(var, 0.0))) * dt_s


def noise_sigma(samples: Array) -> float:
    """Noise of one sample, from the median absolute deviation (the echo, a few percent
    of the samples, does not move the median)."""
    x = np.asarray(samples, dtype=float)
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def cramer_rao_tof_s(echo: Array, dt_s: float, sigma_counts: float) -> float:
    """Lower bound of the standard deviation of a delay estimate: the echo `echo`
    (noiseless, counts, sample period dt_s) in white Gaussian noise of sigma_counts."""
    n = len(echo)
    f = np.fft.rfftfreq(n, dt_s)
    deriv = np.fft.irfft(np.fft.rfft(np.asarray(echo, dtype=float)) * 2j * np.pi * f, n)
    energy = float(np.sum(deriv**2))
    return float(sigma_counts / np.sqrt(energy)) if energy > 0 else float("inf")


def tof_from_ascan(
    samples: Array, t0_s: float, dt_s: float, reference: ReferenceEcho | None
) -> TimeOfFlight:
    """The echo's time of flight: cross-correlation against the reference with a cosine
    fit where there is a good reference, else the envelope peak."""
    # scipy.signal only where an A-scan is timed (search.tof_method "ascan"): the daemon
    # imports this module, and scipy.signal would take ~75 MB of its memory otherwise
    from scipy.signal import correlate

    x = np.asarray(samples, dtype=float)
    sigma = noise_sigma(x)
    if reference is not None and abs(reference.dt_s - dt_s) < 1e-15:
        r = reference.samples
        cc = correlate(x, r, mode="full", method="fft")
        i = int(np.argmax(cc))
        norm = float(np.sqrt(np.sum(x * x) * np.sum(r * r)))
        if norm > 0 and cc[i] / norm >= MIN_CORRELATION and 0 < i < len(cc) - 1:
            lag = i - (len(r) - 1) + cosine_peak(cc[i - 1], cc[i], cc[i + 1])
            value = reference.tof_s + (t0_s - reference.t0_s) + lag * dt_s
            crb = cramer_rao_tof_s(r, dt_s, sigma)
            # Both echoes carry noise: the difference of two delays, sqrt(2) x the bound.
            return TimeOfFlight(value, float(np.sqrt(2.0) * crb), "xcorr")
    value, sigma_s = envelope_fit(x, t0_s, dt_s)
    return TimeOfFlight(value, sigma_s, "envelope")
