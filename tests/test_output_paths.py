"""Every output path: checked before the work starts, an existing file refused unless
``--overwrite``, one line naming the option, nothing written (``afm_lab.files``)."""

from __future__ import annotations

import ast
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from afm_lab.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "afm_lab"


# ---------------------------------------------------------------- no direct writes
#: Calls that write the file named by their first argument (a handle passed in by
#: ``afm_lab.files.write_atomic`` is fine: see ``_into_handle``).
WRITERS_TO_FIRST_ARG = {"savefig", "save", "savetxt", "savez", "savez_compressed", "tofile", "to_csv", "export",
                        "imwrite", "imsave"}
#: Calls that always write or move files (only afm_lab/files.py may use them).
ALWAYS = {("os", "replace"), ("os", "rename"), ("os", "link"), ("shutil", None)}
#: (module file, call) pairs allowed outside afm_lab/files.py.
ALLOWED = {("afm_lab/runfile.py", "h5py.File")}  # HDF5 run files: temp name + claim_final_name


def _call_name(func: ast.expr) -> tuple[str | None, str]:
    if isinstance(func, ast.Attribute):
        base = func.value
        return (base.id if isinstance(base, ast.Name) else None), func.attr
    if isinstance(func, ast.Name):
        return None, func.id
    return None, ""


def _params(scope: ast.AST) -> frozenset[str]:
    args = getattr(scope, "args", None)
    if not isinstance(args, ast.arguments):
        return frozenset()
    return frozenset(a.arg for a in args.posonlyargs + args.args + args.kwonlyargs)


def _mode(call: ast.Call, index: int) -> str:
    node = call.args[index] if len(call.args) > index else next(
        (k.value for k in call.keywords if k.arg == "mode"), None)
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else ""


def direct_writes(source: str, rel: str) -> list[str]:
    """``file:line call`` of every write in ``source`` (the module ``rel``) that does not go
    through afm_lab.files."""
    tree = ast.parse(source)
    found: list[str] = []

    def visit(node: ast.AST, params: frozenset[str]) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            params = params | _params(node)  # names of enclosing functions' parameters
        if isinstance(node, ast.Call):
            base, name = _call_name(node.func)
            first = node.args[0] if node.args else None
            into_handle = isinstance(first, ast.Name) and first.id in params
            bad = False
            if name in WRITERS_TO_FIRST_ARG and first is not None and not into_handle:
                # .save(buf, ...) into a local QBuffer is fine; a str/path target is not
                bad = name != "save" or isinstance(first, (ast.Constant, ast.JoinedStr, ast.Call, ast.BinOp))
                if name in ("save", "savetxt", "savez", "savez_compressed") and base == "np":
                    bad = True
            elif name in ("write_text", "write_bytes") and base is None and isinstance(node.func, ast.Attribute):
                bad = True  # Path.write_text: afm_lab.files.write_text is called as a name
            elif name == "open" and (base is None and isinstance(node.func, ast.Name)):
                bad = any(c in _mode(node, 1) for c in "wax+")
            elif name == "open" and isinstance(node.func, ast.Attribute) and base != "os":
                bad = any(c in _mode(node, 0) for c in "wax+")  # Path.open("w")
            elif (base, name) in ALWAYS or (base == "shutil" and ("shutil", None) in ALWAYS):
                bad = True
            elif base == "h5py" and name == "File":
                bad = _mode(node, 1) not in ("", "r") and (rel, "h5py.File") not in ALLOWED
            elif name == "rename" and isinstance(node.func, ast.Attribute):
                bad = True  # Path.rename moves files away
            if bad:
                found.append(f"{rel}:{node.lineno} {ast.unparse(node.func)}(...)")
        for child in ast.iter_child_nodes(node):
            visit(child, params)

    visit(tree, frozenset())
    return found


def test_no_direct_file_writes_outside_afm_lab_files():
    hits = [h for p in sorted(PACKAGE.rglob("*.py")) if p != PACKAGE / "files.py"
            for h in direct_writes(p.read_text(encoding="utf-8"), p.relative_to(ROOT).as_posix())]
    assert hits == [], "write through afm_lab.files (write_atomic, write_text, save_figure, ...):\n" + "\n".join(hits)


