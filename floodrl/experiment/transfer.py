"""Transfer: a model trained on one scenario flown on another scenario's tile store.

Users train once (e.g. on the synthetic world) and fly the agent on any tile store written by
the ``tiles`` stage of another scenario (a folder with ``train.zarr``, ``val.zarr``,
``test.zarr`` and ``index.gpkg``, e.g. the real AOI15). :func:`run_transfer` flies every
method on that store's **test** tiles, all in the same environment instances and seeds
(:func:`floodrl.experiment.rollout.run_episodes`):

* first, as trained: the agent (``models/agent.zip``, its context channels showing the prior
  of the *training* scenario, ``models/prior.skops``), the Lawnmower and the baselines of
  ``baselines.methods`` fitted on the training scenario (``models/baselines`` of its evaluate
  stage, or fitted here on its training tiles when that folder is absent);
* second, where the target store has training tiles: the prior-based baselines with the prior
  fitted on the *target's* training tiles (method names with :data:`TARGET_PRIOR_SUFFIX`), the
  reference of what the real data itself would teach a prior.

The target store is checked first: a store of another tile size or resolution, or one without
test tiles, is a one-line error naming it. Nothing of the target's damage reaches any input
(the priors read static layers only, the damage layer shows only what the camera reveals).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from floodrl import paths
from floodrl.config import Params
from floodrl.experiment.baselines import BaselineArtifacts, all_pairs, fit_baselines
from floodrl.experiment.decomposition import decompose
from floodrl.experiment.methods import (
    AGENT,
    FIXED_PATTERN,
    GREEDY,
    LAWNMOWER,
    PRIOR_LAWNMOWER,
    agent_method,
    baseline_methods,
    lawnmower_factory,
)
from floodrl.experiment.prior_channels import attach_prior, context_tiles, fit_prior, saved_prior
from floodrl.experiment.prior_model import PriorModel, evaluate_prior
from floodrl.experiment.replay import add_adaptation
from floodrl.experiment.rollout import MethodFactory, Predictor, run_episodes
from floodrl.experiment.stage_inputs import load_split
from floodrl.experiment.stats import mean_ci, summarize
from floodrl.geo.tiles import TileSetError, read_tile_classes, read_tiles
from floodrl.io import staged_outputs, write_csv_atomic, write_json_atomic, write_text_atomic
from floodrl.tile import Tile

log = logging.getLogger(__name__)

# Suffix of the methods flown with the prior fitted on the target store's training tiles.
TARGET_PRIOR_SUFFIX = "+target_prior"
# The prior-based baselines (the only ones a second prior changes).
PRIOR_METHODS = (PRIOR_LAWNMOWER, GREEDY)
# What :func:`run_transfer` writes into its output folder.
TRANSFER_FILES = ("episodes.csv", "metrics.json", "transfer.json", "transfer.md")
CSV_FLOAT_FORMAT = "%.6g"


@dataclass
class TargetStore:
    """The tile store a trained model is flown on.

    Attributes:
        folder: The store's folder (``train.zarr``, ``val.zarr``, ``test.zarr``, ``index.gpkg``).
        train: Its training tiles (possibly none): fit the second prior.
        val: Its validation tiles (possibly none): score the second prior.
        test: Its test tiles (at least one): every method flies them.
        classes: ``tile_id → class`` from its index.
    """

    folder: Path
    train: list[Tile]
    val: list[Tile]
    test: list[Tile]
    classes: dict[str, str]


def read_target_store(folder: Path, params: Params) -> TargetStore:
    """Read and check a tile store of another scenario.

    Args:
        folder: The folder the other scenario's ``tiles`` stage wrote (its ``data/tiles``).
        params: All parameters; the store must match ``grid.tile_px`` and ``grid.resolution_m``
            (what the model was trained on).

    Raises:
        TileSetError: Naming the store, if it is missing, lacks a split store or the index, was
            made for another grid (tile size or resolution), is damaged, or has no test tile.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise TileSetError(f"{folder}: tile store folder not found")
    index = folder / paths.TILE_INDEX.name
    if not index.is_file():
        raise TileSetError(f"{folder}: no {index.name} (not a tiles stage output)")
    splits = {}
    for split in paths.SPLITS:
        store = folder / paths.tile_store(split).name
        if not store.exists():
            raise TileSetError(f"{store}: tile store not found (not a tiles stage output)")
        splits[split] = read_tiles(store, expected_tile_px=params.grid.tile_px,
                                   expected_resolution_m=params.grid.resolution_m)
    if not splits["test"]:
        raise TileSetError(f"{folder / paths.tile_store('test').name}: no test tiles "
                           "(build the store with tiles.split=all_test, or test counts > 0)")
    return TargetStore(folder=folder, train=splits["train"], val=splits["val"],
                       test=splits["test"], classes=read_tile_classes(index))


