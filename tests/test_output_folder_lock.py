"""One writer per output folder: ``demo --out`` and ``figures --out`` claim their folder
(``afm_lab.files.FolderLock``); a second writer exits 3 with one line naming the holder
and leaves the first one's files alone; a killed writer never blocks the folder.

The first writer is a small helper process holding the lock (a real ``demo --quick``
takes minutes on a shared machine); the second is the CLI, in process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from afm_lab.cli.main import main
from afm_lab.experiments import demo as demo_mod

ROOT = Path(__file__).resolve().parents[1]

HOLDER = textwrap.dedent("""
    import sys
    from pathlib import Path
    from afm_lab.files import FolderLock

    out = Path(sys.argv[1])
    with FolderLock(out, owner=sys.argv[2]):
        (out / "first.txt").write_text("the first writer's file")
        print("held", flush=True)
        sys.stdin.read()  # hold until the test closes stdin (or kills us)
""")


def _start_holder(folder: Path, owner: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder), owner], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline() if proc.stdout else ""
    if line.strip() != "held":
        proc.kill()
        raise AssertionError(f"the holder did not start: {proc.communicate()[1][-2000:]}")
    return proc


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.communicate(timeout=30)  # closes stdin: the holder releases and exits
    assert proc.returncode == 0


@pytest.fixture
def cheap_demo(monkeypatch):
    """The demo's stages replaced by one file (the folder handling is the subject)."""
    def run(out, *args):
        (out / "report.html").write_text("this demo")
        return demo_mod.DemoResult(out_dir=str(out))

    monkeypatch.setattr(demo_mod, "_run_demo", run)


def _busy_line(capsys, pid: int) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"pid {pid}" in err[0] and "holds the output folder" in err[0], err[0]
    return err[0]


def test_a_second_demo_into_a_held_folder_exits_3_naming_the_holder(tmp_path, capsys, cheap_demo):
    out = tmp_path / "same"
    holder = _start_holder(out, "afm-lab demo")
    try:
        assert main(["demo", "--quick", "--out", str(out), "--overwrite"]) == 3
        assert "afm-lab demo" in _busy_line(capsys, holder.pid)
        # the first writer's folder is intact: nothing renamed, removed or added
        assert sorted(p.name for p in tmp_path.iterdir()) == ["same"]
        assert sorted(p.name for p in out.iterdir()) == [".afm_lab.lock", "first.txt"]
        assert (out / "first.txt").read_text() == "the first writer's file"
    finally:
        _stop(holder)


def test_figures_into_a_held_folder_exits_3(tmp_path, capsys, monkeypatch):
    from afm_lab.sim.physics import figures

    monkeypatch.setitem(figures.FIGURE_FUNCS, "4.3", lambda *a: pytest.fail("computed while the folder is held"))
    holder = _start_holder(tmp_path, "afm-lab figures")
    try:
        assert main(["figures", "--only", "4.3", "--out", str(tmp_path)]) == 3
        _busy_line(capsys, holder.pid)
        assert sorted(p.name for p in tmp_path.iterdir()) == [".afm_lab.lock", "first.txt"]
    finally:
        _stop(holder)


def test_after_the_writer_is_killed_a_new_writer_proceeds(tmp_path, capsys, cheap_demo):
    out = tmp_path / "d"
    holder = _start_holder(out, "afm-lab demo")
    os.kill(holder.pid, signal.SIGKILL)
    holder.communicate(timeout=30)
    (out / "first.txt").unlink()  # the killed run's file: the folder is otherwise empty
    assert main(["demo", "--quick", "--out", str(out), "--json"]) == 0
    assert (out / "report.html").read_text() == "this demo"
    from afm_lab.files import folder_holder

    assert folder_holder(out) is None  # released when the command ended


def test_after_a_killed_writer_its_files_still_need_overwrite(tmp_path, capsys, cheap_demo):
    out = tmp_path / "d"
    holder = _start_holder(out, "afm-lab demo")
    os.kill(holder.pid, signal.SIGKILL)
    holder.communicate(timeout=30)
    assert main(["demo", "--quick", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "first.txt" in err[0] and "--overwrite" in err[0], err
    assert main(["demo", "--quick", "--out", str(out), "--overwrite"]) == 0
    assert (out / "first.txt").exists()  # --overwrite replaces files, it never empties the folder


RACER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from afm_lab.errors import InstrumentBusy
    from afm_lab.files import FolderLock

    go = Path(sys.argv[2])
    while not go.exists():
        time.sleep(0.005)
    try:
        with FolderLock(sys.argv[1], owner=sys.argv[3]):
            print("got", flush=True)
            sys.stdin.read()
    except InstrumentBusy as exc:
        print("busy", exc, flush=True)
""")


def test_two_racing_writers_exactly_one_proceeds(tmp_path):
    out, go = tmp_path / "same", tmp_path / "go"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    racers = [subprocess.Popen([sys.executable, "-c", RACER, str(out), str(go), f"writer {k}"],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
              for k in range(2)]
    try:
        go.write_text("")
        lines = [r.stdout.readline().strip() if r.stdout else "" for r in racers]
    finally:
        outs = [r.communicate(timeout=30)[0] for r in racers]
    assert sorted(line.split()[0] for line in lines) == ["busy", "got"], (lines, outs)
    busy = next(line for line in lines if line.startswith("busy"))
    winner = racers[[line.startswith("got") for line in lines].index(True)]
    assert f"pid {winner.pid}" in busy


def test_a_held_folder_named_through_dot_dots_gets_nothing_created_inside(tmp_path, capsys, cheap_demo):
    out = tmp_path / "dm"
    holder = _start_holder(out, "afm-lab demo")
    try:
        assert main(["demo", "--quick", "--out", str(out / "x" / ".." / ".." / "dm")]) == 3
        _busy_line(capsys, holder.pid)
        assert sorted(p.name for p in out.iterdir()) == [".afm_lab.lock", "first.txt"]
    finally:
        _stop(holder)
