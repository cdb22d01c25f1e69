"""Statistics, tables and the map of the real benchmark (:mod:`floodrl.experiment.real_benchmark`).

Per block of tiles (validation, test) and method, over the episodes flown there:

* **mean** of discovery (tiles with targets only: NaN elsewhere), coverage, crash rate and
  shield rate, as the mean over tiles of the per-tile means (every tile flies the same seeds,
  so this is also the mean over episodes), with a 95 % percentile interval from a bootstrap
  that resamples *tiles* within their tile class (:func:`floodrl.experiment.study.bootstrap`
  on the cells of :func:`floodrl.experiment.study.method_grid`, one "run");
* **IQM**, the interquartile mean over the *episodes* (:func:`floodrl.experiment.study.iqm`:
  the ``⌊n/4⌋`` lowest and highest dropped);
* **paired differences** agent − Lawnmower, agent − greedy planner and agent − clone
  (:data:`floodrl.experiment.study.PAIRS`) of discovery and coverage on the same
  ``(tile, episode seed)``, with the same tile bootstrap
  (:func:`floodrl.experiment.study.paired_grids`) and, as a cross-check, a Student-t
  interval over the per-tile mean differences.

Fractions in [0, 1] throughout the JSON; the Markdown shows percent (points for differences).
The map (:func:`gain_map`) draws the store's tile polygons (``index.gpkg``) coloured by the
per-tile agent − Lawnmower discovery difference.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import geopandas as gpd
import numpy as np
import pandas as pd
import shapely
from matplotlib.collections import PolyCollection
from matplotlib.colors import TwoSlopeNorm
from matplotlib.figure import Figure
from numpy.typing import NDArray

from floodrl.experiment.methods import AGENT, LAWNMOWER
from floodrl.experiment.stats import mean_ci
from floodrl.experiment.study import (
    MIN_TILES,
    PAIRS,
    Run,
    bootstrap,
    iqm,
    method_grid,
    paired_frame,
    paired_grids,
    pool_runs,
    weighted_mean,
)

# The metrics summarised per method, and those of the paired differences.
METRICS = ("discovery", "coverage", "crash_rate", "shield_rate")
PAIRED_METRICS = ("discovery", "coverage")
# Columns of per_tile.csv.
PER_TILE_COLUMNS = ("tile_id", "block", "tile_class", "method", "discovery", "coverage",
                    "crash_rate", "shield_rate", "n_targets", "n_episodes",
                    "easting_m", "northing_m")


def _mean_stat(values: NDArray[np.float64]) -> Any:
    """The bootstrap statistic ``(v, w) → (b,)``: the weighted mean of ``values``' cells."""
    return lambda v, w: weighted_mean(values, v, w)


def method_stats(pooled: pd.DataFrame, method: str, n_boot: int, seed: int,
                 confidence: float) -> dict[str, dict[str, Any]]:
    """One method's summary in one block.

    Args:
        pooled: The block's episodes as :func:`floodrl.experiment.study.pool_runs` pools them
            (one run).
        method: The method.
        n_boot: Bootstrap resamples.
        seed: Bootstrap seed.
        confidence: Interval level.

    Returns:
        ``{metric: {"mean", "mean_ci95", "iqm", "n_tiles", "n_episodes"}}``; ``iqm`` over the
        episodes, the interval a tile bootstrap (fractions).
    """
    out: dict[str, dict[str, Any]] = {}
    rows = pooled[pooled["method"] == method]
    for metric in METRICS:
        grid = method_grid(pooled, method, metric)
        mean, ci = bootstrap(_mean_stat(grid.values), grid, n_boot, seed, confidence)
        episodes = rows[metric].to_numpy(np.float64)
        episodes = episodes[np.isfinite(episodes)]
        out[metric] = {"mean": mean, "mean_ci95": ci,
                       "iqm": iqm(episodes) if episodes.size else math.nan,
                       "n_tiles": len(grid.tiles), "n_episodes": int(episodes.size)}
    return out


