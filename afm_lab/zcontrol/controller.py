"""The Z controller: continuous transfer function (or PI gains) -> ZOH-discrete state space,
feedback low-pass filter, reference, operator step, output limits, anti-windup, hold.

One ``tick(error_v)`` per loop period (thesis Figure 3.16):

    filtered = LPF(error)                        first order, tau = LAB.zloop_filter_tau_s
    e_c      = polarity * (filtered - reference)
    u_ctrl   = C(z) e_c                          ZOH discretization of C(s)
    output   = clip(u_ctrl + step, limits)        DAQ volts to the x50 amplifier

Sign convention: the error is RMS amplitude - setpoint; tip too close ->
negative error -> the Z command must go DOWN (retract). With ``polarity = +1`` (default)
and a controller with positive low-frequency gain, a negative error lowers the output, so
positive PI gains are the stable choice against the plant (Z up -> gap down -> amplitude
down -> error down). ``polarity = -1`` is for a chain with the opposite sign (an
inverting amplifier, or a setpoint defined the other way round).

Thread safety: ``set_step_v``/``add_step_nm``/``enable``/``hold``/``set_reference_v`` may
be called from any thread; they take effect at the next tick. ``tick`` itself is called by
one thread (the loop). A new controller takes over from a running one bumplessly with
``take_over_from`` (the loop calls it at a tick boundary: ``ZLoop.set_controller``).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from afm_lab.config.limits import DAQ_6221, LAB
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.zcontrol.resolution import z_command_limits_v, z_nm_per_daq_v

#: A continuous pole closer to the origin than this (relative to the largest pole
#: magnitude, or absolutely) counts as an integrator.
_ORIGIN_TOL = 1e-9
#: Largest |pole| x period a ZOH discretization takes: such a pole has died out 1e6
#: time constants before the next sample already; beyond it the matrix exponential
#: overflows (``den = 1e-300, 1``).
MAX_POLE_TIMES_PERIOD = 1e6


@dataclass(frozen=True)
class DiscreteSS:
    """Discrete state space x[k+1] = A x[k] + B e[k], u[k] = C x[k] + D e[k] (SISO)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    period_s: float

    @property
    def n_states(self) -> int:
        return int(self.a.shape[0])

    def steady_state(self, e: float) -> np.ndarray:
        """State that stays put under a constant input ``e`` (needs no pole at z = 1)."""
        if self.n_states == 0:
            return np.zeros(0)
        return np.linalg.solve(np.eye(self.n_states) - self.a, self.b * e)

    def simulate(self, e: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """Output sequence for an input sequence (no limits); for tests and plots."""
        x = np.zeros(self.n_states) if x0 is None else np.array(x0, dtype=float)
        out = np.empty(len(e))
        for k, ek in enumerate(np.asarray(e, dtype=float)):
            out[k] = float(self.c @ x) + self.d * ek
            x = self.a @ x + self.b * ek
        return out


def _coeffs(arr) -> list[float]:
    """Coefficients as plain floats (for messages: ``[1e-300, 1.0]``)."""
    return [float(x) for x in np.ravel(arr)]


def _trim(coeffs, field: str) -> np.ndarray:
    try:
        arr = np.atleast_1d(np.asarray(coeffs, dtype=float))
    except (TypeError, ValueError):
        raise InputError(field, coeffs, "a list of numbers (highest power of s first)") from None
    if arr.ndim != 1 or arr.size == 0:
        raise InputError(field, coeffs, "a non-empty list of numbers (highest power of s first)")
    if not np.all(np.isfinite(arr)):
        raise InputError(field, coeffs, "every coefficient must be finite")
    arr = np.trim_zeros(arr, "f")
    if arr.size == 0:
        raise InputError(field, coeffs, "not all coefficients may be zero")
    return arr


def check_continuous_tf(num, den) -> tuple[np.ndarray, np.ndarray]:
    """Validate a continuous controller C(s) = num(s)/den(s) (highest power first).

    Refuses (InputError): non-finite or all-zero coefficients; an improper TF (numerator
    degree above the denominator's: it cannot be realized); poles in the right half plane
    or on the imaginary axis away from the origin; more than one pole at the origin; a
    negative low-frequency gain (that is positive feedback with this chain: flip
    ``polarity`` instead). Returns the trimmed (num, den).
    """
    num_a = _trim(num, "num")
    den_a = _trim(den, "den")
    if num_a.size > den_a.size:
        raise InputError(
            "num", _coeffs(num_a), f"degree <= denominator degree {den_a.size - 1}",
            "the transfer function is improper (more zeros than poles)",
        )
    poles = np.roots(den_a) if den_a.size > 1 else np.zeros(0)
    scale = max(1.0, float(np.max(np.abs(poles)))) if poles.size else 1.0
    at_origin = np.abs(poles) <= _ORIGIN_TOL * scale
    if np.count_nonzero(at_origin) > 1:
        raise InputError("den", _coeffs(den_a), "at most one pole at s = 0",
                         "two or more integrators make the loop unstable-looking")
    others = poles[~at_origin]
    if np.any(others.real >= -_ORIGIN_TOL * scale):
        bad = [complex(p) for p in others if p.real >= -_ORIGIN_TOL * scale]
        raise InputError("den", _coeffs(den_a), "every pole except one integrator in Re(s) < 0",
                         f"unstable-looking poles {bad}")
    # Low-frequency gain sign: ratio of the lowest-order non-zero coefficients.
    n_low = num_a[np.nonzero(num_a)[0][-1]]
    d_low = den_a[np.nonzero(den_a)[0][-1]]
    if n_low / d_low < 0:
        raise InputError("num", _coeffs(num_a), "positive low-frequency gain",
                         "a negative gain is positive feedback here; use polarity=-1 if the chain is inverted")
    return num_a, den_a


def discretize_zoh(num, den, period_s: float, field: str = "den") -> DiscreteSS:
    """ZOH discretization of C(s) at ``period_s`` with ``scipy.signal.cont2discrete``.

    InputError naming ``field`` for a pole faster than ``MAX_POLE_TIMES_PERIOD /
    period_s`` rad/s, or coefficients whose state space is not finite (a vanishing
    leading coefficient)."""
    from scipy import signal  # here, not at import: the Z loop's process starts without scipy

    _check_period(period_s)
    den_a = np.atleast_1d(np.asarray(den, dtype=float))
    with np.errstate(all="ignore"):
        poles = np.roots(den_a) if den_a.size > 1 else np.zeros(0)
        if poles.size and not (np.all(np.isfinite(poles))
                               and float(np.max(np.abs(poles))) * period_s <= MAX_POLE_TIMES_PERIOD):
            raise InputError(field, _coeffs(den_a), f"poles with |s| <= {MAX_POLE_TIMES_PERIOD / period_s:.3g} rad/s "
                             f"({MAX_POLE_TIMES_PERIOD:g} / period_s)", "a vanishing leading coefficient?")
        try:
            a, b, c, d = signal.tf2ss(num, den)
        except (ValueError, np.linalg.LinAlgError, ZeroDivisionError):
            a = None
        if a is None or not all(np.all(np.isfinite(m)) for m in (a, b, c, d)):
            raise InputError(field, _coeffs(den_a), "coefficients with a finite state space",
                             "a vanishing leading coefficient or a huge gain?")
    if a.size == 0:
        return DiscreteSS(np.zeros((0, 0)), np.zeros(0), np.zeros(0), float(np.ravel(d)[0]), period_s)
    try:
        ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, d), period_s, method="zoh")
    except (ValueError, np.linalg.LinAlgError):
        ad = None
    if ad is None or not all(np.all(np.isfinite(m)) for m in (ad, bd, cd, dd)):
        raise InputError(field, _coeffs(den_a), f"a transfer function a ZOH at {period_s:g} s can represent",
                         "the discrete state space is not finite")
    eig = np.abs(np.linalg.eigvals(ad))
    if np.any(eig > 1.0 + 1e-9):  # cannot happen after the continuous check; kept as a guard
        raise InputError(field, _coeffs(den), "discrete poles inside the unit circle", f"|z| = {eig.max()}")
    return DiscreteSS(np.asarray(ad, float), np.ravel(bd).astype(float), np.ravel(cd).astype(float),
                      float(np.ravel(dd)[0]), period_s)


