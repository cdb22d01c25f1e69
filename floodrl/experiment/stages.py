"""The learning stages of the DVC pipeline as library functions: train → evaluate → figures.

Each takes the validated params and the repository root, reads its inputs, writes its outputs
atomically, records one MLflow run (see :mod:`floodrl.experiment.tracking`) and returns its
metrics; ``pipeline/`` only parses arguments and calls these.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import pandas as pd

from floodrl.config import Params, apply_profile
from floodrl.experiment.evaluate import (
    EpisodeTable,
    Predictor,
    check_agent_space,
    load_agent,
    run_episodes,
    tile_classes_from_index,
)
from floodrl.experiment.stats import mean_ci_curve, summarize
from floodrl.experiment.tracking import log_metrics, stage_run, write_json_atomic
from floodrl.tile import Tile

log = logging.getLogger(__name__)

TILES_DIR = Path("data/tiles")
TILE_INDEX = TILES_DIR / "index.gpkg"
MODEL = Path("models/agent.zip")
CHECKPOINTS = Path("models/checkpoints")
TRAIN_HISTORY = Path("reports/train/history.csv")
TRAIN_METRICS = Path("reports/train/metrics.json")
EPISODES = Path("reports/eval/episodes.csv")
CURVES = Path("reports/eval/curves.npz")
DISCOVERY_CURVE = Path("reports/eval/discovery_curve.csv")
METRICS = Path("reports/metrics.json")
FIGURES_DIR = Path("reports/figures")
RUNS_DIR = Path("reports/mlflow")
FIGURE_FILES = {
    "fig1": "fig1_layers.png",
    "fig2": "fig2_observation.png",
    "fig3": "fig3_spawns.png",
    "fig4": "fig4_discovery_vs_coverage.png",
    "fig5": "fig5_time_to_discovery.png",
    "fig6": "fig6_trajectories.png",
    "gif": "episode.gif",
}
AGENT, LAWNMOWER = "agent", "lawnmower"


def load_split(params: Params, root: Path, split: str) -> list[Tile]:
    """The tiles of one split, refusing a store made for another grid.

    Raises:
        floodrl.geo.tiles.TileSetError: If the store is missing or of another grid size.
    """
    from floodrl.geo.tiles import read_tiles

    return read_tiles(root / TILES_DIR / f"{split}.zarr", expected_tile_px=params.grid.tile_px,
                      expected_resolution_m=params.grid.resolution_m)


def tile_classes(root: Path) -> dict[str, str]:
    """``tile_id → class`` from ``data/tiles/index.gpkg``."""
    from floodrl.geo.tiles import read_tile_index

    return tile_classes_from_index(read_tile_index(root / TILE_INDEX))


def lawnmower_factory(params: Params, map_size_m: float) -> Any:
    """A factory building the Lawnmower for a bank of environments (see ``run_episodes``)."""
    from floodrl.planners.lawnmower import LawnmowerPlanner

    def make(bank: Sequence[Any]) -> Predictor:
        return LawnmowerPlanner(params.fleet, params.sensor, map_size_m)  # type: ignore[return-value]

    return make


def _sections(params: Params, names: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in names:
        value = getattr(params, name)
        out[name] = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
    return out


ENV_SECTIONS = ("fleet", "sensor", "observation", "reward", "spawn")


def run_train(params: Params, root: Path) -> dict[str, Any]:
    """Stage ``train``: PPO on the training tiles, best model on the validation tiles."""
    from floodrl.experiment.train import train_agent

    params = apply_profile(params)
    train_tiles = load_split(params, root, "train")
    val_tiles = load_split(params, root, "val")
    logged = _sections(params, ("profile", *ENV_SECTIONS, "policy", "ppo", "train"))
    logged["data"] = {"scenario": params.data.scenario}
    with stage_run("train", logged, root, params.data.scenario,
                   record=root / RUNS_DIR / "train.json"):
        mlflow.log_params({"n_train_tiles": len(train_tiles), "n_val_tiles": len(val_tiles)})
        result = train_agent(train_tiles, val_tiles, params, root / MODEL, root / CHECKPOINTS,
                             baseline=lawnmower_factory(params, val_tiles[0].size_m[1]))
        history = pd.DataFrame(result.history)
        _write_csv(history, root / TRAIN_HISTORY)
        metrics = {
            "steps": result.num_timesteps,
            "wall_s": round(result.wall_s, 1),
            "steps_per_s": round(result.steps_per_s, 1),
            "resumed_from": result.resumed_from,
            "device": result.device,
            "arch": params.policy.arch,
            "best_step": int(result.best["step"]),
            "val": {k: v for k, v in result.best.items() if k not in ("step", "wall_s")},
            "val_lawnmower": result.baseline,
        }
        write_json_atomic(root / TRAIN_METRICS, metrics)
        log_metrics({"train_wall_s": result.wall_s, "train_steps_per_s": result.steps_per_s,
                     "best_step": result.best["step"],
                     **{f"best_val_{k}": v for k, v in result.best.items()
                        if k not in ("step", "wall_s")}})
        mlflow.log_artifact(str(root / MODEL), "model")
        mlflow.log_artifact(str(root / TRAIN_HISTORY), "train")
        mlflow.log_artifact(str(root / TRAIN_METRICS), "train")
    return metrics


def _write_csv(frame: pd.DataFrame, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    frame.to_csv(tmp, index=False, float_format="%.6g")
    tmp.replace(path)


def evaluate_methods(params: Params, root: Path, tiles: Sequence[Tile],
                     keep_trajectories: Sequence[tuple[str, int]] = (),
                     seeds: Sequence[int] | None = None) -> EpisodeTable:
    """The agent (``models/agent.zip``) and the Lawnmower on ``tiles``, same env instances."""
    from floodrl.sim.env import FleetCoverageEnv

    agent = load_agent(root / MODEL)
    probe = FleetCoverageEnv(list(tiles[:1]), fleet=params.fleet, sensor=params.sensor,
                             observation=params.observation, reward=params.reward,
                             spawn=params.spawn, spawn_mode=params.spawn.test)
    check_agent_space(agent, probe, root / MODEL)
    if seeds is None:
        seeds = [params.evaluate.seed + k for k in range(params.evaluate.n_seeds)]
    classes = tile_classes(root) if (root / TILE_INDEX).exists() else {}
    methods = {AGENT: agent, LAWNMOWER: lawnmower_factory(params, tiles[0].size_m[1])}
    return run_episodes(tiles, methods, seeds, fleet=params.fleet, sensor=params.sensor,
                        observation=params.observation, reward=params.reward,
                        spawn=params.spawn, spawn_mode=params.spawn.test, tile_classes=classes,
                        deterministic=params.evaluate.deterministic,
                        keep_trajectories=keep_trajectories)


def discovery_curve_frame(table: EpisodeTable, confidence: float) -> pd.DataFrame:
    """Mean discovery after each decision per method, with interval bounds (Fig. 5 data)."""
    n_points = table.discovery_curves.shape[1]
    frame = pd.DataFrame({"t_s": np.arange(n_points) * table.decision_s})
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


def run_evaluate(params: Params, root: Path) -> dict[str, Any]:
    """Stage ``evaluate``: every test tile × ``evaluate.n_seeds`` seeds, agent and Lawnmower."""
    tiles = load_split(params, root, "test")
    if not tiles:
        raise ValueError(f"{root / TILES_DIR / 'test.zarr'}: no test tiles")
    logged = _sections(params, (*ENV_SECTIONS, "evaluate"))
    logged["data"] = {"scenario": params.data.scenario}
    with stage_run("evaluate", logged, root, params.data.scenario,
                   record=root / RUNS_DIR / "evaluate.json"):
        started = time.perf_counter()
        table = evaluate_methods(params, root, tiles)
        wall = time.perf_counter() - started
        _write_csv(table.rows, root / EPISODES)
        table.save_curves(root / CURVES)
        _write_csv(discovery_curve_frame(table, params.evaluate.confidence),
                   root / DISCOVERY_CURVE)
        summary = summarize(table.rows, params.evaluate.confidence)
        write_json_atomic(root / METRICS, summary)
        for group, methods in summary.items():
            for method, metrics in methods.items():
                log_metrics({f"{group}/{method}/{metric}": value["mean"]
                             for metric, value in metrics.items()})
                log_metrics({f"{group}/{method}/{metric}_ci95": value["ci95"]
                             for metric, value in metrics.items()})
        log_metrics({"eval_wall_s": wall, "n_episodes": float(len(table.rows))})
        for path in (METRICS, EPISODES, DISCOVERY_CURVE):
            mlflow.log_artifact(str(root / path), "eval")
    return summary


def run_figures(params: Params, root: Path) -> dict[str, str]:
    """Stage ``figures``: Fig. 1–6 and the episode GIF into ``reports/figures/``."""
    from floodrl.experiment import figures

    tiles = load_split(params, root, "test")
    logged = _sections(params, (*ENV_SECTIONS, "figures", "evaluate"))
    logged["data"] = {"scenario": params.data.scenario}
    out = {key: root / FIGURES_DIR / name for key, name in FIGURE_FILES.items()}
    with stage_run("figures", logged, root, params.data.scenario,
                   record=root / RUNS_DIR / "figures.json"):
        tile = figures.pick_tile(tiles, params.figures.tile)
        seed = params.evaluate.seed + params.figures.seed
        table = evaluate_methods(params, root, [tile], keep_trajectories=[(tile.tile_id, seed)],
                                 seeds=[seed])
        rows = pd.read_csv(root / EPISODES)
        curves = pd.read_csv(root / DISCOVERY_CURVE)
        dpi = params.figures.dpi
        figures.fig1_layers(tile, out["fig1"], dpi)
        figures.fig2_observation(tile, params, seed, out["fig2"], dpi)
        figures.fig3_spawns(tile, params, params.figures.n_spawn_samples, out["fig3"], dpi)
        figures.fig4_discovery_vs_coverage(rows, params.evaluate.confidence, out["fig4"], dpi)
        figures.fig5_time_to_discovery(curves, out["fig5"], dpi)
        figures.fig6_trajectories(tile, {m: table.trajectories[(m, tile.tile_id, seed)]
                                         for m in (LAWNMOWER, AGENT)}, params, out["fig6"], dpi)
        figures.episode_gif(tile, load_agent(root / MODEL), params, seed, out["gif"],
                            params.figures.gif_fps, params.figures.gif_every)
        for path in out.values():
            mlflow.log_artifact(str(path), "figures")
    return {key: str(path.relative_to(root)) for key, path in out.items()}
