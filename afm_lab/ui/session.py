"""The live session behind one window: the rig, the backend name, the workers and the
shutdown order.

Opening a backend calls the rig builder (``afm_lab.instruments.rig``); a missing vendor
runtime (``DriverMissing``) or any other instrument error leaves the session without a
rig and with a one-line message telling the operator how to start in simulation, instead
of a traceback. Shutdown order (docs/architecture.md, "Threads and processes"): cancel
procedures and wait for the workers, then ``experiments.safety.make_safe`` in the rig's
configured safe state (``Rig.safe_state``: hold, or hold and withdraw), then close the
instruments.

A simulated rig's plant kernels are loaded once in ``open`` (``warm_up_plant_kernels``)
so none is loaded mid-session.

Ownership: a panel's job that uses an instrument holds it (``submit_holding``: a lease
on the rig, taken before the job starts, released when its function returns), so a
conflicting request is refused at once with ``InstrumentBusy`` naming the holder.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import threading
import time
from pathlib import Path
from typing import Any, Callable

from PySide6.QtCore import QObject, Signal

from afm_lab.clock import WallClock
from afm_lab.config.backends import BACKEND_NAMES, backend_info
from afm_lab.config.settings import RigSettings, load_rig_settings
from afm_lab.errors import AfmLabError, DriverMissing, NotConnected
from afm_lab.experiments.safety import make_safe
from afm_lab.instruments.base import ERROR_SIGNAL_CHANNEL
from afm_lab.instruments.rig import build_rig, build_sim_rig
from afm_lab.ui.instrument_log import log_rig
from afm_lab.ui.workers import JobRunner
from afm_lab.zcontrol.loop_process import prewarm as prewarm_loop_host

log = logging.getLogger("afm_lab.ui.session")

BACKENDS = BACKEND_NAMES
BACKEND_LABELS = {name: backend_info(name).label for name in BACKEND_NAMES}

SIM_HINT = "start in simulation with:  afm-lab gui --backend sim"


def load_settings(config_path: str | None, backend: str | None):
    """Rig settings from ``config_path`` (TOML) or the defaults. ``backend`` (sim, ni,
    visa) puts every instrument on that backend, keeping the file's plant settings and
    seed; None keeps the file's backends (or sim without a file)."""
    settings = load_rig_settings(config_path) if config_path else RigSettings()
    if backend:
        base = RigSettings.with_backend(backend)
        settings = dataclasses.replace(settings, generator=base.generator, digitizer=base.digitizer, daq=base.daq)
    return settings


def warm_up_plant_kernels(rig) -> float:
    """Load the virtual AFM's compiled kernels before the session is used, so that no
    worker or Z-loop tick loads numba's cached code mid-session (it holds the GIL while
    it loads, ~0.4 s the first time). Runs the code paths a session uses (a drive
    playing, a DAQ read, a short digitizer record) on a throwaway simulated rig with the
    same plant settings and its own virtual clock: ``rig`` itself is not touched. Does
    nothing for a rig without a plant. Returns the seconds it took; a failure is logged,
    never raised (the session then loads the kernels on first use)."""
    plant = getattr(rig, "plant", None)
    config = getattr(plant, "config", None)
    if config is None:
        return 0.0
    from afm_lab.drive import burst_script, design_biharmonic

    t0 = time.perf_counter()
    try:
        spare = build_sim_rig(config=config)
        try:
            gen, scope = spare.generator, spare.digitizer
            wf = design_biharmonic(config.resonance_hz, 0.1 * gen.output_limit_v(), 0.0,
                                   sample_rate_hz=10e6, n_samples=10_000, name="warmup")
            gen.configure(wf.sample_rate_hz, wf.gain_v)
            gen.write_waveform(wf.name, wf.samples_norm)
            gen.write_script(burst_script([wf.name]))
            gen.initiate()
            spare.clock.advance(1e-3)
            spare.daq.read(ERROR_SIGNAL_CHANNEL)
            scope.configure_vertical(10.0)
            scope.configure_horizontal(25e6, 2000)
            scope.initiate()
            scope.fetch(0, 2000)
        finally:
            spare.close()
    except Exception as exc:  # noqa: BLE001 - a warm-up must never stop a session opening
        log.warning("plant kernel warm-up failed: %s: %s", type(exc).__name__, exc)
    took_s = time.perf_counter() - t0
    log.info("plant kernels loaded in %.3f s", took_s)
    return took_s