def test_the_scanner_sees_direct_writes():
    code = ("import os, shutil\nimport numpy as np\nfrom pathlib import Path\n"
            "def f(fig, img, data, fh):\n"
            "    fig.savefig('a.png')\n    np.save('a.npy', data)\n    np.savetxt(fh, data)\n"
            "    open('a.txt', 'w')\n    Path('b').write_text('x')\n    os.replace('a', 'b')\n"
            "    shutil.copy('a', 'b')\n    img.save(str('c.png'), 'PNG')\n    open('r.txt')\n")
    hits = direct_writes(code, "afm_lab/probe.py")
    lines = sorted(int(h.split(":")[1].split()[0]) for h in hits)
    assert lines == [5, 6, 8, 9, 10, 11, 12], hits  # the handle (7) and the read (13) are fine


# ---------------------------------------------------------------- every writing option
def _drive_design(out: str, *extra: str) -> list[str]:
    return ["drive", "design", "--freq-hz", "300e3", "--drive-v", "0.1", "--samples", "64", "--fs", "1e6",
            "--out", out, *extra]


def _step(out: str, *extra: str) -> list[str]:
    return ["step", "--xs", "0.5", "--beta", "1.0", "--quiet", "--trace-csv", out, *extra]


@pytest.fixture(scope="module")
def run_file(tmp_path_factory) -> Path:
    from afm_lab.runfile import RunWriter

    path = tmp_path_factory.mktemp("run") / "r.h5"
    with RunWriter(path) as run:
        run.add_table("groups", {"label": np.array(["a", "b"]), "change": np.array([1.0, 2.0])})
    return path


def _export(out: str, *extra: str, run: Path) -> list[str]:
    return ["runs", "export", str(run), out, "--format", "csv", *extra]


def _demo(out: str, *extra: str) -> list[str]:
    return ["demo", "--quick", "--out", out, *extra]


def _tune(out: str, *extra: str) -> list[str]:
    return ["tune", "--ideal", "--run-file", out, *extra]


def _gui(out: str, *extra: str) -> list[str]:
    return ["gui", "--screenshot", out, "--exit-after-s", "0", *extra]


#: (command builder, field named in the error, does --overwrite exist, suffix of the file)
FILE_OPTIONS = {
    "drive design --out": (_drive_design, "out", True, ".npy"),
    "step --trace-csv": (_step, "trace-csv", True, ".csv"),
    "runs export": (_export, "out", True, ".csv"),
    "tune --run-file": (_tune, "run-file", False, ".h5"),
    "gui --screenshot": (_gui, "screenshot", True, ".png"),
}


def _argv(key: str, out: str, *extra: str, run: Path) -> list[str]:
    build = FILE_OPTIONS[key][0]
    return build(out, *extra, run=run) if build is _export else build(out, *extra)


def _one_error_line(capsys, field: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("afm-lab: error:") and f"{field}=" in err[0], err[0]
    return err[0]


@pytest.mark.parametrize("key", list(FILE_OPTIONS))
def test_an_existing_file_is_refused_and_left_alone(key, tmp_path, capsys, run_file):
    target = tmp_path / f"taken{FILE_OPTIONS[key][3]}"
    target.write_bytes(b"earlier")
    assert main(_argv(key, str(target), run=run_file)) == 2
    line = _one_error_line(capsys, FILE_OPTIONS[key][1])
    assert "does not exist yet" in line
    assert target.read_bytes() == b"earlier"
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]


class _FakeStep:
    """What ``step`` prints and writes, without the integration (the writing is the subject)."""

    hit_max_periods = False
    prep_drop_beta = None
    tau = np.linspace(0.0, 1.0, 5)
    x = np.zeros(5)
    sensitivity = amplitude_before = amplitude_after = settling_tau = 1.0
    settling_periods = 1

    def to_json(self) -> dict:
        return {"sensitivity": 1.0}


