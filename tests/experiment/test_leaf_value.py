"""The greedy planner's learned leaf value: candidates, successive halving, file, no leak."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from floodrl.config import Baselines, GreedyValue, Params, PriorMap
from floodrl.experiment.baselines import BaselineArtifacts, fit_baselines
from floodrl.experiment.leaf_value import (
    LeafValue,
    candidate_weights,
    damage_pixels,
    fit_leaf_value,
)
from floodrl.experiment.methods import GREEDY_VALUE, baseline_methods, greedy_factory
from floodrl.experiment.prior_channels import attach_prior, fit_prior
from floodrl.planners.greedy import LEAF_FEATURES, LEAF_SECTORS
from floodrl.sim import FleetCoverageEnv, make_tile

SMALL = GreedyValue(scales=[3.0], sectors=[[1.0, 1.0, 1.0]], tiles=2, other_tiles=1, seeds=1)
PARAMS = dataclasses.replace(
    Params(), baselines=Baselines(methods=["greedy_value"], greedy_value=SMALL,
                                  prior=PriorMap(samples_per_stratum=300, max_iter=30)))


def test_candidates_are_the_plain_planner_and_every_scale_and_profile() -> None:
    cfg = GreedyValue(scales=[1.0, 2.0], rings=[1.0, 0.5, 0.0, 0.0],
                      sectors=[[1.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
    cands = candidate_weights(cfg)
    assert list(cands)[0] == "plain" and len(cands) == 1 + 2 * 2
    assert not cands["plain"].any()
    w = cands["s2-1/0/0"].reshape(4, LEAF_SECTORS)
    np.testing.assert_allclose(w, [[2, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0]])
    assert all(v.shape == (LEAF_FEATURES,) for v in cands.values())


def test_leaf_value_file_round_trip_and_bad_files(tmp_path: Path) -> None:
    value = LeafValue(weights=np.arange(LEAF_FEATURES, dtype=float), candidate="s1-1/1/1",
                      history=[{"round": 0}])
    path = value.save(tmp_path / "leaf_value.json")
    back = LeafValue.load(path)
    np.testing.assert_array_equal(back.weights, value.weights)
    assert back.candidate == "s1-1/1/1" and back.history == [{"round": 0}]
    body = json.loads(path.read_text())
    for change, message in (({"format": "x"}, "not a leaf value"),
                            ({"sectors": 4}, "another layout"),
                            ({"weights": [-1.0] * LEAF_FEATURES}, "non-negative")):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps({**body, **change}))
        with pytest.raises(ValueError, match=message) as error:
            LeafValue.load(bad)
        assert "bad.json" in str(error.value) and "\n" not in str(error.value)
    (tmp_path / "torn.json").write_text("{")
    with pytest.raises(ValueError, match="unreadable"):
        LeafValue.load(tmp_path / "torn.json")


@pytest.mark.slow
def test_fit_keeps_one_candidate_and_flies_from_saved_artifacts(tmp_path: Path) -> None:
    """Successive halving on tiny training tiles ends with one of the candidates; saved and
    loaded, the artifacts build the ``greedy_value`` method with those weights."""
    train = [make_tile("village", seed=s) for s in range(3)] + [make_tile("empty", seed=4)]
    val = [make_tile("village", seed=10)]
    artifacts = fit_baselines(train, val, PARAMS)
    leaf = artifacts.leaf_value
    assert leaf is not None and leaf.candidate in candidate_weights(SMALL)
    np.testing.assert_array_equal(leaf.weights, candidate_weights(SMALL)[leaf.candidate])
    (first,) = leaf.history
    assert set(first["mean_discovery"]) == {"plain", "s3-1/1/1"}
    assert first["episodes"] == 2  # two damaged tiles x one seed (the empty one has no discovery)
    artifacts.save(tmp_path / "baselines")
    loaded = BaselineArtifacts.load(tmp_path / "baselines")
    assert loaded.leaf_weights is not None
    np.testing.assert_array_equal(loaded.leaf_weights, leaf.weights)
    methods = baseline_methods(loaded, PARAMS)
    assert list(methods) == [GREEDY_VALUE]
    env = FleetCoverageEnv(attach_prior(val, loaded.prior), spawn_mode="gaussian_formation")
    planner = methods[GREEDY_VALUE]([env])
    np.testing.assert_array_equal(planner.search.leaf_w, leaf.weights)  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="leaf value"):
        baseline_methods(dataclasses.replace(loaded, leaf_value=None), PARAMS)


def test_damage_pixels_and_an_empty_training_set() -> None:
    tile = make_tile("village", seed=1)
    assert damage_pixels(tile, 1) == int((tile.damage >= 1).sum()) > 0
    with pytest.raises(ValueError, match="no training tiles"):
        fit_leaf_value([], None, PARAMS)  # type: ignore[arg-type]


@pytest.mark.slow
def test_the_leaf_value_planner_reads_no_damage_the_camera_has_not_seen() -> None:
    """Two tiles alike but for the damage far from the spawn: the leaf-value planner flies the
    same first decisions on both (its leaf features come from its value map, which only the
    prior and the revealed footprints make)."""
    tile = make_tile("village", seed=2)
    prior = fit_prior(PARAMS, [make_tile("village", seed=s) for s in range(3)], [tile])
    env = FleetCoverageEnv([tile], spawn_mode="gaussian_formation")
    env.reset(seed=5)
    poses = np.array(env.trajectory[0])
    ys, xs = np.mgrid[0:tile.shape[0], 0:tile.shape[1]]
    px = (xs + 0.5) * tile.resolution_m
    py = tile.shape[0] * tile.resolution_m - (ys + 0.5) * tile.resolution_m
    near = np.min([np.hypot(px - x, py - y) for x, y, _ in poses], axis=0) < 450.0
    other = dataclasses.replace(tile, damage=np.where(near, tile.damage, 0).astype(np.uint8))
    assert (other.damage != tile.damage).any()
    weights = candidate_weights(GreedyValue(scales=[3.0], sectors=[[1.0, 1.0, 1.0]]))["s3-1/1/1"]
    flown = []
    for t in (tile, other):
        env = FleetCoverageEnv(attach_prior([t], prior), spawn_mode="gaussian_formation")
        planner = greedy_factory(prior, PARAMS, weights)([env])
        obs, _ = env.reset(seed=5)
        actions = []
        for step in range(6):  # 120 m flown: footprints stay within 450 m of the spawn
            action, _ = planner.predict(obs, episode_start=np.array([step == 0]))
            actions.append(action.copy())
            obs, *_ = env.step(action)
        flown.append(np.array(actions))
    np.testing.assert_array_equal(flown[0], flown[1])


@pytest.mark.slow
def test_prior_holdout_ranks_on_tiles_the_refitted_prior_has_not_seen(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """With ``prior_holdout`` the halving refits the prior on the other tiles and flies only the
    held-out ones; too few tiles to split is a one-line error."""
    from floodrl.experiment import leaf_value

    train = [make_tile("village", seed=s) for s in range(4)]
    fitted_on: list[list[str]] = []
    real = leaf_value.fit_prior

    def spy(params: Params, tiles: list, val: list) -> object:
        fitted_on.append([t.tile_id for t in tiles])
        return real(params, tiles, val)

    monkeypatch.setattr(leaf_value, "fit_prior", spy)
    cfg = dataclasses.replace(SMALL, prior_holdout=0.5)
    params = dataclasses.replace(PARAMS, baselines=dataclasses.replace(PARAMS.baselines,
                                                                       greedy_value=cfg))
    value = fit_leaf_value(train, None, params)  # type: ignore[arg-type]
    (kept,) = fitted_on
    assert len(kept) == 2
    assert value.history[0]["tiles"] == 2  # the two held out, none of the prior's
    with pytest.raises(ValueError, match="prior_holdout"):
        fit_leaf_value(train[:1], None, params)  # type: ignore[arg-type]
