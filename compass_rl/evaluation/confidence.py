"""How sure a test-flight figure is: 95 % intervals of the demo's measures, and paired tests
between two policies flown on the same flights (scipy.stats).

A share of misread flights gets a Wilson score interval, a median heading error a seeded
percentile bootstrap. Two runs of one config fly the same test prompts from the same initial
conditions, so they are compared flight by flight: an exact McNemar test on which flights
each misreads, and a Wilcoxon signed-rank test on the per-flight heading errors.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

#: Coverage of every interval.
LEVEL = 0.95
#: Bootstrap resamples of a median (seeded: the same flights give the same interval).
RESAMPLES = 4000


def share_interval(hits: int, n: int) -> list[float]:
    """Wilson score interval of the share ``hits / n``."""
    ci = stats.binomtest(hits, n).proportion_ci(LEVEL, method="wilson")
    return [float(ci.low), float(ci.high)]


def median_interval(values) -> list[float]:
    """Percentile-bootstrap interval of the median of ``values`` (one value: that value)."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return [float(values[0])] * 2
    res = stats.bootstrap((values,), np.median, confidence_level=LEVEL, n_resamples=RESAMPLES,
                          method="percentile", rng=np.random.default_rng(0))
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def moving_errors(per_flight: list[dict]) -> list[float]:
    """Heading errors of the moving flights (commanded speed above 0)."""
    return [m["heading_error_deg"] for m in per_flight if m["target_speed"] > 0]


def flight_intervals(errors: list[float], misread_deg: float) -> dict:
    """``heading_error_ci95`` and ``misread_ci95`` of the moving flights' heading ``errors``."""
    if not errors:
        return {}
    return {"heading_error_ci95": median_interval(errors),
            "misread_ci95": share_interval(sum(e > misread_deg for e in errors), len(errors))}


def paired_comparison(a: list[dict], b: list[dict], misread_deg: float) -> dict:
    """Run ``a`` against run ``b`` on the same test flights (``per_flight`` lists of their
    ``metrics.json``): the moving flights misread by both, by ``a`` only and by ``b`` only,
    McNemar's exact p on the discordant ones, the median per-flight heading-error
    difference ``a - b`` and its Wilcoxon signed-rank p."""
    if [m["prompt"] for m in a] != [m["prompt"] for m in b]:
        raise ValueError("the runs flew different test flights: compare runs of one config "
                         "(the same data and eval settings)")
    ea, eb = np.array(moving_errors(a)), np.array(moving_errors(b))
    wrong_a, wrong_b = ea > misread_deg, eb > misread_deg
    only_a, only_b = int((wrong_a & ~wrong_b).sum()), int((wrong_b & ~wrong_a).sum())
    diff = ea - eb
    return {"flights": len(ea), "misread_both": int((wrong_a & wrong_b).sum()),
            "misread_only_a": only_a, "misread_only_b": only_b,
            "mcnemar_p": (float(stats.binomtest(only_a, only_a + only_b).pvalue)
                          if only_a + only_b else 1.0),
            "median_error_difference_deg": float(np.median(diff)),
            "wilcoxon_p": (float(stats.wilcoxon(diff).pvalue) if np.any(diff != 0) else 1.0)}
