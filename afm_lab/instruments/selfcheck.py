"""The non-destructive part of the backend contract (``instruments.base``), as checks over
a connected ``Rig``: what ``afm-lab rig check`` runs and what ``tests/contract/`` reuses.

Each check is a function ``check_x(rig) -> Check`` that catches its own exception and
reports it as ``ok=False`` with the one-line message; ``run_checks(rig)`` runs them all
in ``CHECKS`` order. What the checks may do to the instruments, and why:

* limit queries and refused requests only (a refused request changes nothing, by the
  contract); the instrument's settings are compared before and after;
* Z is never written within range: the only DAQ write is one beyond the output range,
  which the contract refuses before anything is sent. If a broken backend accepts it
  anyway, the check puts back the Z it read before and says so;
* the generator plays a few-millivolt waveform (``PROBE_GAIN_V`` peak) and is then
  aborted, the waveform deleted and the previous sample rate and gain restored; it is
  not touched while it is generating (someone's drive);
* the digitizer acquires one short record (``PROBE_RECORD_SAMPLES``);
* the rig stays open: nothing is closed or opened.

A check that uses an instrument holds its rig resource for the time it takes
(``rig.lease("the rig check", ...)``), so it refuses with ``InstrumentBusy`` (reported
as a failed check) rather than act on an instrument a running job holds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from afm_lab.errors import InstrumentBusy, LimitExceeded
from afm_lab.instruments.ownership import ALL_RESOURCES

#: Peak output of the generator's probe waveform, volts (a few mV: harmless on any rig).
PROBE_GAIN_V = 0.005
#: Samples of the generator's probe waveform before rounding up to the card's rules.
PROBE_WAVEFORM_SAMPLES = 1000
#: The probe waveform's (and its script's) name: valid on every generator.
PROBE_NAME = "rigcheck"
#: Samples of the digitizer's probe record.
PROBE_RECORD_SAMPLES = 1000
#: How long the probe record may take to arrive, seconds.
PROBE_FETCH_TIMEOUT_S = 10.0
#: Who holds the rig's resources while a check runs (messages name it).
HOLDER = "the rig check"
#: Relative tolerance of a read-back against what was applied (float round trips).
READBACK_RTOL = 1e-6


@dataclass(frozen=True)
class Check:
    """One check's result: ``name`` (stable, see ``CHECKS``), ``ok`` and a one-line
    ``detail`` (what was found, or the error message)."""

    name: str
    ok: bool
    detail: str

    def as_dict(self) -> dict:
        return asdict(self)


class _Failed(Exception):
    """A check's own finding (not an instrument error)."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _run(name: str, body: Callable[[], str]) -> Check:
    try:
        return Check(name, True, body())
    except _Failed as exc:
        return Check(name, False, str(exc))
    except Exception as exc:  # noqa: BLE001 - every failure becomes a failed check
        return Check(name, False, _one_line(exc))


def _expect(ok: bool, message: str) -> None:
    if not ok:
        raise _Failed(message)


def _close(a: float, b: float) -> bool:
    return math.isclose(float(a), float(b), rel_tol=READBACK_RTOL, abs_tol=1e-12)


def _positive(name: str, value) -> float:
    v = float(value)
    _expect(math.isfinite(v) and v > 0, f"{name} = {value!r}, expected a positive number")
    return v


# ---------------------------------------------------------------------- limit queries
def check_generator_limits(rig) -> Check:
    """The generator answers its limit queries with positive numbers."""
    def body() -> str:
        g = rig.generator
        fs = _positive("max_sample_rate_hz", g.max_sample_rate_hz())
        mem = _positive("memory_samples", g.memory_samples())
        q = _positive("waveform_quantum_samples", g.waveform_quantum_samples())
        n_min = _positive("min_waveform_samples", g.min_waveform_samples())
        v = _positive("output_limit_v", g.output_limit_v())
        return (f"max {fs:.4g} S/s, memory {mem:.0f} samples, quantum {q:.0f}, min {n_min:.0f} samples, "
                f"output limit {v:g} V")
    return _run("generator limits", body)


