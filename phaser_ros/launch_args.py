"""Parameters of the nodes started by ``launch/phaser_demo.launch.py``.

Kept out of the launch file (which needs ``launch`` and ``launch_ros``) so the
rules are testable without them (``tests/test_manifest.py``):

* every node reads the preset's parameter file from the package's share
  folder, and a launch argument of :data:`OVERRIDES` overrides the file
  **only when it is given** on the command line (``mode:=fixed``); left out,
  the file's value stands (the SMA design's ``mode: fixed`` is not replaced
  by a launch-file default);
* the setpoint generator feeds the controller the way the demo does:
  ``setpoint_stamped`` (:data:`FIXED`), samples stamped with their instant
  a few periods ahead (the unstamped ``/setpoint`` misses periods);
* ``lifecycle`` (:data:`LIFECYCLE`) says how the managed nodes come up:
  ``autostart`` -- each node walks itself to active (``autostart`` true,
  as ``ros2 run``); ``unconfigured`` -- they stay unconfigured for an
  operator or a lifecycle manager (``ros2 lifecycle set /controller
  configure``); ``activate`` -- they start unconfigured and the launch file
  walks each to active with lifecycle events (``ChangeState`` configure,
  then activate on its ``configuring -> inactive`` transition);
* the launch arguments' descriptions name the modes and signal kinds from
  the code's own lists (:data:`MODES`, :data:`KINDS`).
"""

from __future__ import annotations

import os

from phaser_ros.core.parameters import CONFIG_MODES
from phaser_ros.core.signals import SetpointGenerator

__all__ = ["NODES", "OVERRIDES", "FIXED", "LIFECYCLE", "MODES", "KINDS", "ARGUMENTS",
           "node_parameters"]

#: nodes the launch file starts, in start order
NODES = ("actuator", "controller", "monitor", "setpoint")
#: launch argument -> node whose parameter of that name it overrides
OVERRIDES = {"mode": "controller", "kind": "setpoint"}
#: parameters the launch file always sets after the preset's file: the demo's setpoint path
FIXED = {"setpoint": {"stamped": True}}
#: values of the ``lifecycle`` launch argument (the first is the default)
LIFECYCLE = ("autostart", "unconfigured", "activate")
#: every controller mode (phaser_ros.core.parameters.CONFIG_MODES)
MODES = tuple(CONFIG_MODES)
#: every setpoint signal kind (phaser_ros.core.signals.SetpointGenerator.KINDS)
KINDS = tuple(SetpointGenerator.KINDS)

#: the launch arguments: name -> (default, description)
ARGUMENTS = {
    "preset": ("piezo", "parameter file config/<preset>.yaml: piezo or sma"),
    "mode": ("", "controller mode (" + ", ".join(MODES) + "); default: the preset file's"),
    "kind": ("", "setpoint signal (" + ", ".join(KINDS) + "); default: the preset file's"),
    "lifecycle": (LIFECYCLE[0], "how the managed nodes come up: autostart (each walks itself "
                  "to active), unconfigured (left for ros2 lifecycle set / a lifecycle "
                  "manager), activate (the launch file configures and activates each with "
                  "lifecycle events)"),
}


def node_parameters(share: str, preset: str, given: dict[str, str],
                    lifecycle: str = LIFECYCLE[0]) -> dict[str, list]:
    """Return each node's ``parameters=`` list for launch_ros ``Node`` / ``LifecycleNode``.

    Parameters
    ----------
    share : str
        The package's share folder (``get_package_share_directory('phaser_ros')``).
    preset : str
        Name of the parameter file ``<share>/config/<preset>.yaml``.
    given : dict
        Launch arguments of :data:`OVERRIDES` as given; an empty string (the
        launch file's default) means "not given" and adds no override.
    lifecycle : str
        One of :data:`LIFECYCLE`; other than ``autostart`` the nodes get
        ``autostart: false``.

    Returns
    -------
    dict
        ``{node: [params_file, {fixed and given overrides}...]}`` (later
        entries win in launch_ros).

    Raises
    ------
    ValueError
        If the preset has no parameter file, ``given`` names an argument
        that is not an override, or ``lifecycle`` is not one of :data:`LIFECYCLE`.
    """
    config = os.path.join(share, "config")
    params_file = os.path.join(config, f"{preset}.yaml")
    if not preset or os.sep in preset or not os.path.isfile(params_file):
        have = sorted(f[:-5] for f in os.listdir(config) if f.endswith(".yaml")) if os.path.isdir(config) else []
        raise ValueError(f"preset {preset!r}: no {params_file} (presets: {', '.join(have) or 'none'})")
    unknown = sorted(set(given) - set(OVERRIDES))
    if unknown:
        raise ValueError(f"unknown launch override(s) {unknown}; known: {sorted(OVERRIDES)}")
    if lifecycle not in LIFECYCLE:
        raise ValueError(f"lifecycle {lifecycle!r} is not one of {', '.join(LIFECYCLE)}")
    result = {node: [params_file] for node in NODES}
    for node, values in FIXED.items():
        result[node].append(dict(values))
    for name, value in given.items():
        if value != "":
            result[OVERRIDES[name]].append({name: value})
    if lifecycle != "autostart":
        for node in NODES:
            result[node].append({"autostart": False})
    return result
