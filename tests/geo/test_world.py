"""The synthetic world: many distinct scenes in one AOI, through the real formats and readers."""

from __future__ import annotations

import hashlib
import json
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pytest
import shapely

from floodrl import paths
from floodrl.config import SyntheticData, SyntheticWorld, params_from_dict
from floodrl.geo.pipeline_stages import run_fetch, run_tiles, run_vectors
from floodrl.geo.synthetic import EMS_PRODUCT, write_synthetic_scenario
from floodrl.geo.synthetic.scene import build_world, world_boxes
from floodrl.geo.tiles import read_tile_index, read_tiles
from floodrl.geo.world_stats import damage_position, scenario_stats

UTM = "EPSG:25832"
REPO = Path(__file__).resolve().parents[2]
WORLD = SyntheticData(world=SyntheticWorld(n_scenes=6, scene_km=2, columns=3))


def layer(root: Path, name: str) -> Path:
    return root / "ems" / f"{EMS_PRODUCT}_{name}_r1_v1.json"


def all_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def world_files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("world")
    write_synthetic_scenario(root, WORLD, seed=5)
    return root


def test_scenes_tile_the_aoi_on_whole_kilometres(world_files: Path) -> None:
    boxes = world_boxes(WORLD.world)
    assert len(boxes) == 6 and WORLD.world.n_rows == 2
    assert all(v % 1000.0 == 0.0 for b in boxes for v in b)
    aoi = gpd.read_file(layer(world_files, "areaOfInterestA")).to_crs(UTM)
    assert list(aoi.geom_type) == ["Polygon"]
    x0, y0, x1, y1 = aoi.total_bounds
    # One polygon, 1 m inside the 6 km × 4 km of whole tiles: no further tile row or column.
    assert (math.floor(x0 / 1000), math.floor(y0 / 1000)) == (355, 5590)
    assert (math.ceil(x1 / 1000), math.ceil(y1 / 1000)) == (361, 5594)
    assert aoi.area.iloc[0] == pytest.approx(24e6, rel=1e-3)


def test_scenes_differ_in_orientation_width_flood_and_towns() -> None:
    world = build_world(WORLD, seed=5)
    headings = []
    for scene in world.scenes:
        d = scene.terrain.axis.xy[-1] - scene.terrain.axis.xy[0]
        headings.append(math.degrees(math.atan2(d[1], d[0])) % 180.0)
    gaps = np.diff(np.sort(headings))
    assert np.all(gaps > 0.5) and np.ptp(headings) > 45.0
    styles = [scene.style for scene in world.scenes]
    for knob in ("floor_scale", "flood_height_m", "p_wet", "far_bank_p", "cluster_m"):
        assert len({getattr(s, knob) for s in styles}) == len(styles), knob
    counts = [len(scene.buildings) for scene in world.scenes]
    assert len(set(counts)) == len(counts)
    # Every scene's buildings have their centres in their own box (no overlap between scenes).
    for scene in world.scenes:
        x0, y0, x1, y1 = scene.osm_clip
        b = scene.buildings
        assert np.all((b.cx > x0) & (b.cx < x1) & (b.cy > y0) & (b.cy < y1))


@pytest.mark.slow
def test_world_is_deterministic_and_seeded(world_files: Path, tmp_path: Path) -> None:
    write_synthetic_scenario(tmp_path / "a", WORLD, seed=5)
    assert all_files(tmp_path / "a") == all_files(world_files)
    write_synthetic_scenario(tmp_path / "b", WORLD, seed=6)
    assert layer(tmp_path / "b", "builtUpP").read_bytes() != \
        layer(world_files, "builtUpP").read_bytes()


def test_world_layers_read_like_the_single_valley(world_files: Path) -> None:
    points = gpd.read_file(layer(world_files, "builtUpP"))
    assert set(points["damage_gra"]) == {"Possibly damaged", "Damaged", "Destroyed"}
    events = gpd.read_file(layer(world_files, "observedEventA"))
    assert set(events["notation"]) == {"Flooded area", "Flood trace"}
    river = gpd.read_file(layer(world_files, "hydrographyA"))
    assert len(river) >= 6  # a river in every scene
    text = (world_files / "osm" / "synthetic.osm").read_text()
    ids = [int(i) for i in re.findall(r'<node id="(\d+)"', text)]
    assert ids == sorted(set(ids))  # one id space across the scenes


