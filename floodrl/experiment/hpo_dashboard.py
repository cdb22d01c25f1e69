"""An Optuna study you can open: checked before a dashboard touches it, or rebuilt from a report.

``optuna-dashboard sqlite:///hpo/optuna.db`` on a clone where the search never ran fails with a
raw ``StorageInternalError`` traceback and leaves a 0-byte database behind (SQLite creates the
file it is asked to open). :func:`checked_storage` refuses a missing, empty or non-Optuna
database with one line naming the file, and creates nothing.

A study kept only as its report (``trials.csv``, :func:`floodrl.experiment.hpo_report.
trials_frame`: state, worker, duration, objectives and resolved parameters of every trial) is
rebuilt into a SQLite study by :func:`rebuild_study`: each row becomes a trial with the state,
objective values, sampled parameters (with the distributions of ``hpo.space``, so the
dashboard's parameter plots have their ranges), reward-order constraint, resolved
configuration, worker and rejection reason of the original, and its duration (the original
start times are not in the report: trials are laid end to end from a fixed start).
"""

from __future__ import annotations

import datetime as dt
import math
import sqlite3
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import optuna
import pandas as pd
from optuna.distributions import BaseDistribution, FloatDistribution, IntDistribution
from optuna.trial import TrialState

from floodrl.config import Hpo, Params
from floodrl.experiment.hpo_space import TrialConfig, dimensions, order_violation
from floodrl.experiment.hpo_study import (
    ATTR_CONFIG,
    ATTR_REJECTED,
    ATTR_WORKER,
    CONSTRAINT,
    OBJECTIVES,
    HpoError,
)
from floodrl.io import atomic_path

# Where rebuilt trials start (the report keeps durations, not times): a fixed, plainly
# artificial instant, so two rebuilds of one report hold the same trials.
REBUILT_START = dt.datetime(2000, 1, 1)
# Study attribute naming the report a rebuilt study was made from.
ATTR_REBUILT_FROM = "rebuilt_from"
_STATES = {state.name: state for state in (TrialState.COMPLETE, TrialState.PRUNED,
                                           TrialState.FAIL)}


def sqlite_path(url: str) -> Path | None:
    """The file of a ``sqlite:///`` URL (relative paths as given), or None for another URL."""
    if not url.startswith("sqlite:///"):
        return None
    return Path(url[len("sqlite:///"):])


def checked_storage(url: str, study: str | None = None) -> list[str]:
    """Check that ``url`` holds Optuna studies without creating anything; return their names.

    Only a SQLite URL is checked (a server database is left to Optuna).

    Args:
        url: Optuna storage URL (``sqlite:///hpo/optuna.db``).
        study: A study that must be among them, if given.

    Raises:
        HpoError: One line naming the file, if it is missing, empty or not an Optuna
            database, or lacks ``study``.
    """
    path = sqlite_path(url)
    if path is None:
        return []
    hint = ("run the search (`dvc --cd hpo repro`) or rebuild a study from its report "
            "(`python -m pipeline.hpo_dashboard --trials reports/hpo_cpu12/trials.csv`)")
    if not path.is_file():
        raise HpoError(f"{path}: no Optuna study database there; {hint}")
    if path.stat().st_size == 0:
        raise HpoError(f"{path}: empty file, not an Optuna study database; {hint}")
    try:
        # Read-only: SQLite must not create or change the file.
        with sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True) as db:
            names = [row[0] for row in db.execute("SELECT study_name FROM studies")]
    except sqlite3.Error as error:
        raise HpoError(f"{path}: not an Optuna study database ({error})") from None
    if study is not None and study not in names:
        raise HpoError(f"{path}: no study {study!r} (it holds {names})")
    return names


def _distributions(hpo: Hpo, params: Params) -> dict[str, BaseDistribution]:
    """The Optuna distribution of each sampled dimension of ``hpo.space``."""
    out: dict[str, BaseDistribution] = {}
    for dim in dimensions(hpo):
        if dim.optuna_name is None:
            continue
        spec = dim.dim
        assert spec.low is not None and spec.high is not None  # validated by config.Hpo
        current = getattr(getattr(params, dim.section), dim.key)
        if isinstance(current, int) and not isinstance(current, bool):
            out[dim.optuna_name] = IntDistribution(
                int(spec.low), int(spec.high), log=spec.log,
                step=int(spec.step) if spec.step is not None else 1)
        else:
            out[dim.optuna_name] = FloatDistribution(float(spec.low), float(spec.high),
                                                     log=spec.log, step=spec.step)
    return out


def _number(value: Any) -> float | None:
    """A finite float of a CSV cell, or None for an empty one."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def _on_grid(value: float, distribution: BaseDistribution) -> float | int:
    """``value`` (printed with 6 digits in the report) put back on its distribution's grid."""
    if isinstance(distribution, IntDistribution):
        return int(round(value))
    assert isinstance(distribution, FloatDistribution)
    if distribution.step is not None:
        steps = round((value - distribution.low) / distribution.step)
        value = round(distribution.low + steps * distribution.step, 12)
    return min(max(value, distribution.low), distribution.high)


