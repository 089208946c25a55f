"""The live demo of screenshot mode (``afm-lab gui --backend sim --screenshot FILE``).

A new operator should see a microscope at work, not a Z loop pushing a free cantilever
towards a sample it never reaches. So the demo does what an operator does, through the
panels' own public actions (the same procedures and calls the buttons use):

1. the Drive panel switches the drive on (its ``start_live``), the Simulation studies
   panel runs a thesis figure and the Imaging panel a small scan of the default grating
   (their ``start_live(demo=True)``; the scan holds no instrument);
2. a short record of the free oscillation is acquired (Acquisition panel);
3. the Approach procedure engages the tip and hands over to its Z loop (Experiments
   panel; the Z panel then shows that loop holding the amplitude);
4. a record is acquired in tapping contact, and the operator steps Z up by
   ``DEMO_STEP_NM`` so the strip charts show the loop answer a step.

Each stage starts when the previous one is done (job signals), so no two of them use the
digitizer at once. Nothing here touches an instrument directly.
"""

from __future__ import annotations

import logging

from PySide6.QtCore import QObject, QTimer

log = logging.getLogger("afm_lab.ui.demo")

#: Record length of the demo acquisitions (10 ms at 25 MS/s: hundreds of cycles, a small
#: run file at close).
DEMO_RECORD_SAMPLES = 250_000
#: Wait after the drive is on before the first record (the cantilever settles meanwhile).
FIRST_RECORD_DELAY_MS = 800
#: How often the demo looks whether the drive is on yet, and for how long at most (the
#: drive is loaded on a worker; a busy machine can take seconds).
DRIVE_POLL_MS = 100
DRIVE_WAIT_MAX_MS = 20_000
#: Approach entries of the demo: a shorter hand-over than the default (wall clock).
DEMO_APPROACH = {"handover_s": 2.0}
#: Operator Z step once engaged (nm, sample towards the tip) and when (ms after the
#: engaged record).
DEMO_STEP_NM = 3.0
STEP_DELAY_MS = 1500


class LiveDemo(QObject):
    """Runs the demo stages on the panels of ``window`` (any of them may be missing)."""

    def __init__(self, window) -> None:
        super().__init__(window)
        self.window = window
        self.stage = "idle"
        self._jobs: list = []  # keep the jobs referenced while their signals matter

    def _panel(self, key: str):
        return self.window.panels.get(key)

    def start(self) -> None:
        """Begin with the free-oscillation record, once the drive is on."""
        self.stage = "waiting"
        self._drive_waited_ms = 0
        QTimer.singleShot(DRIVE_POLL_MS, self._wait_for_drive)

    def _wait_for_drive(self) -> None:
        # A record taken before the drive's load job (started by the Drive panel's
        # start_live) finished shows a cantilever at rest, not a microscope at work:
        # the settling delay starts only when it is done.
        drive = self._panel("drive")
        loading = drive is not None and drive.loading
        if loading and self._drive_waited_ms < DRIVE_WAIT_MAX_MS:
            self._drive_waited_ms += DRIVE_POLL_MS
            QTimer.singleShot(DRIVE_POLL_MS, self._wait_for_drive)
            return
        if loading:
            log.warning("demo: the drive did not come on within %d s", DRIVE_WAIT_MAX_MS // 1000)
        QTimer.singleShot(FIRST_RECORD_DELAY_MS, self._free_record)

    def _acquire(self, then) -> bool:
        acq = self._panel("acquisition")
        if acq is None:
            return False
        acq.f["record_samples"].set_value(DEMO_RECORD_SAMPLES)
        acq.form.revalidate()
        job = acq.acquire()
        if job is None:
            return False
        self._jobs.append(job)
        job.done.connect(then)
        return True

    def _free_record(self) -> None:
        self.stage = "free record"
        if not self._acquire(self._approach):
            self._approach()

    def _approach(self) -> None:
        exp = self._panel("experiments")
        if exp is None:
            self.stage = "done"
            return
        self.stage = "approach"
        job = exp.run("approach", **DEMO_APPROACH)
        if job is None:
            log.warning("demo: the approach did not start: %s", exp.form_error.text())
            self.stage = "done"
            return
        self._jobs.append(job)
        job.succeeded.connect(self._engaged)

    def _engaged(self, result) -> None:
        if not getattr(result, "engaged", False):
            log.warning("demo: the approach did not engage (%s)", getattr(result, "message", ""))
            self.stage = "done"
            return
        self.stage = "engaged record"
        if not self._acquire(self._schedule_step):
            self._schedule_step()

    def _schedule_step(self) -> None:
        self.stage = "engaged"
        QTimer.singleShot(STEP_DELAY_MS, self._step)

    def _step(self) -> None:
        z = self._panel("z")
        if z is not None and z.loop is not None and z.loop.running:
            z.step.set_value(DEMO_STEP_NM)
            z.step_form.revalidate()
            z.apply_step(+1)
        self.stage = "done"
