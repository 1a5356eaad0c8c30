"""Excitation programmes: frequency laws, spectra, seeds, step timing, validation errors."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from tolerances import EXACT  # noqa: E402

from softarm.experiments.excitation import (  # noqa: E402
    P_MAX, P_MIN, Programme, chirp, crest_factor, multisine, multisine_frequencies, step_train,
)

FS = 1000.0


def zero_crossings(t, s):
    """Times where s changes sign, linearly interpolated between samples."""
    i = np.flatnonzero(np.sign(s[:-1]) != np.sign(s[1:]))
    return t[i] - s[i] * (t[i + 1] - t[i]) / (s[i + 1] - s[i])


@pytest.mark.parametrize("method", ["linear", "logarithmic"])
def test_chirp_phase_and_instantaneous_frequency_follow_the_law(method):
    f0, f1, T, offset, amp = 0.05, 3.0, 60.0, 60e3, 50e3
    t = np.arange(int(T * FS)) / FS
    s = (chirp(t, f0, f1, T, method, offset, amp) - offset) / amp
    if method == "linear":
        law = lambda x: f0 + (f1 - f0) * x / T  # noqa: E731
        phase = lambda x: 2 * np.pi * (f0 * x + (f1 - f0) * x**2 / (2 * T))  # noqa: E731
    else:
        k = math.log(f1 / f0) / T
        law = lambda x: f0 * np.exp(k * x)  # noqa: E731
        phase = lambda x: 2 * np.pi * f0 * (np.exp(k * x) - 1) / k  # noqa: E731
    # s = sin(phase) (phi = -90 deg): its j-th zero crossing after t = 0 is where phase = j pi.
    tz = zero_crossings(t[1:], s[1:])  # s[0] = 0 is the start, not a crossing
    j = np.arange(1, tz.size + 1)
    np.testing.assert_allclose(phase(tz), j * np.pi, rtol=0, atol=1e-4)
    # Instantaneous frequency from that phase: the phase advances 2 pi between crossings j-1
    # and j+1; the difference quotient is f at the interval's midpoint to second order in its
    # length (exactly, for the linear law), so compare where that length is short (f >= 0.5 Hz).
    f_inst = 2 * np.pi / (tz[2:] - tz[:-2]) / (2 * np.pi)
    mid = 0.5 * (tz[2:] + tz[:-2])
    keep = law(mid) >= 0.5
    rtol = 1e-6 if method == "linear" else 2e-3
    np.testing.assert_allclose(f_inst[keep], law(mid[keep]), rtol=rtol)
    assert s[0] == pytest.approx(0.0, abs=EXACT) and s[1] > 0  # starts at the offset, rising


def test_multisine_power_only_at_its_tones():
    T = 20.0
    t = np.arange(int(T * FS)) / FS
    freqs = np.array([0.1, 0.35, 1.0, 2.45])  # harmonics of 1 / T = 0.05 Hz
    p = multisine(t, freqs, offset=60e3, amplitude=40e3)
    power = np.abs(np.fft.rfft(p - 60e3)) ** 2
    tones = np.round(freqs * T).astype(int)
    off = np.delete(power, tones)
    assert off.sum() < 1e-20 * power.sum()
    np.testing.assert_allclose(power[tones], power[tones[0]], rtol=1e-9)  # flat spectrum
    assert np.max(np.abs(p - 60e3)) == pytest.approx(40e3, rel=EXACT)


@pytest.mark.parametrize("spacing", ["linear", "log"])
@pytest.mark.parametrize("phases", ["schroeder", "random"])
def test_multisine_band_tones_and_crest_factor(phases, spacing):
    T, band, n = 60.0, (0.05, 3.0), 20
    t = np.arange(int(T * FS)) / FS
    p = multisine(t, band, n, 60e3, 50e3, seed=1, phases=phases, spacing=spacing)
    power = np.abs(np.fft.rfft(p - 60e3)) ** 2
    lines = np.flatnonzero(power > 1e-12 * power.max())
    assert lines.size == n
    np.testing.assert_allclose(lines / T, multisine_frequencies(band, n, T, spacing),
                               rtol=EXACT)
    assert band[0] <= lines.min() / T and lines.max() / T <= band[1]
    # A random-phase sum of 20 cosines has a crest factor of ~3-4; clipping iterations bring
    # it near the Schroeder value (~2).
    assert crest_factor(p) < 2.3
    assert np.max(np.abs(p - 60e3)) == pytest.approx(50e3, rel=EXACT)


def test_multisine_random_phases_depend_only_on_the_seed():
    t = np.arange(20000) / FS
    a = multisine(t, (0.1, 5.0), 10, seed=5, phases="random")
    np.testing.assert_array_equal(a, multisine(t, (0.1, 5.0), 10, seed=5, phases="random"))
    b = multisine(t, (0.1, 5.0), 10, seed=6, phases="random")
    assert np.max(np.abs(a - b)) > 1e3
    with pytest.raises(ValueError, match="need a seed"):
        multisine(t, (0.1, 5.0), 10, phases="random")


def test_multisine_band_too_narrow_for_the_tones():
    with pytest.raises(ValueError, match="holds only 3 harmonics"):
        multisine_frequencies((0.1, 0.2), 5, 20.0)


def test_step_train_levels_and_dwell():
    t = np.arange(int(12 * FS)) / FS
    p = step_train(t, dwell=1.5, low=20e3, high=100e3, n_steps=5)
    levels = np.linspace(20e3, 100e3, 5)
    for j in range(8):
        seg = p[(t >= j * 1.5) & (t < (j + 1) * 1.5)]
        assert seg.size == 1500
        np.testing.assert_array_equal(seg, levels[j % 5])
    shuffled = step_train(t, levels, 1.5, seed=3)
    order = shuffled[::1500][:5]
    np.testing.assert_array_equal(np.sort(order), levels)
    assert not np.array_equal(order, levels)
    np.testing.assert_array_equal(shuffled, step_train(t, levels, 1.5, seed=3))
    with pytest.raises(ValueError, match="not both"):
        step_train(t, levels, 1.0, low=1.0, high=2.0, n_steps=2)


def test_programme_samples_all_three_actuators():
    prog = Programme(kind="chirp", actuators=2, base_pressure=20e3, duration=10.0)
    t, p = prog.sample()
    assert t.shape == (10000,) and p.shape == (10000, 3)
    assert t[1] - t[0] == pytest.approx(1 / FS, rel=EXACT)
    np.testing.assert_array_equal(p[:, [0, 2]], 20e3)
    np.testing.assert_array_equal(p[:, 1], chirp(t, 0.05, 3.0, 10.0))
    assert P_MIN <= p.min() and p.max() <= P_MAX
    t, p = Programme(kind="step_train", actuators="all", seed=2, duration=30.0).sample()
    np.testing.assert_array_equal(p[:, 0], p[:, 2])
    assert p.min() == pytest.approx(10e3) and p.max() == pytest.approx(110e3)


def test_programme_defaults_keep_the_arm_in_its_stroke():
    # Static elongation A_eff p / K with A_eff = 2.6e-4 m^2, K = 538.18 N/m (MODEL.md §4-5).
    for kind in ("chirp", "multisine", "step_train"):
        _, p = Programme(kind=kind, actuators="all", duration=30.0).sample()
        elongation = 2.6e-4 * p / 538.18
        assert 0.0 < elongation.min() and elongation.max() < 0.07, kind


def test_programme_round_trips_through_a_dict():
    prog = Programme(kind="multisine", actuators=(1, 3), seed=4, duration=20.0,
                     params={"n_tones": 8, "phases": "random"})
    again = Programme.from_dict(prog.as_dict())
    assert again == prog
    np.testing.assert_array_equal(again.sample()[1], prog.sample()[1])


@pytest.mark.parametrize("kwargs, match", [
    (dict(amplitude=-1e3), r"amplitude must be >= 0 Pa \(got -1000.0\)"),
    (dict(offset=40e3, amplitude=50e3),
     "offset - amplitude = -10000 Pa is below the regulator minimum 5000 Pa"),
    (dict(offset=460e3, amplitude=50e3),
     "offset \\+ amplitude = 510000 Pa is above the regulator maximum 500000 Pa"),
    (dict(band=(3.0, 0.05)), r"band must satisfy f0 < f1 \(got f0 = 3 Hz, f1 = 0.05 Hz\)"),
    (dict(band=(1.0, 600.0)), "band upper edge 600 Hz is not below the Nyquist frequency 500 Hz"),
    (dict(actuators=4), "actuators must be 1, 2, 3"),
    (dict(actuators="two"), "actuators must be 1, 2, 3"),
    (dict(kind="sawtooth"), "unknown programme kind 'sawtooth'"),
    (dict(params={"n_tone": 3}), "unknown parameter\\(s\\) 'n_tone' for a chirp"),
    (dict(kind="multisine", params={"phases": "random"}), "needs a seed"),
    (dict(kind="step_train", params={"levels": [2e3, 50e3]}),
     "step level 2000 Pa is below the regulator minimum"),
    (dict(base_pressure=600e3), "base_pressure 600000 Pa is above the regulator maximum"),
    (dict(duration=0.0), "duration must be > 0 s"),
    (dict(params={"method": "quadratic"}), "'linear' or 'logarithmic'"),
])
def test_programme_validation_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Programme(**kwargs)
