"""The shipped parameter files are the generator's output and meet the design's requirements.

* ``tools/make_configs.py --check`` -- the one design procedure run again
  (offline identification of both presets, the loop search) -- finds
  ``config/*.yaml``, ``config/*.identification.json`` and
  ``phaser_ros/ros/defaults.py`` equal to what it writes (CI fails on a hand
  edit or a stale file); when the generation's stamp shows every input
  module and output byte-identical to the last generation's, the rerun is
  skipped (and a stamp with one output's digest changed is not current);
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
    """``tools/make_configs.py --check`` (about 2 minutes: both presets identified and designed)."""
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "make_configs.py"), "--check"],
                          cwd=str(REPO), capture_output=True, text=True, timeout=900)
    print(proc.stdout[-3000:], proc.stderr[-3000:])
    assert proc.returncode == 0, proc.stdout[-2000:]
    assert proc.stdout.count("same: ") == 5 and "differs" not in proc.stdout


def test_make_configs_stamp_names_the_design_code_and_refuses_a_changed_output(tmp_path,
                                                                              monkeypatch):
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("make_configs",
                                                  REPO / "tools" / "make_configs.py")
    mc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mc)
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
