"""What the Drive panel's entries mean: the call into ``afm_lab.drive`` that designs (and
so validates) the drive, and loading a design as the next waveform through
``afm_lab.experiments.drive_control.DriveControl``."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from afm_lab.config.params import description
from afm_lab.drive import design_biharmonic, design_trajectory
from afm_lab.drive.design import valley_trajectory
from afm_lab.drive.entries import DriveEntries
from afm_lab.drive.limits import check_positive

log = logging.getLogger("afm_lab.ui.drive")

MODES = {"single": "Single harmonic", "biharmonic": "Bi-harmonic A[cos + B cos 2]",
         "trajectory": "Trajectory (K, gamma)"}
#: Default record: the DriveControl default (10 MS/s, 100 Hz resolution at 1e5 samples).
#: (The entries' descriptions, ``afm_lab.drive.entries.DriveEntries``, hold them.)
DEFAULT_RATE_HZ = description(DriveEntries, "sample_rate_hz").default
DEFAULT_SAMPLES = description(DriveEntries, "n_samples").default
#: Default drive amplitude (0.025 V: about 24 nm free amplitude at resonance).
DEFAULT_DRIVE_V = description(DriveEntries, "drive_v").default


@dataclass
class DriveDesign:
    """A validated design: the waveform plus what the plots need."""

    mode: str
    waveform: object
    beta: float
    Q: float
    drive_gain_nm_per_v: float
    target_nm: tuple | None = None  # trajectory mode: the requested free trajectory harmonics
    trajectory: object | None = None

    def describe(self) -> str:
        wf = self.waveform
        return f"{wf.freq_hz / 1e3:.4f} kHz, A={wf.drive_v:.4g} V, B={wf.B:.4g}"


def generator_limits(session) -> dict:
    """Memory and output limit from the live generator (None: the drive module's defaults)."""
    if not session.connected:
        return {}
    gen = session.rig.generator
    return {"memory_samples": int(gen.memory_samples()), "output_limit_v": float(gen.output_limit_v())}


def design_from_values(values: dict, limits: dict) -> DriveDesign:
    """Call the drive module with the panel's entries; raises InputError naming the field.
    Every limit is checked but no sample is computed (the record is synthesized when a
    worker loads it), so this is cheap enough for every keystroke on the GUI thread."""
    mode = values["mode"]
    n = values["n_samples"]
    common = dict(sample_rate_hz=values["sample_rate_hz"], n_samples=n,
                  minimize_freq_error=values["minimize_freq_error"], **limits)
    q, gain, f0 = values["Q"], values["drive_gain_nm_per_v"], values["resonance_hz"]
    for key in ("Q", "drive_gain_nm_per_v", "resonance_hz"):  # the prediction plot needs them
        check_positive(key, values[key])
    if mode == "trajectory":
        t = design_trajectory(values["K_nm"], values["gamma"], q, values["k_n_per_m"], gain, values["freq_hz"],
                              resonance_hz=f0, name="next", **common)
        return DriveDesign(mode, t.waveform, t.beta, q, gain, valley_trajectory(t.K_nm, t.gamma), t)
    b = values["B"] if mode == "biharmonic" else 0.0
    wf = design_biharmonic(values["freq_hz"], values["drive_v"], b, name="next", **common)
    return DriveDesign(mode, wf, wf.freq_hz / f0, q, gain)


def load_next(dc, d: DriveDesign) -> tuple[str, str | None]:
    """Make design ``d`` the next waveform with ``dc`` (a ``DriveControl``), on a worker
    thread. Returns ("started", slot) when the drive was off and the generator started
    with it, or ("queued", slot) when it waits for Switch: ``slot`` is the idle waveform
    slot it was written to, or None when Switch will restart the generator (no
    phase-continuous switching, or the record needs more gain than is configured)."""
    if dc.playing is None:
        slot = dc.start(d.waveform)
        log.info("drive started: %s (%d samples at %g S/s)", d.describe(), d.waveform.n_samples,
                 d.waveform.sample_rate_hz)
        return ("started", slot)
    slot = dc.queue(d.waveform)
    if slot is None:
        log.info("queued %s: Switch restarts the generator with it", d.describe())
    else:
        log.info("queued %s in %s", d.describe(), slot)
    return ("queued", slot)