def pair_stats(pooled: pd.DataFrame, method: str, other: str, n_boot: int, seed: int,
               confidence: float) -> dict[str, dict[str, Any]]:
    """Paired differences ``method − other`` of :data:`PAIRED_METRICS` in one block.

    Returns:
        ``{metric: {"mean", "ci95" (tile bootstrap), "ci95_t_tiles" (Student-t over per-tile
        mean differences), "n_tiles", "n_episodes"}}`` (fractions).
    """
    pairs = paired_frame(pooled, method, other)
    out: dict[str, dict[str, Any]] = {}
    for metric in PAIRED_METRICS:
        _, _, diff = paired_grids(pairs, pooled, metric)
        mean, ci = bootstrap(_mean_stat(diff.values), diff, n_boot, seed, confidence)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            per_tile = np.nanmean(diff.values, axis=0) if diff.values.size else np.zeros(0)
        t_mean, t_half = mean_ci(per_tile, confidence)
        n_eps = int(np.isfinite(pairs[f"{metric}_d"].to_numpy(np.float64)).sum())
        out[metric] = {"mean": mean, "ci95": ci,
                       "ci95_t_tiles": [t_mean - t_half, t_mean + t_half],
                       "n_tiles": len(diff.tiles), "n_episodes": n_eps}
    return out


def block_summary(rows: pd.DataFrame, name: str, n_boot: int, seed: int,
                  confidence: float) -> dict[str, Any]:
    """Every method's summary and the paired differences over one block's episodes.

    Args:
        rows: The block's episode rows (columns of
            :data:`floodrl.experiment.rollout.EPISODE_COLUMNS`), the agent among the methods.
        name: A label of the block (the "run" of the pooled table).
        n_boot: Bootstrap resamples.
        seed: Bootstrap seed.
        confidence: Interval level.

    Returns:
        ``{"tiles", "tiles_with_targets", "episodes_per_tile", "methods": {method: …},
        "paired": {"agent-<other>": …}, "missing_pairs": {…}, "warnings": […]}``.

    Raises:
        ValueError: If the agent flew no episode there, or an episode is repeated.
    """
    pooled = pool_runs([Run(name=name, source=name, episodes=rows)])
    agent = pooled[pooled["method"] == AGENT]
    with_targets = int(agent.loc[np.isfinite(agent["discovery"].to_numpy(np.float64)),
                                 "tile_id"].nunique())
    methods = [str(m) for m in pd.unique(rows["method"])]
    summary: dict[str, Any] = {
        "tiles": int(agent["tile_id"].nunique()),
        "tiles_with_targets": with_targets,
        "episodes_per_tile": int(agent.groupby("tile_id").size().median()),
        "methods": {m: method_stats(pooled, m, n_boot, seed, confidence) for m in methods},
        "paired": {},
        "missing_pairs": {},
        "warnings": [],
    }
    for method, other in PAIRS:
        key = f"{method}-{other}"
        if other not in methods:
            summary["missing_pairs"][key] = f"no episodes of method {other!r}"
            continue
        summary["paired"][key] = pair_stats(pooled, method, other, n_boot, seed, confidence)
    if with_targets < MIN_TILES:
        summary["warnings"].append(
            f"{with_targets} tiles with targets: a bootstrap over so few tiles gives intervals "
            "narrower than they should be, and discovery rests on them alone")
    return summary


def per_tile_table(rows: pd.DataFrame, n_targets: Mapping[str, int],
                   centres: pd.DataFrame) -> pd.DataFrame:
    """Per tile, block and method: the mean over episode seeds of each metric.

    Args:
        rows: Episode rows with a ``block`` column.
        n_targets: Target pixels per tile (damage grade ≥ ``reward.target_min_grade``).
        centres: Indexed by ``tile_id``: ``easting_m``, ``northing_m`` of the tile centres.

    Returns:
        Columns :data:`PER_TILE_COLUMNS`, sorted by block, tile and method.
    """
    groups = rows.groupby(["tile_id", "block", "tile_class", "method"], sort=False)
    table = groups[list(METRICS)].mean().round(6)
    table["n_episodes"] = groups.size()
    table = table.reset_index()
    table["n_targets"] = table["tile_id"].map(n_targets).astype("Int64")
    table["easting_m"] = table["tile_id"].map(centres["easting_m"])
    table["northing_m"] = table["tile_id"].map(centres["northing_m"])
    return table[list(PER_TILE_COLUMNS)].sort_values(["block", "tile_id", "method"],
                                                      ignore_index=True, kind="stable")


