"""Real time under load: the engaged 30 ms Z loop and the GUI event loop while the GUI
acquires, analyses, plots and simulates, with one extra CPU-bound process beside it.

What runs, in this order (all in this process but the burner):

1. one extra CPU-bound process (a pure-Python busy loop at normal priority), started
   here and terminated in a ``finally`` (also on Ctrl-C; it also ends by itself when
   this process is gone);
2. the main window offscreen on the virtual AFM, wall clock (``Session.open("sim")``);
3. engage: the operator's path in the Experiments panel: "Approach" chosen, the
   hand-over shortened to ``--handover-s``, Start clicked; the approach engages the tip
   and hands over to its Z loop, which becomes the session's loop (the Z panel's);
4. for ``--duration-s`` (default 300 s), through the panels' own actions
   (``benchmarks/_gui_load.py``): back-to-back 4 M-sample acquisitions, each analysed and
   plotted by the Acquisition panel; a drive sweep in the Drive panel (re-planned and
   replayed when it ends); a simulation study (restarted when it ends); a 5 ms QTimer
   probes the event loop's lateness;
5. STOP clicked on the safety bar, timed until the rig is held (drive off, the loop
   stopped with its controller held; seen by a watcher thread, so the time is right
   even when the click keeps the GUI thread longer, which is printed as well); when the
   rig's safe state is ``withdraw`` the time until the withdraw is done too.

Loop figures come from the loop's own history over the measured window (4): ``ticks``,
``overruns`` (ticks that started more than a period late), the p99 and max of
|period - 30 ms| in ms. GUI figures: the probe's lateness p99 (``gui_latency_p99_ms``)
and max (``gui_block_max_ms``). Targets (normal priority, no ``--realtime-priority``):
0 overruns, p99 |period - 30 ms| < 2 ms, max < 10 ms, event-loop lateness p99 < 50 ms,
no block > 200 ms, STOP held within ``SAFETY.stop_deadline_s``.

Beside the window run bare processes on the same 30 ms grid
(``benchmarks/_bare_probe.py``): a plain one, and one with the loop host's scheduling
requests (its session, the host's slice, no spin, its pre-wake, one waiting thread per
CPU), the floor for the loop's figures on this machine under this load, the same with one
waiting thread (what the spread over the CPUs buys), and (where permitted) one at ``SCHED_FIFO``:
what the machine itself leaves any process (hypervisor, kernel); the loop's ticks more than 5 ms late are
counted, and how many of them that probe also woke late within 30 ms of (the whole
machine stalled), and how many had the hypervisor take CPU time from the virtual
machine close by (``benchmarks/_steal_probe.py`` samples ``/proc/stat`` every 5 ms).
``steal_s``: CPU time the hypervisor took from the virtual machine during the window.

``--sched-trace`` (root, Linux tracefs) records the kernel's scheduler events during the
window and says, for the loop's thread (the host's most-woken one: with one waiting
thread per CPU, ``loop_process.HOST_SPREAD``, one of them, which ticks only when it
is the first awake), how often it waited for a CPU while runnable,
how often it was moved to another CPU, and when the whole machine stood still (no event
on any CPU: the hypervisor), set beside the loop's late ticks
(``benchmarks/_sched_trace.py``; JSON key ``sched_trace``).

``--with-cli-s N`` then runs ``afm-lab zloop --clock wall --duration-s N --json`` in a
subprocess, the burner still running, and prints its period and overrun figures.

Figures are printed line by line with their targets and PASS/FAIL; the last line is one
JSON object: ``ticks``, ``overruns``, ``period_p99_error_ms``, ``period_max_error_ms``,
``gui_latency_p99_ms``, ``gui_block_max_ms``, ``stop_to_safe_ms``, then extra keys.
Exit status 1 when a target is missed (or the approach did not engage).

    .venv/bin/python benchmarks/bench_realtime.py [--duration-s 300] [--with-cli-s 60]
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import _sched_trace as sched_trace  # noqa: E402
from _gui_load import Gui, Load, Probe, lateness_stats, start_burner, stop_burner  # noqa: E402

TARGETS = {  # key: (limit, how it is compared)
    "overruns": (0, "=="),
    "period_p99_error_ms": (2.0, "<"),
    "period_max_error_ms": (10.0, "<"),
    "gui_latency_p99_ms": (50.0, "<"),
    "gui_block_max_ms": (200.0, "<="),
}
KEYS = ("ticks", "overruns", "period_p99_error_ms", "period_max_error_ms", "gui_latency_p99_ms",
        "gui_block_max_ms", "stop_to_safe_ms")
#: Closing the window after an interrupt longer than this (s) dumps every thread's stack.
CLOSE_WATCHDOG_S = 60.0
#: How often the plant's lag behind the wall clock is sampled during the window (s).
LAG_EVERY_S = 0.1


def loop_figures(loop, t_from_s: float, t_to_s: float) -> dict:
    """Ticks, overruns and |period - period_s| p99 / max (ms) of ``loop``'s history for the
    ticks that started in [t_from_s, t_to_s) (rig clock seconds)."""
    h = loop.history()
    sel = (h["t_s"] >= t_from_s) & (h["t_s"] < t_to_s)
    periods = h["period_s"][sel]
    periods = periods[np.isfinite(periods)]
    err_ms = np.abs(periods - loop.period_s) * 1e3
    jitter_ms = h["jitter_s"][sel] * 1e3
    return {
        "ticks": int(np.count_nonzero(sel)),
        "overruns": int(np.count_nonzero(h["overrun"][sel])),
        "period_p99_error_ms": float(np.percentile(err_ms, 99)) if err_ms.size else math.nan,
        "period_max_error_ms": float(err_ms.max()) if err_ms.size else math.nan,
        "period_mean_ms": float(periods.mean() * 1e3) if periods.size else math.nan,
        "jitter_p99_ms": float(np.percentile(jitter_ms, 99)) if jitter_ms.size else math.nan,
        "compute_max_ms": float(h["compute_s"][sel].max() * 1e3) if np.any(sel) else math.nan,
        "compute_p99_ms": float(np.percentile(h["compute_s"][sel], 99) * 1e3) if np.any(sel) else math.nan,
        "expected_ticks": int(round((t_to_s - t_from_s) / loop.period_s)),
    }


#: A late tick counts as beside the hypervisor's steal when a 5 ms sample that saw steal
#: grow is this close (s; the counter's resolution is 10 ms).
STEAL_WITHIN_S = 0.025


#: A loop tick that started more than this late (s) is a late tick in the figures below.
LATE_TICK_S = 0.005


def late_tick_mask(history: dict, t_from_s: float, t_to_s: float, late_s: float = LATE_TICK_S) -> np.ndarray:
    """Which of a loop's ``history()`` ticks fall in the window and started more than
    ``late_s`` late."""
    return (history["t_s"] >= t_from_s) & (history["t_s"] < t_to_s) & (history["jitter_s"] > late_s)


def late_together(loop, origin_perf_s: float, t_from_s: float, t_to_s: float, other_late_perf_s,
                  late_s: float = LATE_TICK_S,
                  within_s: float = 0.030) -> tuple[int, int | None]:
    """(ticks of ``loop`` in the window that started more than ``late_s`` late, how many
    of them another process also woke late within ``within_s`` of: ``other_late_perf_s``,
    ``perf_counter`` times): late together means the whole machine stalled."""
    h = loop.history()
    sel = late_tick_mask(h, t_from_s, t_to_s, late_s)
    if other_late_perf_s is None:
        return int(np.count_nonzero(sel)), None
    starts = h["t_s"][sel] + origin_perf_s
    other = np.asarray(sorted(other_late_perf_s), dtype=float)
    together = sum(1 for t in starts if other.size and np.min(np.abs(other - t)) < within_s)
    return int(starts.size), int(together)


def overrun_causes(loop, t_from_s: float, t_to_s: float) -> dict:
    """Splits the window's overruns: ``after_long_tick`` (the previous tick computed for
    more than a period: its DAQ calls waited, e.g. on the plant lock) and ``late_wakeup``
    (the previous tick was short: the loop thread woke late, GIL or CPU)."""
    h = loop.history()
    sel = np.flatnonzero((h["t_s"] >= t_from_s) & (h["t_s"] < t_to_s) & h["overrun"])
    long_prev = [i for i in sel if i > 0 and h["compute_s"][i - 1] > loop.period_s]
    return {"after_long_tick": len(long_prev), "late_wakeup": int(sel.size - len(long_prev))}


#: Frames of a thread that is waiting (not a GIL holder): left out of the GIL probe's list.
_WAITING_FILES = {"threading.py", "queue.py", "selectors.py", "thread.py"}
_WAITING_FUNCS = {"run_for", "wait_until", "acquire", "wait", "_recv", "_recv_bytes", "poll", "select"}


def _schedstat(tid: int) -> tuple[int, ...]:
    """(ns on a CPU, ns runnable but waiting for one, time slices) of thread ``tid``
    (Linux ``/proc/self/task/<tid>/schedstat``); () elsewhere."""
    try:
        with open(f"/proc/self/task/{tid}/schedstat") as f:
            return tuple(int(v) for v in f.read().split())
    except (OSError, ValueError):
        return ()


def _steal_s() -> float:
    """CPU time the hypervisor took from this virtual machine's CPUs so far, summed over
    them (s; ``steal`` of ``/proc/stat``); NaN where not known."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return math.nan