def _trial(row: Mapping[str, Any], start: dt.datetime, hpo: Hpo, params: Params,
           distributions: Mapping[str, BaseDistribution], where: str) -> optuna.trial.FrozenTrial:
    state = _STATES.get(str(row["state"]))
    if state is None:
        raise HpoError(f"{where}: state {row['state']!r}; expected one of {sorted(_STATES)}")
    values = [_number(row.get(key)) for key in OBJECTIVES]
    sampled = {name: _on_grid(float(row[name]), dist) for name, dist in distributions.items()
               if _number(row.get(name)) is not None}
    config: TrialConfig = {}
    for dim in dimensions(hpo):
        value = _number(row.get(f"{dim.section}.{dim.key}"))
        if value is not None:
            current = getattr(getattr(params, dim.section), dim.key)
            config.setdefault(dim.section, {})[dim.key] = (
                int(value) if isinstance(current, int) and not isinstance(current, bool)
                else value)
    user_attrs: dict[str, Any] = {ATTR_CONFIG: config}
    for attr, column in ((ATTR_WORKER, "worker"), (ATTR_REJECTED, "rejected")):
        if isinstance(row.get(column), str) and row[column]:
            user_attrs[attr] = row[column]
    crash = _number(row.get("val_crash_rate"))
    if crash is not None:
        user_attrs["val_crash_rate"] = crash
    retry_of = _number(row.get("retry_of"))
    system_attrs = {} if retry_of is None else {"failed_trial": int(retry_of)}
    violation = order_violation(config, hpo, params) if config else -math.inf
    duration = _number(row.get("duration_s")) or 0.0
    complete = state == TrialState.COMPLETE
    if complete and any(v is None for v in values):
        raise HpoError(f"{where}: a COMPLETE trial without all of {list(OBJECTIVES)}")
    trial = optuna.trial.create_trial(
        state=state, values=[float(v) for v in values if v is not None] if complete else None,
        params=sampled, distributions={k: distributions[k] for k in sampled},
        user_attrs=user_attrs, system_attrs=system_attrs,
        constraints={CONSTRAINT: max(violation, 0.0)} if math.isfinite(violation) else None)
    trial.datetime_start = start
    trial.datetime_complete = start + dt.timedelta(seconds=duration)
    return trial


def rebuild_study(trials_csv: Path, db: Path, study_name: str, hpo: Hpo,
                  params: Params) -> optuna.Study:
    """Rebuild a study from its ``trials.csv`` into the SQLite database ``db`` (replaced whole).

    Args:
        trials_csv: The report (``reports/hpo_cpu12/trials.csv``).
        db: The database to write (``reports/hpo_cpu12/optuna.db``); written aside and moved into
            place, so a failure leaves the previous one.
        study_name: The study's name in the database.
        hpo: The search settings the study ran with (its ``space`` gives the distributions).
        params: The base parameters (which parameters are integers, the reward order).

    Returns:
        The rebuilt study, loaded from ``db``.

    Raises:
        HpoError: Naming the file (and row), if the report is missing or malformed.
    """
    if not trials_csv.is_file():
        raise HpoError(f"{trials_csv}: trial report not found")
    try:
        frame = pd.read_csv(trials_csv, dtype={"worker": str, "rejected": str},
                            keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as error:
        raise HpoError(f"{trials_csv}: not a trial table ({error})") from None
    missing = [c for c in ("number", "state", *OBJECTIVES) if c not in frame.columns]
    if missing:
        raise HpoError(f"{trials_csv}: no column {missing[0]!r} (not a trials.csv of the "
                       "HPO stage)")
    distributions = _distributions(hpo, params)
    trials = []
    start = REBUILT_START
    for index, row in enumerate(frame.sort_values("number").to_dict("records")):
        where = f"{trials_csv}: row {index + 2}"
        try:
            trial = _trial({str(k): v for k, v in row.items()}, start, hpo, params,
                           distributions, where)
        except HpoError:
            raise
        except (ValueError, TypeError) as error:  # a cell that is not a number
            raise HpoError(f"{where}: {error}") from None
        trials.append(trial)
        assert trial.datetime_complete is not None
        start = trial.datetime_complete
    with atomic_path(db) as staged:
        storage = optuna.storages.RDBStorage(f"sqlite:///{staged.resolve().as_posix()}")
        study = optuna.create_study(study_name=study_name, storage=storage,
                                    directions=["maximize"] * len(OBJECTIVES))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            study.set_metric_names(list(OBJECTIVES))
        study.set_user_attr(ATTR_REBUILT_FROM, trials_csv.name)
        study.add_trials(trials)
        storage.engine.dispose()  # every connection closed before the file moves into place
    return optuna.load_study(study_name=study_name, storage=f"sqlite:///{db.resolve()}")
