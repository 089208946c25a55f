"""Every hardware limit and lab default, in one place.

Each instrument's numbers live in one frozen dataclass; import the module-level instance
(``FGEN_5421``, ``SCOPE_5122``, ``DAQ_6221``, ``Z_CHAIN``, ``LAB``) rather than repeating a
number. Sources: the thesis (section 3.3.1, Table 3.1, eq. 16-17, section 3.3.5) and the
NI data sheets of the PXI-5421, PXI-5122 and PXI-6221.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: The valley parameter range of the trajectory design (thesis eq. 18; broad valley
#: 0 <= gamma < 1/4, narrow -1/4 < gamma <= 0). It also bounds the bi-harmonic B
#: (|B| < 3 gamma_max Q, section 4.1), so the drive designer and the simulator share it.
GAMMA_LIMIT = 0.25


@dataclass(frozen=True)
class FgenLimits:
    """Arbitrary waveform generator (NI PXI-5421, 16-bit, 100 MS/s)."""

    model: str = "NI PXI-5421"
    max_sample_rate_hz: float = 100e6
    #: Slowest sample clock the card generates (its specifications: 10 S/s .. 100 MS/s).
    min_sample_rate_hz: float = 10.0
    #: Waveform lengths must be a multiple of this many samples.
    waveform_quantum_samples: int = 4
    #: Smallest waveform the card accepts in script mode.
    min_waveform_samples: int = 16
    #: Onboard memory of the standard card; the NI backend reads the real value.
    memory_bytes: int = 8 * 1024 * 1024
    bytes_per_sample: int = 2
    #: Peak output the experiment allows before the drive piezo saturates (thesis eq. 23).
    output_limit_v: float = 10.0
    #: The largest onboard memory the card is sold with (an option above the standard's).
    largest_memory_bytes: int = 256 * 1024 * 1024
    #: Waveforms loaded at once for burst switching (one plays, the next is written).
    buffers_for_switching: int = 2

    @property
    def memory_samples(self) -> int:
        """Onboard memory in samples."""
        return self.memory_bytes // self.bytes_per_sample


@dataclass(frozen=True)
class ScopeLimits:
    """Digitizer (NI PXI-5122, 14-bit, 100 MS/s)."""

    model: str = "NI PXI-5122"
    max_sample_rate_hz: float = 100e6
    resolution_bits: int = 14
    #: Record memory per channel of the standard card (thesis: up to 4e6 samples).
    max_record_samples: int = 4_000_000
    #: Selectable vertical ranges, volts peak-to-peak.
    vertical_ranges_vpp: tuple[float, ...] = (0.2, 0.4, 1.0, 2.0, 4.0, 10.0, 20.0)
    #: The thesis's acquisition rate.
    default_sample_rate_hz: float = 25e6


@dataclass(frozen=True)
class DaqLimits:
    """Multifunction DAQ (NI PXI-6221, 16-bit, +/-10 V)."""

    model: str = "NI PXI-6221"
    resolution_bits: int = 16
    ao_min_v: float = -10.0
    ao_max_v: float = 10.0
    ai_ranges_v: tuple[float, ...] = (0.2, 1.0, 5.0, 10.0)
    #: Analog inputs ai0..ai15 and outputs ao0..ao1 of the PXI-6221.
    ai_channel_count: int = 16
    ao_channel_count: int = 2


@dataclass(frozen=True)
class ZChain:
    """DAQ output -> x50 high-voltage amplifier (TREK 2205) -> Z piezo of the scanner."""

    hv_amplifier_gain: float = 50.0
    piezo_min_v: float = -220.0
    piezo_max_v: float = 220.0
    #: Full Z extension over the whole piezo voltage range (thesis eq. 17: 3.52 um).
    piezo_extension_nm: float = 3520.0

    @property
    def piezo_sensitivity_nm_per_v(self) -> float:
        """Extension per volt at the piezo (after the amplifier)."""
        return self.piezo_extension_nm / (self.piezo_max_v - self.piezo_min_v)

    @property
    def z_nm_per_daq_v(self) -> float:
        """Z extension (nm) per volt of DAQ output: amplifier gain x piezo sensitivity.
        Positive extension moves the sample towards the tip (reduces the gap)."""
        return self.hv_amplifier_gain * self.piezo_sensitivity_nm_per_v

    @property
    def piezo_range_daq_v(self) -> tuple[float, float]:
        """The piezo's voltage range referred to the DAQ output (piezo volts / amplifier
        gain): beyond it the amplifier output saturates."""
        return self.piezo_min_v / self.hv_amplifier_gain, self.piezo_max_v / self.hv_amplifier_gain


@dataclass(frozen=True)
class LabDefaults:
    """Numbers of the thesis rig used as defaults (section 3.3.3, 3.3.5)."""

    resonance_hz: float = 294.9e3
    #: 0.025 V of drive gives about 24 nm free amplitude at resonance.
    drive_gain_nm_per_v: float = 24.0 / 0.025
    #: Photodiode amplitude conversion factor from force calibration.
    photodiode_nm_per_v: float = 15.0
    zloop_period_s: float = 0.030
    #: Where a wall-clock Z loop ticks: ``"process"`` (its own process, the DAQ opened
    #: there: nothing in the GUI's process can delay a tick), ``"thread"`` (a thread of
    #: the caller's process) or ``"auto"`` (its own process when the rig's DAQ can be
    #: reached from one: the simulated or a VISA DAQ; a thread otherwise, and always on a
    #: virtual clock). ``zcontrol.loop_process``.
    zloop_host: str = "auto"
    #: Loop periods the Z controller accepts (s): a DAQ read + write takes about a
    #: millisecond, and beyond 10 s the loop no longer follows thermal drift.
    zloop_period_range_s: tuple[float, float] = field(default=(1e-3, 10.0))
    zloop_filter_tau_s: float = 2.0
    zloop_reference_v: float = 0.0
    #: Longest feedback-filter time constant (s): far slower than any drift worth
    #: following, and the filter's steady state stays well conditioned.
    zloop_max_filter_tau_s: float = 1000.0
    #: Longest time Z may stay at an output limit before ``afm-lab zloop`` fails (s).
    zloop_max_saturation_s: float = 1.0
    #: Longest ``afm-lab zloop --duration-s`` (s): a week of drift control.
    zloop_max_duration_s: float = 7 * 24 * 3600.0
    #: Thermal drift range of the scanner (section 2.4).
    drift_nm_per_s_range: tuple[float, float] = field(default=(0.01, 0.2))
    #: Cycles averaged before / after a Z step (section 4.3.1).
    step_window_cycles: int = 1000
    #: Repeats per B/Q setting (section 4.3.1).
    step_repeats: int = 15
    #: Drive record length used when none is given (100 Hz resolution at 100 MS/s).
    drive_record_samples: int = 1_000_000
    #: Drive amplitude (first harmonic, V) of the thesis's experiments (section 3.3.5).
    drive_v: float = 0.025
    #: B/Q settings of the step-sensitivity series (Table 4.4).
    series_b_over_q: tuple[float, ...] = (0.0, 0.05, 0.1, 0.15)

    @property
    def free_amplitude_nm(self) -> float:
        """Free amplitude at resonance (nm) of the default drive: ``drive_v`` x
        ``drive_gain_nm_per_v`` (section 3.3.5: about 24 nm)."""
        return self.drive_gain_nm_per_v * self.drive_v


@dataclass(frozen=True)
class SafetyDefaults:
    """Withdraw and STOP (``experiments.safety``): the defaults a rig file can override
    (``[rig] safe_state``, ``withdraw_slew_nm_per_s``, ``withdraw_coarse_steps``)."""

    #: Z slew while withdrawing: the full 3.52 um piezo range in about 0.7 s, slow
    #: enough for the x50 amplifier and the piezo (no ringing), fast against drift.
    withdraw_slew_nm_per_s: float = 5000.0
    #: Allowed withdraw slews: slow enough to be safe for any scanner, fast enough that a
    #: full-range withdraw ends within a minute (3520 nm at 100 nm/s: 35 s).
    withdraw_slew_min_nm_per_s: float = 100.0
    withdraw_slew_max_nm_per_s: float = 100_000.0
    #: Coarse steps a withdraw may take.
    withdraw_coarse_steps_max: int = 1000
    #: DAQ update interval of the withdraw ramp (each write moves Z by slew x interval).
    withdraw_update_s: float = 0.002
    #: Coarse-positioner steps taken away from the tip after Z is retracted.
    withdraw_coarse_steps: int = 4
    #: One coarse step of the Multimode's stepper as the approach uses it (section 3.3.4).
    coarse_step_nm: float = 250.0
    #: What the rig does after a failure, a lost instrument or closing the application.
    safe_state: str = "withdraw"
    #: The two safe states: ``hold`` keeps Z where it is with the drive off; ``withdraw``
    #: also ramps Z to the retracted end and backs the positioner off.
    safe_states: tuple[str, ...] = ("withdraw", "hold")
    #: STOP reaches the safe state within this time (``benchmarks/bench_stop.py``).
    stop_deadline_s: float = 0.100
    #: Longest STOP waits for a job's start in progress (``Lease.starting``: one
    #: instrument call) before it goes on regardless: half the deadline.
    start_gate_wait_s: float = 0.050


@dataclass(frozen=True)
class InputSizes:
    """How large an operator's request may grow: every command estimates its size
    (points, memory, duration) from its input before any work starts and refuses one
    over these, in one line naming the field and the estimate."""

    #: Points of one computed grid (a beta range of ``sweep``, a frequency plan).
    max_points: int = 1_000_000
    #: Points measured one by one on the rig (tune's sweeps, a procedure's steps).
    max_measured_points: int = 10_000
    #: Repeats, blocks, steps or moves one procedure may count up to.
    max_count: int = 100_000
    #: Memory one request may allocate for its arrays (a trace, a GUI window's pixels).
    max_array_bytes: int = 2 * 1024**3
    #: The longest single wait, settle or hand-over of a procedure, and a GUI's run time.
    max_duration_s: float = 24 * 3600.0
    #: Worker processes of a parallel study.
    max_workers: int = 256
    #: Noise seeds: what numpy's generators accept (0 .. 2**32 - 1).
    max_seed: int = 2**32 - 1
    #: GUI window size (pixels per side).
    min_window_px: tuple[int, int] = (320, 240)
    max_window_px: int = 16384
    #: Largest PI gain of the Z loop (beyond it the controller output overflows).
    max_loop_gain: float = 1e6
    #: A relative tolerance is a fraction of the value.
    max_rel_tol: float = 1.0


@dataclass(frozen=True)
class SimInputLimits:
    """Bounds of the normalized simulation inputs (``sweep``, ``branches``,
    ``sensitivity``, ``step``): beyond them the model means nothing or the work does not
    fit in memory or time."""

    #: Quality factor: cantilevers reach about 1e5 in vacuum.
    max_q: float = 1e6
    #: Offset xs = gap / A0 and frequency beta = omega / omega0: far past any interaction
    #: or resonance.
    max_xs: float = 100.0
    max_beta: float = 100.0
    #: RK4 steps per drive period (fewer than the minimum cannot resolve the drive's
    #: harmonics) and periods per frequency point.
    min_steps_per_period: int = 16
    max_steps_per_period: int = 100_000
    max_periods: int = 10_000_000
    #: Cantilever stiffness and drive gain (free amplitude per drive volt) of a design.
    max_k_n_per_m: float = 1e4
    max_drive_gain_nm_per_v: float = 1e6
    #: Cantilever resonance: AFM cantilevers resonate from about 1 kHz (soft contact
    #: levers) to a few MHz; below this a typed resonance is a slip (5 Hz for 5 kHz).
    min_resonance_hz: float = 1e3
    #: Normalized time of a step trace (step time + trace after it), tau.
    max_trace_tau: float = 1e6


FGEN_5421 = FgenLimits()
SCOPE_5122 = ScopeLimits()
DAQ_6221 = DaqLimits()
Z_CHAIN = ZChain()
LAB = LabDefaults()
SAFETY = SafetyDefaults()
SIZES = InputSizes()


@dataclass(frozen=True)
class EntrySteps:
    """What one Up/Down key press adds to the entries an operator nudges (``Param.step``;
    PageUp/PageDown ten of them), in each entry's unit. Gains: about a tenth of the
    default PI gains (``default_pi_gains``: kp 0.05, ki 0.04)."""

    freq_step_hz: float = 10.0
    drive_step_v: float = 0.001
    b_step: float = 0.1
    setpoint_step: float = 0.01
    reference_step_v: float = 0.01
    gain_step: float = 0.005


STEPS = EntrySteps()
SIM_INPUT = SimInputLimits()


# ----------------------------------------------------------------------------- benchtop (VISA)
#: Benchtop arbitrary waveform generator (Keysight 33500B series, 16-bit, standard 1 MSa
#: arbitrary memory per channel, 8 samples minimum, any length). Peak output into a high
#: impedance load (the drive piezo, with ``OUTP:LOAD INF`` set): 20 Vpp, i.e. the same
#: +/-10 V as the PXI card. (The VISA backend's reading; it lowers the sample rate to
#: what the connected model reports.)
AWG_33500B = FgenLimits(
    model="Keysight 33500B series",
    max_sample_rate_hz=250e6,
    min_sample_rate_hz=1e-6,  # the 33500B's arbitrary-waveform rate reaches 1 uSa/s
    waveform_quantum_samples=1,
    min_waveform_samples=8,
    memory_bytes=1_000_000 * 2,
    bytes_per_sample=2,
    output_limit_v=10.0,
    buffers_for_switching=1,
)

#: Benchtop oscilloscope (Keysight InfiniiVision 3000 T X-series, 8-bit ADC, 4 Mpts, 8
#: vertical divisions of 1 mV/div .. 5 V/div in 1-2-5 steps -> these full-scale ranges).
#: (The VISA backend's reading.)
SCOPE_INFINIIVISION = ScopeLimits(
    model="Keysight InfiniiVision X-series",
    max_sample_rate_hz=5e9,
    resolution_bits=8,
    max_record_samples=4_000_000,
    vertical_ranges_vpp=(0.008, 0.016, 0.04, 0.08, 0.16, 0.4, 0.8, 1.6, 4.0, 8.0, 16.0, 40.0),
    default_sample_rate_hz=25e6,
)


@dataclass(frozen=True)
class ScpiNetwork:
    """Network settings of the benchtop SCPI instruments (what ``afm-lab serve-sim`` and
    the VISA backends' default resources agree on). Instrument behaviour is not here:
    each VISA backend keeps its own reading of its programming guide, and so does each
    emulator (``afm_lab.sim.emulators``), so a misreading shared by both cannot pass."""

    #: Default TCP ports of the raw SCPI socket ("SOCKET" VISA resources).
    awg_port: int = 5025
    scope_port: int = 5026
    daq_port: int = 5027
    #: Clients one port serves at once (``serve-sim --max-clients``); one more is told
    #: so in one line and closed.
    max_clients: int = 8
    #: A client silent for longer than this (s) is dropped when the port is full and a
    #: new client connects (``serve-sim --idle-timeout-s``).
    idle_timeout_s: float = 60.0


SCPI = ScpiNetwork()

#: Benchtop multifunction DAQ (Keysight U2300A series, e.g. U2351A): one analog input
#: used (channel 101, the error signal) with bipolar ranges up to +/-10 V and one analog
#: output (channel 201, the Z command), 16-bit, the output +/-10 V like the PXI-6221.
#: (The VISA backend's reading; the emulator keeps its own per-model table.)
DAQ_BENCHTOP = DaqLimits(
    model="Keysight U2300A series DAQ",
    resolution_bits=16,
    ao_min_v=-10.0,
    ao_max_v=10.0,
    ai_ranges_v=(1.25, 2.5, 5.0, 10.0),
    ai_channel_count=1,
    ao_channel_count=1,
)


# ----------------------------------------------------------------------------- input files
@dataclass(frozen=True)
class InputFileLimits:
    """What afm_lab reads from a data or config file before it refuses it (checked from
    the header or the size, before anything large is allocated)."""

    #: Largest file read whole (a .gwy, .gsf, text record or rig TOML), bytes.
    max_file_bytes: int = 1 << 30
    #: Largest image (values of one channel: 8192 x 8192 float64 = 512 MB).
    max_image_values: int = 1 << 26
    #: Largest dataset read from a run file (a record, a table column, an image), values
    #: (2 GB of float64; a compressed dataset can claim far more than its file holds).
    max_dataset_values: int = 1 << 28
    #: Deepest nesting of GWY objects (Gwyddion's own files nest 3-4 deep).
    max_gwy_depth: int = 64
    #: Sample rate range of a text record (``analyze record --fs``), Hz.
    min_sample_rate_hz: float = 1e-3
    max_sample_rate_hz: float = 1e12


INPUT_FILES = InputFileLimits()
