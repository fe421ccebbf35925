import subprocess
import sys

import pytest

from common.cli import COMMANDS, UserError, main, parse_route


def test_top_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_no_command_is_usage_error(capsys):
    assert main([]) == 2


def test_unknown_command():
    with pytest.raises(SystemExit):
        main(["fly-to-the-moon"])


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_subcommand_has_help(name):
    proc = subprocess.run(
        [sys.executable, "-m", "common.cli", name, "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert f"forkpath {name}" in proc.stdout


def test_bad_config_is_one_line_error():
    proc = subprocess.run(
        [sys.executable, "-m", "common.cli", "groundstation", "--set", "map.rows=abc", "--print-config"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "map.rows: expected int" in proc.stderr


def test_parse_route():
    assert parse_route("left, straight,right") == ["left", "straight", "right"]
    with pytest.raises(UserError, match="route choices"):
        parse_route("left,up")
    assert parse_route("") == [] and parse_route(None) == []
