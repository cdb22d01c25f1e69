"""The synthetic scenario writes the real sources' formats, deterministically, without bias."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import osmnx as ox
import pyogrio
import pytest
import rasterio
import shapely
from rasterio.features import rasterize
from rasterio.transform import from_origin

from floodrl.config import SyntheticData, SyntheticRealism, load_params, params_from_dict
from floodrl.geo.synthetic import EMS_PRODUCT, SyntheticPaths, write_synthetic_scenario

# Every realism knob off: the generator as it was before data.synthetic.realism (pinned below).
REALISM_OFF = SyntheticRealism(dem_res_m=0.0, dem_noise_m=0.0, dem_void_share=0.0,
                               buildings_complete=1.0, buildings_partial=0.0,
                               damage_field_sd=0.0, velocity_w=0.0)
SMALL = SyntheticData(width_km=3, height_km=2, n_villages=2, n_farms=6, flood_height_m=4.0,
                      realism=REALISM_OFF)
REAL = SyntheticData(width_km=4, height_km=3, n_villages=3, n_farms=10)  # realism as default
LAYERS = ("areaOfInterestA", "builtUpP", "observedEventA", "transportationL", "hydrographyA")
GRADES = {"Possibly damaged", "Damaged", "Destroyed"}
UTM = "EPSG:25832"
OSM_TAGS: dict[str, bool | str | list[str]] = {
    "building": True, "highway": True, "waterway": True, "natural": "water"}


# SHA-256 of the raw files the single valley gave before the world of scenes was added
# (commit 475e53a, the pinned environment of pyproject.toml): the default path must not move.
_P = "ems/SYNTH001_AOI01_GRA_PRODUCT_"
SMALL_SHA256 = {
    "dem/synthetic_dem.tif": "b50691a129cb0de7c135228017362b8d06172f7251349dcacc506065f7154e2c",
    f"{_P}areaOfInterestA_r1_v1.json":
        "5331361410e644d62729008bab2a10155fcb13079e20168f744291e037328bfc",
    f"{_P}builtUpP_r1_v1.json": "cc99f16eb0b1aa6bae0f32b21944a7c166a22c1131a4ed6e02ca8e61f7956d0e",
    f"{_P}hydrographyA_r1_v1.json":
        "fc88c8610ad282ca31182b07fe99d5b379120f84b2a96612d78933bced729df0",
    f"{_P}observedEventA_r1_v1.json":
        "db610ebb26cd10eb88211517451c5df78b31255c2ba617ea035b86a431c66074",
    f"{_P}transportationL_r1_v1.json":
        "8d904aa82c6100d8f060ef1ada7de9cb864160c5277c37ea4a4b822e99adf86a",
    "osm/synthetic.osm": "4b1aadafdd0e3d60e6c08d75cf444064d682bb3a96bf7e530a06351be82a37f8",
}
DEFAULT_SHA256 = {  # params.yaml's data section (8 km × 6 km, seed 2021)
    "dem/synthetic_dem.tif": "59c97144d0666f6e73482b379ef7cfca187209a752d051b4a53cdf88bc3f7ea3",
    f"{_P}areaOfInterestA_r1_v1.json":
        "bd0c2b84f1727f4a641519161fcab825d9e6b3d3a79173923d94416213c5a1fb",
    f"{_P}builtUpP_r1_v1.json": "d5805a30aa286b02f06e626e12de977933aa602a772b3090b9f00dc64048d02c",
    f"{_P}hydrographyA_r1_v1.json":
        "8c7961f24e9d5615a166270089cfb49950803ed0abda98b3f710d1fec3d371ba",
    f"{_P}observedEventA_r1_v1.json":
        "261ab0062e8ea3aa878fefbe3db0a8450da17f820542203f789b3391fb308214",
    f"{_P}transportationL_r1_v1.json":
        "ded82fb141b93b0a1e922fd0aa4384e43ef3b33921743ffc013c7688eaa94033",
    "osm/synthetic.osm": "29b6c852f5ad073ae5a3e93b5886cf031b19606ea303a860573a39d96e578b52",
}


def sha256_files(root: Path) -> dict[str, str]:
    return {name: hashlib.sha256(data).hexdigest() for name, data in all_files(root).items()}


def layer_path(paths: SyntheticPaths, layer: str) -> Path:
    return paths.ems_dir / f"{EMS_PRODUCT}_{layer}_r1_v1.json"


def all_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> SyntheticPaths:
    return write_synthetic_scenario(tmp_path_factory.mktemp("synthetic"), SMALL, seed=11)


@pytest.fixture(scope="module")
def osm_buildings(small: SyntheticPaths) -> gpd.GeoDataFrame:
    frame = pyogrio.read_dataframe(small.osm, layer="multipolygons")
    return frame[frame["building"].notna()].to_crs(UTM)


def test_layout_and_no_temporary_files(small: SyntheticPaths) -> None:
    assert small.osm.name == "synthetic.osm" and small.dem.name == "synthetic_dem.tif"
    for layer in LAYERS:
        assert layer_path(small, layer).is_file(), layer
    root = small.ems_dir.parent
    assert not [p for p in root.rglob("*") if ".tmp" in p.name]


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path, small: SyntheticPaths) -> None:
    again = write_synthetic_scenario(tmp_path / "a", SMALL, seed=11)
    reference = all_files(small.ems_dir.parent)
    assert all_files(tmp_path / "a") == reference
    # Writing over an existing output gives the same files again.
    write_synthetic_scenario(tmp_path / "a", SMALL, seed=11)
    assert all_files(tmp_path / "a") == reference
    other = write_synthetic_scenario(tmp_path / "b", SMALL, seed=12)
    for name in ("builtUpP", "observedEventA"):
        assert layer_path(other, name).read_bytes() != layer_path(again, name).read_bytes()
    assert other.osm.read_bytes() != again.osm.read_bytes()
    assert other.dem.read_bytes() != again.dem.read_bytes()


def test_single_valley_files_are_unchanged(small: SyntheticPaths) -> None:
    assert sha256_files(small.ems_dir.parent) == SMALL_SHA256


@pytest.mark.slow
def test_default_valley_files_are_unchanged(tmp_path: Path) -> None:
    # The 8 km × 6 km valley at the old flood level with realism off gives the old files.
    params = load_params(Path(__file__).resolve().parents[2] / "params.yaml")
    assert params.data.synthetic.world.n_scenes == 1
    old = dataclasses.replace(params.data.synthetic, flood_height_m=4.0, realism=REALISM_OFF)
    write_synthetic_scenario(tmp_path, old, params.data.seed)
    assert sha256_files(tmp_path) == DEFAULT_SHA256


def test_ems_layers_are_crs84_geojson_with_real_values(small: SyntheticPaths) -> None:
    for layer in LAYERS:
        raw = json.loads(layer_path(small, layer).read_text())
        assert raw["crs"]["properties"]["name"] == "urn:ogc:def:crs:OGC:1.3:CRS84"
        assert raw["name"] == f"{EMS_PRODUCT}_{layer}_r1_v1"
        frame = pyogrio.read_dataframe(layer_path(small, layer))
        assert frame.crs is not None and frame.crs.is_geographic, layer
        assert len(frame) > 0, layer
        x0, y0, x1, y1 = frame.total_bounds
        # lon/lat order, near the Ahr
        assert 6.5 < x0 < x1 < 7.5 and 50.2 < y0 < y1 < 50.7, layer

    aoi = gpd.read_file(layer_path(small, "areaOfInterestA")).to_crs(UTM)
    assert list(aoi.geom_type) == ["Polygon"]
    assert 0.85 * 6e6 < aoi.area.iloc[0] <= 6e6
    assert aoi.iloc[0]["map_type"] == "Grading"

    points = gpd.read_file(layer_path(small, "builtUpP")).to_crs(UTM)
    assert set(points.geom_type) == {"Point"}
    assert set(points["damage_gra"]) <= GRADES
    assert set(points["notation"]) == {"Building point"}
    assert set(points["obj_type"]) <= {"11-Residential Buildings", "12-Non-residential Buildings"}
    assert points.within(aoi.geometry.iloc[0].buffer(1e-3)).all()

    events = gpd.read_file(layer_path(small, "observedEventA"))
    assert set(events["notation"]) == {"Flooded area", "Flood trace"}
    assert set(events["event_type"]) == {"5-Flood"}
    assert set(events.geom_type) == {"Polygon"}
    assert np.allclose(events.to_crs(UTM).area / 1e4, events["area"], rtol=1e-3)

    roads = gpd.read_file(layer_path(small, "transportationL"))
    assert set(roads["obj_type"]) == {"211-Highways, Streets and Roads"}
    assert "21120-Primary Road" in set(roads["info"])
    river = gpd.read_file(layer_path(small, "hydrographyA"))
    assert set(river["obj_type"]) == {"BH140-River"}


def test_osmnx_reads_buildings_highways_and_water(small: SyntheticPaths) -> None:
    text = small.osm.read_text()
    assert text.startswith("<?xml") and '<osm version="0.6"' in text and "<bounds " in text
    features = ox.features_from_xml(small.osm, tags=OSM_TAGS)
    buildings = features[features["building"].notna()]
    assert len(buildings) > 50 and set(buildings.geom_type) == {"Polygon"}
    highways = features[features["highway"].notna()]
    assert {"primary", "residential", "track"} <= set(highways["highway"])
    assert set(highways.geom_type) == {"LineString"}
    assert "river" in set(features["waterway"].dropna())
    water = features[features["natural"] == "water"]
    assert len(water) > 0 and set(water.geom_type) == {"Polygon"}
    assert set(water["water"]) == {"river"}


def test_gdal_osm_driver_reads_the_same_file(small: SyntheticPaths,
                                             osm_buildings: gpd.GeoDataFrame) -> None:
    lines = pyogrio.read_dataframe(small.osm, layer="lines")
    assert {"primary", "secondary", "residential", "track"} <= set(lines["highway"].dropna())
    assert "river" in set(lines["waterway"].dropna())
    areas = osm_buildings.area
    # rectangles of 8-25 m a side
    assert areas.min() >= 60 and areas.max() <= 630


def test_dem_is_a_lonlat_geotiff_with_a_valley(small: SyntheticPaths) -> None:
    with rasterio.open(small.dem) as ds:
        assert ds.crs.to_epsg() == 4326
        assert ds.dtypes == ("float32",) and ds.nodata == -32768
        assert ds.res == pytest.approx((1.5 / 3600, 1 / 3600))
        aoi = gpd.read_file(layer_path(small, "areaOfInterestA"))
        x0, y0, x1, y1 = aoi.total_bounds
        b = ds.bounds
        assert b.left < x0 and b.bottom < y0 and b.right > x1 and b.top > y1
        dem = ds.read(1)
        assert (dem != ds.nodata).all()
        river = gpd.read_file(layer_path(small, "hydrographyA"))
        centre = shapely.get_coordinates(
            river.geometry.iloc[0].representative_point().buffer(1e-4).exterior)
        on_river = np.array([v[0] for v in ds.sample(centre)])
    ridge = np.percentile(dem, 90)
    assert np.median(on_river) < ridge - 100.0
    assert np.median(on_river) < np.percentile(dem, 25)


def test_most_damage_points_fall_inside_an_osm_building(
        small: SyntheticPaths, osm_buildings: gpd.GeoDataFrame) -> None:
    points = gpd.read_file(layer_path(small, "builtUpP")).to_crs(UTM)
    assert len(points) > 20
    inside = gpd.sjoin(points, osm_buildings[["geometry"]], predicate="within", how="inner")
    fraction_inside = inside.index.nunique() / len(points)
    assert 0.85 <= fraction_inside < 0.995  # a few points sit beside or lack their building
    nearest = gpd.sjoin_nearest(points, osm_buildings[["geometry"]], distance_col="d")
    near = nearest.groupby(level=0)["d"].min()
    assert (near <= 10.0).mean() >= 0.93


def test_damage_is_not_concentrated_in_tile_centres(tmp_path: Path) -> None:
    positions = []
    centroids = []
    for seed in range(6):
        paths = write_synthetic_scenario(tmp_path / str(seed), SMALL, seed=seed)
        points = gpd.read_file(layer_path(paths, "builtUpP")).to_crs(UTM)
        aoi = gpd.read_file(layer_path(paths, "areaOfInterestA")).to_crs(UTM)
        origin = np.floor(aoi.total_bounds[:2] / 1000.0) * 1000.0
        xy = shapely.get_coordinates(points.geometry) - origin
        within_tile = xy % 1000.0
        positions.append(within_tile)
        if len(xy):
            centroids.append(within_tile.mean(axis=0))
    pooled = np.concatenate(positions)
    assert len(pooled) > 200
    central = np.all(np.abs(pooled - 500.0) < 250.0, axis=1).mean()
    assert 0.1 < central < 0.4  # the central quarter of a tile holds about a quarter
    counts, _, _ = np.histogram2d(pooled[:, 0], pooled[:, 1], bins=4,
                                  range=[[0, 1000], [0, 1000]])
    assert counts.max() < 3.0 * counts.mean()
    assert np.std(np.array(centroids), axis=0).min() > 40.0


@pytest.mark.parametrize(
    ("data", "key"),
    [
        pytest.param({"synthetic": "big"}, "data.synthetic", id="not-a-mapping"),
        pytest.param({"synthetic": {"width_km": 0.5}}, "width_km", id="under-1-km"),
        pytest.param({"synthetic": {"width_km": 40, "height_km": 30}}, "width_km",
                     id="over-1000-km2"),
        pytest.param({"synthetic": {"n_farms": -1}}, "n_farms", id="negative-count"),
        pytest.param({"synthetic": {"flood_height_m": 0.0}}, "flood_height_m", id="no-flood"),
        pytest.param({"seed": -1}, "data.seed", id="negative-seed"),
        pytest.param({"synthetic": {"width_km": 25, "height_km": 1}}, "width_km",
                     id="aspect-ratio-over-20"),
        pytest.param({"synthetic": {"width_km": 1, "height_km": 1, "n_villages": 50}},
                     "n_villages", id="over-10-villages-per-km2"),
        pytest.param({"synthetic": {"width_km": 1, "height_km": 1, "n_farms": 60}}, "n_farms",
                     id="over-50-farms-per-km2"),
        pytest.param({"synthetic": {"flood_height_m": 60.0}}, "flood_height_m",
                     id="flood-over-50-m"),
    ],
)
def test_bad_synthetic_params_are_one_line_errors(data: dict[str, Any], key: str) -> None:
    """The config rejects what the generator cannot build, naming the key in one line."""
    with pytest.raises(ValueError, match=re.escape(key)) as error:
        params_from_dict({"data": data})
    assert "\n" not in str(error.value)


def test_flood_height_of_50_m_is_accepted() -> None:
    params = params_from_dict({"data": {"synthetic": {"flood_height_m": 50.0}}})
    assert params.data.synthetic.flood_height_m == 50.0


def _damage_pixels_per_tile(paths: SyntheticPaths) -> np.ndarray:
    """Damage pixels (2 m) per 1 km tile: OSM footprints holding a point, else 12 m squares."""
    points = gpd.read_file(layer_path(paths, "builtUpP")).to_crs(UTM)
    frame = pyogrio.read_dataframe(paths.osm, layer="multipolygons")
    buildings = frame[frame["building"].notna()].to_crs(UTM)
    hit = gpd.sjoin(buildings[["geometry"]], points[["geometry"]], predicate="contains")
    matched = set(gpd.sjoin(points, buildings[["geometry"]], predicate="within").index)
    shapes = list(buildings.loc[hit.index.unique()].geometry)
    shapes += [p.buffer(6.0, cap_style="square") for i, p in points.geometry.items()
               if i not in matched]
    aoi = gpd.read_file(layer_path(paths, "areaOfInterestA")).to_crs(UTM)
    x0, y0 = np.floor(aoi.total_bounds[:2] / 1000.0) * 1000.0
    x1, y1 = np.ceil(aoi.total_bounds[2:] / 1000.0) * 1000.0
    h, w = int((y1 - y0) / 2), int((x1 - x0) / 2)
    raster = rasterize(((g, 1) for g in shapes), out_shape=(h, w),
                       transform=from_origin(x0, y1, 2.0, 2.0), dtype="uint8")
    return raster.reshape(h // 500, 500, w // 500, 500).sum(axis=(1, 3))


@pytest.mark.slow
def test_default_config_has_important_and_empty_tiles(tmp_path: Path) -> None:
    paths = write_synthetic_scenario(tmp_path, SyntheticData(), seed=2021)
    per_tile = _damage_pixels_per_tile(paths)
    assert per_tile.shape == (6, 8)
    assert (per_tile > 2000).sum() >= 3
    assert (per_tile == 0).sum() >= 0.5 * per_tile.size
    grades = gpd.read_file(layer_path(paths, "builtUpP"))["damage_gra"].value_counts(
        normalize=True)
    assert grades["Possibly damaged"] > grades["Damaged"] > grades["Destroyed"] > 0.02


@pytest.mark.slow
def test_a_200_km2_aoi_is_generated(tmp_path: Path) -> None:
    config = SyntheticData(width_km=20, height_km=10, n_villages=40, n_farms=150)
    paths = write_synthetic_scenario(tmp_path, config, seed=3)
    aoi = gpd.read_file(layer_path(paths, "areaOfInterestA")).to_crs(UTM)
    assert aoi.area.iloc[0] > 0.9 * 200e6
    with rasterio.open(paths.dem) as ds:
        assert ds.width * ds.height > 200_000
    assert len(gpd.read_file(layer_path(paths, "builtUpP"))) > 500


@pytest.fixture(scope="module")
def real_like(tmp_path_factory: pytest.TempPathFactory) -> SyntheticPaths:
    return write_synthetic_scenario(tmp_path_factory.mktemp("real_like"), REAL, seed=5)


def test_realism_declares_where_the_building_layer_is_known(real_like: SyntheticPaths) -> None:
    from floodrl.geo.sources import extent_sidecar, read_osm

    sidecar = extent_sidecar(real_like.osm)
    assert sidecar.is_file()
    known = gpd.read_file(sidecar).to_crs(UTM).union_all()
    layers = read_osm(real_like.osm, UTM)
    assert layers.extent_kind == "declared"
    assert layers.extent is not None and abs(layers.extent.area - known.area) < 1.0
    # Outside the declared extent OSM holds no building; inside it, some.
    centres = layers.buildings.geometry.centroid
    assert centres.within(known.buffer(1.0)).all()
    assert len(layers.buildings) > 0
    # The blocks without buildings still have their EMS damage points (fixed squares later).
    points = gpd.read_file(layer_path(real_like, "builtUpP")).to_crs(UTM)
    assert (~points.within(known)).any()


def test_realism_off_writes_no_extent(small: SyntheticPaths) -> None:
    from floodrl.geo.sources import extent_sidecar, read_osm

    assert not extent_sidecar(small.osm).exists()
    assert read_osm(small.osm, UTM).extent_kind == "bounds"


def test_the_dem_is_coarse_noisy_and_has_a_void(real_like: SyntheticPaths,
                                                small: SyntheticPaths) -> None:
    with rasterio.open(real_like.dem) as src:
        z = src.read(1)
        nodata = src.nodata
    void = z == nodata
    assert 0.1 < void.mean() < 0.5  # a band of 25 % of the AOI's width (and its margin)
    columns = void.all(axis=0)
    assert columns[:5].all() or columns[-5:].all()  # along the west or the east edge
    valid = z[:, ~columns]
    # Held constant over 90 m cells (3 × 3 cells of 1″): neighbours mostly repeat.
    assert np.mean(valid[:, 1:] == valid[:, :-1]) > 0.5
    with rasterio.open(small.dem) as src:
        exact = src.read(1)
    assert np.mean(exact[:, 1:] == exact[:, :-1]) < 0.2
