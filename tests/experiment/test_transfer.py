"""Transfer: a model of one scenario flown on another scenario's tile store."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from stable_baselines3 import PPO

from floodrl import paths
from floodrl.config import Params
from floodrl.experiment.prior_channels import attach_prior, fit_prior
from floodrl.experiment.transfer import TARGET_PRIOR_SUFFIX, TRANSFER_FILES, run_transfer
from floodrl.geo.tiles import TileSet, TileSetError, write_zarr
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim.fixtures import make_tile
from floodrl.sim.vec_env import BatchedFleetVecEnv
from floodrl.tile import LAYERS

from .test_pipeline_stages import TILE_PX, tiny_params, write_stores

REPO = Path(__file__).resolve().parents[2]
PRIOR_METHODS = ["prior_lawnmower", "greedy_planner"]


def _params() -> Params:
    """The tiny set-up with the context channels on (the agent sees the training prior)."""
    params = tiny_params()
    return dataclasses.replace(params, observation=dataclasses.replace(
        params.observation, layer_window_m=400.0, context_window_m=1200.0))


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The training scenario: tile stores and an (untrained) agent made for its environment."""
    root = tmp_path_factory.mktemp("source")
    write_stores(root, {
        "train": [(make_tile("village", TILE_PX, s), "important") for s in (1, 2)],
        "val": [(make_tile("village", TILE_PX, 3), "important")],
        "test": [(make_tile("village", TILE_PX, 4), "important")],
    })
    params = _params()
    train = [make_tile("village", TILE_PX, s) for s in (1, 2)]
    prior = fit_prior(params, train, [])
    (root / paths.MODELS_DIR).mkdir()
    prior.save(root / paths.PRIOR)
    venv = BatchedFleetVecEnv(attach_prior(train, prior), 2, fleet=params.fleet,
                              observation=params.observation, seed=0)
    model = PPO(FleetPolicy, venv, n_steps=8, batch_size=16,
                policy_kwargs=policy_kwargs("fast"), device="cpu")
    model.save(root / paths.MODEL)
    return root


def _target(root: Path, tile_px: int = TILE_PX, train: bool = True) -> Path:
    """Another scenario's tile store: two village test tiles and an empty one."""
    splits = {
        "train": [(make_tile("village", tile_px, s), "important") for s in (11, 12)] if train
        else [],
        "val": [(make_tile("village", tile_px, 13), "important")] if train else [],
        "test": [(make_tile("village", tile_px, 14), "important"),
                 (make_tile("village", tile_px, 15), "important"),
                 (make_tile("empty", tile_px, 16), "empty")],
    }
    if not train:
        # write_stores needs a tile per split to stack; empty splits are written as 0 tiles.
        splits = {k: v for k, v in splits.items() if v}
    write_stores(root, splits)
    if not train:
        _empty_split_stores(root)
    return root / paths.TILES_DIR


def _empty_split_stores(root: Path) -> None:
    """Empty train and val stores beside the test store (what tiles.split=all_test writes)."""
    empty = TileSet(layers={name: np.zeros((0, TILE_PX, TILE_PX), np.uint8) for name in LAYERS},
                    table=pd.DataFrame({"tile_id": pd.Series([], dtype=str),
                                        "x_west": pd.Series([], dtype=float),
                                        "y_north": pd.Series([], dtype=float)}),
                    crs="EPSG:25832", resolution_m=2.0)
    for split in ("train", "val"):
        write_zarr(empty, root / paths.tile_store(split))


