"""The safety bar: STOP and WITHDRAW always on show above the panels, who holds which
instrument, and the rig's safe state.

STOP cancels every GUI job, then ``experiments.safety.stop_all`` with the ``hold`` state
on the GUI thread (every lease's job asked to stop, the Z loop held and stopped, the
drive off, the digitizer aborted: at once, well inside ``SAFETY.stop_deadline_s``). The
rest runs on the runner's safety lane, so the window never freezes for it: once the
cancelled jobs have unwound, the hold is applied again (a job caught between its cancel
check and an instrument call may have switched the drive back on), then, when the rig's
safe state is ``withdraw``, the withdraw ramp with progress. WITHDRAW cancels every GUI
job and, once they have unwound, runs ``experiments.safety.withdraw`` on the safety lane. A job that fails with an
instrument error (a lost instrument) puts the rig in its safe state the same way, and
the bar says so. Nothing here talks to an instrument directly.
"""

from __future__ import annotations

import logging

from PySide6.QtCore import QTimer, Signal, Slot
from PySide6.QtWidgets import QFrame, QHBoxLayout, QLabel, QProgressBar, QPushButton, QVBoxLayout, QWidget

from afm_lab.errors import InputError, InstrumentError, ReadbackUnavailable
from afm_lab.config.limits import SAFETY
from afm_lab.experiments.safety import hold_now, make_safe, stop_all, withdraw

log = logging.getLogger("afm_lab.ui.safety")

#: How long the safety lane waits for cancelled jobs to unwind before it goes on (s).
UNWIND_WAIT_S = 10.0

#: Refresh of the "held by" line and the buttons' state (Hz).
REFRESH_HZ = 4.0

STOP_STYLE = ("QPushButton { background: #c62828; color: white; font-weight: bold; font-size: 15pt;"
              " padding: 4px 22px; border-radius: 4px; }"
              " QPushButton:disabled { background: #d9a0a0; }")
WITHDRAW_STYLE = ("QPushButton { background: #ffe0b2; color: #5d2a00; font-weight: bold; font-size: 12pt;"
                  " padding: 4px 14px; border: 1px solid #e08000; border-radius: 4px; }")


def lost_instrument(exc: BaseException | None) -> bool:
    """True for an instrument failing (``InstrumentError``), not for a refused request
    (``LimitExceeded`` is also an ``InputError``) nor a read-back the instrument cannot
    give."""
    return (isinstance(exc, InstrumentError) and not isinstance(exc, InputError)
            and not isinstance(exc, ReadbackUnavailable))


def describe_holders(holders: dict[str, str]) -> str:
    """``{"generator": "the tune", "z": "the tune"}`` -> ``"held by: the tune (generator, Z)"``."""
    if not holders:
        return "held by: nobody (all instruments free)"
    by: dict[str, list[str]] = {}
    for resource, holder in holders.items():
        by.setdefault(holder, []).append("Z" if resource == "z" else resource)
    return "held by: " + "; ".join(f"{h} ({', '.join(rs)})" for h, rs in by.items())


def describe_withdraw(result) -> str:
    """One line for a ``WithdrawResult``: Z output (V), extension (nm), coarse steps
    (or that the rig was already withdrawn, e.g. by the cancelled procedure itself)."""
    where = f"Z output {result.z_output_v:+.4f} V = {result.z_extension_nm:+.1f} nm"
    if result.coarse_steps == 0 and result.elapsed_s < SAFETY.withdraw_update_s:
        return f"already withdrawn: {where}"
    return f"withdrawn: {where}, {result.coarse_steps} coarse steps back, in {result.elapsed_s:.2f} s"


def describe_hold(done: dict) -> str:
    """One line for ``stop_all``'s hold part: what was stopped, how fast, who was asked."""
    parts = [f"drive {done.get('drive', '?')}", f"Z loop {done.get('zloop', '?')}",
             f"digitizer {done.get('digitizer', '?')}"]
    text = ", ".join(parts)
    if "hold_reached_s" in done:
        text += f" in {done['hold_reached_s'] * 1e3:.0f} ms"
    asked = done.get("cancelled") or []
    if asked:
        text += "; asked to stop: " + ", ".join(asked)
    return text


