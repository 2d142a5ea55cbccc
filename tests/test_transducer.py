"""Tests of phaser_ros.core.transducer: the Fig. 6 plant and its presets.

Checked: the discretisation (Tustin, pre-warped: exact at the pre-warp
frequency), streaming == vectorised simulation (1e-12), the static stages
(saturations, dead band), rest state after reset, seeded noise, input
validation, and the preset descriptions (the lag calibrations themselves are
in test_identification.py).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from phaser_ros.core.preisach import GaussianEverett, PreisachOperator, UniformEverett
from phaser_ros.core.transducer import PRESETS, PresetInfo, Transducer, discretize, make_transducer


def _freq(b, a, f_hz, fs_hz):
    _, h = signal.freqz(b, a, worN=[f_hz], fs=fs_hz)
    return h[0]


@pytest.mark.parametrize("f0", [2.0, 50.0, 200.0])
def test_discretize_prewarp_exact_at_prewarp_frequency(f0):
    """Pre-warped Tustin: discrete response == analog response at prewarp_hz (1e-9)."""
    fs = 1000.0
    wn = 2 * math.pi * f0
    sys = ([wn * wn], [1.0, 2 * 0.05 * wn, wn * wn])
    b, a = discretize(sys, fs, prewarp_hz=f0)
    _, h_analog = signal.freqs(*sys, worN=[wn])
    assert abs(_freq(b, a, f0, fs) - h_analog[0]) < 1e-9 * abs(h_analog[0])
    assert a[0] == 1.0 and b.size == a.size == 3
    # zpk input gives the same filter
    z, p, k = signal.tf2zpk(*sys)
    b2, a2 = discretize((z, p, k), fs, prewarp_hz=f0)
    assert_allclose(b2, b, rtol=1e-9, atol=1e-15)
    assert_allclose(a2, a, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("system, word", [
    (([1.0], [1.0, -1.0]), "stable"),
    (([1.0, 0.0, 0.0], [1.0, 1.0]), "proper"),
    (([float("nan")], [1.0, 1.0]), "finite"),
    (([1.0],), "analog"),
])
def test_discretize_rejects_bad_systems(system, word):
    with pytest.raises(ValueError, match=word):
        discretize(system, 100.0)


def test_discretize_rejects_prewarp_above_nyquist():
    with pytest.raises(ValueError, match="prewarp_hz"):
        discretize(([1.0], [1.0, 1.0]), 100.0, prewarp_hz=60.0)


def _full_plant(seed=3, dynamics_at="output"):
    ev = GaussianEverett(weight=0.5, centre=0.1, spread=(0.2, 0.4), coercivity=0.1,
                         coercivity_scale=0.2)
    wc = 2 * math.pi * 5.0
    return Transducer(PreisachOperator(ev), linear_gain=0.7,
                      linear_filter=([wc], [1.0, wc]), dynamics=([wc * 4], [1.0, wc * 4]),
                      dynamics_at=dynamics_at, fs_hz=200.0, input_saturation=(-1.2, 1.5),
                      output_saturation=(-0.8, 0.9), dead_band=0.05, noise_std=0.01,
                      seed=seed, offset=0.3)


@pytest.mark.parametrize("dynamics_at", ["output", "input"])
def test_simulate_equals_step(dynamics_at):
    """Vectorised simulate() == sample-by-sample step(), every stage on, to 1e-12."""
    rng = np.random.default_rng(0)
    u = 1.6 * np.sin(np.cumsum(rng.normal(0.0, 0.2, 800)))
    a = _full_plant(dynamics_at=dynamics_at)
    b = _full_plant(dynamics_at=dynamics_at)
    y_sim = np.concatenate([a.simulate(u[:300]), a.simulate(u[300:])])
    y_step = np.array([b.step(v) for v in u])
    assert_allclose(y_sim, y_step, rtol=0, atol=1e-12)


def test_static_stages_saturation_and_dead_band():
    """No hysteresis, unit gain: y = clip_out(dead_band(clip_in(u))) + offset."""
    plant = Transducer(None, linear_gain=1.0, fs_hz=100.0, input_saturation=(-2.0, 1.0),
                       output_saturation=(-1.5, 0.8), dead_band=0.25, offset=0.1)
    u = np.array([-3.0, -1.9, -0.25, -0.1, 0.0, 0.2, 0.25, 0.5, 0.95, 3.0])
    expected = np.clip(np.clip(u, -2.0, 1.0), -np.inf, np.inf)
    expected = np.where(expected > 0.25, expected - 0.25,
                        np.where(expected < -0.25, expected + 0.25, 0.0))
    expected = np.clip(expected, -1.5, 0.8) + 0.1
    assert_allclose(plant.simulate(u), expected, rtol=0, atol=1e-15)
    assert_allclose([plant.step(v) for v in u], expected, rtol=0, atol=1e-15)


def test_reset_rests_at_u0():
    """After reset(u0) the plant is at rest: stepping u0 returns the reset output."""
    plant = _full_plant()
    plant.noise_std = 0.0
    y0 = plant.reset(0.4)
    for _ in range(5):
        assert plant.step(0.4) == pytest.approx(y0, abs=1e-12)


def test_noise_is_seeded_and_restarts_on_reset():
    u = np.zeros(200)
    a = _full_plant(seed=42)
    b = _full_plant(seed=42)
    ya = a.simulate(u)
    assert_allclose(ya, b.simulate(u), rtol=0, atol=0)
    a.reset()
    assert_allclose(a.simulate(u), ya, rtol=0, atol=0)
    c = _full_plant(seed=43)
    assert np.max(np.abs(c.simulate(u) - ya)) > 1e-4
    assert 0.005 < np.std(ya) < 0.02


def test_call_is_a_fresh_run():
    plant = _full_plant()
    u = np.sin(np.linspace(0, 20, 400))
    assert_allclose(plant(u), plant(u), rtol=0, atol=0)


def test_everett_is_wrapped_in_an_operator():
    plant = Transducer(UniformEverett(-1.0, 1.0, 1.0), fs_hz=10.0)
    assert isinstance(plant.hysteresis, PreisachOperator)
    assert plant.step(1.0) == 1.0


@pytest.mark.parametrize("kwargs, word", [
    (dict(fs_hz=0.0), "fs_hz"),
    (dict(input_saturation=(1.0, -1.0)), "input_saturation"),
    (dict(output_saturation=(0.0, float("inf"))), "output_saturation"),
    (dict(dead_band=-0.1), "dead_band"),
    (dict(noise_std=-1.0), "noise_std"),
    (dict(linear_filter=([1.0], [1.0, 1.0])), "linear_gain"),
    (dict(dynamics=([1.0], [1.0, -2.0])), "stable"),
    (dict(dynamics_at="middle"), "dynamics_at"),
    (dict(offset=float("nan")), "offset"),
])
def test_transducer_rejects_bad_parameters(kwargs, word):
    with pytest.raises(ValueError, match=word):
        Transducer(UniformEverett(), **kwargs)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_command_raises_naming_value(bad):
    plant = _full_plant()
    with pytest.raises(ValueError, match=repr(bad)):
        plant.step(bad)
    with pytest.raises(ValueError, match="index 1"):
        plant.simulate([0.0, bad])


def test_preset_descriptions():
    """PRESETS carry the contract's fields, with consistent ranges."""
    assert set(PRESETS) == {"sma", "piezo"}
    for name, info in PRESETS.items():
        assert isinstance(info, PresetInfo) and info.name == name
        assert list(info.amplitudes) == sorted(info.amplitudes)
        assert info.amplitudes[0] <= info.nominal_amplitude <= info.amplitudes[-1]
        assert info.nominal_amplitude <= info.nominal_command_limit <= info.command_limit
        assert max(info.amplitudes) <= info.nominal_command_limit
        f1, f2 = info.band_hz
        assert 0.0 < f1 < f2 < 0.5 * info.fs_hz
        assert all(f1 <= f <= f2 for f in info.test_frequencies_hz)
        assert len(info.lag_deg) == len(info.amplitudes)
        plant = make_transducer(name)
        assert plant.fs_hz == info.fs_hz
        assert plant.input_saturation == (-info.command_limit, info.command_limit)
    piezo = PRESETS["piezo"]
    assert piezo.amplitudes[-1] / piezo.amplitudes[0] == pytest.approx(7.0)
    assert piezo.amplitudes[0] <= 1.0 <= piezo.amplitudes[-1]  # test point A=1.0 @ 1 Hz
    assert piezo.amplitudes[0] <= 3.0 <= piezo.amplitudes[-1]  # test point A=3.0 @ 0.5 Hz
    assert piezo.resonance_hz is not None and piezo.resonance_hz > 10 * piezo.band_hz[1]
    sma = PRESETS["sma"]
    assert sma.test_frequencies_hz == (0.01, 0.1)
    assert sma.command_limit >= 5 * sma.nominal_amplitude  # driver headroom