class GilProbe:
    """A thread that sleeps 1 ms in a loop; when it wakes more than ``late_ms`` late,
    something held the GIL (or the CPU): it records where every other thread that is not
    waiting is at that moment (a GIL holder has just let go), weighted by the lateness
    (``--diagnose``)."""

    def __init__(self, gui_probe: Probe | None = None, late_ms: float = 10.0, gui_block_ms: float = 100.0) -> None:
        import threading

        self.late_s = late_ms * 1e-3
        self.gui_probe = gui_probe
        self.gui_block_s = gui_block_ms * 1e-3
        self.blame: dict[str, float] = {}
        #: Where the GUI thread was while its event loop had not run for ``gui_block_ms``.
        self.gui_blame: dict[str, float] = {}
        self.worst_s = 0.0
        #: The GUI thread's blocks longer than ``gui_block_ms``: (start s after the
        #: probe began, length s, {stack of the GUI thread: samples}, {other busy threads: samples}).
        self.episodes: list[tuple] = []
        self._t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gil-probe", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import threading
        import traceback

        me = threading.get_ident()
        names = {}
        main = threading.main_thread().ident
        episode = None
        main_tid = threading.main_thread().native_id
        while not self._stop.is_set():
            t0 = time.perf_counter()
            time.sleep(0.001)
            t1 = time.perf_counter()
            late = t1 - t0 - 0.001
            blocked = self.gui_probe is not None and t1 - self.gui_probe.last_tick_s > self.gui_block_s
            if blocked:
                frames = sys._current_frames()
                if any(ident not in names for ident in frames):
                    names = {t.ident: t.name for t in threading.enumerate()}
                frame = frames.get(main)
                if frame is not None:
                    stack = traceback.extract_stack(frame, limit=3)
                    where = " < ".join(f"{os.path.basename(f.filename)}:{f.lineno} {f.name}" for f in stack[::-1])
                    self.gui_blame[where] = self.gui_blame.get(where, 0.0) + (t1 - t0)
                    if episode is None:
                        episode = (self.gui_probe.last_tick_s - self._t0, {}, {}, _schedstat(main_tid))
                    deep = traceback.extract_stack(frame, limit=8)
                    key = " < ".join(f"{os.path.basename(f.filename)}:{f.lineno} {f.name}" for f in deep[::-1])
                    episode[1][key] = episode[1].get(key, 0) + 1
                    for ident, other in frames.items():
                        if ident in (me, main):
                            continue
                        top = traceback.extract_stack(other, limit=1)[-1]
                        if os.path.basename(top.filename) in _WAITING_FILES or top.name in _WAITING_FUNCS:
                            continue
                        name = names.get(ident, ident)
                        k = f"{name}: {os.path.basename(top.filename)}:{top.lineno} {top.name}"
                        episode[2][k] = episode[2].get(k, 0) + 1
            elif episode is not None:
                length = self.gui_probe.last_tick_s - self._t0 - episode[0]
                now = _schedstat(main_tid)
                spent = tuple(b - a for a, b in zip(episode[3], now)) if episode[3] and now else ()
                self.episodes.append((episode[0], length, episode[1], episode[2], spent))
                episode = None
            if late < self.late_s:
                continue
            self.worst_s = max(self.worst_s, late)
            frames = sys._current_frames()
            if any(ident not in names for ident in frames):
                names = {t.ident: t.name for t in threading.enumerate()}
            for ident, frame in frames.items():
                if ident == me:
                    continue
                top = traceback.extract_stack(frame, limit=1)[-1]
                if os.path.basename(top.filename) in _WAITING_FILES or top.name in _WAITING_FUNCS:
                    continue  # a thread that waits does not hold the GIL
                where = f"{names.get(ident, ident)}: {os.path.basename(top.filename)}:{top.lineno} {top.name}"
                self.blame[where] = self.blame.get(where, 0.0) + late

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)

    def report(self, n: int = 10) -> None:
        print(f"GIL/CPU probe: worst wake-up {1e3 * self.worst_s:.0f} ms late; where the other busy threads were "
              f"when it woke (GIL holders, or CPU competitors when inside a nogil kernel; seconds of lateness, "
              f"top {n}):")
        for where, late in sorted(self.blame.items(), key=lambda kv: -kv[1])[:n]:
            print(f"  {late:7.2f} s  {where}")
        if self.gui_probe is not None:
            print(f"GUI thread while its event loop stood still for more than {1e3 * self.gui_block_s:.0f} ms "
                  f"(seconds, innermost frame first, top {n}):")
            for where, secs in sorted(self.gui_blame.items(), key=lambda kv: -kv[1])[:n]:
                print(f"  {secs:7.2f} s  {where}")
            worst = sorted(self.episodes, key=lambda e: -e[1])[:5]
            print(f"GUI blocks: {len(self.episodes)} longer than {1e3 * self.gui_block_s:.0f} ms; the longest "
                  f"(start s, length ms; the GUI thread's stacks, then other busy threads, by samples):")
            for start, length, gui_stacks, others, spent in worst:
                sched = (f" (GUI thread on a CPU {spent[0] * 1e-6:.0f} ms, waiting for one {spent[1] * 1e-6:.0f} ms, "
                         f"asleep (GIL, I/O) the rest)" if spent else "")
                print(f"  at {start:8.2f} s: {1e3 * length:6.0f} ms{sched}")
                for key, count in sorted(gui_stacks.items(), key=lambda kv: -kv[1])[:3]:
                    print(f"      GUI {count:4d}x {key}")
                for key, count in sorted(others.items(), key=lambda kv: -kv[1])[:4]:
                    print(f"      bg  {count:4d}x {key}")


