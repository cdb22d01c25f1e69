"""Tile sets: stratified split, Zarr v3 stores (one per split) and the GeoPackage tile index.

A split store holds one array per layer with dims ``(tile, y, x)``, one chunk per tile and
Zarr v3 sharding (many tiles per file), so a split is a few dozen files rather than thousands.
Georeferencing follows the CF / rioxarray conventions: a ``spatial_ref`` variable with
``crs_wkt`` and every layer's ``grid_mapping`` pointing at it; the per-tile pixel-centre
coordinates ``easting(tile, x)`` and ``northing(tile, y)`` and the GDAL geotransform
``geotransform(tile, coef)`` locate each tile.

Zarr reads a missing chunk or shard file as its fill value (0), and the installed zarr-python
(3.1) has no option to make that an error, so :func:`write_zarr` lists every file of the store
with its size and SHA-256 digest in ``manifest.json`` at the store's root, and :func:`read_tiles`
checks the store against it before reading (:func:`verify_store`): a deleted, truncated, altered
or stray file is a one-line :class:`TileSetError` naming the store, the array and the file. A
store without a manifest (written before floodrl wrote them) is refused the same way: ``dvc repro
tiles`` rewrites it (the stage depends on this module, so DVC re-runs it after an upgrade).

:class:`LazyTiles` reads a split one tile at a time instead (the ``train`` stage's training split,
whose tiles need not all fit in memory), with the same checks.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

import geopandas as gpd
import numpy as np
import pandas as pd
import pyproj
import shapely
import xarray as xr
from numpy.typing import NDArray

from floodrl.config import SplitCounts, Tiles
from floodrl.io import atomic_dir, atomic_path
from floodrl.tile import LAYERS, Tile

CLASSES = ("important", "empty", "other")
MANIFEST = "manifest.json"  # every file of a store: size and SHA-256 digest
MANIFEST_FORMAT = "floodrl-zarr-manifest/1"
SHARD_TILES = 32
# Per-tile statistics carried into the stores as coordinates; the tile index has all of them.
ZARR_TILE_COLUMNS = ("class", "split", "product", "aoi_fraction", "dem_coverage", "damage_px",
                     "flood_px")


def _flag_attrs(long_name: str, values: list[int], meanings: str,
                **extra: object) -> dict[str, object]:
    """CF attributes of a categorical layer: its ``flag_values`` and their ``flag_meanings``."""
    return {"long_name": long_name, **extra, "flag_values": values, "flag_meanings": meanings}


LAYER_ATTRS: dict[str, dict[str, object]] = {
    "dem": {
        "long_name": "terrain height normalised over the AOI",
        "units": "1/255",
        "valid_range": [0, 255],
    },
    "dem_m": {"long_name": "terrain height", "units": "m"},
    "infra": _flag_attrs(
        "infrastructure intensity band",
        [0, 84, 168, 255],
        "background building road water",
        units="1/255",
    ),
    "flood": _flag_attrs("EMS flood extent", [0, 1], "dry flooded"),
    "damage": _flag_attrs(
        "building damage grade", [0, 1, 2, 3], "none possibly_damaged damaged destroyed"
    ),
    "aoi": _flag_attrs("inside the EMS area of interest", [0, 1], "outside inside"),
    "known": _flag_attrs("building layer known (inside the OSM source's extent)", [0, 1],
                         "unknown known"),
}
# Layers a store may hold beside LAYERS (read where present).
OPTIONAL_LAYERS = ("dem_m", "known")


class TileSetError(ValueError):
    """A tile set cannot be split, written or read as asked."""


@dataclass
class TileSet:
    """Tiles of one AOI in memory.

    Attributes:
        layers: Layer name → ``(n, H, W)`` arrays (uint8; ``dem_m`` float32 metres).
        table: One row per tile: ``tile_id``, ``x_west``, ``y_north``, ``class``, ``split`` and
            the per-tile statistics; aligned with the first axis of ``layers``.
        crs: Projected CRS.
        resolution_m: Pixel size in metres.
    """

    layers: dict[str, NDArray[np.generic]]
    table: pd.DataFrame
    crs: str
    resolution_m: float

    def subset(self, mask: NDArray[np.bool_]) -> TileSet:
        """The tiles where ``mask`` is True."""
        return TileSet(
            layers={name: array[mask] for name, array in self.layers.items()},
            table=self.table[mask].reset_index(drop=True),
            crs=self.crs,
            resolution_m=self.resolution_m,
        )


def classify_tiles(damage_px: NDArray[np.int64], important_min_damage_px: int) -> NDArray[np.str_]:
    """``important`` (≥ threshold damage pixels), ``empty`` (no damage) or ``other``."""
    classes = np.full(damage_px.shape, "other", dtype="<U9")
    classes[damage_px >= important_min_damage_px] = "important"
    classes[damage_px == 0] = "empty"
    return classes


def stratified_split(
    tile_ids: NDArray[np.str_],
    classes: NDArray[np.str_],
    val: SplitCounts,
    test: SplitCounts,
    seed: int,
) -> NDArray[np.str_]:
    """Fixed-count stratified split: val and test each get a seeded sample of important and
    empty tiles; every other tile trains.

    Args:
        tile_ids: ``(n,)`` tile ids (the order of the draw is by id, so it is stable).
        classes: ``(n,)`` ``important`` / ``empty`` / ``other``.
        val: Counts of the validation split.
        test: Counts of the test split.
        seed: Seed of the draw.

    Raises:
        TileSetError: If a class has fewer tiles than val + test ask for.
    """
    split = np.full(tile_ids.shape, "train", dtype="<U5")
    rng = np.random.default_rng(seed)
    for name in ("important", "empty"):
        wanted_val, wanted_test = getattr(val, name), getattr(test, name)
        members = np.flatnonzero(classes == name)
        members = members[np.argsort(tile_ids[members], kind="stable")]
        if len(members) < wanted_val + wanted_test:
            raise TileSetError(
                f"tiles: {len(members)} {name} tiles, but tiles.val.{name} + tiles.test.{name} "
                f"ask for {wanted_val + wanted_test}"
            )
        drawn = rng.permutation(members)
        split[drawn[:wanted_val]] = "val"
        split[drawn[wanted_val : wanted_val + wanted_test]] = "test"
    return split


def split_tiles(
    tile_ids: NDArray[np.str_],
    classes: NDArray[np.str_],
    products: NDArray[np.str_],
    config: Tiles,
) -> NDArray[np.str_]:
    """The split of every kept tile under ``tiles.split`` and ``tiles.test_products``.

    Args:
        tile_ids: ``(n,)`` tile ids.
        classes: ``(n,)`` ``important`` / ``empty`` / ``other``.
        products: ``(n,)`` the EMS product of each tile (tile index ``product``).
        config: The ``tiles`` section.

    Returns:
        ``(n,)`` ``train`` / ``val`` / ``test``: ``all_test`` puts every tile in ``test``; with
        ``test_products`` the tiles of those products are ``test`` and ``val`` is drawn
        (:func:`stratified_split`) from the others; otherwise :func:`stratified_split`.

    Raises:
        TileSetError: If a test product names no kept tile's product, no tile is left to train
            or validate on, or a class has too few tiles for the draw.
    """
    if config.split == "all_test":
        return np.full(tile_ids.shape, "test", dtype="<U5")
    if not config.test_products:
        return stratified_split(tile_ids, classes, config.val, config.test, config.split_seed)
    known = sorted(set(products.tolist()))
    unknown = [name for name in config.test_products if name not in known]
    if unknown:
        raise TileSetError(
            f"tiles.test_products: {unknown[0]!r} is not the product of any kept tile "
            f"(products: {', '.join(known)})"
        )
    held = np.isin(products, config.test_products)
    if held.all():
        raise TileSetError(
            "tiles.test_products: every kept tile belongs to a test product; nothing left to "
            "train on (use tiles.split=all_test for a store that is only flown)"
        )
    split = np.full(tile_ids.shape, "test", dtype="<U5")
    rest = np.flatnonzero(~held)
    split[rest] = stratified_split(tile_ids[rest], classes[rest], config.val,
                                   SplitCounts(important=0, empty=0), config.split_seed)
    return split


def to_dataset(tiles: TileSet, attrs: dict[str, object] | None = None) -> xr.Dataset:
    """The xarray form of a tile set (dims ``tile, y, x``)."""
    table = tiles.table
    n = len(table)
    size = next(iter(tiles.layers.values())).shape[1] if tiles.layers else 0
    res = tiles.resolution_m
    offsets = (np.arange(size) + 0.5) * res
    x_west = table["x_west"].to_numpy(dtype=np.float64)
    y_north = table["y_north"].to_numpy(dtype=np.float64)
    geotransform = np.stack(
        [x_west, np.full(n, res), np.zeros(n), y_north, np.zeros(n), np.full(n, -res)], axis=1
    )
    crs = pyproj.CRS.from_user_input(tiles.crs)
    data_vars = {
        name: (
            ("tile", "y", "x"),
            array,
            {**LAYER_ATTRS.get(name, {}), "grid_mapping": "spatial_ref"},
        )
        for name, array in tiles.layers.items()
    }
    extra = [c for c in ZARR_TILE_COLUMNS if c in table.columns]
    coords: dict[str, object] = {
        "tile": ("tile", table["tile_id"].to_numpy().astype(object)),
        "x_west": ("tile", x_west, {"units": "m"}),
        "y_north": ("tile", y_north, {"units": "m"}),
        "easting": (("tile", "x"), x_west[:, None] + offsets[None, :], {"units": "m"}),
        "northing": (("tile", "y"), y_north[:, None] - offsets[None, :], {"units": "m"}),
        "geotransform": (
            ("tile", "coef"),
            geotransform,
            {"description": "GDAL geotransform of each tile"},
        ),
        "spatial_ref": (
            (),
            0,
            {"crs_wkt": crs.to_wkt(), "spatial_ref": crs.to_wkt(), "epsg": crs.to_epsg() or 0},
        ),
    }
    for column in extra:
        values = table[column].to_numpy()
        coords[column] = ("tile", values.astype(object) if values.dtype.kind in "OUS" else values)
    dataset = xr.Dataset(data_vars=data_vars, coords=coords)  # type: ignore[arg-type]
    dataset.attrs.update(
        {
            "crs": tiles.crs,
            "resolution_m": res,
            "tile_px": int(size),
            "conventions": "CF-1.8",
            **(attrs or {}),
        }
    )
    return dataset


def write_zarr(tiles: TileSet, path: Path, attrs: dict[str, object] | None = None) -> Path:
    """Write a tile set as a sharded Zarr v3 store (to a temporary folder, then renamed).

    The store's ``manifest.json`` lists each of its files with size and digest
    (:func:`verify_store`).
    """
    dataset = to_dataset(tiles, attrs)
    n = max(1, dataset.sizes["tile"])
    size = dataset.sizes.get("y", 0)
    shard = min(n, SHARD_TILES)
    encoding = (
        {name: {"chunks": (1, size, size), "shards": (shard, size, size)} for name in tiles.layers}
        if len(dataset.tile)
        else {}
    )
    with atomic_dir(path) as temporary:
        dataset.to_zarr(temporary, mode="w", zarr_format=3, encoding=encoding, consolidated=False)
        write_manifest(temporary)
    return path


def _digest(path: Path) -> str:
    """SHA-256 hex digest of a file's bytes."""
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _store_files(store: Path) -> list[str]:
    """Relative POSIX paths of the store's files, sorted (the manifest and dotfiles left out)."""
    return sorted(
        f.relative_to(store).as_posix()
        for f in store.rglob("*")
        if f.is_file() and f.name != MANIFEST and not f.name.startswith(".")
    )


