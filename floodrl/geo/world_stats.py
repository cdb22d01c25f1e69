"""How a scenario's world compares with the real event, and where damage lies within tiles.

Two kinds of figures, computed the same way for any scenario and for the real AOI15:

* :func:`event_stats` — from the vector layers: the flooded share of the AOI, the share of
  damage points inside the flood extent, the grade mix of the points, and, where building
  footprints exist, the share of buildings touching the flood extent, the damage rate of the
  flooded and of the dry buildings and the share of all buildings that are targets. A building
  holds damage when a damage point lies inside its footprint (the definition behind the real
  event's figures in ``../shared/data/SOURCES.md``).
* the clustering statistic of :mod:`floodrl.geo.clustering` — over building footprints (the
  world's whole OSM file; the real SN8 window's 759): whether a building's damage predicts its
  neighbours' within R metres beyond what the flood and the distance to its edge explain (a
  building is damaged there when a point lies within 10 m of its footprint, the rule behind
  SOURCES.md's clustering figures).
* :func:`damage_position` — from the tiles' damage layers: the share of damage pixels per
  quadrant of a tile, in the inner 50 % square (a quarter of the area, so 0.25 when damage is
  placed without regard to the tile grid) against the ring around it, and in the outer 10 %
  border band (0.36 of the area). A fixed flight path could exploit any large departure.

:func:`real_aoi15_stats` and :func:`real_aoi15_damage` give the same figures for the real
EMSR517 AOI15 files (EMS layers; building rates from the SpaceNet 8 OSM window), and
:func:`scenario_stats` for the outputs of a pipeline run (``fetch`` → ``vectors`` → ``tiles``).
``pipeline/world_stats.py`` writes both side by side.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import shapely
from numpy.typing import NDArray

from floodrl import paths
from floodrl.config import Fusion, Grid, Tiles
from floodrl.geo.build import read_vectors
from floodrl.geo.clustering import N_PERMUTATIONS, building_labels, clustering_stats
from floodrl.geo.fusion import fuse_damage
from floodrl.geo.raster import aoi_grid, burn, burn_damage, cut_tiles, tile_sums
from floodrl.geo.scenario import SourceManifest
from floodrl.geo.sources import read_ems_product, read_osm
from floodrl.geo.tiles import SHARD_TILES, open_tiles, read_tile_index

GRADE_NAMES = ("possibly_damaged", "damaged", "destroyed")
QUADRANTS = ("NW", "NE", "SW", "SE")
CENTRE_FRACTION = 0.5  # the inner square's side, as a fraction of the tile's
BORDER_FRACTION = 0.1  # the border band's width, as a fraction of the tile's side
REAL_EMS = "emsr517_aoi15_grading_v1"
REAL_OSM = "sn8_osm_buildings_mayschoss_rech/buildings.geojson"
REAL_DEM = "srtm3/N50E007.hgt"


@dataclass(frozen=True)
class EventStats:
    """What a flood event looks like in its vector layers (shares in [0, 1]).

    Attributes:
        aoi_km2: Area of the AOI, km².
        flood_share: Share of the AOI inside the flood extent.
        n_points: Damage points (graded 1–3) inside the AOI.
        points_in_flood: Share of those points inside the flood extent.
        grade_mix: Share of the points per grade (``possibly_damaged``, ``damaged``,
            ``destroyed``).
        n_buildings: Building footprints considered (0 where the scenario has none).
        touch_share: Share of the buildings touching the flood extent (NaN without buildings).
        damage_rate_flooded: Share of the buildings touching the flood that hold a point.
        damage_rate_dry: Share of the other buildings that hold a point.
        targets_share: Share of all buildings that hold a point.
    """

    aoi_km2: float
    flood_share: float
    n_points: int
    points_in_flood: float
    grade_mix: dict[str, float]
    n_buildings: int
    touch_share: float
    damage_rate_flooded: float
    damage_rate_dry: float
    targets_share: float

    def as_dict(self) -> dict[str, Any]:
        """Plain mapping for JSON (NaN stays NaN; write with ``nan_as_null``)."""
        return asdict(self)


@dataclass(frozen=True)
class PositionStats:
    """Where damage pixels lie within their tiles (shares in [0, 1]).

    Attributes:
        tiles: Tiles holding damage.
        damage_px: Damage pixels over those tiles.
        quadrants: Share of the damage pixels per quadrant (``NW``, ``NE``, ``SW``, ``SE``).
        centre: Share in the inner 50 % square (0.25 for damage placed without regard to tiles).
        ring: Share outside it (``1 - centre``).
        border: Share in the outer 10 % border band (0.36 of the area).
        centre_tile_mean: Mean over the tiles of each tile's own centre share.
        cells_max_over_mean: Largest over mean damage count of a 4 × 4 grid of tile cells (1 for
            an even spread).
        ci95: 95 % intervals of the quadrant, ``centre`` and ``border`` shares from a bootstrap
            that resamples tiles (damage comes in clusters, so pixels are not independent).
    """

    tiles: int
    damage_px: int
    quadrants: dict[str, float]
    centre: float
    ring: float
    border: float
    centre_tile_mean: float
    cells_max_over_mean: float
    ci95: dict[str, tuple[float, float]]

    def as_dict(self) -> dict[str, Any]:
        """Plain mapping for JSON."""
        return asdict(self)


def _union(geometries: Iterable[shapely.Geometry]) -> shapely.Geometry:
    values = np.asarray(list(geometries), dtype=object)
    values = values[~shapely.is_missing(values)] if len(values) else values
    return shapely.union_all(shapely.make_valid(values)) if len(values) else shapely.Polygon()


def flood_share(aoi: Iterable[shapely.Geometry], flood: Iterable[shapely.Geometry]) -> float:
    """Share of the AOI's area inside the flood extent (polygons in a metric CRS)."""
    area = _union(aoi)
    if area.is_empty or area.area == 0:
        return float("nan")
    return float(shapely.intersection(area, _union(flood)).area / area.area)


