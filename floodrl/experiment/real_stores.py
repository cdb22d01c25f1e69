"""The two real tile stores of the real benchmark, built by the data stages and reused.

:func:`ensure_store` builds a tile store from the shared real files (``../shared/data``:
EMSR517 AOI15 grading v1, the SRTM tile N50E007 and the SpaceNet 8 OSM footprints) by running
the data stages of the pipeline in process (:func:`floodrl.geo.pipeline_stages.run_fetch`,
``run_vectors``, ``run_tiles``: what ``python -m pipeline.<stage> --root <folder>`` runs) in a
folder holding a ``params.yaml`` made from the user's params with the overrides of
:func:`store_overrides`:

* ``aoi15``: ``data.scenario=local``, the EMS product and the DEM, no OSM, ``tiles.split=all_test``
  (every kept tile of the AOI, none of it with buildings in ``infra``);
* ``sn8``: the same plus the SN8 footprints as ``data.local.osm`` and
  ``tiles.min_osm_coverage=0.5`` (the 3 tiles at least half inside the OSM window).

A store is reused when its ``build.json`` records the same fingerprint (:func:`fingerprint`:
the data-stage sections of the params, the SHA-256 of every input file and of the code of the
data stages); otherwise it is built in a temporary sibling folder and renamed into place
(:func:`floodrl.io.atomic_dir`), so a store folder is always either whole or absent. The work
folder gets a ``.gitignore`` of ``*``: stores are rebuilt, never committed.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from floodrl import paths
from floodrl.config import Params, as_dict, params_from_dict
from floodrl.geo import pipeline_stages
from floodrl.geo.download import sha256_file
from floodrl.geo.pipeline_stages import run_fetch, run_tiles, run_vectors
from floodrl.geo.tiles import TileSetError, verify_store
from floodrl.io import atomic_dir, write_json_atomic, write_text_atomic

log = logging.getLogger(__name__)

AOI15 = "aoi15"
SN8 = "sn8"
STORES = (AOI15, SN8)
# The shared real files, relative to the data folder (../shared/data/SOURCES.md).
EMS_DIR = Path("emsr517_aoi15_grading_v1")
DEM_FILE = Path("srtm3/N50E007.hgt")
OSM_FILE = Path("sn8_osm_buildings_mayschoss_rech/buildings.geojson")
# The params sections the data stages read (a change to any other leaves the stores valid).
DATA_SECTIONS = ("data", "grid", "fusion", "tiles")
# The record of what a store was built from, inside the store folder.
BUILD_FILE = "build.json"
BUILD_FORMAT = 1
SN8_MIN_OSM_COVERAGE = 0.5


class RealDataMissing(Exception):  # noqa: N818 (a condition to skip on, not an error)
    """The real data folder, or a file the benchmark needs in it, is absent: skip, don't fail."""


@dataclass(frozen=True)
class RealInputs:
    """The shared real files the two stores are built from (absolute paths).

    Attributes:
        ems: The EMSR517 AOI15 grading product folder (GeoJSON layers).
        dem: The SRTM 3 arc-second tile N50E007 (covers the AOI east of 7° E only).
        osm: The SN8 OSM building footprints (GeoJSON, about 2 × 2 km).
    """

    ems: Path
    dem: Path
    osm: Path


def real_inputs(data_dir: Path) -> RealInputs:
    """The real files under ``data_dir`` (``../shared/data`` by default).

    Raises:
        RealDataMissing: Naming the first folder or file that is absent.
    """
    data_dir = Path(data_dir).resolve()
    if not data_dir.is_dir():
        raise RealDataMissing(f"{data_dir}: no real data folder")
    inputs = RealInputs(ems=data_dir / EMS_DIR, dem=data_dir / DEM_FILE, osm=data_dir / OSM_FILE)
    if not inputs.ems.is_dir() or not any(inputs.ems.glob("*.json")):
        raise RealDataMissing(f"{inputs.ems}: no EMS product folder (GeoJSON layers)")
    for path in (inputs.dem, inputs.osm):
        if not path.is_file():
            raise RealDataMissing(f"{path}: file not found")
    return inputs


def store_overrides(name: str, inputs: RealInputs) -> dict[str, dict[str, Any]]:
    """The params a store overrides: ``{section: {key: value}}`` (nested ``data.local``).

    Raises:
        ValueError: On an unknown store name.
    """
    if name not in STORES:
        raise ValueError(f"real store: unknown store {name!r}; expected one of {STORES}")
    osm = str(inputs.osm) if name == SN8 else None
    tiles: dict[str, Any] = {"split": "all_test"}
    if name == SN8:
        tiles["min_osm_coverage"] = SN8_MIN_OSM_COVERAGE
    return {"data": {"scenario": "local",
                     "local": {"ems": str(inputs.ems), "dem": str(inputs.dem), "osm": osm}},
            "tiles": tiles}


