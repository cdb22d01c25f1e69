"""The train → evaluate → figures stages end to end on tiny tile stores, into a temp MLflow db."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import pandas as pd
import pytest
import yaml
from stable_baselines3 import PPO

from floodrl import paths
from floodrl.config import Evaluate, Figures, Grid, Params, Ppo, Train, as_dict
from floodrl.experiment.evaluate import EVALUATE_OUTPUTS, run_evaluate
from floodrl.experiment.figures import run_figures
from floodrl.experiment.rollout import ModelFileError
from floodrl.experiment.stats import GROUPS
from floodrl.experiment.stats import METRICS as METRIC_NAMES
from floodrl.experiment.tracking import PIPELINE_RUN_ENV, flatten_metrics
from floodrl.experiment.train import run_train
from floodrl.geo.tiles import TileSet, TileSetError, index_frame, write_tile_index, write_zarr
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim.fixtures import make_tile
from floodrl.sim.vec_env import BatchedFleetVecEnv
from floodrl.tile import LAYERS, Tile

TILE_PX = 300
REPO = Path(__file__).resolve().parents[2]


def write_stores(root: Path, splits: dict[str, list[tuple[Tile, str]]]) -> None:
    """Tile stores and index like the tiles stage writes them, from in-memory tiles."""
    rows = []
    for split, members in splits.items():
        tiles = [t for t, _ in members]
        table = pd.DataFrame({
            "tile_id": [f"E{i}_N{len(rows) + i}_{split}" for i in range(len(tiles))],
            "x_west": [1000.0 * (len(rows) + i) for i in range(len(tiles))],
            "y_north": [5000.0] * len(tiles),
            "class": [c for _, c in members], "split": [split] * len(tiles),
            "damage_px": [int(np.count_nonzero(t.damage)) for t in tiles],
        })
        rows.extend(table.to_dict("records"))
        layers = {name: np.stack([getattr(t, name) for t in tiles]) for name in LAYERS}
        write_zarr(TileSet(layers=layers, table=table, crs="EPSG:25832", resolution_m=2.0),
                   root / "data" / "tiles" / f"{split}.zarr")
    write_tile_index(index_frame(pd.DataFrame(rows), TILE_PX * 2.0, "EPSG:25832"),
                     root / "data" / "tiles" / "index.gpkg")


def tiny_params() -> Params:
    params = Params()
    return dataclasses.replace(
        params,
        grid=Grid(tile_size_m=TILE_PX * 2.0),
        fleet=dataclasses.replace(params.fleet, horizon_s=12.0),
        ppo=Ppo(n_steps=32, batch_size=64, n_epochs=1),
        train=Train(total_timesteps=128, n_envs=4, eval_every_steps=128,
                    checkpoint_every_steps=128, eval_seeds=1, progress_bar=False,
                    torch_threads=1, device="cpu", val_augment=False),
        evaluate=Evaluate(n_seeds=2),
        figures=Figures(n_spawn_samples=3, dpi=40),
        baselines=dataclasses.replace(params.baselines, methods=["prior_lawnmower",
                                                                 "greedy_planner"]),
    )


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("repo")
    write_stores(root, {
        "train": [(make_tile("village", TILE_PX, s), "other") for s in (1, 2)],
        "val": [(make_tile("village", TILE_PX, 3), "important")],
        "test": [(make_tile("village", TILE_PX, 4), "important"),
                 (make_tile("empty", TILE_PX, 5), "empty")],
    })
    return root


@pytest.mark.slow
def test_stages_end_to_end(repo: Path, monkeypatch: pytest.MonkeyPatch,
                            capsys: pytest.CaptureFixture[str]) -> None:
    uri = f"sqlite:///{repo / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv(PIPELINE_RUN_ENV, "end-to-end")
    params = tiny_params()
    with pytest.raises(ModelFileError, match="model file not found"):
        run_evaluate(params, repo)
    train = run_train(params, repo)
    assert train["steps"] == 128 and (repo / "models" / "agent.zip").is_file()
    assert (repo / "reports" / "train" / "history.csv").is_file()
    summary = run_evaluate(params, repo)
    # A bar over the episodes: (agent, lawnmower, 2 baselines) × 2 tiles × 2 seeds.
    assert "evaluate: 100%" in (err := capsys.readouterr().err) and "16/16" in err
    saved = json.loads((repo / paths.METRICS).read_text())
    assert set(saved) == set(GROUPS)
    for method in ("agent", "lawnmower"):
        assert set(saved["all"][method]) == set(METRIC_NAMES)
        assert set(saved["all"][method]["coverage"]) == {"mean", "ci95"}
    assert saved["empty"]["agent"]["discovery"]["mean"] is None  # NaN: no targets on the tile
    assert summary["important"]["lawnmower"]["discovery"]["mean"] > 0
    episodes = pd.read_csv(repo / "reports" / "eval" / "episodes.csv")
    assert len(episodes) == 4 * 2 * 2  # (agent, lawnmower, 2 baselines) × tiles × seeds
    assert {"cross_tile_discovery", "adaptation", "shield_rate"} <= set(episodes.columns)
    assert set(saved["all"]) == {"agent", "lawnmower", "prior_lawnmower", "greedy_planner"}
    headline = json.loads((repo / paths.HEADLINE).read_text())
    assert list(headline) == ["discovery", "coverage", "crash_rate", "best_baseline"]
    assert headline["coverage"]["agent"] == round(saved["all"]["agent"]["coverage"]["mean"], 4)
    paired = json.loads((repo / "reports" / "eval" / "paired.json").read_text())
    assert set(paired["all"]) == {"agent", "prior_lawnmower", "greedy_planner"}
    assert paired["all"]["agent"]["coverage"]["n"] == 2 * 2
    curve = pd.read_csv(repo / "reports" / "eval" / "discovery_curve.csv")
    assert {"t_s", "agent", "agent_lo", "agent_hi", "lawnmower"} <= set(curve.columns)
    figures = run_figures(params, repo)
    assert "figures: 100%" in (err := capsys.readouterr().err) and "8/8" in err
    for name in paths.FIGURE_FILES.values():
        path = repo / "reports" / "figures" / name
        assert path.is_file() and path.stat().st_size > 1000, name
    assert set(figures) == set(paths.FIGURE_FILES)
    client = mlflow.MlflowClient(tracking_uri=uri)
    for stage in ("train", "evaluate", "figures"):
        record = json.loads((repo / "reports" / "mlflow" / f"{stage}.json").read_text())
        run = client.get_run(record["run_id"])
        assert run.data.tags["stage"] == stage and run.info.status == "FINISHED"
        assert run.data.params["fleet.n_drones"] == "3"
    parents = {json.loads((repo / "reports" / "mlflow" / f"{stage}.json").read_text())[
        "parent_run_id"] for stage in ("train", "evaluate", "figures")}
    assert len(parents) == 1 and client.get_run(parents.pop()).info.status == "FINISHED"
    evaluate_run = client.get_run(
        json.loads((repo / "reports" / "mlflow" / "evaluate.json").read_text())["run_id"])
    # The evaluate run: the headline (and two figures of the stage); the tables as artifacts.
    assert set(evaluate_run.data.metrics) - {"eval_wall_s", "n_episodes"} == set(
        flatten_metrics(headline))
    artifacts = {a.path for a in client.list_artifacts(evaluate_run.info.run_id, "eval")}
    assert {"eval/metrics.json", "eval/methods.csv"} <= artifacts
    # One run per method under it, every one with the same metric keys.
    methods = client.search_runs(
        [evaluate_run.info.experiment_id],
        f"tags.`mlflow.parentRunId` = '{evaluate_run.info.run_id}'")
    by_method = {r.data.tags["method"]: r.data.metrics for r in methods}
    assert set(by_method) == set(saved["all"])
    for method, metrics in by_method.items():
        assert metrics["coverage"] == saved["all"][method]["coverage"]["mean"]
        assert {"discovery", "discovery_ci95", "crash_rate", "important/discovery",
                "n_episodes"} <= set(metrics), method
    assert metrics["n_episodes"] == 2 * 2
    assert "vs_lawnmower/discovery" in by_method["agent"]
    assert "decomposition/gain" in by_method["agent"]  # path_fit: NaN on so few tiles
    # Validation as curves, the agent as a registered model.
    train_run = json.loads((repo / "reports" / "mlflow" / "train.json").read_text())["run_id"]
    history = client.get_metric_history(train_run, "val/discovery")
    assert [m.step for m in history] == pd.read_csv(repo / paths.TRAIN_HISTORY)["step"].tolist()
    version = client.get_latest_versions("floodrl-agent")[0]
    assert version.run_id == train_run
    model = mlflow.pyfunc.load_model("models:/floodrl-agent/latest")
    observation = model.input_example
    assert model.predict(observation).shape == (1, params.fleet.n_drones)


def test_a_store_of_another_grid_is_refused(repo: Path) -> None:
    params = dataclasses.replace(tiny_params(), grid=Grid(tile_size_m=1000.0))
    with pytest.raises(TileSetError, match="another grid"):
        run_evaluate(params, repo)


def test_missing_tile_store(tmp_path: Path) -> None:
    with pytest.raises(TileSetError, match="not found"):
        run_train(tiny_params(), tmp_path)


def _outputs(root: Path, rels: tuple[Path, ...]) -> dict[str, tuple[int, bytes]]:
    """Every file of the given outputs (files or folders): inode and bytes."""
    files = []
    for rel in rels:
        path = root / rel
        files += sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return {str(p.relative_to(root)): (p.stat().st_ino, p.read_bytes()) for p in files}


@pytest.mark.slow
def test_a_read_only_reports_folder_leaves_the_evaluation_whole(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, make_read_only: Any) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    root = tmp_path / "repo"
    write_stores(root, {
        "train": [(make_tile("village", TILE_PX, 1), "other")],
        "val": [(make_tile("village", TILE_PX, 3), "important")],
        "test": [(make_tile("village", TILE_PX, 4), "important")],
    })
    params = dataclasses.replace(tiny_params(), evaluate=Evaluate(n_seeds=1),
                                 baselines=dataclasses.replace(tiny_params().baselines,
                                                               methods=["prior_lawnmower"]))
    tiles = [make_tile("village", TILE_PX, 4)]
    venv = BatchedFleetVecEnv(tiles, 2, fleet=params.fleet, seed=0)
    PPO(FleetPolicy, venv, n_steps=8, batch_size=16, policy_kwargs=policy_kwargs("fast"),
        device="cpu").save(root / paths.MODEL)
    run_evaluate(params, root)
    before = _outputs(root, EVALUATE_OUTPUTS)
    assert len(before) > len(EVALUATE_OUTPUTS)  # models/baselines holds several files
    # Another seed: a new set would differ from the old one in every file.
    other = dataclasses.replace(params, evaluate=Evaluate(n_seeds=1, seed=params.evaluate.seed + 1))

    # The case: read-only reports/eval, through the CLI: one line, no traceback.
    (root / "params.yaml").write_text(yaml.safe_dump(
        {k: v for k, v in as_dict(other).items() if k != "extra"}))
    problem = make_read_only(root / paths.EPISODES.parent)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-m", "pipeline.evaluate", "--root", str(root)],
                          cwd=REPO, env=env, capture_output=True, text=True, check=False)
    assert done.returncode == 1, done.stderr[-2000:]
    assert done.stderr.splitlines()[-1:] == [f"error: {root / paths.EPISODES}: {problem}"]
    assert "Traceback" not in done.stderr
    assert _outputs(root, EVALUATE_OUTPUTS) == before

    # Read-only reports/ (reports/eval writable again): before, the new episodes and curves
    # landed beside the old metrics; now nothing moves.
    make_read_only.restore()
    make_read_only(root / "reports")
    with pytest.raises(OSError) as failed:
        run_evaluate(other, root)
    assert failed.value.filename == str(root / paths.METRICS)
    assert _outputs(root, EVALUATE_OUTPUTS) == before
    litter = [p for p in (root / "reports").rglob(".*")] + list((root / "models").glob(".*"))
    assert litter == []