def engage(gui: Gui, probe: Probe, handover_s: float, timeout_s: float) -> tuple[object | None, float, str]:
    """Run the approach from the Experiments panel as an operator (Start clicked);
    returns (the session's Z loop or None, seconds it took, a message)."""
    from PySide6.QtCore import Qt
    from PySide6.QtTest import QTest

    exp = gui.window.show_panel("experiments")
    exp.choice.setCurrentIndex(exp.choice.findData("approach"))
    exp.set_params("approach", handover_s=handover_s)
    if not exp.start_button.isEnabled():
        return None, 0.0, f"approach refused: {exp.form_error.text()}"
    t0 = time.perf_counter()
    QTest.mouseClick(exp.start_button, Qt.LeftButton)
    if exp.job is None:
        return None, 0.0, "approach did not start"
    done = probe.wait_until(lambda: not exp.job.is_running(), timeout_s, step_s=0.2)
    took = time.perf_counter() - t0
    if not done:
        return None, took, f"approach still running after {timeout_s:g} s"
    res = exp.result
    if res is None or not getattr(res, "engaged", False):
        why = getattr(res, "message", "") if res is not None else str(exp.job.error)
        return None, took, f"approach did not engage: {why}"
    loop = gui.session.zloop
    if loop is None or not loop.running:
        return None, took, "approach engaged but no Z loop is running"
    return loop, took, "engaged"


