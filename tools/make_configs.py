#!/usr/bin/env python3
"""Write config/<preset>.yaml, config/<preset>.identification.json and phaser_ros/ros/defaults.py.

For each transducer preset: identify the simulated plant by stepped sine
(in-band amplitudes x frequencies, plus margin runs up to Nyquist, as
``phaser-ros reproduce`` does), run
the one design procedure (:func:`phaser_ros.core.actuator_id.design`, as ``identify`` and
``compare``) with the ROS loop's delay in the margins, and write a ROS 2 parameter file for the four nodes
(``ros2 run phaser_ros <node> --ros-args --params-file config/<preset>.yaml``,
or the launch file) and, beside it, the identification JSON ``phaser-ros
identify`` would write (``config/<preset>.identification.json``: response,
checks, the fitted Preisach model, the recommended design and its notes) --
the model file of the recommended ``inverse_preisach*`` mode (``-p
model_file:=config/<preset>.identification.json``; ``phaser-ros demo`` passes
it). The controller node's built-in defaults (:mod:`phaser_ros.ros.defaults`)
are the design for ``DEFAULT_PRESET``.

Usage: ``python tools/make_configs.py [--check [--full]]`` (``--check``: exit 1
if the files on disk differ from what the design gives now, write nothing).

Comparison by meaning (``--check``): a regenerated file is ``same`` when it
has the shipped file's text with every number equal within
:data:`RTOL` (relative) -- or within one unit of the last digit a number is
printed with (a comment's ``M 0.0024289``), or :data:`ATOL` near zero; the
JSON files are compared as trees, and the phase of a response that is zero
up to rounding (an output held at saturation) is not compared.  Any other
difference (a word, a mode, a key, a list length, a number beyond the
tolerance) is reported ``differs`` with its place and both values.  Floating
point differs in the last digits between CPUs and BLAS builds (about 1e-15
relative on a regenerated design); a byte comparison would fail on every
machine but the one that wrote the files.

Stamp (:data:`STAMP`): writing the files also records the SHA-256 of every
source file the generation ran (each ``phaser_ros`` module it imported, and
this script), the Python / numpy / scipy versions and the SHA-256 of every
file written.  ``--check`` first compares that stamp: when every input and
every output is byte-identical to the stamp's, the generation would rerun the
same code on the same inputs, so the files are reported ``same`` without
rerunning the two identifications and searches (about 80 s); otherwise it
says which inputs or outputs made the stamp stale (``stamp stale: ...``),
runs the whole generation and compares its output by meaning.  ``--full``
always reruns.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import re
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from phaser_ros.core.transducer import PRESETS  # noqa: E402

DEFAULT_PRESET = "piezo"

#: the setpoint node's default signal per preset (plant output units, Hz)
SIGNALS = {"piezo": dict(kind="sine", amplitude=3.0, frequency_hz=1.0, offset=0.0),
           "sma": dict(kind="sine", amplitude=0.3, frequency_hz=0.1, offset=-0.05)}

#: accepted setpoint range per preset (plant output units): the output the
#: driver's command limit can reach, rounded inwards
SETPOINT_LIMITS = {"piezo": (-6.0, 6.0), "sma": (-0.68, 0.55)}


#: the modes a shipped file may run without a model file (the node's defaults
#: must start on any machine); the recommended mode overall -- possibly an
#: inverse_preisach one -- is named in the YAML's comments with its figures
SHIPPABLE = ("gain_only", "fixed", "variable", "feedforward_fixed", "feedforward_variable")


def design(preset: str, extra_delay_s: float | None = None, log=None):
    """Identify ``preset`` offline and run the one design procedure.

    Returns ``(shipped config, identification JSON text)``.

    The identification is ``phaser-ros identify --offline <preset>``'s
    (:func:`phaser_ros.core.excitation.default_plan`, :func:`~phaser_ros.core.actuator_id.offline_identification`,
    :func:`~phaser_ros.core.actuator_id.fit_model`) and the design is
    :func:`phaser_ros.core.actuator_id.design` -- the procedure ``identify`` and
    ``compare`` use -- with the ROS loop's delay
    (:data:`phaser_ros.core.actuator_id.ROS_EXTRA_DELAY_S`: one period plus the
    measured displacement -> command latency p99).  Of the designed modes the
    one with the lowest simulated objective among :data:`SHIPPABLE` is
    shipped; its margins if the mode is switched live to another phaser are
    checked and written into the notes.
    """
    from phaser_ros.core import actuator_id as ident_mod
    from phaser_ros.core.excitation import default_plan

    info = PRESETS[preset]
    plan = default_plan(preset)
    ident = ident_mod.offline_identification(preset, plan)
    checks = ident_mod.check(ident, nominal_amplitude=info.nominal_amplitude)
    if not checks["ok"]:
        raise SystemExit(f"{preset}: identification refused: {checks['problems']}")
    model = ident_mod.fit_model(ident, tuple(checks["quasistatic_hz"]))
    delay = ident_mod.ROS_EXTRA_DELAY_S if extra_delay_s is None else extra_delay_s
    designs = ident_mod.design(ident, model=model, extra_delay_s=delay, all_modes=True, log=log)
    ship = min(SHIPPABLE, key=lambda m: designs[m].notes["objective_M"]
               + 0.5 * designs[m].notes["objective_max_error"])
    config = designs[ship]
    config.notes["shipped_mode"] = (f"{ship}: lowest objective of {', '.join(SHIPPABLE)} "
                                    "(modes that need no model file)")
    config.notes["ros_extra_loop_delay_s"] = delay
    config.notes["model_file_of_recommended_mode"] = model_file(preset)
    config.notes.update(_switch_margins(config, ident, delay))
    rec = designs[config.notes["recommended_mode"]]
    rec.notes["ros_extra_loop_delay_s"] = delay
    text = json.dumps(ident_mod.summary_dict(ident, checks, rec, model), indent=1) + "\n"
    return config, text


def model_file(preset: str) -> str:
    """The identification JSON beside ``config/<preset>.yaml`` (repository-relative)."""
    return f"config/{preset}.identification.json"


def _switch_margins(config, ident, delay_s: float) -> dict:
    """Worst GM/PM/Ms of the shipped loop with each phaser mode (a live mode switch)."""
    import math

    from phaser_ros.core import loop_design as ld
    from phaser_ros.core.design import make_controller

    fs = config.rate_hz
    grid = np.geomspace(config.band_hz[0] / 3.0, 0.499 * fs, 500)
    rows, _ = ld.margin_rows([ident.response, ident.loop_response], grid)
    delay = ld.loop_delay(grid, fs, delay_s)
    out = {}
    for mode in SHIPPABLE:
        ctl = make_controller(config, mode=mode)
        mags = (config.table_amplitudes if mode == "variable" else (None,))
        worst = None
        for a in mags:
            c = ctl.frequency_response(grid, a) if a is not None else ctl.frequency_response(grid)
            chk = ld.MarginCheck([c * row * delay for row in rows], grid, ld.Requirements())
            m = chk.margins(1.0)
            if worst is None:
                worst = m
            else:
                worst = {k: (min(worst[k], m[k]) if k != "sensitivity_peak"
                             else max(worst[k], m[k])) for k in m}
        gm = 20 * math.log10(worst["gain_margin"]) if math.isfinite(worst["gain_margin"]) \
            else math.inf
        out[f"margins_if_mode_{mode}"] = (f"GM {gm:.2f} dB, PM {worst['phase_margin_deg']:.1f} "
                                          f"deg, Ms {worst['sensitivity_peak']:.3f}")
    return out


def _yaml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        text = repr(v)
        return text if ("." in text or "e" in text or "inf" in text) else text + ".0"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_yaml_value(x) for x in v) + "]"
    return '"' + str(v) + '"'


def _node_yaml(node: str, params: dict) -> str:
    lines = [f"{node}:", "  ros__parameters:"]
    lines += [f"    {k}: {_yaml_value(v)}" for k, v in params.items()]
    return "\n".join(lines) + "\n"


def config_yaml(preset: str, config) -> str:
    """The parameter file of all four nodes for ``preset``."""
    info = PRESETS[preset]
    lo, hi = SETPOINT_LIMITS[preset]
    rate = float(config.rate_hz)
    head = (f"# phaser_ros parameters for the {preset!r} preset: written by tools/make_configs.py\n"
            "# by the one design procedure, phaser_ros.core.actuator_id.design (do not edit by hand;\n"
            "# CI: tools/make_configs.py --check).\n"
            f"# {info.description}\n")
    controller = config.to_yaml("controller")
    # the controller node's own parameters, after the designed ones
    controller += "".join(f"    {k}: {_yaml_value(v)}\n" for k, v in {
        "setpoint_min": float(lo), "setpoint_max": float(hi),
        "displacement_timeout_s": 0.05, "safe_command": 0.0}.items())
    return "\n".join([
        head,
        _node_yaml("actuator", {"preset": preset, "rate_hz": rate, "noise_std": 0.0}),
        controller,
        _node_yaml("monitor", {"sample_rate_hz": rate, "expected_rate_hz": rate}),
        _node_yaml("setpoint", {"rate_hz": rate, **SIGNALS[preset]}),
    ])


def defaults_py(preset: str, config) -> str:
    """Source of phaser_ros/ros/defaults.py for ``preset``."""
    params = config.to_ros_params("controller")["controller"]["ros__parameters"]
    lo, hi = SETPOINT_LIMITS[preset]
    lines = [
        '"""Built-in parameter defaults of the controller node: the design for the default preset.',
        "",
        "Generated by ``tools/make_configs.py`` from",
        ":func:`phaser_ros.core.design.design_controller`; do not edit by hand.",
        '"""',
        "",
        f"PRESET = {preset!r}",
        "",
        "#: ControllerConfig fields -> value (the controller node's parameter defaults)",
        "CONTROLLER = {",
    ]
    lines += [f"    {k!r}: {v!r}," for k, v in params.items()]
    lines += [
        "}",
        "",
        "#: the controller node's accepted setpoint range (plant output units)",
        f"SETPOINT_LIMITS = ({float(lo)!r}, {float(hi)!r})",
        "",
        "#: the design's bookkeeping (margins, identified lags) is in the YAML's comments",
        f"CONFIG_FILE = 'config/{preset}.yaml'",
        "",
        "#: the design procedure's recommended mode (lowest simulated objective of all",
        "#: searched) and the identification JSON holding its Preisach model (model_file)",
        f"RECOMMENDED_MODE = {config.notes['recommended_mode']!r}",
        f"MODEL_FILE = {model_file(preset)!r}",
        "",
    ]
    return "\n".join(lines)


