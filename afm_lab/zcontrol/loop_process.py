"""The Z loop in a process of its own: ``ProcessZLoop`` is a ``ZLoop`` whose ticks, DAQ
I/O and controller run in a child process, so nothing the GUI's process does (a thread
holding the GIL, plotting, analysis, a preempted worker) can delay a tick.

Why: measured under the operator's load (``benchmarks/bench_realtime.py --diagnose``),
the ticks of a loop that shares the interpreter woke late whenever another thread of the
process held the GIL and the OS preempted it (2 cores, a CPU-bound program beside it);
nothing left in the process could be made short enough to rule that out.

One implementation: the child runs the very ``ZLoop`` of ``zcontrol.loop`` (PI, filter,
anti-windup, hold, steps, bumpless start, telemetry, faults) on its own ``WallClock``
sharing the parent's origin (same clock times in both processes), with the rig's DAQ
opened again there (``instruments.daq_process``: the virtual AFM through its
shared-memory bridge, a VISA DAQ through a second session). The parent's
``ProcessZLoop`` keeps the rig-side duties of ``ZLoop`` (ownership: the ``"z"`` lease,
STOP's cancel, lending to procedures) and forwards everything else over a pipe:
operator actions (``enable``, ``hold``, steps, reference, ``set_controller``) and
telemetry (``health``, ``status``, ``history``, ``report``, ``fault``). ``controller``
is a ``RemoteController``: the same attributes and methods, answered by the child.

One host process per rig (``host_for``), started on first use or ahead of it
(``prewarm``: spawning and importing take about 0.5 s), serves that rig's loops. Its
command thread answers calls one at a time (``CALL_TIMEOUT_S``). When the parent is gone
(the pipe reaches EOF, or the parent's pid changes: a kill -9 of the GUI) the host holds
every loop's last Z, and when the rig's safe state is ``withdraw`` ramps Z to the
retracted end at the rig's withdraw slew; then it closes the DAQ and exits. A host that
dies makes every later call raise ``LoopProcessError`` (an ``InstrumentError``), which
the GUI shows as the loop's fault.

Only a wall clock: a ``VirtualClock`` loop runs in the caller's process (its time moves
in that process's sleeps; the deterministic tests).
"""

from __future__ import annotations

import atexit
import ctypes
import copy
import itertools
import logging
import multiprocessing as mp
import multiprocessing.util  # noqa: F401 - its exit handler first, so ours (registered below) runs before it
import os
import pickle
import sys
import math
import threading
import time
import weakref

import numpy as np

from afm_lab.errors import InstrumentError
from afm_lab.zcontrol.loop import ZLoop, ZLoopReport

log = logging.getLogger("afm_lab.zcontrol")

#: Spawning the host and importing the loop (about 0.5 s on an idle 2-core machine; a
#: loaded one can take several times that).
START_TIMEOUT_S = 30.0
#: Longest wait for one answer of the host (a ``halt`` waits up to its own timeout on
#: top of this).
CALL_TIMEOUT_S = 10.0
#: Longest wait for STOP's hold through the host's urgent thread (s): a host silent that
#: long is killed (the DAQ keeps its last output).
URGENT_TIMEOUT_S = 0.5
#: How often the host checks that its parent still exists (s).
ORPHAN_POLL_S = 0.25
#: The host's clock spins (busy-waits) this long before each deadline: not at all. A
#: thread that spins runs past its short slice and, at its next wake, waits for the
#: scheduler's tick (up to 4 ms) instead of preempting (``zcontrol.sched``). Measured on
#: the 2-core VM, three CPU-bound processes beside a thread on a 30 ms grid, with the
#: slice and a session of its own: p99 |period - 30 ms| 0.04-0.07 ms without a spin,
#: 2.4-3 ms spinning 0.5-1 ms.
HOST_SPIN_S = 0.0
#: The host's clock wakes this long before each deadline, then waits the rest (s). Why
#: (traced with the kernel's scheduler events under the GUI benchmark's load, 2-core VM,
#: 250 Hz tick): 4 % of the loop's wakes did not preempt the CPU-bound work beside them
#: and waited for the scheduler's next tick (up to 4 ms), against 0.5 % for a bare
#: probe doing no work and 17 % for one spinning 1 ms; likely (inferred, not probed) the
#: tick's 0.2 ms of work leaves the loop owing CPU time (EEVDF lag), so its next wake is
#: not eligible. A wake more than one tick ahead takes that wait away from the deadline, and the deadline's own wake follows a run of a few
#: microseconds: 1.4 % of those were late. ``bench_realtime.py``, 60 s runs, p99
#: |period - 30 ms| (host then in a session of its own): median 3.6 ms in 14 runs
#: without (none below 2 ms), 2.6 ms in 13 runs with (4 below 2 ms).
HOST_PREWAKE_S = 0.005
#: Whether the host leads a session of its own (``zcontrol.sched.own_session``): no.
#: Under the kernel's automatic task groups a session is one scheduling group; alone in
#: one, the loop wakes on time more often (p99 |period - 30 ms| median 2.1 ms against
#: 3.0 ms in four pairs of 60 s ``bench_realtime.py`` runs), but now and then its group
#: is starved of a CPU for 10-100 ms, most often after a move to the other CPU
#: (``--sched-trace``: longest wait while runnable 11-51 ms; 0-2 overruns a run). In
#: the parent's group, among the GUI's threads, the longest such wait was 5-27 ms and no
#: run had an overrun. A missed period costs the loop more than a millisecond of jitter.
HOST_OWN_SESSION = False
#: Whether the host waits for each deadline in one thread per CPU, each pinned to its
#: CPU, the first awake ticking (``ZLoop(spread_over_cpus=True)``): yes. Why (2-core VM,
#: ``bench_realtime.py`` 60 s runs, the GUI's load and a CPU-bound process beside): a
#: single waiting thread is woken on one CPU, and when that CPU's running work is not
#: preempted it waits there up to a scheduler tick or more while the other CPU could
#: have run it; a bare probe with the host's other requests got p99 |period - 30 ms|
#: 3.7-3.9 ms with one thread, 0.06-0.09 ms with one per CPU, in the same runs.
HOST_SPREAD = True
#: Time slice the host's loop thread asks for (``zcontrol.sched``): wakes preempt sooner.
HOST_SLICE_S = 1e-4
#: Process name (``ps``) and thread name of the host.
HOST_NAME = "afm-lab-zloop"

