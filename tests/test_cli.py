"""The command line: every sub-command builds, bad input is one clear line and exit code 2."""

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from nolo.cli import app

runner = CliRunner()


@pytest.mark.parametrize("command", ["collect", "label", "train", "eval", "info", "map", "demo"])
def test_every_command_has_help(command):
    result = runner.invoke(app, [command, "--help"])
    assert result.exit_code == 0, result.output


def test_bad_input_is_one_line_with_exit_code_2(tmp_path):
    cases = [
        ["collect", "--out", str(tmp_path), "--family", "castles"],
        ["collect", "--out", str(tmp_path), "--scene", "apartments-99"],
        ["collect", "--out", str(tmp_path), "--resolution", "33", "--limit", "1"],
        ["info", str(tmp_path / "missing")],
        ["map", str(tmp_path / "missing")],
        ["label", str(tmp_path / "missing.mp4")],
        ["label", str(tmp_path), "--family", "castles"],
        ["train", "--data", str(tmp_path / "missing"), "--run", str(tmp_path / "run")],
        ["train", "--data", str(tmp_path), "--run", str(tmp_path / "run"), "model.no_such_field=1"],
        ["eval", str(tmp_path / "missing"), "--out", str(tmp_path / "res"), "--method", "random=random"],
        ["eval", str(tmp_path), "--out", str(tmp_path / "res"), "--method", "nolo=teleport"],
    ]
    for args in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        lines = [line for line in result.output.strip().splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), (args, result.output)


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "nolo.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "collect" in out.stdout
