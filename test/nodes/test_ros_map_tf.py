"""RViz-ready graph: /map, /tf_static and /tf from the sim bridge, decoded over real DDS."""

from __future__ import annotations

import time

import numpy as np
import pytest
from ros_harness import Graph, Probe, ros_msg_pose, start_node, stop_node, wait_for

from tdsg_ros import topics as T
from tdsg_ros.nodes import qos

pytestmark = pytest.mark.ros
ENV = "pointmaze-medium"


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


def test_map_and_tf_match_the_maze_and_the_observations(graph):
    from nav_msgs.msg import OccupancyGrid, Odometry
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger
    from tf2_msgs.msg import TFMessage

    from tdsg_learning import envs
    from tdsg_ros.nodes.conversions import to_float64_array

    steps = 40
    params = {"env": ENV, "seed": 2, "task_id": 1, "max_steps": steps, "frame_prefix": "r1/"}
    proc = start_node("sim_bridge", params)
    try:
        probe = graph.add(Probe())
        grids = probe.listen(T.MAP.name, OccupancyGrid, qos.MAP)
        static = probe.listen(T.TF_STATIC.name, TFMessage, qos.TF_STATIC)
        tf = probe.listen(T.TF.name, TFMessage, qos.TF)
        odom = probe.listen(T.ODOM.name, Odometry, qos.ODOM)
        obs = probe.listen(T.OBSERVATION.name, Float64MultiArray, qos.OBSERVATION)
        cmd = probe.create_publisher(Float64MultiArray, T.COMMAND.name, qos.COMMAND)
        client = probe.create_client(Trigger, T.reset_service())
        assert client.wait_for_service(timeout_sec=30)
        wait_for(lambda: cmd.get_subscription_count() >= 1, 20, "the bridge's command subscription")
        # Latched: a subscriber that joined after the bridge started still gets the map and map -> odom.
        wait_for(lambda: grids and static, 20, "the latched /map and /tf_static")
        time.sleep(0.3)
        future = client.call_async(Trigger.Request())
        wait_for(future.done, 20, "the reset")
        rng = np.random.default_rng(0)
        for k in range(steps):
            wait_for(lambda k=k: len(obs) >= k + 1, 10, f"observation {k}")
            cmd.publish(to_float64_array(rng.uniform(-1, 1, 2), "command"))
        wait_for(lambda: len(tf) >= steps + 1 and len(obs) >= steps + 1, 10, "the last state")
        time.sleep(0.2)

        maze = envs.make(ENV).maze
        (grid,) = grids
        assert grid.header.frame_id == "r1/map"
        assert (grid.info.width, grid.info.height) == (maze.cols, maze.rows)
        assert grid.info.resolution == pytest.approx(maze.scale)
        assert (grid.info.origin.position.x, grid.info.origin.position.y) == (-maze.cols / 2, -maze.rows / 2)
        cells = np.asarray(grid.data, dtype=np.int8).reshape(maze.rows, maze.cols)[::-1]  # row 0 = top
        np.testing.assert_array_equal(cells == 100, ~maze.free_mask)
        assert set(np.unique(cells)) == {0, 100}
        # Every free cell's centre lies in a free grid cell, measured with the grid's own geometry.
        for r, c in maze.free_cells():
            x, y = maze.cell_to_xy(r, c)
            i = int((y - grid.info.origin.position.y) / grid.info.resolution)
            j = int((x - grid.info.origin.position.x) / grid.info.resolution)
            assert grid.data[i * grid.info.width + j] == 0

        (msg,) = static
        (st,) = msg.transforms
        assert (st.header.frame_id, st.child_frame_id) == ("r1/map", "r1/odom")
        assert (st.transform.translation.x, st.transform.translation.y) == (0.0, 0.0)  # named maze: centred
        assert st.transform.rotation.w == 1.0

        # /tf: one odom -> base_link per published state, at the observation's position and /odom's stamp.
        assert len(tf) == len(obs) == len(odom)
        for t_msg, o, od in zip(tf, obs, odom, strict=True):
            (tr,) = t_msg.transforms
            assert (tr.header.frame_id, tr.child_frame_id) == ("r1/odom", "r1/base_link")
            assert (tr.transform.translation.x, tr.transform.translation.y) == (o.data[0], o.data[1])
            assert tr.header.stamp == od.header.stamp
            assert od.header.frame_id == "r1/odom" and od.child_frame_id == "r1/base_link"
        stamps = [m.transforms[0].header.stamp.sec * 10**9 + m.transforms[0].header.stamp.nanosec for m in tf]
        assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out