def write_manifest(store: Path) -> Path:
    """Write ``store/manifest.json``: size and SHA-256 digest of every file of the store.

    Zarr writes no file for a chunk or shard that holds only the fill value, so the manifest,
    not the array shape, says which files must exist.
    """
    store = Path(store)
    files = {
        name: {"size": (store / name).stat().st_size, "sha256": _digest(store / name)}
        for name in _store_files(store)
    }
    payload = {"format": MANIFEST_FORMAT, "digest": "sha256", "files": files}
    with atomic_path(store / MANIFEST) as temporary:
        temporary.write_text(json.dumps(payload, indent=1) + "\n", encoding="utf-8")
    return store / MANIFEST


def _what(name: str) -> str:
    """``array dem: file c/0/0/0`` for the store file ``dem/c/0/0/0`` (a shard of ``dem``)."""
    head, _, rest = name.partition("/")
    return f"array {head}: file {rest}" if rest else f"file {name}"


def verify_store(path: Path) -> None:
    """Check a split store against its ``manifest.json``: every listed file exists with its size
    and digest, and no other file is there.

    Raises:
        TileSetError: Naming the store, the array and the file, if the manifest is missing or
            unreadable or a file is missing, truncated, altered or not listed.
    """
    path = Path(path)
    if not path.exists():
        raise TileSetError(f"{path}: tile store not found (run `dvc repro tiles`)")
    redo = "re-run `dvc repro tiles` (or `dvc checkout`)"
    manifest = path / MANIFEST
    if not manifest.is_file():
        raise TileSetError(
            f"{path}: tile store has no {MANIFEST} (written by an older floodrl, or damaged); "
            f"{redo}"
        )
    try:
        payload = json.loads(manifest.read_text(encoding="utf-8"))
        listed = {str(k): (int(v["size"]), str(v["sha256"])) for k, v in payload["files"].items()}
        if payload.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"format {payload.get('format')!r}")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise TileSetError(f"{path}: unreadable {MANIFEST} ({error}); {redo}") from None
    present = set(_store_files(path))
    for name, (size, digest) in listed.items():
        file = path / name
        if name not in present:
            raise TileSetError(f"{path}: {_what(name)} is missing; {redo}")
        actual = file.stat().st_size
        if actual != size:
            raise TileSetError(
                f"{path}: {_what(name)} is {actual} bytes, the manifest says {size} "
                f"(truncated or replaced); {redo}"
            )
        if _digest(file) != digest:
            raise TileSetError(
                f"{path}: {_what(name)} does not match its checksum in {MANIFEST} (corrupt); "
                f"{redo}"
            )
    stray = sorted(present - set(listed))
    if stray:
        raise TileSetError(f"{path}: {_what(stray[0])} is not in {MANIFEST}; {redo}")