@pytest.mark.slow
def test_transfer_flies_every_method_on_the_target_test_tiles(source: Path, tmp_path: Path
                                                              ) -> None:
    target = _target(tmp_path / "target")
    out = tmp_path / "reports" / "transfer" / "tiny"
    report = run_transfer(_params(), source, target, out)
    for name in TRANSFER_FILES:
        assert (out / name).is_file(), name
    rows = pd.read_csv(out / "episodes.csv")
    second = [f"{m}{TARGET_PRIOR_SUFFIX}" for m in PRIOR_METHODS]
    assert set(rows["method"]) == {"agent", "lawnmower", *PRIOR_METHODS, *second}
    assert len(rows) == 6 * 3 * 2  # methods × target test tiles × seeds
    assert set(rows["tile_id"]) == set(report["target"]["test_tile_ids"])
    assert report["target"] == {**report["target"], "train_tiles": 2, "val_tiles": 1,
                                "test_tiles": 3, "test_tiles_with_targets": 2}
    # Tile-level intervals over the two tiles with targets, gains paired with the Lawnmower.
    agent = report["methods"]["agent"]
    assert agent["discovery"]["n_tiles"] == 2 and agent["coverage"]["n_tiles"] == 3
    assert agent["gain"]["n_tiles"] == 2 and np.isfinite(agent["gain"]["ci95_tile"])
    assert "gain" not in report["methods"]["lawnmower"]
    per_tile = rows[rows["method"] == "agent"].groupby("tile_id")["discovery"].mean()
    assert agent["discovery"]["mean"] == pytest.approx(per_tile.dropna().mean())
    # The first rows use the training scenario's prior, the second the target's.
    assert report["prior_of"] == {"agent": "training scenario",
                                  "prior_lawnmower": "training scenario",
                                  "greedy_planner": "training scenario",
                                  **dict.fromkeys(second, "target training tiles")}
    assert report["baselines"] == "fitted on the training scenario's tiles"
    assert set(report["priors"]) == {"training_on_test", "target_on_val", "target_on_test"}
    assert 0.0 <= report["priors"]["target_on_val"]["roc_auc"] <= 1.0
    saved = json.loads((out / "transfer.json").read_text())
    assert saved["methods"]["agent"]["gain"]["n_tiles"] == 2
    table = (out / "transfer.md").read_text()
    assert "| `greedy_planner+target_prior` | target training tiles |" in table
    summary = json.loads((out / "metrics.json").read_text())
    assert set(summary["all"]) == set(rows["method"])


@pytest.mark.slow
def test_a_store_without_training_tiles_gets_no_second_prior(source: Path, tmp_path: Path
                                                              ) -> None:
    target = _target(tmp_path / "target", train=False)
    params = dataclasses.replace(_params(), evaluate=dataclasses.replace(
        _params().evaluate, n_seeds=1))
    report = run_transfer(params, source, target, tmp_path / "out")
    assert set(report["methods"]) == {"agent", "lawnmower", *PRIOR_METHODS}
    assert report["target"]["train_tiles"] == 0 and "target_on_val" not in report["priors"]


def test_a_store_of_another_grid_is_a_one_line_error_naming_it(source: Path, tmp_path: Path
                                                               ) -> None:
    target = _target(tmp_path / "target", tile_px=250)
    with pytest.raises(TileSetError, match=r"train\.zarr: tiles are 250 px, expected 300 px"):
        run_transfer(_params(), source, target, tmp_path / "out")
    params_file = tmp_path / "params.yaml"
    params_file.write_text("grid:\n  tile_size_m: 600.0\n")
    result = subprocess.run(
        [sys.executable, "-m", "pipeline.transfer", "--tiles", str(target), "--out",
         str(tmp_path / "out"), "--root", str(source), "--params", str(params_file)],
        cwd=REPO, capture_output=True, text=True, check=False)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(target) in lines[0]
    assert "expected 300 px" in lines[0]
    assert not (tmp_path / "out").exists()


def test_a_folder_that_is_no_tile_store_is_refused(source: Path, tmp_path: Path) -> None:
    with pytest.raises(TileSetError, match="tile store folder not found"):
        run_transfer(_params(), source, tmp_path / "nowhere", tmp_path / "out")
    (tmp_path / "half").mkdir()
    with pytest.raises(TileSetError, match=r"half: no index\.gpkg"):
        run_transfer(_params(), source, tmp_path / "half", tmp_path / "out")
