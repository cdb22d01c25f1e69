"""Tiles made in memory, shared by tests and benchmarks (no file I/O).

``make_tile("village", seed=s)`` draws a small flood scene with no positional bias: a meandering
river through a uniformly random point of the tile at a uniformly random orientation, its flood
band, a road alongside, a cross road, a village of buildings around a random point of the road
and a few scattered farms; buildings near the flood are damaged. ``make_tile("empty")`` is terrain
only. All work is vectorised NumPy (loops only over buildings).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from floodrl.tile import INFRA_BUILDING, INFRA_ROAD, INFRA_WATER, Tile

KINDS = ("empty", "village")


def _terrain(rng: np.random.Generator, x: NDArray[np.float64], y: NDArray[np.float64],
             size_m: float) -> NDArray[np.float64]:
    """Smooth hills: a sum of random plane waves, metres (about ±30 m)."""
    z = np.zeros_like(x)
    for _ in range(6):
        ang = rng.uniform(0, 2 * math.pi)
        wavelength = rng.uniform(0.3, 1.5) * size_m
        phase = rng.uniform(0, 2 * math.pi)
        amp = rng.uniform(3.0, 10.0)
        z += amp * np.sin(2 * math.pi * (x * math.cos(ang) + y * math.sin(ang)) / wavelength
                          + phase)
    return z


def _to_uint8(z: NDArray[np.float64]) -> NDArray[np.uint8]:
    lo, hi = float(z.min()), float(z.max())
    scaled = (z - lo) / max(hi - lo, 1e-9) * 255.0
    return np.clip(np.round(scaled), 0, 255).astype(np.uint8)


def make_tile(kind: str = "village", size_px: int = 500, seed: int = 0,
              resolution_m: float = 2.0) -> Tile:
    """Make a synthetic tile in memory.

    Args:
        kind: ``empty`` (terrain only: no damage, flood or infrastructure) or ``village``
            (river, roads, buildings, flood and damage somewhere random).
        size_px: Edge of the square tile in pixels.
        seed: Seed of the scene.
        resolution_m: Pixel size in metres.

    Returns:
        A validated :class:`~floodrl.tile.Tile` (row 0 = north), ``tile_id``
        ``fixture-{kind}-{seed}``, ``aoi`` all ones, ``dem_m`` in metres.

    Raises:
        ValueError: On an unknown kind or a non-positive size.
    """
    if kind not in KINDS:
        raise ValueError(f"make_tile: unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    if size_px < 8 or resolution_m <= 0:
        raise ValueError(f"make_tile: size_px={size_px} must be >= 8 and "
                         f"resolution_m={resolution_m} > 0")
    rng = np.random.default_rng(seed)
    size_m = size_px * resolution_m
    centres = (np.arange(size_px) + 0.5) * resolution_m
    x = np.broadcast_to(centres[None, :], (size_px, size_px))
    y = np.broadcast_to(size_m - centres[:, None], (size_px, size_px))
    shape = (size_px, size_px)
    infra = np.zeros(shape, np.uint8)
    flood = np.zeros(shape, np.uint8)
    damage = np.zeros(shape, np.uint8)
    z = _terrain(rng, x, y, size_m)

    if kind == "village":
        # River: a meander about a line through a random point at a random orientation.
        p0 = rng.uniform(0.0, size_m, 2)
        ang = rng.uniform(0, math.pi)
        along = (x - p0[0]) * math.cos(ang) + (y - p0[1]) * math.sin(ang)
        across = -(x - p0[0]) * math.sin(ang) + (y - p0[1]) * math.cos(ang)
        amp = rng.uniform(20.0, 80.0)
        wavelength = rng.uniform(300.0, 900.0)
        phase = rng.uniform(0, 2 * math.pi)
        meander = across - amp * np.sin(2 * math.pi * along / wavelength + phase)
        dist = np.abs(meander)
        flood_half = rng.uniform(40.0, 120.0)
        # Valley: terrain rises away from the river, so the flood band is the valley floor.
        z = 0.3 * z + 0.08 * dist
        river = dist < rng.uniform(5.0, 10.0)
        flood[dist < flood_half + 10.0 * np.sin(along / 37.0)] = 1
        road_side = 1.0 if rng.random() < 0.5 else -1.0
        road_off = road_side * rng.uniform(50.0, 160.0)
        road = np.abs(meander - road_off) < 3.0
        # Village centre: a random point along the road, anywhere in the tile.
        village_along = rng.uniform(-size_m, size_m)
        vx = p0[0] + village_along * math.cos(ang) - road_off * math.sin(ang)
        vy = p0[1] + village_along * math.sin(ang) + road_off * math.cos(ang)
        vx, vy = float(np.clip(vx, 0, size_m)), float(np.clip(vy, 0, size_m))
        cross_ang = ang + math.pi / 2 + rng.uniform(-0.5, 0.5)
        cross = np.abs(-(x - vx) * math.sin(cross_ang) + (y - vy) * math.cos(cross_ang)) < 3.0
        cross &= np.hypot(x - vx, y - vy) < rng.uniform(200.0, 500.0)
        road |= cross

        centres_m = [(vx + rng.normal(0, 120.0), vy + rng.normal(0, 120.0))
                     for _ in range(int(rng.integers(30, 80)))]
        centres_m += [tuple(rng.uniform(0, size_m, 2)) for _ in range(int(rng.integers(2, 8)))]
        damaged_any = False
        for bx, by in centres_m:
            half_w = rng.uniform(4.0, 10.0)
            half_h = rng.uniform(4.0, 10.0)
            c0 = int(max(0, (bx - half_w) // resolution_m))
            c1 = int(min(size_px, (bx + half_w) // resolution_m + 1))
            r0 = int(max(0, (size_m - by - half_h) // resolution_m))
            r1 = int(min(size_px, (size_m - by + half_h) // resolution_m + 1))
            if c0 >= c1 or r0 >= r1:
                continue
            footprint = (slice(r0, r1), slice(c0, c1))
            if river[footprint].any():
                continue
            infra[footprint] = INFRA_BUILDING
            near = float(dist[footprint].min())
            if near < flood_half + 40.0 and rng.random() < 0.8:
                damage[footprint] = int(rng.choice([1, 2, 3], p=[0.3, 0.4, 0.3]))
                damaged_any = True
        if not damaged_any and centres_m:
            # Keep "village" tiles non-trivial for discovery: damage the building nearest the river.
            bx, by = centres_m[0]
            r = int(np.clip((size_m - by) // resolution_m, 0, size_px - 6))
            c = int(np.clip(bx // resolution_m, 0, size_px - 6))
            infra[r:r + 5, c:c + 5] = INFRA_BUILDING
            damage[r:r + 5, c:c + 5] = 2
        infra[road] = INFRA_ROAD
        infra[river] = INFRA_WATER
        damage[river] = 0

    dem_m = (200.0 + z).astype(np.float32)
    tile = Tile(
        tile_id=f"fixture-{kind}-{seed}",
        dem=_to_uint8(z),
        infra=infra,
        flood=flood,
        damage=damage,
        aoi=np.ones(shape, np.uint8),
        resolution_m=float(resolution_m),
        origin_xy=(0.0, float(size_m)),
        dem_m=dem_m,
    )
    tile.validate()
    return tile
