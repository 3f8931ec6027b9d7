"""The visual env names: the state maze's suites and random pairs, camera frames of the current and
the goal state, the ant's proprioception beside its image, and unknown names refused."""

from __future__ import annotations

import numpy as np
import pytest

from tdsg_learning import envs
from tdsg_learning.envs import registry, tasks
from tdsg_learning.envs.camera import Camera
from tdsg_learning.envs.env import VisualMazeEnv


@pytest.mark.parametrize("name", registry.VISUAL_ENV_NAMES)
def test_same_maze_suites_and_pairs_as_the_state_env(name):
    state = name.removeprefix("visual-")
    assert registry.state_name(name) == state and registry.is_visual(name) and not registry.is_visual(state)
    assert registry.parse_name(name) == registry.parse_name(state)
    assert tasks.suite(name) == tasks.suite(state)
    assert tasks.random_pairs(name, n=20, seed=4) == tasks.random_pairs(state, n=20, seed=4)
    assert tasks.max_steps(name) == tasks.max_steps(state)
    assert registry.same_maze(name, state) and not registry.same_env(name, state)
    assert registry.hparams_name(name) == state


def test_visual_pointmaze_frames_follow_the_state_and_the_goal():
    env = envs.make("visual-pointmaze-medium", seed=0)
    assert isinstance(env, VisualMazeEnv) and env.image_shape == (64, 64, 3)
    task = tasks.suite("visual-pointmaze-medium")[0]
    obs = env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell)
    ref_env = envs.make("pointmaze-medium")  # an independent camera on the state env
    ref_env.reset(seed=0)
    ref = Camera(ref_env)
    first = env.image()
    assert first.dtype == np.uint8 and first.shape == (64, 64, 3)
    np.testing.assert_array_equal(first, ref.render_qpos(obs[:2]))
    goal_xy = env.maze.cell_to_xy(*task.goal_cell)
    np.testing.assert_allclose(env.goal_xy, goal_xy, atol=0.25 * env.maze.scale + 1e-9)  # reset noise
    np.testing.assert_array_equal(env.goal_image(), ref.render_qpos(env.goal_xy))
    assert env.proprio() is None and env.goal_proprio() is None and env.proprio_fields == []
    for _ in range(30):
        res = env.step(np.array([1.0, 0.0]))
    np.testing.assert_array_equal(env.image(), ref.render_qpos(res.obs[:2]))
    assert not np.array_equal(env.image(), first)
    env.close()


def test_visual_antmaze_keeps_the_proprioception():
    env = envs.make("visual-antmaze-medium", seed=1)
    obs = env.reset(start_cell=(1, 1), goal_cell=(6, 6))
    np.testing.assert_array_equal(env.proprio(), obs[2:])
    assert len(env.proprio_fields) == 27 and env.proprio_fields[0] == "z"
    np.testing.assert_array_equal(env.goal_proprio(), env.goal_observation()[2:])
    assert env.image().shape == env.goal_image().shape == (64, 64, 3)
    env.close()


def test_unknown_visual_names_are_refused_listing_the_known_ones():
    with pytest.raises(ValueError, match="visual-pointmaze-medium"):
        envs.make("visual-pointmaze-giant")
    with pytest.raises(ValueError, match="not a visual env"):
        VisualMazeEnv("pointmaze-medium")
