"""Stratified split and the Zarr v3 stores."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from floodrl.config import SplitCounts
from floodrl.geo.tiles import (
    TileSet,
    TileSetError,
    classify_tiles,
    read_tiles,
    stratified_split,
    write_zarr,
)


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
    dataset = xr.open_zarr(path, consolidated=False)
    assert dataset["dem"].dims == ("tile", "y", "x") and dataset["dem"].dtype == np.uint8
    assert "25832" in dataset["spatial_ref"].attrs["crs_wkt"]
    assert dataset["geotransform"].values[3].tolist() == [300.0, 2.0, 0.0, 100.0, 0.0, -2.0]
    assert float(dataset["easting"].values[1, 0]) == 101.0
    loaded = read_tiles(path)
    assert len(loaded) == 70 and loaded[3].tile_id == "E3_N0"
    np.testing.assert_array_equal(loaded[5].damage, tiles.layers["damage"][5])
    assert loaded[5].origin_xy == (500.0, 100.0)
    assert not list(tmp_path.glob(".train.zarr.tmp*"))


def test_read_refuses_other_grid(tmp_path: Path) -> None:
    path = write_zarr(_tileset(2), tmp_path / "val.zarr")
    with pytest.raises(TileSetError, match="50 px, expected 500 px"):
        read_tiles(path, expected_tile_px=500)
    with pytest.raises(TileSetError, match="not found"):
        read_tiles(tmp_path / "missing.zarr")
