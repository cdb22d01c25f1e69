"""Small geodata fixtures written by code: an EMS product, an OSM GeoPackage and a DEM."""

from __future__ import annotations

import json
from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import shapely
from pyproj import Transformer
from rasterio.transform import from_origin

CRS = "EPSG:25832"
# South-west corner of the fixture AOI, metres in EPSG:25832 (near Bad Neuenahr).
X0, Y0 = 360_000.0, 5_590_000.0
SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
EMS_REAL = SHARED_DATA / "emsr517_aoi15_grading_v1"
SRTM_REAL = SHARED_DATA / "srtm3" / "N50E007.hgt"
TO_LONLAT = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)


def lonlat(geometry: shapely.Geometry) -> shapely.Geometry:
    """Project a shapely geometry from EPSG:25832 to lon/lat."""
    return shapely.transform(
        geometry, lambda xy: np.column_stack(TO_LONLAT.transform(xy[:, 0], xy[:, 1]))
    )


def write_geojson(path: Path, name: str, features: list[tuple[dict, shapely.Geometry]]) -> Path:
    """An EMS-style GeoJSON layer in CRS84."""
    collection = {
        "type": "FeatureCollection",
        "name": name,
        "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:OGC:1.3:CRS84"}},
        "features": [
            {
                "type": "Feature",
                "properties": props,
                "geometry": json.loads(shapely.to_geojson(lonlat(geom))),
            }
            for props, geom in features
        ],
    }
    path.write_text(json.dumps(collection))
    return path


def building(cx: float, cy: float, w: float = 12.0, h: float = 10.0) -> shapely.Polygon:
    """An axis-aligned building footprint centred on (cx, cy), metres."""
    return shapely.box(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)


def write_osm_xml(path: Path, bounds: tuple[float, float, float, float],
             ways: tuple[tuple[shapely.Polygon, dict[str, str]], ...] = ()) -> Path:
    """An OSM XML 0.6 file with ``<bounds>`` (metre box in EPSG:25832) and closed ways."""
    corners = lonlat(shapely.box(*bounds)).bounds
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="test">',
             f'  <bounds minlat="{corners[1]:.7f}" minlon="{corners[0]:.7f}" '
             f'maxlat="{corners[3]:.7f}" maxlon="{corners[2]:.7f}"/>']
    node, way_lines = 1, []
    for k, (polygon, tags) in enumerate(ways):
        ring = list(lonlat(polygon).exterior.coords)[:-1]
        ids = list(range(node, node + len(ring)))
        lines += [f'  <node id="{i}" version="1" lat="{lat:.7f}" lon="{lon:.7f}"/>'
                  for i, (lon, lat) in zip(ids, ring, strict=True)]
        node += len(ring)
        way_lines += [f'  <way id="{k + 1}" version="1">',
                      *[f'    <nd ref="{i}"/>' for i in [*ids, ids[0]]],
                      *[f'    <tag k="{a}" v="{b}"/>' for a, b in tags.items()], "  </way>"]
    path.write_text("\n".join([*lines, *way_lines, "</osm>", ""]))
    return path


def write_footprints(path: Path, polygons: list[shapely.Polygon]) -> Path:
    """SpaceNet 8 style OSM footprints (EPSG:25832 polygons in): GeoJSON in lon/lat without a
    ``crs`` member, with only ``id`` and ``flooded`` properties (no ``building`` tag)."""
    features = [{"type": "Feature", "properties": {"id": f"way/{1000 + i}", "flooded": i % 4 == 0},
                 "geometry": json.loads(shapely.to_geojson(lonlat(polygon)))}
                for i, polygon in enumerate(polygons)]
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return path


