"""PPO training on tiny tiles: MLflow curves, best-model keeping, checkpoint resume, bad params."""

from __future__ import annotations

from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
import pytest
import torch as th

from floodrl import paths
from floodrl.config import (
    ConfigError,
    Params,
    Ppo,
    Reward,
    Train,
    apply_profile,
    as_dict,
    from_dict,
    replace,
)
from floodrl.experiment.callbacks import MODEL_FILE, STATE_FILE
from floodrl.experiment.prior_channels import attach_prior
from floodrl.experiment.rollout import load_agent
from floodrl.experiment.tracking import stage_run
from floodrl.experiment.train import (
    LinearSchedule,
    fingerprint,
    make_training_env,
    tiles_digest,
    train_agent,
    training_inputs,
    training_tile_list,
    validation_tiles,
)
from floodrl.experiment.validation import is_better
from floodrl.geo.tiles import LazyTiles, read_tiles, write_zarr
from floodrl.geo.tiles import TileSet as StoredTiles
from floodrl.planners.lawnmower import LawnmowerPlanner
from floodrl.sim.env import FleetCoverageEnv
from floodrl.sim.fixtures import make_tile

TILE_PX = 300  # 600 m tiles keep episodes short and the formation spawn feasible


def tiny_params(**train: object) -> Params:
    params = Params()
    return replace(
        params,
        fleet=replace(params.fleet, horizon_s=12.0),
        ppo=Ppo(n_steps=32, batch_size=64, n_epochs=1, lr_schedule="linear"),
        train=Train(**{"total_timesteps": 256, "n_envs": 4, "eval_every_steps": 128,
                       "checkpoint_every_steps": 128, "eval_seeds": 1, "progress_bar": False,
                       "torch_threads": 1, "device": "cpu", "val_augment": False,
                       **train}),  # type: ignore[arg-type]
    )


def probe(params: Params, tiles: list) -> FleetCoverageEnv:  # type: ignore[type-arg]
    """An env with the spaces the agents of ``params`` fly (what load_agent reads them for)."""
    return FleetCoverageEnv(tiles, fleet=params.fleet, sensor=params.sensor,
                            observation=params.observation, reward=params.reward,
                            spawn=params.spawn)


@pytest.fixture(scope="module")
def tiles() -> tuple[list, list]:  # type: ignore[type-arg]
    train = [make_tile("village", TILE_PX, seed) for seed in (1, 2)]
    val = [make_tile("village", TILE_PX, 3), make_tile("empty", TILE_PX, 4)]
    return train, val