def open_tiles(path: Path) -> xr.Dataset:
    """Open a split store lazily with xarray (no check of its files: :func:`read_tiles` runs
    :func:`verify_store` first).

    Raises:
        TileSetError: If ``path`` is not a tile store.
    """
    if not Path(path).exists():
        raise TileSetError(f"{path}: tile store not found (run `dvc repro tiles`)")
    try:
        with warnings.catch_warnings():
            # zarr warns of any file at the root that is not an array or group: ours is known.
            warnings.filterwarnings("ignore", message=f"Object at {MANIFEST} is not recognized")
            return xr.open_zarr(path, zarr_format=3, consolidated=False)
    except Exception as error:
        raise TileSetError(f"{path}: not a readable Zarr tile store: {error}") from None


def _open_checked(path: Path, expected_tile_px: int | None, expected_resolution_m: float | None
                  ) -> tuple[xr.Dataset, float]:
    """A verified split store opened lazily, and its pixel size in metres.

    Raises:
        TileSetError: As :func:`read_tiles` does.
    """
    verify_store(path)
    dataset = open_tiles(path)
    missing = [name for name in LAYERS if name not in dataset]
    if missing:
        raise TileSetError(f"{path}: tile store lacks layer {missing[0]}")
    size = int(dataset.sizes["y"])
    resolution = float(dataset.attrs.get("resolution_m", 0.0))
    if expected_tile_px is not None and size != expected_tile_px:
        raise TileSetError(
            f"{path}: tiles are {size} px, expected {expected_tile_px} px (store from another grid)"
        )
    if expected_resolution_m is not None and abs(resolution - expected_resolution_m) > 1e-9:
        raise TileSetError(
            f"{path}: tiles are at {resolution} m/px, expected {expected_resolution_m} m/px"
        )
    return dataset, resolution


