"""From read sources to fused vectors, and from fused vectors to a split tile set.

Two steps, one per DVC stage: :func:`fuse_sources` (reproject + semantic fusion, written as a
GeoPackage) and :func:`build_tileset` (rasterise once per AOI, cut 1 km tiles, split).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import shapely
from numpy.typing import NDArray
from tqdm.auto import tqdm

from floodrl.config import Fusion, Grid, Tiles
from floodrl.geo.fusion import fuse_damage
from floodrl.geo.raster import (
    AoiGrid,
    aoi_grid,
    burn,
    burn_damage,
    burn_infra,
    cut_tiles,
    dem_tile,
    reproject_dem,
    tile_sums,
)
from floodrl.geo.sources import SourceError, Sources
from floodrl.geo.tiles import TileSet, TileSetError, classify_tiles, split_tiles
from floodrl.io import atomic_path
from floodrl.tile import INFRA_BUILDING

logger = logging.getLogger(__name__)
VECTOR_LAYERS = ("aoi", "targets", "buildings", "roads", "water", "flood", "osm_extent")
NO_SOURCE = "none"


@dataclass
class AoiVectors:
    """Every vector layer of an AOI after fusion, in the project CRS (metres).

    Attributes:
        aoi: Assessed-area polygons (union of the EMS products' AOIs), with the ``product``
            each came from.
        targets: Fused damage footprints with ``grade`` (1–3), ``source`` and ``n_points``:
            the ``damage`` layer, and nothing else.
        buildings: All building footprints of a building source (OSM), possibly empty, with a
            ``source`` column; never made from the damage points.
        roads: Road polygons (buffered centre lines; geometry only).
        water: Water polygons.
        flood: Flood-extent polygons.
        osm_extent: The area the OSM source describes (0 or 1 polygon) with a ``kind`` column
            (``bounds`` or ``hull``, see :class:`~floodrl.geo.sources.OsmLayers`).
    """

    aoi: gpd.GeoDataFrame
    targets: gpd.GeoDataFrame
    buildings: gpd.GeoDataFrame
    roads: gpd.GeoDataFrame
    water: gpd.GeoDataFrame
    flood: gpd.GeoDataFrame
    osm_extent: gpd.GeoDataFrame | None = None

    @property
    def building_source(self) -> str:
        """``"osm"`` (or the building sources, joined by ``+``) or ``"none"``."""
        if not len(self.buildings):
            return NO_SOURCE
        if "source" not in self.buildings.columns:
            return "osm"
        return "+".join(sorted({str(v) for v in self.buildings["source"]}))

    @property
    def extent_kind(self) -> str:
        """How the OSM extent was found (``bounds`` / ``hull``), or ``"none"``."""
        extent = self.osm_extent
        if extent is None or not len(extent):
            return NO_SOURCE
        return str(extent["kind"].iloc[0])


def _concat(frames: list[gpd.GeoDataFrame], crs: str) -> gpd.GeoDataFrame:
    frames = [f[["geometry"]] for f in frames if len(f)]
    if not frames:
        return gpd.GeoDataFrame({"geometry": gpd.GeoSeries([], crs=crs)}, crs=crs)
    return gpd.GeoDataFrame(pd.concat(frames, ignore_index=True), geometry="geometry", crs=crs)


def _aoi_frame(sources: Sources, crs: str) -> gpd.GeoDataFrame:
    """The products' AOI polygons with their ``product`` name.

    Raises:
        SourceError: If two EMS products have the same name (the same product given twice).
    """
    names = [p.name for p in sources.ems]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise SourceError(f"data: EMS product {twice[0]} given twice")
    frames = [gpd.GeoDataFrame({"product": [p.name] * len(p.aoi)},
                               geometry=p.aoi.geometry.to_numpy(), crs=crs)
              for p in sources.ems if len(p.aoi)]
    if not frames:
        return gpd.GeoDataFrame({"product": pd.Series([], dtype=str)},
                                geometry=gpd.GeoSeries([], crs=crs), crs=crs)
    return gpd.GeoDataFrame(pd.concat(frames, ignore_index=True), geometry="geometry", crs=crs)


def _extent_frame(sources: Sources, crs: str) -> gpd.GeoDataFrame:
    """The OSM extent as a 0- or 1-row frame with its ``kind``."""
    osm = sources.osm
    if osm is None or osm.extent is None:
        return gpd.GeoDataFrame({"kind": pd.Series([], dtype=str)},
                                geometry=gpd.GeoSeries([], crs=crs), crs=crs)
    return gpd.GeoDataFrame({"kind": [osm.extent_kind]}, geometry=[osm.extent], crs=crs)


def fuse_sources(sources: Sources, fusion: Fusion, grid: Grid) -> tuple[AoiVectors, dict[str, Any]]:
    """Fuse damage points with building footprints and collect the context layers.

    Each source gives what it has (:meth:`~floodrl.geo.sources.Sources.layer_sources`): roads
    and water from OSM where it holds them, else from the EMS layers; buildings only from OSM.
    The EMS points are targets: they never become buildings (their squares live in
    ``targets``, the damage layer, only).

    Returns:
        ``(vectors, metrics)``; metrics hold the fusion counts (``matched_within``,
        ``matched_nearest``, ``fallback``), ``building_source``, ``buildings`` (count per
        source), ``layer_sources``, the OSM extent (``osm_extent``: kind, ``osm_extent_km2``)
        and the source notes.
    """
    crs = grid.crs
    points = pd.concat([p.points for p in sources.ems], ignore_index=True)
    points = gpd.GeoDataFrame(points, geometry="geometry", crs=crs)
    layer_sources = sources.layer_sources()
    osm = sources.osm
    buildings = _concat([osm.buildings] if osm is not None else [], crs)
    buildings["source"] = "osm"
    targets, stats = fuse_damage(
        points, buildings if len(buildings) else None, fusion.max_distance_m,
        fusion.fallback_size_m, grid.resolution_m
    )
    context = {}
    for layer in ("roads", "water"):
        if layer_sources[layer] == "osm" and osm is not None:
            context[layer] = _concat([getattr(osm, layer)], crs)
        else:
            context[layer] = _concat([getattr(p, layer) for p in sources.ems], crs)
    vectors = AoiVectors(
        aoi=_aoi_frame(sources, crs),
        targets=targets,
        buildings=buildings,
        roads=context["roads"],
        water=context["water"],
        flood=_concat([p.flood for p in sources.ems], crs),
        osm_extent=_extent_frame(sources, crs),
    )
    extent = vectors.osm_extent
    metrics: dict[str, Any] = {
        **stats.as_dict(),
        "points_raw": int(sum(p.n_points_raw for p in sources.ems)),
        "building_source": vectors.building_source,
        "buildings": {vectors.building_source: len(buildings)} if len(buildings) else {},
        "layer_sources": layer_sources,
        "osm_extent": vectors.extent_kind,
        "osm_extent_km2": round(float(extent.area.sum()) / 1e6, 3) if extent is not None
        else 0.0,
        "products": [p.name for p in sources.ems],
        "notes": list(sources.warnings),
    }
    return vectors, metrics


def write_vectors(vectors: AoiVectors, path: Path) -> Path:
    """Write all layers into one GeoPackage (temporary file, then rename)."""
    with atomic_path(path) as temporary:
        for layer in VECTOR_LAYERS:
            frame = getattr(vectors, layer)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                pyogrio.write_dataframe(
                    frame, temporary, layer=layer, driver="GPKG", promote_to_multi=True
                )
    return path


def read_vectors(path: Path) -> AoiVectors:
    """Read the GeoPackage written by :func:`write_vectors`.

    Raises:
        SourceError: If the file is missing or its ``aoi`` layer holds no polygon with an area.
    """
    if not path.exists():
        raise SourceError(f"{path}: fused vectors not found (run `dvc repro vectors`)")
    present = {str(name) for name in pyogrio.list_layers(path)[:, 0]}
    missing = [name for name in VECTOR_LAYERS if name not in present]
    if missing:
        raise SourceError(f"{path}: layer {missing[0]} missing (written by an older floodrl; "
                          "run `dvc repro vectors`)")
    layers = {name: pyogrio.read_dataframe(path, layer=name) for name in VECTOR_LAYERS}
    if not (shapely.area(layers["aoi"].geometry.values) > 0).any():
        raise SourceError(f"{path}: layer aoi holds no polygon with an area")
    targets = layers["targets"]
    if len(targets):
        targets["grade"] = targets["grade"].astype(np.uint8)
    return AoiVectors(**layers)


def _tile_table(grid: AoiGrid, indices: np.ndarray) -> pd.DataFrame:
    origins = np.array([grid.tile_origin(int(i)) for i in indices]).reshape(-1, 2)
    rows, cols = np.divmod(indices, grid.n_tile_cols)
    return pd.DataFrame(
        {
            "tile_id": [grid.tile_id(int(i)) for i in indices],
            "x_west": origins[:, 0],
            "y_north": origins[:, 1],
            "row": rows.astype(np.int64),
            "col": cols.astype(np.int64),
        }
    )


def infra_buildings(vectors: AoiVectors) -> gpd.GeoDataFrame:
    """The polygons of the infra layer's building band: the building sources' footprints only.

    Never the targets: EMS damage points (and the fallback squares made of them) mark damaged
    buildings only, so a building band drawn from them would be the damage layer itself
    (tests/test_leak.py).
    """
    return vectors.buildings


def tile_fraction(grid: AoiGrid, area: gpd.GeoDataFrame | None) -> NDArray[np.float64]:
    """``(n_tiles,)`` fraction of each grid tile's area inside the polygons of ``area`` (0
    without any)."""
    if area is None or not len(area):
        return np.zeros(grid.n_tiles)
    bounds = np.array([grid.tile_bounds(i) for i in range(grid.n_tiles)]).reshape(-1, 4)
    boxes = shapely.box(bounds[:, 0], bounds[:, 1], bounds[:, 2], bounds[:, 3])
    inside = shapely.area(shapely.intersection(boxes, shapely.union_all(area.geometry.values)))
    return np.clip(inside / grid.tile_size_m**2, 0.0, 1.0)


def tile_osm_coverage(grid: AoiGrid, extent: gpd.GeoDataFrame | None) -> NDArray[np.float64]:
    """``(n_tiles,)`` fraction of each grid tile's area inside the OSM extent (0 without one)."""
    return tile_fraction(grid, extent)


