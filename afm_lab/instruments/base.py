"""Instrument interfaces as ``typing.Protocol``s, and the backend contract.

Backends (``sim``, ``ni``, ``visa``; the registry is ``config.backends``) implement these
by shape; no base class is needed. The contract below holds on every backend and is
checked, method by method, by ``tests/contract/`` (sim, NI on fakes of the drivers,
VISA against an in-process ``serve-sim``) and, its non-destructive part, by
``afm-lab rig check`` against whatever rig is connected.

Construction. One shape: ``Class(resource, options=None, *, clock=None, plant=None)``
plus keyword-only hooks for tests (``driver_module``, ``resource_manager``, ``limits``,
``log``, ...). ``resource`` names the instrument (MAX name, VISA resource, ``"sim-fgen"``);
``options`` is the rig file's ``options`` table (NI-FGEN / NI-SCOPE: driver session
options; NI-DAQmx: ``ai_range_v``, ``z_readback``; VISA: ``visa_library``, ``timeout_s``,
``reset``, ...; unknown keys raise ``InputError``); ``clock`` is the rig's
clock (record times, playback estimates); ``plant`` is the virtual AFM and is required by
simulated instruments only. Opening either succeeds or raises (``DriverMissing`` without
a runtime, ``InstrumentError`` otherwise) with nothing left open.

Limits. Every method that takes a number checks it against the instrument's limits and
raises ``LimitExceeded`` *before anything is sent* and before any state changes.

Errors. ``LimitExceeded`` / ``InputError`` for a request the instrument cannot take;
``InstrumentError`` (``InstrumentTimeout``, ``NotConnected``, ``DriverMissing``) for the
instrument or its driver failing; ``ReadbackUnavailable`` when a read-back is asked of
an instrument that cannot tell. Errors are one line and name the instrument.

Read-back. Queries report what the instrument is doing, not what was last asked:
``WaveformGenerator.playback()`` (playing and queued records with what their writer said
they hold, sample rate, gain), ``AnalogIO.output_v()`` (the present output), the
positioner's ``position_nm()``. Where a backend can only report what it wrote since the
session opened, its docstring says so; where it cannot tell at all it raises
``ReadbackUnavailable`` (never a guess such as 0 V).

Generation. ``initiate(None)`` starts the script written last (``write_script``), on every
backend; ``LimitExceeded`` when no script is written, when it names a waveform deleted
since, or when the generator is already running (``abort`` first). ``abort`` is harmless
when stopped.

Close. ``close()`` releases the session and may be called any number of times; after it
every other method raises ``NotConnected``. Outputs keep their last value on close (DAQ:
like DAQmx; generator: the output is switched off by ``abort``, which the safe state does
first). Every backend is a context manager (``Closing``): ``with Class(...) as inst:``
closes on exit, also when the block raises (the block's error propagates).

Threads. One instrument may be used from several threads (the Z loop and a procedure):
each call is atomic. Who may use an instrument is not the backend's business: jobs hold
leases on the rig (``instruments.ownership``) before they send anything.

Volts, hertz, seconds and samples are in the names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol, get_args, runtime_checkable

import numpy as np

from afm_lab.config.limits import SAFETY
from afm_lab.instruments.ownership import Lease, Ownership

#: Trigger modes of the ``Digitizer`` protocol; defined here only (``digitizer_rules`` and
#: ``acquisition`` import them).
TriggerMode = Literal["immediate", "software"]
TRIGGER_MODES: tuple[str, ...] = get_args(TriggerMode)


class Closing:
    """Mixin: ``with Backend(...) as inst:`` closes the instrument on exit (also when the
    block raises; the block's exception is the one that propagates)."""

    def close(self) -> None:  # pragma: no cover - every backend defines its own
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        try:
            self.close()
        except Exception:  # noqa: BLE001 - the block's error is the one to report
            pass


AcquisitionStatus = Literal["idle", "in_progress", "complete"]


@dataclass(frozen=True)
class GeneratorCapabilities:
    """What a waveform generator can do; procedures and the GUI read this, never the
    backend type.

    ``phase_continuous_switching``: a trigger switches waveforms at the end of the current
    record with no phase jump (PXI-5421 scripts). Without it, switching restarts the
    output (benchtop AWG): expect a transient and wait for the cantilever to settle.
    """

    scripting: bool = True
    phase_continuous_switching: bool = True
    script_triggers: int = 4
    max_waveforms: int = 64
    notes: str = ""


@dataclass(frozen=True)
class Playback:
    """What a generator is outputting now (read back from the instrument or its driver's
    state, not from what the caller last asked).

    ``playing`` / ``queued``: the waveform output now and the one the next script trigger
    (or the script's next step) switches to, None when there is none. ``playing_info`` /
    ``queued_info``: what the writer of those waveforms declared they hold
    (``write_waveform(..., info=...)``: e.g. ``freq_hz``, ``drive_v``, ``B``,
    ``harmonics``), empty when nothing was declared. ``sample_rate_hz`` and ``gain_v`` are
    the instrument's settings in effect.
    """

    running: bool
    script: str | None
    playing: str | None
    queued: str | None
    sample_rate_hz: float
    gain_v: float
    playing_info: dict = field(default_factory=dict)
    queued_info: dict = field(default_factory=dict)


@dataclass
class Record:
    """One digitizer record: volts, the time base and what produced it."""

    volts: np.ndarray
    sample_rate_hz: float
    t0_s: float = 0.0
    vertical_range_vpp: float = 0.0
    channel: str = "0"
    meta: dict = field(default_factory=dict)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def n_samples(self) -> int:
        return int(self.volts.shape[0])

    def time_s(self) -> np.ndarray:
        """Time of each sample in seconds."""
        return self.t0_s + np.arange(self.n_samples) / self.sample_rate_hz


@runtime_checkable
class WaveformGenerator(Protocol):
    """Arbitrary waveform generator in script mode (NI PXI-5421 semantics).

    Samples are normalized to [-1, 1]; ``gain_v`` scales them to volts at the output.
    """

    resource: str
    capabilities: GeneratorCapabilities

    # -- limits (queried from the instrument) --
    def max_sample_rate_hz(self) -> float: ...
    def memory_samples(self) -> int: ...
    def waveform_quantum_samples(self) -> int: ...
    def min_waveform_samples(self) -> int: ...
    def output_limit_v(self) -> float: ...

    # -- configuration --
    def configure(self, sample_rate_hz: float, gain_v: float) -> None:
        """Set the sample rate (Hz) and the output gain (peak volts of a full-scale sample)."""

    def sample_rate_hz(self) -> float: ...
    def gain_v(self) -> float: ...

    # -- waveforms and scripts --
    def write_waveform(self, name: str, samples_norm: np.ndarray, info: dict | None = None) -> None:
        """Store a named waveform; raises LimitExceeded for |x| > 1, a length off the
        quantum or below the minimum, memory overflow, or overwriting the playing one.
        ``info`` (JSON-able) is what the waveform holds, reported back by ``playback``."""

    def delete_waveform(self, name: str) -> None: ...
    def waveform_names(self) -> list[str]: ...
    def write_script(self, text: str) -> None:
        """Store a script (must name only written waveforms)."""

    # -- run --
    def initiate(self, script_name: str | None = None) -> None: ...
    def abort(self) -> None: ...
    def send_script_trigger(self, index: int = 0) -> None:
        """Software script trigger; in burst mode it takes effect at the end of the
        current record."""

    def playing(self) -> str | None:
        """Name of the waveform being output now (None when stopped)."""

    def playback(self) -> Playback:
        """What is being output now and what is queued (see ``Playback``)."""

    def is_running(self) -> bool: ...
    def close(self) -> None: ...


@runtime_checkable
class Digitizer(Protocol):
    """Digitizer (NI PXI-5122 semantics): configure, initiate, poll, fetch."""

    resource: str

    def max_sample_rate_hz(self) -> float: ...
    def max_record_samples(self) -> int: ...
    def vertical_ranges_vpp(self) -> tuple[float, ...]: ...

    def configure_vertical(self, range_vpp: float, offset_v: float = 0.0, channel: str = "0") -> None: ...
    def configure_horizontal(self, sample_rate_hz: float, record_samples: int) -> None: ...
    def configure_trigger(self, mode: TriggerMode = "immediate") -> None: ...

    def initiate(self) -> None: ...
    def send_software_trigger(self) -> None: ...
    def acquisition_status(self) -> AcquisitionStatus: ...
    def fetch(self, offset_samples: int, num_samples: int, timeout_s: float = 5.0) -> np.ndarray:
        """Volts of samples [offset, offset + num) of the current record."""

    def record_info(self) -> Record:
        """Time base of the current record (``volts`` may be empty): sample rate, t0, range."""

    def abort(self) -> None: ...
    def close(self) -> None: ...


@runtime_checkable
class AnalogIO(Protocol):
    """On-demand single-point analog I/O (NI PXI-6221 semantics)."""

    resource: str

    def input_channels(self) -> list[str]: ...
    def output_channels(self) -> list[str]: ...
    def input_range_v(self, channel: str) -> tuple[float, float]: ...
    def output_range_v(self, channel: str) -> tuple[float, float]: ...
    def read(self, channel: str) -> float:
        """One sample of an analog input, volts."""

    def write(self, channel: str, value_v: float) -> None:
        """Set an analog output, volts; LimitExceeded outside its range."""

    def output_v(self, channel: str) -> float:
        """The output's present value, volts (read back; the backend's docstring says
        how). ``ReadbackUnavailable`` when the backend cannot tell."""

    def close(self) -> None: ...


@runtime_checkable
class CoarsePositioner(Protocol):
    """Coarse sample approach (the Multimode's stepper motor, section 3.3.4 steps 5-6).

    Positive ``move_nm`` brings the sample towards the tip. The only backend is the
    simulated one (``instruments.sim_positioner.SimPositioner``, moving the virtual AFM's
    sample). On the real rig the Nanoscope software drives the motor and no backend
    exists: a hardware ``Rig`` has ``positioner=None``, and procedures that move the
    sample (``experiments.approach``) refuse such a rig with an ``InputError``.
    """

    resource: str

    def move_nm(self, delta_nm: float) -> None: ...
    def position_nm(self) -> float: ...
    def close(self) -> None: ...


#: How long ``Rig.close`` waits for a withdraw in progress before closing anyway, s.
CLOSE_WAIT_S = 60.0

#: Default channel names (the thesis's wiring, Table 3.1): the Nanoscope RMS error signal
#: comes into AI0, the Z-piezo command (before the x50 amplifier) leaves on AO0.
ERROR_SIGNAL_CHANNEL = "ai0"
Z_COMMAND_CHANNEL = "ao0"


@dataclass
class Rig(Closing):
    """The instruments of one set-up, whatever their backends.

    ``plant`` is the ``sim.VirtualAFM`` when the rig is simulated (None on hardware); use
    it only for ground truth in tests and reports, never for control. ``backend`` names
    what is live for the status bar (for example ``"sim"`` or ``"ni"``). ``with build_rig(...) as
    rig:`` closes every instrument on exit (``Closing``).

    ``ownership`` holds who uses which instrument (``lease``); ``safe_state``,
    ``withdraw_slew_nm_per_s`` and ``withdraw_coarse_steps`` configure what
    ``experiments.safety`` does after a failure, a lost instrument, STOP or closing.
    """

    generator: WaveformGenerator
    digitizer: Digitizer
    daq: AnalogIO
    clock: object
    backend: str = "sim"
    plant: object | None = None
    positioner: CoarsePositioner | None = None
    error_channel: str = ERROR_SIGNAL_CHANNEL
    z_channel: str = Z_COMMAND_CHANNEL
    safe_state: str = SAFETY.safe_state
    withdraw_slew_nm_per_s: float = SAFETY.withdraw_slew_nm_per_s
    withdraw_coarse_steps: int = SAFETY.withdraw_coarse_steps
    ownership: Ownership = field(default_factory=Ownership)
    #: ``callable(rig)`` run first by ``close`` (a Z loop's host process ends there, its
    #: loops holding Z, before the instruments close).
    closers: list = field(default_factory=list)
    #: Set when ``close`` begins: a helper started on a thread (the Z loop's host) that
    #: finds it set ends what it started, since the closers may have run already.
    closing: bool = field(default=False, init=False, compare=False)

    def lease(self, holder: str, *resources: str, cancel=None) -> Lease:
        """Hold ``resources`` (``"generator"``, ``"digitizer"``, ``"z"``,
        ``"positioner"``) for ``holder``; ``InstrumentBusy`` naming the present holder
        when one is taken (``instruments.ownership``)."""
        return self.ownership.acquire(holder, resources, cancel=cancel)

    def z_output_v(self) -> float:
        """Where Z is: the DAQ's present Z command output (volts before the amplifier),
        read back from the DAQ. The one answer to "where is Z" that every caller uses;
        ``ReadbackUnavailable`` when the DAQ cannot tell (never assumed 0 V)."""
        return float(self.daq.output_v(self.z_channel))

    def plant_lag_s(self) -> float | None:
        """How far the simulated plant is behind real time, s (its ``realtime_status``
        ``lag_s``; 0.0 on a virtual clock), or None on hardware. Cheap and lock-free."""
        status = getattr(self.plant, "realtime_status", None)
        return None if status is None else float(status()["lag_s"])

    def close(self) -> None:
        """Close every instrument (after a safe-state action in progress, e.g. a withdraw,
        has finished: at most ``CLOSE_WAIT_S``); errors while closing one do not stop the
        others."""
        waited = self.ownership.safety.acquire(timeout=CLOSE_WAIT_S)
        try:
            self._close_instruments()
        finally:
            if waited:
                self.ownership.safety.release()

    def _close_instruments(self) -> None:
        self.closing = True
        errors = []
        for closer in list(self.closers):
            try:
                closer(self)
            except Exception as exc:  # noqa: BLE001 - keep closing the rest
                errors.append(exc)
        for inst in (self.generator, self.digitizer, self.daq, self.positioner):
            if inst is None:
                continue
            try:
                inst.close()
            except Exception as exc:  # noqa: BLE001 - keep closing the rest
                errors.append(exc)
        if errors:
            raise errors[0]