def check_digitizer_limits(rig) -> Check:
    """The digitizer answers its limit queries (rate, record length, vertical ranges)."""
    def body() -> str:
        d = rig.digitizer
        fs = _positive("max_sample_rate_hz", d.max_sample_rate_hz())
        n = _positive("max_record_samples", d.max_record_samples())
        ranges = tuple(d.vertical_ranges_vpp())
        _expect(len(ranges) > 0 and all(float(r) > 0 for r in ranges),
                f"vertical_ranges_vpp = {ranges!r}, expected positive ranges")
        return f"max {fs:.4g} S/s, record up to {n:.0f} samples, ranges {', '.join(f'{r:g}' for r in ranges)} Vpp"
    return _run("digitizer limits", body)


def check_daq_limits(rig) -> Check:
    """The DAQ has the rig's error input and Z output and answers their ranges."""
    def body() -> str:
        daq = rig.daq
        ins, outs = list(daq.input_channels()), list(daq.output_channels())
        _expect(rig.error_channel in ins, f"error input {rig.error_channel!r} not among the inputs {ins}")
        _expect(rig.z_channel in outs, f"Z output {rig.z_channel!r} not among the outputs {outs}")
        ilo, ihi = daq.input_range_v(rig.error_channel)
        olo, ohi = daq.output_range_v(rig.z_channel)
        _expect(ilo < ihi and olo < ohi, f"ranges [{ilo}, {ihi}] / [{olo}, {ohi}] V are empty")
        return (f"{rig.error_channel} {ilo:g}..{ihi:g} V, {rig.z_channel} {olo:g}..{ohi:g} V")
    return _run("daq limits", body)


# ---------------------------------------------------------------------- refusals
def check_generator_gain_limit(rig) -> Check:
    """A gain beyond the output limit is refused (``LimitExceeded``) and the generator's
    sample rate, gain and waveforms are as before; the settings are put back if a broken
    backend accepted it."""
    def body() -> str:
        with rig.lease(HOLDER, "generator"):
            g = rig.generator
            before = (g.sample_rate_hz(), g.gain_v(), list(g.waveform_names()))
            bad_v = 2.0 * float(g.output_limit_v())
            try:
                g.configure(before[0], bad_v)
            except LimitExceeded:
                pass
            else:
                g.configure(before[0], before[1])
                raise _Failed(f"configure(gain_v={bad_v:g}) was accepted (output limit {g.output_limit_v():g} V); "
                              "the previous gain was restored")
            after = (g.sample_rate_hz(), g.gain_v(), list(g.waveform_names()))
            _expect(after == before, f"refused, but the settings changed: {before} -> {after}")
            return f"gain {bad_v:g} V refused, settings unchanged"
    return _run("generator gain limit", body)


def check_daq_range_limit(rig) -> Check:
    """A Z write beyond the output range is refused and the Z read-back is unchanged.
    Z is not moved: the contract refuses before sending; if a broken backend accepted
    the write, the Z read before is written back and the check fails saying so."""
    def body() -> str:
        with rig.lease(HOLDER, "z"):
            daq, ch = rig.daq, rig.z_channel
            try:
                z_before: float | None = float(daq.output_v(ch))
            except Exception:  # noqa: BLE001 - the read-back has a check of its own
                z_before = None
            lo, hi = daq.output_range_v(ch)
            bad_v = float(hi) + (float(hi) - float(lo))
            try:
                daq.write(ch, bad_v)
            except LimitExceeded:
                pass
            else:
                if z_before is not None:
                    daq.write(ch, z_before)
                    raise _Failed(f"write({ch}, {bad_v:g} V) was accepted (range {lo:g}..{hi:g} V); "
                                  f"Z was put back to {z_before:g} V")
                raise _Failed(f"write({ch}, {bad_v:g} V) was accepted (range {lo:g}..{hi:g} V) and "
                              "the previous Z is unknown (no read-back)")
            if z_before is None:
                return f"{bad_v:g} V refused (no read-back to compare)"
            z_after = float(daq.output_v(ch))
            _expect(z_after == z_before, f"refused, but the Z read-back changed: {z_before:g} -> {z_after:g} V")
            return f"{bad_v:g} V refused, Z read-back unchanged at {z_after:g} V"
    return _run("daq range limit", body)


