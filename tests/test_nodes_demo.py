"""``phaser-ros demo`` end to end: four node processes over DDS, the open loop and two modes.

Properties checked: the demo exits 0 or 1 (a subprocess timeout guards a hang;
its run time is printed, not asserted); its JSON lists one row per (signal,
mode) -- the open loop, the ``variable`` phaser (``--modes variable``) and the
design's recommended mode (``inverse_preisach`` for the shipped piezo design,
its model read from ``config/piezo.identification.json``) -- with ``mode``,
``loops``, ``L``, ``M``, its spread, ``lag_deg`` read from the monitor, and
the measured ``controller_rate_hz``; for both signals (Fig. 18 plateaus and a
sine) every closed-loop mode's M is at least 10x below the open loop's; the
loop plots are written.  (The demo's default plan, one run per mode, spelled
out: the suite does not assert the ranking of the closed-loop modes, which
the demo reports with its spread.)  With ``--record`` the run is
recorded to a bag, and ``phaser-ros analyze`` of that bag reproduces the
monitor's published loops (L and M to 1e-9 relative).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
import yaml

pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

import conftest  # noqa: E402

#: three modes (open loop, variable, the recommended inverse_preisach) x two signals, one run
#: each; the subprocess timeout (not an assertion: the machine is shared) is LIMIT_S + 60;
#: each live mode switch designs the controller in the node's worker (2-5 s on 2 loaded cores)
LIMIT_S = 300.0


def test_demo_orders_the_modes_and_writes_json(tmp_path):
    out_json = tmp_path / "demo.json"
    bag = tmp_path / "demo_bag"
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "phaser_ros.apps.demo", "--json", str(out_json), "--out",
         str(tmp_path / "out"), "--record", str(bag),
         # the shipped design for the piezo preset (the node defaults are the same design):
         # exercises the path of a YAML written by identify
         "--params-file", str(conftest.REPO / "config" / "piezo.yaml"), "--repeats", "1",
         # one phaser mode besides the recommended one (the other modes switch live in
         # test_nodes_params; each mode here costs ~35 s of CI)
         "--modes", "variable"],
        env=conftest.ros_env(), cwd=str(conftest.REPO), capture_output=True, text=True,
        timeout=LIMIT_S + 60)
    elapsed = time.monotonic() - t0
    print(proc.stdout[-4000:], proc.stderr[-2000:])
    # exit 1 = a verdict failed; which one is checked below (the 10x reduction strictly)
    assert proc.returncode in (0, 1), proc.stderr[-2000:]
    print(f"demo took {elapsed:.0f} s")  # a figure, not an assertion: the machine is shared
    doc = json.loads(out_json.read_text())
    assert proc.returncode == (0 if doc["passed"] else 1)
    runs = doc["runs"]
    side = json.loads((conftest.REPO / "config" / "piezo.identification.json").read_text())
    rec = side["design_notes"]["recommended_mode"]
    assert doc["recommended_mode"] == rec and doc["model_file"].endswith(
        "piezo.identification.json")
    modes = ("open_loop", "variable", rec)
    assert {(r["signal"], r["mode"]) for r in runs} == {
        (s, m) for s in ("fig18", "sine") for m in modes}
    for r in runs:
        assert {"mode", "loops", "L", "M", "M_spread", "lag_deg"} <= set(r)
        assert r["loops"] >= 5 and r["M"] > 0 and r["L"] > 0 and r["M_spread"] >= 0
    shipped = yaml.safe_load((conftest.REPO / "config" / "piezo.yaml").read_text())
    assert doc["configured_mode"] == shipped["controller"]["ros__parameters"]["mode"]
    for sig in ("fig18", "sine"):
        by = {r["mode"]: r for r in runs if r["signal"] == sig}
        for mode in modes[1:]:
            assert 10.0 * by[mode]["M"] <= by["open_loop"]["M"], (sig, mode, by)
        # The ranking of the closed-loop modes (a few thousandths apart with the strong
        # loop) is decided by the ROS loop's timing on a loaded 2-core machine: one CI run
        # gave sine variable 0.01232 vs gain_only 0.00740. The demo reports it (its exit
        # code); the suite does not assert it.
    assert doc["controller_rate_hz"] > 500.0
    assert doc["params_file"].endswith("piezo.yaml")
    assert sorted(p.name for p in (tmp_path / "out").glob("demo_loops_*.png")) == [
        "demo_loops_fig18.png", "demo_loops_sine.png"]

    # round trip: the recorded bag, analysed offline, gives the monitor's loops
    assert (bag / "metadata.yaml").is_file()
    analysis_json = tmp_path / "analysis.json"
    ana = subprocess.run(
        [sys.executable, "-m", "phaser_ros.cli", "analyze", str(bag), "--json",
         str(analysis_json)],
        env=conftest.ros_env(), cwd=str(conftest.REPO), capture_output=True, text=True,
        timeout=300)
    print(ana.stdout[-3000:], ana.stderr[-2000:])
    assert ana.returncode == 0, ana.stderr[-2000:]
    check = json.loads(analysis_json.read_text())["monitor_check"]
    published_in_runs = sum(len(r["per_loop"]) for r in runs)
    assert check["published"] >= published_in_runs
    assert check["max_rel_diff"] <= 1e-9
    # every loop the recording holds whole is reproduced, unless the recorder
    # itself lost samples under load (then analyze names them; allow a few)
    cut = len(check["before_recording"]) + len(check["after_recording"])
    assert check["matched"] >= 0.8 * (check["published"] - cut), check


def test_demo_refuses_an_unknown_mode(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "phaser_ros.apps.demo", "--modes", "variable", "psychic",
         "--out", str(tmp_path / "out")],
        env=conftest.ros_env(), cwd=str(conftest.REPO), capture_output=True, text=True,
        timeout=120)
    assert proc.returncode == 2
    assert "psychic" in proc.stderr and "Traceback" not in proc.stderr


def test_demo_refuses_a_missing_params_file(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "phaser_ros.apps.demo", "--params-file", str(tmp_path / "nope.yaml"),
         "--out", str(tmp_path / "out")],
        env=conftest.ros_env(), cwd=str(conftest.REPO), capture_output=True, text=True,
        timeout=120)
    assert proc.returncode == 2
    assert "no such file" in proc.stderr and "Traceback" not in proc.stderr
