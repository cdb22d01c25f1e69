"""Semantic fusion: sparse EMS damage points → whole building footprints as targets.

Copernicus EMS encodes a damaged building as one point. The paper rasterises the whole footprint
of the building the point belongs to instead (section 2.2). Rules, in order:

1. A point inside an OSM building polygon is matched to it (``match = "within"``).
2. Otherwise the nearest building within ``max_distance_m`` is taken (``match = "nearest"``);
   the target then also includes a one-pixel square at the point, so every graded point lies
   inside some target footprint.
3. Otherwise the point gets an axis-aligned square of ``fallback_size_m`` centred on it
   (``match = "fallback"``).

A building matched by several points carries the worst grade among them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import geopandas as gpd
import numpy as np
import pandas as pd
import shapely


@dataclass(frozen=True)
class FusionStats:
    """Counts of the fusion, written to the stage metrics file."""

    points: int
    matched_within: int
    matched_nearest: int
    fallback: int
    targets: int
    targets_from_osm: int

    def as_dict(self) -> dict[str, int]:
        """Plain mapping for JSON."""
        return asdict(self)


def _squares(points: np.ndarray, size_m: float) -> np.ndarray:
    """Axis-aligned squares of edge ``size_m`` (metres) centred on shapely points."""
    x = shapely.get_x(points)
    y = shapely.get_y(points)
    half = size_m / 2.0
    return shapely.box(x - half, y - half, x + half, y + half)


def fuse_damage(
    points: gpd.GeoDataFrame,
    buildings: gpd.GeoDataFrame | None,
    max_distance_m: float,
    fallback_size_m: float,
    pixel_size_m: float = 2.0,
) -> tuple[gpd.GeoDataFrame, FusionStats]:
    """Turn graded damage points into target footprints.

    Args:
        points: Damage points with an integer ``grade`` column (1 possibly damaged, 2 damaged,
            3 destroyed), in a projected CRS (metres).
        buildings: Building polygons in the same CRS, or None when no OSM source exists.
        max_distance_m: Largest point–building distance accepted by the nearest rule, metres.
        fallback_size_m: Edge of the square footprint of unmatched points, metres.
        pixel_size_m: Raster pixel size, metres; the point square added by the nearest rule.

    Returns:
        ``(targets, stats)``: targets with columns ``geometry``, ``grade`` (uint8, worst of its
        points), ``source`` (``"osm"`` or ``"fallback"``) and ``n_points``.
    """
    crs = points.crs
    n = len(points)
    geometry = points.geometry.values
    building_index = np.full(n, -1, dtype=np.int64)
    how = np.full(n, "fallback", dtype=object)
    if buildings is not None and len(buildings) and n:
        footprints = buildings.geometry.values
        tree = shapely.STRtree(footprints)
        point_idx, build_idx = tree.query(geometry, predicate="within")
        # A point inside several overlapping footprints keeps the first (smallest index) one.
        order = np.lexsort((build_idx, point_idx))
        point_idx, build_idx = point_idx[order], build_idx[order]
        first = np.unique(point_idx, return_index=True)[1]
        building_index[point_idx[first]] = build_idx[first]
        how[point_idx[first]] = "within"
        rest = np.flatnonzero(building_index < 0)
        if rest.size and max_distance_m > 0:
            near_point, near_build = tree.query_nearest(
                geometry[rest], max_distance=max_distance_m, all_matches=False
            )
            building_index[rest[near_point]] = near_build
            how[rest[near_point]] = "nearest"

    grades = points["grade"].to_numpy().astype(np.uint8)
    frames = []
    matched = building_index >= 0
    if matched.any() and buildings is not None:
        per_building = pd.DataFrame({"building": building_index[matched], "grade": grades[matched]})
        worst = per_building.groupby("building")["grade"].agg(["max", "size"])
        osm_geometry = buildings.geometry.values[worst.index.to_numpy()]
        near = how == "nearest"
        if near.any():
            # Grow each nearest-matched footprint by a pixel at its point (rule 2).
            extra = (
                pd.DataFrame(
                    {
                        "building": building_index[near],
                        "geometry": _squares(geometry[near], pixel_size_m),
                    }
                )
                .groupby("building")["geometry"]
                .agg(lambda g: shapely.union_all(g.to_numpy()))
            )
            position = {b: i for i, b in enumerate(worst.index.to_numpy())}
            osm_geometry = osm_geometry.copy()
            for building, square in extra.items():
                i = position[building]
                osm_geometry[i] = shapely.union(osm_geometry[i], square)
        frames.append(
            pd.DataFrame(
                {
                    "geometry": osm_geometry,
                    "grade": worst["max"].to_numpy().astype(np.uint8),
                    "source": "osm",
                    "n_points": worst["size"].to_numpy(),
                }
            )
        )
    unmatched = ~matched
    if unmatched.any():
        frames.append(
            pd.DataFrame(
                {
                    "geometry": _squares(geometry[unmatched], fallback_size_m),
                    "grade": grades[unmatched],
                    "source": "fallback",
                    "n_points": 1,
                }
            )
        )
    if frames:
        table = pd.concat(frames, ignore_index=True)
    else:
        table = pd.DataFrame(
            {
                "geometry": [],
                "grade": np.array([], np.uint8),
                "source": [],
                "n_points": np.array([], np.int64),
            }
        )
    targets = gpd.GeoDataFrame(table, geometry="geometry", crs=crs)
    targets["grade"] = targets["grade"].astype(np.uint8)
    stats = FusionStats(
        points=n,
        matched_within=int((how == "within").sum()),
        matched_nearest=int((how == "nearest").sum()),
        fallback=int(unmatched.sum()),
        targets=len(targets),
        targets_from_osm=int((targets["source"] == "osm").sum()),
    )
    return targets, stats