def _read_layers(path: Path, dataset: xr.Dataset, index: int | slice
                 ) -> dict[str, NDArray[np.generic]]:
    """The layers (and ``dem_m``, ``known`` where stored) of tile ``index`` ``(H, W)`` or of a
    slice of tiles ``(n, H, W)``.

    Raises:
        TileSetError: Naming the array, if one cannot be read (a file changed after
            :func:`verify_store`).
    """
    arrays: dict[str, NDArray[np.generic]] = {}
    for name in (*LAYERS, *OPTIONAL_LAYERS):
        if name in dataset:
            try:
                arrays[name] = np.asarray(dataset[name][index].values)
            except Exception as error:
                first = str(error).splitlines()[0] if str(error) else type(error).__name__
                raise TileSetError(f"{path}: array {name} cannot be read ({first})") from None
    return arrays


def _tile(tile_id: str, arrays: dict[str, NDArray[np.generic]], j: int | None,
          resolution: float, origin: tuple[float, float]) -> Tile:
    """A :class:`Tile` of ``arrays`` (entry ``j`` of stacked ones, or the arrays themselves)."""
    def layer(name: str) -> NDArray[Any]:
        array = arrays[name]
        return array if j is None else array[j]

    return Tile(tile_id=tile_id, dem=layer("dem"), infra=layer("infra"), flood=layer("flood"),
                damage=layer("damage"), aoi=layer("aoi"), resolution_m=resolution,
                origin_xy=origin, dem_m=layer("dem_m") if "dem_m" in arrays else None,
                known=layer("known") if "known" in arrays else None)


