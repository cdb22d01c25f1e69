"""The data stages end to end: fetch → vectors → tiles, on fixtures and on the real EMS data."""

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pytest
import shapely
import yaml

from floodrl import paths
from floodrl.config import ConfigError, params_from_dict
from floodrl.geo import pipeline_stages
from floodrl.geo.pipeline_stages import (
    FETCH_OUTPUTS,
    TILES_OUTPUTS,
    VECTORS_OUTPUTS,
    run_fetch,
    run_tiles,
    run_vectors,
)
from floodrl.geo.scenario import SourceManifest
from floodrl.geo.sources import SourceError, extent_sidecar, read_ems_product
from floodrl.geo.tiles import TileSetError, read_tile_index, read_tiles
from tests.conftest import hidden_entries, output_files

from .conftest import EMS_REAL, SRTM_REAL, X0, Y0, building, write_geojson, write_osm_xml

REPO = Path(__file__).resolve().parents[2]


def _params(local: dict[str, Any], **tiles: Any) -> Any:
    return params_from_dict(
        {
            "data": {"scenario": "local", "local": local},
            "tiles": {
                "important_min_damage_px": 20,
                "min_aoi_fraction": 0.5,
                "val": {"important": 1, "empty": 1},
                "test": {"important": 0, "empty": 1},
                **tiles,
            },
        }
    )


def _run_all(params: Any, root: Path) -> dict[str, Any]:
    run_fetch(params, root, progress=False)
    run_vectors(params, root)
    return run_tiles(params, root, progress=False)


def test_tiny_local_aoi_end_to_end(tiny_aoi: dict[str, Path], tmp_path: Path) -> None:
    params = _params(
        {"ems": str(tiny_aoi["ems"]), "osm": str(tiny_aoi["osm"]), "dem": str(tiny_aoi["dem"])}
    )
    metrics = _run_all(params, tmp_path)
    fusion = json.loads((tmp_path / paths.FUSION_METRICS).read_text())
    assert fusion["points"] == 5
    assert (fusion["matched_within"], fusion["matched_nearest"], fusion["fallback"]) == (3, 1, 1)
    assert metrics["grid_tiles"] == 6
    index = read_tile_index(tmp_path / paths.TILE_INDEX)
    assert len(index) == 6 and index.crs == "EPSG:25832"
    kept = index[index["split"] != "excluded"]
    assert set(kept["split"]) <= {"train", "val", "test"}
    assert (index["aoi_fraction"] <= 1.0).all()
    tiles = {
        t.tile_id: t
        for s in paths.SPLITS
        for t in read_tiles(tmp_path / paths.tile_store(s))
    }
    assert len(tiles) == len(kept)
    # The destroyed building of the fixture is in the north-west tile.
    north_west = tiles["E360_N5591"]
    assert north_west.damage.max() == 3
    assert north_west.shape == (500, 500) and north_west.dem.dtype == np.uint8
    # The DEM covers only the western 1.5 km: coverage is recorded per tile.
    coverage = dict(zip(index["tile_id"], index["dem_coverage"], strict=True))
    assert coverage["E360_N5591"] == 1.0 and 0.0 < coverage["E361_N5591"] < 1.0
    assert (tmp_path / paths.FIG1_TILE).stat().st_size > 10_000