def check_digitizer_record_limit(rig) -> Check:
    """A record longer than the digitizer's memory is refused and the sample rate in
    effect is unchanged."""
    def body() -> str:
        with rig.lease(HOLDER, "digitizer"):
            d = rig.digitizer
            fs_before = d.record_info().sample_rate_hz
            n_bad = int(d.max_record_samples()) + 1
            try:
                d.configure_horizontal(fs_before, n_bad)
            except LimitExceeded:
                pass
            else:
                raise _Failed(f"configure_horizontal(record_samples={n_bad}) was accepted "
                              f"(max {n_bad - 1})")
            fs_after = d.record_info().sample_rate_hz
            _expect(fs_after == fs_before, f"refused, but the sample rate changed: {fs_before:g} -> {fs_after:g}")
            return f"{n_bad} samples refused, settings unchanged"
    return _run("digitizer record limit", body)


# ---------------------------------------------------------------------- read-back and I/O
def check_z_readback(rig) -> Check:
    """Where Z is (``rig.z_output_v``) can be read back, lies within the output range and
    reading it does not change it. Z is not written."""
    def body() -> str:
        z1 = float(rig.z_output_v())
        lo, hi = rig.daq.output_range_v(rig.z_channel)
        _expect(math.isfinite(z1) and lo <= z1 <= hi, f"Z read back as {z1!r} V, outside {lo:g}..{hi:g} V")
        z2 = float(rig.z_output_v())
        _expect(z2 == z1, f"two read-backs differ: {z1:g} then {z2:g} V")
        return f"Z output {z1:g} V"
    return _run("z read-back", body)


def check_daq_input(rig) -> Check:
    """The error input reads a finite number within its range."""
    def body() -> str:
        v = float(rig.daq.read(rig.error_channel))
        lo, hi = rig.daq.input_range_v(rig.error_channel)
        _expect(math.isfinite(v) and lo <= v <= hi, f"{rig.error_channel} read {v!r} V, outside {lo:g}..{hi:g} V")
        return f"{rig.error_channel} reads {v:.4g} V"
    return _run("daq input", body)


