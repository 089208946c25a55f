"""Settings presets, operated through the window: File > Save preset / Load preset /
Recent presets (the file dialogs patched to return a path), a preset round trip of every
panel's entries, the recent list (newest first, clicked to load, missing files pruned), a
corrupt file (one error, nothing changed), bad values (reported by panel and field, the
rest loaded) and ``afm-lab gui --preset``."""

from __future__ import annotations

import tomllib

import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication, QFileDialog, QMenu

from afm_lab import __version__
from afm_lab.clock import VirtualClock
from afm_lab.cli.main import main
from afm_lab.ui import presets
from afm_lab.ui.main_window import PANELS, MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session


@pytest.fixture
def window(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())  # a fast withdraw at close
    assert session.connected, session.message
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=PANELS)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    yield w
    w.close()


def _menu(qtbot, window, title: str) -> QMenu:
    """Open a menu of the menu bar with a mouse click; returns it (shown)."""
    bar = window.menuBar()
    action = next(a for a in bar.actions() if a.text().replace("&", "") == title)
    qtbot.mouseClick(bar, Qt.LeftButton, pos=bar.actionGeometry(action).center())
    menu = action.menu()
    qtbot.waitUntil(menu.isVisible, timeout=5000)
    return menu


def _click_item(qtbot, menu: QMenu, text: str) -> None:
    """Click the item ``text`` (without its ``&``) of an open menu."""
    action = next(a for a in menu.actions() if a.text().replace("&", "") == text)
    assert action.isEnabled(), text
    qtbot.mouseClick(menu, Qt.LeftButton, pos=menu.actionGeometry(action).center())


def _choose(qtbot, window, *path: str) -> None:
    """Pick File > ... (> ...) with the mouse, as an operator would."""
    menu = _menu(qtbot, window, path[0])
    for text in path[1:-1]:
        _click_item(qtbot, menu, text)
        sub = next(a for a in menu.actions() if a.text().replace("&", "") == text).menu()
        qtbot.waitUntil(sub.isVisible, timeout=5000)
        menu = sub
    _click_item(qtbot, menu, path[-1])
    QApplication.processEvents()


def _type(qtbot, field, text: str) -> None:
    """Replace an entry's text by typing (select all, then the new text)."""
    field.edit.setFocus()
    qtbot.keyClick(field.edit, Qt.Key_A, Qt.ControlModifier)
    qtbot.keyClicks(field.edit, text)


def _patch_dialogs(monkeypatch, save_path=None, open_path=None) -> None:
    if save_path is not None:
        monkeypatch.setattr(QFileDialog, "getSaveFileName", staticmethod(lambda *a, **k: (str(save_path), "")))
    if open_path is not None:
        monkeypatch.setattr(QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: (str(open_path), "")))


def _entries(w) -> dict:
    return {key: presets.panel_values(panel) for key, panel in w.panels.items()}


def _set_entries(qtbot, w, drive_b: str, tau: str, record: str, setpoint: str, beta: str) -> None:
    drive, z, acq = w.panels["drive"], w.panels["z"], w.panels["acquisition"]
    exp, studies = w.panels["experiments"], w.panels["studies"]
    _type(qtbot, drive.f["B"], drive_b)
    _type(qtbot, z.f["filter_tau_s"], tau)
    _type(qtbot, acq.f["record_samples"], record)
    _type(qtbot, exp.param_forms["approach"].fields["setpoint_fraction"], setpoint)
    _type(qtbot, studies.f_beta, beta)


