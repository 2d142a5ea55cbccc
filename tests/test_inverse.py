"""Tests of phaser_ros.core.inverse: grid Everett, operator, fit, online inverse, loop.

Properties checked (tolerances stated per test):

* the piecewise-constant-density Everett equals a fine quadrature of its
  density and the cell-area basis sums to it (1e-12);
* :class:`phaser_ros.core.preisach.PreisachOperator` on it follows the Preisach definition
  on the same Everett (1e-12) and has the wiping-out / congruent minor loop
  properties;
* the inverse is exact: the model driven by the inverse's commands outputs
  the targets (1e-9), also beyond the hysteresis range through the linear
  part; unreachable targets are counted, never silently clamped;
* the fit recovers a model from its own output, and fits the simulated
  piezo from its identification record (relative RMS < 1 %, lags within
  0.1 deg) without reading the simulator's parameters;
* the inverse feed-forward loop is the gain_only loop with ``kff r`` replaced.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from phaser_ros.core.inverse import (
    FitReport,
    GridEverett,
    InverseFeedforwardController,
    InversePreisach,
    PreisachModel,
    fit_preisach,
)


def _smooth_density(n: int, lo: float = -1.0, hi: float = 1.0) -> np.ndarray:
    x = lo + (np.arange(n) + 0.5) * (hi - lo) / n
    a, b = np.meshgrid(x, x, indexing="ij")
    d = np.exp(-((a + b) / 0.8) ** 2) * np.exp(-(a - b) / 0.6)
    return np.tril(d)


@pytest.fixture
def everett() -> GridEverett:
    rng = np.random.default_rng(3)
    return GridEverett(-1.0, 2.0, np.tril(rng.uniform(0.0, 1.0, (7, 7))))


def _quadrature(ev: GridEverett, a: float, b: float, n: int = 1500) -> float:
    x = np.linspace(ev.u_lo, ev.u_hi, n + 1)
    xc = 0.5 * (x[1:] + x[:-1])
    d = x[1] - x[0]
    A, B = np.meshgrid(xc, xc, indexing="ij")
    mask = (B >= b) & (A <= a) & (A >= B)
    return float((ev.density(A, B) * mask).sum() * d * d)


@pytest.mark.parametrize("a,b", [(2.0, -1.0), (1.3, -0.2), (0.7, 0.1), (0.2, 0.05),
                                 (1.9, 1.85), (1.0, -1.0), (-0.5, -0.9)])
def test_everett_equals_quadrature(everett, a, b):
    """E(alpha, beta) = integral of the density over T(alpha, beta).

    Midpoint quadrature on a 1500^2 grid: its error is about one fine cell
    (0.002) times the triangle's perimeter times the density (<= 1), so 5e-3.
    """
    assert everett.scalar(a, b) == pytest.approx(_quadrature(everett, a, b), abs=5e-3)


def test_cell_areas_basis_sums_to_everett(everett):
    """sum(density * cell_areas) == E to 1e-12, and E = 0 for alpha <= beta."""
    m = everett.density_table
    for a, b in [(2.0, -1.0), (1.3, -0.2), (0.4, 0.39), (3.0, -5.0)]:
        assert float((everett.cell_areas(a, b) * m).sum()) == pytest.approx(everett.scalar(a, b),
                                                                            abs=1e-12)
    assert everett.scalar(0.2, 0.5) == 0.0
    assert everett.value(2.0, -1.0) == pytest.approx(everett.total)
    np.testing.assert_allclose(everett.value([2.0, 0.5], [-1.0, 0.0]),
                               [everett.scalar(2.0, -1.0), everett.scalar(0.5, 0.0)])


@pytest.mark.parametrize("kwargs,match", [
    (dict(u_lo=1.0, u_hi=1.0, density=[[1.0]]), "u_lo must be < u_hi"),
    (dict(u_lo=0.0, u_hi=1.0, density=[[1.0, 0.5], [1.0, 1.0]]), "above the diagonal"),
    (dict(u_lo=0.0, u_hi=1.0, density=[[-1.0, 0.0], [1.0, 1.0]]), "must be >= 0"),
    (dict(u_lo=0.0, u_hi=1.0, density=[[np.nan]]), "finite"),
    (dict(u_lo=0.0, u_hi=1.0, density=[1.0, 2.0]), "square"),
])
def test_everett_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GridEverett(**kwargs)


def test_model_operator_follows_first_order_reversal_curves(everett):
    """The model's operator (PreisachOperator on a GridEverett) against the Preisach
    definition evaluated with the Everett's vectorised ``value``: rising from negative
    saturation to ``a`` and falling to ``b`` gives ``-E0 + 2 E(a, lo) - 2 E(a, b)``."""
    model = PreisachModel(everett)
    lo, hi = everett.u_lo, everett.u_hi
    e0 = float(everett.value(hi, lo))
    for a in np.linspace(lo + 0.1, hi - 0.1, 7):
        for b in np.linspace(lo + 0.05, a, 5):
            op = model.operator("negative_saturation")
            op.step(a)
            y = op.step(b)
            want = -e0 + 2.0 * float(everett.value(a, lo)) - 2.0 * float(everett.value(a, b))
            assert y == pytest.approx(want, abs=1e-12)


def test_operator_wiping_out_and_congruent_minor_loops(everett):
    """A larger extremum erases smaller stored ones; minor loops between equal extrema close."""
    op = PreisachModel(everett).operator("negative_saturation")
    for v in (1.5, -0.5, 1.0, 0.0):
        op.step(v)
    assert op.turning_points == (1.5, -0.5, 1.0)
    op.step(1.2)  # passes the stored max 1.0: (1.0, 0.0) wiped
    assert op.turning_points == (1.5, -0.5)
    y1 = op.step(0.2)
    op.step(0.8)
    op.step(0.2)
    assert op.output == pytest.approx(y1, abs=1e-12)


def test_inverse_is_exact_and_carries_memory(everett):
    """The model driven by the inverse's commands outputs the targets (1e-9)."""
    model = PreisachModel(everett, linear_gain=0.3, offset=0.1)
    inv = InversePreisach(model)
    t = np.linspace(0.0, 20.0, 3000)
    target = 0.1 + 1.5 * np.sin(t) * np.exp(-0.05 * t) + 0.3 * np.sin(3.1 * t)
    u = inv.simulate(target)
    op = model.operator()
    op.reset()
    op.step(0.0)
    y = model.offset + model.linear_gain * u + op.simulate(u)
    np.testing.assert_allclose(y, target, atol=1e-9)
    assert inv.out_of_range == 0
    assert inv.model_output == pytest.approx(target[-1], abs=1e-9)


