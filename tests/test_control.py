"""Tests of phaser_ros.core.control: the sampled closed loop and its parts.

Each test states the property it checks and its tolerance.  Plants here are
small linear stand-ins (static gain, first-order lag) so that the loop's
behaviour can be compared with closed-form results.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from phaser_ros.core.control import PhaserController, Rolloff, simulate_closed_loop
from phaser_ros.core.phasers import LeadPhaser


def lockin_gain_phase(u, y, fs_hz, f_hz):
    """Gain and phase (deg) of y relative to u at f_hz over whole periods."""
    n = int(len(u) * f_hz / fs_hz) * fs_hz / f_hz
    n = int(round(n))
    w = np.exp(-2j * np.pi * f_hz * np.arange(n) / fs_hz)
    h = np.dot(y[:n], w) / np.dot(u[:n], w)
    return abs(h), math.degrees(np.angle(h))


class StaticPlant:
    """y = g u (no memory): the piezo below resonance, without hysteresis."""

    def __init__(self, g: float, fs_hz: float) -> None:
        self.g, self.fs_hz = g, fs_hz

    def reset(self) -> None:
        pass

    def step(self, u: float) -> float:
        return self.g * u


class FirstOrderPlant:
    """Discrete first-order lag y[k+1] = a y[k] + (1-a) g u[k] (exact ZOH)."""

    def __init__(self, g: float, fc_hz: float, fs_hz: float) -> None:
        self.g, self.fs_hz = g, fs_hz
        self.a = math.exp(-2 * math.pi * fc_hz / fs_hz)
        self.y = 0.0

    def reset(self) -> None:
        self.y = 0.0

    def step(self, u: float) -> float:
        self.y = self.a * self.y + (1 - self.a) * self.g * u
        return self.y


FS = 1000.0


# --------------------------------------------------------------------- rolloff
@pytest.mark.parametrize("order", [1, 2])
def test_rolloff_unit_dc_and_minus_3db_at_cutoff(order):
    """Butterworth roll-off: |R(0)| = 1 and |R(fc)| = 1/sqrt(2) (pre-warped), to 1e-12."""
    r = Rolloff(50.0, FS, order)
    h = r.frequency_response([0.0, 50.0])
    assert abs(h[0] - 1.0) < 1e-12
    assert abs(abs(h[1]) - 1 / math.sqrt(2)) < 1e-12


@pytest.mark.parametrize("order", [1, 2])
def test_rolloff_stepping_matches_its_frequency_response(order):
    """A sine through step() has the gain/phase of frequency_response() (lock-in, 1e-3 / 0.05 deg)."""
    r = Rolloff(30.0, FS, order)
    f = 20.0
    t = np.arange(int(FS)) / FS
    x = np.sin(2 * np.pi * f * t)
    r.reset(0.0)
    y = np.array([r.step(v) for v in x])
    gain, phase = lockin_gain_phase(x[500:], y[500:], FS, f)
    h = r.frequency_response(f)
    assert abs(gain - abs(h)) < 1e-3
    assert abs(phase - math.degrees(np.angle(h))) < 0.05


def test_rolloff_reset_is_steady_state():
    """reset(x0) then a constant input x0 leaves the output at x0 (1e-12)."""
    r = Rolloff(10.0, FS, 2)
    r.reset(0.7)
    assert all(abs(r.step(0.7) - 0.7) < 1e-12 for _ in range(20))


@pytest.mark.parametrize("kwargs", [dict(cutoff_hz=0.0), dict(cutoff_hz=600.0),
                                    dict(cutoff_hz=math.nan), dict(cutoff_hz=10.0, order=3)])
def test_rolloff_rejects_bad_values(kwargs):
    args = dict(fs_hz=FS, **kwargs)
    with pytest.raises(ValueError):
        Rolloff(**args)


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize("kwargs, word", [
    (dict(mode="nope"), "mode"),
    (dict(loop_gain=-1.0), "loop_gain"),
    (dict(loop_gain=math.nan), "loop_gain"),
    (dict(command_limits=(1.0, -1.0)), "command_limits"),
    (dict(integral_hz=-0.1), "integral_hz"),
    (dict(magnitude_source="x"), "magnitude_source"),
    (dict(mode="fixed"), "phaser"),
    (dict(mode="variable", phaser="lead"), "VariablePhaser"),
])
def test_controller_rejects_bad_values_naming_them(kwargs, word):
    args = dict(phaser=None, loop_gain=0.5, fs_hz=FS, mode="gain_only")
    args.update(kwargs)
    if args.get("phaser") == "lead":
        args["phaser"] = LeadPhaser(3.0, (0.1, 10.0), 2, FS)
    with pytest.raises(ValueError, match=word):
        PhaserController(**args)


def test_controller_rejects_phaser_at_another_rate():
    with pytest.raises(ValueError, match="fs_hz"):
        PhaserController(LeadPhaser(3.0, (0.1, 10.0), 2, 500.0), 0.5, FS, mode="fixed")


def test_step_rejects_nan():
    c = PhaserController(None, 0.5, FS, mode="gain_only")
    with pytest.raises(ValueError, match="finite"):
        c.step(math.nan, 0.0)


# --------------------------------------------------------------- loop timing
def test_one_sample_of_delay_around_the_loop():
    """Open loop (K = 0, feed-forward only): y[k] = g kff r[k-1] exactly."""
    g, kff = 2.0, 0.5
    c = PhaserController(None, 0.0, FS, feedforward_gain=kff, mode="gain_only")
    r = np.sin(np.arange(50) / 7.0)
    out = simulate_closed_loop(c, StaticPlant(g, FS), r)
    assert out["y"][0] == 0.0
    np.testing.assert_allclose(out["y"][1:], g * kff * r[:-1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(out["e"], r - out["y"], atol=0)


@pytest.mark.parametrize("kg, stable", [(0.9, True), (1.1, False)])
def test_proportional_loop_on_static_plant_stable_only_below_unit_gain(kg, stable):
    """u = K e around y = g u with one sample of delay: y[k+1] = Kg (r - y[k]): stable iff Kg < 1."""
    g = 2.0
    c = PhaserController(None, kg / g, FS, mode="gain_only")
    out = simulate_closed_loop(c, StaticPlant(g, FS), np.ones(400))
    tail = np.abs(out["y"][-50:] - kg / (1 + kg))
    assert (tail.max() < 1e-6) == stable


def test_integral_action_removes_static_error():
    """PI on a static plant: a step is tracked with zero steady error (1e-9)."""
    g = 2.0
    c = PhaserController(None, 0.2 / g, FS, integral_hz=20.0, mode="gain_only")
    out = simulate_closed_loop(c, StaticPlant(g, FS), np.ones(3000))
    assert abs(out["y"][-1] - 1.0) < 1e-9


def test_loop_matches_linear_prediction():
    """Lead phaser + PI + roll-off + feed-forward on a first-order plant:
    the simulated closed loop y/r equals the z-domain prediction
    T = P z^-1 (kff Φ + C Φ) / (1 + C Φ P z^-1) (lock-in, 1e-3 relative, 0.05 deg)."""
    g, fc = 1.5, 5.0
    plant = FirstOrderPlant(g, fc, FS)
    lead = LeadPhaser(20.0, (0.2, 20.0), 4, FS)
    c = PhaserController(lead, 2.0, FS, integral_hz=1.0, feedforward_gain=1 / g,
                         rolloff_hz=100.0, rolloff_order=2, mode="fixed")
    f = 3.0
    t = np.arange(int(4 * FS)) / FS
    r = 0.3 * np.sin(2 * np.pi * f * t)
    out = simulate_closed_loop(c, plant, r)
    gain, phase = lockin_gain_phase(r[2000:], out["y"][2000:], FS, f)
    zinv = np.exp(-2j * np.pi * f / FS)
    p = (1 - plant.a) * g * zinv / (1 - plant.a * zinv)  # includes the loop's sample delay
    phi = lead.frequency_response(f)[0]
    rr = c.rolloff.frequency_response(f)
    cpi = c.loop_gain + c._ki_dt / (1 - zinv)
    t_pred = p * phi * (c.feedforward_gain + cpi * rr) / (1 + cpi * rr * phi * p)
    assert abs(gain / abs(t_pred) - 1) < 1e-3
    assert abs(phase - math.degrees(np.angle(t_pred))) < 0.05
    np.testing.assert_allclose(c.frequency_response(f), cpi * rr * phi, rtol=1e-12)


# ------------------------------------------------------- saturation/windup
def test_command_saturates_and_reports_it():
    c = PhaserController(None, 10.0, FS, command_limits=(-1.0, 2.0), mode="gain_only")
    assert c.step(1.0, 0.0) == 2.0 and c.saturated
    assert c.step(-1.0, 0.0) == -1.0 and c.saturated
    assert c.step(0.05, 0.0) == pytest.approx(0.5) and not c.saturated


def test_anti_windup_shortens_recovery():
    """After 1 s pinned at the limit, the loop with conditional integration
    settles (|e| < 2 % of the new set point) within 0.6 s (4 closed-loop time
    constants); the one without is still wound up after 1.5 s."""
    g = 1.0
    r = np.concatenate([np.full(1000, 3.0), np.full(2000, 0.5)])
    times = {}
    for aw in (True, False):
        c = PhaserController(None, 0.2, FS, integral_hz=5.0, command_limits=(-1.0, 1.0),
                             mode="gain_only", anti_windup=aw)
        out = simulate_closed_loop(c, StaticPlant(g, FS), r)
        err = np.abs(out["e"][1000:])
        bad = np.flatnonzero(err > 0.02 * 0.5)
        times[aw] = (bad[-1] + 1) / FS if bad.size else 0.0
    assert times[True] < 0.6
    assert times[False] > 1.5


def test_bumpless_reset():
    """reset(feedback, command) then step(r=feedback, y=feedback) returns command (1e-9)."""
    lead = LeadPhaser(30.0, (0.1, 10.0), 4, FS)
    c = PhaserController(lead, 0.5, FS, integral_hz=0.5, feedforward_gain=0.8,
                         rolloff_hz=50.0, mode="fixed")
    c.reset(feedback=0.4, command=1.3)
    for _ in range(5):
        assert abs(c.step(0.4, 0.4) - 1.3) < 1e-9


def test_gain_only_is_the_same_loop_without_phaser():
    """gain_only == fixed with a 0-degree phaser (Φ = 1), to 1e-12."""
    g = 1.2
    r = 0.5 * np.sin(2 * np.pi * 2.0 * np.arange(2000) / FS)
    kw = dict(integral_hz=0.5, feedforward_gain=1 / g, rolloff_hz=40.0)
    a = simulate_closed_loop(PhaserController(None, 0.3, FS, mode="gain_only", **kw),
                             FirstOrderPlant(g, 20.0, FS), r)
    b = simulate_closed_loop(PhaserController(LeadPhaser(0.0, (0.1, 10.0), 2, FS), 0.3, FS,
                                              mode="fixed", **kw),
                             FirstOrderPlant(g, 20.0, FS), r)
    np.testing.assert_allclose(a["u"], b["u"], atol=1e-12)


@pytest.mark.parametrize("base", ["fixed", "variable"])
def test_feedforward_mode_is_the_gain_only_loop_with_a_phased_feedforward(base):
    """feedforward_<phaser> == gain_only fed Φ[kff·r] as explicit feed-forward (1e-12).

    The phaser is outside the loop: the feedback path's response equals
    gain_only's, and the command is the gain_only loop's plus the phaser's
    output for ``kff·r`` (the variable phaser scheduled on the reference).
    """
    g = 1.2
    r = 0.4 + 0.5 * np.sin(2 * np.pi * 2.0 * np.arange(3000) / FS)
    kw = dict(integral_hz=0.5, feedforward_gain=1 / g, rolloff_hz=40.0)
    ff_ctl = PhaserController(_phaser_for(base), 0.3, FS, mode="feedforward_" + base, **kw)
    plain = PhaserController(None, 0.3, FS, mode="gain_only", **kw)
    f = np.array([0.5, 5.0, 50.0])
    np.testing.assert_allclose(ff_ctl.frequency_response(f), plain.frequency_response(f),
                               rtol=1e-12)
    a = simulate_closed_loop(ff_ctl, FirstOrderPlant(g, 20.0, FS), r)
    ph = _phaser_for(base)  # the same phaser, alone, from the reset's state (y[0] = 0)
    if base == "variable":
        ph.reset(0.0, 0.0)
        ph.estimator.reset(r[0])  # primed on the first tick's magnitude signal
        pre = np.array([ph.step(x / g, x) for x in r])
    else:
        ph.reset(0.0)
        pre = np.array([ph.step(x / g) for x in r])
    b = simulate_closed_loop(plain, FirstOrderPlant(g, 20.0, FS), r, feedforward=pre)
    np.testing.assert_allclose(a["u"], b["u"], atol=1e-12)


# ------------------------------------------------------------ bumpless reset
def _phaser_for(mode: str, estimator: str = "loop"):
    from phaser_ros.core.phasers import HilbertPhaser, PDPhaser
    from phaser_ros.core.variable_phaser import VariablePhaser

    mode = mode[len("feedforward_"):] if mode.startswith("feedforward_") else mode
    if mode == "gain_only":
        return None
    if mode == "fixed":
        return LeadPhaser(30.0, (0.1, 10.0), 4, FS)
    if mode == "pd":
        return PDPhaser(20.0, 2.0, FS)
    if mode == "hilbert":
        return HilbertPhaser(20.0, FS, numtaps=201)
    # angles 5..40 deg over 0.5..3.5: the phaser's DC gain changes by far more
    # than the tolerance between the construction-time and the reset magnitude
    # (a dead band above the command's wiggle after a reset: with 0 the loop
    # estimator takes them for reversals and schedules on a tiny magnitude)
    return VariablePhaser(([0.5, 1.5, 3.5], [5.0, 20.0, 40.0]), (0.1, 10.0), 4, FS,
                          estimator=estimator, dead_band=0.05)


BUMPLESS_CASES = [
    ("gain_only", "loop", "reference"),
    ("fixed", "loop", "reference"),
    ("pd", "loop", "reference"),
    ("hilbert", "loop", "reference"),
    ("variable", "loop", "reference"),
    ("variable", "instantaneous", "reference"),
    ("variable", "loop", "command"),
    ("variable", "instantaneous", "input"),
    ("variable", "loop", "input"),
    ("feedforward_fixed", "loop", "reference"),
    ("feedforward_variable", "loop", "reference"),
    ("feedforward_variable", "instantaneous", "input"),
]


@pytest.mark.parametrize("mode,estimator,source", BUMPLESS_CASES)
@pytest.mark.parametrize("rolloff_hz", [None, 50.0])
def test_bumpless_reset_every_mode(mode, estimator, source, rolloff_hz):
    """reset(y, u) then step(r=y, y) returns u to 1e-9 on every tick (pure integrator).

    The variable phaser's DC gain depends on the magnitude: the reset must
    match the phaser state and the integrator at the magnitude the next step
    schedules on, not at the construction-time one.
    """
    c = PhaserController(_phaser_for(mode, estimator), 0.5, FS, integral_hz=0.5,
                         feedforward_gain=0.8, rolloff_hz=rolloff_hz, mode=mode,
                         magnitude_source=source)
    for y, u in ((1.5, 1.18), (-0.7, 2.3), (0.0, -0.4)):
        c.reset(feedback=y, command=u)
        for k in range(300):
            out = c.step(y, y)
            assert abs(out - u) < 1e-9, (k, out, u)


@pytest.mark.parametrize("mode,estimator,source", BUMPLESS_CASES)
def test_bumpless_reset_mid_run_continues_smoothly(mode, estimator, source):
    """Reset in the middle of a running loop: no bump, the loop goes on smoothly.

    After 2 s at a constant set point the loop is reset from its own
    (feedback, command) pair and the set point is moved to the feedback (the
    ROS controller's re-enable): the first command equals the command in
    force (1e-9 relative) and no later tick moves the command by more than
    2e-3 (the old reset of the variable phaser jumped by ~7 %, 0.08 here).
    """
    g = 1.2
    c = PhaserController(_phaser_for(mode, estimator), 0.3, FS, integral_hz=1.0,
                         feedforward_gain=1 / g, rolloff_hz=40.0, mode=mode,
                         magnitude_source=source)
    plant = FirstOrderPlant(g, 20.0, FS)
    y = 0.0
    for _ in range(2000):
        u = c.step(1.5, y)
        y = plant.step(u)
    u_in_force, r = u, y
    c.reset(feedback=y, command=u_in_force)
    out = []
    for _ in range(500):
        out.append(c.step(r, y))
        y = plant.step(out[-1])
    assert abs(out[0] - u_in_force) < 1e-9 * max(1.0, abs(u_in_force)), (out[0], u_in_force)
    assert np.abs(np.diff(out)).max() < 2e-3


def test_bumpless_reset_with_leak_first_step_exact_then_smooth():
    """With a leaky integrator the first command is exact, then it decays smoothly.

    The change per tick stays below 0.01 (the old reset jumped by ~0.08):
    the integrator leaks by ``1 - exp(-2π fl/fs)`` per tick and the phaser
    follows.
    """
    c = PhaserController(_phaser_for("variable"), 0.5, FS, integral_hz=0.5,
                         feedforward_gain=0.8, rolloff_hz=50.0, mode="variable",
                         integral_leak_hz=0.05)
    c.reset(feedback=1.5, command=1.18)
    out = [c.step(1.5, 1.5) for _ in range(200)]
    assert abs(out[0] - 1.18) < 1e-9
    steps = np.abs(np.diff(out))
    assert steps.max() < 0.01


def test_reset_without_integral_holds_feedforward_steady_state():
    """No integrator: the next command is Φ(0)·kff·feedback (nothing can hold another)."""
    c = PhaserController(_phaser_for("variable"), 0.5, FS, feedforward_gain=0.8,
                         mode="variable")
    c.reset(feedback=1.5, command=1.18)
    first = c.step(1.5, 1.5)
    for _ in range(100):
        assert abs(c.step(1.5, 1.5) - first) < 1e-9