_LOOP_PROPS = frozenset({"running", "ticks", "fault", "fault_info", "period_s"})
_LOOP_CALLS = frozenset({"start", "halt", "stop", "set_controller", "status", "health", "history", "report",
                         "saturation", "next_tick_s", "raise_fault"})
_CTL_PROPS = frozenset({"enabled", "step_v", "last_output_v", "reference_v", "nm_per_v", "output_limits_v",
                        "period_s", "filter_tau_s", "polarity", "anti_windup"})
#: Read at a halt, given again once the host is closed or dead (``RemoteController.snapshot``).
_SNAPSHOT_PROPS = ("enabled", "step_v", "last_output_v", "reference_v", "nm_per_v", "output_limits_v",
                   "period_s")
_CTL_CALLS = frozenset({"enable", "hold", "add_step_nm", "set_step_v", "set_reference_v", "settings",
                        "set_filter_tau_s", "check_step_v"})
#: Reads made on the main (GUI) thread within this age share one round trip to the host
#: (``__reads__``: the panels and the status bar ask several each refresh, and each
#: round trip waits for the host to be scheduled). Any action through the loop or its
#: controller clears them; other threads (procedures) always ask the host. Seconds.
READ_MAX_AGE_S = 0.1
#: What one ``__reads__`` round trip answers (the loop's; the controller's under "controller").
_READS = frozenset({"running", "ticks", "fault", "fault_info", "health", "status", "saturation"})
#: Loop calls that change nothing (the shared reads stay); every other call is an action.
_QUERIES = _READS | {"history", "report", "next_tick_s"}


class LoopProcessError(InstrumentError):
    """The Z loop's process died, would not start, or stopped answering."""


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling, else an ``InstrumentError`` with its text."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - any unpicklable exception becomes its text
        return InstrumentError(f"{type(exc).__name__}: {exc}")


# ============================================================== child side
class _ChildRig:
    """What ``ZLoop`` uses of a rig, in the host process (no ownership there: the
    parent's ``ProcessZLoop`` holds the lease)."""

    ownership = None

    def __init__(self, daq, clock, spec: dict) -> None:
        self.daq = daq
        self.clock = clock
        self.error_channel = spec["error_channel"]
        self.z_channel = spec["z_channel"]

    def z_output_v(self) -> float:
        return float(self.daq.output_v(self.z_channel))


def _safe_exit(rig: _ChildRig, loops: dict, spec: dict) -> None:
    """The parent is gone: hold every loop, then withdraw when that is the safe state,
    ramping from where the DAQ says Z is now (the parent may have moved it since a
    loop last wrote: a withdraw already done is not undone)."""
    from afm_lab.config.limits import SAFETY
    from afm_lab.zcontrol.ramp import ramp_z_v
    from afm_lab.zcontrol.resolution import z_command_limits_v, z_nm_per_daq_v

    running = [loop for loop in loops.values() if loop.running]
    for loop in running:
        # A fault, so that whoever still reads the loop (a parent racing a SIGTERM sent
        # to this process alone) is not told the run ended cleanly.
        loop._record_fault(LoopProcessError(f"the Z loop's process was ended from outside (a signal, or its "
                                            f"parent gone): Z held, safe state {spec.get('safe_state')}"))
        try:
            loop.halt(timeout_s=1.0)
        except Exception:  # noqa: BLE001 - hold the others
            log.exception("Z loop process: holding a loop failed")
    if spec.get("safe_state") != "withdraw":
        return
    try:
        lo_v, _hi = z_command_limits_v()
        rlo, _rhi = rig.daq.output_range_v(rig.z_channel)
        target_v = max(lo_v, rlo)
        try:
            from_v: float | None = rig.z_output_v()
        except Exception:  # noqa: BLE001 - unknown: one write of the retracted end (the safe direction)
            from_v = None
        slew_v_per_s = float(spec["withdraw_slew_nm_per_s"]) / z_nm_per_daq_v()
        ramp_z_v(lambda v: rig.daq.write(rig.z_channel, v), rig.clock, from_v, target_v, slew_v_per_s,
                 SAFETY.withdraw_update_s)
    except Exception:  # noqa: BLE001 - nothing more can be done without the parent
        log.exception("Z loop process: withdraw after the parent was lost failed")


