"""World statistics, positional bias and the clustering statistic on hand-made cases, on a
small synthetic world and on the real AOI15 / SN8 files."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pytest
import shapely
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from floodrl import paths
from floodrl.config import Fusion, Grid, Params, PriorMap, Tiles, params_from_dict
from floodrl.experiment.prior_model import fit_prior_model
from floodrl.geo.clustering import (
    STRATUM_EDGES_M,
    building_labels,
    clustering_stats,
    neighbour_matrix,
    neighbour_statistic,
    permuted_labels,
    strata,
)
from floodrl.geo.pipeline_stages import run_fetch, run_tiles, run_vectors
from floodrl.geo.scenario import SourceManifest
from floodrl.geo.sources import read_osm
from floodrl.geo.tiles import read_tiles
from floodrl.geo.world_stats import (
    building_rates,
    buildings_holding_points,
    damage_position,
    event_stats,
    flood_share,
    grade_mix,
    points_in_flood,
    real_aoi15_damage,
    real_aoi15_stats,
    tile_counts,
)
from pipeline import world_stats

from .conftest import EMS_REAL, SHARED_DATA

CRS = "EPSG:25832"
AOI = shapely.box(0, 0, 1000, 1000)
FLOOD = shapely.box(0, 0, 200, 1000)  # 20 % of the AOI


def frame(geometries: list[shapely.Geometry], **columns: object) -> gpd.GeoDataFrame:
    return gpd.GeoDataFrame(dict(columns), geometry=geometries, crs=CRS)


def test_flood_share_and_points_in_flood() -> None:
    assert flood_share([AOI], [FLOOD]) == pytest.approx(0.2)
    # Overlapping flood polygons count once; flood outside the AOI not at all.
    assert flood_share([AOI], [FLOOD, shapely.box(100, 0, 300, 1000),
                              shapely.box(1000, 0, 2000, 1000)]) == pytest.approx(0.3)
    points = [shapely.Point(50, 50), shapely.Point(150, 900), shapely.Point(199, 1),
              shapely.Point(500, 500)]
    assert points_in_flood(points, [FLOOD]) == pytest.approx(0.75)
    assert math.isnan(points_in_flood([], [FLOOD]))


def test_grade_mix() -> None:
    mix = grade_mix(np.array([1, 1, 2, 3, 0, 4]))
    assert mix == {"possibly_damaged": 0.5, "damaged": 0.25, "destroyed": 0.25}
    assert all(math.isnan(v) for v in grade_mix(np.array([], int)).values())


def test_building_rates_on_a_hand_made_village() -> None:
    # Two buildings touch the flood (one straddles its edge), three stand dry.
    buildings = [shapely.box(50, 50, 60, 60), shapely.box(195, 500, 210, 510),
                 shapely.box(400, 400, 410, 410), shapely.box(600, 600, 610, 610),
                 shapely.box(800, 800, 810, 810)]
    points = [shapely.Point(55, 55), shapely.Point(205, 505),  # both flooded ones hit
              shapely.Point(405, 405), shapely.Point(405, 406),  # one dry one, twice
              shapely.Point(615, 605)]  # 5 m beside a footprint: holds nothing
    held = buildings_holding_points(buildings, points)
    assert held.tolist() == [True, True, True, False, False]
    rates = building_rates(buildings, [FLOOD], held)
    assert rates == pytest.approx({"touch_share": 0.4, "damage_rate_flooded": 1.0,
                                   "damage_rate_dry": 1 / 3, "targets_share": 0.6})
    none = building_rates([], [FLOOD], np.zeros(0, bool))
    assert all(math.isnan(v) for v in none.values())

    stats = event_stats(frame([AOI]), frame([FLOOD]),
                        frame(points, grade=np.array([3, 2, 1, 1, 1])), frame(buildings))
    assert stats.aoi_km2 == pytest.approx(1.0) and stats.flood_share == pytest.approx(0.2)
    assert stats.n_points == 5 and stats.points_in_flood == pytest.approx(0.2)
    assert stats.grade_mix == pytest.approx({"possibly_damaged": 0.6, "damaged": 0.2,
                                             "destroyed": 0.2})
    assert (stats.n_buildings, stats.touch_share, stats.targets_share) == (5, 0.4, 0.6)
    no_buildings = event_stats(frame([AOI]), frame([FLOOD]), frame(points, grade=[1] * 5), None)
    assert no_buildings.n_buildings == 0 and math.isnan(no_buildings.touch_share)


def test_damage_position_on_hand_made_tiles() -> None:
    size = 20
    corner = np.zeros((size, size), np.uint8)
    corner[:5, :5] = 2  # NW corner
    centre = np.zeros((size, size), np.uint8)
    centre[8:12, 8:12] = 1
    stats = damage_position([np.stack([corner, centre]), np.zeros((1, size, size), np.uint8)])
    assert (stats.tiles, stats.damage_px) == (2, 25 + 16)
    assert stats.quadrants == pytest.approx({"NW": (25 + 4) / 41, "NE": 4 / 41,
                                             "SW": 4 / 41, "SE": 4 / 41})
    assert stats.centre == pytest.approx(16 / 41) and stats.ring == pytest.approx(25 / 41)
    assert stats.border == pytest.approx(1 - (9 + 16) / 41)  # rows/cols 2..17 are inside
    assert stats.centre_tile_mean == pytest.approx(0.5)  # 0 for the corner tile, 1 for centre
    # Resampling the two tiles: from only the corner tile's shares to only the centre tile's.
    assert stats.ci95["centre"] == pytest.approx((0.0, 1.0))
    assert stats.ci95["NE"] == pytest.approx((0.0, 0.25))

    uniform = damage_position([np.ones((3, size, size), np.uint8)])
    assert all(v == pytest.approx(0.25) for v in uniform.quadrants.values())
    assert uniform.centre == pytest.approx(0.25) and uniform.border == pytest.approx(0.36)
    assert uniform.cells_max_over_mean == pytest.approx(1.0)
    assert uniform.ci95["centre"] == pytest.approx((0.25, 0.25))

    empty = damage_position([np.zeros((2, size, size), np.uint8)])
    assert empty.tiles == 0 and math.isnan(empty.centre)
    with pytest.raises(ValueError, match="square"):
        damage_position([np.zeros((1, 4, 6), np.uint8)])


def test_tile_counts() -> None:
    index = pd.DataFrame({
        "split": ["train", "train", "val", "test", "excluded"],
        "class": ["important", "other", "empty", "important", "empty"],
        "damage_px": [5000, 10, 0, 2000, 0],
    })
    counts = tile_counts(index)
    assert counts["all"] == {"tiles": 4, "with_damage": 3, "important": 2, "empty": 1}
    assert counts["train"] == {"tiles": 2, "with_damage": 2, "important": 1, "empty": 0}
    assert counts["val"]["empty"] == 1 and counts["test"]["important"] == 1


@pytest.mark.shared_data
@pytest.mark.skipif(not EMS_REAL.exists(), reason="../shared/data (real EMSR517 fixture) absent")
def test_real_aoi15_figures_match_sources_md() -> None:
    """The figures of ../shared/data/SOURCES.md, "Statistics of the real event"."""
    real = real_aoi15_stats(SHARED_DATA, CRS)
    event, window = real["event"], real["window"]
    assert event["aoi_km2"] == pytest.approx(60.39, abs=0.01)
    assert event["flood_share"] == pytest.approx(4.81 / 60.39, abs=0.001)
    assert event["n_points"] == 3814 and event["points_in_flood"] == pytest.approx(0.917, abs=1e-3)
    assert event["grade_mix"] == pytest.approx(
        {"possibly_damaged": 2791 / 3814, "damaged": 687 / 3814, "destroyed": 336 / 3814})
    assert window["n_buildings"] == 759
    assert window["touch_share"] == pytest.approx(0.264, abs=1e-3)
    assert window["damage_rate_flooded"] == pytest.approx(0.695, abs=1e-3)
    assert window["damage_rate_dry"] == pytest.approx(0.093, abs=1e-3)
    assert window["targets_share"] == pytest.approx(0.252, abs=1e-3)
    damage = real_aoi15_damage(SHARED_DATA, Grid(), Tiles(), Fusion())
    assert damage.shape == (77, 500, 500)
    position = damage_position([damage])
    assert position.tiles == 33 and 0.15 < position.centre < 0.35


# --- The clustering statistic (floodrl.geo.clustering) ---------------------------------------

def grid_village(n: int = 20, spacing: float = 20.0) -> tuple[list[shapely.Polygon],
                                                                NDArray[np.float64]]:
    """``n × n`` footprints (10 m squares) on a ``spacing`` grid from (0, 0), and centroids."""
    xy = np.array([(i * spacing, j * spacing) for i in range(n) for j in range(n)], float)
    return [shapely.box(x - 5, y - 5, x + 5, y + 5) for x, y in xy], xy


def naive_statistic(xy: NDArray[np.float64], damaged: NDArray[np.bool_], radius: float) -> float:
    """``S_R`` as ../shared/tools/real_damage_stats.py computes it, one building at a time."""
    tree = cKDTree(xy)
    rate = np.full(len(xy), np.nan)
    for i in range(len(xy)):
        others = [j for j in tree.query_ball_point(xy[i], radius) if j != i]
        if others:
            rate[i] = damaged[others].mean()
    ok = ~np.isnan(rate)
    return float(np.mean(rate[damaged & ok]) - np.mean(rate[~damaged & ok]))


def test_building_labels_use_the_10_m_rule_and_the_signed_edge_distance() -> None:
    buildings = [shapely.box(90, 0, 110, 10),  # inside the flood, centroid 5 m from its edge
                 shapely.box(150, 500, 160, 510),  # inside the flood, centroid 45 m from edge
                 shapely.box(195, 100, 215, 110),  # touches the flood, centroid 5 m outside
                 shapely.box(300, 300, 310, 310),  # dry, centroid 105 m from the edge
                 shapely.box(500, 500, 510, 510)]
    points = [shapely.Point(100, 5), shapely.Point(169, 505),  # on one; 9 m from the second
              shapely.Point(321, 305)]  # 11 m from the fourth: no damage
    labels = building_labels(buildings, points, [FLOOD])
    assert labels.damaged.tolist() == [True, True, False, False, False]
    assert labels.flooded.tolist() == [True, True, True, False, False]
    assert labels.edge_distance_m == pytest.approx([-5.0, -45.0, -5.0, 105.0, 305.0])
    assert labels.xy[1] == pytest.approx([155.0, 505.0])
    assert strata(labels.flooded, labels.edge_distance_m).tolist() == [12, 11, 12, 5, 6]
    dry = building_labels(buildings, points, [])
    assert not dry.flooded.any() and np.isinf(dry.edge_distance_m).all()


def test_strata_bin_the_signed_distance_at_the_sources_md_edges() -> None:
    distance = np.array([-100, -60, -30, -20, -5, 0, 10, 20, 59, 60, 149, 150, 1e4, np.inf])
    assert strata(np.zeros(len(distance), bool), distance).tolist() == [
        0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 6]
    assert strata(np.ones(2, bool), np.array([-61.0, -1.0])).tolist() == [10, 12]
    assert STRATUM_EDGES_M == (-60.0, -20.0, 0.0, 20.0, 60.0, 150.0)


def test_neighbour_matrix_and_statistic_match_the_building_by_building_definition() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 300, size=(150, 2))
    xy[1] = xy[0]  # two buildings at one place are neighbours of each other
    xy[2] = xy[3] + [50.0, 0.0]  # exactly R apart: neighbours (distance <= R)
    xy[149] = [5000.0, 5000.0]  # no neighbour: left out of both means
    damaged = rng.random(150) < 0.3
    adjacency = neighbour_matrix(xy, 50.0)
    assert adjacency.diagonal().sum() == 0 and adjacency[0, 1] == adjacency[1, 0] == 1
    assert adjacency[2, 3] == 1 and adjacency[149].nnz == 0
    assert (adjacency != adjacency.T).nnz == 0
    for radius in (20.0, 50.0, 120.0):
        matrix = neighbour_matrix(xy, radius)
        assert neighbour_statistic(matrix, damaged) == pytest.approx(
            naive_statistic(xy, damaged, radius))
        # Many labelings at once: column k is the statistic of labeling k.
        many = np.column_stack([damaged, ~damaged, np.roll(damaged, 7)])
        assert neighbour_statistic(matrix, many) == pytest.approx(
            [naive_statistic(xy, lab, radius) for lab in many.T])
    assert math.isnan(float(neighbour_statistic(adjacency, np.zeros(150, bool))))


def test_permutations_stay_within_strata() -> None:
    rng = np.random.default_rng(0)
    stratum = np.repeat([0, 3, 11, 12], [30, 20, 25, 5])
    labels = rng.random(80) < 0.4
    labels[75:] = True  # stratum 12: all damaged, so it never changes
    perms = permuted_labels(labels, stratum, 50, np.random.default_rng(1))
    assert perms.shape == (80, 50)
    for s in np.unique(stratum):
        inside = stratum == s
        assert (perms[inside].sum(axis=0) == labels[inside].sum()).all()
    assert perms[75:].all()
    assert len({col.tobytes() for col in perms.T}) == 50  # the permutations differ
    again = permuted_labels(labels, stratum, 50, np.random.default_rng(1))
    assert (again == perms).all()  # seeded


def test_damage_clustered_in_a_block_gives_a_positive_excess_at_small_radii() -> None:
    buildings, xy = grid_village()
    block = (xy[:, 0] < 100) & (xy[:, 1] < 100)  # one 5 × 5 block of the 20 × 20 village
    points = [shapely.Point(x, y) for x, y in xy[block]]
    stats = clustering_stats(building_labels(buildings, points, []), n_permutations=100)
    assert (stats.n_buildings, stats.n_damaged, stats.n_flooded) == (400, 25, 0)
    assert math.isnan(stats.damage_rate_flooded) and stats.damage_rate_dry == 25 / 400
    by_radius = {r.radius_m: r for r in stats.radii}
    assert list(by_radius) == [50.0, 100.0, 200.0, 400.0]
    assert by_radius[50.0].excess > 0.4 and by_radius[50.0].z > 10
    assert by_radius[100.0].excess > 0.2 and by_radius[100.0].z > 10
    assert by_radius[50.0].null_low <= by_radius[50.0].null_mean <= by_radius[50.0].null_high
    assert stats.as_dict()["radii"][0]["radius_m"] == 50.0
    assert stats.n_permutations == 100 and stats.seed == 0


def test_damage_explained_by_the_flood_gives_no_excess() -> None:
    """Damage drawn per building from its stratum alone: S_R itself is large (damage sits in
    the flood), but not beyond the null."""
    buildings, xy = grid_village(30, 20.0)
    flood = shapely.box(-10, -10, 250, 590)  # the western ~40 % of the village
    labels = building_labels(buildings, [], [flood])
    rate = np.where(labels.flooded, 0.8, 0.1)
    excess, observed = [], []
    for seed in range(4):
        damaged = np.random.default_rng(seed).random(len(xy)) < rate
        drawn = dataclasses.replace(labels, damaged=damaged)
        stats = clustering_stats(drawn, radii_m=(50.0, 100.0), n_permutations=100, seed=seed)
        observed += [r.observed for r in stats.radii]
        excess += [r.excess for r in stats.radii]
        assert all(abs(r.z) < 3.5 for r in stats.radii)
    assert min(observed) > 0.2
    assert abs(float(np.mean(excess))) < 0.01 and max(abs(e) for e in excess) < 0.03


def test_clustering_is_seeded_and_checks_the_permutation_count() -> None:
    buildings, xy = grid_village(10)
    points = [shapely.Point(x, y) for x, y in xy[::3]]
    labels = building_labels(buildings, points, [shapely.box(-10, -10, 60, 200)])
    one = clustering_stats(labels, radii_m=(50.0, 100.0), n_permutations=20, seed=4)
    assert clustering_stats(labels, radii_m=(50.0, 100.0), n_permutations=20, seed=4) == one
    assert clustering_stats(labels, radii_m=(50.0, 100.0), n_permutations=20, seed=5) != one
    # At 400 m every building of the 180 m village neighbours every other: the null does not
    # vary and z is undefined.
    (everyone,) = clustering_stats(labels, radii_m=(400.0,), n_permutations=20).radii
    assert everyone.excess == pytest.approx(0.0, abs=1e-12) and math.isnan(everyone.z)
    with pytest.raises(ValueError, match="n_permutations"):
        clustering_stats(labels, n_permutations=0)


@pytest.mark.shared_data
@pytest.mark.skipif(not EMS_REAL.exists(), reason="../shared/data (real EMSR517 fixture) absent")
def test_real_sn8_clustering_matches_sources_md() -> None:
    """SOURCES.md, "What predicts the real damage, how it clusters...": the same figures as
    ../shared/tools/real_damage_stats.py (seed 0, 300 permutations per radius)."""
    stats = real_aoi15_stats(SHARED_DATA, CRS)["clustering"]
    assert (stats["n_buildings"], stats["n_damaged"], stats["n_flooded"]) == (759, 252, 200)
    assert stats["damage_rate_flooded"] == pytest.approx(0.895, abs=5e-4)
    assert stats["damage_rate_dry"] == pytest.approx(0.131, abs=5e-4)
    quoted = {50.0: (0.196, 12.6), 100.0: (0.080, 5.8), 200.0: (-0.036, -2.4),
              400.0: (-0.083, -4.5)}
    for row in stats["radii"]:
        excess, z = quoted[row["radius_m"]]
        # SOURCES.md's 100 m excess is the difference of the rounded S_R and null (+0.0794).
        assert row["excess"] == pytest.approx(excess, abs=1.5e-3)
        assert row["z"] == pytest.approx(z, abs=0.05)


# --- The report on a small synthetic world (pipeline/world_stats.py) -------------------------

@pytest.fixture(scope="module")
def small_world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Params]:
    """fetch → vectors → tiles on a 16 km² world (four 2 km scenes)."""
    root = tmp_path_factory.mktemp("small_world")
    params = params_from_dict({
        "data": {"synthetic": {"world": {"n_scenes": 4, "scene_km": 2, "columns": 2,
                                         "dry_scenes": 0.0}}, "seed": 3},
        "tiles": {"important_min_damage_px": 300, "val": {"important": 1, "empty": 1},
                  "test": {"important": 1, "empty": 1}},
    })
    run_fetch(params, root, progress=False)
    run_vectors(params, root)
    run_tiles(params, root, progress=False)
    return root, params


@pytest.mark.slow
def test_world_stats_report_on_a_small_world(small_world: tuple[Path, Params],
                                             tmp_path: Path) -> None:
    root, params = small_world
    report = world_stats.run(params, root, tmp_path / "nowhere", n_permutations=40)
    world = report["world"]
    clustered = world["clustering"]
    # Every footprint of the world's OSM file, against its EMS points and flood extent.
    osm = read_osm(Path(SourceManifest.read(root / paths.MANIFEST, root).osm or ""), CRS)
    assert clustered["n_buildings"] == len(osm.buildings) > 100
    assert 0 < clustered["n_damaged"] < clustered["n_buildings"]
    assert clustered["damage_rate_flooded"] > clustered["damage_rate_dry"]
    assert [r["radius_m"] for r in clustered["radii"]] == [50.0, 100.0, 200.0, 400.0]
    assert all(math.isfinite(r["excess"]) and math.isfinite(r["z"]) for r in clustered["radii"])
    assert clustered["n_permutations"] == 40
    rule = world["flood_rule"]
    assert set(rule) == {"val", "test"} and all(0.5 < rule[s]["roc_auc_distance"] <= 1.0
                                                for s in rule)
    assert world["prior"] is None and "prior.skops" in world["prior_note"]
    assert report["real"] is None and report["real_auc_quoted"]["flood_rule_distance"] == 0.915
    saved = json.loads((root / "reports" / "world_stats.json").read_text())
    assert saved["world"]["clustering"]["n_buildings"] == clustered["n_buildings"]
    table = (root / "reports" / "world_stats.md").read_text()
    assert "| 50 m |" in table and "| 400 m |" in table
    assert "World prior left out" in table and "Real columns left out" in table
    assert "quoted from ../shared/data/SOURCES.md" in table
    assert "| buildings that are targets |" in table

    # With the train stage's prior saved, its ROC-AUC on the val and test tiles joins.
    train = read_tiles(root / paths.tile_store("train"))
    model = fit_prior_model(train, PriorMap(samples_per_stratum=200, max_iter=20), seed=0)
    model.save(root / paths.PRIOR)
    again = world_stats.run(params, root, tmp_path / "nowhere", n_permutations=0)
    prior = again["world"]["prior"]
    for split in ("val", "test"):
        assert prior[split]["n_tiles"] == 2
        assert 0.5 < prior[split]["roc_auc"] <= 1.0
        assert 0.0 <= prior[split]["roc_auc_buildings"] <= 1.0
    assert again["world"]["clustering"] is None
    table = (root / "reports" / "world_stats.md").read_text()
    assert "| prior, every tile |" in table and "World prior left out" not in table
    assert "World statistic left out: not computed" in table


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.skipif(not EMS_REAL.exists(), reason="../shared/data (real EMSR517 fixture) absent")
def test_world_stats_report_puts_the_real_event_beside(small_world: tuple[Path, Params]) -> None:
    root, params = small_world
    report = world_stats.run(params, root, SHARED_DATA, n_permutations=300)
    real = report["real"]["clustering"]
    assert real["n_buildings"] == 759
    assert real["radii"][0]["excess"] == pytest.approx(0.196, abs=1.5e-3)
    table = (root / "reports" / "world_stats.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| 50 m |"))
    assert row.endswith("| +0.196 (+12.6) |")
    assert "| damage rate of flooded footprints (point within 10 m) |" in table
    assert "Real columns left out" not in table