def test_inverse_beyond_the_grid_uses_the_linear_part(everett):
    """Targets past saturation: u moves beyond the grid with slope 1/k, still exact."""
    model = PreisachModel(everett, linear_gain=0.5, offset=0.0)
    inv = InversePreisach(model, initial="negative_saturation", u0=-1.0)
    top = model.offset + model.linear_gain * 2.0 + everett.total
    for target in (top + 0.5, top + 1.0, top, 0.0, -everett.total - 1.0):
        u = inv.step(target)
        assert inv.model_output == pytest.approx(target, abs=1e-9)
    assert u < everett.u_lo
    assert inv.out_of_range == 0


def test_inverse_counts_unreachable_targets(everett):
    """Without a linear part a target past saturation is unreachable: grid edge, counted."""
    inv = InversePreisach(PreisachModel(everett, linear_gain=0.0))
    u = inv.step(everett.total + 1.0)
    assert u == everett.u_hi
    assert inv.out_of_range == 1
    with pytest.raises(ValueError, match="finite"):
        inv.step(math.nan)


@pytest.mark.slow
def test_fit_recovers_a_model_from_its_own_output():
    """Data from a known grid model: the fit reproduces its output (relative RMS < 1e-3)."""
    ev = GridEverett(-1.0, 1.0, _smooth_density(12))
    truth = PreisachModel(ev, linear_gain=0.4, offset=0.05)
    t = np.arange(40000) / 1000.0
    env = np.concatenate([[1.0], np.linspace(1.0, 0.2, t.size - 1)])
    u = env * np.sin(2 * np.pi * 0.5 * t) + 0.15 * np.sin(2 * np.pi * 1.7 * t) * env
    u = np.clip(u / np.max(np.abs(u)), -1.0, 1.0)
    u[:1000] = np.sin(2 * np.pi * 1.0 * t[:1000])  # conditioning: both extremes first
    y = truth.simulate(u, initial="negative_saturation")
    fit = fit_preisach(u, y, n=12, smoothing=1e-4)
    assert isinstance(fit.report, FitReport)
    assert fit.report.relative_rms < 1e-3
    u2 = 0.7 * np.sin(2 * np.pi * np.arange(4000) / 1000.0)
    np.testing.assert_allclose(fit.simulate(u2), truth.simulate(u2), atol=5e-3 * ev.total)


