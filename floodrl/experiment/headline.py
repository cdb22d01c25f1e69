"""The headline of an evaluation: the few numbers ``dvc metrics show`` and ``dvc exp show`` list.

``reports/metrics.json`` (:func:`floodrl.experiment.stats.summarize`) holds about 300 numbers
(five methods × ten metrics × three tile groups × mean and interval) and
``reports/eval/paired.json`` as many again; they stay plain outputs of the ``evaluate`` stage.
:func:`headline` keeps what a reader compares across experiments, over all test episodes,
grouped by metric (``discovery``, ``coverage``, ``crash_rate``; fractions in [0, 1]):

- ``<metric>.agent``, ``<metric>.lawnmower`` and ``<metric>.best_baseline``: episode means of
  the agent, the Lawnmower and the fitted baseline (neither of them) with the highest mean
  discovery, which the string ``best_baseline`` names;
- ``<metric>.gain`` (discovery and coverage): the *paired* difference agent − Lawnmower over
  episodes flown on the same ``(tile_id, seed)``
  (:func:`floodrl.experiment.stats.paired_differences`), and ``<metric>.gain_ci95``, the
  half-width of its confidence interval at ``evaluate.confidence`` (the key keeps the name
  ``ci95`` at any level, as in ``reports/metrics.json``);
- ``discovery.gain_vs_best`` and ``discovery.gain_vs_best_ci95``: the same against the best
  baseline.

The keys are short and the discovery ones come first because ``dvc exp show`` lays them out
left to right in file order, each column as wide as its name: in a 120-column terminal the
pager's first screen holds the experiment, its date and ``discovery.agent``,
``discovery.lawnmower``, ``discovery.gain`` and ``discovery.gain_ci95``.

Values are rounded to :data:`DIGITS` decimals, so a ``dvc metrics diff`` shows results that
changed, not float noise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import pandas as pd

from floodrl.experiment.methods import AGENT, LAWNMOWER
from floodrl.experiment.stats import paired_differences

# The metrics of the headline, in ``dvc exp show``'s left-to-right order.
METRICS = ("discovery", "coverage", "crash_rate")
# The metrics whose paired gain agent − Lawnmower is kept, and those also against the best
# baseline.
GAIN_VS_LAWNMOWER = ("discovery", "coverage")
GAIN_VS_BEST = ("discovery",)
# Decimals kept (fractions: 0.01 percentage points).
DIGITS = 4
# The tile group of reports/metrics.json the headline reads (every test episode).
GROUP = "all"


def _round(value: float | None) -> float | None:
    """``value`` rounded to :data:`DIGITS`; None (JSON null) for NaN or None (a NaN read back
    from JSON), which DVC cannot diff."""
    return None if value is None or not math.isfinite(value) else round(float(value), DIGITS)


def best_baseline(summary: Mapping[str, Mapping[str, Mapping[str, Mapping[str, float | None]]]]
                  ) -> str | None:
    """The fitted baseline with the highest mean discovery over all test episodes.

    Args:
        summary: ``reports/metrics.json`` (``{group: {method: {metric: {"mean", "ci95"}}}}``;
            NaN or None where a metric had no samples).

    Returns:
        Its method name, or None where only the agent and the Lawnmower were flown.
    """
    finite = {method: float(mean) for method, metrics in summary.get(GROUP, {}).items()
              if method not in (AGENT, LAWNMOWER) and "discovery" in metrics
              and (mean := metrics["discovery"]["mean"]) is not None and math.isfinite(mean)}
    return max(finite, key=lambda m: finite[m]) if finite else None


def _paired(episodes: pd.DataFrame, against: str, confidence: float,
            metrics: tuple[str, ...]) -> dict[str, dict[str, float]]:
    """``{metric: {"mean", "ci95", "n"}}`` of the paired agent − ``against`` over all test
    episodes (:func:`floodrl.experiment.stats.paired_differences`)."""
    pair = episodes[episodes["method"].isin((AGENT, against))]
    return paired_differences(pair, against, confidence, metrics, groups=(GROUP,))[GROUP][AGENT]


def _put_gain(block: dict[str, float | None], key: str,
              diff: Mapping[str, float] | None) -> None:
    """Add ``key`` (the paired mean) and ``<key>_ci95`` to ``block``; nothing for None."""
    if diff is not None:
        block[key] = _round(diff["mean"])
        block[f"{key}_ci95"] = _round(diff["ci95"])


def headline(summary: Mapping[str, Mapping[str, Mapping[str, Mapping[str, float | None]]]],
             episodes: pd.DataFrame, confidence: float) -> dict[str, Any]:
    """The headline metrics (module docstring) of one evaluation.

    Args:
        summary: ``reports/metrics.json`` of the same episodes.
        episodes: ``reports/eval/episodes.csv``: one row per episode with ``method``,
            ``tile_id``, ``seed``, ``tile_class`` and the metric columns.
        confidence: Level of the gain intervals, in (0, 1) (``evaluate.confidence``).

    Returns:
        ``{"discovery": {"agent", "lawnmower", "gain", "gain_ci95", "best_baseline",
        "gain_vs_best", "gain_vs_best_ci95"}, "coverage": {"agent", "lawnmower", "gain",
        "gain_ci95", "best_baseline"}, "crash_rate": {"agent", "lawnmower", "best_baseline"},
        "best_baseline": name}``: 15 numbers and a name; the best baseline's keys are left out
        where no baseline was flown.

    Raises:
        ValueError: If the summary lacks the agent or the Lawnmower, or the table a key column.
    """
    group = summary.get(GROUP, {})
    for method in (AGENT, LAWNMOWER):
        if method not in group:
            raise ValueError(f"reports/metrics.json: no {GROUP!r} results of {method!r}")
    best = best_baseline(summary)
    vs_lawnmower = _paired(episodes, LAWNMOWER, confidence, GAIN_VS_LAWNMOWER)
    vs_best = _paired(episodes, best, confidence, GAIN_VS_BEST) if best is not None else {}
    out: dict[str, Any] = {}
    for metric in METRICS:
        block: dict[str, float | None] = {
            AGENT: _round(group[AGENT][metric]["mean"]),
            LAWNMOWER: _round(group[LAWNMOWER][metric]["mean"])}
        _put_gain(block, "gain", vs_lawnmower.get(metric))
        if best is not None:
            block["best_baseline"] = _round(group[best][metric]["mean"])
        _put_gain(block, "gain_vs_best", vs_best.get(metric))
        out[metric] = block
    if best is not None:
        out["best_baseline"] = best
    return out
