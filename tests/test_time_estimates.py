"""Truthful time estimates: the approach's time model, the generic countdown of
``Progress``, and the sweep plan's total.

The approach runs on a virtual-clock rig with its time model on the rig clock too
(``Approach.time_fn``), so every figure is deterministic: a probe's cost is its rig time.
"""

from __future__ import annotations

import math

import pytest

from afm_lab.clock import VirtualClock
from afm_lab.config.limits import FGEN_5421, LAB
from afm_lab.drive import POINT_OVERHEAD_S, plan_sweep, run_sweep
from afm_lab.errors import InputError
from afm_lab.experiments.approach import Approach, ApproachParams, ApproachTimeModel
from afm_lab.experiments.base import Progress
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.sim.plant.config import VirtualAFMConfig

#: Consecutive reports during work allowed to show the same time left (none, really: the
#: model's estimate moves with every probe; 2 leaves room for a repeated status).
MAX_SAME = 2
#: Rise of the time left allowed between reports within one step: the measured cost per
#: probe moves a little when a reading needs one more block.
RISE_TOLERANCE = 0.01


def _run_approach(gap_nm: float, handover_s: float = 2.0):
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=gap_nm))
    proc = Approach(ApproachParams(freq_hz=294.9e3, drive_v=0.025, setpoint_fraction=0.7, handover_s=handover_s))
    proc.time_fn = rig.clock.now
    reports = []
    prog = Progress(lambda f, s: reports.append((rig.clock.now(), f, prog.remaining_s(), s, proc._res.probes)),
                    time_fn=rig.clock.now)
    res = proc.run(rig, progress=prog)
    assert res.completed and res.engaged
    return res, reports, proc


@pytest.fixture(scope="module")
def far():
    """An approach that needs coarse motor steps (1.2 um away)."""
    return _run_approach(1200.0)


def test_approach_reports_its_time_left_at_every_probe_and_it_counts_down(far):
    res, reports, _ = far
    work = [r for r in reports if r[2] is not None and r[3] != "approach done"]
    assert len(work) >= res.probes  # a report (with the model's time left) at every probe
    # Never frozen: the estimate changes from report to report while work happens.
    same = 0
    for a, b in zip(work, work[1:]):
        same = same + 1 if b[2] == a[2] else 0
        assert same < MAX_SAME, (a, b)
    # It decreases; it may rise only when a new coarse step revises the unknown count of
    # steps (and by a hair when a probe's cost moves).
    for a, b in zip(work, work[1:]):
        if b[3] != a[3] and "coarse step" in b[3]:
            continue
        assert b[2] <= a[2] * (1 + RISE_TOLERANCE), (a, b)
    # The bar never goes back.
    fractions = [r[1] for r in reports]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0


def test_approach_model_total_is_close_to_the_run_duration(far):
    res, reports, _ = far
    # The first estimate (after the free amplitude): elapsed + time left against the run.
    t, _, left, _, _ = next(r for r in reports if r[2] is not None)
    predicted = t + left
    assert predicted == pytest.approx(res.rig_time_s, rel=0.25)
    # And the estimate half way through is closer still.
    mid = min(reports, key=lambda r: abs(r[0] - res.rig_time_s / 2))
    assert mid[0] + mid[2] == pytest.approx(res.rig_time_s, rel=0.1)


def test_approach_hand_over_counts_down_exactly(far):
    res, reports, proc = far
    hand = [r for r in reports if "handing over" in r[3]]
    assert len(hand) >= proc.params.handover_s / 0.25  # one report per quarter second
    for t, _, left, _, _ in hand[1:]:
        # the rest: the loop's time left plus one amplitude reading
        assert t + left == pytest.approx(res.rig_time_s, abs=0.02)


def test_approach_status_says_the_most_it_can_still_take(far):
    _, reports, proc = far
    coarse = [r for r in reports if "coarse step" in r[3]]
    assert coarse and all("at most" in r[3] for r in coarse)
    worst_s = float(coarse[0][3].split("at most ")[1].split(" s")[0])
    assert worst_s > coarse[0][2]  # the most is more than the expected
    model = proc.model
    assert model is not None and model.remaining_s(at_most=True) == 0.0 == model.remaining_s()


