"""The Optuna study of the search: storage, opening and joining it, workers, its MLflow run.

The default storage is ``sqlite:///<repo>/hpo/optuna.db``. ``--storage postgresql://…`` (or
``hpo.storage``) lets workers on several machines join one study. A running trial records a
heartbeat every ``hpo.heartbeat_interval_s``; when a worker dies (killed, preempted) its trial
is marked failed after ``hpo.grace_period_s`` by the next worker that asks for a trial and
re-queued with the same parameters (``max_retry`` times). Every state change is one database
transaction, so a kill never leaves a half-written trial. A study remembers a fingerprint of its
search configuration (space, budget, environment, tiles) and refuses workers configured
otherwise (:func:`claim_fingerprint`).

Workers of a cluster job start at the same moment, often on an empty database. On PostgreSQL
the creation of Optuna's schema and of the study is serialised by an advisory lock
(:func:`creation_lock`); the study's attributes that the first worker writes, and anything created
by other clients at the same time, are retried on the database's integrity error with a short
jittered backoff (:func:`retry_race`). The MLflow database is created once too
(:func:`open_tracking_store`).

The study is one MLflow run (``hpo``, tags ``optuna_study``, ``optuna_storage``): the first
worker of a study creates it and publishes its id in the study's user attributes; later workers
attach to it (:func:`study_run`). The search space itself is :mod:`floodrl.experiment.hpo_space`.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib.util
import json
import os
import random
import socket
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import optuna
import sqlalchemy
from mlflow.tracking import MlflowClient
from optuna.storages.journal import JournalFileBackend, JournalStorage
from optuna.trial import FrozenTrial, TrialState

from floodrl import paths
from floodrl.config import HPO_OBJECTIVES, Hpo, Params, as_dict
from floodrl.experiment.tracking import (
    RunRef,
    record_uri,
    redact_uri,
    relative_sqlite_uri,
    shared_run,
    tracking_uri,
)
from floodrl.io import write_json_atomic

OBJECTIVES = HPO_OBJECTIVES

# Attributes of a study and its trials.
ATTR_CONFIG = "config"
ATTR_FINGERPRINT = "floodrl_fingerprint"
ATTR_PARENT_RUN = "mlflow_parent_run_id"
ATTR_RUN = "mlflow_run_id"
ATTR_REJECTED = "rejected"
ATTR_WORKER = "worker"
ATTR_ORIGIN = "origin_trial"
CONSTRAINT = "reward_order"
# A worker stops after this many failed trials in a row: the cause is not the sample.
MAX_CONSECUTIVE_FAILURES = 3
# Seconds a worker waits after publishing the study's MLflow run before reading back the winner.
SETTLE_S = 1.0
# Errors of a trial that fail that trial only (a diverging sample, a NaN); others stop the worker.
TRIAL_ERRORS: tuple[type[Exception], ...] = (RuntimeError, ValueError, ArithmeticError)

# Errors of a database that another worker changes at the same moment: a row or a type created
# twice (integrity), a lock, deadlock or "table already exists" (operational), a study created
# twice. Retried RACE_TRIES times, after RACE_BACKOFF_S * 2**attempt seconds (jittered ±50 %).
RACE_ERRORS: tuple[type[Exception], ...] = (sqlalchemy.exc.IntegrityError,
                                            sqlalchemy.exc.OperationalError,
                                            optuna.exceptions.DuplicatedStudyError)
RACE_TRIES = 6
RACE_BACKOFF_S = 0.05
# The PostgreSQL advisory lock (one per database) around schema and study creation, and how
# long a worker waits for it (seconds).
CREATION_LOCK_KEY = int(hashlib.sha256(b"floodrl.experiment.hpo_study").hexdigest()[:15], 16)
CREATION_LOCK_TIMEOUT_S = 120

# Runs one trial and returns its objectives (what ``study.optimize`` calls).
Objective = Callable[[optuna.Trial], Sequence[float]]
T = TypeVar("T")


class HpoError(ValueError):
    """The study cannot be opened, run or selected from as asked."""


def worker_id() -> str:
    """``host:pid`` of this process (recorded on each trial)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def complete_trials(study: optuna.Study) -> list[FrozenTrial]:
    """The study's completed trials (any worker's)."""
    return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))


