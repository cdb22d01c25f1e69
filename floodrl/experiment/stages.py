"""The learning stages of the DVC pipeline, gathered in one place (re-exports).

Each stage lives beside the code it runs — :func:`floodrl.experiment.train.run_train`,
:func:`floodrl.experiment.evaluate.run_evaluate`, :func:`floodrl.experiment.figures.run_figures`
— so that a DVC stage depends only on its own modules; the helpers they share are in
:mod:`floodrl.experiment.common`. This module keeps the names importable from one place.
"""

from __future__ import annotations

from floodrl.experiment.common import (
    AGENT,
    CHECKPOINTS,
    CURVES,
    DISCOVERY_CURVE,
    ENV_SECTIONS,
    EPISODES,
    FIGURE_FILES,
    FIGURES_DIR,
    LAWNMOWER,
    METRICS,
    MODEL,
    PAIRED,
    RUNS_DIR,
    TILE_INDEX,
    TILES_DIR,
    TRAIN_HISTORY,
    TRAIN_METRICS,
    lawnmower_factory,
    load_split,
    sections,
    tile_classes,
    write_csv,
)
from floodrl.experiment.evaluate import discovery_curve_frame, evaluate_methods, run_evaluate
from floodrl.experiment.figures import run_figures
from floodrl.experiment.train import run_train

__all__ = [
    "AGENT", "CHECKPOINTS", "CURVES", "DISCOVERY_CURVE", "ENV_SECTIONS", "EPISODES",
    "FIGURES_DIR", "FIGURE_FILES", "LAWNMOWER", "METRICS", "MODEL", "PAIRED", "RUNS_DIR",
    "TILES_DIR",
    "TILE_INDEX", "TRAIN_HISTORY", "TRAIN_METRICS", "discovery_curve_frame", "evaluate_methods",
    "lawnmower_factory", "load_split", "run_evaluate", "run_figures", "run_train", "sections",
    "tile_classes", "write_csv",
]