MAX_FILTER_TAU_S = LAB.zloop_max_filter_tau_s
#: Largest |reference| of the error signal (V): the widest DAQ input range.
MAX_REFERENCE_V = max(DAQ_6221.ai_ranges_v)


def check_filter_tau_s(tau_s: float) -> None:
    """InputError unless 0 <= ``tau_s`` <= ``MAX_FILTER_TAU_S`` seconds (0: no filter)."""
    x = _real(tau_s)
    if x is None or not 0 <= x <= MAX_FILTER_TAU_S:
        raise InputError("filter_tau_s", tau_s, f"a number of seconds >= 0 and <= {MAX_FILTER_TAU_S:g} (0 = no filter)")


def low_pass_zoh(tau_s: float, period_s: float) -> DiscreteSS:
    """First-order low-pass 1/(tau s + 1), ZOH-discretized; ``tau_s = 0`` is a pass-through."""
    check_filter_tau_s(tau_s)
    if tau_s == 0:
        return DiscreteSS(np.zeros((0, 0)), np.zeros(0), np.zeros(0), 1.0, period_s)
    return discretize_zoh([1.0], [tau_s, 1.0], period_s, field="filter_tau_s")


def _real(value) -> float | None:
    """``value`` as a finite float (numpy scalars included), else None."""
    if isinstance(value, bool):
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _check_period(period_s: float) -> None:
    if not ((_real(period_s) or 0.0) > 0):
        raise InputError("period_s", period_s, "a finite number of seconds > 0")


