"""Tests of ``phaser-ros compare`` (phaser_ros.apps.compare).

Properties checked:

* the test plan: references ``g(A) A`` capped at 90 % of the output half
  range, equal ones merged, the Fig. 18 plateaus decreasing in amplitude and
  increasing in frequency, the extra cells (beyond the identified range, at
  the band edge) outside eq. 22;
* each row its own design by the one procedure: ``pi`` is the procedure's
  loop without phaser or model, ``gain_only`` the variable design's loop
  without its phaser, the inverse rows have no static feed-forward; every
  design meets GM >= 6 dB, PM >= 45 deg, Ms <= 2;
* the summary is eq. 22 (the mean over the grid) of the per-cell means;
  ``--json`` writes ``controllers`` with ``name, M, M_normalized, L,
  max_error`` for every row;
* the findings docs/identify-and-compare.md reports, on the reduced piezo plan: every
  closed-loop row is at least 10x below the open loop; the variable phaser
  beats the same loop without it (gain_only); an inverse-Preisach row has the
  lowest eq. 22 M;
* the robustness section: the changed plants are what they say (more
  hysteresis weight -> wider open-loop loops) and every design runs on them;
* ``--config`` runs an ``identify`` YAML with its identification file
  (Preisach model and response from it, preset from the YAML's note), and
  the shipped ``config/piezo.yaml`` (a file for the whole graph, with the
  node's own parameters) as the controller node takes it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from phaser_ros.apps import compare as C
from phaser_ros.apps import identify as I
from phaser_ros.core.identification import FrequencyResponse


@pytest.fixture(scope="module")
def piezo_quick():
    setup = C.prepare("piezo", quick=True)
    results = C.run_comparison(setup["plant"], setup["config"], setup["model"], setup["plan"])
    return setup, results


@pytest.mark.slow
def test_plan_references_and_fig18(piezo_quick):
    setup, _ = piezo_quick
    plan = setup["plan"]
    refs = sorted({c["reference_amplitude"] for c in plan.cells})
    assert len(refs) == 3 and refs[0] < refs[1] < refs[2]
    f18 = plan.fig18
    assert f18["amplitudes"] == sorted(refs, reverse=True)
    assert np.all(np.diff(f18["frequencies_hz"]) > 0)
    labels = [c["label"] for c in plan.extra]
    assert labels == ["beyond range", "band edge"]
    assert plan.extra[0]["reference_amplitude"] > 1.05 * refs[-1]


def test_plan_caps_and_merges_saturated_references():
    """An output that saturates: references capped at 90 % of the half range, merged."""
    resp = FrequencyResponse(np.array([0.5, 1.0, 2.0]), np.array([0.1, 1.0]),
                               np.array([[1.0, 1.0], [1.0, 1.0], [0.8, 0.8]]),
                               np.zeros((3, 2)), 100.0)
    plan = C.test_plan(resp, (0.1, 1.0), [0.1], 100.0, output_range=(-1.2, 0.8), periods=3)
    assert plan.centre == pytest.approx(-0.2)
    assert [c["reference_amplitude"] for c in plan.cells] == pytest.approx([0.5, 0.9])
    with pytest.raises(ValueError, match="periods"):
        C.test_plan(resp, (0.1, 1.0), [0.1], 100.0, output_range=(-1, 1), periods=1)


@pytest.mark.slow
def test_each_row_its_own_design(piezo_quick):
    setup, _ = piezo_quick
    cfg = setup["config"]
    ctls = C.make_controllers(cfg, setup["model"])
    assert set(ctls) == set(C.CONTROLLERS)
    assert ctls["pi"].phaser is None and ctls["gain_only"].phaser is None
    assert ctls["gain_only"].loop_gain == cfg["variable"].loop_gain  # the variable loop, no phaser
    for name in ("inverse_preisach", "inverse_preisach_fixed", "inverse_preisach_variable"):
        assert ctls[name].feedforward_gain == 0.0
    assert ctls["inverse_preisach"].phaser is None and ctls["inverse_preisach_fixed"].phaser
    for name, c in cfg.items():
        n = c.notes
        assert n["gain_margin_db"] >= 6.0 - 1e-6, name
        assert n["phase_margin_deg"] >= 45.0 - 1e-6, name
        assert n["sensitivity_peak"] <= 2.0 + 1e-6, name
        assert c.integral_hz > 0 and c.integral_leak_hz == 0.0, name  # a true integrator


@pytest.mark.slow
def test_summary_is_eq22_and_keys(piezo_quick):
    _, res = piezo_quick
    names = [c["name"] for c in res["controllers"]]
    assert names == list(C.CONTROLLERS)
    for c in res["controllers"]:
        assert {"name", "M", "M_normalized", "L", "max_error"} <= set(c)
        cells = [cell[c["name"]]["M"] for cell in res["cells"]]
        assert c["M"] == pytest.approx(np.mean(cells), rel=1e-12)
        assert c["max_error"] >= max(cell[c["name"]]["max_error"] for cell in res["cells"])


@pytest.mark.slow
def test_findings_reduced_piezo_plan(piezo_quick):
    """What the table of docs/identify-and-compare.md shows, on the reduced plan."""
    from phaser_ros.core.measures import loop_measures
    from phaser_ros.core.signals import sine

    setup, res = piezo_quick
    by = {c["name"]: c for c in res["controllers"]}
    # open loop over the same cells: u = kff r (no feedback)
    plant, fs = setup["plant"], setup["plan"].fs_hz
    kff = setup["config"]["variable"].feedforward_gain
    m_ol = []
    for cell in setup["plan"].cells:
        f = cell["frequency_hz"]
        _, r = sine(cell["reference_amplitude"], f, cell["periods"] / f, fs,
                    offset=setup["plan"].centre)
        plant.reset()
        y = plant.simulate(kff * r)
        m_ol.append(np.mean([lp.M for lp in loop_measures(r, y, fs) if lp.start >= 1.5 * fs / f]))
    for name, c in by.items():
        assert c["M"] * 10.0 <= np.mean(m_ol), name
    # the same loop with and without its phaser: the phaser in tandem lowers M
    assert by["variable"]["M"] < by["gain_only"]["M"]
    lowest = min(by.values(), key=lambda c: c["M"])["name"]
    assert lowest.startswith("inverse_preisach")
    text = "\n".join(C.verdict(res))
    assert f"lowest eq. 22 M: {lowest}" in text
    assert "beyond range" in text


@pytest.mark.slow
def test_robustness_plants_and_section(piezo_quick):
    from phaser_ros.core.signals import sine

    setup, _ = piezo_quick
    plants = dict(C.changed_plants("piezo"))
    assert list(plants) == ["nominal", "hysteresis weight +20 %", "hysteresis weight -20 %",
                            "coercivity +15 %", "coercivity -15 %", "gain -10 %",
                            "resonance -10 %", "sensor noise"]
    _, u = sine(2.0, 1.0, 2.0, 1000.0)

    def width(p):
        p.reset()
        y = p.simulate(u)[1000:]
        return float(np.ptp(y - 1.1 * u[1000:]))

    assert width(plants["hysteresis weight +20 %"]) > width(plants["nominal"]) > width(
        plants["hysteresis weight -20 %"])
    plan = setup["plan"]
    small = C.TestPlan(plan.fs_hz, plan.cells[:1], plan.centre, plan.fig18, ())
    rob = C.run_robustness("piezo", setup["config"], setup["model"], small,
                           controllers=("pi", "variable", "inverse_preisach"))
    assert list(rob) == list(plants)
    for row in rob.values():
        assert all(np.isfinite(v["M"]) for v in row.values())
    assert "robustness" in C.format_robustness(rob)


@pytest.mark.slow
def test_main_json_and_plots(tmp_path, piezo_quick, monkeypatch):
    setup, _ = piezo_quick
    monkeypatch.setattr(C, "prepare", lambda *a, **k: setup)  # the fixture's identification
    js = tmp_path / "cmp.json"
    assert C.main(["--preset", "piezo", "--quick", "--json", str(js), "--plots", str(tmp_path)]) == 0
    data = json.loads(js.read_text())
    assert [c["name"] for c in data["controllers"]] == list(C.CONTROLLERS)
    for c in data["controllers"]:
        assert all(isinstance(c[k], float) for k in ("M", "M_normalized", "L", "max_error"))
    assert (tmp_path / "compare_piezo_M.png").exists()
    assert (tmp_path / "compare_piezo_error_loops.png").exists()
    assert (tmp_path / "compare_piezo_fig18_error.png").exists()


@pytest.mark.slow
def test_config_from_identify(tmp_path, capsys):
    out = tmp_path / "act.yaml"
    assert I.main(["--offline", "piezo", "--amplitudes", "0.5", "1.0", "2.0", "--frequencies",
                   "0.5", "1.0", "--band-hz", "0.1", "10", "--margin-amplitudes", "1.0", "5.0",
                   "--margin-frequencies", "20", "100", "200", "300", "450", "--out",
                   str(out)]) == 0
    setup = C.prepare(None, str(out))
    assert setup["preset"] == "piezo"
    assert setup["source"].startswith("identification file")
    cfg = setup["config"]["variable"]
    assert cfg.loop_gain == pytest.approx(
        json.loads(out.with_suffix(".identification.json").read_text())["config"]["loop_gain"])
    assert C.main(["--config", str(out), "--quick"]) == 0
    assert "inverse_preisach" in capsys.readouterr().out


@pytest.mark.parametrize("preset", ["piezo", "sma"])
def test_config_is_any_params_file_the_node_takes(preset, tmp_path):
    """The shipped config/<preset>.yaml (four nodes, the node's own parameters) is accepted;
    identify's --params-file reads the driver limit and rate from it."""
    from pathlib import Path

    import yaml

    shipped = Path(__file__).resolve().parent.parent / "config" / f"{preset}.yaml"
    cfg, found = C.read_config(str(shipped))
    assert found == preset  # from the actuator section
    doc = yaml.safe_load(shipped.read_text())["controller"]["ros__parameters"]
    assert cfg.loop_gain == doc["loop_gain"] and cfg.mode == doc["mode"]
    assert I._read_params_file(str(shipped)) == cfg
    bad = tmp_path / "bad.yaml"
    bad.write_text("controller:\n  ros__parameters:\n    rate_hz: 1000.0\n    gain_kp: 1.0\n")
    with pytest.raises(ValueError, match="gain_kp"):
        C.read_config(str(bad))
