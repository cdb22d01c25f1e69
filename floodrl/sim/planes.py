"""The planes the simulator's kernels sample: one copy per stored tile, shared, optionally LRU.

A training list holds every tile eight times (its dihedral variants, :func:`floodrl.tile.variant`)
and the tiles with targets ``train.damaged_tile_repeat`` times more; the imitation's bank flies
the same tiles in four envs. :class:`TilePlanes` keeps the kernels' uint8 planes once per
*stored* tile (the source of a variant, a repeated tile once) and every list entry is
``(stored tile, k)``: the kernels turn the planes where they read them
(:func:`floodrl.sim.kernels.dihedral_map`). Simulators built on the same stored tiles with the
same settings share one :class:`TilePlanes` (:func:`shared_planes`).

Per stored tile of ``H × W`` cells: ``layers`` ``(H, W, 4)`` (DEM, infrastructure, flood/damage,
flood only), ``targets`` ``(H, W)`` (:func:`floodrl.sim.kernels.target_codes`) and, with the
context channels, ``context`` ``(2, H, W)``: 1.75 MB for a 500 × 500 tile. With ``n_slots``
below the number of stored tiles (a :class:`floodrl.tile.TileSet` over a lazily read store)
the planes live in that many slots, loaded when an env draws the tile and evicted least
recently used among those no env is playing, so memory does not grow with the tiles.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from floodrl.sim import kernels
from floodrl.tile import Tile

FLOOD_VALUE = 85
GRADE_VALUES = (0, 128, 192, 255)


def flood_damage_layer(flood: NDArray[np.uint8], damage: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Combine flood and damage into the flood/damage channel: flood 85, grades 128/192/255."""
    lut = np.asarray(GRADE_VALUES, dtype=np.uint8)
    out = lut[np.minimum(damage, 3)]
    out[(flood > 0) & (damage == 0)] = FLOOD_VALUE
    return out


def context_layer(prior: NDArray[np.floating], step_m: float, res: float) -> NDArray[np.uint8]:
    """A uint8 prior plane of one tile: ``255·sqrt(p̄)``, ``p̄`` the prior averaged over a
    centred box of one crop pixel (``step_m`` metres, ``n = round(step_m / res)`` cells), so
    nearest-neighbour sampling at that step does not alias away small buildings.

    The box is centred for an even ``n`` too (``n + 1`` cells, the two end ones at half
    weight), so the plane of a turned or mirrored prior is the turned plane: the simulator turns
    one plane per tile for all eight dihedral variants (:func:`floodrl.sim.kernels.dihedral_map`).

    Args:
        prior: ``(H, W)`` probabilities in [0, 1].
        step_m: Metres per crop pixel.
        res: Metres per grid cell.
    """
    size = max(1, int(round(step_m / res)))
    weights = np.ones(size + 1 - size % 2, np.float64)
    if size % 2 == 0:
        weights[[0, -1]] = 0.5
    weights /= size
    mean = np.asarray(prior, np.float64)
    for axis in (0, 1):
        mean = ndimage.correlate1d(mean, weights, axis=axis, mode="nearest")
    return np.round(255.0 * np.sqrt(np.clip(mean, 0.0, 1.0))).astype(np.uint8)


