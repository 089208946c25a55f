"""The virtual AFM's DAQ side across a process boundary: shared memory between the plant
(in the GUI's or the CLI's process) and a Z loop running in a process of its own
(``afm_lab.zcontrol.loop_process``).

The plant publishes, at every integration end and digitizer chunk end, what a DAQ read
needs (plant time, the RMS converter's mean square, its scale, the error setpoint and
noise, whether to quantize); the loop's process reads it without any lock of the
plant's process (a sequence counter guards against a torn read). Z commands go the other
way through a ring of (clock time s, volts) entries; the plant's pacer drains the ring
into its Z queue and applies each command exactly at its clock time, as it does for a
DAQ write made in its own process. Both processes read the same clock
(``clock.WallClock(origin_perf_s=...)``).

Layout (float64 slots): ``HEADER`` slots (below), then ``RING_ENTRIES`` x (t_s, volts).
Single writer per slot: the plant writes the published state, the loop's process the
ring and its count. x86-64 orders plain stores, and each slot is one aligned 8-byte
store, so an entry written before its count is seen complete.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from multiprocessing import shared_memory

import numpy as np

log = logging.getLogger("afm_lab.sim")

# Header slots.
_SEQ = 0  # published-state sequence: odd while the plant writes it
_PLANT_T = 1  # plant time of the published state, s
_MEAN_SQUARE = 2  # RMS converter mean square (normalized)
_RMS_PER_ROOT_MS = 3  # volts of RMS per sqrt(mean square): A0 / photodiode nm per V
_SETPOINT = 4  # error setpoint, V
_NOISE = 5  # error noise (1 sigma), V
_QUANTIZE = 6  # 1.0 when the DAQ rounds to its codes
_Z_COUNT = 7  # Z commands written into the ring so far (the loop's process)
_Z_LATEST = 8  # the plant's Z command as of its latest publish, V
_CLOSED = 9  # 1.0 once the plant closed the bridge
HEADER = 16
#: Ring length: at 30 ms per command the plant may stop draining for 2 min before one is lost.
RING_ENTRIES = 4096
_SIZE_BYTES = (HEADER + 2 * RING_ENTRIES) * 8


def error_from_mean_square(mean_square: float, rms_per_root_ms_v: float, setpoint_v: float, noise_v: float,
                           rng: np.random.Generator | None) -> float:
    """The Nanoscope error signal (V): RMS volts of the photodiode, sqrt(mean square) x
    ``rms_per_root_ms_v``, minus ``setpoint_v``, plus ``noise_v`` x N(0, 1) from ``rng``
    when both are given. One formula for the plant's DAQ side in either process."""
    err = math.sqrt(max(mean_square, 0.0)) * rms_per_root_ms_v - setpoint_v
    if noise_v > 0 and rng is not None:
        err += noise_v * float(rng.standard_normal())
    return err


class ZBridge:
    """The plant's end: creates the shared memory, publishes, drains Z commands."""

    def __init__(self) -> None:
        self._shm = shared_memory.SharedMemory(create=True, size=_SIZE_BYTES)
        self._a = np.ndarray((HEADER + 2 * RING_ENTRIES,), dtype=np.float64, buffer=self._shm.buf)
        self._a[:] = 0.0
        self._drained = 0
        self._lost = 0
        self._drain_lock = threading.Lock()  # the pacer and any Z read-back drain

    @property
    def name(self) -> str:
        """The shared memory's name: what the loop's process opens (``ZBridgeView``)."""
        return self._shm.name

    def publish(self, plant_t_s: float, mean_square: float, rms_per_root_ms_v: float, setpoint_v: float,
                noise_v: float, quantize: bool) -> None:
        """The state a DAQ read answers from (the plant calls it when it publishes)."""
        a = self._a
        if a is None:
            return
        seq = a[_SEQ] + 1.0
        a[_SEQ] = seq  # odd: being written
        a[_PLANT_T] = plant_t_s
        a[_MEAN_SQUARE] = mean_square
        a[_RMS_PER_ROOT_MS] = rms_per_root_ms_v
        a[_SETPOINT] = setpoint_v
        a[_NOISE] = noise_v
        a[_QUANTIZE] = 1.0 if quantize else 0.0
        a[_SEQ] = seq + 1.0

    def set_latest_z_v(self, volts: float) -> None:
        """The plant's Z command (V), for the loop's process to read back."""
        if self._a is not None:
            self._a[_Z_LATEST] = volts

    def drain(self) -> list[tuple[float, float]]:
        """Z commands written by the loop's process since the last call, in order:
        [(clock time s, volts)]. Commands overwritten in the ring before they were
        drained (the plant stalled for minutes) are counted and logged."""
        with self._drain_lock:
            return self._drain_locked()

    def _drain_locked(self) -> list[tuple[float, float]]:
        a = self._a
        if a is None:
            return []
        count = int(a[_Z_COUNT])
        start = self._drained
        if count == start:
            return []
        if count - start > RING_ENTRIES:
            lost = count - start - RING_ENTRIES
            self._lost += lost
            log.warning("virtual AFM: %d Z commands of the loop's process were overwritten before the plant "
                        "read them (%d in all)", lost, self._lost)
            start = count - RING_ENTRIES
        out = []
        for k in range(start, count):
            i = HEADER + 2 * (k % RING_ENTRIES)
            out.append((float(a[i]), float(a[i + 1])))
        self._drained = count
        return out

    def close(self) -> None:
        """Mark closed (a loop process still attached then fails its DAQ calls) and free
        the shared memory. Idempotent."""
        if self._a is None:
            return
        self._a[_CLOSED] = 1.0
        self._a = None
        try:
            self._shm.close()
            self._shm.unlink()
        except (FileNotFoundError, BufferError):
            pass


