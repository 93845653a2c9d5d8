import subprocess
import sys

import pytest
from typer.testing import CliRunner

from cari4d.cli import app

COMMANDS = ["run", "demo", "synth", "eval", "benchmark", "view", "export", "batch", "train"]


def test_help_lists_every_subcommand():
    out = CliRunner().invoke(app, ["--help"]).output
    for c in COMMANDS:
        assert c in out


@pytest.mark.parametrize("cmd", COMMANDS)
def test_each_subcommand_has_help(cmd):
    res = CliRunner().invoke(app, [cmd, "--help"])
    assert res.exit_code == 0, res.output
    assert "Usage" in res.output


def test_user_error_is_one_line_without_traceback(tmp_path):
    res = CliRunner().invoke(app, ["eval", str(tmp_path / "missing.npz"), str(tmp_path / "gt.npz")])
    assert res.exit_code == 1
    assert "Traceback" not in res.output
    assert "does not exist" in res.output


def test_import_is_light():
    code = "import sys, cari4d, cari4d.cli; print(sorted(m for m in ('torch', 'anny', 'mediapipe', 'trimesh') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