def press_stop(gui: Gui, probe: Probe, loop, timeout_s: float = 30.0) -> dict:
    """Click STOP on the safety bar. ``stop_to_safe_ms``: until the drive is off and the
    loop stopped with its controller held, seen by a watcher thread (so a GUI thread
    stuck in the click does not hide when the rig got there); ``stop_click_ms``: how long
    the click kept the GUI thread; for the ``withdraw`` safe state
    ``stop_to_withdrawn_ms``: until the safety lane's withdraw is done."""
    import threading

    from PySide6.QtCore import Qt
    from PySide6.QtTest import QTest

    rig = gui.session.rig
    bar = gui.window.safety

    def held() -> bool:
        return (not rig.generator.is_running()) and (not loop.running) and not loop.controller.enabled

    reached: list[float] = []
    quit_watch = threading.Event()

    def watch() -> None:
        while not quit_watch.is_set():
            if held():
                reached.append(time.perf_counter())
                return
            time.sleep(0.0005)

    watcher = threading.Thread(target=watch, name="stop-watch", daemon=True)
    out: dict = {}
    t0 = time.perf_counter()
    watcher.start()
    QTest.mouseClick(bar.stop_button, Qt.LeftButton)
    out["stop_click_ms"] = (time.perf_counter() - t0) * 1e3
    watcher.join(timeout_s)
    quit_watch.set()
    out["stop_to_safe_ms"] = (reached[0] - t0) * 1e3 if reached else math.nan
    if rig.safe_state == "withdraw":
        job = bar.withdraw_job
        ok = probe.wait_until(lambda: job is None or not job.is_running(), timeout_s, step_s=0.01)
        out["stop_to_withdrawn_ms"] = (time.perf_counter() - t0) * 1e3 if ok else math.nan
    out["safe_state"] = rig.safe_state
    return out


