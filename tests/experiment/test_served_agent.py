"""The agent as a registered MLflow pyfunc model: loads from the registry, acts as load_agent."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import mlflow
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import PPO

from floodrl.config import Params
from floodrl.experiment.methods import probe_env
from floodrl.experiment.rollout import ModelFileError, load_agent
from floodrl.experiment.served_agent import (
    REGISTERED_NAME,
    ServedAgent,
    log_agent_model,
    package,
    space_from_record,
    space_record,
)
from floodrl.experiment.tracking import (
    ROOT_TAG,
    log_artifacts,
    open_store,
    resolve_record_uri,
    stage_run,
)
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim.fixtures import make_tile
from floodrl.sim.vec_env import BatchedFleetVecEnv
from floodrl.tile import Tile

TILE_PX = 300


def _params() -> Params:
    params = Params()
    return dataclasses.replace(params, fleet=dataclasses.replace(params.fleet, horizon_s=12.0))


@pytest.fixture(scope="module")
def tiles() -> list[Tile]:
    return [make_tile("village", TILE_PX, 5), make_tile("empty", TILE_PX, 6)]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory, tiles: list[Tile]) -> Path:
    """A tiny PPO agent after one update."""
    venv = BatchedFleetVecEnv(tiles, 2, fleet=_params().fleet, seed=0)
    model = PPO(FleetPolicy, venv, n_steps=8, batch_size=16, n_epochs=2, seed=3,
                policy_kwargs=policy_kwargs("fast"), device="cpu")
    model.learn(16)
    path = tmp_path_factory.mktemp("agent") / "agent.zip"
    model.save(path)
    return path


def _observations(tiles: list[Tile], n: int = 4) -> dict[str, np.ndarray]:
    env = probe_env(_params(), tiles)
    obs = [env.reset(seed=s, options={"tile_index": 0})[0] for s in range(n)]
    return {key: np.stack([o[key] for o in obs]) for key in obs[0]}


def test_space_records_round_trip(tiles: list[Tile]) -> None:
    env = probe_env(_params(), tiles)
    for space in (env.observation_space, env.action_space):
        back = space_from_record(space_record(space))
        assert back == space and str(back) == str(space)
    with pytest.raises(ValueError, match="only Dict, Box and MultiDiscrete"):
        space_record(spaces.Discrete(3))


def test_served_agent_acts_as_load_agent(trained: Path, tiles: list[Tile],
                                         tmp_path: Path) -> None:
    env = probe_env(_params(), tiles)
    package(trained, env, tmp_path)
    obs = _observations(tiles)
    expected, _ = load_agent(trained, env).predict(obs, deterministic=True)
    got = ServedAgent(tmp_path).predict(obs)
    assert got.dtype == np.int64 and got.shape == (4, _params().fleet.n_drones)
    np.testing.assert_array_equal(got, expected)
    (tmp_path / "spaces.json").write_text("{}")
    with pytest.raises(ModelFileError, match="spaces.json: unreadable space record"):
        ServedAgent(tmp_path)


def test_registered_model_loads_from_the_registry_and_predicts(
        trained: Path, tiles: list[Tile], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", "floodrl-test")
    params = _params()
    with stage_run("train", {}, tmp_path, "synthetic"):
        first = log_agent_model(trained, params, tiles, tmp_path)
    with stage_run("train", {}, tmp_path, "synthetic"):
        second = log_agent_model(trained, params, tiles, tmp_path)
    assert (first, second) == (f"models:/{REGISTERED_NAME}/1", f"models:/{REGISTERED_NAME}/2")
    model = mlflow.pyfunc.load_model(f"models:/{REGISTERED_NAME}/latest")
    assert model.metadata.get_input_schema().input_names() == ["image", "vector"]
    obs = _observations(tiles)  # observations the model never saw (the example is seed 0)
    expected, _ = load_agent(trained, probe_env(params, tiles)).predict(obs, deterministic=True)
    np.testing.assert_array_equal(model.predict(obs), expected)
    example = model.input_example
    assert example is not None and set(example) == {"image", "vector"}
    assert example["image"].shape[0] == 1 and example["image"].dtype == np.uint8
    client = mlflow.MlflowClient(tracking_uri=uri)
    version = client.get_model_version(REGISTERED_NAME, "2")
    assert version.tags["stage"] == "train" and version.tags["arch"] == "fast"
    assert "fleet policy" in client.get_registered_model(REGISTERED_NAME).description


def _under(uri: str, root: Path) -> bool:
    path = Path(uri.removeprefix("file://"))
    return path.is_relative_to(root.resolve())


def test_a_copied_repository_reads_and_writes_only_its_own_store(
        trained: Path, tiles: list[Tile], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Runs, an artifact and a registered model logged in A; A copied to B and deleted: from B
    every stored location is under B, the old artifact and the model load, new runs log to B."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
    a, b = tmp_path / "A", tmp_path / "B"
    a.mkdir()
    (a / "note.txt").write_text("from A")
    record = a / "reports" / "mlflow" / "train.json"
    with stage_run("train", {}, a, "synthetic", record=record, experiment="floodrl-test"):
        log_artifacts([a / "note.txt"])
        log_agent_model(trained, _params(), tiles, a)
    saved = json.loads(record.read_text())
    assert saved["tracking_uri"] == "sqlite:///mlflow.db"  # relative to the root
    shutil.copytree(a, b)
    shutil.rmtree(a)

    uri = open_store(b)
    assert uri == resolve_record_uri(saved["tracking_uri"], b)
    assert uri == f"sqlite:///{b.resolve()}/mlflow.db"
    client = mlflow.MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment(saved["experiment_id"])
    assert _under(experiment.artifact_location, b), experiment.artifact_location
    assert experiment.tags[ROOT_TAG] == b.resolve().as_uri()
    old_run = client.get_run(saved["run_id"])
    assert _under(old_run.info.artifact_uri, b), old_run.info.artifact_uri
    assert Path(client.download_artifacts(old_run.info.run_id, "note.txt",
                                          str(tmp_path / "got"))).read_text() == "from A"
    download = client.get_model_version_download_uri(REGISTERED_NAME, "1")
    assert _under(download, b), download
    model = mlflow.pyfunc.load_model(f"models:/{REGISTERED_NAME}/latest")
    obs = _observations(tiles)
    expected, _ = load_agent(trained, probe_env(_params(), tiles)).predict(obs, deterministic=True)
    np.testing.assert_array_equal(model.predict(obs), expected)

    (b / "new.txt").write_text("from B")
    with stage_run("evaluate", {}, b, "synthetic", experiment="floodrl-test") as run:
        log_artifacts([b / "new.txt"])
    new_uri = client.get_run(run.info.run_id).info.artifact_uri
    assert _under(new_uri, b) and (Path(new_uri.removeprefix("file://")) / "new.txt").is_file()
    assert not a.exists()
