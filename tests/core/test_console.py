"""`quiet_native_stderr`: what is written to file descriptor 2 (as native code writes it) disappears
for the block and comes back after it, an exception included; Python's own stderr, warnings and
our error lines stay visible; ``cari4d -v`` (CARI4D_VERBOSE) turns the silencing off."""

import os
import subprocess
import sys
import textwrap

import pytest

from cari4d.core.console import VERBOSE_ENV, quiet_native_stderr, set_verbose, verbose


def _stderr_of(code: str, verbose_env: bool = False) -> str:
    env = {k: v for k, v in os.environ.items() if k != VERBOSE_ENV}
    if verbose_env:
        env[VERBOSE_ENV] = "1"
    res = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                         env=env, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stderr


def test_fd2_writes_vanish_in_the_block_and_python_stderr_stays():
    err = _stderr_of("""
        import os, sys, warnings
        from cari4d.core.console import quiet_native_stderr
        os.write(2, b"native-before\\n")
        with quiet_native_stderr():
            os.write(2, b"NATIVE-INSIDE\\n")
            print("python-inside", file=sys.stderr)
            warnings.warn("warning-inside")
        os.write(2, b"native-after\\n")
        assert sys.stderr is sys.__stderr__
    """)
    assert "NATIVE-INSIDE" not in err
    assert "native-before" in err and "native-after" in err
    assert "python-inside" in err and "warning-inside" in err


def test_fd2_comes_back_after_an_exception_and_the_error_is_shown():
    err = _stderr_of("""
        import os, sys
        from cari4d.core.console import quiet_native_stderr
        try:
            with quiet_native_stderr():
                os.write(2, b"NATIVE-INSIDE\\n")
                raise RuntimeError("boom")
        except RuntimeError as exc:
            print(f"error: {exc}", file=sys.stderr)
        os.write(2, b"native-after\\n")
        assert sys.stderr is sys.__stderr__
    """)
    assert "NATIVE-INSIDE" not in err
    assert "error: boom" in err and "native-after" in err


def test_verbose_does_not_swallow():
    err = _stderr_of("""
        import os
        from cari4d.core.console import quiet_native_stderr
        with quiet_native_stderr():
            os.write(2, b"NATIVE-INSIDE\\n")
    """, verbose_env=True)
    assert "NATIVE-INSIDE" in err


def test_in_process_under_fd_capture(capfd):
    with quiet_native_stderr(True):
        os.write(2, b"hidden\n")
    os.write(2, b"shown-1\n")
    with pytest.raises(ValueError):
        with quiet_native_stderr(True):
            os.write(2, b"hidden too\n")
            raise ValueError("x")
    os.write(2, b"shown-2\n")
    with quiet_native_stderr(False):
        os.write(2, b"shown-3\n")
    with quiet_native_stderr(True), quiet_native_stderr(True):  # nested
        os.write(2, b"hidden nested\n")
    os.write(2, b"shown-4\n")
    err = capfd.readouterr().err
    assert "hidden" not in err
    assert [ln for ln in err.splitlines()] == ["shown-1", "shown-2", "shown-3", "shown-4"]


def test_the_verbose_switch(monkeypatch):
    monkeypatch.setenv(VERBOSE_ENV, "0")
    assert not verbose()
    set_verbose(True)
    assert verbose() and os.environ[VERBOSE_ENV] == "1"
    set_verbose(False)
    assert not verbose() and VERBOSE_ENV not in os.environ


def test_cli_verbose_flag_sets_it(monkeypatch):
    from typer.testing import CliRunner

    from cari4d.cli import app

    monkeypatch.setenv(VERBOSE_ENV, "0")
    res = CliRunner().invoke(app, ["config", "show", "--preset", "smoke"])
    assert res.exit_code == 0 and not verbose()
    res = CliRunner().invoke(app, ["-v", "config", "show", "--preset", "smoke"])
    assert res.exit_code == 0 and verbose()


_MEDIAPIPE = """
    import numpy as np
    from cari4d.core.types import Camera, Frame
    from cari4d.perception.mediapipe_pose import MediapipeHumanEstimator
    frames = [Frame(i, np.full((120, 160, 3), 90, np.uint8)) for i in range(2)]
    MediapipeHumanEstimator().estimate(frames, Camera.from_fov(160, 120))
    print("python-after")
"""


def test_mediapipe_s_native_logging_is_hidden_unless_verbose():
    pytest.importorskip("mediapipe")
    quiet = _stderr_of(_MEDIAPIPE)
    loud = _stderr_of(_MEDIAPIPE, verbose_env=True)
    for marker in ("XNNPACK", "inference_feedback_manager", "absl::InitializeLog", "W0000"):
        assert marker not in quiet
    assert quiet.strip() == ""
    assert loud.strip() != ""  # what the default hides is mediapipe's own


def test_warp_s_cuda_notice_is_hidden():
    pytest.importorskip("warp")
    err = _stderr_of("""
        from cari4d.body.anny_model import _warp_skinning
        _warp_skinning()
    """)
    assert "Warp CUDA warning" not in err and "NVIDIA CUDA driver" not in err