class _Serving:
    """The host's state: its loops, and the end (once) with the safe exit when lost."""

    def __init__(self, rig: _ChildRig, spec: dict) -> None:
        self.rig = rig
        self.spec = spec
        self.loops: dict[int, ZLoop] = {}
        self._end_lock = threading.Lock()
        self._ended = False

    def end(self, lost: bool) -> None:
        """Halt (``lost``: the safe exit) and close the DAQ, once, from any thread."""
        with self._end_lock:
            if self._ended:
                return
            self._ended = True
            if lost:
                log.warning("Z loop process: the parent process is gone; leaving Z in the safe state (%s)",
                            self.spec.get("safe_state"))
                _safe_exit(self.rig, self.loops, self.spec)
            else:
                for loop in list(self.loops.values()):
                    try:
                        loop.halt()
                    except Exception:  # noqa: BLE001 - closing anyway
                        pass
            try:
                self.rig.daq.close()
            except Exception:  # noqa: BLE001 - exiting anyway
                pass


def host_clock(origin_perf_s: float):
    """The host's wall clock: the parent's clock times (``origin_perf_s``, its
    ``shared_origin()``), no spin (``HOST_SPIN_S``) and the pre-wake (``HOST_PREWAKE_S``)."""
    from afm_lab.clock import clock_sharing

    return clock_sharing(origin_perf_s, spin_s=HOST_SPIN_S, prewake_s=HOST_PREWAKE_S)


def host_main(conn, urgent, spec: dict, origin_perf_s: float, parent_pid: int, log_queue=None,
              log_level: int = 0) -> None:
    """The host process: open the DAQ, serve loop calls (``conn``) and STOP's hold and
    cancel (``urgent``, a thread of its own, never queued behind a call) until told to
    close or the parent is gone (then the safe state). It stays in its parent's session
    and process group (``HOST_OWN_SESSION``): SIGINT and SIGQUIT (Ctrl-C, Ctrl-\\) are
    ignored, the parent decides; SIGTERM and SIGHUP (the terminal gone) count as the
    parent gone (the safe exit runs in a thread of its own); Ctrl-Z stops it with the
    parent (and the virtual AFM's plant). Its log records go to the parent through ``log_queue``. Run by
    ``multiprocessing`` (spawn)."""
    import logging.handlers
    import signal

    from afm_lab.instruments.daq_process import open_daq
    from afm_lab.zcontrol.sched import own_session

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGQUIT, signal.SIG_IGN)  # Ctrl-\ too: the parent decides
    _name_this_process(HOST_NAME)
    if HOST_OWN_SESSION:
        own_session()
    if log_queue is not None:
        root = logging.getLogger()
        root.handlers[:] = [logging.handlers.QueueHandler(log_queue)]
        logging.getLogger("afm_lab").setLevel(log_level or logging.WARNING)
        # The queue starts its feeder thread at the first put: here, from this unpinned
        # thread, not from a tick's thread pinned to one CPU (``HOST_SPREAD``), whose
        # affinity a thread it starts inherits. The parent drops it (below its level).
        log_queue.put(logging.makeLogRecord({"name": "afm_lab.zloop", "levelno": logging.DEBUG,
                                             "levelname": "DEBUG", "msg": "Z loop host %d started",
                                             "args": (os.getpid(),)}))
    clock = host_clock(origin_perf_s)
    try:
        daq = open_daq(spec, clock)
    except BaseException as exc:  # noqa: BLE001 - the parent raises it
        conn.send((0, "error", _portable(exc)))
        conn.close()
        return
    serving = _Serving(_ChildRig(daq, clock, spec), spec)

    def lost_exit(*_args) -> None:
        serving.end(lost=True)
        os._exit(0)

    def on_lost_signal(*_args) -> None:
        # Not in the handler itself: the main thread it interrupts may be inside
        # serving.end() already (its lock), and a second signal would nest.
        for signum in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(signum, signal.SIG_IGN)
        threading.Thread(target=lost_exit, name="lost-exit").start()

    signal.signal(signal.SIGTERM, on_lost_signal)
    signal.signal(signal.SIGHUP, on_lost_signal)

    def watch_parent() -> None:
        while True:
            time.sleep(ORPHAN_POLL_S)
            if os.getppid() != parent_pid:
                lost_exit()  # a recv blocked in another thread is not woken by a close

    def serve_urgent() -> None:
        try:
            while True:
                seq, loop_id, name = urgent.recv()
                loop = serving.loops.get(loop_id)
                try:
                    if loop is not None:
                        loop.controller.hold()
                        if name == "cancel":
                            loop._cancel_ticks()
                    urgent.send((seq, "ok", None))
                except Exception as exc:  # noqa: BLE001 - raised again in the parent
                    urgent.send((seq, "error", _portable(exc)))
        except (EOFError, OSError):
            return

    threading.Thread(target=watch_parent, name="parent-watch", daemon=True).start()
    threading.Thread(target=serve_urgent, name="urgent", daemon=True).start()
    lost = True
    try:
        conn.send((0, "ready", os.getpid()))
        while True:
            msg = conn.recv()
            if msg == "close":
                lost = False
                serving.end(lost=False)
                conn.send((0, "ok", None))
                break
            conn.send(_serve(serving, msg))
    except BaseException:  # noqa: BLE001 - EOF, a broken pipe, anything: the parent is gone
        pass
    finally:
        serving.end(lost=lost)


