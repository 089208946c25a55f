"""Time stepping of the virtual AFM: the lazy, multi-rate integration behind ``sync()``.

``PlantStepper`` advances the cantilever through the generator's sample stream. It holds
the cantilever state, the plant time, the generation playing and the digitizer window
being filled; it is given the configuration and a gap function (class docstring).
``VirtualAFM`` (``afm_lab.sim.plant.virtual_afm``) owns one and adds the Z chain (whose
commands it applies between two ``advance_until`` calls), the lock, the ground truth and
the instrument-facing calls.

Time stepping (multi-rate), and what it approximates:

* Digitizer windows are integrated sample by sample (every RK4 step, including any Z
  change made inside the window): exact to the integrator's accuracy. They are
  integrated in chunks of ``CAPTURE_CHUNK_S`` (ending after fixed sample indices, on the
  step grid below, so the cut points do not depend on which thread integrates);
  ``advance_until`` returns at each chunk end so the owner may hand the plant lock to
  waiting threads, and it keeps no local state across calls (each call restarts from the
  stepper's own state).
* Z commands queued by the DAQ while the plant lagged the clock are applied exactly at
  their times: the owner integrates up to each one, applies it, and goes on.
* Outside a window, over a stretch where the drive repeats (the same waveform record
  looping, a hold, or the generator off), the plant integrates whole drive periods from
  its current state ("head") until the state changes by less than ``settle_tol_norm``
  from one period to the next for ``settle_confirm_periods`` periods in a row (tapping
  transients ring, so one calm period is not enough), then *skips* whole periods (the
  state is carried over unchanged; the skip may be a fractional number of samples), and
  finally integrates ``tail_periods`` periods with the real, time-varying gap so drift and
  creep reach the state. The cantilever is never re-settled from scratch: a small Z change
  converges within a few head periods.
* Approximations, stated: (1) the head is integrated with the gap of the end of the skip
  (drift and creep time-shifted by the skip, at most the drift of one advance, e.g. 6 pm
  for 0.2 nm/s over 30 ms), so the skipped stretch is on the orbit of the gap at its end
  rather than following the gap continuously, and the transient of a Z change sees the
  gap offset by that much; (2) a transient not settled after ``max_settle_cycles`` is
  carried over the skip as is (counted in ``unsettled_skips``); (3) over a skip the RMS
  converter and the AC coupling relax exactly (first order) towards the mean and
  variance of the last head period; (4) the drive between samples is linearly
  interpolated (the generator's reconstruction filter), and the generator's own 16-bit
  DAC quantization is not modelled.
* Steps sit on a grid of whole fractions of the drive period anchored at the record
  start, so the (small, contact-driven) RK4 error repeats identically every period and
  the orbit does not depend on how time was cut into syncs and skips.

"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from afm_lab.errors import InstrumentError
from afm_lab.sim.physics import stream_kernel as sk
from afm_lab.sim.plant.capture import Capture
from afm_lab.sim.plant.config import VirtualAFMConfig
from afm_lab.sim.plant.fgen_player import FgenPlayer

#: Longest kernel call, samples: the gap (drift, creep) is linear inside one call.
_CHUNK_SAMPLES = 1 << 16
#: Waveforms whose period is remembered (a sweep rewrites waveforms: keep few alive).
_PERIOD_CACHE_SIZE = 4
#: Relative size of a Fourier bin that counts as part of a waveform (finds the period).
_BIN_THRESHOLD = 1e-4
#: The (x, v) part of the stream state: the period map acts on it.
_XV = slice(sk.ST_X, sk.ST_V + 1)


def fundamental_period_samples(samples: np.ndarray, fallback: float) -> float:
    """Period (samples) of a record holding an integer number of cycles K of its
    fundamental: N / gcd(significant Fourier bins). A constant record returns
    ``fallback``."""
    n = len(samples)
    spec = np.abs(np.fft.rfft(samples))[1:]
    if n < 2 or spec.size == 0 or spec.max() <= 1e-12 * max(1.0, float(np.abs(samples).max())):
        return float(fallback)
    bins = np.nonzero(spec > _BIN_THRESHOLD * spec.max())[0] + 1
    k = int(np.gcd.reduce(bins))
    return n / k


@dataclass
class _Generation:
    """The generator's output since ``t_start_s``: ``pos_samples`` played so far."""

    player: FgenPlayer
    sample_rate_hz: float
    gain_v: float
    t_start_s: float
    pos_samples: float = 0.0


