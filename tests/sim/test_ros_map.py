"""ROS map_server maps: the YAML's keys, map_server's pixel rules, bounded reading, worlds from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from sim import ros_map
from sim.ros_map import RosMapError, map_params, read_ros_map, resample
from sim.world import WorldError, load_world, read_pgm_occupancy, world_from_ros_map

REAL_MAPS = Path(__file__).resolve().parents[3] / "shared" / "data" / "real-maps"


def _map(tmp_path: Path, pixels: np.ndarray, yaml_text: str, image: str = "m.png") -> Path:
    Image.fromarray(pixels).save(tmp_path / image)  # Pillow's own PNG (16-bit grey, RGB, RGBA by the array)
    path = tmp_path / "m.yaml"
    path.write_text(f"image: {image}\n" + yaml_text)
    return path


def test_the_willow_floor_plan_through_a_yaml_reads_as_the_pgm_reader_does(tmp_path: Path) -> None:
    pgm = REAL_MAPS / "willow-full-0.05.pgm"
    if not pgm.is_file():
        pytest.skip(f"{pgm} not available")
    path = tmp_path / "willow.yaml"
    # as navigation_stage's willow map YAML (map_server's defaults written out)
    path.write_text(
        f"image: {pgm}\nresolution: 0.05\norigin: [-2.5, -4.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    m = read_ros_map(path)
    assert m.resolution_m == 0.05 and m.origin_ne_m == (-4.0, -2.5)  # origin [x east, y north]
    np.testing.assert_array_equal(m.solid(), read_pgm_occupancy(pgm))
    np.testing.assert_array_equal(m.solid(unknown_as_occupied=False), read_pgm_occupancy(pgm, False))
    world = load_world(path)  # `forkpath sim --world willow.yaml` and the flight benchmark's --map take this way
    assert world.kind == "pgm" and world.extras["resolution_m"] == 0.05
    occ, origin = world.occupancy(1.0, 0.05)
    assert origin == pytest.approx((-4.0, -2.5))
    np.testing.assert_array_equal(occ, m.solid()[::-1])


def test_trinary_scale_raw_and_negate_follow_map_server(tmp_path: Path) -> None:
    grey = np.array([[0, 100, 205, 254, 255]], dtype=np.uint8)  # occupancy 1.0, 0.61, 0.196, 0.004, 0
    m = read_ros_map(_map(tmp_path, grey, "resolution: 0.1\n"))
    assert m.occupied.tolist() == [[True, False, False, False, False]]
    assert m.unknown.tolist() == [[False, True, True, False, False]]  # 205: 0.196 is not below free_thresh
    neg = read_ros_map(_map(tmp_path, grey, "resolution: 0.1\nnegate: 1\n"))
    assert neg.occupied.tolist() == [[False, False, True, True, True]]
    raw = np.array([[0, 50, 100, 101, 255]], dtype=np.uint8)  # raw: the grey level is the occupancy in percent
    r = read_ros_map(_map(tmp_path, raw, "resolution: 0.1\nmode: raw\n"))
    assert r.occupied.tolist() == [[False, False, True, False, False]]
    assert r.unknown.tolist() == [[False, True, False, True, True]]
    # scale: a transparent pixel is unknown, whatever its grey
    rgba = np.zeros((1, 2, 4), dtype=np.uint8)
    rgba[0, :, 3] = [255, 0]
    s = read_ros_map(_map(tmp_path, rgba, "resolution: 0.1\nmode: scale\n"))
    assert s.occupied.tolist() == [[True, False]] and s.unknown.tolist() == [[False, True]]


def test_sixteen_bit_and_colour_images_use_their_own_maximum(tmp_path: Path) -> None:
    wide = np.array([[0, 65535]], dtype=np.uint16)
    m = read_ros_map(_map(tmp_path, wide, "resolution: 0.05\n", image="m16.png"))
    assert m.occupied.tolist() == [[True, False]] and not m.unknown.any()
    rgb = np.array([[[0, 0, 0], [255, 255, 255], [255, 0, 0]]], dtype=np.uint8)  # mean of red alone: 85, occupied
    c = read_ros_map(_map(tmp_path, rgb, "resolution: 0.05\n", image="c.png"))
    assert c.occupied.tolist() == [[True, False, True]]


@pytest.mark.parametrize(
    ("yaml_text", "message"),
    [
        ("resolution: 0\n", "'resolution' 0.0 m is outside"),
        ("resolution: .nan\n", "'resolution' must be a finite number"),
        ("resolution: true\n", "'resolution' must be a finite number"),
        ("resolution: '5cm'\n", "'resolution' must be a finite number"),
        ("resolution: 2.0\n", "outside 0.005-1.0 m"),
        ("resolution: 0.05\norigin: [1, 2]\n", "'origin' must be [x, y, yaw]"),
        ("resolution: 0.05\norigin: [1, .inf, 0]\n", "'origin' must be [x, y, yaw]"),
        ("resolution: 0.05\nnegate: 2\n", "'negate' must be 0 or 1"),
        ("resolution: 0.05\noccupied_thresh: 0.1\nfree_thresh: 0.5\n", "need 0 <= free_thresh"),
        ("resolution: 0.05\nmode: ternary\n", "'mode' must be one of trinary, scale, raw"),
    ],
)
def test_bad_values_get_one_line_naming_the_key(tmp_path: Path, yaml_text: str, message: str) -> None:
    path = _map(tmp_path, np.zeros((2, 2), np.uint8), yaml_text)
    with pytest.raises(RosMapError, match=message.replace("[", r"\[").replace("(", r"\(")) as info:
        read_ros_map(path)
    assert "\n" not in str(info.value)


def test_bad_files_get_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(RosMapError, match="map file not found"):
        read_ros_map(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text("image: [unclosed\n")
    with pytest.raises(RosMapError, match="not valid YAML"):
        read_ros_map(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(RosMapError, match="not a map_server map"):
        read_ros_map(tmp_path / "list.yaml")
    (tmp_path / "noimage.yaml").write_text("image: gone.pgm\nresolution: 0.05\n")
    with pytest.raises(RosMapError, match="map image not found"):
        read_ros_map(tmp_path / "noimage.yaml")
    (tmp_path / "text.pgm").write_text("not an image")
    (tmp_path / "text.yaml").write_text("image: text.pgm\nresolution: 0.05\n")
    with pytest.raises(RosMapError, match="unreadable image"):
        read_ros_map(tmp_path / "text.yaml")
    monkeypatch.setattr(ros_map, "MAX_YAML_BYTES", 64)
    (tmp_path / "big.yaml").write_text("image: m.png\nresolution: 0.05\n# " + "x" * 100 + "\n")
    with pytest.raises(RosMapError, match="larger than 64 bytes"):
        read_ros_map(tmp_path / "big.yaml")


def test_the_pixel_count_is_checked_before_the_pixels_are_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _map(tmp_path, np.zeros((40, 50), np.uint8), "resolution: 0.05\n")
    monkeypatch.setattr(ros_map, "MAX_PIXELS", 1999)
    loaded = []
    monkeypatch.setattr(Image.Image, "load", lambda self: loaded.append(1))
    with pytest.raises(RosMapError, match="50 x 40 pixels, more than 1999"):
        read_ros_map(path)
    assert not loaded


def test_a_world_from_a_map_with_no_free_cell_is_refused(tmp_path: Path) -> None:
    path = _map(tmp_path, np.zeros((4, 4), np.uint8), "resolution: 0.05\n")
    with pytest.raises(WorldError, match="no free cell"):
        world_from_ros_map(path)
    with pytest.raises(WorldError, match="'resolution'"):
        world_from_ros_map(_map(tmp_path, np.zeros((4, 4), np.uint8), "resolution: -1\n"))


def test_resampling_keeps_a_one_cell_wall_and_repeats_cells_when_finer() -> None:
    solid = np.zeros((10, 10), bool)
    solid[:, 3] = True  # a 2.5 cm wall on 2.5 cm cells
    coarse = resample(solid, 0.025, 0.05)
    assert coarse.shape == (5, 5) and coarse[:, 1].all() and coarse.sum() == 5
    fine = resample(coarse, 0.05, 0.025)
    assert fine.shape == (10, 10) and fine[:, 2:4].all() and fine.sum() == 20
    odd = resample(solid, 0.03, 0.05)  # not a whole ratio: every target cell over the wall's span stays solid
    assert odd.shape == (6, 6) and odd.any(axis=0).sum() >= 1 and odd[:, odd.any(axis=0)].all()
    np.testing.assert_array_equal(resample(solid, 0.05, 0.05), solid)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.dictionaries(
        st.sampled_from(["image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode", "x"]),
        st.one_of(
            st.none(),
            st.booleans(),
            st.integers(-5, 5),
            st.floats(allow_nan=True, allow_infinity=True),
            st.text(max_size=6),
            st.lists(st.one_of(st.floats(), st.integers(), st.text(max_size=2)), max_size=4),
        ),
        max_size=8,
    )
)
def test_any_yaml_mapping_is_read_or_refused_with_a_map_error(tmp_path: Path, data: dict) -> None:
    try:
        p = map_params(data, tmp_path, "fuzz.yaml")
    except RosMapError:
        return
    assert ros_map.RESOLUTION_RANGE_M[0] <= p.resolution_m <= ros_map.RESOLUTION_RANGE_M[1]
    assert 0.0 <= p.free_thresh <= p.occupied_thresh <= 1.0 and p.mode in ros_map.MODES


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300), st.binary(max_size=300))
def test_any_bytes_as_the_yaml_or_the_image_give_a_map_or_one_map_error(
    tmp_path: Path, yaml_bytes: bytes, image_bytes: bytes
) -> None:
    (tmp_path / "f.yaml").write_bytes(yaml_bytes)
    (tmp_path / "i.yaml").write_text("image: i.pgm\nresolution: 0.05\n")
    (tmp_path / "i.pgm").write_bytes(b"P5\n4 3\n255\n" + image_bytes)
    for name in ("f.yaml", "i.yaml"):
        try:
            m = read_ros_map(tmp_path / name)
        except RosMapError as exc:
            assert "\n" not in str(exc)
        else:
            assert m.occupied.shape == m.unknown.shape and not (m.occupied & m.unknown).any()
