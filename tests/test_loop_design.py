"""Tests of the loop design procedure's pieces (phaser_ros.core.loop_design) and its filters.

Each piece on a case whose answer is known in closed form: the notch and lag
filters' gains, the delay's phase, margins of delayed integrators, the
largest gain for a given phase margin, resonance and dynamics fits, the
objective's M on a plant that only delays, and the search's choice.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from phaser_ros.core import loop_design as ld
from phaser_ros.core.control import Lag, Notch, PhaserController, simulate_closed_loop
from phaser_ros.core.design import (ControllerConfig, load_model, loop_margins, make_controller)
from phaser_ros.core.identification import FrequencyResponse

FS = 1000.0


# ---------------------------------------------------------------- filters
def test_notch_has_unit_dc_and_hf_gain_and_depth_zeta_ratio():
    n = Notch(200.0, FS, 0.05, 1.0)
    h = n.frequency_response(np.array([0.0, 200.0, 499.999]))
    assert abs(h[0]) == pytest.approx(1.0, abs=1e-12)
    assert abs(h[1]) == pytest.approx(0.05, rel=1e-6)  # pre-warped centre: exact depth
    assert abs(h[2]) == pytest.approx(1.0, abs=1e-3)


def test_lag_has_unit_dc_gain_and_hf_gain_one_over_beta_and_a_steady_reset():
    lag = Lag(5.0, FS, 20.0)
    h = lag.frequency_response(np.array([0.0, 499.999]))
    assert abs(h[0]) == pytest.approx(1.0, abs=1e-12)
    assert abs(h[1]) == pytest.approx(1.0 / 20.0, rel=1e-3)
    lag.reset(0.7)
    assert lag.step(0.7) == pytest.approx(0.7, abs=1e-12)  # steady state for a constant


@pytest.mark.parametrize("kw, word", [
    (dict(integral_hz=10.0, integral_leak_hz=10.0), "integral_leak_hz"),
    (dict(integral_hz=10.0, integral_leak_hz=200.0), "integral_leak_hz"),
    (dict(notch_hz=600.0), "notch_hz"),
    (dict(notch_hz=200.0, notch_zero_damping=1.0, notch_pole_damping=0.5), "notch_pole_damping"),
    (dict(lag_hz=5.0, lag_ratio=1.0), "lag_ratio"),
    (dict(lag_hz=-1.0), "lag_hz"),
    (dict(mode="inverse_magic"), "mode"),
])
def test_config_refuses_bad_loop_parameters_naming_them(kw, word):
    args = dict(rate_hz=FS, mode="gain_only")
    args.update(kw)
    with pytest.raises(ValueError, match=word):
        ControllerConfig(**args)


def test_config_reads_a_whole_params_file_and_refuses_a_file_without_a_controller():
    """The controller section of a multi-node file (node-only keys skipped) is read."""
    doc = {"actuator": {"ros__parameters": {"preset": "piezo"}},
           "/**": {"ros__parameters": {"use_sim_time": False}},
           "controller": {"ros__parameters": {"rate_hz": FS, "mode": "gain_only",
                                              "safe_command": 0.0, "setpoint_max": 6.0,
                                              "displacement_timeout_s": 0.05}}}
    cfg = ControllerConfig.from_ros_params(doc)
    assert cfg.mode == "gain_only" and cfg.rate_hz == FS
    with pytest.raises(ValueError, match="no 'controller' section"):
        ControllerConfig.from_ros_params({"a": {"ros__parameters": {}},
                                          "b": {"ros__parameters": {}}})
    with pytest.raises(ValueError, match="unknown controller parameter"):
        ControllerConfig.from_ros_params({"rate_hz": FS, "safe_command": 0.0})  # flat: strict


def test_inverse_mode_needs_a_model_file_and_reads_identify_json(tmp_path):
    from phaser_ros.core.inverse import GridEverett, InverseFeedforwardController, PreisachModel

    cfg = ControllerConfig(rate_hz=FS, mode="inverse_preisach", loop_gain=0.5, integral_hz=5.0)
    with pytest.raises(ValueError, match="model_file"):
        make_controller(cfg)
    model = PreisachModel(GridEverett(-2.0, 2.0, np.tril(np.full((6, 6), 0.05))), 1.0)
    path = tmp_path / "c.identification.json"
    path.write_text(json.dumps({"preisach_model": model.to_dict()}))
    ctl = make_controller(cfg.replace(model_file=str(path)))
    assert isinstance(ctl, InverseFeedforwardController)
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(ValueError, match="no Preisach model"):
        load_model(bad)


@pytest.mark.parametrize("mode", ["inverse_preisach", "inverse_preisach_fixed",
                                  "inverse_preisach_variable"])
def test_inverse_controller_reset_is_bumpless_at_any_command(mode):
    """reset(y, u) then step(y, y) gives u again (1e-9), with the phaser on the feedback path."""
    from phaser_ros.core.inverse import GridEverett, PreisachModel

    model = PreisachModel(GridEverett(-2.0, 2.0, np.tril(np.full((6, 6), 0.05))), 1.0)
    cfg = ControllerConfig(rate_hz=FS, mode=mode, loop_gain=0.5, integral_hz=5.0,
                           band_hz=(0.1, 10.0), angle_deg=3.0,
                           table_amplitudes=(0.5, 2.0), table_angles_deg=(2.0, 4.0),
                           notch_hz=200.0, lag_hz=5.0, lag_ratio=10.0,
                           command_min=-5.0, command_max=5.0)
    ctl = make_controller(cfg, model=model)
    ctl.reset(0.8, 1.3)
    assert ctl.step(0.8, 0.8) == pytest.approx(1.3, abs=1e-9)


# ------------------------------------------------------------- frequency domain
def test_loop_delay_is_one_period_plus_the_extra():
    f = np.array([10.0, 100.0])
    d = ld.loop_delay(f, FS, 0.0012)
    np.testing.assert_allclose(np.angle(d), -2 * np.pi * f * 0.0022, atol=1e-12)


def _resp(amps, freqs, h_of_f):
    f = np.asarray(freqs, float)
    g = np.array([np.abs(h_of_f(f)) for _ in amps])
    p = np.array([np.degrees(np.angle(h_of_f(f))) for _ in amps])
    return FrequencyResponse(np.asarray(amps, float), f, g, p, FS)


def test_margin_rows_complete_an_inband_row_with_the_wide_one_continuously():
    def res(f):
        s = 2j * np.pi * f
        wn = 2 * np.pi * 200.0
        return 1.5 * wn * wn / (s * s + 2 * 0.05 * wn * s + wn * wn)

    inband = _resp([1.0, 2.0], [0.1, 1.0, 10.0], lambda f: 1.2 * np.ones_like(f) + 0j)
    wide = _resp([1.0], list(np.geomspace(0.1, 490.0, 60)), res)
    grid = np.geomspace(0.03, 499.0, 300)
    rows, amps = ld.margin_rows([inband, wide], grid)
    assert amps == [1.0, 2.0, 1.0] and len(rows) == 3
    r = rows[0]
    assert abs(r[0]) == pytest.approx(1.2, rel=1e-9)  # held below the first frequency
    j = np.argmin(np.abs(grid - 200.0))
    # above 10 Hz it follows the resonant row scaled by 1.2/1.5
    assert abs(r[j]) == pytest.approx(abs(rows[2][j]) * 1.2 / abs(res(np.array([10.0]))[0]),
                                      rel=1e-3)


def test_margin_check_agrees_with_loop_margins_and_scales_gm_with_k():
    f = np.geomspace(0.1, 499.0, 3000)
    w = 2 * np.pi * f
    L1 = 2 * np.pi * 10.0 / (1j * w) * np.exp(-1j * w * 2e-3) / (1 + 1j * f / 150.0)
    chk = ld.MarginCheck([L1], f, ld.Requirements())
    for k in (0.5, 1.0, 2.0):
        ref = loop_margins(k * L1, f)
        got = chk.margins(k)
        assert got["gain_margin"] == pytest.approx(ref["gain_margin"], rel=1e-9)
        assert got["phase_margin_deg"] == pytest.approx(ref["phase_margin_deg"], abs=1e-9)
        assert got["sensitivity_peak"] == pytest.approx(ref["sensitivity_peak"], rel=1e-9)


def test_largest_gain_of_a_delayed_integrator_meets_pm_45_exactly():
    """L = K a/(jω) e^{-jωT}: PM = 90 - ωc T = 45 deg at ωc = π/(4T), i.e. K a = π/(4T)."""
    f = np.geomspace(0.1, 499.0, 6000)
    w = 2 * np.pi * f
    a, tau = 2 * np.pi * 10.0, 2e-3
    L1 = a / (1j * w) * np.exp(-1j * w * tau)
    req = ld.Requirements(gain_margin_db=0.0, phase_margin_deg=45.0, sensitivity_peak_max=100.0)
    k, limit = ld.largest_gain(ld.MarginCheck([L1], f, req), 1e3)
    assert limit == "stability margins"
    assert k * a == pytest.approx(math.pi / (4 * tau), rel=1e-3)
    k2, limit2 = ld.largest_gain(ld.MarginCheck([L1], f, req), 0.1 * k)
    assert (k2, limit2) == (pytest.approx(0.1 * k), "command authority")


def test_resonance_and_dynamics_fit_recover_the_plant():
    grid = np.geomspace(0.1, 499.0, 800)
    s = 2j * np.pi * grid
    wn = 2 * np.pi * 180.0
    row = 1.3 * wn * wn / (s * s + 2 * 0.04 * wn * s + wn * wn)
    f_r, z = ld.resonance([row], grid)
    assert f_r == pytest.approx(180.0 * math.sqrt(1 - 2 * 0.04 ** 2), rel=2e-3)
    assert z == pytest.approx(0.04, rel=0.02)
    assert ld.fit_dynamics(row, grid, 499.0)[0] == "resonance"
    lp = 0.7 / (1 + s / (2 * np.pi * 2.0))
    kind, (b, a) = ld.fit_dynamics(lp, grid, 499.0)
    assert kind == "lowpass" and a[1] == pytest.approx(2 * np.pi * 2.0, rel=0.05)
    assert ld.fit_dynamics(np.full(grid.size, 1.1 + 0j), grid, 499.0)[0] == "none"
    assert ld.resonance([lp], grid) is None


def test_drifted_rows_move_the_resonance_and_keep_the_quasistatic_range():
    grid = np.geomspace(0.1, 499.0, 2000)
    s = 2j * np.pi * grid
    wn = 2 * np.pi * 200.0
    row = 1.2 * wn * wn / (s * s + 2 * 0.05 * wn * s + wn * wn)
    lo, hi = ld.drifted_rows([row], grid, 60.0)
    for r, k in ((lo, 0.9), (hi, 1.1)):
        assert ld.resonance([r], grid)[0] == pytest.approx(ld.resonance([row], grid)[0] * k,
                                                           rel=5e-3)
        np.testing.assert_array_equal(r[grid < 60.0], row[grid < 60.0])


def test_shapes_cover_none_and_the_notch_at_the_resonance():
    shapes = ld.shapes_for(2.0, 10.0, FS, (200.0, 0.05))
    assert any(s.notch is None and s.lag is None and s.rolloff_hz == 0 for s in shapes)
    notches = sorted({s.notch for s in shapes if s.notch})
    assert len(notches) == 2
    assert notches[0] == (200.0, 0.05, 1.0)
    assert notches[1][0] == 200.0 and notches[1][1] == pytest.approx(0.15)
    assert all(s.integral_hz > 0 for s in shapes)  # a true integrator in every structure


# -------------------------------------------------------------- time domain
class Delay:
    """step(u[k]) returns u[k-1]: with the loop's own sample, the output lags 2 samples."""

    fs_hz = FS

    def reset(self):
        self.u = 0.0

    def step(self, u):
        y, self.u = self.u, u
        return y


