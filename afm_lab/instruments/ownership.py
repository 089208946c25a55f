"""Who holds which instrument: one owner per resource of a rig, for as long as it is used.

Every user of instruments (a procedure, a drive sweep, an acquisition, the Z loop, a GUI
action, the withdraw) acquires the resources it uses from ``rig.ownership`` before it
sends anything, and releases them when it is done. A conflicting request raises
``InstrumentBusy`` at once, naming the holder ("the approach holds the digitizer"); the
running job is not touched. Different resources are independent: the Z loop holding the
DAQ's Z channels and an acquisition holding the digitizer run together.

Resources (``RESOURCES``): ``generator``, ``digitizer``, ``z`` (the DAQ's error input and
Z output, i.e. what the Z loop uses) and ``positioner``.

Borrowing. A procedure that works through a running Z loop takes the loop's lease over
explicitly (``borrow``): while borrowed, the resource's holder is the borrower, the
lender's lease is ``lent`` and its own requests (``Lease.require``) are refused; the
lender gets it back when the borrower releases.

STOP. ``cancel_all`` calls every active lease's ``cancel`` callback (borrowers first) so
the jobs unwind; ``experiments.safety`` then puts the rig in its safe state.

The start gate. A job's thread may be about to start something (the drive, a coarse
step, its own Z loop) at the moment STOP switches the drive off; started after, it would
undo the STOP until the safe state's second pass. So a job starts such things inside
``Lease.starting``: it holds the rig's start gate and refuses (``Cancelled``) once STOP
has cancelled the lease, and ``cancel_all`` marks the leases cancelled holding the same
gate. A start either went out before STOP marked the lease, and STOP's abort (or hold)
that follows stops it, or it is refused. ``cancel_all`` waits at most
``SAFETY.start_gate_wait_s`` for the gate (an instrument that stops answering inside it
must not hold up STOP); a start still running then finds its lease cancelled when it
returns and undoes itself (``starting``'s ``undo``). A coarse step in progress cannot be
undone: it completes, and the procedure stops after it.

The same object serves every backend: ownership is a property of the rig, not of a
driver.
"""

from __future__ import annotations

import threading
import weakref
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator

from afm_lab.config.limits import SAFETY
from afm_lab.errors import Cancelled, InputError, InstrumentBusy

#: Resource name -> how a message names it.
RESOURCES: dict[str, str] = {
    "generator": "the generator",
    "digitizer": "the digitizer",
    "z": "the DAQ's Z channels",
    "positioner": "the coarse positioner",
}
ALL_RESOURCES: tuple[str, ...] = tuple(RESOURCES)


