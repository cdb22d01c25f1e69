"""Where each stage reads and writes, relative to the repository root.

``dvc.yaml`` declares the same paths (``tests/test_paths.py`` checks that they agree); code joins
them to a root (``root / paths.METRICS``) and never spells a literal of its own.
"""

from __future__ import annotations

import os
from pathlib import Path

SPLITS = ("train", "val", "test")

# params: all of params.yaml validated before any stage runs (every stage depends on the stamp)
PARAMS_OK = Path("data/params.ok")

# fetch → vectors → tiles
RAW_DIR = Path("data/raw/current")
CACHE_DIR = Path("data/raw/cache")
MANIFEST = RAW_DIR / "manifest.json"
VECTORS = Path("data/interim/vectors.gpkg")
TILES_DIR = Path("data/tiles")
TILE_INDEX = TILES_DIR / "index.gpkg"
FUSION_METRICS = Path("reports/fusion_metrics.json")
TILES_METRICS = Path("reports/tiles_metrics.json")
FIG1_TILE = Path("reports/figures/fig1_tile.png")

# train → evaluate → figures
MODELS_DIR = Path("models")
MODEL = MODELS_DIR / "agent.zip"
# The policy at step 0 of training: the clone of train.imitation (or the untrained start).
CLONE = MODELS_DIR / "clone.zip"
PRIOR = MODELS_DIR / "prior.skops"  # skops, not a pickle (PriorModel.save)
CHECKPOINTS = MODELS_DIR / "checkpoints"
BASELINES_DIR = MODELS_DIR / "baselines"
TRAIN_HISTORY = Path("reports/train/history.csv")
TRAIN_METRICS = Path("reports/train/metrics.json")
DIAGNOSIS = Path("reports/train/diagnosis.json")  # pipeline/diagnose.py (no DVC stage)
EPISODES = Path("reports/eval/episodes.csv")
CURVES = Path("reports/eval/curves.npz")
DISCOVERY_CURVE = Path("reports/eval/discovery_curve.csv")
METRICS = Path("reports/metrics.json")
HEADLINE = Path("reports/headline.json")  # the ~15 numbers dvc.yaml declares as metrics
PAIRED = Path("reports/eval/paired.json")
DECOMPOSITION = Path("reports/eval/decomposition.json")
DECOMPOSITION_MD = Path("reports/eval/decomposition.md")
FIGURES_DIR = Path("reports/figures")
FIGURE_FILES = {
    "fig1": "fig1_layers.png",
    "fig2": "fig2_observation.png",
    "fig3": "fig3_spawns.png",
    "fig4": "fig4_discovery_vs_coverage.png",
    "fig5": "fig5_time_to_discovery.png",
    "fig6": "fig6_trajectories.png",
    "gif": "episode.gif",
}
RUNS_DIR = Path("reports/mlflow")
STUDY_DIR = Path("reports/study")  # pipeline/study.py: runs × seeds aggregated, no DVC stage

# hpo (hpo/dvc.yaml, a DVC project of its own: not part of the default pipeline)
HPO_DIR = Path("hpo")
HPO_DB = HPO_DIR / "optuna.db"
HPO_WORK_DIR = HPO_DIR / "work"
HPO_REPORT_DIR = Path("reports/hpo")
HPO_FRONT_CSV = HPO_REPORT_DIR / "pareto_front.csv"
HPO_TRIALS_CSV = HPO_REPORT_DIR / "trials.csv"
HPO_CANDIDATE_EPISODES = HPO_REPORT_DIR / "candidates_episodes.csv"
HPO_SELECTION = HPO_REPORT_DIR / "selection.json"
HPO_FIG4 = HPO_REPORT_DIR / "fig4_candidates.png"
HPO_RUN_RECORD = HPO_REPORT_DIR / "mlflow.json"
HPO_MODEL = MODELS_DIR / "hpo_agent.zip"


def tile_store(split: str) -> Path:
    """The Zarr store of one split (``data/tiles/<split>.zarr``)."""
    return TILES_DIR / f"{split}.zarr"


def run_record(stage: str) -> Path:
    """The file holding a stage's MLflow run id (``reports/mlflow/<stage>.json``)."""
    return RUNS_DIR / f"{stage}.json"


# Where DVC copies the workspace for ``dvc exp run --temp`` and queued experiments
# (``<repo>/.dvc/tmp/exps/tmpXXXXXXXX``); DVC sets ``$DVC_ROOT`` to the original repository.
EXPERIMENT_TMP = (".dvc", "tmp", "exps")
DVC_ROOT_ENV = "DVC_ROOT"


def workspace_root(root: Path) -> Path | None:
    """The workspace a DVC temporary experiment folder ``root`` was copied from, or None.

    ``dvc exp run --temp`` and ``dvc queue start`` run the pipeline in a copy of the repository
    under ``<workspace>/.dvc/tmp/exps/``, where a relative path that leaves the repository
    (``../shared/data/…``) points elsewhere. The workspace is ``$DVC_ROOT`` (which DVC sets to
    the original repository for such runs) when ``root`` lies in its experiments folder, else
    the folder above ``.dvc/tmp/exps`` when ``root`` is inside one.
    """
    here = Path(root).resolve()
    env = os.environ.get(DVC_ROOT_ENV)
    if env:
        original = Path(env).resolve()
        if here != original and here.is_relative_to(original.joinpath(*EXPERIMENT_TMP)):
            return original
    parts = here.parts
    for i in range(len(parts) - len(EXPERIMENT_TMP), 0, -1):
        if parts[i:i + len(EXPERIMENT_TMP)] == EXPERIMENT_TMP and len(parts) > i + 3:
            return Path(*parts[:i])
    return None


def given_path_candidates(value: str | Path, root: Path) -> list[Path]:
    """Where a path given in ``params.yaml`` may lie, in the order to try.

    An absolute path is itself; a relative one is taken against ``root``, then, inside a DVC
    temporary experiment (:func:`workspace_root`), against the workspace it was copied from.
    """
    path = Path(value)
    if path.is_absolute():
        return [path]
    original = workspace_root(root)
    tried = [Path(root) / path]
    return tried if original is None else [*tried, original / path]
