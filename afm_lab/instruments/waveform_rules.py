"""The waveform rules every generator backend checks before it stores a waveform.

One set of checks for the PXI-5421 (``ni_fgen``), the simulated 5421 (``sim_fgen``) and
the benchtop AWG (``visa_awg``), parameterized by the instrument's numbers
(``WaveformRules``): a valid name, a 1-D array of finite normalized samples with |x| <= 1,
a length that is a multiple of the waveform quantum and at least the minimum, room in
the waveform memory (and in the waveform count where the backend counts), and never
overwriting the waveform being generated; and the sample rate and gain of ``configure``
(``check_rate_and_gain``). Each check raises ``LimitExceeded`` (an
``InputError`` for a sample array that is not 1-D) naming the field, the value and the
limit, before anything reaches the instrument.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from afm_lab.config.limits import FgenLimits
from afm_lab.errors import InputError, LimitExceeded

#: The NI-FGEN / simulated-card name rule.
IDENTIFIER_RULE = "an identifier (letters, digits, _)"


@dataclass(frozen=True)
class WaveformRules:
    """Limits one generator imposes on its waveforms.

    ``quantum_samples``/``min_samples``/``memory_samples``: length rules and memory (in
    samples); ``max_waveforms``: how many may be stored (None: not counted here);
    ``name_ok``/``name_rule``: the name test and its wording; ``fold_case``: names are
    case-insensitive on the instrument (then ``key`` lower-cases them)."""

    quantum_samples: int
    min_samples: int
    memory_samples: int
    max_waveforms: int | None = None
    name_ok: Callable[[str], bool] = str.isidentifier
    name_rule: str = IDENTIFIER_RULE
    fold_case: bool = True

    @classmethod
    def from_limits(cls, limits: FgenLimits, memory_samples: int | None = None, **kwargs) -> "WaveformRules":
        """Rules from an ``FgenLimits`` (``memory_samples`` overrides its memory)."""
        memory = limits.memory_samples if memory_samples is None else int(memory_samples)
        return cls(limits.waveform_quantum_samples, limits.min_waveform_samples, memory, **kwargs)

    def key(self, name: str) -> str:
        """The name as the instrument compares it."""
        return name.lower() if self.fold_case else name

    def check_name(self, name) -> None:
        """LimitExceeded("name") unless ``name`` is a string the instrument accepts."""
        if not (isinstance(name, str) and self.name_ok(name)):
            raise LimitExceeded("name", name, self.name_rule)

    def check_samples(self, samples_norm) -> np.ndarray:
        """The samples as a new float64 1-D array. InputError("samples_norm") if not 1-D;
        LimitExceeded("samples") for a length below the minimum or off the quantum,
        LimitExceeded("samples_norm") for a value not finite or with |x| > 1."""
        data = np.array(samples_norm, dtype=np.float64)
        if data.ndim != 1:
            raise InputError("samples_norm", data.shape, "a 1-D array")
        n = data.shape[0]
        if n < self.min_samples:
            raise LimitExceeded("samples", n, f">= {self.min_samples} samples")
        if n % self.quantum_samples:
            raise LimitExceeded("samples", n, f"a multiple of {self.quantum_samples} samples")
        peak = float(np.max(np.abs(data)))  # one pass: NaN propagates, inf is > 1
        if not np.isfinite(peak):
            raise LimitExceeded("samples_norm", "non-finite", "finite values with |x| <= 1 (normalized)")
        if peak > 1.0:
            raise LimitExceeded("samples_norm", peak, "|x| <= 1 (normalized)")
        return data

    def check_waveform(self, name, samples_norm) -> np.ndarray:
        """``check_name`` then ``check_samples``; the checked samples."""
        self.check_name(name)
        return self.check_samples(samples_norm)

    def check_room(self, name: str, n: int, used_by_others: int, stored_keys) -> None:
        """LimitExceeded("samples") when ``n`` samples do not fit next to the
        ``used_by_others`` samples the other waveforms take; LimitExceeded("waveforms")
        when a new name would exceed ``max_waveforms`` (``stored_keys``: the stored keys)."""
        free = self.memory_samples - used_by_others
        if n > free:
            raise LimitExceeded("samples", n, f"memory: {free} samples free of {self.memory_samples}")
        stored = len(stored_keys)
        if self.max_waveforms is not None and self.key(name) not in stored_keys and stored >= self.max_waveforms:
            raise LimitExceeded("waveforms", stored + 1, f"<= {self.max_waveforms} stored")

    def check_not_playing(self, name: str, playing: str | None) -> None:
        """LimitExceeded("name") when ``name`` is the waveform being generated."""
        if playing is not None and self.key(name) == self.key(playing):
            raise LimitExceeded("name", name, "cannot overwrite the waveform being generated "
                                "(it is being output now)",
                                "write the other buffer, trigger, then rewrite this one")


def check_rate_and_gain(sample_rate_hz: float, gain_v: float, max_sample_rate_hz: float, output_limit_v: float,
                        min_sample_rate_hz: float | None = None, min_gain_v: float | None = None,
                        gain_note: str = "") -> tuple[float, float]:
    """(sample_rate_hz, gain_v) as floats after checking the generator's timing and gain:
    0 < rate <= max (Hz) and 0 < gain <= output limit (peak V of a full-scale sample); a
    ``min_*`` given makes that bound ``min <= value`` instead. Raises LimitExceeded
    ("sample_rate_hz" / "gain_v"); ``gain_note`` is added to the gain's limit text."""
    fs, gain = float(sample_rate_hz), float(gain_v)
    low = "0 <" if min_sample_rate_hz is None else f"{min_sample_rate_hz:g} <="
    if not (math.isfinite(fs) and fs <= max_sample_rate_hz
            and (fs > 0 if min_sample_rate_hz is None else fs >= min_sample_rate_hz)):
        raise LimitExceeded("sample_rate_hz", sample_rate_hz, f"{low} sample_rate_hz <= {max_sample_rate_hz:g} Hz")
    low = "0 <" if min_gain_v is None else f"{min_gain_v:g} <="
    if not (math.isfinite(gain) and gain <= output_limit_v and (gain > 0 if min_gain_v is None else gain >= min_gain_v)):
        raise LimitExceeded("gain_v", gain_v, f"{low} gain_v <= {output_limit_v:g} V{gain_note}")
    return fs, gain


def script_to_initiate(script_name: str | None, last_script: str | None, scripts) -> str:
    """The script ``initiate(script_name)`` starts, by the backend contract: the named one,
    or with None the script written last. LimitExceeded when none is written or the name
    is not a written script."""
    if script_name is None:
        if last_script is None:
            raise LimitExceeded("script_name", None, "a written script (write_script first)")
        script_name = last_script
    if script_name not in scripts:
        raise LimitExceeded("script_name", script_name, f"a written script ({sorted(scripts)})")
    return script_name
