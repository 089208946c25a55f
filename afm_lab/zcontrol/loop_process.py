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
import itertools
import logging
import multiprocessing as mp
import os
import pickle
import threading
import time

from afm_lab.errors import InstrumentError
from afm_lab.zcontrol.loop import ZLoop, ZLoopReport

log = logging.getLogger("afm_lab.zcontrol")

#: Spawning the host and importing the loop (about 0.5 s on an idle 2-core machine; a
#: loaded one can take several times that).
START_TIMEOUT_S = 30.0
#: Longest wait for one answer of the host (a ``halt`` waits up to its own timeout on
#: top of this).
CALL_TIMEOUT_S = 10.0
#: How often the host checks that its parent still exists (s).
ORPHAN_POLL_S = 0.25
#: The host's clock spins (busy-waits) this long before each deadline. Short on purpose:
#: measured on the 2-core VM with three CPU-bound processes beside a thread on a 30 ms
#: grid, spinning the last 5 ms made the p99 lateness 16 ms against 3-5 ms for 1 ms (a
#: spinning thread uses its time slice up and is preempted right at the deadline).
HOST_SPIN_S = 0.001
#: Time slice the host's loop thread asks for (``zcontrol.sched``): wakes preempt sooner.
HOST_SLICE_S = 1e-4
#: Process name (``ps``) and thread name of the host.
HOST_NAME = "afm-lab-zloop"

_LOOP_PROPS = frozenset({"running", "ticks", "fault", "fault_info", "period_s"})
_LOOP_CALLS = frozenset({"start", "halt", "stop", "set_controller", "status", "health", "history", "report",
                         "saturation", "next_tick_s", "raise_fault", "cancel_ticks"})
_CTL_PROPS = frozenset({"enabled", "step_v", "last_output_v", "reference_v", "nm_per_v", "output_limits_v",
                        "period_s", "filter_tau_s", "polarity", "anti_windup"})
_CTL_CALLS = frozenset({"enable", "hold", "add_step_nm", "set_step_v", "set_reference_v", "settings",
                        "set_filter_tau_s", "check_step_v"})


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
    """The parent is gone: hold every loop, then withdraw when that is the safe state."""
    from afm_lab.zcontrol.ramp import ramp_z_v
    from afm_lab.zcontrol.resolution import z_command_limits_v, z_nm_per_daq_v

    last_v = None
    for loop in loops.values():
        try:
            loop.halt(timeout_s=1.0)
            last_v = loop.controller.last_output_v
        except Exception:  # noqa: BLE001 - hold the others
            log.exception("Z loop process: holding a loop failed")
    if spec.get("safe_state") == "withdraw":
        try:
            lo_v, _hi = z_command_limits_v()
            rlo, _rhi = rig.daq.output_range_v(rig.z_channel)
            target_v = max(lo_v, rlo)
            if last_v is None:
                last_v = rig.z_output_v()
            slew_v_per_s = float(spec["withdraw_slew_nm_per_s"]) / z_nm_per_daq_v()
            from afm_lab.config.limits import SAFETY

            ramp_z_v(lambda v: rig.daq.write(rig.z_channel, v), rig.clock, last_v, target_v, slew_v_per_s,
                     SAFETY.withdraw_update_s)
        except Exception:  # noqa: BLE001 - nothing more can be done without the parent
            log.exception("Z loop process: withdraw after the parent was lost failed")


