"""Kill -9 of a procedure at seeded random moments: the run folder then holds either the
complete run file or a ``.part`` that ``afm-lab runs recover`` turns into a readable file
holding every measurement the log showed as written before the kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from afm_lab.cli.main import main
from afm_lab.runfile import open_run

REPO = Path(__file__).resolve().parents[1]
#: The tune the test kills: small, so that a run lasts about a second on the simulator.
TUNE_ARGV = ["tune", "--points", "10", "--log-level", "DEBUG"]
#: Kills drawn from this seed: each waits until a random number of points is written
#: (0 .. all 21), then a random fraction of a point's time, so the moments spread over the
#: run whatever the machine's speed (a point takes 45 ms idle, 200 ms on a busy machine).
SEED = 20261217
N_KILLS = 4
N_POINTS = 21
MAX_EXTRA_S = 0.15
START_TIMEOUT_S = 120.0
ROW_LINE = "wrote table_rows sweep"


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _start_and_kill(folder: Path, after_rows: int, delay_s: float) -> int:
    """Run the tune into ``folder``, kill -9 it ``delay_s`` after the log shows
    ``after_rows`` sweep points written (or the run ended); returns the number of sweep
    rows the log shows as written before the kill."""
    folder.mkdir()
    log = folder / "log.txt"
    proc = subprocess.Popen([sys.executable, "-m", "afm_lab", *TUNE_ARGV, "--run-file", str(folder / "tune.h5"),
                             "--log-file", str(log)], cwd=str(folder), env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + START_TIMEOUT_S
        while True:
            text = log.read_text() if log.exists() else ""
            if "tune: executing" in text and text.count(ROW_LINE) >= after_rows or proc.poll() is not None:
                break
            assert time.monotonic() < t_end, "the tune did not start"
            time.sleep(0.01)
        time.sleep(delay_s)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return log.read_text().count(ROW_LINE)


def test_tune_killed_at_random_moments_is_recovered_with_every_logged_point(tmp_path, capsys):
    rng = np.random.default_rng(SEED)
    moments = zip(rng.integers(0, N_POINTS + 1, N_KILLS), rng.uniform(0.0, MAX_EXTRA_S, N_KILLS))
    logged = {f"kill{i}": _start_and_kill(tmp_path / f"kill{i}", int(after_rows), float(delay))
              for i, (after_rows, delay) in enumerate(moments)}
    # One command recovers every folder (stale .part files are found recursively).
    capsys.readouterr()
    assert main(["runs", "recover", "--folder", str(tmp_path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["failed"] == []
    recovered = {Path(r["path"]).parent.name for r in report["recovered"]}
    for name, n_rows in logged.items():
        folder = tmp_path / name
        assert [p.name for p in folder.iterdir() if p.name.startswith(".")] == [], "a temporary was left"
        run_file = folder / "tune.h5"
        data = open_run(run_file)  # the complete file or the recovered one, under the run's name
        if name in recovered:
            assert data.interrupted and not data.complete
            assert data.results["recovered_from"]["path"].startswith(str(folder))
        else:
            assert data.complete and not data.interrupted
        rows = len(data.tables["sweep"]["freq_hz"]) if "sweep" in data.tables else 0
        assert rows >= n_rows, f"{name}: {n_rows} points logged as written, {rows} recovered"
        with h5py.File(run_file, "r") as f:  # plain HDF5 readers see the same
            assert bool(f.attrs["interrupted"]) == (name in recovered)
    assert recovered, "no kill landed inside a run (the delays are too long for this machine)"


def test_each_tune_point_is_in_the_journal_when_the_next_starts(tmp_path):
    """In process: at every progress report, every point measured so far is already in
    the run file's journal (and HDF5), not only at the end."""
    from afm_lab.experiments.demo import demo_rig
    from afm_lab.experiments.tune import Tune, TuneParams
    from afm_lab.runfile import read_journal

    rig = demo_rig(0)
    proc = Tune(TuneParams(coarse_points=6, fine_points=6))
    seen: list[tuple[int, int]] = []
    run_path = tmp_path / "tune.h5"

    def progress(fraction: float, status: str) -> None:
        journals = list(tmp_path.glob(".tune.h5.*.journal.part"))
        if not journals or not status.startswith("tune "):
            return
        items, _ = read_journal(journals[0])
        rows = sum(len(i.arrays["freq_hz"]) for i in items if i.kind == "table_rows" and i.arrays)
        seen.append((len(proc.partial_result().freqs_hz), rows))

    try:
        res = proc.run(rig, progress=progress, run_path=run_path)
    finally:
        rig.close()
    assert res.completed, res.message
    assert len(seen) >= 12 and all(measured == rows for measured, rows in seen)
    assert len(open_run(run_path).tables["sweep"]["freq_hz"]) == 12
    assert [p.name for p in tmp_path.iterdir()] == ["tune.h5"]  # the journal went with finalize


class _Points:
    """A procedure writing rows and records as it goes, failing or cancelled at a point."""

    @staticmethod
    def make(fail_at: int | None = None, cancel_at: int | None = None, break_results: bool = False):
        from afm_lab.experiments.base import Procedure, ProcedureResult
        from afm_lab.instruments.base import Record

        class Points(Procedure):
            name = "points"
            resources = ()

            def execute(self, ctx):
                rows = ctx.rows("points", {"x_nm": "nm"})
                for i in range(5):
                    if i == fail_at:
                        raise RuntimeError("jammed")
                    if i == cancel_at:
                        ctx.cancel.set()
                    ctx.report(i / 5, f"point {i}")
                    ctx.add_record(f"r{i}", Record(np.full(10, float(i)), 1e6))
                    rows.add({"x_nm": float(i)})
                return ProcedureResult()

            def write_results(self, writer, result):
                if break_results:
                    raise OSError(28, "No space left on device")
                writer.add_result("points", {"n": 5})

        return Points({})


def test_failed_and_cancelled_procedures_keep_what_they_measured(tmp_path):
    import pytest

    from afm_lab.instruments.rig import build_sim_rig

    rig = build_sim_rig()
    try:
        res = _Points.make(cancel_at=3).run(rig, run_path=tmp_path / "c.h5")
        assert res.status == "cancelled"
        data = open_run(tmp_path / "c.h5")
        assert list(data.records) == ["r0", "r1", "r2"] and data.tables["points"]["x_nm"].tolist() == [0, 1, 2]
        assert data.results["procedure"]["status"] == "cancelled"
        with pytest.raises(RuntimeError, match="jammed"):
            _Points.make(fail_at=2).run(rig, run_path=tmp_path / "f.h5")
        assert list(open_run(tmp_path / "f.h5").records) == ["r0", "r1"]
        # The run completes but its final write fails: the .part and journal stay, recoverable.
        with pytest.raises(OSError):
            _Points.make(break_results=True).run(rig, run_path=tmp_path / "b.h5")
        assert not (tmp_path / "b.h5").exists()
        part = next(tmp_path.glob(".b.h5.*[0-9a-f].part"))
        from afm_lab.runfile import recover_run

        data = open_run(recover_run(part, tmp_path / "b.h5"))
        assert len(data.records) == 5 and data.tables["points"]["x_nm"].tolist() == [0, 1, 2, 3, 4]
        assert data.interrupted
    finally:
        rig.close()
