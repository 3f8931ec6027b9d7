"""Offscreen camera for the mazes: rgb8 frames of a `MazeEnv`, top-down, as OGBench's visual mazes.

The camera renders its own copy of the env's MuJoCo model (`MazeEnv.model_xml`) with three
changes for pixels: a coloured tile on every free cell, so that places look different (a
plain checker floor looks the same everywhere and an image policy could not tell where it is);
the goal marker hidden (an observation must not show the goal; goal images are rendered at the
goal state instead); shadows and multisampling off. Only static geoms are added, so the copy
has the env's joints and its `qpos` is the env's: a frame is `qpos` -> kinematics -> render,
and `render_qpos(env.goal_qpos())` is the goal image.

Views (`CameraConfig.view`):
- `follow`: straight down onto the body, `follow_cells` maze cells across, image up = +y;
- `overview`: straight down onto the maze centre, the whole maze in the frame.

Headless: `MUJOCO_GL=egl` (the default set by `envs.simulator_class`); MuJoCo binds its GL
backend once per process, so where EGL cannot make a context `make_renderer` fails with one line
naming MUJOCO_GL and the other backend to run with (osmesa needs libOSMesa, absent here). On these
VMs EGL is Mesa's llvmpipe (software): the defaults (no shadow map, no multisampling) are what
make it fast; the 2048-texel shadow map of the maze models costs ~60 ms a frame there.
"""

from __future__ import annotations

import colorsys
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

VIEWS = ("follow", "overview")
TILE_HALF_THICKNESS = 0.002  # m: a flat box just above the floor plane


