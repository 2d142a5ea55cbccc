"""Tests of phaser_ros.core.preisach: Everett functions and the Preisach operator.

Properties checked (tolerances stated per test):

* the closed-form Gaussian Everett function equals a numerical quadrature of
  its density (1e-9);
* the turning-point stack reproduces the explicit relay grid, on the grid's
  own discretisation (TabulatedEverett of the grid's relays), to 1e-9 for
  random inputs, inputs on relay thresholds and grid lines, and every
  initial state;
* the grid converges to the continuous operator as n grows;
* wiping-out, closed congruent minor loops, rate independence, saturation,
  reset states, NaN/inf rejection.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import integrate

from phaser_ros.core.preisach import (
    INITIAL_STATES,
    Everett,
    GaussianEverett,
    PreisachOperator,
    RelayGridPreisach,
    SumEverett,
    TabulatedEverett,
    UniformEverett,
    demagnetizing_sequence,
)

EVERETTS = {
    "symmetric": dict(weight=1.0, centre=0.0, spread=0.3, coercivity=0.0,
                      coercivity_scale=0.2, u_min=-1.0, u_max=1.0),
    "asymmetric": dict(weight=1.3, centre=0.1, spread=(0.2, 0.45), coercivity=0.15,
                       coercivity_scale=0.12, u_min=-1.0, u_max=1.2),
    "wide_coercive": dict(weight=0.7, centre=-0.2, spread=(0.5, 0.1), coercivity=0.4,
                          coercivity_scale=0.02, u_min=-1.5, u_max=1.0),
    "rayleigh": dict(weight=2.2, centre=0.0, spread=3.0, coercivity=0.0,
                     coercivity_scale=2.0, u_min=-5.0, u_max=5.0),
}


def _quad_everett(ev: GaussianEverett, alpha: float, beta: float) -> float:
    """Integral of the density over T(alpha, beta) in (bias, half-width) coordinates.

    d(alpha) d(beta) = 2 dc dh; the inner bias integral is split at the
    centre, where the split-normal density has a kink.
    """
    a = min(max(alpha, ev.u_min), ev.u_max)
    b = min(max(beta, ev.u_min), ev.u_max)
    h_top = 0.5 * (a - b)
    if h_top <= ev.coercivity:
        return 0.0
    m = ev.centre

    def inner(h):
        lo, hi = b + h, a - h
        total = 0.0
        for l, u in ((lo, min(hi, m)), (max(lo, m), hi)):
            if u > l:
                total += integrate.quad(lambda c: 2.0 * ev.density(c + h, c - h), l, u,
                                        epsabs=1e-14, epsrel=1e-13)[0]
        return total

    return integrate.quad(inner, ev.coercivity, h_top, epsabs=1e-13, epsrel=1e-12,
                          limit=200)[0]


@pytest.mark.parametrize("name", sorted(EVERETTS))
def test_gaussian_everett_equals_quadrature_of_density(name):
    """Closed form E(alpha, beta) == dblquad of mu over the triangle, to 1e-9."""
    ev = GaussianEverett(**EVERETTS[name])
    rng = np.random.default_rng(7)
    span = ev.u_max - ev.u_min
    pts = rng.uniform(ev.u_min - 0.1 * span, ev.u_max + 0.1 * span, size=(6, 2))
    for a, b in pts:
        a, b = max(a, b), min(a, b)
        assert abs(ev.value(a, b) - _quad_everett(ev, a, b)) < 1e-9
    # the whole limiting triangle too
    assert abs(ev.value(ev.u_max, ev.u_min) - _quad_everett(ev, ev.u_max, ev.u_min)) < 1e-9


def test_everett_protocol_vectorised_and_edge_values():
    """value() broadcasts like the scalar path; E = 0 on/below the diagonal; clipped outside."""
    ev = GaussianEverett(**EVERETTS["asymmetric"])
    assert isinstance(ev, Everett)
    a = np.linspace(-1.2, 1.4, 7)
    b = np.linspace(-1.1, 0.5, 7)[:, None]
    vec = ev.value(a, b)
    assert vec.shape == (7, 7)
    for i in range(7):
        for j in range(7):
            assert vec[i, j] == ev.scalar(a[j], b[i, 0])
    assert ev.value(0.3, 0.3) == 0.0
    assert ev.value(0.2, 0.5) == 0.0
    assert ev.value(5.0, -5.0) == ev.value(ev.u_max, ev.u_min)
    assert 0.0 < ev.saturation_output <= ev.weight


def test_uniform_everett_closed_form():
    """UniformEverett: E = weight (alpha - beta)**2 / (u_max - u_min)**2."""
    ev = UniformEverett(-2.0, 2.0, 3.0)
    assert_allclose(ev.value(1.0, -1.0), 3.0 * 4.0 / 16.0, rtol=0, atol=1e-15)
    assert_allclose(ev.value(9.0, -9.0), 3.0, rtol=0, atol=1e-15)
    assert ev.value(-1.0, 1.0) == 0.0
    assert_allclose(ev.density(0.5, -0.5), 3.0 / 8.0)


@pytest.mark.parametrize("kwargs, word", [
    (dict(spread=0.0), "spread"),
    (dict(spread=(0.1, -0.2)), "spread"),
    (dict(coercivity=-0.1), "coercivity"),
    (dict(coercivity_scale=0.0), "coercivity_scale"),
    (dict(weight=float("nan")), "weight"),
    (dict(u_min=1.0, u_max=1.0), "u_min"),
    (dict(coercivity_scale=1e-4), "coercivity_scale"),
])
def test_gaussian_everett_rejects_bad_parameters(kwargs, word):
    with pytest.raises(ValueError, match=word):
        GaussianEverett(**kwargs)


def _grid_input(grid: RelayGridPreisach, rng, n=1500) -> np.ndarray:
    """Random walk + jumps beyond the range + samples exactly on thresholds/edges."""
    lo, hi = grid.u_min, grid.u_max
    span = hi - lo
    walk = lo + span * (0.5 + 0.6 * np.sin(np.cumsum(rng.normal(0.0, 0.15, n))))
    walk += rng.normal(0.0, 0.03 * span, n)
    on_relays = rng.choice(np.concatenate([grid.alpha, grid.beta]), size=300)
    edges = np.linspace(lo, hi, grid.n + 1)
    on_edges = rng.choice(edges, size=200)
    beyond = np.array([hi + 0.5 * span, lo - 0.3 * span, hi, lo])
    u = np.concatenate([walk, on_relays, beyond, on_edges, walk[::-1]])
    return u


@pytest.mark.parametrize("name", ["asymmetric", "wide_coercive"])
@pytest.mark.parametrize("initial", INITIAL_STATES)
def test_stack_equals_relay_grid_on_its_own_discretisation(name, initial):
    """PreisachOperator(grid.tabulated_everett()) == RelayGridPreisach, to 1e-9."""
    ev = GaussianEverett(**EVERETTS[name])
    grid = RelayGridPreisach(ev, n=40, initial=initial)
    stack = PreisachOperator(grid.tabulated_everett(), initial=initial)
    assert abs(stack.output - grid.output) < 1e-9
    rng = np.random.default_rng(11)
    u = _grid_input(grid, rng)
    y_grid = grid.simulate(u)
    y_stack = stack.simulate(u)
    assert np.max(np.abs(y_grid - y_stack)) < 1e-9
    # the grid's relay weights hold exactly the density's mass
    assert_allclose(grid.weight.sum(), ev.value(ev.u_max, ev.u_min), rtol=0, atol=1e-12)


def test_stack_equals_relay_grid_100x100():
    """Same check on the default 100 x 100 grid (random inputs)."""
    ev = GaussianEverett(**EVERETTS["symmetric"])
    grid = RelayGridPreisach(ev, n=100)
    stack = PreisachOperator(grid.tabulated_everett())
    u = _grid_input(grid, np.random.default_rng(3), n=600)
    assert np.max(np.abs(grid.simulate(u) - stack.simulate(u))) < 1e-9


def test_relay_grid_converges_to_continuous_operator():
    """Grid(n) -> continuous operator as n grows (error roughly O(1/n))."""
    ev = GaussianEverett(**EVERETTS["symmetric"])
    t = np.linspace(0.0, 6.0 * math.pi, 1500)
    u = 1.1 * np.sin(t) * (1.0 - 0.12 * t / (2 * math.pi)) + 0.05
    y_ref = PreisachOperator(ev).simulate(u)
    errs = [np.max(np.abs(RelayGridPreisach(ev, n=n).simulate(u) - y_ref)) for n in (10, 20, 40, 80)]
    assert all(e2 < 0.75 * e1 for e1, e2 in zip(errs, errs[1:])), errs
    assert errs[-1] < 0.05 * ev.saturation_output, errs


def test_relay_grid_from_bare_density_close_to_everett_grid():
    """Midpoint-rule weights from a density callable agree with exact cell masses."""
    ev = GaussianEverett(**EVERETTS["symmetric"])
    exact = RelayGridPreisach(ev, n=60)
    mid = RelayGridPreisach(ev.density, n=60, u_min=-1.0, u_max=1.0)
    assert_allclose(mid.weight.sum(), exact.weight.sum(), rtol=2e-2)
    with pytest.raises(ValueError, match="u_min"):
        RelayGridPreisach(ev.density, n=10)


def test_wiping_out_property():
    """An extremum beyond earlier ones erases them: same state as if they never happened."""
    ev = GaussianEverett(**EVERETTS["asymmetric"])
    a = PreisachOperator(ev)
    b = PreisachOperator(ev)
    history = [0.2, 0.9, -0.6, 0.7, -0.3, 0.5, 0.0]
    for v in history:
        a.step(v)
    assert a.turning_points == (0.9, -0.6, 0.7, -0.3, 0.5)
    a.step(0.95)  # passes 0.9: wipes (0.5, -0.3), (0.7, -0.6) and 0.9
    b.step(0.95)
    assert a.turning_points == b.turning_points == ()
    assert a.output == pytest.approx(b.output, abs=1e-12)
    future = [0.1, -0.8, 0.4, -0.2, 1.0, -1.0]
    for v in future:
        assert a.step(v) == pytest.approx(b.step(v), abs=1e-12)
    # a minimum below the stored minima wipes them the same way
    c = PreisachOperator(ev)
    for v in [0.8, -0.5, 0.6, -0.2, 0.3]:
        c.step(v)
    c.step(-0.55)
    assert c.turning_points == (0.8,)


@pytest.mark.parametrize("name", ["asymmetric", "rayleigh"])
def test_minor_loops_closed_and_congruent(name):
    """Loops between u1 and u2 close, and are congruent (vertical shift) across histories."""
    ev = GaussianEverett(**EVERETTS[name])
    lo, hi = ev.u_min, ev.u_max
    c = 0.5 * (lo + hi)
    r = 0.5 * (hi - lo)
    u1, u2 = c - 0.2 * r, c + 0.25 * r
    leg = np.concatenate([np.linspace(u1, u2, 60), np.linspace(u2, u1, 60)[1:]])
    # each history ends above u2, so that descending to u1 makes u1 a turning point
    histories = [[c + 0.9 * r, c - 0.4 * r, c + 0.5 * r],
                 [c - 0.8 * r, c + 0.6 * r, c - 0.5 * r, c + 0.3 * r],
                 [c + 0.3 * r, c - 0.9 * r, c + 0.95 * r]]
    loops = []
    for h in histories:
        op = PreisachOperator(ev)
        for v in h:
            op.step(v)
        op.step(u1)
        first = op.simulate(leg)
        second = op.simulate(leg)
        assert np.max(np.abs(first - second)) < 1e-12  # closed (and periodic)
        loops.append(second)
    for other in loops[1:]:
        shift = other - loops[0]
        assert np.ptp(shift) < 1e-12  # congruent: the loops differ by a constant
    assert np.ptp(loops[0]) > 0.0
    # and the minor loop does enclose area (ascending != descending branch)
    asc = loops[0][:60]
    desc = loops[0][59:][::-1]
    assert np.max(np.abs(asc - desc)) > 1e-4


def test_rate_independence():
    """Same extrema traversed with 3x the samples: the same output at the same inputs."""
    ev = GaussianEverett(**EVERETTS["asymmetric"])
    extrema = [-1.0, 0.8, -0.4, 0.6, -0.7, 1.1, 0.1]

    def path(k):
        segs = [np.linspace(extrema[i], extrema[i + 1], k + 1)[1:] for i in range(len(extrema) - 1)]
        return np.concatenate(segs)

    slow = path(60)
    fast = path(20)
    y_slow = PreisachOperator(ev).simulate(slow)
    y_fast = PreisachOperator(ev).simulate(fast)
    assert_allclose(y_slow[2::3], y_fast, rtol=0, atol=1e-12)
    # holding the input constant changes nothing
    op = PreisachOperator(ev)
    y = op.simulate(slow)
    assert op.step(slow[-1]) == y[-1]


def test_saturation_beyond_limiting_triangle():
    """Inputs beyond [u_min, u_max] drive every relay up/down and clear the memory."""
    ev = GaussianEverett(**EVERETTS["asymmetric"])
    op = PreisachOperator(ev)
    e0 = ev.value(ev.u_max, ev.u_min)
    assert op.output == pytest.approx(-e0, abs=1e-15)
    for v in [0.5, -0.2, 0.3]:
        op.step(v)
    assert op.step(7.0) == pytest.approx(e0, abs=1e-15)
    assert op.turning_points == ()
    assert op.step(-7.0) == pytest.approx(-e0, abs=1e-15)
    assert op.turning_points == ()


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_input_raises_naming_value(bad):
    ev = UniformEverett()
    op = PreisachOperator(ev)
    grid = RelayGridPreisach(ev, n=5)
    with pytest.raises(ValueError, match=repr(bad)):
        op.step(bad)
    with pytest.raises(ValueError, match="index 2"):
        op.simulate([0.0, 0.1, bad])
    with pytest.raises(ValueError, match=repr(bad)):
        grid.step(bad)
    assert op.output == -1.0  # state untouched by the rejected sample


def test_reset_initial_states():
    """negative/positive saturation give -E0/+E0; demagnetized ~0 for a symmetric density."""
    ev = GaussianEverett(**EVERETTS["symmetric"])
    e0 = ev.value(1.0, -1.0)
    op = PreisachOperator(ev)
    assert op.output == pytest.approx(-e0, abs=1e-15)
    op.simulate([0.4, -0.3, 0.2])
    op.reset()
    assert op.output == pytest.approx(-e0, abs=1e-15) and op.turning_points == ()
    op.reset("positive_saturation")
    assert op.output == pytest.approx(e0, abs=1e-15)
    op.reset("demagnetized")
    assert abs(op.output) < 0.02 * e0
    assert op.input == 0.0
    assert len(op.turning_points) == 2 * op.demag_cycles - 1
    pos = PreisachOperator(ev, initial="positive_saturation")
    assert pos.output == pytest.approx(e0, abs=1e-15)
    pos.reset()
    assert pos.output == pytest.approx(e0, abs=1e-15)
    with pytest.raises(ValueError, match="sideways"):
        op.reset("sideways")
    with pytest.raises(ValueError, match="sideways"):
        PreisachOperator(ev, initial="sideways")


def test_demagnetizing_sequence_shape():
    seq = demagnetizing_sequence(-1.0, 3.0, n_cycles=4)
    assert seq[:2] == [3.0, -1.0]
    assert seq[-1] == 1.0
    assert len(seq) == 9
    amps = np.abs(np.asarray(seq[:-1]) - 1.0)
    assert np.all(np.diff(amps[::2]) < 0)
    with pytest.raises(ValueError, match="n_cycles"):
        demagnetizing_sequence(-1.0, 1.0, 0)


def test_step_equals_simulate_and_uniform_examples():
    ev = UniformEverett(-1.0, 1.0, 1.0)
    op = PreisachOperator(ev)
    assert op.step(1.0) == 1.0
    assert op.step(0.0) == 0.5  # descending from +1: 1 - 2 * (1/4)
    u = np.random.default_rng(5).uniform(-1.2, 1.2, 300)
    a = PreisachOperator(ev)
    b = PreisachOperator(ev)
    assert_allclose(a.simulate(u), [b.step(v) for v in u], rtol=0, atol=0)


def test_tabulated_everett_validation_and_values():
    t = TabulatedEverett([0.5, 0.2], [-0.5, 0.1], [1.0, 2.0], u_min=-1.0, u_max=1.0)
    assert t.value(1.0, -1.0) == 3.0
    assert t.value(0.5, -0.5) == 3.0  # thresholds are inclusive
    assert t.value(0.49, -0.5) == 2.0  # only the relay (0.2, 0.1)
    assert t.value(0.19, -0.5) == 0.0
    assert t.value(0.3, 0.0) == 2.0
    with pytest.raises(ValueError, match="beta < alpha"):
        TabulatedEverett([0.1], [0.2], [1.0])
    with pytest.raises(ValueError, match="nan"):
        TabulatedEverett([0.1], [float("nan")], [1.0])
    with pytest.raises(ValueError, match="equal length"):
        TabulatedEverett([0.1, 0.2], [0.0], [1.0])


def test_sum_everett_is_the_sum_of_its_parts():
    """SumEverett: E and density add up; the operator output is the sum of the parts' outputs."""
    a = GaussianEverett(**EVERETTS["asymmetric"])
    b = GaussianEverett(**EVERETTS["symmetric"])
    s = SumEverett(a, b)
    assert (s.u_min, s.u_max) == (-1.0, 1.2)
    assert s.value(0.7, -0.4) == pytest.approx(a.value(0.7, -0.4) + b.value(0.7, -0.4), abs=1e-15)
    assert s.density(0.5, 0.1) == pytest.approx(a.density(0.5, 0.1) + b.density(0.5, 0.1))
    u = np.random.default_rng(2).uniform(-1.3, 1.3, 400)
    y = PreisachOperator(s).simulate(u)
    y_parts = PreisachOperator(a).simulate(u) + PreisachOperator(b).simulate(u)
    assert_allclose(y, y_parts, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="at least one"):
        SumEverett()