class SafetyBar(QFrame):
    """STOP, WITHDRAW, the "held by" line and the last safety action's outcome."""

    status_message = Signal(str)

    def __init__(self, session, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.setObjectName("safety_bar")
        self.setStyleSheet("#safety_bar { background: #fafafa; border-bottom: 1px solid #c0c0c0; }")
        self.withdraw_job = None
        self.last_stop: dict | None = None
        self.last_withdraw = None  # the last WithdrawResult
        self._closed = False

        self.stop_button = QPushButton("STOP", self)
        self.stop_button.setObjectName("safety_stop")
        self.stop_button.setStyleSheet(STOP_STYLE)
        self.stop_button.setToolTip("Esc or Ctrl+.: stop every job at once (drive off, Z loop held, digitizer "
                                    "aborted), then the rig's safe state")
        self.stop_button.clicked.connect(lambda: self.stop())
        self.withdraw_button = QPushButton("WITHDRAW", self)
        self.withdraw_button.setObjectName("safety_withdraw")
        self.withdraw_button.setStyleSheet(WITHDRAW_STYLE)
        self.withdraw_button.setToolTip("stop every job, then retract Z fully and back the coarse positioner off")
        self.withdraw_button.clicked.connect(self.withdraw)
        self.progress = QProgressBar(self)
        self.progress.setObjectName("safety_progress")
        self.progress.setRange(0, 1000)
        self.progress.setMaximumWidth(140)
        self.progress.hide()
        self.state_label = QLabel("", self)
        self.state_label.setObjectName("safety_state")
        self.state_label.setWordWrap(True)
        self.holders_label = QLabel("", self)
        self.holders_label.setObjectName("safety_holders")
        self.holders_label.setWordWrap(True)
        self.safe_state_label = QLabel("", self)
        self.safe_state_label.setObjectName("safety_safe_state")

        row = QHBoxLayout(self)
        row.setContentsMargins(6, 4, 6, 4)
        row.addWidget(self.stop_button)
        row.addWidget(self.withdraw_button)
        row.addWidget(self.progress)
        col = QFrame(self)
        cl = QVBoxLayout(col)
        cl.setContentsMargins(8, 0, 0, 0)
        cl.setSpacing(0)
        cl.addWidget(self.holders_label)
        cl.addWidget(self.state_label)
        row.addWidget(col, 1)
        row.addWidget(self.safe_state_label)

        self._timer = QTimer(self)
        self._timer.setInterval(int(1000 / REFRESH_HZ))
        self._timer.timeout.connect(self.refresh)
        self._timer.start()
        session.rig_changed.connect(self.refresh)
        session.runner.job_done.connect(self._on_job_done)
        session.runner.job_started.connect(lambda _job: self.refresh())  # the new job's lease at once
        self.refresh()

    # -- display --
    @Slot()
    def refresh(self) -> None:
        """Buttons enabled while a rig is connected; who holds what; the safe state."""
        connected = self.session.connected
        self.stop_button.setEnabled(connected)
        withdrawing = self.withdraw_job is not None and self.withdraw_job.is_running()
        self.withdraw_button.setEnabled(connected and not withdrawing)
        if not connected:
            self.holders_label.setText("no instruments connected")
            self.safe_state_label.setText("")
            return
        rig = self.session.rig
        self.holders_label.setText(describe_holders(rig.ownership.holders()))
        self.safe_state_label.setText(f"safe state: {rig.safe_state}")

    def _say(self, text: str) -> None:
        self.state_label.setText(text)
        self.status_message.emit(text)
        log.warning("%s", text)

    # -- actions --
    @Slot()
    def stop(self, reason: str = "STOP") -> dict | None:
        """Cancel every GUI job and hold the rig at once (``stop_all`` with ``hold``);
        then the withdraw on the safety lane when the rig's safe state is ``withdraw``.
        Returns ``stop_all``'s dict (None without a rig, or when a safe-state action
        already runs: then the whole STOP is queued behind it on the safety lane)."""
        if not self.session.connected:
            return None
        rig = self.session.rig
        asked_jobs = self.session.runner.cancel_all()
        state = rig.safe_state
        lock = rig.ownership.safety
        if not lock.acquire(blocking=False):
            # A withdraw holds the rig's safety lock: the drive goes off now (hold_now does
            # not wait for it); waiting for the rest here would freeze the window, so the
            # rest of the STOP queues behind the withdraw (it then finds Z retracted).
            zloop = self.session.zloop
            held = hold_now(rig, zloop=zloop)
            self._say(f"{reason}: {describe_hold(held)}; a withdraw is running, the rest of the stop follows it")
            self._start_safety_job(lambda ctx: stop_all(rig, zloop=zloop, safe_state=state), "stop")
            return None
        try:
            done = stop_all(rig, zloop=self.session.zloop, safe_state="hold")
        finally:
            lock.release()
        done["jobs_cancelled"] = asked_jobs
        self.last_stop = done
        then = "; withdrawing..." if state == "withdraw" else " (safe state: hold)"
        self._say(f"{reason}: {describe_hold(done)}{then}")
        self._start_withdraw(reason, hold_again=True, withdraw_too=state == "withdraw")
        self.refresh()
        return done

    @Slot()
    def withdraw(self):
        """Cancel every GUI job, then (on the safety lane, once they have unwound) the
        withdraw safe state: loops stopped, drive off, digitizer aborted, Z retracted, the
        positioner backed off (progress in the bar, the result in the status line).
        Returns the job."""
        if not self.session.connected:
            return None
        if self.withdraw_job is not None and self.withdraw_job.is_running():
            return self.withdraw_job
        self.session.runner.cancel_all()
        return self._start_withdraw("WITHDRAW", hold_again=True)  # the withdraw safe state: drive off too

    def _start_withdraw(self, reason: str, hold_again: bool = False, withdraw_too: bool = True):
        """On the safety lane: wait for the cancelled jobs, the hold again
        (``hold_again``), then the withdraw (``withdraw_too``)."""
        rig = self.session.rig
        zloop = self.session.zloop
        runner = self.session.runner

        def work(ctx):
            runner.wait_work(UNWIND_WAIT_S)
            if hold_again:
                make_safe(rig, zloop, "hold")
            if withdraw_too:
                return withdraw(rig, zloop=zloop, progress=ctx.report)
            return None

        job = self._start_safety_job(work, "withdraw" if withdraw_too else "hold")
        self.withdraw_job = job
        job.succeeded.connect(lambda res: self._withdrawn(reason, res))
        self.refresh()
        return job

    def _start_safety_job(self, fn, name: str):
        job = self.session.runner.submit(fn, name, lane="safety")
        self.progress.setValue(0)
        self.progress.show()
        job.progress.connect(lambda f, _s: self.progress.setValue(int(round(1000 * f))))
        job.failed.connect(lambda exc: self._say(f"{name} failed: {exc}"))
        job.done.connect(self._safety_job_done)
        return job

    def _withdrawn(self, reason: str, result) -> None:
        if result is None:  # hold only: the jobs have unwound, the drive is off
            self._say(f"{reason}: every job stopped; rig held (safe state: hold)")
            return
        self.last_withdraw = result
        self._say(f"{reason}: {describe_withdraw(result)}")

    def _safety_job_done(self) -> None:
        self.progress.hide()
        self.refresh()

    @Slot(object)
    def _on_job_done(self, job) -> None:
        """A panel's job lost its instrument: put the rig in its safe state and say so."""
        if self._closed:
            return  # the window is closing: Session.shutdown makes the rig safe
        if job.lane != "work" or job.state != "failed" or not lost_instrument(job.error):
            return
        if job.makes_safe_itself:
            self._say(f"{job.name} failed ({job.error}); it put the rig in its safe state")
            return
        self.stop(reason=f"{job.name} failed ({job.error}); safe state")

    def shutdown(self) -> None:
        self._closed = True
        self._timer.stop()


__all__ = ["SafetyBar", "describe_holders", "describe_withdraw", "lost_instrument"]