def test_objective_m_of_a_pure_delay_is_the_sine_check_value():
    """Feed-forward only (K=0) around y[k+1] = u[k]: output lags 2 samples -> M = (4/π) A sin φ."""
    ctl = lambda: PhaserController(None, 0.0, FS, feedforward_gain=1.0, mode="gain_only")  # noqa
    cells = [dict(reference_amplitude=1.0, frequency_hz=2.0, periods=3)]
    out = ld.closed_loop_objective(ctl, Delay(), cells, 0.0, FS,
                                   dict(cells[0], periods=6))
    phi = 2 * np.pi * 2.0 * 2 / FS
    assert out["M"] == pytest.approx(4 / np.pi * math.sin(phi), rel=0.05)
    assert out["max_error"] == pytest.approx(2 * math.sin(phi / 2), rel=0.05)
    assert out["chatter_ratio"] < 1e-6
    assert out["objective"] == pytest.approx(out["M"] + 0.5 * out["max_error"])


def test_search_takes_the_lowest_objective_and_refuses_chatter():
    shapes = [ld.Shape(10.0), ld.Shape(20.0), ld.Shape(40.0)]
    ranked = {"m": [ld.LoopChoice(s, 1.0, "x", {}, 1.0 - i) for i, s in enumerate(shapes)]}
    figures = {10.0: (0.3, 0.0), 20.0: (0.1, 0.5), 40.0: (0.2, 0.0)}  # (objective, chatter)

    def evaluate(shape):
        o, c = figures[shape.integral_hz]
        return dict(M=o, max_error=0.0, chatter_ratio=c, objective=o)

    best = ld.search_loops({"m": lambda ch: ch.shape}, ranked, evaluate, ld.Requirements(),
                           n_simulated=3)
    assert best["m"].shape.integral_hz == 40.0  # 20 Hz is better but chatters

    with pytest.raises(ValueError, match="chatters"):
        ld.search_loops({"m": lambda ch: ch.shape}, {"m": ranked["m"][1:2]}, evaluate,
                        ld.Requirements(), n_simulated=1)


