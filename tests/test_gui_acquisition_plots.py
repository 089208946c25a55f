"""The Acquisition panel's plots an operator reads, operated through its widgets on the
virtual AFM: the spectrum's peaks sit at f and 2f of a bi-harmonic drive with the
harmonics marked, the lock-in readouts agree with the analysis module on the raw record,
the per-cycle amplitude is a mean line over a mean +- sigma band, raw and filtered traces
are both drawn and named, and the selection stays grabbable on a 4 M-sample record:
dragged with the mouse, the readouts follow it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PySide6.QtCore import QEvent, QPointF, Qt
from PySide6.QtGui import QMouseEvent
from PySide6.QtWidgets import QApplication

from afm_lab.analysis.lockin import CycleLockin, lockin
from afm_lab.instruments.base import Record
from afm_lab.ui import plots
from afm_lab.ui.acquisition_panel import AcquisitionPanel
from afm_lab.ui.drive_panel import DrivePanel
from gui_window import open_window

PANELS = (("drive", DrivePanel), ("acquisition", AcquisitionPanel))
B = 0.5
#: The lock-in readouts show 4 significant digits: they agree with a demodulation of the
#: same raw cycles to the last digit shown (0.05 %) and 0.1 degree.
AMPLITUDE_RTOL = 5e-4
PHASE_TOL_DEG = 0.1


@pytest.fixture
def window(qtbot, tmp_path):
    w = open_window(qtbot, tmp_path, PANELS)
    session = w.session
    drive = w.panels["drive"]
    drive.f["B"].set_text(str(B))  # a bi-harmonic drive: A [cos wt + B cos 2wt]
    drive.form.revalidate()
    drive.load_next()
    qtbot.waitUntil(lambda: drive.playing is not None, timeout=10000)
    session.rig.clock.sleep(0.02)  # let the cantilever settle
    yield w
    w.close()


def _click_acquire(qtbot, panel, samples: int) -> None:
    field = panel.f["record_samples"]
    field.edit.selectAll()
    qtbot.keyClicks(field.edit, str(samples))
    qtbot.keyClick(field.edit, Qt.Key_Return)  # Enter validates
    assert panel.acquire_button.isEnabled()
    qtbot.mouseClick(panel.acquire_button, Qt.MouseButton.LeftButton)
    qtbot.waitUntil(lambda: panel.display is not None, timeout=30000)  # acquired, then analysed


def _readout(label) -> tuple[float, float]:
    """(amplitude V, phase deg) from a lock-in label such as ``1.602 V, +35.2°``."""
    amp, phase = label.text().split(", ")
    number, unit = amp.split(" ")
    scale = {"V": 1.0, "mV": 1e-3, "µV": 1e-6, "nV": 1e-9}[unit]
    return float(number) * scale, float(phase.rstrip("°"))


def _wrap_deg(d: float) -> float:
    return (d + 180.0) % 360.0 - 180.0


def _reference(rec: Record, freq_hz: float, harmonic: int, a: int, b: int) -> tuple[float, float]:
    """Amplitude (V) and phase (deg, from the record start) of the raw samples a:b at
    ``harmonic * freq_hz``, demodulated here from the definition."""
    k = np.arange(a, b)
    z = 2.0 / (b - a) * np.sum(rec.volts[a:b] * np.exp(-2j * np.pi * harmonic * freq_hz * k / rec.sample_rate_hz))
    return float(abs(z)), math.degrees(float(np.angle(z)))


def _lockin_module(rec: Record, freq_hz: float, a: int, b: int) -> tuple[float, float]:
    """``analysis.lockin.lockin`` on the section (its own whole cycles: one fewer when
    b - a falls a fraction of a sample short), phase referred to the record start."""
    r = lockin(rec.volts[a:b], rec.sample_rate_hz, freq_hz)
    return r.amplitude, math.degrees(r.phase_rad - 2 * math.pi * freq_hz * a / rec.sample_rate_hz)


def test_spectrum_peaks_at_the_drive_harmonics_and_the_lockin_reads_the_raw_record(qtbot, window):
    panel = window.show_panel("acquisition")
    _click_acquire(qtbot, panel, 250_000)
    rec, view, display = panel.record, panel.view, panel.display
    f = view.freq_hz
    assert view.freq_source == "drive read-back" and f == pytest.approx(294_900, rel=1e-3)

    # the spectrum view: log magnitude with its strongest line at f and a line at 2f
    x, y = panel.spectrum_curve.getData()
    assert 0 < len(x) <= plots.CURVE_POINTS
    res = display.spectrum.resolution_hz
    assert abs(x[int(np.argmax(y))] - f) <= res
    near_2f = (x > 1.5 * f) & (x < 2.5 * f)
    peak_2f = x[near_2f][int(np.argmax(y[near_2f]))]
    assert abs(peak_2f - 2 * f) <= res
    floor = np.median(y[near_2f])
    assert y[near_2f].max() > floor + 20  # the 2f line stands > 20 dB above the floor
    # the drive's harmonics are marked and labelled; f and 2f (both in the drive) solid
    labels = {line.label.format: line for line in panel.harmonic_lines if line.isVisible()}
    assert set(labels) == {"f", "2f", "3f", "4f"}
    assert labels["f"].value() == pytest.approx(f) and labels["2f"].value() == pytest.approx(2 * f)
    assert labels["2f"].pen.style() == Qt.SolidLine and labels["3f"].pen.style() == Qt.DashLine

    # lock-in readouts over the selection, against the analysis module on the raw record
    lo, hi = panel.region.getRegion()
    fs = rec.sample_rate_hz
    k0, k1 = display.lockin.cycles_in(int(np.floor(lo * fs)), int(np.ceil(hi * fs)) + 1)
    a, b = int(display.lockin.starts[k0]), int(display.lockin.starts[k1])
    assert k1 - k0 >= 25 and f"{k1 - k0} drive cycles" in panel.lockin_info.text()
    for n in (1, 2):
        amp, phase = _readout(panel.lockin_labels[n])
        ref_amp, ref_phase = _reference(rec, f, n, a, b)
        assert amp == pytest.approx(ref_amp, rel=AMPLITUDE_RTOL), n
        assert abs(_wrap_deg(phase - ref_phase)) <= PHASE_TOL_DEG, n
    amp1, phase1 = _readout(panel.lockin_labels[1])
    lock_amp, lock_phase = _lockin_module(rec, f, a, b)
    assert amp1 == pytest.approx(lock_amp, rel=2e-3) and abs(_wrap_deg(phase1 - lock_phase)) < 0.5
    amp2, _ = _readout(panel.lockin_labels[2])
    assert 1.0 < amp1 < 2.5 and 0 < amp2 < 0.05 * amp1  # ~1.6 V at f; 2f off resonance

    # per-cycle amplitude: a binned mean over a mean +- sigma band, not a zigzag block
    xm, ym = panel.cycle_curve.getData()
    assert 0 < len(xm) <= plots.BAND_BINS
    band = panel.cycle_band
    assert band.band in panel.cycle_plot.getPlotItem().items
    _, up = band.upper.getData()
    _, low = band.lower.getData()
    assert np.all(up >= ym) and np.all(low <= ym) and np.mean(up - low) > 0
    shown = view.cycle_amplitude_v[view.shown]
    assert np.mean(ym) == pytest.approx(shown.mean(), rel=1e-5)  # bins differ by a cycle at most

    # raw and filtered both drawn, named, raw under the filtered line
    legend = panel.expanded_plot.getPlotItem().legend
    assert [label.text for _, label in legend.items] == ["raw", "band-pass filtered"]
    assert panel.expanded_raw.xData.size > 0 and panel.expanded_filtered.xData.size == panel.expanded_raw.xData.size
    assert panel.expanded_raw.zValue() < panel.expanded_filtered.zValue()
    assert panel.expanded_raw.opts["pen"].widthF() > panel.expanded_filtered.opts["pen"].widthF()


def _send(widget, kind, pos, button, buttons) -> None:
    ev = QMouseEvent(kind, QPointF(pos), QPointF(widget.mapToGlobal(pos.toPoint())), button, buttons,
                     Qt.KeyboardModifier.NoModifier)
    QApplication.sendEvent(widget, ev)


def _drag(qtbot, plot, start: QPointF, end: QPointF, steps: int = 10) -> None:
    """A left-button mouse drag on a plot's viewport, as a hand would make it."""
    vp = plot.viewport()
    left = Qt.MouseButton.LeftButton
    _send(vp, QEvent.Type.MouseButtonPress, start, left, left)
    for i in range(1, steps + 1):
        _send(vp, QEvent.Type.MouseMove, start + (end - start) * (i / steps), Qt.MouseButton.NoButton, left)
        qtbot.wait(15)  # pyqtgraph drops moves closer than 10 ms
    _send(vp, QEvent.Type.MouseButtonRelease, end, left, Qt.MouseButton.NoButton)


