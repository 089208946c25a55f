"""A core install (numpy, scipy, numba, h5py, matplotlib, tomlkit; no extras) runs the
analysis, the simulation and the headless demo; ``afm-lab gui`` without the gui extra says
in one line how to install it; importing the report/figure modules leaves an interactive
session's matplotlib backend alone.

The extras' packages are hidden from a subprocess by a meta-path hook (an import of one
raises ModuleNotFoundError, as in an environment without them). ``pip install .`` into a
fresh venv was checked by hand (see CHANGELOG.md).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Top-level modules of the gui, ni, visa and dask extras.
EXTRA_MODULES = ("PySide6", "shiboken6", "pyqtgraph", "nifgen", "niscope", "nidaqmx", "hightime",
                 "pyvisa", "pyvisa_py", "dask", "distributed")

PRELUDE = textwrap.dedent(f"""
    import sys

    BLOCKED = {EXTRA_MODULES!r}

    class HideExtras:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
            return None

    sys.meta_path.insert(0, HideExtras())
    for mod in [m for m in sys.modules if m.split(".")[0] in BLOCKED]:
        del sys.modules[mod]
""")


def _run(body: str, tmp_path: Path, timeout_s: float = 900) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               AFM_LAB_TESTS=str(ROOT / "tests"))
    env.pop("QT_QPA_PLATFORM", None)
    env.pop("DISPLAY", None)
    return subprocess.run([sys.executable, "-c", PRELUDE + textwrap.dedent(body)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=timeout_s)


def test_the_hook_really_hides_the_extras(tmp_path):
    proc = _run("""
        import importlib
        for name in BLOCKED:
            try:
                importlib.import_module(name)
            except ModuleNotFoundError:
                continue
            raise SystemExit(f"{name} imported")
        print("hidden")
    """, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "hidden"


@pytest.mark.slow
def test_demo_quick_and_analyze_run_without_the_extras(tmp_path):
    # The demo's quick settings, shrunk further as in tests/test_demo.py (same stages).
    proc = _run("""
        import json
        import os
        from dataclasses import replace
        from pathlib import Path

        from afm_lab.cli.main import main
        from afm_lab.experiments import demo as demo_mod

        quick = demo_mod.DemoSettings.for_mode

        def tiny(q, seed=0):
            return replace(quick(True, seed), freqresp_start_hz=291e3, freqresp_stop_hz=363e3,
                           freqresp_step_hz=3000.0, freqresp_acquire_cycles=60, series_repeats=2,
                           series_window_cycles=120, tune_coarse_points=9, tune_fine_points=9)

        demo_mod.DemoSettings.for_mode = staticmethod(tiny)
        assert main(["demo", "--out", "demo", "--quick", "--json"]) == 0
        summary = json.loads(Path("demo/summary.json").read_text())
        runs = sorted(str(p) for p in Path("demo").rglob("*.h5"))
        # A step record in a run file (as tests/test_analysis_cli.py writes one), analysed.
        sys.path.insert(0, os.environ["AFM_LAB_TESTS"])
        from test_analysis_records import FS, F, step_record
        from afm_lab.instruments.base import Record
        from afm_lab.runfile import RunWriter
        with RunWriter("step.h5", settings={"drive": {"freq_hz": F}}) as run:
            run.add_record("photodiode", Record(step_record(n_cycles=6000, step_cycle=2500, seed=3), FS),
                           meta={"z_step_nm": 2.0})
        analysed = main(["analyze", "record", "step.h5", "--json"]) == 0
        table = Path(demo_mod.__file__).parents[1] / "data" / "table_4_1.csv"
        assert main(["analyze", "groups", str(table), "--json"]) == 0
        assert main(["sweep", "--xs", "0.4", "--B", "0", "--beta", "0.95:1.05:0.05", "--json"]) == 0
        loaded = [m for m in sys.modules if m.split(".")[0] in BLOCKED]
        assert not loaded, loaded
        print("RESULT", json.dumps({"runs": runs, "analysed": analysed, "summary_keys": sorted(summary)}))
    """, tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "demo" / "report.html").is_file()
    result = json.loads(proc.stdout.splitlines()[-1].removeprefix("RESULT "))
    assert result["runs"], "the demo wrote no run file"
    assert result["analysed"], proc.stderr[-2000:]


def test_gui_without_the_gui_extra_says_how_to_install_it(tmp_path):
    proc = _run("""
        from afm_lab.cli.main import main
        raise SystemExit(main(["gui"]))
    """, tmp_path)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "pip install 'afm_lab[gui]'" in lines[0]


def test_instrument_list_and_ni_backend_without_the_extras(tmp_path):
    proc = _run("""
        import json
        from afm_lab.cli.main import main
        assert main(["instruments", "list", "--json"]) == 0
    """, tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_importing_report_and_figure_modules_keeps_the_session_backend(tmp_path):
    proc = _run("""
        import matplotlib
        matplotlib.use("svg")  # stands in for an interactive session's backend
        import afm_lab.experiments.report as report
        import afm_lab.experiments.demo  # noqa: F401  (run_demo)
        import afm_lab.sim.physics.figures as figures
        from afm_lab.sim.physics.figures import write_figures  # noqa: F401
        assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
        from pathlib import Path
        fig, ax = report._subplots(figsize=(3, 2))
        ax.plot([0, 1], [0, 1])
        report._save(fig, Path("a.png"))
        fig, ax = figures._subplots(figsize=(3, 2))
        ax.plot([0, 1], [1, 0])
        figures._finish(fig, ax, "b.png")
        assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
        assert "matplotlib.pyplot" not in sys.modules
        print(open("a.png", "rb").read(8) == b"\\x89PNG\\r\\n\\x1a\\n" == open("b.png", "rb").read(8))
    """, tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "True"
