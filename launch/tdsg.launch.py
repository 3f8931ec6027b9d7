"""ROS 2 launch file for users with a full ROS install: `ros2 launch tdsg_ros tdsg.launch.py run:=RUN`.

Starts the same four nodes as `tdsg ros up` (which needs no `launch`): sim_bridge,
planner, controller, and a recorder when `record:=BAG` is given. The planner and the
controller share one `agent` process (composed: the subgoal stays in the process) unless
`compose:=false`. Parameters come from config/tdsg.yaml, overridden by the launch arguments.
"""

from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    params = [FindPackageShare("tdsg_ros"), "/config/tdsg.yaml"]
    run, env, mode, record, ns, map_file, interface, compose = (
        LaunchConfiguration(n)
        for n in ("run", "env", "mode", "record", "namespace", "map", "command_interface", "compose")
    )
    lockstep = PythonExpression(["'", mode, "' == 'lockstep'"])
    controller_params = {"run": run, "sync": lockstep, "command_interface": interface}
    return LaunchDescription([
        DeclareLaunchArgument("run", description="run directory from `tdsg train`"),
        DeclareLaunchArgument("env", default_value="pointmaze-medium", description="maze env"),
        DeclareLaunchArgument("map", default_value="", description="ROS map YAML / text grid (env: family)"),
        DeclareLaunchArgument("command_interface", default_value="array", description="array or twist"),
        DeclareLaunchArgument("mode", default_value="realtime", description="lockstep or realtime"),
        DeclareLaunchArgument("record", default_value="", description="bag directory (empty: none)"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of every node (robot1)"),
        DeclareLaunchArgument("compose", default_value="true",
                              description="planner and controller in one agent process (false: two)"),
        Node(package="tdsg_ros", executable="sim_bridge", name="sim_bridge", namespace=ns,
             parameters=[params, {"env": env, "mode": mode, "map": map_file}]),
        # No `name=` for the agent: a node-name remap would rename both of its nodes. Its parameter
        # dict reaches both nodes; each takes the keys it declares (only the controller has `sync`).
        Node(package="tdsg_ros", executable="agent", namespace=ns, parameters=[params, controller_params],
             condition=IfCondition(compose)),
        Node(package="tdsg_ros", executable="planner", name="planner", namespace=ns,
             parameters=[params, {"run": run}], condition=UnlessCondition(compose)),
        Node(package="tdsg_ros", executable="controller", name="controller", namespace=ns,
             parameters=[params, controller_params], condition=UnlessCondition(compose)),
        Node(package="tdsg_ros", executable="recorder", name="recorder", namespace=ns,
             parameters=[{"output": record}],
             condition=IfCondition(PythonExpression(["'", record, "' != ''"]))),
    ])
