"""Worlds: occupancy slices, file formats, PGM import, procedural generation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.frames import PoseNED
from sim.world import (
    WORLD_KEYS,
    World,
    WorldError,
    grid_to_rects,
    load_world,
    read_pgm_occupancy,
    save_world,
    world_from_dict,
    world_from_pgm,
)
from sim.world_gen import KINDS, generate_world

_ANY_YAML = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=8), inner, max_size=6)),
    max_leaves=20,
)

REAL_MAPS = Path(__file__).resolve().parents[3] / "shared" / "data" / "real-maps"
SHIPPED = Path(__file__).resolve().parents[2] / "sim" / "worlds"


def _write_pgm(path: Path, pixels: np.ndarray) -> None:
    h, w = pixels.shape
    path.write_bytes(f"P5\n{w} {h}\n255\n".encode() + pixels.astype(np.uint8).tobytes())


class TestOccupancy:
    def test_wall_cells(self) -> None:
        world = World(boxes=[[3.0, 3.2, -5.0, 5.0, -2.6, 0.0]])
        grid, (on, oe) = world.occupancy(1.0, 0.1)
        assert (on, oe) == (0.0, -5.0)
        rows = np.nonzero(grid.any(axis=1))[0]
        centres_n = on + (rows + 0.5) * 0.1
        assert np.allclose(centres_n, [3.05, 3.15])
        assert grid[rows].all()

    def test_height_selects_boxes(self) -> None:
        world = World(boxes=[[0.0, 1.0, 0.0, 1.0, -0.5, 0.0], [2.0, 3.0, 0.0, 1.0, -2.5, 0.0]])
        low, _ = world.occupancy(0.3, 0.1)
        high, _ = world.occupancy(1.0, 0.1)
        assert low.sum() == 200 and high.sum() == 100
        assert world.is_free(0.5, 0.5, 1.0) and not world.is_free(0.5, 0.5, 0.3)

    def test_bad_resolution(self) -> None:
        with pytest.raises(WorldError):
            World(boxes=[[0, 1, 0, 1, -1, 0]]).occupancy(1.0, 0.0)

    def test_rects_cover_exactly(self) -> None:
        rng = np.random.default_rng(3)
        occ = rng.random((40, 50)) < 0.4
        back = np.zeros_like(occ)
        for r0, r1, c0, c1 in grid_to_rects(occ):
            assert not back[r0:r1, c0:c1].any()  # disjoint
            back[r0:r1, c0:c1] = True
        assert np.array_equal(back, occ)


class TestFiles:
    def test_yaml_and_json_round_trip(self, tmp_path: Path) -> None:
        world = generate_world("corridor_T", 4)
        for name in ("w.yaml", "w.json"):
            save_world(world, tmp_path / name)
            back = load_world(tmp_path / name)
            assert np.allclose(back.boxes, world.boxes, atol=1e-4)
            assert back.route == world.route and back.junctions == world.junctions
            assert np.allclose(back.centerline_ne, world.centerline_ne, atol=1e-4)
            assert np.array_equal(back.occupancy(1.0, 0.05)[0], world.occupancy(1.0, 0.05)[0])

    def test_shipped_worlds_load(self) -> None:
        files = sorted(SHIPPED.glob("*.yaml"))
        assert files
        for f in files:
            world = load_world(f)
            assert world.is_free(world.start.north_m, world.start.east_m, -world.start.down_m, 0.2)

    @pytest.mark.parametrize(
        "text, match",
        [
            ("name: x\n", "missing 'boxes'"),
            ("boxes: [[0, 1, 0, 1, 0]]\n", "boxes"),
            ("boxes: [[1, 0, 0, 1, -1, 0]]\n", "min greater than max"),
            ("boxes: []\nroute: [up]\n", "route"),
            ("boxes: []\nwalls: []\n", "unknown keys"),
            ("boxes: [\n", "not valid YAML"),
            ("- 1\n- 2\n", "mapping"),
            ("boxes: []\nstart: {north_m: nope}\n", "start.north_m"),
            ("boxes: []\njunctions: [{north_m: 1, east_m: 0, exits: [back], choice: left}]\n", "junctions"),
            ("boxes: [[0, 1e12, 0, 1, -1, 0]]\n", "beyond"),
            ("boxes: []\ncenterline_ne: [[0, 0], [1, .nan]]\n", "centerline_ne"),
            ("boxes: []\nstart: {q_wxyz: [a, 0, 0, 0]}\n", "q_wxyz"),
            ("boxes: []\nstart: {q_wxyz: [.nan, 0, 0, 0]}\n", "q_wxyz"),
            ("boxes: []\nstart: {q_wxyz: [0, 0, 0, 0]}\n", "unit quaternion"),
            ("boxes: []\nceiling_height_m: -1\n", "ceiling_height_m"),
            ("boxes: []\njunctions: [{north_m: 1, east_m: 0, exits: [left], choice: left, width_m: 0}]\n", "width"),
        ],
    )
    def test_bad_files(self, tmp_path: Path, text: str, match: str) -> None:
        path = tmp_path / "bad.yaml"
        path.write_text(text)
        with pytest.raises(WorldError, match=match):
            load_world(path)

    def test_missing_and_bad_json(self, tmp_path: Path) -> None:
        with pytest.raises(WorldError, match="not found"):
            load_world(tmp_path / "none.yaml")
        (tmp_path / "bad.json").write_text("{")
        with pytest.raises(WorldError, match="JSON"):
            load_world(tmp_path / "bad.json")
        (tmp_path / "nan.json").write_text(json.dumps({"boxes": [[0, 1, 0, 1, -1, float("nan")]]}))
        with pytest.raises(WorldError, match="NaN"):
            load_world(tmp_path / "nan.json")


class TestPgm:
    def test_small_map_cells(self, tmp_path: Path) -> None:
        pixels = np.full((6, 8), 254)
        pixels[0, :] = 0  # top row occupied -> northmost grid row
        pixels[3, 2] = 0
        pixels[5, 7] = 205  # unknown
        _write_pgm(tmp_path / "m.pgm", pixels)
        world = world_from_pgm(tmp_path / "m.pgm", 0.5, wall_height_m=2.0, unknown_as_occupied=False)
        grid, origin = world.occupancy(1.0, 0.5)
        assert origin == (0.0, 0.0) and grid.shape == (6, 8)
        expected = (pixels == 0)[::-1]
        assert np.array_equal(grid, expected)
        assert world.occupancy(2.5, 0.5)[0].sum() == 0  # above the walls
        with_unknown = world_from_pgm(tmp_path / "m.pgm", 0.5).occupancy(1.0, 0.5)[0]
        assert with_unknown[0, 7] and not grid[0, 7]
        assert world.is_free(world.start.north_m, world.start.east_m, 1.0)

    @pytest.mark.parametrize("name", ["intel.pgm", "willow-full-0.05.pgm"])
    def test_real_maps_reproduced(self, name: str) -> None:
        path = REAL_MAPS / name
        if not path.is_file():
            pytest.skip(f"{path} not available")
        world = world_from_pgm(path, 0.05)
        grid, origin = world.occupancy(1.0, 0.05)
        expected = read_pgm_occupancy(path)[::-1]
        assert origin == (0.0, 0.0)
        assert np.array_equal(grid, expected)
        assert len(world.boxes) < expected.sum() / 10  # merged, not one box per cell

    def test_bad_images(self, tmp_path: Path) -> None:
        with pytest.raises(WorldError, match="not found"):
            world_from_pgm(tmp_path / "none.pgm", 0.05)
        (tmp_path / "text.pgm").write_text("hello")
        with pytest.raises(WorldError, match="unreadable"):
            world_from_pgm(tmp_path / "text.pgm", 0.05)
        _write_pgm(tmp_path / "solid.pgm", np.zeros((4, 4)))
        with pytest.raises(WorldError, match="no free"):
            world_from_pgm(tmp_path / "solid.pgm", 0.05)


class TestGenerate:
    @pytest.mark.parametrize("kind", KINDS)
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_kinds_are_flyable(self, kind: str, seed: int) -> None:
        world = generate_world(kind, seed)
        h = -world.start.down_m
        assert world.is_free(world.start.north_m, world.start.east_m, h, 0.3)
        # the centre-line is free with a drone radius all along (sampled every 10 cm)
        line = world.centerline_ne
        assert len(line) >= 2
        for a, b in zip(line[:-1], line[1:], strict=True):
            for t in np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(b - a) / 0.1))):
                p = a + t * (b - a)
                assert world.is_free(float(p[0]), float(p[1]), h, 0.2), (kind, seed, p)
        for j in world.junctions:
            assert world.is_free(j.north_m, j.east_m, h, 0.3)
            assert j.choice in j.exits

    def test_same_seed_same_world(self) -> None:
        for kind in KINDS:
            a, b = generate_world(kind, 11), generate_world(kind, 11)
            assert np.array_equal(a.boxes, b.boxes) and a.route == b.route
        assert not np.array_equal(generate_world("maze", 1).boxes, generate_world("maze", 2).boxes)

    def test_forced_route(self) -> None:
        world = generate_world("maze", 5, route=["left", "straight", "right"])
        assert world.route == ["left", "straight", "right"]
        assert len(world.junctions) == 3
        x = generate_world("corridor_X", 0, route=["straight"])
        assert x.junctions[0].exits == ("left", "straight", "right") and x.route == ["straight"]
        t = generate_world("corridor_T", 0, route=["left"])
        assert "left" in t.junctions[0].exits and len(t.junctions[0].exits) == 2

    def test_widths_in_range(self) -> None:
        widths = [j.width_m for s in range(10) for j in generate_world("maze", s).junctions]
        assert min(widths) >= 0.9 - 1e-9 and max(widths) <= 4.0 + 1e-9
        assert max(widths) - min(widths) > 1.0  # they do vary

    def test_clutter_varies_with_height(self) -> None:
        world = generate_world("clutter", 2)
        low, _ = world.occupancy(0.2, 0.05)
        high, _ = world.occupancy(2.2, 0.05)
        assert low.sum() > high.sum()

    def test_rooms_have_doors(self) -> None:
        world = generate_world("rooms", 3)
        nx, ny = world.extras["rooms"]
        assert len(world.extras["doors_ne"]) == nx * ny - 1  # a spanning tree

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            ({"kind": "cave"}, "unknown world kind"),
            ({"kind": "corridor_L", "route": ["straight"]}, "cannot be passed"),
            ({"kind": "corridor_X", "route": ["left", "left"]}, "one junction"),
            ({"kind": "maze", "route": ["back"]}, "route"),
            ({"kind": "maze", "width_range_m": (3.0, 1.0)}, "width_range_m"),
            ({"kind": "maze", "colour": "red"}, "bad world parameter"),
        ],
    )
    def test_bad_requests(self, kwargs: dict, match: str) -> None:
        with pytest.raises(WorldError, match=match):
            generate_world(**kwargs)

    def test_start_pose_type(self) -> None:
        assert isinstance(generate_world("dead_end", 0).start, PoseNED)


class TestHostileFiles:
    def test_picture_is_named_after_the_argument_not_the_file(self, tmp_path: Path, monkeypatch) -> None:
        from common.cli import main

        victim = tmp_path / "victim"
        world = tmp_path / "w.yaml"
        world.write_text(f"name: {victim}\nboxes: [[0, 1, 0, 1, -1, 0]]\n")
        monkeypatch.chdir(tmp_path)
        assert main(["sim", "worlds", "show", str(world)]) == 0
        assert (tmp_path / "w.png").is_file() and not victim.with_suffix(".png").exists()

    def test_a_huge_world_is_refused_before_it_is_rastered(self) -> None:
        world = World(np.array([[0.0, 1.0, 0.0, 1.0, -1.0, 0.0], [1900.0, 1901.0, 1900.0, 1901.0, -1.0, 0.0]]))
        with pytest.raises(WorldError, match="too large"):
            world.occupancy(1.0, 0.05)

    @settings(max_examples=300, deadline=None)
    @given(st.dictionaries(st.sampled_from(sorted(WORLD_KEYS)), _ANY_YAML, max_size=6))
    def test_any_mapping_gives_a_world_or_world_error(self, data: dict) -> None:
        try:
            world_from_dict({"boxes": [], **data})
        except WorldError:
            pass

    @settings(max_examples=300, deadline=None)
    @given(st.text(max_size=200))
    def test_any_text_gives_a_world_or_world_error(self, tmp_path_factory, text: str) -> None:
        path = tmp_path_factory.mktemp("fuzz") / "w.yaml"
        path.write_text(text)
        try:
            load_world(path)
        except WorldError:
            pass
