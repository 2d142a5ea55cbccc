"""ament_python packaging of phaser_ros (colcon on a ROS 2 install, or pip).

On a ROS 2 Jazzy install: put the repo in a workspace's ``src/`` with
``msg_defs/`` beside it and ``colcon build``; setup.cfg sends the executables
to ``lib/phaser_ros`` where ``ros2 run phaser_ros <exe>`` finds them.  With
pip (the project's ``make venv``) console scripts land in ``bin/`` and
tools/install_ament_layout.py adds the ``lib/phaser_ros`` entries.
"""

from glob import glob

from setuptools import find_packages, setup

package_name = "phaser_ros"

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
        ("share/" + package_name + "/config", sorted(glob("config/*.yaml"))),
        ("share/" + package_name + "/launch", sorted(glob("launch/*.py") + glob("launch/*.xml") + glob("launch/*.yaml"))),
    ],
    # ROS convention: Python dependencies come from package.xml (rosdep) on a
    # ROS install and from requirements.txt in the venv.
    install_requires=["setuptools"],
    zip_safe=False,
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
        ],
    },
)
