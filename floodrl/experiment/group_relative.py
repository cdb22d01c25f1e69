"""Group-relative policy optimisation after the clone (``train.grpo_iterations``; not in the paper).

PPO's advantages come from a critic that must tell, from the agent's crops alone, how much damage
is left to find: on these tiles its estimate is noisy, and fine-tuning the clone with it changed
nothing the validation could see. Here the baseline is a *group* instead (GRPO, Shao et al.
2024): from each of ``train.grpo_starts`` training starts (a training tile drawn as PPO draws
them and a ``spawn.train`` spawn) the policy flies ``train.grpo_samples`` episodes with sampled
actions and once with its argmax actions, all from the *same* start in one
:class:`~floodrl.sim.env.FleetSimulator`. The tile, its hidden damage and the spawn are shared,
so the returns of a group differ only by the actions flown. A sampled flight's advantage is its
return standardised within its group, ``(R − mean) / (std + ε)``, given to each of its decisions.

The update is PPO's clipped surrogate on those decisions (``clip_range``) plus
``train.grpo_kl`` × ``KL(clone ‖ policy)`` on the same states, the clone being the frozen step-0
policy, for ``train.grpo_epochs`` passes at ``train.grpo_lr`` (its own Adam; PPO's optimiser is
untouched). Each iteration is validated like a PPO checkpoint, at the decisions flown so far.

The flights keep the safety shield of ``fleet.safety_shield`` (whatever ``train.shield`` says):
without it the clone's sampled flights mostly crashed (mean return 59 against 391 for its argmax
flights on the same starts, default world), and the group advantage then taught only what the
shield already does. Damage reaches the policy only through the returns of training flights.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from numpy.typing import NDArray
from tqdm import tqdm

from floodrl.config import Params
from floodrl.experiment.expert_iteration import fly_starts
from floodrl.experiment.imitation import distinct_tiles
from floodrl.sim.env import FleetSimulator
from floodrl.tile import Tile

EPS = 1e-6  # in the standardisation: a group of equal returns gets zero advantages


def group_advantages(returns: NDArray[np.float64]) -> NDArray[np.float64]:
    """Advantages of ``(S, K)`` sampled returns (``K`` flights from each of ``S`` starts): each
    return minus its group's mean, over the group's standard deviation (population) + ``EPS``."""
    returns = np.asarray(returns, np.float64)
    centred = returns - returns.mean(axis=1, keepdims=True)
    return centred / (returns.std(axis=1, keepdims=True) + EPS)


@dataclass
class GroupBatch:
    """The sampled flights of one iteration.

    Attributes:
        image: ``(D, C, H, W)`` uint8 images of the decisions (the policy's input size when
            flown with ``resample``).
        vector: ``(D, V)`` float32 vectors.
        actions: ``(D, N)`` int64 joint actions.
        advantages: ``(D,)`` float32: the flight's group advantage, for each of its decisions.
        sample_return: Mean return of the sampled flights.
        argmax_return: Mean return of the argmax flights from the same starts.
        decisions: Decisions flown in all (samples and argmax flights).
    """

    image: NDArray[np.uint8]
    vector: NDArray[np.float32]
    actions: NDArray[np.int64]
    advantages: NDArray[np.float32]
    sample_return: float
    argmax_return: float
    decisions: int


class _Argmax:
    """The policy flown with its most likely actions (the group's reference flight)."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def predict(self, observation: dict[str, NDArray[Any]], state: Any = None,
                episode_start: NDArray[np.bool_] | None = None,
                deterministic: bool = True) -> tuple[NDArray[Any], Any]:
        """Argmax actions ``(B, N)``."""
        return self.policy.predict(observation, deterministic=True)[0], None


