"""Fig. 4 of the paper: the retrained Pareto candidates against the Lawnmower on the test tiles.

Drawn from the per-episode table the HPO selection writes (``reports/hpo/candidates_episodes.
csv``, the columns of :data:`floodrl.experiment.rollout.EPISODE_COLUMNS`, one method per
candidate named ``trial_<n>`` plus ``lawnmower``) and the chosen method of
``reports/hpo/selection.json``; the figures stage may call :func:`fig4_candidates` with the same
two inputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.figure import Figure

from floodrl.experiment.figures_style import save_figure
from floodrl.experiment.stats import summarize

LAWNMOWER = "lawnmower"


def _label(method: str, chosen: str) -> str:
    if method == LAWNMOWER:
        return "Lawnmower"
    name = method.replace("trial_", "trial ") if method.startswith("trial_") else method
    return f"{name} (chosen)" if method == chosen else name


def _bounded_error(mean: float, half: float) -> np.ndarray:
    """Asymmetric error bar in percent, clipped to [0, 100] % (a rate cannot leave it)."""
    h = float(np.nan_to_num(half))
    return 100 * np.array([[min(h, max(mean, 0.0))], [min(h, max(1.0 - mean, 0.0))]])


def fig4_candidates(episodes: pd.DataFrame, chosen: str, path: Path, confidence: float = 0.95,
                    dpi: int = 110) -> Path:
    """Mean discovery (y) vs mean coverage (x) per method on the test tiles, in percent.

    Args:
        episodes: Per-episode rows (``method``, ``tile_class``, ``coverage``, ``discovery``, …).
        chosen: Method name of the chosen agent (a blue square); other candidates are
            triangles, the Lawnmower a black circle. Bars are the ``confidence`` intervals.
        path: PNG to write (temporary file, then renamed).
        confidence: Interval level.
        dpi: Resolution.

    Raises:
        ValueError: If ``chosen`` is not a method of ``episodes``.
    """
    summary = summarize(episodes, confidence)["all"]
    if chosen not in summary:
        raise ValueError(f"fig4: chosen method {chosen!r} not in the episode table "
                         f"({', '.join(summary)})")
    fig = Figure(figsize=(6.6, 5.2))
    ax = fig.subplots()
    others = [m for m in summary if m not in (chosen, LAWNMOWER)]
    palette = colormaps["tab10"]
    styles: dict[str, tuple[str, object]] = {chosen: ("s", "tab:blue"), LAWNMOWER: ("o", "black")}
    for i, method in enumerate(others):  # tab10 without the chosen blue and the grey
        styles[method] = ("^", palette((1, 2, 3, 4, 5, 6, 8, 9)[i % 8]))
    for method in [*others, LAWNMOWER, chosen]:
        if method not in summary:
            continue
        metrics = summary[method]
        marker, color = styles[method]
        cov, disc = metrics["coverage"], metrics["discovery"]
        ax.errorbar(100 * cov["mean"], 100 * disc["mean"],
                    xerr=_bounded_error(cov["mean"], cov["ci95"]),
                    yerr=_bounded_error(disc["mean"], disc["ci95"]),
                    fmt=marker, color=color, markersize=11 if method == chosen else 8, capsize=4,
                    label=_label(method, chosen), zorder=3 if method == chosen else 2)
    ax.set_xlabel("mean coverage (%)")
    ax.set_ylabel("mean discovery rate (%)")
    n = len(others) + 1
    ax.set_title(f"{n} retrained Pareto candidates vs the Lawnmower, test tiles\n"
                 f"(means, {100 * confidence:.0f} % intervals)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    return save_figure(fig, path, dpi)