def run_cli(seconds: float) -> dict:
    """``afm-lab zloop --clock wall --duration-s N --json`` in a subprocess; its JSON
    (``{}`` and a message printed when it fails)."""
    cmd = [sys.executable, "-m", "afm_lab", "zloop", "--clock", "wall", "--duration-s", f"{seconds:g}", "--json"]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 120)
    except subprocess.TimeoutExpired:
        print(f"cli zloop: no answer within {seconds + 120:g} s")
        return {}
    lines = [ln for ln in done.stdout.splitlines() if ln.strip().startswith("{")]
    if done.returncode not in (0, 1) or not lines:
        print(f"cli zloop: exit {done.returncode}: {done.stderr.strip()[-300:]}")
        return {}
    return json.loads(lines[-1])


def print_cli(res: dict) -> None:
    """The CLI run's period and overrun keys (the error keys when it has them, else the
    period p99 it always reports)."""
    if not res:
        return
    p99_err = res.get("period_p99_error_ms")
    max_err = res.get("period_max_error_ms")
    if p99_err is None and res.get("period_p99_s") is not None:
        p99_err = abs(res["period_p99_s"] - 0.030) * 1e3
        how = " (from period_p99_s: |p99 period - 30 ms|)"
    else:
        how = ""
    print(f"cli zloop: {res.get('periods')} ticks, {res.get('overruns')} overruns, period mean "
          f"{1e3 * res.get('period_mean_s', math.nan):.3f} ms, p99 |period - 30 ms| "
          f"{p99_err if p99_err is not None else math.nan:.3f} ms{how}"
          + (f", max {max_err:.3f} ms" if max_err is not None else ""))


