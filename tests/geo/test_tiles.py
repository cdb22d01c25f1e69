"""Stratified split and the Zarr v3 stores."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from floodrl.config import SplitCounts
from floodrl.geo.tiles import (
    MANIFEST,
    LazyTiles,
    TileSet,
    TileSetError,
    classify_tiles,
    open_tiles,
    read_tiles,
    stratified_split,
    verify_store,
    write_zarr,
)
from floodrl.tile import LAYERS, Tile


def test_classes() -> None:
    classes = classify_tiles(np.array([0, 5, 2000, 9000]), 2000)
    assert classes.tolist() == ["empty", "other", "important", "important"]


def test_split_has_fixed_counts_and_is_seeded() -> None:
    ids = np.array([f"T{i:02d}" for i in range(30)])
    classes = np.array(["important"] * 10 + ["empty"] * 12 + ["other"] * 8)
    val, test = SplitCounts(important=2, empty=3), SplitCounts(important=3, empty=2)
    split = stratified_split(ids, classes, val, test, seed=1)
    for name, counts in (("val", val), ("test", test)):
        assert ((split == name) & (classes == "important")).sum() == counts.important
        assert ((split == name) & (classes == "empty")).sum() == counts.empty
    assert ((split != "train") & (classes == "other")).sum() == 0
    np.testing.assert_array_equal(split, stratified_split(ids, classes, val, test, seed=1))
    assert not np.array_equal(split, stratified_split(ids, classes, val, test, seed=2))


def test_split_refuses_too_few_tiles() -> None:
    ids = np.array(["a", "b"])
    with pytest.raises(TileSetError, match="1 important tiles"):
        stratified_split(
            ids, np.array(["important", "empty"]), SplitCounts(1, 0), SplitCounts(1, 0), 0
        )


def _tileset(n: int, size: int = 50) -> TileSet:
    rng = np.random.default_rng(0)
    layers = {
        name: rng.integers(0, 2, (n, size, size), dtype=np.uint8)
        for name in ("dem", "infra", "flood", "damage", "aoi")
    }
    layers["dem_m"] = rng.random((n, size, size), dtype=np.float32)
    table = pd.DataFrame(
        {
            "tile_id": [f"E{i}_N0" for i in range(n)],
            "x_west": np.arange(n) * 100.0,
            "y_north": np.full(n, 100.0),
            "class": ["empty"] * n,
            "split": ["train"] * n,
            "damage_px": np.zeros(n, np.int64),
        }
    )
    return TileSet(layers=layers, table=table, crs="EPSG:25832", resolution_m=2.0)


def test_zarr_round_trip_is_sharded_and_georeferenced(tmp_path: Path) -> None:
    tiles = _tileset(70)
    path = write_zarr(tiles, tmp_path / "train.zarr", {"scenario": "test"})
    n_files = sum(1 for p in path.rglob("*") if p.is_file())
    assert n_files < 100  # 70 tiles × 6 layers would be 420 chunk files unsharded
    dataset = open_tiles(path)
    assert dataset["dem"].dims == ("tile", "y", "x") and dataset["dem"].dtype == np.uint8
    assert "25832" in dataset["spatial_ref"].attrs["crs_wkt"]
    assert dataset["geotransform"].values[3].tolist() == [300.0, 2.0, 0.0, 100.0, 0.0, -2.0]
    assert float(dataset["easting"].values[1, 0]) == 101.0
    loaded = read_tiles(path)
    assert len(loaded) == 70 and loaded[3].tile_id == "E3_N0"
    np.testing.assert_array_equal(loaded[5].damage, tiles.layers["damage"][5])
    assert loaded[5].origin_xy == (500.0, 100.0)
    assert not list(tmp_path.glob(".train.zarr.tmp*"))


def test_lazy_tiles_equal_the_eager_ones_tile_by_tile(tmp_path: Path) -> None:
    tiles = _tileset(70)  # three shards, the last one partly filled
    tiles.layers["damage"][7] = 0
    tiles.layers["damage"][40, 3, 4] = 3
    path = write_zarr(tiles, tmp_path / "train.zarr")
    eager = read_tiles(path)
    lazy = LazyTiles(path, expected_tile_px=50, expected_resolution_m=2.0, cache=4)
    assert len(lazy) == 70 and lazy.ids == [t.tile_id for t in eager]
    for i in [*range(70), 3, -1]:
        mine, theirs = lazy[i], eager[i]
        assert (mine.tile_id, mine.origin_xy, mine.resolution_m) == (
            theirs.tile_id, theirs.origin_xy, theirs.resolution_m)
        for name in (*LAYERS, "dem_m"):
            a, b = getattr(mine, name), getattr(theirs, name)
            assert a.dtype == b.dtype and a.shape == (50, 50)
            np.testing.assert_array_equal(a, b)
    assert lazy.reads == 71 and len(lazy._kept) == 4  # tile 3 read again, -1 (69) was kept
    assert [t.tile_id for t in lazy[68:]] == ["E68_N0", "E69_N0"]
    expected = np.array([int(t.damage.max()) for t in eager])
    np.testing.assert_array_equal(lazy.layer_max("damage"), expected)
    assert expected[7] == 0 and expected[40] == 3
    starts = [lo for lo, _ in lazy.blocks(("dem",))]
    assert starts == [0, 32, 64]
    with pytest.raises(IndexError):
        lazy[70]


def test_lazy_tiles_prepare_once_per_cached_read(tmp_path: Path) -> None:
    path = write_zarr(_tileset(5), tmp_path / "train.zarr")
    calls: list[str] = []

    def prepare(tile: Tile) -> Tile:
        calls.append(tile.tile_id)
        return tile

    lazy = LazyTiles(path, cache=2).with_prepare(prepare)
    assert lazy[0] is lazy[0] and calls == ["E0_N0"]
    lazy[1], lazy[2], lazy[0]
    assert calls == ["E0_N0", "E1_N0", "E2_N0", "E0_N0"]
    with pytest.raises(TileSetError, match="50 px, expected 500 px"):
        LazyTiles(path, expected_tile_px=500)


def test_lazy_tiles_name_a_bad_tile(tmp_path: Path) -> None:
    tiles = _tileset(3)
    tiles.layers["damage"][1, 0, 0] = 7
    path = write_zarr(tiles, tmp_path / "train.zarr")
    lazy = LazyTiles(path)
    assert lazy[0].tile_id == "E0_N0"
    with pytest.raises(TileSetError, match="train.zarr: tile E1_N0: layer damage has grades"):
        lazy[1]


def test_read_refuses_other_grid(tmp_path: Path) -> None:
    path = write_zarr(_tileset(2), tmp_path / "val.zarr")
    with pytest.raises(TileSetError, match="50 px, expected 500 px"):
        read_tiles(path, expected_tile_px=500)
    with pytest.raises(TileSetError, match="not found"):
        read_tiles(tmp_path / "missing.zarr")


def _one_line_error(path: Path, match: str) -> str:
    with pytest.raises(TileSetError, match=match) as caught:
        read_tiles(path)
    message = str(caught.value)
    assert "\n" not in message and str(path) in message
    return message


def test_store_has_a_manifest_of_its_files(tmp_path: Path) -> None:
    path = write_zarr(_tileset(40), tmp_path / "train.zarr")
    files = json.loads((path / MANIFEST).read_text())["files"]
    assert set(files) == {p.relative_to(path).as_posix() for p in path.rglob("*")
                          if p.is_file() and p.name != MANIFEST}
    assert files["damage/c/1/0/0"]["size"] == (path / "damage/c/1/0/0").stat().st_size
    assert len(files["damage/c/1/0/0"]["sha256"]) == 64
    verify_store(path)  # a fresh store passes


def test_a_deleted_shard_is_an_error_not_zeros(tmp_path: Path) -> None:
    path = write_zarr(_tileset(40), tmp_path / "train.zarr")
    (path / "damage/c/0/0/0").unlink()  # read back as all zeros before the manifest
    _one_line_error(path, r"train\.zarr: array damage: file c/0/0/0 is missing")
    assert (path / "dem/c/0/0/0").is_file()  # the check changed nothing


def test_a_truncated_or_altered_shard_names_the_file(tmp_path: Path) -> None:
    path = write_zarr(_tileset(40), tmp_path / "train.zarr")
    shard = path / "dem_m/c/1/0/0"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    _one_line_error(path, rf"array dem_m: file c/1/0/0 is {len(data) // 2} bytes, the manifest "
                          rf"says {len(data)} \(truncated")
    shard.write_bytes(data[:100] + bytes([data[100] ^ 1]) + data[101:])
    _one_line_error(path, "array dem_m: file c/1/0/0 does not match its checksum")
    shard.write_bytes(data)
    assert len(read_tiles(path)) == 40


def test_a_store_without_manifest_or_with_a_stray_file_is_refused(tmp_path: Path) -> None:
    path = write_zarr(_tileset(3), tmp_path / "val.zarr")
    (path / "damage/c/9/0").mkdir(parents=True)
    (path / "damage/c/9/0/0").write_bytes(b"x")
    _one_line_error(path, "array damage: file c/9/0/0 is not in manifest.json")
    (path / "damage/c/9/0/0").unlink()
    (path / MANIFEST).write_text("{not json")
    _one_line_error(path, "unreadable manifest.json")
    (path / MANIFEST).unlink()
    _one_line_error(path, r"no manifest\.json .*re-run `dvc repro tiles`")
