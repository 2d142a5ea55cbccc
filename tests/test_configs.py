"""The shipped parameter files are the generator's output and meet the design's requirements.

* ``tools/make_configs.py --check`` -- the one design procedure run again
  (offline identification of both presets, the loop search) -- finds
  ``config/*.yaml``, ``config/*.identification.json`` and
  ``phaser_ros/ros/defaults.py`` equal *by meaning* to what it writes: the
  same words, keys and structure, every number within a relative 1e-9
  (another CPU or BLAS moves the last digits; CI fails on a hand edit or a
  stale file); when the generation's stamp shows every input module and
  output byte-identical to the last generation's, the rerun is skipped (and
  a stamp with one output's digest changed is not current, and says why);
* each shipped controller section loads as a ``ControllerConfig``, equals
  ``defaults.CONTROLLER`` for the default preset, has a true integrator
  (``integral_leak_hz`` 0 < ``integral_hz``) and the margins written in its
  comments meet GM >= 6 dB, PM >= 45 deg, Ms <= 2, also for a live switch to
  the other phaser modes.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from phaser_ros.core.design import ControllerConfig
from phaser_ros.ros import defaults

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("preset", ["piezo", "sma"])
def test_shipped_design_is_a_true_integrator_with_its_margins(preset):
    path = REPO / "config" / f"{preset}.yaml"
    text = path.read_text()
    cfg = ControllerConfig.from_ros_params(yaml.safe_load(text))
    assert cfg.integral_hz > 0 and cfg.integral_leak_hz == 0.0
    # runs without a model file
    assert cfg.mode in ("gain_only", "fixed", "variable", "feedforward_fixed",
                        "feedforward_variable")

    def note(key):
        m = re.search(rf"^# {key}: (.+)$", text, re.M)
        assert m, key
        return m.group(1)

    assert float(note("gain_margin_db")) >= 6.0 - 1e-6
    assert float(note("phase_margin_deg")) >= 45.0 - 1e-6
    assert float(note("sensitivity_peak")) <= 2.0 + 1e-6
    for mode in ("gain_only", "fixed", "variable"):
        gm, pm, ms = (float(v) for v in re.findall(r"[-\d.]+(?= dB| deg|$)",
                                                   note(f"margins_if_mode_{mode}")))
        assert gm >= 6.0 - 0.01 and pm >= 45.0 - 0.1 and ms <= 2.0 + 1e-3, (mode, gm, pm, ms)
    if preset == defaults.PRESET:
        assert cfg == ControllerConfig.from_ros_params(dict(defaults.CONTROLLER))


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
    moved = make_configs.compare_texts(text, _perturb_number(text, "loop_gain", 1 + 1e-6))
    assert len(moved) == 1 and "beyond rtol" in moved[0], moved
    # a changed word (the mode), a lost line, an exact repr'd value off by its last digit's unit
    other = re.sub(r'^(\s*mode: )"(\w+)"', r'\1"gain_only"', text, count=1, flags=re.M)
    assert other != text and make_configs.compare_texts(text, other)
    assert make_configs.compare_texts(text, text.replace("\n", "\n", 1)[:-1] + "x: 1\n")
    assert not make_configs.numbers_close("0.5", "0.6")
    # rounded figures in comments may flip their last printed digit, not more
    assert make_configs.compare_texts("# M 0.0024289", "# M 0.002429") == []
    assert make_configs.compare_texts("# M 0.0024289", "# M 0.0024299")
    json_text = (REPO / "config" / "sma.identification.json").read_text()
    assert make_configs.compare_texts(json_text, json_text) == []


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
