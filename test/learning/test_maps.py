"""Mazes from ROS maps (map_server YAML + image, text grids): layout, MuJoCo maze, tasks, run copy, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tdsg_learning.envs import map_runs, maps, registry, tasks

REPO = Path(__file__).resolve().parents[2]
OFFICE = REPO / "config" / "maps" / "office.yaml"
WAREHOUSE = REPO / "config" / "maps" / "warehouse.txt"

# The third map, generated here: a PNG of 10 px cells, drawn negated (white = occupied), with free
# cells on its border (so a wall ring is added) and a free island no path reaches (so it is walled).
LAYOUT = [
    "..........",
    ".##.##.##.",
    ".#......#.",
    ".#.####.#.",
    "...#..#...",
    "##.####.##",
    "..........",
]
ISLAND = (4, 4), (4, 5)  # inside the #### box: free but unreachable


def write_png_map(tmp: Path, layout: list[str] = LAYOUT, px: int = 10, **yaml_fields) -> Path:
    from PIL import Image

    occ = np.array([[c == "#" for c in row] for row in layout])
    img = np.kron(occ, np.ones((px, px), dtype=bool))
    # negate: 1 -> p = v/255, so white (255) is occupied and black (0) free.
    Image.fromarray(np.where(img, 255, 0).astype(np.uint8)).save(tmp / "gen.png")
    fields = {"image": "gen.png", "resolution": 0.1, "origin": [3.0, -2.0, 0.0], "negate": 1,
              "occupied_thresh": 0.65, "free_thresh": 0.25, **yaml_fields}  # fmt: skip
    path = tmp / "gen.yaml"
    path.write_text("".join(f"{k}: {json.dumps(v)}\n" for k, v in fields.items()))
    return path


def test_map_server_yaml_becomes_the_layout_with_its_frame():
    grid = maps.load(OFFICE)
    assert len(grid.cells) == 9 and len(grid.cells[0]) == 12
    assert grid.cell_size == pytest.approx(1.0)  # 20 px of 0.05 m, found from the image alone
    assert grid.origin == (-2.0, -1.0) and grid.notes == ()
    assert grid.cells[1][1:5] == (0, 0, 0, 0) and grid.cells[1][5] == 1
    assert {f.name for f in grid.files} == {"office.yaml", "office.pgm"}
    geo = grid.geometry(1.0)
    # map -> odom: the sim world is centred on the maze, the map frame keeps the YAML's origin.
    assert geo.odom_in_map == (-2.0 + 6.0, -1.0 + 4.5)
    assert geo.map_origin == pytest.approx((-2.0, -1.0))
    ant = grid.geometry(4.0)  # the ant's 4 m cells: the origin is kept in cells
    assert ant.map_origin == pytest.approx((-8.0, -4.0))


def test_generated_png_map_pads_walls_islands_and_negates(tmp_path):
    grid = maps.load(write_png_map(tmp_path))
    rows, cols = len(LAYOUT) + 2, len(LAYOUT[0]) + 2
    assert (len(grid.cells), len(grid.cells[0])) == (rows, cols)
    assert grid.cell_size == pytest.approx(1.0)
    assert grid.origin == pytest.approx((2.0, -3.0))  # one cell out for the wall ring
    assert len(grid.notes) == 2, grid.notes
    expected = [[1] * cols] + [[1] + [int(c == "#") for c in row] + [1] for row in LAYOUT] + [[1] * cols]
    for r, c in ISLAND:
        expected[r + 1][c + 1] = 1
    assert [list(r) for r in grid.cells] == expected
    # Same layout as a text grid: same cells (the layout hash also covers cell size and origin).
    text = tmp_path / "same.txt"
    text.write_text("\n".join("".join("#" if v else "." for v in row) for row in expected) + "\n")
    assert maps.load(text).cells == grid.cells


def test_custom_map_is_a_mujoco_maze_the_oracle_solves(tmp_path):
    """The MuJoCo maze has the map's walls: the noise-free oracle reaches every derived task's goal,
    and a body pushed into a wall stays out of the wall's cell."""
    from tdsg_learning import envs
    from tdsg_learning.envs.oracle import WaypointOracle

    name = f"pointmaze@{write_png_map(tmp_path)}"
    env = envs.make(name, seed=0)
    geo = registry.maze_geometry(name)
    assert env.maze.maze_map == geo.maze_map
    assert [list(r) for r in env._env.maze.maze_map] == geo.maze_map  # gymnasium-robotics' own copy
    suite = tasks.suite(name)
    assert len(suite) == 5 and tasks.suite(name) == suite  # deterministic
    d = tasks.diameter(geo)
    assert geo.bfs_distances(suite[0].goal_cell)[suite[0].start_cell] == d
    assert all(geo.bfs_distances(t.goal_cell)[t.start_cell] >= d // 2 for t in suite)
    assert len({(t.start_cell, t.goal_cell) for t in suite}) == 5
    oracle = WaypointOracle(env, noise=0.0)
    for task in suite:
        obs = env.reset(start_cell=task.start_cell, goal_cell=task.goal_cell, seed=task.task_id)
        for _ in range(tasks.max_steps(name)):
            res = env.step(oracle.action(obs))
            obs = res.obs
            if res.success:
                break
        assert res.success, f"task {task} not reached"
        assert geo.xy_to_cell(*env.goal_xy) == task.goal_cell
        assert np.linalg.norm(obs[:2] - env.goal_xy) <= tasks.SUCCESS_RADIUS
    # Push left from (7, 1) (row 7 = LAYOUT row 6, a corridor) into the wall ring: blocked.
    obs = env.reset(start_cell=(7, 1), goal_cell=(7, 10), seed=0)
    for _ in range(300):
        obs = env.step(np.array([-1.0, 0.0])).obs
    assert geo.xy_to_cell(*obs[:2]) == (7, 1)
    pairs = tasks.random_pairs(name, n=20, seed=1)
    assert all(geo.is_free(t.start_cell) and geo.is_free(t.goal_cell) for t in pairs)


def test_text_grid_and_names():
    grid = maps.load(WAREHOUSE)
    assert grid.cell_size == 1.0 and grid.origin is None
    assert registry.maze_geometry(f"pointmaze@{WAREHOUSE}").odom_in_map == (0.0, 0.0)
    assert registry.with_map("pointmaze", "config/maps/office.yaml") == f"pointmaze@{OFFICE}"
    assert registry.with_map("antmaze-medium", str(WAREHOUSE)) == f"antmaze@{WAREHOUSE}"
    assert registry.parse_name(f"antmaze@{WAREHOUSE}") == ("ant", str(WAREHOUSE))
    assert registry.hparams_name(f"pointmaze@{WAREHOUSE}") == "pointmaze-map"
    detour = f"pointmaze@{REPO}/config/../config/maps/{WAREHOUSE.name}"
    assert registry.same_env(f"pointmaze@{WAREHOUSE}", detour)
    assert not registry.same_env(f"pointmaze@{WAREHOUSE}", f"pointmaze@{OFFICE}")
    with pytest.raises(ValueError, match="--map needs a maze family"):
        registry.with_map("kitchen", str(WAREHOUSE))
    with pytest.raises(ValueError, match="a map env is"):
        registry.parse_name("cheetah@x.yaml")


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"occupied_thresh": 1.5}, "field 'occupied_thresh': 1.5 is out of range"),
        ({"free_thresh": 0.9}, "field 'free_thresh': 0.9 must be below occupied_thresh"),
        ({"resolution": -1}, "field 'resolution': must be > 0"),
        ({"origin": [0, 0, 0.5]}, "field 'origin': yaw 0.5 is not supported"),
        ({"origin": "here"}, r"field 'origin': expected \[x, y, yaw\]"),
        ({"negate": 2}, "field 'negate'"),
        ({"image": "missing.png"}, "field 'image': .*missing.png does not exist"),
        ({"cell_size": 0.75}, "field 'cell_size': 0.75 m is not a whole number"),
        ({"cell_size": 0.3}, "field 'cell_size': the 100x70 px image is not a grid of 3 px square cells"),
        ({"cell_size": 2.0}, "field 'cell_size': the 100x70 px image is not a grid of 20 px"),
        ({"mode": "bitmap"}, "field 'mode'"),
    ],
)
def test_bad_map_yaml_names_the_file_and_the_field(tmp_path, change, needle):
    path = write_png_map(tmp_path, **change)
    with pytest.raises(maps.MapError, match=needle) as info:
        maps.load(path)
    assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)