def test_min_osm_coverage_keeps_the_tiles_the_osm_bounds_cover(
    tiny_aoi: dict[str, Path], tmp_path: Path
) -> None:
    """An OSM extract of the north-west tile only: its coverage is recorded per tile, and
    ``tiles.min_osm_coverage`` keeps only that tile; no tile is covered without OSM."""
    osm = write_osm_xml(tmp_path / "nw.osm", (X0 - 20, Y0 + 980, X0 + 1020, Y0 + 2020),
                        ((building(X0 + 500, Y0 + 1500), {"building": "yes"}),))
    local = {"ems": str(tiny_aoi["ems"]), "osm": str(osm)}
    no_split = {"val": {"important": 0, "empty": 0}, "test": {"important": 0, "empty": 0}}
    metrics = _run_all(_params(local, **no_split), tmp_path / "all")
    index = read_tile_index(tmp_path / "all" / paths.TILE_INDEX)
    coverage = dict(zip(index["tile_id"], index["osm_coverage"], strict=True))
    assert coverage["E360_N5591"] == 1.0 and 0.0 < coverage["E361_N5591"] < 0.05
    assert coverage["E362_N5590"] == 0.0
    assert set(index["osm_extent"]) == {"bounds"}
    source = dict(zip(index["tile_id"], index["building_source"], strict=True))
    assert source["E360_N5591"] == "osm" and source["E362_N5590"] == "none"
    assert metrics["kept_tiles"] == 6 and metrics["osm_covered_tiles"][">=0.5"] == 1
    fusion = json.loads((tmp_path / "all" / paths.FUSION_METRICS).read_text())
    assert fusion["layer_sources"] == {"buildings": "osm", "roads": "ems", "water": "ems"}
    # The stores' `known` layer is the extent, pixel by pixel: where buildings are mapped.
    tiles = {t.tile_id: t for s in paths.SPLITS
             for t in read_tiles(tmp_path / "all" / paths.tile_store(s))}
    assert tiles["E360_N5591"].known is not None and tiles["E360_N5591"].known.all()
    assert not tiles["E362_N5590"].known_mask().any()
    assert 0 < tiles["E361_N5591"].known_mask().mean() < 0.05

    # A declared extent beside the OSM file replaces its bounds (kind `declared`).
    write_geojson(extent_sidecar(osm), "extent", [({}, shapely.box(X0, Y0 + 1000, X0 + 500,
                                                                     Y0 + 2000))])
    declared = _run_all(_params(local, **no_split), tmp_path / "declared")
    assert declared["osm_extent"] == "declared"
    index = read_tile_index(tmp_path / "declared" / paths.TILE_INDEX)
    coverage = dict(zip(index["tile_id"], index["osm_coverage"], strict=True))
    assert coverage["E360_N5591"] == pytest.approx(0.5, abs=0.01)
    extent_sidecar(osm).unlink()

    covered = _run_all(_params(local, min_osm_coverage=0.5, **no_split), tmp_path / "covered")
    assert covered["kept_tiles"] == 1 and covered["min_osm_coverage"] == 0.5
    kept = read_tile_index(tmp_path / "covered" / paths.TILE_INDEX)
    assert list(kept.loc[kept["split"] != "excluded", "tile_id"]) == ["E360_N5591"]

    params = _params({"ems": str(tiny_aoi["ems"])}, min_osm_coverage=0.5, **no_split)
    run_fetch(params, tmp_path / "none", progress=False)
    run_vectors(params, tmp_path / "none")
    with pytest.raises(TileSetError, match=r"^no tile inside the AOI has tiles.min_osm_coverage="
                       r"0.5 of its area inside the OSM extent \(none; largest: 0.000\)$"):
        run_tiles(params, tmp_path / "none", progress=False)


SECOND_PRODUCT = "TEST002_AOI02_GRA_PRODUCT"
FIRST_PRODUCT = "TEST001_AOI01_GRA_PRODUCT"


def _second_product(folder: Path) -> Path:
    """A second small EMS product (GeoJSON, CRS84) east of the tiny AOI: 2 × 2 km, two tiles
    with damage (fallback squares, no OSM there) and two without."""
    folder.mkdir(parents=True)
    aoi = shapely.box(X0 + 3000, Y0, X0 + 5000, Y0 + 2000)
    write_geojson(folder / f"{SECOND_PRODUCT}_areaOfInterestA_r1_v1.json", "aoi",
                  [({"emsr_id": "TEST002", "area_id": "02"}, aoi)])
    points = [({"damage_gra": grade, "notation": "Building point"},
               shapely.Point(X0 + 3300 + 40 * k, Y0 + 1500 + 1000 * row - 1000))
              for row in (0, 1) for k, grade in enumerate(["Damaged", "Destroyed", "Damaged"])]
    write_geojson(folder / f"{SECOND_PRODUCT}_builtUpP_r1_v1.json", "points", points)
    write_geojson(folder / f"{SECOND_PRODUCT}_observedEventA_r1_v1.json", "flood",
                  [({"event_type": "5-Flood", "notation": "Flood trace"},
                    shapely.box(X0 + 3100, Y0 + 200, X0 + 3500, Y0 + 1800))])
    return folder


