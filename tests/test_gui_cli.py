"""``afm-lab gui``: screenshot mode renders the live virtual AFM offscreen and exits; a
missing NI runtime gives a clear message (no traceback) and the window still opens."""

from __future__ import annotations

import os
import subprocess
import sys

from PySide6.QtGui import QImage

from afm_lab.cli.main import main


def _gui(tmp_path, *args, timeout=90):
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    cmd = [sys.executable, "-m", "afm_lab", "gui", "--runs", str(tmp_path / "runs"), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=tmp_path)


def test_screenshot_mode_saves_the_live_window(tmp_path):
    out = tmp_path / "shot.png"
    proc = _gui(tmp_path, "--backend", "sim", "--screenshot", str(out), "--exit-after-s", "4", "--size", "1280x720")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    img = QImage(str(out))
    assert (img.width(), img.height()) == (1280, 720)
    assert f"screenshot saved: {out}" in proc.stdout
    # the demo record acquired in those seconds was kept (nothing acquired is lost; 4 s, not
    # 2: on a loaded 2-core machine the first record can take longer than 2 s)
    assert list((tmp_path / "runs").glob("acquisition-*.h5"))


def test_missing_ni_runtime_is_a_message_not_a_traceback(tmp_path):
    out = tmp_path / "ni.png"
    proc = _gui(tmp_path, "--backend", "ni", "--screenshot", str(out), "--exit-after-s", "0.5")
    assert proc.returncode == 0
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert "--backend sim" in proc.stderr  # the way to start in simulation
    assert QImage(str(out)).width() > 0


def test_bad_size_is_refused_with_exit_2(capsys):
    assert main(["gui", "--size", "big"]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err


def test_no_display_is_a_clear_message(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("QT_QPA_PLATFORM", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert main(["gui", "--runs", str(tmp_path)]) == 1
    assert "--screenshot" in capsys.readouterr().err
