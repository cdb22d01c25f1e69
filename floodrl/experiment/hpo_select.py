"""The selection after the search: retrain the front's best candidates, test them, pick one.

The first ``hpo.candidates`` trials of the front (:func:`floodrl.experiment.hpo_report.
rank_front`) are retrained with fresh seeds (``hpo.retrain_seed + k``) for
``hpo.retrain_timesteps`` and flown on every test tile × ``evaluate.n_seeds`` seeds beside the
Lawnmower, exactly like the train stage's agent. The chosen agent is the candidate whose
retrained model validates best (:func:`floodrl.experiment.validation.is_better`, the training's
rule), so the test tiles stay unseen by every choice; Fig. 4
(``reports/hpo/fig4_candidates.png``) marks it with a square. Retrained candidates are MLflow
runs nested under the study's run.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import optuna

from floodrl import paths
from floodrl.config import Hpo, Params, replace
from floodrl.experiment.hpo_figure import fig4_candidates
from floodrl.experiment.hpo_report import output_paths, rank_front, write_report_csv
from floodrl.experiment.hpo_space import TrialConfig, apply_config, flat_config
from floodrl.experiment.hpo_study import (
    ATTR_CONFIG,
    OBJECTIVES,
    HpoError,
    complete_trials,
    storage_url,
    study_run,
)
from floodrl.experiment.methods import LAWNMOWER, agent_method
from floodrl.experiment.rollout import run_episodes
from floodrl.experiment.stats import summarize
from floodrl.experiment.tracking import log_to_run, nested_run, null_run
from floodrl.experiment.train import imitation_teacher, train_agent
from floodrl.experiment.validation import is_better
from floodrl.io import OutputSet, write_atomic, write_json_atomic
from floodrl.tile import Tile

_REPORTED = ("discovery", "coverage", "crash_rate", "survival_steps")


def candidate_method(trial_number: int) -> str:
    """The method name of a retrained candidate in the episode table (``trial_12``)."""
    return f"trial_{trial_number}"


def run_selection(params: Params, root: Path, hpo: Hpo, study: optuna.Study,
                  train_tiles: Sequence[Tile], val_tiles: Sequence[Tile],
                  test_tiles: Sequence[Tile], baseline: Any,
                  tile_classes: Mapping[str, str] | None = None,
                  track: bool = True, outputs: OutputSet | None = None) -> dict[str, Any]:
    """Retrain the top front candidates with fresh seeds, test them beside the Lawnmower, draw
    Fig. 4 and pick the agent.

    Writes ``reports/hpo/candidates_episodes.csv``, ``fig4_candidates.png``,
    ``selection.json`` and ``models/hpo_agent.zip`` (the chosen model).

    Args:
        params: Base parameters (profile applied).
        root: Repository root.
        hpo: Search settings.
        study: The finished (or partly finished) study.
        train_tiles, val_tiles, test_tiles: The splits.
        baseline: The Lawnmower (a controller, or a factory taking the bank of environments).
        tile_classes: ``tile_id → class`` for the summary groups.
        track: Log the candidates as nested MLflow runs of the study's run.
        outputs: The stage's output set, to write the four files staged (default: in place).

    Returns:
        The selection summary written to ``reports/hpo/selection.json``.

    Raises:
        HpoError: If the study has no completed trial.
    """
    front = study.best_trials
    if not front:
        raise HpoError(f"study {study.study_name!r}: no completed trial to select from")
    candidates = rank_front(front, hpo.candidates)
    at = output_paths(root, outputs)
    parent = study_run(study, params, hpo, root, storage_url(hpo, root),
                       at(paths.HPO_RUN_RECORD)) if track else None
    timesteps = hpo.retrain_timesteps or params.train.total_timesteps
    work = Path(root) / paths.HPO_WORK_DIR / study.study_name
    entries: list[dict[str, Any]] = []
    for k, trial in enumerate(candidates):
        config: TrialConfig = trial.user_attrs[ATTR_CONFIG]
        sampled = apply_config(params, config)
        seed = hpo.retrain_seed + k
        cand = replace(sampled, train=replace(sampled.train, seed=seed,
                                              total_timesteps=timesteps, imitation=hpo.imitation))
        teacher = imitation_teacher(cand, train_tiles, val_tiles)
        folder = work / f"candidate-{trial.number}-seed{seed}"
        run = null_run() if parent is None else nested_run(
            parent, f"candidate-{trial.number}",
            {"stage": "hpo-candidate", "optuna_trial": str(trial.number),
             "optuna_study": study.study_name})
        with run as tracked:
            tracked.log_params({"trial_number": trial.number, "train.seed": seed,
                                "train.total_timesteps": timesteps, **flat_config(config)})
            result = train_agent(train_tiles, val_tiles, cand, folder / "model.zip",
                                 folder / "checkpoints", teacher=teacher)
            tracked.log_metrics({f"best_val_{key}": v for key, v in result.best.items()})
        entries.append({"method": candidate_method(trial.number), "trial": trial.number,
                        "seed": seed, "timesteps": timesteps, "model": folder / "model.zip",
                        "config": config,
                        "search": dict(zip(OBJECTIVES, trial.values, strict=True)),
                        "val": dict(result.best)})

    chosen: dict[str, Any] | None = None
    for entry in entries:
        if chosen is None or is_better(entry["val"], chosen["val"],
                                       params.train.max_crash_rate):
            chosen = entry
    assert chosen is not None

    methods: dict[str, Any] = {e["method"]: agent_method(e["model"], params, test_tiles)
                               for e in entries}
    methods[LAWNMOWER] = baseline
    seeds = [params.evaluate.seed + k for k in range(params.evaluate.n_seeds)]
    table = run_episodes(test_tiles, methods, seeds, fleet=params.fleet, sensor=params.sensor,
                         observation=params.observation, reward=params.reward,
                         spawn=params.spawn, spawn_mode=params.spawn.test,
                         tile_classes=tile_classes, deterministic=params.evaluate.deterministic)
    write_report_csv(table.rows, at(paths.HPO_CANDIDATE_EPISODES))
    summary = summarize(table.rows, params.evaluate.confidence)
    fig4_candidates(table.rows, chosen["method"], at(paths.HPO_FIG4),
                    params.evaluate.confidence, params.figures.dpi)
    chosen_model: Path = chosen["model"]
    write_atomic(at(paths.HPO_MODEL), lambda tmp: shutil.copyfile(chosen_model, tmp))

    overall = summary.get("all", {})
    selection = {
        "study": study.study_name,
        "n_complete": len(complete_trials(study)),
        "front_size": len(front),
        "chosen": {"method": chosen["method"], "trial": chosen["trial"],
                   "model": str(paths.HPO_MODEL), "rule": "best retrained validation (safest, "
                   "then most discovery), never the test tiles"},
        "candidates": [{k: (str(v) if k == "model" else v) for k, v in e.items()
                        if k != "model"} | {"test": overall.get(e["method"], {})}
                       for e in entries],
        "lawnmower": {"test": overall.get(LAWNMOWER, {})},
        "test": summary,
    }
    write_json_atomic(at(paths.HPO_SELECTION), selection)
    if parent is not None:
        log_to_run(parent.run_id, {
            "chosen_trial": float(chosen["trial"]),
            **{f"chosen_test_{m}": overall.get(chosen["method"], {}).get(m, {}).get("mean",
                                                                                      math.nan)
               for m in _REPORTED},
            **{f"lawnmower_test_{m}": overall.get(LAWNMOWER, {}).get(m, {}).get("mean",
                                                                                 math.nan)
               for m in _REPORTED},
        }, [at(p) for p in (paths.HPO_SELECTION, paths.HPO_CANDIDATE_EPISODES,
                                     paths.HPO_FIG4)], "hpo")
    return selection
