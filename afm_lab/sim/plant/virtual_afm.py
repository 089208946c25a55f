"""The virtual AFM: a cantilever driven by the simulated generator's actual sample stream,
a Z piezo chain, a sample surface, a photodiode and the Nanoscope RMS error signal.

The plant integrates up to ``clock.now()`` whenever an instrument reads or writes it
(``sync()``), under one re-entrant lock (``PlantLock``), so any number of threads may
share it. On a wall clock a pacer thread (``start_pacer``, named ``PACER_THREAD_NAME``)
also keeps it integrated up to real time, and the DAQ side (``daq_error_signal_v``,
``set_z_command_v``) then never takes the lock nor integrates: a read answers from the
state published by the latest integration, a write is queued with its clock time and
applied exactly there (microseconds, whatever holds the lock). ``realtime_status()``
says how far the plant is behind real time. Without a pacer (a virtual clock; tests of
the lazy wall-clock paths) the rules below apply. Time stepping (lazy, multi-rate, with the approximations it makes)
is documented in ``afm_lab.sim.plant.stepping``: digitizer windows are integrated step by
step, everything else settles the orbit, skips whole drive periods and integrates a tail.

The DAQ never waits for the digitizer (as on the real rig). A digitizer window is
integrated in chunks of ``capture.CAPTURE_CHUNK_S`` of simulated time, and the integrating thread
hands the lock over between two chunks. The DAQ side (``daq_error_signal_v``,
``set_z_command_v``) never integrates a window that another thread is integrating, and
while one does it does not even take the lock (it reads the state published at the
latest chunk end and queues its writes), so a preempted integrating thread cannot stall
it either; otherwise it waits at most one chunk for the lock:

* a read then returns the error signal *as of the latest integrated instant*
  (``time_s``), which may be behind the clock: in wall-clock mode the simulator
  integrating every sample of a 25 MS/s record is slower than real time (about 1.4x), so
  during a capture the plant lags the clock and the error signal is that of the latest
  integrated instant; on a wall clock a DAQ call that finds no other thread integrating
  finishes at most one chunk itself (bounded work, so a window nobody fetches still
  moves on);
* a Z write made while the plant is behind the clock is time-stamped with the clock time
  of the call and applied exactly at that instant when the integration gets there, so a
  digitizer record still integrates every sample of its window, including any Z step
  inside it.

On a ``VirtualClock`` with one thread nothing lags: the DAQ side integrates up to now as
every other call does, so results are deterministic (chunk ends sit at fixed sample
indices on the period-locked step grid, whoever integrates).

Units: the cantilever state is normalized (lengths / A0 = ``model.free_amplitude_nm``,
time * omega0); everything public is in nm, V, s and Hz.
"""

from __future__ import annotations

import bisect
import contextlib
import math
import os
import threading
import weakref

import numpy as np

from afm_lab.clock import VirtualClock
from afm_lab.config.limits import Z_CHAIN
from afm_lab.errors import InputError, InstrumentError
from afm_lab.sim.physics import stream_kernel as sk
from afm_lab.sim.physics.linear import transfer_norm
from afm_lab.sim.plant.capture import DRIVE_MONITOR_CHANNEL, PHOTODIODE_CHANNEL, Capture
from afm_lab.sim.plant.config import DEFAULT_SETTLE_TOL_NORM, SampleSurface, VirtualAFMConfig
from afm_lab.sim.plant.z_bridge import error_from_mean_square
from afm_lab.sim.plant.fgen_player import FgenPlayer
from afm_lab.sim.plant.lock import PlantLock
from afm_lab.sim.plant.stepping import PlantStepper


#: Noise samples drawn (and scaled) per call: no numpy call over a whole record holds the
#: GIL for long, and a concurrent error-signal read waits at most that long for the
#: shared generator.
_NOISE_PIECE = 1 << 16
#: Name of the pacer thread (wall clock: keeps the plant integrated up to real time).
PACER_THREAD_NAME = "plant"
#: How long the pacer sleeps once the plant has caught up with the clock, s. A sync costs
#: about 1 ms of CPU whatever its length (settling the orbit dominates), so the interval
#: trades CPU for how old the DAQ's reading is. Measured idle on the engaged Z-loop rig
#: (loaded 2-core machine): 2 ms -> pacer 26-32 % of a core, lag p50 2.5-3 ms; 5 ms ->
#: 15-17 %, p50 5 ms; 10 ms -> 11 %, p50 8 ms (benchmarks/bench_zloop.py prints both).
PACER_INTERVAL_S = 5e-3
#: Digitizer chunks the pacer integrates per lock session (then it checks whether it is
#: asked to stop, so a close never waits for a whole record).
PACER_CHUNKS = 8
#: The pacer thread's nice value once a Z loop ticks in its own process (``open_z_bridge``):
#: the plant's integration is the heaviest CPU user of the rig's process, and the loop's
#: process must win a core from it at every deadline. (A loop ticking in this process
#: shares the pacer's GIL: a niced pacer preempted while holding it would delay the
#: loop more, so the pacer keeps normal priority then.)
PACER_NICE_BESIDE_LOOP_PROCESS = 10
#: Longest ``stop_pacer`` waits for the pacer thread to end, s.
PACER_JOIN_S = 2.0
#: Lag of the plant behind the clock below which it counts as keeping up with real time, s.
KEEPING_UP_LAG_S = 0.1


