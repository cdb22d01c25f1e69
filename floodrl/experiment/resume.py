"""Everything a training run's future depends on besides the model file, saved and restored.

A checkpoint is taken at a rollout boundary (the rollout buffer has just been consumed by
PPO's ``train()``), so it holds no half-filled buffer. What it needs beyond SB3's ``model.zip``
(weights, optimiser state, ``num_timesteps``, the update count and the schedules' progress):

- the global generators: Python's ``random``, NumPy's legacy global one (PPO's minibatch
  shuffling), torch's CPU generator (action sampling) and, on a GPU, CUDA's;
- the generator of the model's action space;
- SB3's rollout state: ``_last_obs`` and ``_last_episode_starts`` (what the next step acts on);
- the reward normaliser (``VecNormalize``): its return statistics and the running discounted
  ``returns`` of the episodes in flight (SB3's own pickle drops the latter);
- the environment bank, episodes in flight included
  (:meth:`~floodrl.sim.vec_env.BatchedFleetVecEnv.get_state`).

The arrays go to ``resume.npz`` (read with ``allow_pickle=False``), the rest is a JSON-able dict
that :class:`~floodrl.experiment.callbacks.CheckpointCallback` stores in ``state.json`` together
with the SHA-256 of the checkpoint's files, so a checkpoint torn by a kill between two files is
recognised (:func:`files_intact`) and not resumed.
"""

from __future__ import annotations

import copy
import hashlib
import random
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from numpy.typing import NDArray
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

from floodrl.io import write_atomic
from floodrl.sim.vec_env import BatchedFleetVecEnv

RESUME_FILE = "resume.npz"
_ENV = "env/"
_OBS = "last_obs/"


def capture(model: BaseAlgorithm) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """The run state of ``model`` and its environment, as arrays and a JSON-able dict.

    Args:
        model: An SB3 model between two rollouts (its ``_last_obs`` set by ``learn()``).

    Returns:
        ``(arrays, doc)``: the arrays for ``resume.npz`` and the rest.
    """
    arrays: dict[str, NDArray[Any]] = {}
    doc: dict[str, Any] = {"num_timesteps": int(model.num_timesteps)}
    version, internal, gauss = random.getstate()
    doc["python_random"] = [version, list(internal), gauss]
    # The legacy global generator: SB3 shuffles minibatches with np.random.permutation.
    _, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)  # noqa: NPY002
    arrays["rng/numpy_keys"] = np.asarray(keys)
    doc["numpy_random"] = {"pos": int(pos), "has_gauss": int(has_gauss),
                           "cached_gaussian": float(cached)}
    arrays["rng/torch"] = th.get_rng_state().numpy()
    if model.device.type == "cuda":
        arrays["rng/cuda"] = th.cuda.get_rng_state(model.device).numpy()
    doc["action_space_rng"] = model.action_space.np_random.bit_generator.state
    last_obs = model._last_obs  # SB3 keeps the rollout state private
    if last_obs is None or model._last_episode_starts is None:
        raise ValueError("resume.capture: the model has no rollout state (call learn() first)")
    if isinstance(last_obs, dict):
        arrays.update({_OBS + key: np.asarray(value) for key, value in last_obs.items()})
    else:
        arrays[_OBS] = np.asarray(last_obs)
    arrays["last_episode_starts"] = np.asarray(model._last_episode_starts)
    env = model.get_env()
    if isinstance(env, VecNormalize):
        arrays["norm/ret_mean"] = np.asarray(env.ret_rms.mean, np.float64)
        arrays["norm/ret_var"] = np.asarray(env.ret_rms.var, np.float64)
        arrays["norm/returns"] = np.asarray(env.returns, np.float64)
        doc["norm_count"] = float(env.ret_rms.count)
    for key, value in _bank(env).get_state().items():
        if isinstance(value, np.ndarray):
            arrays[_ENV + key] = value
        else:
            doc.setdefault("env", {})[key] = value
    return arrays, doc