#: the generation's stamp (see the module docstring)
STAMP = REPO / "config" / "make_configs.stamp.json"


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _versions() -> dict:
    import scipy

    return {"python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__}


def _output_paths() -> list[Path]:
    out = []
    for preset in PRESETS:
        out += [REPO / "config" / f"{preset}.yaml", REPO / model_file(preset)]
        if preset == DEFAULT_PRESET:
            out.append(REPO / "phaser_ros" / "ros" / "defaults.py")
    return out


def _inputs() -> dict:
    """SHA-256 of this script and of every phaser_ros module loaded (repository-relative)."""
    files = {Path(__file__).resolve()}
    for name, mod in list(sys.modules.items()):
        f = getattr(mod, "__file__", None)
        if name.split(".")[0] == "phaser_ros" and f:
            files.add(Path(f).resolve())
    return {str(f.relative_to(REPO)): _sha(f) for f in sorted(files)
            if f.is_relative_to(REPO) and f.is_file()}


def stamp_staleness() -> list[str]:
    """Why the stamp is not current: the changed inputs, outputs or versions (empty: current)."""
    try:
        st = json.loads(STAMP.read_text())
        outputs = {str(p.relative_to(REPO)) for p in _output_paths()}
        why = []
        if set(st["outputs"]) != outputs:
            why.append("the set of outputs changed")
        if st["versions"] != _versions():
            why.append(f"library versions {st['versions']} -> {_versions()}")
        for rel, digest in {**st["inputs"], **st["outputs"]}.items():
            if not (REPO / rel).is_file():
                why.append(f"{rel} missing")
            elif _sha(REPO / rel) != digest:
                why.append(f"{rel} changed")
        return why
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return [f"{STAMP.name} unreadable ({type(exc).__name__}: {exc})"]


def stamp_is_current() -> bool:
    """True when inputs, library versions and outputs all equal the stamp's."""
    return not stamp_staleness()


#: relative tolerance of a number in a regenerated file.  Floating point of another CPU or
#: BLAS moves most design numbers by about 1e-15 relative, and a gain found by bisection on
#: a margin by up to about 1e-8 (seen: the SMA loop gain 3.385320570867643 -> 3.3853205991674957);
#: a real change of design moves it by percents (K 2.163 vs 2.093, a notch at 0 vs 99.5 Hz)
RTOL = 1e-6
#: a measured gain below this fraction of the largest gain in the file is zero up to rounding
#: (an output held at saturation): its phase and phase spread have no meaning
GAIN_FLOOR = 1e-9
#: absolute tolerance for numbers that are zero up to rounding (coefficients, residuals)
ATOL = 1e-12

_NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?(?![\w.])")


def _last_digit_unit(token: str) -> float:
    """One unit of the last digit ``token`` is printed with (``"0.0024289"`` -> 1e-7)."""
    mantissa, _, exp = token.lower().partition("e")
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    return 10.0 ** (int(exp or 0) - decimals)


def numbers_close(a: str, b: str, rtol: float = RTOL, atol: float = ATOL,
                  rounded: bool = False) -> bool:
    """Whether two printed numbers are equal within the tolerance (see the module docstring).

    ``rounded``: the numbers were printed rounded (a comment's ``%.5g``), so
    they may also differ by one unit of the last digit printed; otherwise
    they are ``repr`` of floats, exact to the last digit.

    >>> numbers_close("20.227023197933235", "20.2270231979332")
    True
    >>> numbers_close("0.0024289", "0.002429", rounded=True)
    True
    >>> numbers_close("0.5", "0.6", rounded=False), numbers_close("1.0", "1.00001")
    (False, False)
    """
    x, y = float(a), float(b)
    if x == y:
        return True
    if not (math.isfinite(x) and math.isfinite(y)):
        return False
    last = max(_last_digit_unit(a), _last_digit_unit(b)) if rounded else 0.0
    return abs(x - y) <= max(rtol * max(abs(x), abs(y)), atol, 1.0000001 * last)


def _max_gain(tree) -> float:
    """The largest ``gain`` value anywhere in a JSON tree (0 when none)."""
    if isinstance(tree, dict):
        own = tree.get("gain")
        vals = [_max_gain(v) for v in tree.values()]
        vals.append(float(np.max(np.abs(own))) if isinstance(own, (int, float, list)) and
                    np.size(own) else 0.0)
        return max(vals)
    if isinstance(tree, list):
        return max((_max_gain(v) for v in tree), default=0.0)
    return 0.0


def _compare_trees(old, new, where: str, floor: float, rtol: float, atol: float,
                   out: list[str]) -> None:
    """Append the differences of meaning between two JSON trees (see :func:`compare_json`)."""
    if isinstance(old, dict) and isinstance(new, dict):
        if list(old) != list(new):
            out.append(f"{where}: keys {list(old)} -> {list(new)}")
            return
        if "gain" in old and "phase_deg" in old:
            # the phase (and its spread) of a gain that is zero up to rounding is undefined
            g_old = np.abs(np.asarray(old["gain"], dtype=float))
            g_new = np.abs(np.asarray(new["gain"], dtype=float)) if np.shape(new["gain"]) == \
                np.shape(old["gain"]) else None
            if g_new is not None:
                zero = (g_old < floor) & (g_new < floor)
                for key in ("phase_deg", "phase_std_deg"):
                    if key in old and np.shape(old[key]) == g_old.shape == np.shape(new[key]):
                        a, b = np.array(old[key], dtype=float), np.array(new[key], dtype=float)
                        a[zero] = b[zero] = 0.0
                        old, new = {**old, key: a.tolist()}, {**new, key: b.tolist()}
        for k in old:
            _compare_trees(old[k], new[k], f"{where}.{k}", floor, rtol, atol, out)
    elif isinstance(old, list) and isinstance(new, list):
        if len(old) != len(new):
            out.append(f"{where}: {len(old)} items -> {len(new)}")
            return
        for i, (a, b) in enumerate(zip(old, new)):
            _compare_trees(a, b, f"{where}[{i}]", floor, rtol, atol, out)
    elif isinstance(old, bool) or isinstance(new, bool) or not (
            isinstance(old, (int, float)) and isinstance(new, (int, float))):
        if old != new:
            out.append(f"{where}: {old!r} -> {new!r}")
    elif not numbers_close(repr(float(old)), repr(float(new)), rtol, atol):
        out.append(f"{where}: {old!r} -> {new!r} (beyond rtol {rtol:g}, atol {atol:g})")


def compare_json(old: str, new: str, rtol: float = RTOL, atol: float = ATOL) -> list[str]:
    """The differences of meaning between two JSON files (empty: the same).

    Keys (in order), list lengths, strings and booleans must be identical,
    numbers equal within :func:`numbers_close`; a ``phase_deg`` (and
    ``phase_std_deg``) beside a ``gain`` below :data:`GAIN_FLOOR` of the
    file's largest gain, in both files, is not compared: the phase of a zero
    response is whatever rounding makes it.

    >>> a = '[{"gain": 0.5, "phase_deg": -3.0}, {"gain": 1e-17, "phase_deg": -114.0}]'
    >>> compare_json(a, a.replace("-114.0", "63.0"))
    []
    >>> compare_json(a, a.replace("-3.0", "-3.1"))
    ['$[0].phase_deg: -3.0 -> -3.1 (beyond rtol 1e-06, atol 1e-12)']
    """
    try:
        a, b = json.loads(old), json.loads(new)
    except ValueError as exc:
        return [f"not JSON: {exc}"]
    floor = GAIN_FLOOR * max(_max_gain(a), _max_gain(b))
    out: list[str] = []
    _compare_trees(a, b, "$", floor, rtol, atol, out)
    return out


def compare_files(path: Path, old: str, new: str) -> list[str]:
    """:func:`compare_json` for ``.json`` files, :func:`compare_texts` for the others."""
    return compare_json(old, new) if path.suffix == ".json" else compare_texts(old, new)


def compare_texts(old: str, new: str, rtol: float = RTOL, atol: float = ATOL) -> list[str]:
    """The differences of meaning between two generated files (empty: the same).

    Both texts are split into words and numbers: the words (keys, modes,
    units, structure) must be identical, the numbers equal within
    :func:`numbers_close` (on ``#`` comment lines, which print rounded
    figures, also within one unit of the last digit).  Each difference names
    its line.

    >>> compare_texts("K: 20.227023197933235", "K: 20.2270231979332")
    []
    >>> compare_texts("# M 0.0024289", "# M 0.002429")
    []
    >>> compare_texts("mode: fixed", "mode: variable")
    ['line 1: "mode: fixed" -> "mode: variable"']
    """
    out = []
    old_lines, new_lines = old.splitlines(), new.splitlines()
    if len(old_lines) != len(new_lines):
        out.append(f"{len(old_lines)} lines -> {len(new_lines)} lines")
    for i, (lo, ln) in enumerate(zip(old_lines, new_lines), start=1):
        if lo == ln:
            continue
        if _NUMBER.split(lo) != _NUMBER.split(ln):
            out.append(f"line {i}: {lo.strip()[:120]!r} -> {ln.strip()[:120]!r}".replace("'", '"'))
            continue
        rounded = lo.lstrip().startswith("#")  # comments print rounded figures
        for a, b in zip(_NUMBER.findall(lo), _NUMBER.findall(ln)):
            if not numbers_close(a, b, rtol, atol, rounded):
                out.append(f"line {i}: {a} -> {b} (beyond rtol {rtol:g}, atol {atol:g})")
    return out


def write_stamp() -> None:
    STAMP.write_text(json.dumps({
        "about": "tools/make_configs.py: inputs and outputs of the last generation (sha256)",
        "versions": _versions(), "inputs": _inputs(),
        "outputs": {str(p.relative_to(REPO)): _sha(p) for p in _output_paths()}},
        indent=1, sort_keys=True) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare, do not write")
    ap.add_argument("--full", action="store_true",
                    help="with --check: rerun the generation even when the stamp is current")
    ap.add_argument("--extra-delay-ms", type=float, default=None,
                    help="loop delay beyond one period for the margins (ms; default the "
                         "measured ROS latency, phaser_ros.core.actuator_id.ROS_EXTRA_DELAY_S)")
    args = ap.parse_args(argv)
    if args.check and not args.full and args.extra_delay_ms is None:
        why = stamp_staleness()
        if not why:
            for path in _output_paths():
                print(f"same: {path.relative_to(REPO)} (stamp {STAMP.relative_to(REPO)}: every "
                      "input and output unchanged since the generation)")
            return 0
        print(f"stamp stale: {'; '.join(why)} -- rerunning the generation")
    outputs: dict[Path, str] = {}
    for preset in PRESETS:
        config, ident_json = design(preset, None if args.extra_delay_ms is None
                                    else args.extra_delay_ms * 1e-3)
        outputs[REPO / "config" / f"{preset}.yaml"] = config_yaml(preset, config)
        outputs[REPO / model_file(preset)] = ident_json
        if preset == DEFAULT_PRESET:
            outputs[REPO / "phaser_ros" / "ros" / "defaults.py"] = defaults_py(preset, config)
        print(f"{preset}: mode {config.mode}, {config.notes['structure']}, K "
              f"{config.loop_gain:.4g}, kff {config.feedforward_gain:.4g}, simulated M "
              f"{config.notes['objective_M']:.4g}; recommended overall "
              f"{config.notes['recommended_mode']}")
    stale = []
    for path, text in outputs.items():
        rel = path.relative_to(REPO)
        old = path.read_text() if path.exists() else None
        if old is None:
            diffs = ["missing"]
        else:
            diffs = compare_files(path, old, text)
        if diffs:
            stale.append(path)
            print(f"differs: {rel} ({len(diffs)} difference(s) of meaning)")
            for line in diffs[:20]:
                print(f"  {line}")
        elif old != text:
            print(f"same: {rel} (numbers within rtol {RTOL:g}; the last digits differ)")
        else:
            print(f"same: {rel}")
        if not args.check and diffs:  # a file the same by meaning keeps its bytes
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    if not args.check and args.extra_delay_ms is None:
        write_stamp()
    return 1 if (args.check and stale) else 0


if __name__ == "__main__":
    sys.exit(main())
