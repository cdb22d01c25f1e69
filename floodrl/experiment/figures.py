"""The paper's figures, regenerated from the pipeline's outputs (matplotlib, Agg backend).

Fig. 1 (the layers of a tile), 3 (spawns), 4 (discovery vs coverage) and 5 (time to discovery)
are here, with the stage :func:`run_figures`; Fig. 2, 6 and the GIF, which fly an episode, are in
:mod:`floodrl.experiment.figures_episode`, and what all share (labels, colours, legends of the
categorical layers) in :mod:`floodrl.experiment.figures_style`. Every figure is written
atomically (:mod:`floodrl.io`). Figures are built with the object-oriented API (no pyplot), so
no GUI backend and no global figure state are involved; the ``*_figure`` functions return the
:class:`~matplotlib.figure.Figure` (what the tests inspect), the others save it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from numpy.typing import ArrayLike
from tqdm import tqdm

from floodrl import paths
from floodrl.config import Params
from floodrl.experiment.evaluate import evaluate_methods
from floodrl.experiment.figures_episode import episode_gif, fig2_observation, fig6_trajectories
from floodrl.experiment.figures_style import (
    DAMAGE_CMAP,
    DRONE_COLORS,
    FLOOD_CLASSES,
    INFRA_CLASSES,
    METHOD_COLORS,
    METHOD_LABELS,
    class_handles,
    class_image,
    damage_handles,
    extent,
    fleet_env,
    has_dem,
    method_labels,
    save_figure,
    write_no_dem,
)
from floodrl.experiment.methods import AGENT, LAWNMOWER, agent_method
from floodrl.experiment.prior_channels import context_tiles, saved_prior
from floodrl.experiment.stage_inputs import ENV_SECTIONS, load_split, sections
from floodrl.experiment.stats import summarize
from floodrl.experiment.tracking import log_artifacts, stage_run
from floodrl.io import staged_outputs
from floodrl.tile import Tile

# Fig. 4: each axis spans at least this many percentage points, so that a gap of one or two
# points between methods looks as small as it is.
MIN_AXIS_SPAN = 20.0


def pick_tile(tiles: Sequence[Tile], tile_id: str | None) -> Tile:
    """The tile named ``tile_id``, or the one with the most damaged pixels.

    Raises:
        ValueError: If ``tile_id`` is not among ``tiles``.
    """
    if not tiles:
        raise ValueError("figures: no tiles to draw")
    if tile_id is None:
        return max(tiles, key=lambda t: int(np.count_nonzero(t.damage)))
    for tile in tiles:
        if tile.tile_id == tile_id:
            return tile
    raise ValueError(f"figures.tile: tile {tile_id!r} is not a test tile")


def fig1_figure(tile: Tile) -> Figure:
    """Fig. 1: the layers of one tile — terrain, infrastructure, flood extent, damage.

    One subfigure per layer, so each one's key sits under its own panel and nothing overlaps
    the next: the terrain (continuous, normalised 0–255) has a colour bar; the categorical
    layers (infrastructure bands, flood extent, damage grades) a legend with one entry per
    class. A tile without DEM has "no DEM" written on its terrain panel.
    """
    fig = Figure(figsize=(17, 5.6), layout="constrained")
    panels = list(np.ravel(np.asarray(fig.subfigures(1, 4), dtype=object)))
    axes = [panel.subplots() for panel in panels]
    ext = extent(tile)
    image = axes[0].imshow(tile.dem, cmap="terrain", origin="upper", extent=ext, vmin=0,
                           vmax=255, interpolation="nearest")
    panels[0].colorbar(image, ax=axes[0], location="bottom", shrink=0.85,
                       label="height, normalised over the AOI (0–255)")
    if not has_dem(tile):
        write_no_dem(axes[0])
    axes[1].imshow(class_image(tile.infra, INFRA_CLASSES), origin="upper", extent=ext,
                   interpolation="nearest")
    axes[2].imshow(class_image(tile.flood, FLOOD_CLASSES), origin="upper", extent=ext,
                   interpolation="nearest")
    axes[3].imshow(np.ma.masked_equal(tile.damage, 0), cmap=DAMAGE_CMAP, origin="upper",
                   extent=ext, vmin=0, vmax=3, interpolation="nearest")
    keys = (class_handles(INFRA_CLASSES), class_handles(FLOOD_CLASSES), damage_handles())
    for panel, handles in zip(panels[1:], keys, strict=True):
        panel.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=9,
                     frameon=False)
    for i, (ax, title) in enumerate(zip(axes, ("Terrain (DEM)", "Infrastructure (OSM bands)",
                                               "Flood extent (EMS)", "Damage grade (EMS)"),
                                        strict=True)):
        ax.set_title(title)
        ax.set_xlabel("x (m)")
        if i:
            ax.tick_params(labelleft=False)
    axes[0].set_ylabel("y (m)")
    fig.suptitle(f"Tile {tile.tile_id}: {int(np.count_nonzero(tile.damage))} damaged px, "
                 f"{int(np.count_nonzero(tile.flood))} flooded px")
    return fig


def fig1_layers(tile: Tile, path: Path, dpi: int = 110) -> Path:
    """Save :func:`fig1_figure` to ``path``."""
    return save_figure(fig1_figure(tile), path, dpi)


def fig3_spawns(tile: Tile, params: Params, n_samples: int, path: Path, dpi: int = 110) -> Path:
    """Fig. 3: start poses of ``n_samples`` episodes under each spawn strategy."""
    fig = Figure(figsize=(11, 5.4), layout="constrained")
    axes = fig.subplots(1, 2)
    h, w = tile.size_m
    for ax, mode, title in zip(axes, ("uniform_sector", "gaussian_formation"),
                               ("Training: uniform sector", "Testing: Gaussian formation"),
                               strict=True):
        env = fleet_env([tile], params, mode)
        for seed in range(n_samples):
            env.reset(seed=seed, options={"tile_index": 0})
            poses = np.asarray(env.trajectory)[0]
            for d, (x, y, theta) in enumerate(poses):
                color = DRONE_COLORS[d % len(DRONE_COLORS)]
                ax.scatter([x], [y], s=12, color=color, label=f"drone {d + 1}" if seed == 0
                           else None)
                ax.arrow(x, y, 40 * math.cos(theta), 40 * math.sin(theta), width=3,
                         color=color, alpha=0.5, length_includes_head=True)
        ax.add_patch(Rectangle((0, 0), w, h, fill=False, edgecolor="black"))
        ax.set_xlim(-50, w + 50)
        ax.set_ylim(-50, h + 50)
        ax.set_aspect("equal")
        ax.set_title(f"{title} ({n_samples} episodes)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="upper right", fontsize=8)
    return save_figure(fig, path, dpi)


def axis_range(values: ArrayLike, min_span: float = MIN_AXIS_SPAN,
               bounds: tuple[float, float] = (0.0, 100.0), step: float = 5.0
               ) -> tuple[float, float]:
    """Axis limits that show ``values`` without magnifying their differences.

    The values' range padded by a tenth, widened to at least ``min_span`` around its middle,
    kept inside ``bounds`` and rounded out to multiples of ``step``.

    Args:
        values: What the axis must show (e.g. interval ends, percent); NaN ignored.
        min_span: The least span of the axis, in the values' unit.
        bounds: The axis never extends beyond these.
        step: Limits are multiples of this.

    Returns:
        ``(lo, hi)`` with ``hi − lo ≥ min(min_span, bounds[1] − bounds[0])``.
    """
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    lo, hi = (float(v.min()), float(v.max())) if v.size else bounds
    pad = 0.1 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    if hi - lo < min_span:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.5 * min_span, mid + 0.5 * min_span
    if lo < bounds[0]:
        lo, hi = bounds[0], hi + bounds[0] - lo
    if hi > bounds[1]:
        lo, hi = max(bounds[0], lo - (hi - bounds[1])), bounds[1]
    return (max(bounds[0], step * math.floor(lo / step + 1e-9)),
            min(bounds[1], step * math.ceil(hi / step - 1e-9)))


def fig4_figure(episodes: pd.DataFrame, confidence: float, chosen: str = AGENT,
                labels: Mapping[str, str] = METHOD_LABELS) -> Figure:
    """Fig. 4: mean discovery vs mean coverage per method on the test tiles, with intervals.

    Each axis spans at least :data:`MIN_AXIS_SPAN` percentage points (:func:`axis_range`), and
    the title says which intervals are shown, so a small gap is drawn small. Later baselines
    and HPO candidates appear as further methods of the episode table.
    """
    summary = summarize(episodes, confidence)["all"]
    fig = Figure(figsize=(6.8, 5.6), layout="constrained")
    ax = fig.subplots()
    xs: list[float] = []
    ys: list[float] = []
    for i, (method, metrics) in enumerate(summary.items()):
        cov, disc = metrics["coverage"], metrics["discovery"]
        x, y = 100 * cov["mean"], 100 * disc["mean"]
        dx, dy = 100 * np.nan_to_num(cov["ci95"]), 100 * np.nan_to_num(disc["ci95"])
        xs += [x - dx, x + dx]
        ys += [y - dy, y + dy]
        color = METHOD_COLORS.get(method, colormaps["tab10"](i + 2))
        marker = "s" if method == chosen else ("o" if method == LAWNMOWER else "^")
        ax.errorbar(x, y, xerr=dx, yerr=dy, fmt=marker, color=color, markersize=9, capsize=4,
                    label=labels.get(method, method))
    x_lo, x_hi = axis_range(xs)
    y_lo, y_hi = axis_range(ys)
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(y_lo, y_hi)
    ax.set_xlabel(f"mean coverage (%), {x_lo:g}–{x_hi:g} shown")
    ax.set_ylabel(f"mean discovery rate (%), {y_lo:g}–{y_hi:g} shown")
    ax.set_title(f"Test tiles: discovery vs coverage ({100 * confidence:.0f} % intervals;\n"
                 f"each axis spans at least {MIN_AXIS_SPAN:g} points)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
    return fig


def fig4_discovery_vs_coverage(episodes: pd.DataFrame, confidence: float, path: Path,
                               dpi: int = 110,
                               chosen: str = AGENT,
                               labels: Mapping[str, str] = METHOD_LABELS) -> Path:
    """Save :func:`fig4_figure` to ``path``."""
    return save_figure(fig4_figure(episodes, confidence, chosen, labels), path, dpi)


def fig5_time_to_discovery(curves: pd.DataFrame, path: Path, dpi: int = 110,
                           labels: Mapping[str, str] = METHOD_LABELS) -> Path:
    """Fig. 5: mean discovery over mission time per method with its confidence band (the
    y axis from 0 %)."""
    fig = Figure(figsize=(7.2, 4.6), layout="constrained")
    ax = fig.subplots()
    methods = [c for c in curves.columns
               if c != "t_s" and not c.endswith("_lo") and not c.endswith("_hi")]
    for i, method in enumerate(methods):
        color = METHOD_COLORS.get(method, colormaps["tab10"](i + 2))
        ax.plot(curves["t_s"], 100 * curves[method], color=color,
                label=labels.get(method, method))
        ax.fill_between(curves["t_s"], 100 * curves[f"{method}_lo"],
                        100 * curves[f"{method}_hi"], color=color, alpha=0.2)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("damage discovered (%)")
    ax.set_title("Time to discovery on the test tiles (mean, 95 % band)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=9)
    return save_figure(fig, path, dpi)


def episode_scores(rows: pd.DataFrame, tile_id: str, seed: int) -> dict[str, dict[str, float]]:
    """``method → {"discovery", "coverage"}`` of the episode ``(tile_id, seed)`` (fractions)."""
    mine = rows[(rows["tile_id"].astype(str) == str(tile_id)) & (rows["seed"] == seed)]
    return {str(m): {"discovery": float(d), "coverage": float(c)}
            for m, d, c in zip(mine["method"], mine["discovery"].to_numpy(np.float64),
                               mine["coverage"].to_numpy(np.float64), strict=True)}


def run_figures(params: Params, root: Path, progress: bool = True) -> dict[str, str]:
    """Stage ``figures``: Fig. 1–6 and the episode GIF into ``reports/figures/``.

    Fig. 4 and 5 come from the evaluate stage's outputs; Fig. 2, 6 and the GIF re-fly one
    evaluation episode (tile ``figures.tile``, seed ``evaluate.seed + figures.seed``), which is
    the same episode as in the evaluation since both are seeded alike.

    Args:
        params: All parameters.
        root: Repository root.
        progress: Show a progress bar over the figures (stderr).
    """
    # Read once for the context channels, the episode and the GIF.
    prior = saved_prior(root)
    tiles = context_tiles(load_split(params, root, "test"), params.observation,
                          root / paths.PRIOR, prior)
    logged = sections(params, (*ENV_SECTIONS, "figures", "evaluate"))
    files = {key: paths.FIGURES_DIR / name for key, name in paths.FIGURE_FILES.items()}
    for needed in (paths.EPISODES, paths.DISCOVERY_CURVE):
        if not (root / needed).is_file():
            raise FileNotFoundError(f"{root / needed}: not found (run `dvc repro evaluate`)")
    # Written aside and moved into place together at the end (floodrl.io.OutputSet).
    with staged_outputs(root, [*files.values(), paths.run_record("figures")]) as staged:
        out = {key: staged[path] for key, path in files.items()}
        with stage_run("figures", logged, root, params.data.scenario,
                       record=staged[paths.run_record("figures")]):
            tile = pick_tile(tiles, params.figures.tile)
            seed = params.evaluate.seed + params.figures.seed
            dpi = params.figures.dpi
            labels = method_labels(root / paths.TRAIN_METRICS)
            flown: dict[str, Any] = {}

            def fly() -> None:
                flown["table"] = evaluate_methods(params, root, [tile],
                                                  keep_trajectories=[(tile.tile_id, seed)],
                                                  seeds=[seed], fit_baselines_now=False,
                                                  prior=prior)

            def fig6() -> None:
                table = flown["table"]
                methods = [LAWNMOWER, AGENT] + sorted(
                    {m for m, _, _ in table.trajectories} - {LAWNMOWER, AGENT})
                fig6_trajectories(tile, {m: table.trajectories[(m, tile.tile_id, seed)]
                                         for m in methods
                                         if (m, tile.tile_id, seed) in table.trajectories},
                                  out["fig6"], dpi, footprint_m=params.sensor.footprint_m,
                                  scores=episode_scores(table.rows, tile.tile_id, seed),
                                  labels=labels)

            steps: list[tuple[str, Callable[[], object]]] = [
                ("episode", fly),
                ("fig1", lambda: fig1_layers(tile, out["fig1"], dpi)),
                ("fig2", lambda: fig2_observation(tile, params, seed, out["fig2"], dpi)),
                ("fig3", lambda: fig3_spawns(tile, params, params.figures.n_spawn_samples,
                                             out["fig3"], dpi)),
                ("fig4", lambda: fig4_discovery_vs_coverage(
                    pd.read_csv(root / paths.EPISODES), params.evaluate.confidence,
                    out["fig4"], dpi, labels=labels)),
                ("fig5", lambda: fig5_time_to_discovery(
                    pd.read_csv(root / paths.DISCOVERY_CURVE), out["fig5"], dpi,
                    labels=labels)),
                ("fig6", fig6),
                ("gif", lambda: episode_gif(
                    tile, agent_method(root / paths.MODEL, params, [tile], prior), params, seed,
                    out["gif"], params.figures.gif_fps, params.figures.gif_every,
                    label=labels[AGENT])),
            ]
            with tqdm(steps, desc="figures", unit="fig", disable=not progress) as bar:
                for name, step in bar:
                    bar.set_postfix_str(name)
                    step()
            log_artifacts(list(out.values()), "figures")
    return {key: str(path) for key, path in files.items()}
