"""Number entries operated as an operator would: SI prefixes and units typed into the Drive
panel, a wrong unit or an out-of-range B marks that field, Up/Down/PageUp/PageDown nudge
(clamped), Return emits ``submitted``; the Studies panel's fields come from descriptions."""

from __future__ import annotations

import pytest
from PySide6.QtCore import Qt

from afm_lab.config.limits import STEPS
from afm_lab.errors import InputError
from afm_lab.ui.drive_panel import DrivePanel
from afm_lab.ui.fields import NumberField
from afm_lab.ui.session import Session


@pytest.fixture
def session(qtbot, tmp_path):
    s = Session.open("sim", runs_dir=tmp_path / "runs")
    assert s.connected, s.message
    yield s
    s.shutdown()


@pytest.fixture
def panel(qtbot, session):
    p = DrivePanel(session)
    qtbot.addWidget(p)
    p.show()
    p.form.revalidate()
    return p


def _type(qtbot, field: NumberField, text: str) -> None:
    """Select the entry's text and type over it, as at the keyboard."""
    field.edit.setFocus()
    qtbot.keyClick(field.edit, Qt.Key_A, Qt.ControlModifier)
    qtbot.keyClick(field.edit, Qt.Key_Delete)
    qtbot.keyClicks(field.edit, text)


def _validated(qtbot, panel) -> None:
    """Wait for the debounced validation that typing starts."""
    qtbot.waitUntil(lambda: not panel.form._timer.isActive(), timeout=5000)


def test_si_entries_typed_into_the_drive_panel_are_the_design(qtbot, panel):
    _type(qtbot, panel.f["freq_hz"], "294.9 kHz")
    _type(qtbot, panel.f["sample_rate_hz"], "25M")
    _validated(qtbot, panel)
    assert panel.f["freq_hz"].value() == 294900.0 and panel.f["sample_rate_hz"].value() == 25e6
    assert panel.design.waveform.requested_freq_hz == 294900.0
    assert panel.design.waveform.sample_rate_hz == 25e6
    assert panel.load_button.isEnabled()
    _type(qtbot, panel.f["drive_v"], "12.5 mV")
    _validated(qtbot, panel)
    assert panel.design.waveform.drive_v == pytest.approx(0.0125)
    panel.mode.setCurrentIndex(panel.mode.findData("trajectory"))
    _type(qtbot, panel.f["K_nm"], "0.75 nm")
    _validated(qtbot, panel)
    assert panel.f["K_nm"].value() == 0.75 and panel.design.trajectory.K_nm == 0.75
    _type(qtbot, panel.f["K_nm"], "750 pm")
    _validated(qtbot, panel)
    assert panel.design.trajectory.K_nm == 0.75


def test_a_wrong_unit_marks_that_field(qtbot, panel):
    _type(qtbot, panel.f["drive_v"], "5 Hz")
    _validated(qtbot, panel)
    assert panel.f["drive_v"].is_marked() and "a value in V" in panel.f["drive_v"].error_text()
    assert not panel.f["freq_hz"].is_marked() and not panel.load_button.isEnabled()
    assert "a value in V" in panel.f["drive_v"].edit.toolTip()  # the whole text on hover
    _type(qtbot, panel.f["drive_v"], "25 mV")
    _validated(qtbot, panel)
    assert not panel.f["drive_v"].is_marked() and panel.load_button.isEnabled()


def test_b_out_of_range_typed_marks_b_with_its_range_for_this_a(qtbot, panel):
    _type(qtbot, panel.f["B"], "1e6")
    _validated(qtbot, panel)
    assert panel.f["B"].is_marked() and not panel.f["drive_v"].is_marked()
    assert "-399 <= B <= 399 for A = 0.025 V" in panel.f["B"].error_text()
    assert not panel.load_button.isEnabled()
    _type(qtbot, panel.f["B"], "-398")  # a negative B within the range is allowed
    _validated(qtbot, panel)
    assert not panel.f["B"].is_marked() and panel.load_button.isEnabled()


