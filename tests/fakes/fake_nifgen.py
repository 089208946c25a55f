"""A stand-in for the ``nifgen`` package (nimi-python 1.5) with the PUBLIC names the NI
backend uses, enforcing NI-FGEN's rules for a PXI-5421 in script mode.

Names copy ``nifgen``: ``Session(resource_name, channel_name=None, reset_device=False,
options={})``, ``channels[...]`` / ``script_triggers[...]`` repeated capabilities,
properties ``output_mode``, ``arb_sample_rate``, ``arb_gain``, ``script_to_generate``,
``script_trigger_type``, ``memory_size``, ``max_waveform_size``, ``min_waveform_size``,
``waveform_quantum``, ``max_num_waveforms``, ``script_triggers_count``; methods
``allocate_named_waveform``, ``write_waveform``, ``set_next_write_position``,
``delete_waveform``, ``write_script``, ``initiate``, ``abort``, ``is_done``,
``send_software_edge_trigger``, ``close``; enums ``OutputMode``, ``ScriptTriggerType``,
``Trigger``, ``RelativeTo``; ``errors.Error`` / ``DriverError`` /
``DriverNotInstalledError``. ``tests/test_ni_api_names.py`` checks every public name
here against the installed real package.

Rules enforced (each raises ``errors.DriverError`` like the driver):
normalized data |x| <= 1; waveform size a multiple of the quantum and >= the minimum;
allocation within free memory and the waveform count; data within the allocated size
(write position advances like the driver's); ``write_script`` only in SCRIPT output mode
and only naming allocated waveforms; ``script_to_generate`` must name a written script;
no output-mode / sample-rate / script / delete changes while generating; writing the
waveform being generated is refused; software script triggers only while generating and
only on a trigger configured as SOFTWARE_EDGE; any call after ``close`` fails.

Which waveform is "being generated": a deliberately crude model good for the burst
switching scripts afm_lab writes — the first ``generate`` of the script at initiate, and
the next ``generate`` in text order (cyclically) after each script trigger.
"""

from __future__ import annotations

import re
from enum import Enum

import numpy as np

from afm_lab.config.limits import FGEN_5421
from fakes.nimi_errors import nimi_errors


class OutputMode(Enum):
    FUNC = 0
    ARB = 1
    SEQ = 2
    FREQ_LIST = 101
    SCRIPT = 102


class ScriptTriggerType(Enum):
    TRIG_NONE = 101
    DIGITAL_EDGE = 102
    DIGITAL_LEVEL = 103
    SOFTWARE_EDGE = 104


class Trigger(Enum):
    START = 1004
    SCRIPT = 103


class RelativeTo(Enum):
    START = 0
    CURRENT = 1


errors = nimi_errors("NI-FGEN")
Error, DriverError, DriverNotInstalledError = errors.Error, errors.DriverError, errors.DriverNotInstalledError

# Codes in the NI-FGEN range; the text is what matters to afm_lab.
_INVALID_VALUE = -1074135024
_GENERATING = -1074118617
_WRONG_MODE = -1074118612
_NO_SUCH_WAVEFORM = -1074118600
_NO_MEMORY = -1074118602
_BAD_SESSION = -1074130544

#: Card model the fake pretends to be (tests may monkeypatch these).
MEMORY_BYTES = FGEN_5421.memory_bytes
MAX_NUM_WAVEFORMS = 2048
SCRIPT_TRIGGER_COUNT = 4

_SCRIPT_RE = re.compile(r"^\s*script\s+(\w+)", re.IGNORECASE | re.MULTILINE)
_GENERATE_RE = re.compile(r"^\s*generate\s+(\w+)", re.IGNORECASE | re.MULTILINE)


