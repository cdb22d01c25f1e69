"""The data stages of the DVC pipeline as library functions: fetch → vectors → tiles.

Each takes the validated params and the repository root, reads its inputs, writes its outputs
at the paths of :mod:`floodrl.paths` as one set (:func:`floodrl.io.staged_outputs`: written aside
and moved into place together at the end, so a failure leaves the previous set whole) and returns
its metrics; ``pipeline/fetch.py``, ``pipeline/vectors.py`` and ``pipeline/tiles.py`` only parse
arguments and call these.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from floodrl import paths
from floodrl.config import Params
from floodrl.geo.build import build_tileset, fuse_sources, read_vectors, write_vectors
from floodrl.geo.plots import plot_tile_layers
from floodrl.geo.scenario import SourceManifest, prepare_scenario
from floodrl.geo.sources import SourceError, load_sources
from floodrl.geo.tiles import index_frame, read_tiles, write_tile_index, write_zarr
from floodrl.io import staged_outputs, write_json_atomic

# What the fetch stage writes: the raw folder, replaced whole (dvc.yaml's outs of ``fetch``).
FETCH_OUTPUTS = (paths.RAW_DIR,)
# Everything the vectors stage writes, as one set (dvc.yaml's outs of ``vectors``).
VECTORS_OUTPUTS = (paths.VECTORS, paths.FUSION_METRICS)
# Everything the tiles stage writes, as one set (dvc.yaml's outs of ``tiles``).
TILES_OUTPUTS = (
    *(paths.tile_store(split) for split in paths.SPLITS),
    paths.TILE_INDEX,
    paths.FIG1_TILE,
    paths.TILES_METRICS,
)


def run_fetch(params: Params, root: Path, progress: bool = True) -> SourceManifest:
    """Stage ``fetch``: generate, download or locate the raw sources; write the manifest.

    ``data/raw/current`` (generated files and ``manifest.json``) is written aside and replaces
    the previous folder whole at the end; downloads go to the persistent ``data/raw/cache``.

    Raises:
        SourceError: If a ``data.local.*`` file lies inside ``data/raw/current`` (the stage
            replaces that folder), or as :func:`floodrl.geo.scenario.prepare_scenario` does.
        OSError: If ``data/raw/current`` cannot be written; ``filename`` names it.
    """
    raw_dir = root / paths.RAW_DIR
    if params.data.scenario == "local":
        _check_outside(dataclasses.asdict(params.data.local), "data.local", root, raw_dir)
    with staged_outputs(root, FETCH_OUTPUTS) as out:
        staged = out[paths.RAW_DIR]
        staged.mkdir()
        manifest = _relocated(
            prepare_scenario(params.data, staged, root / paths.CACHE_DIR, root, progress),
            staged, raw_dir,
        )
        manifest.write(staged / paths.MANIFEST.relative_to(paths.RAW_DIR), root)
    return manifest


def _check_outside(files: dict[str, Any], key: str, root: Path, folder: Path) -> None:
    """Refuse a given file inside ``folder``, which the stage replaces whole."""
    for name, given in files.items():
        # data.local.ems is a list of products; osm and dem one path each.
        for value in (given if isinstance(given, list) else [given]):
            if value is None:
                continue
            path = paths.given_path_candidates(value, root)[0]
            if path.resolve().is_relative_to(folder.resolve()):
                raise SourceError(f"{value}: file given as {key}.{name} lies inside {folder}, "
                                  "which the fetch stage replaces; move it elsewhere")


def _relocated(manifest: SourceManifest, staged: Path, final: Path) -> SourceManifest:
    """``manifest`` with the paths inside ``staged`` moved to the same place under ``final``."""
    def moved(value: str) -> str:
        path = Path(value)
        return str(final / path.relative_to(staged)) if path.is_relative_to(staged) else value

    return dataclasses.replace(
        manifest,
        ems=[moved(p) for p in manifest.ems],
        osm=moved(manifest.osm) if manifest.osm else None,
        dem=[moved(p) for p in manifest.dem],
    )


def run_vectors(params: Params, root: Path) -> dict[str, Any]:
    """Stage ``vectors``: read and reproject the sources, fuse damage points with buildings.

    ``data/interim/vectors.gpkg`` and ``reports/fusion_metrics.json`` are written as one set.
    """
    started = time.perf_counter()
    manifest = SourceManifest.read(root / paths.MANIFEST, root)
    # The set is made (its folders checked writable) before the sources are read and fused.
    with staged_outputs(root, VECTORS_OUTPUTS) as out:
        sources = load_sources(
            [Path(p) for p in manifest.ems],
            Path(manifest.osm) if manifest.osm else None,
            [Path(p) for p in manifest.dem],
            params.grid.crs,
        )
        vectors, metrics = fuse_sources(sources, params.fusion, params.grid)
        metrics["scenario"] = manifest.scenario
        write_vectors(vectors, out[paths.VECTORS])
        metrics["seconds"] = round(time.perf_counter() - started, 2)
        write_json_atomic(out[paths.FUSION_METRICS], metrics, default=float, nan_as_null=False)
    return metrics


def run_tiles(params: Params, root: Path, progress: bool = True) -> dict[str, Any]:
    """Stage ``tiles``: rasterise the AOI, cut and split tiles, write Zarr stores, index, Fig. 1."""
    started = time.perf_counter()
    manifest = SourceManifest.read(root / paths.MANIFEST, root)
    vectors = read_vectors(root / paths.VECTORS)
    kept, table, metrics = build_tileset(
        vectors, [Path(p) for p in manifest.dem], params.grid, params.tiles, progress=progress
    )
    # Checked before anything is written: a bad value leaves the previous stores whole.
    figure_tile = params.tiles.figure_tile
    if figure_tile is None:
        figure_tile = str(kept.table.loc[int(np.argmax(kept.table["damage_px"])), "tile_id"])
    chosen = kept.table["tile_id"] == figure_tile
    if not chosen.any():
        raise ValueError(f"tiles.figure_tile: tile {figure_tile!r} is not among the kept tiles")
    split = str(kept.table.loc[chosen, "split"].iloc[0])
    attrs = {"scenario": manifest.scenario}
    # Written aside and moved into place together at the end (floodrl.io.OutputSet).
    with staged_outputs(root, TILES_OUTPUTS) as out:
        for name in paths.SPLITS:
            write_zarr(
                kept.subset(kept.table["split"].to_numpy() == name),
                out[paths.tile_store(name)],
                {**attrs, "split": name},
            )
        write_tile_index(
            index_frame(table, params.grid.tile_size_m, params.grid.crs),
            out[paths.TILE_INDEX],
        )
        tile = next(
            t for t in read_tiles(out[paths.tile_store(split)]) if t.tile_id == figure_tile
        )
        plot_tile_layers(
            tile, out[paths.FIG1_TILE], f"Tile {figure_tile} ({manifest.scenario}, {split})"
        )
        metrics["scenario"] = manifest.scenario
        metrics["figure_tile"] = figure_tile
        metrics["seconds"] = round(time.perf_counter() - started, 2)
        write_json_atomic(out[paths.TILES_METRICS], metrics, default=float, nan_as_null=False)
    return metrics
