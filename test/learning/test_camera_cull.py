"""The camera leaves geoms outside its follow view out of the scene (`camera._ViewCull`): the frames are
the same to the bit as with every geom drawn, over random states of every camera maze, and fewer geoms
are drawn. Real MuJoCo renders."""

from __future__ import annotations

import numpy as np
import pytest

from tdsg_learning import envs

MAZES = ["visual-pointmaze-medium", "visual-pointmaze-large", "visual-antmaze-medium"]


def _states(env, n: int, seed: int) -> list[np.ndarray]:
    """n positions spread over the free cells (anywhere in a cell, walls' edges included)."""
    rng = np.random.default_rng(seed)
    cells = list(env.maze.free_cells())
    out = []
    for _ in range(n):
        x, y = env.maze.cell_to_xy(*cells[rng.integers(len(cells))])
        q = np.array(env.qpos(), dtype=np.float64)
        q[:2] = (x, y) + rng.uniform(-0.5, 0.5, 2) * env.maze.scale
        out.append(q)
    return out


@pytest.mark.parametrize("name", MAZES)
def test_culled_frames_equal_the_frames_of_every_geom(name):
    env = envs.make(name)
    env.reset(seed=0)
    cam, cull = env.camera, env.camera._cull
    try:
        qs = _states(env, 150, seed=7)
        culled = [cam.render_qpos(q) for q in qs]
        drawn = int((cam.model.geom_group == cull.groups).sum())
        cull.hidden = None  # every geom drawn: the renderer as it was
        cam.model.geom_group[:] = cull.groups
        full = [cam.render_qpos(q) for q in qs]
    finally:
        env.close()
    same = sum(np.array_equal(a, b) for a, b in zip(culled, full, strict=True))
    assert same == len(qs), f"{len(qs) - same} of {len(qs)} frames differ"
    assert drawn < 0.6 * cam.model.ngeom, (drawn, cam.model.ngeom)  # the last frame's view drew fewer
