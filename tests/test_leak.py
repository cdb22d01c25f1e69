"""No target leaks into any input: a tile's inputs do not change when its damage does.

Each case builds tiles twice through the real geo code path (``run_vectors`` and ``run_tiles``
over EMS / OSM / DEM files in their real formats), once with the damage points as they are and
once with other damage points (moved and regraded, or all marked "No visible damage", and with
``transportationL``'s ``damage_gra`` shuffled), and checks, tile by tile, that everything a
method reads before a cell is revealed is bit-identical: the static layers (``dem``, ``dem_m``,
``infra``, ``flood``, ``aoi``, ``known``), the prior model's features (the flood-extent and
building-known features among them) and its prior map (the greedy and
prior-Lawnmower planners' input), and every observation channel of a fixed flight outside the
camera footprint (the flood/damage channel inside the footprint is what flying reveals).

The cases: the synthetic scenario (OSM XML with ``<bounds>``), an EMS product without OSM, an
EMS product with a SpaceNet 8 style footprint layer (GeoJSON without ``building`` column), and,
where ``../shared/data`` is present, the real EMSR517 AOI15 product clipped to the SN8 window
with and without the real SN8 footprints. :func:`test_the_old_fallback_squares_leak` puts the
old behaviour back (fallback squares and matched targets drawn into the building band) and
shows the same check then fails.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pytest
import shapely

from floodrl import paths
from floodrl.config import Params, params_from_dict
from floodrl.experiment.prior_channels import attach_prior
from floodrl.experiment.prior_model import PriorModel, fit_prior_model, tile_features
from floodrl.geo import build
from floodrl.geo.fusion import fuse_damage
from floodrl.geo.pipeline_stages import run_tiles, run_vectors
from floodrl.geo.scenario import SourceManifest
from floodrl.geo.sources import find_ems_layers, read_ems_product, read_osm
from floodrl.geo.synthetic import write_synthetic_scenario
from floodrl.geo.tiles import read_tile_index, read_tiles
from floodrl.sim.env import FleetCoverageEnv
from floodrl.sim.kernels import footprint_crop_range
from floodrl.tile import INFRA_BUILDING, Tile
from tests.geo.conftest import X0, Y0, building, write_footprints, write_geojson

ROOT = Path(__file__).resolve().parents[1]
# ../shared/data beside the checkout; FLOODRL_SHARED_DATA points elsewhere (a git worktree).
SHARED = Path(os.environ.get("FLOODRL_SHARED_DATA", ROOT.parent / "shared" / "data"))
EMS_REAL = SHARED / "emsr517_aoi15_grading_v1"
SN8_REAL = SHARED / "sn8_osm_buildings_mayschoss_rech" / "buildings.geojson"
NO_SHARED = "../shared/data (real EMSR517 product and SN8 footprints) absent"
STATIC = ("dem", "dem_m", "infra", "flood", "aoi", "known")
PREFIX = "TEST013_AOI01_GRA_PRODUCT"


def _params(**tiles: Any) -> Params:
    return params_from_dict({
        "data": {"scenario": "local", "local": {"ems": "x"}},
        "tiles": {"important_min_damage_px": 1, "val": {"important": 0, "empty": 0},
                  "test": {"important": 0, "empty": 0}, **tiles},
        "baselines": {"prior": {"max_iter": 20, "samples_per_stratum": 400,
                                "calibration": "none"}},
    })


def build_tiles(root: Path, params: Params, ems: Path, osm: Path | None,
                dem: Path | None) -> tuple[dict[str, Tile], dict[str, Any]]:
    """The tiles (by id, every split) and the fusion + tiles metrics of one build."""
    root.mkdir(parents=True, exist_ok=True)
    SourceManifest("local", [str(ems)], str(osm) if osm else None,
                   [str(dem)] if dem else []).write(root / paths.MANIFEST, root)
    fusion = run_vectors(params, root)
    metrics = run_tiles(params, root, progress=False)
    tiles = {t.tile_id: t for s in paths.SPLITS for t in read_tiles(root / paths.tile_store(s))}
    return tiles, {"fusion": fusion, "tiles": metrics,
                   "index": read_tile_index(root / paths.TILE_INDEX)}


def other_damage(ems: Path, out: Path, seed: int, blank: bool = False) -> Path:
    """A copy of the EMS product with other damage: every builtUpP point moved to a random place
    in the AOI's bounds and regraded (``blank``: all "No visible damage"), and the
    ``transportationL`` ``damage_gra`` values shuffled."""
    shutil.copytree(ems, out)
    layers = find_ems_layers(out)
    rng = np.random.default_rng(seed)
    aoi = json.loads(Path(layers["areaOfInterestA"]).read_text())
    west, south, east, north = shapely.total_bounds(
        [shapely.from_geojson(json.dumps(f["geometry"])) for f in aoi["features"]])
    points = json.loads(Path(layers["builtUpP"]).read_text())
    grades = ["Possibly damaged", "Damaged", "Destroyed"]
    for feature in points["features"]:
        lon, lat = rng.uniform(west, east), rng.uniform(south, north)
        feature["geometry"] = {"type": "Point", "coordinates": [lon, lat]}
        feature["properties"]["damage_gra"] = ("No visible damage" if blank
                                               else grades[int(rng.integers(3))])
    Path(layers["builtUpP"]).write_text(json.dumps(points))
    if "transportationL" in layers:
        roads = json.loads(Path(layers["transportationL"]).read_text())
        values = [f["properties"].get("damage_gra") for f in roads["features"]]
        for feature, value in zip(roads["features"], rng.permutation(values), strict=True):
            feature["properties"]["damage_gra"] = "Destroyed" if value is None else str(value)
        Path(layers["transportationL"]).write_text(json.dumps(roads))
    return out


def fit_prior(tiles: dict[str, Tile], params: Params) -> PriorModel:
    """The damage prior fitted on the reference build's tiles (their damage as labels)."""
    return fit_prior_model(list(tiles.values()), params.baselines.prior,
                           params.reward.target_min_grade, params.baselines.seed)


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _flight(tile: Tile, params: Params, n_decisions: int = 8) -> list[np.ndarray]:
    """Image observations of a fixed flight (reset + ``n_decisions`` fixed actions)."""
    env = FleetCoverageEnv([tile], params.fleet, params.sensor, params.observation,
                           params.reward, params.spawn, "gaussian_formation")
    obs, _ = env.reset(seed=11)
    images = [obs["image"].copy()]
    actions = np.resize(np.array([1, 0, 2]), params.fleet.n_drones)
    for k in range(n_decisions):
        obs, _, terminated, truncated, _ = env.step(np.roll(actions, k))
        images.append(obs["image"].copy())
        if terminated or truncated:
            break
    return images


