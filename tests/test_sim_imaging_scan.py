"""Raster scans on the envelope plant model (sim/imaging/raster.py scan_image with
models_envelope.EnvelopeModel): a grating's height and pitch, trace/retrace against
line rate, parachuting on down-steps, cancelling, the feedback's sign, material
contrast and Z saturation. Small images (a few lines of 64-256 pixels), all
deterministic."""

import numpy as np
import pytest

from afm_lab.analysis.ground_truth import edge_mask
from afm_lab.analysis.images import trace_retrace_rms
from afm_lab.errors import InputError
from afm_lab.sim.imaging import response
from afm_lab.sim.imaging.models import Z_RANGE_NM
from afm_lab.sim.imaging.models_envelope import MIN_SETPOINT_FRACTION, EnvelopeModel
from afm_lab.sim.imaging.raster import make_model, scan_image
from afm_lab.sim.imaging.samples import ArraySample, Grating
from afm_lab.sim.imaging.settings import ScanEntries
from afm_lab.sim.physics.params import THESIS_MODEL

#: A slow scan reproduces the grating's step height within this fraction...
STEP_HEIGHT_TOL = 0.02
#: ...and its pitch within this many pixels.
PITCH_TOL_PX = 1


@pytest.fixture(scope="module", autouse=True)
def _cache_in_tmp(tmp_path_factory):
    """The surfaces' disk cache in a temporary folder, not the user's."""
    mp = pytest.MonkeyPatch()
    mp.setenv(response.CACHE_ENV, str(tmp_path_factory.mktemp("surface-cache")))
    yield
    mp.undo()


def _entries(**changes) -> ScanEntries:
    base = dict(size_um=4.0, pixels=128, lines=1, line_rate_hz=1.0)
    base.update(changes)
    return ScanEntries(**base)


def test_make_model_dispatches_to_the_envelope_model():
    m = make_model(_entries())
    assert isinstance(m, EnvelopeModel) and m.name == "envelope"
    assert m.free_amplitude_nm == pytest.approx(THESIS_MODEL.free_amplitude_nm, rel=1e-9)
    assert m.setpoint_nm == pytest.approx(0.8 * m.free_amplitude_nm)
    # Whole drive periods per tick, nearest the feedback rate (294.9 kHz / 50 kHz -> 6).
    assert m.periods_per_tick == 6 and m.tick_s == pytest.approx(6 / 294.9e3)


