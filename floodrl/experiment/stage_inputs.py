"""What the learning stages read: the tile splits, the tile classes and the params they log.

``train``, ``evaluate``, ``figures`` and ``hpo`` load their tiles from the Zarr stores of the
``tiles`` stage (``data/tiles/<split>.zarr``, refusing a store made for another grid; ``train``
reads its training split lazily, :func:`open_split`), label them
from the tile index (``data/tiles/index.gpkg``) and log the params sections they read to MLflow.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from floodrl import paths
from floodrl.config import Params, as_dict
from floodrl.geo.tiles import LazyTiles, read_tile_classes, read_tiles
from floodrl.tile import Tile

# The params sections the environment reads (every stage that flies episodes logs them).
ENV_SECTIONS = ("fleet", "sensor", "observation", "reward", "spawn")


def load_split(params: Params, root: Path, split: str) -> list[Tile]:
    """The tiles of one split (``train``, ``val`` or ``test``) under the repository ``root``.

    Raises:
        floodrl.geo.tiles.TileSetError: If the store is missing, unreadable or of another grid
            size or resolution (a ``ValueError``).
    """
    return read_tiles(root / paths.tile_store(split), expected_tile_px=params.grid.tile_px,
                      expected_resolution_m=params.grid.resolution_m)


def open_split(params: Params, root: Path, split: str, cache: int) -> LazyTiles:
    """The tiles of one split read lazily from its store, ``cache`` of them kept in memory
    (:class:`floodrl.geo.tiles.LazyTiles`; tile ``i`` equals ``load_split(...)[i]``).

    Raises:
        floodrl.geo.tiles.TileSetError: As :func:`load_split` does.
    """
    return LazyTiles(root / paths.tile_store(split), expected_tile_px=params.grid.tile_px,
                     expected_resolution_m=params.grid.resolution_m, cache=cache)


def tile_classes(root: Path) -> dict[str, str]:
    """``tile_id → class`` (``important``/``empty``/``other``) from ``data/tiles/index.gpkg``."""
    return read_tile_classes(root / paths.TILE_INDEX)


def sections(params: Params, names: Sequence[str]) -> dict[str, Any]:
    """The named params sections as plain nested mappings (for MLflow), plus the scenario."""
    out: dict[str, Any] = {}
    for name in names:
        value = getattr(params, name)
        is_section = dataclasses.is_dataclass(value) and not isinstance(value, type)
        out[name] = as_dict(value) if is_section else value
    out["data"] = {"scenario": params.data.scenario}
    return out
