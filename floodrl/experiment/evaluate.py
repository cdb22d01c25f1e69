"""The ``evaluate`` stage: every method on every test tile and seed (paper section 5.2).

:func:`evaluate_methods` flies the agent, the Lawnmower and the fitted baselines
(:mod:`floodrl.experiment.methods`) in the *same* environment instances
(:func:`floodrl.experiment.rollout.run_episodes`), so they meet identical spawns, physics and
scoring, and adds the cross-tile adaptation columns (:mod:`floodrl.experiment.replay`).
:func:`run_evaluate` writes the per-episode table (``reports/eval/episodes.csv``), its summary
(``reports/metrics.json``, :func:`floodrl.experiment.stats.summarize`) and its headline
(``reports/headline.json``, :mod:`floodrl.experiment.headline`), the paired differences
and the decomposition of the agent's gain, and logs them to MLflow: the evaluate run holds the
headline (also on its pipeline run) and the tables as artifacts, and nests one run per method
(tag ``method``) whose metrics have the same keys for every method (:func:`method_metrics`),
which MLflow's compare view lays side by side.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from floodrl import paths
from floodrl.config import Params
from floodrl.experiment.baselines import BaselineArtifacts, all_pairs, fit_baselines
from floodrl.experiment.decomposition import decompose, markdown_table
from floodrl.experiment.headline import headline
from floodrl.experiment.methods import (
    AGENT,
    CLONE,
    LAWNMOWER,
    agent_method,
    baseline_methods,
    lawnmower_factory,
)
from floodrl.experiment.prior_channels import context_tiles, saved_prior
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.replay import add_adaptation
from floodrl.experiment.rollout import EpisodeTable, run_episodes
from floodrl.experiment.stage_inputs import ENV_SECTIONS, load_split, sections, tile_classes
from floodrl.experiment.stats import mean_ci_curve, paired_differences, summarize
from floodrl.experiment.tracking import (
    active_ref,
    flatten_metrics,
    log_artifacts,
    log_metrics,
    log_pipeline_metrics,
    log_text,
    nested_run,
    set_tags,
    stage_run,
)
from floodrl.io import staged_outputs, write_csv_atomic, write_json_atomic, write_text_atomic
from floodrl.tile import Tile

# The float format of the stage's CSV files (six significant digits).
CSV_FLOAT_FORMAT = "%.6g"
# Everything the stage writes, as one set (dvc.yaml's outs of ``evaluate``).
EVALUATE_OUTPUTS = (paths.EPISODES, paths.CURVES, paths.DISCOVERY_CURVE, paths.METRICS,
                    paths.HEADLINE, paths.PAIRED, paths.DECOMPOSITION, paths.DECOMPOSITION_MD,
                    paths.BASELINES_DIR, paths.run_record("evaluate"))


def evaluate_methods(params: Params, root: Path, tiles: Sequence[Tile],
                     keep_trajectories: Sequence[tuple[str, int]] = (),
                     seeds: Sequence[int] | None = None,
                     fit_baselines_now: bool = True,
                     baselines_dir: Path | None = None,
                     progress: bool = False,
                     prior: PriorModel | None = None) -> EpisodeTable:
    """The agent (``models/agent.zip``), its cloned start (``models/clone.zip``, when
    ``train.imitation`` clones a planner), the Lawnmower and the ``baselines.methods`` on
    ``tiles``, all in the same env instances.

    Args:
        params: All parameters.
        root: Repository root.
        tiles: Tiles to fly (the test split).
        keep_trajectories: ``(tile_id, seed)`` pairs whose trajectories are kept.
        seeds: Episode seeds; default ``evaluate.seed + k`` for ``k < evaluate.n_seeds``.
        fit_baselines_now: Fit the baselines on the training tiles and save them to
            ``models/baselines`` (the evaluate stage), and add the cross-tile adaptation
            metric; when False (the figures stage, which flies a single episode), load the
            fitted baselines from there if present and skip the adaptation metric.
        baselines_dir: Where fitted baselines are saved (default ``models/baselines``; the
            evaluate stage passes its staged path, :class:`floodrl.io.OutputSet`).
        progress: Show a progress bar over the episodes (methods × tiles × seeds, stderr).
        prior: The train stage's prior (``models/prior.skops``) already read; read here when
            None and the file exists.

    Raises:
        ModelFileError: If the model is missing, corrupt or made for another environment.
    """
    # Read once: the context channels, a residual policy's planner and the baselines share it.
    if prior is None:
        prior = saved_prior(root)
    tiles = context_tiles(tiles, params.observation, root / paths.PRIOR, prior)
    agent = agent_method(root / paths.MODEL, params, tiles, prior)
    if seeds is None:
        seeds = [params.evaluate.seed + k for k in range(params.evaluate.n_seeds)]
    classes = tile_classes(root) if (root / paths.TILE_INDEX).exists() else {}
    methods: dict[str, Any] = {
        AGENT: agent,
        LAWNMOWER: lawnmower_factory(params, tiles[0].size_m[1]),
    }
    if ((params.train.imitation != "none" or params.policy.hint_logit)
            and (root / paths.CLONE).is_file()):
        # The agent's start (a clone, or the planner itself under a residual at zero), so
        # that what training after it added can be measured.
        methods[CLONE] = agent_method(root / paths.CLONE, params, tiles, prior)
    if params.baselines.methods:
        if fit_baselines_now:
            # Fitted on the training tiles only; validation tiles only score the prior.
            # The train stage's prior when there is one (the agent's context channels show it).
            artifacts = fit_baselines(load_split(params, root, "train"),
                                      load_split(params, root, "val"), params, prior=prior)
            artifacts.save(baselines_dir or root / paths.BASELINES_DIR)
            methods.update(baseline_methods(artifacts, params))
        elif (root / paths.BASELINES_DIR).exists():
            methods.update(baseline_methods(BaselineArtifacts.load(root / paths.BASELINES_DIR),
                                            params))
    # Every trajectory is kept for the evaluate stage: the cross-tile replay (adaptation
    # metric) needs them all.
    kept = (sorted(set(keep_trajectories) | set(all_pairs(tiles, seeds))) if fit_baselines_now
            else keep_trajectories)
    with tqdm(total=len(methods) * len(tiles) * len(seeds), desc="evaluate", unit="episode",
              file=sys.stderr, dynamic_ncols=True, mininterval=1.0,
              disable=not progress) as bar:
        table = run_episodes(tiles, methods, seeds, fleet=params.fleet, sensor=params.sensor,
                             observation=params.observation, reward=params.reward,
                             spawn=params.spawn, spawn_mode=params.spawn.test,
                             tile_classes=classes, deterministic=params.evaluate.deterministic,
                             keep_trajectories=kept, progress=bar.update)
    if not fit_baselines_now:
        return table
    rows = add_adaptation(table.rows, table.trajectories, tiles, params.sensor.footprint_m,
                          params.reward.target_min_grade)
    return dataclasses.replace(table, rows=rows)


def discovery_curve_frame(table: EpisodeTable, confidence: float) -> pd.DataFrame:
    """Mean discovery after each decision per method, with interval bounds (Fig. 5 data).

    Only episodes on tiles with targets count (discovery is undefined elsewhere). Columns:
    ``t_s`` (mission time, s), then per method ``<method>``, ``<method>_lo``, ``<method>_hi``.
    """
    frame = pd.DataFrame({"t_s": table.curve_time_s})
    for method in table.rows["method"].unique():
        mask = (table.rows["method"] == method).to_numpy()
        curves = table.discovery_curves[mask]
        curves = curves[np.isfinite(curves).all(axis=1)]
        if len(curves) == 0:
            continue
        mean, half = mean_ci_curve(curves, confidence)
        half = np.nan_to_num(half)
        frame[method] = mean
        frame[f"{method}_lo"] = mean - half
        frame[f"{method}_hi"] = mean + half
    return frame


def method_metrics(summary: Mapping[str, Mapping[str, Mapping[str, Mapping[str, Any]]]],
                   paired: Mapping[str, Mapping[str, Mapping[str, Mapping[str, Any]]]],
                   parts: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """The MLflow metrics of each method's run, under the same keys for every method.

    Args:
        summary: ``reports/metrics.json`` (``{group: {method: {metric: {"mean", "ci95"}}}}``).
        paired: ``reports/eval/paired.json`` (every method minus the Lawnmower, same layout).
        parts: ``reports/eval/decomposition.json`` (rows with ``method``, ``component``,
            ``mean``), or empty.

    Returns:
        ``{method: {key: value}}`` with keys ``<metric>`` and ``<metric>_ci95`` over all test
        episodes (fractions; ``crash_rate``, ``coverage``, ``discovery``, …), the same prefixed
        ``<group>/`` for the other tile groups, ``vs_lawnmower/<metric>`` (and ``_ci95``) for
        the paired gain over all episodes and ``decomposition/<component>`` (and ``_ci95``,
        over episodes); NaN and None
        (no samples) are left out.
    """
    out: dict[str, dict[str, float]] = {}

    def put(method: str, key: str, value: Any) -> None:
        if value is not None and np.isfinite(float(value)):
            out.setdefault(method, {})[key] = float(value)

    for group, methods in summary.items():
        prefix = "" if group == "all" else f"{group}/"
        for method, metrics in methods.items():
            for metric, value in metrics.items():
                put(method, f"{prefix}{metric}", value["mean"])
                put(method, f"{prefix}{metric}_ci95", value["ci95"])
    for method, metrics in paired.get("all", {}).items():
        for metric, value in metrics.items():
            put(method, f"vs_{LAWNMOWER}/{metric}", value["mean"])
            put(method, f"vs_{LAWNMOWER}/{metric}_ci95", value["ci95"])
    for row in parts.values():
        put(str(row["method"]), f"decomposition/{row['component']}", row["mean"])
        put(str(row["method"]), f"decomposition/{row['component']}_ci95", row["ci95_episode"])
    return out


def _methods_csv(per_method: Mapping[str, Mapping[str, float]]) -> str:
    """One row per method, one column per metric over all test episodes (mean, ``_ci95``)."""
    columns = sorted({k for metrics in per_method.values() for k in metrics if "/" not in k})
    frame = pd.DataFrame([{"method": m, **{k: metrics.get(k) for k in columns}}
                          for m, metrics in per_method.items()])
    return str(frame.to_csv(index=False, float_format=CSV_FLOAT_FORMAT))


def _log_methods(per_method: Mapping[str, Mapping[str, float]], episodes: pd.DataFrame) -> None:
    """One run per method nested under the active (evaluate) run, tagged ``method``, so the
    compare view puts the methods side by side; the table as ``eval/methods.csv``."""
    parent = active_ref()
    if parent is None:
        return
    for method, metrics in per_method.items():
        with nested_run(parent, method, {"method": method, "stage": "evaluate-method"}) as run:
            run.log_metrics({**metrics,
                             "n_episodes": float((episodes["method"] == method).sum())})
    log_text(_methods_csv(per_method), "eval/methods.csv")


def run_evaluate(params: Params, root: Path, progress: bool = True) -> dict[str, Any]:
    """Stage ``evaluate``: every test tile × ``evaluate.n_seeds`` seeds, agent and Lawnmower.

    Writes ``reports/eval/episodes.csv`` (one row per episode), ``reports/eval/curves.npz``,
    ``reports/eval/discovery_curve.csv`` (Fig. 5 data), ``reports/metrics.json``, its headline
    ``reports/headline.json`` (the only file dvc.yaml declares as metrics,
    :mod:`floodrl.experiment.headline`),
    ``reports/eval/paired.json`` (every method minus the Lawnmower on the same episodes),
    ``reports/eval/decomposition.json`` and ``.md`` (the agent's gain split into path fit and
    adaptation, :mod:`floodrl.experiment.decomposition`) and ``reports/mlflow/evaluate.json``.

    Args:
        params: All parameters.
        root: Repository root.
        progress: Show a progress bar over the episodes (stderr).
    """
    tiles = load_split(params, root, "test")
    if not tiles:
        raise ValueError(f"{root / paths.tile_store('test')}: no test tiles")
    logged = sections(params, (*ENV_SECTIONS, "evaluate", "baselines"))
    # Written aside and moved into place together once all are done: a failure (a read-only
    # folder, a full disk) leaves the previous set whole. The folders are checked writable here,
    # before the episodes are flown.
    with staged_outputs(root, EVALUATE_OUTPUTS) as out:
        with stage_run("evaluate", logged, root, params.data.scenario,
                       record=out[paths.run_record("evaluate")]):
            started = time.perf_counter()
            table = evaluate_methods(params, root, tiles, baselines_dir=out[paths.BASELINES_DIR],
                                     progress=progress)
            wall = time.perf_counter() - started
            write_csv_atomic(table.rows, out[paths.EPISODES], float_format=CSV_FLOAT_FORMAT)
            table.save_curves(out[paths.CURVES])
            write_csv_atomic(discovery_curve_frame(table, params.evaluate.confidence),
                             out[paths.DISCOVERY_CURVE], float_format=CSV_FLOAT_FORMAT)
            summary = summarize(table.rows, params.evaluate.confidence)
            write_json_atomic(out[paths.METRICS], summary)
            summary_headline = headline(summary, table.rows, params.evaluate.confidence)
            write_json_atomic(out[paths.HEADLINE], summary_headline)
            paired = paired_differences(table.rows, LAWNMOWER, params.evaluate.confidence)
            write_json_atomic(out[paths.PAIRED], paired)
            if "cross_tile_discovery" in table.rows:
                parts = decompose(table.rows, AGENT, LAWNMOWER,
                                  confidence=params.evaluate.confidence)
                write_json_atomic(out[paths.DECOMPOSITION], parts)
                write_text_atomic(out[paths.DECOMPOSITION_MD], markdown_table(
                    parts, f"{params.data.scenario}: discovery gain over the Lawnmower"))
            else:
                parts = {}
            log_pipeline_metrics(flatten_metrics(summary_headline))
            if "best_baseline" in summary_headline:
                set_tags({"best_baseline": str(summary_headline["best_baseline"])})
            log_metrics({"eval_wall_s": wall, "n_episodes": float(len(table.rows))})
            _log_methods(method_metrics(summary, paired, parts), table.rows)
            log_artifacts([out[path] for path in (paths.METRICS, paths.HEADLINE, paths.PAIRED,
                                                  paths.EPISODES, paths.DISCOVERY_CURVE,
                                                  paths.DECOMPOSITION, paths.DECOMPOSITION_MD)],
                          "eval")
    return summary
