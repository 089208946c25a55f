"""The rigs the contract tests run on: one per backend, built in ONE place (``open_rig``).

* ``sim``: ``build_sim_rig`` (virtual AFM, virtual clock);
* ``ni``: ``NiFgen`` / ``NiScope`` / ``NiDaq`` on the driver fakes of ``tests/fakes``
  (virtual clock); the fakes' device state is the "card", so a rig opened again sees
  what the previous session left (the DAQ's outputs keep their value, like DAQmx);
* ``visa``: the rig file's way, ``build_rig`` with ``visa`` instruments and pyvisa-py,
  against an in-process ``serve-sim`` (``SimInstrumentServers`` on ephemeral ports,
  wall-clock plant) started for the test.

``Bench.sent()`` is what was sent so far that could change an instrument (NI: the
fakes' call logs, which record calls and settings, not property reads; VISA: every
message the servers received except pure queries, which a backend may need to ask
what is playing; sim: nothing crosses a wire, so tests compare the instrument state
instead), for "refused before anything is sent".
"""

from __future__ import annotations

import dataclasses

import pytest

from afm_lab.clock import VirtualClock, WallClock
from afm_lab.config.settings import InstrumentSettings, RigSettings
from afm_lab.instruments.base import Rig
from afm_lab.instruments.rig import build_rig, build_sim_rig
from fakes import fake_nidaqmx, fake_nifgen, fake_niscope

#: The backends every contract test runs on.
BACKENDS = ("sim", "ni", "visa")
#: VISA options of the contract rig (generous timeout: a loaded machine answers late).
VISA_OPTIONS = {"visa_library": "@py", "timeout_s": 30.0}
NI_RESOURCES = {"generator": "PXI1Slot2", "digitizer": "PXI1Slot3", "daq": "Dev1"}


@dataclasses.dataclass
class Bench:
    """One backend's rig under test and what the test can observe of it."""

    backend: str
    rig: Rig
    _context: dict

    def sent(self) -> list[str]:
        """What was sent so far that could change an instrument, oldest first (empty on
        sim)."""
        return list(self._context["sent"]())

    def reopen(self, **daq_options) -> Rig:
        """Close the rig and open a new one on the same instruments (ni, visa: a new
        session on the same card / server; sim: a rig has one plant, so the same rig)."""
        if self.backend == "sim":
            return self.rig
        self.rig.close()
        self.rig = open_rig(self.backend, self._context, daq_options=daq_options)
        return self.rig


def open_rig(backend: str, context: dict, *, daq_options: dict | None = None) -> Rig:
    """THE construction of a contract rig (switch to ``instruments.rig.open_instrument``
    here, once for every test). ``context`` holds what the backend's instruments live on
    (the servers for visa) and collects what ``Bench.sent`` reports."""
    if backend == "sim":
        return build_sim_rig(seed=0)
    if backend == "ni":
        from afm_lab.instruments.ni_daq import NiDaq
        from afm_lab.instruments.ni_fgen import NiFgen
        from afm_lab.instruments.ni_scope import NiScope

        clock = context.setdefault("clock", VirtualClock())
        gen = NiFgen(NI_RESOURCES["generator"], None, driver_module=fake_nifgen, clock=clock)
        scope = NiScope(NI_RESOURCES["digitizer"], None, driver_module=fake_niscope, clock=clock)
        daq = NiDaq(NI_RESOURCES["daq"], dict(daq_options or {}), driver_module=fake_nidaqmx)
        context["devices"].extend([gen._session._device, scope._session._device])
        return Rig(generator=gen, digitizer=scope, daq=daq, clock=clock, backend="ni")
    if backend == "visa":
        res = context["servers"].resources
        settings = RigSettings(*(InstrumentSettings("visa", res[n], dict(VISA_OPTIONS, **(
            (daq_options or {}) if n == "daq" else {}))) for n in ("generator", "digitizer", "daq")), clock="wall")
        return build_rig(settings, clock=WallClock())
    raise AssertionError(backend)


def _ni_context(monkeypatch) -> dict:
    """Fresh fake cards; every DAQmx task and nimi session is recorded for ``sent``."""
    monkeypatch.setattr(fake_nidaqmx, "INPUT_V", {})
    monkeypatch.setattr(fake_nidaqmx, "OUTPUT_V", {})
    tasks: list = []

    class RecordedTask(fake_nidaqmx.Task):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            tasks.append(self)

    monkeypatch.setattr(fake_nidaqmx, "Task", RecordedTask)
    context: dict = {"devices": [], "tasks": tasks}
    context["sent"] = lambda: ([line for dev in context["devices"] for line in dev.log]
                               + [f"{t.name}: {c}" for t in tasks for c in t.calls])
    return context


def _visa_context(monkeypatch, servers) -> dict:
    """Every message but a pure query the three servers receive, in arrival order."""
    received: list[str] = []
    for inst in (servers.awg, servers.scope, servers.daq):
        execute = inst.execute

        def recording(message, _execute=execute, _name=type(inst).__name__, **kw):
            text = bytes(message)[:200].decode("ascii", "replace")
            if not all(part.strip().endswith("?") for part in text.split(";")):
                received.append(f"{_name}: {text[:60]}")
            return _execute(message, **kw)  # gone=, errors= (the connection's own queue)

        monkeypatch.setattr(inst, "execute", recording)
    return {"servers": servers, "sent": lambda: list(received)}


@pytest.fixture
def make_bench(monkeypatch):
    """``make_bench(backend) -> Bench``; every rig it opened is closed after the test."""
    opened: list[Bench] = []
    servers_started: list = []

    def make(backend: str) -> Bench:
        if backend == "sim":
            context: dict = {"sent": lambda: []}
        elif backend == "ni":
            context = _ni_context(monkeypatch)
        else:
            from afm_lab.sim.emulators.server import SimInstrumentServers

            servers = SimInstrumentServers(awg_port=0, scope_port=0, daq_port=0).start()
            servers_started.append(servers)
            context = _visa_context(monkeypatch, servers)
        bench = Bench(backend, open_rig(backend, context), context)
        opened.append(bench)
        return bench

    yield make
    for bench in opened:
        try:
            bench.rig.close()
        except Exception:  # noqa: BLE001 - the test's own failure is the one to report
            pass
    for servers in servers_started:
        servers.stop()


@pytest.fixture(params=BACKENDS)
def bench(request, make_bench) -> Bench:
    """A rig of each backend in turn."""
    return make_bench(request.param)