def tile_gains(rows: pd.DataFrame, method: str = AGENT, other: str = LAWNMOWER,
               metric: str = "discovery") -> pd.Series:
    """Per tile: the mean over paired episodes of ``method − other`` (NaN without targets)."""
    a = rows.loc[rows["method"] == method, ["tile_id", "seed", metric]]
    b = rows.loc[rows["method"] == other, ["tile_id", "seed", metric]]
    joined = a.merge(b, on=["tile_id", "seed"], suffixes=("_a", "_b"))
    diff = joined[f"{metric}_a"] - joined[f"{metric}_b"]
    return diff.groupby(joined["tile_id"]).mean()


def gain_map(index: gpd.GeoDataFrame, gains: pd.Series, validation: Sequence[str],
             test: Sequence[str], title: str) -> Figure:
    """Map of the store's kept tiles, each flown tile coloured by ``gains`` (points).

    Args:
        index: The store's tile index (``tile_id``, ``split``, polygon geometry, metres).
        gains: Per flown tile, agent − Lawnmower discovery (fraction; NaN: no targets).
        validation: Tile ids of the validation block (outlined in black).
        test: Tile ids of the test tiles (labelled with their id).
        title: The figure's title (names the agent).

    Returns:
        The figure (diverging colormap centred on 0, colour bar in points).
    """
    kept = index[index["split"].astype(str) != "excluded"]
    fig = Figure(figsize=(7.5, 6.5), layout="constrained")
    ax = fig.subplots()

    def polygons(frame: pd.DataFrame) -> list[NDArray[np.float64]]:
        return [np.asarray(shapely.get_coordinates(g.exterior)) / 1000.0
                for g in frame.geometry]

    ax.add_collection(PolyCollection(polygons(kept), facecolor="0.93", edgecolor="0.7",
                                     linewidth=0.4, label="kept, not flown"))
    flown = kept[kept["tile_id"].isin(gains.index)]
    values = 100.0 * flown["tile_id"].map(gains).to_numpy(np.float64)
    finite = np.isfinite(values)
    limit = max(float(np.nanmax(np.abs(values))) if finite.any() else 0.0, 1.0)
    norm = TwoSlopeNorm(vcenter=0.0, vmin=-limit, vmax=limit)
    coloured = PolyCollection(polygons(flown[finite]), array=values[finite], cmap="RdBu",
                              norm=norm, edgecolor="0.3", linewidth=0.5)
    ax.add_collection(coloured)
    if (~finite).any():
        ax.add_collection(PolyCollection(polygons(flown[~finite]), facecolor="white",
                                         edgecolor="0.3", hatch="///", linewidth=0.5))
    fig.colorbar(coloured, ax=ax, shrink=0.8,
                 label="agent − Lawnmower discovery (points; hatched: no targets)")
    block = kept[kept["tile_id"].isin(list(validation))]
    if not block.empty:
        outline = shapely.union_all(np.asarray(block.geometry))
        for ring in shapely.get_parts(shapely.boundary(outline)):
            xy = np.asarray(shapely.get_coordinates(ring)) / 1000.0
            ax.plot(xy[:, 0], xy[:, 1], color="black", linewidth=2.0)
        ax.plot([], [], color="black", linewidth=2.0, label="validation block")
    ax.legend(loc="lower right", fontsize=8)
    labelled = flown[flown["tile_id"].isin(list(test))]
    centres = shapely.centroid(np.asarray(labelled.geometry))
    x0, y0, x1, y1 = kept.total_bounds / 1000.0
    size = float(np.clip(60.0 / max(x1 - x0, y1 - y0, 1.0), 4.5, 10.0))  # points
    for tile_id, point in zip(labelled["tile_id"], centres, strict=True):
        ax.text(point.x / 1000.0, point.y / 1000.0, str(tile_id).replace("_", "\n"),
                ha="center", va="center", fontsize=size, linespacing=0.9,
                bbox={"boxstyle": "round,pad=0.1", "facecolor": "white", "alpha": 0.6,
                      "linewidth": 0})
    ax.set_xlim(x0 - 0.5, x1 + 0.5)
    ax.set_ylim(y0 - 0.5, y1 + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("easting (km, EPSG:25832)")
    ax.set_ylabel("northing (km)")
    ax.set_title(title, fontsize=10)
    return fig


def _pct(value: Any, signed: bool = False) -> str:
    if value is None or not np.isfinite(value):
        return "–"
    return f"{100 * value:+.1f}" if signed else f"{100 * value:.1f}"


def _ci(ci: Sequence[Any], signed: bool = False) -> str:
    return f"[{_pct(ci[0], signed)}, {_pct(ci[1], signed)}]"


def store_markdown(report: Mapping[str, Any]) -> str:
    """One store's report as Markdown: per block, the method table, the paired differences and
    the priors' ROC-AUC (percent; differences in points)."""
    lines = [f"## {report['store']}: {report['agent_label']} on {report['description']}", "",
             f"{report['tiles_flown']} tiles flown × {report['n_seeds']} episode seeds; "
             f"means with 95 % tile-bootstrap intervals ({report['bootstrap']['n_boot']} "
             "resamples of tiles within their class), IQM over episodes.", "",
             f"Blocks: {report['block_rule']}", ""]
    prior_of = report["prior_of"]
    for block, summary in report["blocks"].items():
        ids = report["block_tiles"][block]
        lines += [f"### {block} block: {summary['tiles']} tiles flown "
                  f"({summary['tiles_with_targets']} with targets) of {len(ids)}", "",
                  "| method | prior | discovery [95 % CI] | discovery IQM | coverage [95 % CI] "
                  "| coverage IQM | crash rate | shield rate | tiles with targets |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for method, stats in summary["methods"].items():
            d, c = stats["discovery"], stats["coverage"]
            lines.append(
                f"| `{method}` | {prior_of.get(method, '–')} | {_pct(d['mean'])} "
                f"{_ci(d['mean_ci95'])} | {_pct(d['iqm'])} | {_pct(c['mean'])} "
                f"{_ci(c['mean_ci95'])} | {_pct(c['iqm'])} | "
                f"{_pct(stats['crash_rate']['mean'])} | {_pct(stats['shield_rate']['mean'])} | "
                f"{d['n_tiles']} |")
        lines += ["", "| paired | metric | mean difference [95 % tile bootstrap] (points) | "
                  "t over tiles | tiles |", "|---|---|---|---|---|"]
        for pair, stats in summary["paired"].items():
            for metric, s in stats.items():
                lines.append(f"| {pair} | {metric} | {_pct(s['mean'], True)} "
                             f"{_ci(s['ci95'], True)} | {_ci(s['ci95_t_tiles'], True)} | "
                             f"{s['n_tiles']} |")
        for pair, why in summary["missing_pairs"].items():
            lines.append(f"\n{pair}: not computed, {why}.")
        priors = report["priors"].get(block, {})
        if priors:
            lines += ["", "Prior ROC-AUC on the block's AOI pixels (building pixels only in "
                      "brackets):", ""]
            for prior, score in priors.items():
                lines.append(f"- {prior} ({report['prior_sources'][prior]}): "
                             f"{score['roc_auc']:.3f} ({score['roc_auc_buildings']:.3f})")
        for caution in summary["warnings"]:
            lines.append(f"\nCaution: {caution}.")
        lines.append("")
    lines += [f"Caution: {caution}.\n" for caution in report.get("cautions", [])]
    return "\n".join(lines)