def training_baselines(params: Params, root: Path, prior: PriorModel | None
                       ) -> tuple[BaselineArtifacts, str]:
    """The baselines of the training scenario under ``root``, and where they came from.

    ``models/baselines`` (its evaluate stage's) when present, else fitted here on its training
    tiles; the prior is ``prior`` (the agent's, ``models/prior.skops``) whenever given.
    """
    folder = root / paths.BASELINES_DIR
    if folder.is_dir():
        artifacts = BaselineArtifacts.load(folder)
        source = str(paths.BASELINES_DIR)
        if FIXED_PATTERN in params.baselines.methods and artifacts.fixed_plan is None:
            artifacts.fixed_plan = fit_baselines(load_split(params, root, "train"), [], params,
                                                 methods=[FIXED_PATTERN]).fixed_plan
            source += " + fixed pattern fitted on the training tiles"
    else:
        artifacts = fit_baselines(load_split(params, root, "train"),
                                  load_split(params, root, "val"), params, prior=prior)
        source = "fitted on the training scenario's tiles"
    if prior is not None:
        artifacts.prior = prior
    return artifacts, source


def _fly(tiles: Sequence[Tile], methods: dict[str, Predictor | MethodFactory], params: Params,
         seeds: Sequence[int], classes: dict[str, str]) -> pd.DataFrame:
    """Every method on every tile and seed, with the cross-tile adaptation columns."""
    table = run_episodes(tiles, methods, seeds, fleet=params.fleet, sensor=params.sensor,
                         observation=params.observation, reward=params.reward,
                         spawn=params.spawn, spawn_mode=params.spawn.test, tile_classes=classes,
                         deterministic=params.evaluate.deterministic,
                         keep_trajectories=all_pairs(tiles, seeds))
    return add_adaptation(table.rows, table.trajectories, tiles, params.sensor.footprint_m,
                          params.reward.target_min_grade)


def _tile_interval(rows: pd.DataFrame, column: str, confidence: float) -> dict[str, float]:
    """Mean of the per-tile means of ``column`` and the Student-t half-width over tiles."""
    values = rows[column].astype(np.float64)
    per_tile = values.groupby(rows["tile_id"]).mean().to_numpy(np.float64)
    mean, half = mean_ci(per_tile, confidence)
    return {"mean": mean, "ci95_tile": half, "n_tiles": int(np.isfinite(per_tile).sum())}