def test_several_ems_products_fuse_into_one_tile_set_with_the_product_per_tile(
    tiny_aoi: dict[str, Path], tmp_path: Path
) -> None:
    """``data.local.ems`` as a list: one tile set, the product of each tile in the index and
    the stores, and ``tiles.test_products`` holding a whole product out as the test split."""
    second = _second_product(tmp_path / "ems2")
    local = {"ems": [str(tiny_aoi["ems"]), str(second)], "osm": str(tiny_aoi["osm"])}
    metrics = _run_all(_params(local, val={"important": 1, "empty": 1},
                               test_products=[SECOND_PRODUCT]), tmp_path / "run")
    fusion = json.loads((tmp_path / "run" / paths.FUSION_METRICS).read_text())
    assert fusion["products"] == [FIRST_PRODUCT, SECOND_PRODUCT]
    assert fusion["points"] == 5 + 6 and fusion["fallback"] == 1 + 6
    index = read_tile_index(tmp_path / "run" / paths.TILE_INDEX)
    product = dict(zip(index["tile_id"], index["product"], strict=True))
    assert {t: p for t, p in product.items() if t.startswith(("E363", "E364"))} == dict.fromkeys(
        ["E363_N5590", "E363_N5591", "E364_N5590", "E364_N5591"], SECOND_PRODUCT)
    assert {product[t] for t in ("E360_N5590", "E360_N5591", "E361_N5591")} == {FIRST_PRODUCT}
    kept = index[index["split"] != "excluded"]
    test = kept[kept["split"] == "test"]
    assert set(test["product"]) == {SECOND_PRODUCT} and len(test) == 4
    assert set(kept.loc[kept["split"] != "test", "product"]) == {FIRST_PRODUCT}
    assert metrics["products"][SECOND_PRODUCT] == {"train": 0, "val": 0, "test": 4}
    assert metrics["products"][FIRST_PRODUCT]["val"] == 2
    stored = read_tiles(tmp_path / "run" / paths.tile_store("test"))
    assert sorted(t.tile_id for t in stored) == sorted(test["tile_id"])
    assert sum(int(t.damage.max() > 0) for t in stored) == 2

    with pytest.raises(TileSetError, match=r"^tiles.test_products: 'NOPE' is not the product of "
                       r"any kept tile \(products: TEST001_AOI01_GRA_PRODUCT, "
                       r"TEST002_AOI02_GRA_PRODUCT\)$"):
        run_tiles(_params(local, test_products=["NOPE"]), tmp_path / "run", progress=False)
    twice = _params({"ems": [str(second), str(second)]})
    run_fetch(twice, tmp_path / "twice", progress=False)
    with pytest.raises(SourceError, match=f"EMS product {SECOND_PRODUCT} given twice"):
        run_vectors(twice, tmp_path / "twice")


def test_split_all_test_puts_every_kept_tile_in_the_test_store(
    tiny_aoi: dict[str, Path], tmp_path: Path
) -> None:
    metrics = _run_all(_params({"ems": str(tiny_aoi["ems"])}, split="all_test"), tmp_path)
    assert metrics["splits"] == {"train": 0, "val": 0, "test": metrics["kept_tiles"]}
    assert read_tiles(tmp_path / paths.tile_store("train")) == []
    assert len(read_tiles(tmp_path / paths.tile_store("test"))) == metrics["kept_tiles"]
    with pytest.raises(ConfigError, match="tiles.test_products: cannot be combined with "
                       "tiles.split=all_test"):
        _params({"ems": str(tiny_aoi["ems"])}, split="all_test", test_products=["X"])


def test_aoi_that_overlaps_no_tile(tiny_aoi: dict[str, Path], tmp_path: Path) -> None:
    params = _params({"ems": str(tiny_aoi["ems"])}, min_aoi_fraction=1.0)
    run_fetch(params, tmp_path, progress=False)
    run_vectors(params, tmp_path)
    with pytest.raises(TileSetError, match="AOI overlaps no tile"):
        run_tiles(params, tmp_path, progress=False)
    assert not (tmp_path / paths.TILES_DIR).exists()


def test_missing_local_file(tmp_path: Path) -> None:
    params = _params({"ems": str(tmp_path / "nowhere")})
    with pytest.raises(SourceError, match="nowhere: file given as data.local.ems not found"):
        run_fetch(params, tmp_path, progress=False)