#: A Z loop's error read raises ``InstrumentTimeout`` once the plant's published time has
#: stood still this long (wall s): the virtual AFM's process is stopped (SIGSTOP; Ctrl-Z
#: stops a loop's host with it) or hung, and a loop going on would integrate a frozen error until
#: Z saturates (the loop's fault holds Z instead). The plant publishes every few ms when
#: idle and at every digitizer chunk while integrating a record; 5 s leaves room for a
#: parent that holds its GIL for seconds.
PLANT_STALE_S = 5.0


class _Config:
    """What ``SimDaq`` reads of the plant's ``config``."""

    def __init__(self, view: "ZBridgeView") -> None:
        self._view = view

    @property
    def quantize(self) -> bool:
        return self._view._a[_QUANTIZE] != 0.0


class ZBridgeView:
    """The loop process's end: looks to ``SimDaq`` like the plant's DAQ side
    (``daq_error_signal_v``, ``set_z_command_v``, ``z_command_v``, ``config.quantize``,
    ``attach``/``detach``). ``clock``: a ``WallClock`` on the plant's clock origin;
    ``seed``: the error noise's random numbers."""

    def __init__(self, name: str, clock, seed: int = 0) -> None:
        from afm_lab.errors import NotConnected

        try:
            self._shm = shared_memory.SharedMemory(name=name)
        except FileNotFoundError:
            raise NotConnected(f"the virtual AFM's DAQ bridge {name!r} is gone (the plant closed)") from None
        # Attaching registers the block with the resource tracker again (Python 3.11); a
        # child spawned by multiprocessing shares its parent's tracker, whose set of names
        # holds it once, and the plant's unlink unregisters it: nothing to undo here.
        self._a = np.ndarray((HEADER + 2 * RING_ENTRIES,), dtype=np.float64, buffer=self._shm.buf)
        self.clock = clock
        self.config = _Config(self)
        self._rng = np.random.default_rng(seed)
        self._written = int(self._a[_Z_COUNT])
        self._last_z_v: float | None = None
        self._last_z_t = -math.inf
        self._last_whole: tuple[float, float, float, float, float] | None = None
        self._plant_t_seen: float | None = None  # the plant time last seen moving, and when
        self._plant_t_seen_at = 0.0

    def _check(self) -> None:
        if self._a[_CLOSED] != 0.0:
            from afm_lab.errors import NotConnected

            raise NotConnected("the virtual AFM closed its DAQ bridge")

    def published(self) -> tuple[float, float, float, float, float]:
        """(plant time s, mean square, RMS per sqrt(ms) V, setpoint V, noise V). Never
        waits for the plant: caught mid-write (its thread may be preempted there for
        a while), it answers the previous whole state it read (one publish older)."""
        a = self._a
        for _ in range(3):
            seq = a[_SEQ]
            if seq % 2 == 0:
                vals = (float(a[_PLANT_T]), float(a[_MEAN_SQUARE]), float(a[_RMS_PER_ROOT_MS]),
                        float(a[_SETPOINT]), float(a[_NOISE]))
                if a[_SEQ] == seq:
                    self._last_whole = vals
                    return vals
        if self._last_whole is None:  # the very first read, mid-write: worth a short wait
            time.sleep(1e-4)
            return self.published()
        return self._last_whole

    def daq_error_signal_v(self) -> float:
        """The error signal (V) from the plant's latest state. Raises ``NotConnected``
        when the plant closed the bridge, ``InstrumentTimeout`` when its time has not
        moved for ``PLANT_STALE_S``."""
        self._check()
        t, ms, scale, setpoint, noise = self.published()
        now = self.clock.now()
        if t != self._plant_t_seen:
            self._plant_t_seen, self._plant_t_seen_at = t, now
        elif now - self._plant_t_seen_at > PLANT_STALE_S:
            from afm_lab.errors import InstrumentTimeout

            raise InstrumentTimeout(f"the virtual AFM's time has not moved for {now - self._plant_t_seen_at:.1f} s "
                                    f"(its process is stopped or hung; limit {PLANT_STALE_S:g} s)")
        return error_from_mean_square(ms, scale, setpoint, noise, self._rng)

    def set_z_command_v(self, volts: float) -> None:
        self._check()
        t = self.clock.now()
        a = self._a
        k = self._written
        i = HEADER + 2 * (k % RING_ENTRIES)
        a[i] = t
        a[i + 1] = float(volts)
        self._written = k + 1
        a[_Z_COUNT] = float(k + 1)  # after the entry: the plant sees it whole
        self._last_z_v = float(volts)
        self._last_z_t = t

    @property
    def z_command_v(self) -> float:
        """The Z command now: this process's latest write, unless the plant has integrated
        past it (then the plant's, which includes writes made in its own process since)."""
        if self._last_z_v is not None and self._last_z_t >= self.published()[0]:
            return self._last_z_v
        return float(self._a[_Z_LATEST])

    def plant_time_s(self) -> float:
        return self.published()[0]

    def attach(self) -> None:
        """Nothing to keep running on this side (the plant's pacer is in its process)."""

    def detach(self) -> None:
        """See ``attach``."""

    def close(self) -> None:
        self._a = None  # type: ignore[assignment]
        try:
            self._shm.close()
        except BufferError:
            pass