def test_make_transducer_overrides_and_errors():
    plant = make_transducer("piezo", fs_hz=2000.0, noise_std=0.01, seed=1)
    assert plant.fs_hz == 2000.0 and plant.noise_std == 0.01
    with pytest.raises(ValueError, match="bimorph"):
        make_transducer("bimorph")


def test_piezo_resonance_and_damping():
    """Piezo dynamics: resonance at resonance_hz with damping_ratio zeta (peak 1/(2 zeta sqrt(1-zeta^2)))."""
    info = PRESETS["piezo"]
    plant = make_transducer("piezo")
    dyn = plant._dyn
    f = np.linspace(150.0, 250.0, 2001)
    _, h = signal.freqz(dyn.b_np, dyn.a_np, worN=f, fs=info.fs_hz)
    zeta = info.damping_ratio
    assert f[np.argmax(np.abs(h))] == pytest.approx(info.resonance_hz * math.sqrt(1 - 2 * zeta**2),
                                                    abs=0.5)
    assert np.max(np.abs(h)) == pytest.approx(1 / (2 * zeta * math.sqrt(1 - zeta**2)), rel=0.02)
    assert abs(_freq(dyn.b_np, dyn.a_np, 1e-3, info.fs_hz)) == pytest.approx(1.0, abs=1e-9)