@pytest.fixture(scope="session")
def tiny_aoi(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 3 × 2 km EMS product, an OSM GeoPackage and a DEM covering its western half.

    The AOI spans x in [X0 + 100, X0 + 2900], y in [Y0 + 100, Y0 + 1900]: six grid tiles of
    1 km, of which the four around the centre are mostly inside.
    """
    root = tmp_path_factory.mktemp("tiny_aoi")
    ems = root / "ems"
    ems.mkdir()
    prefix = "TEST001_AOI01_GRA_PRODUCT"
    aoi = shapely.box(X0 + 100, Y0 + 100, X0 + 2900, Y0 + 1900)
    write_geojson(
        ems / f"{prefix}_areaOfInterestA_r1_v1.json",
        "aoi",
        [({"emsr_id": "TEST001", "area_id": "01"}, aoi)],
    )
    buildings = [building(X0 + 500 + 30 * i, Y0 + 1500) for i in range(10)]
    points = [
        (
            {"damage_gra": "Destroyed", "notation": "Building point"},
            shapely.Point(X0 + 500, Y0 + 1500),
        ),
        (
            {"damage_gra": "Possibly damaged", "notation": "Building point"},
            shapely.Point(X0 + 501, Y0 + 1501),
        ),
        (
            {"damage_gra": "Damaged", "notation": "Building point"},
            shapely.Point(X0 + 530, Y0 + 1500),
        ),
        # 4 m outside building 2's east wall: the nearest rule applies.
        (
            {"damage_gra": "Damaged", "notation": "Building point"},
            shapely.Point(X0 + 570, Y0 + 1500),
        ),
        # Far from any building: a fallback square.
        (
            {"damage_gra": "Possibly damaged", "notation": "Building point"},
            shapely.Point(X0 + 2500, Y0 + 500),
        ),
        # Outside the AOI: warned and dropped.
        (
            {"damage_gra": "Destroyed", "notation": "Building point"},
            shapely.Point(X0 + 3500, Y0 + 500),
        ),
        (
            {"damage_gra": "No visible damage", "notation": "Building point"},
            shapely.Point(X0 + 1500, Y0 + 1500),
        ),
    ]
    write_geojson(ems / f"{prefix}_builtUpP_r1_v1.json", "points", points)
    flood = shapely.box(X0 + 1000, Y0 + 100, X0 + 1400, Y0 + 1900)
    write_geojson(
        ems / f"{prefix}_observedEventA_r1_v1.json",
        "flood",
        [({"event_type": "5-Flood", "notation": "Flooded area"}, flood)],
    )
    road = shapely.LineString([(X0 + 100, Y0 + 1000), (X0 + 2900, Y0 + 1000)])
    write_geojson(
        ems / f"{prefix}_transportationL_r1_v1.json",
        "roads",
        [({"obj_type": "211-Highways, Streets and Roads"}, road)],
    )
    river = shapely.box(X0 + 1150, Y0 + 100, X0 + 1250, Y0 + 1900)
    write_geojson(
        ems / f"{prefix}_hydrographyA_r1_v1.json", "water", [({"obj_type": "BH140-River"}, river)]
    )

    osm = root / "osm.gpkg"
    frame = gpd.GeoDataFrame(
        {
            "building": ["yes"] * len(buildings) + [None, None],
            "highway": [None] * len(buildings) + ["primary", None],
            "waterway": [None] * len(buildings) + [None, "river"],
            "natural": [None] * (len(buildings) + 2),
        },
        geometry=[*buildings, road, shapely.LineString([(X0 + 1200, Y0), (X0 + 1200, Y0 + 2000)])],
        crs=CRS,
    ).to_crs("EPSG:4326")
    frame.to_file(osm, driver="GPKG")

    dem = root / "dem.tif"
    # 20 m DEM over the western 1.5 km: height rises 1 m per 10 m eastwards.
    width, height = 75, 100
    values = (100.0 + np.arange(width, dtype=np.float32)[None, :] * 2.0).repeat(height, axis=0)
    with rasterio.open(
        dem,
        "w",
        driver="GTiff",
        width=width,
        height=height,
        count=1,
        dtype="float32",
        crs=CRS,
        transform=from_origin(X0, Y0 + 2000, 20, 20),
        nodata=-9999.0,
    ) as sink:
        sink.write(values, 1)
    return {"root": root, "ems": ems, "osm": osm, "dem": dem}
