"""An identify run as a rosbag2 bag: written by ``phaser-ros identify --save-bag``
(:func:`write_bag`), read back by ``--from-bag`` (:func:`read_bag`)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Sequence

import numpy as np

from ..core.actuator_id import Record, pair_samples
from ..core.excitation import LABEL_PREFIX, ExcitationPlan, ExcitationSegment, parse_label, round_rate
from ..ros.stamps import set_stamp, stamp_to_ns

__all__ = ["read_bag", "write_bag"]


def read_bag(path: str, command_topic: str = "command", displacement_topic: str = "displacement",
             applied_topic: str = "command_applied") -> tuple[ExcitationPlan | None, Record, str, list]:
    """Read an identify run from a rosbag2 bag.

    Returns ``(segments plan or None, record, displacement frame_id, notes)``;
    the plan is rebuilt from the command labels (``fs_hz`` from the
    displacement stamps), with the segments' ``t0`` from the labels.
    """
    from .io import BagError, absolute_topic, open_bag

    notes: list[str] = []
    names = {absolute_topic(command_topic): "cmd", absolute_topic(displacement_topic): "disp",
             absolute_topic(applied_topic): "app"}
    with open_bag(path) as bag:
        have = {n for n in names if n in bag.topics}
        if absolute_topic(displacement_topic) not in have:
            raise BagError(f"{path}: no {absolute_topic(displacement_topic)} in the bag (topics: "
                           f"{', '.join(sorted(bag.topics))})")
        if absolute_topic(command_topic) not in have:
            raise BagError(f"{path}: no {absolute_topic(command_topic)} in the bag (topics: "
                           f"{', '.join(sorted(bag.topics))})")
        dec = {n: bag.decoder(n) for n in have}
        disp, applied, sent = [], [], []
        segs: dict[int, tuple[ExcitationSegment, int]] = {}
        frame = ""
        for topic, ts, raw in bag.messages(sorted(have)):
            msg = dec[topic](raw)
            st = stamp_to_ns(msg.header.stamp)
            kind = names[topic]
            if kind == "disp":
                disp.append((st, ts, float(msg.data if hasattr(msg, "data") else msg.value)))
                frame = frame or msg.header.frame_id
            elif kind == "app":
                applied.append((st, float(msg.value), ts))
            else:
                lab = parse_label(msg.header.frame_id)
                seg = -1
                if lab is not None:
                    s, t0 = lab
                    segs.setdefault(s.index, (s, t0))
                    seg = s.index
                sent.append((ts, st, float(msg.value), seg))
    if not segs:
        raise BagError(f"{path}: the commands on {absolute_topic(command_topic)} carry no "
                       f"'{LABEL_PREFIX}' segment labels: not a phaser-ros identify run")
    stamps = np.array(sorted(d[0] for d in disp), dtype=float)
    fs = 1e9 / float(np.median(np.diff(stamps))) if stamps.size > 2 else math.nan
    start_ns = min(t0 for _, t0 in segs.values())
    ordered = [replace(s, t0_s=(t0 - start_ns) * 1e-9) for _, (s, t0) in sorted(segs.items())]
    if len(ordered) != max(segs) + 1:
        notes.append(f"the bag holds {len(ordered)} of {max(segs) + 1} segments (incomplete run)")
    plan_fs = round_rate(fs)
    plan = ExcitationPlan(plan_fs, tuple(ordered), (0.0, 0.0))
    rec = pair_samples(disp, applied, sent, start_ns, plan_fs, "bag")
    return plan, rec, frame, notes


def write_bag(path: str, sent: Sequence[tuple[int, int, float, int]],
              disp: Sequence[tuple[int, int, float]], applied: Sequence[tuple[int, float, int]],
              labels: dict[int, str], topics: Sequence[str], frame_id: str) -> None:
    """Write an identify run as a rosbag2 bag of ``msg_defs/StampedScalar`` (read by :func:`read_bag`).

    Rebuilt from the run's logs afterwards (serialising 1000 messages a
    second inside the callbacks would slow them down): ``sent`` (publish ns,
    target stamp ns, value, segment) with the segment's label from
    ``labels`` (rest otherwise), timed by their publication; ``disp``
    (stamp, receive, value) and ``applied`` (stamp, value, receive) with
    their stamps, timed by their reception, with the displacement's
    ``frame_id`` as received.  ``topics``: command, displacement, applied.
    """
    from rclpy.serialization import serialize_message
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    from msg_defs.msg import StampedScalar

    from .io import BagWriter, absolute_topic

    inf = QosTime(9223372036, 854775807)
    qos = Qos(QosHistory.KEEP_LAST, 1, QosReliability.BEST_EFFORT, QosDurability.VOLATILE,
              inf, inf, QosLiveliness.AUTOMATIC, inf, False)
    rows: list[tuple[int, int, bytes]] = []
    msg = StampedScalar()

    def ser(stamp: int, value: float, frame: str) -> bytes:
        set_stamp(msg.header, stamp)
        msg.header.frame_id = frame
        msg.value = float(value)
        return serialize_message(msg)

    for t_pub, target, value, seg in sent:
        rows.append((t_pub, 0, ser(target, value, labels.get(seg, f"{LABEL_PREFIX}:rest"))))
    for stamp, rx, value in disp:
        rows.append((rx, 1, ser(stamp, value, frame_id)))
    for stamp, value, rx in applied:
        rows.append((rx, 2, ser(stamp, value, frame_id)))
    rows.sort(key=lambda r: r[0])
    with BagWriter(path) as bag:
        used = {k for _, k, _ in rows}
        for k, name in enumerate(topics):
            if k in used:
                bag.add_topic(absolute_topic(name), "msg_defs/msg/StampedScalar", [qos])
        for ts, k, data in rows:
            bag.write(absolute_topic(topics[k]), ts, data)
