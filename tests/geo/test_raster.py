"""Tile grid alignment, band encoding and the DEM resampling."""

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import shapely
from rasterio.transform import from_origin

from floodrl.geo.raster import (
    RasterError,
    aoi_grid,
    burn_damage,
    burn_infra,
    cut_tiles,
    dem_tile,
    reproject_dem,
    tile_sums,
)
from floodrl.tile import INFRA_BUILDING, INFRA_ROAD, INFRA_WATER

CRS = "EPSG:25832"


def test_grid_snaps_to_whole_tiles() -> None:
    grid = aoi_grid([shapely.box(360_123, 5_590_456, 362_001, 5_591_999)], CRS, 2.0, 1000.0)
    assert (grid.x_min, grid.y_max) == (360_000, 5_592_000)
    assert (grid.n_tile_cols, grid.n_tile_rows) == (3, 2)
    assert grid.shape == (1000, 1500)
    assert grid.tile_id(0) == "E360_N5591"
    assert grid.tile_bounds(5) == (362_000, 5_590_000, 363_000, 5_591_000)


def test_degenerate_aoi_is_refused() -> None:
    with pytest.raises(RasterError, match="AOI"):
        aoi_grid([shapely.Point(0, 0)], CRS, 2.0, 1000.0)


def test_bands_water_over_roads_over_buildings() -> None:
    grid = aoi_grid([shapely.box(0, 0, 1000, 1000)], CRS, 2.0, 1000.0)
    frame = lambda geom: gpd.GeoDataFrame(geometry=[geom], crs=CRS)  # noqa: E731
    buildings = frame(shapely.box(0, 0, 100, 100))
    roads = frame(shapely.box(50, 0, 60, 1000))
    water = frame(shapely.box(0, 55, 1000, 58))
    infra = burn_infra(grid, buildings, roads, water)
    assert set(np.unique(infra)) == {0, INFRA_BUILDING, INFRA_ROAD, INFRA_WATER}
    # Row 0 is north: y = 10 m lies at row (1000 - 10) / 2.
    assert infra[495, 5] == INFRA_BUILDING
    assert infra[495, 27] == INFRA_ROAD
    assert infra[(1000 - 56) // 2, 27] == INFRA_WATER
    assert infra[10, 400] == 0


def test_worst_grade_wins_where_targets_overlap() -> None:
    grid = aoi_grid([shapely.box(0, 0, 1000, 1000)], CRS, 2.0, 1000.0)
    targets = gpd.GeoDataFrame(
        {"grade": np.array([3, 1], np.uint8)},
        geometry=[shapely.box(0, 0, 20, 20), shapely.box(10, 10, 40, 40)],
        crs=CRS,
    )
    damage = burn_damage(grid, targets)
    assert damage[(1000 - 15) // 2, 7] == 3
    assert damage[(1000 - 35) // 2, 17] == 1


def test_cut_tiles_matches_canvas_slices() -> None:
    grid = aoi_grid([shapely.box(0, 0, 3000, 2000)], CRS, 10.0, 1000.0)
    canvas = np.arange(grid.shape[0] * grid.shape[1], dtype=np.int64).reshape(grid.shape)
    canvas = (canvas % 251).astype(np.uint8)
    tiles = cut_tiles(canvas, grid)
    assert tiles.shape == (6, 100, 100)
    np.testing.assert_array_equal(tiles[4], canvas[100:200, 100:200])
    np.testing.assert_array_equal(cut_tiles(canvas, grid, np.array([5]))[0], canvas[100:, 200:])
    assert tile_sums(canvas, grid, 1)[4] == int((canvas[100:200, 100:200] >= 1).sum())


def test_dem_is_reprojected_and_partial_coverage_reported(tmp_path) -> None:
    path = tmp_path / "dem.tif"
    values = np.tile(np.arange(50, dtype=np.float32) * 20.0, (100, 1))  # 1 m per metre east
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=50,
        height=100,
        count=1,
        dtype="float32",
        crs=CRS,
        transform=from_origin(0, 2000, 20, 20),
        nodata=-1,
    ) as sink:
        sink.write(values, 1)
    grid = aoi_grid([shapely.box(0, 0, 2000, 2000)], CRS, 2.0, 1000.0)
    dem = reproject_dem([path], grid)
    west, valid_west = dem_tile(dem, grid, 0)
    east, valid_east = dem_tile(dem, grid, 1)
    assert valid_west.all() and not valid_east.any()
    assert np.all(np.diff(west[250, 50:450]) >= 0)
    assert abs(float(west[250, 250]) - 500.0) < 25.0


def test_all_nodata_dem_is_refused(tmp_path) -> None:
    path = tmp_path / "void.tif"
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=10,
        height=10,
        count=1,
        dtype="float32",
        crs=CRS,
        transform=from_origin(0, 1000, 100, 100),
        nodata=-1,
    ) as sink:
        sink.write(np.full((10, 10), -1, np.float32), 1)
    grid = aoi_grid([shapely.box(0, 0, 1000, 1000)], CRS, 2.0, 1000.0)
    with pytest.raises(RasterError, match="void.tif: DEM is all nodata"):
        reproject_dem([path], grid)
