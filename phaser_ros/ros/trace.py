"""Per-cycle trace of a loop node, for offline timing analysis (off unless asked for).

With ``PHASER_ROS_TRACE_DIR`` set in its environment, a loop node (actuator,
controller, setpoint) keeps one row per cycle in preallocated arrays -- the
last ``PHASER_ROS_TRACE_ROWS`` rows (default 400 000, ~6.7 min at 1 kHz) --
and writes them at shutdown to ``<dir>/<node>_trace.npz``: one array per
field, integers (ns stamps and counters) as int64, values as float64. The hot
path is a few indexed stores into ``array`` buffers (no allocation). Unset,
:func:`from_env` returns None and the node does nothing more per cycle.

``tools/kick_attribution.py`` joins the three nodes' traces (command stamps
against the controller's publish times, displacement stamps against the
actuator's ticks, reference stamps against the controller's deadlines) and
attributes each 200 Hz ringing event to what preceded it.
"""

from __future__ import annotations

import os
from array import array
from pathlib import Path

__all__ = ["CycleTrace", "from_env", "TRACE_DIR_ENV", "TRACE_ROWS_ENV"]

TRACE_DIR_ENV = "PHASER_ROS_TRACE_DIR"
TRACE_ROWS_ENV = "PHASER_ROS_TRACE_ROWS"


class CycleTrace:
    """Rows of ``int_fields`` (int64) and ``float_fields`` (float64), a ring of ``rows``."""

    def __init__(self, int_fields: tuple[str, ...], float_fields: tuple[str, ...],
                 rows: int = 400_000) -> None:
        if rows < 1:
            raise ValueError(f"rows must be >= 1, got {rows!r}")
        self.int_fields = tuple(int_fields)
        self.float_fields = tuple(float_fields)
        self.rows = int(rows)
        self._ni = len(self.int_fields)
        self._nf = len(self.float_fields)
        self._ints = array("q", bytes(8 * self._ni * self.rows))
        self._floats = array("d", bytes(8 * self._nf * self.rows))
        self.count = 0

    def add(self, ints, floats) -> None:
        """One row: ``ints`` and ``floats`` in field order (sequences of the right length)."""
        i = self.count % self.rows
        self._ints[i * self._ni:(i + 1) * self._ni] = array("q", ints)
        self._floats[i * self._nf:(i + 1) * self._nf] = array("d", floats)
        self.count += 1

    def arrays(self) -> dict:
        """The rows kept, oldest first, one numpy array per field."""
        import numpy as np

        n = min(self.count, self.rows)
        ints = np.frombuffer(self._ints, dtype=np.int64).reshape(self.rows, self._ni)
        floats = np.frombuffer(self._floats, dtype=np.float64).reshape(self.rows, self._nf)
        if self.count > self.rows:  # wrapped: oldest at the write position
            start = self.count % self.rows
            order = np.r_[start:self.rows, 0:start]
        else:
            order = np.arange(n)
        out = {f: ints[order, j].copy() for j, f in enumerate(self.int_fields)}
        out.update({f: floats[order, j].copy() for j, f in enumerate(self.float_fields)})
        return out

    def save(self, path: Path) -> Path:
        import numpy as np

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **self.arrays())
        return path


def from_env(int_fields, float_fields, environ=None) -> tuple[CycleTrace | None, Path | None]:
    """A trace and the directory to save it in if ``PHASER_ROS_TRACE_DIR`` is set, else Nones."""
    env = os.environ if environ is None else environ
    d = env.get(TRACE_DIR_ENV, "")
    if not d:
        return None, None
    rows = int(env.get(TRACE_ROWS_ENV, "400000"))
    return CycleTrace(int_fields, float_fields, rows), Path(d)