def _unrevealed_mask(params: Params, image: np.ndarray) -> np.ndarray:
    """Bool mask of an image ``(C·N, P, P)``: False only on the flood/damage channel inside the
    camera footprint (what the drone reveals), True everywhere else."""
    p = image.shape[-1]
    per = params.observation.channels_per_drone
    window = params.observation.layer_window_m or params.sensor.footprint_m
    lo, hi = footprint_crop_range(p, window / p, params.sensor.footprint_m / 2.0)
    mask = np.ones(image.shape, bool)
    for d in range(image.shape[0] // per):
        mask[per * d + 2, lo:hi + 1, lo:hi + 1] = False
    return mask


def leaks(reference: dict[str, Tile], other: dict[str, Tile], params: Params,
          prior: PriorModel) -> list[str]:
    """What differs, tile by tile, between two builds in what a method reads before a cell is
    revealed (empty: no leak)."""
    found = []
    if sorted(reference) != sorted(other):
        return [f"kept tiles differ: {sorted(reference)} vs {sorted(other)}"]
    for tile_id in sorted(reference):
        a, b = reference[tile_id], other[tile_id]
        found += [f"{tile_id}: layer {name}" for name in STATIC
                  if not _same(getattr(a, name), getattr(b, name))]
        if not _same(tile_features(a, prior.config), tile_features(b, prior.config)):
            found.append(f"{tile_id}: prior features")
        (a,), (b,) = attach_prior([a], prior), attach_prior([b], prior)
        if not _same(a.prior, b.prior):
            found.append(f"{tile_id}: prior map")
        flights = zip(_flight(a, params), _flight(b, params), strict=True)
        for k, (image_a, image_b) in enumerate(flights):
            mask = _unrevealed_mask(params, image_a)
            if not np.array_equal(image_a[mask], image_b[mask]):
                found.append(f"{tile_id}: observation {k}")
                break
    return found


def check_no_leak(root: Path, params: Params, ems: Path, osm: Path | None, dem: Path | None
                  ) -> tuple[dict[str, Tile], dict[str, Any]]:
    """Build with the damage as it is, with moved damage and with none; assert no leak."""
    reference, metrics = build_tiles(root / "a", params, ems, osm, dem)
    assert any(t.damage.any() for t in reference.values())
    prior = fit_prior(reference, params)
    for k, blank in enumerate((False, True)):
        variant = other_damage(ems, root / f"ems_{k}", seed=k, blank=blank)
        tiles, _ = build_tiles(root / f"b{k}", params, variant, osm, dem)
        assert any(not _same(reference[t].damage, tiles[t].damage) for t in reference)
        assert leaks(reference, tiles, params, prior) == []
    return reference, metrics


# ---- fixtures in the real formats -------------------------------------------------------------

def write_ems(folder: Path, with_points: bool = True) -> Path:
    """A 2 × 2 km EMS product (GeoJSON, CRS84): AOI, 24 damage points (inside, beside and far
    from the footprints of :func:`write_footprints`), flood, graded roads, a river."""
    folder.mkdir(parents=True)
    aoi = shapely.box(X0 + 20, Y0 + 20, X0 + 1980, Y0 + 1980)
    write_geojson(folder / f"{PREFIX}_areaOfInterestA_r1_v1.json", "aoi", [({}, aoi)])
    points = []
    grades = ("Possibly damaged", "Damaged", "Destroyed")
    for i in range(24):
        cx, cy = _footprint_centre(i)
        if i % 3 == 1:
            cx += 9.0  # 3 m outside the east wall: the nearest rule
        elif i % 3 == 2:
            cx, cy = X0 + 1500 + 11 * i, Y0 + 400 + 7 * i  # far from every footprint: fallback
        points.append(({"damage_gra": grades[i % 3], "obj_type": "11-Residential"},
                       shapely.Point(cx, cy)))
    write_geojson(folder / f"{PREFIX}_builtUpP_r1_v1.json", "points", points)
    write_geojson(folder / f"{PREFIX}_observedEventA_r1_v1.json", "flood",
                  [({"notation": "Flooded area"}, shapely.box(X0 + 800, Y0 + 20, X0 + 1300,
                                                              Y0 + 1980))])
    roads = [shapely.LineString([(X0 + 20, Y0 + 1000 + 30 * k), (X0 + 1980, Y0 + 1040 + 30 * k)])
             for k in range(4)]
    write_geojson(folder / f"{PREFIX}_transportationL_r1_v1.json", "roads",
                  [({"obj_type": "211-Highways, Streets and Roads",
                     "damage_gra": ("No visible damage", "Damaged")[k % 2]}, r)
                   for k, r in enumerate(roads)])
    write_geojson(folder / f"{PREFIX}_hydrographyA_r1_v1.json", "water",
                  [({"obj_type": "BH140-River"}, shapely.box(X0 + 1000, Y0 + 20, X0 + 1060,
                                                             Y0 + 1980))])
    return folder


def _footprint_centre(i: int) -> tuple[float, float]:
    """Centre of footprint ``i`` (metres): a village of 8 × 10 houses 40 m apart."""
    return X0 + 300 + 40 * (i % 8), Y0 + 300 + 40 * (i // 8)


def village_footprints(path: Path, n: int = 80) -> Path:
    """SpaceNet 8 style footprints of the fixture village (:func:`_footprint_centre`)."""
    return write_footprints(path, [building(*_footprint_centre(i)) for i in range(n)])


# ---- the cases ----------------------------------------------------------------------------------

def test_synthetic_scenario_has_no_leak(tmp_path: Path) -> None:
    raw = write_synthetic_scenario(
        tmp_path / "raw", params_from_dict({"data": {"synthetic": {
            "width_km": 2, "height_km": 2, "n_villages": 2, "n_farms": 6}}}).data.synthetic, 5)
    tiles, metrics = check_no_leak(tmp_path, _params(), raw.ems_dir, raw.osm, raw.dem)
    assert metrics["fusion"]["layer_sources"] == {"buildings": "osm", "roads": "osm",
                                                  "water": "osm"}
    # The world declares where its building layer is known (data.synthetic.realism).
    assert metrics["fusion"]["osm_extent"] == "declared"
    assert any((t.infra == INFRA_BUILDING).any() for t in tiles.values())


def test_ems_without_osm_has_no_leak_and_no_buildings(tmp_path: Path) -> None:
    ems = write_ems(tmp_path / "ems_src")
    tiles, metrics = check_no_leak(tmp_path, _params(), ems, None, None)
    assert metrics["fusion"]["building_source"] == "none"
    assert metrics["fusion"]["layer_sources"] == {"buildings": "none", "roads": "ems",
                                                  "water": "ems"}
    assert metrics["tiles"]["building_source"] == "none"
    assert metrics["tiles"]["building_px"] == 0
    assert set(metrics["index"]["building_source"]) == {"none"}
    assert not any((t.infra == INFRA_BUILDING).any() for t in tiles.values())
    assert any(t.damage.any() for t in tiles.values())  # the targets are in damage only


def test_sn8_style_footprints_have_no_leak(tmp_path: Path) -> None:
    ems = write_ems(tmp_path / "ems_src")
    osm = village_footprints(tmp_path / "buildings.geojson")
    tiles, metrics = check_no_leak(tmp_path, _params(), ems, osm, None)
    fusion = metrics["fusion"]
    assert fusion["building_source"] == "osm" and fusion["buildings"] == {"osm": 80}
    # Roads and water are missing from the footprint layer: they still come from EMS.
    assert fusion["layer_sources"] == {"buildings": "osm", "roads": "ems", "water": "ems"}
    assert (fusion["matched_within"], fusion["matched_nearest"], fusion["fallback"]) == (8, 8, 8)
    assert fusion["osm_extent"] == "hull"


def test_the_old_fallback_squares_leak(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With the old building band (buildings plus every target footprint) the check fails."""
    def old_infra_buildings(vectors: build.AoiVectors) -> gpd.GeoDataFrame:
        return build._concat([vectors.buildings, vectors.targets], vectors.aoi.crs)

    monkeypatch.setattr(build, "infra_buildings", old_infra_buildings)
    params = _params()
    ems = write_ems(tmp_path / "ems_src")
    variant = other_damage(ems, tmp_path / "ems_moved", seed=0)
    for osm in (None, village_footprints(tmp_path / "buildings.geojson")):
        name = "osm" if osm else "ems"
        reference, _ = build_tiles(tmp_path / f"a_{name}", params, ems, osm, None)
        other, _ = build_tiles(tmp_path / f"b_{name}", params, variant, osm, None)
        found = leaks(reference, other, params, fit_prior(reference, params))
        assert any("layer infra" in f for f in found)
        assert any("prior map" in f for f in found) and any("observation" in f for f in found)


# ---- the real data ------------------------------------------------------------------------------

def clip_ems(source: Path, box_lonlat: tuple[float, float, float, float], out: Path) -> Path:
    """The EMS product's layers clipped to a lon/lat box, written as GeoJSON (CRS84)."""
    out.mkdir(parents=True)
    box = shapely.box(*box_lonlat)
    for layer, path in find_ems_layers(source).items():
        frame = gpd.read_file(path).to_crs("OGC:CRS84")
        if layer == "areaOfInterestA":
            frame = frame.set_geometry(frame.geometry.intersection(box))
        else:
            frame = frame[frame.intersects(box)]
            if layer != "builtUpP":
                frame = frame.set_geometry(frame.geometry.intersection(box))
        frame = frame[~frame.geometry.is_empty]
        frame.to_file(out / Path(path).name, driver="GeoJSON")
    return out


@pytest.fixture(scope="module")
def real_window(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real AOI15 v1 product clipped to the SN8 footprints' bounds."""
    if not (EMS_REAL.exists() and SN8_REAL.exists()):
        pytest.skip(NO_SHARED)
    bounds = tuple(gpd.read_file(SN8_REAL).total_bounds)
    return clip_ems(EMS_REAL, bounds, tmp_path_factory.mktemp("real") / "ems")  # type: ignore[arg-type]


@pytest.mark.slow
@pytest.mark.shared_data
def test_real_ems_without_osm_has_no_leak(real_window: Path, tmp_path: Path) -> None:
    tiles, metrics = check_no_leak(tmp_path, _params(), real_window, None, None)
    assert metrics["fusion"]["points"] == 355 and metrics["fusion"]["fallback"] == 355
    assert not any((t.infra == INFRA_BUILDING).any() for t in tiles.values())
    assert metrics["fusion"]["layer_sources"]["roads"] == "ems"


@pytest.mark.slow
@pytest.mark.shared_data
def test_real_sn8_footprints_have_no_leak(real_window: Path, tmp_path: Path) -> None:
    tiles, metrics = check_no_leak(tmp_path, _params(), real_window, SN8_REAL, None)
    fusion = metrics["fusion"]
    assert fusion["buildings"] == {"osm": 759}
    assert fusion["layer_sources"] == {"buildings": "osm", "roads": "ems", "water": "ems"}
    # SOURCES.md: of the 355 points about 245 inside a footprint, 80 within ~7-10 m, 30 with
    # none. With fusion.max_distance_m = 15 (the default) 94 find one within 15 m, 16 none.
    assert (fusion["points"], fusion["matched_within"], fusion["matched_nearest"],
            fusion["fallback"]) == (355, 245, 94, 16)
    assert fusion["osm_extent"] == "hull" and 3.6 < fusion["osm_extent_km2"] < 3.9
    index = metrics["index"]
    kept = index[index["split"] != "excluded"]
    assert (kept["osm_coverage"] > 0).all() and set(kept["building_source"]) == {"osm"}
    assert any((t.infra == INFRA_BUILDING).any() for t in tiles.values())


@pytest.mark.shared_data
def test_real_sn8_fusion_counts_at_10_m(real_window: Path) -> None:
    """The counts of SOURCES.md: 245 within, 85 nearest within 10 m, 25 fallback squares."""
    points = read_ems_product(real_window, "EPSG:25832").points
    buildings = read_osm(SN8_REAL, "EPSG:25832").buildings
    _, stats = fuse_damage(points, buildings, max_distance_m=10.0, fallback_size_m=12.0)
    assert (stats.points, stats.matched_within, stats.matched_nearest, stats.fallback) == (
        355, 245, 85, 25)
    assert stats.targets_from_osm == 230  # distinct footprints hit (SOURCES.md: 238 at any range)

