"""One JSON convention for every ``--json`` the package writes.

Strict JSON has no NaN or infinity: NaN (a value not measured) becomes
``null``, ``+inf``/``-inf`` (e.g. a phase margin with no crossover) the
strings ``"inf"``/``"-inf"``; numpy scalars and arrays become Python
numbers and lists, tuples lists, dict keys strings.

>>> import math, numpy as np
>>> jsonable({"M": np.float64(0.5), "gm": math.inf, "x": [math.nan, np.int64(3)]})
{'M': 0.5, 'gm': 'inf', 'x': [None, 3]}
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["jsonable"]


def jsonable(value: Any) -> Any:
    """``value`` made strict-JSON serialisable (see the module docstring)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if math.isnan(v):
            return None
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return v
    return value