class _Device:
    """State of the one simulated card behind a session and its channel views."""

    def __init__(self) -> None:
        self.open = True
        self.generating = False
        self.output_mode = OutputMode.FUNC  # the driver's default
        self.arb_sample_rate = FGEN_5421.max_sample_rate_hz
        self.arb_gain = 1.0
        self.script_to_generate = ""
        self.trigger_types = {i: ScriptTriggerType.TRIG_NONE for i in range(SCRIPT_TRIGGER_COUNT)}
        self.waveforms: dict[str, np.ndarray] = {}
        self.write_pos: dict[str, int] = {}
        self.written: dict[str, int] = {}  # samples written so far
        self.scripts: dict[str, list[str]] = {}  # script -> generate names in text order
        self.hw_playing: str | None = None
        self.triggers_sent: list[str] = []
        self.log: list[str] = []  # call log for tests

    def fail(self, code: int, text: str):
        raise DriverError(code, text)

    def check_open(self) -> None:
        if not self.open:
            self.fail(_BAD_SESSION, "The session handle is not valid.")

    def check_idle(self, what: str) -> None:
        self.check_open()
        if self.generating:
            self.fail(_GENERATING, f"{what} is not allowed while the device is generating. Abort first.")

    def used_samples(self) -> int:
        return sum(w.shape[0] for w in self.waveforms.values())


class _RepeatedCapabilities:
    def __init__(self, device: _Device, prefix: str) -> None:
        self._device = device
        self._prefix = prefix

    def __getitem__(self, item):
        return _SessionBase(self._device, f"{self._prefix}{item}")


def _device_property(name: str, check=None, idle=False):
    def getter(self):
        self._device.check_open()
        return getattr(self._device, name)

    def setter(self, value):
        dev = self._device
        if idle:
            dev.check_idle(f"Setting {name}")
        dev.check_open()
        if check is not None:
            check(dev, value)
        dev.log.append(f"set {name} {getattr(value, 'name', value)}")
        setattr(dev, name, value)

    return property(getter, setter)


def _check_mode(dev, value):
    if not isinstance(value, OutputMode):
        raise TypeError("output_mode must be nifgen.OutputMode")


def _check_rate(dev, value):
    if not (0 < float(value) <= FGEN_5421.max_sample_rate_hz):
        dev.fail(_INVALID_VALUE, f"Invalid value {value} for arb_sample_rate.")


def _check_gain(dev, value):
    if not (0 < float(value) <= FGEN_5421.output_limit_v):
        dev.fail(_INVALID_VALUE, f"Invalid value {value} for arb_gain.")


def _check_script_name(dev, value):
    if value not in dev.scripts:
        dev.fail(_NO_SUCH_WAVEFORM, f"Script '{value}' does not exist.")


