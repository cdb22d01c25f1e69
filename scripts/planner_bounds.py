"""How much room the greedy planner leaves: its validation beside an oracle and larger searches.

A diagnostic for issue 12's "agent − greedy planner ≥ +3 points", on the validation tiles only
(their dihedral variants when ``train.val_augment``, test spawn, validation seeds), never the
test tiles:

* ``greedy``: the greedy planner as ``evaluate`` flies it (``baselines.greedy``, the prior on
  ``models/prior.skops``);
* ``oracle``: the same search on the tile's **true** target map (damage grade ``>=
  reward.target_min_grade``) in place of the prior, ``oracle+blur_px=S`` on that map blurred
  by a Gaussian of ``S`` pixels. It reads the hidden damage, so it measures what a better map
  could give this search; it is not a method, and not a bound on every method (a 0/1 map gives
  the short search no pull towards targets beyond its horizon);
* ``density+density_m=R``: the prior rescaled, at every pixel, by the **true** local
  surprise ``(D + a) / (E + a)`` over a ``2R``-metre square around it (``D`` true target
  pixels, ``E`` their prior expectation, ``a`` = ``update_strength``), the form of the
  planner's own update by revealed damage but as if the whole tile were revealed. It bounds
  what any posterior that rescales the prior by the local density of damage at that scale
  could give, however well it inferred the density from the camera;
* ``depth=D``, ``beam=B``: the planner with a deeper or wider search on the ordinary prior
  (what more search could give).

Each run is compared with ``greedy`` per validation tile (variants and seeds averaged, the
tile resampled by a bootstrap: the variants of one tile are not independent).

Usage::

    python scripts/planner_bounds.py --root DIR [--n-seeds N] [--runs greedy,oracle,depth=5]
        [--split val|train] [--max-tiles N] [--out FOLDER]

``DIR`` is a repository whose ``tiles`` and ``train`` stages have run (``data/tiles/val.zarr``,
``models/prior.skops``). Prints one line per run and writes ``summary.json``, ``per_tile.csv``,
``episodes.csv`` and ``discovery_minus_greedy.png`` to ``DIR/reports/planner_bounds/`` (or
``FOLDER``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter, uniform_filter

from floodrl import paths
from floodrl.config import Params, load_params
from floodrl.experiment.methods import PriorMaps, greedy_factory
from floodrl.experiment.prior_channels import context_tiles
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.rollout import run_episodes
from floodrl.experiment.stage_inputs import load_split
from floodrl.experiment.train import validation_tiles
from floodrl.experiment.validation import VAL_SEED0
from floodrl.planners.greedy import GreedyPlanner

KEPT = ("discovery", "coverage", "shield_rate", "crash_rate")


class OracleMaps(PriorMaps):
    """The true target map of each env's tile (grade ``>= min_grade`` as 1.0), optionally
    blurred by a Gaussian of ``blur_px`` pixels (the same mass, spread as a prior spreads it):
    reads the hidden damage, so only a bound."""

    def __init__(self, model: PriorModel, bank: Any, min_grade: int, blur_px: float = 0.0
                 ) -> None:
        super().__init__(model, bank)
        self.min_grade = min_grade
        self.blur_px = blur_px

    def __call__(self, env_index: int) -> NDArray[np.float32]:
        target = (np.asarray(self.tile_of(env_index).damage) >= self.min_grade)
        if self.blur_px > 0:
            return gaussian_filter(target.astype(np.float32), self.blur_px, mode="constant")
        return target.astype(np.float32)


class DensityOracleMaps(PriorMaps):
    """The prior times the true local surprise ``(D + a) / (E + a)`` over a square of
    ``2 · radius_px + 1`` pixels (``D`` true target pixels, ``E`` the prior's sum, ``a``
    pixels of pseudo-count), clipped to [0, 1]: the prior as the whole tile's damage density
    at that scale would correct it. Reads the hidden damage, so only a bound."""

    def __init__(self, model: PriorModel, bank: Any, min_grade: int, radius_px: int,
                 strength: float) -> None:
        super().__init__(model, bank)
        self.min_grade = min_grade
        self.radius_px = radius_px
        self.strength = strength

    def __call__(self, env_index: int) -> NDArray[np.float32]:
        prior = super().__call__(env_index).astype(np.float64)
        target = (np.asarray(self.tile_of(env_index).damage) >= self.min_grade)
        size = 2 * self.radius_px + 1
        area = float(size * size)  # uniform_filter gives means; sums = means × area
        found = uniform_filter(target.astype(np.float64), size, mode="constant") * area
        expected = uniform_filter(prior, size, mode="constant") * area
        ratio = (found + self.strength) / (expected + self.strength)
        return np.clip(prior * ratio, 0.0, 1.0).astype(np.float32)


def factory(prior: PriorModel, params: Params, oracle: bool, blur_px: float = 0.0,
            density_m: float = 0.0, **search: Any) -> Any:
    """The bank factory ``evaluate`` uses for the greedy planner, with ``search`` overrides of
    ``baselines.greedy``, and on the oracle's map (blurred by ``blur_px``) when ``oracle``, or
    on the prior rescaled by the true density over ``density_m`` metres when that is > 0."""
    greedy = dataclasses.replace(params.baselines.greedy, **search)
    make_greedy = greedy_factory(prior, dataclasses.replace(
        params, baselines=dataclasses.replace(params.baselines, greedy=greedy)))
    if not oracle and density_m <= 0:
        return make_greedy
    grade = params.reward.target_min_grade

    def make(bank: Any) -> GreedyPlanner:
        planner = make_greedy(bank)
        assert isinstance(planner, GreedyPlanner)
        if oracle:
            planner.prior_for = OracleMaps(prior, bank, grade, blur_px)
        else:
            radius_px = max(1, int(round(density_m / float(bank[0].sim.res))))
            planner.prior_for = DensityOracleMaps(
                prior, bank, grade, radius_px, float(params.baselines.greedy.update_strength))
        return planner

    return make


def parse_run(text: str) -> tuple[bool, dict[str, Any]]:
    """``greedy``, ``oracle`` or ``density``, then ``+key=value`` search overrides
    (``depth=5``, ``oracle+depth=5``; a bare ``key=value`` is the greedy planner;
    ``blur_px=S`` blurs the oracle's map; ``density`` needs ``density_m=R``)."""
    parts = text.split("+")
    oracle = parts[0] == "oracle"
    if parts[0] == "density" and not any(p.startswith("density_m=") for p in parts):
        raise SystemExit(f"planner_bounds: run {text!r}: density needs +density_m=R (metres)")
    if parts[0] in ("greedy", "oracle", "density"):
        parts = parts[1:]
    updates: dict[str, Any] = {}
    for part in parts:
        key, _, value = part.partition("=")
        updates[key] = float(value) if "." in value else int(value)
    return oracle, updates


def tile_bootstrap(diff: NDArray[np.float64], n_boot: int = 10_000, seed: int = 0
                   ) -> tuple[float, float]:
    """95 % percentile interval of the mean of per-tile differences, resampling tiles."""
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, len(diff), (n_boot, len(diff)))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(low), float(high)


