"""Which waveform an NI-FGEN script is playing, worked out on the host.

The PXI-5421 cannot report which waveform it is outputting. The NI backend knows the
script tree (``afm_lab.fgen_script``), every waveform's length, the sample rate, when it
called ``initiate`` and when it sent each software script trigger, so it can replay the
script's timeline exactly as the card runs it: ``generate`` takes len/fs, ``wait N``
takes N/fs, ``repeat until scriptTriggerN`` checks its (latched) trigger at the END of
each full pass (burst switching), ``wait until`` blocks until the trigger, ``clear``
forgets a latched trigger.

Approximation (documented for the operator): the host's timestamps of ``initiate`` and
of each trigger stand for the card's; the real card starts and sees the trigger a
driver/bus latency later (microseconds to a millisecond), so near a record boundary the
reported name can be off by one record for that long. Switching itself is still exact
on the card (it always finishes the current record).

Time is counted in sample clocks from the start of generation, so hours of output at
100 MS/s stay exact. Loops whose body does not depend on triggers are skipped in O(1),
so a query costs O(number of triggers), not O(records played).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from afm_lab.fgen_script import ClearTrigger, Generate, Repeat, Script, Wait, WaitUntil

#: What ``playing_at`` returns while the script waits (``wait N`` / ``wait until``):
#: no waveform is being played, the output holds.
WAITING = None


class _Found(Exception):
    def __init__(self, name: str | None, end: float | None = None) -> None:
        self.name = name
        self.end = end  # sample clock at which the found record (or wait) ends, if known


class _Finished(Exception):
    pass


@dataclass
class PlaybackLog:
    """What the host knows about one generation: start time, trigger times (seconds)."""

    start_s: float
    sample_rate_hz: float
    #: trigger index -> times (s) the software trigger was sent, in order.
    triggers_s: dict[int, list[float]] = field(default_factory=dict)

    def add_trigger(self, index: int, t_s: float) -> None:
        self.triggers_s.setdefault(index, []).append(float(t_s))


def _fixed_samples(body, lengths: dict[str, int]) -> int | None:
    """Duration of ``body`` in samples if it never depends on a trigger, else None."""
    total = 0
    for stmt in body:
        if isinstance(stmt, Generate):
            total += lengths[stmt.waveform]
        elif isinstance(stmt, Wait):
            total += stmt.samples
        elif isinstance(stmt, ClearTrigger):
            continue  # takes no time; clearing inside a trigger-free body changes nothing
        elif isinstance(stmt, Repeat) and stmt.count is not None:
            inner = _fixed_samples(stmt.body, lengths)
            if inner is None:
                return None
            total += stmt.count * inner
        else:  # wait until, repeat until, repeat forever
            return None
    return total


class _Run:
    def __init__(self, lengths: dict[str, int], triggers: dict[int, list[float]], now: float):
        self.lengths = lengths
        self.now = now  # sample clocks since start
        # pending (sent, not yet consumed) trigger positions, ascending
        self.pending = {k: sorted(v) for k, v in triggers.items()}

    # -- triggers: a latch; all sends before the consuming instant collapse into one --
    def latched_before(self, n: int, t: float) -> float | None:
        times = self.pending.get(n, [])
        return times[0] if times and times[0] < t else None

    def first_pending(self, n: int) -> float | None:
        times = self.pending.get(n, [])
        return times[0] if times else None

    def consume(self, n: int, t: float) -> None:
        self.pending[n] = [x for x in self.pending.get(n, []) if x >= t]

    # -- statements --
    def block(self, body, t: float) -> float:
        for stmt in body:
            t = self.stmt(stmt, t)
        return t

    def stmt(self, stmt, t: float) -> float:
        if isinstance(stmt, Generate):
            end = t + self.lengths[stmt.waveform]
            if t <= self.now < end:
                raise _Found(stmt.waveform, end)
            return end
        if isinstance(stmt, Wait):
            end = t + stmt.samples
            if t <= self.now < end:
                raise _Found(WAITING, end)
            return end
        if isinstance(stmt, ClearTrigger):
            self.consume(stmt.trigger, t)
            return t
        if isinstance(stmt, WaitUntil):
            sent = self.first_pending(stmt.trigger)
            if sent is None or sent > self.now:
                raise _Found(WAITING)  # still waiting now
            t = max(t, sent)
            self.consume(stmt.trigger, t + 1e-9)
            return t
        return self.repeat(stmt, t)

    def repeat(self, rep: Repeat, t: float) -> float:
        fixed = _fixed_samples(rep.body, self.lengths)
        if fixed is not None and fixed > 0:
            return self._repeat_fixed(rep, t, fixed)
        passes = 0
        while rep.forever or rep.until_trigger is not None or passes < rep.count:
            t = self.block(rep.body, t)
            passes += 1
            if rep.until_trigger is not None and self.latched_before(rep.until_trigger, t) is not None:
                self.consume(rep.until_trigger, t)
                return t
        return t

    def _repeat_fixed(self, rep: Repeat, t: float, pass_len: int) -> float:
        def play_pass_at_now() -> float:
            k = math.floor((self.now - t) / pass_len)
            return self.block(rep.body, t + k * pass_len)  # raises _Found

        if rep.count is not None:
            end = t + rep.count * pass_len
            if self.now < end and self.now >= t:
                play_pass_at_now()
            return end
        if rep.forever:
            play_pass_at_now()
        n = rep.until_trigger
        sent = self.first_pending(n)
        if sent is None:
            play_pass_at_now()
        # the pass during which the trigger arrived ends the loop (burst switching)
        k_exit = 0 if sent < t + pass_len else math.floor((sent - t) / pass_len)
        if sent >= t + (k_exit + 1) * pass_len:  # float edge: trigger exactly on a boundary
            k_exit += 1
        end = t + (k_exit + 1) * pass_len
        if self.now < end:
            play_pass_at_now()
        self.consume(n, end)
        return end


def _evaluate(script: Script, lengths: dict[str, int], log: PlaybackLog, now_s: float):
    """(finished, name at now_s, end of that record in sample clocks or None)."""
    fs = log.sample_rate_hz
    now = (now_s - log.start_s) * fs
    if now < 0:
        return False, None, None
    triggers = {k: [(x - log.start_s) * fs for x in v] for k, v in log.triggers_s.items()}
    try:
        _Run(lengths, triggers, now).block(script.body, 0.0)
    except _Found as found:
        return False, found.name, found.end
    return True, None, None  # the script ran to its end before now


def queued_at(script: Script, lengths: dict[str, int], log: PlaybackLog, now_s: float,
              triggers: int = 4) -> str | None:
    """Name of the waveform that follows the record playing at ``now_s`` if a script
    trigger (any of ``triggers``) were sent now: the next record of a ``repeat until``
    block, or the script's next step. None while waiting, stopped or at the script's
    end. The same replay as ``playing_at``, with the hypothetical triggers added."""
    _, name, end = _evaluate(script, lengths, log, now_s)
    if name is None or end is None:
        return None
    what_if = PlaybackLog(log.start_s, log.sample_rate_hz, {k: list(v) for k, v in log.triggers_s.items()})
    for index in range(triggers):
        what_if.add_trigger(index, now_s)
    # half a sample into the next record: clear of the float edge at the boundary
    return _evaluate(script, lengths, what_if, log.start_s + (end + 0.5) / log.sample_rate_hz)[1]


def playing_at(script: Script, lengths: dict[str, int], log: PlaybackLog, now_s: float) -> str | None:
    """Name of the waveform ``script`` outputs at ``now_s`` (None while waiting, before
    the start, or after the script ended). ``lengths``: samples of every waveform."""
    return _evaluate(script, lengths, log, now_s)[1]


def finished_at(script: Script, lengths: dict[str, int], log: PlaybackLog, now_s: float) -> bool:
    """True when the script has run to its end by ``now_s`` (finite scripts only)."""
    return _evaluate(script, lengths, log, now_s)[0]
