"""Time stepping of the virtual AFM: the lazy, multi-rate integration behind ``sync()``.

``PlantStepper`` is the part of ``VirtualAFM`` that advances the cantilever through the
generator's sample stream; ``VirtualAFM`` (``afm_lab.sim.plant.virtual_afm``) adds the Z chain,
the ground truth and the instrument-facing calls. The stepper expects the attributes
``VirtualAFM.__init__`` sets (``_state``, ``_t``, ``_gen``, ``_capture``, ``config``, the
normalization constants) and its ``_gap_norm_at(t)`` and ``_convert(capture)``.

Time stepping (multi-rate), and what it approximates:

* Digitizer windows are integrated sample by sample (every RK4 step, including any Z
  change made inside the window): exact to the integrator's accuracy. They are
  integrated in chunks of ``CAPTURE_CHUNK_S`` (ending after fixed sample indices, on the
  step grid below, so the cut points do not depend on which thread integrates); between
  two chunks ``_advance_to`` may hand the plant lock to waiting threads, and it never
  keeps local state across that (each piece restarts from the plant's own state).
* Z commands queued by the DAQ while the plant lagged the clock (``_z_queue``, clock
  time and volts) are applied exactly at their times: integration stops there.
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

import numpy as np
from scipy.signal import lfilter

from afm_lab.errors import InstrumentError
from afm_lab.sim.physics import stream_kernel as sk
from afm_lab.sim.plant.fgen_player import FgenPlayer

#: Longest kernel call, samples: the gap (drift, creep) is linear inside one call.
_CHUNK_SAMPLES = 1 << 16
#: Waveforms whose period is remembered (a sweep rewrites waveforms: keep few alive).
_PERIOD_CACHE_SIZE = 4
#: Relative size of a Fourier bin that counts as part of a waveform (finds the period).
_BIN_THRESHOLD = 1e-4
#: Simulated time per digitizer chunk, s: a record is integrated in chunks of this length
#: and the plant lock is handed over between two (about 1.4 ms of compute at 25 MS/s).
CAPTURE_CHUNK_S = 1e-3
#: Digitizer channels of the virtual AFM.
PHOTODIODE_CHANNEL = "0"
DRIVE_MONITOR_CHANNEL = "1"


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


class Capture:
    """One digitizer window being filled by the plant: ``n_samples`` at ``sample_rate_hz``
    from ``t0_s`` on ``channel``. ``filled`` samples are ready in ``volts`` (analog volts
    at the digitizer input, before the digitizer's own quantization)."""

    def __init__(self, t0_s: float, sample_rate_hz: float, n_samples: int, channel: str,
                 noise_v: np.ndarray | None, bandwidth_hz: float | None) -> None:
        self.t0_s = float(t0_s)
        self.sample_rate_hz = float(sample_rate_hz)
        self.n_samples = int(n_samples)
        self.channel = channel
        # Only the channel's own quantity is kept (a 1-element array tells the kernel to
        # skip the other one), so a 4 M-sample record costs two arrays, not three.
        monitor = channel == DRIVE_MONITOR_CHANNEL
        self.x_norm = np.zeros(1 if monitor else self.n_samples)
        self.drive_norm = np.zeros(self.n_samples if monitor else 1)
        self.volts = np.zeros(self.n_samples)
        self.computed = 0  # samples integrated
        #: Samples per integration chunk (chunk ends at multiples of it: the cut points
        #: do not depend on which thread integrates or when).
        self.chunk_samples = max(1, int(round(CAPTURE_CHUNK_S * self.sample_rate_hz)))
        self.filled = 0  # samples converted to volts
        self._noise = noise_v
        self._lp = None
        if bandwidth_hz is not None:
            a = math.exp(-2.0 * math.pi * bandwidth_hz / self.sample_rate_hz)
            self._lp = (np.array([1.0 - a]), np.array([1.0, -a]))
        self._zi = None

    @property
    def t_end_s(self) -> float:
        return self.t0_s + self.n_samples / self.sample_rate_hz

    def sample_time_s(self, k: int) -> float:
        return self.t0_s + k / self.sample_rate_hz

    def convert(self, to_volts_x: float, to_volts_drive: float) -> None:
        """Turn newly integrated samples into volts (band limit, then noise)."""
        a, b = self.filled, self.computed
        if b <= a:
            return
        if self.channel == DRIVE_MONITOR_CHANNEL:
            self.volts[a:b] = self.drive_norm[a:b] * to_volts_drive
        else:
            seg = self.x_norm[a:b] * to_volts_x
            if self._lp is not None:
                if self._zi is None:
                    self._zi = np.array([seg[0] * -self._lp[1][1]])
                seg, self._zi = lfilter(self._lp[0], self._lp[1], seg, zi=self._zi)
            if self._noise is not None:
                seg = seg + self._noise[a:b]
            self.volts[a:b] = seg
        self.filled = b

    @property
    def complete(self) -> bool:
        return self.filled >= self.n_samples


@dataclass
class _Generation:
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
    """Integration engine of ``VirtualAFM`` (see the module docstring)."""

    def _pos_now(self, run: _Run) -> float:
        return (self._t - run.t_origin_s) * run.fs

    def _current_run(self) -> _Run:
        """The drive from now on, as long as it does not change."""
        res_samples = lambda fs: fs / self.config.resonance_hz  # noqa: E731
        gen = self._gen
        if gen is None:
            fs = self._idle_fs
            return _Run(None, math.inf, 0.0, 0.0, math.inf, fs, self._t, res_samples(fs), 0.0)
        fs = gen.sample_rate_hz
        scale = gen.gain_v * self.config.drive_gain_nm_per_v * self._inv_q / self._a0_nm
        player = gen.player
        it = player.item()
        t_origin = self._t - it.offset / fs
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

    def _advance_to(self, t_end: float, *, hand_over: bool = False,
                    capture_chunks: float = math.inf) -> None:
        """Integrate up to ``t_end`` (s), applying the queued Z commands at their times.

        ``capture_chunks``: how many digitizer chunks this call may finish before it
        stops short of ``t_end`` (the DAQ side on a wall clock takes one). ``hand_over``:
        between two chunks let waiting threads have the lock (the caller holds it once).
        """
        chunks = 0
        while True:
            self._apply_due_z_commands()
            if self._t >= t_end:
                break
            with self._z_lock:
                t_stop = min(t_end, self._z_queue[0][0]) if self._z_queue else t_end
            if not self._advance_until(t_stop):
                continue
            chunks += 1
            cap = self._capture
            if cap is not None:
                self._convert(cap)
            if chunks >= capture_chunks:
                break
            if hand_over and cap is not None:
                self._between_chunks(cap)
        if self._capture is not None:
            self._convert(self._capture)

    def _apply_due_z_commands(self) -> None:
        while True:
            with self._z_lock:
                if not (self._z_queue and self._z_queue[0][0] <= self._t):
                    return
                _t_w, volts = self._z_queue.pop(0)
            self._apply_z_command_v(volts)

    def _between_chunks(self, cap: Capture) -> None:
        """Hand the lock to waiting threads (DAQ reads) between two digitizer chunks, and
        tell the chunk listener (with the lock released)."""
        hook = self.on_capture_chunk
        self._publish_latest()
        self.lock.hand_over((lambda: hook(cap)) if hook is not None else None)

    def _advance_until(self, t_end: float) -> bool:
        """Integrate towards ``t_end``; True if it stopped early at the end of a digitizer
        chunk (time is then the chunk's end)."""
        while self._t < t_end:
            run = self._current_run()
            u = self._pos_now(run)
            n_end = (t_end - self._t) * run.fs
            n = min(run.run_end - u, n_end)
            chunk_end = False
            if n > 0:
                reached = self._play(run, u, u + n)
                if reached < u + n - 1e-9:
                    n, chunk_end = reached - u, True
            else:
                n = max(run.run_end - u, 0.0)  # float residue at an item's end
            if self._gen is not None:
                self._gen.player.advance(max(n, 1e-12))
                self._gen.pos_samples += n
                self._t = self._gen.t_start_s + self._gen.pos_samples / self._gen.sample_rate_hz
            else:
                self._t += n / run.fs
            if chunk_end:
                return True
            if n >= n_end - 1e-9:
                self._t = max(self._t, t_end)
                break
        return False

    def _play(self, run: _Run, u_a: float, u_b: float) -> float:
        """Integrate run positions [u_a, u_b): digitizer windows fully, the rest with
        period skipping. Stops early (returning the position reached) at the end of a
        digitizer chunk that is not the window's last; otherwise returns ``u_b``."""
        u = u_a
        while u < u_b - 1e-9:
            cap = self._capture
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
                        self._span(run, self._state, u, p_chunk, sk.new_stats(), capture=cap)
                        return p_chunk
                stop = min(p_last + 1e-6, u_b)
                self._span(run, self._state, u, stop, sk.new_stats(), capture=cap)
                u = stop
                continue
            self._free(run, u, u_b)
            return u_b
        return u_b

    def _settle_tol(self) -> float:
        """Settle tolerance in use (``settle_tol_override`` while ``engage`` runs)."""
        override = getattr(self, "_settle_tol_override", None)
        return override if override is not None else self.config.settle_tol_norm

    def _grid(self, run: _Run) -> tuple[int, float]:
        """Steps per drive period and the step in samples (see ``_span``)."""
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
        if not (math.isfinite(state[0]) and math.isfinite(state[1])):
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
            states = [state[:2].copy()]
            for _k in range(4):
                self._settle_kernel(run, state, u + done * run.period, 1, gap_at(done), gap_at(done + 1),
                                    stats, confirm=10**9)
                done += 1
                states.append(state[:2].copy())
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
                            state[:2] = fixed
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
            self._span(run, self._state, u_a, u_b, sk.new_stats())
            return
        u = math.ceil(u_a / grid - 1e-7) * grid  # onto the period-locked step grid
        if u > u_a + 1e-7:
            self._span(run, self._state, u_a, u, sk.new_stats())
        else:
            u = u_a
        head_max = min(self._head_budget(run), int((u_b - u) / p) - tail - 1)
        stats = sk.new_stats()
        n = self._settle_head(
            run, self._state, u, head_max,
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
            st = self._state
            st[sk.ST_DC] = _lowpass_ramp(st[sk.ST_DC], mean0, 0.0, dt, cfg.ac_coupling_tau_s)
            st[sk.ST_MS] = _lowpass_ramp(st[sk.ST_MS], var0, 0.0, dt, cfg.rms_tau_s)
            u += q * p
            self.skipped_periods += q
            if n < 0:
                self.unsettled_skips += 1
        self._span(run, self._state, u, u_b, sk.new_stats())

    def _settle_copy(self, state, run: _Run, gap_norm: float, stats=None) -> bool:
        """Integrate whole periods on ``state`` (in place) at a frozen gap until settled."""
        st = sk.new_stats() if stats is None else stats
        u = self._pos_now(run)
        total = max(2, self._head_budget(run))
        # Whole periods from u keep the drive phase of u: time does not move.
        n = self._settle_head(run, state, u, total, gap_norm, gap_norm, st)
        return n > 0

    def _span(self, run: _Run, state, u_a: float, u_b: float, stats, capture: Capture | None = None,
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
                if not (math.isfinite(state[0]) and math.isfinite(state[1])):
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
