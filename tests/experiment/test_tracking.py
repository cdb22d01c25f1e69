"""MLflow tracking helpers, into a temporary SQLite database."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
from stable_baselines3.common.logger import Logger

from floodrl.experiment.tracking import (
    DESCRIPTION,
    EXPERIMENT_TAGS,
    PIPELINE_RUN_ENV,
    MlflowWriter,
    _is_dvc,
    active_ref,
    flatten_metrics,
    flatten_params,
    log_history,
    log_metrics,
    log_pipeline_metrics,
    log_to_run,
    nested_run,
    null_run,
    pipeline_key,
    redact_uri,
    shared_run,
    stage_run,
    tracking_uri,
)
from floodrl.io import write_json_atomic


@pytest.fixture()
def tmp_tracking(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", "floodrl-test")
    return uri


def test_flatten_params() -> None:
    flat = flatten_params({"reward": {"crash": 500.0, "pixel": 1e-4}, "profile": "quick",
                           "profiles": {"quick": {}}, "list": [1, 2]})
    assert flat == {"reward.crash": "500.0", "reward.pixel": "0.0001", "profile": "quick",
                    "profiles.quick": "{}", "list": "[1, 2]"}


def test_tracking_uri_defaults_to_the_repo_sqlite(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert tracking_uri(tmp_path) == f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert tracking_uri(tmp_path) == "http://127.0.0.1:5000"


def test_redact_uri() -> None:
    assert redact_uri("postgresql://me:secret@db:5432/x") == "postgresql://me:***@db:5432/x"
    assert redact_uri("sqlite:///mlflow.db") == "sqlite:///mlflow.db"


def test_stage_run_logs_params_tags_metrics_and_records_the_run(
        tmp_path: Path, tmp_tracking: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DVC_EXP_NAME", "exp-abc")
    monkeypatch.setenv("DVC_EXP_BASELINE_REV", "0123abcd")
    record = tmp_path / "reports" / "mlflow" / "train.json"
    with stage_run("train", {"reward": {"crash": 300.0}}, tmp_path, "synthetic",
                   record=record) as run:
        logger = Logger(None, [MlflowWriter()])
        for step in (10, 20):
            logger.record("train/value_loss", 1.0 / step)
            logger.record("rollout/ep_rew_mean", float(step))
            logger.record("note", "text values are skipped")
            logger.dump(step)
        log_metrics({"final": 0.5, "undefined": math.nan})
        run_id = run.info.run_id
    saved = json.loads(record.read_text())
    assert saved["stage"] == "train" and saved["run_id"] == run_id
    assert saved["tracking_uri"] == "sqlite:///mlflow.db"  # the store inside the root, relative
    client = mlflow.MlflowClient(tracking_uri=tmp_tracking)
    got = client.get_run(run_id)
    assert got.data.params["reward.crash"] == "300.0"
    assert got.data.tags["stage"] == "train"
    assert got.data.tags["scenario"] == "synthetic"
    assert got.data.tags["dvc_exp_name"] == "exp-abc"
    assert got.data.tags["dvc_exp_baseline_rev"] == "0123abcd"
    assert got.data.metrics["final"] == 0.5
    assert "undefined" not in got.data.metrics
    history = client.get_metric_history(run_id, "train/value_loss")
    assert [m.step for m in history] == [10, 20]
    assert got.info.status == "FINISHED"
    assert client.get_experiment(saved["experiment_id"]).name == "floodrl-test"


def test_failed_stage_records_no_run(tmp_path: Path, tmp_tracking: str) -> None:
    record = tmp_path / "run.json"
    with pytest.raises(RuntimeError), stage_run("evaluate", {}, tmp_path, "synthetic",
                                                record=record):
        raise RuntimeError("boom")
    assert not record.exists()


def test_log_metrics_without_a_run_does_nothing(tmp_tracking: str) -> None:
    assert mlflow.active_run() is None
    log_metrics({"x": 1.0})
    assert mlflow.active_run() is None


def test_write_json_atomic_writes_nan_as_null(tmp_path: Path) -> None:
    path = tmp_path / "a" / "m.json"
    write_json_atomic(path, {"x": math.nan, "y": [1.0, math.inf]})
    assert json.loads(path.read_text()) == {"x": None, "y": [1.0, None]}
    assert list(path.parent.iterdir()) == [path]


class _Registry:
    def __init__(self) -> None:
        self.run_id: str | None = None

    def published(self) -> str | None:
        return self.run_id

    def publish(self, run_id: str) -> None:
        self.run_id = run_id


def test_shared_run_is_created_once_and_hosts_nested_runs(tmp_path: Path,
                                                         tmp_tracking: str) -> None:
    registry = _Registry()
    first = shared_run("hpo", {"hpo": {"n_trials": 3}}, tmp_path, "synthetic", registry,
                       {"optuna_study": "s"}, settle_s=0.0)
    again = shared_run("hpo", {}, tmp_path, "synthetic", registry, {}, settle_s=0.0)
    assert again == first and registry.run_id == first.run_id
    with nested_run(first, "trial-0", {"stage": "hpo-trial"}) as run:
        run.log_params({"trial_number": 0})
        run.log_metrics({"objective/discovery": 0.5, "undefined": math.nan})
    with null_run() as untracked:
        assert untracked.run_id is None
        untracked.log_metrics({"x": 1.0})  # logs nothing, opens nothing
        assert mlflow.active_run() is None
    log_to_run(first.run_id, {"front_size": 2.0}, [tmp_path / "missing.csv"], "hpo")
    client = mlflow.MlflowClient(tracking_uri=tmp_tracking)
    nested = client.get_run(str(run.run_id))
    assert nested.data.tags["mlflow.parentRunId"] == first.run_id
    assert nested.data.params["trial_number"] == "0"
    assert nested.data.metrics == {"objective/discovery": 0.5}
    parent = client.get_run(first.run_id)
    assert parent.data.metrics["front_size"] == 2.0
    assert parent.data.tags["optuna_study"] == "s" and parent.data.tags["stage"] == "hpo"


def test_the_experiment_is_a_model_training_experiment_with_a_description(
        tmp_path: Path, tmp_tracking: str) -> None:
    client = mlflow.MlflowClient(tracking_uri=tmp_tracking)
    old = client.create_experiment("floodrl-test")  # made before the tags were set
    with stage_run("train", {}, tmp_path, "synthetic") as run:
        assert run.info.experiment_id == old
    tags = client.get_experiment(old).tags
    assert tags["mlflow.experimentKind"] == "custom_model_development"
    assert tags["mlflow.note.content"] == DESCRIPTION
    with stage_run("train", {}, tmp_path, "synthetic", experiment="fresh") as run:
        fresh = client.get_experiment(run.info.experiment_id).tags
    assert {k: fresh.get(k) for k in EXPERIMENT_TAGS} == EXPERIMENT_TAGS


def test_the_stages_of_a_pipeline_run_nest_under_one_parent(
        tmp_path: Path, tmp_tracking: str, monkeypatch: pytest.MonkeyPatch) -> None:
    client = mlflow.MlflowClient(tracking_uri=tmp_tracking)
    monkeypatch.setenv("DVC_EXP_NAME", "exp-abc")
    monkeypatch.setenv(PIPELINE_RUN_ENV, "run-1")
    record = tmp_path / "train.json"
    with stage_run("train", {"reward": {"crash": 300.0}}, tmp_path, "synthetic", record=record):
        pass
    with stage_run("evaluate", {"reward": {"crash": 300.0}, "evaluate": {"n_seeds": 2}},
                   tmp_path, "synthetic") as evaluate:
        parent_id = evaluate.data.tags["mlflow.parentRunId"]
        assert client.get_run(parent_id).info.status == "RUNNING"
        log_pipeline_metrics({"gain.agent_vs_lawnmower.discovery": 0.1})
        with nested_run(active_ref(), "agent", {"method": "agent"}) as method:
            method.log_metrics({"discovery": 0.8})
    assert json.loads(record.read_text())["parent_run_id"] == parent_id
    parent = client.get_run(parent_id)
    assert parent.info.run_name == "exp-abc" and parent.info.status == "FINISHED"
    assert parent.data.tags["stage"] == "pipeline"
    assert parent.data.tags["dvc_exp_name"] == "exp-abc"
    assert parent.data.params == {"reward.crash": "300.0", "evaluate.n_seeds": "2"}
    assert parent.data.metrics == {"gain.agent_vs_lawnmower.discovery": 0.1}
    assert client.get_run(evaluate.info.run_id).data.metrics == {
        "gain.agent_vs_lawnmower.discovery": 0.1}
    children = client.search_runs([parent.info.experiment_id],
                                  f"tags.`mlflow.parentRunId` = '{parent_id}'")
    assert sorted(r.info.run_name for r in children) == ["evaluate", "train"]
    grandchild = client.search_runs([parent.info.experiment_id], "tags.method = 'agent'")[0]
    assert grandchild.data.tags["mlflow.parentRunId"] == evaluate.info.run_id
    # Another pipeline run gets its own parent; a failed stage marks it failed.
    monkeypatch.setenv(PIPELINE_RUN_ENV, "run-2")
    with pytest.raises(RuntimeError), stage_run("train", {}, tmp_path, "synthetic") as failed:
        raise RuntimeError("boom")
    other = client.get_run(client.get_run(failed.info.run_id).data.tags["mlflow.parentRunId"])
    assert other.info.run_id != parent_id and other.info.status == "FAILED"


def test_a_stage_outside_a_pipeline_has_no_parent(tmp_path: Path, tmp_tracking: str,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PIPELINE_RUN_ENV, raising=False)
    assert pipeline_key() is None  # pytest does not run under dvc
    with stage_run("train", {}, tmp_path, "synthetic") as run:
        assert "mlflow.parentRunId" not in run.data.tags


def test_the_pipeline_key_is_the_dvc_process_above(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    if not Path("/proc/self/stat").is_file():
        pytest.skip("no /proc: the key comes from $FLOODRL_PIPELINE_RUN only")
    monkeypatch.delenv(PIPELINE_RUN_ENV, raising=False)
    probe = "from floodrl.experiment.tracking import pipeline_key; print(pipeline_key())"
    fake_dvc = tmp_path / "dvc"  # runs two "stages", as `dvc repro` runs its commands
    fake_dvc.write_text(f"#!/bin/sh\n'{sys.executable}' -c '{probe}'\n"
                        f"sh -c \"'{sys.executable}' -c '{probe}'\"\n")
    fake_dvc.chmod(0o755)

    def stages() -> list[str]:
        done = subprocess.run([str(fake_dvc)], capture_output=True, text=True, check=True)
        return done.stdout.split()

    first, second = stages(), stages()
    assert len(set(first)) == 1 and first[0] != "None"
    assert set(first) != set(second)
    assert _is_dvc(["/x/.venv/bin/python", "/x/.venv/bin/dvc", "repro"])
    assert _is_dvc(["python3", "-m", "dvc", "exp", "run"])
    assert not _is_dvc(["python", "-m", "pipeline.train"])


def test_log_history_logs_each_row_at_its_step(tmp_path: Path, tmp_tracking: str) -> None:
    with stage_run("train", {}, tmp_path, "synthetic") as run:
        log_history([{"step": 0.0, "discovery": 0.1}, {"step": 64.0, "discovery": 0.3,
                                                        "coverage": math.nan}], "val/")
    client = mlflow.MlflowClient(tracking_uri=tmp_tracking)
    history = client.get_metric_history(run.info.run_id, "val/discovery")
    assert [(m.step, m.value) for m in history] == [(0, 0.1), (64, 0.3)]
    assert "val/step" not in client.get_run(run.info.run_id).data.metrics


def test_flatten_metrics_keeps_finite_numbers() -> None:
    headline = {"gain": {"agent_vs_lawnmower": {"discovery": 0.15, "discovery_ci95": None}},
                "best_baseline": {"method": "greedy_planner", "coverage": 0.7, "ok": True}}
    assert flatten_metrics(headline) == {"gain.agent_vs_lawnmower.discovery": 0.15,
                                         "best_baseline.coverage": 0.7}


def test_committed_run_records_name_the_store_relative_to_the_root() -> None:
    """A record kept in Git points at the clone's own store, wherever the clone lies."""
    repo = Path(__file__).resolve().parents[2]
    records = sorted((repo / "reports").glob("*/mlflow.json")) + sorted(
        (repo / "reports" / "mlflow").glob("*.json"))
    assert records
    for path in records:
        saved = json.loads(path.read_text())
        for key in ("tracking_uri", "storage"):
            if key in saved:
                assert saved[key].startswith("sqlite:///"), (path, saved[key])
                assert not saved[key].startswith("sqlite:////"), (path, saved[key])