@pytest.mark.slow
def test_fit_piezo_from_the_identification_record():
    """Fitted on the offline stepped-sine record of the piezo (reduced plan).

    The model's loops at each identified amplitude have the plant's
    first-harmonic lag within 0.1 deg; relative RMS residual < 1 %.
    """
    from phaser_ros.core import actuator_id as identify
    from phaser_ros.core import excitation
    from phaser_ros.core.measures import loop_measures
    from phaser_ros.core.signals import sine
    from phaser_ros.core.transducer import make_transducer

    plan = excitation.custom_plan(1000.0, [0.5, 2.0, 3.5], [0.5, 1.0], (0.1, 10.0), preset="piezo")
    ident = identify.offline_identification("piezo", plan)
    model = identify.fit_model(ident, (0.5, 1.0))
    assert model.report.relative_rms < 0.01
    plant = make_transducer("piezo")
    for a in (0.5, 2.0, 3.5):
        _, u = sine(a, 1.0, 3.0, 1000.0)
        lp = loop_measures(u, plant(u), 1000.0)[-1]
        lm = loop_measures(u, model.simulate(u), 1000.0)[-1]
        assert lm.lag_deg == pytest.approx(lp.lag_deg, abs=0.1)


@pytest.mark.parametrize("u,y,kw,match", [
    (np.zeros(100), np.zeros(100), {}, "constant"),
    (np.r_[np.linspace(0, 1, 50), np.nan], np.zeros(51), {}, "finite"),
    (np.linspace(0, 1, 50), np.zeros(49), {}, "equal lengths"),
    (np.linspace(0, 1, 50), np.zeros(50), dict(n=1), "n must be"),
    (np.linspace(0, 1, 50), np.zeros(50), {}, "both extremes"),
])
def test_fit_refusals(u, y, kw, match):
    with pytest.raises(ValueError, match=match):
        fit_preisach(u, y, **kw)


def test_model_dict_round_trip(everett):
    m = PreisachModel(everett, 0.25, -0.5, FitReport(10, 0.1, 0.01, 3))
    back = PreisachModel.from_dict(m.to_dict())
    np.testing.assert_array_equal(back.everett.density_table, everett.density_table)
    assert (back.linear_gain, back.offset, back.report) == (0.25, -0.5, m.report)
    with pytest.raises(ValueError, match="n\\(n\\+1\\)/2"):
        PreisachModel.from_dict({"n": 3, "density_lower": [1.0], "u_lo": 0, "u_hi": 1})


class _ModelPlant:
    """A plant that *is* the model (for the loop test): reset/step/fs_hz."""

    def __init__(self, model: PreisachModel, fs_hz: float) -> None:
        self.model, self.fs_hz = model, fs_hz
        self.op = model.operator("demagnetized")

    def reset(self) -> None:
        self.op.reset()
        self.op.step(0.0)

    def step(self, u: float) -> float:
        return self.model.offset + self.model.linear_gain * u + self.op.step(u)


def test_inverse_feedforward_loop_tracks_its_own_model():
    """Plant == model: the inverse feed-forward alone tracks; the loop keeps the config's gains."""
    from phaser_ros.core.control import simulate_closed_loop
    from phaser_ros.core.design import ControllerConfig, make_inverse_controller

    ev = GridEverett(-2.0, 2.0, _smooth_density(16, -2.0, 2.0))
    model = PreisachModel(ev, linear_gain=0.5)
    cfg = ControllerConfig(rate_hz=1000.0, mode="gain_only", loop_gain=0.2, integral_hz=5.0,
                           feedforward_gain=0.7, command_min=-5.0, command_max=5.0)
    ctl = make_inverse_controller(cfg, model)
    assert (ctl.loop_gain, ctl.integral_hz, ctl.feedforward_gain, ctl.mode) == (0.2, 5.0, 0.0,
                                                                                 "inverse_preisach")
    assert ctl.phaser is None  # a phaser mode's config: no phaser on the feedback path
    assert ctl.command_limits == (-5.0, 5.0)
    r = 1.0 * np.sin(2 * np.pi * 1.0 * np.arange(3000) / 1000.0)
    # feed-forward only (K = 0): y[k+1] = model(Inv(r[k])) = r[k] exactly
    ff = make_inverse_controller(cfg.replace(loop_gain=0.0, integral_hz=0.0), model)
    res = simulate_closed_loop(ff, _ModelPlant(model, 1000.0), r)
    np.testing.assert_allclose(res["y"][1:], r[:-1], atol=1e-9)
    # with feedback the same loop still tracks (the correction only covers the sample delay)
    res = simulate_closed_loop(ctl, _ModelPlant(model, 1000.0), r)
    assert float(np.max(np.abs(res["y"][1001:] - r[1001:]))) < 0.02
    with pytest.raises(ValueError, match="fixed by"):
        InverseFeedforwardController(InversePreisach(model), 0.1, 1000.0, feedforward_gain=1.0)