def test_slow_scan_reproduces_the_grating_height_and_pitch():
    g = Grating(step_height_nm=20.0, pitch_um=1.0, duty_cycle=0.5, edge_width_um=0.02)
    r = scan_image(g, _entries(lines=2, line_rate_hz=0.25))
    assert r.complete and r.model == "envelope"
    h = r.image("height", "trace")
    t = r.truth_nm
    away = ~edge_mask(t)
    top = h[away & (t > 0.9 * g.step_height_nm)].mean()
    trench = h[away & (t < 0.1 * g.step_height_nm)].mean()
    assert top - trench == pytest.approx(g.step_height_nm, rel=STEP_HEIGHT_TOL)
    # Pitch: the first peak of the line's autocorrelation (32 px = 1 um at 4 um / 128 px).
    line = h[0] - h[0].mean()
    ac = np.correlate(line, line, mode="full")[line.size - 1:]
    lag = 8 + int(np.argmax(ac[8:line.size // 2 + 8]))
    expected_px = g.pitch_um / (r.entries.size_um / r.entries.pixels)
    assert abs(lag - expected_px) <= PITCH_TOL_PX
    assert r.extra["z_saturated_ticks"] == 0


def test_trace_and_retrace_converge_as_the_line_rate_falls():
    g = Grating()
    rms = []
    for rate in (4.0, 1.0, 0.25):
        r = scan_image(g, _entries(size_um=2.0, pixels=64, lines=2, line_rate_hz=rate))
        rms.append(trace_retrace_rms(r.image("height", "trace"), r.image("height", "retrace"))[0])
    assert rms[0] > rms[1] > rms[2], rms
    assert rms[2] < 0.2  # nm: the slow scan's two directions agree closely


def _edge_errors(r) -> tuple[float, float]:
    """Mean |height - truth| (nm) over the half period after each up-step and each
    down-step of the trace (x increasing)."""
    h = r.image("height", "trace")[0]
    t = r.truth_nm[0]
    err = np.abs(h - t)
    d = np.diff(t)
    w = 32  # half a period at 4 um / 256 px and a 1 um pitch
    ups = [j + 1 for j in np.nonzero(d > 10.0)[0] if j + 1 + w <= t.size]
    downs = [j + 1 for j in np.nonzero(d < -10.0)[0] if j + 1 + w <= t.size]
    assert ups and downs
    return float(np.mean([err[j:j + w].mean() for j in ups])), float(np.mean([err[j:j + w].mean() for j in downs]))


def test_weak_feedback_parachutes_on_down_steps():
    """Off a down-step the amplitude can rise only to the free amplitude, so the error
    that drives Z down is at most (1 - setpoint) A_free while an up-step gives up to the
    setpoint: with too little gain the tip parachutes down. The down-step error rises as
    the gain falls and exceeds the up-step error."""
    g = Grating(edge_width_um=0.0)
    ups, downs = [], []
    for ki in (3000.0, 1000.0, 300.0):
        up, down = _edge_errors(scan_image(g, _entries(pixels=256, kp=0.0, ki_per_s=ki)))
        ups.append(up)
        downs.append(down)
    assert downs[0] < downs[1] < downs[2], downs
    assert all(dn > 1.5 * up for up, dn in zip(ups, downs)), (ups, downs)


def test_cancelled_mid_scan_keeps_the_lines_done():
    done = []
    r = scan_image(Grating(), _entries(pixels=64, lines=4), on_line=lambda i, res: done.append(i),
                   cancelled=lambda: len(done) >= 2)
    assert not r.complete and r.lines_done == 2 and done == [0, 1]
    for name, img in r.images.items():
        assert np.all(np.isfinite(img[:2])), name
        assert np.all(np.isnan(img[2:])), name


def test_a_rising_surface_makes_z_rise():
    """The PI's sign: over a surface that rises, Z rises with it (and the other way)."""
    model = make_model(_entries())
    state = model.engage(100.0)
    z0 = state.values[0]
    n = 4000
    z, amp, _ = model.run_path(np.full(n, 110.0), np.zeros(n, np.int8), state)
    assert z[-1] - z0 == pytest.approx(10.0, abs=0.05)
    assert amp[0] < model.setpoint_nm  # the tip taps harder first
    z, _, _ = model.run_path(np.full(n, 95.0), np.zeros(n, np.int8), state)
    assert z[-1] - z0 == pytest.approx(-5.0, abs=0.05)
    # Over a ramp the height image follows the truth up.
    ramp = np.tile(np.linspace(0.0, 30.0, 64), (2, 1))
    r = scan_image(ArraySample(ramp, 2.0, 2.0), _entries(size_um=2.0, pixels=64, line_rate_hz=0.5))
    h = r.image("height", "trace")[0]
    assert np.polyfit(r.x_um, h, 1)[0] == pytest.approx(15.0, rel=0.02)  # nm per um


def _two_materials(b: float) -> tuple[float, float]:
    """Phase (deg) over material 0 and material 1 of a flat sample (E 70 / 10 GPa), and
    the apparent height step between them (nm)."""
    h = np.zeros((2, 64))
    m = np.zeros((2, 64), dtype=np.int8)
    m[:, 32:] = 1
    s = ArraySample(h, 2.0, 2.0, materials=m, second_modulus_gpa=10.0)
    r = scan_image(s, _entries(size_um=2.0, pixels=64, B=b))
    p = r.image("phase", "trace")[0]
    hh = r.image("height", "trace")[0]
    return float(p[40:60].mean() - p[5:25].mean()), float(hh[40:60].mean() - hh[5:25].mean())


def test_material_contrast_on_a_flat_sample():
    """With a bi-harmonic drive the second harmonic's work depends on the contact, so a
    softer region changes the phase at the same amplitude. With a single harmonic the
    energy balance of a conservative force (DMT) fixes the phase by the amplitude
    alone: no steady phase contrast, only an apparent height step (the softer sample
    is indented more)."""
    dphase_bi, _ = _two_materials(10.0)
    dphase_single, dheight_single = _two_materials(0.0)
    assert abs(dphase_bi) > 0.03
    assert abs(dphase_bi) > 20 * abs(dphase_single)
    assert abs(dphase_single) < 0.005
    assert abs(dheight_single) > 0.1


def test_z_at_its_range_is_counted():
    """A feature taller than the Z range: Z saturates, and the result says how often."""
    h = np.zeros((2, 64))
    h[:, 32:] = Z_RANGE_NM[1] + 200.0
    r = scan_image(ArraySample(h, 2.0, 2.0), _entries(size_um=2.0, pixels=64))
    assert r.extra["z_saturated_ticks"] > 0
    assert r.extra["z_range_nm"] == list(Z_RANGE_NM)
    assert np.nanmax(r.image("height", "trace")) <= Z_RANGE_NM[1]


def test_setpoint_below_the_surface_is_refused():
    with pytest.raises(InputError, match="setpoint_fraction"):
        make_model(_entries(setpoint_fraction=MIN_SETPOINT_FRACTION / 2))


def test_the_amplitude_relaxes_with_the_resonator_time_constant():
    """Feedback off (kp = ki = 0, Z held): after a 2 nm rise of the surface the amplitude
    moves toward the surface's new steady value as exp(-t / tau_A), tau_A = 2Q / omega0."""
    model = make_model(_entries(kp=0.0, ki_per_s=0.0))
    assert model.tau_a_s == pytest.approx(2 * THESIS_MODEL.q / (2 * np.pi * 294.9e3))
    state = model.engage(50.0)
    n = 40
    z, amp, _ = model.run_path(np.full(n, 52.0), np.zeros(n, np.int8), state)
    assert np.all(z == z[0])
    a_ss = float(model.surfaces[0].amplitude_at((z[0] - 52.0) / model.a0_nm)) * model.a0_nm
    t = model.tick_s * np.arange(1, n + 1)
    expected = a_ss + (model.setpoint_nm - a_ss) * np.exp(-t / model.tau_a_s)
    np.testing.assert_allclose(amp, expected, rtol=0, atol=1e-9)


def test_a_trajectory_shaped_drive_scans_and_its_free_response_is_eq_18():
    """``gamma`` gives the trajectory-shaped drive: its free linear response is eq. 18
    with K = 1 (x A0), its second harmonic about 3 gamma Q; a scan with it runs."""
    import math

    from afm_lab.sim.physics.drives import trajectory_drive, valley_trajectory_terms
    from afm_lab.sim.physics.linear import transfer_norm

    q, beta, gamma = THESIS_MODEL.q, 1.0, 0.1
    drive = trajectory_drive(gamma, beta, q)
    want = {n: a * complex(math.cos(p), math.sin(p)) for n, a, p in valley_trajectory_terms(1.0, gamma)}
    for n, a, p in drive.harmonics:
        x = a * complex(math.cos(p), math.sin(p)) / q * complex(transfer_norm(n * beta, q))
        assert abs(x - want[n]) < 1e-12
    assert abs(drive.b - 3 * gamma * q) / (3 * gamma * q) < 1e-3
    result = scan_image(Grating(), ScanEntries(pixels=16, lines=2, line_rate_hz=4.0, gamma=gamma))
    assert result.complete and np.all(np.isfinite(result.image("height")))


def test_gamma_and_b_together_are_refused():
    with pytest.raises(InputError) as err:
        scan_image(Grating(), ScanEntries(pixels=16, lines=2, gamma=0.1, B=5.0))
    assert err.value.field == "gamma"
