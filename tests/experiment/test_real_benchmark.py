"""The real benchmark: its validation-block rule, its skip line, and a small real run."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from stable_baselines3 import PPO

from floodrl import paths
from floodrl.config import params_from_dict
from floodrl.experiment.baselines import BaselineArtifacts
from floodrl.experiment.prior_channels import attach_prior, fit_prior
from floodrl.experiment.real_benchmark import (
    REAL_PRIOR_SUFFIX,
    STORE_FILES,
    TEST,
    VALIDATION,
    all_test,
    flown_tiles,
    validation_block,
)
from floodrl.experiment.real_stores import ensure_store, real_inputs
from floodrl.geo.tiles import read_tile_index
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim.fixtures import make_tile
from floodrl.sim.vec_env import BatchedFleetVecEnv

REPO = Path(__file__).resolve().parents[2]
# ../shared/data beside the checkout; FLOODRL_SHARED_DATA points elsewhere (a git worktree).
SHARED = Path(os.environ.get("FLOODRL_SHARED_DATA", REPO.parent / "shared" / "data"))
NO_SHARED = "../shared/data (real EMSR517 product, SRTM tile and SN8 footprints) absent"


Main = Callable[[list[str]], int]


@pytest.fixture
def main(monkeypatch: pytest.MonkeyPatch) -> Main:
    """``pipeline.real.main``, importable once the repository root is on the path."""
    monkeypatch.syspath_prepend(str(REPO))
    from pipeline.real import main as real_main

    return real_main


def _index(rows: list[tuple[str, float, str, int, str]]) -> pd.DataFrame:
    """A tile index of 1 km tiles: ``(tile_id, x_west, class, damage_px, split)``."""
    return pd.DataFrame({"tile_id": [r[0] for r in rows], "x_west": [r[1] for r in rows],
                         "y_north": [5_600_000.0] * len(rows), "class": [r[2] for r in rows],
                         "damage_px": [r[3] for r in rows], "split": [r[4] for r in rows]})


def test_the_validation_block_is_the_eastern_third_of_the_damaged_tiles() -> None:
    # 7 tiles with damage (important or damage_px > 0) at eastings 0..6 km: ceil(7/3) = 3, so
    # the cut is the centre of the one at 4 km; the empty tiles at and east of it join.
    rows = [(f"D{k}", 1000.0 * k, "important" if k % 2 else "other", 50 + k, "test")
            for k in range(7)]
    rows += [("Ewest", 500.0, "empty", 0, "test"), ("Eat", 4000.0, "empty", 0, "test"),
             ("Eeast", 9000.0, "empty", 0, "test"), ("Xeast", 8000.0, "important", 9, "excluded"),
             ("Onone", 3000.0, "other", 0, "test")]
    blocks = validation_block(_index(rows), 1000.0)
    assert blocks.damaged == 7
    assert blocks.cut_easting_m == 4500.0
    assert blocks.validation == ("D4", "Eat", "D5", "D6", "Eeast")
    assert blocks.test == ("D0", "Ewest", "D1", "D2", "D3", "Onone")
    assert set(blocks.block_of().values()) == {VALIDATION, TEST}
    assert "Xeast" not in blocks.block_of()  # excluded tiles are in neither block


def test_held_out_tiles_are_test_and_take_no_part_in_the_rule() -> None:
    rows = [("A", 0.0, "important", 10, "test"), ("B", 1000.0, "important", 10, "test"),
            ("C", 2000.0, "important", 10, "test"), ("D", 3000.0, "important", 10, "test")]
    blocks = validation_block(_index(rows), 1000.0, hold_out=["D"])
    # Without D, ceil(3 / 3) = 1 tile with damage: C, the easternmost of the other three.
    assert blocks.validation == ("C",)
    assert set(blocks.test) == {"A", "B", "D"}


def test_tied_eastings_at_the_cut_all_join_the_validation_block() -> None:
    # 4 damaged tiles, ceil(4/3) = 2: the 2nd easternmost shares its easting with a third one.
    rows = [("A", 0.0, "important", 5000, "test"), ("B", 1000.0, "important", 5000, "test"),
            ("C", 1000.0, "other", 10, "test"), ("D", 2000.0, "important", 2000, "test")]
    blocks = validation_block(_index(rows), 1000.0)
    assert blocks.validation == ("B", "C", "D") and blocks.test == ("A",)


def test_without_damage_or_on_sn8_every_tile_is_test() -> None:
    rows = [("A", 0.0, "empty", 0, "test"), ("B", 1000.0, "empty", 0, "test")]
    for blocks in (validation_block(_index(rows), 1000.0), all_test(_index(rows), 1000.0)):
        assert blocks.validation == () and blocks.test == ("A", "B")
        assert blocks.cut_easting_m is None


def test_a_missing_index_column_is_named() -> None:
    with pytest.raises(ValueError, match="missing column 'damage_px'"):
        validation_block(_index([("A", 0.0, "empty", 0, "test")]).drop(columns="damage_px"),
                         1000.0)


def test_flown_tiles_limits_tiles_not_blocks() -> None:
    rows = [(f"D{k}", 1000.0 * k, "important", 100 * (k % 3 + 1), "test") for k in range(6)]
    blocks = validation_block(_index(rows), 1000.0)
    damage = {r[0]: r[3] for r in rows}
    assert flown_tiles(blocks, damage, None, None) == {VALIDATION: ["D4", "D5"],
                                                       TEST: ["D0", "D1", "D2", "D3"]}
    # At most 1 per block, the most damaged first (D5: 300 px; D2: 300 px).
    assert flown_tiles(blocks, damage, None, 1) == {VALIDATION: ["D5"], TEST: ["D2"]}
    assert flown_tiles(blocks, damage, ["D1", "D3"], None) == {TEST: ["D1", "D3"]}


def _run(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pipeline.real", *args], cwd=cwd,
                          capture_output=True, text=True, check=False)


def test_without_the_real_data_it_prints_one_skip_line(tmp_path: Path) -> None:
    # The default --data is ../shared/data relative to --root: absent beside a temp folder.
    root = tmp_path / "repo"
    root.mkdir()
    shutil.copy(REPO / "params.yaml", root / "params.yaml")
    done = _run("--root", str(root))
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pipeline.real: skipped: ")
    assert str(tmp_path / "shared" / "data") in lines[0]
    assert not (root / "reports").exists() and not (root / "data").exists()


def test_a_missing_file_of_the_real_data_is_a_skip_naming_it(
        tmp_path: Path, main: Main, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    (data / "emsr517_aoi15_grading_v1").mkdir(parents=True)
    (data / "emsr517_aoi15_grading_v1" / "layer.json").write_text("{}")
    (data / "srtm3").mkdir()
    (data / "srtm3" / "N50E007.hgt").write_bytes(b"\0\0")
    assert main(["--root", str(REPO), "--data", str(data), "--out", str(tmp_path / "out"),
                 "--work", str(tmp_path / "work")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("pipeline.real: skipped: ")
    assert "buildings.geojson: file not found" in out[0]
    assert not (tmp_path / "out").exists() and not (tmp_path / "work").exists()


def test_a_bad_argument_is_a_one_line_error(tmp_path: Path, main: Main,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    # Checked before the data: a bad argument is an error even where the data is absent.
    for args, message in ((["--n-seeds", "0"], "--n-seeds: must be ≥ 1, got 0"),
                          (["--max-tiles", "0"], "--max-tiles: must be ≥ 1, got 0"),
                          (["--tiles", " , "], "--tiles: no tile id given"),
                          (["--params", str(tmp_path / "none.yaml")], "none.yaml: file not found")):
        assert main(["--root", str(REPO), "--data", str(tmp_path / "nowhere"), *args]) == 1
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0]
        assert captured.out == ""


# --------------------------------------------------------------------------- a small real run


@pytest.fixture(scope="module")
def trained_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A repository with an (untrained) agent and clone for 1 km tiles, the prior beside them
    and baselines fitted on two synthetic village tiles; 12 s missions, two baselines."""
    root = tmp_path_factory.mktemp("trained")
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["fleet"]["horizon_s"] = 12.0
    raw["baselines"]["methods"] = ["prior_lawnmower", "greedy_planner"]
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    params = params_from_dict(raw)
    train = [make_tile("village", params.grid.tile_px, s) for s in (1, 2)]
    prior = fit_prior(params, train, [])
    (root / paths.MODELS_DIR).mkdir()
    prior.save(root / paths.PRIOR)
    BaselineArtifacts(prior=prior).save(root / paths.BASELINES_DIR)
    venv = BatchedFleetVecEnv(attach_prior(train, prior), 2, fleet=params.fleet,
                              observation=params.observation, seed=0)
    model = PPO(FleetPolicy, venv, n_steps=8, batch_size=16,
                policy_kwargs=policy_kwargs("fast"), device="cpu")
    model.save(root / paths.MODEL)
    shutil.copy(root / paths.MODEL, root / paths.CLONE)  # the step-0 clone (same weights)
    (root / paths.TRAIN_METRICS).parent.mkdir(parents=True)
    (root / paths.TRAIN_METRICS).write_text(json.dumps({"agent_label": "tiny"}))
    return root


