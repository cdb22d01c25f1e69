"""The multi-objective search: space, rejection, storage, front, workers, selection, MLflow."""

from __future__ import annotations

import errno
import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import optuna
import pandas as pd
import pytest
import sqlalchemy
import yaml
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState

from floodrl import paths
from floodrl.config import (
    ConfigError,
    Hpo,
    Params,
    SearchDim,
    load_params,
    params_from_dict,
    replace,
)
from floodrl.experiment import hpo as H
from floodrl.experiment import hpo_report as R
from floodrl.experiment import hpo_select
from floodrl.experiment import hpo_study as S
from floodrl.experiment.hpo_objective import TrainAndValidate
from floodrl.experiment.hpo_space import (
    apply_config,
    order_violation,
    param_name,
    suggest,
)
from floodrl.experiment.tracking import redact_uri
from floodrl.geo.tiles import TileSet, write_zarr
from floodrl.sim.fixtures import make_tile
from floodrl.tile import LAYERS
from tests.conftest import hidden_entries, output_files

REPO = Path(__file__).resolve().parents[2]
TABLE1 = {
    "ppo": {"learning_rate": SearchDim(low=1e-5, high=5e-4, log=True),
            "ent_coef": SearchDim(low=1e-6, high=0.02, log=True)},
    "reward": {"pixel": SearchDim(low=1e-5, high=5e-4, log=True),
               "flood": SearchDim(low=0.005, high=0.10, step=0.005),
               "damaged": SearchDim(low=0.01, high=0.20, step=0.005),
               "destroyed": SearchDim(low=0.005, high=0.20, step=0.005, above="damaged"),
               "survival": SearchDim(low=0.0, high=0.10, step=0.005),
               "crash": SearchDim(low=50.0, high=500.0, step=25.0),
               "time": SearchDim(low=0.001, high=0.02, log=True),
               "completion": SearchDim(value=50.0)},
}
ORDER = ["flood", "damaged", "destroyed"]


def _hpo(**changes: Any) -> Hpo:
    base = Hpo(space=TABLE1, order=ORDER, heartbeat_interval_s=1, grace_period_s=2,
               n_startup_trials=2)
    return replace(base, **changes)


# --- Search space and config ----------------------------------------------------------------


def test_repo_params_declare_table1() -> None:
    params = load_params(REPO / "params.yaml")
    space = params.hpo.space
    assert space["ppo"]["learning_rate"] == SearchDim(low=1e-5, high=5e-4, log=True)
    assert space["reward"]["crash"] == SearchDim(low=50.0, high=500.0, step=25.0)
    assert space["reward"]["completion"].value == 50.0
    assert space["reward"]["destroyed"].above == "damaged"
    assert params.hpo.order == ORDER


def test_samples_stay_in_table1_and_order_is_enforced() -> None:
    hpo, params = _hpo(), Params()
    study = optuna.create_study(directions=["maximize"] * 3,
                                sampler=optuna.samplers.RandomSampler(seed=0))
    rejected = 0
    for _ in range(300):
        trial = study.ask()
        config = suggest(trial, hpo, params)
        r = config["reward"]
        assert 1e-5 <= config["ppo"]["learning_rate"] <= 5e-4
        assert 0.005 <= r["flood"] <= 0.10 and 50 <= r["crash"] <= 500
        assert r["crash"] % 25 == 0 and round(r["flood"] / 0.005, 9) % 1 == 0
        assert r["completion"] == 50.0
        increment = trial.params["reward.destroyed_minus_damaged"]
        assert r["destroyed"] == pytest.approx(r["damaged"] + increment)
        violated = order_violation(config, hpo, params) > 0
        assert violated == (not r["flood"] < r["damaged"] < r["destroyed"])
        if violated:
            rejected += 1
        else:
            assert apply_config(params, config).reward.destroyed == r["destroyed"]
        study.tell(trial, [0.0, 0.0, 0.0])
    assert 0 < rejected < 150  # flood >= damaged happens in about a fifth of the box
    assert param_name("reward", "destroyed", TABLE1["reward"]["destroyed"]) == \
        "reward.destroyed_minus_damaged"