def test_dry_scenes_hold_no_flood_and_no_damage(tmp_path: Path) -> None:
    config = SyntheticData(world=SyntheticWorld(n_scenes=2, scene_km=2, dry_scenes=1.0))
    world = build_world(config, seed=1)
    assert all(not s.style.flooded and not s.flood and len(s.points) == 0 for s in world.scenes)
    write_synthetic_scenario(tmp_path, config, seed=1)
    assert json.loads(layer(tmp_path, "builtUpP").read_text())["features"] == []
    assert json.loads(layer(tmp_path, "observedEventA").read_text())["features"] == []


@pytest.mark.slow
def test_damage_points_fall_anywhere_in_a_tile() -> None:
    # Damage comes in village-sized clusters, so one small world is lopsided; pooled over a
    # few seeds it spreads evenly over the tile.
    config = SyntheticData(world=SyntheticWorld(n_scenes=12, scene_km=2))
    xy = np.concatenate([s.points for seed in range(4) for s in build_world(config, seed).scenes
                         if len(s.points)])
    assert len(xy) > 1500
    within = xy % 1000.0
    central = np.all(np.abs(within - 500.0) < 250.0, axis=1).mean()
    assert 0.15 < central < 0.38  # the inner quarter of a tile's area holds about a quarter
    counts, _, _ = np.histogram2d(within[:, 0], within[:, 1], bins=2, range=[[0, 1000]] * 2)
    assert 0.6 * counts.mean() < counts.min() and counts.max() < 1.4 * counts.mean()


@pytest.mark.parametrize(
    ("world", "message"),
    [
        pytest.param({"n_scenes": 0}, "data.synthetic.world.n_scenes: must be >= 1", id="none"),
        pytest.param({"scene_km": 1}, "data.synthetic.world.scene_km: must be >= 2",
                     id="scene-under-2-km"),
        pytest.param({"scene_km": 2.5}, "data.synthetic.world.scene_km: expected an integer",
                     id="scene-not-whole-km"),
        pytest.param({"n_scenes": 70, "scene_km": 4},
                     "data.synthetic.world.n_scenes: 70 scenes of 4 km × 4 km cover 1120 km²",
                     id="over-1000-km2"),
        pytest.param({"n_scenes": 3, "columns": 4},
                     "data.synthetic.world.columns: more columns than the 3 scenes",
                     id="columns-over-scenes"),
        pytest.param({"flood_height_min_m": 6.0},
                     "data.synthetic.world.flood_height_min_m: must be <= flood_height_max_m",
                     id="flood-range-reversed"),
        pytest.param({"dry_scenes": 1.5}, "data.synthetic.world.dry_scenes: must be in [0, 1]",
                     id="dry-share-over-1"),
        pytest.param({"villages_per_km2": -1}, "data.synthetic.world.villages_per_km2",
                     id="negative-density"),
        pytest.param({"mode": "world"}, "unknown key data.synthetic.world.mode", id="unknown"),
    ],
)
def test_bad_world_params_are_one_line_errors(world: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)) as error:
        params_from_dict({"data": {"synthetic": {"world": world}}})
    assert "\n" not in str(error.value)


@pytest.fixture(scope="module")
def world_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """fetch → vectors → tiles on a 24 km² world (six 2 km scenes)."""
    root = tmp_path_factory.mktemp("world_run")
    params = params_from_dict({
        "data": {"synthetic": {"world": {"n_scenes": 6, "scene_km": 2, "columns": 3}},
                 "seed": 5},
        "tiles": {"important_min_damage_px": 300, "val": {"important": 1, "empty": 1},
                  "test": {"important": 1, "empty": 1}},
    })
    run_fetch(params, root, progress=False)
    run_vectors(params, root)
    run_tiles(params, root, progress=False)
    return root