def _finite(value):
    """NaN as null (the JSON line stays standard JSON)."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def check(key: str, value: float) -> bool:
    limit, op = TARGETS[key]
    if not math.isfinite(value):
        return False
    return {"==": value == limit, "<": value < limit, "<=": value <= limit}[op]


def _ms(value) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=300.0, help="length of the measured window (s)")
    ap.add_argument("--with-cli-s", type=float, default=None,
                    help="then run `afm-lab zloop --clock wall` this long beside the burner (s)")
    ap.add_argument("--handover-s", type=float, default=2.0, help="the approach's hand-over time (s)")
    ap.add_argument("--approach-timeout-s", type=float, default=600.0, help="give up engaging after this (s)")
    ap.add_argument("--no-burner", action="store_true", help="without the extra CPU-bound process")
    ap.add_argument("--profile-gui", action="store_true",
                    help="profile the GUI thread's Python work during the window (cProfile; slows it)")
    ap.add_argument("--sched-trace", action="store_true",
                    help="record the kernel's scheduler events during the window (tracefs, root) and say why the "
                         "loop thread's wake-ups waited (benchmarks/_sched_trace.py)")
    ap.add_argument("--diagnose", action="store_true",
                    help="also run a 1 ms GIL/CPU probe thread and print where the other threads were when it woke late")
    args = ap.parse_args()
    if not (math.isfinite(args.duration_s) and args.duration_s > 0):
        ap.error(f"--duration-s must be > 0, not {args.duration_s}")

    from afm_lab.config.limits import SAFETY

    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1: every thread's stack on stderr
    # Until the probe takes over Ctrl-C / SIGTERM (then they quit the event loop first).
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    lifetime_s = args.approach_timeout_s + args.duration_s + (args.with_cli_s or 0.0) + 300.0
    burner = None
    gui = None
    gil = None
    profiler = None
    tracing = None
    out: dict = {}
    cli: dict = {}
    bares: dict = {}
    try:
        burner = None if args.no_burner else start_burner(lifetime_s)
        gui = Gui(prefix="afm-bench-rt-")
        if not gui.ok:
            print(f"cannot open the virtual AFM: {gui.message}")
            return 1
        probe = Probe()
        probe.run_for(0.5)  # first paints
        loop, approach_s, message = engage(gui, probe, args.handover_s, args.approach_timeout_s)
        print(f"approach (Experiments panel, Start clicked): {message} in {approach_s:.1f} s")
        if loop is None:
            print(json.dumps({k: None for k in KEYS} | {"approach_s": approach_s, "engaged": False}))
            return 1
        rig = gui.session.rig
        load = Load(gui.window)
        gil = GilProbe(probe) if args.diagnose else None
        load.start()
        # Bare processes on the same 30 ms grid, beside the same load: a plain one, and
        # one with the loop host's scheduling requests (the floor for the loop's figures).
        bare_script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_bare_probe.py")
        bares = {kind: subprocess.Popen([sys.executable, bare_script, f"{args.duration_s:g}", kind],
                                        stdout=subprocess.PIPE, text=True) for kind in ("plain", "host", "single", "fifo")}
        # When the hypervisor took CPU time from this VM, to set beside the late ticks.
        bares["steal"] = subprocess.Popen([sys.executable, bare_script.replace("_bare_probe", "_steal_probe"),
                                           f"{args.duration_s:g}"], stdout=subprocess.PIPE, text=True)
        lags: list[float] = []
        tracing, trace_refused = sched_trace.start() if args.sched_trace else (None, "")
        t_from = rig.clock.now()
        gui_sched_from = _schedstat(threading.main_thread().native_id)
        steal_from = _steal_s()
        if args.profile_gui:
            import cProfile

            profiler = cProfile.Profile()
            profiler.enable()  # this thread only: the GUI thread's Python work
        late_parts = []
        end = time.perf_counter() + args.duration_s
        while time.perf_counter() < end:
            late_parts.append(probe.run_for(min(LAG_EVERY_S, max(end - time.perf_counter(), 0.001))))
            lags.append(rig.clock.now() - getattr(rig.plant, "time_s", rig.clock.now()))
        t_to = rig.clock.now()
        started_trace, tracing = tracing, None  # stopped once, also if stopping fails
        trace_text = started_trace.stop() if started_trace is not None else None
        if profiler is not None:
            profiler.disable()
        gui_sched = [b - a for a, b in zip(gui_sched_from, _schedstat(threading.main_thread().native_id))]
        steal_s = _steal_s() - steal_from
        load.stop()
        bare_outs = {}
        for kind, bare in bares.items():
            try:
                bare_outs[kind] = json.loads(bare.communicate(timeout=30)[0])
            except (subprocess.TimeoutExpired, ValueError):
                bare.kill()
                bare_outs[kind] = {}
        late = np.concatenate(late_parts) if late_parts else np.zeros(0)
        gui_stats = lateness_stats(late)
        if gil is not None:
            gil.stop()
        figs = loop_figures(loop, t_from, t_to)
        causes = overrun_causes(loop, t_from, t_to)
        origin = getattr(rig.clock, "origin_perf_s", None)
        late_ticks, late_with_probe = (late_together(loop, origin, t_from, t_to,
                                                     bare_outs["host"].get("late_perf_s"))
                                       if origin is not None else (None, None))
        steal_events = bare_outs["steal"].get("events")
        _, late_with_steal = (late_together(loop, origin, t_from, t_to, [e[0] for e in steal_events],
                                            within_s=STEAL_WITHIN_S)
                              if origin is not None and steal_events is not None else (None, None))
        sched = None
        if args.sched_trace:
            host_tids = sched_trace.threads_of(loop.process_pid) if hasattr(loop, "process_pid") else []
            loop_tid = sched_trace.most_woken(trace_text, host_tids) if trace_text is not None else None
            if trace_text is None or loop_tid is None or origin is None:
                sched = {"refused": trace_refused or "the loop's thread is not in a process of its own"}
            else:
                h = loop.history()
                sel = late_tick_mask(h, t_from, t_to)
                starts = h["t_s"][sel] + origin
                sched = sched_trace.analyse(trace_text, loop_tid, origin + t_from, origin + t_to,
                                            list(zip(starts - h["jitter_s"][sel], starts)))
        loop_status = loop.status()
        stop = press_stop(gui, probe, loop)
        probe.stop()
        out = {
            "ticks": figs["ticks"],
            "overruns": figs["overruns"],
            "period_p99_error_ms": figs["period_p99_error_ms"],
            "period_max_error_ms": figs["period_max_error_ms"],
            "gui_latency_p99_ms": gui_stats["p99"],
            "gui_block_max_ms": gui_stats["max"],
            "stop_to_safe_ms": stop["stop_to_safe_ms"],
            "stop_click_ms": stop["stop_click_ms"],
            "stop_to_withdrawn_ms": stop.get("stop_to_withdrawn_ms"),
            "safe_state": stop["safe_state"],
            "expected_ticks": figs["expected_ticks"],
            "period_mean_ms": figs["period_mean_ms"],
            "jitter_p99_ms": figs["jitter_p99_ms"],
            "compute_max_ms": figs["compute_max_ms"],
            "compute_p99_ms": figs["compute_p99_ms"],
            "loop_fault": loop_status["fault"],
            "loop_host": "process" if hasattr(loop, "process_pid") else "thread",
            "bare_probe_period_p99_error_ms": bare_outs["plain"].get("period_p99_error_ms"),
            "bare_probe_period_max_error_ms": bare_outs["plain"].get("period_max_error_ms"),
            "host_probe_period_p99_error_ms": bare_outs["host"].get("period_p99_error_ms"),
            "host_probe_period_max_error_ms": bare_outs["host"].get("period_max_error_ms"),
            "fifo_probe_period_p99_error_ms": bare_outs["fifo"].get("period_p99_error_ms"),
            "fifo_probe_period_max_error_ms": bare_outs["fifo"].get("period_max_error_ms"),
            "single_probe_period_p99_error_ms": bare_outs["single"].get("period_p99_error_ms"),
            "single_probe_period_max_error_ms": bare_outs["single"].get("period_max_error_ms"),
            "loop_late_ticks": late_ticks,
            "loop_late_with_host_probe_late": late_with_probe,
            "loop_late_with_steal": late_with_steal,
            "steal_events": len(steal_events) if steal_events is not None else None,
            "overruns_after_long_tick": causes["after_long_tick"],
            "overruns_late_wakeup": causes["late_wakeup"],
            "plant_lag_max_s": max(lags) if lags else math.nan,
            "gui_thread_cpu_s": gui_sched[0] * 1e-9 if gui_sched else math.nan,
            "gui_thread_runqueue_s": gui_sched[1] * 1e-9 if gui_sched else math.nan,
            "records": load.counts["records"],
            "sweeps": load.counts["sweeps"],
            "studies": load.counts["studies"],
            "approach_s": approach_s,
            "duration_s": args.duration_s,
            "burner": burner is not None,
            "load_average": os.getloadavg()[0],
            "steal_s": steal_s,
            "cpus": os.cpu_count(),
        }
        if sched is not None:
            out["sched_trace"] = sched
        gui.close()
        gui = None
        if args.with_cli_s:
            cli = run_cli(args.with_cli_s)
            out["cli"] = {k: cli.get(k) for k in ("periods", "overruns", "period_mean_s", "period_p99_s",
                                                  "period_p99_error_ms", "period_max_error_ms")} if cli else None
    except KeyboardInterrupt:
        print("interrupted")
        return 130
    finally:
        if tracing is not None:  # interrupted inside the window: tracefs back as it was, first
            try:
                tracing.stop()
            except OSError as exc:
                print(f"tracefs not put back: {exc}")
        if gui is not None:
            # Closing runs the safe order (jobs unwound, withdraw): say where it hangs, if it does.
            faulthandler.dump_traceback_later(CLOSE_WATCHDOG_S)
            try:
                gui.close()
            finally:
                faulthandler.cancel_dump_traceback_later()
        stop_burner(burner)
        for bare in bares.values():  # killed on every exit (a probe in a session of its own misses Ctrl-C)
            if bare.poll() is None:
                bare.kill()
                bare.wait()

    ok = True
    print(f"load: {out['records']} records x 4 M samples, {out['sweeps']} sweeps, {out['studies']} studies in "
          f"{args.duration_s:g} s; burner {'on' if out['burner'] else 'off'}; load average "
          f"{out['load_average']:.2f} on {out['cpus']} cores; plant lag max {out['plant_lag_max_s']:.2f} s; "
          f"CPU time taken by the hypervisor (steal) {out['steal_s']:.2f} s")
    print(f"ticks: {out['ticks']} (expected {out['expected_ticks']}), period mean {out['period_mean_ms']:.3f} ms, "
          f"jitter p99 {out['jitter_p99_ms']:.2f} ms, compute (read to write) p99 {out['compute_p99_ms']:.2f} ms, max {out['compute_max_ms']:.1f} ms, "
          f"fault {out['loop_fault']}")
    print(f"Z loop ticking in {'its own process' if out['loop_host'] == 'process' else 'a thread of the GUI'}; "
          f"bare processes on the same grid beside the same load, p99 / max |period - 30 ms|: plain "
          f"{_ms(out['bare_probe_period_p99_error_ms'])} / {_ms(out['bare_probe_period_max_error_ms'])} ms, "
          f"with the host's scheduling requests (the floor for the loop) "
          f"{_ms(out['host_probe_period_p99_error_ms'])} / {_ms(out['host_probe_period_max_error_ms'])} ms, "
          f"the same with one waiting thread instead of one per CPU "
          f"{_ms(out['single_probe_period_p99_error_ms'])} / {_ms(out['single_probe_period_max_error_ms'])} ms, "
          f"at SCHED_FIFO where permitted (what the machine leaves any process) "
          f"{_ms(out['fifo_probe_period_p99_error_ms'])} / {_ms(out['fifo_probe_period_max_error_ms'])} ms")
    print(f"loop ticks more than 5 ms late: {out['loop_late_ticks']}, of which the host-like probe also woke more "
          f"than 5 ms late within 30 ms (the machine stalled): {out['loop_late_with_host_probe_late']}, "
          f"the hypervisor took CPU time within {STEAL_WITHIN_S * 1e3:g} ms: {out['loop_late_with_steal']} "
          f"(steal seen in {out['steal_events']} samples of 5 ms)")
    if "sched_trace" in out:
        st = out["sched_trace"]
        if "refused" in st:
            print(f"scheduler trace: not recorded: {st['refused']}")
        else:
            print(f"scheduler trace (loop thread): {st['wakes']} wake-ups, runnable but not on a CPU for more than "
                  f"1 ms {st['late_1ms']}, 5 ms {st['late_5ms']} (longest {st['wait_max_ms']:.1f} ms); placed on "
                  f"another CPU {st['migrated']} ({st['migrated_late_5ms']} of them waited > 5 ms); the whole machine "
                  f"stood still (no event on any CPU > {sched_trace.FREEZE_S * 1e3:g} ms) {st['freezes']} times, "
                  f"longest {st['freeze_max_ms']:.1f} ms, {st['freeze_total_ms']:.0f} ms in all; "
                  f"{st['late_5ms_in_freeze']} of the 5 ms waits overlapped one, and {st['late_ticks_in_freeze']} of the "
                  f"{st['late_ticks']} ticks more than {LATE_TICK_S * 1e3:g} ms late")
    print(f"overruns after a tick that computed longer than a period: {out['overruns_after_long_tick']}; "
          f"after an on-time tick (late wake-up): {out['overruns_late_wakeup']}")
    if gil is not None:
        gil.report()
    if profiler is not None:
        import pstats

        print("GUI thread's Python work during the window (cProfile, top 30 by own time, top 45 by cumulative time):")
        stats = pstats.Stats(profiler, stream=sys.stdout)
        stats.sort_stats("tottime").print_stats(30)
        stats.sort_stats("cumulative").print_stats(45)
    for key, unit in (("overruns", ""), ("period_p99_error_ms", " ms"), ("period_max_error_ms", " ms"),
                      ("gui_latency_p99_ms", " ms"), ("gui_block_max_ms", " ms")):
        good = check(key, out[key])
        ok &= good
        limit, op = TARGETS[key]
        print(f"{key}: {out[key]:.6g}{unit} ({'PASS' if good else 'FAIL'}: target {op} {limit:g}{unit})")
    stop_ok = math.isfinite(out["stop_to_safe_ms"]) and out["stop_to_safe_ms"] < SAFETY.stop_deadline_s * 1e3
    ok &= stop_ok and out["loop_fault"] is None
    print(f"stop_to_safe_ms: {out['stop_to_safe_ms']:.1f} ms ({'PASS' if stop_ok else 'FAIL'}: target < "
          f"{SAFETY.stop_deadline_s * 1e3:g} ms); the click held the GUI thread {out['stop_click_ms']:.0f} ms"
          + (f"; withdrawn after {out['stop_to_withdrawn_ms']:.0f} ms"
             if out.get("stop_to_withdrawn_ms") is not None else ""))
    if args.with_cli_s:
        print_cli(cli)
    ordered = {k: out[k] for k in KEYS} | {k: v for k, v in out.items() if k not in KEYS}
    print(json.dumps({k: _finite(v) for k, v in ordered.items()}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
