"""ament_python packaging of phaser_ros (colcon on a ROS 2 install, or pip).

On a ROS 2 Jazzy install: put the repo in a workspace's ``src/`` with
``msg_defs/`` beside it and ``colcon build``; setup.cfg sends the executables
to ``lib/phaser_ros`` where ``ros2 run phaser_ros <exe>`` finds them.  With
pip (the project's ``make venv``) console scripts land in ``bin/`` and
tools/install_ament_layout.py adds the ``lib/phaser_ros`` entries.

``lib/phaser_ros`` holds the nodes only (what ``ros2 pkg executables
phaser_ros`` lists); the ``phaser-ros`` command-line tool is not a node, so
under colcon it goes to ``<prefix>/bin`` (on PATH once ``install/setup.bash``
is sourced): the two commands below redirect it there when the script
directory is setup.cfg's ``lib/phaser_ros``.
"""

import os
from glob import glob

from setuptools import find_packages, setup
from setuptools.command.develop import develop
from setuptools.command.install_scripts import install_scripts

package_name = "phaser_ros"
# console scripts that are tools, not nodes: installed to <prefix>/bin, not lib/<package>
TOOL_SCRIPTS = ("phaser-ros",)


def _tool_dir(script_dir):
    """``<prefix>/bin`` for a script dir ``<prefix>/lib/phaser_ros``, else ``script_dir``."""
    head, leaf = os.path.split(os.path.normpath(script_dir))
    if leaf == package_name and os.path.basename(head) == "lib":
        return os.path.join(os.path.dirname(head), "bin")
    return script_dir


class InstallScripts(install_scripts):
    """``setup.py install`` (colcon): tool scripts to ``<prefix>/bin``."""

    def write_script(self, script_name, *args, **kwargs):
        if script_name not in TOOL_SCRIPTS:
            return super().write_script(script_name, *args, **kwargs)
        saved = self.install_dir
        self.install_dir = _tool_dir(saved)
        os.makedirs(self.install_dir, exist_ok=True)
        try:
            return super().write_script(script_name, *args, **kwargs)
        finally:
            self.install_dir = saved


class Develop(develop):
    """``setup.py develop`` (colcon ``--symlink-install``): tool scripts to ``<prefix>/bin``."""

    def write_script(self, script_name, *args, **kwargs):
        if script_name not in TOOL_SCRIPTS:
            return super().write_script(script_name, *args, **kwargs)
        saved = self.script_dir
        self.script_dir = _tool_dir(saved)
        os.makedirs(self.script_dir, exist_ok=True)
        try:
            return super().write_script(script_name, *args, **kwargs)
        finally:
            self.script_dir = saved


setup(
    name=package_name,
    version="0.1.0",
    description=(
        "Hysteresis compensation by phase control (Cruz-Hernandez & Hayward 2001) "
        "for ROS 2: phaser controller, simulated Preisach transducer, online "
        "hysteresis measures"
    ),
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=[package_name, package_name + ".*"]),
    # the Fast DDS profiles the nodes load (phaser_ros/ros/runtime.py)
    package_data={package_name: ["ros/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        # the parameter files and, beside them, the identification JSON (Preisach model)
        ("share/" + package_name + "/config",
         sorted(glob("config/*.yaml") + glob("config/*.identification.json"))),
        ("share/" + package_name + "/launch", sorted(glob("launch/*.py") + glob("launch/*.xml") + glob("launch/*.yaml"))),
    ],
    # ROS convention: Python dependencies come from package.xml (rosdep) on a
    # ROS install and from requirements.txt in the venv.
    install_requires=["setuptools"],
    zip_safe=False,
    cmdclass={"install_scripts": InstallScripts, "develop": Develop},
    maintainer="phaser_ros maintainers",
    maintainer_email="phaser_ros@example.com",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "phaser-ros = phaser_ros.cli:main",
            "actuator = phaser_ros.nodes.actuator:main",
            "controller = phaser_ros.nodes.controller:main",
            "monitor = phaser_ros.nodes.monitor:main",
            "setpoint = phaser_ros.nodes.setpoint:main",
            "multi_actuator = phaser_ros.nodes.multi_actuator:main",
            "multi_controller = phaser_ros.nodes.multi_controller:main",
            "multi_monitor = phaser_ros.nodes.multi_monitor:main",
        ],
        # actuator drivers by name (phaser_ros.drivers); a lab's package adds its own here
        "phaser_ros.drivers": [
            "sim = phaser_ros.drivers.sim:SimDriver",
            "visa = phaser_ros.drivers.visa:VisaDriver",
        ],
    },
)
