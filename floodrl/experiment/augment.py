"""Dihedral augmentation of tiles: the 8 rotations and reflections of a square tile.

The simulator is isotropic (unicycle physics, square footprint, spawns on all four edges), so a
tile turned by 90° or mirrored is another valid flood scene with the same statistics. Training on
all eight variants of every training tile keeps the policy from fitting one flight path to where
damage happens to lie on the few tiles with damage (see ``../shared/NOTES.md``: a prototype's
"win" replayed over other tiles nearly as well as on its own). Validation uses the variants of the
validation tiles the same way, for a less noisy model selection; the test tiles are never
augmented.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from floodrl.tile import Tile

AUGMENTS = ("none", "dihedral")
_NAMES = ("r0", "r90", "r180", "r270", "t", "t90", "t180", "t270")
G = TypeVar("G", bound=np.generic)


def _turn(layer: NDArray[G], k: int) -> NDArray[G]:
    """Variant ``k`` (0-7) of an ``(H, W)`` layer: ``k % 4`` quarter turns counter-clockwise,
    after a transpose when ``k >= 4``."""
    out = layer.T if k >= 4 else layer
    return np.ascontiguousarray(np.rot90(out, k % 4))


def dihedral(tile: Tile, k: int) -> Tile:
    """Variant ``k`` (0 = the tile itself) of a square tile; ``tile_id`` gets ``~r90`` etc.

    Raises:
        ValueError: If the tile is not square or ``k`` is not in 0-7.
    """
    if not 0 <= k < 8:
        raise ValueError(f"dihedral: variant {k} is not in 0-7")
    if k == 0:
        return tile
    h, w = tile.shape
    if h != w:
        raise ValueError(f"tile {tile.tile_id}: dihedral variants need a square tile, got {h}×{w}")
    return Tile(
        tile_id=f"{tile.tile_id}~{_NAMES[k]}",
        dem=_turn(tile.dem, k), infra=_turn(tile.infra, k), flood=_turn(tile.flood, k),
        damage=_turn(tile.damage, k), aoi=_turn(tile.aoi, k), resolution_m=tile.resolution_m,
        origin_xy=tile.origin_xy,
        dem_m=None if tile.dem_m is None else _turn(tile.dem_m, k),
        prior=None if tile.prior is None else _turn(tile.prior, k),
    )


def augment(tiles: Sequence[Tile], mode: str) -> list[Tile]:
    """``tiles`` unchanged (``none``) or each followed by its 7 other variants (``dihedral``).

    Raises:
        ValueError: On an unknown mode.
    """
    if mode not in AUGMENTS:
        raise ValueError(f"train.augment: unknown augmentation {mode!r}; expected one of "
                         f"{', '.join(AUGMENTS)}")
    if mode == "none":
        return list(tiles)
    return [dihedral(tile, k) for tile in tiles for k in range(8)]