def host_main(conn, spec: dict, origin_perf_s: float, parent_pid: int, log_queue=None, log_level: int = 0) -> None:
    """The host process: open the DAQ, serve loop calls until told to close or the
    parent is gone (then the safe state). Its log records (overrun lines, faults) go to
    the parent's logging through ``log_queue``. Run by ``multiprocessing`` (spawn)."""
    import logging.handlers

    from afm_lab.clock import WallClock
    from afm_lab.instruments.daq_process import open_daq

    if log_queue is not None:
        root = logging.getLogger()
        root.handlers[:] = [logging.handlers.QueueHandler(log_queue)]
        logging.getLogger("afm_lab").setLevel(log_level or logging.WARNING)

    try:
        os.nice(-1)  # only root may; a normal user keeps normal priority
    except OSError:
        pass
    clock = WallClock(spin_s=HOST_SPIN_S, origin_perf_s=origin_perf_s)
    try:
        daq = open_daq(spec, clock)
    except BaseException as exc:  # noqa: BLE001 - the parent raises it
        conn.send(("error", _portable(exc)))
        conn.close()
        return
    rig = _ChildRig(daq, clock, spec)
    loops: dict[int, ZLoop] = {}
    lost = threading.Event()
    done = threading.Event()

    def watch_parent() -> None:
        while not done.wait(ORPHAN_POLL_S):
            if os.getppid() != parent_pid:
                lost.set()
                try:
                    conn.close()  # wakes the command loop's recv
                except OSError:
                    pass
                return

    threading.Thread(target=watch_parent, name="parent-watch", daemon=True).start()
    conn.send(("ready", os.getpid()))
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                lost.set()
                break
            if msg == "close":
                for loop in loops.values():
                    loop.halt()
                conn.send(("ok", None))
                break
            conn.send(_serve(rig, loops, msg))
    finally:
        done.set()
        if lost.is_set():
            _safe_exit(rig, loops, spec)
        try:
            daq.close()
        except Exception:  # noqa: BLE001 - exiting anyway
            pass


def _serve(rig: _ChildRig, loops: dict, msg: tuple) -> tuple:
    loop_id, target, name, args, kwargs = msg
    try:
        if name == "__new__":
            loop = ZLoop(rig, *args, latency_slice_s=HOST_SLICE_S, **kwargs)
            loops[loop_id] = loop
            return "ok", {"period_s": loop.period_s}
        if name == "__del__":
            loop = loops.pop(loop_id, None)
            if loop is not None:
                loop.halt()
            return "ok", None
        loop = loops[loop_id]
        if target == "loop":
            if name in _LOOP_PROPS:
                return "ok", getattr(loop, name)
            if name == "start":
                loop._start_ticks(*args)
                return "ok", None
            if name == "halt":
                loop._end_ticks(*args)
                return "ok", None
            if name == "cancel_ticks":
                loop._cancel_ticks()
                return "ok", None
            if name == "raise_fault":
                loop._raise_fault()
                return "ok", None
            if name in _LOOP_CALLS:
                return "ok", getattr(loop, name)(*args, **kwargs)
        elif target == "controller":
            ctl = loop.controller
            if name in _CTL_PROPS:
                return "ok", getattr(ctl, name)
            if name in _CTL_CALLS:
                return "ok", getattr(ctl, name)(*args, **kwargs)
        return "error", InstrumentError(f"the Z loop's process has no {target}.{name}")
    except BaseException as exc:  # noqa: BLE001 - raised again in the parent
        return "error", _portable(exc)


