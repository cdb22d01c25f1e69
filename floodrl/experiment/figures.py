"""The paper's figures, regenerated from the pipeline's outputs (matplotlib, Agg backend).

World frame as in :mod:`floodrl.sim.kernels`: metres from the tile's south-west corner, ``x``
east, ``y`` north; tile row 0 is the north edge, so layers are drawn with ``origin="upper"`` and
``extent=(0, W, 0, H)``. Every figure is written atomically (:mod:`floodrl.io`). Figures are
built with the object-oriented API (no pyplot), so no GUI backend and no global figure state
are involved.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from numpy.typing import NDArray

from floodrl import paths
from floodrl.config import Params
from floodrl.experiment.evaluate import evaluate_methods
from floodrl.experiment.methods import AGENT, CLONE, LAWNMOWER, agent_method
from floodrl.experiment.prior_channels import context_tiles
from floodrl.experiment.stage_inputs import ENV_SECTIONS, load_split, sections
from floodrl.experiment.stats import summarize
from floodrl.experiment.tracking import log_artifacts, stage_run
from floodrl.io import atomic_path, staged_outputs
from floodrl.sim.env import FleetCoverageEnv, layer_window_m
from floodrl.tile import Tile

METHOD_COLORS = {AGENT: "tab:blue", CLONE: "tab:cyan", LAWNMOWER: "tab:red"}
# The agent's label says what made it (reports/train/metrics.json "agent_label", see
# method_labels); "agent" when that file is absent.
METHOD_LABELS = {AGENT: "agent", CLONE: "clone (step 0)", LAWNMOWER: "Lawnmower"}


def method_labels(train_metrics: Path) -> dict[str, str]:
    """Legend labels, the agent's from the train stage's metrics (e.g. ``clone + ExIt``)."""
    labels = dict(METHOD_LABELS)
    if train_metrics.is_file():
        label = json.loads(train_metrics.read_text()).get("agent_label")
        if isinstance(label, str) and label:
            labels[AGENT] = f"agent ({label})"
    return labels
DRONE_COLORS = ("white", "gold", "red")
DAMAGE_CMAP = ListedColormap(["#00000000", "#ffd08a", "#ff8c00", "#b33c00"])


def save_figure(fig: Figure, path: Path, dpi: int) -> Path:
    """Save ``fig`` to ``path`` atomically, in the format its suffix names (PNG without one)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=path.suffix.lstrip(".") or "png")
    return path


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


def _extent(tile: Tile) -> tuple[float, float, float, float]:
    h, w = tile.size_m
    return (0.0, w, 0.0, h)


def _background(ax: Any, tile: Tile) -> None:
    """Terrain in grey, infrastructure faint, flood in blue and damage in orange."""
    ext = _extent(tile)
    ax.imshow(tile.dem, cmap="gray", origin="upper", extent=ext, alpha=0.9)
    infra = np.ma.masked_equal(tile.infra, 0)
    ax.imshow(infra, cmap="bone", origin="upper", extent=ext, alpha=0.45, vmin=0, vmax=255)
    flood = np.ma.masked_equal(tile.flood, 0)
    ax.imshow(flood, cmap=ListedColormap(["#1f77b4"]), origin="upper", extent=ext, alpha=0.45)
    damage = np.ma.masked_equal(tile.damage, 0)
    ax.imshow(damage, cmap=DAMAGE_CMAP, origin="upper", extent=ext, vmin=0, vmax=3,
              interpolation="nearest")
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def fig1_layers(tile: Tile, path: Path, dpi: int = 110) -> Path:
    """Fig. 1: the layers of one tile — terrain, infrastructure, flood extent, damage."""
    fig = Figure(figsize=(16, 4.4))
    axes = fig.subplots(1, 4)
    ext = _extent(tile)
    panels = [
        (tile.dem, "terrain", "DEM (normalised)"),
        (tile.infra, "gray", "Infrastructure (OSM bands)"),
        (tile.flood, "Blues", "Flood extent (EMS)"),
        (tile.damage, DAMAGE_CMAP, "Damage grade (EMS)"),
    ]
    for ax, (layer, cmap, title) in zip(axes, panels, strict=True):
        vmax = 3 if layer is tile.damage else (1 if layer is tile.flood else 255)
        image = ax.imshow(layer, cmap=cmap, origin="upper", extent=ext, vmin=0, vmax=vmax,
                          interpolation="nearest")
        ax.set_title(title)
        ax.set_xlabel("x (m)")
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    axes[0].set_ylabel("y (m)")
    fig.suptitle(f"Tile {tile.tile_id}: {int(np.count_nonzero(tile.damage))} damaged px, "
                 f"{int(np.count_nonzero(tile.flood))} flooded px")
    return save_figure(fig, path, dpi)


def _env(tiles: Sequence[Tile], params: Params, spawn_mode: str,
         render_mode: str | None = None) -> FleetCoverageEnv:
    """A single env on ``tiles`` with ``params``' sections and the given spawn mode."""
    return FleetCoverageEnv(list(tiles), fleet=params.fleet, sensor=params.sensor,
                            observation=params.observation, reward=params.reward,
                            spawn=params.spawn, spawn_mode=spawn_mode, render_mode=render_mode)


