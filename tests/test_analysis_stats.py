"""Interval methods and group statistics; Tables 4.2-4.4 reproduced from the shipped
Table 4.1 data, with the thesis's printing errors stated explicitly."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy import stats

from afm_lab.analysis.stats import group_statistics, histogram_interval, t_interval
from afm_lab.analysis.tables import TABLE_4_1_CSV, read_group_csv
from afm_lab.errors import InputError

LABELS = ["0", "0.01", "0.02", "0.03", "0.04", "0.05", "0.1", "0.15"]
#: Table 4.2 as printed: B/Q -> (mean, variance) of the change in amplitude.
PRINTED_4_2 = {"0": (0.02023, 0.0000086005), "0.01": (0.02083, 0.0000111224), "0.02": (0.02155, 0.0000098465),
               "0.03": (0.02251, 0.0000097372), "0.04": (0.02258, 0.0000184460), "0.05": (0.02287, 0.0000113669),
               "0.1": (0.02454, 0.0000077979), "0.15": (0.02479, 0.0000202544)}
#: Table 4.3 as printed: probability that bi-harmonic is more sensitive (0.1 is missing).
PRINTED_4_3 = {"0.01": 0.92, "0.02": 0.92, "0.03": 0.99, "0.04": 0.99, "0.05": 0.99, "0.15": 0.99}
#: Table 4.4 as printed: percentage increase in sensitivity over TAFM.
PRINTED_4_4 = {"0.01": 2.9, "0.05": 13.1, "0.1": 21.3, "0.15": 22.5}


def _rows():
    with TABLE_4_1_CSV.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_histogram_interval_follows_appendix_b1():
    """100 bins, first bin whose CDF exceeds 0.025 / 0.975, its centre: checked against a
    direct transcription of the MATLAB loop."""
    x = np.random.default_rng(0).normal(0.44, 0.01, 1000)
    h, edges = np.histogram(x, 100)
    centres = (edges[:-1] + edges[1:]) / 2
    cdf = np.cumsum(h / h.sum())
    k_lo = next(k for k in range(100) if cdf[k] > 0.025)
    k_hi = next(k for k in range(100) if cdf[k] > 0.975)
    assert histogram_interval(x) == (centres[k_lo], centres[k_hi])
    lo, hi = histogram_interval(x)
    assert lo == pytest.approx(0.44 - 1.96 * 0.01, abs=0.002) and hi == pytest.approx(0.44 + 1.96 * 0.01, abs=0.002)


def test_t_interval_of_the_mean():
    x = np.random.default_rng(1).normal(5.0, 2.0, 50)
    lo, hi = t_interval(x)
    half = stats.t.ppf(0.975, 49) * x.std(ddof=1) / np.sqrt(50)
    assert (lo, hi) == pytest.approx((x.mean() - half, x.mean() + half))
    with pytest.raises(InputError):
        t_interval([1.0])


def test_table_4_1_is_consistent_change_equals_before_minus_after():
    rows = _rows()
    assert len(rows) == 120
    assert list(dict.fromkeys(r["B/Q"] for r in rows)) == LABELS
    for r in rows:
        assert float(r["before"]) - float(r["after"]) == pytest.approx(float(r["change"]), abs=6e-6), r
    # Printed duplicates, kept as printed: B=0 rows 11 and 13 and B=0.03 rows 12 and 15.
    by = {(r["B/Q"], r["iteration"]): (r["before"], r["after"]) for r in rows}
    assert by[("0", "11")] == by[("0", "13")] and by[("0.03", "12")] == by[("0.03", "15")]


def test_table_4_2_printed_is_table_4_1_sorted_by_mean_not_by_label():
    """The raw data win. Table 4.2's (mean, variance) pairs are exactly the statistics of
    Table 4.1's groups, but assigned to B/Q in ascending order of the mean: e.g. the pair
    printed for B/Q = 0 (0.02023, 8.6005e-6) is Table 4.1's B = 0.04 group, and Table 4.1's
    B = 0 group (mean 0.02455) is printed under B/Q = 0.1."""
    groups = read_group_csv(TABLE_4_1_CSV)
    raw = {g.label: g for g in group_statistics(groups)}
    # By the labels of Table 4.1 the printed table is wrong for every B/Q:
    for label in LABELS:
        assert raw[label].variance != pytest.approx(PRINTED_4_2[label][1], rel=1e-6)
    # Sorted by mean, the raw statistics reproduce the printed table (variance to all
    # printed digits, mean to the printed 5 decimals, truncated or rounded):
    sorted_raw = sorted(raw.values(), key=lambda g: g.mean)
    for label, g in zip(LABELS, sorted_raw):
        mean_p, var_p = PRINTED_4_2[label]
        assert g.variance == pytest.approx(var_p, abs=5e-11), (label, g.label)
        assert abs(g.mean - mean_p) < 1e-5, (label, g.label)
    assert [g.label for g in sorted_raw] == ["0.04", "0.15", "0.03", "0.05", "0.01", "0.02", "0", "0.1"]
    # What the raw data say with their own labels:
    assert raw["0"].mean == pytest.approx(0.024547, abs=1e-6)
    assert [round(raw[k].mean, 5) for k in LABELS] == [0.02455, 0.02259, 0.02288, 0.02156, 0.02024, 0.02252,
                                                       0.0248, 0.02083]


def _relabelled_groups():
    """Table 4.1's groups under the labels Table 4.2 gave them (sorted by mean)."""
    groups = read_group_csv(TABLE_4_1_CSV)
    order = sorted(groups, key=lambda k: groups[k].mean())
    return {label: groups[src] for label, src in zip(LABELS, order)}


