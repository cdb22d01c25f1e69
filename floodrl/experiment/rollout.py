"""The episode engine: seeded episodes of any controller on any tiles (paper section 5.2).

Every method flies every ``(tile, seed)`` episode in the *same* environment instances: for each
tile, a bank of environments (one per seed) is reset with the seeds in turn for each method, so
the agent and the Lawnmower meet identical spawns, physics and scoring. Environments of a bank
are stepped in lockstep and the controller sees their observations as one batch (one forward
pass of the network per decision, not one per episode).

A leaf of the experiment layer, as SB3's ``common/evaluation.py`` is: training (validation),
evaluation, HPO and figures import it; it imports no stage. The per-episode rows are what
``reports/eval/episodes.csv`` holds; :func:`floodrl.experiment.stats.summarize` turns them into
``reports/metrics.json``.

A trained agent is read by :func:`load_agent` without unpickling anything: SB3's ``PPO.load``
would run the cloudpickled objects of the zip's ``data`` member (a crafted ``models/agent.zip``
would execute code); here the weights come from ``policy.pth`` through
``torch.load(weights_only=True)``, the network is rebuilt from the plain JSON values of ``data``
(never its base64 pickles) and the spaces of the environment it will fly.
"""

from __future__ import annotations

import ast
import io
import json
import math
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd
import torch as th
from numpy.typing import NDArray
from stable_baselines3.common.save_util import is_json_serializable
from stable_baselines3.common.utils import set_random_seed

from floodrl.config import Fleet, Observation, Reward, Sensor, Spawn
from floodrl.experiment.planner_hint import hint_space
from floodrl.io import atomic_path
from floodrl.policy import FleetPolicy, LateFusionExtractor, LateFusionSpec
from floodrl.sim.env import FleetCoverageEnv
from floodrl.sim.threads import step_each
from floodrl.tile import Tile

# Columns of the per-episode table, in order (curves are kept apart, see EpisodeTable).
EPISODE_COLUMNS = ("method", "tile_id", "tile_class", "seed", "coverage", "discovery",
                   "flood_discovery", "survival_steps", "crashed", "crash_rate", "crash_cause",
                   "separation_mean_m", "separation_min_m", "shield_rate", "episode_return")


class Predictor(Protocol):
    """What :func:`run_episodes` needs of a controller: SB3's ``predict`` on a batch."""

    def predict(self, observation: dict[str, NDArray[Any]], state: Any = None,
                episode_start: NDArray[np.bool_] | None = None,
                deterministic: bool = True) -> tuple[NDArray[Any], Any]:
        """Actions ``(B, N)`` for a batch of observations."""
        ...


# A method is a ready controller or a factory that builds one for a bank of environments
# (planners that need the fleet geometry of the env take this form).
MethodFactory = Callable[[Sequence[Any]], Predictor]


def controller_for(method: Predictor | MethodFactory, bank: Sequence[Any]) -> Predictor:
    """``method`` itself when it is a controller (has ``predict``), else the one it builds for
    the bank of environments ``bank``."""
    return method if hasattr(method, "predict") else method(bank)  # type: ignore[operator, return-value]


class ModelFileError(ValueError):
    """A model file is missing, unreadable or made for another environment."""


@dataclass
class EpisodeTable:
    """Results of :func:`run_episodes`.

    Attributes:
        rows: One row per episode, columns :data:`EPISODE_COLUMNS`.
        discovery_curves: ``(n_episodes, n_decisions + 1)`` discovery fraction after each
            decision (row ``i`` belongs to ``rows.iloc[i]``; NaN rows on tiles without targets).
        coverage_curves: ``(n_episodes, n_decisions + 1)`` coverage fraction likewise.
        curve_time_s: ``(n_decisions + 1,)`` mission time of each curve point, seconds (the
            last decision of a full episode is shorter when the horizon is not a multiple of it).
        trajectories: ``(method, tile_id, seed) → (T + 1, N, 3)`` poses, for the episodes asked
            for.
    """

    rows: pd.DataFrame
    discovery_curves: NDArray[np.float64]
    coverage_curves: NDArray[np.float64]
    curve_time_s: NDArray[np.float64]
    trajectories: dict[tuple[str, str, int], NDArray[np.float64]] = field(default_factory=dict)

    def save_curves(self, path: Path) -> None:
        """Write the curves and their row keys to a compressed ``.npz`` (temp file, rename)."""
        with atomic_path(path) as tmp:
            np.savez_compressed(
                tmp,
                method=self.rows["method"].to_numpy(dtype=str),
                tile_id=self.rows["tile_id"].to_numpy(dtype=str),
                seed=self.rows["seed"].to_numpy(dtype=np.int64),
                discovery=self.discovery_curves, coverage=self.coverage_curves,
                time_s=self.curve_time_s)


