import subprocess
import sys

import pytest
from typer.testing import CliRunner

from cari4d.cli import app

COMMANDS = ["run", "demo", "synth", "eval", "benchmark", "view", "export", "batch", "train", "config"]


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


def _options_of_every_command() -> set[str]:
    import typer.main

    group = typer.main.get_command(app)
    return {opt for cmd in [group, *group.commands.values()] for p in cmd.params
            for opt in [*getattr(p, "opts", []), *getattr(p, "secondary_opts", [])] if opt.startswith("--")} | {"--help"}


# Flags of other tools that messages name in their fix (rerun's viewer, ffmpeg, pip)
OTHER_TOOLS = {"--web-viewer"}


def test_every_flag_a_message_names_exists():
    """An error message that names a flag names one the user can type: a `cari4d` option (or a
    flag of the other tool the message tells them to run)."""
    import re
    from pathlib import Path

    from cari4d.run.config import RunConfig
    from cari4d.run.config_flags import flag_rows

    # the flags generated from the config (`--joint-opt.n-steps`, `--no-temporal.enabled`): the
    # pattern below stops at the dot, so their first part stands for them
    generated = {flag.split(".")[0] for flag, _, _ in flag_rows(RunConfig())}
    known = _options_of_every_command() | OTHER_TOOLS | generated | {"--no-" + f[2:] for f in generated} | {"--no-"}
    src = Path(__file__).resolve().parents[1] / "src" / "cari4d"
    named = {m for p in src.rglob("*.py") for m in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]+", p.read_text())}
    assert named - known == set(), "messages name flags that no command has"


@pytest.mark.parametrize("args, says", [
    (["--fov", "5"], "--fov 5.0 is outside"),
    (["--fov", "175"], "--fov 175.0 is outside"),
    (["--max-size", "10"], "--max-size 10 is too small"),
    (["--fx", "-3"], "--fx -3.0 is not a focal length"),
    (["--depth", "lidar"], "'lidar' is not one of"),
])
def test_bad_run_flags_are_one_sentence_before_any_work(tmp_path, args, says):
    res = CliRunner().invoke(app, ["run", str(tmp_path / "clip.mp4"), "--out", str(tmp_path / "o"), *args])
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert "Traceback" not in res.output and len(lines) <= 3 and says in res.output


def test_version_is_the_package_s():
    from cari4d import __version__

    res = CliRunner().invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"cari4d {__version__}"