def _name_this_process(name: str) -> None:
    """Give the calling thread, here the host's main thread and so its process, the OS
    name ``name`` (Linux ``prctl(PR_SET_NAME)``, 15 bytes): ``ps``, ``top`` and ``pgrep
    afm-lab-zloop`` show it. Elsewhere nothing changes."""
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(15, name.encode()[:15], 0, 0, 0)  # 15: PR_SET_NAME
    except (OSError, AttributeError):
        pass


def _serve(serving: _Serving, msg: tuple) -> tuple:
    seq, loop_id, target, name, args, kwargs = msg
    loops = serving.loops
    try:
        if name == "__new__":
            loop = ZLoop(serving.rig, *args, latency_slice_s=HOST_SLICE_S, spread_over_cpus=HOST_SPREAD, **kwargs)
            loops[loop_id] = loop
            return seq, "ok", {"period_s": loop.period_s}
        if name == "__del__":
            dropped = loops.pop(loop_id, None)
            if dropped is not None:
                dropped.halt()
            return seq, "ok", None
        loop = loops[loop_id]
        if target == "loop":
            if name == "__reads__":
                reads = {n: getattr(loop, n) for n in _READS & _LOOP_PROPS}
                reads.update({n: getattr(loop, n)() for n in _READS - _LOOP_PROPS})
                reads["controller"] = {n: getattr(loop.controller, n) for n in _CTL_PROPS}
                return seq, "ok", reads
            if name in _LOOP_PROPS:
                return seq, "ok", getattr(loop, name)
            if name == "start":
                loop._start_ticks(*args)
                return seq, "ok", None
            if name == "halt":
                loop._end_ticks(*args)
                return seq, "ok", None
            if name == "raise_fault":
                loop._raise_fault()
                return seq, "ok", None
            if name in _LOOP_CALLS:
                return seq, "ok", getattr(loop, name)(*args, **kwargs)
        elif target == "controller":
            ctl = loop.controller
            if name == "__state__":
                state = {n: getattr(ctl, n) for n in _SNAPSHOT_PROPS}
                state["settings"] = ctl.settings()
                return seq, "ok", state
            if name in _CTL_PROPS:
                return seq, "ok", getattr(ctl, name)
            if name in _CTL_CALLS:
                return seq, "ok", getattr(ctl, name)(*args, **kwargs)
        return seq, "error", InstrumentError(f"the Z loop's process has no {target}.{name}")
    except BaseException as exc:  # noqa: BLE001 - raised again in the parent
        return seq, "error", _portable(exc)