def restore(model: BaseAlgorithm, arrays: dict[str, NDArray[Any]], doc: dict[str, Any]) -> None:
    """Put a state of :func:`capture` back into ``model``, its environment and the generators.

    Call it after ``PPO.load`` (which reseeds every generator) and just before ``learn()``
    (with ``reset_num_timesteps=False``, which then continues instead of resetting the envs).

    Raises:
        ValueError: When the state does not fit the model (one line naming the entry).
    """
    if int(doc["num_timesteps"]) != int(model.num_timesteps):
        raise ValueError(f"{RESUME_FILE}: state of step {doc['num_timesteps']}, model of step "
                         f"{model.num_timesteps}")
    env = model.get_env()
    bank = _bank(env)
    bank.set_state({**{k[len(_ENV):]: v for k, v in arrays.items() if k.startswith(_ENV)},
                    **doc.get("env", {})})
    if isinstance(env, VecNormalize):
        env.ret_rms.mean = arrays["norm/ret_mean"].copy()
        env.ret_rms.var = arrays["norm/ret_var"].copy()
        env.ret_rms.count = float(doc["norm_count"])
        env.returns = arrays["norm/returns"].copy()
    obs = {k[len(_OBS):]: v.copy() for k, v in arrays.items() if k.startswith(_OBS)}
    model._last_obs = obs.get("", obs)  # type: ignore[assignment]
    model._last_episode_starts = arrays["last_episode_starts"].copy()
    if isinstance(env, VecNormalize):
        # Observations are never normalised here (norm_obs=False): the original ones are these.
        if env.norm_obs:
            raise ValueError("resume: VecNormalize with norm_obs=True is not supported")
        env.old_obs = copy.deepcopy(model._last_obs)
        model._last_original_obs = env.get_original_obs()
    version, internal, gauss = doc["python_random"]
    random.setstate((version, tuple(internal), gauss))
    numpy_random = doc["numpy_random"]
    np.random.set_state(("MT19937", arrays["rng/numpy_keys"], numpy_random["pos"],  # noqa: NPY002
                         numpy_random["has_gauss"], numpy_random["cached_gaussian"]))
    th.set_rng_state(th.from_numpy(arrays["rng/torch"].copy()))
    if "rng/cuda" in arrays and model.device.type == "cuda":
        th.cuda.set_rng_state(th.from_numpy(arrays["rng/cuda"].copy()), model.device)
    model.action_space.np_random.bit_generator.state = doc["action_space_rng"]


def save(checkpoint_dir: Path, model: BaseAlgorithm) -> dict[str, Any]:
    """Write ``resume.npz`` (atomically) into ``checkpoint_dir``; return the JSON part."""
    arrays, doc = capture(model)
    write_atomic(checkpoint_dir / RESUME_FILE, lambda tmp: np.savez_compressed(
        tmp, allow_pickle=False, **arrays))
    return doc


def load(checkpoint_dir: Path, model: BaseAlgorithm, doc: dict[str, Any]) -> None:
    """Read ``resume.npz`` (no pickles) and :func:`restore` it with ``doc`` into ``model``."""
    path = checkpoint_dir / RESUME_FILE
    with np.load(path, allow_pickle=False) as npz:
        arrays = {key: npz[key] for key in npz.files}
    restore(model, arrays, doc)


def digests(checkpoint_dir: Path, names: Iterable[str]) -> dict[str, str]:
    """SHA-256 of each file ``names`` of ``checkpoint_dir`` (hex)."""
    out = {}
    for name in names:
        digest = hashlib.sha256()
        with (checkpoint_dir / name).open("rb") as file:
            for block in iter(lambda: file.read(1 << 20), b""):
                digest.update(block)
        out[name] = digest.hexdigest()
    return out


def files_intact(checkpoint_dir: Path, expected: object) -> bool:
    """Whether the files named in ``expected`` (name → SHA-256) exist with those digests."""
    if not isinstance(expected, dict) or not expected:
        return False
    try:
        return digests(checkpoint_dir, expected) == expected
    except OSError:
        return False


def _bank(env: VecEnv | None) -> BatchedFleetVecEnv:
    """The :class:`BatchedFleetVecEnv` under ``env``'s wrappers."""
    inner = env
    while isinstance(inner, VecEnvWrapper):
        inner = inner.venv
    if not isinstance(inner, BatchedFleetVecEnv):
        raise ValueError(f"resume: expected a BatchedFleetVecEnv, got {type(inner).__name__}")
    return inner