def fig2_observation(tile: Tile, params: Params, seed: int, path: Path, dpi: int = 110,
                     decisions: int = 12) -> Path:
    """Fig. 2: the egocentric channels of drone 1 after ``decisions`` straight decisions.

    The coverage channel spans ``observation.coverage_window_m``, the other three the layer
    window (``observation.layer_window_m``, by default the camera footprint); the yellow dotted
    squares mark the camera footprint on every channel that is wider than it. With
    ``observation.context_window_m`` three more panels show the context channels (the damage
    prior over the layer window, and the prior and coverage over the context window).
    """
    env = _env([tile], params, params.spawn.test)
    obs, _ = env.reset(seed=seed, options={"tile_index": 0})
    straight = np.ones(params.fleet.n_drones, dtype=np.int64)
    for _ in range(decisions):
        obs, _, terminated, truncated, _ = env.step(straight)
        if terminated or truncated:
            break
    image = obs["image"]
    context_m = params.observation.context_window_m
    titles = ["Terrain (DEM)", "Infrastructure (OSM)", "Flood / damage", "Coverage history"]
    if context_m is not None:
        titles += ["Damage prior", f"Damage prior ({context_m:g} m)",
                   f"Coverage ({context_m:g} m)"]
    fig = Figure(figsize=(3.75 * len(titles), 4))
    axes = fig.subplots(1, len(titles))
    crop = params.observation.crop_px
    for c, (ax, title) in enumerate(zip(axes, titles, strict=True)):
        ax.imshow(image[c], cmap="magma" if c in (2, 4, 5) else "gray", vmin=0, vmax=255,
                  interpolation="nearest")
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])
    layers_m = layer_window_m(params.sensor, params.observation)
    footprint = params.sensor.footprint_m
    windows = [layers_m, layers_m, layers_m, params.observation.coverage_window_m]
    if context_m is not None:
        windows += [layers_m, context_m, context_m]
    for c, window in enumerate(windows):
        if window <= footprint:
            continue
        side = crop * footprint / window
        off = (crop - side) / 2 - 0.5
        axes[c].add_patch(Rectangle((off, off), side, side, fill=False, edgecolor="yellow",
                                    linestyle=":", linewidth=2))
    fig.suptitle(f"Egocentric observation of drone 1 (heading up), tile {tile.tile_id}: "
                 f"layers over {layers_m:g} m (damage inside the {footprint:g} m footprint), "
                 f"coverage over {params.observation.coverage_window_m:g} m")
    return save_figure(fig, path, dpi)


def fig3_spawns(tile: Tile, params: Params, n_samples: int, path: Path, dpi: int = 110) -> Path:
    """Fig. 3: start poses of ``n_samples`` episodes under each spawn strategy."""
    fig = Figure(figsize=(11, 5.4))
    axes = fig.subplots(1, 2)
    h, w = tile.size_m
    for ax, mode, title in zip(axes, ("uniform_sector", "gaussian_formation"),
                               ("Training: uniform sector", "Testing: Gaussian formation"),
                               strict=True):
        env = _env([tile], params, mode)
        for seed in range(n_samples):
            env.reset(seed=seed, options={"tile_index": 0})
            poses = np.asarray(env.trajectory)[0]
            for d, (x, y, theta) in enumerate(poses):
                color = colormaps["tab10"](d)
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


def fig4_discovery_vs_coverage(episodes: pd.DataFrame, confidence: float, path: Path,
                               dpi: int = 110,
                               chosen: str = AGENT,
                               labels: Mapping[str, str] = METHOD_LABELS) -> Path:
    """Fig. 4: mean discovery vs mean coverage per method on the test tiles, 95 % intervals.

    Later baselines and HPO candidates appear as further methods of the episode table.
    """
    summary = summarize(episodes, confidence)["all"]
    fig = Figure(figsize=(6.4, 5.2))
    ax = fig.subplots()
    for i, (method, metrics) in enumerate(summary.items()):
        cov, disc = metrics["coverage"], metrics["discovery"]
        color = METHOD_COLORS.get(method, colormaps["tab10"](i + 2))
        marker = "s" if method == chosen else ("o" if method == LAWNMOWER else "^")
        ax.errorbar(100 * cov["mean"], 100 * disc["mean"], xerr=100 * np.nan_to_num(cov["ci95"]),
                    yerr=100 * np.nan_to_num(disc["ci95"]), fmt=marker, color=color,
                    markersize=9, capsize=4, label=labels.get(method, method))
    ax.set_xlabel("mean coverage (%)")
    ax.set_ylabel("mean discovery rate (%)")
    ax.set_title(f"Test tiles: discovery vs coverage ({100 * confidence:.0f} % intervals)")
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path, dpi)