def _to_viewport(plot, x: float, y: float) -> QPointF:
    scene = plot.getViewBox().mapViewToScene(QPointF(x, y))
    return QPointF(plot.mapFromScene(scene))


def test_the_selection_on_a_4m_record_is_grabbable_and_the_readouts_follow_a_drag(qtbot, window):
    panel = window.show_panel("acquisition")
    window.resize(1280, 900)
    fs, f = 25e6, 25e6 / 84.75
    n = 4_000_000  # the card's maximum: 160 ms, 47 000 cycles
    t = np.arange(n) / fs
    rng = np.random.default_rng(5)
    amplitude = np.where(t < t[-1] / 2, 1.6, 1.2)  # the second half reads 1.2 V
    rec = Record(amplitude * np.cos(2 * np.pi * f * t + 0.3) + 0.02 * rng.standard_normal(n), fs)
    panel.a["freq_hz"].set_text(f"{f:.6f}")
    panel.analysis_form.revalidate()
    panel.set_record(rec, unsaved=True, envelope=plots.Envelope.of(rec.volts, rec.dt_s))
    qtbot.waitUntil(lambda: panel.display is not None, timeout=60000)
    amp, _ = _readout(panel.lockin_labels[1])
    assert amp == pytest.approx(1.6, rel=2e-3)

    plot = panel.full_plot
    vb = plot.getViewBox()
    vb.setXRange(0.0, n / fs, padding=0.02)
    qtbot.wait(50)
    lo, hi = panel.region.getRegion()
    width_px = (hi - lo) / vb.viewPixelSize()[0]
    assert width_px < 1  # 30 cycles of 47 000: less than a pixel ...
    grip = panel.region.mapRectToScene(panel.region.boundingRect())
    assert grip.width() >= panel.region.min_px - 0.5  # ... drawn and grabbable 14 px wide

    y_mid = sum(vb.viewRange()[1]) / 2
    start = _to_viewport(plot, (lo + hi) / 2, y_mid)
    end = _to_viewport(plot, 0.75 * n / fs, y_mid)
    _drag(qtbot, plot, start, end)
    lo2, hi2 = panel.region.getRegion()
    assert lo2 == pytest.approx(0.75 * n / fs - (hi - lo) / 2, abs=3 * vb.viewPixelSize()[0])
    assert hi2 - lo2 == pytest.approx(hi - lo)  # moved, not resized
    # the readouts and the expanded view follow the selection
    amp, phase = _readout(panel.lockin_labels[1])
    assert amp == pytest.approx(1.2, rel=3e-3)
    lock: CycleLockin = panel.display.lockin
    k0, k1 = lock.cycles_in(int(np.floor(lo2 * fs)), int(np.ceil(hi2 * fs)) + 1)
    ref_amp, ref_phase = _reference(rec, f, 1, int(lock.starts[k0]), int(lock.starts[k1]))
    assert amp == pytest.approx(ref_amp, rel=AMPLITUDE_RTOL)
    assert abs(_wrap_deg(phase - ref_phase)) <= PHASE_TOL_DEG
    assert abs(_wrap_deg(phase - math.degrees(0.3))) < 1.0  # the tone's phase, from the record start
    ex = panel.expanded_raw.xData
    assert ex[0] == pytest.approx(lo2, abs=2 / fs) and ex[-1] >= hi2 - 2 / fs


def test_buttons_have_unique_mnemonics_clear_of_the_reserved_letters(qtbot, window):
    from PySide6.QtWidgets import QPushButton

    panel = window.show_panel("acquisition")
    letters = []
    for button in panel.findChildren(QPushButton):
        text = button.text()
        if "&" in text and button.isVisibleTo(panel):
            letters.append(text[text.index("&") + 1].lower())
    for name in ("acq_acquire", "acq_analyze", "acq_save", "acq_export", "acq_open"):
        assert "&" in panel.findChild(QPushButton, name).text(), name
    assert len(letters) == len(set(letters))
    assert not set(letters) & {"f", "v", "s", "w", "h"}