class _SessionBase:
    """Properties and methods reachable on the session and on ``channels[...]`` views."""

    output_mode = _device_property("output_mode", _check_mode, idle=True)
    arb_sample_rate = _device_property("arb_sample_rate", _check_rate, idle=True)
    arb_gain = _device_property("arb_gain", _check_gain)
    script_to_generate = _device_property("script_to_generate", _check_script_name, idle=True)

    def __init__(self, device: _Device, repeated_capability: str = "") -> None:
        self._device = device
        self._rep_cap = repeated_capability
        self.channels = _RepeatedCapabilities(device, "")
        self.script_triggers = _RepeatedCapabilities(device, "ScriptTrigger")

    # -- read-only capabilities --
    @property
    def memory_size(self):
        self._device.check_open()
        return MEMORY_BYTES

    @property
    def max_waveform_size(self):
        self._device.check_open()
        return MEMORY_BYTES // FGEN_5421.bytes_per_sample - self._device.used_samples()

    @property
    def min_waveform_size(self):
        self._device.check_open()
        return FGEN_5421.min_waveform_samples

    @property
    def waveform_quantum(self):
        self._device.check_open()
        return FGEN_5421.waveform_quantum_samples

    @property
    def max_num_waveforms(self):
        self._device.check_open()
        return MAX_NUM_WAVEFORMS

    @property
    def script_triggers_count(self):
        self._device.check_open()
        return SCRIPT_TRIGGER_COUNT

    @property
    def script_trigger_type(self):
        self._device.check_open()
        return self._device.trigger_types[self._trigger_index()]

    @script_trigger_type.setter
    def script_trigger_type(self, value):
        self._device.check_idle("Configuring a script trigger")
        if not isinstance(value, ScriptTriggerType):
            raise TypeError("script_trigger_type must be nifgen.ScriptTriggerType")
        self._device.trigger_types[self._trigger_index()] = value
        self._device.log.append(f"set {self._rep_cap}.script_trigger_type {value.name}")

    def _trigger_index(self) -> int:
        m = re.fullmatch(r"ScriptTrigger([0-9]+)", self._rep_cap)
        if not m or int(m.group(1)) >= SCRIPT_TRIGGER_COUNT:
            self._device.fail(_INVALID_VALUE, f"Invalid repeated capability '{self._rep_cap}'.")
        return int(m.group(1))

    # -- waveforms --
    def allocate_named_waveform(self, waveform_name, waveform_size):
        dev = self._device
        dev.check_open()
        if dev.output_mode not in (OutputMode.ARB, OutputMode.SEQ, OutputMode.SCRIPT):
            dev.fail(_WRONG_MODE, "Waveforms can be allocated only in ARB, SEQ or SCRIPT output mode.")
        size = int(waveform_size)
        if waveform_name in dev.waveforms:
            dev.fail(_INVALID_VALUE, f"A waveform named '{waveform_name}' already exists.")
        if size < FGEN_5421.min_waveform_samples or size % FGEN_5421.waveform_quantum_samples:
            dev.fail(_INVALID_VALUE, f"Waveform size {size} is below the minimum or not a multiple of the quantum.")
        if size > self.max_waveform_size:
            dev.fail(_NO_MEMORY, "Insufficient onboard memory for the waveform.")
        if len(dev.waveforms) >= MAX_NUM_WAVEFORMS:
            dev.fail(_NO_MEMORY, "Maximum number of waveforms reached.")
        dev.waveforms[waveform_name] = np.zeros(size)
        dev.write_pos[waveform_name] = 0
        dev.written[waveform_name] = 0
        dev.log.append(f"allocate {waveform_name} {size}")

    def write_waveform(self, waveform_name_or_handle, data):
        dev = self._device
        dev.check_open()
        name = waveform_name_or_handle
        if name not in dev.waveforms:
            dev.fail(_NO_SUCH_WAVEFORM, f"Waveform '{name}' does not exist.")
        if dev.generating and name == dev.hw_playing:
            dev.fail(_GENERATING, f"Waveform '{name}' is being generated and cannot be written.")
        arr = np.asarray(data)
        if arr.dtype != np.float64 or arr.ndim != 1:
            raise TypeError("data must be a 1-D numpy.ndarray of dtype float64")
        if arr.size and np.max(np.abs(arr)) > 1.0:
            dev.fail(_INVALID_VALUE, "Waveform data must be normalized to [-1.0, +1.0].")
        pos = dev.write_pos[name]
        buf = dev.waveforms[name]
        if pos + arr.size > buf.size:
            dev.fail(_INVALID_VALUE, "Data exceeds the allocated waveform size.")
        buf[pos:pos + arr.size] = arr
        dev.write_pos[name] = pos + arr.size
        dev.written[name] = max(dev.written[name], pos + arr.size)
        dev.log.append(f"write {name} {arr.size}@{pos}")

    def set_next_write_position(self, waveform_name_or_handle, relative_to, offset):
        dev = self._device
        dev.check_open()
        name = waveform_name_or_handle
        if name not in dev.waveforms:
            dev.fail(_NO_SUCH_WAVEFORM, f"Waveform '{name}' does not exist.")
        if not isinstance(relative_to, RelativeTo):
            raise TypeError("relative_to must be nifgen.RelativeTo")
        base = 0 if relative_to is RelativeTo.START else dev.write_pos[name]
        pos = base + int(offset)
        if not 0 <= pos <= dev.waveforms[name].size:
            dev.fail(_INVALID_VALUE, "Write position outside the waveform.")
        dev.write_pos[name] = pos
        dev.log.append(f"seek {name} {pos}")

    def delete_waveform(self, waveform_name_or_handle):
        dev = self._device
        dev.check_idle("Deleting a waveform")
        name = waveform_name_or_handle
        if name not in dev.waveforms:
            dev.fail(_NO_SUCH_WAVEFORM, f"Waveform '{name}' does not exist.")
        for n in (dev.waveforms, dev.write_pos, dev.written):
            del n[name]
        dev.log.append(f"delete {name}")

    # -- scripts and triggers --
    def write_script(self, script):
        dev = self._device
        dev.check_idle("Writing a script")
        if dev.output_mode is not OutputMode.SCRIPT:
            dev.fail(_WRONG_MODE, "write_script requires output_mode SCRIPT.")
        blocks = re.split(r"(?im)^\s*end\s+script\s*$", script)
        found = {}
        for block in blocks:
            m = _SCRIPT_RE.search(block)
            if m:
                found[m.group(1)] = _GENERATE_RE.findall(block)
        if not found:
            dev.fail(_INVALID_VALUE, "The script text holds no script.")
        for name, gens in found.items():
            missing = sorted(set(gens) - set(dev.waveforms))
            if missing:
                dev.fail(_NO_SUCH_WAVEFORM, f"Script '{name}' names waveforms that do not exist: {missing}.")
        dev.scripts.update(found)
        dev.log.append(f"script {sorted(found)}")

    def send_software_edge_trigger(self, trigger=None, trigger_id=None):
        dev = self._device
        dev.check_open()
        if not isinstance(trigger, Trigger):
            raise TypeError("Parameter trigger must be of type nifgen.Trigger")
        if trigger is Trigger.SCRIPT:
            m = re.fullmatch(r"ScriptTrigger([0-9]+)", str(trigger_id))
            if not m or int(m.group(1)) >= SCRIPT_TRIGGER_COUNT:
                dev.fail(_INVALID_VALUE, f"Invalid script trigger id {trigger_id!r}.")
            if dev.trigger_types[int(m.group(1))] is not ScriptTriggerType.SOFTWARE_EDGE:
                dev.fail(_INVALID_VALUE, f"{trigger_id} is not configured as a software edge trigger.")
            if not dev.generating:
                dev.fail(_WRONG_MODE, "Script triggers can be sent only while generating.")
            gens = dev.scripts[dev.script_to_generate]
            if dev.hw_playing in gens:
                dev.hw_playing = gens[(gens.index(dev.hw_playing) + 1) % len(gens)]
        dev.triggers_sent.append(str(trigger_id))
        dev.log.append(f"trigger {trigger_id}")