def test_step_keys_nudge_the_value_by_the_described_step(qtbot, panel):
    freq = panel.f["freq_hz"]
    freq.edit.setFocus()
    qtbot.keyClick(freq.edit, Qt.Key_Up)
    assert freq.text() == "294910"  # STEPS.freq_step_hz
    qtbot.keyClick(freq.edit, Qt.Key_PageDown)
    assert freq.text() == "294810"
    qtbot.keyClick(freq.edit, Qt.Key_Up, Qt.ShiftModifier)
    assert freq.text() == "294910"
    _validated(qtbot, panel)  # a nudge is an edit: the design follows it
    assert panel.design.waveform.requested_freq_hz == 294910.0
    a = panel.f["drive_v"]
    qtbot.keyClick(a.edit, Qt.Key_Down)
    assert a.value() == pytest.approx(0.025 - STEPS.drive_step_v)
    b = panel.f["B"]
    qtbot.keyClick(b.edit, Qt.Key_Down)
    qtbot.keyClick(b.edit, Qt.Key_Down)
    assert b.value() == pytest.approx(-2 * STEPS.b_step)
    _type(qtbot, freq, "294.9 kHz")  # typed with a prefix and unit: nudged in kind
    qtbot.keyClick(freq.edit, Qt.Key_Up)
    assert freq.text() == "294.91 kHz"
    _validated(qtbot, panel)
    assert panel.design.waveform.requested_freq_hz == 294910.0


def test_fields_without_a_step_nudge_their_last_digit_and_limits_clamp(qtbot):
    field = NumberField("gamma", 0.1, "", minimum=-0.2, maximum=0.2)
    qtbot.addWidget(field)
    edits = []
    field.edited.connect(lambda: edits.append(field.text()))
    qtbot.keyClick(field.edit, Qt.Key_Up)
    assert field.text() == "0.2" and edits == ["0.2"]
    qtbot.keyClick(field.edit, Qt.Key_Up)
    assert field.text() == "0.2"  # clamped
    qtbot.keyClick(field.edit, Qt.Key_PageDown)
    assert field.value() == pytest.approx(-0.2)  # ten steps, clamped to the minimum
    _type(qtbot, field, "0.125")
    qtbot.keyClick(field.edit, Qt.Key_Down)
    assert field.text() == "0.124"
    _type(qtbot, field, "not a number")
    qtbot.keyClick(field.edit, Qt.Key_Up)
    assert field.text() == "not a number"  # nothing to nudge: left as typed
    count = NumberField("n", 7, "samples", kind="int")
    qtbot.addWidget(count)
    qtbot.keyClick(count.edit, Qt.Key_Up)
    assert count.value() == 8


def test_return_emits_submitted(qtbot):
    field = NumberField("kp", 0.05, "V/V")
    qtbot.addWidget(field)
    with qtbot.waitSignal(field.submitted, timeout=2000):
        qtbot.keyClick(field.edit, Qt.Key_Return)
    with qtbot.waitSignal(field.submitted, timeout=2000):
        qtbot.keyClick(field.edit, Qt.Key_Enter)


def test_optional_gain_entries_nudge_by_their_step(qtbot, session):
    from afm_lab.ui.z_panel import ZPanel

    z = ZPanel(session)
    qtbot.addWidget(z)
    kp = z.f["kp"]
    _type(qtbot, kp, "50m")
    qtbot.keyClick(kp.edit, Qt.Key_Up)
    assert kp.text() == "55m"  # STEPS.gain_step = 5 m
    _type(qtbot, kp, "")
    qtbot.keyClick(kp.edit, Qt.Key_Up)
    assert kp.text() == ""  # empty (the matched gain) stays empty


def test_studies_fields_come_from_their_descriptions(qtbot):
    from afm_lab.config.params import describe
    from afm_lab.experiments.studies_run import StudyEntries
    from afm_lab.ui.studies_panel import StudiesPanel

    session = Session(None, "sim", "")
    try:
        panel = StudiesPanel(session)
        qtbot.addWidget(panel)
        for d in describe(StudyEntries):
            field = panel.fields[d.name]
            assert field.edit.toolTip() == d.help_text() and field.text() == d.format(d.default)
            assert panel.form_layout.labelForField(field).text() == d.label
        _type(qtbot, panel.f_a0, "0.75 nm")
        _type(qtbot, panel.f_q, "1k")
        panel.form.revalidate()
        assert panel.form.result.model.free_amplitude_nm == 0.75 and panel.form.result.model.q == 1000.0
        _type(qtbot, panel.f_a0, "5 V")
        panel.form.revalidate()
        assert panel.f_a0.is_marked() and "a value in nm" in panel.f_a0.error_text()
    finally:
        session.shutdown()


