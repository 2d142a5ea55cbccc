"""The shipped parameter files are the generator's output and meet the design's requirements.

* ``tools/make_configs.py --check`` -- the one design procedure run again
  (offline identification of both presets, the loop search) -- finds
  ``config/*.yaml``, ``config/*.identification.json`` and
  ``phaser_ros/ros/defaults.py`` equal *by meaning* to what it writes: the
  same words, keys and structure, every number within a relative 1e-6
  (another CPU or BLAS moves the last digits; CI fails on a hand edit or a
  stale file); when the generation's stamp shows every input module and
  output byte-identical to the last generation's, the rerun is skipped (and
  a stamp with one output's digest changed is not current, and says why);
* each shipped controller section loads as a ``ControllerConfig``, equals
  ``defaults.CONTROLLER`` for the default preset, has a true integrator
  (``integral_leak_hz`` 0 < ``integral_hz``) and the margins computed here
  from it and its identification (not read from the comments the generator
  wrote) meet GM >= 6 dB, PM >= 45 deg, Ms <= 2, also for a live switch to
  the other phaser modes (and twice its loop gain fails that check).

"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from phaser_ros.core import loop_design as ld
from phaser_ros.core.actuator_id import ROS_EXTRA_DELAY_S, response_from_dict
from phaser_ros.core.design import ControllerConfig, loop_margins, make_controller

from phaser_ros.ros import defaults

REPO = Path(__file__).resolve().parent.parent


#: the live-switchable phasers: the shipped loop must keep its margins with each
SWITCH_MODES = ("gain_only", "fixed", "variable")


def _worst_margins(cfg: ControllerConfig, ident: dict, mode: str) -> tuple[float, float, float]:
    """Worst GM (dB), PM (deg), Ms of ``cfg``'s loop run in ``mode``, computed here.

    The plant: every row of the shipped identification (``response`` and the
    margin runs' ``loop_response``, completed by :func:`loop_design.margin_rows`)
    and the same rows with the resonance moved -10 % and +10 %
    (:func:`loop_design.drifted_rows`, if it has a resonance); the loop delay one period plus the ROS
    allowance; the controller's own frequency response (every table amplitude of
    a variable phaser); the margins of each loop by :func:`design.loop_margins`.
    """
    fs = cfg.rate_hz
    grid = np.geomspace(cfg.band_hz[0] / 3.0, 0.499 * fs, 500)
    responses = [response_from_dict(ident["response"]), response_from_dict(ident["loop_response"])]
    rows, _ = ld.margin_rows(responses, grid)
    peak = max(rows, key=lambda r: float(np.max(np.abs(r))))
    res = ld.resonance([peak], grid)
    if res is not None:  # (the SMA's identified plant has none)
        rows = rows + ld.drifted_rows(rows, grid, 0.3 * res[0])
    delay = ld.loop_delay(grid, fs, ROS_EXTRA_DELAY_S)
    ctl = make_controller(cfg, mode=mode)
    phasers = ([ctl.frequency_response(grid, a) for a in cfg.table_amplitudes]
               if mode == "variable" else [ctl.frequency_response(grid)])
    gm = pm = math.inf
    ms = 0.0
    for c in phasers:
        for row in rows:
            m = loop_margins(c * row * delay, grid)
            gm = min(gm, 20 * math.log10(m["gain_margin"]) if math.isfinite(m["gain_margin"])
                     else math.inf)
            pm, ms = min(pm, m["phase_margin_deg"]), max(ms, m["sensitivity_peak"])
    return gm, pm, ms


def _meets(gm: float, pm: float, ms: float) -> bool:
    """GM >= 6 dB, PM >= 45 deg, Ms <= 2 (within the last digits the design search leaves)."""
    return gm >= 6.0 - 0.01 and pm >= 45.0 - 0.1 and ms <= 2.0 + 1e-3


@pytest.mark.parametrize("preset", ["piezo", "sma"])
def test_shipped_design_is_a_true_integrator_with_its_margins(preset):
    """The margins computed here from the shipped YAML and identification (not read from the
    comments the generator wrote) meet the requirements in the shipped mode and in each
    live-switchable phaser mode; the same check refuses the loop at twice its gain."""
    path = REPO / "config" / f"{preset}.yaml"
    cfg = ControllerConfig.from_ros_params(yaml.safe_load(path.read_text()))
    ident = json.loads((REPO / "config" / f"{preset}.identification.json").read_text())
    assert cfg.integral_hz > 0 and cfg.integral_leak_hz == 0.0
    # runs without a model file
    assert cfg.mode in ("gain_only", "fixed", "variable", "feedforward_fixed",
                        "feedforward_variable")
    for mode in dict.fromkeys((cfg.mode, *SWITCH_MODES)):
        gm, pm, ms = _worst_margins(cfg, ident, mode)
        print(f"{preset} {mode}: GM {gm:.2f} dB, PM {pm:.1f} deg, Ms {ms:.3f}")
        assert _meets(gm, pm, ms), (mode, gm, pm, ms)
    # the check has teeth: the loop at twice its gain (-6 dB of gain margin) fails it
    doubled = dataclasses.replace(cfg, loop_gain=2.0 * cfg.loop_gain)
    assert not _meets(*_worst_margins(doubled, ident, cfg.mode))
    if preset == defaults.PRESET:
        # by meaning: the two files print the same design with their own last digits
        assert _config_differences(cfg, ControllerConfig.from_ros_params(
            dict(defaults.CONTROLLER))) == {}


def _config_differences(a, b, rtol: float = 1e-9) -> dict:
    """The fields in which two ControllerConfigs differ (numbers: beyond ``rtol``)."""
    out = {}
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool)
                      for v in np.ravel(np.asarray([x, y], dtype=object)))
        if numeric and np.shape(x) == np.shape(y):
            same = np.allclose(np.asarray(x, float), np.asarray(y, float), rtol=rtol, atol=0.0)
        else:
            same = x == y
        if not same:
            out[f.name] = (x, y)
    return out


def test_shipped_files_equal_the_generator_output():
    """``tools/make_configs.py --check``: about 2 minutes when the stamp is stale (both
    presets identified and designed), instant when it is current."""
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "make_configs.py"), "--check"],
                          cwd=str(REPO), capture_output=True, text=True, timeout=900)
    print(proc.stdout[-3000:], proc.stderr[-3000:])
    assert proc.returncode == 0, proc.stdout[-2000:]
    assert proc.stdout.count("same: ") == 5 and "differs" not in proc.stdout


@pytest.fixture(scope="module")
def make_configs():
    """``tools/make_configs.py`` imported as a module (a script, not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_configs",
                                                  REPO / "tools" / "make_configs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_make_configs_doctests(make_configs):
    import doctest

    result = doctest.testmod(make_configs)
    assert result.attempted >= 8 and result.failed == 0, result


def _perturb_number(text: str, key: str, factor: float) -> str:
    m = re.search(rf"^(\s*{key}: )([-\d.e]+)\b", text, re.M)
    assert m, key
    value = repr(float(m.group(2)) * factor)
    return text[:m.start(2)] + value + text[m.end(2):]


def test_comparison_by_meaning_tolerates_last_digits_and_catches_real_changes(make_configs):
    text = (REPO / "config" / "piezo.yaml").read_text()
    assert make_configs.compare_texts(text, text) == []
    # another CPU: the last digits of every design number move (about 1e-15 relative)
    assert make_configs.compare_texts(text, _perturb_number(text, "loop_gain", 1 + 3e-15)) == []
    assert make_configs.compare_texts(text, _perturb_number(text, "notch_hz", 1 - 2e-15)) == []
    # a design that moved: beyond the tolerance, named by its line
    assert make_configs.compare_texts(text, _perturb_number(text, "loop_gain", 1 + 1e-8)) == []
    moved = make_configs.compare_texts(text, _perturb_number(text, "loop_gain", 1 + 1e-4))
    assert len(moved) == 1 and "beyond rtol" in moved[0], moved
    # a changed word (the mode), a lost line, an exact repr'd value off by its last digit's unit
    other = re.sub(r'^(\s*mode: )"(\w+)"', r'\1"gain_only"', text, count=1, flags=re.M)
    assert other != text and make_configs.compare_texts(text, other)
    assert make_configs.compare_texts(text, text.replace("\n", "\n", 1)[:-1] + "x: 1\n")
    assert not make_configs.numbers_close("0.5", "0.6")
    # rounded figures in comments may flip their last printed digit, not more
    assert make_configs.compare_texts("# M 0.0024289", "# M 0.002429") == []
    assert make_configs.compare_texts("# M 0.0024289", "# M 0.0024299")


def test_json_comparison_ignores_the_phase_of_a_zero_response_only(make_configs):
    import json

    text = (REPO / "config" / "sma.identification.json").read_text()
    assert make_configs.compare_json(text, text) == []
    tree = json.loads(text)
    seg = next(s for s in tree["segments"] if s["gain"] < 1e-12)  # output held at saturation
    live = next(s for s in tree["segments"] if s["gain"] > 0.1)
    seg["phase_deg"] += 180.0
    seg["phase_std_deg"] *= 0.5
    assert make_configs.compare_json(text, json.dumps(tree, indent=1)) == []
    live["phase_deg"] += 0.01
    diffs = make_configs.compare_json(text, json.dumps(tree, indent=1))
    assert len(diffs) == 1 and diffs[0].startswith("$.segments[") and "phase_deg" in diffs[0]
    live["phase_deg"] -= 0.01
    tree["config"]["mode"] = "fixed" if tree["config"]["mode"] != "fixed" else "variable"
    assert make_configs.compare_json(text, json.dumps(tree, indent=1))
    assert make_configs.compare_json(text, "{not json")[0].startswith("not JSON")


def test_stale_stamp_says_why(make_configs, tmp_path, monkeypatch):
    import json

    stamp = json.loads(make_configs.STAMP.read_text())
    stamp["inputs"]["phaser_ros/core/design.py"] = "0" * 64
    bad = tmp_path / "stamp.json"
    bad.write_text(json.dumps(stamp))
    monkeypatch.setattr(make_configs, "STAMP", bad)
    why = make_configs.stamp_staleness()
    assert "phaser_ros/core/design.py changed" in why, why
    bad.write_text("{not json")
    assert make_configs.stamp_staleness()[0].startswith("stamp.json unreadable")


def test_make_configs_stamp_names_the_design_code_and_refuses_a_changed_output(
        make_configs, tmp_path, monkeypatch):
    import json

    mc = make_configs
    stamp = json.loads(mc.STAMP.read_text())
    for module in ("phaser_ros/core/design.py", "phaser_ros/core/loop_design.py",
                   "phaser_ros/core/control.py", "tools/make_configs.py"):
        assert module in stamp["inputs"], module
    assert set(stamp["outputs"]) == {str(p.relative_to(REPO)) for p in mc._output_paths()}
    key = sorted(stamp["outputs"])[0]
    stamp["outputs"][key] = "0" * 64
    bad = tmp_path / "stamp.json"
    bad.write_text(json.dumps(stamp))
    monkeypatch.setattr(mc, "STAMP", bad)
    assert mc.stamp_is_current() is False
    assert f"{key} changed" in mc.stamp_staleness()