def fly_groups(policy: Any, tiles: Sequence[Tile], params: Params, n_starts: int, k: int,
               seed: int, group: int = 4,
               resample: Callable[[th.Tensor], th.Tensor] | None = None,
               progress: bool = False) -> GroupBatch:
    """Fly ``k`` sampled episodes and one argmax episode of ``policy`` from each of ``n_starts``
    training starts.

    Args:
        policy: An SB3 policy (``predict``).
        tiles: The training tiles as PPO draws them (repeats weight a tile).
        params: ``fleet`` (its shield as configured), ``sensor``, ``observation``, ``reward``,
            ``spawn`` (training spawn).
        n_starts: Starts (rounded up to a multiple of ``group``).
        k: Sampled flights per start (at least 2, so a group has a spread).
        seed: Seed of the starts (tile draws and spawns).
        group: Starts flown side by side (``group · (k + 1)`` envs in one simulator).
        resample: Optional map of uint8 image batches to the policy's input size.
        progress: Show a progress bar of the starts (stderr).

    Returns:
        The :class:`GroupBatch`.

    Raises:
        ValueError: Without tiles or starts, or with fewer than 2 samples.
    """
    if not tiles or n_starts < 1 or k < 2:
        raise ValueError("group-relative update: needs tiles, a start and at least 2 samples")
    distinct, weights = distinct_tiles(tiles)
    group = max(1, min(group, n_starts))
    sim = FleetSimulator(distinct, group * (k + 1), params.fleet, params.sensor,
                         params.observation, params.reward, params.spawn, params.spawn.train)
    reference = _Argmax(policy)
    rng = np.random.default_rng(seed)
    steps: list[tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.int64], float]] = []
    samples: list[float] = []
    argmax: list[float] = []
    decisions = 0
    rounds = -(-n_starts // group)
    bar = tqdm(total=rounds * group, unit="start", disable=not progress, desc="GRPO: flights")
    for _ in range(rounds):
        seeds = rng.integers(2**31, size=group)
        tile_index = rng.choice(len(distinct), size=group, p=weights)
        returns, flights, flown = fly_starts(sim, reference, policy, seeds, tile_index, k,
                                             resample)
        decisions += flown
        sampled = returns[group:].reshape(group, k)
        advantage = group_advantages(sampled)
        argmax.extend(float(r) for r in returns[:group])
        samples.extend(float(r) for r in sampled.ravel())
        for j in range(group):
            for s in range(k):
                a = float(advantage[j, s])
                steps.extend((img, vec, act, a) for img, vec, act in flights[group + j * k + s])
        bar.update(group)
    bar.close()
    return GroupBatch(image=np.stack([s[0] for s in steps]),
                      vector=np.stack([s[1] for s in steps]).astype(np.float32),
                      actions=np.stack([s[2] for s in steps]).astype(np.int64),
                      advantages=np.array([s[3] for s in steps], np.float32),
                      sample_return=float(np.mean(samples)),
                      argmax_return=float(np.mean(argmax)), decisions=decisions)


def _obs(batch: GroupBatch, idx: NDArray[np.int64], device: th.device) -> dict[str, th.Tensor]:
    return {"image": th.as_tensor(batch.image[idx], device=device),
            "vector": th.as_tensor(batch.vector[idx], device=device)}


def group_relative_update(policy: Any, reference: Any, batch: GroupBatch, epochs: int,
                          batch_size: int, learning_rate: float, clip_range: float,
                          kl_coef: float, seed: int) -> dict[str, float]:
    """Fit ``policy`` to ``batch`` with the clipped surrogate plus the KL term (module docstring).

    Args:
        policy: The SB3 policy trained (``get_distribution``).
        reference: The frozen policy of the KL term (the clone).
        batch: The iteration's flights, flown by ``policy`` as it is now.
        epochs: Passes over the batch.
        batch_size: Decisions per gradient step.
        learning_rate: Adam step size (a separate optimiser).
        clip_range: PPO's ratio clip.
        kl_coef: Weight of ``KL(reference ‖ policy)`` (nats per drone and decision, summed over
            drones).
        seed: Seed of the shuffling.

    Returns:
        Means over the steps: ``surrogate``, ``kl`` and ``clip_fraction``.
    """
    device = policy.device
    n = len(batch.advantages)
    policy.set_training_mode(False)
    actions = th.as_tensor(batch.actions, device=device)
    with th.no_grad():
        old = th.cat([policy.get_distribution(_obs(batch, np.arange(lo, min(n, lo + 1024)),
                                                    device))
                      .log_prob(actions[lo:lo + 1024]) for lo in range(0, n, 1024)])
    optimiser = th.optim.Adam(policy.parameters(), lr=learning_rate)
    rng = np.random.default_rng(seed)
    surrogates: list[float] = []
    kls: list[float] = []
    clipped: list[float] = []
    advantages = th.as_tensor(batch.advantages, device=device)
    policy.set_training_mode(True)
    for _ in range(epochs):
        order = rng.permutation(n)
        for lo in range(0, n, batch_size):
            idx = order[lo:lo + batch_size]
            obs = _obs(batch, idx, device)
            dist = policy.get_distribution(obs)
            ratio = th.exp(dist.log_prob(actions[idx]) - old[idx])
            adv = advantages[idx]
            surrogate = th.min(ratio * adv,
                               th.clamp(ratio, 1 - clip_range, 1 + clip_range) * adv).mean()
            with th.no_grad():
                ref = reference.get_distribution(obs)
            kl = th.stack([th.distributions.kl_divergence(r, c).mean()
                           for r, c in zip(ref.distribution, dist.distribution,
                                           strict=True)]).sum()
            loss = -surrogate + kl_coef * kl
            optimiser.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
            optimiser.step()
            surrogates.append(float(surrogate.detach()))
            kls.append(float(kl.detach()))
            clipped.append(float(((ratio.detach() - 1).abs() > clip_range).float().mean()))
    policy.set_training_mode(False)
    return {"surrogate": float(np.mean(surrogates)), "kl": float(np.mean(kls)),
            "clip_fraction": float(np.mean(clipped))}