def points_in_flood(points: Iterable[shapely.Geometry], flood: Iterable[shapely.Geometry]
                    ) -> float:
    """Share of the points inside (or on the edge of) the flood extent; NaN without points."""
    values = np.asarray(list(points), dtype=object)
    if len(values) == 0:
        return float("nan")
    extent = _union(flood)
    shapely.prepare(extent)
    return float(np.mean(shapely.intersects(extent, values)))


def grade_mix(grades: NDArray[np.integer[Any]]) -> dict[str, float]:
    """Share of grades 1, 2 and 3 among ``grades`` (other values ignored); NaN when empty."""
    grades = np.asarray(grades)
    graded = grades[(grades >= 1) & (grades <= 3)]
    if len(graded) == 0:
        return {name: float("nan") for name in GRADE_NAMES}
    return {name: float(np.mean(graded == k + 1)) for k, name in enumerate(GRADE_NAMES)}


def buildings_holding_points(buildings: Iterable[shapely.Geometry],
                             points: Iterable[shapely.Geometry]) -> NDArray[np.bool_]:
    """Per building, whether a point lies inside its footprint (``(n_buildings,)`` bool)."""
    footprints = np.asarray(list(buildings), dtype=object)
    held = np.zeros(len(footprints), dtype=bool)
    values = np.asarray(list(points), dtype=object)
    if len(footprints) and len(values):
        _, hit = shapely.STRtree(footprints).query(values, predicate="within")
        held[hit] = True
    return held


def building_rates(buildings: Iterable[shapely.Geometry], flood: Iterable[shapely.Geometry],
                   held: NDArray[np.bool_]) -> dict[str, float]:
    """Share touching the flood, damage rate of flooded and dry buildings, targets share.

    Args:
        buildings: Footprints, metric CRS.
        flood: Flood-extent polygons, same CRS.
        held: Per building, whether it holds damage (:func:`buildings_holding_points`).
    """
    footprints = np.asarray(list(buildings), dtype=object)
    nan = float("nan")
    if len(footprints) == 0:
        return {"touch_share": nan, "damage_rate_flooded": nan, "damage_rate_dry": nan,
                "targets_share": nan}
    extent = _union(flood)
    shapely.prepare(extent)
    touch = shapely.intersects(extent, footprints)
    held = np.asarray(held, dtype=bool)
    return {
        "touch_share": float(touch.mean()),
        "damage_rate_flooded": float(held[touch].mean()) if touch.any() else nan,
        "damage_rate_dry": float(held[~touch].mean()) if (~touch).any() else nan,
        "targets_share": float(held.mean()),
    }


