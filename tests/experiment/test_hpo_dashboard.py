"""A study you can open: rebuilt from its trials.csv, and a missing database refused cleanly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import optuna
import pandas as pd
import pytest

from floodrl.config import load_params
from floodrl.experiment.hpo_dashboard import checked_storage, rebuild_study
from floodrl.experiment.hpo_report import FLOAT_FORMAT, trials_frame
from floodrl.experiment.hpo_study import OBJECTIVES, HpoError

REPO = Path(__file__).resolve().parents[2]
KEPT = REPO / "reports" / "hpo_cpu12"


def _csv_text(study: optuna.Study) -> str:
    return trials_frame(study).to_csv(index=False, float_format=FLOAT_FORMAT)


def test_a_study_rebuilt_from_its_report_holds_the_same_trials(tmp_path: Path) -> None:
    small = tmp_path / "trials.csv"
    small.write_text("".join((KEPT / "trials.csv").read_text().splitlines(True)[:8]))
    params = load_params(REPO / "params.yaml")
    db = tmp_path / "optuna.db"
    rebuild_study(small, db, "s", params.hpo, params)
    study = optuna.load_study(study_name="s", storage=f"sqlite:///{db}")
    rows = pd.read_csv(small)
    assert len(study.trials) == len(rows) == 7
    assert [t.state.name for t in study.trials] == rows["state"].tolist()
    for trial, (_, row) in zip(study.trials, rows.iterrows(), strict=True):
        if row["state"] == "COMPLETE":
            assert trial.values == pytest.approx([row[k] for k in OBJECTIVES])
            assert trial.params["reward.crash"] == row["reward.crash"]
        else:
            assert trial.values is None and trial.user_attrs["rejected"] == row["rejected"]
    assert study.metric_names == list(OBJECTIVES)
    # The report of the rebuilt study is the report it was rebuilt from, byte for byte.
    assert _csv_text(study) == small.read_text()
    # Rebuilt again over the old one: replaced whole, not appended to.
    rebuild_study(small, db, "s", params.hpo, params)
    assert len(optuna.load_study(study_name="s", storage=f"sqlite:///{db}").trials) == 7


def test_the_kept_study_ships_as_a_database_that_opens() -> None:
    """``reports/hpo_cpu12/optuna.db`` (committed) is the study of its ``trials.csv``."""
    names = checked_storage(f"sqlite:///{KEPT / 'optuna.db'}", "floodrl-moo-cpu")
    assert names == ["floodrl-moo-cpu"]
    study = optuna.load_study(study_name="floodrl-moo-cpu",
                              storage=f"sqlite:///{KEPT / 'optuna.db'}")
    assert _csv_text(study) == (KEPT / "trials.csv").read_text()
    front = pd.read_csv(KEPT / "pareto_front.csv")
    assert sorted(t.number for t in study.best_trials) == sorted(front["number"])


def test_a_missing_or_empty_database_is_one_line_and_creates_nothing(tmp_path: Path) -> None:
    missing = tmp_path / "hpo" / "optuna.db"
    done = subprocess.run([sys.executable, "-m", "pipeline.hpo_dashboard", "--root", str(REPO),
                           "--db", str(missing), "--no-serve"], cwd=REPO, capture_output=True,
                          text=True, check=False, timeout=120)
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {missing}: no Optuna study"), lines
    assert not missing.exists() and not missing.parent.exists()
    empty = tmp_path / "empty.db"
    empty.touch()
    with pytest.raises(HpoError, match="empty.db: empty file, not an Optuna study database"):
        checked_storage(f"sqlite:///{empty}")
    other = tmp_path / "other.db"
    other.write_text("not sqlite at all, just text that is long enough to be a header" * 4)
    with pytest.raises(HpoError, match="other.db: not an Optuna study database"):
        checked_storage(f"sqlite:///{other}")
    assert empty.stat().st_size == 0
