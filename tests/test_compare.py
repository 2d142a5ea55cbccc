"""Tests of ``phaser-ros compare`` (phaser_ros.compare).

Properties checked:

* the test plan: references ``g(A) A`` capped at 90 % of the output half
  range, equal ones merged, the Fig. 18 plateaus decreasing in amplitude and
  increasing in frequency, the extra cells (beyond the identified range, at
  the band edge) outside eq. 22;
* one design for all: the four controllers share loop gain, integral action,
  roll-off and limits; only the feed-forward / phaser differ;
* the summary is eq. 22 (the mean over the grid) of the per-cell means;
  ``--json`` writes ``controllers`` with ``name, M, M_normalized, L,
  max_error`` for the four;
* the findings the README reports, on the reduced piezo plan: the variable
  phaser beats the fixed one, which beats gain_only, in every cell; the
  inverse-Preisach feed-forward has the lowest eq. 22 M inside the
  identified range; beyond it the variable phaser beats the inverse;
* ``--config`` runs an ``identify`` YAML with its identification file
  (Preisach model and response from it, preset from the YAML's note).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from phaser_ros import compare as C
from phaser_ros import identify as I
from phaser_ros.core.identification import FrequencyResponse


@pytest.fixture(scope="module")
def piezo_quick():
    setup = C.prepare("piezo", quick=True)
    results = C.run_comparison(setup["plant"], setup["config"], setup["model"], setup["plan"])
    return setup, results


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


def test_one_design_for_all(piezo_quick):
    setup, _ = piezo_quick
    ctls = C.make_controllers(setup["config"], setup["model"])
    assert set(ctls) == set(C.CONTROLLERS)
    for attr in ("loop_gain", "integral_hz", "integral_leak_hz", "rolloff_hz", "command_limits"):
        assert len({repr(getattr(c, attr)) for c in ctls.values()}) == 1, attr
    assert ctls["inverse_preisach"].feedforward_gain == 0.0
    assert ctls["gain_only"].feedforward_gain == setup["config"].feedforward_gain


def test_summary_is_eq22_and_keys(piezo_quick):
    _, res = piezo_quick
    names = [c["name"] for c in res["controllers"]]
    assert names == list(C.CONTROLLERS)
    for c in res["controllers"]:
        assert {"name", "M", "M_normalized", "L", "max_error"} <= set(c)
        cells = [cell[c["name"]]["M"] for cell in res["cells"]]
        assert c["M"] == pytest.approx(np.mean(cells), rel=1e-12)
        assert c["max_error"] >= max(cell[c["name"]]["max_error"] for cell in res["cells"])


def test_findings_reduced_piezo_plan(piezo_quick):
    """What the README's table shows, on the reduced plan (each cell, not only on average)."""
    _, res = piezo_quick
    for cell in res["cells"]:
        assert cell["variable"]["M"] <= 1.001 * cell["fixed"]["M"] < cell["gain_only"]["M"]
    by = {c["name"]: c for c in res["controllers"]}
    assert by["inverse_preisach"]["M"] < by["variable"]["M"] < by["fixed"]["M"] < by["gain_only"]["M"]
    beyond = res["extra"][0]
    assert beyond["variable"]["M"] < beyond["inverse_preisach"]["M"]
    text = "\n".join(C.verdict(res))
    assert "lowest eq. 22 M: inverse_preisach" in text
    assert "beyond range" in text


def test_main_json_and_plots(tmp_path):
    js = tmp_path / "cmp.json"
    assert C.main(["--preset", "piezo", "--quick", "--json", str(js), "--plots", str(tmp_path)]) == 0
    data = json.loads(js.read_text())
    assert [c["name"] for c in data["controllers"]] == list(C.CONTROLLERS)
    for c in data["controllers"]:
        assert all(isinstance(c[k], float) for k in ("M", "M_normalized", "L", "max_error"))
    assert (tmp_path / "compare_piezo_M.png").exists()
    assert (tmp_path / "compare_piezo_error_loops.png").exists()


def test_config_from_identify(tmp_path, capsys):
    out = tmp_path / "act.yaml"
    assert I.main(["--offline", "piezo", "--amplitudes", "0.5", "1.0", "2.0", "--frequencies",
                   "0.5", "1.0", "--band-hz", "0.1", "10", "--margin-amplitudes", "1.0", "5.0",
                   "--margin-frequencies", "20", "100", "200", "300", "450", "--out",
                   str(out)]) == 0
    setup = C.prepare(None, str(out))
    assert setup["preset"] == "piezo"
    assert setup["source"].startswith("identification file")
    assert setup["config"].loop_gain == pytest.approx(
        json.loads(out.with_suffix(".identification.json").read_text())["config"]["loop_gain"])
    assert C.main(["--config", str(out), "--quick"]) == 0
    assert "inverse_preisach" in capsys.readouterr().out
