"""Scenes: flights through sim worlds and real floor plans, camera + mapper and visibility sensors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.datagen import scenes as sc


@pytest.fixture(scope="module")
def maze():  # type: ignore[no-untyped-def]
    return sc.sim_world("maze", 2)


class TestFly:
    def test_poses_stay_clear_of_walls(self, maze) -> None:  # type: ignore[no-untyped-def]
        params = sc.SceneParams()
        poses = sc.fly(sc.occupancy_of(maze, params), np.random.default_rng(0), 6.0, params)
        assert len(poses) > 100
        steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
        assert steps.max() < 0.1  # one pose per cell of travel
        assert steps.sum() >= 6.0 - 1e-6
        for n, e, _ in poses[::5]:
            assert maze.is_free(float(n), float(e), params.flight_height_m, radius_m=0.2)

    def test_heading_follows_the_path(self, maze) -> None:  # type: ignore[no-untyped-def]
        params = sc.SceneParams()
        poses = sc.fly(sc.occupancy_of(maze, params), np.random.default_rng(1), 4.0, params)
        d = poses[12, :2] - poses[2, :2]
        err = (math.atan2(d[1], d[0]) - poses[2, 2] + math.pi) % (2 * math.pi) - math.pi
        assert abs(err) < math.radians(30)

    def test_no_free_space(self) -> None:
        occ = sc.OccupancyMap(np.ones((20, 20), bool), (0.0, 0.0), 0.05)
        with pytest.raises(sc.SceneError):
            sc.fly(occ, np.random.default_rng(0), 1.0, sc.SceneParams())


class TestFlightScenes:
    @pytest.mark.parametrize("sensor", ["camera", "visibility"])
    def test_scenes_look_like_the_mapper_output(self, maze, sensor: str) -> None:  # type: ignore[no-untyped-def]
        params = sc.SceneParams(sensor=sensor)
        scenes = list(sc.flight_scenes(maze, 5, np.random.default_rng(0), 3, params))
        assert len(scenes) == 3
        for s in scenes:
            g = s.grid
            assert g.shape == (4, 128, 128) and g.dtype == np.uint8 and s.world_id == 5
            assert (g[:3].sum(axis=0) == 1).all()
            assert g[3, 64, 64] == 1  # the drone is on its own track
            assert g[3].sum() >= 15  # and came from somewhere (1 m of warm-up)
            assert 0.2 < g[2].mean() < 0.95  # a limited field of view leaves much unknown
            assert g[1, 40:64, 56:72].sum() > 0  # it sees ahead, just in front of it

    def test_visibility_sees_only_the_field_of_view(self) -> None:
        omap = sc.OccupancyMap(np.zeros((200, 200), bool), (0.0, 0.0), 0.05)
        sensor = sc.VisibilitySensor(omap, sc.SceneParams())
        sensor.observe(5.0, 5.0, 0.0)  # facing north = +i
        seen_i, seen_j = np.nonzero(sensor.seen)
        d_n = (seen_i + 0.5) * 0.05 - 5.0
        d_e = (seen_j + 0.5) * 0.05 - 5.0
        far = np.hypot(d_n, d_e) > 0.2
        assert np.all(np.abs(np.arctan2(d_e[far], d_n[far])) <= math.radians(87 / 2) + 0.05)
        assert np.hypot(d_n, d_e).max() <= 6.0 + 0.1

    def test_walls_stop_visibility(self) -> None:
        occ = np.zeros((200, 200), bool)
        occ[120, :] = True  # a wall 1 m north of the drone
        omap = sc.OccupancyMap(occ, (0.0, 0.0), 0.05)
        sensor = sc.VisibilitySensor(omap, sc.SceneParams())
        sensor.observe(5.0, 5.0, 0.0)
        assert sensor.seen[120, 100] and not sensor.seen[121:, :].any()

    def test_real_floor_plan_region(self) -> None:
        world = sc.pgm_world("intel")
        params = sc.SceneParams(sensor="visibility")
        scenes = list(sc.flight_scenes(world, 1_000_004, np.random.default_rng(0), 2, params, start_region=(4, 3)))
        assert len(scenes) == 2
        omap = sc.occupancy_of(world, params)
        rows = omap.occ.shape[0] // 3
        i0, _ = omap.to_cell(scenes[0].pose[0], scenes[0].pose[1])
        assert rows - 40 <= i0 < 2 * rows + 40  # started in the middle region, flew a few metres at most

    def test_unknown_world_and_sensor(self, maze) -> None:  # type: ignore[no-untyped-def]
        with pytest.raises(sc.SceneError):
            sc.sim_world("castle", 0)
        with pytest.raises(sc.SceneError):
            sc.pgm_world("louvre")
        with pytest.raises(sc.SceneError):
            list(sc.flight_scenes(maze, 0, np.random.default_rng(0), 1, sc.SceneParams(sensor="lidar")))