@dataclass
class CameraConfig:
    """What the camera sees and at what size."""

    width: int = 64  # pixels
    height: int = 64  # pixels
    view: str = "follow"  # "follow" (top-down on the body) or "overview" (the whole maze)
    follow_cells: float = 3.0  # follow view: maze cells across the image
    tiles: bool = True  # colour the floor cell by cell (places distinguishable)

    def check(self) -> CameraConfig:
        """ValueError naming the field when a setting is out of range; self otherwise."""
        if self.view not in VIEWS:
            raise ValueError(f"camera view {self.view!r}: expected one of {VIEWS}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 8 <= v <= 4096):
                raise ValueError(f"camera {name} {v!r}: expected an integer in [8, 4096]")
        if not (math.isfinite(self.follow_cells) and self.follow_cells > 0):
            raise ValueError(f"camera follow_cells {self.follow_cells!r}: expected a finite number > 0")
        return self


def tile_rgb(row: int, col: int, rows: int, cols: int) -> tuple[float, float, float]:
    """The colour of a free cell's floor tile: hue runs with the column, brightness with the row,
    and a checker in saturation tells neighbours apart, so every cell of a maze differs."""
    hue = 0.85 * col / max(cols - 1, 1)
    value = 0.35 + 0.6 * row / max(rows - 1, 1)
    sat = 0.9 if (row + col) % 2 == 0 else 0.55
    r, g, b = colorsys.hsv_to_rgb(hue, sat, value)
    return float(r), float(g), float(b)


def _floor_z(spec: Any) -> float:
    """Height of the model's floor plane (the highest plane geom of the world body)."""
    import mujoco

    zs = [float(g.pos[2]) for g in spec.worldbody.geoms if g.type == mujoco.mjtGeom.mjGEOM_PLANE]
    return max(zs) if zs else 0.0


def render_model(env: Any, tiles: bool = True) -> Any:
    """The env's model as the camera renders it (see the module docstring)."""
    import mujoco

    if not env.model_xml:
        raise ValueError(f"{env.name}: the simulator's model text is not available to the camera")
    spec = mujoco.MjSpec.from_string(env.model_xml)
    spec.visual.quality.shadowsize = 0  # software GL: a shadow pass costs more than the frame
    spec.visual.quality.offsamples = 0
    for site in spec.sites:
        if site.name == "target":  # gymnasium-robotics' goal marker
            site.rgba = [0.0, 0.0, 0.0, 0.0]
    if tiles:
        maze = env.maze
        z = _floor_z(spec) + TILE_HALF_THICKNESS
        half = maze.scale / 2
        for row, col in maze.free_cells():
            x, y = maze.cell_to_xy(row, col)
            spec.worldbody.add_geom(
                name=f"tile_{row}_{col}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[half, half, TILE_HALF_THICKNESS],
                pos=[x, y, z],
                rgba=[*tile_rgb(row, col, maze.rows, maze.cols), 1.0],
                contype=0,
                conaffinity=0,
            )
    return spec.compile()


class Camera:
    """Renders uint8 [height, width, 3] frames of one `MazeEnv` (any number of times, any state)."""

    def __init__(self, env: Any, config: CameraConfig | None = None) -> None:
        import mujoco

        self.cfg = (config or CameraConfig()).check()
        self.env = env
        self.model = render_model(env, tiles=self.cfg.tiles)
        if self.model.nq != len(env.qpos()):
            raise ValueError(f"{env.name}: camera model and env differ in positions")
        self.data = mujoco.MjData(self.model)
        self._renderer = make_renderer(self.model, self.cfg.height, self.cfg.width)
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._cam.azimuth, self._cam.elevation = 90.0, -90.0  # straight down, image up = +y
        half_fov = math.radians(float(self.model.vis.global_.fovy)) / 2
        maze = env.maze
        cells = self.cfg.follow_cells if self.cfg.view == "follow" else max(maze.rows, maze.cols)
        across = cells * maze.scale  # metres the frame spans
        self._distance = (across / 2) / math.tan(half_fov)
        self._mj = mujoco
        self._cull = _ViewCull(self.model, half_fov, self.cfg.width / self.cfg.height, self._distance)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.cfg.height, self.cfg.width, 3)

    def render(self) -> np.ndarray:
        """The frame of the env's current state."""
        return self.render_qpos(self.env.qpos())

    def render_goal(self) -> np.ndarray:
        """The frame of the body standing at the env's goal (a goal image)."""
        return self.render_qpos(self.env.goal_qpos())

    def render_qpos(self, qpos: np.ndarray) -> np.ndarray:
        """The frame of the body at generalized positions `qpos`."""
        mj = self._mj
        self.data.qpos[:] = qpos
        mj.mj_kinematics(self.model, self.data)
        cam = self._cam
        if self.cfg.view == "follow":
            cam.lookat[:] = (float(qpos[0]), float(qpos[1]), 0.0)
            self._cull.hide_outside(self.data, float(qpos[0]), float(qpos[1]))
        else:
            cam.lookat[:] = (0.0, 0.0, 0.0)  # the maze is centred on the world origin
        cam.distance = self._distance
        self._renderer.update_scene(self.data, camera=cam)
        frame = np.ascontiguousarray(self._renderer.render(), dtype=np.uint8)
        release_gl_context()
        return frame

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels of the pinhole the renderer uses (square pixels, vertical fovy)."""
        f = (self.cfg.height / 2) / math.tan(math.radians(float(self.model.vis.global_.fovy)) / 2)
        return f, f, (self.cfg.width - 1) / 2, (self.cfg.height - 1) / 2

    def close(self) -> None:
        self._renderer.close()


class _ViewCull:
    """Leaves the geoms wholly outside a top-down view out of the scene, by moving them to a geom
    group the renderer does not draw; the frame is the same to the bit (measured on thousands of
    states), since such a geom has no fragment in it (no shadows, no reflections here). Why: the
    renderer's cost grows with the geoms drawn, and a follow view sees ~20 of a maze's 66-110.

    A geom is kept unless its bounding sphere lies outside the view's rectangle at the sphere's
    lowest point (the frustum is widest there, looking down); planes (rbound 0) are always kept."""

    def __init__(self, model: Any, half_fov: float, aspect: float, distance: float) -> None:
        import mujoco

        default = mujoco.MjvOption().geomgroup  # the groups `Renderer.update_scene` draws
        hidden = [g for g in range(len(default)) if not default[g]]
        self.model = model
        self.groups = model.geom_group.copy()
        self.hidden = hidden[-1] if hidden else None  # None: every group drawn, nothing can be culled
        self.always = model.geom_rbound <= 0
        self.tan_y, self.aspect, self.distance = math.tan(half_fov), aspect, distance

    def hide_outside(self, data: Any, x: float, y: float) -> None:
        """Set the geom groups for a view looking down onto (x, y) (after kinematics)."""
        if self.hidden is None:
            return
        centre, radius = data.geom_xpos, self.model.geom_rbound
        half_y = (self.distance - np.minimum(centre[:, 2] - radius, 0.0)) * self.tan_y
        inside = (np.abs(centre[:, 0] - x) - radius < half_y * self.aspect) & (
            np.abs(centre[:, 1] - y) - radius < half_y
        )
        self.model.geom_group[:] = np.where(inside | self.always, self.groups, self.hidden)


def release_gl_context() -> None:
    """Leave no EGL context current on this thread (MuJoCo's renderer leaves its own current).

    An EGL context current on one thread cannot be made current on another (EGL_BAD_ACCESS), and
    `mujoco.Renderer` makes its context current to free it. A renderer used on a node's executor
    thread and closed, or garbage-collected, on another thread then raised inside `__del__`; in a
    test session that exception, raised by the collector in the middle of an unrelated
    `ast.parse`, corrupted CPython 3.11's parser state ("AST constructor recursion depth
    mismatch"). Each render makes the context current again itself."""
    if os.environ.get("MUJOCO_GL") != "egl":
        return
    from mujoco import egl

    if egl.EGL_DISPLAY is not None:
        egl.EGL.eglMakeCurrent(egl.EGL_DISPLAY, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_SURFACE,
                               egl.EGL.EGL_NO_CONTEXT)  # fmt: skip


def make_renderer(model: Any, height: int, width: int) -> Any:
    """A `mujoco.Renderer`; RuntimeError naming MUJOCO_GL and the fix when no GL context can be made.

    MuJoCo picks its GL backend once per process from MUJOCO_GL, so a failed EGL cannot fall back
    in the same process; the message says to run with MUJOCO_GL=osmesa (which needs libOSMesa)."""
    import mujoco

    try:
        renderer = mujoco.Renderer(model, height, width)
        release_gl_context()
        return renderer
    except Exception as exc:  # noqa: BLE001 - GL errors come as several types (FatalError, GLError)
        gl = os.environ.get("MUJOCO_GL", "(unset)")
        other = "osmesa" if gl == "egl" else "egl"
        raise RuntimeError(
            f"camera: no offscreen GL context with MUJOCO_GL={gl} ({type(exc).__name__}: {exc}); "
            f"run with MUJOCO_GL={other}"
        ) from None
