#!/usr/bin/env python3
"""Write the test sample bag ``tests/data/sample_bag`` (deterministic, < 200 kB).

A 1.3 s run of the phase-control loop, simulated offline with the project's
core at 1 kHz (piezo transducer preset, the controller node's default
configuration, one sample of loop delay as on hardware), driven by a 4 Hz
sine setpoint of amplitude 2 that starts at its minimum, stored as the nodes
would publish it and ``phaser-ros record`` would store it:

* ``/controller_state`` (``msg_defs/ControllerState``, every cycle),
* ``/setpoint`` (``std_msgs/Float64``) and ``/displacement``
  (``msg_defs/StampedScalar``, stamped half a cycle later, as the actuator's
  own loop does),
* ``/hysteresis_metrics`` (``msg_defs/HysteresisMetrics``): what the monitor
  publishes for ``reference`` -> ``feedback`` -- computed with the
  monitor's own :class:`~phaser_ros.core.measures.LoopMeasureAccumulator`
  and parameter defaults (samples timed by their header stamps, dead band 0,
  100 points, sample_rate_hz 1000).

Messages are CDR-serialized with rosbags (the same bytes rclpy publishes,
checked by tests/test_bag_record.py), stamped at a fixed start time, with the
QoS profiles the real publishers offer (as the graph reports them:
``history: unknown``, infinite durations).  MCAP with zstd-compressed chunks
(``--storage-preset-profile zstd_fast``) keeps it small.

Usage: ``.venv/bin/python tools/make_sample_bag.py [OUT_DIR]`` (default
``tests/data/sample_bag``; an existing bag there is replaced).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from phaser_ros.bag.io import BagWriter, make_typestore  # noqa: E402

START_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z
FS_HZ = 1000.0
DURATION_S = 1.3
AMPLITUDE = 2.0
FREQ_HZ = 4.0
INFINITE = (9223372036, 854775807)


def _qos(reliable: bool):
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    inf = QosTime(*INFINITE)
    return [Qos(QosHistory.UNKNOWN, 0,
                QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
                QosDurability.VOLATILE, inf, inf, QosLiveliness.AUTOMATIC, inf, False)]


def simulate() -> dict:
    """The closed loop's samples (reference, feedback, command, angle, magnitude)."""
    from phaser_ros.core.control import simulate_closed_loop
    from phaser_ros.core.design import ControllerConfig, make_controller
    from phaser_ros.core.transducer import make_transducer
    from phaser_ros.ros import defaults

    cfg = ControllerConfig.from_ros_params(dict(defaults.CONTROLLER))
    ctrl = make_controller(cfg)
    plant = make_transducer(defaults.PRESET, fs_hz=FS_HZ, noise_std=0.0, seed=1)
    n = int(round(DURATION_S * FS_HZ))
    t = np.arange(n) / FS_HZ
    r = -AMPLITUDE * np.cos(2 * np.pi * FREQ_HZ * t)  # starts at its minimum
    out = simulate_closed_loop(ctrl, plant, r, record=True)
    out["mode"] = cfg.mode
    return out


def main(argv: list[str]) -> int:
    out_dir = Path(argv[1]) if len(argv) > 1 else REPO / "tests" / "data" / "sample_bag"
    from phaser_ros.core.measures import LoopMeasureAccumulator

    sim = simulate()
    store = make_typestore()
    T = store.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]
    State = T["msg_defs/msg/ControllerState"]
    Scalar = T["msg_defs/msg/StampedScalar"]
    Float64 = T["std_msgs/msg/Float64"]
    Metrics = T["msg_defs/msg/HysteresisMetrics"]
    ser = store.serialize_cdr

    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    w = BagWriter(out_dir, "mcap", storage_preset="zstd_fast", typestore=store)
    topics = {
        "/controller_state": ("msg_defs/msg/ControllerState", True),
        "/setpoint": ("std_msgs/msg/Float64", True),
        "/displacement": ("msg_defs/msg/StampedScalar", False),
        "/hysteresis_metrics": ("msg_defs/msg/HysteresisMetrics", True),
    }
    for name, (msgtype, reliable) in topics.items():
        w.add_topic(name, msgtype, _qos(reliable))

    acc = LoopMeasureAccumulator(FS_HZ, dead_band=0.0, n_points=100, max_loop_s=120.0)
    period_ns = int(1e9 / FS_HZ)
    r, y, u = sim["r"], sim["y"], sim["u"]
    angle, magnitude, saturated = sim["angle_deg"], sim["magnitude"], sim["saturated"]
    loops = 0
    for k in range(r.size):
        ns = START_NS + k * period_ns
        stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        hdr = Header(stamp=stamp, frame_id="")
        # receive times: the setpoint before the cycle, the state at it,
        # the plant's displacement half a period later
        w.write("/setpoint", ns - 200_000, ser(Float64(data=float(r[k])), "std_msgs/msg/Float64"))
        state = State(header=hdr, reference=float(r[k]), feedback=float(y[k]),
                      error=float(r[k] - y[k]), output=float(u[k]),
                      phaser_angle_deg=float(angle[k]), magnitude=float(magnitude[k]),
                      saturated=bool(saturated[k]), enabled=True, mode=sim["mode"],
                      cycle=k, cycle_period_us=1000.0, compute_time_us=25.0,
                      period_error_us=0.0, overruns=0, latency_us=500.0,
                      rejected_setpoints=0)
        w.write("/controller_state", ns + 50_000, ser(state, "msg_defs/msg/ControllerState"))
        dns = ns + period_ns // 2
        dstamp = Time(sec=dns // 1_000_000_000, nanosec=dns % 1_000_000_000)
        w.write("/displacement", dns + 80_000,
                ser(Scalar(header=Header(stamp=dstamp, frame_id=""), value=float(y[k])),
                    "msg_defs/msg/StampedScalar"))
        # the monitor (use_stamps): t = header stamp, s since the first sample
        res = acc.push(float(r[k]), float(y[k]), (ns - START_NS) * 1e-9)
        if res is not None:
            mns = ns + 300_000
            m = Metrics(header=Header(stamp=Time(sec=mns // 1_000_000_000,
                                                 nanosec=mns % 1_000_000_000), frame_id=""),
                        loop_index=res.index, arc_length=res.L, average_measure=res.M,
                        average_measure_normalized=res.M_normalized, amplitude=res.amplitude,
                        output_peak_to_peak=res.output_pp, period_s=res.period_s,
                        lag_deg=res.lag_deg, input_topic="/controller_state.reference",
                        output_topic="/controller_state.feedback")
            w.write("/hysteresis_metrics", mns, ser(m, "msg_defs/msg/HysteresisMetrics"))
            loops += 1
    w.close()
    size = sum(f.stat().st_size for f in out_dir.iterdir())
    print(f"wrote {out_dir}: {r.size} cycles, {loops} monitor loops, {size / 1024:.1f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