def test_designed_notch_lag_pi_loop_settles_a_step_on_a_resonant_plant():
    """feedback_shape is what the controller runs: the largest K it allows settles a step."""
    from scipy import signal

    grid = np.geomspace(0.05, 499.0, 500)
    wn = 2 * np.pi * 200.0
    s = 2j * np.pi * grid
    row = wn * wn / (s * s + 2 * 0.05 * wn * s + wn * wn)
    shape = ld.Shape(60.0, 0.0, (200.0, 0.15, 1.0), (8.0, 10.0))
    c = ld.feedback_shape(shape, FS, grid)
    chk = ld.MarginCheck([c * row * ld.loop_delay(grid, FS)], grid, ld.Requirements())
    k, _ = ld.largest_gain(chk, 1e3)
    m = chk.margins(k)
    assert m["sensitivity_peak"] <= 2.0 + 1e-9 and m["phase_margin_deg"] >= 45.0 - 1e-9
    cfg = ControllerConfig(rate_hz=FS, mode="gain_only", loop_gain=k, integral_hz=60.0,
                           notch_hz=200.0, notch_zero_damping=0.15, notch_pole_damping=1.0,
                           lag_hz=8.0, lag_ratio=10.0, command_min=-50.0, command_max=50.0)
    ctl = make_controller(cfg)
    np.testing.assert_allclose(ctl.frequency_response(grid), k * c, rtol=1e-9)
    b, a = signal.bilinear([wn * wn], [1, 2 * 0.05 * wn, wn * wn], FS)

    class Plant:
        fs_hz = FS

        def reset(self):
            self.zi = np.zeros(2)

        def step(self, u):
            y, self.zi = signal.lfilter(b, a, [u], zi=self.zi)
            return float(y[0])

    out = simulate_closed_loop(ctl, Plant(), np.ones(6000))
    assert np.all(np.isfinite(out["y"]))
    assert np.max(np.abs(out["y"][-1000:] - 1.0)) < 1e-3  # settled, no static error
