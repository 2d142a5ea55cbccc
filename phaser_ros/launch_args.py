"""Parameters of the nodes started by ``launch/phaser_demo.launch.py``.

Kept out of the launch file (which needs ``launch``/``launch_ros``, not
available as wheels) so the rule is testable from the venv: every node reads
the preset's parameter file from the package's share folder, and a launch
argument overrides the file **only when it is given** on the command line
(``mode:=fixed``); left out, the file's value stands (the SMA design's
``mode: fixed`` is not replaced by a launch-file default).
"""

from __future__ import annotations

import os

__all__ = ["NODES", "OVERRIDES", "node_parameters"]

#: nodes the launch file starts, in start order
NODES = ("actuator", "controller", "monitor", "setpoint")
#: launch argument -> node whose parameter of that name it overrides
OVERRIDES = {"mode": "controller", "kind": "setpoint"}


def node_parameters(share: str, preset: str, given: dict[str, str]) -> dict[str, list]:
    """Return each node's ``parameters=`` list for launch_ros ``Node``.

    Parameters
    ----------
    share : str
        The package's share folder (``get_package_share_directory('phaser_ros')``).
    preset : str
        Name of the parameter file ``<share>/config/<preset>.yaml``.
    given : dict
        Launch arguments of :data:`OVERRIDES` as given; an empty string (the
        launch file's default) means "not given" and adds no override.

    Returns
    -------
    dict
        ``{node: [params_file] or [params_file, {name: value}]}``.

    Raises
    ------
    ValueError
        If the preset has no parameter file, or ``given`` names an argument
        that is not an override.
    """
    config = os.path.join(share, "config")
    params_file = os.path.join(config, f"{preset}.yaml")
    if not preset or os.sep in preset or not os.path.isfile(params_file):
        have = sorted(f[:-5] for f in os.listdir(config) if f.endswith(".yaml")) if os.path.isdir(config) else []
        raise ValueError(f"preset {preset!r}: no {params_file} (presets: {', '.join(have) or 'none'})")
    unknown = sorted(set(given) - set(OVERRIDES))
    if unknown:
        raise ValueError(f"unknown launch override(s) {unknown}; known: {sorted(OVERRIDES)}")
    result = {node: [params_file] for node in NODES}
    for name, value in given.items():
        if value != "":
            result[OVERRIDES[name]].append({name: value})
    return result