# ============================================================== parent side
class _Host:
    """The parent's handle of one host process."""

    def __init__(self, spec: dict, clock) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child_conn = ctx.Pipe()
        self._log_queue = ctx.Queue()
        level = logging.getLogger("afm_lab").getEffectiveLevel()
        self._proc = ctx.Process(target=host_main, name=HOST_NAME, daemon=True,
                                 args=(child_conn, spec, clock.origin_perf_s, os.getpid(), self._log_queue, level))
        self._proc.start()
        child_conn.close()
        self._log_thread = threading.Thread(target=self._relay_log, name="zloop-log", daemon=True)
        self._log_thread.start()
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._dead: str | None = None
        with self._lock:
            status, value = self._answer(START_TIMEOUT_S, "start")
        if status == "error":
            self._proc.join(2.0)
            raise value
        self.pid = int(value)

    @property
    def alive(self) -> bool:
        return self._dead is None and self._proc.is_alive()

    def _relay_log(self) -> None:
        """The host's log records, handled by this process's loggers in order."""
        while True:
            try:
                record = self._log_queue.get()
            except (EOFError, OSError, ValueError):
                return
            if record is None:
                return
            logging.getLogger(record.name).handle(record)

    def new_id(self) -> int:
        return next(self._ids)

    def _answer(self, timeout_s: float, what: str) -> tuple:
        try:
            if not self._conn.poll(timeout_s):
                self._kill(f"did not answer {what} within {timeout_s:g} s")
            return self._conn.recv()
        except (EOFError, OSError, BrokenPipeError):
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
        host is dead or silent."""
        with self._lock:
            if self._dead is not None:
                raise LoopProcessError(self._dead)
            try:
                self._conn.send((loop_id, target, name, args, kwargs))
            except (OSError, BrokenPipeError):
                self._kill(f"ended (exit code {self._proc.exitcode})")
            status, value = self._answer(timeout_s, f"{target}.{name}")
        if status == "error":
            raise value
        return value

    def close(self, timeout_s: float = 5.0) -> None:
        """Halt its loops and end the process (killed if it does not end in time)."""
        with self._lock:
            if self._dead is None:
                try:
                    self._conn.send("close")
                    if self._conn.poll(timeout_s):
                        self._conn.recv()
                except (EOFError, OSError, BrokenPipeError):
                    pass
                self._dead = "the Z loop's process was closed"
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)
        try:
            self._conn.close()
        except OSError:
            pass
        try:
            self._log_queue.put(None)  # ends the relay after the host's last records
        except (OSError, ValueError):
            pass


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
    if clock is None or getattr(clock, "is_virtual", True) or not hasattr(clock, "origin_perf_s"):
        return False
    return type(rig.daq).__name__ in ("SimDaq", "VisaDaq")


def host_for(rig) -> _Host:
    """The host process of ``rig`` (started now if it has none or it died). Raises
    ``InputError`` for a rig without support (``supported``), ``LoopProcessError`` or
    what opening the DAQ in the child raised."""
    from afm_lab.errors import InputError
    from afm_lab.instruments.daq_process import process_spec

    with _HOSTS_LOCK:
        entry = _HOSTS.get(id(rig))
        if entry is not None and entry[0] is rig and entry[1].alive:
            return entry[1]
        spec = process_spec(rig) if supported(rig) else None
        if spec is None:
            raise InputError("loop_host", "process", "a wall-clock rig with the simulated or a VISA DAQ",
                             f"the {type(rig.daq).__name__} runs its loop in this process")
        host = _Host(spec, rig.clock)
        _HOSTS[id(rig)] = (rig, host)
        closers = getattr(rig, "closers", None)
        if closers is not None and close_host not in closers:
            closers.append(close_host)  # Rig.close ends it first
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

    def __init__(self, host: _Host, loop_id: int) -> None:
        self._host = host
        self._id = loop_id

    def __getattr__(self, name: str):
        if name in _CTL_PROPS:
            return self._host.call(self._id, "controller", name)
        if name in _CTL_CALLS:
            return lambda *args, **kwargs: self._host.call(self._id, "controller", name, *args, **kwargs)
        raise AttributeError(name)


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
        self.controller = RemoteController(self._host, self._id)
        self.process_pid = self._host.pid

    def _call(self, name: str, *args, **kwargs):
        return self._host.call(self._id, "loop", name, *args, **kwargs)

    # -- engine: in the host -------------------------------------------------------
    def _start_ticks(self, enabled: bool) -> None:
        self._call("start", enabled)

    def _end_ticks(self, timeout_s: float) -> None:
        try:
            self._call("halt", timeout_s, timeout_s=CALL_TIMEOUT_S + timeout_s)
        except LoopProcessError as exc:  # a dead host ticks no more; say so once
            log.error("Z loop: %s; the DAQ holds what it was last given", exc)

    def _cancel_ticks(self) -> None:
        try:
            self._call("cancel_ticks")
        except LoopProcessError:
            pass

    def _raise_fault(self) -> None:
        self._call("raise_fault")

    def set_controller(self, controller) -> None:
        self._call("set_controller", controller)

    @property
    def running(self) -> bool:
        try:
            return bool(self._call("running"))
        except LoopProcessError:
            return False

    @property
    def ticks(self) -> int:
        return int(self._call("ticks"))

    @property
    def fault(self) -> str | None:
        try:
            return self._call("fault")
        except LoopProcessError as exc:
            return f"LoopProcessError: {exc}"

    @property
    def fault_info(self) -> dict | None:
        try:
            return self._call("fault_info")
        except LoopProcessError as exc:
            return {"type": "LoopProcessError", "message": str(exc), "tick": None, "t_s": None}

    def saturation(self) -> dict:
        return self._call("saturation")

    def status(self) -> dict:
        return self._call("status")

    def health(self) -> dict:
        return self._call("health")

    def history(self, last_n: int | None = None):
        return self._call("history", last_n)

    def report(self) -> ZLoopReport:
        return self._call("report")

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