@pytest.fixture
def cheap_step(monkeypatch):
    from afm_lab.sim.physics import studies

    monkeypatch.setattr(studies, "step_response", lambda *a, **k: _FakeStep())


@pytest.mark.parametrize("key", [k for k, v in FILE_OPTIONS.items() if v[2] and k != "gui --screenshot"])
def test_overwrite_replaces_the_file(key, tmp_path, capsys, run_file, cheap_step):
    target = tmp_path / f"taken{FILE_OPTIONS[key][3]}"
    target.write_bytes(b"earlier")
    assert main(_argv(key, str(target), "--overwrite", run=run_file)) == 0
    assert target.read_bytes() != b"earlier" and target.stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]  # no temporary file left


def _bad_paths(tmp_path: Path, suffix: str) -> dict[str, str]:
    folder = tmp_path / f"folder{suffix}"
    folder.mkdir()
    a_file = tmp_path / "plain"
    a_file.write_text("x")
    return {"a folder": str(folder), "under a file": str(a_file / f"x{suffix}"), "in /proc": f"/proc/x{suffix}"}


@pytest.mark.parametrize("case", ["a folder", "under a file", "in /proc"])
@pytest.mark.parametrize("key", list(FILE_OPTIONS))
def test_an_unusable_path_is_one_line_and_nothing_is_written(key, case, tmp_path, capsys, run_file):
    paths = _bad_paths(tmp_path, FILE_OPTIONS[key][3])
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(_argv(key, paths[case], "--overwrite", run=run_file) if FILE_OPTIONS[key][2]
                else _argv(key, paths[case], run=run_file)) == 2
    _one_error_line(capsys, FILE_OPTIONS[key][1])
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    assert not Path(f"/proc/x{FILE_OPTIONS[key][3]}").exists()


@pytest.mark.skipif(sys.platform.startswith("win"), reason="POSIX permission bits")
def test_a_read_only_folder_is_refused_before_the_work(tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if os.geteuid() == 0:  # root writes anywhere: show the check what any other user sees
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, *a, **k: False if (
            Path(p) == ro and mode & os.W_OK) else real_access(p, mode, *a, **k))
    try:
        assert main(_step(str(ro / "t.csv"))) == 2
        _one_error_line(capsys, "trace-csv")
    finally:
        ro.chmod(0o755)


def test_the_path_is_checked_before_the_work(tmp_path, capsys, monkeypatch):
    from afm_lab.sim.physics import studies

    def no_work(*a, **k):
        raise AssertionError("the integration ran before the output path was checked")

    monkeypatch.setattr(studies, "step_response", no_work)
    (tmp_path / "t.csv").write_text("old")
    assert main(_step(str(tmp_path / "t.csv"))) == 2
    _one_error_line(capsys, "trace-csv")


# ---------------------------------------------------------------- output folders
def _fake_figure(model, out_dir, grid_kw):
    from afm_lab.sim.physics import figures

    fig, ax = figures._subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1])
    figures._finish(fig, ax, os.path.join(out_dir, "fig_4_3.png"))
    figures._write_csv(os.path.join(out_dir, "fig_4_3.csv"), ["a", "b"], [[1.0, 2.0]])
    return {}


@pytest.fixture
def cheap_figures(monkeypatch):
    from afm_lab.sim.physics import figures

    monkeypatch.setitem(figures.FIGURE_FUNCS, "4.3", _fake_figure)
    return figures


def test_figures_refuse_existing_files_before_computing(tmp_path, capsys, monkeypatch, cheap_figures):
    monkeypatch.setitem(cheap_figures.FIGURE_FUNCS, "4.3", lambda *a: pytest.fail("computed"))
    (tmp_path / "fig_4_3.csv").write_text("earlier")
    assert main(["figures", "--only", "4.3", "--out", str(tmp_path)]) == 2
    assert "fig_4_3.csv" in _one_error_line(capsys, "out")
    assert (tmp_path / "fig_4_3.csv").read_text() == "earlier"
    assert not (tmp_path / "fig_4_3.png").exists()


