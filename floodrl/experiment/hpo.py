"""Stage ``hpo``: multi-objective search over PPO and reward parameters (paper 4.1–4.2, 5.1).

An Optuna study with the TPE sampler (multivariate, constant liar for parallel workers)
maximises three objectives measured on the *validation* tiles with the test spawn
(``spawn.test``), never on the test tiles: discovery rate, coverage rate and survival steps
(decisions survived, at most 56). The stage runs this worker's share of the trials
(:func:`run_search`), writes the Pareto front and the trial table, then retrains and tests the
front's best candidates and picks the agent (:func:`run_hpo`). Workers on several machines share
one study through ``--storage postgresql://…`` and stop together once it holds ``hpo.n_trials``
completed trials (a worker's trial in flight may overshoot by one). Browse a study with
``optuna-dashboard <storage-url>`` (e.g. ``optuna-dashboard sqlite:///hpo/optuna.db``).

The parts, each in its module:

- :mod:`floodrl.experiment.hpo_space`: the search space of ``params.yaml`` (paper Table 1).
- :mod:`floodrl.experiment.hpo_study`: storage, study, fingerprint, workers, the study's MLflow
  run.
- :mod:`floodrl.experiment.hpo_objective`: one trial (sample, reject or train, validate).
- :mod:`floodrl.experiment.hpo_report`: the front and trial CSVs, the front's ranking.
- :mod:`floodrl.experiment.hpo_select`: retraining, testing and choosing the candidates.
- :mod:`floodrl.experiment.hpo_figure`: Fig. 4.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import optuna

from floodrl import paths
from floodrl.config import Hpo, Params, apply_profile
from floodrl.experiment import stage_inputs
from floodrl.experiment.hpo_objective import (
    TrainAndValidate,
    TrialObjective,
    ppo_train_and_validate,
)
from floodrl.experiment.hpo_report import output_paths, write_study_reports
from floodrl.experiment.hpo_select import run_selection
from floodrl.experiment.hpo_study import (
    MAX_CONSECUTIVE_FAILURES,
    HpoError,
    StopWhenDone,
    claim_fingerprint,
    complete_trials,
    open_study,
    optimize,
    reap_stale_trials,
    search_fingerprint,
    storage_url,
    study_run,
)
from floodrl.experiment.methods import lawnmower_factory
from floodrl.experiment.prior_channels import attach_prior, fit_prior, uses_context
from floodrl.experiment.tracking import log_to_run, redact_uri
from floodrl.experiment.train import tiles_digest
from floodrl.io import OutputSet, staged_outputs

log = logging.getLogger(__name__)

# What every search writes (a ``--search-only`` worker too), then what the selection adds: the
# outs of hpo/dvc.yaml. The stage writes them as one set (floodrl.io.OutputSet).
HPO_SEARCH_OUTPUTS = (paths.HPO_FRONT_CSV, paths.HPO_TRIALS_CSV, paths.HPO_RUN_RECORD)
HPO_OUTPUTS = (*HPO_SEARCH_OUTPUTS, paths.HPO_CANDIDATE_EPISODES, paths.HPO_FIG4,
               paths.HPO_SELECTION, paths.HPO_MODEL)


def run_search(params: Params, root: Path, hpo: Hpo,
               train_and_validate: TrainAndValidate, tiles_digest: str,
               track: bool = True, outputs: OutputSet | None = None) -> optuna.Study:
    """Join or create the study and work until it holds ``hpo.n_trials`` completed trials.

    Args:
        params: Base parameters (profile applied).
        root: Repository root (default storage, work folders, MLflow database).
        hpo: Search settings (CLI overrides applied).
        train_and_validate: The trial objective (see
            :func:`floodrl.experiment.hpo_objective.ppo_train_and_validate`).
        tiles_digest: Digest of the training and validation tiles (part of the fingerprint).
        track: Log the study and its trials to MLflow.
        outputs: The stage's output set, to write ``reports/hpo/mlflow.json`` staged (default:
            in place).

    Returns:
        The study, with every worker's trials.

    Raises:
        HpoError: On a storage or fingerprint problem, or when this worker's trials keep failing.
    """
    url = storage_url(hpo, root)
    study = open_study(url, hpo, distributed=hpo.storage is not None)
    claim_fingerprint(study, search_fingerprint(params, hpo, tiles_digest), url)
    record = output_paths(root, outputs)(paths.HPO_RUN_RECORD)
    parent = study_run(study, params, hpo, root, url, record) if track else None
    log.info("study %r in %s; browse with: optuna-dashboard %s", hpo.study, redact_uri(url),
             redact_uri(url))
    done = len(complete_trials(study))
    if done >= hpo.n_trials:
        log.info("study %r already holds %d completed trials", hpo.study, done)
        return study
    objective = TrialObjective(params, hpo, train_and_validate,
                               Path(root) / paths.HPO_WORK_DIR / hpo.study, parent)
    stopper = StopWhenDone(hpo.n_trials, max_attempts=20 * (hpo.n_trials - done) + 20)
    optimize(study, objective, None, callbacks=[stopper])
    if stopper.failures_in_row >= MAX_CONSECUTIVE_FAILURES:
        raise HpoError(f"study {hpo.study!r}: {stopper.failures_in_row} trials in a row failed "
                       f"on this worker (last: {objective.last_error or 'see the log'})")
    if hpo.storage is not None:
        reap_stale_trials(study, objective, hpo)
    return study


def log_front(study: optuna.Study, params: Params, hpo: Hpo, root: Path,
              outputs: OutputSet | None = None) -> None:
    """Front size and completed trials on the study's MLflow run, with the CSV reports (read
    from ``outputs``, the stage's output set, where given)."""
    at = output_paths(root, outputs)
    parent = study_run(study, params, hpo, root, storage_url(hpo, root), at(paths.HPO_RUN_RECORD))
    log_to_run(parent.run_id, {"n_complete": float(len(complete_trials(study))),
                               "front_size": float(len(study.best_trials))},
               [at(paths.HPO_FRONT_CSV), at(paths.HPO_TRIALS_CSV)], "hpo")


