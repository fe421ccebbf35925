import tomllib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import Config, ConfigError, dump_config, load_config


def test_defaults_have_reasons():
    import dataclasses

    for section in dataclasses.fields(Config):
        for f in dataclasses.fields(getattr(Config(), section.name)):
            assert f.metadata.get("why"), f"{section.name}.{f.name} has no reason"


def test_file_and_override(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[map]\nresolution_m = 0.1\n[transport]\nconnect = ["tcp/127.0.0.1:7447"]\n')
    cfg = load_config(path, ["map.rows=64", "transport.drone_id=alpha", "pilot.max_speed_m_s=1"])
    assert cfg.map.resolution_m == 0.1
    assert cfg.map.rows == 64
    assert cfg.transport.drone_id == "alpha"
    assert cfg.transport.connect == ["tcp/127.0.0.1:7447"]
    assert cfg.pilot.max_speed_m_s == 1.0 and isinstance(cfg.pilot.max_speed_m_s, float)


@pytest.mark.parametrize(
    "override, match",
    [
        ("map.nope=1", "unknown key 'map.nope'"),
        ("nosection.x=1", "unknown config section"),
        ("map.rows=abc", "map.rows: expected int"),
        ("map.rows=1.5", "map.rows: expected int"),
        ("transport.multicast_scouting=1", "expected bool"),
        ("map.rows", "section.key=value"),
        ("transport.listen=[1]", r"listen\[0\]"),
        ("planner.waypoints='astar'", "planner.waypoints: 'astar' is not one of tsnet, checked, geodesic"),
        ("train.tsnet_targets='rrt'", "train.tsnet_targets: 'rrt' is not one of labeller, geodesic"),
        ("train.device='gpu'", "train.device: 'gpu' is not one of cpu, cuda, auto"),
    ],
)
def test_bad_overrides(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, [override])


def test_missing_and_broken_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[map\nrows=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_dump_round_trips(tmp_path):
    cfg = load_config(None, ["map.rows=96", 'transport.listen=["tcp/127.0.0.1:1"]'])
    text = dump_config(cfg)
    tomllib.loads(text)
    path = tmp_path / "dump.toml"
    path.write_text(text)
    assert load_config(path) == cfg


def test_docs_configuration_page_is_generated_from_the_defaults() -> None:
    from pathlib import Path

    from common.config import reference_markdown

    page = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"
    assert page.read_text() == reference_markdown(), "regenerate: python -m common.config > docs/configuration.md"
    assert "| `threads` |" in page.read_text() and "`tsnet`, `checked`, `geodesic`" in page.read_text()


def test_a_folder_as_config_file_is_one_line(tmp_path) -> None:
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path)


_KEYS = [f"{s}.{k}" for s, k in (("pilot", "max_speed_m_s"), ("map", "rows"), ("transport", "listen"), ("sim", "x"))]


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=200))
def test_any_config_text_gives_a_config_or_config_error(tmp_path_factory, text: str) -> None:
    path = tmp_path_factory.mktemp("cfg") / "c.toml"
    path.write_text(text)
    try:
        load_config(path)
    except ConfigError:
        pass


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.one_of(st.text(max_size=30), st.builds("{}={}".format, st.sampled_from(_KEYS), st.text(max_size=12))),
        max_size=4,
    )
)
def test_any_override_gives_a_config_or_config_error(overrides: list[str]) -> None:
    try:
        load_config(None, overrides)
    except ConfigError:
        pass


@pytest.mark.parametrize(
    "override, match",
    [
        ("pilot.max_speed_m_s=nan", "finite"),
        ("pilot.max_speed_m_s=-5.0", "outside"),
        ("pilot.setpoint_hz=0.0", "outside"),
        ('pilot.link_lost_action="lnad"', "not one of"),
        ('transport.mode="router"', "not one of"),
        ("map.p_hit=1.5", "outside"),
        ("map.publish_hz=0.0", "outside"),  # the rate rule: every *_hz above 0
        ("camera.fps=0", "outside"),
        ("pilot.plan_timeout_s=-1.0", "outside"),  # the default rule: numbers not listed are >= 0
        ("map.camera_clock_offset_s=inf", "finite"),
        ("preflight.link_max_latency_ms=5000", "outside"),  # it would wait for beats the pilot no longer keeps
        ("preflight.wait_s=30", "outside"),
    ],
)
def test_every_value_is_checked_once_at_load(override: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_config(None, [override])


def test_signed_fields_take_negative_values() -> None:
    cfg = load_config(None, ["map.camera_clock_offset_s=-0.02", "camera.pitch_rad=-0.2"])
    assert cfg.map.camera_clock_offset_s == -0.02 and cfg.camera.pitch_rad == -0.2


def test_the_defaults_pass_their_own_checks() -> None:
    from common.config import CHOICES, RANGES, check_values

    check_values(Config())
    sections = {f.name: getattr(Config(), f.name) for f in __import__("dataclasses").fields(Config())}
    for section, key in [*CHOICES, *RANGES]:  # every rule names a real field
        assert hasattr(sections[section], key), f"{section}.{key}"