def fig5_time_to_discovery(curves: pd.DataFrame, path: Path, dpi: int = 110,
                           labels: Mapping[str, str] = METHOD_LABELS) -> Path:
    """Fig. 5: mean discovery over mission time per method with its confidence band."""
    fig = Figure(figsize=(7.2, 4.6))
    ax = fig.subplots()
    methods = [c for c in curves.columns
               if c != "t_s" and not c.endswith("_lo") and not c.endswith("_hi")]
    for i, method in enumerate(methods):
        color = METHOD_COLORS.get(method, colormaps["tab10"](i + 2))
        ax.plot(curves["t_s"], 100 * curves[method], color=color,
                label=labels.get(method, method))
        ax.fill_between(curves["t_s"], 100 * curves[f"{method}_lo"],
                        100 * curves[f"{method}_hi"], color=color, alpha=0.2)
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("damage discovered (%)")
    ax.set_title("Time to discovery on the test tiles (mean, 95 % band)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    return save_figure(fig, path, dpi)


def fig6_trajectories(tile: Tile, trajectories: Mapping[str, NDArray[np.float64]],
                      path: Path, dpi: int = 110,
                      labels: Mapping[str, str] = METHOD_LABELS) -> Path:
    """Fig. 6: the fleet's paths of each method on the same tile and spawn.

    Background: terrain (grey), flood water (blue), damaged buildings (orange). Drone 3 is red.
    """
    cols = min(len(trajectories), 3)
    rows = -(-len(trajectories) // cols)
    fig = Figure(figsize=(6.2 * cols, 6 * rows))
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax in axes[len(trajectories):]:
        ax.set_visible(False)
    for ax, (method, traj) in zip(axes, trajectories.items(), strict=False):
        _background(ax, tile)
        traj = np.asarray(traj)
        for d in range(traj.shape[1]):
            color = DRONE_COLORS[d % len(DRONE_COLORS)]
            ax.plot(traj[:, d, 0], traj[:, d, 1], color=color, linewidth=2,
                    label=f"drone {d + 1}")
            ax.scatter(traj[0, d, 0], traj[0, d, 1], color=color, marker="o", s=30,
                       edgecolors="black", zorder=3)
        ax.set_title(labels.get(method, method))
        ax.legend(loc="lower right", fontsize=8, facecolor="lightgray")
    fig.suptitle(f"Trajectories on tile {tile.tile_id} (flood blue, damage orange)")
    return save_figure(fig, path, dpi)


def episode_gif(tile: Tile, agent: Any, params: Params, seed: int, path: Path, fps: int = 12,
                every: int = 1) -> Path:
    """An animated GIF of the agent's episode on ``tile`` (``env.render()`` frames).

    Args:
        every: Keep every this many decisions as a frame.
    """
    env = _env([tile], params, params.spawn.test, render_mode="rgb_array")
    obs, _ = env.reset(seed=seed, options={"tile_index": 0})
    frames = [np.asarray(env.render())]
    done, k = False, 0
    while not done:
        batch = {key: value[None] for key, value in obs.items()}
        action, _ = agent.predict(batch, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(np.asarray(action)[0])
        done = bool(terminated or truncated)
        k += 1
        if k % every == 0 or done:
            frames.append(np.asarray(env.render()))
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=int(1000 / fps), loop=0)
    return path


def run_figures(params: Params, root: Path) -> dict[str, str]:
    """Stage ``figures``: Fig. 1–6 and the episode GIF into ``reports/figures/``.

    Fig. 4 and 5 come from the evaluate stage's outputs; Fig. 2, 6 and the GIF re-fly one
    evaluation episode (tile ``figures.tile``, seed ``evaluate.seed + figures.seed``), which is
    the same episode as in the evaluation since both are seeded alike.
    """
    tiles = context_tiles(load_split(params, root, "test"), params.observation,
                          root / paths.PRIOR)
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
            table = evaluate_methods(params, root, [tile],
                                     keep_trajectories=[(tile.tile_id, seed)],
                                     seeds=[seed], fit_baselines_now=False)
            rows = pd.read_csv(root / paths.EPISODES)
            curves = pd.read_csv(root / paths.DISCOVERY_CURVE)
            dpi = params.figures.dpi
            fig1_layers(tile, out["fig1"], dpi)
            fig2_observation(tile, params, seed, out["fig2"], dpi)
            fig3_spawns(tile, params, params.figures.n_spawn_samples, out["fig3"], dpi)
            labels = method_labels(root / paths.TRAIN_METRICS)
            fig4_discovery_vs_coverage(rows, params.evaluate.confidence, out["fig4"], dpi,
                                       labels=labels)
            fig5_time_to_discovery(curves, out["fig5"], dpi, labels=labels)
            methods = [LAWNMOWER, AGENT] + sorted(
                {m for m, _, _ in table.trajectories} - {LAWNMOWER, AGENT})
            fig6_trajectories(tile, {m: table.trajectories[(m, tile.tile_id, seed)]
                                     for m in methods
                                     if (m, tile.tile_id, seed) in table.trajectories},
                              out["fig6"], dpi, labels=labels)
            episode_gif(tile, agent_method(root / paths.MODEL, params, [tile]), params,
                        seed, out["gif"],
                        params.figures.gif_fps, params.figures.gif_every)
            log_artifacts(list(out.values()), "figures")
    return {key: str(path) for key, path in files.items()}
