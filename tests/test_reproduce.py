"""Tests of phaser_ros.apps.reproduce: the metrics it defines, the CLI, the paper's claims.

The claims, the JSON schema and the figures come from one full reproduction
through the CLI (a few minutes on a loaded 2-core machine), run once per
module and cached to a temporary JSON file.  Properties checked there:

* each claim of the paper, per loop, has the outcome stated in ``CLAIMS``
  (the paper's loop meets every PZT claim and the SMA bandwidth claim, and
  misses "lag to almost 0" at 0.01 Hz; the margin-limited loop meets the SMA
  claims and misses "variable better than fixed" at A = 1, 1 Hz), and a
  failed claim of the paper's loop comes with its explanation;
* the paper's loop is what it says: proportional only, its gain at the
  limit the margins set (GM 6 dB within 0.1 dB, or the authority gain),
  below the authority gain;
* key figures within stated tolerances (``FIGURES``): the simulation is
  deterministic, so the tolerances only cover floating point across machines
  and the grid interpolation of the bandwidth.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from phaser_ros.apps import reproduce
from phaser_ros.apps.reproduce import bandwidth_hz, chatter_ratio, hf_ratio

FS = 200.0
#: the full reproduction runs both loops of both experiments (4-6 minutes on two loaded
#: cores); the first slow test of the module sets the fixture up inside its own timeout
FULL_RUN_TIMEOUT_S = 1500


def _sine_plus(f0, extra, n_periods=4, fs=FS):
    t = np.arange(int(round(n_periods * fs / f0))) / fs
    u = np.sin(2 * np.pi * f0 * t)
    for amp, f in extra:
        u = u + amp * np.sin(2 * np.pi * f * t + 0.3)
    return u


def test_hf_ratio_counts_harmonics_and_chatter_ratio_does_not():
    """A 3 % 7th harmonic: hf_ratio 0.03 (1e-6), chatter_ratio 0 (1e-9), drift or not."""
    u = _sine_plus(0.5, [(0.03, 3.5)], n_periods=6)
    assert hf_ratio(u, FS, 0.5) == pytest.approx(0.03, rel=1e-6)
    assert chatter_ratio(u, FS, 0.5) < 1e-9
    drift = u + 0.2 * np.linspace(0.0, 1.0, u.size)  # e.g. a slow integrator settling
    assert chatter_ratio(drift, FS, 0.5) < 1e-9


@pytest.mark.parametrize("f_rel", [7.0 + 1.0 / 3.0, 9.43, 20.6])
def test_chatter_ratio_sees_content_not_locked_to_the_reference(f_rel):
    """A 2 % oscillation between harmonics: both ratios read 0.02 (window scalloping: 3 %)."""
    f0 = 0.5
    u = _sine_plus(f0, [(0.02, f_rel * f0)], n_periods=8)
    assert chatter_ratio(u, FS, f0) == pytest.approx(0.02, rel=0.03)
    assert hf_ratio(u, FS, f0) == pytest.approx(0.02, rel=0.03)


def test_hf_ratio_ignores_content_below_five_times_f0():
    u = _sine_plus(0.5, [(0.1, 1.5)])  # 3rd harmonic
    assert hf_ratio(u, FS, 0.5) < 1e-9


def test_bandwidth_of_a_first_order_curve():
    """|1/(1 + j f/fc)| crosses -3 dB at fc (grid interpolation, 1 %)."""
    f = np.geomspace(0.1, 100.0, 40)
    g = 1.0 / np.sqrt(1.0 + (f / 7.0) ** 2)
    bw, reached = bandwidth_hz(f, g)
    assert reached and bw == pytest.approx(7.0, rel=0.01)
    bw, reached = bandwidth_hz(f, np.ones_like(f))
    assert not reached and bw == 100.0


def test_cli_rejects_unknown_options():
    with pytest.raises(SystemExit):
        reproduce.main(["--frobnicate"])


def test_chatter_ratio_needs_enough_periods():
    with pytest.raises(ValueError, match="4 whole periods"):
        chatter_ratio(_sine_plus(0.5, [], n_periods=3), FS, 0.5)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """`phaser-ros reproduce --json F --plots D`, the full plan, once per module."""
    import contextlib
    import io

    base = tmp_path_factory.mktemp("reproduce")
    path, plots = base / "full.json", base / "plots"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert reproduce.main(["--json", str(path), "--plots", str(plots)]) == 0
    return json.loads(path.read_text()), out.getvalue(), plots


@pytest.fixture(scope="module")
def full_results(full_run):
    return full_run[0]


@pytest.mark.slow
@pytest.mark.timeout(FULL_RUN_TIMEOUT_S)
def test_cli_prints_the_table_and_writes_the_figures(full_run):
    _, text, plots = full_run
    assert "SMA actuator" in text and "PZT bimorph" in text and "Acceptance" in text
    assert {x.name for x in plots.iterdir()} >= {
        "sma_loops.png", "sma_bandwidth.png", "piezo_fig18_paper.png",
        "piezo_fig18_margin_limited.png", "piezo_points.png", "phasers_bode.png", "phi_of_A.png"}


@pytest.mark.slow
@pytest.mark.timeout(FULL_RUN_TIMEOUT_S)
def test_json_has_the_documented_keys(full_results):
    """Shared identification and open loop; per loop the closed-loop figures and the design."""
    doc = full_results
    s = doc["sma"]
    for key in ("identified_lag_deg", "open_loop", "loops", "test_frequencies_hz"):
        assert key in s
    assert set(s["open_loop"]) >= {"M", "L", "lag_deg", "bandwidth_hz"}
    assert set(s["loops"]) == {"paper", "margin_limited"}
    for part in s["loops"].values():
        assert set(part) >= {"closed_loop", "gain_only", "bandwidth_ratio",
                             "bandwidth_ratio_nominal", "config", "design_notes",
                             "phaser_gain_by_frequency"}
        assert set(part["closed_loop"]) >= {"M", "L", "residual_lag_deg", "bandwidth_hz",
                                            "hf_ratio", "chatter_ratio"}
        assert len(part["closed_loop"]["residual_lag_deg"]) == len(s["test_frequencies_hz"])
    p = doc["piezo"]
    assert all(set(e) == {"amplitude", "lag_deg"} for e in p["lag_by_amplitude"])
    assert len(p["lag_by_amplitude"]) == 7
    assert set(p["loops"]) == {"paper", "margin_limited"}
    for part in p["loops"].values():
        assert len(part["cases"]) == 3
        for c in part["cases"]:
            assert all(math.isfinite(c[k]) and c[k] > 0 for k in
                       ("M_gain_only", "M_fixed", "M_variable", "M_ideal", "M_variable_loop",
                        "M_variable_instantaneous"))
        plateaus = part["cases"][0]
        assert plateaus["name"] == "fig18_plateaus" and plateaus["periods_per_plateau"] >= 3
        assert plateaus["amplitudes"] == sorted(plateaus["amplitudes"], reverse=True)
        assert plateaus["frequencies_hz"] == sorted(plateaus["frequencies_hz"])
        assert "M_reference_floor" in part["continuous"]
        assert part["estimators"]["better"] == part["estimators"]["default"]


#: the outcome of each of the paper's claims, per loop, as measured (the module docstring)
CLAIMS = {
    ("", "SMA quasistatic lag"): True,
    ("paper", "SMA lag from 38 deg to almost 0"): False,
    ("paper", "SMA bandwidth wider by an order of magnitude"): True,
    ("margin_limited", "SMA lag from 38 deg to almost 0"): True,
    ("margin_limited", "SMA bandwidth wider by an order of magnitude"): True,
    ("paper", "PZT variable phaser better than fixed on the Fig. 18"): True,
    ("paper", "PZT variable phaser better than fixed at (A=1.0, 1 Hz)"): True,
    ("paper", "PZT variable phaser better than fixed at (A=3.0, 0.5 Hz)"): True,
    ("margin_limited", "PZT variable phaser better than fixed on the Fig. 18"): True,
    ("margin_limited", "PZT variable phaser better than fixed at (A=1.0, 1 Hz)"): False,
    ("margin_limited", "PZT variable phaser better than fixed at (A=3.0, 0.5 Hz)"): True,
}


@pytest.mark.slow
@pytest.mark.timeout(FULL_RUN_TIMEOUT_S)
def test_the_paper_claims_have_the_stated_outcomes(full_results, full_run):
    """Every claim's outcome as in CLAIMS; every health check passes; the paper loop's failed
    claim is explained in the printed report."""
    checks = full_results["acceptance"]
    claims = [c for c in checks if c["claim"]]
    got = {}
    for c in claims:
        keys = [k for k in CLAIMS if k[0] == c["loop"] and c["check"].startswith(k[1])]
        assert len(keys) == 1, f"claim without one expected outcome: {c}"
        got[keys[0]] = c["passed"]
    assert got == CLAIMS, [(k, got.get(k), v) for k, v in CLAIMS.items() if got.get(k) != v]
    for c in checks:
        if not c["claim"]:
            assert c["passed"], f"{c['loop']}: {c['check']}: {c['figures']}"
    text = full_run[1]
    assert "why: paper loop, SMA at 0.01 Hz: lag" in text


@pytest.mark.slow
@pytest.mark.timeout(FULL_RUN_TIMEOUT_S)
def test_the_paper_loop_is_proportional_at_its_gain_limit(full_results):
    """Sec. VIII-C step 4: K as high as authority and margins allow, nothing else tuned."""
    for exp in ("sma", "piezo"):
        part = full_results[exp]["loops"]["paper"]
        cfg, n = part["config"], part["design_notes"]
        strong = full_results[exp]["loops"]["margin_limited"]["config"]
        assert cfg["integral_hz"] == 0.0 and cfg["rolloff_hz"] == 0.0
        assert cfg["notch_hz"] == 0.0 and cfg["lag_hz"] == 0.0
        for key in ("band_hz", "angle_deg", "feedforward_gain", "table_angles_deg"):
            assert cfg[key] == strong[key], key  # the designed phaser and feed-forward, kept
        assert 0.0 < cfg["loop_gain"] <= n["command_authority_gain"]
        assert float(n["gain_margin_db"]) >= 6.0 - 1e-6
        assert float(n["sensitivity_peak"]) <= 2.0 + 1e-6
        assert float(n["phase_margin_deg"]) >= 45.0 - 1e-6
        # at the limit: one margin is active (GM, PM or Ms), or the authority gain is reached
        active = (abs(float(n["gain_margin_db"]) - 6.0) < 0.1
                  or abs(float(n["phase_margin_deg"]) - 45.0) < 0.5
                  or abs(float(n["sensitivity_peak"]) - 2.0) < 0.01
                  or cfg["loop_gain"] == pytest.approx(n["command_authority_gain"]))
        assert active, n
    assert full_results["sma"]["loops"]["paper"]["config"]["order"] == 4  # the paper's


#: key figures: (path in the JSON, expected value, relative tolerance)
FIGURES = [
    (("sma", "identified_lag_deg"), 38.17, 0.005),
    (("sma", "open_loop", "bandwidth_hz"), 1.40, 0.03),
    (("sma", "loops", "paper", "config", "loop_gain"), 1.577, 0.02),
    (("sma", "loops", "paper", "closed_loop", "residual_lag_deg", 0), 12.61, 0.03),
    (("sma", "loops", "paper", "closed_loop", "residual_lag_deg", 1), 4.44, 0.05),
    (("sma", "loops", "paper", "bandwidth_ratio"), 18.0, 0.05),
    (("sma", "loops", "paper", "phaser_gain_by_frequency", 0), 0.503, 0.01),
    (("sma", "loops", "margin_limited", "bandwidth_ratio"), 18.0, 0.05),
    (("sma", "loops", "margin_limited", "closed_loop", "M_by_frequency", 0), 0.00088, 0.15),
    (("piezo", "loops", "paper", "config", "loop_gain"), 0.0340, 0.02),
    (("piezo", "loops", "margin_limited", "config", "loop_gain"), 0.1824, 0.02),
    (("piezo", "loops", "paper", "cases", 0, "M_variable"), 0.04671, 0.03),
    (("piezo", "loops", "paper", "cases", 0, "M_fixed"), 0.08143, 0.03),
    (("piezo", "loops", "paper", "cases", 1, "M_variable"), 0.003838, 0.03),
    (("piezo", "loops", "paper", "cases", 1, "M_fixed"), 0.009015, 0.03),
    (("piezo", "loops", "paper", "cases", 2, "M_variable"), 0.02451, 0.03),
    (("piezo", "loops", "paper", "cases", 2, "M_fixed"), 0.03465, 0.03),
    (("piezo", "loops", "margin_limited", "cases", 0, "M_variable"), 0.006544, 0.05),
    (("piezo", "loops", "margin_limited", "cases", 1, "M_variable"), 0.00145, 0.05),
]


def _at(doc, path):
    for k in path:
        doc = doc[k]
    return doc


@pytest.mark.slow
@pytest.mark.timeout(FULL_RUN_TIMEOUT_S)
@pytest.mark.parametrize("path,expected,rel", FIGURES, ids=["/".join(map(str, f[0])) for f in FIGURES])
def test_key_figures(full_results, path, expected, rel):
    assert _at(full_results, path) == pytest.approx(expected, rel=rel)