# --- Storage ---------------------------------------------------------------------------------


def storage_url(hpo: Hpo, root: Path) -> str:
    """The storage URL: ``hpo.storage`` or ``sqlite:///<root>/hpo/optuna.db``.

    A relative SQLite or journal path is taken relative to ``root``.
    """
    url = hpo.storage or f"sqlite:///{(Path(root).resolve() / paths.HPO_DB).as_posix()}"
    if url.startswith("sqlite:///") and not url.startswith("sqlite:////"):
        relative = url[len("sqlite:///"):]
        if relative and relative != ":memory:":
            url = f"sqlite:///{(Path(root).resolve() / relative).as_posix()}"
    elif "://" not in url and not Path(url).is_absolute():
        url = str(Path(root).resolve() / url)
    return url


def sqlalchemy_url(url: str) -> str:
    """``url`` with a PostgreSQL driver SQLAlchemy can load.

    SQLAlchemy 2.1 maps a bare ``postgresql://`` to psycopg 3; the project ships psycopg2
    (``psycopg2-binary``), so a bare URL is pinned to it unless psycopg 3 is installed.
    """
    if url.startswith(("postgresql://", "postgres://")):
        if importlib.util.find_spec("psycopg") is None:
            return "postgresql+psycopg2://" + url.split("://", 1)[1]
    return url


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else repr(error)


def retry_race(action: Callable[[], T]) -> T:
    """``action()``, retried on :data:`RACE_ERRORS` (another worker wrote the same thing at the
    same moment) with a jittered exponential backoff; the last try's error propagates.

    ``action`` must be safe to repeat: it reads what is stored before it writes.
    """
    for attempt in range(RACE_TRIES - 1):
        try:
            return action()
        except RACE_ERRORS:
            time.sleep(RACE_BACKOFF_S * 2 ** attempt * random.uniform(0.5, 1.5))
    return action()


@contextmanager
def creation_lock(url: str) -> Iterator[None]:
    """Hold this database's creation lock (PostgreSQL ``pg_advisory_lock``) while the body
    runs; other URLs need none. The lock is released when the body ends, or by the server when
    the holder dies (the session closes).

    Args:
        url: A SQLAlchemy URL (:func:`sqlalchemy_url`).

    Raises:
        HpoError: If the database cannot be reached, or another worker held the lock for
            :data:`CREATION_LOCK_TIMEOUT_S` seconds.
    """
    if not url.startswith("postgresql"):
        yield
        return
    engine = sqlalchemy.create_engine(url, poolclass=sqlalchemy.pool.NullPool)
    try:
        try:
            connection = engine.connect()
        except sqlalchemy.exc.SQLAlchemyError as error:
            raise HpoError(f"--storage {redact_uri(url)}: cannot open the study database "
                           f"({_first_line(error)})") from None
        try:
            connection.execute(sqlalchemy.text(
                f"SET lock_timeout = '{int(CREATION_LOCK_TIMEOUT_S)}s'"))
            connection.execute(sqlalchemy.text("SELECT pg_advisory_lock(:key)"),
                               {"key": CREATION_LOCK_KEY})
        except sqlalchemy.exc.SQLAlchemyError as error:
            connection.close()
            raise HpoError(f"--storage {redact_uri(url)}: cannot take the study-creation lock "
                           f"(another worker held it for {CREATION_LOCK_TIMEOUT_S} s?): "
                           f"{_first_line(error)}") from None
        try:
            yield
        finally:
            try:
                connection.execute(sqlalchemy.text("SELECT pg_advisory_unlock(:key)"),
                                   {"key": CREATION_LOCK_KEY})
            finally:
                connection.close()  # ends the session, and any lock it still holds
    finally:
        engine.dispose()


def schema_ready(url: str) -> bool:
    """Whether ``url`` holds Optuna's complete schema (its version row, and the alembic stamp
    that is the last step of its creation), so that opening a storage on it writes nothing."""
    engine = sqlalchemy.create_engine(url, poolclass=sqlalchemy.pool.NullPool)
    try:
        with engine.connect() as connection:
            return bool(connection.execute(sqlalchemy.text(
                "SELECT (SELECT count(*) FROM version_info) * "
                "(SELECT count(*) FROM alembic_version)")).scalar())
    except sqlalchemy.exc.SQLAlchemyError:  # no such table yet, or unreachable (reported later)
        return False
    finally:
        engine.dispose()


