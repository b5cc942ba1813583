"""Chi-square bounds of (A)NEES.
"""
from __future__ import annotations

import numpy as np
from scipy.special import gammaincinv


def chi2_ppf(q, dof):
    """Quantile q of the chi-square distribution with dof degrees of freedom:
    ``2 P^-1(dof / 2, q)``, P the regularised lower incomplete gamma function -- the formula of
    ``scipy.stats.chi2.ppf``, to the bit, without importing scipy.stats (~1 s of every run)."""
    return 2.0 * gammaincinv(0.5 * np.asarray(dof, dtype=float), q)


def chi2_interval(dof: int, n: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of the mean of n independent chi2(dof) NEES values (per-dof mean)."""
    lo, hi = chi2_ppf(np.array([(1 - p) / 2, (1 + p) / 2]), dof * n)
    return float(lo / n), float(hi / n)


def consistency(nees_means, nees_counts, dof: int, p: float = 0.95) -> dict:
    """ANEES over runs (every NEES value of every run weighted alike) with its χ² interval.

    The interval assumes independent NEES values; values of one run are correlated in time, so
    a consistent estimator can fall outside it on long runs. ``runs_inside`` counts runs whose
    own mean NEES lies in its own interval, a check that does not pool runs.
    """
    from graph.evaluation.stats import chi2_interval

    pairs = [(m, int(n)) for m, n in zip(nees_means, nees_counts) if m is not None and n and np.isfinite(m)]
    if not pairs:
        return {"anees": None, "dof": dof, "n": 0}
    n = sum(c for _, c in pairs)
    anees = sum(m * c for m, c in pairs) / n
    lo, hi = chi2_interval(dof, n, p)
    inside = sum(1 for m, c in pairs if chi2_interval(dof, c, p)[0] <= m <= chi2_interval(dof, c, p)[1])
    verdict = "consistent" if lo <= anees <= hi else ("overconfident" if anees > hi else "conservative")
    return {"anees": anees, "dof": dof, "n": n, "runs": len(pairs), "interval": [lo, hi], "p": p,
            "verdict": verdict, "runs_inside": inside, "ratio_to_dof": anees / dof}


def anees_over_time(records: list, estimator: str, key: str = "nees_pose", dof: int = 6, p: float = 0.95) -> dict:
    """Monte Carlo ANEES per time step (Bar-Shalom's test): at each frame index k, the mean NEES
    over the runs that have it, with the χ² interval of that many values; about 95 % of the
    steps of a consistent estimator lie inside. t: the runs' mean time of frame k (s from start).
    Frame index, not time bins: jittered frame times would put 0..3 values of a run in a bin."""
    from graph.evaluation.stats import chi2_interval

    series = [r["nees_series"][estimator] for r in records if r.get("nees_series", {}).get(estimator)]
    if not series:
        return {}
    n = max(len(s[key]) for s in series)
    V = np.full((len(series), n), np.nan)
    T = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        V[i, :len(s[key])] = [np.nan if x is None else x for x in s[key]]
        T[i, :len(s["t"])] = [np.nan if x is None else x for x in s["t"]]
    cnt = np.sum(np.isfinite(V), axis=0)
    keep = cnt > 0
    if keep.sum() < 2:
        return {}
    with np.errstate(invalid="ignore"):
        anees = np.nanmean(V[:, keep], axis=0)
        t = np.nanmean(T[:, keep], axis=0)
    lo_hi = np.array([chi2_interval(dof, int(c), p) for c in cnt[keep]])
    inside = (anees >= lo_hi[:, 0]) & (anees <= lo_hi[:, 1])
    return {"t": t, "k": np.flatnonzero(keep), "anees": anees, "count": cnt[keep], "lo": lo_hi[:, 0],
            "hi": lo_hi[:, 1], "fraction_inside": float(inside.mean()), "runs": len(series), "dof": dof}