def probe_samples(generator) -> int:
    """Length of the probe waveform on ``generator``: ``PROBE_WAVEFORM_SAMPLES`` rounded
    up to its quantum and minimum."""
    q = int(generator.waveform_quantum_samples())
    n = max(PROBE_WAVEFORM_SAMPLES, int(generator.min_waveform_samples()))
    return -(-n // q) * q


def probe_script(name: str = PROBE_NAME) -> str:
    """A script that plays waveform ``name`` forever (a burst script every backend takes)."""
    return f"script {name}\n  repeat forever\n    generate {name}\n  end repeat\nend script\n"


def check_generator_playback(rig) -> Check:
    """A few-mV waveform written with ``info`` and started with ``initiate(None)`` is
    what ``playback()`` reports (playing, info, sample rate, gain); ``abort`` stops it,
    the waveform is deleted and the previous sample rate and gain are restored."""
    def body() -> str:
        with rig.lease(HOLDER, "generator"):
            g = rig.generator
            _expect(not g.is_running(), "the generator is generating: not touched (abort it first)")
            fs, gain = g.sample_rate_hz(), g.gain_v()
            probe_gain_v = min(PROBE_GAIN_V, float(g.output_limit_v()))
            n = probe_samples(g)
            samples = np.sin(2 * np.pi * np.arange(n) / n)
            info = {"purpose": "rig check", "peak_v": probe_gain_v, "n_samples": n}
            try:
                g.configure(fs, probe_gain_v)
                g.write_waveform(PROBE_NAME, samples, info=info)
                g.write_script(probe_script())
                g.initiate(None)
                pb = g.playback()
                _expect(pb.running and g.is_running(), f"not running after initiate: {pb}")
                _expect(pb.playing == PROBE_NAME, f"playback().playing = {pb.playing!r}, expected {PROBE_NAME!r}")
                _expect(pb.playing_info == info, f"playback().playing_info = {pb.playing_info!r}, expected {info!r}")
                _expect(_close(pb.gain_v, probe_gain_v), f"playback().gain_v = {pb.gain_v!r}, applied {probe_gain_v!r}")
                _expect(_close(pb.sample_rate_hz, fs), f"playback().sample_rate_hz = {pb.sample_rate_hz!r}, "
                                                       f"applied {fs!r}")
                g.abort()
                _expect(not g.is_running() and not g.playback().running, "still running after abort")
            finally:
                try:
                    g.abort()
                    if PROBE_NAME in g.waveform_names():
                        g.delete_waveform(PROBE_NAME)
                finally:
                    g.configure(fs, gain)
            _expect(PROBE_NAME not in g.waveform_names(), f"{PROBE_NAME!r} still stored after delete")
            return f"{n} samples at {probe_gain_v * 1e3:g} mV peak played, read back, aborted and deleted"
    return _run("generator playback", body)


def check_digitizer_record(rig) -> Check:
    """A short record is configured, acquired and fetched; the sample rate reads back."""
    def body() -> str:
        with rig.lease(HOLDER, "digitizer"):
            d = rig.digitizer
            fs_asked = float(d.max_sample_rate_hz()) / 10.0
            d.configure_vertical(max(d.vertical_ranges_vpp()), 0.0, "0")
            d.configure_horizontal(fs_asked, PROBE_RECORD_SAMPLES)
            d.configure_trigger("immediate")
            d.initiate()
            try:
                volts = np.asarray(d.fetch(0, PROBE_RECORD_SAMPLES, timeout_s=PROBE_FETCH_TIMEOUT_S))
                info = d.record_info()
            finally:
                d.abort()
            _expect(volts.shape == (PROBE_RECORD_SAMPLES,), f"fetched {volts.shape} samples, "
                                                            f"expected {PROBE_RECORD_SAMPLES}")
            _expect(bool(np.all(np.isfinite(volts))), "the record holds non-finite samples")
            fs = _positive("record_info().sample_rate_hz", info.sample_rate_hz)
            _expect(0.5 * fs_asked <= fs <= fs_asked * (1 + READBACK_RTOL),
                    f"sample rate read back {fs:g} S/s for {fs_asked:g} asked")
            return f"{PROBE_RECORD_SAMPLES} samples at {fs:.4g} S/s"
    return _run("digitizer record", body)


def check_ownership(rig) -> Check:
    """A lease on a free resource refuses a second holder (``InstrumentBusy`` naming the
    first) and the resource is free again once released."""
    def body() -> str:
        held = rig.ownership.holders()
        free = [r for r in ALL_RESOURCES if r not in held]
        _expect(bool(free), f"every resource is held ({held}): cannot check")
        resource = free[0]
        with rig.lease(HOLDER, resource):
            try:
                second = rig.lease("a second holder", resource)
            except InstrumentBusy as exc:
                _expect(HOLDER in str(exc), f"refused without naming the holder: {exc}")
            else:
                second.release()
                raise _Failed(f"a second holder got {resource!r} while {HOLDER} held it")
        _expect(rig.ownership.holder_of(resource) is None, f"{resource!r} still held after release")
        return f"a second holder of {resource!r} refused"
    return _run("ownership", body)


#: Every check in the order ``run_checks`` runs them (refusals before the I/O checks).
CHECKS: tuple[Callable[..., Check], ...] = (
    check_generator_limits,
    check_digitizer_limits,
    check_daq_limits,
    check_generator_gain_limit,
    check_daq_range_limit,
    check_digitizer_record_limit,
    check_z_readback,
    check_daq_input,
    check_generator_playback,
    check_digitizer_record,
    check_ownership,
)


def run_checks(rig) -> list[Check]:
    """Every check of ``CHECKS`` on ``rig``, in order; never raises for a failing check."""
    return [check(rig) for check in CHECKS]
