"""FleetPPO computes what SB3's PPO computes: same rollouts, same weights, same saved agent."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecNormalize

from floodrl.config import Params, Ppo, Train, replace
from floodrl.experiment.fleet_ppo import FleetPPO
from floodrl.experiment.prior_channels import attach_prior, fit_prior
from floodrl.experiment.rollout import load_agent
from floodrl.experiment.train import make_training_env
from floodrl.policy import FleetPolicy, LateFusionExtractor, policy_kwargs
from floodrl.sim.env import FleetCoverageEnv
from floodrl.sim.fixtures import make_tile

TILE_PX = 300


def params_for(context: bool) -> Params:
    """Short episodes (truncated inside a rollout, so the bootstrap runs), 4 envs."""
    params = Params()
    params = replace(params, fleet=replace(params.fleet, horizon_s=12.0),
                     ppo=Ppo(n_steps=32, batch_size=64, n_epochs=2),
                     train=Train(n_envs=4, torch_threads=1, device="cpu", progress_bar=False))
    if context:
        params = replace(params, observation=replace(params.observation,
                                                     context_window_m=1200.0),
                         baselines=replace(params.baselines, prior=replace(
                             params.baselines.prior, max_iter=10, samples_per_stratum=200)))
    return params


@pytest.fixture(scope="module")
def base_tiles() -> list[Any]:
    return [make_tile("village", TILE_PX, seed) for seed in (1, 2)]


def tiles_for(params: Params, base: list[Any]) -> list[Any]:
    if params.observation.context_window_m is None:
        return base
    return attach_prior(base, fit_prior(params, base, []))


class Rollouts(BaseCallback):
    """Keeps a copy of every rollout buffer and counts the truncated episodes."""

    def __init__(self) -> None:
        super().__init__()
        self.buffers: list[dict[str, np.ndarray]] = []
        self.truncated = 0

    def _on_step(self) -> bool:
        self.truncated += sum(bool(i.get("TimeLimit.truncated")) for i in self.locals["infos"])
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.rollout_buffer
        self.buffers.append({
            "image": buf.observations["image"].copy(),  # type: ignore[attr-defined]
            "vector": buf.observations["vector"].copy(),  # type: ignore[attr-defined]
            **{k: getattr(buf, k).copy() for k in ("actions", "rewards", "values", "log_probs",
                                                   "returns", "advantages")}})


def train(cls: type[PPO], params: Params, tiles: list[Any], arch: str,
          rollouts: int = 2) -> tuple[PPO, Rollouts]:
    """``rollouts`` rollouts and updates, as train_agent builds the model (reward normalised)."""
    venv = VecNormalize(make_training_env(tiles, params, 0), norm_obs=False, gamma=0.97)
    th.set_num_threads(1)
    model = cls(FleetPolicy, venv, seed=7, device="cpu", verbose=0, n_steps=32,
                batch_size=64, n_epochs=2, policy_kwargs=policy_kwargs(arch))
    seen = Rollouts()
    model.learn(32 * 4 * rollouts, callback=seen)
    return model, seen


@pytest.mark.slow
@pytest.mark.parametrize(("context", "arch"), [(True, "fast"), (False, "fast"),
                                               (False, "paper")])
def test_fleet_ppo_trains_as_sb3_ppo_bit_for_bit(base_tiles: list[Any], context: bool,
                                                 arch: str) -> None:
    params = params_for(context)
    tiles = tiles_for(params, base_tiles)
    rollouts = 1 if arch == "paper" else 2
    old, old_seen = train(PPO, params, tiles, arch, rollouts)
    new, new_seen = train(FleetPPO, params, tiles, arch, rollouts)
    assert old_seen.truncated > 0 and new_seen.truncated == old_seen.truncated  # bootstraps ran
    extractor = new.policy.features_extractor
    assert isinstance(extractor, LateFusionExtractor)
    size = extractor.spec.input_px
    assert len(new_seen.buffers) == len(old_seen.buffers) == rollouts
    for a, b in zip(old_seen.buffers, new_seen.buffers, strict=True):
        assert a["image"].shape[-1] == 96 and b["image"].shape[-1] == size
        # The buffer holds the network's input: the old buffer's crops resampled.
        flat = th.as_tensor(a["image"].reshape(-1, *a["image"].shape[2:]))
        expected = extractor.resample(flat).numpy().reshape(b["image"].shape)
        np.testing.assert_array_equal(b["image"], expected)
        for key in ("vector", "actions", "rewards", "values", "log_probs", "returns",
                    "advantages"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # The updated weights and the optimiser's state are equal bit for bit.
    old_state, new_state = old.policy.state_dict(), new.policy.state_dict()
    assert old_state.keys() == new_state.keys()
    assert all(th.equal(old_state[k], new_state[k]) for k in old_state)
    old_opt = old.policy.optimizer.state_dict()["state"]
    new_opt = new.policy.optimizer.state_dict()["state"]
    assert all(th.equal(old_opt[i][k], new_opt[i][k]) for i in old_opt for k in old_opt[i])
    # What is saved is the environment's space, as before.
    assert new.observation_space == old.observation_space
    assert new.observation_space["image"].shape[-1] == 96  # type: ignore[index]


@pytest.mark.slow
def test_agents_of_either_class_load_and_act_alike(tmp_path: Path,
                                                   base_tiles: list[Any]) -> None:
    params = params_for(True)
    tiles = tiles_for(params, base_tiles)
    old, _ = train(PPO, params, tiles, "fast", rollouts=1)
    new, _ = train(FleetPPO, params, tiles, "fast", rollouts=1)
    old.save(tmp_path / "old.zip")
    new.save(tmp_path / "new.zip")
    env = FleetCoverageEnv(tiles, fleet=params.fleet, sensor=params.sensor,
                           observation=params.observation, reward=params.reward,
                           spawn=params.spawn)
    obs, _ = env.reset(seed=3)
    batch = {k: np.stack([v] * 3) for k, v in obs.items()}
    expected = old.predict(batch, deterministic=True)[0]
    # An agent trained before FleetPPO: read by FleetPPO (resume), by load_agent (evaluation).
    resumed = FleetPPO.load(tmp_path / "old.zip", env=new.get_env(), device="cpu")
    np.testing.assert_array_equal(resumed.predict(batch, deterministic=True)[0], expected)
    np.testing.assert_array_equal(
        load_agent(tmp_path / "old.zip", env).predict(batch, deterministic=True)[0], expected)
    # A FleetPPO agent is an ordinary PPO zip, read by both.
    for loaded in (PPO.load(tmp_path / "new.zip", device="cpu"),
                   load_agent(tmp_path / "new.zip", env)):
        np.testing.assert_array_equal(loaded.predict(batch, deterministic=True)[0],
                                      new.predict(batch, deterministic=True)[0])
    assert resumed.rollout_buffer.observations["image"].shape[-1] == 32  # type: ignore[attr-defined]


def test_a_privileged_critic_reads_the_simulator_and_does_not_bootstrap(
        base_tiles: list[Any], monkeypatch: pytest.MonkeyPatch) -> None:
    params = params_for(False)
    venv = VecNormalize(make_training_env(base_tiles, params, 0), norm_obs=False, gamma=0.97)
    th.set_num_threads(1)
    model = FleetPPO(FleetPolicy, venv, seed=7, device="cpu", verbose=0, n_steps=32,
                     batch_size=64, n_epochs=1, policy_kwargs=policy_kwargs("fast", 3))
    plain = FleetPPO(FleetPolicy, venv, seed=7, device="cpu", verbose=0, n_steps=32,
                     batch_size=64, n_epochs=1, policy_kwargs=policy_kwargs("fast"))
    # The actor starts as without the privileged head (made on a forked generator).
    actor = [k for k in plain.policy.state_dict() if not k.startswith("value_net")]
    assert all(th.equal(plain.policy.state_dict()[k], model.policy.state_dict()[k])
               for k in actor)
    model._last_obs = venv.reset()  # type: ignore[assignment]
    model._last_episode_starts = np.ones(4, bool)
    first = model.critic_state(venv)
    assert first.shape == (4, 1 + 2 * 9) and np.all(first[:, 0] == 1.0)  # all time left
    calls: list[int] = []
    monkeypatch.setattr(FleetPPO, "bootstrap_truncated", lambda *a: calls.append(1))
    seen = Rollouts()
    model.learn(32 * 4, callback=seen, reset_num_timesteps=False)  # from the reset above
    assert seen.truncated > 0 and not calls  # the horizon ends the task: nothing bootstrapped
    # The update flattened the buffer env by env: (envs, steps, values).
    stored = model.rollout_buffer.observations["critic"].reshape(  # type: ignore[attr-defined]
        4, 32, 19)
    np.testing.assert_array_equal(stored[:, 0], first)
    # Time runs down within an episode and restarts with the next one.
    time_left = stored[0, :, 0]
    assert time_left[1] < time_left[0] and (np.diff(time_left) > 0).any()
    # Only the value reads obs["critic"]: the action distribution ignores it.
    obs = model.policy_input({k: v[:2] for k, v in venv.reset().items()})
    actions = th.tensor([[0, 1, 2], [2, 2, 0]])
    with th.no_grad():
        out = [model.policy.evaluate_actions({**obs, "critic": c}, actions)
               for c in (th.zeros(2, 19), th.ones(2, 19))]
        greedy = [model.policy({**obs, "critic": c}, deterministic=True)[0]
                  for c in (th.zeros(2, 19), th.ones(2, 19))]
    (v0, logp0, ent0), (v1, logp1, ent1) = out
    assert th.equal(logp0, logp1) and th.equal(ent0, ent1) and th.equal(*greedy)
    assert not th.equal(v0, v1)
    with pytest.raises(ValueError, match="obs\\['critic'\\]"):
        model.policy.predict_values(obs)