@pytest.mark.parametrize(("section", "message"), [
    ({"space": {"policy": {"arch": {"value": 1}}}}, "unknown section"),
    ({"space": {"reward": {"flud": {"low": 0, "high": 1}}}}, "unknown reward parameter"),
    ({"space": {"reward": {"flood": {"low": 0.2, "high": 0.1}}}}, "low 0.2 > high 0.1"),
    ({"space": {"reward": {"flood": {"low": 0.0, "high": 0.1, "log": True}}}}, "log sampling"),
    ({"space": {"reward": {"crash": {"low": -50, "high": 500}}}}, "reward weights are >= 0"),
    ({"space": {"reward": {"destroyed": {"low": 0, "high": 1, "above": "damaged"}}}},
     "increment"),
    ({"space": {"ppo": {"n_steps": {"low": 16.5, "high": 64}}}}, "integer"),
    ({"order": ["flood", "bogus"]}, "hpo.order.bogus"),
    ({"space": {"reward": {"flood": {"low": 0.5, "high": 0.6},
                           "damaged": {"low": 0.1, "high": 0.2}}},
      "order": ["flood", "damaged"]}, "can never be below"),
    ({"timesteps": 0}, "hpo.timesteps: must be >= 1"),
    ({"heartbeat_interval_s": 10, "grace_period_s": 5}, "grace_period_s"),
])
def test_bad_hpo_params_name_the_key(section: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        params_from_dict({"hpo": section})


def test_storage_urls(tmp_path: Path) -> None:
    hpo = _hpo()
    assert S.storage_url(hpo, tmp_path) == f"sqlite:///{tmp_path.resolve()}/hpo/optuna.db"
    rel = S.storage_url(_hpo(storage="sqlite:///x/s.db"), tmp_path)
    assert rel == f"sqlite:///{tmp_path.resolve()}/x/s.db"
    assert redact_uri("postgresql://u:secret@127.0.0.1:5/db") == "postgresql://u:***@127.0.0.1:5/db"
    assert S.sqlalchemy_url("postgresql://u:p@h/db").startswith("postgresql+")
    with pytest.raises(S.HpoError, match="expected sqlite"):
        S.make_storage("nonsense", hpo)
    journal = S.make_storage(str(tmp_path / "j.log"), hpo)
    assert isinstance(journal, optuna.storages.JournalStorage)
    with pytest.raises(S.HpoError, match=r"^--storage postgresql\+psycopg2://u:\*\*\*@127.0.0.1:1/db:"
                       r" cannot open the study database \(.*\)$"):
        S.make_storage("postgresql://u:secret@127.0.0.1:1/db", hpo)  # nothing listens on port 1


# --- The study machinery with a cheap stand-in objective ------------------------------------


def _fake_objective(calls: list[Params]) -> TrainAndValidate:
    """Objectives as smooth functions of the sampled weights (no training)."""
    def run(params: Params, work_dir: Path) -> Mapping[str, float]:
        calls.append(params)
        work_dir.mkdir(parents=True, exist_ok=True)
        r = params.reward
        return {"discovery": r.damaged * 4, "coverage": 1 - r.flood * 5,
                "survival_steps": 56 - r.crash / 100, "crash_rate": 0.0}
    return run


@pytest.mark.slow
def test_search_rejects_out_of_order_samples_and_writes_the_front(tmp_path: Path) -> None:
    calls: list[Params] = []
    params = Params()
    hpo = _hpo(n_trials=8, timesteps=300, eval_every_steps=100)
    study = H.run_search(params, tmp_path, hpo, _fake_objective(calls), "digest", track=False)
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(complete) == 8 == len(calls)
    for p in calls:  # every trained sample is ordered, with the trial budget
        assert p.reward.flood < p.reward.damaged < p.reward.destroyed
        assert p.train.total_timesteps == 300 and p.train.eval_every_steps == 100
    for trial in study.get_trials(states=(TrialState.PRUNED,)):
        assert trial.user_attrs[S.ATTR_REJECTED] and trial.constraints[S.CONSTRAINT] > 0
    front = R.write_study_reports(study, tmp_path)
    saved = pd.read_csv(tmp_path / paths.HPO_FRONT_CSV)
    assert sorted(saved["number"]) == sorted(t.number for t in study.best_trials)
    assert {"discovery", "coverage", "survival_steps", "reward.destroyed",
            "reward.destroyed_minus_damaged", "ppo.learning_rate"} <= set(saved.columns)
    _assert_non_dominated(front, complete)
    trials = pd.read_csv(tmp_path / paths.HPO_TRIALS_CSV)
    assert len(trials) == len(study.trials)
    # A re-run with the study complete does nothing; another configuration is refused.
    H.run_search(params, tmp_path, hpo, _fake_objective(calls), "digest", track=False)
    assert len(calls) == 8
    with pytest.raises(S.HpoError, match="another search configuration"):
        H.run_search(params, tmp_path, replace(hpo, timesteps=301),
                     _fake_objective(calls), "digest", track=False)


def _assert_non_dominated(front: pd.DataFrame, complete: list[Any]) -> None:
    """The front is exactly the non-dominated set of all completed trials."""
    values = {t.number: np.array(t.values) for t in complete}
    expected = {n for n, v in values.items()
                if not any(np.all(w >= v) and np.any(w > v) for w in values.values())}
    assert set(front["number"]) == expected


def test_rank_front_and_failing_trials_stop_the_worker(tmp_path: Path) -> None:
    def broken(params: Params, work_dir: Path) -> Mapping[str, float]:
        raise ValueError("diverged")

    with pytest.raises(S.HpoError, match="3 trials in a row failed.*diverged"):
        H.run_search(Params(), tmp_path, _hpo(n_trials=5), broken, "d", track=False)
    trials = [optuna.trial.create_trial(values=v, params={}, distributions={})
              for v in ([0.5, 0.6, 56], [0.7, 0.5, 40], [0.7, 0.55, 30], [0.1, 0.9, 56])]
    for number, trial in enumerate(trials):
        trial.number = number
    assert [t.number for t in R.rank_front(trials, 3)] == [2, 1, 0]


# --- Tiny tiles and a tiny repository -------------------------------------------------------


def _write_split(path: Path, tiles: list[Any], split: str) -> None:
    layers = {name: np.stack([getattr(t, name) for t in tiles]) for name in LAYERS}
    layers["dem_m"] = np.stack([t.dem_m for t in tiles]).astype(np.float32)
    damage = [int(np.count_nonzero(t.damage)) for t in tiles]
    table = pd.DataFrame({
        "tile_id": [f"{split}-{i}" for i in range(len(tiles))],
        "x_west": np.arange(len(tiles)) * 1000.0, "y_north": np.full(len(tiles), 1000.0),
        "class": ["important" if d else "empty" for d in damage], "split": [split] * len(tiles),
        "damage_px": np.array(damage, np.int64)})
    write_zarr(TileSet(layers=layers, table=table, crs="EPSG:25832", resolution_m=2.0), path)


TINY = {
    "policy": {"arch": "fast"},
    "ppo": {"n_steps": 32, "batch_size": 64, "n_epochs": 1},
    "train": {"total_timesteps": 256, "n_envs": 4, "eval_every_steps": 256, "eval_seeds": 1,
              "checkpoint_every_steps": 256, "progress_bar": False, "torch_threads": 1,
              "device": "cpu"},
    "evaluate": {"n_seeds": 2},
    "figures": {"dpi": 40},
}


def _tiny_repo(root: Path) -> Path:
    """``root`` made a repository with three tiny splits and a params.yaml sized for seconds."""
    tiles = root / "data" / "tiles"
    _write_split(tiles / "train.zarr", [make_tile("village", seed=s) for s in (1, 2)], "train")
    _write_split(tiles / "val.zarr", [make_tile("village", seed=3)], "val")
    _write_split(tiles / "test.zarr", [make_tile("village", seed=4), make_tile("empty", seed=5)],
                 "test")
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    for section, values in TINY.items():
        raw.setdefault(section, {}).update(values)
    raw["hpo"].update({"n_trials": 3, "timesteps": 256, "eval_every_steps": 256, "eval_seeds": 1,
                       "n_startup_trials": 2, "candidates": 2, "retrain_timesteps": 128,
                       "heartbeat_interval_s": 1, "grace_period_s": 3})
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    return root


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A repository root with three tiny splits (:func:`_tiny_repo`)."""
    return _tiny_repo(tmp_path_factory.mktemp("hporoot"))


@pytest.fixture(scope="module")
def mlflow_db(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A temporary MLflow database (schema created once, before any worker starts)."""
    folder = tmp_path_factory.mktemp("mlflow")
    uri = f"sqlite:///{folder / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MLFLOW_TRACKING_URI", uri)
        mlflow.set_tracking_uri(uri)
        mlflow.create_experiment("floodrl", artifact_location=(folder / "mlruns").as_uri())
        yield uri
        mlflow.set_tracking_uri("")


