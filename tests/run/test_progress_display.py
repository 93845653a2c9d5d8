"""The runner's progress display: rich bars on a terminal; on a file or a pipe (a log, CI) one plain
line per stage, written when the stage finishes (its name and seconds) or is found cached."""

import io
import re
import time

import pytest

from cari4d.run.runner import ProgressDisplay


@pytest.fixture(autouse=True)
def _no_forced_terminal(monkeypatch):
    for name in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "JUPYTER_COLUMNS"):
        monkeypatch.delenv(name, raising=False)


def _play(display):
    with display as d:
        d.note("human_observe", "cached")
        update = d.stage("human_fit")
        update(1, 3)
        time.sleep(0.05)
        update(3, 3)
        d.finish()
        d.stage("depth")  # a stage that reports no progress: the next stage() closes it
        d.stage("joint_opt")
        d.finish()


def test_a_stream_that_is_not_a_terminal_gets_one_plain_line_per_stage():
    out = io.StringIO()
    _play(ProgressDisplay(True, stream=out))
    lines = out.getvalue().splitlines()
    assert len(lines) == 4, lines
    assert re.fullmatch(r"human_observe\s+cached", lines[0])
    for line, name in zip(lines[1:], ("human_fit", "depth", "joint_opt")):
        m = re.fullmatch(rf"{name}\s+done in (\d+\.\d) s", line)
        assert m, line
    assert float(re.search(r"(\d+\.\d) s", lines[1]).group(1)) >= 0.0
    assert "\x1b" not in out.getvalue() and "━" not in out.getvalue()  # no escape codes, no bars


def test_each_line_is_written_when_its_stage_finishes():
    out = io.StringIO()
    with ProgressDisplay(True, stream=out) as d:
        d.stage("human_fit")
        assert out.getvalue() == ""  # running: nothing yet
        d.finish()
        assert out.getvalue().startswith("human_fit")
        d.stage("depth")
        assert out.getvalue().count("\n") == 1
    # leaving the display without finish (an error in the stage) writes no "done" line
    assert "depth" not in out.getvalue()


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_a_terminal_gets_rich_bars_not_plain_lines():
    out = _Tty()
    _play(ProgressDisplay(True, stream=out))
    text = out.getvalue()
    assert "done in" not in text
    assert "human_fit" in text and "3/3" in text


def test_disabled_is_silent():
    out = io.StringIO()
    _play(ProgressDisplay(False, stream=out))
    assert out.getvalue() == ""