def test_figures_overwrite_replaces_each_file(tmp_path, capsys, cheap_figures):
    (tmp_path / "fig_4_3.csv").write_text("earlier")
    assert main(["figures", "--only", "4.3", "--out", str(tmp_path), "--overwrite", "--workers", "1"]) == 0
    assert (tmp_path / "fig_4_3.csv").read_text().startswith("a,b")
    assert (tmp_path / "fig_4_3.png").read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]


@pytest.mark.parametrize("command", ["demo", "figures"])
def test_an_unusable_output_folder_is_one_line(command, tmp_path, capsys):
    a_file = tmp_path / "plain"
    a_file.write_text("x")
    for bad in (str(a_file), str(a_file / "sub"), "/proc/afm_lab_out"):
        argv = _demo(bad) if command == "demo" else ["figures", "--only", "4.3", "--out", bad]
        assert main(argv) == 2, bad
        _one_error_line(capsys, "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain"]


def test_demo_refuses_a_folder_with_an_earlier_run_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "report.html").write_text("earlier")
    assert main(_demo(str(out))) == 2
    assert "--overwrite" in _one_error_line(capsys, "out")
    assert (out / "report.html").read_text() == "earlier"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo"]  # nothing renamed away


def test_gui_runs_folder_is_checked_before_the_window(tmp_path, capsys):
    a_file = tmp_path / "plain"
    a_file.write_text("x")
    assert main(["gui", "--runs", str(a_file), "--screenshot", str(tmp_path / "s.png"), "--exit-after-s", "0"]) == 2
    _one_error_line(capsys, "runs")
    assert not (tmp_path / "s.png").exists()


def test_gui_panel_screenshot_pattern_refuses_an_existing_panel_file(tmp_path, capsys):
    (tmp_path / "shot_drive.png").write_bytes(b"earlier")
    assert main(["gui", "--screenshot", str(tmp_path / "shot_{panel}.png"), "--exit-after-s", "0"]) == 2
    assert "shot_drive.png" in _one_error_line(capsys, "screenshot")
    assert (tmp_path / "shot_drive.png").read_bytes() == b"earlier"


# ---------------------------------------------------------------- library writers
def test_settings_save_replaces_atomically(tmp_path):
    from afm_lab.config.settings import RigSettings, load_rig_settings, save_rig_settings

    path = tmp_path / "lab.toml"
    path.write_text("# kept comment\n[other]\nx = 1\n")
    save_rig_settings(RigSettings(), path)
    text = path.read_text()
    assert "# kept comment" in text and "[rig]" in text
    assert load_rig_settings(path) == RigSettings()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lab.toml"]


def test_report_files_are_written_atomically_and_refuse_existing(tmp_path):
    from afm_lab.experiments import report
    from afm_lab.files import OutputError

    fig, ax = report._subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1])
    report._save(fig, tmp_path / "a.png")
    with pytest.raises(OutputError, match="out="):
        report._save(fig, tmp_path / "a.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]


# ---------------------------------------------------------------- hostile paths
def test_runs_export_refuses_to_write_over_the_run_it_reads(tmp_path, capsys, run_file):
    import shutil

    own = tmp_path / "self.h5"
    shutil.copyfile(run_file, own)
    os.link(own, tmp_path / "alias.h5")
    before = own.read_bytes()
    for out in (str(own), str(tmp_path / "sub" / ".." / "self.h5"), str(tmp_path / "alias.h5")):
        assert main(["runs", "export", str(own), out, "--format", "csv", "--overwrite"]) == 2, out
        _one_error_line(capsys, "out")
    assert own.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["alias.h5", "self.h5"]


def test_runs_export_never_overwrites_a_run_file(tmp_path, capsys, run_file):
    import shutil

    other = tmp_path / "other.dat"  # a run file under any name: its content says so
    shutil.copyfile(run_file, other)
    before = other.read_bytes()
    assert main(["runs", "export", str(run_file), str(other), "--format", "csv", "--overwrite"]) == 2
    assert "run files are never overwritten" in _one_error_line(capsys, "out")
    assert other.read_bytes() == before


def _no_gui(monkeypatch):
    """``afm_lab.ui.app`` replaced: the checks must end the command before Qt starts."""
    import types

    fake = types.ModuleType("afm_lab.ui.app")
    fake.run_gui = lambda **kw: pytest.fail("the GUI started")  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "afm_lab.ui.app", fake)