def settings_backend(settings) -> str:
    """One word for the status bar: the generator's backend, or 'mixed'."""
    names = {settings.generator.backend, settings.digitizer.backend, settings.daq.backend}
    return names.pop() if len(names) == 1 else "mixed"


class Session(QObject):
    """Rig + workers of one GUI window. ``rig`` is None when the backend could not open."""

    rig_changed = Signal()
    zloop_changed = Signal()
    #: A procedure left the generator playing: (DriveControl, who set it).
    drive_changed = Signal(object, str)
    #: Measured lab values (tune, calibration) for the panels' entries: {name: value}.
    lab_values_changed = Signal(dict)

    def __init__(self, rig=None, backend: str = "sim", message: str = "", settings: Any = None,
                 runs_dir: str | Path = "runs", parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.rig = rig
        self.backend = backend
        self.message = message
        self.settings = settings
        self.runs_dir = Path(runs_dir)
        self.runner = JobRunner(parent=self)
        #: The running Z loop, if any (set by the Z panel; procedures get it too).
        self.zloop = None
        #: Called at shutdown before the rig closes (panels register their own stop/save).
        self._shutdown_hooks: list[Callable[[], None]] = []
        #: Sections of the settings snapshot written into run files: name -> provider.
        self.snapshot_sections: dict[str, Callable[[], Any]] = {}
        self.closed = False

    # -- construction --
    @classmethod
    def open(cls, backend: str | None = "sim", config_path: str | None = None, runs_dir: str | Path = "runs",
             clock=None, parent: QObject | None = None) -> "Session":
        """Open ``backend`` (sim, ni, visa; None: what the config file says, else sim).
        Never raises for instrument problems: the returned session then has ``rig=None``
        and a ``message``."""
        clock = clock if clock is not None else WallClock()
        try:
            settings = load_settings(config_path, backend)
            backend = settings_backend(settings) if backend is None else backend
        except AfmLabError as exc:
            return cls(None, backend or "sim", f"cannot read the settings: {exc}", None, runs_dir, parent)
        except OSError as exc:
            return cls(None, backend or "sim", f"cannot read {config_path}: {exc}", None, runs_dir, parent)
        try:
            rig = build_rig(settings, clock=clock)
        except DriverMissing as exc:
            log.warning("%s", exc)
            return cls(None, backend, f"{exc}. To {SIM_HINT}", settings, runs_dir, parent)
        except ImportError as exc:
            log.warning("backend %s unavailable: %s", backend, exc)
            return cls(None, backend, f"the {backend} backend is not available ({exc}). To {SIM_HINT}",
                       settings, runs_dir, parent)
        except AfmLabError as exc:
            log.warning("cannot open the %s backend: %s", backend, exc)
            return cls(None, backend, f"cannot open the {backend} instruments: {exc}. To {SIM_HINT}",
                       settings, runs_dir, parent)
        except Exception as exc:  # noqa: BLE001 - a driver's own exception: still one line, no traceback
            log.warning("cannot open the %s backend: %s: %s", backend, type(exc).__name__, exc)
            return cls(None, backend, f"cannot open the {backend} instruments ({type(exc).__name__}: {exc}). "
                       f"To {SIM_HINT}", settings, runs_dir, parent)
        log.info("backend %s open", backend)
        warm_up_plant_kernels(rig)  # before any window or worker uses the rig
        rig = log_rig(rig)
        # The Z loop's own process, spawned now on a thread (about 0.5 s) so Start loop
        # and the approach's hand-over do not wait for it on the GUI thread.
        threading.Thread(target=prewarm_loop_host, args=(rig,), name="zloop-prewarm", daemon=True).start()
        return cls(rig, getattr(rig, "backend", backend), "", settings, runs_dir, parent)

    def replace_rig(self, rig, backend: str) -> None:
        """Adopt a newly opened rig (e.g. the operator switched to simulation)."""
        self.rig = log_rig(rig)
        self.backend = backend
        self.message = ""
        self.rig_changed.emit()

    def set_zloop(self, zloop) -> None:
        """Make ``zloop`` the session's Z loop (the Z panel shows it; procedures get it).
        A different loop that was running is stopped first, holding Z."""
        old = self.zloop
        if old is not None and old is not zloop and getattr(old, "running", False):
            old.stop()
        self.zloop = zloop
        self.zloop_changed.emit()

    @property
    def connected(self) -> bool:
        return self.rig is not None and not self.closed

    def backend_label(self) -> str:
        label = BACKEND_LABELS.get(self.backend, self.backend)
        if self.backend == "sim" and self.rig is not None:
            clock = "virtual" if getattr(self.rig.clock, "is_virtual", False) else "wall"
            label = f"{label}, {clock} clock"
        return f"{self.backend}: {label}" if self.connected else f"{self.backend}: not connected"

    def new_run_path(self, kind: str) -> Path:
        """A fresh run file name under ``runs_dir`` (the directory is created)."""
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        path = self.runs_dir / f"{kind}-{stamp}.h5"
        n = 1
        while path.exists():
            path = self.runs_dir / f"{kind}-{stamp}-{n}.h5"
            n += 1
        return path

    def settings_snapshot(self) -> dict:
        """Every setting that produced a measurement: backend, rig settings, the virtual
        AFM's config when simulated, and each panel's section (drive, Z loop, ...)."""
        snap: dict[str, Any] = {"backend": self.backend}
        if self.settings is not None:
            snap["rig"] = self.settings
        plant = getattr(self.rig, "plant", None) if self.rig is not None else None
        cfg = getattr(plant, "config", None)
        if cfg is not None:
            snap["plant"] = cfg
        for name, provider in self.snapshot_sections.items():
            try:
                snap[name] = provider()
            except Exception as exc:  # noqa: BLE001 - a snapshot must never stop a save
                snap[name] = {"error": str(exc)}
        return snap

    # -- jobs holding instruments --
    def submit_holding(self, holder: str, resources: tuple[str, ...], fn: Callable, name: str):
        """Hold ``resources`` of the rig for ``holder`` (``"the drive sweep"``) and run
        ``fn(context)`` as a job that keeps them until it returns; STOP (the lease's
        cancel) cancels the job. Raises ``InstrumentBusy`` naming the present holder
        (nothing is started) and ``NotConnected`` without a rig."""
        if not self.connected:
            raise NotConnected("no instruments are connected")
        job_box: list = []
        lease = self.rig.lease(holder, *resources, cancel=lambda: job_box[0].cancel() if job_box else None)

        def work(ctx):
            ctx.lease = lease
            try:
                return fn(ctx)
            finally:
                lease.release()

        job = self.runner.submit(work, name)
        job_box.append(job)
        job.done.connect(lease.release)  # a job refused at shutdown never ran its function
        return job

    # -- shutdown --
    def add_shutdown_hook(self, hook: Callable[[], None]) -> None:
        self._shutdown_hooks.append(hook)

    def shutdown(self, timeout_s: float = 15.0) -> dict:
        """Stop everything in the safe order: workers (procedures cancel and make the rig
        safe themselves), the panels' hooks, ``make_safe`` (Z loop stopped holding Z,
        drive off, digitizer aborted), instruments closed. Returns what was done."""
        done: dict[str, Any] = {}
        if self.closed:
            return done
        done["workers_stopped"] = self.runner.shutdown(timeout_s)
        for hook in self._shutdown_hooks:
            try:
                hook()
            except Exception as exc:  # noqa: BLE001 - keep shutting down
                log.warning("shutdown step failed: %s", exc)
        if self.rig is not None:
            # The rig's configured safe state, then close the instruments.
            done.update(make_safe(self.rig, self.zloop, self.rig.safe_state))
            try:
                self.rig.close()
                done["instruments"] = "closed"
            except Exception as exc:  # noqa: BLE001
                done["instruments"] = f"error: {exc}"
        self.closed = True
        log.info("shutdown: %s", done)
        return done