def run_hpo(params: Params, root: Path, hpo: Hpo | None = None, *, search: bool = True,
            select: bool = True,
            train_and_validate: TrainAndValidate | None = None,
            baseline: Any = None) -> dict[str, Any]:
    """The ``hpo`` stage: search (this worker's share), write the front, then select.

    Args:
        params: All parameters as loaded (the profile is applied here).
        root: Repository root: tiles under ``data/tiles``, reports under ``reports/hpo``.
        hpo: Search settings; ``params.hpo`` by default (the CLI passes its overrides here).
        search: Run trials until the study holds ``hpo.n_trials`` completed ones.
        select: Retrain and test the front candidates, draw Fig. 4.
        train_and_validate: Trial objective; PPO on the stored tiles by default.
        baseline: The Lawnmower; ``floodrl.planners.lawnmower`` by default.

    Its outputs (:data:`HPO_OUTPUTS`; :data:`HPO_SEARCH_OUTPUTS` without ``select``) are
    written aside and moved into place together at the end: a failure, a read-only folder or a
    full disk leaves the previous set whole (the study itself persists in its storage). The
    tiles are checked and the folders found writable before the first trial.

    Returns:
        ``{"front": [...], "selection": {...}}`` (selection only when ``select``).

    Raises:
        HpoError: Without training, validation or (to select) test tiles, or as
            :func:`run_search` and :func:`floodrl.experiment.hpo_select.run_selection` do.
        OSError: If an output cannot be written; ``filename`` names it.
    """
    params = apply_profile(params)
    hpo = hpo or params.hpo
    root = Path(root)
    train_tiles = stage_inputs.load_split(params, root, "train")
    val_tiles = stage_inputs.load_split(params, root, "val")
    if not train_tiles or not val_tiles:
        raise HpoError(f"{root / paths.TILES_DIR}: the search needs training and validation "
                       "tiles")
    test_tiles = stage_inputs.load_split(params, root, "test") if select else []
    if select and not test_tiles:
        raise HpoError(f"{root / paths.tile_store('test')}: no test tiles")
    digest = tiles_digest(train_tiles) + tiles_digest(val_tiles)
    out: dict[str, Any] = {}
    # Made (its folders checked writable) before the prior is fitted and the first trial runs.
    with staged_outputs(root, HPO_OUTPUTS if select else HPO_SEARCH_OUTPUTS) as outputs:
        if uses_context(params.observation):
            prior = fit_prior(params, train_tiles, val_tiles)
            train_tiles, val_tiles, test_tiles = (attach_prior(tiles, prior) for tiles in
                                                  (train_tiles, val_tiles, test_tiles))
        if search:
            study = run_search(
                params, root, hpo,
                train_and_validate or ppo_train_and_validate(train_tiles, val_tiles), digest,
                outputs=outputs)
        else:
            url = storage_url(hpo, root)
            study = open_study(url, hpo, distributed=hpo.storage is not None)
            claim_fingerprint(study, search_fingerprint(params, hpo, digest), url)
        front = write_study_reports(study, root, outputs)
        log_front(study, params, hpo, root, outputs)
        out["front"] = front.to_dict(orient="records")
        if select:
            classes = (stage_inputs.tile_classes(root) if (root / paths.TILE_INDEX).exists()
                       else {})
            if baseline is None:
                baseline = lawnmower_factory(params, test_tiles[0].size_m[1])
            out["selection"] = run_selection(params, root, hpo, study, train_tiles, val_tiles,
                                             test_tiles, baseline, classes, outputs=outputs)
    return out
