"""Fusion rules: within, nearest (point kept inside), fallback squares, worst grade."""

import geopandas as gpd
import numpy as np
import shapely

from floodrl.geo.fusion import fuse_damage

CRS = "EPSG:25832"


def _points(xy: list[tuple[float, float]], grades: list[int]) -> gpd.GeoDataFrame:
    return gpd.GeoDataFrame(
        {"grade": np.array(grades, np.uint8)},
        geometry=[shapely.Point(x, y) for x, y in xy],
        crs=CRS,
    )


def _buildings() -> gpd.GeoDataFrame:
    return gpd.GeoDataFrame(
        geometry=[shapely.box(0, 0, 10, 10), shapely.box(100, 0, 120, 20)], crs=CRS
    )


def test_point_inside_takes_whole_footprint_with_worst_grade() -> None:
    targets, stats = fuse_damage(_points([(5, 5), (6, 6)], [1, 3]), _buildings(), 10.0, 12.0)
    assert stats.matched_within == 2 and stats.fallback == 0
    assert len(targets) == 1
    assert targets.iloc[0]["grade"] == 3
    assert targets.iloc[0].geometry.equals(shapely.box(0, 0, 10, 10))
    assert targets.iloc[0]["n_points"] == 2


def test_nearest_within_max_distance_keeps_point_inside_target() -> None:
    points = _points([(125, 10)], [2])  # 5 m east of the second building
    targets, stats = fuse_damage(points, _buildings(), 10.0, 12.0, pixel_size_m=2.0)
    assert stats.matched_nearest == 1
    target = targets.iloc[0].geometry
    assert target.contains(shapely.Point(125, 10))
    assert target.contains(shapely.box(101, 1, 119, 19))


def test_far_point_gets_fallback_square() -> None:
    targets, stats = fuse_damage(_points([(500, 500)], [2]), _buildings(), 10.0, 12.0)
    assert stats.fallback == 1
    assert targets.iloc[0]["source"] == "fallback"
    assert abs(targets.iloc[0].geometry.area - 144.0) < 1e-6
    assert targets.iloc[0].geometry.contains(shapely.Point(500, 500))


def test_no_buildings_means_all_fallback() -> None:
    targets, stats = fuse_damage(_points([(5, 5), (50, 50)], [1, 2]), None, 10.0, 12.0)
    assert stats.fallback == 2 and stats.targets == 2
    assert (targets["source"] == "fallback").all()


def test_max_distance_zero_disables_nearest() -> None:
    _, stats = fuse_damage(_points([(125, 10)], [2]), _buildings(), 0.0, 12.0)
    assert stats.fallback == 1