def test_procedure_entries_nudge_by_their_described_step(qtbot, session):
    from afm_lab.ui.experiments_panel import ExperimentsPanel

    exp = ExperimentsPanel(session)
    qtbot.addWidget(exp)
    approach = exp.param_forms["approach"].fields
    setpoint = approach["setpoint_fraction"]
    qtbot.keyClick(setpoint.edit, Qt.Key_Up)
    assert setpoint.value() == "0.81"  # a text entry: the form parses it (Param.parse)
    qtbot.keyClick(setpoint.edit, Qt.Key_PageUp)
    assert setpoint.value() == "0.91"
    kp = approach["kp"]
    _type(qtbot, kp, "0.05")
    qtbot.keyClick(kp.edit, Qt.Key_Up)
    assert kp.text() == "0.055"
    freq = approach["freq_hz"]
    _type(qtbot, freq, "294.9k")
    qtbot.keyClick(freq.edit, Qt.Key_Down)
    assert freq.text() == "294.89k"
    assert exp.param_forms["approach"].descriptions["freq_hz"].parse(freq.text()) == 294890.0


def test_record_length_steps_by_its_quantum(qtbot, panel):
    n = panel.f["n_samples"]
    _type(qtbot, n, "100000")
    qtbot.keyClick(n.edit, Qt.Key_Up)
    assert n.text() == "100004"
    _type(qtbot, n, "100k")  # typed with a prefix: stepped in kind, still by 4 samples
    qtbot.keyClick(n.edit, Qt.Key_Up)
    assert n.value() == 100004
    _type(qtbot, n, "100002")  # off the grid: the next multiple in the key's direction
    qtbot.keyClick(n.edit, Qt.Key_Down)
    assert n.text() == "100000"
    _validated(qtbot, panel)
    assert not n.is_marked() and panel.load_button.isEnabled()


def test_a_never_nudges_to_zero_or_below(qtbot, panel):
    a = panel.f["drive_v"]
    _type(qtbot, a, "25 mV")
    for _ in range(30):
        qtbot.keyClick(a.edit, Qt.Key_Down)
    assert a.text() == "1 mV"  # A > 0: the last step above the limit
    for _ in range(3):
        qtbot.keyClick(a.edit, Qt.Key_Down)
    assert a.text() == "1 mV"
    _validated(qtbot, panel)
    assert not a.is_marked()


def test_b_page_up_keeps_an_integer_entry_integer(qtbot, panel):
    b = panel.f["B"]
    _type(qtbot, b, "389")
    qtbot.keyClick(b.edit, Qt.Key_PageUp)
    assert b.text() == "390"  # not "390.0"
    _validated(qtbot, panel)
    assert not b.is_marked()


@pytest.mark.parametrize("key, text", [("resonance_hz", "5 Hz"), ("resonance_hz", "1e300"), ("Q", "1e300"),
                                       ("freq_hz", "1e300"), ("drive_v", "-5 mV"), ("n_samples", "8")])
def test_entries_an_operator_would_question_are_marked(qtbot, panel, key, text):
    _type(qtbot, panel.f[key], text)
    _validated(qtbot, panel)
    field = panel.f[key]
    assert field.is_marked() and not panel.load_button.isEnabled(), (key, text, field.error_text())
    others = [k for k, f in panel.f.items() if f.is_marked() and k != key]
    assert others == []


def test_an_underflow_is_refused_and_minus_zero_is_zero(qtbot):
    field = NumberField("handover_s", 8.0, "s", minimum=0)
    qtbot.addWidget(field)
    _type(qtbot, field, "-0")
    assert field.value() == 0.0 and str(field.value()) == "0.0"
    _type(qtbot, field, "1e-400")
    with pytest.raises(InputError, match="magnitude of at least"):
        field.value()
