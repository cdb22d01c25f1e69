"""SB3's PPO with the fleet policy's input computed once per decision (the training loop).

:class:`~floodrl.policy.LateFusionExtractor` resamples the ``(C·N, P, P)`` crops (``P`` =
``observation.crop_px``, 96 by default) to the network's input size (32 px for ``policy.arch:
fast``) at the start of every forward pass. Under SB3's PPO that resample ran in every rollout
step and again on every minibatch of every epoch of the update, on a rollout buffer that held
the full-size crops: a quarter of the training loop's time, and nine times the buffer's bytes.

:class:`FleetPPO` computes the same thing once: each rollout step resamples the observation
(:meth:`~floodrl.policy.LateFusionExtractor.resample_observation`), the policy acts on it and
the rollout buffer stores it, so the update reads the network's input directly (the extractor
skips its resample when the image is already that size). Every channel is resampled on its own,
so the values are those the forward pass computed from the full-size image: the rollouts, the
returns and the updated weights are the same, bit for bit, as SB3's PPO with the same seed
(``tests/experiment/test_fleet_ppo.py``). The rollouts also run under ``torch.inference_mode``
instead of ``no_grad`` (the same arithmetic, less bookkeeping).

Nothing saved changes: the model's ``observation_space`` is still the environment's (the zip
of a ``FleetPPO`` is an ordinary SB3 PPO zip, which ``PPO.load`` and
:func:`floodrl.experiment.rollout.load_agent` read), ``_last_obs`` (what
:mod:`floodrl.experiment.resume` checkpoints) is still the environment's observation, and an
agent trained by SB3's ``PPO`` loads into ``FleetPPO`` and acts as before. Evaluation and
validation call ``predict`` on full-size observations, which the extractor resamples once per
decision as before.

Left out on purpose (measured by ``benchmarks/train_throughput.py``): channels-last weights and
one batched value call for the truncated episodes' bootstraps are the same arithmetic in another
order, so they differ from SB3's in the last bits (about 1e-7 in the values) and, through a
sampled action, in the rollouts that follow.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv

from floodrl.policy import FleetPolicy, LateFusionExtractor, critic_state_dim


class FleetPPO(PPO):
    """PPO whose rollouts resample the image once per decision and store the network's input.

    Constructed, saved and loaded exactly as :class:`stable_baselines3.PPO` (the same
    arguments, the same zip). With a policy whose extractor is not a
    :class:`~floodrl.policy.LateFusionExtractor` (SB3's ``MultiInputPolicy``), the rollout
    buffer holds the observation unchanged, as SB3's does.
    """

    def _setup_model(self) -> None:
        """SB3's model set-up, then the rollout buffer over the network's input space."""
        super()._setup_model()
        extractor = self.policy.features_extractor
        if not isinstance(extractor, LateFusionExtractor):
            return
        assert self.rollout_buffer_class is not None  # set by SB3's set-up
        space = extractor.input_space()
        blocks = self.critic_blocks
        if blocks:
            space = spaces.Dict({**space.spaces, "critic": spaces.Box(
                0.0, 1.0, (critic_state_dim(blocks),), np.float32)})
        # SB3's buffer over the full-size space was only allocated with np.zeros (pages never
        # touched), so replacing it costs no resident memory.
        self.rollout_buffer = self.rollout_buffer_class(
            self.n_steps,
            space,
            self.action_space,
            device=self.device,
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            n_envs=self.n_envs,
            **self.rollout_buffer_kwargs,
        )

    @property
    def critic_blocks(self) -> int:
        """``B`` of the policy's privileged critic (:class:`~floodrl.policy.FleetPolicy`), 0
        without one."""
        return self.policy.critic_blocks if isinstance(self.policy, FleetPolicy) else 0

    def critic_state(self, env: VecEnv) -> np.ndarray:
        """``(E, critic_state_dim(B))`` privileged critic input of the training env's current
        state, from its simulator (:meth:`~floodrl.sim.vec_env.BatchedFleetVecEnv.
        critic_state`, under any ``VecEnvWrapper`` such as ``VecNormalize``).

        Raises:
            ValueError: If no wrapped env has ``critic_state``.
        """
        inner: Any = env
        while not hasattr(inner, "critic_state") and hasattr(inner, "venv"):
            inner = inner.venv
        if not hasattr(inner, "critic_state"):
            raise ValueError("FleetPPO: a privileged critic trains only on a "
                             "BatchedFleetVecEnv (critic_state)")
        return np.asarray(inner.critic_state(self.critic_blocks), np.float32)

    def policy_input(self, observation: dict[str, np.ndarray]) -> dict[str, th.Tensor]:
        """A batch of environment observations as the policy's network reads them.

        Args:
            observation: ``image`` ``(E, C·N, P, P)`` uint8 and ``vector`` ``(E, 4·N)``
                float32, one row per environment.

        Returns:
            Tensors on the model's device: the image resampled to ``(E, C·N, S, S)`` (``S`` =
            the extractor's ``input_px``; unchanged without a late-fusion extractor) and the
            vector.
        """
        tensors = obs_as_tensor(observation, self.device)  # type: ignore[arg-type]
        assert isinstance(tensors, dict)
        extractor = self.policy.features_extractor
        if isinstance(extractor, LateFusionExtractor):
            return extractor.resample_observation(tensors)
        return tensors

    def collect_rollouts(self, env: VecEnv, callback: BaseCallback,
                         rollout_buffer: RolloutBuffer, n_rollout_steps: int) -> bool:
        """SB3 2.9's ``OnPolicyAlgorithm.collect_rollouts``, acting on and storing
        :meth:`policy_input` of each observation, under ``torch.inference_mode``.

        Args:
            env: The training environment.
            callback: Called at every step and at the start and end of the rollout.
            rollout_buffer: The buffer filled (over the network's input space).
            n_rollout_steps: Steps per environment.

        Returns:
            True when ``n_rollout_steps`` were collected, False if a callback stopped it.
        """
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
        if self.use_sde:
            self.policy.reset_noise(env.num_envs)
        callback.on_rollout_start()
        # A privileged critic reads the simulator's state beside each observation; the state
        # is the env's own, so a resumed run recomputes it from the restored episodes.
        critic = self.critic_state(env) if self.critic_blocks else None
        while n_steps < n_rollout_steps:
            if self.use_sde and self.sde_sample_freq > 0 and n_steps % self.sde_sample_freq == 0:
                self.policy.reset_noise(env.num_envs)
            with th.inference_mode():
                obs_tensor = self.policy_input(self._last_obs)  # type: ignore[arg-type]
                if critic is not None:
                    obs_tensor["critic"] = th.as_tensor(critic, device=self.device)
                actions, values, log_probs = self.policy(obs_tensor)
            actions = actions.cpu().numpy()
            clipped_actions = actions
            if isinstance(self.action_space, spaces.Box):
                if self.policy.squash_output:
                    clipped_actions = self.policy.unscale_action(clipped_actions)
                else:
                    clipped_actions = np.clip(actions, self.action_space.low,
                                              self.action_space.high)
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            if isinstance(self.action_space, spaces.Discrete):
                actions = actions.reshape(-1, 1)
            if critic is None:
                self.bootstrap_truncated(rewards, dones, infos)
            else:
                # The privileged critic knows the time left: the mission's horizon is the end
                # of the task, not a cut to bootstrap over (Pardo et al. 2018).
                critic = self.critic_state(env)
            stored = {key: value.cpu().numpy() for key, value in obs_tensor.items()}
            rollout_buffer.add(stored, actions, rewards,  # type: ignore[arg-type]
                               self._last_episode_starts, values,  # type: ignore[arg-type]
                               log_probs)
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
        with th.inference_mode():
            last = self.policy_input(new_obs)  # type: ignore[arg-type]
            if critic is not None:
                last["critic"] = th.as_tensor(critic, device=self.device)
            values = self.policy.predict_values(last)  # type: ignore[arg-type]
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def bootstrap_truncated(self, rewards: np.ndarray, dones: np.ndarray,
                            infos: list[dict[str, Any]]) -> None:
        """Add ``gamma ×`` the value of the last observation to the reward of every episode cut
        by the time limit (SB3's bootstrap, GitHub issue #633), in place.

        One value call per env, as SB3 makes them: one batched call gives other rounding. The
        extractor resamples the full-size terminal observation itself.

        Args:
            rewards: ``(E,)`` float32 rewards of this step, updated in place.
            dones: ``(E,)`` episode ends of this step.
            infos: The step's infos (``terminal_observation``, ``TimeLimit.truncated``).
        """
        for idx, done in enumerate(dones):
            if (done and infos[idx].get("terminal_observation") is not None
                    and infos[idx].get("TimeLimit.truncated", False)):
                terminal_obs = self.policy.obs_to_tensor(infos[idx]["terminal_observation"])[0]
                with th.inference_mode():
                    terminal_value = self.policy.predict_values(
                        terminal_obs)[0]  # type: ignore[arg-type]
                rewards[idx] += self.gamma * terminal_value