def test_save_and_load_restores_every_panel_and_touches_no_instrument(qtbot, window, tmp_path, monkeypatch):
    w = window
    rig = w.session.rig
    path = tmp_path / "presets" / "lab.toml"
    path.parent.mkdir()  # the file dialog offers existing folders only
    _set_entries(qtbot, w, "2.5", "1.5", "200000", "0.7", "0.95:1.05:0.01")
    acq = w.panels["acquisition"]
    qtbot.mouseClick(acq.show_filtered, Qt.LeftButton)  # a check box
    saved = _entries(w)
    _patch_dialogs(monkeypatch, save_path=path)
    _choose(qtbot, w, "File", "Save preset...")
    assert path.is_file(), w.statusBar().currentMessage()
    assert f"preset saved: {path}" in w.statusBar().currentMessage()
    data = tomllib.loads(path.read_text())
    assert data["preset"]["format"] == presets.PRESET_FORMAT
    assert data["preset"]["afm_lab_version"] == str(__version__) and data["preset"]["created_utc"].endswith("Z")
    assert data["drive"]["B"] == "2.5" and data["experiments"]["approach"]["setpoint_fraction"] == "0.7"
    assert "splitter" not in data["drive"]  # layout stays in the settings store
    assert data["drive"]["mode"] == w.panels["drive"].mode.currentData()  # a choice by its key

    _set_entries(qtbot, w, "1", "3", "400000", "0.6", "0.5")
    qtbot.mouseClick(acq.show_filtered, Qt.LeftButton)
    assert _entries(w) != saved
    playing_before = rig.generator.playback()
    _patch_dialogs(monkeypatch, open_path=path)
    _choose(qtbot, w, "File", "Load preset...")
    assert _entries(w) == saved
    assert w.panels["drive"].f["B"].text() == "2.5"
    report = w.presets.last_report
    assert report is not None and report.problems == [] and "drive.B" in report.loaded
    assert "loaded" in w.statusBar().currentMessage() and "nothing applied" in w.statusBar().currentMessage()
    # loading fills entries only: nothing played, nothing held
    assert rig.generator.playback() == playing_before and not playing_before.running
    assert rig.ownership.holders() == {}
    assert w.session.zloop is None


def test_save_refuses_to_replace_a_file_the_dialog_did_not_confirm(qtbot, window, tmp_path, monkeypatch):
    w = window
    chosen = tmp_path / "lab"  # the dialog returned a name without the suffix
    existing = tmp_path / "lab.toml"
    existing.write_text("# someone else's file\n")
    _patch_dialogs(monkeypatch, save_path=chosen)
    _choose(qtbot, w, "File", "Save preset...")
    assert existing.read_text() == "# someone else's file\n"
    assert "not saved" in w.statusBar().currentMessage() and "lab.toml" in w.statusBar().currentMessage()
    # the name the dialog confirmed is replaced
    _patch_dialogs(monkeypatch, save_path=existing)
    _choose(qtbot, w, "File", "Save preset...")
    assert tomllib.loads(existing.read_text())["preset"]["format"] == presets.PRESET_FORMAT


def test_recent_presets_list_newest_first_load_on_click_and_prune_missing(qtbot, window, tmp_path, monkeypatch):
    w = window
    drive = w.panels["drive"]
    paths = [tmp_path / f"p{i}.toml" for i in range(presets.RECENT_MAX + 1)]
    for i, p in enumerate(paths):
        _type(qtbot, drive.f["B"], f"{i}.5")
        _patch_dialogs(monkeypatch, save_path=p)
        _choose(qtbot, w, "File", "Save preset...")
        assert p.is_file()
    menu = _menu(qtbot, w, "File")
    _click_item(qtbot, menu, "Recent presets")
    recent = w.presets.recent_menu
    qtbot.waitUntil(recent.isVisible, timeout=5000)
    names = [a.text().split(" ", 1)[1] for a in recent.actions()]
    assert names == [p.name for p in reversed(paths)][:presets.RECENT_MAX]  # newest first, 8 at most
    # clicking an entry loads it
    target = names[2]  # p6: B = 6.5
    qtbot.mouseClick(recent, Qt.LeftButton, pos=recent.actionGeometry(recent.actions()[2]).center())
    qtbot.waitUntil(lambda: drive.f["B"].text() == "6.5", timeout=5000)
    assert target in w.statusBar().currentMessage()
    assert w.presets.recent()[0].endswith(target)  # now the newest
    menu.close()
    # a file that has gone is pruned (with a message) the next time the list is shown
    gone = paths[-1]
    gone.unlink()
    menu = _menu(qtbot, w, "File")
    _click_item(qtbot, menu, "Recent presets")
    qtbot.waitUntil(recent.isVisible, timeout=5000)
    listed = [a.text().split(" ", 1)[1] for a in recent.actions()]
    assert gone.name not in listed and len(listed) == presets.RECENT_MAX - 1
    assert "removed from the recent presets" in w.statusBar().currentMessage()
    assert gone.name in w.statusBar().currentMessage()
    menu.close()


