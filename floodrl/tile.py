"""The array form of one 1 km tile: what the geodata pipeline writes and the simulator reads.

Layers are ``(H, W)`` arrays on the tile's 2 m grid, row 0 at the **north** edge (GIS raster
order). All layers are ``uint8``; the encodings are:

* ``dem`` — terrain height normalised over the whole AOI, 0 = AOI minimum, 255 = AOI maximum.
* ``infra`` — intensity bands of the paper: 0 background, 84 buildings (0.33), 168 roads (0.66),
  255 water (1.0); water over roads over buildings.
* ``flood`` — 1 where the EMS flood extent (flooded area or flood trace) lies, else 0.
* ``damage`` — building damage grade of the fused target footprints: 0 none, 1 possibly
  damaged, 2 damaged, 3 destroyed.
* ``aoi`` — 1 inside the EMS area of interest (assessed area), else 0.
* ``known`` (optional) — 1 where the building layer is known (inside the extent the OSM source
  describes), 0 where it is unknown: there a tile without buildings in ``infra`` is a tile whose
  buildings nobody mapped, not a tile without buildings. Absent (None): known everywhere.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TypeVar, overload

import numpy as np
from numpy.typing import NDArray

INFRA_BUILDING = 84
INFRA_ROAD = 168
INFRA_WATER = 255
LAYERS = ("dem", "infra", "flood", "damage", "aoi")
G = TypeVar("G", bound=np.generic)


@dataclass(frozen=True)
class Tile:
    """One square tile as arrays.

    Attributes:
        tile_id: Stable identifier, ``"E{easting_km}_N{northing_km}"`` of the south-west corner.
        dem: ``(H, W)`` uint8 normalised terrain.
        infra: ``(H, W)`` uint8 infrastructure bands.
        flood: ``(H, W)`` uint8 flood mask in {0, 1}.
        damage: ``(H, W)`` uint8 damage grade in {0, 1, 2, 3}.
        aoi: ``(H, W)`` uint8 assessed-area mask in {0, 1}.
        resolution_m: Pixel size in metres.
        origin_xy: ``(x_west, y_north)`` of the tile in the projected CRS, metres.
        dem_m: Optional ``(H, W)`` float32 terrain height in metres.
        known: Optional ``(H, W)`` uint8 building-layer mask in {0, 1} (1 = the building layer
            is known there); None = known everywhere.
        prior: Optional ``(H, W)`` float32 probability that a pixel is a damage target, from a
            model of the static layers fitted on the training tiles
            (:func:`floodrl.experiment.prior_channels.attach_prior`); the geodata pipeline never
            writes it. The simulator needs it only for ``observation.context_window_m``.
    """

    tile_id: str
    dem: NDArray[np.uint8]
    infra: NDArray[np.uint8]
    flood: NDArray[np.uint8]
    damage: NDArray[np.uint8]
    aoi: NDArray[np.uint8]
    resolution_m: float = 2.0
    origin_xy: tuple[float, float] = (0.0, 0.0)
    dem_m: NDArray[np.float32] | None = field(default=None, repr=False)
    prior: NDArray[np.float32] | None = field(default=None, repr=False)
    known: NDArray[np.uint8] | None = field(default=None, repr=False)

    def known_mask(self) -> NDArray[np.uint8]:
        """``(H, W)`` uint8 building-layer mask: ``known``, or all ones where it is absent."""
        if self.known is None:
            return np.ones(self.shape, np.uint8)
        return self.known

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` in pixels."""
        return (int(self.dem.shape[0]), int(self.dem.shape[1]))

    @property
    def size_m(self) -> tuple[float, float]:
        """``(height, width)`` in metres."""
        h, w = self.shape
        return (h * self.resolution_m, w * self.resolution_m)

    def validate(self) -> None:
        """Check shapes, dtypes and value ranges.

        Raises:
            ValueError: Naming the tile and the offending layer.
        """
        shape = self.dem.shape
        for name in LAYERS:
            layer = getattr(self, name)
            if not isinstance(layer, np.ndarray):
                raise ValueError(f"tile {self.tile_id}: layer {name} is not an array")
            if layer.ndim != 2 or layer.shape != shape:
                raise ValueError(
                    f"tile {self.tile_id}: layer {name} has shape {layer.shape}, expected {shape}"
                )
            if layer.dtype != np.uint8:
                raise ValueError(
                    f"tile {self.tile_id}: layer {name} has dtype {layer.dtype}, expected uint8"
                )
        if int(self.damage.max(initial=0)) > 3:
            raise ValueError(f"tile {self.tile_id}: layer damage has grades above 3")
        if int(self.flood.max(initial=0)) > 1:
            raise ValueError(f"tile {self.tile_id}: layer flood is not a 0/1 mask")
        if self.known is not None and (self.known.shape != shape or self.known.dtype != np.uint8
                                       or int(self.known.max(initial=0)) > 1):
            raise ValueError(f"tile {self.tile_id}: layer known is not a {shape} uint8 0/1 mask")