@pytest.mark.slow
def test_no_two_tiles_alike(world_run: Path) -> None:
    tiles = [t for s in paths.SPLITS for t in read_tiles(world_run / paths.tile_store(s))]
    assert len(tiles) == 24
    infra = {hashlib.sha256(t.infra.tobytes()).hexdigest() for t in tiles}
    # Tiles wholly in the DEM void (data.synthetic.realism.dem_void_share) are alike there.
    with_dem = [t for t in tiles if t.dem.any()]
    dem = {hashlib.sha256(t.dem.tobytes()).hexdigest() for t in with_dem}
    assert len(infra) == len(tiles) and len(dem) == len(with_dem) >= len(tiles) // 2
    damaged = [t for t in tiles if t.damage.any()]
    assert len(damaged) >= 6
    assert len({hashlib.sha256(t.damage.tobytes()).hexdigest() for t in damaged}) == len(damaged)
    assert any(not t.damage.any() for t in tiles)
    index = read_tile_index(world_run / paths.TILE_INDEX)
    assert (index["aoi_fraction"] > 0.99).all()


@pytest.mark.slow
def test_world_stats_and_bias_are_computed(world_run: Path, tmp_path: Path) -> None:
    stats = scenario_stats(world_run, UTM)
    event = stats["event"]
    assert event["aoi_km2"] == pytest.approx(24.0, rel=1e-3)
    assert 0.0 < event["flood_share"] < 0.5
    assert 0.0 < event["targets_share"] < 1.0 and event["n_buildings"] > 100
    assert event["damage_rate_flooded"] > event["damage_rate_dry"]
    assert sum(event["grade_mix"].values()) == pytest.approx(1.0)
    position = stats["position"]
    assert position["tiles"] == stats["tiles"]["all"]["with_damage"] > 0
    assert sum(position["quadrants"].values()) == pytest.approx(1.0)
    blocks = [t.damage for s in paths.SPLITS for t in read_tiles(world_run / paths.tile_store(s))]
    again = damage_position(blocks).as_dict()
    nested = ("quadrants", "ci95")
    assert {k: v for k, v in again.items() if k not in nested} == pytest.approx(
        {k: v for k, v in position.items() if k not in nested})
    assert again["quadrants"] == pytest.approx(position["quadrants"])
    for key, (low, high) in position["ci95"].items():
        assert again["ci95"][key] == pytest.approx((low, high))
        assert 0.0 <= low <= high <= 1.0
    # The CLI writes the JSON and the markdown table; without the real files it says so.
    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "pipeline.world_stats", "--root",
                               str(world_run), "--shared", str(tmp_path / "nowhere"), *args],
                              cwd=REPO, capture_output=True, text=True, check=False)

    missing = cli("--params", str(tmp_path / "p.yaml"))
    assert missing.returncode == 1 and len(missing.stderr.strip().splitlines()) == 1
    (tmp_path / "p.yaml").write_text("data: {synthetic: {world: {n_scenes: 6, scene_km: 2}}}\n")
    assert cli("--params", str(tmp_path / "p.yaml")).returncode == 0
    report = json.loads((world_run / "reports" / "world_stats.json").read_text())
    assert report["real"] is None and report["world"]["position"]["tiles"] == position["tiles"]
    table = (world_run / "reports" / "world_stats.md").read_text()
    assert "| buildings that are targets |" in table and "Real columns left out" in table


def test_point_positions_are_not_all_on_tile_corners() -> None:
    # A world whose scenes line up with tiles must still put damage across tile edges.
    world = build_world(SyntheticData(world=SyntheticWorld(n_scenes=4, scene_km=2)), seed=8)
    tiles_hit = set()
    for scene in world.scenes:
        for x, y in scene.points:
            tiles_hit.add((int(x // 1000), int(y // 1000)))
    assert len(tiles_hit) >= 6
    assert all(shapely.box(*s.aoi_box).contains(s.aoi.buffer(-0.5)) for s in world.scenes)
