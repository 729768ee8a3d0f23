"""The echo the emulated digitizer sees: geometry, directivity, A-scan, gate. Pure numpy.

- Sound speed: pure water at the cell's true temperature (Marczak 1997,
  uscald.acoustics); time of flight = 2 L / c.
- Pulse-echo directivity of a circular piston against a flat face tilted by theta: the
  reflected beam is tilted by 2 theta, so the received amplitude is |2 J1(x) / x| with
  x = k a sin(2 theta), k = 2 pi f / c, a the element radius. For a 5 MHz, 12.7 mm
  element in water that is -6 dB at about 0.5 deg of tilt.
- Pulse: Gaussian-modulated cosine, centre frequency f, -6 dB fractional bandwidth B
  (envelope exp(-t^2 / (2 s^2)) with s = sqrt(2 ln 2) / (pi B f)).
- Digitiser: 100 MS/s, 12 bits over +-100 % of full-screen height, white noise at the
  configured SNR (dB, against the normal-incidence echo at the reference gain), trigger
  jitter.
- Gate: the largest |sample| in the gate; below the threshold no echo; the time of
  flight is the peak of the envelope (analytic signal), refined between samples by a
  parabola through the three samples around it.

That is the ideal physics, `ProbeModel(beam="piston_cw")` (the default). With
`beam="mgb"` the echo comes from the probe's own parameters across its band
(uscald.sim.beam: the multi-Gaussian pulse-echo model with the diffraction correction in
amplitude and phase, water attenuation, the face's edges and the second echo at 2 L),
synthesised from its spectrum (`_a_scan_mgb`); docs/beam.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt
from scipy.signal import hilbert
from scipy.special import j1

from uscald.acoustics import sound_speed_water_m_s
from uscald.beam import ProbeSpec
from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.kinematics import Array, RobotModel
from uscald.sim import beam as mgb

SAMPLE_RATE_HZ = 100e6
FULL_SCALE_COUNTS = 2047  # 12 bits, signed


@dataclass(frozen=True)
class ProbeModel:
    frequency_hz: float = 5e6
    element_diameter_mm: float = 12.7
    fractional_bandwidth: float = 0.6
    reference_amplitude_pct: float = 60.0  # normal incidence, reference gain and energy
    reference_gain_db: float = 20.0
    reference_energy_uj: float = 26.0
    snr_db: float = 40.0
    trigger_jitter_ns: float = 0.3
    # The beam's physics: "piston_cw" (the ideal: the directivity at the centre
    # frequency, no dependence on the water path) or "mgb" (uscald.sim.beam).
    beam: str = "piston_cw"
    focal_mm: float | None = None  # geometric focus in water; None: flat ("mgb" only)
    # Pressure reflection coefficient of the probe's face seen from the water (the second
    # echo's second bounce): 0.5 assumed, not measured (a matched face reflects less
    # than bare ceramic's 0.9).
    face_reflection: float = 0.5

    def __post_init__(self) -> None:
        if self.beam not in BEAMS:
            raise ValueError(f"probe beam {self.beam!r}: expected one of {', '.join(BEAMS)}")

    @classmethod
    def from_spec(cls, spec: ProbeSpec, *, beam: str = "mgb", frequency_scale: float = 1.0,
                  diameter_scale: float = 1.0, **fields: float) -> ProbeModel:
        """The emulated probe of a certificate; the scales are the real probe's departures
        from it (`draw_probe`)."""
        return cls(frequency_hz=spec.frequency_mhz * 1e6 * frequency_scale,
                   element_diameter_mm=spec.diameter_mm * diameter_scale,
                   fractional_bandwidth=spec.bandwidth, focal_mm=spec.focal_mm, beam=beam,
                   **fields)

    @property
    def beyond_edge_mm(self) -> float:
        """How far past a face's edge the beam's axis may land and still return an echo:
        the ideal ray hits or misses; a real footprint fades over about its radius."""
        return 0.0 if self.beam == "piston_cw" else self.element_diameter_mm


BEAMS = ("piston_cw", "mgb")


@dataclass(frozen=True)
class ProbeTolerance:
    """How far a real probe departs from its certificate (fractions, uniform within +-):
    by default the centre frequency within 10 % (a usual tolerance on a nominal
    frequency) and the effective diameter within 5 % (issue 14's choice)."""

    frequency_frac: float = 0.10
    diameter_frac: float = 0.05


def draw_probe(spec: ProbeSpec, rng: np.random.Generator,
               tolerance: ProbeTolerance = ProbeTolerance(), *, beam: str = "mgb",
               **fields: float) -> ProbeModel:
    """A real probe of the certificate `spec`: frequency and diameter drawn within the
    tolerance, in that order, from `rng`."""
    fs = 1.0 + rng.uniform(-1.0, 1.0) * tolerance.frequency_frac
    ds = 1.0 + rng.uniform(-1.0, 1.0) * tolerance.diameter_frac
    return ProbeModel.from_spec(spec, beam=beam, frequency_scale=fs, diameter_scale=ds,
                                **fields)


@dataclass(frozen=True)
class EchoGeometry:
    face: int
    water_path_mm: float
    incidence_rad: float
    # The hit point's signed distances (mm, negative outside) to the face's four edges:
    # across its first span (from the corner, from the far edge), then its second.
    edges_mm: tuple[float, float, float, float] | None = None


def echo_geometry(
    robot: RobotModel, mount: TransducerMount, block: CalibrationBlock, q_true_rad: Array,
    beyond_edge_mm: float = 0.0,
) -> EchoGeometry | None:
    """The face the real beam hits (within the transducer's range), or None; the beam's
    axis may land up to `beyond_edge_mm` outside a face (a footprint's echo fades)."""
    F = robot.flange(q_true_rad)
    u = F[:3, :3] @ mount.beam
    p = F[:3, 3] + F[:3, :3] @ mount.face_mm
    best: EchoGeometry | None = None
    for k in range(3):
        n = block.face_normals[k]
        cos_inc = -float(n @ u)
        if cos_inc <= 0.2:
            continue
        L = (float(n @ p) - float(block.face_offsets_mm[k])) / cos_inc
        if not mount.water_path_min_mm <= L <= mount.water_path_max_mm:
            continue
        hit = p + L * u
        if not block.on_face(k, hit, margin_mm=-beyond_edge_mm):
            continue
        L -= block.form_height_mm(k, hit) / cos_inc  # the face's own form
        g = EchoGeometry(k, L, float(np.arccos(min(1.0, cos_inc))), _edges(block, k, hit))
        if best is None or g.water_path_mm < best.water_path_mm:
            best = g  # the nearest face shadows the others
    return best


def _edges(block: CalibrationBlock, face: int, hit_mm: Array) -> tuple[float, float, float, float]:
    rel = hit_mm - block.corner_mm
    N = block.face_normals
    d = [-float(N[j] @ rel) for j in range(3) if j != face]
    return (d[0], block.size_mm - d[0], d[1], block.size_mm - d[1])


def directivity(incidence_rad: float, probe: ProbeModel, sound_speed_m_s: float) -> float:
    k = 2 * np.pi * probe.frequency_hz / sound_speed_m_s
    a = probe.element_diameter_mm * 1e-3 / 2
    x = k * a * np.sin(2.0 * incidence_rad)
    return 1.0 if abs(x) < 1e-9 else float(abs(2.0 * j1(x) / x))


def a_scan(
    geometry: EchoGeometry | None,
    probe: ProbeModel,
    water_temperature_c: float,
    gain_db: float,
    energy_uj: float,
    gate_start_ns: float,
    gate_width_ns: float,
    rng: np.random.Generator,
) -> tuple[Array, float]:
    """Digitised samples (int counts) over the gate, and the time of the first sample (ns)."""
    if probe.beam != "piston_cw":
        return _a_scan_mgb(geometry, probe, water_temperature_c, gain_db, energy_uj,
                           gate_start_ns, gate_width_ns, rng)
    n = max(round(gate_width_ns * 1e-9 * SAMPLE_RATE_HZ), 8)
    t = gate_start_ns + np.arange(n) * 1e9 / SAMPLE_RATE_HZ  # ns
    gain = 10 ** ((gain_db - probe.reference_gain_db) / 20.0)
    noise_pct = probe.reference_amplitude_pct / 10 ** (probe.snr_db / 20.0) * gain
    s = rng.normal(0.0, noise_pct, n)
    if geometry is not None:
        c = float(sound_speed_water_m_s(water_temperature_c))
        tof_ns = 2.0 * geometry.water_path_mm * 1e-3 / c * 1e9
        tof_ns += rng.normal(0.0, probe.trigger_jitter_ns)
        amp = (probe.reference_amplitude_pct * gain * np.sqrt(energy_uj / probe.reference_energy_uj)
               * directivity(geometry.incidence_rad, probe, c))
        sig = np.sqrt(2 * np.log(2)) / (np.pi * probe.fractional_bandwidth * probe.frequency_hz)
        # over the samples within 40 sigma of the echo only (beyond, exp() is exactly 0)
        reach_ns = 40.0 * sig * 1e9
        w = slice(*np.searchsorted(t, (tof_ns - reach_ns, tof_ns + reach_ns)))
        tau = (t[w] - tof_ns) * 1e-9
        s[w] += amp * np.exp(-0.5 * (tau / sig) ** 2) * np.cos(2 * np.pi * probe.frequency_hz * tau)
    counts = np.clip(np.round(s / 100.0 * FULL_SCALE_COUNTS), -FULL_SCALE_COUNTS - 1,
                     FULL_SCALE_COUNTS)
    return counts, float(t[0])


# The echo is synthesised over a window of this many samples (10.24 us) about its time
# of flight and added to the gate's noise: a 2.25 MHz, 60 % pulse spans under 2 us.
WINDOW_SAMPLES = 1024


# The model is evaluated at this many frequencies across the band and interpolated to
# the window's bins (D(f) is smooth over the band: tests/test_beam.py bounds the error).
MODEL_FREQUENCIES = 48
Bins = npt.NDArray[np.intp]


@lru_cache(maxsize=16)
def _pulse_spectrum(frequency_hz: float, bandwidth: float) -> tuple[Bins, mgb.CArray]:
    """The band's bins and the window's DFT of the Gaussian pulse centred on sample 0."""
    j = np.arange(WINDOW_SAMPLES)
    tau = np.where(j < WINDOW_SAMPLES // 2, j, j - WINDOW_SAMPLES) / SAMPLE_RATE_HZ
    sig = np.sqrt(2 * np.log(2)) / (np.pi * bandwidth * frequency_hz)
    P = np.fft.rfft(np.exp(-0.5 * (tau / sig) ** 2) * np.cos(2 * np.pi * frequency_hz * tau))
    bins = np.nonzero(np.abs(P) > 1e-5 * np.max(np.abs(P)))[0]
    bins = bins[bins > 0]  # the paraxial beam has no DC
    return bins, P[bins]


@dataclass(frozen=True)
class _Band:
    bins: Bins  # the window's rfft bins the pulse occupies
    pulse: mgb.CArray  # the pulse's DFT on them
    f_bins_hz: Array
    beam: mgb.PistonBeam  # on MODEL_FREQUENCIES across them


@lru_cache(maxsize=16)
def _band(probe: ProbeModel, c: float) -> _Band:
    bins, P = _pulse_spectrum(probe.frequency_hz, probe.fractional_bandwidth)
    f: Array = bins.astype(float) * (SAMPLE_RATE_HZ / WINDOW_SAMPLES)
    model_f = np.linspace(f[0], f[-1], MODEL_FREQUENCIES)
    F = None if probe.focal_mm is None else probe.focal_mm * 1e-3
    return _Band(bins, P, f, mgb.PistonBeam(model_f, c, probe.element_diameter_mm * 0.5e-3, F))


def _interp(band: _Band, d: mgb.CArray) -> mgb.CArray:
    fm = band.beam.frequency_hz
    f = band.f_bins_hz
    out: mgb.CArray = np.interp(f, fm, d.real) + 1j * np.interp(f, fm, d.imag)
    return out


@lru_cache(maxsize=64)
def _echo_spectrum(probe: ProbeModel, c: float, L_mm: float, incidence_rad: float,
                   edges_mm: tuple[float, float, float, float] | None, second: bool) -> mgb.CArray:
    """An echo but for its delay, the gain and the noise, on the band's bins: computed
    once per pose (a burst and its averaging fire at the same one). `second`: the echo
    of face, probe's face and face again, as from a face at 2 L tilted by 2 theta."""
    band = _band(probe, c)
    trips = 2.0 if second else 1.0
    L = trips * L_mm * 1e-3
    edges = None
    if edges_mm is not None and min(edges_mm) < 3e3 * mgb.beam_radius_bound_m(
            probe.frequency_hz, c, probe.element_diameter_mm * 0.5e-3, L):
        edges = (edges_mm[0] * 1e-3, edges_mm[1] * 1e-3, edges_mm[2] * 1e-3,
                 edges_mm[3] * 1e-3)
    d = _interp(band, band.beam(L, float(np.sin(min(trips * incidence_rad, 0.5 * np.pi))),
                                edges))
    r = mgb.REFLECTION_WATER_STEEL * probe.face_reflection if second else 1.0
    # conj: the model's time factor is exp(-i w t), numpy's inverse DFT exp(+i w t).
    out: mgb.CArray = band.pulse * np.conj(d) * (r * mgb.water_attenuation(band.f_bins_hz, 2 * L))
    return out


def _a_scan_mgb(
    geometry: EchoGeometry | None,
    probe: ProbeModel,
    water_temperature_c: float,
    gain_db: float,
    energy_uj: float,
    gate_start_ns: float,
    gate_width_ns: float,
    rng: np.random.Generator,
) -> tuple[Array, float]:
    """`a_scan` with the echo from uscald.sim.beam: each echo the inverse DFT of the band
    limited pulse times its transfer function, delayed by a linear phase."""
    n = max(round(gate_width_ns * 1e-9 * SAMPLE_RATE_HZ), 8)
    t0 = float(gate_start_ns)
    gain = 10 ** ((gain_db - probe.reference_gain_db) / 20.0)
    noise_pct = probe.reference_amplitude_pct / 10 ** (probe.snr_db / 20.0) * gain
    s = rng.normal(0.0, noise_pct, n)
    if geometry is not None:
        c = float(sound_speed_water_m_s(water_temperature_c))
        band = _band(probe, c)
        jitter_ns = rng.normal(0.0, probe.trigger_jitter_ns)
        amp = probe.reference_amplitude_pct * gain * np.sqrt(energy_uj / probe.reference_energy_uj)
        for second in (False, True):
            tof_ns = (4.0 if second else 2.0) * geometry.water_path_mm * 1e-3 / c * 1e9 + jitter_ns
            pos = (tof_ns - t0) * 1e-9 * SAMPLE_RATE_HZ  # samples from the gate's start
            i0 = int(np.floor(pos)) - WINDOW_SAMPLES // 2
            lo, hi = max(i0, 0), min(i0 + WINDOW_SAMPLES, n)
            if lo >= hi:
                continue
            H = _echo_spectrum(probe, c, geometry.water_path_mm, geometry.incidence_rad,
                               geometry.edges_mm, second)
            X = np.zeros(WINDOW_SAMPLES // 2 + 1, dtype=complex)
            X[band.bins] = H * np.exp((-2j * np.pi / WINDOW_SAMPLES) * band.bins * (pos - i0))
            s[lo:hi] += amp * np.fft.irfft(X, WINDOW_SAMPLES)[lo - i0 : hi - i0]
    counts = np.clip(np.round(s / 100.0 * FULL_SCALE_COUNTS), -FULL_SCALE_COUNTS - 1,
                     FULL_SCALE_COUNTS)
    return counts, t0


def gate(counts: Array, t0_ns: float, threshold_pct: float) -> tuple[float, float, bool, bool]:
    """(amplitude %FSH, time of flight ns, echo found, saturated) of gated samples."""
    amp_counts = float(np.max(np.abs(counts)))
    amplitude = amp_counts / FULL_SCALE_COUNTS * 100.0
    saturated = amp_counts >= FULL_SCALE_COUNTS
    if amplitude < threshold_pct:
        return amplitude, 0.0, False, saturated
    # The envelope is needed only around the echo: 256 samples (2.56 us) about its peak.
    j = int(np.argmax(np.abs(counts)))
    lo = max(0, min(j - 128, len(counts) - 256))
    env = np.abs(hilbert(counts[lo : lo + 256].astype(float)))
    i = int(np.argmax(env))
    frac = 0.0
    if 0 < i < len(env) - 1:
        y0, y1, y2 = env[i - 1], env[i], env[i + 1]
        den = y0 - 2 * y1 + y2
        if den != 0:
            frac = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
    tof = t0_ns + (lo + i + frac) * 1e9 / SAMPLE_RATE_HZ
    return min(amplitude, 102.375), tof, True, saturated
