"""ROS 2 launch file for users with a full ROS install: `ros2 launch tdsg_ros tdsg.launch.py run:=RUN`.

Starts the same graph as `tdsg ros up` (which needs no `launch`), with the same defaults and
the same parameters (`tdsg_ros.system.launch_plan`): sim_bridge, the planner and controller
composed in one `agent` process (`compose:=false`: a process each), and a recorder when
`record:=BAG` is given. Every argument is checked before any node starts, the env and map are
checked against the run (a run trained on another maze is refused), and under `namespace:=` the
TF frames carry the namespace as prefix (`frame_prefix:=` overrides). Parameters come from
config/tdsg.yaml, overridden by the launch arguments. A node that exits stops the whole launch;
one that fails makes the launch exit non-zero. In lockstep mode (the default) the loop starts
at `ros2 service call /sim_bridge/reset std_srvs/srv/Trigger`. `deploy:=direct_goal=false` sets
deployment settings (as `tdsg eval --set`); `managed:=true` starts the planner and controller as
lifecycle nodes (`managed_agent`), unconfigured until `ros2 lifecycle set /planner configure`
and `activate` (and the same for /controller).
"""

from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription


def _on_exit(event, context):
    """Any node's exit ends the launch (a half-up graph helps no one); a failure before shutdown
    is raised, so `ros2 launch` logs it and exits 1 instead of 0."""
    if event.returncode != 0 and not context.is_shutdown:
        raise RuntimeError(f"{event.process_name} exited with code {event.returncode}; launch stopped")
    return [Shutdown(reason=f"{event.process_name} exited")]


def _nodes(context, *args, **kwargs) -> list[Node]:
    """Every argument checked first (`launch_plan.plan` raises naming the bad one), then the nodes."""
    from tdsg_ros.system import launch_plan

    values = {a.name: LaunchConfiguration(a.name).perform(context) for a in launch_plan.ARGUMENTS}
    plan = launch_plan.plan(values)
    params_file = [FindPackageShare("tdsg_ros"), "/config/tdsg.yaml"]
    namespace = plan.namespace if plan.namespace != "/" else ""
    return [
        Node(package="tdsg_ros", executable=p.executable, name=p.name, namespace=namespace,
             parameters=[params_file, p.parameters], on_exit=_on_exit)
        for p in plan.processes()
    ]  # fmt: skip


def generate_launch_description() -> LaunchDescription:
    from tdsg_ros.system import launch_plan

    declared = [
        DeclareLaunchArgument(a.name, description=a.description)
        if a.default is None
        else DeclareLaunchArgument(a.name, default_value=a.default, description=a.description)
        for a in launch_plan.ARGUMENTS
    ]
    return LaunchDescription([*declared, OpaqueFunction(function=_nodes)])
