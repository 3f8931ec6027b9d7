"""The paper's Figure 4 style plot: maze, dataset states, anchors, one rollout with its subgoals."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.viz.media import Rollout


def draw_maze(ax: Any, maze: Any) -> None:
    """Wall cells as grey squares in world coordinates, using the maze's own cell→xy mapping."""
    from matplotlib.patches import Rectangle

    size = float(maze.scale)
    grid = np.asarray(maze.maze_map)
    for r in range(grid.shape[0]):
        for c in range(grid.shape[1]):
            if grid[r, c] == 1:
                x, y = maze.cell_to_xy(r, c)
                ax.add_patch(Rectangle((x - size / 2, y - size / 2), size, size, color="0.35", lw=0))
    xs = [maze.cell_to_xy(0, 0)[0], maze.cell_to_xy(0, grid.shape[1] - 1)[0]]
    ys = [maze.cell_to_xy(0, 0)[1], maze.cell_to_xy(grid.shape[0] - 1, 0)[1]]
    ax.set_xlim(min(xs) - size / 2, max(xs) + size / 2)
    ax.set_ylim(min(ys) - size / 2, max(ys) + size / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def figure4(
    path: Path,
    env_name: str,
    rollout: Rollout,
    dataset_xy: np.ndarray | None,
    anchor_xy: np.ndarray | None,
    title: str = "",
    max_points: int = 20_000,
) -> None:
    """The paper's Figure 4 style: maze, dataset states, anchors, one rollout and its subgoals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tdsg_learning import envs
    from tdsg_learning.envs.registry import label

    maze = envs.make(env_name).maze
    fig, ax = plt.subplots(figsize=(7, 7))
    draw_maze(ax, maze)
    if dataset_xy is not None and len(dataset_xy):
        pick = np.random.default_rng(0).choice(
            len(dataset_xy), min(max_points, len(dataset_xy)), replace=False
        )
        ax.scatter(*dataset_xy[pick].T, s=0.5, c="tab:blue", alpha=0.15, lw=0, label="dataset states")
    if anchor_xy is not None and len(anchor_xy):
        ax.scatter(
            *anchor_xy.T, s=14, c="tab:orange", edgecolors="k", lw=0.3, label=f"anchors ({len(anchor_xy)})"
        )
    ax.plot(*rollout.xy.T, c="tab:red", lw=1.5, label="rollout")
    ok = ~np.isnan(rollout.subgoal_xy[:, 0])
    if ok.any():
        # Subgoals every few steps: they change slowly and a dot per step hides the path.
        every = max(1, int(ok.sum()) // 40)
        sg = rollout.subgoal_xy[ok][::every]
        ax.scatter(*sg.T, marker="x", s=22, c="tab:purple", lw=1.0, label="subgoals")
    ax.scatter(*rollout.xy[0], marker="o", s=60, c="lime", edgecolors="k", zorder=5, label="start")
    ax.scatter(*rollout.goal_xy, marker="*", s=160, c="gold", edgecolors="k", zorder=5, label="goal")
    ax.set_title(title or f"{label(env_name)}: {'success' if rollout.success else 'failure'}")
    leg = ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    for h in leg.legend_handles:
        # Dataset dots are tiny and faint on purpose; their legend entry should not be.
        if hasattr(h, "set_sizes"):
            h.set_alpha(1.0)
            h.set_sizes([20.0])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    fig.savefig(tmp, dpi=120, bbox_inches="tight", format=path.suffix.lstrip("."))
    plt.close(fig)
    os.replace(tmp, path)
