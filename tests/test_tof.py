"""Time of flight from A-scans (uscald.tof) and the acoustics it rests on."""

from __future__ import annotations

import numpy as np
import pytest

from uscald.acoustics import (
    sound_speed_newton_laplace_m_s,
    sound_speed_water_m_s,
    water_path_mm,
    water_path_sigma_mm,
)
from uscald.sim.echo import SAMPLE_RATE_HZ, EchoGeometry, ProbeModel, a_scan
from uscald.tof import (
    ReferenceEcho,
    cosine_peak,
    cramer_rao_tof_s,
    parabola_peak,
    tof_from_ascan,
)

DT = 1.0 / SAMPLE_RATE_HZ
C = float(sound_speed_water_m_s(20.0))


def scan(L_mm: float, rng: np.random.Generator, snr_db: float = 40.0) -> tuple[np.ndarray, float]:
    probe = ProbeModel(snr_db=snr_db, trigger_jitter_ns=0.0)
    counts, t0_ns = a_scan(EchoGeometry(0, L_mm, 0.0), probe, 20.0, 20.0, 26.0, 70_000.0,
                           20_000.0, rng)
    return counts, t0_ns * 1e-9


def test_eq1_gives_water_at_20_c() -> None:
    c = sound_speed_newton_laplace_m_s(1.0069, 2.179e9, 998.2)
    assert c == pytest.approx(float(sound_speed_water_m_s(20.0)), rel=3e-4)
    with pytest.raises(ValueError, match="density_kg_m3 0"):
        sound_speed_newton_laplace_m_s(1.0, 2e9, 0.0)


def test_water_path_sigma_adds_timing_and_thermometer() -> None:
    tof = 2 * 60e-3 / C
    assert water_path_sigma_mm(tof, 1e-9, 20.0, 0.0) == pytest.approx(0.5 * C * 1e3 * 1e-9)
    # 0.1 K at 60 mm: about 3 m/s per K, so 60 * 0.3 / 1482 mm.
    assert water_path_sigma_mm(tof, 0.0, 20.0, 0.1) == pytest.approx(60 * 0.3 / C, rel=0.05)


def test_cosine_fit_is_exact_on_a_cosine_where_the_parabola_is_biased() -> None:
    w = 2 * np.pi / 20  # 5 MHz at 100 MS/s
    worst_cos = worst_par = 0.0
    for d in np.linspace(-0.5, 0.5, 41):
        y = [np.cos(w * (k - d)) for k in (-1, 0, 1)]
        worst_cos = max(worst_cos, abs(cosine_peak(*y) - d))
        worst_par = max(worst_par, abs(parabola_peak(*y) - d))
    assert worst_cos < 1e-12
    assert worst_par > 1e-3


def test_cross_correlation_is_unbiased_and_near_the_cramer_rao_bound() -> None:
    rng = np.random.default_rng(4)
    ref_counts, ref_t0 = scan(60.0, rng, snr_db=300.0)  # a clean reference echo
    ref = ReferenceEcho.from_ascan(ref_counts, ref_t0, DT)
    bias_ref = ref.tof_s - 2 * 60e-3 / C
    errs, sig = [], []
    for _ in range(200):
        L = 60.0 + rng.uniform(-0.5, 0.5)
        x, t0 = scan(L, rng)
        t = tof_from_ascan(x, t0, DT, ref)
        assert t.method == "xcorr"
        errs.append(t.value_s - 2 * L * 1e-3 / C - bias_ref)
        sig.append(t.sigma_s)
    e = np.array(errs)
    crb = cramer_rao_tof_s(ref_counts, DT, 0.6 / 100 * 2047)  # the emulator's noise at 40 dB
    assert abs(e.mean()) < 3 * e.std() / np.sqrt(len(e))  # no bias beyond the noise
    assert e.std() < 1.3 * crb  # within 30 % of the bound
    assert np.median(sig) > e.std()  # the stated sigma is not optimistic


def test_envelope_fallback_without_a_reference() -> None:
    rng = np.random.default_rng(5)
    errs = []
    for _ in range(100):
        L = 60.0 + rng.uniform(-0.5, 0.5)
        x, t0 = scan(L, rng)
        t = tof_from_ascan(x, t0, DT, None)
        assert t.method == "envelope"
        errs.append(t.value_s - 2 * L * 1e-3 / C)
    # Coarser than the correlation, still far below a sample (10 ns) and a micrometre.
    assert np.std(errs) < 2e-9
    assert abs(float(water_path_mm(np.std(errs), 20.0))) < 1.5e-3


def test_a_different_waveform_falls_back_to_the_envelope() -> None:
    rng = np.random.default_rng(6)
    ref_counts, ref_t0 = scan(60.0, rng, snr_db=300.0)
    ref = ReferenceEcho.from_ascan(ref_counts, ref_t0, DT)
    noise = rng.normal(0.0, 10.0, len(ref_counts))
    assert tof_from_ascan(noise, ref_t0, DT, ref).method == "envelope"