# ---- dihedral variants as views ------------------------------------------------------------------
VARIANT_NAMES = ("r0", "r90", "r180", "r270", "t", "t90", "t180", "t270")


def turn_view(layer: NDArray[G], k: int) -> NDArray[G]:
    """Variant ``k`` (0-7) of an ``(H, W)`` layer as a *view* (no copy): ``k % 4`` quarter turns
    counter-clockwise, after a transpose when ``k >= 4``."""
    return np.rot90(layer.T if k >= 4 else layer, k % 4)


@dataclass(frozen=True)
class TileVariant(Tile):
    """Dihedral variant ``k`` of ``source`` whose layers are views of the source's (no copy).

    Readers see an ordinary :class:`Tile` (the turned values); the simulator
    (:class:`floodrl.sim.planes.TilePlanes`) recognises the variant and keeps one copy of the
    source's planes for all eight variants, applying the turn where it samples them.

    Attributes:
        source: The tile the layers are views of.
        k: The variant, 1-7 (see :func:`variant`).
    """

    source: Tile | None = field(default=None, repr=False, compare=False)
    k: int = 0


def variant(tile: Tile, k: int) -> Tile:
    """Dihedral variant ``k`` of a square tile (0 = the tile itself, returned as it is); the
    layers are views of ``tile``'s and ``tile_id`` gets ``~r90`` etc.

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
    return TileVariant(
        tile_id=f"{tile.tile_id}~{VARIANT_NAMES[k]}",
        dem=turn_view(tile.dem, k), infra=turn_view(tile.infra, k),
        flood=turn_view(tile.flood, k), damage=turn_view(tile.damage, k),
        aoi=turn_view(tile.aoi, k), resolution_m=tile.resolution_m, origin_xy=tile.origin_xy,
        dem_m=None if tile.dem_m is None else turn_view(tile.dem_m, k),
        prior=None if tile.prior is None else turn_view(tile.prior, k),
        known=None if tile.known is None else turn_view(tile.known, k),
        source=tile, k=k,
    )


def source_of(tile: Tile) -> tuple[Tile, int]:
    """``(source, k)``: the tile whose layers ``tile``'s are a view of and the variant, or
    ``(tile, 0)`` for a plain tile (or a variant whose layers were replaced since)."""
    if not isinstance(tile, TileVariant) or tile.source is None or not 0 < tile.k < 8:
        return tile, 0
    src = tile.source
    pairs = [(getattr(tile, name), getattr(src, name)) for name in (*LAYERS, "prior", "known")]
    for mine, theirs in pairs:
        if (mine is None) != (theirs is None) or (
                mine is not None and not np.may_share_memory(mine, theirs)):
            return tile, 0
    return src, tile.k


class TileSet(Sequence[Tile]):
    """Entries ``(source, k)`` over stored tiles: entry ``i`` is variant ``k`` of
    ``sources[source]`` (:func:`variant`), built when read.

    The simulator (:class:`floodrl.sim.env.FleetSimulator`) draws entries uniformly and keeps
    the planes of the stored tiles once, whatever the entries repeat; with ``cache`` it keeps
    only that many (at least one per env), read from ``sources`` when an env draws one, so
    ``sources`` may be a lazily read store (:class:`floodrl.geo.tiles.LazyTiles`).

    Args:
        sources: The stored tiles, one shape and resolution.
        entries: ``(M, 2)`` int ``(source index, variant 0-7)``.
        cache: Stored tiles the simulator keeps at once, or None for all of them.
        ids: Optional ``tile_id`` of every source (so ids are known without reading a tile).

    Raises:
        ValueError: On an entry outside ``sources`` or a variant outside 0-7.
    """

    def __init__(self, sources: Sequence[Tile], entries: NDArray[np.integer] | Sequence[
                 tuple[int, int]], cache: int | None = None,
                 ids: Sequence[str] | None = None) -> None:
        self.sources = sources
        self.entries = np.asarray(entries, np.int64).reshape(-1, 2)
        if self.entries.size and (self.entries[:, 0].min() < 0
                                  or self.entries[:, 0].max() >= len(sources)
                                  or self.entries[:, 1].min() < 0
                                  or self.entries[:, 1].max() > 7):
            raise ValueError("TileSet: an entry names no stored tile or no variant 0-7")
        self.cache = cache
        self.ids = None if ids is None else list(ids)

    def __len__(self) -> int:
        return int(self.entries.shape[0])

    @overload
    def __getitem__(self, index: int) -> Tile: ...

    @overload
    def __getitem__(self, index: slice) -> list[Tile]: ...

    def __getitem__(self, index: int | slice) -> Tile | list[Tile]:
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        source, k = self.entries[index]
        return variant(self.sources[int(source)], int(k))

    def tile_id(self, index: int) -> str:
        """``tile_id`` of entry ``index`` (without reading the tile when ``ids`` were given)."""
        source, k = (int(v) for v in self.entries[index])
        if self.ids is None:
            return self[index].tile_id
        return self.ids[source] + (f"~{VARIANT_NAMES[k]}" if k else "")