class Lease:
    """What one holder holds. Release it (or leave its ``with`` block) when done;
    releasing twice is harmless.

    ``holder`` names the job in messages (``"the approach"``); ``cancel`` (optional) is
    called by STOP from another thread and must only ask the job to stop.
    """

    def __init__(self, ownership: "Ownership", holder: str, resources: frozenset[str],
                 cancel: Callable[[], None] | None, lender: "Lease | None" = None) -> None:
        self._ownership = ownership
        self.holder = holder
        self.resources = resources
        self.cancel = cancel
        self.lender = lender
        self.borrower: Lease | None = None
        self.released = False
        self.revoked_by: str | None = None  # who seized its resources (``Ownership.seize``)
        self.cancelled = False  # STOP asked its holder to stop (``Ownership.cancel_all``)

    @property
    def active(self) -> bool:
        """Held, not lent to a borrower and not seized by the safe state."""
        return not self.released and self.borrower is None and self.revoked_by is None

    def require(self, action: str = "") -> None:
        """Raise ``InstrumentBusy`` unless this lease may act now (held, not lent, not
        seized)."""
        if self.revoked_by is not None and not self.released:
            raise InstrumentBusy(sorted(self.resources)[0], self.revoked_by, action,
                                 what=f"{_names(self.resources)} (taken from {self.holder} by the safe state)")
        if self.released:
            raise InstrumentBusy(sorted(self.resources)[0], "nobody", action or self.holder,
                                 what=f"{_names(self.resources)} any more (the lease was released)")
        if self.borrower is not None:
            b = self.borrower
            while b.borrower is not None:
                b = b.borrower
            raise InstrumentBusy(sorted(self.resources)[0], b.holder, action,
                                 what=f"{_names(self.resources)} (borrowed from {self.holder})")

    @contextmanager
    def starting(self, action: str, undo: Callable[[], None] | None = None) -> Iterator[None]:
        """Hold the rig's start gate while the caller starts ``action`` (``"the drive"``)
        in its ``with`` block, so a STOP cannot slip in between. Raises ``Cancelled``
        when STOP has cancelled this lease (or the lease it borrows from), and
        ``InstrumentBusy`` when it was released or seized by the safe state (a lent lease
        may start: its borrower restarts the loop it borrowed).

        A start that took longer than STOP waits for the gate (``cancel_all``) may find
        the lease cancelled when it returns: then ``undo`` (switch the drive off again,
        freeze the loop) is called and ``Cancelled`` raised. The gate itself is waited
        for at most ``SAFETY.start_gate_wait_s`` too (another job's start that hangs must
        not freeze, say, the GUI thread's Enable): without it, the check after the block
        and ``undo`` still keep a STOP meanwhile. Keep the block to the one instrument
        call that starts something: STOP waits for it."""
        gate = self._ownership._start_gate
        gated = gate.acquire(timeout=SAFETY.start_gate_wait_s)
        try:
            self._refuse_if_stopped(action, "not started")
            if self.released or self.revoked_by is not None:
                self.require(action)
            yield
            if self._stopped():
                if undo is not None:
                    undo()
                self._refuse_if_stopped(action, "undone" if undo is not None else "done; nothing more starts")
        finally:
            if gated:
                gate.release()

    def _stopped(self) -> bool:
        lease: Lease | None = self
        while lease is not None:
            if lease.cancelled:
                return True
            lease = lease.lender
        return False

    def _refuse_if_stopped(self, action: str, what: str) -> None:
        if self._stopped():
            raise Cancelled(f"{self.holder} was stopped (STOP): {action} {what}")

    def release(self) -> None:
        """Give the resources back (to the lender when borrowed)."""
        self._ownership._release(self)

    def __enter__(self) -> "Lease":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __repr__(self) -> str:
        state = "released" if self.released else ("lent" if self.borrower else "active")
        return f"Lease({self.holder!r}, {sorted(self.resources)}, {state})"


def _names(resources: Iterable[str]) -> str:
    return " and ".join(RESOURCES[r] for r in sorted(resources))


