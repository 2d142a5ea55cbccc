"""Tests of phaser_ros.core.design: configuration, ROS parameters, margins, design procedure.

Synthetic identified responses (a constant-phase "hysteretic" plant with a
first-order roll-off) let the design's choices be checked against what they
must be; the presets are exercised once with a reduced identification.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from phaser_ros.core.control import PhaserController, simulate_closed_loop
from phaser_ros.core.design import (
    ROS_PARAMETERS,
    ControllerConfig,
    design_controller,
    loop_margins,
    make_controller,
    make_phaser,
    plant_rows,
)
from phaser_ros.core.identification import FrequencyResponse
from phaser_ros.core.phasers import HilbertPhaser, LeadPhaser, PDPhaser
from phaser_ros.core.variable_phaser import VariablePhaser

FS = 1000.0


def base_config(**kw):
    args = dict(rate_hz=FS, mode="variable", loop_gain=0.4, integral_hz=0.1,
                feedforward_gain=0.9, band_hz=(0.1, 10.0), order=4, angle_deg=3.0,
                table_amplitudes=(0.5, 1.0, 2.0), table_angles_deg=(1.5, 2.5, 3.5),
                command_min=-5.0, command_max=5.0, rolloff_hz=50.0)
    args.update(kw)
    return ControllerConfig(**args)


# ------------------------------------------------------------------- config
@pytest.mark.parametrize("kw, word", [
    (dict(rate_hz=0.0), "rate_hz"),
    (dict(mode="magic"), "mode"),
    (dict(loop_gain=-0.1), "loop_gain"),
    (dict(loop_gain=math.inf), "loop_gain"),
    (dict(band_hz=(10.0, 1.0)), "band_hz"),
    (dict(band_hz=(1.0, 600.0)), "band_hz"),
    (dict(order=0), "order"),
    (dict(angle_deg=95.0), "angle_deg"),
    (dict(table_amplitudes=(1.0, 0.5, 2.0)), "increasing"),
    (dict(table_angles_deg=(1.0, 2.0)), "equal length"),
    (dict(table_amplitudes=(1.0,), table_angles_deg=(2.0,)), "two table entries"),
    (dict(magnitude_estimator="psychic"), "magnitude_estimator"),
    (dict(magnitude_source="vibes"), "magnitude_source"),
    (dict(command_min=1.0, command_max=-1.0), "command_min"),
    (dict(rolloff_hz=500.0), "rolloff_hz"),
    (dict(rolloff_order=3), "rolloff_order"),
    (dict(hilbert_numtaps=10), "hilbert_numtaps"),
    (dict(integral_leak_hz=-1.0), "integral_leak_hz"),
])
def test_config_rejects_bad_values_naming_them(kw, word):
    with pytest.raises(ValueError, match=word):
        base_config(**kw)


def test_ros_params_have_exactly_the_documented_keys_with_their_types():
    """Every ROS_PARAMETERS key is present, typed as declared, no list empty."""
    params = base_config().to_ros_params("ctl")["ctl"]["ros__parameters"]
    assert list(params) == list(ROS_PARAMETERS)
    for name, (typ, _units, _text) in ROS_PARAMETERS.items():
        assert isinstance(params[name], typ), name
        if typ is list:
            assert params[name] and all(isinstance(v, float) for v in params[name])
    from phaser_ros.core.parameters import SPEC

    docs = (Path(__file__).resolve().parent.parent / "docs" / "parameters.md").read_text(
        encoding="utf-8")
    for name in ROS_PARAMETERS:  # documented once (the spec), and in the parameter table
        assert SPEC[name].doc, name
        assert f"| controller | `{name}` |" in docs, name


def test_yaml_round_trip_keeps_doubles_doubles(tmp_path):
    """write_yaml -> PyYAML gives to_ros_params() exactly; doubles never come back as ints."""
    cfg = base_config(loop_gain=1.0, integral_hz=2.0, rolloff_hz=0.0, command_max=5.0,
                      estimator_dead_band=1e-5, notes={"margin": 1.5})
    path = tmp_path / "c.yaml"
    cfg.write_yaml(path)
    doc = yaml.safe_load(path.read_text())
    assert doc == cfg.to_ros_params()
    for name, (typ, _, _) in ROS_PARAMETERS.items():
        if typ is float:
            assert type(doc["controller"]["ros__parameters"][name]) is float, name
    assert ControllerConfig.from_ros_params(doc) == cfg
    assert "# margin: 1.5" in path.read_text()


def test_from_ros_params_rejects_unknown_keys():
    params = base_config().to_ros_params()["controller"]["ros__parameters"]
    params["gain_kp"] = 1.0
    with pytest.raises(ValueError, match="gain_kp"):
        ControllerConfig.from_ros_params(params)


@pytest.mark.parametrize("mode, cls", [("fixed", LeadPhaser), ("variable", VariablePhaser),
                                       ("pd", PDPhaser), ("hilbert", HilbertPhaser),
                                       ("gain_only", type(None))])
def test_make_phaser_and_controller_for_every_mode(mode, cls):
    cfg = base_config(mode=mode, band_hz=(1.0, 10.0))
    assert isinstance(make_phaser(cfg), cls)
    ctl = make_controller(cfg)
    assert isinstance(ctl, PhaserController) and ctl.mode == mode
    assert math.isfinite(ctl.step(0.1, 0.0))


def test_make_controller_overrides_are_validated():
    with pytest.raises(ValueError, match="angle_deg"):
        make_controller(base_config(), mode="fixed", angle_deg=120.0)


# ------------------------------------------------------------------ margins
def test_margins_of_a_delayed_gain():
    """L = k e^{-jωT}: no gain crossover (PM = inf), GM = 1/k at f = 1/(2T) (1e-3)."""
    f = np.geomspace(0.1, 499.0, 3000)
    tau = 2e-3
    m = loop_margins(0.5 * np.exp(-2j * np.pi * f * tau), f)
    assert m["phase_margin_deg"] == math.inf
    assert m["gain_margin"] == pytest.approx(2.0, rel=1e-3)
    assert m["phase_crossover_hz"] == pytest.approx(1 / (2 * tau), rel=1e-3)


def test_margins_of_a_delayed_integrator():
    """L = a/(jω) e^{-jωT}: crossover ω = a, PM = 90 - aT (deg), to 0.05 deg."""
    f = np.geomspace(0.1, 499.0, 4000)
    w = 2 * np.pi * f
    a, tau = 2 * np.pi * 20.0, 2e-3
    m = loop_margins(a / (1j * w) * np.exp(-1j * w * tau), f)
    assert m["crossover_hz"] == pytest.approx(20.0, rel=1e-3)
    assert m["phase_margin_deg"] == pytest.approx(90 - math.degrees(a * tau), abs=0.05)
    # phase -180 where ωT = π/2: GM = ω/a there
    w180 = math.pi / 2 / tau
    assert m["gain_margin"] == pytest.approx(w180 / a, rel=1e-3)


def test_margins_reject_bad_grids():
    with pytest.raises(ValueError, match="increasing"):
        loop_margins(np.ones(3), [1.0, 1.0, 2.0])


# ---------------------------------------------------------- design procedure
def synthetic(amplitudes, lags_deg, gains, freqs, fc_hz=None, fs=FS):
    """Constant-phase plant g_j e^{-j φ_j} (hysteresis-like), optional 1st-order roll-off."""
    f = np.asarray(freqs, float)
    lp = np.ones_like(f) if fc_hz is None else 1.0 / (1.0 + 1j * f / fc_hz)
    g, p = [], []
    for lag, gain in zip(lags_deg, gains):
        h = gain * np.exp(-1j * np.radians(lag)) * lp
        g.append(np.abs(h))
        p.append(np.degrees(np.angle(h)))
    return FrequencyResponse(np.asarray(amplitudes, float), f, np.array(g), np.array(p), fs)


BAND_F = [0.1, 0.3, 1.0, 3.0, 10.0]
HF_F = list(np.geomspace(20.0, 490.0, 40))


def test_design_single_amplitude_gives_fixed_lead_at_the_lag():
    """One amplitude: fixed phaser, angle = measured lag, kff = 1/g, refined lead whose order
    meets the requested tolerance, margins met on the measured rows."""
    resp = synthetic([1.0], [20.0], [2.0], BAND_F)
    hf = synthetic([1.0, 3.0], [20.0, 20.0], [2.0, 2.0], BAND_F + HF_F, fc_hz=30.0)
    cfg = design_controller(resp, None, loop_responses=[hf], rate_hz=FS, band_hz=(0.1, 10.0),
                            operating_hz=(0.5, 2.0), nominal_amplitude=1.0,
                            command_limits=(-10.0, 10.0), angle_tolerance_deg=0.2)
    assert cfg.mode == "fixed" and cfg.notes["implementation"] == "lead"
    assert cfg.angle_deg == pytest.approx(20.0, abs=1e-9)
    assert cfg.feedforward_gain == pytest.approx(0.5)
    assert cfg.refine
    lead = LeadPhaser(cfg.angle_deg, cfg.band_hz, cfg.order, FS, refine=True)
    f = np.geomspace(0.1, 10.0, 200)
    assert np.max(np.abs(np.degrees(np.angle(lead.frequency_response(f))) - 20.0)) <= 0.2 + 0.05
    assert cfg.notes["gain_margin_db"] >= 4.0 - 1e-6
    assert cfg.notes["phase_margin_deg"] >= 35.0 - 1e-6
    assert cfg.loop_gain > 0


def test_design_amplitude_dependent_lag_gives_variable_phaser_in_output_units():
    """Lags spreading over > 1 deg -> variable; with magnitude_source='reference' the table
    abscissa is the output amplitude g_j A_j."""
    amps, lags, gains = [0.5, 1.0, 2.0], [1.5, 2.5, 3.5], [1.0, 1.1, 1.2]
    resp = synthetic(amps, lags, gains, BAND_F)
    cfg = design_controller(resp, None, rate_hz=FS, band_hz=(0.1, 10.0), operating_hz=(0.5, 2.0),
                            nominal_amplitude=1.0, command_limits=(-5.0, 5.0), mode="variable")
    assert cfg.mode == "variable" and cfg.notes["recommended_phaser"] == "variable"
    np.testing.assert_allclose(cfg.table_amplitudes, np.multiply(amps, gains))
    np.testing.assert_allclose(cfg.table_angles_deg, lags)
    assert cfg.angle_deg == pytest.approx(2.5)
    fixed = design_controller(resp, None, rate_hz=FS, band_hz=(0.1, 10.0), mode="fixed",
                              operating_hz=(0.5, 2.0), nominal_amplitude=1.0,
                              command_limits=(-5.0, 5.0))
    assert fixed.mode == "fixed" and fixed.notes["recommended_phaser"] == "variable"


@pytest.mark.parametrize("band, impl", [((0.9, 1.1), "pd"), ((0.5, 1.5), "hilbert"),
                                        ((0.1, 10.0), "lead")])
def test_design_implementation_follows_the_band(band, impl):
    """Sec. VIII-C step 3: one frequency -> PD, a small band -> FIR Hilbert, otherwise lead."""
    freqs = sorted(set(BAND_F) | {band[0], math.sqrt(band[0] * band[1]), band[1]})
    resp = synthetic([1.0], [10.0], [1.0], freqs)
    cfg = design_controller(resp, None, rate_hz=FS, band_hz=band, nominal_amplitude=1.0,
                            command_limits=(-5.0, 5.0), mode="fixed")
    assert cfg.notes["implementation"] == impl
    if impl != "lead":
        assert cfg.mode == impl


def test_design_quasistatic_range_is_the_flat_low_end():
    """The lag is read where the phase is flat from the lowest frequency up (1 deg)."""
    resp = synthetic([1.0], [38.0], [0.75], [0.01, 0.02, 0.05, 0.1, 0.3], fc_hz=2.0)
    cfg = design_controller(resp, None, rate_hz=200.0, band_hz=(0.005, 0.5),
                            nominal_amplitude=1.0, command_limits=(-10.0, 10.0))
    q1, q2 = cfg.notes["quasistatic_hz"]
    assert (q1, q2) == (0.01, 0.02)  # 0.05 Hz is 1.1 deg further down than 0.01 Hz
    expected = 38.0 + np.mean([math.degrees(math.atan(f / 2.0)) for f in (0.01, 0.02)])
    assert cfg.notes["lag_at_nominal_deg"] == pytest.approx(expected, abs=1e-9)


def test_designed_loop_is_stable_on_the_linear_plant():
    """The designed controller around the plant it was designed for (linear, lag = the
    identified one, first-order roll-off, one sample of delay) settles a step."""
    from scipy import signal

    lag, g, fc = 10.0, 1.5, 30.0
    resp = synthetic([1.0], [lag], [g], BAND_F)
    hf = synthetic([1.0], [lag], [g], BAND_F + HF_F, fc_hz=fc)
    cfg = design_controller(resp, None, loop_responses=[hf], rate_hz=FS, band_hz=(0.1, 10.0),
                            operating_hz=(0.5, 2.0), nominal_amplitude=1.0,
                            command_limits=(-50.0, 50.0))

    class Plant:  # lag-free here: stability is about the dynamics and the delay
        fs_hz = FS

        def __init__(self):
            b, a = signal.bilinear([g * 2 * np.pi * fc], [1, 2 * np.pi * fc], FS)
            self.b, self.a = b, a
            self.reset()

        def reset(self):
            self.x1 = self.y1 = 0.0

        def step(self, u):
            y = self.b[0] * u + self.b[1] * self.x1 - self.a[1] * self.y1
            self.x1, self.y1 = u, y
            return y

    out = simulate_closed_loop(make_controller(cfg, mode="fixed"), Plant(), np.ones(20000))
    assert np.all(np.isfinite(out["y"]))
    tail = out["y"][-2000:]
    assert np.ptp(tail) < 1e-3  # settled, no oscillation


def test_plant_rows_put_the_design_amplitude_first():
    resp = synthetic([1.0], [5.0], [1.0], BAND_F)
    hf = synthetic([3.0, 1.0], [5.0, 5.0], [2.0, 1.0], BAND_F + HF_F, fc_hz=30.0)
    rows = plant_rows(resp, [hf], 1.0, np.geomspace(0.05, 400.0, 50))
    assert len(rows) == 2
    assert abs(rows[0][0]) == pytest.approx(1.0, rel=1e-6)
    assert abs(rows[1][0]) == pytest.approx(1.0, rel=1e-6)  # completed below by the base
    assert abs(rows[1][-1]) > abs(rows[0][-1])


def test_design_rejects_missing_limits():
    resp = synthetic([1.0], [5.0], [1.0], BAND_F)
    with pytest.raises(ValueError, match="command_limits"):
        design_controller(resp, None, rate_hz=FS, band_hz=(0.1, 10.0), nominal_amplitude=1.0)
    with pytest.raises(ValueError, match="band_hz"):
        design_controller(resp, None, rate_hz=FS, command_limits=(-1, 1))


def test_feedforward_phaser_modes_get_the_loop_and_margins_of_gain_only():
    """The phaser on the feed-forward only is outside the loop: the procedure gives
    feedforward_fixed / _variable exactly gain_only's structure, gain and margins and keeps
    the mode names (and the phaser's angle: the lag at the nominal amplitude)."""
    amps, lags, gains = [0.5, 1.0, 2.0], [15.0, 20.0, 25.0], [1.8, 2.0, 2.2]
    resp = synthetic(amps, lags, gains, BAND_F)
    hf = synthetic(amps, lags, gains, BAND_F + HF_F, fc_hz=30.0)
    out = design_controller(resp, None, loop_responses=[hf], rate_hz=FS, band_hz=(0.1, 10.0),
                            operating_hz=(0.5, 2.0), nominal_amplitude=1.0,
                            command_limits=(-10.0, 10.0), all_modes=True)
    assert {"feedforward_fixed", "feedforward_variable"} <= set(out)
    base = out["gain_only"]
    for mode in ("feedforward_fixed", "feedforward_variable"):
        cfg = out[mode]
        assert cfg.mode == mode
        assert cfg.loop_gain == base.loop_gain and cfg.integral_hz == base.integral_hz
        for key in ("structure", "gain_margin_db", "phase_margin_deg", "sensitivity_peak"):
            assert cfg.notes[key] == base.notes[key], key
        assert cfg.angle_deg == pytest.approx(20.0)
