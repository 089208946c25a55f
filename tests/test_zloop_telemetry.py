"""Z-loop telemetry that scales and never floods: aggregated overrun lines, running
figures in ``health()``, percentiles over a bounded window, the new health keys."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from test_zcontrol_plant import make_rig

from afm_lab.config.limits import LAB
from afm_lab.zcontrol import ZController, ZLoop
from afm_lab.zcontrol import loop as loop_module

PERIOD = LAB.zloop_period_s
#: A short period so that a hundred overruns fit in well under a second of clock time.
FAST_PERIOD_S = 0.002
SLOW_READ_S = 0.005  # > 2 fast periods: the tick after a slow read starts > 1 period late

WINDOW_LINE = re.compile(r"Z loop: (\d+) overruns? in the last ([\d.]+) s \((\d+) deadlines? skipped\), "
                         r"worst ([\d.]+) ms late; (\d+) since start")
FINAL_LINE = re.compile(r"Z loop stopped: (\d+) overruns? in (\d+) ticks \(([\d.]+) s; (\d+) deadlines? "
                        r"skipped\), worst ([\d.]+) ms late")

OLD_HEALTH_KEYS = {"ticks", "period_mean_s", "period_p99_s", "jitter_p50_s", "jitter_p99_s", "jitter_max_s",
                   "overruns", "missed_ticks", "compute_mean_s", "compute_max_s", "thread_priority", "fault",
                   "saturation"}
NEW_HEALTH_KEYS = {"period_p99_error_ms", "period_max_error_ms", "overruns_recent", "last_overrun_s"}


def slow_reads(first: int, last: int, read_s: float = SLOW_READ_S):
    """An ``on_read`` that makes reads ``first..last`` (1-based) take ``read_s`` of clock time."""

    def on_read(plant):
        if first <= plant.reads <= last:
            plant.clock.advance(read_s)

    return on_read


def loop_lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "afm_lab.zcontrol"]


def test_a_hundred_overruns_within_a_second_give_two_lines_with_the_right_counts(caplog):
    rig = make_rig(on_read=slow_reads(101, 200))
    loop = ZLoop(rig, ZController.default(FAST_PERIOD_S))
    with caplog.at_level("WARNING", logger="afm_lab.zcontrol"):
        loop.run_for(3.0)
        h = loop.history()
        health = loop.health()
        loop.stop()
    overrun_t = h["t_s"][h["overrun"]]
    assert overrun_t.size == 100 and overrun_t[-1] - overrun_t[0] < 1.0  # the burst this test is about
    lines = loop_lines(caplog)
    assert len(lines) == 2
    window, final = WINDOW_LINE.fullmatch(lines[0]), FINAL_LINE.fullmatch(lines[1])
    assert window and final, lines
    worst_ms = 1e3 * h["jitter_s"][h["overrun"]].max()
    assert int(window[1]) == 100 and int(window[5]) == 100
    assert float(window[2]) == pytest.approx(1.0, abs=0.05)  # logged at the first tick after the interval
    assert int(window[3]) == health["missed_ticks"] > 0
    assert float(window[4]) == pytest.approx(worst_ms, abs=0.05)
    assert int(final[1]) == 100 and int(final[2]) == health["ticks"] and int(final[4]) == health["missed_ticks"]
    assert float(final[5]) == pytest.approx(worst_ms, abs=0.05)


def test_a_stop_inside_the_interval_gives_the_final_line_only(caplog):
    rig = make_rig(on_read=slow_reads(101, 200))
    loop = ZLoop(rig, ZController.default(FAST_PERIOD_S))
    with caplog.at_level("WARNING", logger="afm_lab.zcontrol"):
        loop.run_ticks(260)  # the burst and a few clean ticks, less than a second after its start
        assert loop_lines(caplog) == []
        rep = loop.stop()
        assert loop.stop() is rep  # a second stop logs nothing more
    lines = loop_lines(caplog)
    assert len(lines) == 1 and FINAL_LINE.fullmatch(lines[0])
    assert int(FINAL_LINE.fullmatch(lines[0])[1]) == rep.overruns == 100


def test_continuous_overruns_log_at_most_one_line_per_interval_and_the_counts_add_up(caplog):
    rig = make_rig(on_read=slow_reads(1, 10**9))  # every read slow: every tick but the first overruns
    loop = ZLoop(rig, ZController.default(FAST_PERIOD_S))
    duration_s = 5.5
    with caplog.at_level("WARNING", logger="afm_lab.zcontrol"):
        loop.run_for(duration_s)
        rep = loop.stop()
    lines = loop_lines(caplog)
    windows = [WINDOW_LINE.fullmatch(line) for line in lines[:-1]]
    assert all(windows) and FINAL_LINE.fullmatch(lines[-1])
    assert len(windows) <= duration_s / loop_module.OVERRUN_LOG_INTERVAL_S
    assert rep.overruns == rep.ticks - 1 > 500
    # Each line counts the overruns since the previous one; the last window is still open at the stop.
    logged = [int(w[1]) for w in windows]
    assert [int(w[5]) for w in windows] == list(np.cumsum(logged))
    assert 0 <= rep.overruns - sum(logged) < loop_module.OVERRUN_LOG_INTERVAL_S / SLOW_READ_S + 1
    assert sum(int(w[3]) for w in windows) <= rep.missed_ticks


def test_health_has_the_new_keys_and_agrees_with_the_report_and_the_history():
    rig = make_rig(on_read=slow_reads(20, 22, read_s=2.5 * PERIOD))  # three late ticks: overruns
    loop = ZLoop(rig)
    loop.run_ticks(300)
    health = loop.health()
    rep = loop.report()
    assert set(health) == OLD_HEALTH_KEYS | NEW_HEALTH_KEYS
    assert health["overruns"] == rep.overruns == 3 and health["missed_ticks"] == rep.missed_ticks
    for key in ("period_mean_s", "period_p99_s", "period_p99_error_ms", "period_max_error_ms", "jitter_p50_s",
                "jitter_p99_s", "jitter_max_s", "compute_mean_s", "compute_max_s"):
        assert health[key] == pytest.approx(getattr(rep, key), rel=1e-12, abs=1e-15), key
    h = loop.history()
    periods = np.diff(h["t_s"])
    errors_ms = 1e3 * np.abs(periods - PERIOD)
    assert health["period_mean_s"] == pytest.approx(periods.mean(), rel=1e-12)
    assert health["period_max_error_ms"] == pytest.approx(errors_ms.max(), rel=1e-12)
    assert health["period_max_error_ms"] > 1e3 * PERIOD  # an overrun's period is more than two periods
    assert health["period_p99_error_ms"] == pytest.approx(np.percentile(errors_ms, 99), rel=1e-9)
    assert health["jitter_p99_s"] == pytest.approx(np.percentile(h["jitter_s"], 99), rel=1e-9)
    assert health["jitter_max_s"] == pytest.approx(h["jitter_s"].max())
    assert health["compute_max_s"] == pytest.approx(h["compute_s"].max())
    last_overrun_t = h["t_s"][h["overrun"]][-1]
    assert health["last_overrun_s"] == pytest.approx(last_overrun_t - h["t_s"][0])
    # Recent: the three overruns are ~8 s old; 10 s of clock time later they are not.
    assert health["overruns_recent"] == 3
    loop.run_for(loop_module.OVERRUN_RECENT_S)
    assert loop.health()["overruns_recent"] == 0 and loop.health()["overruns"] == 3
    assert loop.health()["last_overrun_s"] == health["last_overrun_s"]


def test_health_before_any_tick_is_nan_and_none():
    loop = ZLoop(make_rig())
    health = loop.health()
    assert health["ticks"] == 0 and health["overruns"] == 0 and health["overruns_recent"] == 0
    assert health["last_overrun_s"] is None
    for key in ("period_mean_s", "period_p99_s", "period_p99_error_ms", "period_max_error_ms", "jitter_max_s",
                "compute_mean_s"):
        assert math.isnan(health[key]), key
    loop.run_ticks(1)  # one tick: no period yet
    assert math.isnan(loop.health()["period_max_error_ms"]) and loop.health()["jitter_max_s"] == 0.0


def test_health_percentiles_follow_the_recent_window_and_maxima_the_whole_run(monkeypatch):
    monkeypatch.setattr(loop_module, "HEALTH_WINDOW_TICKS", 50)

    def every_fifth_slow(plant):
        if plant.reads <= 500 and plant.reads % 5 == 0:
            plant.clock.advance(1.3 * PERIOD)  # next tick 0.3 periods late: a period error, no overrun

    rig = make_rig(on_read=every_fifth_slow)
    loop = ZLoop(rig)
    loop.run_ticks(600)
    asked = []
    copy = loop._history.copy

    def spy(*args, **kw):
        asked.append(kw.get("last_n"))
        return copy(*args, **kw)

    monkeypatch.setattr(loop._history, "copy", spy)
    health = loop.health()
    assert asked == [50]  # the window, not the whole history
    late_ms = 1e3 * 0.3 * PERIOD
    assert health["period_p99_error_ms"] == pytest.approx(0.0, abs=1e-9)  # the newest 50 ticks are clean
    assert health["jitter_p99_s"] == pytest.approx(0.0, abs=1e-12)
    assert health["period_max_error_ms"] == pytest.approx(late_ms, rel=1e-6)  # the whole run
    assert health["jitter_max_s"] == pytest.approx(0.3 * PERIOD, rel=1e-6)
    assert health["overruns"] == 0
    rep = loop.report()  # the report sees everything
    assert rep.period_p99_error_ms == pytest.approx(late_ms, rel=1e-6)
    assert rep.period_max_error_ms == health["period_max_error_ms"]


def test_running_figures_cover_ticks_the_history_no_longer_holds():
    loop = ZLoop(make_rig(on_read=slow_reads(10, 10, read_s=1.4 * PERIOD)), history_max_ticks=2000)
    loop.run_ticks(6000)
    assert len(loop.history()["t_s"]) < 6000 - 10  # the late tick has left the history
    health = loop.health()
    assert health["ticks"] == 6000
    assert health["period_max_error_ms"] == pytest.approx(1e3 * 0.4 * PERIOD, rel=1e-6)
    assert health["jitter_max_s"] == pytest.approx(0.4 * PERIOD, rel=1e-6)
    assert health["period_mean_s"] == pytest.approx(PERIOD, rel=1e-4)