# ============================================================== parent side
class _Host:
    """The parent's handle of one host process."""

    def __init__(self, spec: dict, clock) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child_conn = ctx.Pipe()
        self._urgent, child_urgent = ctx.Pipe()
        self._log_queue = ctx.Queue()
        level = logging.getLogger("afm_lab").getEffectiveLevel()
        self._proc = ctx.Process(target=host_main, name=HOST_NAME, daemon=True,
                                 args=(child_conn, child_urgent, spec, clock.shared_origin(), os.getpid(),
                                       self._log_queue, level))
        self._lock = threading.Lock()
        self._urgent_lock = threading.Lock()
        self._seq = itertools.count(1)
        self._ids = itertools.count(1)
        self._forget: list[int] = []  # loops dropped by the parent: removed in the host at the next call
        self._dead: str | None = None
        self.closed = False  # ended by close(): not a fault of its loops
        self._proc.start()
        child_conn.close()
        child_urgent.close()
        self._log_thread = threading.Thread(target=self._relay_log, name="zloop-log", daemon=True)
        self._log_thread.start()
        try:
            with self._lock:
                status, value = self._answer(0, START_TIMEOUT_S, "start")
            if status == "error":
                raise value
        except BaseException:
            self.close(timeout_s=2.0)
            raise
        self.pid = int(value)

    @property
    def alive(self) -> bool:
        return self._dead is None and self._proc.is_alive()

    def new_id(self) -> int:
        return next(self._ids)

    def forget(self, loop_id: int) -> None:
        """A loop the parent dropped (its finalizer): the host drops it at the next call
        (no call from here: a finalizer may run inside a call of this thread)."""
        self._forget.append(loop_id)

    def _relay_log(self) -> None:
        """The host's log records, handled by this process's loggers in order."""
        while True:
            try:
                record = self._log_queue.get()
            except (EOFError, OSError, ValueError, TypeError):  # TypeError: the queue closed under it
                return
            if record is None:
                return
            logger = logging.getLogger(record.name)
            if logger.isEnabledFor(record.levelno):
                logger.handle(record)

    def _answer(self, seq: int, timeout_s: float, what: str, conn=None) -> tuple:
        """The reply to request ``seq`` (stale replies, of a call interrupted here before
        its answer was read, are dropped): ``(status, value)``."""
        conn = self._conn if conn is None else conn
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                if not conn.poll(max(deadline - time.monotonic(), 0.0)):
                    self._kill(f"did not answer {what} within {timeout_s:g} s")
                got, status, value = conn.recv()
                if got == seq:
                    return status, value
        except (EOFError, OSError):
            self._kill(f"ended (exit code {self._proc.exitcode}) during {what}")
            raise  # not reached

    def _kill(self, why: str) -> None:
        self._dead = f"the Z loop's process {why}"
        try:
            self._proc.kill()
        except Exception:  # noqa: BLE001 - it may be gone already
            pass
        raise LoopProcessError(self._dead)

    def call(self, loop_id: int, target: str, name: str, *args, timeout_s: float = CALL_TIMEOUT_S, **kwargs):
        """One call in the host; its exception is raised here. LoopProcessError when the
        host is dead or silent (it is then killed)."""
        with self._lock:
            if self._dead is not None:
                raise LoopProcessError(self._dead)
            while self._forget:
                self._call_locked(self._forget.pop(), "loop", "__del__", (), {}, CALL_TIMEOUT_S)
            status, value = self._call_locked(loop_id, target, name, args, kwargs, timeout_s)
        if status == "error":
            raise value
        return value

    def _call_locked(self, loop_id, target, name, args, kwargs, timeout_s) -> tuple:
        seq = next(self._seq)
        try:
            self._conn.send((seq, loop_id, target, name, args, kwargs))
        except OSError:
            self._kill(f"ended (exit code {self._proc.exitcode})")
        return self._answer(seq, timeout_s, f"{target}.{name}")

    def urgent(self, loop_id: int, name: str) -> None:
        """STOP's ``hold`` / ``cancel`` (hold and end the ticks) through the host's urgent
        thread, never behind another call; a host silent for ``URGENT_TIMEOUT_S`` is
        killed (the DAQ then keeps its last output: Z held). LoopProcessError then."""
        with self._urgent_lock:
            if self._dead is not None:
                raise LoopProcessError(self._dead)
            seq = next(self._seq)
            try:
                self._urgent.send((seq, loop_id, name))
            except OSError:
                self._kill(f"ended (exit code {self._proc.exitcode})")
            status, value = self._answer(seq, URGENT_TIMEOUT_S, name, self._urgent)
        if status == "error":
            raise value

    def close(self, timeout_s: float = 5.0) -> None:
        """Halt its loops and end the process (killed if it does not end in time)."""
        got = self._lock.acquire(timeout=timeout_s)
        try:
            if self._dead is None:
                try:
                    self._conn.send("close")
                    if self._conn.poll(timeout_s):
                        self._conn.recv()
                except (EOFError, OSError):
                    pass
                self._dead = "the Z loop's process was closed"
                self.closed = True
        finally:
            if got:
                self._lock.release()
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)
        for conn in (self._conn, self._urgent):
            try:
                conn.close()
            except OSError:
                pass
        try:
            self._log_queue.put(None)  # ends the relay after the host's last records
        except (OSError, ValueError):
            pass
        if self._log_thread is not threading.current_thread():
            self._log_thread.join(1.0)
        if not self._log_thread.is_alive():
            self._log_queue.close()


#: Values of ``LAB.zloop_host`` / ``--loop-host``.
LOOP_HOSTS = ("auto", "process", "thread")


def check_loop_host(host: str) -> str:
    """``host`` if it is one of ``LOOP_HOSTS``; InputError naming ``loop_host`` otherwise."""
    from afm_lab.errors import InputError

    if host not in LOOP_HOSTS:
        raise InputError("loop_host", host, f"one of {', '.join(LOOP_HOSTS)}")
    return host


def new_zloop(rig, controller=None, *, host: str | None = None, **kwargs) -> ZLoop:
    """A Z loop on ``rig`` (``ZLoop``'s arguments), ticking where ``host`` says
    (default ``LAB.zloop_host``): ``"process"`` a ``ProcessZLoop`` (InputError when the
    rig cannot, see ``supported``), ``"thread"`` a ``ZLoop``, ``"auto"`` the first
    when ``supported(rig)``, else the second."""
    from afm_lab.config.limits import LAB

    host = check_loop_host(LAB.zloop_host if host is None else host)
    if host == "process" or (host == "auto" and supported(rig)):
        return ProcessZLoop(rig, controller, **kwargs)
    return ZLoop(rig, controller, **kwargs)


_HOSTS: dict[int, tuple[object, _Host]] = {}  # id(rig) -> (rig, host)
_HOSTS_LOCK = threading.Lock()


