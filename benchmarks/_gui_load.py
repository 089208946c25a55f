"""Shared pieces of the GUI benchmarks (``bench_gui_latency.py``, ``bench_realtime.py``):
the window offscreen on the virtual AFM, the 5 ms event-loop probe, the operator's
load driven through the panels' own actions, and the extra CPU-bound process.

Nothing here is a target or a measurement policy: each benchmark decides what it
measures and prints.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import numpy as np  # noqa: E402

#: The event-loop probe's interval (ms): its lateness is what an operator feels as lag.
PROBE_MS = 5
#: The 4 M-sample records of the issue's load.
RECORD_SAMPLES = 4_000_000
#: The drive sweep of the load (Hz): around the free resonance, default step.
SWEEP_START_HZ = 293_900
SWEEP_STOP_HZ = 295_900
#: The simulation study of the load (a thesis figure).
STUDY_PRESET = "Figure 3.7: several distances"

#: The burner: a pure-Python busy loop that ends by itself when its parent is gone
#: (killed without its ``finally``) or after its lifetime.
_BURN = ("import os, sys, time\n"
         "parent, end = os.getppid(), time.monotonic() + float(sys.argv[1])\n"
         "while os.getppid() == parent and time.monotonic() < end:\n"
         "    for _ in range(200000):\n"
         "        pass\n")


def start_burner(lifetime_s: float) -> subprocess.Popen:
    """Start one CPU-bound process beside the benchmark (normal priority); it exits by
    itself after ``lifetime_s`` or when this process is gone. Stop it with
    ``stop_burner`` in a ``finally``."""
    return subprocess.Popen([sys.executable, "-c", _BURN, f"{lifetime_s:.1f}"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def stop_burner(proc: subprocess.Popen | None) -> None:
    """Terminate the burner (kill if it does not go within 2 s) and reap it."""
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(2.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(2.0)


class Gui:
    """The application, a session on the virtual AFM (wall clock) and the main window,
    offscreen, with its runs and settings in a temporary folder. ``ok`` is False (and
    ``message`` says why) when the virtual AFM could not open."""

    def __init__(self, prefix: str = "afm-bench-gui-", size=(1280, 720)) -> None:
        from afm_lab.ui.app import ensure_app
        from afm_lab.ui.main_window import MainWindow
        from afm_lab.ui.persistence import open_settings
        from afm_lab.ui.session import Session

        self.app = ensure_app(offscreen=True)
        self.tmp = tempfile.TemporaryDirectory(prefix=prefix)
        self.session = Session.open("sim", runs_dir=os.path.join(self.tmp.name, "runs"))
        self.ok = self.session.connected
        self.message = self.session.message
        self.window = None
        if self.ok:
            self.window = MainWindow(self.session, open_settings(os.path.join(self.tmp.name, "gui.ini")))
            self.window.resize(*size)
            self.window.show()

    def panel(self, key: str):
        return self.window.panels[key]

    def close(self) -> None:
        """Close the window (the session's safe order) and remove the temporary folder."""
        if self.window is not None:
            self.window.close()
            self.window = None
        self.tmp.cleanup()


class Probe:
    """A ``PROBE_MS`` QTimer on the event loop; ``run_for`` spins the loop and returns the
    probe's lateness (ms, one value per interval).

    Ctrl-C and SIGTERM end the event loop and raise ``KeyboardInterrupt`` from
    ``run_for`` (an exception raised inside a Qt slot would be printed and swallowed), so
    the benchmark's ``finally`` runs."""

    def __init__(self) -> None:
        from PySide6.QtCore import QElapsedTimer, QTimer

        self.interrupted = False
        self._loop = None
        for signo in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signo, self._on_signal)
        self.ticks: list[float] = []
        self._clock = QElapsedTimer()
        self._clock.start()
        self._timer = QTimer()
        self._timer.setInterval(PROBE_MS)
        #: perf_counter of the latest probe tick (a watchdog thread sees a blocked event loop).
        self.last_tick_s = time.perf_counter()
        self._timer.timeout.connect(self._tick)
        self._timer.start()

    def run_for(self, seconds: float) -> np.ndarray:
        """Spin the event loop for ``seconds``; returns the probe's lateness (ms)."""
        from PySide6.QtCore import QEventLoop, QTimer

        self.ticks.clear()
        loop = QEventLoop()
        self._loop = loop
        QTimer.singleShot(int(seconds * 1000), loop.quit)
        if not self.interrupted:
            loop.exec()
        self._loop = None
        if self.interrupted:
            raise KeyboardInterrupt
        dt = np.diff(np.array(self.ticks))
        return np.maximum(dt - PROBE_MS, 0.0)

    def _tick(self) -> None:
        self.ticks.append(self._clock.nsecsElapsed() * 1e-6)
        self.last_tick_s = time.perf_counter()

    def _on_signal(self, _signo, _frame) -> None:
        # Runs in the main thread between Qt callbacks: quit the loop, raise after it.
        self.interrupted = True
        if self._loop is not None:
            self._loop.quit()

    def wait_until(self, cond, timeout_s: float, step_s: float = 0.05) -> bool:
        """Spin the event loop until ``cond()`` (True) or ``timeout_s`` passed (False)."""
        end = time.perf_counter() + timeout_s
        while not cond():
            if time.perf_counter() > end:
                return False
            self.run_for(step_s)
        return True

    def stop(self) -> None:
        self._timer.stop()