def _nominal_run(name):
    info = PRESETS[name]
    f = info.test_frequencies_hz[0]
    fs = info.fs_hz
    n = int(round(2 * fs / f))
    t = np.arange(n) / fs
    u = info.nominal_amplitude * np.sin(2 * math.pi * f * t)
    return info, u[n // 2:], make_transducer(name)(u)[n // 2:]


def test_sma_saturation_and_dead_band_active_and_loops_asymmetric():
    """At the nominal amplitude the output clips, the dead band matters, loops are asymmetric."""
    info, u, y = _nominal_run("sma")
    lo, hi = info.output_limits
    assert np.mean(y >= hi - 1e-12) > 0.05 and np.mean(y <= lo + 1e-12) > 0.05
    params = dict(info.params)
    # without the dead band the response changes noticeably
    no_db = Transducer(PreisachOperator(GaussianEverett(**params["everett"])),
                       linear_gain=params["linear_gain"],
                       dynamics=([2 * math.pi * info.cutoff_hz], [1.0, 2 * math.pi * info.cutoff_hz]),
                       dynamics_at="input", fs_hz=info.fs_hz, prewarp_hz=info.cutoff_hz,
                       input_saturation=params["input_saturation"],
                       output_saturation=params["output_saturation"], dead_band=0.0)
    n = 2 * u.size
    t = np.arange(n) / info.fs_hz
    y_nodb = no_db(info.nominal_amplitude * np.sin(2 * math.pi * 0.01 * t))[n // 2:]
    assert np.max(np.abs(y_nodb - y)) > 0.05
    # asymmetric: y(t + T/2) != -y(t) about the mid-range
    half = u.size // 2
    mid = 0.5 * (y.max() + y.min())
    assert np.max(np.abs((y[:half] - mid) + (y[half:2 * half] - mid))) > 0.1


def test_piezo_is_mostly_linear():
    """Piezo: the hysteretic part is a small fraction of the output at the largest amplitude."""
    info = PRESETS["piezo"]
    plant = make_transducer("piezo")
    fs = info.fs_hz
    t = np.arange(int(2 * fs)) / fs
    u = info.amplitudes[-1] * np.sin(2 * math.pi * 1.0 * t)
    y = plant(u)
    linear = info.params["linear_gain"] * u
    frac = np.ptp(y[1000:] - linear[1000:]) / np.ptp(y[1000:])
    assert 0.05 < frac < 0.35