class _Generation:
    def __init__(self, session) -> None:
        self._session = session
        session._initiate_generation()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._session.abort()


class Session(_SessionBase):
    """An NI-FGEN session to one simulated PXI-5421."""

    def __init__(self, resource_name, channel_name=None, reset_device=False, options={}):  # noqa: B006 - same default as nifgen
        super().__init__(_Device(), "")
        self._device.resource_name = resource_name
        self._device.channel_name = channel_name
        self._device.options = dict(options)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def initiate(self):
        return _Generation(self)

    def _initiate_generation(self):
        dev = self._device
        dev.check_idle("Initiating")
        if dev.output_mode is OutputMode.SCRIPT:
            if dev.script_to_generate not in dev.scripts:
                dev.fail(_WRONG_MODE, "script_to_generate does not name a written script.")
            gens = dev.scripts[dev.script_to_generate]
            missing = sorted(set(gens) - set(dev.waveforms))
            if missing:
                dev.fail(_NO_SUCH_WAVEFORM, f"The script names deleted waveforms: {missing}.")
            dev.hw_playing = gens[0] if gens else None
        dev.generating = True
        dev.log.append("initiate")

    def abort(self):
        dev = self._device
        dev.check_open()
        dev.generating = False
        dev.hw_playing = None
        dev.log.append("abort")

    def is_done(self):
        self._device.check_open()
        return not self._device.generating

    def close(self):
        dev = self._device
        dev.check_open()  # the real driver fails on an invalid (closed) handle
        dev.generating = False
        dev.open = False
        dev.log.append("close")