def _pace(plant_ref, stop: threading.Event) -> None:
    """The pacer thread's loop: integrate the plant up to now, sleep, again. Holds the
    plant only weakly between rounds (a plant nobody keeps ends its pacer)."""
    niced = False
    while not stop.is_set():
        plant = plant_ref()
        if plant is None:
            return
        if not niced and plant._bridge is not None:
            niced = True
            _lower_this_thread(PACER_NICE_BESIDE_LOOP_PROCESS)
        behind = plant._pace_once()
        del plant
        if not behind:
            stop.wait(PACER_INTERVAL_S)


def _lower_this_thread(nice: int) -> None:
    """Raise the calling thread's nice value to ``nice`` (Linux: per thread; best effort)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):  # not Linux, or not allowed
        pass


class VirtualAFM:
    """The simulated microscope. Its cantilever and time stepping are a ``PlantStepper``
    (``afm_lab.sim.plant.stepping``) it owns and calls under ``lock``.

    Instruments call ``sync()`` (under ``lock``) before every read or write; the DAQ
    uses ``daq_error_signal_v()`` and ``set_z_command_v()``, which never wait for a
    digitizer record (module docstring). Ground truth for tests and reports:
    ``gap_nm()``, ``z_extension_nm()``, ``amplitude_nm()``, ``free_amplitude_nm``,
    ``error_signal_v()``, ``error_setpoint_v`` (settable).

    ``on_capture_chunk``: optional ``callable(capture)`` called after each integrated
    digitizer chunk (not the last) with the lock released (a progress monitor; tests use
    it to act while a record is being computed).
    """

    def __init__(self, config: VirtualAFMConfig | None = None, clock=None, *, pacer: bool | None = None) -> None:
        """``pacer``: run the pacer thread (``start_pacer``); default: on a non-virtual
        clock. Tests of the lazy wall-clock paths pass False."""
        self.config = config if config is not None else VirtualAFMConfig()
        self.clock = clock if clock is not None else VirtualClock()
        self.lock = PlantLock()
        self.on_capture_chunk = None
        self._z_queue: list[tuple[float, float]] = []  # (clock time s, volts), time order
        self._z_lock = threading.Lock()  # guards _z_queue (the DAQ queues without `lock`)
        #: A generator stop requested while another thread integrates a record: (clock
        #: time s, idle sample rate), applied exactly there (guarded by ``_z_lock``).
        self._gen_stop: tuple[float, float | None] | None = None
        #: A digitizer window aborted while another thread integrates it: dropped by that
        #: thread at its next chunk end (an abort never waits for the record).
        self._cancel_cap: Capture | None = None
        self._sync_depths: dict[int, int] = {}  # thread id -> nested full syncs running
        # Ids of the threads integrating, replaced (never mutated) under `lock` so the DAQ
        # side may read it without the lock; and (plant time s, RMS mean square) as of
        # the latest chunk end, published for reads made while another thread integrates.
        self._sync_tids: frozenset[int] = frozenset()
        cfg = self.config
        self._rng = np.random.default_rng(cfg.seed)
        self._q = cfg.q_value
        self._a0_nm = cfg.model.free_amplitude_nm
        t0 = self.clock.now()
        self._z_cmd_v = 0.0
        self._creep_nm = 0.0
        self._creep_t = t0
        self._coarse_nm = 0.0
        self._offset_nm = 0.0  # set_gap_nm adjusts this (test set-up)
        self._drift_rate = cfg.drift_nm_per_s
        self._drift_nm = 0.0
        self._drift_t = t0
        self._surface = cfg.surface
        self._xy_nm = (0.0, 0.0)
        self.error_setpoint_v = cfg.error_setpoint_v
        #: The cantilever, the generation playing, the capture and the plant time.
        self._stepper = PlantStepper(cfg, t0, self._gap_norm_at)
        self._latest: tuple[float, float] = (t0, 0.0)
        #: (playing, queued) waveform names as of the latest integrated instant, published
        #: with ``_latest`` while the pacer runs: the generator's read-back answers from it
        #: without the lock (a GUI thread never waits for, or does, an integration).
        self._player_seen: tuple[str | None, str | None] = (None, None)
        self._player_key: tuple | None = None
        self._bridge = None  # z_bridge.ZBridge once a Z loop's process uses the plant
        # The pacer (wall clock): while it runs (`_paced`) the DAQ side never takes
        # `lock`. `_pacer_guard` orders start/stop; `_users` counts attached instruments.
        self._pacer: threading.Thread | None = None
        self._pacer_stop: threading.Event | None = None
        self._pacer_guard = threading.Lock()
        self._paced = False
        self._users = 0
        self._lag_max_s = 0.0
        # The DAQ's error noise on a paced plant: its own stream, so a read never waits
        # for a record's noise draw on the shared generator (wall clock: not reproducible
        # anyway).
        self._daq_rng = self._rng
        self._want_pacer = bool(pacer if pacer is not None else not self.clock.is_virtual)
        if self._want_pacer:
            self._daq_rng = np.random.Generator(self._rng.bit_generator.jumped())
            self.start_pacer()

    @property
    def skipped_periods(self) -> float:
        """Drive periods skipped so far (carried over without integrating)."""
        return self._stepper.skipped_periods

    @property
    def unsettled_skips(self) -> int:
        """Skips made with the transient not settled (see ``stepping``)."""
        return self._stepper.unsettled_skips

    @property
    def integrated_steps(self) -> int:
        """RK4 steps integrated so far."""
        return self._stepper.integrated_steps

    # ================================================================ public: time
    def sync(self) -> None:
        """Integrate the plant up to ``clock.now()`` (between two digitizer chunks the
        lock is handed to waiting threads when this call is not nested in a held lock)."""
        with self.lock:
            self._sync_now()

    def _sync_now(self, t_end: float | None = None, capture_chunks: float = math.inf) -> None:
        """``sync`` for a caller holding the lock (up to ``t_end``, s, default now; at most
        ``capture_chunks`` digitizer chunks). Held once (not nested), the lock is handed
        over between digitizer chunks, and this thread counts as integrating."""
        t_end = self.clock.now() if t_end is None else t_end
        if not self.lock.held_once():
            self._advance_to(t_end, capture_chunks=capture_chunks)
            return
        me = threading.get_ident()
        depths = self._sync_depths
        depths[me] = depths.get(me, 0) + 1
        self._sync_tids = frozenset(depths)
        self._publish_latest()
        try:
            self._advance_to(t_end, hand_over=True, capture_chunks=capture_chunks)
        finally:
            left = depths[me] - 1
            if left:
                depths[me] = left
            else:
                del depths[me]
            self._sync_tids = frozenset(depths)

    def _advance_to(self, t_end: float, *, hand_over: bool = False,
                    capture_chunks: float = math.inf) -> None:
        """Integrate up to ``t_end`` (s), applying the queued Z commands at their times.

        ``capture_chunks``: how many digitizer chunks this call may finish before it
        stops short of ``t_end`` (the DAQ side on a wall clock takes one). ``hand_over``:
        between two chunks let waiting threads have the lock (the caller holds it once).
        """
        stepper = self._stepper
        chunks = 0
        while True:
            self._drain_bridge()
            self._apply_due_z_commands()
            self._apply_due_generator_stop()
            cancel = self._cancel_cap
            if cancel is not None:
                self._cancel_cap = None
                if stepper.capture is cancel:
                    stepper.capture = None
            if stepper.t_s >= t_end:
                break
            with self._z_lock:
                t_stop = min(t_end, self._z_queue[0][0]) if self._z_queue else t_end
                if self._gen_stop is not None:
                    t_stop = min(t_stop, self._gen_stop[0])
            if not stepper.advance_until(t_stop):
                continue
            chunks += 1
            cap = stepper.capture
            if cap is not None:
                stepper.convert_capture()
            if chunks >= capture_chunks:
                break
            if hand_over and cap is not None:
                self._between_chunks(cap)
        if stepper.capture is not None:
            stepper.convert_capture()
        self._publish_latest()

    def _apply_due_z_commands(self) -> None:
        while True:
            with self._z_lock:
                if not (self._z_queue and self._z_queue[0][0] <= self._stepper.t_s):
                    return
                _t_w, volts = self._z_queue.pop(0)
            self._apply_z_command_v(volts)

    def _apply_due_generator_stop(self) -> None:
        with self._z_lock:
            pending = self._gen_stop
            if pending is None or pending[0] > self._stepper.t_s:
                return
            self._gen_stop = None
        self._stepper.stop_generation(pending[1])

    def _between_chunks(self, cap: Capture) -> None:
        """Hand the lock to waiting threads (DAQ reads) between two digitizer chunks, and
        tell the chunk listener (with the lock released)."""
        hook = self.on_capture_chunk
        self._publish_latest()
        self.lock.hand_over((lambda: hook(cap)) if hook is not None else None)

    def _publish_latest(self) -> None:
        """Publish (plant time, RMS mean square) for DAQ reads that do not take the lock
        (caller holds it; called when a sync starts, at every digitizer chunk end and when
        an integration ends), in this process and to a Z loop's process (``z_bridge``)."""
        latest = (self._stepper.t_s, float(self._stepper.state[sk.ST_MS]))
        self._latest = latest
        if self._paced:
            self._publish_player()
        bridge = self._bridge
        if bridge is not None:
            cfg = self.config
            bridge.publish(latest[0], latest[1], self._a0_nm / cfg.photodiode_nm_per_v, self.error_setpoint_v,
                           cfg.error_noise_v, cfg.quantize)
            bridge.set_latest_z_v(self._z_cmd_v)

    def _publish_player(self) -> None:
        """Publish what the generation plays and queues at the plant time (caller holds
        the lock)."""
        gen = self._stepper.gen
        if gen is None:
            self._player_seen, self._player_key = (None, None), None
            return
        key = (id(gen.player), gen.player.position_key())
        if key != self._player_key:  # queued() walks a copy of the script: only when it moved
            self._player_seen, self._player_key = (gen.player.playing(), gen.player.queued()), key

    # ================================================================ DAQ bridge (a Z loop's process)
    def open_z_bridge(self) -> str:
        """Open (once) the shared memory through which a Z loop in another process reads
        the error signal and writes Z (``sim.plant.z_bridge``); starts the pacer (the
        bridge needs the plant integrated up to real time). Returns the block's name.
        InputError on a virtual clock (a loop on it runs in this process)."""
        if self.clock.is_virtual:
            raise InputError("clock", "virtual", "a wall clock (a Z loop in its own process needs real time)")
        from afm_lab.sim.plant.z_bridge import ZBridge

        with self._pacer_guard:
            if self._bridge is None:
                bridge = ZBridge()
                bridge.set_latest_z_v(self.z_command_v)
                self._bridge = bridge
                weakref.finalize(self, bridge.close)
        with self.lock:
            self._publish_latest()
        self._want_pacer = True
        self.start_pacer()
        return self._bridge.name

    def _drain_bridge(self) -> None:
        """Queue the Z commands the loop's process wrote since the last call, each at its
        clock time (lock-free, like a paced DAQ write)."""
        bridge = self._bridge
        if bridge is None:
            return
        commands = bridge.drain()
        if commands:
            with self._z_lock:
                for entry in commands:
                    bisect.insort(self._z_queue, entry, key=lambda e: e[0])

    def _integrating_elsewhere(self) -> bool:
        """True while another thread is inside a (hand-over) sync: the DAQ then does not
        integrate (safe without the lock: the set is replaced, never mutated)."""
        me = threading.get_ident()
        return any(tid != me for tid in self._sync_tids)

    def _record_in_progress_elsewhere(self) -> bool:
        """True while another thread integrates a digitizer window not yet computed: the
        DAQ then does not even take the lock (ordinary syncs are short: it waits)."""
        cap = self._stepper.capture
        return cap is not None and cap.computed < cap.n_samples and self._integrating_elsewhere()

    def _daq_sync(self) -> None:
        """How far the DAQ side integrates (caller holds the lock): nothing while another
        thread is integrating (the latest integrated instant is the answer); up to now on
        a virtual clock; on a wall clock up to now but at most one digitizer chunk."""
        if self._integrating_elsewhere():
            return
        if self.clock.is_virtual:
            self._sync_now()
        else:
            self._advance_to(self.clock.now(), capture_chunks=1)

    @property
    def time_s(self) -> float:
        """Plant time (s): how far it has been integrated."""
        return self._stepper.t_s

    # ================================================================ pacer (wall clock)
    def start_pacer(self) -> None:
        """Start the pacer: a daemon thread named ``PACER_THREAD_NAME`` that keeps the
        plant integrated up to ``clock.now()`` (handing the lock over between digitizer
        chunks), sleeping ``PACER_INTERVAL_S`` once caught up. While it runs the DAQ side
        answers from the published state and queues its writes, without the lock. No-op
        when it runs already or on a virtual clock (there reads integrate up to now)."""
        if self.clock.is_virtual:
            return
        with self.lock:
            self._publish_player()  # read back from here on, until the pacer publishes
        with self._pacer_guard:
            if self._pacer is not None:
                return
            stop = threading.Event()
            thread = threading.Thread(target=_pace, args=(weakref.ref(self), stop), name=PACER_THREAD_NAME,
                                      daemon=True)
            self._pacer, self._pacer_stop = thread, stop
            weakref.finalize(self, stop.set)  # a plant dropped without close ends its pacer
            self._paced = True
            thread.start()

    def stop_pacer(self) -> None:
        """Stop the pacer thread and wait (at most ``PACER_JOIN_S``) for it to end; the
        plant then integrates lazily again (reads and writes sync as on a virtual clock,
        at most one chunk per DAQ call). Idempotent."""
        with self._pacer_guard:
            thread, stop = self._pacer, self._pacer_stop
            self._pacer = self._pacer_stop = None
            self._paced = False
        if thread is None or stop is None:
            return
        stop.set()
        if thread is not threading.current_thread():
            thread.join(PACER_JOIN_S)

    def close(self) -> None:
        """Stop the pacer and close the DAQ bridge of a Z loop's process, if one was
        opened (that loop's next DAQ call then fails). Idempotent."""
        self.stop_pacer()
        bridge, self._bridge = self._bridge, None
        if bridge is not None:
            bridge.close()

    @property
    def pacer_running(self) -> bool:
        """True while the pacer thread runs."""
        thread = self._pacer
        return thread is not None and thread.is_alive()

    def attach(self) -> None:
        """An instrument starts using the plant (the simulated instruments call it when
        opened): restarts the pacer if the last instrument's ``detach`` stopped it."""
        with self._pacer_guard:
            self._users += 1
            restart = self._users == 1 and self._pacer is None and self._want_pacer
        if restart:
            self.start_pacer()

    def detach(self) -> None:
        """An instrument stops using the plant (its ``close``): the last one stops the
        pacer, so a closed rig leaves no thread behind."""
        with self._pacer_guard:
            self._users = max(self._users - 1, 0)
            last = self._users == 0
        if last:
            self.close()  # the pacer, and the bridge of a Z loop's process (opened again on demand)

    def _pace_once(self) -> bool:
        """One pacer round: integrate up to now (at most ``PACER_CHUNKS`` digitizer
        chunks). Skipped while another thread integrates (it publishes) or holds the lock
        (it syncs before it lets go). True if it stopped short of now (more to do)."""
        self._note_lag()
        self._drain_bridge()
        if self._integrating_elsewhere() or not self.lock.try_acquire():
            return False
        try:
            t_end = self.clock.now()
            self._sync_now(t_end, capture_chunks=PACER_CHUNKS)
            return self._stepper.t_s < t_end
        finally:
            self.lock.release()

    def _note_lag(self) -> float:
        """Lag of the published plant time behind the clock now, s (>= 0); keeps the
        maximum (lock-free: a lost update between two racing callers only delays it)."""
        lag = max(self.clock.now() - self._latest[0], 0.0)
        if lag > self._lag_max_s:
            self._lag_max_s = lag
        return lag

    def realtime_status(self) -> dict:
        """How far the plant is behind real time, lock-free (the GUI polls it):
        ``plant_time_s`` (latest integrated instant published, s), ``lag_s`` (clock now
        minus it, s, >= 0; 0.0 on a virtual clock), ``lag_max_s`` (largest since the plant
        was built, s), ``keeping_up`` (lag below ``KEEPING_UP_LAG_S``), ``pacer_running``."""
        plant_t = self._latest[0]
        lag = 0.0 if self.clock.is_virtual else self._note_lag()
        return {"plant_time_s": plant_t, "lag_s": lag, "lag_max_s": self._lag_max_s,
                "keeping_up": lag < KEEPING_UP_LAG_S, "pacer_running": self.pacer_running}

    # ================================================================ Z chain and gap
    def _piezo_nm(self) -> float:
        # the amplifier's output saturates at the piezo's voltage range
        lo, hi = Z_CHAIN.piezo_range_daq_v
        return min(max(self._z_cmd_v, lo), hi) * Z_CHAIN.z_nm_per_daq_v

    def _creep_at(self, t: float) -> float:
        cfg = self.config
        if cfg.creep_fraction == 0.0:
            return 0.0
        target = cfg.creep_fraction * self._piezo_nm()
        return target + (self._creep_nm - target) * math.exp(-(t - self._creep_t) / cfg.creep_tau_s)

    def _drift_at(self, t: float) -> float:
        return self._drift_nm + self._drift_rate * (t - self._drift_t)

    def _gap_nm_at(self, t: float) -> float:
        top = self._piezo_nm() + self._creep_at(t) + self._drift_at(t) + self._coarse_nm
        top += self._surface.height_at_nm(*self._xy_nm)
        return self.config.initial_gap_nm + self._offset_nm - top

    def _gap_norm_at(self, t: float) -> float:
        return self._gap_nm_at(t) / self._a0_nm

    @property
    def z_saturated(self) -> bool:
        """True when the Z command asks for more than the piezo's voltage range."""
        lo, hi = Z_CHAIN.piezo_range_daq_v
        return not (lo <= self.z_command_v <= hi)

    def set_z_command_v(self, volts: float) -> None:
        """DAQ Z command (volts before the x50 amplifier), effective at the clock time of
        the call. Never waits for a digitizer record: when the plant is behind the clock
        (a record being integrated) the command is queued with that time and applied
        exactly there by the integration."""
        t_call = self.clock.now()
        volts = float(volts)
        self._drain_bridge()  # the loop's process wrote before this call
        if self._paced:  # the pacer integrates: queue, lock-free, applied exactly at t_call
            self._queue_z_command(t_call, volts)
            return
        # A record is being integrated elsewhere: the plant is behind t_call (but for a
        # sync that began after t_call: then at most one chunk late). Queue, lock-free.
        if self._record_in_progress_elsewhere():
            self._queue_z_command(t_call, volts)
            return
        with self.lock:
            self._daq_sync()
            if self._stepper.t_s >= t_call:
                self._apply_due_z_commands()
                self._apply_z_command_v(volts)
            else:
                self._queue_z_command(t_call, volts)

    def _queue_z_command(self, t_s: float, volts: float) -> None:
        with self._z_lock:
            bisect.insort(self._z_queue, (t_s, volts), key=lambda e: e[0])

    def _apply_z_command_v(self, volts: float) -> None:
        """Set the Z command at plant time (caller holds the lock and has integrated)."""
        self._creep_nm = self._creep_at(self._stepper.t_s)
        self._creep_t = self._stepper.t_s
        self._z_cmd_v = volts

    @property
    def z_command_v(self) -> float:
        """The Z command the DAQ outputs now (the latest written, even if the plant has
        not integrated up to its time yet), volts."""
        self._drain_bridge()
        with self._z_lock:
            return self._z_queue[-1][1] if self._z_queue else self._z_cmd_v

    def move_coarse_nm(self, delta_nm: float) -> None:
        """Coarse positioner step; positive brings the sample towards the tip."""
        if not math.isfinite(delta_nm):
            raise InputError("delta_nm", delta_nm, "a finite number")
        with self.lock:
            self._sync_now()
            self._coarse_nm += float(delta_nm)

    @property
    def coarse_nm(self) -> float:
        return self._coarse_nm

    def set_drift_nm_per_s(self, rate_nm_per_s: float) -> None:
        """Thermal drift rate from now on (positive: sample moves towards the tip)."""
        if not math.isfinite(rate_nm_per_s):
            raise InputError("drift_nm_per_s", rate_nm_per_s, "a finite number")
        with self.lock:
            self._sync_now()
            self._drift_nm = self._drift_at(self._stepper.t_s)
            self._drift_t = self._stepper.t_s
            self._drift_rate = float(rate_nm_per_s)

    @property
    def drift_nm_per_s(self) -> float:
        return self._drift_rate

    def set_surface(self, surface: SampleSurface) -> None:
        """Replace the sample topography (takes effect now)."""
        with self.lock:
            self._sync_now()
            self._surface = surface

    def set_lateral_nm(self, x_nm: float, y_nm: float) -> None:
        """Lateral tip position over the surface (the scanner's XY), nm."""
        with self.lock:
            self._sync_now()
            self._xy_nm = (float(x_nm), float(y_nm))

    def set_gap_nm(self, gap_nm: float) -> None:
        """Test/demo set-up: shift the sample so the gap is ``gap_nm`` now (the Z command,
        coarse position and drift keep their values)."""
        if not math.isfinite(gap_nm):
            raise InputError("gap_nm", gap_nm, "a finite number")
        with self.lock:
            self._sync_now()
            self._offset_nm += float(gap_nm) - self._gap_nm_at(self._stepper.t_s)

    # ================================================================ ground truth
    def gap_nm(self) -> float:
        """Tip-sample distance now: cantilever rest position above the surface, nm."""
        with self.lock:
            self._sync_now()
            return self._gap_nm_at(self._stepper.t_s)

    def z_extension_nm(self) -> float:
        """Z piezo extension now (commanded after saturation, plus creep), nm."""
        with self.lock:
            self._sync_now()
            return self._piezo_nm() + self._creep_at(self._stepper.t_s)

    def deflection_nm(self) -> float:
        """Instantaneous tip deflection now, nm."""
        with self.lock:
            self._sync_now()
            return float(self._stepper.state[sk.ST_X] * self._a0_nm)

    def error_signal_v(self) -> float:
        """Nanoscope RMS error now: RMS photodiode AC volts minus ``error_setpoint_v``
        (plus ``error_noise_v`` noise)."""
        with self.lock:
            self._sync_now()
            return self._error_at_plant_time()

    def daq_error_signal_v(self) -> float:
        """The error signal as the DAQ samples it: like ``error_signal_v()`` but never
        waiting for a digitizer record (at most one chunk): when the plant is behind the
        clock it is the error as of the latest integrated instant (``time_s``). While
        another thread integrates a record it does not even take the lock: it answers
        from the state published at the latest chunk end. While the pacer runs (wall
        clock) it never takes the lock: it answers from the state the latest
        integration published (``realtime_status`` says how old)."""
        if self._paced:
            return self._error_from_ms(self._latest[1], self._daq_rng)
        if self._record_in_progress_elsewhere():
            return self._error_from_ms(self._latest[1])
        with self.lock:
            self._daq_sync()
            return self._error_at_plant_time()

    def _error_at_plant_time(self) -> float:
        return self._error_from_ms(float(self._stepper.state[sk.ST_MS]))

    def _error_from_ms(self, mean_square: float, rng: np.random.Generator | None = None) -> float:
        cfg = self.config
        return error_from_mean_square(mean_square, self._a0_nm / cfg.photodiode_nm_per_v, self.error_setpoint_v,
                                      cfg.error_noise_v, self._rng if rng is None else rng)

    def _rms_v(self) -> float:
        ms = max(float(self._stepper.state[sk.ST_MS]), 0.0)
        return math.sqrt(ms) * self._a0_nm / self.config.photodiode_nm_per_v

    def rms_amplitude_v(self) -> float:
        """The RMS converter's output now (photodiode AC RMS, V, with its time constant)."""
        with self.lock:
            self._sync_now()
            return self._rms_v()

    @property
    def free_amplitude_nm(self) -> float:
        """Linear (far from the sample) steady amplitude of the drive now playing, nm:
        first-harmonic drive volts x drive gain x |G(j beta)| / Q. 0 when not driving."""
        with self.lock:
            self._sync_now()
            run = self._stepper.current_run()
            if run.samples is None:
                return 0.0
            n = len(run.samples)
            cycles = n / run.period
            coef = np.fft.rfft(run.samples)[int(round(cycles))] * 2.0 / n
            beta = (cycles / n) * run.fs / self.config.resonance_hz
            g = abs(transfer_norm(beta, self._q))
            return float(abs(coef) * self._stepper.gen.gain_v * self.config.drive_gain_nm_per_v * g / self._q)

    def amplitude_nm(self, settle: bool = True) -> float:
        """First-harmonic amplitude (nm) of the steady orbit for the drive and gap now
        (computed on a copy of the state; the plant is not changed)."""
        return self.orbit(settle=settle)["amplitude_nm"]

    @contextlib.contextmanager
    def _tight_settle(self):
        """Ground truth and set-up (``orbit``, ``settle_now``, ``engage``) settle orbits to
        ``DEFAULT_SETTLE_TOL_NORM`` at least, even when ``config.settle_tol_norm`` is
        looser (fast numerics, for the running plant only): a loosely settled orbit
        still carries part of its transient (at 1e-4 the free amplitude read 0.2 % low,
        so an engage at 0.75 of it landed at 17.96 nm instead of 18 nm). The running
        plant is first integrated up to now with its own tolerance."""
        with self.lock:
            self._sync_now()
            saved = self._stepper.settle_tol_override
            self._stepper.settle_tol_override = min(self.config.settle_tol_norm, DEFAULT_SETTLE_TOL_NORM)
            try:
                yield
            finally:
                self._stepper.settle_tol_override = saved
                self._publish_latest()  # a settled orbit is what the DAQ reads next

    def orbit(self, settle: bool = True) -> dict:
        """Steady orbit for the drive and gap now, on a copy of the state: keys
        ``amplitude_nm`` (first harmonic), ``peak_amplitude_nm`` (half peak-to-peak),
        ``mean_nm``, ``min_gap_nm`` (closest tip approach), ``settled``."""
        with self._tight_settle():
            self._sync_now()
            stepper = self._stepper
            state = stepper.state.copy()
            run = stepper.current_run()
            gap = self._gap_norm_at(stepper.t_s)
            settled = stepper.settle_copy(state, run, gap) if settle else False
            n_out = 256
            out_x = np.zeros(n_out)
            out_d = np.zeros(n_out)
            start = stepper.pos_now(run)
            cap = (start, run.period / n_out, n_out)
            stepper.span(run, state, start, start + run.period, sk.new_stats(), frozen_gap=gap,
                         outputs=(out_x, out_d, cap))
            c1 = np.fft.rfft(out_x)[1] * 2.0 / n_out
            return {
                "amplitude_nm": float(abs(c1) * self._a0_nm),
                "peak_amplitude_nm": float((out_x.max() - out_x.min()) / 2 * self._a0_nm),
                "mean_nm": float(out_x.mean() * self._a0_nm),
                "min_gap_nm": float((out_x.min() + gap) * self._a0_nm),
                "settled": bool(settled),
            }

    def settle_now(self) -> bool:
        """Test/demo set-up: put the cantilever (and the RMS converter) on the steady
        orbit of the drive and gap now, without moving time. Returns True if settled."""
        with self._tight_settle():
            self._sync_now()
            stepper = self._stepper
            run = stepper.current_run()
            stats = sk.new_stats()
            gap = self._gap_norm_at(stepper.t_s)
            ok = stepper.settle_copy(stepper.state, run, gap, stats=stats)
            n = max(stats[sk.SS_N], 1.0)
            mean = stats[sk.SS_SUM_X] / n
            stepper.state[sk.ST_DC] = mean
            stepper.state[sk.ST_MS] = max(stats[sk.SS_SUM_XX] / n - mean * mean, 0.0)
            return ok

    def engage(self, amplitude_nm: float, step_nm: float = 1.0) -> float:
        """Test/demo set-up: approach (on the high-amplitude branch) to the gap where the
        steady amplitude is ``amplitude_nm``, settle there and return that gap (nm).
        Raises InputError if the free amplitude is not above the target.

        Like ``orbit`` and ``settle_now``, settles to ``DEFAULT_SETTLE_TOL_NORM``
        at least (``_tight_settle``)."""
        with self._tight_settle():
            free = self.amplitude_nm()
            if not (0 < amplitude_nm < free):
                raise InputError("amplitude_nm", amplitude_nm, f"0 < A < free amplitude {free:.3g} nm")
            gap = max(free * 1.5, 2.0)
            self.set_gap_nm(gap)
            self.settle_now()
            hi = gap
            while self.amplitude_nm() > amplitude_nm:
                hi = gap
                gap -= step_nm
                self.set_gap_nm(gap)
                self.settle_now()
                if gap < -free:
                    raise InstrumentError("virtual AFM: engage found no gap for that amplitude")
            lo = gap
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                self.set_gap_nm(hi)
                self.settle_now()
                self.set_gap_nm(mid)
                self.settle_now()
                if self.amplitude_nm() > amplitude_nm:
                    hi = mid
                else:
                    lo = mid
                if hi - lo < 1e-4:
                    break
            self.set_gap_nm(hi)
            self.settle_now()
            return hi

    def snapshot(self) -> dict:
        """Settings snapshot for run files: the config plus the live set-up (gap, Z,
        coarse position, drift rate, setpoint, plant time)."""
        with self.lock:
            self._sync_now()
            return {
                "config": self.config.as_dict(),
                "time_s": self._stepper.t_s,
                "gap_nm": self._gap_nm_at(self._stepper.t_s),
                "z_command_v": self._z_cmd_v,
                "z_extension_nm": self._piezo_nm() + self._creep_at(self._stepper.t_s),
                "coarse_nm": self._coarse_nm,
                "drift_nm_per_s": self._drift_rate,
                "error_setpoint_v": self.error_setpoint_v,
                "surface": {"kind": self._surface.kind, "lateral_nm": list(self._xy_nm)},
            }

    # ================================================================ generator side
    def start_generation(self, player: FgenPlayer, sample_rate_hz: float, gain_v: float) -> None:
        """The simulated generator starts playing ``player`` now."""
        with self.lock:
            self._sync_now()
            self._apply_due_generator_stop()
            with self._z_lock:
                self._gen_stop = None
            self._stepper.start_generation(player, sample_rate_hz, gain_v)
            self._player_key = None  # a new player may reuse the old one's id
            self._publish_player()

    def stop_generation(self, idle_sample_rate_hz: float | None = None) -> None:
        """The generator stops now (output 0 V), at the clock time of the call. Like an
        abort on the card it returns at once (STOP reaches the drive without waiting for
        the simulation): the stop is queued with its time and applied exactly there."""
        t_call = self.clock.now()
        # The plant is integrated lazily: when it is behind t_call (or another thread is
        # integrating a record), integrating up to t_call here could take many ms.
        # Queue the stop with its time instead; the next integration applies it exactly
        # there (at most one chunk late for a sync that began after t_call).
        if self._record_in_progress_elsewhere() or self._stepper.t_s < t_call:
            with self._z_lock:
                self._gen_stop = (t_call, idle_sample_rate_hz)
            return
        with self.lock:
            self._sync_now()
            with self._z_lock:
                self._gen_stop = None
            self._stepper.stop_generation(idle_sample_rate_hz)
            self._publish_player()

    def send_trigger(self, index: int) -> None:
        """Software script trigger, latched now."""
        with self.lock:
            self._sync_now()
            if self._stepper.gen is not None:
                self._stepper.gen.player.latch(index)
            self._publish_player()

    def playing(self) -> str | None:
        """Waveform being output now (None when stopped or holding). While the pacer runs:
        at the latest integrated instant (``realtime_status``'s ``plant_time_s``),
        without the lock; otherwise the plant is integrated up to now first."""
        if self._paced:
            return None if self._gen_stop is not None else self._player_seen[0]
        with self.lock:
            self._sync_now()
            return self._stepper.gen.player.playing() if self._stepper.gen is not None else None

    def queued(self) -> str | None:
        """Waveform the player switches to after the current run (``FgenPlayer.queued``);
        like ``playing``, from the published state while the pacer runs."""
        if self._paced:
            return None if self._gen_stop is not None else self._player_seen[1]
        with self.lock:
            self._sync_now()
            return self._stepper.gen.player.queued() if self._stepper.gen is not None else None

    @property
    def generating(self) -> bool:
        """True while the generator outputs (False from a queued stop's request on)."""
        return self._stepper.gen is not None and self._gen_stop is None

    # ================================================================ digitizer side
    def start_capture(self, t0_s: float, sample_rate_hz: float, n_samples: int,
                      channel: str = PHOTODIODE_CHANNEL) -> Capture:
        """Start filling a digitizer window that begins at ``t0_s`` (>= plant time)."""
        if channel not in (PHOTODIODE_CHANNEL, DRIVE_MONITOR_CHANNEL):
            raise InputError("channel", channel, f"'{PHOTODIODE_CHANNEL}' (photodiode) or "
                             f"'{DRIVE_MONITOR_CHANNEL}' (drive monitor)")
        cfg = self.config
        n = int(n_samples)
        bw = cfg.photodiode_bandwidth_hz if channel == PHOTODIODE_CHANNEL else None
        # Arrays (and the noise, drawn in pieces: the same stream as one draw) are made
        # before taking the lock, so a DAQ read never waits for a 4 M-sample allocation.
        noise = None
        if cfg.photodiode_noise_v > 0 and channel == PHOTODIODE_CHANNEL:
            noise = np.empty(n)
            for a in range(0, n, _NOISE_PIECE):
                piece = noise[a:a + _NOISE_PIECE]
                self._rng.standard_normal(out=piece)
                piece *= cfg.photodiode_noise_v
        cap = Capture(t0_s, sample_rate_hz, n, channel, noise, bw)
        with self.lock:
            self._sync_now()
            cap.t0_s = max(float(t0_s), self._stepper.t_s)
            self._stepper.capture = cap
            return cap

    def cancel_capture(self) -> None:
        """Drop the digitizer window (abort). Never waits for the plant lock: when another
        thread holds it (integrating a record, a DAQ sync), that thread or the next
        integration drops the window at its next chunk end."""
        cap = self._stepper.capture
        if cap is None:
            return
        self._cancel_cap = cap  # dropped by whoever integrates next, if not here
        if not self.lock.acquire(blocking=False):
            return
        try:
            if self._cancel_cap is cap and self._stepper.capture is cap:
                self._stepper.capture = None
            self._cancel_cap = None
        finally:
            self.lock.release()
