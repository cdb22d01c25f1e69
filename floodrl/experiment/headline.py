"""The headline of an evaluation: the few numbers ``dvc metrics show`` and ``dvc exp show`` list.

``reports/metrics.json`` (:func:`floodrl.experiment.stats.summarize`) holds about 300 numbers
(five methods × ten metrics × three tile groups × mean and interval) and
``reports/eval/paired.json`` as many again; they stay plain outputs of the ``evaluate`` stage.
:func:`headline` keeps what a reader compares across experiments, over all test episodes:

- ``agent``, ``lawnmower`` and ``best_baseline``: ``discovery``, ``coverage`` and
  ``crash_rate`` (episode means, fractions in [0, 1]); ``best_baseline.method`` names the fitted
  baseline (neither the agent nor the Lawnmower) with the highest mean discovery;
- ``gain.agent_vs_lawnmower`` and ``gain.agent_vs_best_baseline``: the *paired* difference
  agent − reference over episodes flown on the same ``(tile_id, seed)``
  (:func:`floodrl.experiment.stats.paired_differences`), with ``<metric>_ci95``, the half-width
  of its confidence interval at ``evaluate.confidence`` (the key keeps the name ``ci95`` at any
  level, as in ``reports/metrics.json``).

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

# The absolute metrics of each method kept in the headline (keys of reports/metrics.json).
ABSOLUTE = ("discovery", "coverage", "crash_rate")
# The paired gains kept, per reference: agent − Lawnmower and agent − best baseline.
GAINS = {LAWNMOWER: ("discovery", "coverage"), "best_baseline": ("discovery",)}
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


def headline(summary: Mapping[str, Mapping[str, Mapping[str, Mapping[str, float | None]]]],
             episodes: pd.DataFrame, confidence: float) -> dict[str, Any]:
    """The headline metrics (module docstring) of one evaluation.

    Args:
        summary: ``reports/metrics.json`` of the same episodes.
        episodes: ``reports/eval/episodes.csv``: one row per episode with ``method``,
            ``tile_id``, ``seed``, ``tile_class`` and the metric columns.
        confidence: Level of the gain intervals, in (0, 1) (``evaluate.confidence``).

    Returns:
        ``{"gain": {"agent_vs_lawnmower": {...}, "agent_vs_best_baseline": {...}},
        "agent": {...}, "lawnmower": {...}, "best_baseline": {..., "method": name}}``: 15
        numbers and a name; ``best_baseline`` and its gain are left out where no baseline was
        flown.

    Raises:
        ValueError: If the summary lacks the agent or the Lawnmower, or the table a key column.
    """
    group = summary.get(GROUP, {})
    for method in (AGENT, LAWNMOWER):
        if method not in group:
            raise ValueError(f"reports/metrics.json: no {GROUP!r} results of {method!r}")
    best = best_baseline(summary)
    # The gains first: ``dvc exp show`` lists a metrics file's keys in file order, left to right.
    out: dict[str, Any] = {"gain": {}}
    references = {LAWNMOWER: LAWNMOWER, "best_baseline": best}
    for reference, metrics in GAINS.items():
        against = references[reference]
        if against is None:
            continue
        pair = episodes[episodes["method"].isin((AGENT, against))]
        diff = paired_differences(pair, against, confidence, metrics, groups=(GROUP,))
        agent = diff[GROUP][AGENT]
        out["gain"][f"agent_vs_{reference}"] = {
            key: _round(agent[metric][stat]) for metric in metrics
            for key, stat in ((metric, "mean"), (f"{metric}_ci95", "ci95"))}
    for name, flown in ((AGENT, AGENT), *references.items()):
        if flown is not None:
            out[name] = {metric: _round(group[flown][metric]["mean"]) for metric in ABSOLUTE}
    if best is not None:
        out["best_baseline"]["method"] = best
    return out
