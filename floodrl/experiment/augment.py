"""Dihedral augmentation of tiles: the 8 rotations and reflections of a square tile.

The simulator is isotropic (unicycle physics, square footprint, spawns on all four edges), so a
tile turned by 90° or mirrored is another valid flood scene with the same statistics. Training on
all eight variants of every training tile keeps the policy from fitting one flight path to where
damage happens to lie on the few tiles with damage (see ``../shared/NOTES.md``: a prototype's
"win" replayed over other tiles nearly as well as on its own). Validation uses the variants of the
validation tiles the same way, for a less noisy model selection; the test tiles are never
augmented.

:func:`augment` returns the variants as :class:`~floodrl.tile.TileVariant` views of their tile
(no copy: the simulator keeps one copy of a tile's planes for all eight and turns them where it
samples, :mod:`floodrl.sim.planes`); :func:`dihedral` materialises one variant (the reference
the simulator's on-the-fly turns are tested against).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from floodrl.tile import LAYERS, Tile, variant

AUGMENTS = ("none", "dihedral")
G = TypeVar("G", bound=np.generic)


def dihedral(tile: Tile, k: int) -> Tile:
    """Variant ``k`` (0 = the tile itself) of a square tile with its own contiguous layers;
    ``tile_id`` gets ``~r90`` etc.

    Raises:
        ValueError: If the tile is not square or ``k`` is not in 0-7.
    """
    turned = variant(tile, k)
    if turned is tile:
        return tile

    def own(layer: NDArray[G] | None) -> NDArray[G] | None:
        return None if layer is None else np.ascontiguousarray(layer)

    arrays = {name: np.ascontiguousarray(getattr(turned, name)) for name in LAYERS}
    return Tile(tile_id=turned.tile_id, **arrays, resolution_m=tile.resolution_m,
                origin_xy=tile.origin_xy, dem_m=own(turned.dem_m), prior=own(turned.prior),
                known=own(turned.known))


def augment(tiles: Sequence[Tile], mode: str) -> list[Tile]:
    """``tiles`` unchanged (``none``) or each followed by its 7 other variants (``dihedral``),
    views of the tile's layers (:func:`floodrl.tile.variant`).

    Raises:
        ValueError: On an unknown mode.
    """
    if mode not in AUGMENTS:
        raise ValueError(f"train.augment: unknown augmentation {mode!r}; expected one of "
                         f"{', '.join(AUGMENTS)}")
    if mode == "none":
        return list(tiles)
    return [variant(tile, k) for tile in tiles for k in range(8)]
