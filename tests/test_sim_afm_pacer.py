"""The plant pacer (wall clock): a thread keeps the virtual AFM integrated up to real
time, so the DAQ's read and write never take the plant lock nor integrate; the plant
says how far behind real time it is; the pacer ends with the rig. Also: the record
path's piecewise numpy work is bit-identical to one whole-array call.

No wall-time assertions: waits are bounded joins, and lag values are checked on a clock
the test sets."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from test_sim_afm_concurrency import HandClock

from afm_lab.clock import VirtualClock, WallClock
from afm_lab.fgen_script import parse_script
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.instruments.sim_daq import SimDaq
from afm_lab.sim.plant.capture import PHOTODIODE_CHANNEL, Capture
from afm_lab.sim.plant.config import VirtualAFMConfig
from afm_lab.sim.plant.fgen_player import FgenPlayer
from afm_lab.sim.plant.quantize import DIGITIZE_PIECE, digitize_v
from afm_lab.sim.plant.virtual_afm import KEEPING_UP_LAG_S, PACER_THREAD_NAME, VirtualAFM

STATUS_KEYS = {"plant_time_s", "lag_s", "lag_max_s", "keeping_up", "pacer_running"}


@pytest.fixture
def closing():
    """Plants and rigs a test makes, closed afterwards (no pacer thread leaks)."""
    made: list = []
    yield made
    for obj in reversed(made):
        obj.close()


def _engaged(clock, pacer: bool | None) -> VirtualAFM:
    plant = VirtualAFM(VirtualAFMConfig(), clock, pacer=pacer)
    k = np.arange(100_000)
    script = parse_script("script s\nrepeat forever\ngenerate A\nend repeat\nend script")
    plant.start_generation(FgenPlayer(script, {"A": np.cos(2 * np.pi * 295 * k / k.size)}), 100e6, 0.025)
    clock.sleep(0.005)
    plant.engage(0.8 * plant.free_amplitude_nm)
    plant.error_setpoint_v = plant.rms_amplitude_v()
    return plant


def _pacers() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == PACER_THREAD_NAME]


def test_a_wall_clock_daq_read_and_write_return_while_another_thread_holds_the_plant_lock(closing):
    rig = build_sim_rig(clock=WallClock())
    closing.append(rig)
    assert rig.plant.pacer_running
    out: dict = {}

    def daq_calls():
        out["read"] = rig.daq.read("ai0")
        rig.daq.write("ao0", 1e-3)
        out["z"] = rig.daq.output_v("ao0")

    with rig.plant.lock:  # as a record's integration or a waveform write would
        th = threading.Thread(target=daq_calls, daemon=True)
        th.start()
        th.join(30.0)
        finished = not th.is_alive()
    th.join(30.0)
    assert finished  # returned while the lock was still held: it never waited for it
    assert np.isfinite(out["read"])
    assert out["z"] == pytest.approx(1e-3, abs=1e-6)  # the written command, queued


def test_the_pacer_keeps_the_plant_integrated_without_any_call(closing):
    rig = build_sim_rig(clock=WallClock())
    closing.append(rig)
    t0 = rig.plant.realtime_status()["plant_time_s"]
    done = threading.Event()
    for _ in range(3000):  # bounded: the pacer moves plant time on by itself
        if rig.plant.realtime_status()["plant_time_s"] > t0:
            done.set()
            break
        done.wait(1e-3)
    assert done.is_set()


def test_a_z_command_written_while_the_plant_lags_is_applied_at_its_clock_time(closing):
    """The pacer is blocked (the test holds the lock): the write is queued with its clock
    time and the integration applies it exactly there: the plant then equals one where
    the write happened with the plant up to date (virtual clock)."""
    clock = HandClock()
    lagging = _engaged(clock, pacer=False)
    closing.append(lagging)
    lagging.start_pacer()  # the clock has not moved since set-up: nothing to integrate
    daq = SimDaq(plant=lagging)
    closing.append(daq)
    t0 = clock.now()
    with lagging.lock:
        clock.t = t0 + 2.5e-3
        daq.write("ao0", 5e-3)
        assert lagging.time_s == t0  # nothing integrated by the write
        assert lagging.z_command_v == pytest.approx(5e-3, abs=1e-6)
        assert lagging.realtime_status()["lag_s"] == pytest.approx(2.5e-3, abs=1e-12)
    clock.t = t0 + 5e-3
    lagging.sync()

    def reference(step: bool) -> VirtualAFM:
        plant = _engaged(VirtualClock(), pacer=None)
        assert plant.clock.now() == t0
        ref_daq = SimDaq(plant=plant)
        plant.clock.advance(2.5e-3)
        if step:
            ref_daq.write("ao0", 5e-3)
        plant.clock.advance(2.5e-3)
        plant.sync()
        return plant

    stepped, unstepped = reference(True), reference(False)
    assert lagging.deflection_nm() == stepped.deflection_nm()
    assert lagging.z_extension_nm() == stepped.z_extension_nm()
    assert lagging.rms_amplitude_v() == stepped.rms_amplitude_v()
    assert lagging.z_extension_nm() != unstepped.z_extension_nm()


def test_realtime_status_on_a_virtual_clock_has_no_lag():
    plant = VirtualAFM(VirtualAFMConfig(), VirtualClock())
    plant.clock.advance(0.01)
    plant.sync()
    status = plant.realtime_status()
    assert set(status) == STATUS_KEYS
    assert status["plant_time_s"] == plant.time_s
    assert status["lag_s"] == 0.0 and status["lag_max_s"] == 0.0
    assert status["keeping_up"] is True and status["pacer_running"] is False
    rig = build_sim_rig()
    assert rig.plant_lag_s() == 0.0
    rig.close()


def test_realtime_status_reports_the_lag_while_the_pacer_is_blocked(closing):
    clock = HandClock()
    plant = VirtualAFM(VirtualAFMConfig(), clock)
    closing.append(plant)
    assert plant.pacer_running
    with plant.lock:  # the pacer cannot integrate
        clock.t = 1.5 * KEEPING_UP_LAG_S
        status = plant.realtime_status()
        assert status["lag_s"] == pytest.approx(1.5 * KEEPING_UP_LAG_S, abs=1e-12)
        assert status["lag_max_s"] >= status["lag_s"]
        assert status["keeping_up"] is False and status["pacer_running"] is True
    plant.sync()
    status = plant.realtime_status()
    assert status["lag_s"] == 0.0 and status["keeping_up"] is True
    assert status["lag_max_s"] >= 1.5 * KEEPING_UP_LAG_S  # the largest since the plant was built


def test_a_wall_clock_rig_reports_a_positive_lag_and_a_hardware_rig_none(closing):
    rig = build_sim_rig(clock=WallClock())
    closing.append(rig)
    with rig.plant.lock:
        start = rig.clock.now()
        while rig.clock.now() <= start:
            threading.Event().wait(1e-4)
        lag = rig.plant_lag_s()
    assert lag is not None and lag > 0.0
    rig.plant = None  # what a hardware rig has
    assert rig.plant_lag_s() is None


def test_the_pacer_thread_ends_when_the_rig_closes_and_restarts_for_a_new_instrument():
    before = set(_pacers())
    rig = build_sim_rig(clock=WallClock())
    mine = [t for t in _pacers() if t not in before]
    assert len(mine) == 1 and mine[0].daemon
    rig.close()
    assert not mine[0].is_alive()
    assert not rig.plant.pacer_running
    rig.plant.close()  # idempotent
    daq = SimDaq(plant=rig.plant)  # a new session on the same plant
    assert rig.plant.pacer_running
    daq.close()
    daq.close()
    assert not rig.plant.pacer_running
    assert set(_pacers()) <= before


def test_a_virtual_clock_plant_has_no_pacer():
    before = set(_pacers())
    rig = build_sim_rig()
    assert not rig.plant.pacer_running and set(_pacers()) <= before
    rig.close()


@pytest.mark.parametrize("quantize", [True, False])
@pytest.mark.parametrize("offset_v, range_vpp, bits", [(0.0, 4.0, 14), (0.3, 1.0, 8)])
def test_piecewise_digitize_is_bit_identical_to_the_whole_record_formula(quantize, offset_v, range_vpp, bits):
    rng = np.random.default_rng(1234)
    volts = rng.normal(offset_v, 0.6 * range_vpp, 3 * DIGITIZE_PIECE + 123)
    lo, hi = offset_v - range_vpp / 2, offset_v + range_vpp / 2
    expected = np.clip(volts, lo, hi)
    if quantize:
        lsb = range_vpp / 2**bits
        expected = lo + np.clip(np.round((expected - lo) / lsb), 0, 2**bits - 1) * lsb
    got = digitize_v(volts, offset_v, range_vpp, bits, quantize)
    assert got.dtype == expected.dtype and np.array_equal(got, expected)
    assert not np.shares_memory(got, volts)


def test_piecewise_capture_conversion_is_bit_identical_to_one_filter_call():
    from scipy.signal import lfilter

    rng = np.random.default_rng(99)
    n = 2 * (1 << 16) + 777
    noise = 1e-3 * rng.standard_normal(n)
    cap = Capture(0.0, 25e6, n, PHOTODIODE_CHANNEL, noise.copy(), 2e6)
    cap.x_norm[:] = rng.standard_normal(n)
    for computed in (1000, 90_000, n):  # conversions as the integration advances
        cap.computed = computed
        cap.convert(0.7, 1.0)
    seg = cap.x_norm * 0.7
    a = np.exp(-2.0 * np.pi * 2e6 / 25e6)
    b_coef, a_coef = np.array([1.0 - a]), np.array([1.0, -a])
    expected, _ = lfilter(b_coef, a_coef, seg, zi=np.array([seg[0] * a]))
    assert cap.complete and np.array_equal(cap.volts, expected + noise)