@pytest.mark.slow
def test_tiny_study_end_to_end(tiny_root: Path, mlflow_db: str) -> None:
    params = load_params(tiny_root / "params.yaml")
    hpo = replace(params.hpo, study=f"e2e-{uuid.uuid4().hex[:6]}")
    out = H.run_hpo(params, tiny_root, hpo)  # the Lawnmower by default
    front = pd.read_csv(tiny_root / paths.HPO_FRONT_CSV)
    assert len(front) >= 1 and set(S.OBJECTIVES) <= set(front.columns)
    assert (front["discovery"].between(0, 1)).all() and (front["survival_steps"] <= 57).all()
    assert (tiny_root / paths.HPO_FIG4).stat().st_size > 1000
    selection = out["selection"]
    assert len(selection["candidates"]) == min(2, len(front))
    assert selection["chosen"]["trial"] in set(front["number"])
    assert (tiny_root / paths.HPO_MODEL).is_file()
    episodes = pd.read_csv(tiny_root / paths.HPO_CANDIDATE_EPISODES)
    assert "lawnmower" in set(episodes["method"])
    assert len(episodes) == (len(selection["candidates"]) + 1) * 2 * 2  # methods × tiles × seeds
    # MLflow: one study run; every completed trial and candidate nested under it.
    client = MlflowClient(mlflow_db)
    experiment = client.get_experiment_by_name("floodrl")
    runs = client.search_runs([experiment.experiment_id],
                              filter_string=f"tags.optuna_study = '{hpo.study}'")
    parents = [r for r in runs if r.data.tags.get("stage") == "hpo"]
    assert len(parents) == 1
    parent = parents[0].info.run_id
    trials = [r for r in runs if r.data.tags.get("stage") == "hpo-trial"]
    assert len(trials) == 3
    for run in trials:
        assert run.data.tags["mlflow.parentRunId"] == parent
        assert {"reward.flood", "ppo.learning_rate", "reward.destroyed"} <= set(run.data.params)
        assert {"objective/discovery", "objective/coverage",
                "objective/survival_steps"} <= set(run.data.metrics)
    candidates = [r for r in runs if r.data.tags.get("stage") == "hpo-candidate"]
    assert len(candidates) == len(selection["candidates"])
    assert all(r.data.tags["mlflow.parentRunId"] == parent for r in candidates)
    assert "chosen_test_discovery" in client.get_run(parent).data.metrics
    # --select-only on the finished study resumes the retrained candidates (no new training)
    # and reaches the same choice.
    again = H.run_hpo(params, tiny_root, hpo, search=False)
    assert again["selection"]["chosen"] == selection["chosen"]
    assert [c["val"] for c in again["selection"]["candidates"]] == \
        [c["val"] for c in selection["candidates"]]