class Ownership:
    """The leases of one rig (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._held: dict[str, Lease] = {}  # resource -> the lease that owns it (the lender when lent)
        # Held by ``Lease.starting`` around one start, and by ``cancel_all`` (see the
        # module docstring); reentrant so a start inside a start cannot deadlock.
        self._start_gate = threading.RLock()
        #: Held while a safe state (STOP, withdraw) is applied: one at a time per rig.
        self.safety = threading.RLock()
        #: Every Z loop running on the rig, whoever holds ``z`` (a procedure's own loop
        #: too): the safe state freezes them all before the drive goes off.
        self.loops: weakref.WeakSet = weakref.WeakSet()
        #: Where the last withdraw left Z and the positioner ((z_v, position_nm)): a
        #: second withdraw finding the rig unchanged (STOP after a cancelled procedure's
        #: own withdraw) takes no further coarse steps.
        self.withdrawn_at: tuple[float, float] | None = None

    @staticmethod
    def _check_names(resources: Iterable[str]) -> frozenset[str]:
        wanted = frozenset(resources)
        unknown = sorted(wanted - set(RESOURCES))
        if unknown:
            raise InputError("resource", unknown[0], f"one of {list(RESOURCES)}")
        if not wanted:
            raise InputError("resources", (), "at least one resource")
        return wanted

    def acquire(self, holder: str, resources: Iterable[str], *,
                cancel: Callable[[], None] | None = None) -> Lease:
        """Hold ``resources`` for ``holder``: all of them or none. Raises
        ``InstrumentBusy`` naming the present holder of the first one taken, and
        ``InputError`` for an unknown resource name."""
        wanted = self._check_names(resources)
        with self._lock:
            for r in sorted(wanted):
                if r in self._held:
                    raise InstrumentBusy(r, self.holder_of(r) or "?", holder, what=RESOURCES[r])
            lease = Lease(self, holder, wanted, cancel)
            for r in wanted:
                self._held[r] = lease
            return lease

    def borrow(self, lease: Lease, holder: str, *, cancel: Callable[[], None] | None = None) -> Lease:
        """Take over ``lease``'s resources for ``holder`` until the returned lease is
        released. Raises ``InstrumentBusy`` when ``lease`` is released or already lent."""
        if lease._ownership is not self:
            raise InputError("lease", lease, "a lease of this rig (it belongs to another rig's instruments)")
        with self._lock:
            lease.require(holder)
            child = Lease(self, holder, lease.resources, cancel, lender=lease)
            lease.borrower = child
            return child

    def seize(self, holder: str, resources: Iterable[str]) -> Lease:
        """Take ``resources`` for ``holder`` whoever holds them (the safe state: a
        withdraw must not wait for a job that has not unwound yet). Displaced leases are
        revoked (``require`` refuses them, releasing them later is harmless); requests
        of others are refused while the returned lease is held."""
        wanted = self._check_names(resources)
        with self._lock:
            lease = Lease(self, holder, wanted, None)
            for r in wanted:
                old = self._held.get(r)
                if old is not None and old is not lease:
                    chain: Lease | None = old
                    while chain is not None:
                        chain.revoked_by = holder
                        chain = chain.borrower
                self._held[r] = lease
            return lease

    def hand_over(self, lease: Lease) -> None:
        """Release ``lease`` for good, leaving its resources with its borrower when it is
        lent (a Z loop stopped by the procedure that borrowed it: the procedure goes on
        holding Z); a plain release otherwise."""
        with self._lock:
            child = lease.borrower
            if lease.released or child is None:
                self._release(lease)
                return
            lease.borrower = None
            lease.released = True
            child.lender = None
            for r in lease.resources:
                if self._held.get(r) is lease:
                    self._held[r] = child

    def _release(self, lease: Lease) -> None:
        with self._lock:
            if lease.released:
                return
            if lease.borrower is not None:  # a lender going away takes its borrower with it
                self._release(lease.borrower)
            lease.released = True
            if lease.lender is not None:
                lease.lender.borrower = None
                return
            for r in lease.resources:
                if self._held.get(r) is lease:
                    del self._held[r]

    def holder_of(self, resource: str) -> str | None:
        """Who acts on ``resource`` now (the borrower when lent), None when free."""
        with self._lock:
            lease = self._held.get(resource)
            if lease is None:
                return None
            while lease.borrower is not None:
                lease = lease.borrower
            return lease.holder

    def holders(self) -> dict[str, str]:
        """Resource -> holder for every held resource (for status displays)."""
        with self._lock:
            return {r: h for r in RESOURCES if (h := self.holder_of(r)) is not None}

    def leases(self) -> list[Lease]:
        """Every unreleased lease, borrowers before their lenders."""
        with self._lock:
            out: list[Lease] = []
            for top in dict.fromkeys(self._held.values()):
                chain = [top]
                while chain[-1].borrower is not None:
                    chain.append(chain[-1].borrower)
                out.extend(reversed(chain))
            return out

    def _hold_loops(self) -> None:
        for loop in list(self.loops):
            try:
                loop.hold()
            except Exception:  # noqa: BLE001 - keep stopping the rest
                pass

    def cancel_all(self) -> list[str]:
        """Ask every job holding something to stop (its ``cancel`` callback), after
        freezing every running Z loop (``ZLoop.hold``: Z stops moving at once); returns
        the holders asked. Each lease asked is marked ``cancelled`` so its
        ``Lease.starting`` refuses from now on; this holds the start gate (waiting at
        most ``SAFETY.start_gate_wait_s`` for a start in progress). Does not wait for
        the jobs and does not release: each job releases as it unwinds."""
        self._hold_loops()  # first, without waiting for anything
        gated = self._start_gate.acquire(timeout=SAFETY.start_gate_wait_s)
        try:
            self._hold_loops()  # and any loop started while STOP waited for the gate
            asked = []
            for lease in self.leases():
                if lease.cancel is not None:
                    lease.cancelled = True
                    try:
                        lease.cancel()
                    except Exception:  # noqa: BLE001 - keep asking the others
                        pass
                    asked.append(lease.holder)
            return asked
        finally:
            if gated:
                self._start_gate.release()