def test_bad_maps_without_cells(tmp_path):
    from PIL import Image

    full = write_png_map(tmp_path, layout=["####", "####"])
    with pytest.raises(maps.MapError, match="no free cell"):
        maps.load(full)
    # A pixel-level map (noise): no common block size, far more than 64 cells a side.
    rng = np.random.default_rng(0)
    Image.fromarray((rng.random((200, 150)) > 0.5).astype(np.uint8) * 255).save(tmp_path / "gen.png")
    with pytest.raises(maps.MapError, match="field 'image': gen.png is not a grid of square cells"):
        maps.load(tmp_path / "gen.yaml")
    (tmp_path / "gen.png").write_bytes(b"not a png")
    with pytest.raises(maps.MapError, match="field 'image': .*cannot be read as an image"):
        maps.load(tmp_path / "gen.yaml")
    ragged = tmp_path / "ragged.txt"
    ragged.write_text("####\n#..#\n#...#\n####\n")
    with pytest.raises(maps.MapError, match="line 3 has 5 cells, the first 4: not a grid"):
        maps.load(ragged)
    bad_char = tmp_path / "char.txt"
    bad_char.write_text("####\n#.?#\n####\n")
    with pytest.raises(maps.MapError, match="line 2: '\\?'"):
        maps.load(bad_char)
    with pytest.raises(maps.MapError, match="map file does not exist"):
        maps.load(tmp_path / "nope.yaml")


def test_run_keeps_a_copy_and_refuses_another_map(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    env = f"pointmaze@{write_png_map(src)}"
    run = tmp_path / "run"
    copy = map_runs.record_in_run(run, env)
    assert copy == run / "map" / "gen.yaml" and (run / "map" / "gen.png").is_file()
    record = map_runs.run_record(run)
    assert record["layout_sha256"] == maps.load(copy).sha256
    assert set(record["files"]) == {"gen.yaml", "gen.png"}
    # The original changes: the run still resolves to (and checks against) its own copy.
    write_png_map(src, layout=["..........", "...####..."])
    resolved = map_runs.env_for_run(run, env)
    assert resolved == f"pointmaze@{copy}"
    assert registry.maze_geometry(resolved).maze_map != registry.maze_geometry(env).maze_map
    map_runs.check_run_env(run, env, resolved)
    with pytest.raises(ValueError, match=r"trained on map .*gen.yaml .* not the maze of pointmaze@.*office"):
        map_runs.check_run_env(run, env, f"pointmaze@{OFFICE}")
    with pytest.raises(ValueError, match="not the maze of pointmaze-medium"):
        map_runs.check_run_env(run, env, "pointmaze-medium")
    map_runs.check_run_env(run, "pointmaze-medium", "pointmaze-large")  # named mazes: unchanged freedom
    (run / "map" / "gen.png").write_bytes(b"tampered")
    with pytest.raises(ValueError, match="gen.png: the run's map copy is missing or changed"):
        map_runs.env_for_run(run, env)