def make_storage(url: str, hpo: Hpo) -> optuna.storages.BaseStorage:
    """An Optuna storage for ``url``, with heartbeats and retry of trials whose worker died.

    Args:
        url: ``sqlite:///path``, ``postgresql://user:pw@host:port/db`` (any SQLAlchemy URL), or
            a journal file path ending in ``.log``/``.jsonl`` (one machine; no heartbeat).
        hpo: Heartbeat interval (seconds), grace period (seconds) and retries.

    Several workers may call this at once on an empty database: on PostgreSQL the schema is
    created under :func:`creation_lock`, elsewhere a creation that collides is retried. A
    complete schema is opened without the lock.

    Raises:
        HpoError: On an unsupported URL or a database that cannot be reached.
    """
    if url.endswith((".log", ".jsonl")) and "://" not in url:
        Path(url).parent.mkdir(parents=True, exist_ok=True)
        return JournalStorage(JournalFileBackend(url))
    if "://" not in url:
        raise HpoError(f"--storage {redact_uri(url)}: expected sqlite:///…, postgresql://… or a "
                       "journal file ….log")
    url = sqlalchemy_url(url)
    engine_kwargs: dict[str, Any]
    if url.startswith("sqlite:"):
        path = url[len("sqlite:///"):]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        # Several local workers may write at once: wait for the lock instead of failing.
        engine_kwargs = {"connect_args": {"timeout": 60}}
    else:
        engine_kwargs = {"pool_pre_ping": True}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        warnings.simplefilter("ignore", FutureWarning)
        retry = optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=hpo.max_retry)

        def create() -> optuna.storages.RDBStorage:
            return optuna.storages.RDBStorage(
                url, engine_kwargs=engine_kwargs,
                heartbeat_interval=hpo.heartbeat_interval_s, grace_period=hpo.grace_period_s,
                heartbeat_stale_trial_callback=retry)

        try:
            if not schema_ready(url):
                with creation_lock(url):
                    if not schema_ready(url):  # the first worker in creates the schema
                        return retry_race(create)
            return retry_race(create)  # the others open it side by side
        except HpoError:
            raise
        except Exception as error:  # SQLAlchemy/driver errors have no common base we can name
            raise HpoError(f"--storage {redact_uri(url)}: cannot open the study database "
                           f"({_first_line(error)})") from None


# --- The study -------------------------------------------------------------------------------