def read_tiles(
    path: Path, expected_tile_px: int | None = None, expected_resolution_m: float | None = None
) -> list[Tile]:
    """Load every tile of a split store into memory.

    Args:
        path: A split store written by :func:`write_zarr`.
        expected_tile_px: If given, the tile edge in pixels the caller expects.
        expected_resolution_m: If given, the pixel size the caller expects.

    Raises:
        TileSetError: If the store is missing, fails :func:`verify_store` (a missing, truncated
            or altered file), is unreadable, lacks a layer, or was made for another grid.
    """
    dataset, resolution = _open_checked(path, expected_tile_px, expected_resolution_m)
    arrays = _read_layers(path, dataset, slice(None))
    ids = [str(value) for value in dataset["tile"].values]
    x_west = dataset["x_west"].values
    y_north = dataset["y_north"].values
    return [_tile(ids[i], arrays, i, resolution, (float(x_west[i]), float(y_north[i])))
            for i in range(len(ids))]


class LazyTiles(Sequence[Tile]):
    """The tiles of a split store, read from it one at a time when indexed.

    Tile ``i`` equals ``read_tiles(path)[i]``; ``prepare`` (if given) maps every tile read
    before it is handed out (e.g. attaching its damage prior), and the ``cache`` tiles
    handed out last are kept (least recently used dropped first), so memory does not grow with
    the store. Ids, origins and the per-tile statistics are read once, at construction; the
    store is checked against its manifest then (:func:`verify_store`), and every tile when read
    (:meth:`floodrl.tile.Tile.validate`, no NaN in ``dem_m``).

    Args:
        path: A split store written by :func:`write_zarr`.
        expected_tile_px: If given, the tile edge in pixels the caller expects.
        expected_resolution_m: If given, the pixel size the caller expects.
        cache: Prepared tiles kept (0 = none).
        prepare: Optional map applied to every tile read.

    Raises:
        TileSetError: As :func:`read_tiles` does; when indexed, if a tile cannot be read or is
            invalid (naming the store and the tile).
    """

    def __init__(self, path: Path, expected_tile_px: int | None = None,
                 expected_resolution_m: float | None = None, cache: int = 8,
                 prepare: Callable[[Tile], Tile] | None = None) -> None:
        self.path = Path(path)
        self._dataset, self.resolution_m = _open_checked(self.path, expected_tile_px,
                                                         expected_resolution_m)
        self.ids = [str(value) for value in self._dataset["tile"].values]
        self._origins = np.stack([self._dataset["x_west"].values.astype(np.float64),
                                  self._dataset["y_north"].values.astype(np.float64)], axis=1)
        self.cache = max(0, int(cache))
        self.prepare = prepare
        self._kept: OrderedDict[int, Tile] = OrderedDict()
        self.reads = 0

    def with_prepare(self, prepare: Callable[[Tile], Tile], cache: int | None = None
                     ) -> LazyTiles:
        """The same store (opened once) with another ``prepare`` and an empty cache of
        ``cache`` tiles (default: this one's size)."""
        other = object.__new__(LazyTiles)
        other.__dict__.update(self.__dict__)
        other.prepare = prepare
        other.cache = self.cache if cache is None else max(0, int(cache))
        other._kept = OrderedDict()
        other.reads = 0
        return other

    def __len__(self) -> int:
        return len(self.ids)

    @overload
    def __getitem__(self, index: int) -> Tile: ...

    @overload
    def __getitem__(self, index: slice) -> list[Tile]: ...

    def __getitem__(self, index: int | slice) -> Tile | list[Tile]:
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        i = int(index)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"{self.path}: tile {index} of {len(self)}")
        tile = self._kept.get(i)
        if tile is not None:
            self._kept.move_to_end(i)
            return tile
        tile = self.read(i)
        if self.prepare is not None:
            tile = self.prepare(tile)
        if self.cache:
            self._kept[i] = tile
            while len(self._kept) > self.cache:
                self._kept.popitem(last=False)
        return tile

    def read(self, index: int) -> Tile:
        """Tile ``index`` as stored (not prepared, not cached), checked.

        Raises:
            TileSetError: If it cannot be read or is invalid.
        """
        arrays = _read_layers(self.path, self._dataset, int(index))
        x_west, y_north = self._origins[index]
        tile = _tile(self.ids[index], arrays, None, self.resolution_m,
                     (float(x_west), float(y_north)))
        try:
            tile.validate()
            if tile.dem_m is not None and np.isnan(tile.dem_m).any():
                raise ValueError(f"tile {tile.tile_id}: layer dem_m contains NaN")
        except ValueError as error:
            raise TileSetError(f"{self.path}: {error}") from None
        self.reads += 1
        return tile

    def blocks(self, names: Sequence[str] = LAYERS, size: int = SHARD_TILES
               ) -> Iterator[tuple[int, dict[str, NDArray[np.generic]]]]:
        """The stored layers ``names`` of ``size`` tiles at a time (one shard per read):
        ``(first tile, {name: (n, H, W)})``, in order, neither prepared nor cached.

        Raises:
            TileSetError: If a layer is not in the store or cannot be read.
        """
        for name in names:
            if name not in self._dataset:
                raise TileSetError(f"{self.path}: tile store lacks layer {name}")
        for lo in range(0, len(self), size):
            block = slice(lo, min(lo + size, len(self)))
            arrays = {}
            for name in names:
                try:
                    arrays[name] = np.asarray(self._dataset[name][block].values)
                except Exception as error:
                    first = str(error).splitlines()[0] if str(error) else type(error).__name__
                    raise TileSetError(f"{self.path}: array {name} cannot be read ({first})"
                                       ) from None
            yield lo, arrays

    def layer_max(self, name: str) -> NDArray[np.int64]:
        """``(n,)`` the largest value of layer ``name`` on every tile, read a shard at a time
        (e.g. ``layer_max("damage") >= grade``: the tiles with targets)."""
        out = np.zeros(len(self), np.int64)
        for lo, arrays in self.blocks((name,)):
            block = arrays[name]
            out[lo:lo + len(block)] = block.reshape(len(block), -1).max(axis=1, initial=0)
        return out


