"""The GUI thread stays light: designing (and so validating) a drive checks every limit
without synthesizing the record; the samples are made where the waveform is loaded (a
worker); a simulated session loads the plant's kernels when it opens."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

import afm_lab.drive.waveform as waveform_module
from afm_lab.clock import VirtualClock
from afm_lab.drive import design_biharmonic, design_trajectory
from afm_lab.drive.waveform import SYNTH_CHUNK_SAMPLES, synthesize
from afm_lab.errors import InputError
from afm_lab.ui.drive_panel import DrivePanel
from afm_lab.ui.experiments_panel import ExperimentsPanel
from afm_lab.ui.session import Session, warm_up_plant_kernels
from afm_lab.ui.z_panel import ZPanel

RATE = 10e6
F = 294_900.0
TRAJ = dict(Q=250.0, k_n_per_m=40.0, drive_gain_nm_per_v=940.0, freq_hz=F, resonance_hz=F * 1.001,
            sample_rate_hz=RATE)

# (designer, keyword arguments): accepted and refused requests, edge cases included.
CASES = [
    (design_biharmonic, dict(freq_hz=F, drive_v=0.025, B=0.0, sample_rate_hz=RATE, n_samples=100_000)),
    (design_biharmonic, dict(freq_hz=F, drive_v=2.5, B=3.0, sample_rate_hz=RATE, n_samples=100_000)),  # peak = limit
    (design_biharmonic, dict(freq_hz=F, drive_v=2.5, B=3.000001, sample_rate_hz=RATE, n_samples=100_000)),
    (design_biharmonic, dict(freq_hz=F, drive_v=2.5, B=-3.5, sample_rate_hz=RATE, n_samples=100_000)),
    (design_biharmonic, dict(freq_hz=F, drive_v=10.5, B=0.0, sample_rate_hz=RATE, n_samples=100_000)),
    (design_biharmonic, dict(freq_hz=F, drive_v=0.1, B=1.0, sample_rate_hz=RATE, n_samples=100_002)),  # quantum
    (design_biharmonic, dict(freq_hz=F, drive_v=0.1, B=1.0, sample_rate_hz=RATE, n_samples=12)),  # minimum
    (design_biharmonic, dict(freq_hz=F, drive_v=0.1, B=1.0, sample_rate_hz=RATE, n_samples=2_097_156)),  # memory
    (design_biharmonic, dict(freq_hz=F, drive_v=0.1, B=1.0, sample_rate_hz=RATE, n_samples=2_097_152)),  # largest
    (design_biharmonic, dict(freq_hz=F, drive_v=0.1, B=1.0, sample_rate_hz=5.0, n_samples=1000)),  # rate
    (design_biharmonic, dict(freq_hz=F, drive_v=0.1, B=1.0, sample_rate_hz=200e6, n_samples=1000)),
    (design_biharmonic, dict(freq_hz=10.0, drive_v=0.1, B=0.0, sample_rate_hz=RATE, n_samples=1000)),  # < 1 cycle
    (design_biharmonic, dict(freq_hz=3e6, drive_v=0.1, B=0.5, sample_rate_hz=RATE, n_samples=1000)),  # Nyquist
    (design_biharmonic, dict(freq_hz=F, drive_v=-0.1, B=0.0, sample_rate_hz=RATE, n_samples=1000)),
    (design_biharmonic, dict(freq_hz=F, drive_v=0.1, B=math.nan, sample_rate_hz=RATE, n_samples=1000)),
    (design_biharmonic, dict(freq_hz=F, drive_v=0.1, B=2.0, sample_rate_hz=RATE, n_samples=100_000,
                             minimize_freq_error=True)),
    (design_biharmonic, dict(freq_hz=F, drive_v=0.1, B=2.0, sample_rate_hz=RATE, output_limit_v=0.25,
                             n_samples=1000)),
    (design_trajectory, dict(K_nm=20.0, gamma=0.1, n_samples=100_000, **TRAJ)),
    (design_trajectory, dict(K_nm=20.0, gamma=-0.2, n_samples=100_000, **TRAJ)),
    (design_trajectory, dict(K_nm=20.0, gamma=0.25, n_samples=100_000, **TRAJ)),  # gamma range
    (design_trajectory, dict(K_nm=9000.0, gamma=0.2, n_samples=100_000, **TRAJ)),  # peak
    (design_trajectory, dict(K_nm=20.0, gamma=0.1, n_samples=100_001, **TRAJ)),
]


def _outcome(designer, kwargs, synthesize_samples: bool):
    """("refused", field, value) or ("ok", the record's settings, its samples or None)."""
    try:
        got = designer(**kwargs)
    except InputError as err:
        return ("refused", err.field, str(err))
    wf = getattr(got, "waveform", got)
    return ("ok", wf.as_dict(), wf.samples_norm if synthesize_samples else None)


@pytest.mark.parametrize("designer, kwargs", CASES)
def test_the_check_refuses_exactly_what_the_full_design_refuses(designer, kwargs, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(waveform_module, "synthesize", lambda *a, **k: pytest.fail("synthesized while checking"))
        checked = _outcome(designer, kwargs, synthesize_samples=False)
    full = _outcome(designer, kwargs, synthesize_samples=True)
    assert checked[:2] == full[:2]
    if full[0] == "refused":
        assert checked[2] == full[2]  # the same one-line message
        return
    samples = full[2]
    assert samples.dtype == np.float64 and samples.size == full[1]["n_samples"]
    assert np.max(np.abs(samples)) <= 1.0
    assert np.max(np.abs(samples)) == pytest.approx(1.0, abs=1e-3)  # normalized to the true peak


def test_the_chunked_synthesis_is_the_formula():
    harmonics = ((1, 0.7, 0.3), (2, 0.2, -1.1), (3, 0.05, 2.0))
    n, cycles = 2 * SYNTH_CHUNK_SAMPLES + 12, 1234
    i = np.arange(n)
    direct = sum(a * np.cos(2 * math.pi * ((i * (k * cycles % n)) % n) / n + p) for k, a, p in harmonics)
    np.testing.assert_allclose(synthesize(harmonics, cycles, n), direct, rtol=0, atol=1e-12)


def test_samples_are_made_once_on_first_read():
    wf = design_biharmonic(F, 0.1, 1.0, sample_rate_hz=RATE, n_samples=10_000)
    assert not wf.samples_ready
    first = wf.samples_norm
    assert wf.samples_ready and wf.samples_norm is first
    np.testing.assert_allclose(wf.volts(), first * wf.gain_v)


@pytest.fixture
def session(qtbot, tmp_path):
    s = Session.open("sim", runs_dir=tmp_path / "runs")  # wall clock, as the GUI runs
    assert s.connected, s.message
    yield s
    s.shutdown()


def test_the_gui_thread_validates_drives_without_synthesizing(qtbot, session, monkeypatch):
    on_gui, on_workers = [], []
    original = waveform_module.synthesize

    def watched(*args, **kwargs):
        if threading.current_thread() is threading.main_thread():
            on_gui.append(args[2])
            raise AssertionError("synthesis on the GUI thread")
        on_workers.append(args[2])
        return original(*args, **kwargs)

    monkeypatch.setattr(waveform_module, "synthesize", watched)
    drive = DrivePanel(session)
    exp = ExperimentsPanel(session)
    z = ZPanel(session)
    for w in (drive, exp, z):
        qtbot.addWidget(w)
    # typing into the Drive panel: every keystroke's check designs the drive
    drive.mode.setCurrentIndex(drive.mode.findData("biharmonic"))
    for key, text in (("n_samples", "1000000"), ("B", "2"), ("drive_v", "0.03")):
        drive.f[key].set_text(text)
        drive.form.revalidate()
    assert drive.design is not None and not drive.design.waveform.samples_ready
    drive.mode.setCurrentIndex(drive.mode.findData("trajectory"))
    assert drive.design is not None and not drive.design.waveform.samples_ready
    drive.mode.setCurrentIndex(drive.mode.findData("biharmonic"))
    # the procedures' checks (the tune designs its sweep drive), then the Z loop starts
    exp.choice.setCurrentIndex(exp.choice.findData("tune"))
    assert exp.start_button.isEnabled(), exp.form_error.text()
    z.start_loop()
    qtbot.waitUntil(lambda: session.zloop is not None and session.zloop.ticks >= 3, timeout=30000)
    # a job ends (the drive load, which synthesizes on its worker): the forms check again
    drive.load_next()
    qtbot.waitUntil(lambda: not drive.loading, timeout=30000)
    assert session.rig.generator.is_running()
    drive.form.revalidate()
    exp.choice.setCurrentIndex(exp.choice.findData("freqresp"))
    exp.choice.setCurrentIndex(exp.choice.findData("tune"))
    z.stop_loop(force=True)
    assert on_gui == []
    assert 1_000_000 in on_workers


def test_session_open_warms_up_the_plant_kernels_on_a_spare_rig(qtbot, tmp_path):
    from afm_lab.sim.physics import stream_kernel

    s = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    try:
        assert s.connected, s.message
        assert stream_kernel.integrate_stream.signatures  # loaded before any panel exists
        before_s = s.rig.clock.now()
        took_s = warm_up_plant_kernels(s.rig)
        assert took_s > 0
        assert s.rig.clock.now() == before_s  # the session's own rig is not touched
        assert not s.rig.generator.is_running()
    finally:
        s.shutdown()
    assert warm_up_plant_kernels(object()) == 0.0  # no plant: nothing to load