class LoadedAgent:
    """A trained fleet policy read by :func:`load_agent`: SB3's ``predict`` without the PPO.

    Attributes:
        policy: The :class:`~floodrl.policy.FleetPolicy` with the trained weights (eval mode).
        observation_space: The policy's observation space (the environment's).
        action_space: The policy's action space (the environment's).
    """

    def __init__(self, policy: FleetPolicy) -> None:
        self.policy = policy
        self.observation_space = policy.observation_space
        self.action_space = policy.action_space

    def predict(self, observation: dict[str, NDArray[Any]], state: Any = None,
                episode_start: NDArray[np.bool_] | None = None,
                deterministic: bool = False) -> tuple[NDArray[Any], Any]:
        """Actions ``(B, N)`` for a batch of observations, exactly as ``PPO.predict`` (under
        ``torch.inference_mode``: the arithmetic of SB3's ``no_grad``, less bookkeeping)."""
        with th.inference_mode():
            return self.policy.predict(observation, state, episode_start, deterministic)


def _first_line(error: BaseException) -> str:
    return str(error).splitlines()[0] if str(error) else type(error).__name__


def _space_record(space: Any) -> dict[str, Any]:
    """What SB3's ``data_to_json`` writes of a space, less its pickle (``:serialized:``)."""
    record: dict[str, Any] = {":type:": str(type(space))}
    for key, value in vars(space).items():
        record[key] = value if is_json_serializable(value) else str(value)
    return dict(json.loads(json.dumps(record)))


def _describe(record: Mapping[str, Any]) -> str:
    """A readable form of a stored space record (as gymnasium prints the space)."""
    if isinstance(record.get("spaces"), str) and record["spaces"].startswith("{"):
        return f"Dict({record['spaces'][1:-1]})"
    if "nvec" in record:
        return f"MultiDiscrete({record['nvec']})"
    return str({k: v for k, v in record.items() if k != ":serialized:"})


def _check_space(data: Mapping[str, Any], name: str, space: Any, path: Path) -> None:
    """Refuse a model whose stored space is not the environment's (compared as SB3 stores it)."""
    stored = data.get(name)
    if not isinstance(stored, dict):
        raise ModelFileError(f"{path}: corrupt model file (no {name} in its data)")
    ignore = {":serialized:", "_np_random"}
    mine = {k: v for k, v in stored.items() if k not in ignore}
    theirs = {k: v for k, v in _space_record(space).items() if k not in ignore}
    if mine != theirs:
        raise ModelFileError(f"{path}: model was trained for {name} {_describe(stored)}, "
                             f"the environment has {space}")


def _spec(text: object, path: Path) -> LateFusionSpec:
    """The network spec from its stored repr ``{'arch': LateFusionSpec(input_px=32, ...)}``,
    read with :mod:`ast` (literals only, nothing evaluated)."""
    bad = ModelFileError(f"{path}: not a floodrl fleet policy (unreadable features_extractor_"
                         f"kwargs {str(text)[:80]!r})")
    try:
        tree = ast.parse(str(text), mode="eval").body
    except (SyntaxError, ValueError, RecursionError, MemoryError):
        raise bad from None
    if not (isinstance(tree, ast.Dict) and len(tree.keys) == 1
            and isinstance(tree.keys[0], ast.Constant) and tree.keys[0].value == "arch"
            and isinstance(call := tree.values[0], ast.Call)
            and isinstance(call.func, ast.Name) and call.func.id == LateFusionSpec.__name__
            and not call.args):
        raise bad
    names = {f.name for f in fields(LateFusionSpec)}
    try:
        values = {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords}
        if not set(values) <= names or None in values:
            raise ValueError("unknown field")
        spec = LateFusionSpec(**{str(k): v for k, v in values.items()})
    except (ValueError, TypeError, SyntaxError, RecursionError, MemoryError):
        raise bad from None
    if str({"arch": spec}) != text:  # read back exactly what was written
        raise bad
    return spec


def _policy_kwargs(data: Mapping[str, Any], path: Path) -> dict[str, Any]:
    """The ``policy_kwargs`` the model was trained with, from their JSON record only."""
    policy_class = data.get("policy_class")
    stored = data.get("policy_kwargs")
    extractor = str(LateFusionExtractor)
    if (not isinstance(policy_class, dict)
            or policy_class.get("__module__") != FleetPolicy.__module__
            or not isinstance(stored, dict) or stored.get("features_extractor_class") != extractor):
        raise ModelFileError(f"{path}: not a floodrl fleet policy (policy class or features "
                             "extractor is another; train it with `dvc repro train`)")
    kwargs: dict[str, Any] = {"features_extractor_class": LateFusionExtractor,
                              "features_extractor_kwargs": {"arch": _spec(
                                  stored.get("features_extractor_kwargs"), path)}}
    for key, value in stored.items():
        if key.startswith(":") or key in kwargs:
            continue
        if isinstance(value, str):  # a pickled object SB3 printed: we do not rebuild those
            raise ModelFileError(f"{path}: policy_kwargs {key} = {value[:80]} is not supported")
        kwargs[key] = value
    return kwargs


