"""The damage-prior maps attached to tiles for the agent's context channels (not in the paper).

With ``observation.context_window_m`` set, every drone's observation carries three more
channels (:mod:`floodrl.sim.env`): the damage prior of the tile's static layers over the layer
window, and the prior and the coverage history over a window wide enough to see the whole
tile. The prior is the same model the prior-based baselines use
(:mod:`floodrl.experiment.prior_model`), fitted on the training tiles only by the ``train``
stage and saved beside the agent (``models/prior.skops``), so that evaluation and the figures
show the agent exactly the maps it was trained with.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from floodrl import paths
from floodrl.config import Observation, Params
from floodrl.experiment.prior_model import PriorModel, fit_prior_model, static_layers
from floodrl.geo.tiles import LazyTiles
from floodrl.tile import Tile

log = logging.getLogger(__name__)


def uses_context(observation: Observation) -> bool:
    """Whether the observation has the context channels (and so its tiles need a prior)."""
    return observation.context_window_m is not None


def fit_prior(params: Params, train_tiles: Sequence[Tile], val_tiles: Sequence[Tile]
              ) -> PriorModel:
    """Fit the damage prior (``baselines.prior``, seed ``baselines.seed``) on ``train_tiles``;
    ``val_tiles`` only score it (``report["val"]``)."""
    started = time.perf_counter()
    model = fit_prior_model(train_tiles, params.baselines.prior, params.reward.target_min_grade,
                            params.baselines.seed, val_tiles)
    model.report["fit_s"] = round(time.perf_counter() - started, 2)
    auc = model.report.get("val", {}).get("roc_auc")
    log.info("prior model: validation ROC-AUC %s",
             "n/a" if auc is None else f"{float(auc):.3f}")
    return model


def attach_prior(tiles: Sequence[Tile], model: PriorModel) -> list[Tile]:
    """The tiles with ``Tile.prior`` set to ``model``'s ``(H, W)`` damage probabilities.

    Only the static layers are read (never the damage); tiles sharing an id share one map.
    """
    maps: dict[str, NDArray[np.float32]] = {}
    out = []
    for tile in tiles:
        if tile.tile_id not in maps:
            maps[tile.tile_id] = model.predict_map(static_layers(tile))
        out.append(dataclasses.replace(tile, prior=maps[tile.tile_id]))
    return out


def attach_prior_lazily(tiles: LazyTiles, model: PriorModel) -> LazyTiles:
    """The lazily read ``tiles`` with ``model``'s prior attached to each tile when it is read
    (:func:`attach_prior` of that tile; the maps of the tiles the reader keeps, no more, are in
    memory)."""
    def prepare(tile: Tile) -> Tile:
        return dataclasses.replace(tile, prior=model.predict_map(static_layers(tile)))

    return tiles.with_prepare(prepare)


def saved_prior(root: Path) -> PriorModel | None:
    """The train stage's prior of the repository at ``root`` (``models/prior.skops``), or None
    where it has not been written.

    Raises:
        ValueError: If the file is there but corrupt or holds untrusted types.
    """
    path = Path(root) / paths.PRIOR
    return PriorModel.load(path) if path.is_file() else None


def context_tiles(tiles: Sequence[Tile], observation: Observation, prior_path: Path,
                  prior: PriorModel | None = None) -> list[Tile]:
    """``tiles`` ready for ``observation``: unchanged without context channels, else with the
    prior saved at ``prior_path`` attached (``prior``, when given, is that file already read).

    Raises:
        ValueError: If the context channels are on and the prior file is missing or corrupt.
    """
    if not uses_context(observation):
        return list(tiles)
    if prior is not None:
        return attach_prior(tiles, prior)
    if not Path(prior_path).is_file():
        raise ValueError(f"{prior_path}: prior model file not found; "
                         "observation.context_window_m needs the train stage's prior "
                         "(run `dvc repro train`)")
    return attach_prior(tiles, PriorModel.load(prior_path))