def _settings_gui(settings: str, tmp_path: Path) -> list[str]:
    return ["gui", "--settings", settings, "--screenshot", str(tmp_path / "s.png"), "--exit-after-s", "0"]


@pytest.mark.parametrize("content", ["random bytes", "not ini lines", "nul byte"])
def test_gui_refuses_a_corrupt_settings_file_and_leaves_it_alone(content, tmp_path, capsys, monkeypatch):
    _no_gui(monkeypatch)
    rng = np.random.default_rng(14)
    data = {"random bytes": rng.integers(0, 256, 500, dtype=np.uint8).tobytes(),
            "not ini lines": b"[drive]\nfreq=1\nthis is a shopping list\n",
            "nul byte": b"[drive]\nfreq=1\x00\n"}[content]
    path = tmp_path / "bad" / "s.ini"
    path.parent.mkdir()
    path.write_bytes(data)
    assert main(_settings_gui(str(path), tmp_path)) == 2
    _one_error_line(capsys, "settings")
    assert path.read_bytes() == data
    assert sorted(p.name for p in path.parent.iterdir()) == ["s.ini"]


@pytest.mark.parametrize("case", ["a folder", "under a file", "read-only folder", "empty"])
def test_gui_refuses_an_unusable_settings_path(case, tmp_path, capsys, monkeypatch):
    _no_gui(monkeypatch)
    ro = tmp_path / "ro"
    ro.mkdir()
    (tmp_path / "plain").write_text("x")
    path = {"a folder": str(tmp_path), "under a file": str(tmp_path / "plain" / "s.ini"),
            "read-only folder": str(ro / "s.ini"), "empty": ""}[case]
    ro.chmod(0o555)
    if os.geteuid() == 0:  # root writes anywhere: show the check what any other user sees
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, *a, **k: False if (
            Path(p) == ro and mode & os.W_OK) else real_access(p, mode, *a, **k))
    try:
        assert main(_settings_gui(path, tmp_path)) == 2
        _one_error_line(capsys, "settings")
    finally:
        ro.chmod(0o755)


def test_a_settings_file_qt_wrote_is_accepted(tmp_path):
    pytest.importorskip("PySide6")
    from PySide6.QtCore import QByteArray, QSettings

    from afm_lab.cli.gui_cmds import check_settings

    path = tmp_path / "s.ini"
    qs = QSettings(str(path), QSettings.IniFormat)
    qs.setValue("top", "x")
    qs.beginGroup("drive panel")
    qs.setValue("freq", "300 kHz é=;#[x]")
    qs.setValue("splitter", QByteArray(bytes(range(256))))
    qs.setValue("on", True)
    qs.setValue("nested/key", "a\nb")
    qs.endGroup()
    qs.sync()
    del qs
    check_settings(str(path))
    path.write_text("; a comment\n# another\n\n[General]\r\nkey = value\n", encoding="utf-8")
    check_settings(str(path))


@pytest.mark.parametrize("name", ["x.jpg", "x.png.txt", "x", "a{bogus}.png", "a{panel}{x}.png", "a}.png"])
def test_gui_screenshot_name_must_be_png_with_only_the_panel_placeholder(name, tmp_path, capsys, monkeypatch):
    _no_gui(monkeypatch)
    assert main(["gui", "--screenshot", str(tmp_path / name), "--exit-after-s", "0"]) == 2
    _one_error_line(capsys, "screenshot")
    assert list(tmp_path.iterdir()) == []


