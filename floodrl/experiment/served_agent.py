"""The trained agent as an MLflow ``pyfunc`` model, registered as ``floodrl-agent``.

:func:`log_agent_model` packs ``models/agent.zip`` with a JSON record of the spaces it flies
(``spaces.json``) into a folder and logs it, through :mod:`floodrl.experiment.tracking`, as a
``pyfunc`` model of the loader-module flavour, with a real observation of a validation tile as
its input example and the signature inferred from it; the version is registered in the model
registry. ``mlflow.pyfunc.load_model("models:/floodrl-agent/latest")`` then calls
:func:`_load_pyfunc` of this module, which rebuilds the spaces from the JSON record and reads the
weights with :func:`floodrl.experiment.rollout.load_agent`: nothing is unpickled, neither an
MLflow wrapper (no ``python_model.pkl``) nor SB3's objects.

The model's input is a batch of observations ``{"image": uint8 (B, C·N, P, P), "vector":
float32 (B, 4N)}`` (the environment's, :class:`floodrl.sim.env.FleetCoverageEnv`); its output
the deterministic actions, int64 ``(B, N)`` in {0, 1, 2} (left, straight, right per drone). A
residual policy over the greedy planner (``policy.hint_logit``) also takes ``hint``, uint8 ``(B,
3N)``: the planner's advice, which the caller computes with its own planner
(:mod:`floodrl.experiment.planner_hint`); its input example advises straight flight.

MLflow itself is reached only through :mod:`~floodrl.experiment.tracking`.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from floodrl.config import Params
from floodrl.experiment.methods import probe_env
from floodrl.experiment.planner_hint import HINT_KEY, one_hot
from floodrl.experiment.rollout import ModelFileError, load_agent
from floodrl.experiment.tracking import log_pyfunc_model, run_tags
from floodrl.tile import Tile

REGISTERED_NAME = "floodrl-agent"
MODEL_NAME = "agent"
AGENT_FILE = "agent.zip"
SPACES_FILE = "spaces.json"
# What a loaded model imports (floodrl itself is the repository, installed with `pip install -e`).
REQUIREMENTS = ("numpy", "torch", "stable-baselines3", "gymnasium", "numba", "pydantic")


def space_record(space: spaces.Space[Any]) -> dict[str, Any]:
    """A JSON record of a ``Dict`` of ``Box`` es or a ``MultiDiscrete`` space (bounds in full).

    Raises:
        ValueError: For another kind of space.
    """
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_record(v) for k, v in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {"type": "Box", "shape": list(space.shape), "dtype": str(space.dtype),
                "low": space.low.tolist(), "high": space.high.tolist()}
    if isinstance(space, spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist(), "dtype": str(space.dtype)}
    raise ValueError(f"space {space}: only Dict, Box and MultiDiscrete are recorded")


def space_from_record(record: Mapping[str, Any]) -> spaces.Space[Any]:
    """The space :func:`space_record` recorded.

    Raises:
        ValueError: If ``record`` is not such a record.
    """
    kind = record.get("type")
    if kind == "Dict":
        return spaces.Dict({str(k): space_from_record(v) for k, v in record["spaces"].items()})
    if kind == "Box":
        dtype = np.dtype(record["dtype"])
        return spaces.Box(np.array(record["low"], dtype), np.array(record["high"], dtype),
                          tuple(record["shape"]), dtype)
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(np.array(record["nvec"]), dtype=np.dtype(record["dtype"]))
    raise ValueError(f"not a space record: type {kind!r}")


class _Spaces:
    """The spaces :func:`~floodrl.experiment.rollout.load_agent` checks the model against."""

    def __init__(self, record: Mapping[str, Any]) -> None:
        self.observation_space = space_from_record(record["observation_space"])
        self.action_space = space_from_record(record["action_space"])


class ServedAgent:
    """The loaded ``pyfunc`` model: deterministic actions for a batch of observations."""

    def __init__(self, folder: Path) -> None:
        """Read ``folder`` (``agent.zip`` and ``spaces.json``, as :func:`package` writes).

        Raises:
            ModelFileError: If a file is missing or the weights do not fit the spaces.
        """
        record_path = folder / SPACES_FILE
        try:
            record = json.loads(record_path.read_text())
            probe = _Spaces(record)
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise ModelFileError(f"{record_path}: unreadable space record ({error})") from None
        self.agent = load_agent(folder / AGENT_FILE, probe)
        self.keys = tuple(self.agent.observation_space.spaces)  # type: ignore[attr-defined]

    def predict(self, model_input: Mapping[str, NDArray[Any]],
                params: Mapping[str, Any] | None = None) -> NDArray[np.int64]:
        """Actions ``(B, N)`` int64 for observations ``{"image": (B, C·N, P, P) uint8,
        "vector": (B, 4N) float32}`` (and ``"hint": (B, 3N) uint8`` for a residual policy;
        ``params`` unused)."""
        batch = {key: np.asarray(model_input[key]) for key in self.keys}
        actions, _ = self.agent.predict(batch, deterministic=True)
        return np.asarray(actions, dtype=np.int64)


def _load_pyfunc(data_path: str) -> ServedAgent:
    """MLflow's entry point: the model in ``data_path`` (the folder :func:`package` wrote)."""
    return ServedAgent(Path(data_path))


def package(model_path: Path, env: Any, folder: Path) -> None:
    """Write the model folder: a copy of the SB3 zip and the record of ``env``'s spaces.

    Args:
        model_path: ``models/agent.zip``.
        env: The environment the agent flies (its ``observation_space``, ``action_space``).
        folder: An existing, empty folder.
    """
    shutil.copyfile(model_path, folder / AGENT_FILE)
    (folder / SPACES_FILE).write_text(json.dumps({
        "observation_space": space_record(env.observation_space),
        "action_space": space_record(env.action_space)}))


def _requirements(names: Sequence[str]) -> list[str]:
    """``name==version`` of the installed ``names`` (a name not installed is left unpinned)."""
    pinned = []
    for name in names:
        try:
            pinned.append(f"{name}=={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            pinned.append(name)
    return pinned


def log_agent_model(model_path: Path, params: Params, tiles: Sequence[Tile],
                    root: Path) -> str:
    """Log the agent as a ``pyfunc`` model of the active run and register a new version of
    :data:`REGISTERED_NAME`.

    Args:
        model_path: The SB3 zip (the train stage's kept agent).
        params: All parameters (the environment sections build the probe env).
        tiles: Tiles the agent flies; the first one's reset with seed 0 is the input example.
        root: Repository root (the version's ``git_commit`` tag).

    Returns:
        ``models:/floodrl-agent/<version>``.
    """
    env = probe_env(params, tiles)
    observation, _ = env.reset(seed=0)
    example = {key: np.asarray(value)[None] for key, value in observation.items()}
    with tempfile.TemporaryDirectory(prefix="floodrl-agent-") as tmp:
        folder = Path(tmp)
        package(model_path, env, folder)
        served = ServedAgent(folder)
        if HINT_KEY in served.keys:
            example[HINT_KEY] = one_hot(np.ones((1, params.fleet.n_drones), np.int64))
        output = served.predict(example)
        tags = {k: v for k, v in run_tags("train", params.data.scenario, root).items()
                if not k.startswith("mlflow.")}
        tags["arch"] = params.policy.arch
        return log_pyfunc_model(MODEL_NAME, folder, __name__, example, output, REGISTERED_NAME,
                                _requirements(REQUIREMENTS), tags)
