"""Multiple-comparison corrections on Table 4.1: Dunnett (scipy.stats.dunnett) and Holm's
step-down over the Welch p-values, checked against scipy and a direct Holm computation
in the test; the CLI's p_dunnett / p_holm keys."""

import json

import numpy as np
import pytest
from scipy import stats

from afm_lab.analysis.stats import DUNNETT_SEED, group_statistics, holm_adjust
from afm_lab.analysis.tables import TABLE_4_1_CSV, read_group_csv
from afm_lab.cli.main import main


def _holm_by_definition(p):
    """Holm (1979) written out: for the i-th smallest p (1-based), the adjusted value is
    max over j <= i of (m - j + 1) * p_(j), capped at 1."""
    m = len(p)
    order = sorted(range(m), key=lambda i: p[i])
    out = [0.0] * m
    for rank, i in enumerate(order, start=1):
        out[i] = min(1.0, max((m - j + 1) * p[order[j - 1]] for j in range(1, rank + 1)))
    return out


def test_holm_matches_the_definition():
    rng = np.random.default_rng(3)
    for m in (1, 2, 5, 9):
        p = rng.uniform(0, 0.2, m).tolist()
        assert holm_adjust(p) == pytest.approx(_holm_by_definition(p), rel=1e-15, abs=0)
    assert holm_adjust([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm_adjust([]) == []
    with pytest.raises(Exception):
        holm_adjust([0.5, 1.5])


@pytest.mark.parametrize("alternative", ["two-sided", "greater", "less"])
def test_table_4_1_dunnett_and_holm_equal_scipy(alternative):
    groups = read_group_csv(TABLE_4_1_CSV)
    labels = list(groups)
    base, others = groups[labels[0]], labels[1:]
    res = {g.label: g for g in group_statistics(groups, alternative=alternative)}
    welch = [stats.ttest_ind(groups[k], base, equal_var=False, alternative=alternative).pvalue for k in others]
    dunnett = stats.dunnett(*(groups[k] for k in others), control=base, alternative=alternative,
                            random_state=DUNNETT_SEED).pvalue
    holm = _holm_by_definition(welch)
    for k, pw, pd, ph in zip(others, welch, dunnett, holm):
        assert res[k].p_welch == pytest.approx(pw, rel=1e-12)
        assert res[k].p_dunnett == pytest.approx(pd, rel=1e-12)
        assert res[k].p_holm == pytest.approx(ph, rel=1e-12)
    assert res[labels[0]].p_dunnett is None and res[labels[0]].p_holm is None


def test_table_4_1_bq_003_changes_verdict():
    """Issue 18's example: B/Q = 0.03 is 'significant' uncorrected, not after correction."""
    res = {g.label: g for g in group_statistics(read_group_csv(TABLE_4_1_CSV), alternative="two-sided")}
    g = res["0.03"]
    assert g.p_welch == pytest.approx(0.010, abs=0.0005)
    assert g.p_dunnett == pytest.approx(0.10, abs=0.006)
    assert g.p_holm == pytest.approx(5 * g.p_welch, rel=1e-9)  # 3rd smallest of 7 Welch p: factor 7 - 2
    assert g.p_welch < 0.05 < g.p_dunnett and g.p_holm > 0.05
    assert res["0.04"].p_dunnett < 0.05 and res["0.04"].p_holm < 0.05  # the strong effect survives


def test_dunnett_is_reproducible():
    groups = read_group_csv(TABLE_4_1_CSV)
    a = [g.p_dunnett for g in group_statistics(groups)]
    b = [g.p_dunnett for g in group_statistics(groups)]
    assert a == b


def test_single_group_has_no_comparisons():
    (g,) = group_statistics({"0": [1.0, 2.0, 3.0]})
    assert g.p_dunnett is None and g.p_holm is None


def test_cli_groups_json_has_corrected_values(capsys):
    assert main(["analyze", "groups", str(TABLE_4_1_CSV), "--json"]) == 0
    rows = {r["label"]: r for r in json.loads(capsys.readouterr().out)["groups"]}
    ref = {g.label: g for g in group_statistics(read_group_csv(TABLE_4_1_CSV))}
    assert rows["0"]["p_dunnett"] is None and rows["0"]["p_holm"] is None
    for k in ("0.03", "0.15"):
        assert rows[k]["p_dunnett"] == ref[k].p_dunnett and rows[k]["p_holm"] == ref[k].p_holm
    assert main(["analyze", "groups", str(TABLE_4_1_CSV)]) == 0
    text = capsys.readouterr().out
    assert "p_dunnett" in text and "p_holm" in text and "Holm-adjusted" in text


def test_dunnett_is_never_below_the_unadjusted_p():
    """Far-apart groups: scipy's numerical integration returns 0 for the adjusted p; the
    reported value is floored at the unadjusted (pooled-variance, Student) p, never 0."""
    rng = np.random.default_rng(7)
    groups = {"0": rng.normal(1.0, 0.01, 30), "a": rng.normal(1.5, 0.01, 30), "b": rng.normal(1.2, 0.01, 30)}
    raw = stats.dunnett(groups["a"], groups["b"], control=groups["0"], alternative="greater",
                        random_state=DUNNETT_SEED).pvalue
    assert np.all(raw == 0.0)  # what scipy gives here: below its integration accuracy
    for g in group_statistics(groups, baseline="0"):
        if g.label != "0":
            assert 0.0 < g.p_dunnett and g.p_dunnett >= g.p_student