def tile_level(rows: pd.DataFrame, confidence: float) -> dict[str, dict[str, Any]]:
    """Per method: discovery, coverage and crash rate as means over tiles with tile intervals,
    and the paired discovery gain over the Lawnmower (tile and episode intervals).

    Args:
        rows: Episode rows of every method (``method``, ``tile_id``, ``seed``, ``discovery``,
            ``coverage``, ``crashed``, ``cross_tile_discovery``).
        confidence: Interval level.

    Returns:
        ``{method: {"discovery", "coverage", "crash_rate": {"mean", "ci95_tile", "n_tiles"},
        "gain": {"mean", "ci95_tile", "ci95_episode", "n_tiles"}}}``; fractions.
    """
    frame = rows.copy()
    frame["crash_rate"] = frame["crashed"].astype(np.float64)
    others = [m for m in frame["method"].unique() if m not in (AGENT, LAWNMOWER)]
    gains = decompose(frame, AGENT, LAWNMOWER, references=others, confidence=confidence) \
        if {AGENT, LAWNMOWER} <= set(frame["method"]) else {}
    out: dict[str, dict[str, Any]] = {}
    for method, sub in frame.groupby("method", sort=False):
        entry = {column: _tile_interval(sub, column, confidence)
                 for column in ("discovery", "coverage", "crash_rate")}
        gain = gains.get(f"{method}/gain")
        if gain is not None:
            entry["gain"] = {k: gain[k] for k in ("mean", "ci95_tile", "ci95_episode",
                                                  "n_tiles")}
        out[str(method)] = entry
    return out


def _pct(value: float, signed: bool = False) -> str:
    if not math.isfinite(value):
        return "n/a"
    return f"{100 * value:+.1f}" if signed else f"{100 * value:.1f}"


