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

WITHDRAW is never disabled: pressed while a safety action runs it says "already
withdrawing" and changes nothing. The last action's line is greyed and marked
"earlier (time)" once the state has moved on from it; after STOP / WITHDRAW the drive
reads "off (commanded), read-back pending" until the generator is read back, never a
stale "on"; ``after_safety_action`` (until the operator starts a job) lets the window
keep messages that invite switching the drive back on off the status bar.

State, one row beside the buttons (refreshed at ``REFRESH_HZ`` and on every job and rig
event): the drive as the generator reads it back (the Drive panel's ``read_back()``,
reused: read at 4 Hz while the Drive tab is on show, and by the bar while it is hidden
at most every ``DRIVE_STALE_S`` and only while nothing holds the digitizer, so the GUI
thread never waits behind a record; an older reading says its age), the Z loop (running
/ held / off, from every loop on the rig), the tip (engaged / withdrawn / unknown, from
what the rig knows: the last approach's outcome, the last withdraw, whatever moved Z
since; "withdrawing" while a withdraw runs), the Z-loop overruns since the window opened (summed over every loop, never
reset), the "held by" line and the rig's safe state. The bar's ``conflicts``
(``widgets.ConflictGuard``) disables, on the same refresh, the buttons whose job needs
an instrument another job holds.
"""

from __future__ import annotations

import logging
import time
import weakref

from PySide6.QtCore import QTimer, Signal, Slot
from PySide6.QtWidgets import QFrame, QHBoxLayout, QLabel, QProgressBar, QPushButton, QVBoxLayout, QWidget

from afm_lab.errors import InputError, InstrumentError, ReadbackUnavailable
from afm_lab.config.limits import SAFETY
from afm_lab.experiments.safety import hold_now, make_safe, stop_all, withdraw
from afm_lab.ui.widgets import ConflictGuard

log = logging.getLogger("afm_lab.ui.safety")

#: How long the safety lane waits for cancelled jobs to unwind before it goes on (s).
UNWIND_WAIT_S = 10.0

#: Refresh of the "held by" line, the indicators and the buttons' state (Hz).
REFRESH_HZ = 4.0
#: A drive read-back older than this (s) is read again by the bar while the Drive tab is
#: hidden (when nothing holds the digitizer), and shown with its age.
DRIVE_STALE_S = 1.0
#: The drive indicator after STOP / WITHDRAW switched the drive off, until the
#: generator has been read back since.
DRIVE_OFF_PENDING = "drive off (commanded), read-back pending"
#: The tip indicator while a withdraw runs (or is about to, once the jobs have unwound).
TIP_WITHDRAWING = "withdrawing"
#: How ownership names a Z loop of its own (``ZLoop``'s default holder) and the withdraw
#: (``experiments.safety.withdraw``).
ZLOOP_HOLDER, WITHDRAW_HOLDER = "the Z loop", "the withdraw"
#: Holders whose hold on Z does not move the tip: the Z loop (it holds the amplitude)
#: and the withdraw (it says where it left Z).
Z_KEEPERS = (ZLOOP_HOLDER, WITHDRAW_HOLDER)

#: Colours of the indicators: normal, attention, fault.
TEXT_COLOR, ATTENTION_COLOR, FAULT_COLOR = "#202020", "#b36b00", "#b00020"
#: Colour of a last-action line the state has moved on from.
OLD_COLOR = "#808080"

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
    asked = list(dict.fromkeys(done.get("cancelled") or []))  # a job and its borrowed lease: one name
    if asked:
        text += "; asked to stop: " + ", ".join(asked)
    return text


def describe_drive(pb, age_s: float | None = None, off_commanded: bool = False) -> str:
    """The bar's drive indicator from a generator ``Playback`` (None: not known):
    ``"drive on: 294.9000 kHz, 25.0 mV, B = 0.00"``, ``"drive off"``; ``age_s`` (s) of an
    older reading is added (``"(read 12 s ago)"``). ``off_commanded``: the reading is
    from before a STOP / WITHDRAW switched the drive off (``DRIVE_OFF_PENDING``, never a
    stale "on")."""
    if off_commanded and (pb is None or pb.running):
        return DRIVE_OFF_PENDING
    if pb is None:
        text = "drive: unknown"
    elif not pb.running:
        text = "drive off"
    else:
        info = pb.playing_info or {}
        if "freq_hz" in info:
            text = f"drive on: {float(info['freq_hz']) / 1e3:.4f} kHz"
            if "drive_v" in info:
                text += f", {float(info['drive_v']) * 1e3:.1f} mV"
            if "B" in info:
                text += f", B = {float(info['B']):.2f}"
        else:
            text = f"drive on: record {pb.playing or '?'}"
    if age_s is not None and age_s >= DRIVE_STALE_S:
        text += f" (read {age_s:.0f} s ago)"
    return text


def loop_state(loop) -> str:
    """``"running"`` (closed loop), ``"held"`` (ticking, controller held) or ``"off"``."""
    if loop is None or not getattr(loop, "running", False):
        return "off"
    controller = getattr(loop, "controller", None)
    return "running" if controller is None or controller.enabled else "held"


class SafetyBar(QFrame):
    """STOP, WITHDRAW, the "held by" line and the last safety action's outcome."""

    status_message = Signal(str)

    def __init__(self, session, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.setObjectName("safety_bar")
        self.setStyleSheet("#safety_bar { background: #fafafa; border-bottom: 1px solid #c0c0c0; }")
        self.withdraw_job = None
        self._safety_jobs: list = []  # every safety-lane job not yet done
        self.last_stop: dict | None = None
        self.last_withdraw = None  # the last WithdrawResult
        self._closed = False

        self.stop_button = QPushButton("&STOP", self)
        self.stop_button.setObjectName("safety_stop")
        self.stop_button.setStyleSheet(STOP_STYLE)
        self.stop_button.setToolTip("Esc, Ctrl+. or Alt+S: stop every job at once (drive off, Z loop held, "
                                    "digitizer aborted), then the rig's safe state")
        self.stop_button.clicked.connect(lambda: self.stop())
        self.withdraw_button = QPushButton("&WITHDRAW", self)
        self.withdraw_button.setObjectName("safety_withdraw")
        self.withdraw_button.setStyleSheet(WITHDRAW_STYLE)
        self.withdraw_button.setToolTip("F12 or Alt+W: stop every job, then retract Z fully and back the coarse "
                                        "positioner off")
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
        # The indicators: one row of short labels (readable at 1024 px), the details on hover.
        self.drive_label = QLabel("drive: unknown", self)
        self.drive_label.setObjectName("safety_drive")
        self.zloop_label = QLabel("Z loop: off", self)
        self.zloop_label.setObjectName("safety_zloop")
        self.tip_label = QLabel("tip: unknown", self)
        self.tip_label.setObjectName("safety_tip")
        self.overruns_label = QLabel("overruns: 0", self)
        self.overruns_label.setObjectName("safety_overruns")
        self.overruns_label.setToolTip("Z-loop overruns since the window opened, summed over every loop")

        #: Buttons disabled while another job holds what they need (registered by the window).
        self.conflicts = ConflictGuard(session, self)
        #: The Drive panel (its ``readback`` / ``read_back()``); set by the window.
        self.drive_panel = None
        self._drive_seen: tuple[object, float] = (None, -1.0)  # (Playback, monotonic s when first seen)
        self._drive_dirty = True  # the drive may have changed since the last reading
        #: Z-loop overruns since the window opened, over every loop (never reset).
        self.overruns_total = 0
        self._overruns_by_loop: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        #: What the rig knows of the tip: "engaged", "withdrawn" or "unknown", and why.
        self.tip = "unknown"
        self.tip_why = "no approach or withdraw since the window opened"
        self._withdrawn_seen = None  # the rig's ``ownership.withdrawn_at`` when last looked at
        #: The drive reading that was current when STOP / WITHDRAW switched the drive
        #: off (the indicator says "read-back pending" until a newer one).
        self._drive_before_off: object = None
        self._drive_off_pending = False
        self._drive_on: bool | None = None  # what the drive indicator says now
        #: ``ownership.withdrawn_at`` when the running withdraw job started.
        self._withdraw_from: object = None
        #: The last safety action's line: (text, wall-clock time, the state it described
        #: or None until the safety lane is idle); marked as earlier once the state moves on.
        self._said: tuple[str, str, tuple | None] | None = None
        #: Set by STOP / WITHDRAW, cleared when the operator starts a job: the window
        #: then lets no message invite switching the drive back on.
        self.after_safety_action = False

        row = QHBoxLayout(self)
        row.setContentsMargins(6, 4, 6, 4)
        row.addWidget(self.stop_button)
        row.addWidget(self.withdraw_button)
        row.addWidget(self.progress)
        col = QFrame(self)
        cl = QVBoxLayout(col)
        cl.setContentsMargins(8, 0, 0, 0)
        cl.setSpacing(0)
        ind = QHBoxLayout()
        ind.setSpacing(14)
        for lab in (self.drive_label, self.zloop_label, self.tip_label, self.overruns_label):
            ind.addWidget(lab)
        ind.addStretch(1)
        ind.addWidget(self.safe_state_label)
        cl.addLayout(ind)
        cl.addWidget(self.holders_label)
        cl.addWidget(self.state_label)
        row.addWidget(col, 1)
        self.state_label.hide()  # no room taken before the first safety action

        self._timer = QTimer(self)
        self._timer.setInterval(int(1000 / REFRESH_HZ))
        self._timer.timeout.connect(self.refresh)
        self._timer.start()
        session.rig_changed.connect(self._on_rig_changed)
        session.zloop_changed.connect(self.refresh)
        session.runner.job_done.connect(self._on_job_done)
        session.runner.job_started.connect(self._on_job_started)
        self._on_rig_changed()

    # -- display --
    @Slot()
    def refresh(self) -> None:
        """Buttons enabled while a rig is connected; who holds what; the indicators; the
        conflicting buttons disabled."""
        connected = self.session.connected
        self.stop_button.setEnabled(connected)
        # Never disabled: a second press while withdrawing says so (``withdraw``).
        self.withdraw_button.setEnabled(connected)
        loops = self._loops()
        self._count_overruns(loops)
        self._show_zloop(loops)
        if not connected:
            self.holders_label.setText("no instruments connected")
            self.safe_state_label.setText("")
            self.drive_label.setText("drive: not connected")
            self._show_tip()
            self.conflicts.refresh()
            return
        rig = self.session.rig
        holders = rig.ownership.holders()
        self.holders_label.setText(describe_holders(holders))
        self.safe_state_label.setText(f"safe state: {rig.safe_state}")
        self._show_drive(holders)
        self._follow_tip(rig, holders, loops)
        self._show_tip()
        self._age_last_action(loops)
        self.conflicts.refresh()

    def safety_job_running(self) -> bool:
        """True while a STOP's or WITHDRAW's part on the safety lane runs (or waits)."""
        return any(job.is_running() for job in self._safety_jobs)

    def _state_key(self, loops) -> tuple:
        states = [loop_state(lp) for lp in loops]
        return (self.tip, "running" in states, "held" in states, bool(self._drive_on))

    def _age_last_action(self, loops) -> None:
        """Once the rig's state has moved on from what the last safety action's line
        describes (an approach engaged after a WITHDRAW, a drive loaded after a STOP),
        the line says it is earlier, with its time, in grey."""
        if self._said is None or self.safety_job_running():
            return
        text, at, key = self._said
        now = self._state_key(loops)
        if key is None:
            self._said = (text, at, now)
        elif key != now:
            old = f"earlier ({at}): {text}"
            self.state_label.setText(old)
            self.state_label.setToolTip(old)
            self._color(self.state_label, OLD_COLOR)
            self._said = None

    # -- indicators --
    def _loops(self) -> list:
        """The session's Z loop and every loop running on the rig (a procedure's own)."""
        out = [] if self.session.zloop is None else [self.session.zloop]
        if self.session.connected:
            try:
                running = list(self.session.rig.ownership.loops)
            except RuntimeError:  # the set changed under the copy (a loop starting): next time
                running = []
            out += [lp for lp in running if all(lp is not o for o in out)]
        return out

    def _count_overruns(self, loops) -> None:
        """Add what each loop overran since the last look (a loop seen for the first time
        counts from 0: its count is of its own run)."""
        for loop in loops:
            try:
                n = int(loop.health().get("overruns", 0))
            except Exception as exc:  # noqa: BLE001 - an indicator must never break the window
                log.debug("Z loop health unavailable: %s", exc)
                continue
            try:
                seen = self._overruns_by_loop.get(loop, 0)
                self._overruns_by_loop[loop] = max(n, seen)
            except TypeError:  # not weakly referenceable: counted from its own start each time
                seen = 0
            if n > seen:
                self.overruns_total += n - seen
        self.overruns_label.setText(f"overruns: {self.overruns_total}")
        self._color(self.overruns_label, ATTENTION_COLOR if self.overruns_total else TEXT_COLOR)

    def _show_zloop(self, loops) -> None:
        states = [loop_state(lp) for lp in loops]
        state = "running" if "running" in states else "held" if "held" in states else "off"
        fault = next((getattr(lp, "fault", None) for lp in loops if getattr(lp, "fault", None)), None)
        text = f"Z loop: {state}" + (", fault" if fault and state == "off" else "")
        self.zloop_label.setText(text)
        self.zloop_label.setToolTip(f"stopped by a fault: {fault}" if fault and state == "off" else
                                    {"running": "the loop holds the amplitude at the setpoint",
                                     "held": "the loop ticks with its controller held: Z does not follow",
                                     "off": "no Z loop running: Z stays where it was left"}[state])
        self._color(self.zloop_label, FAULT_COLOR if fault and state == "off" else
                    ATTENTION_COLOR if state == "held" else TEXT_COLOR)

    def _show_drive(self, holders: dict) -> None:
        panel = self.drive_panel
        if panel is None:
            self.drive_label.setText("drive: unknown")
            self.drive_label.setToolTip("no Drive panel: the generator is not read back")
            self._drive_on = None
            return
        now = time.monotonic()
        pb, first_s = self._drive_seen
        if panel.readback is not pb:
            pb, first_s = panel.readback, now
            self._drive_dirty = False
        elif (not panel.isVisible() and "digitizer" not in holders
              and (self._drive_dirty or now - first_s >= DRIVE_STALE_S
                   or (self._drive_off_pending and pb is self._drive_before_off))):
            # The Drive tab is hidden, so it does not read back; nothing holds the
            # digitizer, so no record is being made that the read-back would wait for.
            try:
                pb, first_s = panel.read_back(), now
            except Exception as exc:  # noqa: BLE001 - an indicator must never break the window
                log.debug("drive read-back unavailable: %s", exc)
                pb = None
            self._drive_dirty = False
        if self._drive_off_pending and pb is not self._drive_before_off and pb is not None:
            self._drive_off_pending = False  # read back since the drive was switched off
        pending = self._drive_off_pending
        self._drive_seen = (pb, first_s)
        self._drive_on = None if pending else (pb.running if pb is not None else None)
        self.drive_label.setText(describe_drive(pb, now - first_s, off_commanded=pending))
        if pending:
            tip = "STOP / WITHDRAW switched the drive off; the generator is read back once no record is being made"
        elif pb is not None and pb.running:
            from afm_lab.ui.drive_panel import describe_record

            tip = "generator reports: " + describe_record(pb.playing_info or {}, pb.playing)
            if pb.queued is not None:
                tip += "; queued: " + describe_record(pb.queued_info or {}, pb.queued)
        else:
            tip = "read back from the generator (playback), not what was last asked"
        holder = holders.get("generator")
        if holder:
            tip += f"; {holder} holds the generator"
        self.drive_label.setToolTip(tip)

    def _follow_tip(self, rig, holders: dict, loops) -> None:
        """Engaged / withdrawing / withdrawn / unknown from what the rig knows (no
        instrument traffic)."""
        withdrawn_at = rig.ownership.withdrawn_at
        ramping = WITHDRAW_HOLDER in (holders.get("z"), holders.get("positioner"))
        if ramping or (self._withdraw_from is not None and self.safety_job_running()
                       and withdrawn_at is self._withdraw_from[0]):
            # the withdraw ramps Z and backs the positioner off (or will, once the
            # cancelled jobs have unwound): the tip is on its way out
            self._set_tip(TIP_WITHDRAWING, "a withdraw moves the tip away from the surface")
            return
        if withdrawn_at is not None and withdrawn_at is not self._withdrawn_seen:
            self._withdrawn_seen = withdrawn_at
            self._set_tip("withdrawn", "Z retracted and the positioner backed off by the last withdraw")
            return
        mover = holders.get("positioner")
        z_holder = holders.get("z")
        zloop = self.session.zloop
        lease = getattr(zloop, "lease", None)
        borrowed = lease is not None and getattr(lease, "borrower", None) is not None
        if mover is None and z_holder is not None and z_holder not in Z_KEEPERS and not borrowed:
            mover = z_holder  # a procedure driving Z itself
        if mover is not None and mover != WITHDRAW_HOLDER:
            self._set_tip("unknown", f"{mover} moves the tip")
        elif self.tip == TIP_WITHDRAWING:  # the withdraw ended without a result (failed)
            self._set_tip("unknown", "the withdraw did not report where it left the tip")
        elif self.tip == "withdrawn" and any(loop_state(lp) == "running" for lp in loops):
            self._set_tip("unknown", "a Z loop is closed after the withdraw: it moves Z")

    def _set_tip(self, state: str, why: str) -> None:
        self.tip, self.tip_why = state, why

    def _show_tip(self) -> None:
        self.tip_label.setText(f"tip: {self.tip}")
        self.tip_label.setToolTip(self.tip_why)
        self._color(self.tip_label, ATTENTION_COLOR if self.tip in ("engaged", TIP_WITHDRAWING) else TEXT_COLOR)

    @staticmethod
    def _color(label: QLabel, color: str) -> None:
        if label.property("color") != color:  # a style sheet change restyles: only on change
            label.setProperty("color", color)
            label.setStyleSheet(f"QLabel {{ color: {color}; }}")

    def _drive_switched_off(self) -> None:
        """STOP / WITHDRAW switched the drive off: the reading on show is from before,
        so the indicator says "off (commanded), read-back pending" until a newer one
        (read at once when nothing holds the digitizer)."""
        self._drive_before_off = self._drive_seen[0]
        self._drive_off_pending = True
        self._drive_dirty = True

    def _on_rig_changed(self) -> None:
        self._drive_seen = (None, time.monotonic())
        self._drive_dirty = True
        self._withdrawn_seen = self.session.rig.ownership.withdrawn_at if self.session.connected else None
        self._set_tip("unknown", "no approach or withdraw since the instruments were opened")
        self.refresh()

    def _say(self, text: str) -> None:
        self.state_label.setText(text)
        self.state_label.setToolTip(text)  # in full, when the bar is too narrow
        self._color(self.state_label, TEXT_COLOR)
        self.state_label.show()
        # its state is taken once the safety lane is idle (``_age_last_action``)
        self._said = (text, time.strftime("%H:%M:%S"), None)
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
        # Who holds what, before the runner's jobs are asked (a job asked first may give
        # its lease back before stop_all looks: the line still names it).
        holding = list(dict.fromkeys(rig.ownership.holders().values()))
        asked_jobs = self.session.runner.cancel_all()
        state = rig.safe_state
        lock = rig.ownership.safety
        if not lock.acquire(blocking=False):
            # A withdraw holds the rig's safety lock: the drive goes off now (hold_now does
            # not wait for it); waiting for the rest here would freeze the window, so the
            # rest of the STOP queues behind the withdraw (it then finds Z retracted).
            zloop = self.session.zloop
            held = hold_now(rig, zloop=zloop)
            self.after_safety_action = True
            self._drive_switched_off()
            self._say(f"{reason}: {describe_hold(held)}; a withdraw is running, the rest of the stop follows it")
            self._start_safety_job(lambda ctx: stop_all(rig, zloop=zloop, safe_state=state), "stop")
            return None
        try:
            done = stop_all(rig, zloop=self.session.zloop, safe_state="hold")
        finally:
            lock.release()
        done["cancelled"] = list(dict.fromkeys(holding + list(done.get("cancelled") or [])))
        done["jobs_cancelled"] = asked_jobs
        self.last_stop = done
        self.after_safety_action = True
        self._drive_switched_off()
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
        if self.safety_job_running():
            # Harmless: the withdraw (or a STOP's) already runs; a second one is not queued.
            doing = "withdrawing" if self.tip == TIP_WITHDRAWING else "a STOP is making the rig safe"
            self._say(f"WITHDRAW: already {doing}; it goes on")
            return self.withdraw_job
        self.session.runner.cancel_all()
        self.after_safety_action = True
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
        self._withdraw_from = (rig.ownership.withdrawn_at,) if withdraw_too else None
        job.succeeded.connect(lambda res: self._withdrawn(reason, res))
        self.refresh()
        return job

    def _start_safety_job(self, fn, name: str):
        job = self.session.runner.submit(fn, name, lane="safety")
        self._safety_jobs = [j for j in self._safety_jobs if j.is_running()] + [job]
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
        if self.session.connected:  # the tip's state before the line's (so it is not "earlier")
            self._withdrawn_seen = self.session.rig.ownership.withdrawn_at
        self._set_tip("withdrawn", "Z retracted and the positioner backed off by the last withdraw")
        self._show_tip()
        self._say(f"{reason}: {describe_withdraw(result)}")

    def _safety_job_done(self) -> None:
        self.progress.hide()
        self._withdraw_from = None
        self._drive_switched_off()  # every safety job switches the drive off (the hold again)
        self.refresh()

    @Slot(object)
    def _on_job_started(self, job) -> None:
        """The new job's lease at once; an operator's new job ends the "after a safety
        action" time."""
        if job.lane != "safety":
            self.after_safety_action = False
        self.refresh()

    @Slot(object)
    def _on_job_done(self, job) -> None:
        """A job ended: what it tells about the tip (an approach's outcome); the
        indicators and buttons at once. A panel's job that lost its instrument: put the
        rig in its safe state and say so."""
        if self._closed:
            return  # the window is closing: Session.shutdown makes the rig safe
        self._drive_dirty = True  # a job may have changed the drive
        engaged = getattr(job.result, "engaged", None) if job.state == "succeeded" else None
        if engaged is not None and self.session.connected:
            withdrawn_at = self.session.rig.ownership.withdrawn_at
            if engaged:
                self._withdrawn_seen = withdrawn_at  # an earlier withdraw is history now
                self._set_tip("engaged", f"{job.name}: engaged, handed over to the Z loop")
            elif withdrawn_at is self._withdrawn_seen:  # (a withdraw of its own says "withdrawn")
                self._set_tip("unknown", f"{job.name} ended without engaging: "
                              f"{getattr(job.result, 'status', '?')}")
        self.refresh()
        if job.lane != "work" or job.state != "failed" or not lost_instrument(job.error):
            return
        if job.makes_safe_itself:
            self._say(f"{job.name} failed ({job.error}); it put the rig in its safe state")
            return
        self.stop(reason=f"{job.name} failed ({job.error}); safe state")

    def shutdown(self) -> None:
        self._closed = True
        self._timer.stop()


__all__ = ["SafetyBar", "describe_drive", "describe_holders", "describe_withdraw", "loop_state", "lost_instrument"]
