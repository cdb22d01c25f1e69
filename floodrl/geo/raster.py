"""Rasterisation of a whole AOI on the 2 m grid, once, and the aligned 1 km tile grid over it.

The grid is snapped to whole multiples of the tile size in the projected CRS, so tiles of
different runs and scenarios line up. Rows run north → south (row 0 at ``y_max``), as in any
GeoTIFF. Vector layers are burnt once for the whole AOI canvas; tiles are views cut from it.
The DEM (30–90 m sources) is reprojected once to a coarse grid and bilinearly interpolated to
2 m only inside the tiles that are kept.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import geopandas as gpd
import numpy as np
import rasterio
import rasterio.features
import rasterio.warp
import shapely
from affine import Affine
from numpy.typing import NDArray
from scipy import ndimage

from floodrl.tile import INFRA_BUILDING, INFRA_ROAD, INFRA_WATER


class RasterError(ValueError):
    """An input cannot be rasterised onto the AOI grid."""


@dataclass(frozen=True)
class AoiGrid:
    """An aligned grid of square tiles covering an AOI's bounding box.

    Attributes:
        x_min: West edge, metres (a multiple of ``tile_size_m``).
        y_max: North edge, metres (a multiple of ``tile_size_m``).
        n_tile_cols: Tiles west → east.
        n_tile_rows: Tiles north → south.
        tile_px: Tile edge in pixels.
        resolution_m: Pixel size in metres.
        crs: Projected CRS of the grid.
    """

    x_min: float
    y_max: float
    n_tile_cols: int
    n_tile_rows: int
    tile_px: int
    resolution_m: float
    crs: str

    @property
    def tile_size_m(self) -> float:
        """Tile edge in metres."""
        return self.tile_px * self.resolution_m

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the whole canvas in pixels."""
        return (self.n_tile_rows * self.tile_px, self.n_tile_cols * self.tile_px)

    @property
    def transform(self) -> Affine:
        """GDAL-style affine transform of the canvas."""
        return Affine(self.resolution_m, 0.0, self.x_min, 0.0, -self.resolution_m, self.y_max)

    @property
    def n_tiles(self) -> int:
        """Number of tiles in the grid."""
        return self.n_tile_rows * self.n_tile_cols

    def tile_origin(self, index: int) -> tuple[float, float]:
        """``(x_west, y_north)`` in metres of tile ``index`` (row-major, north-west first)."""
        row, col = divmod(index, self.n_tile_cols)
        return (self.x_min + col * self.tile_size_m, self.y_max - row * self.tile_size_m)

    def tile_id(self, index: int) -> str:
        """``E<km>_N<km>`` of the tile's south-west corner."""
        x_west, y_north = self.tile_origin(index)
        y_south = y_north - self.tile_size_m
        return f"E{x_west / 1000:g}_N{y_south / 1000:g}"

    def tile_bounds(self, index: int) -> tuple[float, float, float, float]:
        """``(minx, miny, maxx, maxy)`` of tile ``index`` in metres."""
        x_west, y_north = self.tile_origin(index)
        return (x_west, y_north - self.tile_size_m, x_west + self.tile_size_m, y_north)


def aoi_grid(
    aoi: Iterable[shapely.Geometry], crs: str, resolution_m: float, tile_size_m: float
) -> AoiGrid:
    """The aligned tile grid over the bounding box of the AOI polygons.

    Args:
        aoi: AOI polygons in ``crs``.
        crs: Projected CRS (metres).
        resolution_m: Pixel size, metres.
        tile_size_m: Tile edge, metres.
    """
    minx, miny, maxx, maxy = shapely.total_bounds(np.asarray(list(aoi), dtype=object))
    if not np.isfinite([minx, miny, maxx, maxy]).all() or maxx <= minx or maxy <= miny:
        raise RasterError("AOI: empty or degenerate polygon, no tile grid can be laid")
    x_min = math.floor(minx / tile_size_m) * tile_size_m
    y_min = math.floor(miny / tile_size_m) * tile_size_m
    x_max = math.ceil(maxx / tile_size_m) * tile_size_m
    y_max = math.ceil(maxy / tile_size_m) * tile_size_m
    return AoiGrid(
        x_min=x_min,
        y_max=y_max,
        n_tile_cols=int(round((x_max - x_min) / tile_size_m)),
        n_tile_rows=int(round((y_max - y_min) / tile_size_m)),
        tile_px=int(round(tile_size_m / resolution_m)),
        resolution_m=resolution_m,
        crs=crs,
    )


def burn(
    grid: AoiGrid,
    layers: Iterable[tuple[gpd.GeoDataFrame | Iterable[shapely.Geometry], int | NDArray[np.uint8]]],
) -> NDArray[np.uint8]:
    """Burn polygons into one uint8 canvas, later layers over earlier ones.

    Args:
        grid: The AOI grid.
        layers: ``(geometries, value)`` pairs; ``value`` is one number or one per geometry.

    Returns:
        ``(H, W)`` uint8 canvas, 0 where nothing was burnt.
    """
    shapes: list[tuple[shapely.Geometry, int]] = []
    for geometries, value in layers:
        geoms = (
            geometries.geometry.values
            if isinstance(geometries, gpd.GeoDataFrame)
            else np.asarray(list(geometries), dtype=object)
        )
        values = np.broadcast_to(np.asarray(value), (len(geoms),))
        keep = ~shapely.is_empty(geoms) & ~shapely.is_missing(geoms)
        shapes.extend(zip(geoms[keep], values[keep].tolist(), strict=True))
    if not shapes:
        return np.zeros(grid.shape, dtype=np.uint8)
    return rasterio.features.rasterize(
        shapes, out_shape=grid.shape, transform=grid.transform, fill=0, dtype="uint8"
    )