class TilePlanes:
    """The kernels' planes of ``sources`` in ``n_slots`` slots.

    Args:
        sources: The stored tiles (one shape and resolution, validated by the caller); may be
            a lazily read sequence when ``n_slots < len(sources)``.
        n_slots: Slots; None or at least ``len(sources)`` loads every source at once.
        min_grade: ``reward.target_min_grade``.
        layer_step_m: Metres per crop pixel of the layer channels (for the context plane 0).
        context_step_m: Metres per crop pixel of the context channels; 0 = no context planes.
        res: Cell size, metres.

    Raises:
        ValueError: If the context channels are on and a source has no ``prior``.
    """

    def __init__(self, sources: Sequence[Tile], n_slots: int | None, min_grade: int,
                 layer_step_m: float, context_step_m: float, res: float) -> None:
        self.sources = sources
        n_src = len(sources)
        n = n_src if n_slots is None else max(1, min(int(n_slots), n_src))
        h, w = sources[0].shape
        self.min_grade, self.layer_step_m = min_grade, layer_step_m
        self.context_step_m, self.res = context_step_m, res
        self.layers = np.empty((n, h, w, 4), np.uint8)
        self.targets = np.empty((n, h, w), np.uint8)
        self.context = (np.empty((n, 2, h, w), np.uint8) if context_step_m > 0.0
                        else kernels.NO_CONTEXT)
        self.n_target = np.zeros(n, np.int64)
        self.n_flood = np.zeros(n, np.int64)
        self.pins = np.zeros(n, np.int64)
        self.slot_source = np.full(n, -1, np.int64)
        self._slot_of: OrderedDict[int, int] = OrderedDict()  # source -> slot, LRU first
        self.loads = 0
        if n == n_src:
            for i in range(n_src):
                self._load(i, i)

    @property
    def n_slots(self) -> int:
        """Number of slots."""
        return int(self.layers.shape[0])

    def _load(self, source: int, slot: int) -> None:
        tile = self.sources[source]
        lay = self.layers[slot]
        lay[:, :, 0] = tile.dem
        lay[:, :, 1] = tile.infra
        lay[:, :, 2] = flood_damage_layer(tile.flood, tile.damage)
        lay[:, :, 3] = np.where(tile.flood > 0, FLOOD_VALUE, 0)
        self.targets[slot] = kernels.target_codes(tile.flood, tile.damage, self.min_grade)
        self.n_target[slot] = int((tile.damage >= self.min_grade).sum())
        self.n_flood[slot] = int((tile.flood > 0).sum())
        if self.context_step_m > 0.0:
            h, w = tile.shape
            if tile.prior is None or tile.prior.shape != (h, w):
                raise ValueError(
                    f"tile {tile.tile_id}: observation.context_window_m needs the tile's "
                    f"damage prior (Tile.prior, {h}×{w}); attach one with "
                    "floodrl.experiment.prior_channels.attach_prior")
            self.context[slot, 0] = context_layer(tile.prior, self.layer_step_m, self.res)
            self.context[slot, 1] = context_layer(tile.prior, self.context_step_m, self.res)
        old = int(self.slot_source[slot])
        if old >= 0:
            del self._slot_of[old]
        self.slot_source[slot] = source
        self._slot_of[source] = slot
        self.loads += 1

    def acquire(self, source: int) -> int:
        """The slot holding ``source``'s planes (loaded if needed), pinned until
        :meth:`release`.

        Raises:
            RuntimeError: If every slot is pinned (more envs than slots).
        """
        slot = self._slot_of.get(source)
        if slot is None:
            free = next((s for s in self._slot_of.values() if self.pins[s] == 0), None)
            if free is None and len(self._slot_of) < self.n_slots:
                free = int(np.flatnonzero(self.slot_source < 0)[0])
            if free is None:
                raise RuntimeError(f"TilePlanes: all {self.n_slots} slots are in use; give "
                                   "at least one slot per env")
            self._load(source, free)
            slot = free
        self._slot_of.move_to_end(source)
        self.pins[slot] += 1
        return slot

    def release(self, slot: int) -> None:
        """Unpin ``slot`` (an env stopped playing it)."""
        if self.pins[slot] > 0:
            self.pins[slot] -= 1


_SHARED: dict[tuple[object, ...], weakref.ReferenceType[TilePlanes]] = {}


def shared_planes(sources: Sequence[Tile], n_slots: int | None, min_grade: int,
                  layer_step_m: float, context_step_m: float, res: float) -> TilePlanes:
    """A :class:`TilePlanes` of these very ``sources`` (by identity) and settings: the one a
    live simulator already holds, or a new one."""
    key = (tuple(id(s) for s in sources) if isinstance(sources, list) else (id(sources),),
           n_slots, min_grade, layer_step_m, context_step_m, res)
    ref = _SHARED.get(key)
    planes = None if ref is None else ref()
    if planes is None:
        planes = TilePlanes(sources, n_slots, min_grade, layer_step_m, context_step_m, res)

        def forget(dead: weakref.ReferenceType[TilePlanes],
                   key: tuple[object, ...] = key) -> None:
            if _SHARED.get(key) is dead:
                del _SHARED[key]

        _SHARED[key] = weakref.ref(planes, forget)
    return planes