def event_stats(aoi: gpd.GeoDataFrame, flood: gpd.GeoDataFrame, points: gpd.GeoDataFrame,
                buildings: gpd.GeoDataFrame | None,
                rate_aoi: shapely.Geometry | None = None) -> EventStats:
    """All :class:`EventStats` of one event.

    Args:
        aoi: AOI polygons (metric CRS).
        flood: Flood-extent polygons.
        points: Damage points with an integer ``grade`` column (1–3).
        buildings: Building footprints, or None (building figures NaN).
        rate_aoi: Where the building figures are taken: buildings intersecting it (default:
            the AOI); points anywhere may hit them.
    """
    area = _union(aoi.geometry.values)
    inside = shapely.intersects(area, points.geometry.values) if len(points) else np.zeros(0, bool)
    kept = points[inside]
    rates: dict[str, float] = building_rates([], [], np.zeros(0, bool))
    n_buildings = 0
    if buildings is not None and len(buildings):
        where = rate_aoi if rate_aoi is not None else area
        mine = buildings[shapely.intersects(where, buildings.geometry.values)]
        held = buildings_holding_points(mine.geometry.values, points.geometry.values)
        rates = building_rates(mine.geometry.values, flood.geometry.values, held)
        n_buildings = len(mine)
    return EventStats(
        aoi_km2=float(area.area / 1e6),
        flood_share=flood_share(aoi.geometry.values, flood.geometry.values),
        n_points=len(kept),
        points_in_flood=points_in_flood(kept.geometry.values, flood.geometry.values),
        grade_mix=grade_mix(kept["grade"].to_numpy()),
        n_buildings=n_buildings,
        **rates,
    )


