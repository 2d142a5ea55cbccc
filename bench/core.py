#!/usr/bin/env python3
"""Micro-benchmarks of the numerical core: thin wrapper of ``phaser-ros bench core``.

Run ``python bench/core.py [--json FILE] [--quick]`` from a checkout; the
benchmarks themselves live in :mod:`phaser_ros.apps.bench.core`.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from phaser_ros.apps.bench.core import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
