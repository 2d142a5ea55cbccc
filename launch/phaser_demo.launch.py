"""Launch the phaser_ros closed loop: actuator, controller, monitor, setpoint.

Needs ``launch`` and ``launch_ros`` (a ROS 2 Jazzy install: ``source
/opt/ros/jazzy/setup.bash``, then the workspace's ``install/setup.bash``)::

    ros2 launch phaser_ros phaser_demo.launch.py
    ros2 launch phaser_ros phaser_demo.launch.py preset:=sma mode:=variable kind:=fig18
    ros2 launch phaser_ros phaser_demo.launch.py lifecycle:=unconfigured
    ros2 launch phaser_ros phaser_demo.launch.py lifecycle:=activate

Each node reads ``config/<preset>.yaml`` from the package's share folder
(written by ``tools/make_configs.py`` from the core's design procedure);
``mode`` (controller) and ``kind`` (setpoint) override the file only when
given, the setpoint generator feeds ``setpoint_stamped`` as the demo does,
and ``lifecycle`` says how the managed nodes come up: ``autostart`` (the
default: each node walks itself to active), ``unconfigured`` (left for
``ros2 lifecycle set`` or a lifecycle manager) or ``activate`` (this file
configures each node and activates it once it is inactive, with
``ChangeState`` / ``OnStateTransition``; a refused configure leaves that
node unconfigured, the reason in its log and ``/diagnostics``). The
arguments, their modes and kinds, and the rules are in
``phaser_ros.launch_args`` (tested without launch: tests/test_manifest.py).
"""

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.events import matches_action
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition

from phaser_ros.launch_args import ARGUMENTS, LIFECYCLE, NODES, OVERRIDES, node_parameters


def _change(node, transition_id):
    return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(node),
                                       transition_id=transition_id))


def _nodes(context):
    configs = context.launch_configurations
    given = {name: configs.get(name, "") for name in OVERRIDES}
    lifecycle = configs["lifecycle"]
    params = node_parameters(get_package_share_directory("phaser_ros"), configs["preset"], given,
                             lifecycle=lifecycle)
    if lifecycle == "autostart":
        return [Node(package="phaser_ros", executable=node, name=node, output="screen",
                     parameters=params[node]) for node in NODES]
    actions = []
    for name in NODES:
        node = LifecycleNode(package="phaser_ros", executable=name, name=name, namespace="",
                             output="screen", parameters=params[name])
        actions.append(node)
        if lifecycle == "activate":
            # activate after the first successful configure only: a later operator's
            # deactivate / cleanup / configure is left alone
            actions.append(RegisterEventHandler(OnStateTransition(
                target_lifecycle_node=node, start_state="configuring", goal_state="inactive",
                entities=[_change(node, Transition.TRANSITION_ACTIVATE)], handle_once=True)))
            actions.append(_change(node, Transition.TRANSITION_CONFIGURE))
    return actions


def generate_launch_description():
    assert set(ARGUMENTS) >= {"preset", "lifecycle", *OVERRIDES}
    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=text,
                                **({"choices": list(LIFECYCLE)} if name == "lifecycle" else {}))
          for name, (default, text) in ARGUMENTS.items()),
        OpaqueFunction(function=_nodes),
    ])
