"""Statistics of amplitudes: the thesis's histogram interval, t intervals, group t-tests.

- ``histogram_interval``: Appendix B.1's "95 % confidence interval": a 100-bin histogram of
  the per-cycle amplitudes, and the centres of the first bins whose cumulative fraction
  exceeds 0.025 and 0.975. It is a range holding ~95 % of the individual cycles.
- ``t_interval``: the 95 % confidence interval of the *mean* (Student t, n - 1 dof); much
  narrower than the histogram range for 1000 cycles.
- ``group_statistics``: per drive setting (e.g. 15 repeats per B/Q, Table 4.1) the mean,
  sample variance (n - 1), one-sided two-sample t-tests against the baseline group
  (Student: equal variances; Welch: unequal), and the percentage change of the mean.
  Comparing k settings with one baseline makes k tests, so two corrections for multiple
  comparisons come with them: Dunnett's many-to-one test (``scipy.stats.dunnett``; pooled
  variance, like Student's) and Holm's step-down adjustment of the Welch p-values
  (``holm_adjust``; no equal-variance assumption, so the demo report decides
  significance with it). On Table 4.1, B/Q = 0.03 against B = 0 has a two-sided Welch
  p of 0.010 but a two-sided Dunnett p of 0.10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
from scipy import stats

from afm_lab.errors import InputError

#: Seed of the quasi-Monte-Carlo integration inside ``scipy.stats.dunnett`` (its p-values
#: are integrals of a multivariate t; a fixed seed makes them reproducible).
DUNNETT_SEED = 0

#: Appendix B.1: ``hist(cc, 100)`` and the 2.5 % / 97.5 % cumulative points.
HIST_BINS = 100
CONFIDENCE = 0.95


def _values(values, name: str = "values", min_n: int = 1) -> np.ndarray:
    x = np.asarray(values, dtype=float).ravel()
    if x.size < min_n or not np.all(np.isfinite(x)):
        raise InputError(name, f"{x.size} values", f"at least {min_n} finite values")
    return x


def histogram_interval(values: Sequence[float] | np.ndarray, bins: int = HIST_BINS,
                       confidence: float = CONFIDENCE) -> tuple[float, float]:
    """(low, high) by Appendix B.1: bin centres of the first bins whose CDF exceeds
    (1 - confidence)/2 and (1 + confidence)/2. Units of ``values``."""
    x = _values(values)
    if not 0 < confidence < 1:
        raise InputError("confidence", confidence, "0 < confidence < 1")
    counts, edges = np.histogram(x, bins=bins)
    centres = 0.5 * (edges[:-1] + edges[1:])
    cdf = np.cumsum(counts) / counts.sum()
    lo_p, hi_p = (1 - confidence) / 2, (1 + confidence) / 2
    # The last CDF value is 1, so both searches always find a bin (argmax of a bool array
    # is its first True, B.1's while loop).
    lo = centres[int(np.argmax(cdf > lo_p))]
    hi = centres[int(np.argmax(cdf > hi_p))]
    return float(lo), float(hi)


def t_interval(values: Sequence[float] | np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Student-t confidence interval of the mean of ``values`` (needs >= 2 values)."""
    x = _values(values, min_n=2)
    if not 0 < confidence < 1:
        raise InputError("confidence", confidence, "0 < confidence < 1")
    mean = float(x.mean())
    half = float(stats.t.ppf((1 + confidence) / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return mean - half, mean + half


@dataclass
class GroupStat:
    """One group of repeated measurements compared with the baseline group.

    ``p_student`` / ``p_welch``: one-sided p-value of "this group's mean exceeds the
    baseline's" (``alternative``); ``1 - p`` is what the thesis's Table 4.3 calls the
    probability that the bi-harmonic drive is more sensitive. None for the baseline.
    ``p_dunnett``: Dunnett's many-to-one p-value (same ``alternative``); ``p_holm``: the
    Welch p-value Holm-adjusted over all groups compared with the baseline. None for
    the baseline.
    """

    label: str
    n: int
    mean: float
    variance: float
    p_student: float | None
    p_welch: float | None
    change_percent: float
    p_dunnett: float | None = None
    p_holm: float | None = None

    def as_dict(self) -> dict:
        return {"label": self.label, "n": self.n, "mean": self.mean, "variance": self.variance,
                "p_student": self.p_student, "p_welch": self.p_welch, "change_percent": self.change_percent,
                "p_dunnett": self.p_dunnett, "p_holm": self.p_holm}


def holm_adjust(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the order given: sort ascending, multiply
    the i-th smallest (0-based) by (m - i), carry the running maximum, cap at 1.
    Reject at level alpha exactly where the adjusted value is <= alpha."""
    p = np.asarray(pvalues, dtype=float)
    if p.ndim != 1 or not np.all((p >= 0) & (p <= 1)):
        raise InputError("pvalues", p.tolist(), "1-D p-values in [0, 1]")
    m = p.size
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adjusted
    return out.tolist()


def group_values(labels: Iterable, values: Iterable[float]) -> dict[str, np.ndarray]:
    """Split ``values`` by ``labels`` keeping first-appearance order of the labels."""
    labels = [str(v) for v in labels]
    vals = np.asarray(list(values), dtype=float)
    if len(labels) != vals.size:
        raise InputError("labels", len(labels), f"as many labels as values ({vals.size})")
    groups: dict[str, list[float]] = {}
    for lab, v in zip(labels, vals):
        groups.setdefault(lab, []).append(float(v))
    return {k: np.asarray(v) for k, v in groups.items()}


def group_statistics(groups: dict[str, Sequence[float]], baseline: str | None = None,
                     alternative: str = "greater") -> list[GroupStat]:
    """Statistics of every group against ``baseline`` (default: the first group).

    ``alternative``: "greater" (group mean > baseline mean, the thesis's question), "less"
    or "two-sided". Each group needs >= 2 finite values. Raises InputError otherwise or
    for an unknown baseline label.
    """
    if not groups:
        raise InputError("groups", 0, "at least one group")
    if alternative not in ("greater", "less", "two-sided"):
        raise InputError("alternative", alternative, "greater, less or two-sided")
    data = {str(k): _values(v, f"group {k}", min_n=2) for k, v in groups.items()}
    base_label = next(iter(data)) if baseline is None else str(baseline)
    if base_label not in data:
        raise InputError("baseline", baseline, f"one of {list(data)}")
    base = data[base_label]
    base_mean = float(base.mean())
    out = []
    for label, x in data.items():
        if label == base_label:
            p_s = p_w = None
        else:
            p_s = float(stats.ttest_ind(x, base, equal_var=True, alternative=alternative).pvalue)
            p_w = float(stats.ttest_ind(x, base, equal_var=False, alternative=alternative).pvalue)
        change = 100.0 * (float(x.mean()) - base_mean) / base_mean if base_mean != 0 else float("nan")
        out.append(GroupStat(label, int(x.size), float(x.mean()), float(x.var(ddof=1)), p_s, p_w, change))
    others = [g for g in out if g.label != base_label]
    if others:
        p_dunnett = stats.dunnett(*(data[g.label] for g in others), control=base, alternative=alternative,
                                  random_state=DUNNETT_SEED).pvalue
        # NaN Welch p (constant groups) stays NaN; Holm runs over the defined ones.
        defined = [g for g in others if g.p_welch is not None and math.isfinite(g.p_welch)]
        for g, p_h in zip(defined, holm_adjust([float(g.p_welch) for g in defined if g.p_welch is not None])):
            g.p_holm = float(p_h)
        for g, p_d in zip(others, p_dunnett):
            # scipy integrates the multivariate t numerically and returns 0 below its
            # accuracy (~1e-6); a many-to-one adjusted p is never below the unadjusted p
            # of the same pooled-variance statistic (Student), so that is its floor.
            floor = g.p_student if g.p_student is not None and math.isfinite(g.p_student) else 0.0
            g.p_dunnett = max(float(p_d), floor)
    return out