def check_loop_period(period_s: float) -> None:
    """InputError unless ``period_s`` is within ``LAB.zloop_period_range_s`` (seconds):
    a shorter period than a DAQ read and write take is an overrun on every tick."""
    lo, hi = LAB.zloop_period_range_s
    x = _real(period_s)
    if x is None or not lo <= x <= hi:
        raise InputError("period_s", period_s, f"{lo:g} <= period <= {hi:g} s")


@dataclass(frozen=True)
class TickResult:
    """What one controller tick produced (volts)."""

    filtered_error_v: float
    control_v: float  # controller contribution before the step and the limits
    step_v: float
    output_v: float  # what goes to the DAQ
    saturated: bool
    enabled: bool


class ZController:
    """Discrete Z controller with filter, reference, step, limits, anti-windup and hold.

    Build with ``from_pi`` or ``from_tf``. Output limits default to
    ``z_command_limits_v()`` (DAQ +/-10 V intersected with the piezo range / 50, i.e.
    +/-4.4 V); narrower limits are allowed, wider ones raise ``LimitExceeded``.
    """

    #: PI gains when built by ``from_pi`` (None for any other transfer function).
    kp: float | None = None
    ki: float | None = None

    def __init__(
        self,
        num,
        den,
        period_s: float = LAB.zloop_period_s,
        *,
        filter_tau_s: float = LAB.zloop_filter_tau_s,
        reference_v: float = LAB.zloop_reference_v,
        polarity: int = 1,
        output_limits_v: tuple[float, float] | None = None,
        anti_windup: bool = True,
        initial_output_v: float = 0.0,
    ) -> None:
        check_loop_period(period_s)
        self.num, self.den = check_continuous_tf(num, den)
        self.period_s = float(period_s)
        self.ss = discretize_zoh(self.num, self.den, self.period_s)
        self._lock = threading.Lock()
        self.set_filter_tau_s(filter_tau_s)
        if polarity not in (1, -1):
            raise InputError("polarity", polarity, "+1 or -1")
        self.polarity = int(polarity)
        self.anti_windup = bool(anti_windup)
        self._hw_limits_v = z_command_limits_v()
        self.set_output_limits_v(*(output_limits_v or self._hw_limits_v))
        self.set_reference_v(reference_v)
        self._nm_per_v = z_nm_per_daq_v()
        self._x = np.zeros(self.ss.n_states)
        self._xf = np.zeros(self.filter.n_states)
        self._filter_primed = False
        self._step_v = 0.0
        self._pending_step_v: float | None = None
        self._enabled = True
        self._pending_enable: bool | None = None
        self._held_control_v = 0.0
        self._bumpless_pending = True  # the first tick lines the state up with the output
        self._line_up_at_rest = False  # a take-over lines it up with the modes at rest
        self._last_output_v = 0.0
        self.set_initial_output_v(initial_output_v)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_pi(cls, kp: float, ki: float, period_s: float = LAB.zloop_period_s, **kw) -> "ZController":
        """PI controller C(s) = kp + ki / s (kp in V/V, ki in V/(V s)); both >= 0, not both 0.

        The sign of the action is ``polarity`` (see the module docstring)."""
        for name, value in (("kp", kp), ("ki", ki)):
            if _real(value) is None or value < 0:
                raise InputError(name, value, "a finite number >= 0 (set the sign with polarity)")
        if kp == 0 and ki == 0:
            raise InputError("ki", ki, "kp and ki cannot both be 0")
        ctl = cls([kp], [1.0], period_s, **kw) if ki == 0 else cls([kp, ki], [1.0, 0.0], period_s, **kw)
        ctl.kp, ctl.ki = float(kp), float(ki)
        return ctl

    @classmethod
    def from_tf(cls, num, den, period_s: float = LAB.zloop_period_s, **kw) -> "ZController":
        """Controller from a continuous transfer function num(s)/den(s), highest power first."""
        return cls(num, den, period_s, **kw)

    @classmethod
    def default(cls, period_s: float = LAB.zloop_period_s, **kw) -> "ZController":
        """The PI used when none is given: ``default_pi_gains()`` for this chain."""
        kp, ki = default_pi_gains(filter_tau_s=kw.get("filter_tau_s", LAB.zloop_filter_tau_s))
        return cls.from_pi(kp, ki, period_s, **kw)

    # -- settings (any thread) ----------------------------------------------------------
    def __getstate__(self) -> dict:
        """Pickled without its lock (a controller is sent to the Z loop's process)."""
        state = self.__dict__.copy()
        del state["_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def set_filter_tau_s(self, tau_s: float) -> None:
        """Change the feedback filter time constant (resets the filter at the next tick)."""
        filt = low_pass_zoh(tau_s, self.period_s)
        with self._lock:
            self.filter_tau_s = float(tau_s)
            self.filter = filt
            self._xf = np.zeros(filt.n_states)
            self._filter_primed = False

    def set_reference_v(self, reference_v: float) -> None:
        """Reference the filtered error is compared with (V, default 0)."""
        x = _real(reference_v)
        if x is None or abs(x) > MAX_REFERENCE_V:
            raise InputError("reference_v", reference_v, f"|reference| <= {MAX_REFERENCE_V:g} V (the error input range)")
        with self._lock:
            self.reference_v = float(reference_v)

    def set_output_limits_v(self, lo_v: float, hi_v: float) -> None:
        """Output clip range (DAQ volts); must lie inside the hardware range."""
        hw_lo, hw_hi = self._hw_limits_v
        if not (math.isfinite(lo_v) and math.isfinite(hi_v) and lo_v < hi_v):
            raise InputError("output_limits_v", (lo_v, hi_v), "finite (lo, hi) with lo < hi")
        if lo_v < hw_lo - 1e-12 or hi_v > hw_hi + 1e-12:
            raise LimitExceeded("output_limits_v", (lo_v, hi_v), f"within [{hw_lo}, {hw_hi}] V",
                                "DAQ AO range intersected with the piezo range / amplifier gain")
        with self._lock:
            self.output_limits_v = (float(lo_v), float(hi_v))

    def set_initial_output_v(self, output_v: float) -> None:
        """Output to start (or restart) from, bumplessly: the next tick outputs this."""
        lo, hi = self.output_limits_v
        if not (math.isfinite(output_v) and lo <= output_v <= hi):
            raise LimitExceeded("initial_output_v", output_v, f"within [{lo}, {hi}] V")
        with self._lock:
            self._held_control_v = float(output_v) - self._step_v
            self._last_output_v = float(output_v)
            self._bumpless_pending = True

    def check_step_v(self, step_v: float) -> float:
        """Raise LimitExceeded unless ``step_v`` is a finite step within the output span."""
        span = self.output_limits_v[1] - self.output_limits_v[0]
        if _real(step_v) is None or abs(step_v) > span:
            raise LimitExceeded("step_v", step_v, f"|step| <= {span} V (the output span)")
        return float(step_v)

    def set_step_v(self, step_v: float) -> None:
        """Set the operator step (V, added to the controller output) from the next tick."""
        self.check_step_v(step_v)
        with self._lock:
            self._pending_step_v = float(step_v)

    def add_step_nm(self, dz_nm: float) -> float:
        """Add ``dz_nm`` of Z extension to the step (positive = sample towards the tip,
        gap smaller); returns the new step in volts. Applied at the next tick."""
        if _real(dz_nm) is None:
            raise InputError("dz_nm", dz_nm, "a finite number of nm")
        new = self.step_v + dz_nm / self._nm_per_v
        self.set_step_v(new)
        return new

    @property
    def step_v(self) -> float:
        """The step in effect (or pending for the next tick)."""
        with self._lock:
            return self._step_v if self._pending_step_v is None else self._pending_step_v

    @property
    def nm_per_v(self) -> float:
        return self._nm_per_v

    def enable(self) -> None:
        """Close the loop (bumpless: the next output equals the last one)."""
        with self._lock:
            self._pending_enable = True

    def hold(self) -> None:
        """Freeze the controller contribution at its last value (the step still applies).
        The filter keeps tracking the error so a later ``enable`` is smooth."""
        with self._lock:
            self._pending_enable = False

    disable = hold

    @property
    def enabled(self) -> bool:
        with self._lock:
            return self._enabled if self._pending_enable is None else self._pending_enable

    @property
    def last_output_v(self) -> float:
        return self._last_output_v

    # -- the tick (loop thread) ---------------------------------------------------------
    def tick(self, error_v: float) -> TickResult:
        """Advance one period with the measured error (V); returns what to write.

        A non-finite reading leaves the state alone and repeats the last output."""
        with self._lock:
            return self._tick_locked(float(error_v))

    def _tick_locked(self, error_v: float) -> TickResult:
        # Mode first (a hold keeps the control part under the old step), then the step.
        if self._pending_enable is not None:
            if self._pending_enable and not self._enabled:
                self._bumpless_pending = True
            elif not self._pending_enable and self._enabled:
                self._held_control_v = self._last_output_v - self._step_v
            self._enabled, self._pending_enable = self._pending_enable, None
        if self._pending_step_v is not None:
            self._step_v, self._pending_step_v = self._pending_step_v, None
        step, ref = self._step_v, self.reference_v
        lo, hi = self.output_limits_v
        enabled = self._enabled
        if not math.isfinite(error_v):
            out = min(max(self._last_output_v, lo), hi)
            self._last_output_v = out
            return TickResult(math.nan, out - step, step, out, False, enabled)

        saved = (self._xf.copy() if hasattr(self._xf, "copy") else self._xf, self._filter_primed)
        with np.errstate(over="ignore", invalid="ignore"):
            filtered = self._filter(error_v)
        e_c = self.polarity * (filtered - ref)
        if not math.isfinite(e_c):
            # An absurd reading (|e| near the float limit) overflowed the filter: treat it
            # like a non-finite reading, so the state stays usable and the output finite.
            self._xf, self._filter_primed = saved
            out = min(max(self._last_output_v, lo), hi)
            self._last_output_v = out
            return TickResult(math.nan, out - step, step, out, False, enabled)
        ss = self.ss
        if enabled:
            if self._bumpless_pending:
                if self._line_up_at_rest:
                    self._line_up_state_at_rest(self._held_control_v, e_c)
                    self._line_up_at_rest = False
                else:
                    self._line_up_state(self._held_control_v, e_c)
                self._bumpless_pending = False
            control = float(ss.c @ self._x) + ss.d * e_c if ss.n_states else ss.d * e_c
        else:
            control = self._held_control_v
        raw = control + step
        out = min(max(raw, lo), hi)
        saturated = out != raw
        if not math.isfinite(raw):
            raw = hi if raw > 0 else lo  # overflowed control: saturate, keep the state
            out, saturated = raw, True
            self._last_output_v = out
            if enabled:
                self._held_control_v = out - step
            return TickResult(filtered, control, step, out, saturated, enabled)
        if enabled and ss.n_states:
            with np.errstate(over="ignore", invalid="ignore"):
                x_next = ss.a @ self._x + ss.b * e_c
            if not np.all(np.isfinite(x_next)):
                x_next = self._x  # never let an overflow poison the integrator
            if saturated and self.anti_windup:
                # Conditional integration: do not let the state push further into the limit.
                delta = float(ss.c @ (x_next - self._x))
                if (raw > hi and delta > 0) or (raw < lo and delta < 0):
                    x_next = self._x
            self._x = x_next
        if enabled:
            self._held_control_v = out - step
        self._last_output_v = out
        return TickResult(filtered, control, step, out, saturated, enabled)

    def _filter(self, error_v: float) -> float:
        f = self.filter
        if f.n_states == 0:
            return f.d * error_v
        if not self._filter_primed:
            # Start at steady state on the first reading: no 2 s transient from zero.
            self._xf = f.steady_state(error_v)
            self._filter_primed = True
        y = float(f.c @ self._xf) + f.d * error_v
        self._xf = f.a @ self._xf + f.b * error_v
        return y

    def _line_up_state(self, control_v: float, e_c: float) -> None:
        """Bumpless transfer: move the state (least-norm) so C x + D e = control_v."""
        ss = self.ss
        if ss.n_states == 0:
            return
        cc = float(ss.c @ ss.c)
        if cc == 0:
            return
        resid = control_v - (float(ss.c @ self._x) + ss.d * e_c)
        self._x = self._x + ss.c * (resid / cc)

    def take_over_from(self, previous: "ZController") -> None:
        """Bumpless controller change: continue where ``previous`` (the controller in
        effect until now) left off, from the next tick.

        Taken over: the operator step (and a step or enable/hold still pending), the
        enabled/held state, the last output and the held control part, and the feedback
        filter's state when both filters have the same time constant (otherwise this
        filter starts at steady state on the next reading). The controller state is then
        lined up at the next enabled tick (``_line_up_state``) so that its output for the
        error of that tick equals the previous controller's last control part: no jump
        in Z (``_line_up_state_at_rest``). For a PI (``u = kp e + ki x``) that is
        ``ki x = u_last - kp e``: the new integral takes up whatever the new proportional
        term does not give. For a general transfer function its modes other than the
        integrator start at their steady state for the present error (no transient of
        their own after the switch) and the integrator takes up the rest; without an
        integrator, the least-norm correction along C. Output limits and the reference
        stay this controller's own."""
        if previous is self:
            return
        with previous._lock:
            snap = (previous._step_v, previous._pending_step_v, previous._enabled, previous._pending_enable,
                    previous._held_control_v, previous._last_output_v, previous.filter_tau_s,
                    previous._xf.copy(), previous._filter_primed)
        step, pend_step, enabled, pend_enable, held, last, tau, xf, primed = snap
        lo, hi = self.output_limits_v
        with self._lock:
            self._step_v, self._pending_step_v = step, pend_step
            self._enabled, self._pending_enable = enabled, pend_enable
            self._last_output_v = min(max(last, lo), hi)
            self._held_control_v = self._last_output_v - step if last != self._last_output_v else held
            if tau == self.filter_tau_s and xf.shape == self._xf.shape:
                self._xf, self._filter_primed = xf, primed
            self._x = np.zeros(self.ss.n_states)
            self._bumpless_pending = True
            self._line_up_at_rest = True

    def _line_up_state_at_rest(self, control_v: float, e_c: float) -> None:
        """Bumpless take-over: the state whose modes other than the integrator sit at
        their steady state for the error ``e_c`` (they do not relax after the switch), the
        integrator taking up the rest so that C x + D e = ``control_v``. For a PI that is
        the integral = (``control_v`` - kp e) / ki. Without an integrator (or with modes
        the eigen-decomposition cannot separate: repeated poles) the steady state plus the
        least-norm correction along C (``_line_up_state``)."""
        ss = self.ss
        n = ss.n_states
        if n == 0:
            return
        lam, vec = np.linalg.eig(ss.a)
        integ = np.abs(lam - 1.0) < 1e-9
        ok = np.linalg.cond(vec) < 1e8 and np.count_nonzero(integ) <= 1
        if ok:
            b_m = np.linalg.solve(vec, ss.b.astype(complex))
            c_m = ss.c @ vec
            z = np.zeros(n, dtype=complex)
            rest = ~integ
            z[rest] = b_m[rest] * e_c / (1.0 - lam[rest])
            if np.any(integ):
                i = int(np.flatnonzero(integ)[0])
                if abs(c_m[i]) > 0:
                    z[i] = (control_v - ss.d * e_c - complex(c_m[rest] @ z[rest])) / c_m[i]
            x = np.real(vec @ z)
            if np.all(np.isfinite(x)):
                self._x = x
                if np.any(integ):
                    return
        self._line_up_state(control_v, e_c)

    def reset(self, output_v: float = 0.0) -> None:
        """Forget the history; the next tick outputs ``output_v`` (bumpless)."""
        with self._lock:
            self._x = np.zeros(self.ss.n_states)
            self._filter_primed = False
        self.set_initial_output_v(output_v)

    def settings(self) -> dict:
        """Snapshot for run files and reports."""
        return {
            "num": list(map(float, self.num)),
            "den": list(map(float, self.den)),
            "kp": getattr(self, "kp", None),
            "ki": getattr(self, "ki", None),
            "period_s": self.period_s,
            "filter_tau_s": self.filter_tau_s,
            "reference_v": self.reference_v,
            "polarity": self.polarity,
            "output_limits_v": list(self.output_limits_v),
            "anti_windup": self.anti_windup,
        }


def default_pi_gains(
    plant_gain_v_per_v: float | None = None,
    filter_tau_s: float = LAB.zloop_filter_tau_s,
    damping: float = 0.8,
) -> tuple[float, float]:
    """PI gains (kp, ki) for this chain.

    The plant seen by the controller, at low frequency, is Z command (V) -> error (V):
    ``nm_per_v`` (400 nm/V) x tapping sensitivity (about 1 nm amplitude per nm of gap) /
    ``LAB.photodiode_nm_per_v`` (15 nm/V) / sqrt(2) (RMS), about 19 V/V. With the filter
    1/(tau s + 1) and C = kp + ki/s the closed loop is tau s^2 + (1 + K kp) s + K ki;
    ``K kp = 1`` and the damping set the natural frequency
    ``wn = (1 + K kp) / (2 zeta tau)``, so ``ki = tau wn^2 / K``. The loop is slow on
    purpose (wn ~ 0.6 rad/s): an operator step stays in for many periods and thousands
    of cantilever cycles (thesis section 4.3.1).
    """
    k = plant_gain_v_per_v
    if k is None:
        k = z_nm_per_daq_v() / LAB.photodiode_nm_per_v / math.sqrt(2.0)
    if not (k > 0 and math.isfinite(k)):
        raise InputError("plant_gain_v_per_v", k, "a finite number > 0")
    check_filter_tau_s(filter_tau_s)
    if filter_tau_s == 0:
        return 0.0, 1.0 / k  # no filter: plain integrator with a 1 s closed-loop time constant
    kp = 1.0 / k
    try:
        wn = (1.0 + k * kp) / (2.0 * damping * filter_tau_s)
        ki = filter_tau_s * wn**2 / k
    except (OverflowError, ZeroDivisionError):
        ki = math.inf
    if not math.isfinite(ki):
        raise InputError("filter_tau_s", filter_tau_s, "a time constant the default PI gains can follow",
                         f"ki would be {ki}")
    return kp, ki


def pi_gains_or_default(kp: float | None, ki: float | None,
                        filter_tau_s: float = LAB.zloop_filter_tau_s) -> tuple[float, float]:
    """The PI gains (kp in V/V, ki in V/(V s)) an operator gave: both, or neither for
    ``default_pi_gains(filter_tau_s=filter_tau_s)``. Raises InputError naming the missing
    gain when only one is given: one gain beside a default the operator never saw would
    be a loop nobody asked for."""
    if (kp is None) != (ki is None):
        missing, given = ("ki", "kp") if ki is None else ("kp", "ki")
        raise InputError(missing, None, f"a value too when {given} is given (give both gains, or neither "
                                        "for the chain's default PI)")
    if kp is None or ki is None:
        return default_pi_gains(filter_tau_s=filter_tau_s)
    return kp, ki