@dataclass
class _Run:
    """A stretch of unchanging drive in "run coordinates": position 0 is the start of the
    current record (or of the hold), positions in generator samples."""

    samples: np.ndarray | None  # record samples, None for a constant hold
    record_len: float  # samples per record (inf for a hold)
    hold_value: float
    next_value: float  # sample after the end of the run
    run_end: float  # position where the run ends (inf: open-ended)
    fs: float
    t_origin_s: float  # time of position 0
    period: float  # fundamental drive period, samples
    drive_scale: float  # normalized force per normalized sample


class PlantStepper:
    """The cantilever of the virtual AFM and its time stepping (module docstring).

    Owns the integration state:

    * ``state``: the normalized cantilever and RMS-converter state
      (``stream_kernel.ST_*``: x, v, AC-coupling mean, mean square);
    * ``t_s``: plant time, s (how far it has been integrated);
    * ``gen``: the generation playing (``_Generation``: player, rate, gain, start), or None
      (output 0 V, stepped at ``idle_fs``, Hz);
    * ``capture``: the digitizer window being filled (``capture.Capture``), or None;
    * ``settle_tol_override``: a settle tolerance used instead of
      ``config.settle_tol_norm`` while not None;
    * counters ``integrated_steps``, ``skipped_periods``, ``unsettled_skips``.

    Collaborators, passed in: ``config`` (the ``VirtualAFMConfig``: resonance, Q, force
    model, step and settle settings, drive gain, converter time constants, photodiode
    sensitivity) and ``gap_norm_at`` (``callable(t_s) -> float``: the rest gap over
    A0 at plant time ``t_s``; the owner's Z chain, drift, creep and surface). The stepper
    knows nothing of Z commands, threads or locks: the owner (``VirtualAFM``) calls it
    holding the plant lock, applies Z commands between calls, and stops at digitizer
    chunk ends to hand the lock over.

    Calls: ``advance_until`` (integrate, stopping at chunk ends), ``convert_capture``,
    ``start_generation`` / ``stop_generation``; for ground truth on a copy of the state,
    ``current_run``, ``pos_now``, ``settle_copy`` and ``span``.
    """

    def __init__(self, config: VirtualAFMConfig, t0_s: float, gap_norm_at: Callable[[float], float]) -> None:
        self.config = config
        self._gap_norm_at = gap_norm_at
        self._q = config.q_value
        self._inv_q = 1.0 / self._q
        self._omega0 = 2.0 * math.pi * config.resonance_hz
        self._a0_nm = config.model.free_amplitude_nm
        self._fp = config.model.force_params()
        self.state = sk.new_state()
        self.t_s = float(t0_s)
        self.gen: _Generation | None = None
        self.idle_fs = 100e6
        self.capture: Capture | None = None
        self.settle_tol_override: float | None = None
        self._period_cache: dict[int, tuple[np.ndarray, float]] = {}
        self.integrated_steps = 0
        self.skipped_periods = 0.0
        self.unsettled_skips = 0

    def start_generation(self, player: FgenPlayer, sample_rate_hz: float, gain_v: float) -> None:
        """The generator starts playing ``player`` at plant time."""
        self.gen = _Generation(player, float(sample_rate_hz), float(gain_v), self.t_s)

    def stop_generation(self, idle_sample_rate_hz: float | None = None) -> None:
        """The generator stops at plant time (0 V, stepped at its last rate or at
        ``idle_sample_rate_hz``)."""
        if self.gen is not None:
            self.idle_fs = self.gen.sample_rate_hz
        if idle_sample_rate_hz:
            self.idle_fs = float(idle_sample_rate_hz)
        self.gen = None

    def convert_capture(self) -> None:
        """Turn the capture's newly integrated samples into volts (no-op without one)."""
        cap = self.capture
        if cap is None:
            return
        gain = self.gen.gain_v if self.gen is not None else 0.0
        cap.convert(self._a0_nm / self.config.photodiode_nm_per_v, gain)

    def pos_now(self, run: _Run) -> float:
        """Plant time as a position of ``run`` (generator samples)."""
        return (self.t_s - run.t_origin_s) * run.fs

    def current_run(self) -> _Run:
        """The drive from now on, as long as it does not change."""
        res_samples = lambda fs: fs / self.config.resonance_hz  # noqa: E731
        gen = self.gen
        if gen is None:
            fs = self.idle_fs
            return _Run(None, math.inf, 0.0, 0.0, math.inf, fs, self.t_s, res_samples(fs), 0.0)
        fs = gen.sample_rate_hz
        scale = gen.gain_v * self.config.drive_gain_nm_per_v * self._inv_q / self._a0_nm
        player = gen.player
        it = player.item()
        t_origin = self.t_s - it.offset / fs
        run_end = it.offset + player.run_samples()
        if it.kind != "record":
            nxt = player.peek_next_value() if math.isfinite(run_end) else it.value
            return _Run(None, math.inf, it.value, nxt, run_end, fs, t_origin, res_samples(fs), scale)
        samples = it.samples
        cached = self._period_cache.get(id(samples))
        if cached is None or cached[0] is not samples:
            period = fundamental_period_samples(samples, res_samples(fs))
            if len(self._period_cache) >= _PERIOD_CACHE_SIZE:  # never pin rewritten waveforms
                self._period_cache.pop(next(iter(self._period_cache)))
            self._period_cache[id(samples)] = (samples, period)
        else:
            period = cached[1]
        nxt = player.peek_next_value() if math.isfinite(run_end) else float(samples[0])
        return _Run(samples, float(len(samples)), it.value, nxt, run_end, fs, t_origin, period, scale)

    def advance_until(self, t_end: float) -> bool:
        """Integrate towards ``t_end``; True if it stopped early at the end of a digitizer
        chunk (time is then the chunk's end)."""
        while self.t_s < t_end:
            run = self.current_run()
            u = self.pos_now(run)
            n_end = (t_end - self.t_s) * run.fs
            n = min(run.run_end - u, n_end)
            chunk_end = False
            if n > 0:
                reached = self._play(run, u, u + n)
                if reached < u + n - 1e-9:
                    n, chunk_end = reached - u, True
            else:
                n = max(run.run_end - u, 0.0)  # float residue at an item's end
            if self.gen is not None:
                self.gen.player.advance(max(n, 1e-12))
                self.gen.pos_samples += n
                self.t_s = self.gen.t_start_s + self.gen.pos_samples / self.gen.sample_rate_hz
            else:
                self.t_s += n / run.fs
            if chunk_end:
                return True
            if n >= n_end - 1e-9:
                self.t_s = max(self.t_s, t_end)
                break
        return False

    def _play(self, run: _Run, u_a: float, u_b: float) -> float:
        """Integrate run positions [u_a, u_b): digitizer windows fully, the rest with
        period skipping. Stops early (returning the position reached) at the end of a
        digitizer chunk that is not the window's last; otherwise returns ``u_b``."""
        u = u_a
        while u < u_b - 1e-9:
            cap = self.capture
            if cap is not None and cap.computed < cap.n_samples:
                p_next = (cap.sample_time_s(cap.computed) - run.t_origin_s) * run.fs
                p_last = (cap.sample_time_s(cap.n_samples - 1) - run.t_origin_s) * run.fs
                if p_next > u:
                    stop = min(p_next, u_b)
                    self._free(run, u, stop)
                    u = stop
                    continue
                k_chunk = (cap.computed // cap.chunk_samples + 1) * cap.chunk_samples
                if k_chunk < cap.n_samples:
                    # Chunk ends sit on the period-locked step grid (no partial steps).
                    _m, grid = self._grid(run)
                    p_chunk = (cap.sample_time_s(k_chunk - 1) - run.t_origin_s) * run.fs
                    p_chunk = math.ceil(p_chunk / grid - 1e-7) * grid
                    if u + 1e-9 < p_chunk < u_b - 1e-9:
                        self.span(run, self.state, u, p_chunk, sk.new_stats(), capture=cap)
                        return p_chunk
                stop = min(p_last + 1e-6, u_b)
                self.span(run, self.state, u, stop, sk.new_stats(), capture=cap)
                u = stop
                continue
            self._free(run, u, u_b)
            return u_b
        return u_b

    def _settle_tol(self) -> float:
        """Settle tolerance in use (``settle_tol_override`` while ``engage`` runs)."""
        override = self.settle_tol_override
        return override if override is not None else self.config.settle_tol_norm

    def _grid(self, run: _Run) -> tuple[int, float]:
        """Steps per drive period and the step in samples (see ``span``)."""
        hs = self._omega0 / run.fs
        m = max(1, int(math.ceil(run.period * hs / self.config.max_step_norm - 1e-9)))
        return m, run.period / m

    def _head_budget(self, run: _Run) -> int:
        cfg = self.config
        max_cycles = cfg.max_settle_cycles if cfg.max_settle_cycles is not None else 6 * self._q
        return max(1, int(math.ceil(max_cycles * (run.fs / cfg.resonance_hz) / run.period)))

    def _settle_kernel(self, run: _Run, state, u: float, max_periods: int, g0: float, g1: float,
                       stats, confirm: int | None = None) -> int:
        """Whole periods from grid position ``u`` until settled (compiled loop); the gap
        moves linearly from g0 to g1 over ``max_periods``. Returns periods (< 0: not
        settled)."""
        cfg = self.config
        m, grid = self._grid(run)
        rec_pos = u - math.floor(u / run.record_len) * run.record_len if math.isfinite(run.record_len) else u
        if run.samples is not None:
            drive, n_drive = run.samples, len(run.samples)
        else:
            drive, n_drive = _EMPTY, 0
        dt_step = grid / run.fs
        n = sk.settle_periods(
            state, drive, n_drive, run.hold_value, run.drive_scale, rec_pos, grid, m, int(max_periods),
            self._settle_tol(), int(confirm or cfg.settle_confirm_periods), grid * self._omega0 / run.fs, self._inv_q,
            g0, (g1 - g0) / (max_periods * m), self._fp,
            -math.expm1(-dt_step / cfg.ac_coupling_tau_s), -math.expm1(-dt_step / cfg.rms_tau_s), stats)
        if not (math.isfinite(state[sk.ST_X]) and math.isfinite(state[sk.ST_V])):
            raise InstrumentError(
                f"virtual AFM: integration diverged at gap {g0 * self._a0_nm:.3g} nm "
                "(tip driven far into the sample)")
        self.integrated_steps += abs(n) * m
        return n

    def _settle_head(self, run: _Run, state, u: float, max_periods: int, g0: float, g1: float,
                     stats) -> int:
        """Settle the orbit from grid position ``u``: whole periods, accelerated by
        extrapolating the period map to its fixed point once the transient is small.

        Near a stable periodic orbit the map from one period boundary to the next is
        linear, s_k+1 - s* = M (s_k - s*), with M a 2x2 matrix (x, v). Three period
        differences give M; a fourth must agree with M's prediction (within 10 %), so the
        map is shown to be linear there, before the state jumps to the fixed point s*
        (only a small jump is allowed). ``settle_confirm_periods`` calm periods must then
        follow, else plain integration goes on: the result is the orbit plain integration
        converges to. Returns periods integrated (< 0: not settled)."""
        cfg = self.config
        confirm = cfg.settle_confirm_periods
        done = 0
        chunk = 32

        def gap_at(k):
            return g0 + (g1 - g0) * min(k, max_periods) / max_periods

        while max_periods - done >= 4 + confirm:
            states = [state[_XV].copy()]
            for _k in range(4):
                self._settle_kernel(run, state, u + done * run.period, 1, gap_at(done), gap_at(done + 1),
                                    stats, confirm=10**9)
                done += 1
                states.append(state[_XV].copy())
            d = np.diff(np.array(states), axis=0)  # d[k] = s[k+1] - s[k]
            size = np.abs(d[-1]).sum()
            if self._settle_tol() <= size < 1e-3:
                a = np.column_stack((d[0], d[1]))
                if abs(np.linalg.det(a)) > 1e-300:
                    m = np.column_stack((d[1], d[2])) @ np.linalg.inv(a)
                    predicted = m @ d[2]
                    lhs = np.eye(2) - m
                    if (np.abs(predicted - d[3]).sum() < 0.1 * size and abs(np.linalg.det(lhs)) > 1e-12
                            and np.all(np.abs(np.linalg.eigvals(m)) < 1.0)):
                        fixed = np.linalg.solve(lhs, states[-1] - m @ states[-2])
                        if np.abs(fixed - states[-1]).sum() < 1e-2:
                            state[_XV] = fixed
            budget = min(confirm + chunk, max_periods - done)
            n = self._settle_kernel(run, state, u + done * run.period, max(budget, 1),
                                    gap_at(done), gap_at(done + budget), stats)
            done += abs(n)
            if n > 0:
                return done
        rest = max(max_periods - done, 1)
        n = self._settle_kernel(run, state, u + done * run.period, rest, gap_at(done), g1, stats)
        done += abs(n)
        return done if n > 0 else -done

    def _free(self, run: _Run, u_a: float, u_b: float) -> None:
        """Integrate [u_a, u_b) with no digitizer window: head, skip, tail.

        The head is integrated with the gap it will have at the END of the skip (time
        shifted by the expected skip), so after the skip the state already sits on the
        orbit of the current gap and drift needs no catching up; the Z changes and the
        transient they start are integrated in full at the head.
        """
        cfg = self.config
        p = run.period
        tail = cfg.tail_periods
        m, grid = self._grid(run)
        if u_b - u_a <= (tail + 3) * p:
            self.span(run, self.state, u_a, u_b, sk.new_stats())
            return
        u = math.ceil(u_a / grid - 1e-7) * grid  # onto the period-locked step grid
        if u > u_a + 1e-7:
            self.span(run, self.state, u_a, u, sk.new_stats())
        else:
            u = u_a
        head_max = min(self._head_budget(run), int((u_b - u) / p) - tail - 1)
        stats = sk.new_stats()
        n = self._settle_head(
            run, self.state, u, head_max,
            *(self._gap_norm_at(run.t_origin_s + pos / run.fs + (u_b - u - (tail + 1) * p) / run.fs)
              for pos in (u, u + head_max * p)),
            stats)
        u += abs(n) * p
        q = math.floor((u_b - u) / p) - tail
        if q > 0 and stats[sk.SS_N] > 0:
            # Over the skip the orbit (and so the converter's input) is that of the last
            # head period; the converter relaxes exactly towards it.
            mean0, var0 = _mean_var(stats)
            dt = q * p / run.fs
            st = self.state
            st[sk.ST_DC] = _lowpass_ramp(st[sk.ST_DC], mean0, 0.0, dt, cfg.ac_coupling_tau_s)
            st[sk.ST_MS] = _lowpass_ramp(st[sk.ST_MS], var0, 0.0, dt, cfg.rms_tau_s)
            u += q * p
            self.skipped_periods += q
            if n < 0:
                self.unsettled_skips += 1
        self.span(run, self.state, u, u_b, sk.new_stats())

    def settle_copy(self, state, run: _Run, gap_norm: float, stats=None) -> bool:
        """Integrate whole periods on ``state`` (in place) at a frozen gap until settled."""
        st = sk.new_stats() if stats is None else stats
        u = self.pos_now(run)
        total = max(2, self._head_budget(run))
        # Whole periods from u keep the drive phase of u: time does not move.
        n = self._settle_head(run, state, u, total, gap_norm, gap_norm, st)
        return n > 0

    def span(self, run: _Run, state, u_a: float, u_b: float, stats, capture: Capture | None = None,
              frozen_gap: float | None = None, outputs=None, gap_shift_s: float = 0.0) -> None:
        """Integrate [u_a, u_b) every step, split at record ends and into chunks.

        Steps sit on a grid of ``period / m`` samples anchored at the record start (m the
        fewest steps per period within ``max_step_norm``), with partial steps only where
        a span starts or ends off the grid. The RK4 error in tapping (the contact force is
        not smooth) then repeats identically every period, so the plant reaches the same
        orbit however its time is cut into syncs, records and skips.
        """
        fs = run.fs
        hs = self._omega0 / fs  # normalized time per sample
        cfg = self.config
        m, grid = self._grid(run)
        u = u_a
        k_first = capture.computed if capture is not None else 0
        while u < u_b - 1e-9:
            if math.isfinite(run.record_len):
                r = math.floor((u + 1e-9) / run.record_len)
                rec0 = r * run.record_len
                stop = min(u_b, rec0 + run.record_len, u + _CHUNK_SAMPLES)
            else:
                rec0 = 0.0
                stop = min(u_b, u + _CHUNK_SAMPLES)
            if run.samples is not None:
                drive, n_drive = run.samples, len(run.samples)
                at_end = abs(stop - (rec0 + run.record_len)) < 1e-6
                nxt = run.next_value if (at_end and stop >= run.run_end - 1e-6) else float(run.samples[0])
            else:
                drive, n_drive, nxt = _EMPTY, 0, run.next_value
            if capture is not None:
                out_x, out_d = capture.x_norm, capture.drive_norm
                count = capture.n_samples
                pos0 = (capture.t0_s - (run.t_origin_s + rec0 / fs)) * fs
                dpos = fs / capture.sample_rate_hz
            elif outputs is not None:
                out_x, out_d, (p0, dp, count) = outputs
                pos0 = p0 - rec0
                dpos = dp
            else:
                out_x, out_d, count, pos0, dpos = _EMPTY, _EMPTY, 0, 0.0, 1.0
            a, b = u - rec0, stop - rec0
            j0 = math.ceil(a / grid - 1e-7)
            j1 = math.floor(b / grid + 1e-7)
            if j1 <= j0:
                pieces = ((a, b - a, 1),)
            else:
                pieces = ((a, j0 * grid - a, 1), (j0 * grid, grid, j1 - j0), (j1 * grid, b - j1 * grid, 1))
            for p_start, du, n_steps in pieces:
                if du <= 1e-7:
                    continue
                p_end = p_start + du * n_steps
                if frozen_gap is not None:
                    g0 = g1 = frozen_gap
                else:
                    g0 = self._gap_norm_at(run.t_origin_s + (rec0 + p_start) / fs + gap_shift_s)
                    g1 = self._gap_norm_at(run.t_origin_s + (rec0 + p_end) / fs + gap_shift_s)
                dt_step = du / fs
                a_dc = -math.expm1(-dt_step / cfg.ac_coupling_tau_s)
                a_ms = -math.expm1(-dt_step / cfg.rms_tau_s)
                saved = state.copy()
                k_first = sk.integrate_stream(
                    state, drive, n_drive, nxt, run.hold_value, run.drive_scale, p_start, du, n_steps,
                    du * hs, self._inv_q, g0, (g1 - g0) / n_steps, self._fp, a_dc, a_ms,
                    out_x, out_d, k_first, count, pos0, dpos, stats)
                if not (math.isfinite(state[sk.ST_X]) and math.isfinite(state[sk.ST_V])):
                    state[:] = saved
                    raise InstrumentError(
                        f"virtual AFM: integration diverged at gap {g0 * self._a0_nm:.3g} nm "
                        "(tip driven far into the sample)")
                self.integrated_steps += n_steps
            if capture is not None:
                capture.computed = k_first
            u = stop


_EMPTY = np.zeros(1)


def _mean_var(stats) -> tuple[float, float]:
    n = stats[sk.SS_N]
    mean = stats[sk.SS_SUM_X] / n
    return mean, max(stats[sk.SS_SUM_XX] / n - mean * mean, 0.0)


def _lowpass_ramp(y0: float, u0: float, rate: float, dt: float, tau: float) -> float:
    """First-order low-pass y' = (u - y)/tau after ``dt`` with the input ramping
    u(t) = u0 + rate t (exact)."""
    return u0 + rate * (dt - tau) + (y0 - u0 + rate * tau) * math.exp(-dt / tau)