def supported(rig) -> bool:
    """True when ``rig``'s loop can run in a process of its own: a wall clock and a DAQ
    that a child process can reach (``instruments.daq_process``)."""
    clock = getattr(rig, "clock", None)
    shared_origin = getattr(clock, "shared_origin", None)
    if shared_origin is None or shared_origin() is None:  # a clock another process cannot read
        return False
    return type(_bare_daq(rig)).__name__ in ("SimDaq", "VisaDaq")


def _bare_daq(rig):
    """The rig's DAQ backend itself (the GUI wraps instruments to log their commands)."""
    return getattr(rig.daq, "wrapped", rig.daq)


def host_for(rig) -> _Host:
    """The host process of ``rig`` (started now if it has none or it died). Raises
    ``InputError`` for a rig without support (``supported``), ``LoopProcessError`` or
    what opening the DAQ in the child raised."""
    from afm_lab.errors import InputError
    from afm_lab.instruments.daq_process import process_spec

    with _HOSTS_LOCK:
        entry = _HOSTS.pop(id(rig), None)
        if entry is not None:
            if entry[0] is rig and entry[1].alive:
                _HOSTS[id(rig)] = entry
                return entry[1]
            entry[1].close(timeout_s=1.0)  # dead (or another rig's at a reused id): its threads and pipes go
        if getattr(rig, "closing", False):
            raise LoopProcessError("the rig is closed: no Z loop process for it")
        spec = process_spec(rig) if supported(rig) else None
        if spec is not None and getattr(rig, "closing", False):
            # Closed while the bridge opened: the plant's bridge and pacer end again here.
            plant_close = getattr(getattr(rig, "plant", None), "close", None)
            if plant_close is not None:
                plant_close()
            raise LoopProcessError("the rig is closed: no Z loop process for it")
        if spec is None:
            raise InputError("loop_host", "process", "a wall-clock rig with the simulated or a VISA DAQ",
                             f"the {type(_bare_daq(rig)).__name__} runs its loop in this process")
        host = _Host(spec, rig.clock)
        _HOSTS[id(rig)] = (rig, host)
        closers = getattr(rig, "closers", None)
        if closers is not None and close_host not in closers:
            closers.append(close_host)  # Rig.close ends it first
    if getattr(rig, "closing", False):
        # Rig.close began while the host started (a prewarm thread): its closers may have
        # run before close_host was among them, so this host is ended here.
        close_host(rig)
        raise LoopProcessError("the rig was closed while its Z loop process started")
    return host


def prewarm(rig, host: str | None = None) -> None:
    """Start ``rig``'s host process now (call it on a worker: it takes about 0.5 s) so
    the first loop starts at once, when ``host`` (default ``LAB.zloop_host``) would run
    one there; errors are logged, the first loop raises them again."""
    from afm_lab.config.limits import LAB

    host = LAB.zloop_host if host is None else host
    if host == "thread" or (host == "auto" and not supported(rig)):
        return
    try:
        host_for(rig)
    except Exception as exc:  # noqa: BLE001 - the loop's start says it again
        log.info("Z loop process not started ahead: %s", exc)


def close_host(rig) -> None:
    """End ``rig``'s host process (its loops hold Z first). Idempotent."""
    with _HOSTS_LOCK:
        entry = _HOSTS.pop(id(rig), None)
    if entry is not None:
        entry[1].close()


@atexit.register
def _close_all_hosts() -> None:
    with _HOSTS_LOCK:
        entries = list(_HOSTS.values())
        _HOSTS.clear()
    for _rig, host in entries:
        host.close(timeout_s=2.0)


class RemoteController:
    """The controller of a ``ProcessZLoop``, in its process: reads and methods are
    answered there (``settings()``, ``enabled``, ``last_output_v``, ``set_reference_v``,
    ``add_step_nm``, ...), so they describe the controller in effect."""

    def __init__(self, host: _Host, loop_id: int, reads=None, changed=None) -> None:
        self._host = host
        self._id = loop_id
        self._cache: dict = {}  # the latest reads: what a closed or dead host last said
        self._reads = reads  # the loop's shared GUI-thread reads (None: none), ``changed`` clears them
        self._changed = changed

    def __getattr__(self, name: str):
        if name in _CTL_PROPS:
            try:
                shared = self._reads() if self._reads is not None else None
                value = copy.deepcopy(shared["controller"][name]) if shared is not None else \
                    self._host.call(self._id, "controller", name)
            except LoopProcessError:
                if name in self._cache:
                    return self._cache[name]
                raise
            self._cache[name] = value
            return value
        if name == "settings":
            return self._settings
        if name in _CTL_CALLS:
            return lambda *args, **kwargs: self._act(name, *args, **kwargs)
        raise AttributeError(name)

    def _act(self, name: str, *args, **kwargs):
        if self._changed is not None:
            self._changed()
        try:
            return self._host.call(self._id, "controller", name, *args, **kwargs)
        finally:
            if self._changed is not None:
                self._changed()

    def _settings(self) -> dict:
        try:
            value = self._host.call(self._id, "controller", "settings")
        except LoopProcessError:
            if "settings" in self._cache:
                return dict(self._cache["settings"])
            raise
        self._cache["settings"] = value
        return value

    def snapshot(self) -> None:
        """Read what a panel or a report asks of a stopped loop's controller, while the
        host still answers (the loop's halt calls it)."""
        try:
            state = self._host.call(self._id, "controller", "__state__")
        except LoopProcessError:
            return
        self._cache.update(state)


