"""Tests of ``tools/sma_phaser_bound.py`` (the oracle bound on a phaser feed-forward, issue 11).

Properties checked (fast, synthetic):

* the projection on what a linear filter of the reference can make keeps,
  per harmonic of the reference, exactly the command's component (any gain
  and phase), drops the harmonics the reference lacks, and is the least
  squares optimum (no other filter of ``r`` is nearer);
* the ideal feed-forward inverts a small SMA-like plant (dead band, Tustin
  low-pass at the input, Preisach + linear branch): in the loop's timing the
  plant's output equals the reference once the clipped start-up is over,
  and the command carries no alternating (Nyquist) mode.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import load_tool



@pytest.fixture(scope="module")
def bound():
    return load_tool("sma_phaser_bound")


def test_projection_keeps_the_reference_harmonics_with_any_gain_and_phase(bound):
    p, n = 64, 64 * 3 + 1
    th = 2 * np.pi * np.arange(n) / p
    r = 0.2 - np.cos(th)  # a compare reference: a sine starting at its minimum
    want = 0.07 + 0.8 * np.cos(th + 0.9)  # a gain and a lead on r's harmonic, a mean
    u = want + 0.3 * np.cos(3 * th - 0.2) + 0.05 * np.sin(7 * th)
    u_lin, h = bound.project_on_reference(u, r, start=p, period=p)
    assert np.max(np.abs(u_lin - want)) < 1e-12
    assert np.count_nonzero(h) == 2  # mean and fundamental
    assert abs(abs(h[1]) - 0.8) < 1e-12
    # a reference with a 3rd harmonic too: that one is made as well
    r3 = r + 0.1 * np.sin(3 * th)
    u3, _ = bound.project_on_reference(u, r3, start=p, period=p)
    assert np.max(np.abs(u3 - (want + 0.3 * np.cos(3 * th - 0.2)))) < 1e-12
    # least squares: any other linear filter of r (gain, phase, mean) is farther
    w = slice(p, 2 * p)
    best = np.sum((u[w] - u_lin[w]) ** 2)
    rng = np.random.default_rng(1)
    for _ in range(20):
        g, ph, m = 0.8 + 0.1 * rng.standard_normal(), 0.9 + 0.1 * rng.standard_normal(), \
            0.07 + 0.02 * rng.standard_normal()
        other = m + g * np.cos(th + ph)
        assert np.sum((u[w] - other[w]) ** 2) > best
    # periodic extension aligned with the window, and a bad window refused
    assert np.allclose(u_lin[:p], u_lin[p:2 * p])
    with pytest.raises(ValueError):
        bound.project_on_reference(u, r, start=3 * p, period=p)


def test_fundamental_and_sine_feedforward_agree(bound):
    p = 50
    u = bound.sine_feedforward(3 * p, p, 7, 0.1, -0.4, 0.3)
    m, c, s = bound.fundamental(u, 7, p)
    assert (abs(m - 0.1), abs(c + 0.4), abs(s - 0.3)) < (1e-12, 1e-12, 1e-12)


def test_ideal_feedforward_inverts_an_sma_like_plant(bound):
    from phaser_ros.core.preisach import GaussianEverett, PreisachOperator
    from phaser_ros.core.signals import sine
    from phaser_ros.core.transducer import Transducer

    fs = 100.0
    ev = GaussianEverett(weight=1.0, centre=0.05, spread=(0.2, 0.35), coercivity=0.378,
                         coercivity_scale=0.2, u_min=-1.0, u_max=1.0)
    wc = 2 * np.pi * 2.0
    plant = Transducer(PreisachOperator(ev, initial="negative_saturation"), linear_gain=0.05,
                       dynamics=([wc], [1.0, wc]), dynamics_at="input", prewarp_hz=2.0,
                       fs_hz=fs, input_saturation=(-10.0, 10.0),
                       output_saturation=(-0.68, 0.55), dead_band=0.1)
    _, r = sine(0.5, 0.5, 3 / 0.5, fs, offset=-0.065)
    ff, y = bound.ideal_feedforward(plant, r)
    # after the start-up (its clipped first samples leave a 3e-7 trace in the memory)
    assert np.max(np.abs(y[int(2 * fs):] - r[int(2 * fs):])) < 1e-6
    # what simulate_closed_loop does with ff as the command (no feedback: K = 0)
    plant.reset()
    y0 = plant.step(0.0)
    yy = np.concatenate([[y0], plant.simulate(ff[:-1])])
    assert np.allclose(yy, y)
    # the smooth inverse: no persistent alternation at Nyquist
    tail = ff[r.size // 2:]
    alt = np.mean(tail * (-1.0) ** np.arange(tail.size))
    assert abs(alt) < 1e-3
    assert np.max(np.abs(tail)) < 2.0