def tile_products(grid: AoiGrid, aoi: gpd.GeoDataFrame) -> NDArray[np.str_]:
    """``(n_tiles,)`` the EMS product whose AOI covers most of each grid tile (``""`` where
    none does; an AOI frame without ``product`` names every tile ``""``)."""
    if "product" not in aoi.columns or not len(aoi):
        return np.full(grid.n_tiles, "", dtype=object)
    names = sorted({str(v) for v in aoi["product"]})
    fractions = np.stack([tile_fraction(grid, aoi[aoi["product"] == name]) for name in names])
    best = np.asarray(names, dtype=object)[np.argmax(fractions, axis=0)]
    return np.where(fractions.max(axis=0) > 0, best, "")


def build_tileset(
    vectors: AoiVectors,
    dem_paths: list[Path],
    grid_config: Grid,
    tiles_config: Tiles,
    progress: bool = True,
) -> tuple[TileSet, pd.DataFrame, dict[str, Any]]:
    """Rasterise an AOI once at the grid resolution, cut aligned tiles and split them.

    Args:
        vectors: Fused vector layers.
        dem_paths: DEM rasters, possibly empty (terrain then 0, coverage 0).
        grid_config: Grid section of the params.
        tiles_config: Tiles section of the params.
        progress: Show a progress bar.

    Returns:
        ``(kept, all_tiles, metrics)``: the kept tiles with layers and their split; a table of
        every grid tile (``split = "excluded"`` for those below ``tiles.min_aoi_fraction`` or
        ``tiles.min_osm_coverage``), with ``osm_coverage`` (fraction of the tile inside the OSM
        extent), ``osm_extent`` (``bounds`` / ``hull`` / ``none``) and ``building_source``
        (the building source where the tile meets the OSM extent, else ``none``); summary
        metrics.

    Raises:
        TileSetError: If no tile has enough of its area inside the AOI (and the OSM extent),
            or the split cannot be drawn.
    """
    grid = aoi_grid(
        vectors.aoi.geometry.values,
        grid_config.crs,
        grid_config.resolution_m,
        grid_config.tile_size_m,
    )
    steps = tqdm(total=6, desc="tiles", unit="step", disable=not progress)
    px = grid.tile_px * grid.tile_px

    steps.set_postfix_str("aoi")
    aoi_canvas = burn(grid, [(vectors.aoi, 1)])
    aoi_fraction = tile_sums(aoi_canvas, grid) / px
    in_aoi = (aoi_fraction >= tiles_config.min_aoi_fraction) & (aoi_fraction > 0)
    if not in_aoi.any():
        raise TileSetError(
            f"AOI overlaps no tile with at least tiles.min_aoi_fraction="
            f"{tiles_config.min_aoi_fraction} of its area inside "
            f"(largest: {aoi_fraction.max():.3f})"
        )
    osm_coverage = tile_osm_coverage(grid, vectors.osm_extent)
    keep = np.flatnonzero(in_aoi & (osm_coverage >= tiles_config.min_osm_coverage))
    if keep.size == 0:
        raise TileSetError(
            f"no tile inside the AOI has tiles.min_osm_coverage={tiles_config.min_osm_coverage} "
            f"of its area inside the OSM extent ({vectors.extent_kind}; largest: "
            f"{osm_coverage[in_aoi].max():.3f})"
        )
    steps.update()

    steps.set_postfix_str("infra")
    infra_canvas = burn_infra(grid, infra_buildings(vectors), vectors.roads, vectors.water)
    steps.update()
    steps.set_postfix_str("damage")
    damage_canvas = burn_damage(grid, vectors.targets)
    steps.update()
    steps.set_postfix_str("flood")
    flood_canvas = burn(grid, [(vectors.flood, 1)])
    # Where the building source describes the ground: outside it no building in `infra` means
    # "nobody mapped one", which the prior must not read as "none there".
    known_canvas = (burn(grid, [(vectors.osm_extent, 1)]) if vectors.osm_extent is not None
                    else np.zeros(grid.shape, np.uint8))
    steps.update()

    steps.set_postfix_str("dem")
    dem = reproject_dem(dem_paths, grid) if dem_paths else None
    heights = np.zeros((keep.size, grid.tile_px, grid.tile_px), np.float32)
    valid = np.zeros(heights.shape, bool)
    for k, index in enumerate(keep):
        heights[k], valid[k] = dem_tile(dem, grid, int(index))
    steps.update()

    steps.set_postfix_str("cut")
    layers: dict[str, np.ndarray] = {
        "infra": cut_tiles(infra_canvas, grid, keep),
        "flood": cut_tiles(flood_canvas, grid, keep),
        "damage": cut_tiles(damage_canvas, grid, keep),
        "aoi": cut_tiles(aoi_canvas, grid, keep),
        "known": cut_tiles(known_canvas, grid, keep),
    }
    inside = valid & (layers["aoi"] > 0)
    if dem is not None and inside.any():
        low, high = float(heights[inside].min()), float(heights[inside].max())
    else:
        low, high = 0.0, 1.0
    scale = 255.0 / max(high - low, 1e-6)
    layers["dem"] = (
        np.where(valid, np.clip((heights - low) * scale, 0, 255), 0).round().astype(np.uint8)
    )
    layers["dem_m"] = heights

    table = _tile_table(grid, np.arange(grid.n_tiles))
    table["aoi_fraction"] = aoi_fraction
    table["damage_px"] = tile_sums(damage_canvas, grid, 1)
    table["damaged_px"] = tile_sums(damage_canvas, grid, 2)
    table["destroyed_px"] = tile_sums(damage_canvas, grid, 3)
    table["flood_px"] = tile_sums(flood_canvas, grid, 1)
    building_view = infra_canvas == INFRA_BUILDING
    table["building_px"] = tile_sums(building_view.view(np.uint8), grid, 1)
    table["dem_coverage"] = 0.0
    table.loc[keep, "dem_coverage"] = valid.reshape(keep.size, -1).mean(axis=1)
    table["osm_coverage"] = osm_coverage
    table["osm_extent"] = vectors.extent_kind
    table["building_source"] = np.where(osm_coverage > 0, vectors.building_source, NO_SOURCE)
    table["product"] = tile_products(grid, vectors.aoi)
    table["class"] = classify_tiles(
        table["damage_px"].to_numpy(), tiles_config.important_min_damage_px
    )
    table["split"] = "excluded"
    kept_table = table.iloc[keep].reset_index(drop=True)
    kept_table["split"] = split_tiles(
        kept_table["tile_id"].to_numpy().astype(str),
        kept_table["class"].to_numpy().astype(str),
        kept_table["product"].to_numpy().astype(str),
        tiles_config,
    )
    table.loc[keep, "split"] = kept_table["split"].to_numpy()
    steps.update()
    steps.close()

    kept = TileSet(layers=layers, table=kept_table, crs=grid.crs, resolution_m=grid.resolution_m)
    aoi_area_km2 = float(shapely.union_all(vectors.aoi.geometry.values).area) / 1e6
    metrics: dict[str, Any] = {
        "aoi_area_km2": round(aoi_area_km2, 3),
        "grid_tiles": int(grid.n_tiles),
        "kept_tiles": int(keep.size),
        "tiles_km2_covered": round(float(kept_table["aoi_fraction"].sum()), 3),
        "dem_range_m": [round(low, 2), round(high, 2)],
        "dem_coverage_mean": round(float(kept_table["dem_coverage"].mean()), 4),
        "splits": {s: int((kept_table["split"] == s).sum()) for s in ("train", "val", "test")},
        "products": {
            str(name): {s: int(((kept_table["product"] == name) & (kept_table["split"] == s))
                               .sum()) for s in ("train", "val", "test")}
            for name in sorted(set(kept_table["product"]))
        },
        "classes": {
            c: int((kept_table["class"] == c).sum()) for c in ("important", "empty", "other")
        },
        "damage_px": int(kept_table["damage_px"].sum()),
        "flood_px": int(kept_table["flood_px"].sum()),
        "building_source": vectors.building_source,
        "building_px": int(kept_table["building_px"].sum()),
        "tiles_with_buildings": int((kept_table["building_px"] > 0).sum()),
        "osm_extent": vectors.extent_kind,
        "min_osm_coverage": float(tiles_config.min_osm_coverage),
        "osm_covered_tiles": {
            f">={q}": int((kept_table["osm_coverage"] >= q).sum()) for q in (0.01, 0.5, 0.99)
        },
    }
    return kept, table, metrics