def draw(per_tile: pd.DataFrame, summary: dict[str, Any], path: Path) -> None:
    """Per validation tile, each run's discovery minus the greedy planner's (points), with the
    mean and its tile-bootstrap 95 % interval."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [run for run in summary["runs"] if run != "greedy"]
    table = per_tile.reset_index().pivot(index="source", columns="method", values="discovery")
    fig, ax = plt.subplots(figsize=(7.0, 0.55 * len(runs) + 1.4))
    for y, run in enumerate(runs):
        diff = 100 * (table[run] - table["greedy"]).dropna()
        ax.scatter(diff, np.full(len(diff), y), s=14, color="0.55", zorder=2)
        stats = summary["runs"][run]["discovery_minus_greedy"]
        low, high = (100 * v for v in stats["ci95"])
        ax.plot([low, high], [y, y], color="tab:blue", lw=3, zorder=3)
        ax.scatter([100 * stats["mean"]], [y], color="tab:blue", s=40, zorder=4)
    ax.axvline(0, color="k", lw=0.8)
    ax.axvline(3, color="tab:red", lw=0.8, ls="--", label="+3 points (issue 12)")
    ax.set_yticks(range(len(runs)), runs)
    ax.invert_yaxis()
    ax.set_xlabel("validation discovery minus the greedy planner's (points); dots = tiles")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--n-seeds", type=int, default=None)
    parser.add_argument("--runs", default="greedy,oracle,depth=5,beam=16")
    parser.add_argument("--split", default="val", choices=("val", "train"),
                        help="tiles flown: the validation split, or training tiles (to pick "
                             "settings on tiles the validation does not hold)")
    parser.add_argument("--max-tiles", type=int, default=None,
                        help="fly only the first N tiles with damage of the split")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder written (default: DIR/reports/planner_bounds)")
    args = parser.parse_args()
    root = args.root.resolve()
    params = load_params(root / "params.yaml")
    n_seeds = params.train.eval_seeds if args.n_seeds is None else args.n_seeds
    prior = PriorModel.load(root / paths.PRIOR)
    split = load_split(params, root, args.split)
    if args.max_tiles is not None:
        grade = params.reward.target_min_grade
        split = [t for t in split if (t.damage >= grade).any()][:args.max_tiles]
    tiles = validation_tiles(context_tiles(split, params.observation, root / paths.PRIOR, prior),
                             params)
    runs = args.runs.split(",")
    if runs[0] != "greedy":
        runs = ["greedy", *[r for r in runs if r != "greedy"]]
    print(f"{len(tiles)} {args.split} tiles (variants included) x {n_seeds} seeds", flush=True)
    frames = []
    seconds = {}
    for run in runs:
        oracle, search = parse_run(run)
        start = time.perf_counter()
        table = run_episodes(tiles, {run: factory(prior, params, oracle, **search)},
                             list(range(VAL_SEED0, VAL_SEED0 + n_seeds)), fleet=params.fleet,
                             sensor=params.sensor, observation=params.observation,
                             reward=params.reward, spawn=params.spawn,
                             spawn_mode=params.spawn.test, deterministic=True)
        seconds[run] = round(time.perf_counter() - start, 1)
        frames.append(table.rows)
        row = table.rows
        print(f"{run:>24}: discovery {row['discovery'].mean():.4f}  coverage "
              f"{row['coverage'].mean():.4f}  shield {row['shield_rate'].mean():.4f}  "
              f"{seconds[run]} s", flush=True)
    episodes = pd.concat(frames, ignore_index=True)
    # Variants of one tile and the seeds on it are correlated: a tile is the unit resampled.
    episodes["source"] = episodes["tile_id"].str.split("~").str[0]
    per_tile = episodes.groupby(["method", "source"])[["discovery", "coverage"]].mean()
    out: dict[str, Any] = {"split": args.split, "n_tiles": len(tiles), "n_seeds": n_seeds,
                           "source_tiles_with_damage": int(
                               per_tile.loc["greedy"]["discovery"].notna().sum()),
                           "runs": {}}
    for run in runs:
        rows = episodes[episodes["method"] == run]
        entry: dict[str, Any] = {key: round(float(rows[key].mean()), 5) for key in KEPT}
        entry["seconds"] = seconds[run]
        if run != "greedy":
            for metric in ("discovery", "coverage"):
                diff = (per_tile.loc[run][metric] - per_tile.loc["greedy"][metric]).dropna()
                low, high = tile_bootstrap(diff.to_numpy(np.float64))
                entry[f"{metric}_minus_greedy"] = {"mean": round(float(diff.mean()), 5),
                                                   "ci95": [round(low, 5), round(high, 5)]}
        out["runs"][run] = entry
    folder = args.out or root / "reports" / "planner_bounds"
    folder.mkdir(parents=True, exist_ok=True)
    episodes.to_csv(folder / "episodes.csv", index=False)
    per_tile.reset_index().to_csv(folder / "per_tile.csv", index=False)
    (folder / "summary.json").write_text(json.dumps(out, indent=2) + "\n")
    draw(per_tile, out, folder / "discovery_minus_greedy.png")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