def test_a_corrupt_preset_is_one_error_and_changes_nothing(qtbot, window, tmp_path, monkeypatch):
    w = window
    bad = tmp_path / "broken.toml"
    bad.write_text('[preset]\nformat = 1\n[drive]\nB = "2.5\n')  # an unterminated string
    before = _entries(w)
    _patch_dialogs(monkeypatch, open_path=bad)
    _choose(qtbot, w, "File", "Load preset...")
    box = w.presets.dialog
    assert box is not None and box.isVisible()
    assert "nothing changed" in box.text() and "broken.toml" in box.text() and "valid TOML" in box.text()
    assert len(box.text().splitlines()) == 1  # one error line
    assert _entries(w) == before
    assert w.presets.recent() == []
    box.close()
    # a TOML file that is no preset: the same
    other = tmp_path / "lab.toml"
    other.write_text("[rig]\nseed = 3\n")
    _patch_dialogs(monkeypatch, open_path=other)
    _choose(qtbot, w, "File", "Load preset...")
    assert "[preset]" in w.presets.dialog.text() and _entries(w) == before
    w.presets.dialog.close()


def test_bad_values_are_reported_by_panel_and_field_and_the_rest_loads(qtbot, window, tmp_path, monkeypatch):
    w = window
    path = tmp_path / "lab.toml"
    w.presets.save(path)
    drive, acq, exp = w.panels["drive"], w.panels["acquisition"], w.panels["experiments"]
    text = path.read_text()
    text = text.replace('freq_hz = "294900"\n', 'freq_hz = "295000"\nno_such_entry = 1\n', 1)  # drive's first
    text = text.replace('record_samples = "1000000"', 'record_samples = "lots"')
    # the Experiments panel's (the Imaging panel's setpoint, later in the file, stays)
    text = text.replace('setpoint_fraction = "0.8"', 'setpoint_fraction = "5"', 1)
    text = text.replace('coarse_step_nm = "250"', 'coarse_step_nm = "300"')
    text = text.replace('mode = "', 'mode = "quadratic"\nold_mode = "', 1)
    text += '\n[nope]\nx = 1\n'
    path.write_text(text)
    mode_before = drive.mode.currentText()
    record_before = acq.f["record_samples"].text()
    setpoint_before = exp.param_forms["approach"].fields["setpoint_fraction"].text()
    _patch_dialogs(monkeypatch, open_path=path)
    _choose(qtbot, w, "File", "Load preset...")
    report = w.presets.last_report
    problems = "\n".join(report.problems)
    # each bad value: its panel, its field (label and key), what it had to be; not loaded
    assert "Acquisition: Record length (record_samples) = 'lots' not loaded: a number" in problems
    assert acq.f["record_samples"].text() == record_before and not acq.f["record_samples"].is_marked()
    assert "Experiments: " in problems and "(approach.setpoint_fraction) = '5' not loaded" in problems
    assert exp.param_forms["approach"].fields["setpoint_fraction"].text() == setpoint_before
    assert "Drive: " in problems and "(mode) = 'quadratic' not loaded: one of" in problems
    assert drive.mode.currentText() == mode_before
    # unknown keys and sections are reported, not fatal
    assert "Drive: unknown entry 'no_such_entry' ignored" in problems
    assert "Drive: unknown entry 'old_mode' ignored" in problems
    assert "unknown section [nope] ignored" in problems
    assert len(report.problems) == 6, problems
    # the rest loaded
    assert drive.f["freq_hz"].text() == "295000"
    assert exp.param_forms["approach"].fields["coarse_step_nm"].text() == "300"
    box = w.presets.dialog
    assert box.isVisible() and "record_samples" in box.text() and "setpoint_fraction" in box.text()
    assert "6 problems" in w.statusBar().currentMessage()
    box.close()


