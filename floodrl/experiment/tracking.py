"""MLflow tracking of the pipeline stages.

The experiment (``floodrl`` by default) is created as a model-training experiment (tag
``mlflow.experimentKind``, so the UI opens on its runs table, not the GenAI traces page) with a
description (``mlflow.note.content``). Each pipeline run (a ``dvc repro``, ``make repro`` or
``dvc exp run``) is one parent run (``stage = pipeline``, named after the DVC experiment) and
every stage it runs (train, evaluate, figures, …) is one MLflow run nested under it (tag
``mlflow.parentRunId``); see :func:`pipeline_key` for how the stages of one pipeline run find
each other. A stage run carries the stage's parameters flattened to dotted keys
(``reward.crash``), its curves and final metrics, its artifacts, and tags that tie it to the
code and the DVC experiment: ``git_commit``, ``scenario``, ``stage``, ``dvc_exp_name`` and
``dvc_exp_baseline_rev`` (from DVC's ``DVC_EXP_NAME`` / ``DVC_EXP_BASELINE_REV`` while
``dvc exp run`` runs). Each stage writes its run id to a small JSON file that DVC keeps uncached,
so a DVC experiment points to its MLflow runs.

A run shared by several workers (the HPO study's, :func:`shared_run`) has runs nested under it
(:func:`nested_run`, or :func:`null_run` when tracking is off). Only this module talks to MLflow.

The tracking URI is ``$MLFLOW_TRACKING_URI`` when set (a team's ``mlflow server``), else
``sqlite:///<repo>/mlflow.db`` with artifacts under ``<repo>/mlruns``. Browse with
``mlflow ui --backend-store-uri sqlite:///mlflow.db``.

The repository's store is relocatable. MLflow stores absolute artifact locations (experiments,
runs, logged models, model versions), so a copied or moved clone would read and write the
original folder's ``mlruns``; :func:`open_store` (run by every stage before it logs) rewrites
them, in one transaction, from the root the database was written at (the experiment tag
``floodrl.repo_root``, else the folder above ``mlruns`` in its artifact location) to the current
root. The run records (``reports/mlflow/<stage>.json``) name the store relative to the root
(``sqlite:///mlflow.db``); :func:`resolve_record_uri` reads them back.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import sqlite3
import subprocess
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol
from urllib.parse import unquote, urlparse

import mlflow
from mlflow.tracking import MlflowClient
from stable_baselines3.common.logger import KVWriter

from floodrl import paths
from floodrl.io import write_json_atomic

log = logging.getLogger(__name__)

DEFAULT_EXPERIMENT = "floodrl"
DB_NAME = "mlflow.db"
DESCRIPTION = (
    "floodrl: PPO drone-fleet policies trained and evaluated on flood-damage tiles. One parent "
    "run per pipeline run (`dvc repro` / `dvc exp run`), its stages nested under it; the "
    "evaluate run nests one run per method (tag `method`) with the same metric keys "
    "(`discovery`, `coverage`, `crash_rate`, … and `<metric>_ci95`): select them and Compare. "
    "The trained agent is the registered model `floodrl-agent`.")
# What the MLflow 3 UI reads: a model-training experiment (runs table, not GenAI traces), its
# description.
EXPERIMENT_TAGS = {"mlflow.experimentKind": "custom_model_development",
                   "mlflow.note.content": DESCRIPTION}
# A pipeline run's key, when set, overrides the one found from the DVC process (pipeline_key).
PIPELINE_RUN_ENV = "FLOODRL_PIPELINE_RUN"
PIPELINE_KEY_TAG = "floodrl.pipeline_key"
PIPELINE_STAGE = "pipeline"
ARTIFACT_DIR = "mlruns"
# MLflow refuses parameter values over 6,000 characters; a long list is truncated instead.
_MAX_PARAM_CHARS = 6000


def store_root(root: Path) -> Path:
    """The folder of the repository's store (``mlflow.db``, ``mlruns``): ``root``, or inside a
    DVC temporary experiment (``dvc exp run --temp``, queued runs, which DVC deletes after) the
    workspace it was copied from (:func:`floodrl.paths.workspace_root`); resolved."""
    return paths.workspace_root(root) or Path(root).resolve()


def tracking_uri(root: Path) -> str:
    """The tracking URI: ``$MLFLOW_TRACKING_URI`` or ``sqlite:///<root>/mlflow.db``
    (:func:`store_root`)."""
    env = user_tracking_uri()
    if env:
        return env
    return f"sqlite:///{(store_root(root) / DB_NAME).as_posix()}"


# The URI :func:`open_store` last handed to ``mlflow.set_tracking_uri``, which exports it as
# ``$MLFLOW_TRACKING_URI``: that value is floodrl's own choice, not the user's.
_opened: list[str] = []


def user_tracking_uri() -> str | None:
    """``$MLFLOW_TRACKING_URI`` when the user set it (not when :func:`open_store` did), else
    None."""
    env = os.environ.get("MLFLOW_TRACKING_URI")
    return env if env and env not in _opened[-1:] else None


def record_uri(root: Path) -> str:
    """The tracking URI as a run record stores it: relative to ``root`` for a SQLite database
    inside it (``sqlite:///mlflow.db``), else the URI without its password."""
    return relative_sqlite_uri(tracking_uri(root), store_root(root))


def relative_sqlite_uri(uri: str, root: Path) -> str:
    """``uri`` with the path of a SQLite database inside ``root`` made relative to it
    (``sqlite:///hpo/optuna.db``); any other URI without its password (:func:`redact_uri`)."""
    if uri.startswith("sqlite:////"):
        path = Path(uri[len("sqlite:///"):]).resolve()
        base = Path(root).resolve()
        if path.is_relative_to(base):
            return f"sqlite:///{path.relative_to(base).as_posix()}"
    return redact_uri(uri)


def resolve_record_uri(uri: str, root: Path) -> str:
    """A URI from a run record with a relative SQLite path resolved against ``root``."""
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        return f"sqlite:///{(Path(root).resolve() / uri[len('sqlite:///'):]).as_posix()}"
    return uri


# The experiment tag recording the repository root a store was written at (a file URI).
ROOT_TAG = "floodrl.repo_root"
# Where a SQLite store keeps absolute artifact paths: (table, column), or (table, column,
# key column, key) for a tag table's value. Tables of other MLflow versions that are absent
# are skipped.
_LOCATION_COLUMNS: tuple[tuple[str, ...], ...] = (
    ("experiments", "artifact_location"),
    ("runs", "artifact_uri"),
    ("logged_models", "artifact_location"),
    ("model_versions", "source"),
    ("model_versions", "storage_location"),
    ("trace_tags", "value", "key", "mlflow.artifactLocation"),
)
# An artifact location floodrl pinned: ``[file://]<root>/mlruns[/<experiment id>]``.
_PINNED = re.compile(rf"^(?:file://)?(/.*)/{ARTIFACT_DIR}(?:/\d+)?/?$")


def open_store(root: Path) -> str:
    """Point MLflow at the tracking store of ``root`` and return its URI.

    The repository's own SQLite store (no ``$MLFLOW_TRACKING_URI``) is first relocated to
    ``root`` when it was written in another folder (:func:`relocate_store`).
    """
    uri = tracking_uri(root)
    if not user_tracking_uri():
        relocate_store(root)
        _opened[:] = [uri]
    mlflow.set_tracking_uri(uri)
    return uri


def _old_roots(db: sqlite3.Connection) -> set[str]:
    """The roots (absolute POSIX paths) the experiments of ``db`` were written at."""
    roots: set[str] = set()
    tagged = set()
    for experiment_id, value in db.execute(
            "SELECT experiment_id, value FROM experiment_tags WHERE key = ?", (ROOT_TAG,)):
        tagged.add(experiment_id)
        roots.add(unquote(urlparse(value).path) if value.startswith("file:") else value)
    for experiment_id, location in db.execute(
            "SELECT experiment_id, artifact_location FROM experiments"):
        match = _PINNED.match(location or "")
        if experiment_id not in tagged and match:
            roots.add(match.group(1))
    return roots


def relocate_store(root: Path) -> list[str]:
    """Rewrite the absolute artifact locations of ``<root>/mlflow.db`` written under another
    root to the same places under ``root``, in one transaction; record ``root`` on every
    experiment (tag :data:`ROOT_TAG`).

    Args:
        root: The repository root (the store lies in :func:`store_root`).

    Returns:
        The old roots rewritten (empty when the store is new, absent or already here).

    Raises:
        RuntimeError: Naming the database, if it cannot be read or written.
    """
    base = store_root(root)
    path = base / DB_NAME
    if not path.is_file() or path.stat().st_size == 0:
        return []
    new = base.as_posix()
    try:
        with contextlib.closing(sqlite3.connect(path, timeout=60)) as db:
            tables = {row[0] for row in db.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'")}
            if not {"experiments", "experiment_tags"} <= tables:
                return []  # not an MLflow store (yet)
            db.execute("BEGIN IMMEDIATE")
            old_roots = sorted(r for r in _old_roots(db) if r != new)
            for old in old_roots:
                for table, column, *key in _LOCATION_COLUMNS:
                    if table not in tables:
                        continue
                    where = f" AND {key[0]} = ?" if key else ""
                    for prefix in (old, f"file://{old}"):
                        target = new if prefix == old else f"file://{new}"
                        # Only whole path components: <old>/... or <old> itself.
                        db.execute(
                            f"UPDATE {table} SET {column} = ? || substr({column}, ?) "
                            f"WHERE ({column} = ? OR substr({column}, 1, ?) = ?){where}",
                            (target, len(prefix) + 1, prefix, len(prefix) + 1, prefix + "/",
                             *key[1:]))
            ids = [row[0] for row in db.execute(
                "SELECT experiment_id FROM experiments WHERE experiment_id NOT IN (SELECT "
                "experiment_id FROM experiment_tags WHERE key = ? AND value = ?)",
                (ROOT_TAG, base.as_uri()))]
            db.executemany(
                "INSERT INTO experiment_tags (key, value, experiment_id) VALUES (?, ?, ?) "
                "ON CONFLICT (key, experiment_id) DO UPDATE SET value = excluded.value",
                [(ROOT_TAG, base.as_uri(), i) for i in ids])
            db.commit()
    except sqlite3.Error as error:
        raise RuntimeError(f"{path}: cannot relocate the MLflow store to {base}: "
                           f"{error}") from None
    if old_roots:
        log.info("MLflow store %s relocated from %s", path, ", ".join(old_roots))
    return old_roots


def flatten_params(values: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Flatten nested mappings to dotted keys with string values.

    Args:
        values: e.g. ``{"reward": {"crash": 500.0}}``.
        prefix: Prepended to every key.

    Returns:
        e.g. ``{"reward.crash": "500.0"}``; lists become their JSON text.
    """
    flat: dict[str, str] = {}
    for key, value in values.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            if value:
                flat.update(flatten_params(value, name))
            else:
                flat[name] = "{}"
        else:
            text = json.dumps(value) if isinstance(value, (list, tuple)) else str(value)
            flat[name] = text[:_MAX_PARAM_CHARS]
    return flat


def flatten_metrics(values: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """The finite numbers of nested mappings under dotted keys (text, None and NaN left out).

    Args:
        values: e.g. ``reports/headline.json``: ``{"discovery": {"gain": 0.15},
            "best_baseline": "greedy_planner"}``.
        prefix: Prepended to every key.

    Returns:
        e.g. ``{"discovery.gain": 0.15}``.
    """
    flat: dict[str, float] = {}
    for key, value in values.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            flat.update(flatten_metrics(value, name))
        elif (isinstance(value, (int, float)) and not isinstance(value, bool)
              and math.isfinite(value)):
            flat[name] = float(value)
    return flat


def set_tags(values: Mapping[str, str]) -> None:
    """Tag the active run, if any."""
    if mlflow.active_run() is not None:
        mlflow.set_tags(dict(values))


def git_commit(root: Path) -> str | None:
    """The commit ``HEAD`` points to in ``root``, or None outside a Git checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and commit else None


def run_tags(stage: str, scenario: str, root: Path) -> dict[str, str]:
    """Tags for a stage run: stage, scenario, git commit and the DVC experiment, when known."""
    tags = {"stage": stage, "scenario": scenario}
    commit = git_commit(root)
    if commit:
        tags["git_commit"] = commit
        tags["mlflow.source.git.commit"] = commit
    for env, tag in (("DVC_EXP_NAME", "dvc_exp_name"),
                     ("DVC_EXP_BASELINE_REV", "dvc_exp_baseline_rev")):
        value = os.environ.get(env)
        if value:
            tags[tag] = value
    return tags


def _ensure_experiment(name: str, root: Path) -> str:
    """The id of experiment ``name``, created with :data:`EXPERIMENT_TAGS` when missing; an
    existing experiment gets the tags it lacks (a database from before they were set)."""
    client = MlflowClient()
    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        location = None
        if not user_tracking_uri():
            # Pin artifacts beside the database instead of the caller's working directory.
            location = (store_root(root) / ARTIFACT_DIR).as_uri()
        try:
            tags = dict(EXPERIMENT_TAGS)
            if location is not None:
                tags[ROOT_TAG] = store_root(root).as_uri()
            return str(client.create_experiment(name, artifact_location=location, tags=tags))
        except mlflow.exceptions.MlflowException:
            # Another stage created it between our lookup and create.
            experiment = client.get_experiment_by_name(name)
            if experiment is None:
                raise
    for key, value in EXPERIMENT_TAGS.items():
        if key not in experiment.tags:
            client.set_experiment_tag(experiment.experiment_id, key, value)
    if not user_tracking_uri():
        here = store_root(root).as_uri()
        if experiment.tags.get(ROOT_TAG) != here:
            client.set_experiment_tag(experiment.experiment_id, ROOT_TAG, here)
    return str(experiment.experiment_id)


def _process(pid: int) -> tuple[int, str, list[str]] | None:
    """``(parent pid, start time in clock ticks since boot, argv)`` of a Linux process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
    return int(fields[1]), fields[19], [a for a in argv if a]


def _is_dvc(argv: Sequence[str]) -> bool:
    """Whether ``argv`` runs DVC (``dvc …``, ``python …/bin/dvc …``, ``python -m dvc …``)."""
    return (any(Path(a).name == "dvc" for a in argv[:2])
            or any(argv[i:i + 2] == ["-m", "dvc"] for i in range(min(len(argv), 3))))


def _dvc_process() -> str | None:
    """``<boot id>:<pid>:<start ticks>`` of the nearest DVC process above this one, or None
    (no DVC above, or no ``/proc``)."""
    pid = os.getppid()
    for _ in range(16):
        info = _process(pid)
        if info is None or pid <= 1:
            return None
        parent, started, argv = info
        if _is_dvc(argv):
            try:
                boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
            except OSError:
                boot = "boot"
            return f"{boot}:{pid}:{started}"
        pid = parent
    return None


def pipeline_key() -> str | None:
    """The key shared by the stages of one pipeline run, or None outside a pipeline.

    DVC runs a pipeline's stages one after the other as child processes of one ``dvc``
    process (``dvc repro``, ``dvc exp run``, or the ``dvc exp exec-run`` of a queued or
    ``--temp`` experiment), and gives them no id of that run: ``DVC_EXP_NAME`` exists only under
    ``dvc exp run`` (and repeats with ``-f``), and the first stage (``params``) is skipped when
    cached, so it cannot hand an id on. The key is that DVC process (boot id, pid, start
    time), unique per run. ``$FLOODRL_PIPELINE_RUN`` overrides it (stages run by hand, a
    scheduler); a stage run outside any of these (``python -m pipeline.train``, tests) has no
    parent.
    """
    return os.environ.get(PIPELINE_RUN_ENV) or _dvc_process()


def _pipeline_run(client: MlflowClient, experiment_id: str, key: str,
                  tags: Mapping[str, str]) -> str:
    """The id of the pipeline run keyed ``key``, created (named after the DVC experiment or
    the time) by the first stage; of two created at once the older is kept."""
    query = f"tags.`{PIPELINE_KEY_TAG}` = '{key}'"

    def found() -> list[Any]:
        return list(client.search_runs([experiment_id], query, max_results=10,
                                       order_by=["attributes.start_time ASC"]))

    runs = found()
    if runs:
        return str(runs[0].info.run_id)
    name = os.environ.get("DVC_EXP_NAME") or time.strftime("repro %Y-%m-%d %H:%M:%S")
    shared = {k: v for k, v in tags.items() if k != "stage"}
    mine = client.create_run(experiment_id, run_name=name, tags={
        **shared, "stage": PIPELINE_STAGE, PIPELINE_KEY_TAG: key}).info.run_id
    winner = str(found()[0].info.run_id)
    if winner != mine:
        client.delete_run(mine)
    return winner


def _log_new_params(client: MlflowClient, run_id: str, values: Mapping[str, str]) -> None:
    """Log the ``values`` the run ``run_id`` lacks (the pipeline run gathers every stage's)."""
    have = client.get_run(run_id).data.params
    new = [mlflow.entities.Param(k, v) for k, v in values.items() if k not in have]
    for start in range(0, len(new), 100):  # MLflow's batch limit
        client.log_batch(run_id, params=new[start:start + 100])


@contextlib.contextmanager
def stage_run(stage: str, params: Mapping[str, Any], root: Path, scenario: str,
              record: Path | None = None,
              experiment: str | None = None) -> Iterator[mlflow.ActiveRun]:
    """Open the MLflow run of one stage, nested under its pipeline run when there is one.

    Args:
        stage: Stage name (``train``, ``evaluate``, ``figures``); also the run name.
        params: The sections the stage reads, as nested mappings; logged flattened, on the
            pipeline run too.
        root: Repository root (where ``mlflow.db`` lives by default).
        scenario: ``data.scenario``, logged as a tag.
        record: Where to write ``{"stage", "run_id", "parent_run_id", "experiment_id",
            "experiment", "tracking_uri"}`` once the run has ended successfully (the URI
            relative to ``root``, :func:`record_uri`).
        experiment: Experiment name; ``$MLFLOW_EXPERIMENT_NAME`` or ``floodrl`` by default.

    Yields:
        The active run. The pipeline run (:func:`pipeline_key`) is marked running meanwhile,
        finished after it and failed if the stage fails.
    """
    open_store(root)
    name = experiment or os.environ.get("MLFLOW_EXPERIMENT_NAME") or DEFAULT_EXPERIMENT
    experiment_id = _ensure_experiment(name, root)
    client = MlflowClient()
    tags = run_tags(stage, scenario, root)
    key = pipeline_key()
    parent = _pipeline_run(client, experiment_id, key, tags) if key else None
    flat = flatten_params(params)
    if parent is not None:
        client.update_run(parent, status="RUNNING")
        _log_new_params(client, parent, flat)
    status = "FAILED"
    try:
        with mlflow.start_run(experiment_id=experiment_id, run_name=stage, tags=tags,
                              parent_run_id=parent) as run:
            mlflow.log_params(flat)
            yield run
        status = "FINISHED"
    finally:
        if parent is not None:
            client.set_terminated(parent, status=status)
    if record is not None:
        write_json_atomic(record, {
            "stage": stage,
            "run_id": run.info.run_id,
            "parent_run_id": parent,
            "experiment_id": experiment_id,
            "experiment": name,
            "tracking_uri": record_uri(root),
        })


def log_pipeline_metrics(values: Mapping[str, float]) -> None:
    """Log finite ``values`` to the active run and to its pipeline run, if it has one (the
    headline, so the runs table compares pipeline runs)."""
    run = mlflow.active_run()
    if run is None:
        return
    log_metrics(values)
    parent = run.data.tags.get("mlflow.parentRunId")
    if parent is not None and (MlflowClient().get_run(parent).data.tags.get("stage")
                               == PIPELINE_STAGE):
        log_to_run(parent, values, [], "")


def active_ref() -> RunRef | None:
    """The active run as a :class:`RunRef` (to nest runs under it), or None."""
    run = mlflow.active_run()
    return None if run is None else RunRef(run.info.run_id, run.info.experiment_id)


def log_history(rows: Sequence[Mapping[str, float]], prefix: str,
                step_key: str = "step") -> None:
    """Log each row of a history as ``<prefix><key>`` metrics at ``row[step_key]``.

    Args:
        rows: e.g. validation rows ``{"step": 2048.0, "discovery": 0.4, …}``.
        prefix: e.g. ``val/``.
        step_key: The row key holding the step (an integer count, not logged as a metric).
    """
    for row in rows:
        log_metrics({f"{prefix}{k}": v for k, v in row.items() if k != step_key},
                    step=int(row[step_key]))


def log_text(text: str, artifact_file: str) -> None:
    """Attach ``text`` as the artifact ``artifact_file`` (e.g. a CSV table) to the active run."""
    if mlflow.active_run() is not None:
        mlflow.log_text(text, artifact_file)


def log_pyfunc_model(name: str, data_path: Path, loader_module: str,
                     input_example: Mapping[str, Any], output_example: Any,
                     registered_name: str, pip_requirements: Sequence[str],
                     tags: Mapping[str, str]) -> str:
    """Log a folder as an MLflow ``pyfunc`` model of the active run and register it.

    The model is MLflow's loader-module flavour: ``mlflow.pyfunc.load_model`` calls
    ``<loader_module>._load_pyfunc(<copy of data_path>)``; nothing is pickled.

    Args:
        name: The model's name in the run (``agent``).
        data_path: Folder copied into the model (weights and what the loader needs).
        loader_module: Importable module with ``_load_pyfunc(path)``.
        input_example: One model input (a dict of arrays); the signature is inferred from it
            and ``output_example``.
        output_example: The model's output on ``input_example``.
        registered_name: Name in the model registry (a new version per call).
        pip_requirements: The model's requirements (given, so MLflow need not infer them by
            loading the model in a subprocess).
        tags: Tags of the logged model and the registered version.

    Returns:
        The model URI of the new version, ``models:/<registered_name>/<version>``.
    """
    signature = mlflow.models.infer_signature(dict(input_example), output_example)
    info = mlflow.pyfunc.log_model(
        name=name, loader_module=loader_module, data_path=str(data_path),
        signature=signature, input_example=dict(input_example),
        pip_requirements=list(pip_requirements), registered_model_name=registered_name,
        tags=dict(tags))
    version = info.registered_model_version
    client = MlflowClient()
    for key, value in tags.items():
        client.set_model_version_tag(registered_name, str(version), key, value)
    if not client.get_registered_model(registered_name).description:
        client.update_registered_model(registered_name, description=(
            "The floodrl fleet policy (PPO) kept on validation by the train stage. Input: "
            "a batch of observations {image: uint8 (B, C*N, P, P), vector: float32 (B, 4N)}; "
            "output: actions int64 (B, N), 0/1/2 = left/straight/right per drone."))
    return f"models:/{registered_name}/{version}"


def redact_uri(uri: str) -> str:
    """``uri`` without a password (``postgresql://user:***@host/db``)."""
    if "://" not in uri or "@" not in uri:
        return uri
    scheme, rest = uri.split("://", 1)
    credentials, host = rest.rsplit("@", 1)
    user = credentials.split(":", 1)[0]
    return f"{scheme}://{user}:***@{host}"


def log_metrics(values: Mapping[str, float], step: int | None = None) -> None:
    """Log finite numeric values to the active run, if any; NaN and infinities are skipped."""
    if mlflow.active_run() is None:
        return
    clean = {k: float(v) for k, v in values.items()
             if isinstance(v, (int, float)) and math.isfinite(float(v))}
    if clean:
        mlflow.log_metrics(clean, step=step)


def log_artifacts(paths: Sequence[Path], folder: str | None = None) -> None:
    """Attach the existing files among ``paths`` to the active run (under ``folder``)."""
    if mlflow.active_run() is None:
        return
    for path in paths:
        if Path(path).exists():
            mlflow.log_artifact(str(path), folder)


def log_params(values: Mapping[str, Any]) -> None:
    """Log ``values`` as parameters of the active run, if any (MLflow stores them as text)."""
    if mlflow.active_run() is None:
        return
    mlflow.log_params(dict(values))


class RunRef(NamedTuple):
    """A run other runs nest under: its id and its experiment's id."""

    run_id: str
    experiment_id: str


class TrackedRun:
    """Handle on a run opened by :func:`nested_run`, or a null run from :func:`null_run`.

    A null run (``run_id`` None) logs nothing, so code that trains with or without tracking
    takes one path.
    """

    def __init__(self, run_id: str | None) -> None:
        self.run_id = run_id

    def log_params(self, values: Mapping[str, Any]) -> None:
        """Parameters of this run (nothing for a null run)."""
        if self.run_id is not None:
            log_params(values)

    def log_metrics(self, values: Mapping[str, float], step: int | None = None) -> None:
        """Finite metrics of this run (nothing for a null run)."""
        if self.run_id is not None:
            log_metrics(values, step=step)


@contextlib.contextmanager
def nested_run(parent: RunRef, run_name: str, tags: Mapping[str, str]) -> Iterator[TrackedRun]:
    """Open a run nested under ``parent`` (tag ``mlflow.parentRunId``) as the active run;
    ``parent`` is either not open in this process or the active run."""
    with mlflow.start_run(experiment_id=parent.experiment_id, run_name=run_name,
                          parent_run_id=parent.run_id, tags=dict(tags),
                          nested=mlflow.active_run() is not None) as run:
        yield TrackedRun(run.info.run_id)


@contextlib.contextmanager
def null_run() -> Iterator[TrackedRun]:
    """A stand-in for :func:`nested_run` when tracking is off: opens nothing, logs nothing."""
    yield TrackedRun(None)


class RunRegistry(Protocol):
    """Where the workers sharing one run publish its id (e.g. an Optuna study's attributes)."""

    def published(self) -> str | None:
        """The id published so far, or None."""
        ...

    def publish(self, run_id: str) -> None:
        """Publish ``run_id`` (the last writer wins)."""
        ...


def shared_run(stage: str, params: Mapping[str, Any], root: Path, scenario: str,
               registry: RunRegistry, tags: Mapping[str, str], settle_s: float) -> RunRef:
    """The one run that several workers share, created by the first of them.

    A worker adopts the published run while it is alive. Otherwise it opens and closes a stage
    run (:func:`stage_run`, with ``tags``), publishes its id, waits ``settle_s`` seconds and
    adopts whatever id is published then; a worker whose run lost that race deletes it. Later
    runs nest under the shared one (:func:`nested_run`) and :func:`log_to_run` adds to it.

    Args:
        stage: Stage name and run name.
        params: Logged flattened, as by :func:`stage_run`.
        root: Repository root (where ``mlflow.db`` lives by default).
        scenario: ``data.scenario``, logged as a tag.
        registry: Where the workers publish the run id.
        tags: More tags of a created run.
        settle_s: Seconds to wait after publishing before reading the winner back.
    """
    open_store(root)
    client = MlflowClient()
    published = registry.published()
    run_id = published if published and _run_alive(client, published) else None
    if run_id is None:
        with stage_run(stage, params, root, scenario) as run:
            mlflow.set_tags(dict(tags))
            mine = run.info.run_id
        registry.publish(mine)
        time.sleep(settle_s)
        winner = registry.published()
        run_id = mine if winner is None else winner
        if run_id != mine:
            client.delete_run(mine)
    return RunRef(run_id, client.get_run(run_id).info.experiment_id)


def _run_alive(client: MlflowClient, run_id: str) -> bool:
    try:
        return bool(client.get_run(run_id).info.lifecycle_stage == "active")
    except Exception:  # another tracking server, or the run was purged
        return False


def log_to_run(run_id: str, metrics: Mapping[str, float], artifacts: Sequence[Path],
               folder: str) -> None:
    """Finite ``metrics`` and the existing files among ``artifacts`` (under ``folder``) on the
    run ``run_id``, active or finished."""
    client = MlflowClient()
    for key, value in metrics.items():
        if isinstance(value, (int, float)) and math.isfinite(float(value)):
            client.log_metric(run_id, key, float(value))
    for path in artifacts:
        if path.is_file():
            client.log_artifact(run_id, str(path), folder)


def mark_killed(run_id: str) -> None:
    """Mark the run ``run_id`` killed (best effort: it may live on another tracking server)."""
    try:
        MlflowClient().set_terminated(run_id, status="KILLED")
    except Exception:  # best effort: the run may live on another tracking server
        log.debug("could not mark MLflow run %s killed", run_id)


class MlflowWriter(KVWriter):
    """An SB3 ``KVWriter`` that sends every numeric logger value to the active MLflow run.

    Plug it in with ``model.set_logger(Logger(None, [MlflowWriter(), ...]))``; each
    ``logger.dump(step)`` becomes one ``mlflow.log_metrics(..., step=step)`` call. Keys keep SB3's
    names (``rollout/ep_rew_mean``, ``train/value_loss``, ``time/fps``).
    """

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]],
              step: int = 0) -> None:
        """Log the numeric values of one dump at ``step``."""
        values: dict[str, float] = {}
        for key, value in key_values.items():
            excluded = key_excluded.get(key)
            if excluded is not None and "mlflow" in excluded:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                # Tensors and numpy scalars arrive too; strings and videos are skipped.
                try:
                    value = float(value)  # type: ignore[arg-type]
                except (TypeError, ValueError):
                    continue
            values[key] = float(value)
        log_metrics(values, step=step)

    def close(self) -> None:
        """Nothing to release: the run is closed by :func:`stage_run`."""