@pytest.mark.slow
@pytest.mark.shared_data
def test_a_small_real_run_end_to_end(trained_root: Path, tmp_path: Path, main: Main,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    if not SHARED.is_dir():
        pytest.skip(NO_SHARED)
    work, out = tmp_path / "work", tmp_path / "out"
    assert main(["--root", str(trained_root), "--data", str(SHARED), "--work", str(work),
                 "--out", str(out), "--n-seeds", "1", "--max-tiles", "1"]) == 0
    printed = capsys.readouterr().out
    assert "## aoi15: agent (tiny)" in printed and "## sn8: agent (tiny)" in printed
    methods = {"agent", "clone", "lawnmower", "prior_lawnmower", "greedy_planner",
               f"greedy_planner{REAL_PRIOR_SUFFIX}"}
    for store, n_flown in (("aoi15", 2), ("sn8", 1)):
        for name in STORE_FILES:
            assert (out / store / name).is_file(), (store, name)
        assert (out / store / "gain_map.png").stat().st_size > 10_000
        rows = pd.read_csv(out / store / "episodes.csv")
        assert set(rows["method"]) == methods
        assert len(rows) == len(methods) * n_flown  # methods × tiles × 1 seed
        summary = json.loads((out / store / "summary.json").read_text())
        assert summary["agent_label"] == "agent (tiny)" and summary["n_seeds"] == 1
        assert set(summary["flown_tiles"]) == set(rows["block"])
        for block, stats in summary["blocks"].items():
            assert set(stats["methods"]) == methods
            assert set(stats["paired"]) == {"agent-greedy_planner", "agent-lawnmower",
                                            "agent-clone"}
            agent = stats["methods"]["agent"]
            assert set(agent) == {"discovery", "coverage", "crash_rate", "shield_rate"}
            assert {"mean", "mean_ci95", "iqm"} <= set(agent["coverage"])
            # The clone has the agent's weights: their paired difference is exactly 0.
            assert stats["paired"]["agent-clone"]["coverage"]["mean"] == 0.0
            assert set(summary["priors"][block]) == {"training_prior", "real_prior"}
        per_tile = pd.read_csv(out / store / "per_tile.csv")
        assert len(per_tile) == len(rows) and (per_tile["n_targets"] >= 0).all()
    aoi15 = json.loads((out / "aoi15" / "summary.json").read_text())
    sn8 = json.loads((out / "sn8" / "summary.json").read_text())
    # The blocks follow the rule on the whole store, whatever was flown.
    index = read_tile_index(work / "aoi15" / paths.TILE_INDEX)
    sn8_tiles = sn8["block_tiles"][TEST]
    blocks = validation_block(index, 1000.0, hold_out=sn8_tiles)
    assert set(sn8_tiles) <= set(blocks.test)  # the SN8 window is never a validation tile
    assert not any(p.startswith("/") for p in (aoi15["root"], aoi15["tile_store"]))
    assert aoi15["block_tiles"] == {VALIDATION: list(blocks.validation),
                                    TEST: list(blocks.test)}
    kept = set(index.loc[index["split"] != "excluded", "tile_id"])
    assert set(blocks.validation) | set(blocks.test) == kept
    assert not set(blocks.validation) & set(blocks.test)
    assert set(aoi15["blocks"]) == {VALIDATION, TEST}
    assert sn8["block_tiles"][VALIDATION] == [] and len(sn8["block_tiles"][TEST]) == 3
    assert set(sn8["blocks"]) == {TEST}
    # sn8 tiles that the real prior saw (as aoi15 validation tiles) are named.
    assert set(sn8["real_prior_fitted_on"]) <= set(blocks.validation)
    assert set(sn8["real_prior_fitted_on"]) <= set(sn8["flown_tiles"][TEST])
    assert np.isfinite(aoi15["priors"][TEST]["real_prior"]["roc_auc"])
    # A second build with the same params and inputs reuses the stores.
    raw = yaml.safe_load((trained_root / "params.yaml").read_text())
    before = (work / "sn8" / "build.json").stat().st_mtime_ns
    started = time.perf_counter()
    _, record, rebuilt = ensure_store(work, "sn8", raw, real_inputs(SHARED))
    assert not rebuilt and record["hash"] == sn8["store_hash"]
    assert (work / "sn8" / "build.json").stat().st_mtime_ns == before
    assert time.perf_counter() - started < 10.0
    assert (work / ".gitignore").read_text().strip().endswith("*")
