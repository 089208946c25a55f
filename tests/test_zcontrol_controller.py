"""ZController: ZOH discretization, refusals, filter, step, limits, anti-windup, hold."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import signal

from afm_lab.config.limits import DAQ_6221, LAB, Z_CHAIN
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.zcontrol import ZController, default_pi_gains, discretize_zoh, low_pass_zoh
from afm_lab.zcontrol.resolution import z_command_limits_v, z_nm_per_daq_v

PERIOD = LAB.zloop_period_s


# -- discretization ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "num, den",
    [
        ([0.05, 0.04], [1.0, 0.0]),  # PI
        ([2.0, 1.0], [0.5, 1.0]),  # lead-lag
        ([1.0], [1.0, 3.0, 2.0]),  # second-order low-pass
        ([0.3, 1.0, 2.0], [1.0, 4.0, 5.0, 0.0]),  # PID-like with filtered derivative
    ],
)
def test_zoh_matches_cont2discrete_and_the_continuous_step_response(num, den):
    ss = discretize_zoh(num, den, PERIOD)
    a, b, c, d = signal.tf2ss(num, den)
    ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, d), PERIOD, method="zoh")
    np.testing.assert_allclose(ss.a, ad)
    np.testing.assert_allclose(ss.b, bd.ravel())
    np.testing.assert_allclose(ss.c, cd.ravel())
    assert ss.d == pytest.approx(float(dd[0, 0]))
    # Same discrete transfer function as scipy's own TF-path discretization.
    zn, zd, _ = signal.cont2discrete((num, den), PERIOD, method="zoh")
    n = 60
    impulse = np.zeros(n)
    impulse[0] = 1.0
    np.testing.assert_allclose(ss.simulate(impulse), signal.lfilter(np.ravel(zn), zd, impulse), atol=1e-10)
    # A step is held constant between samples, so ZOH is exact at the sample instants.
    t = PERIOD * np.arange(n)
    _, y_cont = signal.step(signal.lti(num, den), T=t)
    y_disc = ss.simulate(np.ones(n))
    np.testing.assert_allclose(y_disc, y_cont, rtol=1e-6, atol=1e-9)


def test_pi_discrete_form_is_the_sampled_integrator():
    ctl = ZController.from_pi(0.5, 2.0, PERIOD, filter_tau_s=0.0)
    e = np.array([1.0, 1.0, -0.5, 0.25, 0.0])
    expected = 0.5 * e + 2.0 * PERIOD * np.concatenate([[0.0], np.cumsum(e)[:-1]])
    expected -= expected[0]  # bumpless start: the first output is the initial output (0 V)
    got = [ctl.tick(x).control_v for x in e]
    np.testing.assert_allclose(got, expected)


def test_low_pass_is_zoh_of_first_order_and_starts_at_steady_state():
    tau = LAB.zloop_filter_tau_s
    f = low_pass_zoh(tau, PERIOD)
    assert f.a[0, 0] == pytest.approx(math.exp(-PERIOD / tau))
    assert float(f.c @ f.b) == pytest.approx(1.0 - math.exp(-PERIOD / tau))
    # Filtered error of a constant input stays constant (primed at the first reading).
    ctl = ZController.from_pi(0.0, 1.0, PERIOD, filter_tau_s=tau, output_limits_v=(-1, 1))
    vals = [ctl.tick(0.3).filtered_error_v for _ in range(5)]
    np.testing.assert_allclose(vals, 0.3)
    # Then a step of the input rises as 1 - exp(-t / tau), one sample late (ZOH, D = 0).
    rise = np.array([ctl.tick(1.3).filtered_error_v for _ in range(200)]) - 0.3
    k = np.arange(200)
    np.testing.assert_allclose(rise, 1.0 - np.exp(-k * PERIOD / tau), atol=1e-12)


# -- refusals --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "num, den, word",
    [
        ([1.0, 0.0, 1.0], [1.0, 1.0], "improper"),
        ([1.0], [1.0, -1.0], "unstable-looking"),  # right half plane
        ([1.0], [1.0, 0.0, 4.0], "unstable-looking"),  # undamped oscillator (+/- 2j)
        ([1.0], [1.0, 0.0, 0.0], "integrators"),  # double integrator
        ([-1.0, -2.0], [1.0, 0.0], "negative gain"),  # positive feedback with this chain
        ([float("nan")], [1.0, 1.0], "finite"),
        ([1.0], [0.0, 0.0], "not all coefficients"),
        ([], [1.0], "non-empty"),
    ],
)
def test_improper_or_unstable_looking_entries_are_refused(num, den, word):
    with pytest.raises(InputError) as err:
        ZController.from_tf(num, den, PERIOD)
    assert word in str(err.value)


@pytest.mark.parametrize("kp, ki", [(-0.1, 0.1), (0.1, -1.0), (0.0, 0.0), (float("inf"), 1.0)])
def test_bad_pi_gains_are_refused(kp, ki):
    with pytest.raises(InputError):
        ZController.from_pi(kp, ki, PERIOD)


@pytest.mark.parametrize("period", [0.0, -0.03, float("nan")])
def test_bad_period_is_refused(period):
    with pytest.raises(InputError) as err:
        ZController.from_pi(0.1, 0.1, period)
    assert err.value.field == "period_s"


def test_refused_filter_polarity_and_reference():
    with pytest.raises(InputError):
        ZController.from_pi(0.1, 0.1, filter_tau_s=-1.0)
    with pytest.raises(InputError):
        ZController.from_pi(0.1, 0.1, polarity=0)
    with pytest.raises(InputError):
        ZController.from_pi(0.1, 0.1, reference_v=float("nan"))


# -- limits, polarity, step ------------------------------------------------------------------
def test_default_limits_are_the_daq_range_intersected_with_the_piezo_range():
    ctl = ZController.default()
    lo, hi = ctl.output_limits_v
    assert (lo, hi) == z_command_limits_v()
    assert hi == min(DAQ_6221.ao_max_v, Z_CHAIN.piezo_max_v / Z_CHAIN.hv_amplifier_gain)
    assert lo == max(DAQ_6221.ao_min_v, Z_CHAIN.piezo_min_v / Z_CHAIN.hv_amplifier_gain)
    with pytest.raises(LimitExceeded):
        ctl.set_output_limits_v(-10.0, 10.0)  # wider than the piezo allows
    ctl.set_output_limits_v(-1.0, 2.0)
    assert ctl.output_limits_v == (-1.0, 2.0)


def test_negative_error_lowers_z_with_default_polarity_and_raises_it_when_flipped():
    down = ZController.from_pi(0.1, 1.0, filter_tau_s=0.0)
    up = ZController.from_pi(0.1, 1.0, filter_tau_s=0.0, polarity=-1)
    for _ in range(10):
        a, b = down.tick(-0.2), up.tick(-0.2)
    assert a.output_v < 0 < b.output_v
    assert a.output_v == pytest.approx(-b.output_v)


def test_reference_is_subtracted_from_the_filtered_error():
    ctl = ZController.from_pi(1.0, 0.0, filter_tau_s=0.0, reference_v=0.25)
    assert ctl.tick(0.25).output_v == pytest.approx(0.0)
    assert ctl.tick(0.75).output_v == pytest.approx(0.5)


def test_step_is_added_at_the_next_tick_and_converts_nm_to_volts():
    ctl = ZController.from_pi(0.0, 0.5, filter_tau_s=0.0)
    for _ in range(3):
        ctl.tick(0.0)
    v = ctl.add_step_nm(0.75)
    assert v == pytest.approx(0.75 / z_nm_per_daq_v())
    assert ctl.last_output_v == 0.0  # nothing happens before the next tick
    assert ctl.tick(0.0).output_v == pytest.approx(v)
    ctl.add_step_nm(0.75)
    assert ctl.tick(0.0).step_v == pytest.approx(2 * v)
    with pytest.raises(LimitExceeded):
        ctl.set_step_v(100.0)
    with pytest.raises(InputError):
        ctl.add_step_nm(float("nan"))


def test_step_set_from_another_thread_lands_whole_at_one_tick():
    ctl = ZController.from_pi(0.0, 0.1, filter_tau_s=0.0)
    outputs = []
    stop = threading.Event()

    def operator():
        for _ in range(200):
            ctl.add_step_nm(0.5)
        stop.set()

    th = threading.Thread(target=operator)
    th.start()
    while not stop.is_set():
        outputs.append(ctl.tick(0.0).step_v)
    th.join()
    outputs.append(ctl.tick(0.0).step_v)
    steps_nm = np.array(outputs) * z_nm_per_daq_v()
    # Every value seen is a whole number of 0.5 nm steps and the last one has all 200.
    np.testing.assert_allclose(steps_nm / 0.5, np.round(steps_nm / 0.5), atol=1e-9)
    assert steps_nm[-1] == pytest.approx(100.0)
    assert np.all(np.diff(steps_nm) >= -1e-12)


# -- anti-windup -----------------------------------------------------------------------------
def _recovery_ticks(anti_windup: bool) -> int:
    ctl = ZController.from_pi(0.1, 2.0, filter_tau_s=0.0, output_limits_v=(-1.0, 1.0),
                              anti_windup=anti_windup)
    for _ in range(500):  # 15 s of an error the output cannot cancel
        r = ctl.tick(1.0)
    assert r.saturated and r.output_v == 1.0
    for k in range(1, 5000):  # error reverses: how long until the output leaves the limit?
        if ctl.tick(-0.2).output_v < 1.0:
            return k
    return 5000


def test_anti_windup_recovers_from_saturation_at_once():
    with_aw, without = _recovery_ticks(True), _recovery_ticks(False)
    assert with_aw <= 2
    assert without > 100 * with_aw  # the wound-up integrator keeps it pinned for seconds


def test_anti_windup_with_a_step_that_saturates():
    ctl = ZController.from_pi(0.0, 1.0, filter_tau_s=0.0, output_limits_v=(-1.0, 1.0))
    ctl.set_step_v(1.5)
    for _ in range(100):
        r = ctl.tick(0.5)  # pushes up, already beyond the limit: state must not wind
    assert r.output_v == 1.0 and r.saturated
    assert abs(r.control_v) < 1e-12
    ctl.set_step_v(0.0)
    assert ctl.tick(0.0).output_v == pytest.approx(0.0)


# -- bumpless enable / hold ----------------------------------------------------------------------
def test_hold_freezes_and_enable_is_bumpless():
    ctl = ZController.from_pi(0.2, 1.0, filter_tau_s=0.5)
    for _ in range(100):
        last = ctl.tick(-0.1).output_v
    ctl.hold()
    held = [ctl.tick(e).output_v for e in (0.5, -0.5, 0.3)]
    assert held == [last] * 3
    assert not ctl.enabled
    ctl.add_step_nm(4.0)  # the step still applies while held
    stepped = ctl.tick(0.3).output_v
    assert stepped == pytest.approx(last + 4.0 / z_nm_per_daq_v())
    ctl.enable()
    first = ctl.tick(0.3).output_v
    assert first == pytest.approx(stepped, abs=1e-12)  # no bump on re-enable
    second = ctl.tick(0.3).output_v
    assert abs(second - first) < 0.02  # then it moves on smoothly


def test_initial_output_is_where_the_loop_takes_over():
    ctl = ZController.from_pi(0.2, 1.0, filter_tau_s=0.0, initial_output_v=1.25)
    assert ctl.tick(0.0).output_v == pytest.approx(1.25)
    with pytest.raises(LimitExceeded):
        ctl.set_initial_output_v(9.0)


def test_non_finite_reading_repeats_the_last_output():
    ctl = ZController.from_pi(0.2, 1.0, filter_tau_s=0.0)
    a = ctl.tick(0.1).output_v
    r = ctl.tick(float("nan"))
    assert r.output_v == a
    assert ctl.tick(0.1).output_v > a  # state was not corrupted


def test_default_gains_follow_the_chain():
    kp, ki = default_pi_gains()
    k = z_nm_per_daq_v() / LAB.photodiode_nm_per_v / math.sqrt(2)
    assert kp * k == pytest.approx(1.0)
    # Closed loop tau s^2 + (1 + K kp) s + K ki: damping 0.8 by construction.
    tau = LAB.zloop_filter_tau_s
    wn = math.sqrt(k * ki / tau)
    assert (1 + k * kp) / (2 * tau * wn) == pytest.approx(0.8)
    assert ZController.default().settings()["kp"] == pytest.approx(kp)


# -- property: the output never leaves its limits ------------------------------------------------
_inputs = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-20, max_value=20),
)
_actions = st.lists(
    st.tuples(
        _inputs,
        st.one_of(st.none(), st.floats(min_value=-20, max_value=20), st.floats(allow_nan=True)),
        st.sampled_from(["none", "none", "hold", "enable"]),
    ),
    min_size=1,
    max_size=80,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(
    actions=_actions,
    kp=st.one_of(st.just(0.0), st.floats(min_value=1e-6, max_value=50)),
    ki=st.floats(min_value=1e-3, max_value=500),
    limits=st.tuples(st.floats(min_value=-4.4, max_value=0.0), st.floats(min_value=0.01, max_value=4.4)),
    tau=st.sampled_from([0.0, 0.1, 2.0]),
    anti_windup=st.booleans(),
)
def test_output_never_leaves_its_limits(actions, kp, ki, limits, tau, anti_windup):
    lo, hi = limits
    ctl = ZController.from_pi(kp, ki, PERIOD, filter_tau_s=tau, output_limits_v=(lo, hi),
                              anti_windup=anti_windup)
    for error_v, step_v, mode in actions:
        if step_v is not None:
            try:
                ctl.set_step_v(step_v)
            except InputError:
                pass  # refused steps change nothing
        if mode == "hold":
            ctl.hold()
        elif mode == "enable":
            ctl.enable()
        out = ctl.tick(error_v).output_v
        assert lo <= out <= hi
        assert math.isfinite(out)


def test_numpy_scalars_are_accepted_and_bools_refused():
    ctl = ZController.from_pi(np.float32(0.1), np.int64(1), np.float64(PERIOD))
    ctl.set_step_v(np.float64(0.01))
    assert ctl.tick(np.float64(0.0)).output_v == pytest.approx(0.01)
    with pytest.raises(InputError):
        ZController.from_pi(True, 1.0)


@pytest.mark.parametrize("kp", [0.0, 1.0])
@pytest.mark.parametrize("anti_windup", [False, True])
def test_an_absurd_reading_cannot_overflow_the_output_or_poison_the_state(kp, anti_windup):
    """A reading at the float limit (a broken cable, a driver glitch) once overflowed the
    filter to NaN; the output must stay finite and within limits, and the loop usable."""
    ctl = ZController.from_pi(kp, 1.0, PERIOD, filter_tau_s=0.1, output_limits_v=(0.0, 1.0),
                              anti_windup=anti_windup)
    for error_v in (1.7976931348623157e308, -1.7976931348623157e308, 1e300):
        out = ctl.tick(error_v).output_v
        assert math.isfinite(out) and 0.0 <= out <= 1.0
    outs = [ctl.tick(0.01).output_v for _ in range(50)]
    assert all(math.isfinite(o) and 0.0 <= o <= 1.0 for o in outs)