def test_gui_preset_option_refuses_a_file_that_is_no_preset(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("not = [toml\n")
    assert main(["gui", "--runs", str(tmp_path / "runs"), "--preset", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "preset=" in err and "valid TOML" in err
    assert main(["gui", "--runs", str(tmp_path / "runs"), "--preset", str(tmp_path / "none.toml")]) == 2
    assert "none.toml" in capsys.readouterr().err


def test_build_window_loads_a_preset(qtbot, tmp_path):
    from afm_lab.ui.app import build_window

    path = tmp_path / "p.toml"
    path.write_text(presets.preset_text({"drive": {"B": "3.5", "mode": "single"}, "z": {"kind": "PI: kp + ki/s"}}))
    w = build_window("sim", settings_path=str(tmp_path / "gui.ini"), runs_dir=tmp_path / "runs", preset=str(path))
    qtbot.addWidget(w)
    assert w.panels["drive"].f["B"].text() == "3.5"
    assert w.panels["drive"].mode.currentData() == "single"  # by key
    assert w.panels["z"].kind.currentData() == "pi"  # by label
    assert w.presets.last_report.problems == []
    w.close()


def test_every_bad_z_value_of_a_preset_is_reported_and_none_is_loaded(qtbot, window, tmp_path, monkeypatch):
    w = window
    z = w.panels["z"]
    path = tmp_path / "z.toml"
    path.write_text("[preset]\nformat = 1\n[z]\nkp = '-1'\nki = ''\nperiod_s = '0'\n")
    period_before, kp_before = z.f["period_s"].text(), z.f["kp"].text()
    _patch_dialogs(monkeypatch, open_path=path)
    _choose(qtbot, w, "File", "Load preset...")
    problems = "\n".join(w.presets.last_report.problems)
    assert "(kp) = '-1' not loaded" in problems and "(period_s) = '0' not loaded" in problems, problems
    assert len(w.presets.last_report.problems) == 2
    assert z.f["period_s"].text() == period_before and z.f["kp"].text() == kp_before
    assert not z.f["period_s"].is_marked() and not z.f["kp"].is_marked()
    w.presets.dialog.close()


def test_a_table_where_a_value_belongs_is_reported_as_a_table(qtbot, window, tmp_path, monkeypatch):
    w = window
    path = tmp_path / "t.toml"
    path.write_text("[preset]\nformat = 1\n[acquisition]\nrecord_samples = {a=1}\n")
    _patch_dialogs(monkeypatch, open_path=path)
    _choose(qtbot, w, "File", "Load preset...")
    problems = w.presets.last_report.problems
    assert len(problems) == 1 and "(record_samples) = {'a': 1} not loaded: a table, expected a value" in problems[0]
    w.presets.dialog.close()


def test_save_into_a_folder_that_does_not_exist_is_refused(qtbot, window, tmp_path, monkeypatch):
    w = window
    target = tmp_path / "no_such_folder" / "x.toml"
    _patch_dialogs(monkeypatch, save_path=target)
    _choose(qtbot, w, "File", "Save preset...")
    assert not target.parent.exists()
    status = w.statusBar().currentMessage()
    assert "not saved" in status and "no_such_folder" in status and "preset saved" not in status
    w.presets.dialog.close()