def test_table_4_3_from_the_data_differs_from_print():
    """Table 4.3 = 1 - p of the one-sided two-sample t-test (group > B=0). Even on the
    Table 4.2 assignment the printed values disagree for 0.01 (0.92 printed, 0.70 from the
    data), 0.02 (0.92 vs 0.88), 0.03 (0.99 vs 0.976) and 0.04 (0.99 vs 0.955) whichever way
    the print rounded; 0.05 (0.985) matches only if rounded, 0.15 (0.9986) only if
    truncated; 0.1 (0.9998) is missing from the print."""
    res = {g.label: g for g in group_statistics(_relabelled_groups(), baseline="0")}
    prob = {k: 1 - res[k].p_student for k in res if k != "0"}
    expected = {"0.01": 0.6957, "0.02": 0.8778, "0.03": 0.9756, "0.04": 0.9546, "0.05": 0.9851,
                "0.1": 0.9998, "0.15": 0.9986}
    for k, v in expected.items():
        assert prob[k] == pytest.approx(v, abs=1e-4), k
    rounded = {k: round(prob[k], 2) for k in PRINTED_4_3}
    truncated = {k: np.floor(prob[k] * 100) / 100 for k in PRINTED_4_3}
    assert sorted(k for k in PRINTED_4_3 if rounded[k] != PRINTED_4_3[k]) == ["0.01", "0.02", "0.03", "0.04", "0.15"]
    assert sorted(k for k in PRINTED_4_3 if truncated[k] != PRINTED_4_3[k]) == ["0.01", "0.02", "0.03", "0.04", "0.05"]
    # Welch agrees with Student here (equal n, similar variances) to 1e-3.
    for k in expected:
        assert 1 - res[k].p_welch == pytest.approx(prob[k], abs=1e-3)


def test_table_4_4_percentages_reproduced_on_the_table_4_2_assignment():
    res = {g.label: g for g in group_statistics(_relabelled_groups(), baseline="0")}
    for k, v in PRINTED_4_4.items():
        assert res[k].change_percent == pytest.approx(v, abs=0.06), k  # 13.05 printed as 13.1


def test_raw_data_with_their_own_labels_do_not_show_the_claimed_trend():
    """With Table 4.1's own labels the bi-harmonic groups are mostly *less* sensitive than
    B = 0; only B = 0.1 is higher (+1.0 %, p = 0.43). This is what `afm-lab analyze groups`
    reports for the shipped CSV."""
    res = {g.label: g for g in group_statistics(read_group_csv(TABLE_4_1_CSV))}
    assert res["0"].p_student is None and res["0"].change_percent == 0.0
    assert res["0.1"].change_percent == pytest.approx(1.0, abs=0.05)
    assert res["0.15"].change_percent == pytest.approx(-15.1, abs=0.05)
    assert res["0.1"].p_student == pytest.approx(0.428, abs=1e-3)
    assert sum(g.change_percent < 0 for g in res.values()) == 6
    assert all(g.n == 15 for g in res.values())


def test_group_statistics_matches_scipy_directly():
    rng = np.random.default_rng(5)
    a, b = rng.normal(1.0, 0.1, 12), rng.normal(1.1, 0.3, 9)
    (ga, gb) = group_statistics({"a": a, "b": b})
    assert gb.p_student == stats.ttest_ind(b, a, equal_var=True, alternative="greater").pvalue
    assert gb.p_welch == stats.ttest_ind(b, a, equal_var=False, alternative="greater").pvalue
    assert gb.p_welch != gb.p_student
    assert gb.variance == pytest.approx(b.var(ddof=1)) and gb.change_percent == pytest.approx(100 * (b.mean() / a.mean() - 1))
    with pytest.raises(InputError):
        group_statistics({"a": a}, baseline="zzz")
    with pytest.raises(InputError):
        group_statistics({"a": [1.0]})


def test_read_group_csv_errors(tmp_path):
    with pytest.raises(InputError):
        read_group_csv(tmp_path / "none.csv")
    p = tmp_path / "bad.csv"
    p.write_text("B/Q,change\n0,0.1\n0,abc\n")
    with pytest.raises(InputError, match="line 3"):
        read_group_csv(p)
    with pytest.raises(InputError, match="column"):
        read_group_csv(p, value_column="after")