def damage_position(damage: Iterable[NDArray[np.uint8]], n_boot: int = 2000,
                    seed: int = 0) -> PositionStats:
    """Where damage pixels (value > 0) lie within square tiles.

    Args:
        damage: ``(n, H, W)`` blocks (or single ``(H, W)`` tiles) of damage grades; tiles
            without damage are skipped.
        n_boot: Bootstrap resamples of the tiles behind ``ci95``.
        seed: Seed of the bootstrap.

    Raises:
        ValueError: If the tiles are not square or change size.
    """
    total: NDArray[np.int64] | None = None
    tile_centre: list[float] = []
    tile_parts: list[NDArray[np.int64]] = []  # NW, NE, SW, SE, centre, inside band, all
    n_tiles = 0
    size = 0
    for block in damage:
        block = np.asarray(block)
        block = block[None] if block.ndim == 2 else block
        if block.shape[1] != block.shape[2] or (size and block.shape[1] != size):
            raise ValueError(f"damage: tiles must be square and of one size, got {block.shape}")
        size = block.shape[1]
        hit = block > 0
        per_tile = hit.sum(axis=(1, 2))
        some = per_tile > 0
        if not some.any():
            continue
        lo, hi = _centre_slice(size)
        centre = hit[:, lo:hi, lo:hi].sum(axis=(1, 2))
        tile_centre.extend((centre[some] / per_tile[some]).tolist())
        half, band = size // 2, _band(size)
        tile_parts.append(np.stack([
            hit[:, :half, :half].sum(axis=(1, 2)), hit[:, :half, half:].sum(axis=(1, 2)),
            hit[:, half:, :half].sum(axis=(1, 2)), hit[:, half:, half:].sum(axis=(1, 2)),
            centre, hit[:, band:size - band, band:size - band].sum(axis=(1, 2)), per_tile,
        ], axis=1)[some])
        n_tiles += int(some.sum())
        counts = hit[some].sum(axis=0, dtype=np.int64)
        total = counts if total is None else total + counts
    if total is None:
        nan = float("nan")
        return PositionStats(0, 0, dict.fromkeys(QUADRANTS, nan), nan, nan, nan, nan, nan,
                             dict.fromkeys([*QUADRANTS, "centre", "border"], (nan, nan)))
    n_px = int(total.sum())
    half = size // 2
    quads = {"NW": total[:half, :half], "NE": total[:half, half:], "SW": total[half:, :half],
             "SE": total[half:, half:]}
    lo, hi = _centre_slice(size)
    band = _band(size)
    inner = total[band:size - band, band:size - band].sum()
    cells = total[: size - size % 4, : size - size % 4].reshape(
        4, size // 4, 4, size // 4).sum(axis=(1, 3))
    centre_share = float(total[lo:hi, lo:hi].sum() / n_px)
    return PositionStats(
        tiles=n_tiles,
        damage_px=n_px,
        quadrants={k: float(v.sum() / n_px) for k, v in quads.items()},
        centre=centre_share,
        ring=1.0 - centre_share,
        border=float(1.0 - inner / n_px),
        centre_tile_mean=float(np.mean(tile_centre)),
        cells_max_over_mean=float(cells.max() / cells.mean()),
        ci95=_bootstrap(np.concatenate(tile_parts), n_boot, seed),
    )


def _band(size: int) -> int:
    """Width in pixels of the border band (``BORDER_FRACTION`` of the side, at least 1)."""
    return max(1, int(round(BORDER_FRACTION * size)))


def _bootstrap(parts: NDArray[np.int64], n_boot: int, seed: int
               ) -> dict[str, tuple[float, float]]:
    """95 % percentile intervals of the pooled shares, resampling tiles with replacement.

    Args:
        parts: ``(n_tiles, 7)`` damage pixels per tile: NW, NE, SW, SE, centre, inside the
            border band, all.
        n_boot: Resamples.
        seed: Seed of the resampling.
    """
    rng = np.random.default_rng(seed)
    n = len(parts)
    shares = []
    for start in range(0, n_boot, 256):
        idx = rng.integers(n, size=(min(256, n_boot - start), n))
        sums = parts[idx].sum(axis=1).astype(np.float64)  # (b, 7)
        shares.append(np.column_stack([sums[:, :5] / sums[:, 6:7], 1.0 - sums[:, 5] / sums[:, 6]]))
    low, high = np.percentile(np.concatenate(shares), [2.5, 97.5], axis=0)
    names = [*QUADRANTS, "centre", "border"]
    return {k: (float(a), float(b)) for k, a, b in zip(names, low, high, strict=True)}


def _centre_slice(size: int) -> tuple[int, int]:
    """Pixel range of the inner square (``CENTRE_FRACTION`` of the side) along one axis."""
    lo = int(round(size * (1.0 - CENTRE_FRACTION) / 2.0))
    return lo, size - lo


def store_damage_blocks(store: Path) -> Iterator[NDArray[np.uint8]]:
    """The ``damage`` layer of a split store, in blocks of one shard (no full copy in memory)."""
    dataset = open_tiles(store)
    n = int(dataset.sizes["tile"])
    for start in range(0, n, SHARD_TILES):
        yield np.asarray(dataset["damage"][start:start + SHARD_TILES].values)


def tile_counts(index: pd.DataFrame) -> dict[str, dict[str, int]]:
    """Per split (and ``all`` kept tiles): tiles, tiles holding damage, important and empty."""
    kept = index[index["split"] != "excluded"]
    out: dict[str, dict[str, int]] = {}
    for name, part in [("all", kept), *[(s, kept[kept["split"] == s]) for s in paths.SPLITS]]:
        out[name] = {
            "tiles": len(part),
            "with_damage": int((part["damage_px"] > 0).sum()),
            "important": int((part["class"] == "important").sum()),
            "empty": int((part["class"] == "empty").sum()),
        }
    return out


def clustering(buildings: gpd.GeoDataFrame, points: gpd.GeoDataFrame, flood: gpd.GeoDataFrame,
               n_permutations: int = N_PERMUTATIONS, seed: int = 0) -> dict[str, Any] | None:
    """The clustering statistic (:func:`floodrl.geo.clustering.clustering_stats`) at 50, 100,
    200 and 400 m over ``buildings``, as a plain mapping; None without buildings.

    Args:
        buildings: Footprints (metric CRS), every building considered.
        points: Graded damage points (same CRS).
        flood: Flood-extent polygons (same CRS).
        n_permutations: Permutations of the stratified null per radius.
        seed: Seed of the permutations.
    """
    if len(buildings) == 0:
        return None
    labels = building_labels(buildings.geometry.values, points.geometry.values,
                             flood.geometry.values)
    return clustering_stats(labels, n_permutations=n_permutations, seed=seed).as_dict()


def scenario_stats(root: Path, crs: str, n_permutations: int = N_PERMUTATIONS,
                   seed: int = 0) -> dict[str, Any]:
    """Event, clustering, position and tile figures of the pipeline outputs under ``root``.

    Reads the raw EMS products and OSM file through the manifest (with the project's readers),
    the fused vectors (building footprints) and the tile stores and index. The clustering
    statistic runs over every building footprint of the OSM file (areas the file leaves
    without buildings take no part) against the products' points and flood extent.

    Args:
        root: Repository root of the pipeline run.
        crs: Metric CRS of the computation.
        n_permutations: Permutations of the clustering statistic's null per radius; 0 leaves
            the statistic out.
        seed: Seed of the permutations.

    Returns:
        ``scenario``, ``event``, ``clustering`` (None with ``clustering_note`` where there is
        no OSM footprint or ``n_permutations`` is 0), ``position`` and ``tiles``.

    Raises:
        SourceError: If a stage's output is missing.
        TileSetError: If a tile store or the index is missing.
    """
    manifest = SourceManifest.read(root / paths.MANIFEST, root)
    products = [read_ems_product(Path(p), crs) for p in manifest.ems]
    vectors = read_vectors(root / paths.VECTORS)
    points = gpd.GeoDataFrame(pd.concat([p.points for p in products], ignore_index=True),
                              geometry="geometry", crs=crs)
    flood = gpd.GeoDataFrame(pd.concat([p.flood for p in products], ignore_index=True),
                             geometry="geometry", crs=crs)
    buildings = vectors.buildings if len(vectors.buildings) else None
    event = event_stats(vectors.aoi, vectors.flood, points, buildings)
    out: dict[str, Any] = {"scenario": manifest.scenario, "event": event.as_dict()}
    out["clustering"], note = None, None
    if n_permutations <= 0:
        note = "not computed (no permutations asked for)"
    elif manifest.osm is None:
        note = "the scenario has no OSM file (no building footprints)"
    else:
        footprints = read_osm(Path(manifest.osm), crs).buildings
        out["clustering"] = clustering(footprints, points, flood, n_permutations, seed)
        if out["clustering"] is None:
            note = f"{manifest.osm}: no building footprints"
    if note is not None:
        out["clustering_note"] = note
    blocks = (b for s in paths.SPLITS for b in store_damage_blocks(root / paths.tile_store(s)))
    out["position"] = damage_position(blocks).as_dict()
    out["tiles"] = tile_counts(read_tile_index(root / paths.TILE_INDEX))
    return out


def real_aoi15_stats(shared: Path, crs: str, n_permutations: int = N_PERMUTATIONS,
                     seed: int = 0) -> dict[str, Any]:
    """Event figures of the real EMSR517 AOI15 (v1), building rates and the clustering
    statistic from the SN8 OSM window.

    Args:
        shared: The folder of the real files (``../shared/data``).
        crs: Metric CRS of the computation.
        n_permutations: Permutations of the clustering statistic's null per radius; 0 leaves
            it out (None).
        seed: Seed of the permutations (0 gives SOURCES.md's figures exactly).

    Returns:
        ``{"event": ..., "window": ..., "clustering": ...}``: the AOI's figures (no buildings:
        the EMS layers hold damaged buildings only), the same over the SN8 window with its 759
        real footprints, and the clustering statistic over those footprints.
    """
    product = read_ems_product(shared / REAL_EMS, crs)
    event = event_stats(product.aoi, product.flood, product.points, None)
    buildings = pyogrio.read_dataframe(shared / REAL_OSM).to_crs(crs)
    window = shapely.box(*buildings.total_bounds)
    in_window = gpd.GeoDataFrame(geometry=[window], crs=crs)
    window_stats = event_stats(in_window, product.flood, product.points, buildings,
                               rate_aoi=window)
    clustered = (clustering(buildings, product.points, product.flood, n_permutations, seed)
                 if n_permutations > 0 else None)
    return {"event": event.as_dict(), "window": window_stats.as_dict(), "clustering": clustered}


def real_aoi15_damage(shared: Path, grid_config: Grid, tiles_config: Tiles, fusion: Fusion
                      ) -> NDArray[np.uint8]:
    """The damage layer of the real AOI15's kept tiles, as the ``tiles`` stage makes it from
    the EMS layers alone (``data.scenario=local`` without OSM): every point a
    ``fusion.fallback_size_m`` square, tiles kept from ``tiles.min_aoi_fraction``.

    Returns:
        ``(n_kept, tile_px, tile_px)`` uint8 grades.
    """
    product = read_ems_product(shared / REAL_EMS, grid_config.crs)
    targets, _ = fuse_damage(product.points, None, fusion.max_distance_m,
                             fusion.fallback_size_m, grid_config.resolution_m)
    grid = aoi_grid(product.aoi.geometry.values, grid_config.crs, grid_config.resolution_m,
                    grid_config.tile_size_m)
    fraction = tile_sums(burn(grid, [(product.aoi, 1)]), grid) / (grid.tile_px ** 2)
    keep = np.flatnonzero((fraction >= tiles_config.min_aoi_fraction) & (fraction > 0))
    return cut_tiles(burn_damage(grid, targets), grid, keep)
