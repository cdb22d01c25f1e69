"""Means with Student-t confidence intervals, and the ``reports/metrics.json`` summary."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray
from scipy import stats as _stats

REQUIRED_METRICS = ("coverage", "discovery", "flood_discovery", "survival_steps", "crash_rate",
                    "separation_mean_m", "separation_min_m")
# Summarised when the episode table has them (the shield, the cross-tile replay).
OPTIONAL_METRICS = ("shield_rate", "cross_tile_discovery", "adaptation")
METRICS = REQUIRED_METRICS + OPTIONAL_METRICS
GROUPS = ("all", "important", "empty")


def mean_ci(values: ArrayLike, confidence: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of its two-sided Student-t confidence interval.

    NaN values (e.g. discovery on a tile without targets) are left out.

    Args:
        values: 1-D samples.
        confidence: Level of the interval, in (0, 1).

    Returns:
        ``(mean, half_width)``; the mean is NaN without samples, the half-width NaN with fewer
        than two, and 0 when all samples are equal.
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: must be in (0, 1), got {confidence}")
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    n = x.size
    if n == 0:
        return math.nan, math.nan
    mean = float(x.mean())
    if n < 2:
        return mean, math.nan
    sem = float(x.std(ddof=1)) / math.sqrt(n)
    t = float(_stats.t.ppf(0.5 + confidence / 2, df=n - 1))
    return mean, t * sem


def mean_ci_curve(curves: NDArray[np.floating], confidence: float = 0.95
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pointwise :func:`mean_ci` over rows of ``(n_episodes, n_points)`` curves.

    Returns:
        ``(mean, half_width)``, each ``(n_points,)``.
    """
    arr = np.asarray(curves, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"curves: expected (n_episodes, n_points), got shape {arr.shape}")
    pairs = [mean_ci(arr[:, j], confidence) for j in range(arr.shape[1])]
    return (np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]))


def summarize(episodes: pd.DataFrame, confidence: float = 0.95,
              metrics: Sequence[str] = METRICS,
              groups: Iterable[str] = GROUPS) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """``{group: {method: {metric: {"mean": m, "ci95": h}}}}`` over per-episode rows.

    Args:
        episodes: One row per episode with columns ``method``, ``tile_class`` and the metrics
            (``crash_rate`` may be given as a boolean ``crashed`` column).
        confidence: Interval level (the key stays ``ci95`` whatever the level, for a stable
            shape; the level is a parameter of the stage).
        metrics: Metric columns to summarise.
        groups: ``all`` (every row) and tile classes.

    Returns:
        The nested summary; a group without episodes gets no methods.
    """
    frame = episodes.copy()
    if "crash_rate" not in frame and "crashed" in frame:
        frame["crash_rate"] = frame["crashed"].astype(float)
    metrics = [m for m in metrics if m in frame or m not in OPTIONAL_METRICS]
    missing = [m for m in (*metrics, "method", "tile_class") if m not in frame]
    if missing:
        raise ValueError(f"episodes table: missing column {missing[0]!r}")
    summary: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for group in groups:
        rows = frame if group == "all" else frame[frame["tile_class"] == group]
        summary[group] = {}
        for method, sub in rows.groupby("method", sort=False):
            summary[group][str(method)] = {}
            for metric in metrics:
                m, h = mean_ci(sub[metric].to_numpy(dtype=np.float64), confidence)
                summary[group][str(method)][metric] = {"mean": m, "ci95": h}
    return summary


def paired_differences(episodes: pd.DataFrame, reference: str = "lawnmower",
                       confidence: float = 0.95, metrics: Sequence[str] = METRICS,
                       groups: Iterable[str] = GROUPS
                       ) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """``{group: {method: {metric: {"mean": d, "ci95": h, "n": n}}}}`` of the *paired*
    difference ``method − reference`` over episodes flown on the same ``(tile_id, seed)``.

    Every method meets the same spawns, so pairing removes the tile-to-tile and spawn-to-spawn
    variance that dominates the unpaired intervals of :func:`summarize`; ``mean ± h`` excluding
    0 is a paired t-test at level ``confidence``.

    Raises:
        ValueError: If the table lacks the reference method or a key column.
    """
    for column in ("method", "tile_id", "seed", "tile_class"):
        if column not in episodes:
            raise ValueError(f"episodes table: missing column {column!r}")
    if reference not in set(episodes["method"]):
        raise ValueError(f"episodes table: no episodes of the reference method {reference!r}")
    metrics = [m for m in metrics if m in episodes]
    frame = episodes.copy()
    if "crash_rate" not in frame and "crashed" in frame:
        frame["crash_rate"] = frame["crashed"].astype(float)
    keys = ["tile_id", "seed"]
    ref = frame[frame["method"] == reference].set_index(keys)
    out: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for group in groups:
        out[group] = {}
        for method, sub in frame[frame["method"] != reference].groupby("method", sort=False):
            rows = sub if group == "all" else sub[sub["tile_class"] == group]
            joined = rows.set_index(keys)[metrics].join(
                ref[metrics].add_suffix("__ref"), how="inner")
            if joined.empty:
                continue
            out[group][str(method)] = {}
            for metric in metrics:
                diff = (joined[metric].to_numpy(dtype=np.float64)
                        - joined[f"{metric}__ref"].to_numpy(dtype=np.float64))
                m, h = mean_ci(diff, confidence)
                out[group][str(method)][metric] = {
                    "mean": m, "ci95": h, "n": int(np.isfinite(diff).sum())}
    return out
