"""The DAQ never waits for the digitizer: a record is integrated in chunks with the plant
lock handed over between them; DAQ reads during a record return the error signal as of
the latest integrated instant; DAQ writes made while the plant lags the clock are applied
at their clock time inside the record; the virtual clock stays deterministic.

No wall-time assertions: ordering is shown with events (a chunk listener that holds the
integrating thread until the read is done) and by where the integration stood."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from afm_lab.clock import VirtualClock, WallClock
from afm_lab.fgen_script import parse_script
from afm_lab.instruments.sim_daq import SimDaq
from afm_lab.instruments.sim_scope import SimScope
from afm_lab.sim.plant.fgen_player import FgenPlayer
from afm_lab.sim.plant.lock import PlantLock
from afm_lab.sim.plant.capture import CAPTURE_CHUNK_S
from afm_lab.sim.plant.config import VirtualAFMConfig
from afm_lab.sim.plant.virtual_afm import VirtualAFM

GEN_FS = 100e6
DIG_FS = 25e6
CHUNK = int(round(CAPTURE_CHUNK_S * DIG_FS))  # digitizer samples per chunk


class HandClock:
    """A non-virtual clock (the wall-clock code paths) whose time the test sets."""

    is_virtual = False

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t_s: float) -> None:
        self.t = max(self.t, t_s)

    def sleep(self, dt_s: float) -> None:
        self.t += max(dt_s, 0.0)

    def advance(self, dt_s: float) -> float:
        self.sleep(dt_s)
        return self.t


_PLANTS: list[VirtualAFM] = []


@pytest.fixture(autouse=True)
def _stop_pacers():
    """Wall-clock plants run a pacer thread: stop every one a test made."""
    yield
    while _PLANTS:
        _PLANTS.pop().close()


def _engaged(clock) -> tuple[VirtualAFM, SimDaq, SimScope]:
    # The hand-set clock tests the lazy (pacer-less) wall-clock paths: no pacer thread
    # integrating behind the test's back.
    plant = VirtualAFM(VirtualAFMConfig(), clock, pacer=False if isinstance(clock, HandClock) else None)
    _PLANTS.append(plant)
    k = np.arange(100_000)
    wave = {"A": np.cos(2 * np.pi * 295 * k / k.size)}
    script = parse_script("script s\nrepeat forever\ngenerate A\nend repeat\nend script")
    plant.start_generation(FgenPlayer(script, wave), GEN_FS, 0.025)
    clock.sleep(0.005)
    plant.engage(0.8 * plant.free_amplitude_nm)
    plant.error_setpoint_v = plant.rms_amplitude_v()
    scope = SimScope(plant=plant)
    return plant, SimDaq(plant=plant), scope


def _fetch_in_thread(scope: SimScope, n: int) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def run():
        try:
            out["volts"] = scope.fetch(0, n, timeout_s=60.0)
        except BaseException as exc:  # surfaced by the test
            out["error"] = exc

    th = threading.Thread(target=run, daemon=True)
    return th, out


@pytest.mark.parametrize("clock_kind", ["virtual", "wall"])
def test_a_daq_read_during_a_record_returns_before_the_record_is_computed(clock_kind):
    """A record is being integrated by another thread (the first chunk is done and that
    thread holds the plant lock): a DAQ read and write return at once, the read with
    the error as of the latest integrated instant, the write queued for its time."""
    clock = VirtualClock() if clock_kind == "virtual" else WallClock()
    plant, daq, scope = _engaged(clock)
    n = 8 * CHUNK
    scope.configure_horizontal(DIG_FS, n)
    first_chunk, read_done = threading.Event(), threading.Event()
    seen = {}

    def on_chunk(cap):
        if not first_chunk.is_set():
            # The integrating thread holds the plant (as if preempted mid-chunk) until
            # the read is done: the DAQ side must not need the lock meanwhile.
            with plant.lock:
                first_chunk.set()
                seen["read_while_locked"] = read_done.wait(10.0)

    plant.on_capture_chunk = on_chunk
    scope.initiate()
    cap = scope._capture
    th, out = _fetch_in_thread(scope, n)
    th.start()
    assert first_chunk.wait(30.0)
    value = daq.read("ai0")
    seen.update(computed=cap.computed, plant_t=plant.time_s, clock_t=clock.now())
    daq.write("ao0", 1e-4)  # queued: the plant is behind the clock
    seen["queued_z"] = plant.z_command_v
    read_done.set()
    th.join(60.0)
    assert "error" not in out and out["volts"].shape == (n,)
    # The read came back with the record one chunk in, not computed: it did not wait
    # for the record, nor integrate it; its value is the error at the latest instant.
    assert CHUNK <= seen["computed"] < n
    assert seen["plant_t"] < cap.t_end_s and seen["plant_t"] < seen["clock_t"]
    assert np.isfinite(value) and abs(value) < 0.1
    assert seen["queued_z"] == 1e-4  # the command the DAQ outputs, applied later
    assert seen["read_while_locked"]
    assert cap.complete and plant.z_command_v == 1e-4


def test_a_read_waiting_for_the_lock_gets_in_at_the_next_chunk_end():
    """No listener holding the integrator: a read issued while a long record is being
    computed waits at most until a chunk ends (the lock is handed over), so it returns
    while most of the record is still to be computed."""
    plant, daq, scope = _engaged(VirtualClock())
    n = 40 * CHUNK
    scope.configure_horizontal(DIG_FS, n)
    started = threading.Event()
    plant.on_capture_chunk = lambda cap: started.set()
    scope.initiate()
    cap = scope._capture
    th, out = _fetch_in_thread(scope, n)
    th.start()
    assert started.wait(30.0)
    daq.read("ai0")
    computed_at_return = cap.computed
    th.join(60.0)
    assert "error" not in out
    assert computed_at_return < n // 2


def test_a_z_write_while_the_plant_lags_lands_exactly_at_its_clock_time_in_the_record():
    """Wall-clock code path (a non-virtual clock the test sets): the DAQ side finishes at
    most one chunk per call, a write made 2.5 ms into the record while the plant is 1 ms
    in is queued and applied at 2.5 ms exactly: the record is identical to the one where
    the write happened with the plant up to date (virtual clock)."""
    n = 100_000  # 4 ms
    k_step = int(round(2.5e-3 * DIG_FS))  # sample 62 500
    lagging, daq_l, scope_l = _engaged(HandClock())
    t0 = lagging.clock.now()
    scope_l.configure_horizontal(DIG_FS, n)
    scope_l.initiate()
    cap = scope_l._capture
    lagging.clock.t = t0 + 2.5e-3
    daq_l.write("ao0", 5e-3)  # 2 nm closer
    assert cap.computed in (CHUNK, CHUNK + 1)  # one chunk of work, no more
    assert lagging.time_s < lagging.clock.now()
    assert lagging.z_command_v == 5e-3
    daq_l.read("ai0")
    assert cap.computed in (2 * CHUNK, 2 * CHUNK + 1)
    assert lagging.time_s < t0 + 2.5e-3
    lagging.clock.t = cap.t_end_s  # the window is over: the fetch integrates the rest
    rec_lagging = scope_l.fetch(0, n)
    assert lagging.z_command_v == 5e-3 and lagging.time_s >= cap.sample_time_s(n - 1)

    def reference(step: bool) -> np.ndarray:
        plant, daq, scope = _engaged(VirtualClock())
        assert plant.clock.now() == t0
        scope.configure_horizontal(DIG_FS, n)
        scope.initiate()
        if step:
            plant.clock.advance(2.5e-3)
            daq.write("ao0", 5e-3)
        return scope.fetch(0, n)

    rec_now = reference(step=True)
    assert np.array_equal(rec_lagging, rec_now)  # exact, not within a chunk
    no_step = reference(step=False)
    diff = np.abs(rec_lagging - no_step)
    assert diff[:k_step].max() < 1e-12
    first = int(np.argmax(diff > 1e-9))
    assert k_step <= first < k_step + 85  # within the first cycle after the step
    assert diff[-5000:].max() > 1e-3  # and it moves the orbit


def test_the_virtual_clock_plant_is_deterministic_and_chunking_does_not_depend_on_syncs():
    def run(sync_every_s: float | None) -> tuple[np.ndarray, float, float]:
        plant, daq, scope = _engaged(VirtualClock())
        n = 150_000  # 6 ms, 6 chunks
        scope.configure_horizontal(DIG_FS, n)
        scope.initiate()
        errors = []
        if sync_every_s is not None:
            for _ in range(int(round(2.2e-3 / sync_every_s))):
                plant.clock.advance(sync_every_s)
                plant.sync()
        else:
            plant.clock.advance(2.2e-3)
        errors.append(daq.read("ai0"))
        daq.write("ao0", -3e-3)
        return scope.fetch(0, n), errors[0], daq.read("ai0")

    a, b = run(None), run(None)
    assert np.array_equal(a[0], b[0]) and a[1:] == b[1:]
    # The same, integrated in many syncs: the chunk ends do not move, only the syncs' own
    # partial RK4 steps differ (2e-5 of full scale in tapping, as before chunking).
    c = run(0.275e-3)
    scale = np.abs(a[0]).max()
    assert np.allclose(a[0], c[0], rtol=0, atol=5e-5 * scale)
    assert a[1] == pytest.approx(c[1], abs=5e-5 * scale) and a[2] == pytest.approx(c[2], abs=5e-5 * scale)


def test_a_wall_clock_daq_call_does_at_most_one_chunk_of_an_unfetched_record():
    plant, daq, scope = _engaged(HandClock())
    n = 10 * CHUNK
    scope.configure_horizontal(DIG_FS, n)
    scope.initiate()
    cap = scope._capture
    plant.clock.t = cap.t_end_s + 0.05  # nobody fetches; the loop keeps reading
    for k in range(1, 4):
        daq.read("ai0")
        assert k * CHUNK <= cap.computed <= k * CHUNK + 1
    # A digitizer-side call integrates everything (it is the digitizer's thread).
    assert scope.acquisition_status() == "complete"
    assert plant.time_s == plant.clock.now()
    daq.read("ai0")  # nothing pending: up to now
    assert plant.time_s == plant.clock.now()


def test_plant_lock_is_reentrant_and_hands_over_only_when_held_once():
    lock = PlantLock()
    with lock:
        assert lock.held_once()
        with lock:
            assert not lock.held_once()
            with pytest.raises(RuntimeError):
                lock.hand_over()
        got = []
        waiter = threading.Thread(target=lambda: (lock.acquire(), got.append(1), lock.release()))
        waiter.start()
        while lock._waiting == 0:
            threading.Event().wait(1e-4)
        lock.hand_over()  # the waiter takes the lock before this thread gets it back
        assert got == [1]
    waiter.join(30.0)
    with pytest.raises(RuntimeError):
        lock.release()


def test_a_wall_clock_fetch_integrates_the_record_while_it_is_acquired():
    """On a non-virtual clock the fetch integrates what has been acquired so far while it
    waits (the digitizer's thread pays for the record): the plant follows the clock
    during the window, and the record matches the virtual-clock one (the syncs' partial
    steps aside)."""
    plant, _daq, scope = _engaged(HandClock())
    n = 5 * CHUNK
    scope.configure_horizontal(DIG_FS, n)
    scope.initiate()
    cap = scope._capture
    seen = []
    clock = plant.clock
    sleep = clock.sleep

    def sleep_and_note(dt_s):  # the fetch sleeps only when it has caught up
        seen.append((cap.computed, clock.now()))
        sleep(dt_s)

    clock.sleep = sleep_and_note
    volts = scope.fetch(0, n)
    # Each time the fetch waited, every sample acquired so far was already integrated:
    # the record is computed while it is acquired, not after the window ends.
    assert len(seen) >= 4
    for computed, t in seen:
        acquired = min(n, int(np.floor((t - cap.t0_s) * DIG_FS + 1e-6)) + 1)
        assert abs(computed - acquired) <= 1
    assert seen[-1][0] > 3 * CHUNK
    ref_plant, _d, ref_scope = _engaged(VirtualClock())
    ref_scope.configure_horizontal(DIG_FS, n)
    ref_scope.initiate()
    ref = ref_scope.fetch(0, n)
    assert np.allclose(volts, ref, rtol=0, atol=5e-5 * np.abs(ref).max())


def test_a_generator_stop_while_a_record_is_integrated_elsewhere_lands_at_its_clock_time(monkeypatch):
    """STOP never waits for a record: a generator stop requested while another thread
    integrates a digitizer window is queued with its clock time (no lock taken) and the
    integration switches the drive off exactly there: the record equals the one where the
    stop happened with the plant up to date."""
    n = 100_000  # 4 ms
    lagging, _daq, scope_l = _engaged(HandClock())
    t0 = lagging.clock.now()
    scope_l.configure_horizontal(DIG_FS, n)
    scope_l.initiate()
    cap = scope_l._capture
    lagging.clock.t = t0 + 1.5e-3
    monkeypatch.setattr(lagging, "_record_in_progress_elsewhere", lambda: True)
    computed_before = cap.computed
    lagging.stop_generation()
    assert cap.computed == computed_before  # nothing integrated, no lock waited for
    assert not lagging.generating  # the request counts at once
    monkeypatch.undo()
    lagging.clock.t = cap.t_end_s
    rec_lagging = scope_l.fetch(0, n)
    assert lagging._stepper.gen is None

    plant, _d, scope = _engaged(VirtualClock())
    scope.configure_horizontal(DIG_FS, n)
    scope.initiate()
    plant.clock.advance(1.5e-3)
    plant.stop_generation()
    assert np.array_equal(rec_lagging, scope.fetch(0, n))
