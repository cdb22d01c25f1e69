"""``floodrl.config``: every bad parameter is a one-line ConfigError naming its dotted key."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any

import pytest
import yaml

from floodrl.config import (
    BASELINE_METHODS,
    HPO_OBJECTIVES,
    SCENARIOS,
    SPAWNS,
    ConfigError,
    Fleet,
    Greedy,
    GreedyValue,
    Grid,
    Hpo,
    Observation,
    Params,
    Ppo,
    Reward,
    SearchDim,
    SplitCounts,
    SyntheticData,
    Train,
    apply_profile,
    as_dict,
    from_dict,
    load_params,
    params_from_dict,
    replace,
)

REPO = Path(__file__).resolve().parents[1]


def _nest(dotted: str, value: Any) -> dict[str, Any]:
    """``{"a": {"b": value}}`` from ``"a.b"``."""
    out: Any = value
    for part in reversed(dotted.split(".")):
        out = {part: out}
    return typing.cast(dict[str, Any], out)


def _one_line_error(build: Any) -> str:
    with pytest.raises(ConfigError) as info:
        build()
    message = str(info.value)
    assert "\n" not in message
    return message


INF = math.inf
NAN = math.nan

# Every check of the configuration: (dotted key, bad value, expected message). Each bad value
# is set alone on top of the defaults; the message must name the key.
RANGE_CASES: list[tuple[str, Any, str]] = [
    # data
    ("data.scenario", "mars", "data.scenario: unknown scenario 'mars'; expected one of "
                              "synthetic, ahr2021, local"),
    ("data.seed", -1, "data.seed: must be >= 0"),
    ("data.synthetic.width_km", 0.5, "data.synthetic.width_km: must be >= 1"),
    ("data.synthetic.height_km", 0, "data.synthetic.height_km: must be >= 1"),
    ("data.synthetic.n_villages", -1, "data.synthetic.n_villages: must be >= 0"),
    ("data.synthetic.n_farms", -1, "data.synthetic.n_farms: must be >= 0"),
    ("data.synthetic.flood_height_m", 0.0, "data.synthetic.flood_height_m: must be in (0, 50]"),
    ("data.synthetic.flood_height_m", 80.0, "data.synthetic.flood_height_m: must be in (0, 50]"),
    ("data.ahr2021.retries", -1, "data.ahr2021.retries: must be >= 0"),
    ("data.ahr2021.backoff_s", -1.0, "data.ahr2021.backoff_s: must be >= 0"),
    ("data.ahr2021.timeout_s", 0, "data.ahr2021.timeout_s: must be > 0"),
    ("data.ahr2021.products", [{"url": "http://x"}], "data.ahr2021.products[0].name: required"),
    # grid, fusion, tiles
    ("grid.resolution_m", 0.0, "grid.resolution_m: must be > 0"),
    ("grid.tile_size_m", -1.0, "grid.tile_size_m: must be > 0"),
    ("grid.tile_size_m", 999.0, "grid.tile_size_m: must be a whole multiple of grid.resolution_m"),
    ("grid.tile_size_m", INF, "grid.tile_size_m: must be a finite number"),  # an OverflowError
    ("grid.tile_size_m", NAN, "grid.tile_size_m: must be a finite number"),
    ("grid.resolution_m", INF, "grid.resolution_m: must be a finite number"),
    ("fusion.max_distance_m", INF, "fusion.max_distance_m: must be a finite number"),
    ("fusion.fallback_size_m", NAN, "fusion.fallback_size_m: must be a finite number"),
    ("tiles.min_aoi_fraction", NAN, "tiles.min_aoi_fraction: must be a finite number"),
    ("fusion.max_distance_m", -1.0, "fusion.max_distance_m: must be >= 0"),
    ("fusion.fallback_size_m", 0.0, "fusion.fallback_size_m: must be > 0"),
    ("tiles.min_aoi_fraction", 1.5, "tiles.min_aoi_fraction: must be in [0, 1]"),
    ("tiles.min_aoi_fraction", -0.1, "tiles.min_aoi_fraction: must be in [0, 1]"),
    ("tiles.important_min_damage_px", 0, "tiles.important_min_damage_px: must be >= 1"),
    ("tiles.val.important", -1, "tiles.val.important: must be >= 0"),
    ("tiles.test.empty", -1, "tiles.test.empty: must be >= 0"),
    # fleet (with the simulator's and the shield's rules)
    ("fleet.n_drones", 0, "fleet.n_drones: must be >= 1"),
    ("fleet.speed_mps", 0.0, "fleet.speed_mps: must be > 0"),
    ("fleet.speed_mps", INF, "fleet.speed_mps: must be a finite number"),
    ("fleet.yaw_rate_dps", -15.0, "fleet.yaw_rate_dps: must be > 0"),
    ("fleet.yaw_rate_dps", NAN, "fleet.yaw_rate_dps: must be a finite number"),
    ("fleet.dt_s", 0.0, "fleet.dt_s: must be > 0"),
    ("fleet.dt_s", INF, "fleet.dt_s: must be a finite number"),
    ("fleet.action_repeat", 0, "fleet.action_repeat: must be >= 1"),
    ("fleet.horizon_s", 0.0, "fleet.horizon_s: must be > 0"),
    ("fleet.horizon_s", INF, "fleet.horizon_s: must be a finite number"),
    ("fleet.min_separation_m", -1.0, "fleet.min_separation_m: must be >= 0"),
    ("fleet.shield_horizon_decisions", 0, "fleet.shield_horizon_decisions: must be in 1..4"),
    ("fleet.shield_horizon_decisions", 5, "fleet.shield_horizon_decisions: must be in 1..4"),
    # sensor, observation
    ("sensor.footprint_m", 0.0, "sensor.footprint_m: must be > 0"),
    ("observation.crop_px", 4, "observation.crop_px: must be >= 8"),
    ("observation.coverage_window_m", 0.0, "observation.coverage_window_m: must be > 0"),
    ("observation.layer_window_m", 0.0, "observation.layer_window_m: must be > 0 (or null)"),
    ("observation.context_window_m", -1.0, "observation.context_window_m: must be > 0 (or null)"),
    # reward
    *[(f"reward.{name}", -1.0, f"reward.{name}: must be >= 0")
      for name in ("pixel", "flood", "damaged", "destroyed", "survival", "time", "crash",
                   "completion")],
    ("reward.flood", 0.2, "reward.flood/damaged/destroyed: must be ordered flood < damaged < "
                          "destroyed"),
    ("reward.destroyed", 0.05, "reward.flood/damaged/destroyed: must be ordered"),
    ("reward.target_min_grade", 4, "reward.target_min_grade: must be in 1..3"),
    ("reward.target_min_grade", 0, "reward.target_min_grade: must be in 1..3"),
    # spawn
    ("spawn.train", "random", "spawn.train: unknown spawn 'random'; expected one of "
                              "uniform_sector, gaussian_formation"),
    ("spawn.test", "grid", "spawn.test: unknown spawn 'grid'"),
    *[(f"spawn.{name}", -1.0, f"spawn.{name}: must be >= 0")
      for name in ("formation_spacing_m", "sigma_lateral_m", "sigma_longitudinal_m",
                   "edge_margin_m", "formation_depth_m", "sector_depth_m",
                   "min_spawn_separation_m")],
    ("spawn.formation_edge", "up", "spawn.formation_edge: unknown edge 'up'; expected one of "
                                   "random, north, east, south, west"),
    # policy, ppo
    ("policy.arch", "huge", "policy.arch: unknown architecture 'huge'; expected one of "
                            "paper, fast"),
    ("ppo.learning_rate", 0.0, "ppo.learning_rate: must be > 0"),
    ("ppo.n_steps", 0, "ppo.n_steps: must be >= 1"),
    ("ppo.batch_size", 1, "ppo.batch_size: must be >= 2"),
    ("ppo.n_epochs", 0, "ppo.n_epochs: must be >= 1"),
    ("ppo.gamma", 0.0, "ppo.gamma: must be in (0, 1]"),
    ("ppo.gamma", 1.5, "ppo.gamma: must be in (0, 1]"),
    ("ppo.gae_lambda", -0.1, "ppo.gae_lambda: must be in [0, 1]"),
    ("ppo.clip_range", 0.0, "ppo.clip_range: must be > 0"),
    ("ppo.ent_coef", -0.1, "ppo.ent_coef: must be >= 0"),
    ("ppo.vf_coef", -0.1, "ppo.vf_coef: must be >= 0"),
    ("ppo.max_grad_norm", 0.0, "ppo.max_grad_norm: must be > 0"),
    ("ppo.target_kl", 0.0, "ppo.target_kl: must be > 0 (or null)"),
    ("ppo.lr_schedule", "cosine", "ppo.lr_schedule: unknown schedule 'cosine'; expected one of "
                                  "constant, linear"),
    # train
    ("train.total_timesteps", 0, "train.total_timesteps: must be >= 1"),
    ("train.n_envs", 0, "train.n_envs: must be >= 1"),
    ("train.damaged_tile_repeat", 0, "train.damaged_tile_repeat: must be >= 1"),
    ("train.shield", "sometimes", "train.shield: unknown shield mode 'sometimes'; expected one "
                                  "of policy, env, none"),
    ("train.imitation", "oracle", "train.imitation: unknown teacher 'oracle'; expected one of "
                                  "none, greedy"),
    ("train.imitation_episodes", 0, "train.imitation_episodes: must be >= 1"),
    ("train.imitation_epochs", -1, "train.imitation_epochs: must be >= 0"),
    ("train.imitation_lr", 0.0, "train.imitation_lr: must be > 0"),
    ("train.dagger_rounds", -1, "train.dagger_rounds: must be >= 0"),
    ("train.dagger_episodes", 0, "train.dagger_episodes: must be >= 1"),
    ("train.dagger_epochs", 0, "train.dagger_epochs: must be >= 1 (or null)"),
    ("train.critic_warmup_steps", -1, "train.critic_warmup_steps: must be >= 0"),
    ("train.augment", "mixup", "train.augment: unknown augmentation 'mixup'; expected one of "
                               "none, dihedral"),
    ("train.torch_threads", -1, "train.torch_threads: must be >= 0"),
    ("train.device", "tpu", "train.device: unknown device 'tpu'; expected one of auto, cpu, "
                            "cuda"),
    ("train.eval_every_steps", 0, "train.eval_every_steps: must be >= 1"),
    ("train.eval_seeds", 0, "train.eval_seeds: must be >= 1"),
    ("train.max_crash_rate", 1.5, "train.max_crash_rate: must be in [0, 1]"),
    ("train.max_coverage_deficit", -0.1, "train.max_coverage_deficit: must be in [0, 1]"),
    ("train.checkpoint_every_steps", 0, "train.checkpoint_every_steps: must be >= 1"),
    # evaluate, figures
    ("evaluate.n_seeds", 0, "evaluate.n_seeds: must be >= 1"),
    ("evaluate.seed", -1, "evaluate.seed: must be >= 0"),
    ("evaluate.confidence", 1.0, "evaluate.confidence: must be in (0, 1)"),
    ("evaluate.confidence", 0.0, "evaluate.confidence: must be in (0, 1)"),
    ("figures.seed", -1, "figures.seed: must be >= 0"),
    ("figures.n_spawn_samples", 0, "figures.n_spawn_samples: must be >= 1"),
    ("figures.gif_fps", 0, "figures.gif_fps: must be >= 1"),
    ("figures.gif_every", 0, "figures.gif_every: must be >= 1"),
    ("figures.dpi", 10, "figures.dpi: must be >= 20"),
    # hpo (the search space: below)
    ("hpo.study", "  ", "hpo.study: must not be empty"),
    *[(f"hpo.{name}", 0, f"hpo.{name}: must be >= 1")
      for name in ("n_trials", "timesteps", "eval_every_steps", "eval_seeds", "candidates",
                   "heartbeat_interval_s", "grace_period_s")],
    ("hpo.n_startup_trials", -1, "hpo.n_startup_trials: must be >= 0"),
    ("hpo.max_retry", -1, "hpo.max_retry: must be >= 0"),
    ("hpo.retrain_timesteps", 0, "hpo.retrain_timesteps: must be >= 1 (or null)"),
    ("hpo.imitation", "dagger", "hpo.imitation: unknown teacher 'dagger'; expected one of "
                                "none, greedy"),
    ("hpo.grace_period_s", 60, "hpo.grace_period_s: must be longer than "
                               "hpo.heartbeat_interval_s"),
    # baselines
    ("baselines.methods", ["greedy_planner", "oracle"],
     "baselines.methods[1]: unknown method 'oracle'; expected one of fixed_pattern, "
     "prior_lawnmower, greedy_planner"),
    ("baselines.prior.model", "rf", "baselines.prior.model: unknown model 'rf'; expected one of "
                                    "hgb, logistic"),
    ("baselines.prior.samples_per_stratum", 5, "baselines.prior.samples_per_stratum: must be "
                                               ">= 10"),
    ("baselines.prior.density_radii_m", [50.0, 0.0],
     "baselines.prior.density_radii_m[1]: must be > 0"),
    ("baselines.prior.density_radii_m", [50.0, INF],
     "baselines.prior.density_radii_m[1]: must be a finite number"),
    ("baselines.prior.calibration", "platt", "baselines.prior.calibration: unknown calibration "
                                             "'platt'; expected one of isotonic, none"),
    ("baselines.prior.max_iter", 0, "baselines.prior.max_iter: must be >= 1"),
    ("baselines.prior.cap_distance_m", 0.0, "baselines.prior.cap_distance_m: must be > 0"),
    ("baselines.fixed_pattern.iterations", 0, "baselines.fixed_pattern.iterations: must be >= 1"),
    ("baselines.fixed_pattern.population", 3, "baselines.fixed_pattern.population: must be >= 4"),
    ("baselines.fixed_pattern.elite_frac", 0.0,
     "baselines.fixed_pattern.elite_frac: must be in (0, 0.5]"),
    ("baselines.fixed_pattern.elite_frac", 0.6,
     "baselines.fixed_pattern.elite_frac: must be in (0, 0.5]"),
    ("baselines.fixed_pattern.smoothing", 0.0,
     "baselines.fixed_pattern.smoothing: must be in (0, 1]"),
    ("baselines.fixed_pattern.smoothing", 1.5,
     "baselines.fixed_pattern.smoothing: must be in (0, 1]"),
    ("baselines.fixed_pattern.noise_samples", 0,
     "baselines.fixed_pattern.noise_samples: must be >= 1"),
    ("baselines.fixed_pattern.library_size", 0,
     "baselines.fixed_pattern.library_size: must be >= 1"),
    ("baselines.fixed_pattern.border_margin_m", -1.0,
     "baselines.fixed_pattern.border_margin_m: must be >= 0"),
    ("baselines.fixed_pattern.separation_margin_m", -1.0,
     "baselines.fixed_pattern.separation_margin_m: must be >= 0"),
    ("baselines.fixed_pattern.coverage_weight", -1.0,
     "baselines.fixed_pattern.coverage_weight: must be >= 0"),
    ("baselines.fixed_pattern.search_res_m", 0.0,
     "baselines.fixed_pattern.search_res_m: must be > 0"),
    ("baselines.fixed_pattern.layout_offsets", -1,
     "baselines.fixed_pattern.layout_offsets: must be >= 0"),
    ("baselines.prior_lawnmower.offsets", 0, "baselines.prior_lawnmower.offsets: must be >= 1"),
    ("baselines.prior_lawnmower.border_margin_m", -1.0,
     "baselines.prior_lawnmower.border_margin_m: must be >= 0"),
    ("baselines.prior_lawnmower.separation_margin_m", -1.0,
     "baselines.prior_lawnmower.separation_margin_m: must be >= 0"),
    ("baselines.prior_lawnmower.max_coverage_loss", 1.5,
     "baselines.prior_lawnmower.max_coverage_loss: must be in [0, 1]"),
    ("baselines.greedy.depth", 0, "baselines.greedy.depth: must be in 1..6"),
    ("baselines.greedy.depth", 7, "baselines.greedy.depth: must be in 1..6"),
    ("baselines.greedy.beam", 0, "baselines.greedy.beam: must be >= 1"),
    ("baselines.greedy.plan_res_m", 0.0, "baselines.greedy.plan_res_m: must be > 0"),
    *[(f"baselines.greedy.{name}", -1.0, f"baselines.greedy.{name}: must be >= 0")
      for name in ("coverage_weight", "lookahead_m", "lookahead_weight", "update_radius_m",
                   "update_strength", "escape_straight_m", "border_margin_m",
                   "separation_margin_m")],
    ("baselines.greedy.escape_straight_m", INF,
     "baselines.greedy.escape_straight_m: must be a finite number"),
]


def _float_keys(cls: Any, prefix: str) -> list[str]:
    """Dotted keys of every float field below section class ``cls`` (lists and dicts aside)."""
    keys = []
    for f in dataclasses.fields(cls):
        hint = typing.get_type_hints(cls, include_extras=True)[f.name]
        while typing.get_origin(hint) is typing.Annotated:
            hint = typing.get_args(hint)[0]
        optional = typing.get_origin(hint) in (typing.Union, types.UnionType)
        inner = next(a for a in typing.get_args(hint) if a is not type(None)) if optional else hint
        while typing.get_origin(inner) is typing.Annotated:
            inner = typing.get_args(inner)[0]
        if inner is float:
            keys.append(f"{prefix}{f.name}")
        elif dataclasses.is_dataclass(inner):
            keys.extend(_float_keys(inner, f"{prefix}{f.name}."))
    return keys


FLOAT_KEYS = _float_keys(Params, "")


def test_float_keys_are_found() -> None:
    assert {"grid.tile_size_m", "fleet.altitude_m", "reward.crash", "ppo.target_kl",
            "baselines.greedy.lookahead_m", "data.synthetic.width_km"} <= set(FLOAT_KEYS)


@pytest.mark.parametrize("value", [INF, -INF, NAN], ids=["inf", "-inf", "nan"])
@pytest.mark.parametrize("key", FLOAT_KEYS)
def test_every_float_parameter_is_finite(key: str, value: float) -> None:
    """No length, size, weight, time or rate takes .inf or .nan (grid.tile_size_m: .inf was an
    OverflowError traceback)."""
    text = _one_line_error(lambda: params_from_dict(_nest(key, value)))
    assert text == f"params: {key}: must be a finite number"


@pytest.mark.parametrize(("key", "value", "message"), RANGE_CASES,
                         ids=[f"{k}={v!r}" for k, v, _ in RANGE_CASES])
def test_every_bad_value_is_a_one_line_error_naming_the_key(key: str, value: Any,
                                                           message: str) -> None:
    text = _one_line_error(lambda: params_from_dict(_nest(key, value)))
    assert text.startswith("params: ")
    assert message in text


# Rules over several keys, each given as the raw sections that break it.
CROSS_CASES: list[tuple[dict[str, Any], str]] = [
    ({"data": {"synthetic": {"width_km": 40, "height_km": 30}}},
     "data.synthetic.width_km/height_km: AOI of 1200 km² exceeds 1000 km²"),
    ({"data": {"synthetic": {"width_km": 25, "height_km": 1}}},
     "data.synthetic.width_km/height_km: aspect ratio above 20"),
    ({"data": {"synthetic": {"width_km": 1, "height_km": 1, "n_villages": 50}}},
     "data.synthetic.n_villages: too many for a 1 km² AOI (at most 10 per km²)"),
    ({"data": {"synthetic": {"width_km": 1, "height_km": 1, "n_villages": 2, "n_farms": 60}}},
     "data.synthetic.n_farms: too many for a 1 km² AOI (at most 50 per km²)"),
    ({"data": {"scenario": "local"}}, "data.local.ems: required when data.scenario=local"),
    ({"grid": {"resolution_m": 3.0, "tile_size_m": 1000.0}},
     "grid.tile_size_m: must be a whole multiple of grid.resolution_m"),
    ({"fleet": {"n_drones": 7, "safety_shield": True}},
     "fleet.n_drones: the shield handles 1..6 drones (fleet.safety_shield)"),
    ({"reward": {"flood": 0.05, "damaged": 0.05}},
     "reward.flood/damaged/destroyed: must be ordered flood < damaged < destroyed"),
    ({"hpo": {"heartbeat_interval_s": 10, "grace_period_s": 5}},
     "hpo.grace_period_s: must be longer than hpo.heartbeat_interval_s"),
]


@pytest.mark.parametrize(("raw", "message"), CROSS_CASES, ids=[m for _, m in CROSS_CASES])
def test_rules_over_several_keys(raw: dict[str, Any], message: str) -> None:
    assert message in _one_line_error(lambda: params_from_dict(raw))


def _dim(**dim: Any) -> dict[str, Any]:
    return {"hpo": {"space": {"reward": {"flood": dim}}}}


# The search space (hpo.space, hpo.order): (hpo section, expected message).
HPO_CASES: list[tuple[dict[str, Any], str]] = [
    ({"space": {"policy": {"arch": {"value": 1}}}},
     "hpo.space.policy: unknown section; expected one of ppo, reward"),
    ({"space": {"reward": {"flud": {"low": 0, "high": 1}}}},
     "hpo.space.reward.flud: unknown reward parameter"),
    ({"space": {"ppo": {"lr_schedule": {"value": 1}}}},
     "hpo.space.ppo.lr_schedule: only numeric parameters can be searched"),
    ({"space": {"ppo": {"normalize_reward": {"value": 1}}}},
     "hpo.space.ppo.normalize_reward: only numeric parameters can be searched"),
    ({"space": {"reward": {"flood": {"value": 0.1, "low": 0.0}}}},
     "hpo.space.reward.flood: a fixed value takes no range"),
    ({"space": {"reward": {"flood": {"value": 0.1, "log": True}}}},
     "hpo.space.reward.flood: a fixed value takes no range"),
    ({"space": {"reward": {"flood": {"low": 0.1}}}},
     "hpo.space.reward.flood: needs low and high, or a fixed value"),
    ({"space": {"reward": {"flood": {}}}},
     "hpo.space.reward.flood: needs low and high, or a fixed value"),
    ({"space": {"reward": {"flood": {"low": 0.2, "high": 0.1}}}},
     "hpo.space.reward.flood: low 0.2 > high 0.1"),
    ({"space": {"reward": {"flood": {"low": 0.1, "high": 0.2, "log": True, "step": 0.01}}}},
     "hpo.space.reward.flood: log and step are exclusive"),
    ({"space": {"reward": {"flood": {"low": 0.0, "high": 0.1, "log": True}}}},
     "hpo.space.reward.flood: log sampling needs low > 0"),
    ({"space": {"reward": {"flood": {"low": 0.0, "high": 0.1, "step": 0.0}}}},
     "hpo.space.reward.flood.step: must be > 0"),
    ({"space": {"ppo": {"n_steps": {"low": 16.5, "high": 64}}}},
     "hpo.space.ppo.n_steps: an integer parameter needs integer low, high and step"),
    ({"space": {"ppo": {"n_steps": {"low": 16, "high": 64, "step": 0.5}}}},
     "hpo.space.ppo.n_steps: an integer parameter needs integer low, high and step"),
    ({"space": {"reward": {"crash": {"low": -50, "high": 500}}}},
     "hpo.space.reward.crash: reward weights are >= 0 (penalties are magnitudes)"),
    ({"space": {"reward": {"destroyed": {"low": 0.01, "high": 1, "above": "bogus"}}}},
     "hpo.space.reward.destroyed: above: 'bogus' is not another reward parameter"),
    ({"space": {"reward": {"destroyed": {"low": 0.01, "high": 1, "above": "destroyed"}}}},
     "hpo.space.reward.destroyed: above: 'destroyed' is not another reward parameter"),
    ({"space": {"reward": {"damaged": {"low": 0.01, "high": 0.1, "above": "flood"},
                           "destroyed": {"low": 0.01, "high": 0.1, "above": "damaged"}}}},
     "hpo.space.reward.destroyed: above: 'damaged' is itself an increment"),
    ({"space": {"reward": {"destroyed": {"low": 0, "high": 1, "above": "damaged"}}}},
     "hpo.space.reward.destroyed: an increment (above) needs low > 0"),
    ({"order": ["flood"]}, "hpo.order: needs at least two reward weights"),
    ({"order": ["flood", "bogus"]}, "hpo.order.bogus: not a reward weight"),
    ({"order": ["flood", "target_min_grade"]}, "hpo.order.target_min_grade: not a reward weight"),
    ({"space": {"reward": {"flood": {"low": 0.5, "high": 0.6},
                           "damaged": {"low": 0.1, "high": 0.2}}},
      "order": ["flood", "damaged"]},
     "hpo.order: flood can never be below damaged within their ranges"),
    ({"space": {"reward": {"flood": {"low": 0.5, "high": 0.6}}},
      "order": ["flood", "damaged"]},
     "hpo.order: flood can never be below damaged within their ranges"),
]


@pytest.mark.parametrize(("section", "message"), HPO_CASES, ids=[m for _, m in HPO_CASES])
def test_bad_search_space(section: dict[str, Any], message: str) -> None:
    assert message in _one_line_error(lambda: params_from_dict({"hpo": section}))


def test_good_search_space_is_kept() -> None:
    hpo = params_from_dict({"hpo": {
        "space": {"reward": {"flood": {"low": 0.005, "high": 0.1, "step": 0.005},
                             "destroyed": {"low": 0.005, "high": 0.2, "above": "damaged"},
                             "completion": {"value": 50}},
                  "ppo": {"n_steps": {"low": 16, "high": 128, "step": 16.0}}},
        "order": ["flood", "damaged", "destroyed"]}}).hpo
    assert hpo.space["reward"]["completion"] == SearchDim(value=50.0)
    assert hpo.space["ppo"]["n_steps"] == SearchDim(low=16.0, high=128.0, step=16.0)
    assert isinstance(hpo.space["reward"]["completion"].value, float)
    assert hpo.order == ["flood", "damaged", "destroyed"]


# Wrong types: (dotted key, value, expected message).
TYPE_CASES: list[tuple[str, Any, str]] = [
    ("ppo.learning_rate", "fast", "ppo.learning_rate: expected a number, got 'fast'"),
    ("ppo.learning_rate", "1.5", "ppo.learning_rate: expected a number, got '1.5'"),
    ("ppo.learning_rate", True, "ppo.learning_rate: expected a number, got True"),
    ("ppo.learning_rate", None, "ppo.learning_rate: expected a number, got None"),
    ("ppo.target_kl", "x", "ppo.target_kl: expected a number, got 'x'"),
    ("fleet.n_drones", 1.5, "fleet.n_drones: expected an integer, got 1.5"),
    ("fleet.n_drones", True, "fleet.n_drones: expected an integer, got True"),
    ("fleet.n_drones", "3", "fleet.n_drones: expected an integer, got '3'"),
    ("grid.crs", 25832, "grid.crs: expected a string, got 25832"),
    ("data.local.ems", 3, "data.local.ems: expected a string or a list of strings, got 3"),
    ("data.local.ems", [3], "data.local.ems[0]: expected a string, got 3"),
    ("fleet.safety_shield", 1, "fleet.safety_shield: expected true/false, got 1"),
    ("fleet.safety_shield", "yes", "fleet.safety_shield: expected true/false, got 'yes'"),
    ("fleet", 3, "fleet: expected a mapping, got 3"),
    ("fleet", None, "fleet: expected a mapping, got None"),
    ("data.synthetic", [1], "data.synthetic: expected a mapping, got [1]"),
    ("hpo.space", [1], "hpo.space: expected a mapping, got [1]"),
    ("hpo.space.reward", {"flood": 3}, "hpo.space.reward.flood: expected a mapping, got 3"),
    ("baselines.methods", "greedy_planner",
     "baselines.methods: expected a list, got 'greedy_planner'"),
    ("baselines.prior.density_radii_m", [50.0, "far"],
     "baselines.prior.density_radii_m[1]: expected a number, got 'far'"),
    ("data.ahr2021.products", [{"name": "a", "url": "b", "member_sha256": {"m": 1}}],
     "data.ahr2021.products[0].member_sha256.m: expected a string, got 1"),
]


@pytest.mark.parametrize(("key", "value", "message"), TYPE_CASES,
                         ids=[f"{k}={v!r}" for k, v, _ in TYPE_CASES])
def test_wrong_types(key: str, value: Any, message: str) -> None:
    assert message in _one_line_error(lambda: params_from_dict(_nest(key, value)))


@pytest.mark.parametrize("key", [
    "fleet.n_dronez", "data.synthetic.width", "data.local.gpkg", "tiles.val.big",
    "baselines.greedy.depht", "hpo.space.reward.flood.low_", "ppo.lr",
])
def test_unknown_keys(key: str) -> None:
    assert _one_line_error(lambda: params_from_dict(_nest(key, 1))) == \
        f"params: unknown key {key}"


def test_unknown_sections_go_to_extra() -> None:
    params = params_from_dict({"mlflow": {"uri": "x"}, "fleet": {"n_drones": 2}})
    assert params.extra == {"mlflow": {"uri": "x"}}
    assert params.fleet.n_drones == 2


def test_numbers_as_yaml_writes_them() -> None:
    # PyYAML reads YAML 1.1, where an exponent without a dot is a string.
    raw = yaml.safe_load("ppo: {learning_rate: 5e-5, target_kl: 1E-2}\n"
                         "data: {ahr2021: {timeout_s: 60}}\nfleet: {n_drones: 2.0}\n")
    assert raw["ppo"]["learning_rate"] == "5e-5"
    params = params_from_dict(raw)
    assert params.ppo.learning_rate == 5e-5 and params.ppo.target_kl == 0.01
    assert type(params.data.ahr2021.timeout_s) is float and params.data.ahr2021.timeout_s == 60.0
    assert type(params.fleet.n_drones) is int and params.fleet.n_drones == 2
    assert from_dict(Ppo, {"learning_rate": "5e-5"}, "ppo").learning_rate == 5e-5
    assert from_dict(Ppo, {"clip_range": " 1.5e+2 "}, "ppo").clip_range == 150.0


def test_yaml11_exponent_through_a_file(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text("ppo:\n  learning_rate: 5e-5\n")
    assert load_params(path).ppo.learning_rate == 5e-5


def test_file_errors(tmp_path: Path) -> None:
    assert _one_line_error(lambda: load_params(tmp_path / "none.yaml")).endswith(
        "none.yaml: file not found")
    bad = tmp_path / "bad.yaml"
    bad.write_text("fleet: [1\n")
    assert "bad.yaml: not valid YAML" in _one_line_error(lambda: load_params(bad))
    listed = tmp_path / "list.yaml"
    listed.write_text("- 1\n")
    assert _one_line_error(lambda: load_params(listed)).endswith(
        "list.yaml: expected a mapping of sections")


def test_direct_construction_and_replace_name_the_key() -> None:
    assert _one_line_error(lambda: Fleet(n_drones=0)) == "params: fleet.n_drones: must be >= 1"
    assert _one_line_error(lambda: dataclasses.replace(Greedy(), depth=9)) == \
        "params: baselines.greedy.depth: must be in 1..6"
    assert _one_line_error(lambda: replace(Observation(), layer_window_m=0.0)) == \
        "params: observation.layer_window_m: must be > 0 (or null)"
    assert "tiles.<split>.important" in _one_line_error(lambda: SplitCounts(important=-1))
    assert _one_line_error(lambda: SyntheticData(width_km=25, height_km=1)) == \
        "params: data.synthetic.width_km/height_km: aspect ratio above 20"
    assert _one_line_error(lambda: Fleet(bogus=1)) == "params: unknown key fleet.bogus"  # type: ignore[call-arg]
    assert "hpo.space.<section>.<key>: low 2.0 > high 1.0" in _one_line_error(
        lambda: SearchDim(low=2.0, high=1.0))
    params = Params()
    assert "params: fleet.n_drones" in _one_line_error(
        lambda: dataclasses.replace(params, fleet=Fleet(n_drones=-2)))
    assert "params: unknown key train.bogus" in _one_line_error(
        lambda: from_dict(Train, {"bogus": 1}, "train"))
    assert "profiles.paper.train.total_timesteps: must be >= 1" in _one_line_error(
        lambda: from_dict(Train, {"total_timesteps": 0}, "profiles.paper.train"))
    assert issubclass(ConfigError, ValueError)


def test_sections_are_frozen_stdlib_dataclasses() -> None:
    fleet = Fleet()
    with pytest.raises(dataclasses.FrozenInstanceError):
        fleet.n_drones = 2  # type: ignore[misc]
    assert [f.name for f in dataclasses.fields(Fleet)][:2] == ["n_drones", "speed_mps"]
    assert dataclasses.replace(fleet, n_drones=2) == Fleet(n_drones=2)
    assert as_dict(Params())["fleet"] == dataclasses.asdict(fleet)
    assert hash(fleet) == hash(Fleet())
    assert Grid(resolution_m=2.0, tile_size_m=1000.0).tile_px == 500
    assert Observation().channels_per_drone == 4
    assert Observation(context_window_m=2400.0).channels_per_drone == 7
    assert [f.name for f in dataclasses.fields(Params)] == [
        "data", "grid", "fusion", "tiles", "fleet", "sensor", "observation", "reward", "spawn",
        "profile", "profiles", "policy", "ppo", "train", "evaluate", "figures", "hpo",
        "baselines", "extra"]


def test_constants_follow_the_types() -> None:
    assert SCENARIOS == ("synthetic", "ahr2021", "local")
    assert SPAWNS == ("uniform_sector", "gaussian_formation")
    assert BASELINE_METHODS == ("fixed_pattern", "prior_lawnmower", "greedy_planner",
                                "greedy_value")
    assert HPO_OBJECTIVES == ("discovery", "coverage", "survival_steps")
    # The learned leaf value costs minutes of training flights: only when listed.
    assert Params().baselines.methods == list(BASELINE_METHODS[:3])


def test_greedy_value_rejects_malformed_profiles() -> None:
    with pytest.raises(ConfigError, match="rings"):
        GreedyValue(rings=[1.0, 1.0])
    with pytest.raises(ConfigError, match="sectors"):
        GreedyValue(sectors=[[1.0, 1.0]])
    with pytest.raises(ConfigError, match="scales"):
        GreedyValue(scales=[0.0])


# --- params.yaml --------------------------------------------------------------------------------


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def _same_as_yaml(value: Any, raw: Any, key: str) -> None:
    """``value`` (loaded) holds every key of ``raw`` (YAML) as written, defaults elsewhere."""
    if dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            field_value, default = getattr(value, f.name), _default(f)
            if f.name not in raw:
                assert field_value == default, f"{key}.{f.name}"
                continue
            _same_as_yaml(field_value, raw[f.name], f"{key}.{f.name}".lstrip("."))
            if isinstance(default, int | float):
                assert type(field_value) is type(default), f"{key}.{f.name}"
    elif isinstance(value, dict):
        assert list(value) == [str(k) for k in raw], key
        for k, item in value.items():
            _same_as_yaml(item, raw[k], f"{key}.{k}")
    elif isinstance(value, list):
        assert len(value) == len(raw), key
        for i, item in enumerate(value):
            _same_as_yaml(item, raw[i], f"{key}[{i}]")
    else:
        assert value == raw and isinstance(value, bool) == isinstance(raw, bool), key


def test_params_yaml_loads_as_written() -> None:
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    params = load_params(REPO / "params.yaml")
    assert params.extra == {}
    _same_as_yaml(params, raw, "")
    # Dumped and read back, the params are the same.
    dumped = as_dict(params)
    dumped.pop("extra")
    assert params_from_dict(dumped) == params


def test_paper_profile_sets_exactly_what_params_yaml_says() -> None:
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    params = load_params(REPO / "params.yaml")
    paper = apply_profile(dataclasses.replace(params, profile="paper"))
    overrides = raw["profiles"]["paper"]
    assert overrides  # the test is about a non-empty profile
    for f in dataclasses.fields(Params):
        before, after = getattr(params, f.name), getattr(paper, f.name)
        if f.name == "profile":
            assert after == "paper"
        elif f.name in overrides:
            expected = dataclasses.replace(before, **overrides[f.name])
            assert after == expected
            assert as_dict(after) == {**as_dict(before), **overrides[f.name]}
        else:
            assert after == before, f.name
    assert paper.policy.arch == "paper" and paper.train.total_timesteps == 2_000_000
    assert paper.ppo.n_steps == 128 and paper.ppo.batch_size == 512
    assert apply_profile(params) == params  # quick: the sections as written


@pytest.mark.parametrize(("profile", "profiles", "message"), [
    ("huge", {"quick": {}}, "params: profile: unknown profile 'huge'; expected one of quick"),
    ("paper", {"paper": [1]}, "params: profiles.paper: expected a mapping"),
    ("paper", {"paper": {"reward": {"crash": 1.0}}},
     "params: profiles.paper.reward: a profile may only set policy, ppo, train, evaluate, "
     "figures"),
    ("paper", {"paper": {"train": 3}}, "params: profiles.paper.train: expected a mapping"),
    ("paper", {"paper": {"train": {"total_timesteps": 0}}},
     "params: profiles.paper.train.total_timesteps: must be >= 1"),
    ("paper", {"paper": {"ppo": {"lr": 0.1}}}, "params: unknown key profiles.paper.ppo.lr"),
    ("paper", {"paper": {"policy": {"arch": "huge"}}},
     "params: profiles.paper.policy.arch: unknown architecture 'huge'"),
])
def test_bad_profiles(profile: str, profiles: dict[str, Any], message: str) -> None:
    params = params_from_dict({"profile": profile, "profiles": profiles})
    assert message in _one_line_error(lambda: apply_profile(params))


def test_hpo_defaults_and_reward_defaults_are_valid() -> None:
    assert Hpo().space == {} and Reward().flood < Reward().damaged < Reward().destroyed