def index_frame(table: pd.DataFrame, tile_size_m: float, crs: str) -> gpd.GeoDataFrame:
    """The tile index as polygons of the tile bounds."""
    x_west = table["x_west"].to_numpy(dtype=float)
    y_north = table["y_north"].to_numpy(dtype=float)
    geometry = shapely.box(x_west, y_north - tile_size_m, x_west + tile_size_m, y_north)
    return gpd.GeoDataFrame(table.copy(), geometry=geometry, crs=crs)


def write_tile_index(frame: gpd.GeoDataFrame, path: Path) -> Path:
    """Write the tile index GeoPackage (temporary file, then rename)."""
    with atomic_path(path) as temporary:
        frame.to_file(temporary, layer="tiles", driver="GPKG")
    return path


def read_tile_index(path: Path) -> gpd.GeoDataFrame:
    """Read the tile index (columns include ``tile_id``, ``split``, ``class``)."""
    if not Path(path).exists():
        raise TileSetError(f"{path}: tile index not found (run `dvc repro tiles`)")
    return gpd.read_file(path, layer="tiles")


def tile_classes_from_index(index: pd.DataFrame) -> dict[str, str]:
    """``tile_id → class`` (``important``/``empty``/``other``) from a tile index frame.

    Args:
        index: The tile index (:func:`read_tile_index`), with columns ``tile_id`` and ``class``.

    Raises:
        ValueError: If a column is missing.
    """
    for column in ("tile_id", "class"):
        if column not in index:
            raise ValueError(f"tile index: missing column {column!r}")
    return {str(t): str(c) for t, c in zip(index["tile_id"], index["class"], strict=True)}


def read_tile_classes(path: Path) -> dict[str, str]:
    """``tile_id → class`` of every tile in the index GeoPackage at ``path``.

    Raises:
        TileSetError: If the index is missing.
        ValueError: If it lacks the ``tile_id`` or ``class`` column.
    """
    return tile_classes_from_index(read_tile_index(path))