def test_the_stage_stages_exactly_its_dvc_outs() -> None:
    outs = yaml.safe_load((REPO / "hpo" / "dvc.yaml").read_text())["stages"]["hpo"]["outs"]
    declared = {next(iter(out)) if isinstance(out, dict) else out for out in outs}
    assert {str(p) for p in H.HPO_OUTPUTS} == declared
    assert set(H.HPO_SEARCH_OUTPUTS) < set(H.HPO_OUTPUTS)


def _fig4_on_a_full_disk(rows: pd.DataFrame, chosen: str, path: Path, *_: Any) -> Path:
    raise OSError(errno.ENOSPC, "No space left on device", str(path))


@pytest.mark.slow
def test_the_outputs_are_replaced_as_one_set(tmp_path: Path, mlflow_db: str,
                                             make_read_only: Any) -> None:
    """A failure midway, or a read-only folder, leaves the previous set of reports/hpo and
    models/hpo_agent.zip whole: no new front beside an old selection (issue 14 item 4)."""
    root = _tiny_repo(tmp_path / "repo")
    raw = yaml.safe_load((root / "params.yaml").read_text())
    raw["observation"]["context_window_m"] = None  # no prior to fit: seconds saved
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    params = load_params(root / "params.yaml")
    hpo = replace(params.hpo, study="one-set")
    H.run_hpo(params, root, hpo, train_and_validate=_fake_objective([]))
    before = output_files(root, H.HPO_OUTPUTS)
    assert len(before) == len(H.HPO_OUTPUTS) == 7

    # The selection again (its candidates resumed, not retrained): Fig. 4 fails on a full disk
    # after the front, the trials, the run record and the candidate episodes were written anew.
    # None of them moves (the same inodes and times, not rewritten).
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(hpo_select, "fig4_candidates", _fig4_on_a_full_disk)
        with pytest.raises(OSError) as failed:
            H.run_hpo(params, root, hpo, search=False)
    assert failed.value.errno == errno.ENOSPC
    assert failed.value.filename == str(root / paths.HPO_FIG4)
    assert output_files(root, H.HPO_OUTPUTS) == before
    assert hidden_entries(root / "reports") + hidden_entries(root / "models") == []

    # Read-only reports/hpo, through the CLI: one line naming the file, before the first trial.
    problem = make_read_only(root / paths.HPO_REPORT_DIR)
    done = subprocess.run([sys.executable, "-m", "pipeline.hpo", "--root", str(root),
                           "--study", hpo.study], cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)},
                          capture_output=True, text=True, check=False)
    assert done.returncode == 1, done.stderr[-2000:]
    assert done.stderr.splitlines()[-1:] == [f"error: {root / paths.HPO_FRONT_CSV}: {problem}"]
    assert "Traceback" not in done.stderr
    assert output_files(root, H.HPO_OUTPUTS) == before
    make_read_only.restore()

    # Writable again: the selection of the finished study replaces every file.
    H.run_hpo(params, root, hpo, search=False)
    after = output_files(root, H.HPO_OUTPUTS)
    assert all(after[name][0] != before[name][0] for name in before)
    assert json.loads((root / paths.HPO_SELECTION).read_text())["study"] == hpo.study
    # A search-only worker writes its three files; the selection's keep their old versions.
    H.run_hpo(params, root, hpo, select=False)
    worker = output_files(root, H.HPO_OUTPUTS)
    searched = {str(p) for p in H.HPO_SEARCH_OUTPUTS}
    assert all((worker[name][0] != after[name][0]) == (name in searched) for name in after)
    assert hidden_entries(root / "reports") + hidden_entries(root / "models") == []