def _merge(base: dict[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``changes`` merged in, mapping by mapping (``base`` is modified)."""
    for key, value in changes.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = copy.deepcopy(value)
    return base


def store_params(raw: Mapping[str, Any], name: str, inputs: RealInputs
                 ) -> tuple[dict[str, Any], Params]:
    """The ``params.yaml`` mapping of store ``name`` (``raw`` with its overrides) and its
    validated params.

    Raises:
        ConfigError: If the result is invalid (naming the key).
    """
    merged = _merge(copy.deepcopy(dict(raw)), store_overrides(name, inputs))
    # tiles.test_products cannot be combined with tiles.split=all_test.
    merged.setdefault("tiles", {})["test_products"] = []
    return merged, params_from_dict(merged)


def _tree_digests(path: Path, pattern: str = "*") -> dict[str, str]:
    """SHA-256 of a file, or of every file under a folder (by POSIX path relative to it)."""
    if path.is_file():
        return {path.name: sha256_file(path)}
    return {f.relative_to(path).as_posix(): sha256_file(f)
            for f in sorted(path.rglob(pattern)) if f.is_file()}


def _code_digest() -> str:
    """One SHA-256 over the source of the data stages (the ``floodrl.geo`` package and the
    tile model): a changed stage rebuilds the stores."""
    package = Path(pipeline_stages.__file__).parent
    files = {**_tree_digests(package, "*.py"),
             "tile.py": sha256_file(package.parent / "tile.py")}
    return hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()


def fingerprint(params: Params, name: str, inputs: RealInputs) -> dict[str, Any]:
    """What store ``name`` is built from: the data-stage params sections, the digests of the
    input files it reads (the OSM file only for ``sn8``) and of the data-stage code.

    Returns:
        ``{"format", "store", "params", "inputs", "code", "hash"}``; ``hash`` is the SHA-256
        of the rest.
    """
    used = [inputs.ems, inputs.dem, *([inputs.osm] if name == SN8 else [])]
    record: dict[str, Any] = {
        "format": BUILD_FORMAT,
        "store": name,
        "params": {section: as_dict(getattr(params, section)) for section in DATA_SECTIONS},
        "inputs": {str(path): _tree_digests(path) for path in used},
        "code": _code_digest(),
    }
    record["hash"] = hashlib.sha256(
        json.dumps(record, sort_keys=True, default=str).encode()).hexdigest()
    return record


def _store_is_whole(folder: Path) -> bool:
    """Whether the store under ``folder`` has every split store intact and its index."""
    if not (folder / paths.TILE_INDEX).is_file():
        return False
    try:
        for split in paths.SPLITS:
            verify_store(folder / paths.tile_store(split))
    except TileSetError as error:
        log.warning("%s: %s; rebuilding", folder, error)
        return False
    return True


def built_hash(folder: Path) -> str | None:
    """The fingerprint hash recorded in ``folder/build.json`` (None: absent or unreadable)."""
    try:
        record = json.loads((Path(folder) / BUILD_FILE).read_text())
    except (OSError, ValueError):
        return None
    value = record.get("hash") if isinstance(record, dict) else None
    return value if isinstance(value, str) else None


def ensure_store(work_dir: Path, name: str, raw: Mapping[str, Any], inputs: RealInputs
                 ) -> tuple[Path, dict[str, Any], bool]:
    """Store ``name`` under ``work_dir``, built unless an identical build is already there.

    The store folder ``work_dir/<name>`` holds ``params.yaml``, ``build.json`` and what the
    data stages write under it (``data/raw/current``, ``data/interim``, ``data/tiles``,
    ``reports/``); its tile store is ``work_dir/<name>/data/tiles``.

    Args:
        work_dir: Folder of the stores (git-ignored by the ``.gitignore`` written there).
        name: ``aoi15`` or ``sn8``.
        raw: The user's ``params.yaml`` mapping (the overrides are applied here).
        inputs: The real files.

    Returns:
        ``(tile store folder, fingerprint record, rebuilt)``.

    Raises:
        ConfigError: If the store's params are invalid.
        SourceError, TileSetError, OSError: As the data stages raise them (naming the file).
    """
    work_dir = Path(work_dir).resolve()
    folder = work_dir / name
    merged, params = store_params(raw, name, inputs)
    record = fingerprint(params, name, inputs)
    if built_hash(folder) == record["hash"] and _store_is_whole(folder):
        log.info("real store %s: reused %s (same params and inputs)", name, folder)
        return folder / paths.TILES_DIR, record, False
    work_dir.mkdir(parents=True, exist_ok=True)
    ignore = work_dir / ".gitignore"
    if not ignore.is_file():
        write_text_atomic(ignore, "# pipeline.real's tile stores: rebuilt, never committed.\n*\n")
    log.info("real store %s: building in %s (fetch → vectors → tiles)", name, folder)
    with atomic_dir(folder) as tmp:
        write_text_atomic(tmp / "params.yaml", yaml.safe_dump(merged, sort_keys=False))
        run_fetch(params, tmp, progress=False)
        run_vectors(params, tmp)
        run_tiles(params, tmp, progress=False)
        write_json_atomic(tmp / BUILD_FILE, record)
    return folder / paths.TILES_DIR, record, True
