"""The maze camera (envs.camera): where things land in the frame, tiles that tell places apart, the
goal hidden from observations, goal images, bad settings. Real MuJoCo rendering (MUJOCO_GL=egl)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tdsg_learning import envs
from tdsg_learning.envs.camera import Camera, CameraConfig, tile_rgb

ENV = "pointmaze-medium"


@pytest.fixture(scope="module")
def env():
    e = envs.make(ENV, seed=0)
    e.reset(start_cell=(1, 1), goal_cell=(6, 6))
    yield e
    e.close()


def _pixel_of(cam: Camera, x: float, y: float, z: float) -> tuple[int, int]:
    """(row, col) where the overview's straight-down pinhole puts world point (x, y, z)."""
    fx, fy, cx, cy = cam.intrinsics()
    depth = cam._distance - z  # the camera looks down onto the origin from `distance` above it
    return int(round(cy - y * fy / depth)), int(round(cx + x * fx / depth))


def test_overview_puts_every_cell_where_the_geometry_says_and_each_looks_different(env):
    cam = Camera(env, CameraConfig(width=128, height=128, view="overview"))
    q = env.qpos()
    q[:2] = (100.0, 100.0)  # the body far outside the frame: only floor and walls are seen
    img = cam.render_qpos(q).astype(np.float64) / 255
    maze = env.maze
    z = float(cam.model.geom("tile_1_1").pos[2])
    cells = maze.free_cells()
    seen = np.array([img[_pixel_of(cam, *maze.cell_to_xy(*c), z)] for c in cells])
    ref = np.array([tile_rgb(r, c, maze.rows, maze.cols) for r, c in cells])
    gain = (seen * ref).sum(0) / (ref * ref).sum(0)  # the lighting's one colour gain
    d = np.linalg.norm(seen[:, None, :] - (ref * gain)[None, :, :], axis=2)
    assert (d.argmin(axis=1) == np.arange(len(cells))).all()  # every cell is its own tile, in place
    # Wall cells show no tile colour (their tops are the walls' one colour).
    walls = [(r, c) for r in range(maze.rows) for c in range(maze.cols) if not maze.is_free((r, c))]
    wall_px = np.array([img[_pixel_of(cam, *maze.cell_to_xy(*w), z)] for w in walls])
    assert np.ptp(wall_px, axis=0).max() < 0.05


def test_follow_view_rides_on_the_body(env):
    cam = Camera(env, CameraConfig(width=64, height=64, view="follow", follow_cells=3.0))
    maze = env.maze
    a = cam.render_qpos(np.array(maze.cell_to_xy(1, 1)))
    b = cam.render_qpos(np.array(maze.cell_to_xy(6, 6)))
    assert a.shape == b.shape == (64, 64, 3) and a.dtype == np.uint8
    # The body is at the centre of both frames; the floor around it differs.
    assert np.abs(a[32, 32].astype(int) - b[32, 32]).max() <= 2
    green = a[32, 32].astype(int)
    assert green[1] > green[0] + 30 and green[1] > green[2] + 30  # the point's green marker
    assert np.abs(a[32, 50].astype(int) - b[32, 50]).max() > 30
    # One cell to the right (+x) is a third of the frame to the right.
    fx, _, cx, _ = cam.intrinsics()
    shift = fx * maze.scale / (cam._distance - float(cam.model.geom("tile_1_1").pos[2]))
    assert math.isclose(shift, 64 / 3, rel_tol=0.05)


def test_the_goal_is_not_in_the_observation_and_goal_images_show_the_body_at_the_goal(env):
    cam = Camera(env)
    before = cam.render()
    env.set_goal_xy(env.qpos()[:2] + 0.3)  # the goal marker moved next to the body, in view
    assert np.array_equal(cam.render(), before)
    env.set_goal_xy(np.array(env.maze.cell_to_xy(6, 6)))
    goal = cam.render_goal()
    assert np.array_equal(goal, cam.render_qpos(np.array(env.maze.cell_to_xy(6, 6))))
    assert np.abs(goal.astype(int) - before).mean() > 10


def test_ant_frames():
    env = envs.make("antmaze-medium", seed=0)
    env.reset(start_cell=(1, 1), goal_cell=(6, 6))
    cam = Camera(env, CameraConfig(width=32, height=48))
    img = cam.render()
    assert img.shape == (48, 32, 3) and cam.model.nq == env.qpos().size
    assert not np.array_equal(img, cam.render_goal())
    cam.close()
    env.close()


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"view": "side"}, "view"), ({"width": 4}, "width"), ({"height": 64.0}, "height"),
     ({"follow_cells": 0.0}, "follow_cells")],
)  # fmt: skip
def test_bad_settings_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        CameraConfig(**kwargs).check()


def test_a_camera_used_on_one_thread_closes_and_renders_on_another(env):
    """Nodes render on their executor's thread and are destroyed (or collected) on another. The
    camera leaves no context current, so that other thread can render and free it; with MuJoCo's
    renderer left as it is, `close` there raised EGL_BAD_ACCESS (inside `__del__`, an exception
    that broke an unrelated `ast.parse` of a later test)."""
    import threading

    out: dict = {}

    def use() -> None:
        out["cam"] = Camera(env, CameraConfig(32, 32, "follow"))
        out["frame"] = out["cam"].render()

    t = threading.Thread(target=use)
    t.start()
    t.join()
    cam = out["cam"]
    np.testing.assert_array_equal(cam.render(), out["frame"])  # the same state, now on this thread
    other = threading.Thread(target=lambda: out.setdefault("again", cam.render()))
    other.start()
    other.join()
    np.testing.assert_array_equal(out["again"], out["frame"])
    cam.close()  # on a thread that did not create it