# --- Workers sharing one study (a fresh SQLite or PostgreSQL database; a kill) --------------


def _postgres_url() -> str:
    url = os.environ.get("FLOODRL_TEST_POSTGRES_URL")
    if not url:
        pytest.skip("FLOODRL_TEST_POSTGRES_URL unset (start a server with .ci/postgres.sh)")
    return url


@pytest.fixture(params=["sqlite", "postgresql"])
def fresh_database(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """The URL of a database with no tables yet: a new SQLite file, or the PostgreSQL test
    server's URL pointed at a new, empty schema (dropped afterwards)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'fresh.db'}"
        return
    url = _postgres_url()
    schema = f"fresh_{uuid.uuid4().hex[:8]}"
    engine = sqlalchemy.create_engine(S.sqlalchemy_url(url), poolclass=sqlalchemy.pool.NullPool)
    with engine.begin() as connection:
        connection.execute(sqlalchemy.text(f"CREATE SCHEMA {schema}"))
    try:
        yield f"{url}?options=-csearch_path%3D{schema}"
    finally:
        with engine.begin() as connection:
            connection.execute(sqlalchemy.text(f"DROP SCHEMA {schema} CASCADE"))
        engine.dispose()


def _join_study(url: str, hpo: Hpo, root: Path, start: Any, results: Any) -> None:
    """One worker's start (what :func:`floodrl.experiment.hpo.run_search` does before its first
    trial, with the MLflow database ``root/mlflow.db``), released with the others by the
    barrier ``start``; puts ``"ok"`` or the error in ``results``."""
    try:
        os.environ.pop("MLFLOW_TRACKING_URI", None)
        start.wait(timeout=60)
        study = S.open_study(url, hpo, distributed=True)
        S.claim_fingerprint(study, "fingerprint", url)
        S.study_run(study, Params(), hpo, root, url)
        results.put("ok")
    except BaseException as error:  # reported to the test, whatever it is
        results.put(f"{type(error).__name__}: {error}")


def test_workers_started_together_on_a_fresh_database_share_one_study(
        fresh_database: str, tmp_path: Path) -> None:
    hpo = _hpo(storage=fresh_database, study="race")
    root = tmp_path / "root"  # a fresh MLflow database too
    root.mkdir()
    n_workers = 4
    context = multiprocessing.get_context("fork")  # no re-import: they start within milliseconds
    start, results = context.Barrier(n_workers), context.Queue()
    workers = [context.Process(target=_join_study, args=(fresh_database, hpo, root, start, results))
               for _ in range(n_workers)]
    for worker in workers:
        worker.start()  # all go at once, when the last one is ready: as a cluster job starts them
    outcomes = [results.get(timeout=120) for _ in workers]
    for worker in workers:
        worker.join(timeout=30)
    assert outcomes == ["ok"] * n_workers, outcomes
    storage = S.make_storage(fresh_database, hpo)
    assert [s.study_name for s in optuna.get_all_study_summaries(storage)] == ["race"]
    study = optuna.load_study(study_name="race", storage=storage)
    assert study.user_attrs[S.ATTR_FINGERPRINT] == "fingerprint"
    assert study.metric_names == list(S.OBJECTIVES)
    assert MlflowClient(f"sqlite:///{root / 'mlflow.db'}").get_run(
        study.user_attrs[S.ATTR_PARENT_RUN]).data.tags["optuna_study"] == "race"


@pytest.mark.parametrize("fresh_database", ["postgresql"], indirect=True)
def test_a_worker_waits_for_the_creation_lock(fresh_database: str,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(S, "CREATION_LOCK_TIMEOUT_S", 1)
    engine = sqlalchemy.create_engine(S.sqlalchemy_url(fresh_database),
                                      poolclass=sqlalchemy.pool.NullPool)
    with engine.connect() as holder:  # another worker, creating the schema
        holder.execute(sqlalchemy.text("SELECT pg_advisory_lock(:key)"),
                       {"key": S.CREATION_LOCK_KEY})
        with pytest.raises(S.HpoError, match=r"^--storage .*: cannot take the study-creation "
                           r"lock \(another worker held it for 1 s\?\): .*lock timeout"):
            S.make_storage(fresh_database, _hpo())
    engine.dispose()
    assert S.make_storage(fresh_database, _hpo())  # released with the holder's session
    assert S.schema_ready(S.sqlalchemy_url(fresh_database))


def _worker(root: Path, url: str, study: str, n_trials: int, env: dict[str, str]
            ) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.hpo", "--root", str(root), "--storage", url,
         "--study", study, "--n-trials", str(n_trials), "--search-only"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _finish(proc: subprocess.Popen[bytes], timeout: float = 240) -> str:
    out, _ = proc.communicate(timeout=timeout)
    text = out.decode(errors="replace")
    assert proc.returncode == 0, text[-3000:]
    return text


@pytest.mark.slow
def test_postgres_workers_share_a_study_and_survive_a_kill(tiny_root: Path,
                                                           mlflow_db: str) -> None:
    url = _postgres_url()
    study_name = f"pg-{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "MLFLOW_TRACKING_URI": mlflow_db, "PYTHONUNBUFFERED": "1"}
    params = load_params(tiny_root / "params.yaml")
    hpo = replace(params.hpo, storage=url, study=study_name)
    storage = S.make_storage(url, hpo)
    target = 6
    a = b = None
    try:
        # Two workers share one study until it holds `target` completed trials. Worker a is
        # killed (SIGKILL) in the middle of its second trial; b carries on, fails the stale
        # trial once its heartbeat is older than the grace period, and runs the retry.
        study = S.open_study(url, hpo, distributed=True)  # workers join it (load_if_exists)
        a, b = (_worker(tiny_root, url, study_name, target, env) for _ in range(2))
        killed = _kill_mid_trial(study, storage, a, after_complete=1)
        assert study.trials[killed].state == TrialState.RUNNING  # until its heartbeat is stale
        log_b = _finish(b)
        trials = study.get_trials()
        complete = [t for t in trials if t.state == TrialState.COMPLETE]
        assert len(complete) >= target
        by_worker = {w: sum(t.user_attrs[S.ATTR_WORKER].endswith(w) for t in complete)
                     for w in (f":{a.pid}", f":{b.pid}")}
        assert all(n >= 1 for n in by_worker.values()), (by_worker, log_b[-3000:])
        assert trials[killed].state == TrialState.FAIL
        retries = [t for t in trials if t.system_attrs.get("failed_trial") == killed]
        assert len(retries) == 1 and retries[0].state == TrialState.COMPLETE, log_b[-3000:]
        assert retries[0].params == trials[killed].params
        assert retries[0].user_attrs[S.ATTR_WORKER].endswith(f":{b.pid}")
        # The front b wrote is the non-dominated set of every worker's trials.
        _assert_non_dominated(pd.read_csv(tiny_root / paths.HPO_FRONT_CSV), complete)
        assert optuna.load_study(study_name=study_name, storage=storage).best_trials
    finally:
        for proc in (a, b):
            if proc is not None and proc.poll() is None:
                proc.kill()
        optuna.delete_study(study_name=study_name, storage=storage)


def _has_heartbeat(storage: optuna.storages.BaseStorage, trial_id: int) -> bool:
    """Whether the trial's worker has recorded a heartbeat (a trial without one never goes
    stale, so it would never be failed and retried)."""
    assert isinstance(storage, optuna.storages.RDBStorage)
    with storage.engine.connect() as connection:
        return connection.execute(sqlalchemy.text(
            "SELECT count(*) FROM trial_heartbeats WHERE trial_id = :id"),
            {"id": trial_id}).scalar() == 1


def _kill_mid_trial(study: optuna.Study, storage: optuna.storages.BaseStorage,
                    proc: subprocess.Popen[bytes], after_complete: int,
                    timeout: float = 300) -> int:
    """SIGKILL ``proc`` during a trial and return the trial's number.

    Polls the storage (every 0.1 s, up to ``timeout`` seconds) until ``proc`` has completed
    ``after_complete`` trials and its next trial is training (its MLflow run is recorded) with a
    heartbeat stored. The worker is then frozen (SIGSTOP) and the trial's state read again: if
    it is still RUNNING the frozen worker cannot finish it, and is killed; if it finished in the
    meantime the worker resumes (SIGCONT) and the next trial is awaited. No fixed sleep: nothing
    depends on how fast the machine trains.
    """
    deadline = time.monotonic() + timeout
    mine = f":{proc.pid}"
    while time.monotonic() < deadline:
        assert proc.poll() is None, (proc.stdout.read() if proc.stdout else b"").decode()[-3000:]
        trials = [t for t in study.get_trials(deepcopy=False)
                  if t.user_attrs.get(S.ATTR_WORKER, "").endswith(mine)]
        done = sum(t.state == TrialState.COMPLETE for t in trials)
        running = [t for t in trials if t.state == TrialState.RUNNING
                   and S.ATTR_RUN in t.user_attrs and _has_heartbeat(storage, t._trial_id)]
        if done >= after_complete and running:
            proc.send_signal(signal.SIGSTOP)
            if storage.get_trial(running[0]._trial_id).state == TrialState.RUNNING:
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=30)
                return running[0].number
            proc.send_signal(signal.SIGCONT)
        time.sleep(0.1)
    raise AssertionError("the worker never started a trial")


# A worker whose trials take 0.3 s (a fast machine): it records the attributes of a floodrl
# trial, so _kill_mid_trial can watch it.
SHORT_TRIALS = """
import os, sys, time, optuna
url, worker, run = sys.argv[1:]
storage = optuna.storages.RDBStorage(url, heartbeat_interval=1, grace_period=2)
study = optuna.load_study(study_name="short", storage=storage)
def objective(trial):
    trial.set_user_attr(worker, f"host:{os.getpid()}")
    trial.set_user_attr(run, "run")
    time.sleep(0.3)
    return 0.0