def test_time_model_counts_known_work_exactly():
    p = ApproachParams(cycles_per_block=100, handover_s=3.0, error_reads=8)
    clock = VirtualClock()
    m = ApproachTimeModel(p, 300e3, probe_nm=5.0, z_extend_nm=100.0, time_fn=clock.now)
    assert m.remaining_s() is None  # no probe measured yet: "estimating"
    assert m.extend_probes == 20
    assert m.coarse_step_probes == math.ceil((250 + 25) / 5.0)
    clock.sleep_until(0.01)
    m.probe_done()  # the free amplitude: 10 ms
    assert m.probe_cost_s == pytest.approx(0.01)
    m.start_phase("handover")
    waits = p.error_reads * LAB.zloop_period_s + p.handover_s
    assert m.remaining_s() == pytest.approx(waits + 0.01)  # the loop's time, one last reading
    clock.sleep_until(clock.now() + 1.0)
    m.waited(1.0)
    assert m.remaining_s() == pytest.approx(waits - 1.0 + 0.01)


def test_progress_without_a_model_counts_down_then_says_estimating():
    now = [0.0]
    p = Progress(time_fn=lambda: now[0])
    now[0] = 10.0
    p(0.5, "half")  # half done in 10 s: 10 s to go
    assert p.remaining_s() == pytest.approx(10.0) and not p.modelled
    now[0] = 14.0  # no report for 4 s: the number moves
    assert p.remaining_s() == pytest.approx(6.0)
    now[0] = 25.0
    assert p.remaining_s() is None  # ran out: "estimating", not a frozen figure
    p(0.6, "model", remaining_s=3.0)
    assert p.modelled and p.remaining_s() == pytest.approx(3.0)


def test_plan_total_is_the_sum_of_its_parts():
    plan = plan_sweep(294_000, 296_000, 500, "up-down", sample_rate_hz=10e6, n_samples=100_000, point_overhead_s=0.05)
    assert plan.point_overhead_s == 0.05
    for p in plan.points:
        assert p.switch_s == pytest.approx(plan.record_s)
        assert p.overhead_s == 0.05
        assert p.total_s == pytest.approx(p.switch_s + p.overhead_s + p.settle_s + p.acquire_s)
    assert plan.total_s == pytest.approx(sum(p.total_s for p in plan.points))
    assert plan.play_s == pytest.approx(sum(p.settle_s + p.acquire_s for p in plan.points))
    assert plan.total_s == pytest.approx(plan.play_s + len(plan.points) * (plan.record_s + 0.05))
    assert plan_sweep(294_000, 296_000, 500).point_overhead_s == POINT_OVERHEAD_S
    # Remaining: the plan's time for the points left, scaled by how the done ones went.
    assert plan.remaining_s(0, 0.0) == pytest.approx(plan.total_s)
    half = len(plan.points) // 2
    done_s = sum(p.total_s for p in plan.points[:half])
    assert plan.remaining_s(half, 2 * done_s) == pytest.approx(2 * (plan.total_s - done_s))
    with pytest.raises(InputError, match="point_overhead_s"):
        plan_sweep(294_000, 296_000, 500, point_overhead_s=-1.0)


def test_sweep_takes_the_plan_total_on_a_virtual_clock():
    # On a virtual clock the work costs no rig time: a sweep takes its records plus the
    # wait for each record boundary, which the plan counts as one record at most.
    rig = build_sim_rig()
    rate, n = FGEN_5421.max_sample_rate_hz / 10, LAB.drive_record_samples // 10
    dc = DriveControl(rig, sample_rate_hz=rate, n_samples=n)
    plan = plan_sweep(294_000, 296_000, 500, "up", sample_rate_hz=rate, n_samples=n, point_overhead_s=0.0)
    dc.set(plan.points[0].requested_hz, LAB.drive_v, 0.0, sleep=rig.clock.sleep)
    seen = []
    t0 = rig.clock.now()
    run_sweep(plan, lambda p: dc.set(p.requested_hz, LAB.drive_v, 0.0, sleep=rig.clock.sleep), rig.clock,
              report=lambda done, el, left, p: seen.append((done, el, left)), time_fn=rig.clock.now)
    took = rig.clock.now() - t0
    assert plan.play_s < took <= plan.total_s * 1.2
    assert [s[0] for s in seen] == list(range(len(plan.points) + 1))
    assert seen[0][2] == pytest.approx(plan.total_s) and seen[-1][2] == 0.0
    # The time left from the points done is within 20 % of what was left.
    for done, el, left in seen[1:-1]:
        assert el + left == pytest.approx(took, rel=0.2)
