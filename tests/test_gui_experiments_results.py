"""The Experiments panel operated through its widgets on the virtual AFM: an approach's
results read with labels and units (no raw keys, no ``{}``), its summary, the view around
contact ranged to the engage points; a lone loop gain refused at the field before Start;
Enter validates and starts nothing; the buttons' mnemonics."""

from __future__ import annotations

import pytest
from PySide6.QtCore import QPointF, Qt

from afm_lab.clock import VirtualClock
from afm_lab.ui.experiments_panel import ExperimentsPanel
from afm_lab.ui.session import Session

#: Mnemonic letters the panel's buttons must not take (menus, the safety bar, Help).
RESERVED = set("FVSWH")


@pytest.fixture
def panel(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    assert session.connected, session.message
    p = ExperimentsPanel(session)
    qtbot.addWidget(p)
    p.resize(1024, 700)
    p.show()
    qtbot.waitExposed(p)
    yield p
    session.shutdown()


def _choose(panel, key):
    panel.choice.setCurrentIndex(panel.choice.findData(key))
    assert panel.key == key


def _type(qtbot, panel, key, name, text):
    """Replace the entry's text as an operator does: select all, type, Enter."""
    edit = panel.param_forms[key].fields[name].edit
    edit.setFocus()
    edit.selectAll()
    qtbot.keyClick(edit, Qt.Key_Backspace)
    qtbot.keyClicks(edit, text)
    qtbot.keyClick(edit, Qt.Key_Return)


def _rows(panel):
    t = panel.table
    return {t.item(r, 0).text(): t.item(r, 1).text() for r in range(t.rowCount())}


def test_an_approach_shows_a_summary_labelled_rows_and_the_contact_view(qtbot, panel, tmp_path):
    _choose(panel, "approach")
    _type(qtbot, panel, "approach", "handover_s", "1")
    assert panel.start_button.isEnabled(), panel.form_error.text()
    assert panel.job is None  # Enter validated; it started nothing
    qtbot.mouseClick(panel.start_button, Qt.LeftButton)
    assert panel.job is not None
    with qtbot.waitSignal(panel.job.done, timeout=300_000):
        pass
    res = panel.result
    assert res is not None and res.status == "completed" and res.engaged, panel.run_label.text()
    rows = _rows(panel)
    assert rows, "no results"
    for label, text in rows.items():
        assert "_" not in label, label  # labels, not keys (free_amplitude_v)
        assert "{" not in text and "}" not in text, (label, text)
    assert rows["free amplitude"].endswith(" V")
    assert rows["Z held by the loop"].endswith(" nm")
    assert rows["safe state"] == "nothing needed"
    assert panel.summary.text().startswith("Engaged at Z = ")
    # The second view is ranged to the engage region and holds its points.
    zoom = panel.zoom_plot
    assert zoom.isVisible()
    (x_lo, x_hi), _ = zoom.getPlotItem().getViewBox().viewRange()
    x_stop = res.positioner_travel_nm + res.z_stop_nm
    x_loop = res.trace_positioner_nm[-1] + res.trace_z_nm[-1]
    assert x_lo <= x_stop <= x_hi and x_lo <= x_loop <= x_hi
    (f_lo, f_hi), _ = panel.plot.getPlotItem().getViewBox().viewRange()
    assert x_hi - x_lo < 0.2 * (f_hi - f_lo)  # readable around contact, the full view beside it
    items = zoom.getPlotItem().listDataItems()
    assert items and all(it.getData()[0].size <= len(res.trace_kind) for it in items)
    # its key covers neither the contact points nor the dashed setpoint line
    legend = panel.zoom_legend
    assert legend.isVisible() and legend.items
    box = legend.sceneBoundingRect()
    vb = zoom.getPlotItem().getViewBox()
    (vx_lo, vx_hi), (vy_lo, vy_hi) = vb.viewRange()
    for item in items:
        for x, y in zip(*item.getData()):
            if vx_lo <= x <= vx_hi and vy_lo <= y <= vy_hi:
                assert not box.contains(vb.mapViewToScene(QPointF(x, y))), (x, y)
    setpoint = vb.mapViewToScene(QPointF(x_lo, res.setpoint_amplitude_v)).y()
    assert box.top() > setpoint  # the key is wholly below the setpoint line
    panel.grab().save(str(tmp_path / "approach.png"))
    # the other procedures have no second view
    _choose(panel, "tune")
    assert not panel.zoom_plot.isVisible()


def test_a_lone_kp_is_refused_at_the_ki_field_before_start(qtbot, panel):
    _choose(panel, "approach")
    assert panel.start_button.isEnabled(), panel.form_error.text()
    _type(qtbot, panel, "approach", "kp", "0.05")
    ki = panel.param_forms["approach"].fields["ki"]
    assert ki.is_marked() and "kp is given" in ki.error_text()
    assert not panel.start_button.isEnabled()
    qtbot.mouseClick(panel.start_button, Qt.LeftButton)
    assert panel.job is None  # nothing started, nothing moved
    assert not panel.session.rig.generator.is_running()
    _type(qtbot, panel, "approach", "ki", "0.04")
    assert not ki.is_marked() and panel.start_button.isEnabled(), panel.form_error.text()
    assert panel.job is None  # Enter in a valid form does not start either


def test_enter_marks_a_bad_entry_at_once(qtbot, panel):
    _choose(panel, "tune")
    _type(qtbot, panel, "tune", "sweep_drive_v", "20")  # above the generator's output
    field = panel.param_forms["tune"].fields["sweep_drive_v"]
    assert field.is_marked()  # on Enter, not after the typing delay
    assert not panel.start_button.isEnabled() and panel.job is None


def test_buttons_have_unique_mnemonics_off_the_reserved_letters(panel):
    buttons = [panel.start_button, panel.progress.cancel_button]
    letters = []
    for b in buttons:
        text = b.text()
        assert "&" in text, text
        letters.append(text[text.index("&") + 1].upper())
    assert len(set(letters)) == len(letters)
    assert not set(letters) & RESERVED