def burn_infra(
    grid: AoiGrid, buildings: gpd.GeoDataFrame, roads: gpd.GeoDataFrame, water: gpd.GeoDataFrame
) -> NDArray[np.uint8]:
    """The paper's infrastructure bands: water over roads over buildings over background."""
    return burn(grid, [(buildings, INFRA_BUILDING), (roads, INFRA_ROAD), (water, INFRA_WATER)])


def burn_damage(grid: AoiGrid, targets: gpd.GeoDataFrame) -> NDArray[np.uint8]:
    """Damage grade of target footprints; where footprints overlap the worst grade wins."""
    ordered = targets.sort_values("grade", kind="stable")
    return burn(grid, [(ordered, ordered["grade"].to_numpy().astype(np.uint8))])


@dataclass(frozen=True)
class CoarseDem:
    """A DEM reprojected onto a coarse version of the AOI grid.

    Attributes:
        height_m: ``(H / f, W / f)`` float32 heights, metres; NaN where no source covers.
        factor: Fine pixels per coarse pixel along each axis.
    """

    height_m: NDArray[np.float32]
    factor: int


def reproject_dem(paths: list[Path], grid: AoiGrid, coarse_m: float = 10.0) -> CoarseDem:
    """Reproject one or more DEM rasters onto a coarse copy of the AOI grid (bilinear).

    Args:
        paths: GeoTIFF or SRTM ``.hgt`` files, any CRS; earlier files win where they overlap.
        grid: The AOI grid.
        coarse_m: Coarse pixel size, metres; rounded to a whole multiple of the fine pixel.

    Raises:
        RasterError: If a file cannot be read, has no CRS, or is nodata all over the AOI.
    """
    factor = max(1, int(round(coarse_m / grid.resolution_m)))
    if grid.tile_px % factor:
        factor = 1
    height, width = grid.shape[0] // factor, grid.shape[1] // factor
    out = np.full((height, width), np.nan, dtype=np.float32)
    transform = grid.transform @ Affine.scale(factor)
    for path in paths:
        try:
            with rasterio.open(path) as source:
                if source.crs is None:
                    raise RasterError(f"{path}: DEM has no CRS")
                band = np.full((height, width), np.nan, dtype=np.float32)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    rasterio.warp.reproject(
                        rasterio.band(source, 1),
                        band,
                        dst_transform=transform,
                        dst_crs=grid.crs,
                        dst_nodata=np.nan,
                        resampling=rasterio.warp.Resampling.bilinear,
                    )
        except rasterio.errors.RasterioError as error:
            message = str(error).splitlines()[0]
            raise RasterError(f"{path}: cannot read DEM: {message}") from None
        if not np.isfinite(band).any():
            raise RasterError(f"{path}: DEM is all nodata over the AOI")
        fill = np.isnan(out) & np.isfinite(band)
        out[fill] = band[fill]
    return CoarseDem(height_m=out, factor=factor)


def dem_tile(
    dem: CoarseDem | None, grid: AoiGrid, index: int
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Bilinear 2 m heights of one tile from the coarse DEM.

    Returns:
        ``(height_m, valid)``, both ``(tile_px, tile_px)``; height is 0 where ``valid`` is False.
    """
    size = grid.tile_px
    if dem is None:
        return np.zeros((size, size), np.float32), np.zeros((size, size), bool)
    row, col = divmod(index, grid.n_tile_cols)
    f = dem.factor
    centres = (np.arange(size, dtype=np.float64) + 0.5) / f - 0.5
    rows = centres + row * size / f
    cols = centres + col * size / f
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    valid_coarse = np.isfinite(dem.height_m).astype(np.float32)
    values = np.nan_to_num(dem.height_m, nan=0.0)
    weight = ndimage.map_coordinates(valid_coarse, [rr, cc], order=1, mode="nearest")
    height = ndimage.map_coordinates(values, [rr, cc], order=1, mode="nearest")
    valid = weight >= 0.5
    with np.errstate(invalid="ignore", divide="ignore"):
        height = np.where(valid, height / np.maximum(weight, 1e-6), 0.0)
    return height.astype(np.float32), valid


def tile_view(canvas: NDArray[np.uint8], grid: AoiGrid) -> NDArray[np.uint8]:
    """View a ``(H, W)`` canvas as ``(n_tile_rows, n_tile_cols, tile_px, tile_px)`` (no copy)."""
    size = grid.tile_px
    return canvas.reshape(grid.n_tile_rows, size, grid.n_tile_cols, size).swapaxes(1, 2)


def cut_tiles(
    canvas: NDArray[np.uint8], grid: AoiGrid, indices: NDArray[np.int64] | None = None
) -> NDArray[np.uint8]:
    """Copy tiles out of a canvas.

    Args:
        canvas: ``(H, W)`` canvas of the AOI grid.
        grid: The AOI grid.
        indices: Row-major tile indices (north-west first); all tiles when None.

    Returns:
        ``(len(indices), tile_px, tile_px)`` array.
    """
    view = tile_view(canvas, grid)
    if indices is None:
        indices = np.arange(grid.n_tiles)
    rows, cols = np.divmod(np.asarray(indices, dtype=np.int64), grid.n_tile_cols)
    return np.ascontiguousarray(view[rows, cols])


def tile_sums(
    canvas: NDArray[np.uint8], grid: AoiGrid, predicate_min: int = 1
) -> NDArray[np.int64]:
    """Pixels ``>= predicate_min`` per tile, ``(n_tiles,)`` row-major."""
    view = tile_view(canvas, grid)
    return (view >= predicate_min).sum(axis=(2, 3), dtype=np.int64).reshape(-1)