def sampler_seed(hpo: Hpo, n_existing: int, distributed: bool) -> int:
    """The TPE seed of this worker.

    A local study is reproducible: the seed depends only on ``hpo.seed`` and the number of
    trials already stored. Workers sharing a remote study also mix in host and process, so two
    of them joining at once do not draw the same random start-up trials.
    """
    entropy = [hpo.seed, n_existing]
    if distributed:
        entropy += [os.getpid(), int(hashlib.sha256(socket.gethostname().encode())
                                     .hexdigest()[:8], 16)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def open_study(url: str, hpo: Hpo, *, distributed: bool) -> optuna.Study:
    """Create the study ``hpo.study`` in ``url`` or load it (``load_if_exists``).

    Safe when several workers open a study that does not exist yet at the same moment: they
    create it once (under :func:`creation_lock` on PostgreSQL, retried elsewhere) and all load it.

    Raises:
        HpoError: If the storage cannot be opened or the stored study has other objectives.
    """
    storage = make_storage(url, hpo)
    existing: int | None = None  # trials of the stored study; None: no such study yet
    try:
        summaries = optuna.get_all_study_summaries(storage, include_best_trial=False)
        existing = next((s.n_trials for s in summaries if s.study_name == hpo.study), None)
    except Exception:  # a fresh database has no tables yet on some backends
        existing = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        sampler = optuna.samplers.TPESampler(
            seed=sampler_seed(hpo, existing or 0, distributed), multivariate=True,
            constant_liar=True, n_startup_trials=hpo.n_startup_trials)

        def create() -> optuna.Study:
            study = optuna.create_study(study_name=hpo.study, storage=storage, sampler=sampler,
                                        directions=["maximize"] * len(OBJECTIVES),
                                        load_if_exists=True)
            if study.metric_names is None:
                study.set_metric_names(list(OBJECTIVES))
            return study

        lock: AbstractContextManager[None] = (
            creation_lock(sqlalchemy_url(url)) if existing is None else nullcontext())
        try:
            with lock:
                study = retry_race(create)
        except HpoError:
            raise
        except ValueError as error:
            raise HpoError(f"study {hpo.study!r} in {redact_uri(url)}: {error}") from None
        except RACE_ERRORS as error:
            raise HpoError(f"study {hpo.study!r} in {redact_uri(url)}: cannot create or load "
                           f"it ({_first_line(error)})") from None
    if study.metric_names is not None and list(study.metric_names) != list(OBJECTIVES):
        raise HpoError(f"study {hpo.study!r} in {redact_uri(url)} optimises "
                       f"{study.metric_names}, not {list(OBJECTIVES)}")
    return study


def search_fingerprint(params: Params, hpo: Hpo, tiles_digest: str) -> str:
    """Hash of everything a trial's result depends on besides its sample.

    Workers and re-runs join a study only with the same fingerprint, so one study never mixes
    trials of different budgets, environments, tiles or search spaces. Searched parameters and
    machine settings (device, threads, progress bar) are left out.
    """
    def unsearched(section: str) -> dict[str, Any]:
        values = as_dict(getattr(params, section))
        return {k: v for k, v in values.items() if k not in hpo.space.get(section, {})}

    search = {
        "space": {s: {k: as_dict(d) for k, d in dims.items()}
                  for s, dims in hpo.space.items()},
        "order": list(hpo.order),
        "budget": [hpo.timesteps, hpo.eval_every_steps, hpo.eval_seeds],
        "objectives": list(OBJECTIVES),
        "env": {name: unsearched(name) for name in ("fleet", "sensor", "observation", "spawn",
                                                    "reward", "policy", "ppo")},
        "train": {k: v for k, v in as_dict(params.train).items()
                  if k in ("n_envs", "seed", "max_crash_rate")},
        "tiles": tiles_digest,
    }
    return hashlib.sha256(json.dumps(search, sort_keys=True).encode()).hexdigest()[:16]


def claim_fingerprint(study: optuna.Study, fingerprint: str, url: str) -> None:
    """Record ``fingerprint`` on a fresh study; refuse a study recorded with another one.

    When workers claim a fresh study at once, one records its fingerprint and the others
    compare theirs with it (a write that collides is retried after reading again).

    Raises:
        HpoError: If the study was made with another search configuration.
    """
    def claim() -> str:
        stored = study.user_attrs.get(ATTR_FINGERPRINT)
        if stored is None:
            study.set_user_attr(ATTR_FINGERPRINT, fingerprint)
            return fingerprint
        return str(stored)

    if retry_race(claim) != fingerprint:
        raise HpoError(f"study {study.study_name!r} in {redact_uri(url)} was made with another "
                       "search configuration (space, budget, environment or tiles); use another "
                       "--study name (or -S hpo.study=...)")


# --- Workers ---------------------------------------------------------------------------------


class StopWhenDone:
    """Stops a worker once the study holds ``target`` completed trials (any worker's), after
    ``max_attempts`` trials of its own, or after :data:`MAX_CONSECUTIVE_FAILURES` failed trials
    in a row (an Optuna ``study.optimize`` callback)."""

    def __init__(self, target: int, max_attempts: int) -> None:
        self.target = target
        self.max_attempts = max_attempts
        self.attempts = 0
        self.failures_in_row = 0

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        """Count ``trial`` and stop the study's optimisation loop when done."""
        self.attempts += 1
        if trial.state == TrialState.FAIL:
            self.failures_in_row += 1
        elif trial.state == TrialState.COMPLETE:
            self.failures_in_row = 0
        done = len(complete_trials(study))
        if (done >= self.target or self.attempts >= self.max_attempts
                or self.failures_in_row >= MAX_CONSECUTIVE_FAILURES):
            study.stop()


def optimize(study: optuna.Study, objective: Objective, n_trials: int | None,
             callbacks: Sequence[Callable[[optuna.Study, FrozenTrial], None]] = ()) -> None:
    """``study.optimize`` with this project's settings: :data:`TRIAL_ERRORS` fail only their
    trial, garbage collection after each trial, Optuna's experimental warnings silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.optimize(objective, n_trials=n_trials, callbacks=list(callbacks),
                       catch=TRIAL_ERRORS, gc_after_trial=True)


def reap_stale_trials(study: optuna.Study, objective: Objective, hpo: Hpo) -> None:
    """Before leaving, fail the trials of dead workers and run their retries.

    Optuna only looks for stale heartbeats when a trial starts, so the last worker could
    otherwise finish while a killed worker's trial is still RUNNING, and it would stay so
    until another worker joined. Waits at most one grace period for other RUNNING trials.
    """
    deadline = time.monotonic() + hpo.grace_period_s + 2 * hpo.heartbeat_interval_s
    while True:
        optuna.storages.fail_stale_trials(study)
        waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
        if waiting:
            optimize(study, objective, len(waiting))
            continue
        running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
        if not running or time.monotonic() > deadline:
            return
        time.sleep(max(0.5, float(hpo.heartbeat_interval_s)))


# --- The study's MLflow run ------------------------------------------------------------------


class _StudyRunRegistry:
    """The study's user attribute where its workers publish the study's MLflow run id."""

    def __init__(self, study: optuna.Study) -> None:
        self.study = study

    def published(self) -> str | None:
        value = self.study.user_attrs.get(ATTR_PARENT_RUN)
        return None if value is None else str(value)

    def publish(self, run_id: str) -> None:
        # Two workers publishing at once may both insert the attribute: the later one retries
        # as an update (the winner is whatever is published after the settling time).
        retry_race(lambda: self.study.set_user_attr(ATTR_PARENT_RUN, run_id))


def _logged_sections(params: Params, hpo: Hpo) -> dict[str, Any]:
    out: dict[str, Any] = {"hpo": as_dict(hpo), "profile": params.profile,
                           "data": {"scenario": params.data.scenario}}
    for name in ("fleet", "sensor", "observation", "reward", "spawn", "policy", "ppo", "train",
                 "evaluate"):
        out[name] = as_dict(getattr(params, name))
    return out


@contextmanager
def _file_lock(name: str) -> Iterator[None]:
    """An exclusive lock between the processes of this machine (``flock`` on a file named
    ``name`` in the temporary folder; released when the body ends or the process dies)."""
    with open(Path(tempfile.gettempdir()) / name, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def open_tracking_store(root: Path) -> None:
    """Open the MLflow tracking database, creating its tables once when workers start together.

    MLflow creates the tables of a new database when a client first opens it, and processes
    doing so at once collide ("table … already exists"). A SQLite database is opened under a
    lock of this machine, a PostgreSQL one under :func:`creation_lock`; the others then find the
    tables made (MLflow keeps the opened store for the process). A tracking server (``http``)
    creates its own.

    Raises:
        HpoError: If a PostgreSQL tracking database cannot be reached or locked.
    """
    uri = tracking_uri(root)
    lock: AbstractContextManager[None]
    if uri.startswith("sqlite:///"):
        lock = _file_lock(f"floodrl-mlflow-{hashlib.sha256(uri.encode()).hexdigest()[:16]}.lock")
    elif uri.startswith("postgresql"):
        lock = creation_lock(sqlalchemy_url(uri))
    else:
        return
    with lock:
        MlflowClient(uri)


def study_run(study: optuna.Study, params: Params, hpo: Hpo, root: Path, url: str,
              record: Path | None = None) -> RunRef:
    """The study's MLflow run (created by the first worker, :func:`tracking.shared_run`).

    Also writes ``record`` (default ``reports/hpo/mlflow.json``: run, experiment, study,
    redacted storage and tracking URIs), so the DVC stage points to the run.
    """
    open_tracking_store(root)
    run = shared_run("hpo", _logged_sections(params, hpo), root, params.data.scenario,
                     _StudyRunRegistry(study),
                     {"optuna_study": study.study_name, "optuna_storage": redact_uri(url)},
                     SETTLE_S)
    write_json_atomic(record or root / paths.HPO_RUN_RECORD, {
        "stage": "hpo", "run_id": run.run_id, "experiment_id": run.experiment_id,
        "study": study.study_name, "storage": relative_sqlite_uri(url, root),
        "tracking_uri": record_uri(root)})
    return run
