"""Reports of the search: the Pareto front and every trial as CSV, and the front's ranking.

``study.best_trials`` (over the trials of every worker) goes to ``reports/hpo/pareto_front.csv``,
every trial to ``reports/hpo/trials.csv``; :func:`rank_front` orders the front for the
selection (discovery, then coverage, then survival).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import optuna
import pandas as pd
from optuna.trial import FrozenTrial

from floodrl import paths
from floodrl.experiment.hpo_space import flat_config
from floodrl.experiment.hpo_study import ATTR_CONFIG, ATTR_REJECTED, ATTR_WORKER, OBJECTIVES
from floodrl.io import OutputSet, write_csv_atomic

# Floats in the report CSVs, as in the other stages' tables.
FLOAT_FORMAT = "%.6g"


def _trial_row(trial: FrozenTrial) -> dict[str, Any]:
    row: dict[str, Any] = {"number": trial.number}
    values = trial.values or [math.nan] * len(OBJECTIVES)
    row.update(dict(zip(OBJECTIVES, values, strict=True)))
    row["val_crash_rate"] = trial.user_attrs.get("val_crash_rate", math.nan)
    row.update(flat_config(trial.user_attrs.get(ATTR_CONFIG, {})))
    for name, value in trial.params.items():
        if name not in row:
            row[name] = value  # increments (reward.destroyed_minus_damaged)
    return row


def _columns(rows: Sequence[Mapping[str, Any]], head: Sequence[str]) -> list[str]:
    columns = list(head)
    for row in rows:
        columns += [c for c in row if c not in columns]
    return columns


def front_frame(study: optuna.Study) -> pd.DataFrame:
    """The Pareto front: one row per trial of ``study.best_trials`` (number, objectives,
    validation crash rate, the resolved parameters, then the sampled increments)."""
    rows = [_trial_row(t) for t in sorted(study.best_trials, key=lambda t: t.number)]
    return pd.DataFrame(rows, columns=_columns(rows, ["number", *OBJECTIVES, "val_crash_rate"]))


def trials_frame(study: optuna.Study) -> pd.DataFrame:
    """Every trial: state, worker, duration (seconds), retry origin, objectives and
    parameters."""
    rows = []
    for trial in study.get_trials(deepcopy=False):
        row = _trial_row(trial)
        duration = trial.duration.total_seconds() if trial.duration is not None else math.nan
        row.update({"state": trial.state.name, "worker": trial.user_attrs.get(ATTR_WORKER, ""),
                    "duration_s": duration,
                    "retry_of": trial.system_attrs.get("failed_trial", math.nan),
                    "rejected": trial.user_attrs.get(ATTR_REJECTED, "")})
        rows.append(row)
    head = ["number", "state", "worker", "duration_s", "retry_of", "rejected", *OBJECTIVES,
            "val_crash_rate"]
    return pd.DataFrame(rows, columns=_columns(rows, head))


def write_report_csv(frame: pd.DataFrame, path: Path) -> Path:
    """Write one report table atomically (no index, floats as ``%.6g``)."""
    return write_csv_atomic(frame, path, float_format=FLOAT_FORMAT)


def output_paths(root: Path, outputs: OutputSet | None) -> Callable[[Path], Path]:
    """Where to write an output given its path relative to ``root``: its staged path in
    ``outputs`` (the stage's :class:`floodrl.io.OutputSet`), or in place without one."""
    if outputs is not None:
        return outputs.path
    return lambda rel: Path(root) / rel


def write_study_reports(study: optuna.Study, root: Path,
                        outputs: OutputSet | None = None) -> pd.DataFrame:
    """Write ``reports/hpo/pareto_front.csv`` and ``trials.csv``; return the front.

    Args:
        study: The study (every worker's trials).
        root: Repository root.
        outputs: The stage's output set, to write the tables staged (default: in place).
    """
    at = output_paths(root, outputs)
    front = front_frame(study)
    write_report_csv(front, at(paths.HPO_FRONT_CSV))
    write_report_csv(trials_frame(study), at(paths.HPO_TRIALS_CSV))
    return front


def rank_front(trials: Sequence[FrozenTrial], n: int) -> list[FrozenTrial]:
    """The first ``n`` front trials by discovery, then coverage, then survival (descending)."""
    complete = [t for t in trials if t.values is not None]
    return sorted(complete, key=lambda t: (*(-v for v in t.values), t.number))[:n]