study.optimize(objective, n_trials=200)
"""


def test_kill_mid_trial_lands_inside_a_short_trial(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'short.db'}"
    storage = S.make_storage(url, _hpo())
    with sqlalchemy.create_engine(url).connect() as connection:  # readers never wait
        connection.exec_driver_sql("PRAGMA journal_mode=WAL")
    study = optuna.create_study(study_name="short", storage=storage)
    proc = subprocess.Popen([sys.executable, "-c", SHORT_TRIALS, url, S.ATTR_WORKER, S.ATTR_RUN],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        killed = _kill_mid_trial(study, storage, proc, after_complete=2, timeout=60)
        assert proc.returncode == -signal.SIGKILL
        trials = study.get_trials()
        assert trials[killed].state == TrialState.RUNNING
        assert sum(t.state == TrialState.COMPLETE for t in trials) >= 2
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_cli_rejects_bad_arguments(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(REPO))
    from pipeline.hpo import main  # importable only once the repository root is on the path

    (tmp_path / "params.yaml").write_text(yaml.safe_dump({"hpo": {"n_trials": 2}}))
    assert main(["--root", str(tmp_path), "--n-trials", "0"]) == 1
    assert main(["--root", str(tmp_path), "--search-only"]) == 1  # no tiles


def test_math_helpers() -> None:
    assert order_violation({"reward": {"flood": 0.05, "damaged": 0.05, "destroyed": 0.1}},
                           _hpo(), Params()) > 0
    assert order_violation({"reward": {}}, _hpo(order=[]), Params()) == -math.inf