def test_local_paths_resolve_against_the_workspace_of_a_dvc_temp_experiment(
        tmp_path: Path, tiny_aoi: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    """``../shared/…`` given in params.yaml, fetched inside ``.dvc/tmp/exps/<tmp>`` (where
    ``dvc exp run --temp`` and queued experiments run): found beside the original workspace."""
    workspace = tmp_path / "work" / "repo"
    temp = workspace / ".dvc" / "tmp" / "exps" / "tmpab12cd34"
    temp.mkdir(parents=True)
    shared = tmp_path / "work" / "shared"
    shared.mkdir()
    shutil.copytree(tiny_aoi["ems"], shared / "ems")
    monkeypatch.setenv("DVC_ROOT", str(workspace))
    manifest = run_fetch(_params({"ems": "../shared/ems"}), temp, progress=False)
    assert manifest.ems == [str(workspace.resolve() / "../shared/ems")]
    # Neither exists: one line naming the parameter and both places tried.
    with pytest.raises(SourceError) as missing:
        run_fetch(_params({"ems": "../shared/nowhere"}), temp, progress=False)
    assert str(missing.value) == (
        f"../shared/nowhere: file given as data.local.ems not found (tried "
        f"{temp / '../shared/nowhere'} and {workspace.resolve() / '../shared/nowhere'})")


def test_cli_unknown_scenario_is_one_line(tmp_path: Path) -> None:
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["data"]["scenario"] = "atlantis"
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(raw))
    result = subprocess.run(
        [sys.executable, "-m", "pipeline.fetch", "--root", str(tmp_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert lines == [
        "error: params: data.scenario: unknown scenario 'atlantis'; expected one of "
        "synthetic, ahr2021, local"
    ]


@pytest.mark.slow
@pytest.mark.skipif(not EMS_REAL.exists(), reason="../shared/data (real EMSR517 fixture) absent")
def test_real_aoi15_local_scenario(tmp_path: Path) -> None:
    params = params_from_dict(
        {"data": {"scenario": "local", "local": {"ems": str(EMS_REAL), "dem": str(SRTM_REAL)}}}
    )
    metrics = _run_all(params, tmp_path)
    assert 55 < metrics["aoi_area_km2"] < 65
    for split in ("val", "test"):
        counts = getattr(params.tiles, split)
        assert metrics["splits"][split] == counts.important + counts.empty
    assert 0.2 < metrics["dem_coverage_mean"] < 0.8  # SRTM N50E007 covers only east of 7° E
    index = read_tile_index(tmp_path / paths.TILE_INDEX)
    points = read_ems_product(EMS_REAL, "EPSG:25832").points
    assert len(points) == 3814
    # Every damage point lies inside a target footprint of a kept tile.
    targets = gpd.read_file(tmp_path / paths.VECTORS, layer="targets")
    inside = gpd.sjoin(points, targets[["geometry"]], predicate="within")
    assert inside.index.nunique() == 3814
    kept = index[index["split"] != "excluded"]
    located = gpd.sjoin(points, kept[["geometry", "tile_id", "split"]], predicate="within")
    assert located.index.nunique() == 3814
    tiles = {
        t.tile_id: t
        for s in paths.SPLITS
        for t in read_tiles(tmp_path / paths.tile_store(s))
    }
    for tile_id, group in located.groupby("tile_id"):
        tile = tiles[str(tile_id)]
        x0, y0 = tile.origin_xy
        cols = ((group.geometry.x - x0) / tile.resolution_m).astype(int).clip(0, 499)
        rows = ((y0 - group.geometry.y) / tile.resolution_m).astype(int).clip(0, 499)
        assert (tile.damage[rows.to_numpy(), cols.to_numpy()] > 0).all()


def _snapshot(root: Path, outputs: tuple[Path, ...] = TILES_OUTPUTS
              ) -> dict[str, tuple[int, int, bytes]]:
    return output_files(root, outputs)


def test_a_bad_figure_tile_is_refused_before_anything_is_written(
    tiny_aoi: dict[str, Path], tmp_path: Path
) -> None:
    params = _params({"ems": str(tiny_aoi["ems"]), "dem": str(tiny_aoi["dem"])})
    _run_all(params, tmp_path)
    before = _snapshot(tmp_path)
    stores = {s: (tmp_path / paths.tile_store(s)).stat().st_ino for s in paths.SPLITS}
    bogus = _params({"ems": str(tiny_aoi["ems"]), "dem": str(tiny_aoi["dem"])},
                    figure_tile="E999_N9999")
    with pytest.raises(ValueError, match=r"^tiles.figure_tile: tile 'E999_N9999' is not among"):
        run_tiles(bogus, tmp_path, progress=False)
    assert _snapshot(tmp_path) == before  # the very same files, not rewritten
    assert {s: (tmp_path / paths.tile_store(s)).stat().st_ino for s in paths.SPLITS} == stores
    assert sorted(p.name for p in (tmp_path / paths.TILES_DIR).iterdir()) == [
        "index.gpkg", "test.zarr", "train.zarr", "val.zarr"]


def test_a_read_only_tiles_folder_leaves_the_stores_whole(
    tiny_aoi: dict[str, Path], tmp_path: Path, make_read_only: Any
) -> None:
    params = _params({"ems": str(tiny_aoi["ems"]), "dem": str(tiny_aoi["dem"])})
    _run_all(params, tmp_path)
    before = _snapshot(tmp_path)
    problem = make_read_only(tmp_path / "reports")
    with pytest.raises(OSError) as failed:
        run_tiles(params, tmp_path, progress=False)
    assert failed.value.filename == str(tmp_path / paths.TILES_METRICS)
    assert failed.value.strerror.lower() == problem
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in (tmp_path / paths.TILES_DIR).iterdir()) == [
        "index.gpkg", "test.zarr", "train.zarr", "val.zarr"]


def _synthetic(seed: int) -> Any:
    return params_from_dict({"data": {"scenario": "synthetic", "seed": seed, "synthetic": {
        "width_km": 3, "height_km": 2, "n_villages": 2, "n_farms": 6}}})


def _half_written_manifest(manifest: SourceManifest, path: Path, root: Path) -> Path:
    """A manifest writer that stops on a full disk halfway through the file."""
    path.write_text('{"scenario": ')
    raise OSError(errno.ENOSPC, "No space left on device", str(path))


def test_fetch_replaces_the_raw_folder_whole(tmp_path: Path, make_read_only: Any,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "repo"
    manifest = run_fetch(_synthetic(11), root, progress=False)
    raw = root / paths.RAW_DIR
    # Written aside, the manifest still names the files where they end up.
    synthetic = raw / "synthetic"
    assert [Path(manifest.ems[0]).parent, Path(manifest.dem[0]).parents[1]] == [synthetic] * 2
    assert SourceManifest.read(root / paths.MANIFEST, root) == manifest
    # Stored relative to the root, so a copied clone reads its own files.
    stored = json.loads((root / paths.MANIFEST).read_text())
    assert stored["ems"] == ["data/raw/current/synthetic/ems"], stored
    assert not any(Path(p).is_absolute() for p in [*stored["ems"], *stored["dem"], stored["osm"]])
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    assert SourceManifest.read(copy / paths.MANIFEST, copy).ems == [
        str(copy / paths.RAW_DIR / "synthetic" / "ems")]
    assert all(Path(p).exists() for p in [*manifest.ems, *manifest.dem, str(manifest.osm)])
    before = _snapshot(root, FETCH_OUTPUTS)
    assert len(before) > 5

    # A failure midway, after the new sources were generated (the manifest half-written):
    # neither new sources beside the old manifest nor a torn manifest.
    with monkeypatch.context() as patch:
        patch.setattr(SourceManifest, "write", _half_written_manifest)
        with pytest.raises(OSError) as failed:
            run_fetch(_synthetic(12), root, progress=False)
    assert failed.value.errno == errno.ENOSPC and failed.value.filename == str(raw)
    assert _snapshot(root, FETCH_OUTPUTS) == before
    assert hidden_entries(root) == []

    # Read-only data/raw, through the CLI: one line naming the folder, the old one whole.
    raw_yaml = yaml.safe_load((REPO / "params.yaml").read_text())
    raw_yaml["data"].update({"scenario": "synthetic", "seed": 12})
    raw_yaml["data"]["synthetic"].update({"width_km": 3, "height_km": 2, "n_villages": 2,
                                          "n_farms": 6})
    (root / "params.yaml").write_text(yaml.safe_dump(raw_yaml))
    problem = make_read_only(raw.parent)
    done = subprocess.run([sys.executable, "-m", "pipeline.fetch", "--root", str(root)],
                          cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                          capture_output=True, text=True, check=False)
    assert done.returncode == 1, done.stderr[-2000:]
    assert done.stderr.splitlines()[-1:] == [f"error: {raw}: {problem}"]
    assert "Traceback" not in done.stderr
    assert _snapshot(root, FETCH_OUTPUTS) == before
    make_read_only.restore()

    # Writable again: the new set replaces the old one whole, nothing left beside it.
    run_fetch(_synthetic(12), root, progress=False)
    after = _snapshot(root, FETCH_OUTPUTS)
    assert after.keys() == before.keys()
    assert all(after[name][0] != before[name][0] for name in after)  # every file is new
    assert hidden_entries(root) == []


def test_fetch_refuses_a_local_file_inside_the_folder_it_replaces(tmp_path: Path) -> None:
    inside = tmp_path / paths.RAW_DIR / "mine.osm"
    inside.parent.mkdir(parents=True)
    inside.write_text("<osm/>")
    (tmp_path / "ems").mkdir()
    params = _params({"ems": str(tmp_path / "ems"), "osm": str(paths.RAW_DIR / "mine.osm")})
    with pytest.raises(SourceError, match=r"^data/raw/current/mine.osm: file given as "
                       r"data.local.osm lies inside .*data/raw/current, which the fetch stage "
                       r"replaces; move it elsewhere$"):
        run_fetch(params, tmp_path, progress=False)
    assert inside.read_text() == "<osm/>"
    assert sorted(p.name for p in (tmp_path / paths.RAW_DIR).iterdir()) == ["mine.osm"]


def _full_disk(path: Path, payload: Any, **_: Any) -> Path:
    raise OSError(errno.ENOSPC, "No space left on device", str(path))


def test_vectors_outputs_are_replaced_as_one_set(
    tiny_aoi: dict[str, Path], tmp_path: Path, make_read_only: Any,
    monkeypatch: pytest.MonkeyPatch
) -> None:
    params = _params({"ems": str(tiny_aoi["ems"]), "osm": str(tiny_aoi["osm"])})
    run_fetch(params, tmp_path, progress=False)
    run_vectors(params, tmp_path)
    before = _snapshot(tmp_path, VECTORS_OUTPUTS)
    assert len(before) == 2

    # Read-only reports/: before, a new vectors.gpkg landed beside the old fusion metrics.
    problem = make_read_only(tmp_path / "reports")
    with pytest.raises(OSError) as failed:
        run_vectors(params, tmp_path)
    assert failed.value.filename == str(tmp_path / paths.FUSION_METRICS)
    assert failed.value.strerror.lower() == problem
    assert _snapshot(tmp_path, VECTORS_OUTPUTS) == before
    make_read_only.restore()

    # The metrics writer fails after the GeoPackage was written: nothing moves.
    with monkeypatch.context() as patch:
        patch.setattr(pipeline_stages, "write_json_atomic", _full_disk)
        with pytest.raises(OSError) as failed:
            run_vectors(params, tmp_path)
    assert failed.value.filename == str(tmp_path / paths.FUSION_METRICS)
    assert _snapshot(tmp_path, VECTORS_OUTPUTS) == before
    assert hidden_entries(tmp_path) == []

    run_vectors(params, tmp_path)
    after = _snapshot(tmp_path, VECTORS_OUTPUTS)
    assert all(after[name][0] != before[name][0] for name in before)
    assert hidden_entries(tmp_path) == []


@pytest.mark.parametrize(("stage", "outputs"), [
    ("fetch", FETCH_OUTPUTS), ("vectors", VECTORS_OUTPUTS), ("tiles", TILES_OUTPUTS)])
def test_each_stage_stages_exactly_its_dvc_outs(stage: str, outputs: tuple[Path, ...]) -> None:
    outs = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"][stage]["outs"]
    declared = {next(iter(out)) if isinstance(out, dict) else out for out in outs}
    assert {str(p) for p in outputs} == declared