class ProcessZLoop(ZLoop):
    """A ``ZLoop`` whose ticks run in the rig's host process (module docstring). Same
    constructor and API as ``ZLoop``; the rig needs a wall clock and a DAQ a child can
    reach (``supported``). Raises what ``ZLoop`` raises (from the child), or
    ``LoopProcessError``."""

    def __init__(self, rig, controller=None, *, period_s=None, filter_tau_s=None, reference_v=None,
                 initial_output_v=None, history_max_ticks: int = 2_000_000, gil_switch_interval_s=5e-4,
                 realtime_priority=None, holder: str = "the Z loop", lease=None) -> None:
        from afm_lab.zcontrol.loop import present_z_v

        self.rig = rig
        self.clock = rig.clock
        self.holder = holder
        self._halted_by_stop = False
        self._given_lease = lease
        self._own_lease = None
        self._stop_lock = threading.Lock()
        self._report: ZLoopReport | None = None
        if initial_output_v is None:
            initial_output_v = present_z_v(rig)  # read back here: the parent's DAQ session knows it
        self._host = host_for(rig)
        self._id = self._host.new_id()
        info = self._host.call(self._id, "loop", "__new__", controller, period_s=period_s,
                               filter_tau_s=filter_tau_s, reference_v=reference_v,
                               initial_output_v=initial_output_v, history_max_ticks=history_max_ticks,
                               gil_switch_interval_s=gil_switch_interval_s, realtime_priority=realtime_priority,
                               timeout_s=START_TIMEOUT_S)
        self.period_s = float(info["period_s"])
        self._shared: tuple[float, dict] | None = None  # (monotonic s, __reads__) for the GUI thread
        self._shared_gen = 0  # bumped by every action: a reply older than one is not kept
        me = weakref.ref(self)  # the controller must not keep its loop alive (finalize below)

        def reads() -> dict | None:
            loop = me()
            return loop._shared_reads() if loop is not None else None

        def changed() -> None:
            loop = me()
            if loop is not None:
                loop._reads_changed()

        self.controller: RemoteController = RemoteController(  # type: ignore[assignment]
            self._host, self._id, reads=reads, changed=changed)
        self.process_pid = self._host.pid
        self._cache: dict = {}  # the latest answers, given again once the host is dead
        weakref.finalize(self, self._host.forget, self._id)

    # -- the GUI thread's reads: one round trip per READ_MAX_AGE_S ------------------
    def _shared_reads(self) -> dict | None:
        """Every read of ``_READS`` in one answer, at most ``READ_MAX_AGE_S`` old, on the
        main thread; None on any other thread (it asks the host each time)."""
        if threading.current_thread() is not threading.main_thread():
            return None
        shared = self._shared
        now = time.monotonic()
        if shared is not None and now - shared[0] <= READ_MAX_AGE_S:
            return shared[1]
        gen = self._shared_gen
        reads = self._host.call(self._id, "loop", "__reads__")
        if gen == self._shared_gen:  # no action meanwhile (a worker's): the answer is current
            self._shared = (now, reads)
        return reads  # shared: each reader deep-copies the part it hands out

    def _reads_changed(self) -> None:
        self._shared_gen += 1
        self._shared = None

    def start(self, enabled: bool = True) -> None:
        self._reads_changed()  # decided on the host's present answer, not a shared one
        super().start(enabled)

    def ensure_running(self) -> None:
        self._reads_changed()
        super().ensure_running()

    # -- the host gone: the latest answers, the fault said ------------------------
    def _dead_fault(self, exc: LoopProcessError) -> dict | None:
        """The fault a dead host is; None when it was closed (Rig.close) and had none."""
        if self._host.closed:
            status = self._cache.get("status") or {}
            return status.get("fault")
        return {"type": "LoopProcessError", "message": str(exc), "tick": self._cache.get("ticks"), "t_s": None}

    def _cached_call(self, name: str, *args):
        try:
            shared = self._shared_reads() if name in _READS and not args else None
            if shared is not None:
                value = copy.deepcopy(shared[name])  # each caller its own dicts
            else:
                value = self._call(name, *args)
        except LoopProcessError as exc:
            if name not in self._cache:
                raise
            value = self._cache[name]
            if isinstance(value, dict) and "fault" in value:
                value = {**value, "fault": self._dead_fault(exc)}
                if "running" in value:
                    value["running"] = False
            return value
        self._cache[name] = value
        return value

    def hold(self) -> None:
        """Freeze the controller (STOP's first move), through the host's urgent thread:
        never behind another call. A dead or silent host cannot move Z any more: logged,
        and the loop leaves the rig's running loops."""
        self._reads_changed()
        try:
            self._host.urgent(self._id, "hold")
        except LoopProcessError as exc:
            log.error("Z loop: %s; the DAQ holds what it was last given", exc)
            self._forget_loop()

    disable = hold

    def _cancel_ticks(self) -> None:
        self._reads_changed()
        try:
            self._host.urgent(self._id, "cancel")
        except LoopProcessError:
            self._forget_loop()

    def _forget_loop(self) -> None:
        ownership = getattr(self.rig, "ownership", None)
        if ownership is not None:
            ownership.loops.discard(self)

    def _call(self, name: str, *args, **kwargs):
        if name in _QUERIES:  # the Z panel's history each refresh must not void the shared reads
            return self._host.call(self._id, "loop", name, *args, **kwargs)
        self._reads_changed()  # an action: the shared reads are out of date, before and after it
        try:
            return self._host.call(self._id, "loop", name, *args, **kwargs)
        finally:
            self._reads_changed()

    # -- engine: in the host -------------------------------------------------------
    def _start_ticks(self, enabled: bool) -> None:
        self._call("start", enabled)

    def _end_ticks(self, timeout_s: float) -> None:
        try:
            self._call("halt", timeout_s, timeout_s=CALL_TIMEOUT_S + timeout_s)
            self.controller.snapshot()
            self._cached_call("status")
        except LoopProcessError as exc:  # a dead host ticks no more; say so once
            if not self._cache.get("said_dead"):
                self._cache["said_dead"] = True
                log.error("Z loop: %s; the DAQ holds what it was last given", exc)

    def _raise_fault(self) -> None:
        self._call("raise_fault")

    def set_controller(self, controller) -> None:
        self._call("set_controller", controller)

    @property
    def running(self) -> bool:
        try:
            shared = self._shared_reads()
            return bool(shared["running"] if shared is not None else self._call("running"))
        except LoopProcessError:
            return False

    @property
    def ticks(self) -> int:
        return int(self._cached_call("ticks"))

    @property
    def fault(self) -> str | None:
        try:
            shared = self._shared_reads()
            return shared["fault"] if shared is not None else self._call("fault")
        except LoopProcessError as exc:
            info = self._dead_fault(exc)
            if info is None:
                return None
            return f"{info['type']}: {info['message']}"

    @property
    def fault_info(self) -> dict | None:
        try:
            shared = self._shared_reads()
            return copy.deepcopy(shared["fault_info"]) if shared is not None else self._call("fault_info")
        except LoopProcessError as exc:
            return self._dead_fault(exc)

    def saturation(self) -> dict:
        return self._cached_call("saturation")

    def status(self) -> dict:
        return self._cached_call("status")

    def health(self) -> dict:
        return self._cached_call("health")

    def history(self, last_n: int | None = None):
        try:
            return self._call("history", last_n)
        except LoopProcessError:
            from afm_lab.zcontrol.loop import HISTORY_FIELDS

            return {name: np.zeros(0) for name in HISTORY_FIELDS}  # the host took its history with it

    def report(self) -> ZLoopReport:
        """The host's report; once the host is dead, one from the latest status it gave
        (counts and timing figures; error figures NaN), with the fault."""
        try:
            value = self._call("report")
        except LoopProcessError as exc:
            return self._report_without_host(exc)
        self._cache["report"] = value
        return value

    def _report_without_host(self, exc: LoopProcessError) -> ZLoopReport:
        status = self._cache.get("status") or {}
        h = dict(status.get("health") or self._cache.get("health") or {})
        nan = math.nan
        fault = self._dead_fault(exc)
        return ZLoopReport(
            ticks=int(h.get("ticks", self._cache.get("ticks", 0)) or 0), duration_s=nan,
            period_mean_s=h.get("period_mean_s", nan), period_p99_s=h.get("period_p99_s", nan),
            period_p99_error_ms=h.get("period_p99_error_ms", nan),
            period_max_error_ms=h.get("period_max_error_ms", nan), jitter_p50_s=h.get("jitter_p50_s", nan),
            jitter_p99_s=h.get("jitter_p99_s", nan), jitter_max_s=h.get("jitter_max_s", nan),
            overruns=int(h.get("overruns", 0)), missed_ticks=int(h.get("missed_ticks", 0)),
            compute_mean_s=h.get("compute_mean_s", nan), compute_max_s=h.get("compute_max_s", nan),
            error_rms_v=nan, filtered_error_rms_v=nan, z_travel_nm=nan,
            last_output_v=(status.get("controller") or {}).get("last_output_v", nan), saturated_ticks=0,
            fault=None if fault is None else f"{fault['type']}: {fault['message']}",
            settings=dict(status.get("controller") or {}), fault_info=fault,
            saturation=dict(status.get("saturation") or {}))

    def next_tick_s(self) -> float | None:
        return self._call("next_tick_s")

    def run_ticks(self, n_ticks: int) -> ZLoopReport:
        """Let ``n_ticks`` more ticks run in the host (this thread waits), then report."""
        target = self.ticks + int(n_ticks)
        self.ensure_running()
        while self.running and self.ticks < target:
            time.sleep(self.period_s / 4)
        self._raise_fault()
        return self.report()

    def close(self) -> None:
        """Forget this loop in the host (halting it first)."""
        try:
            self.halt()
        finally:
            try:
                self._host.call(self._id, "loop", "__del__")
            except LoopProcessError:
                pass
