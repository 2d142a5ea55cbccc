"""Rewrite build-machine paths in the ROS wheels' CMake files to this venv's.

The ROS 2 Jazzy wheels were built under ``/opt/python/cp311-cp311``; their
exported CMake targets (``*Export.cmake``) name that prefix's Python include
directory and numpy's include directory as ``INTERFACE_INCLUDE_DIRECTORIES``.
CMake's generate step fails on missing include paths, so building an
interface package against the wheels needs them pointed at real directories.

Only files inside the venv (``sys.prefix``) are touched.  The rewrite is
idempotent: a second run finds nothing to change.

Usage: ``.venv/bin/python tools/fix_cmake_paths.py``
"""

from __future__ import annotations

import os
import sys
import sysconfig
from pathlib import Path

import numpy

BUILD_PREFIX = "/opt/python/cp311-cp311"


def replacements() -> list[tuple[str, str]]:
    """Return (old, new) pairs, most specific first."""
    py_include = sysconfig.get_paths()["include"]
    np_include = numpy.get_include()
    site = sysconfig.get_paths()["purelib"]
    for path in (py_include, np_include):
        if not os.path.isdir(path):
            raise FileNotFoundError(f"include directory {path!r} does not exist")
    return [
        (f"{BUILD_PREFIX}/lib/python3.11/site-packages/numpy/_core/include", np_include),
        (f"{BUILD_PREFIX}/include/python3.11", py_include),
        (f"{BUILD_PREFIX}/lib/python3.11/site-packages", site),
    ]


def main() -> int:
    prefix = Path(sys.prefix)
    if prefix == Path(sys.base_prefix):
        print("fix_cmake_paths: refusing to run outside a venv", file=sys.stderr)
        return 2
    pairs = replacements()
    changed = 0
    for root in (prefix / "share", prefix / "lib" / "cmake"):
        if not root.is_dir():
            continue
        for path in root.rglob("*.cmake"):
            try:
                text = path.read_text()
            except (UnicodeDecodeError, OSError):
                continue
            if BUILD_PREFIX not in text:
                continue
            new = text
            for old, repl in pairs:
                new = new.replace(old, repl)
            if new != text:
                path.write_text(new)
                changed += 1
    left = []
    for root in (prefix / "share", prefix / "lib" / "cmake"):
        if root.is_dir():
            left += [p for p in root.rglob("*.cmake") if BUILD_PREFIX in p.read_text(errors="replace")]
    print(f"fix_cmake_paths: rewrote {changed} file(s); {len(left)} still name {BUILD_PREFIX}")
    for p in left:
        print(f"  {p}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