def markdown_report(report: dict[str, Any]) -> str:
    """The transfer report as Markdown: one row per method, tile-level intervals."""
    target = report["target"]
    lines = [f"**{report['name']}**: `{report['model']}` flown on {target['test_tiles']} test "
             f"tiles of `{target['folder']}` ({target['test_tiles_with_targets']} with targets) "
             f"× {report['n_seeds']} seeds.", "",
             "| method | prior fitted on | discovery | ± tiles | coverage | ± tiles | crash rate "
             "| gain over Lawnmower | ± tiles | ± episodes | tiles |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for method, entry in report["methods"].items():
        prior = report["prior_of"].get(method, "–")
        gain = entry.get("gain")
        gain_cells = (f"{_pct(gain['mean'], True)} | {_pct(gain['ci95_tile'])} | "
                      f"{_pct(gain['ci95_episode'])}" if gain else "– | – | –")
        lines.append(
            f"| `{method}` | {prior} | {_pct(entry['discovery']['mean'])} | "
            f"{_pct(entry['discovery']['ci95_tile'])} | {_pct(entry['coverage']['mean'])} | "
            f"{_pct(entry['coverage']['ci95_tile'])} | {_pct(entry['crash_rate']['mean'])} | "
            f"{gain_cells} | {entry['discovery']['n_tiles']} |")
    priors = report["priors"]
    lines += ["", "Prior ROC-AUC (all AOI pixels; buildings only in brackets):", ""]
    for label, key in (("training scenario's prior on the target test tiles", "training_on_test"),
                       ("target prior on the target validation tiles", "target_on_val"),
                       ("target prior on the target test tiles", "target_on_test")):
        if key in priors:
            score = priors[key]
            lines.append(f"- {label}: {score['roc_auc']:.4f} "
                         f"({score.get('roc_auc_buildings', math.nan):.4f})")
    return "\n".join(lines) + "\n"


def run_transfer(params: Params, root: Path, tiles_dir: Path, out_dir: Path,
                 name: str | None = None) -> dict[str, Any]:
    """Fly the model trained under ``root`` on the tile store ``tiles_dir``; write ``out_dir``.

    Args:
        params: All parameters (those the model was trained with; ``evaluate.*`` sets the seeds).
        root: The training scenario's repository root (``models/agent.zip``,
            ``models/prior.skops``, ``models/baselines`` or its training tiles).
        tiles_dir: The target tile store (see :func:`read_target_store`).
        out_dir: Output folder: ``episodes.csv`` (one row per episode), ``metrics.json``
            (episode-level summary, :func:`floodrl.experiment.stats.summarize`),
            ``transfer.json`` (tile-level table, prior scores, sources) and ``transfer.md``.
        name: Title of the report (default: the output folder's name).

    Returns:
        The ``transfer.json`` report.

    Raises:
        TileSetError: If the target store is unusable (see :func:`read_target_store`).
        ModelFileError: If the model is missing, corrupt or made for another environment.
        ValueError: If the prior the context channels need is missing.
    """
    started = time.perf_counter()
    target = read_target_store(tiles_dir, params)
    seeds = [params.evaluate.seed + k for k in range(params.evaluate.n_seeds)]
    prior_path = root / paths.PRIOR
    train_prior = saved_prior(root)
    flown = context_tiles(target.test, params.observation, prior_path, train_prior)
    methods: dict[str, Predictor | MethodFactory] = {
        AGENT: agent_method(root / paths.MODEL, params, flown, train_prior),
        LAWNMOWER: lawnmower_factory(params, flown[0].size_m[1]),
    }
    baselines_source = "none"
    priors: dict[str, dict[str, Any]] = {}
    if params.baselines.methods:
        artifacts, baselines_source = training_baselines(params, root, train_prior)
        methods.update(baseline_methods(artifacts, params))
        if artifacts.prior is not None:
            train_prior = artifacts.prior
    prior_of = {m: "training scenario" for m in methods if m in PRIOR_METHODS}
    if AGENT in methods and train_prior is not None and flown[0].prior is not None:
        prior_of[AGENT] = "training scenario"
    if train_prior is not None:
        priors["training_on_test"] = evaluate_prior(train_prior, target.test)
    rows = _fly(flown, methods, params, seeds, target.classes)
    second = [m for m in PRIOR_METHODS if m in params.baselines.methods]
    if target.train and second:
        target_prior = fit_prior(params, target.train, target.val)
        if "val" in target_prior.report:
            priors["target_on_val"] = dict(target_prior.report["val"])
        priors["target_on_test"] = evaluate_prior(target_prior, target.test)
        refit = baseline_methods(BaselineArtifacts(prior=target_prior), params, methods=second)
        renamed: dict[str, Predictor | MethodFactory] = {
            f"{m}{TARGET_PRIOR_SUFFIX}": f for m, f in refit.items()}
        prior_of.update({m: "target training tiles" for m in renamed})
        # The tiles carry the target prior: the planners read a tile's own prior map when it
        # has one (the training prior otherwise), and the context channels need one.
        refit_tiles = attach_prior(target.test, target_prior)
        rows = pd.concat([rows, _fly(refit_tiles, renamed, params, seeds, target.classes)],
                         ignore_index=True)
    confidence = params.evaluate.confidence
    with_targets = sum(1 for t in target.test
                       if (t.damage >= params.reward.target_min_grade).any())
    report: dict[str, Any] = {
        "name": name or Path(out_dir).name,
        "model": str(paths.MODEL),
        "root": str(root),
        "target": {"folder": str(target.folder), "train_tiles": len(target.train),
                   "val_tiles": len(target.val), "test_tiles": len(target.test),
                   "test_tiles_with_targets": with_targets,
                   "test_tile_ids": [t.tile_id for t in target.test]},
        "n_seeds": len(seeds),
        "baselines": baselines_source,
        "prior_of": prior_of,
        "priors": priors,
        "methods": tile_level(rows, confidence),
    }
    summary = summarize(rows, confidence)
    out_dir = Path(out_dir).resolve()
    files = [Path(f) for f in TRANSFER_FILES]
    with staged_outputs(out_dir, files) as out:
        report["wall_s"] = round(time.perf_counter() - started, 1)
        write_csv_atomic(rows, out[files[0]], float_format=CSV_FLOAT_FORMAT)
        write_json_atomic(out[files[1]], summary)
        write_json_atomic(out[files[2]], report, default=float)
        write_text_atomic(out[files[3]], markdown_report(report))
    log.info("transfer: %d episodes on %d tiles in %.0f s", len(rows), len(target.test),
             report["wall_s"])
    return report