@pytest.mark.slow
def test_tiny_training_logs_curves_to_mlflow(tmp_path: Path, tiles: tuple[list, list],
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    params = tiny_params()
    model_path = tmp_path / "models" / "agent.zip"
    baseline = LawnmowerPlanner(params.fleet, params.sensor, TILE_PX * 2.0)
    with stage_run("train", {"train": as_dict(params.train)}, tmp_path,
                   "synthetic") as run:
        result = train_agent(*tiles, params, model_path, tmp_path / "ckpt", baseline=baseline)
    assert result.num_timesteps == 256 and result.resumed_from == 0
    assert [row["step"] for row in result.history] == [128.0, 256.0]
    assert result.best in result.history
    assert set(result.baseline) >= {"coverage", "discovery", "crash_rate"}
    agent = load_agent(model_path, probe(params, tiles[1]))
    assert agent.observation_space["image"].shape == (12, 96, 96)
    client = mlflow.MlflowClient(tracking_uri=uri)
    metrics = client.get_run(run.info.run_id).data.metrics
    for key in ("val/discovery", "val/coverage", "val/crash_rate", "train/value_loss",
                "train/policy_gradient_loss", "time/steps_per_s", "episode/coverage",
                "rollout/ep_rew_mean", "val_lawnmower/coverage"):
        assert key in metrics, key
    assert len(client.get_metric_history(run.info.run_id, "val/discovery")) == 2


class _Killed(Exception):
    pass


@pytest.mark.slow
def test_an_interrupted_run_resumes_from_its_checkpoint(tmp_path: Path,
                                                        tiles: tuple[list, list]) -> None:
    params = tiny_params()
    ckpt = tmp_path / "ckpt"

    def kill(row: dict[str, float]) -> None:
        raise _Killed  # as if the process died right after the first checkpoint

    with pytest.raises(_Killed):
        train_agent(*tiles, params, tmp_path / "agent.zip", ckpt, on_validation=kill)
    assert (ckpt / STATE_FILE).is_file() and not (tmp_path / "agent.zip").exists()
    result = train_agent(*tiles, params, tmp_path / "agent.zip", ckpt)
    assert result.resumed_from == 128
    assert result.num_timesteps == 256
    assert [row["step"] for row in result.history] == [128.0, 256.0]
    # The finished run is a no-op to repeat; another configuration starts afresh.
    again = train_agent(*tiles, params, tmp_path / "agent.zip", ckpt)
    assert again.resumed_from == 256 and again.num_timesteps == 256
    other = replace(params, reward=replace(params.reward, crash=300.0))
    assert fingerprint(other, *tiles) != fingerprint(params, *tiles)
    fresh = train_agent(*tiles, other, tmp_path / "agent.zip", ckpt)
    assert fresh.resumed_from == 0


def test_damaged_tiles_are_drawn_more_often(tiles: tuple[list, list]) -> None:  # type: ignore[type-arg]
    village, empty = tiles[1]
    params = tiny_params(damaged_tile_repeat=3)
    drawn = training_tile_list([village, empty], replace(
        params, train=replace(params.train, augment="none")))
    assert drawn.count(village) == 3 and drawn.count(empty) == 1
    augmented = training_tile_list([village, empty], params)
    assert len(augmented) == 8 * 3 + 8 and len({t.tile_id for t in augmented}) == 16
    assert len(validation_tiles([village, empty], tiny_params())) == 2
    assert len(validation_tiles([village, empty], tiny_params(val_augment=True))) == 16


def test_linear_schedule() -> None:
    schedule = LinearSchedule(1e-3)
    assert schedule(1.0) == 1e-3 and schedule(0.5) == 5e-4 and schedule(-0.1) == 0.0


@pytest.mark.slow
def test_training_behind_the_policy_shield(tmp_path: Path, tiles: tuple[list, list]) -> None:
    params = tiny_params(total_timesteps=128, eval_every_steps=128, shield="policy")
    params = replace(params, fleet=replace(params.fleet,
                                                                   safety_shield=True))
    result = train_agent(*tiles, params, tmp_path / "agent.zip", tmp_path / "ckpt")
    assert result.num_timesteps == 128
    assert result.history[-1]["crash_rate"] == 0.0  # validation flies the env's shield
    agent = load_agent(tmp_path / "agent.zip", probe(params, tiles[1]))
    assert agent.policy.action_shield is None  # not saved


@pytest.mark.slow
def test_critic_warmup_trains_only_the_value_head(tmp_path: Path,
                                                  tiles: tuple[list, list]) -> None:  # type: ignore[type-arg]
    models = []
    for steps in (128, 256):
        params = tiny_params(total_timesteps=steps, critic_warmup_steps=10_000)
        train_agent(*tiles, params, tmp_path / f"agent{steps}.zip", tmp_path / f"ckpt{steps}")
        agent = load_agent(tmp_path / f"ckpt{steps}" / MODEL_FILE, probe(params, tiles[1]))
        models.append(agent.policy.state_dict())
    short, long = models
    # Same seed, same start: 128 more decisions moved the critic and nothing else.
    assert not th.equal(short["value_net.weight"], long["value_net.weight"])
    frozen = [k for k in short if not k.startswith("value_net.")]
    assert frozen and all(th.equal(short[k], long[k]) for k in frozen)


def test_is_better_prefers_safe_then_discovering() -> None:
    safe = {"crash_rate": 0.0, "discovery": 0.5, "coverage": 0.6}
    risky = {"crash_rate": 0.5, "discovery": 0.9, "coverage": 0.7}
    assert is_better(safe, None, 0.05)
    assert is_better(safe, risky, 0.05) and not is_better(risky, safe, 0.05)
    assert is_better({**safe, "discovery": 0.6}, safe, 0.05)
    assert is_better({**risky, "crash_rate": 0.25}, risky, 0.05)
    no_targets = {"crash_rate": 0.0, "discovery": float("nan"), "coverage": 0.7}
    assert is_better(no_targets, {**no_targets, "coverage": 0.6}, 0.05)
    # Discovery bought with coverage below the floor does not count.
    narrow = {"crash_rate": 0.0, "discovery": 0.9, "coverage": 0.55}
    assert not is_better(narrow, safe, 0.05, min_coverage=0.58)
    assert is_better(narrow, safe, 0.05)
    assert is_better({**narrow, "coverage": 0.57}, narrow, 0.05, min_coverage=0.58)


def test_a_gain_within_the_margin_does_not_replace_the_kept_model() -> None:
    kept = {"crash_rate": 0.0, "coverage": 0.7, "discovery": 0.913}
    assert is_better({**kept, "discovery": 0.914}, kept, 0.05)  # no margin: any gain
    assert not is_better({**kept, "discovery": 0.914}, kept, 0.05, min_gain=0.01)
    assert not is_better({**kept, "discovery": 0.923}, kept, 0.05, min_gain=0.01)
    assert is_better({**kept, "discovery": 0.924}, kept, 0.05, min_gain=0.01)
    assert is_better({**kept, "discovery": 0.5}, None, 0.05, min_gain=0.01)  # the first is kept
    # Below the coverage floor the rows are ranked by coverage, with the same margin: the
    # a30c705 repro kept a checkpoint 0.04 coverage points above its clone and lost 4.6 on test.
    clone = {"crash_rate": 0.0, "coverage": 0.707137, "discovery": 0.913164}
    step_2048 = {"crash_rate": 0.0, "coverage": 0.707565, "discovery": 0.914252}
    assert is_better(step_2048, clone, 0.05, min_coverage=0.709)
    assert not is_better(step_2048, clone, 0.05, min_coverage=0.709, min_gain=0.01)
    assert is_better({**clone, "coverage": 0.72}, clone, 0.05, min_coverage=0.73, min_gain=0.01)


def test_the_margin_is_measured_from_the_start_not_from_the_kept_checkpoint() -> None:
    # Validation rows of reports/long_ppo_153k (coverage floor 0.7089): the clone covers too
    # little, so the first checkpoint within the floor is kept (30,720) although it found only
    # 0.4 points more; measured from it, 81,920 (+0.7 over it) would never replace it.
    clone = {"crash_rate": 0.0, "coverage": 0.707137, "discovery": 0.913164}
    at_30720 = {"crash_rate": 0.0, "coverage": 0.714772, "discovery": 0.916868}
    at_61440 = {"crash_rate": 0.0, "coverage": 0.717587, "discovery": 0.921926}
    at_81920 = {"crash_rate": 0.0, "coverage": 0.727958, "discovery": 0.924171}
    floor = {"max_crash_rate": 0.05, "min_coverage": 0.7089, "min_gain": 0.01}
    assert is_better(at_30720, clone, **floor, reference=clone)
    assert not is_better(at_81920, at_30720, **floor)  # anchored on the kept checkpoint
    assert is_better(at_81920, at_30720, **floor, reference=clone)
    assert not is_better(at_61440, at_30720, **floor, reference=clone)  # +0.88 over the clone
    # It must still beat the kept one, and with the start kept the rule is the old one.
    assert not is_better(at_61440, at_81920, **floor, reference=clone)
    qualifying_clone = {**clone, "coverage": 0.72}
    for row in (at_30720, at_61440, at_81920):
        assert (is_better(row, qualifying_clone, **floor, reference=qualifying_clone)
                == is_better(row, qualifying_clone, **floor))
    # Below the floor the coverage fallback is anchored the same way.
    low = {"crash_rate": 0.0, "coverage": 0.60, "discovery": 0.9}
    assert is_better({**low, "coverage": 0.605}, {**low, "coverage": 0.602}, **floor,
                     reference={**low, "coverage": 0.594})
    assert not is_better({**low, "coverage": 0.605}, {**low, "coverage": 0.602}, **floor,
                         reference=low)


def test_params_out_of_range_are_refused() -> None:
    with pytest.raises(ConfigError, match="train.total_timesteps"):
        from_dict(Train, {"total_timesteps": 0}, "train")
    with pytest.raises(ConfigError, match="reward.crash"):
        from_dict(Reward, {"crash": -500.0}, "reward")
    with pytest.raises(ConfigError, match="reward.time"):
        from_dict(Reward, {"time": -0.1}, "reward")
    with pytest.raises(ConfigError, match="ppo.n_steps"):
        from_dict(Ppo, {"n_steps": 0}, "ppo")
    with pytest.raises(ConfigError, match="ppo.learning_rate"):
        from_dict(Ppo, {"learning_rate": 0.0}, "ppo")
    with pytest.raises(ConfigError, match="train.device"):
        from_dict(Train, {"device": "tpu"}, "train")
    with pytest.raises(ConfigError, match="ppo.lr_schedule"):
        from_dict(Ppo, {"lr_schedule": "cosine"}, "ppo")
    with pytest.raises(ConfigError, match="train.shield"):
        from_dict(Train, {"shield": "sometimes"}, "train")
    with pytest.raises(ConfigError, match="train.damaged_tile_repeat"):
        from_dict(Train, {"damaged_tile_repeat": 0}, "train")
    with pytest.raises(ConfigError, match="train.critic_warmup_steps"):
        from_dict(Train, {"critic_warmup_steps": -1}, "train")
    with pytest.raises(ConfigError, match="ppo.learning_rate: expected a number"):
        from_dict(Ppo, {"learning_rate": "fast"}, "ppo")
    # YAML 1.1 (PyYAML) reads 5e-5 as a string; it still means the number.
    assert from_dict(Ppo, {"learning_rate": "5e-5"}, "ppo").learning_rate == 5e-5


def test_profiles_apply_on_top_of_the_sections() -> None:
    params = replace(Params(), profile="paper", profiles={
        "quick": {}, "paper": {"policy": {"arch": "paper"}, "train": {"total_timesteps": 10**6}}})
    applied = apply_profile(params)
    assert applied.policy.arch == "paper" and applied.train.total_timesteps == 10**6
    assert applied.ppo == params.ppo
    assert apply_profile(replace(params, profile="quick")).policy.arch == "fast"
    with pytest.raises(ConfigError, match="unknown profile"):
        apply_profile(replace(params, profile="huge"))
    with pytest.raises(ConfigError, match="profiles.paper.reward"):
        apply_profile(replace(params, profiles={"paper": {"reward": {"crash": 1.0}}}))
    with pytest.raises(ConfigError, match="train.total_timesteps"):
        apply_profile(replace(params, profiles={
            "paper": {"train": {"total_timesteps": 0}}}))


def _store(tiles: list, path: Path) -> Path:  # type: ignore[type-arg]
    """``tiles`` written as a split store (the tiles stage's writer)."""
    layers = {name: np.stack([getattr(t, name) for t in tiles])
              for name in ("dem", "infra", "flood", "damage", "aoi", "dem_m")}
    table = pd.DataFrame({"tile_id": [t.tile_id for t in tiles],
                          "x_west": [1000.0 * i for i in range(len(tiles))],
                          "y_north": [5000.0] * len(tiles)})
    return write_zarr(StoredTiles(layers=layers, table=table, crs="EPSG:25832",
                                  resolution_m=2.0), path)


def test_a_lazily_read_store_trains_on_the_same_list(tmp_path: Path,
                                                     tiles: tuple[list, list]) -> None:  # type: ignore[type-arg]
    train = [*tiles[0], make_tile("empty", TILE_PX, 5)]
    lazy = LazyTiles(_store(train, tmp_path / "train.zarr"), cache=2)
    eager = read_tiles(tmp_path / "train.zarr")
    params = tiny_params(damaged_tile_repeat=3, tile_cache=5)
    mine, theirs = training_tile_list(lazy, params), training_tile_list(eager, params)
    assert len(mine) == 8 * 3 * 2 + 8 and mine.cache == 5 and theirs.cache is None
    np.testing.assert_array_equal(mine.entries, theirs.entries)
    assert [mine.tile_id(i) for i in range(len(mine))] == [t.tile_id for t in theirs]
    assert lazy.reads == 0  # the targets came from shard-wise reads of the damage layer
    assert tiles_digest(lazy) == tiles_digest(eager) == tiles_digest(train)
    assert fingerprint(params, lazy, tiles[1]) == fingerprint(
        replace(params, train=replace(params.train, tile_cache=64)), eager, tiles[1])
    assert lazy.reads == 0
    # The training env over the lazy list (2 envs, 2 slots for 3 tiles: tiles read as drawn)
    # flies what the env over the tiles in memory flies.
    params = replace(params, train=replace(params.train, tile_cache=1, n_envs=2))
    a = make_training_env(lazy, params, seed=3)
    b = make_training_env(eager, params, seed=3)
    oa, ob = a.reset(), b.reset()
    ended = 0
    for step in range(80):
        action = np.full((2, params.fleet.n_drones), step % 3)
        oa, ra, da, ia = a.step(action)
        ob, rb, db, ib = b.step(action)
        np.testing.assert_array_equal(oa["image"], ob["image"])
        np.testing.assert_array_equal(ra, rb)
        ids = [[i.get("metrics", {}).get("tile_id") for i in infos] for infos in (ia, ib)]
        assert ids[0] == ids[1]
        ended += sum(i is not None for i in ids[0])
    assert ended > 0 and lazy.reads > 3  # tiles re-read when no slot held them


def test_training_inputs_attach_the_prior_when_a_tile_is_read(tmp_path: Path) -> None:
    train = [make_tile("village", 100, seed) for seed in (1, 2)] + [make_tile("empty", 100, 3)]
    val = [make_tile("village", 100, 4)]
    _store(train, tmp_path / paths.tile_store("train"))
    _store(val, tmp_path / paths.tile_store("val"))
    params = apply_profile(tiny_params(tile_cache=2))
    params = replace(params, grid=replace(params.grid, tile_size_m=200.0),
                     observation=replace(params.observation, context_window_m=600.0),
                     baselines=replace(params.baselines, prior=replace(
                         params.baselines.prior, max_iter=10, samples_per_stratum=200)))
    lazy, val_tiles, prior = training_inputs(params, tmp_path)
    assert isinstance(lazy, LazyTiles) and len(lazy) == 3 and lazy.reads == 0  # fit: its own
    assert prior.train_tiles == [t.tile_id for t in train]
    (expected,) = attach_prior([train[1]], prior)
    assert expected.prior is not None and lazy[1].prior is not None
    np.testing.assert_array_equal(lazy[1].prior, expected.prior)
    assert val_tiles[0].prior is not None and lazy.cache == 2


@pytest.mark.slow
def test_a_privileged_critic_resumes_exactly_and_flies_without_its_input(
        tmp_path: Path, tiles: tuple[list, list]) -> None:  # type: ignore[type-arg]
    params = tiny_params(critic_blocks=4)
    whole = tmp_path / "whole"
    train_agent(*tiles, params, whole / "agent.zip", whole / "ckpt")

    def kill(row: dict[str, float]) -> None:
        raise _Killed

    cut = tmp_path / "cut"
    with pytest.raises(_Killed):
        train_agent(*tiles, params, cut / "agent.zip", cut / "ckpt", on_validation=kill)
    assert train_agent(*tiles, params, cut / "agent.zip", cut / "ckpt").resumed_from == 128
    # The critic's input is the simulator's state, which the checkpoint restores: the resumed
    # run learns what the uninterrupted one learned.
    env = probe(params, tiles[1])
    a, b = (load_agent(d / "ckpt" / MODEL_FILE, env).policy.state_dict() for d in (whole, cut))
    assert "value_net.extra.0.weight" in a
    assert all(th.equal(a[k], b[k]) for k in a)
    # The agent acts on the observation alone.
    agent = load_agent(whole / "agent.zip", env)
    obs, _ = env.reset(seed=1)
    action, _ = agent.predict(obs, deterministic=True)
    assert np.shape(action) == (params.fleet.n_drones,)