def lateness_stats(late: np.ndarray) -> dict:
    """p50 / p99 / max (ms) and the count of probe lateness values."""
    if late.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {"p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)),
            "max": float(late.max()), "n": int(late.size)}


class Load:
    """The operator's load, through the panels' actions, until ``stop()``: back-to-back
    ``RECORD_SAMPLES`` acquisitions (each analysed and plotted by the Acquisition panel),
    a drive sweep and a simulation study, each re-planned / restarted when it ends
    (``restart``; False: each once). ``counts`` says how many of each were started."""

    def __init__(self, window, parts=("acquire", "sweep", "study"), restart: bool = True) -> None:
        self.window = window
        self.parts = set(parts)
        self.restart = restart
        self.running = False
        self.counts = {"records": 0, "sweeps": 0, "studies": 0}
        self.acq = window.panels["acquisition"]
        self.drive = window.panels["drive"]
        self.studies = window.panels["studies"]

    def start(self) -> None:
        self.running = True
        self.window.show_panel("acquisition")
        if "acquire" in self.parts:
            self.acq.f["record_samples"].set_text(str(RECORD_SAMPLES))
            self.acq.form.revalidate()
            self._next_record()
        if "sweep" in self.parts:
            self.drive.p["start_hz"].set_text(f"{SWEEP_START_HZ:g}")
            self.drive.p["stop_hz"].set_text(f"{SWEEP_STOP_HZ:g}")
            self._next_sweep()
        if "study" in self.parts:
            self.studies.apply_preset(STUDY_PRESET)
            self._next_study()

    def stop(self) -> None:
        """No new record, sweep or study (those running go on to their end)."""
        self.running = False

    def busy(self) -> bool:
        """True while a record, its analysis, the sweep or the study still runs."""
        jobs = (self.acq.job, self.acq.analysis_job, self.drive.sweep_job, self.studies.job)
        return any(j is not None and j.is_running() for j in jobs)

    def _again(self, fn, always: bool = False):
        from PySide6.QtCore import QTimer

        def later(*_a):
            if self.running and (always or self.restart):
                QTimer.singleShot(0, fn)
        return later

    def _next_record(self) -> None:
        if not self.running:
            return
        job = self.acq.acquire()
        if job is None:  # refused (busy): try again shortly
            from PySide6.QtCore import QTimer

            QTimer.singleShot(100, self._next_record)
            return
        self.counts["records"] += 1
        job.done.connect(self._again(self._next_record, always=True))

    def _next_sweep(self) -> None:
        if not self.running:
            return
        self.drive.plan_form.revalidate()
        self.drive.make_plan()
        self.drive.play_sweep()
        job = self.drive.sweep_job
        if job is None or not job.is_running():
            from PySide6.QtCore import QTimer

            QTimer.singleShot(200, self._next_sweep)  # the drive is loading: try again
            return
        self.counts["sweeps"] += 1
        job.done.connect(self._again(self._next_sweep))

    def _next_study(self) -> None:
        if not self.running:
            return
        self.studies.start()
        job = self.studies.job
        if job is None or not job.is_running():
            from PySide6.QtCore import QTimer

            QTimer.singleShot(200, self._next_study)
            return
        self.counts["studies"] += 1
        job.done.connect(self._again(self._next_study))
