"""Readers: reprojection, layer discovery in folders and zips, and bad input."""

import zipfile
from pathlib import Path

import geopandas as gpd
import pytest
import shapely

from floodrl.config import Fusion, Grid
from floodrl.geo.build import fuse_sources
from floodrl.geo.sources import (
    SourceError,
    load_sources,
    osm_xml_bounds,
    read_ems_product,
    read_osm,
    read_vector,
)

from .conftest import EMS_REAL, X0, Y0, building, write_footprints, write_osm_xml

CRS = "EPSG:25832"


def test_ems_layers_are_reprojected(tiny_aoi: dict[str, Path]) -> None:
    product = read_ems_product(tiny_aoi["ems"], CRS)
    assert product.aoi.crs == CRS
    minx, miny, maxx, maxy = product.aoi.total_bounds
    assert abs(minx - (X0 + 100)) < 0.5 and abs(maxy - (Y0 + 1900)) < 0.5
    # 5 graded points inside; one outside dropped; "No visible damage" ignored.
    assert len(product.points) == 5
    assert sorted(product.points["grade"].tolist()) == [1, 1, 2, 2, 3]
    assert len(product.flood) == 1 and len(product.roads) == 1 and len(product.water) == 1
    assert product.roads.geometry.iloc[0].geom_type == "Polygon"  # buffered centre line


def test_ems_zip_is_read_like_a_folder(tiny_aoi: dict[str, Path], tmp_path: Path) -> None:
    archive = tmp_path / "TEST001_vector.zip"
    with zipfile.ZipFile(archive, "w") as sink:
        for path in tiny_aoi["ems"].iterdir():
            sink.write(path, f"TEST001/{path.name}")
    product = read_ems_product(archive, CRS)
    assert len(product.points) == 5


def test_truncated_geojson_gives_one_line_error(tiny_aoi: dict[str, Path], tmp_path: Path) -> None:
    folder = tmp_path / "ems"
    folder.mkdir()
    for path in tiny_aoi["ems"].iterdir():
        (folder / path.name).write_bytes(path.read_bytes())
    victim = next(folder.glob("*builtUpP*"))
    victim.write_bytes(victim.read_bytes()[:200])
    with pytest.raises(SourceError) as caught:
        read_ems_product(folder, CRS)
    message = str(caught.value)
    assert victim.name in message and "cannot read" in message and "\n" not in message


def test_layer_without_crs_is_refused(tmp_path: Path) -> None:
    frame = gpd.GeoDataFrame(geometry=[shapely.Point(1, 2)])
    path = tmp_path / "X_areaOfInterestA_r1_v1.shp"
    frame.to_file(path)
    path.with_suffix(".prj").unlink(missing_ok=True)
    with pytest.raises(SourceError, match="has no CRS"):
        read_vector(path, CRS, "areaOfInterestA")


def test_folder_without_aoi_layer_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="no areaOfInterestA"):
        read_ems_product(tmp_path, CRS)


def test_osm_geopackage_classified(tiny_aoi: dict[str, Path]) -> None:
    osm = read_osm(tiny_aoi["osm"], CRS)
    assert len(osm.buildings) == 10 and len(osm.roads) == 1 and len(osm.water) == 1
    assert osm.roads.crs == CRS
    assert abs(osm.buildings.geometry.iloc[0].centroid.x - (X0 + 500)) < 0.5


@pytest.mark.skipif(not EMS_REAL.exists(), reason="../shared/data (real EMSR517 fixture) absent")
def test_real_emsr517_aoi15() -> None:
    product = read_ems_product(EMS_REAL, CRS)
    assert len(product.points) == 3814
    assert product.points["grade"].value_counts().to_dict() == {1: 2791, 2: 687, 3: 336}
    assert abs(product.aoi.area.sum() / 1e6 - 60.4) < 0.5
    assert len(product.flood) == 77


def test_points_outside_aoi_are_warned_and_dropped(
    tiny_aoi: dict[str, Path], caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level("WARNING", logger="floodrl.geo.sources"):
        product = read_ems_product(tiny_aoi["ems"], CRS)
    assert "1 damage points outside the AOI dropped" in caplog.text
    assert product.n_points_raw == 7


def test_osm_bounds_are_the_extent(tmp_path: Path) -> None:
    box = (X0, Y0 + 1000, X0 + 1000, Y0 + 2000)
    osm = write_osm_xml(tmp_path / "x.osm", box, ((building(X0 + 500, Y0 + 1500),
                                                   {"building": "yes"}),))
    layers = read_osm(osm, CRS)
    assert layers.extent_kind == "bounds" and len(layers.buildings) == 1
    assert layers.extent is not None and layers.extent.contains(shapely.box(*box).buffer(-5))
    lon_lat = osm_xml_bounds(osm)
    assert lon_lat is not None and 7.0 < lon_lat[0] < lon_lat[2] < 7.1


def test_a_valid_empty_osm_file_keeps_the_ems_roads_and_water(tiny_aoi: dict[str, Path],
                                                              tmp_path: Path) -> None:
    """Was: 0 roads and 0 water with exit code 0 (the empty OSM layers replaced EMS's)."""
    osm = write_osm_xml(tmp_path / "empty.osm", (X0, Y0, X0 + 3000, Y0 + 2000))
    sources = load_sources([tiny_aoi["ems"]], osm, [], CRS)
    assert sources.osm is not None and not len(sources.osm.buildings)
    assert sources.layer_sources() == {"buildings": "none", "roads": "ems", "water": "ems"}
    assert any("holds no roads; roads from the EMS layers" in n for n in sources.warnings)
    vectors, metrics = fuse_sources(sources, Fusion(), Grid())
    assert len(vectors.roads) == 1 and len(vectors.water) == 1 and not len(vectors.buildings)
    assert metrics["building_source"] == "none" and metrics["osm_extent"] == "bounds"
    assert metrics["fallback"] == metrics["points"] == 5


def test_a_footprint_layer_without_tags_is_buildings(tmp_path: Path) -> None:
    """SpaceNet 8's OSM footprints: GeoJSON without crs member, only ``id`` and ``flooded``."""
    footprints = [building(X0 + 500 + 30 * i, Y0 + 1500) for i in range(5)]
    path = write_footprints(tmp_path / "buildings.geojson", footprints)
    layers = read_osm(path, CRS)
    assert len(layers.buildings) == 5 and not len(layers.roads) and not len(layers.water)
    assert list(layers.buildings.columns) == ["geometry"]  # no attribute (``flooded``) kept
    assert layers.extent_kind == "hull"
    assert layers.extent is not None and abs(layers.extent.area - 132 * 10) < 1.0


def test_tagged_layers_keep_their_classes(tiny_aoi: dict[str, Path]) -> None:
    """A layer with building tags classifies by them: the river polygon is not a building."""
    layers = read_osm(tiny_aoi["osm"], CRS)
    assert len(layers.buildings) == 10 and layers.extent_kind == "hull"
