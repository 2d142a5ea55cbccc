#!/usr/bin/env python3
"""Controller loop benchmark: thin wrapper of ``phaser-ros bench loop``.

Run ``python bench/loop.py [--rate-hz 1000] [--seconds 20] [--json FILE]``
from a checkout; the benchmark lives in :mod:`phaser_ros.apps.bench.loop`.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from phaser_ros.apps.bench.loop import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