def test_bridge_on_a_ros_map_keeps_its_frame_and_takes_goals_in_map(graph):
    """`map:=config/maps/office.yaml`: /map in the YAML's frame, map -> odom = where the sim's centred
    world sits in it, and a /goal_pose in `map` lands on the same cell in the sim."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import OccupancyGrid
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger
    from tf2_msgs.msg import TFMessage

    from tdsg_learning.envs import maps, registry

    office = "config/maps/office.yaml"
    proc = start_node("sim_bridge", {"env": "pointmaze", "map": office, "task_id": 1})
    try:
        probe = graph.add(Probe())
        grids = probe.listen(T.MAP.name, OccupancyGrid, qos.MAP)
        static = probe.listen(T.TF_STATIC.name, TFMessage, qos.TF_STATIC)
        goals = probe.listen(T.GOAL.name, Float64MultiArray, qos.GOAL)
        pose_pub = probe.create_publisher(PoseStamped, T.GOAL_POSE.name, qos.GOAL_POSE)
        client = probe.create_client(Trigger, T.reset_service())
        assert client.wait_for_service(timeout_sec=30)
        wait_for(lambda: grids and static and pose_pub.get_subscription_count() >= 1, 20, "/map, /tf_static")
        future = client.call_async(Trigger.Request())
        wait_for(future.done, 20, "the reset")
        assert future.result().success, future.result().message
        wait_for(lambda: len(goals) >= 1, 10, "the episode's goal")

        geo = registry.maze_geometry(f"pointmaze@{office}")
        grid, (tr,) = grids[0], static[0].transforms
        assert (grid.info.origin.position.x, grid.info.origin.position.y) == (-2.0, -1.0)  # the YAML's
        assert (grid.info.width, grid.info.height, grid.info.resolution) == (12, 9, 1.0)
        cells = np.asarray(grid.data, dtype=np.int8).reshape(9, 12)[::-1]
        np.testing.assert_array_equal(cells == 100, np.array(maps.load(office).cells) == 1)
        assert (tr.transform.translation.x, tr.transform.translation.y) == geo.odom_in_map == (4.0, 3.5)

        # RViz's 2D Goal Pose at the centre of cell (7, 2), in map coordinates.
        x, y = geo.cell_to_xy(7, 2)
        pose = ros_msg_pose(x + 4.0, y + 3.5)
        pose_pub.publish(pose)
        wait_for(lambda: len(goals) >= 2, 10, "the new goal")
        np.testing.assert_allclose(np.asarray(goals[-1].data)[:2], [x, y])
        # A pose in another frame is refused (no TF listener here); the goal stays.
        pose.header.frame_id = "base_link"
        pose_pub.publish(pose)
        time.sleep(0.5)
        assert len(goals) == 2
    finally:
        rc, out = stop_node(proc)
    assert rc == 0, out
    assert "goal pose in frame 'base_link'" in out


def test_bad_map_parameter_exits_2_naming_parameter_and_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\noccupied_thresh: 2\nfree_thresh: 0.1")
    proc = start_node("sim_bridge", {"env": "pointmaze", "map": str(bad)})
    out, _ = proc.communicate(timeout=60)
    rc = proc.returncode
    assert rc == 2, out
    assert f"parameter 'map' = '{bad}'" in out and "field 'occupied_thresh'" in out