def load_agent(path: Path, env: Any, device: str = "cpu") -> LoadedAgent:
    """Load a trained PPO agent for the environment ``env`` without unpickling anything.

    The weights come from the zip's ``policy.pth`` (``torch.load(weights_only=True)``); the
    :class:`~floodrl.policy.FleetPolicy` is rebuilt from the JSON values of its ``data``
    member (network spec, ``net_arch``) and the spaces of ``env``, which must be those the model
    was trained for. The base64 pickles SB3 keeps in ``data`` are never decoded. As ``PPO.load``
    does, the global RNGs are seeded with the model's ``seed`` before the network is built, so
    the loaded agent acts exactly as ``PPO.load``'s would, sampled actions included.

    Args:
        path: The SB3 zip (``models/agent.zip``).
        env: The environment (or a probe of it) the agent will fly: its ``observation_space``
            and ``action_space``.
        device: Torch device of the policy.

    Returns:
        The agent, with SB3's ``predict``.

    Raises:
        ModelFileError: If the file does not exist, is not an SB3 PPO zip of a floodrl fleet
            policy, or was trained for other spaces.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: model file not found (run `dvc repro train`)")
    if not zipfile.is_zipfile(path):
        raise ModelFileError(f"{path}: corrupt model file (not an SB3 zip archive)")
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data").decode("utf-8"))
            weights = archive.read("policy.pth")
        state = th.load(io.BytesIO(weights), map_location=device, weights_only=True)
        if not isinstance(data, dict) or not isinstance(state, dict):
            raise ValueError("data or policy.pth is not a mapping")
    except Exception as error:
        raise ModelFileError(f"{path}: corrupt model file ({_first_line(error)})") from None
    kwargs = _policy_kwargs(data, path)
    # A residual policy over a planner reads the planner's advice beside the observation.
    space = hint_space(env.observation_space) if kwargs.get("hint_logit") else env.observation_space
    _check_space(data, "observation_space", space, path)
    _check_space(data, "action_space", env.action_space, path)
    seed = data.get("seed")
    if isinstance(seed, int) and not isinstance(seed, bool):
        set_random_seed(seed, using_cuda=th.device(device).type == "cuda")
    try:
        policy = FleetPolicy(space, env.action_space, _no_learning,
                             use_sde=bool(data.get("use_sde", False)), **kwargs)
        policy = policy.to(device)
        policy.load_state_dict(state)
    except Exception as error:
        raise ModelFileError(f"{path}: model weights do not fit its network "
                             f"({_first_line(error)})") from None
    policy.set_training_mode(False)
    return LoadedAgent(policy)


def _no_learning(progress_remaining: float) -> float:
    """The learning-rate schedule of a policy that is only evaluated."""
    return 0.0


def check_agent_space(agent: Any, env: Any, path: Path | str = "model") -> None:
    """Refuse an agent trained on another observation or action layout (e.g. fleet size).

    Raises:
        ModelFileError: Naming the mismatching space.
    """
    for name in ("observation_space", "action_space"):
        mine, theirs = getattr(agent, name), getattr(env, name)
        if mine != theirs:
            raise ModelFileError(f"{path}: model was trained for {name} {mine}, "
                                 f"the environment has {theirs}")


def _stack(observations: Sequence[dict[str, NDArray[Any]]]) -> dict[str, NDArray[Any]]:
    return {key: np.stack([o[key] for o in observations]) for key in observations[0]}


def _metric(metrics: Mapping[str, Any], key: str) -> float:
    value = metrics.get(key, math.nan)
    return math.nan if value is None else float(value)


def run_episodes(
    tiles: Sequence[Tile],
    methods: Mapping[str, Predictor | MethodFactory],
    seeds: Sequence[int],
    *,
    fleet: Fleet,
    sensor: Sensor,
    observation: Observation,
    reward: Reward,
    spawn: Spawn,
    spawn_mode: str = "gaussian_formation",
    tile_classes: Mapping[str, str] | None = None,
    deterministic: bool = True,
    keep_trajectories: Sequence[tuple[str, int]] = (),
    progress: Callable[[int], None] | None = None,
) -> EpisodeTable:
    """Fly every method on every ``(tile, seed)``.

    Args:
        tiles: Tiles to evaluate on (e.g. the test split).
        methods: Name → controller with SB3's batched ``predict``, or a factory taking the
            bank of environments and returning one.
        seeds: Episode seeds; episode ``(tile, seed)`` is identical for every method.
        fleet, sensor, observation, reward, spawn: Environment sections.
        spawn_mode: ``gaussian_formation`` (test) or ``uniform_sector`` (train).
        tile_classes: ``tile_id → class`` (``important``/``empty``/``other``); missing = other.
        deterministic: Passed to ``predict``.
        keep_trajectories: ``(tile_id, seed)`` pairs whose ``(T + 1, N, 3)`` trajectories are
            kept for every method (for Fig. 6).
        progress: Called with the number of episodes finished after each tile and method.

    Returns:
        The episode table, rows ordered by tile, method, seed.

    Raises:
        ValueError: On an empty tile list, seed list or method mapping.
    """
    if not tiles or not seeds or not methods:
        raise ValueError("run_episodes: needs at least one tile, one seed and one method")
    classes = dict(tile_classes or {})
    bank = [FleetCoverageEnv(list(tiles), fleet=fleet, sensor=sensor, observation=observation,
                             reward=reward, spawn=spawn, spawn_mode=spawn_mode)
            for _ in seeds]
    keep = {(str(t), int(s)) for t, s in keep_trajectories}
    controllers: dict[str, Predictor] = {}
    for name, method in methods.items():
        controllers[name] = controller_for(method, bank)

    rows: list[dict[str, Any]] = []
    disc_curves: list[NDArray[np.float64]] = []
    cov_curves: list[NDArray[np.float64]] = []
    trajectories: dict[tuple[str, str, int], NDArray[np.float64]] = {}
    time_s: NDArray[np.float64] = np.zeros(0)
    for tile_index, tile in enumerate(tiles):
        for name, controller in controllers.items():
            obs = [env.reset(seed=int(seed), options={"tile_index": tile_index})[0]
                   for env, seed in zip(bank, seeds, strict=True)]
            done = np.zeros(len(bank), dtype=bool)
            returns = np.zeros(len(bank))
            final: list[dict[str, Any]] = [{} for _ in bank]
            episode_start = np.ones(len(bank), dtype=bool)
            state: Any = None
            while not done.all():
                actions, state = controller.predict(_stack(obs), state=state,
                                                    episode_start=episode_start,
                                                    deterministic=deterministic)
                episode_start = np.zeros(len(bank), dtype=bool)
                # Finished episodes keep their last observation in the batch.
                live = np.flatnonzero(~done).tolist()
                stepped = step_each(bank, [np.asarray(a) for a in actions], live)
                for i, (ob, rew, terminated, truncated, info) in zip(live, stepped, strict=True):
                    env = bank[i]
                    obs[i] = ob
                    returns[i] += float(rew)
                    if terminated or truncated:
                        done[i] = True
                        final[i] = info["metrics"]
                        key = (str(tile.tile_id), int(seeds[i]))
                        if key in keep:
                            trajectories[(name, *key)] = np.array(env.trajectory, dtype=float)
            for i, seed in enumerate(seeds):
                m = final[i]
                crashed = bool(m.get("crashed", False))
                rows.append({
                    "method": name, "tile_id": str(tile.tile_id),
                    "tile_class": classes.get(str(tile.tile_id), "other"), "seed": int(seed),
                    "coverage": _metric(m, "coverage"), "discovery": _metric(m, "discovery"),
                    "flood_discovery": _metric(m, "flood_discovery"),
                    "survival_steps": _metric(m, "survival_steps"), "crashed": crashed,
                    "crash_rate": float(crashed), "crash_cause": str(m.get("crash_cause") or ""),
                    "separation_mean_m": _metric(m, "separation_mean_m"),
                    "separation_min_m": _metric(m, "separation_min_m"),
                    "shield_rate": _metric(m, "shield_rate"),
                    "episode_return": float(returns[i]),
                })
                disc_curves.append(np.asarray(m.get("discovery_curve", [math.nan]), float))
                cov_curves.append(np.asarray(m.get("coverage_curve", [math.nan]), float))
                times = np.asarray(m.get("curve_time_s", []), float)
                if len(times) > len(time_s):
                    time_s = times
            if progress is not None:
                progress(len(seeds))
    discovery, coverage = _pad(disc_curves), _pad(cov_curves)
    if len(time_s) != discovery.shape[1]:
        step_s = fleet.dt_s * fleet.action_repeat
        time_s = np.arange(discovery.shape[1], dtype=np.float64) * step_s
    return EpisodeTable(rows=pd.DataFrame(rows, columns=list(EPISODE_COLUMNS)),
                        discovery_curves=discovery, coverage_curves=coverage,
                        curve_time_s=time_s, trajectories=trajectories)


def _pad(curves: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
    """Stack curves, holding each one's last value after an early end (a crash)."""
    length = max(len(c) for c in curves)
    out = np.full((len(curves), length), np.nan)
    for i, curve in enumerate(curves):
        out[i, :len(curve)] = curve
        if 0 < len(curve) < length:
            out[i, len(curve):] = curve[-1]
    return out