def test_run_file_refusals_do_not_suggest_an_option_that_does_not_exist(tmp_path, capsys, run_file):
    taken = tmp_path / "t1.h5"
    taken.write_bytes(b"earlier")
    assert main(_tune(str(taken))) == 2
    line = _one_error_line(capsys, "run-file")
    assert "run files are never overwritten; choose a new name" in line and "--overwrite" not in line
    part = tmp_path / ".r.h5.0123abcd.part"
    part.write_bytes(b"")
    for out in (taken, run_file):  # any existing file, and a run file
        assert main(["runs", "recover", str(part), str(out)]) == 2
        line = _one_error_line(capsys, "out")
        assert "run files are never overwritten" in line and "--overwrite" not in line
    assert taken.read_bytes() == b"earlier"


@pytest.mark.parametrize("key", ["step --trace-csv", "tune --run-file", "drive design --out", "runs export"])
@pytest.mark.parametrize("case", ["name", "name with its temporary name", "path"])
def test_too_long_names_are_one_line_naming_the_option(key, case, tmp_path, capsys, run_file):
    suffix = FILE_OPTIONS[key][3]
    path = {"name": str(tmp_path / ("a" * 300 + suffix)),
            "name with its temporary name": str(tmp_path / ("a" * (250 - len(suffix)) + suffix)),
            "path": str(tmp_path / "/".join(["b" * 200] * 25) / f"x{suffix}")}[case]
    assert main(_argv(key, path, run=run_file)) == 2
    _one_error_line(capsys, FILE_OPTIONS[key][1])
    assert list(tmp_path.iterdir()) == []


def test_too_long_folder_names_are_one_line(tmp_path, capsys):
    for out in (str(tmp_path / ("d" * 300)), str(tmp_path / "/".join(["d" * 200] * 25))):
        assert main(["figures", "--only", "4.3", "--out", out]) == 2
        _one_error_line(capsys, "out")
    assert list(tmp_path.iterdir()) == []


def test_empty_paths_are_refused_naming_the_option(tmp_path, capsys, run_file, monkeypatch):
    _no_gui(monkeypatch)
    monkeypatch.chdir(tmp_path)
    part = tmp_path / ".r.h5.0123abcd.part"
    part.write_bytes(b"")
    image = tmp_path / "img.npy"
    np.save(image, np.zeros((4, 4)))
    cases = {
        "trace-csv": _step(""), "run-file": _tune(""), "out": _drive_design(""),
        "--retrace": ["analyze", "image", str(image), "--retrace", ""],
        "settings": ["gui", "--settings", "", "--screenshot", "s.png", "--exit-after-s", "0"],
        "screenshot": ["gui", "--screenshot", "", "--exit-after-s", "0"],
        "log-file": ["--log-file", "", "analyze", "image", str(image)],
    }
    for field, argv in cases.items():
        assert main(argv) == 2, field
        _one_error_line(capsys, field)
    assert main(["runs", "recover", str(part), ""]) == 2
    _one_error_line(capsys, "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == [part.name, image.name]


def test_demo_leftovers_of_an_interrupted_run_are_not_an_earlier_run(tmp_path, capsys, monkeypatch):
    from afm_lab.experiments import demo as demo_mod
    from afm_lab.files import LOCK_NAME

    def cheap(out, *args):
        (out / "report.html").write_text("this demo")
        return demo_mod.DemoResult(out_dir=str(out))

    monkeypatch.setattr(demo_mod, "_run_demo", cheap)
    out = tmp_path / "dm"
    (out / "runs" / ".01_tune.h5.0123abcd.journal.part").mkdir(parents=True)
    (out / "runs" / ".01_tune.h5.0123abcd.part").write_bytes(b"half")
    (out / ".report.html.89abcdef.part").write_text("half")
    (out / LOCK_NAME).write_text("{}")
    assert main(_demo(str(out))) == 0
    assert (out / "report.html").read_text() == "this demo"
    assert (out / "runs" / ".01_tune.h5.0123abcd.part").read_bytes() == b"half"  # kept for runs recover
    (out / "report.html").unlink()
    (out / "runs" / "01_tune.h5").write_bytes(b"a finished run")
    assert main(_demo(str(out))) == 2
    assert "runs" in _one_error_line(capsys, "out")
