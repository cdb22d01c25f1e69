"""The real benchmark: a trained model flown on the real Ahr tiles, validation and test apart.

:func:`run_real_benchmark` builds (or reuses) two real tile stores from the shared real files
(:mod:`floodrl.experiment.real_stores`: ``aoi15``, the whole EMSR517 AOI15 without OSM, and
``sn8``, its 3 tiles inside the SpaceNet 8 OSM window), fixes the blocks of tiles, and flies on
every tile, in the same environments and episode seeds
(:func:`floodrl.experiment.rollout.run_episodes`):

* the trained agent (``models/agent.zip``, its context channels on the training scenario's
  prior ``models/prior.skops``) and its step-0 clone (``models/clone.zip``, when
  ``train.imitation`` or ``policy.hint_logit`` made one, as the evaluate stage flies it);
* the Lawnmower and the baselines of ``baselines.methods`` on the training scenario's prior
  (:func:`floodrl.experiment.transfer.training_baselines`);
* the greedy planner on a prior fitted on the real **validation block** of ``aoi15``
  (``greedy_planner+real_prior``, :data:`REAL_PRIOR_SUFFIX`; the same prior on ``sn8``): what
  real data would teach a prior. On the validation block it is flown on its own fitting tiles
  (in-sample); only its test rows are out of sample. The sn8 tiles are aoi15 tiles too (with
  OSM buildings): those inside the aoi15 validation block are named in the sn8 report
  (``real_prior_fitted_on``), its planner is in-sample there.

Validation block (fixed before any result, never changed by one)
    The tiles of ``sn8`` (the real-footprint test) are test tiles of ``aoi15`` too, and take no
    part in the rule below, so no choice is made on a tile of that window. On ``aoi15``, the
    *tiles with damage* are the other kept tiles (tile index ``split`` other than
    ``excluded``) of class ``important`` or with ``damage_px > 0``. Sort them by the easting of
    the tile centre (EPSG:25832); let ``E`` be the centre easting of the ``ceil(n / 3)``-th
    easternmost of them. The validation block is every kept tile whose centre easting is
    ``≥ E``: the easternmost third of the tiles with damage plus every other kept tile at least
    as far east (whole tiles, one contiguous eastern strip of the valley). Every other kept
    tile is **test**. On ``sn8`` (3 tiles) every tile is test. :data:`VALIDATION_RULE` is this
    rule in one sentence, written into every report.

The blocks are reported apart: the validation block is where a choice may be made (and where
the real prior was fitted); the test tiles are never used for one. ``--tiles`` /
``--max-tiles`` only limit which tiles are flown (a quick check), never the blocks or the
real prior's fitting tiles. Outputs per store (``<out>/<store>/``, written as one set with the
other store's): ``episodes.csv``, ``per_tile.csv``, ``summary.json``, ``summary.md`` and
``gain_map.png`` (:mod:`floodrl.experiment.real_report`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pandas as pd

from floodrl import paths
from floodrl.config import Params, params_from_dict
from floodrl.experiment.baselines import BaselineArtifacts
from floodrl.experiment.figures_style import method_labels, save_figure
from floodrl.experiment.methods import (
    AGENT,
    CLONE,
    GREEDY,
    LAWNMOWER,
    PRIOR_LAWNMOWER,
    agent_method,
    baseline_methods,
    lawnmower_factory,
)
from floodrl.experiment.prior_channels import (
    attach_prior,
    context_tiles,
    fit_prior,
    saved_prior,
    uses_context,
)
from floodrl.experiment.prior_model import PriorModel, evaluate_prior
from floodrl.experiment.real_report import (
    block_summary,
    gain_map,
    per_tile_table,
    store_markdown,
    tile_gains,
)
from floodrl.experiment.real_stores import (
    AOI15,
    SN8,
    RealDataMissing,
    ensure_store,
    real_inputs,
)
from floodrl.experiment.rollout import MethodFactory, ModelFileError, Predictor, run_episodes
from floodrl.experiment.study import BOOT_SEED, N_BOOT
from floodrl.experiment.transfer import read_target_store, training_baselines
from floodrl.geo.tiles import read_tile_index
from floodrl.io import staged_outputs, write_csv_atomic, write_json_atomic, write_text_atomic
from floodrl.tile import Tile

log = logging.getLogger(__name__)

__all__ = ["RealDataMissing", "run_real_benchmark", "validation_block", "VALIDATION_RULE"]

VALIDATION = "validation"
TEST = "test"
BLOCKS = (VALIDATION, TEST)
# Suffix of the methods flown on the prior fitted on the real validation block of aoi15.
REAL_PRIOR_SUFFIX = "+real_prior"
REAL_PRIOR_METHODS = (GREEDY,)
VALIDATION_RULE = (
    "the sn8 tiles are test tiles of aoi15 too and are left out of this rule; "
    "on aoi15, the other tiles with damage (class important or damage_px > 0) are sorted by "
    "tile-centre easting; with E the centre easting of the ceil(n/3)-th easternmost of them, "
    "the validation block is every kept tile with centre easting >= E (the easternmost third "
    "of the tiles with damage plus every other kept tile as far east); every other kept tile "
    "is test. On sn8 every tile is test.")
DESCRIPTIONS = {
    AOI15: "EMSR517 AOI15 (grading v1, SRTM N50E007, no OSM: no buildings in infra)",
    SN8: "EMSR517 AOI15 inside the SN8 OSM window (real pre-flood footprints, "
         "tiles.min_osm_coverage=0.5)",
}
STORE_FILES = ("episodes.csv", "per_tile.csv", "summary.json", "summary.md", "gain_map.png")
CSV_FLOAT_FORMAT = "%.6g"
MAP_DPI = 150


@dataclass(frozen=True)
class Blocks:
    """The blocks of one store's kept tiles.

    Attributes:
        validation: Tile ids of the validation block (sorted by easting, then id).
        test: Tile ids of the test tiles (likewise).
        cut_easting_m: ``E`` of :data:`VALIDATION_RULE` (centre easting, metres), or None
            where every tile is test.
        damaged: Number of kept tiles with damage.
    """

    validation: tuple[str, ...]
    test: tuple[str, ...]
    cut_easting_m: float | None
    damaged: int

    def block_of(self) -> dict[str, str]:
        """``tile_id → block`` of every kept tile."""
        return {**dict.fromkeys(self.test, TEST), **dict.fromkeys(self.validation, VALIDATION)}

    def as_dict(self) -> dict[str, Any]:
        """The blocks for ``summary.json``."""
        return {VALIDATION: list(self.validation), TEST: list(self.test),
                "cut_easting_m": self.cut_easting_m, "tiles_with_damage": self.damaged}


def _kept_centres(index: pd.DataFrame, tile_size_m: float) -> pd.DataFrame:
    """The kept tiles (``split`` not ``excluded``) with ``easting_m``/``northing_m`` of their
    centres (from ``x_west`` and ``y_north``), ``has_damage``, sorted by easting then id."""
    for column in ("tile_id", "x_west", "y_north", "class", "damage_px"):
        if column not in index:
            raise ValueError(f"tile index: missing column {column!r}")
    kept = index if "split" not in index else index[index["split"].astype(str) != "excluded"]
    frame = pd.DataFrame({
        "tile_id": kept["tile_id"].astype(str).to_numpy(),
        "easting_m": kept["x_west"].to_numpy(np.float64) + tile_size_m / 2,
        "northing_m": kept["y_north"].to_numpy(np.float64) - tile_size_m / 2,
        "has_damage": ((kept["class"].astype(str) == "important")
                       | (kept["damage_px"].to_numpy(np.int64) > 0)).to_numpy(bool),
    })
    return frame.sort_values(["easting_m", "tile_id"], ignore_index=True, kind="stable")


def validation_block(index: pd.DataFrame, tile_size_m: float,
                     hold_out: Sequence[str] = ()) -> Blocks:
    """The blocks of :data:`VALIDATION_RULE` on a store's tile index.

    Args:
        index: The tile index (``tile_id``, ``x_west``, ``y_north`` in metres, ``class``,
            ``damage_px``, and ``split``, whose ``excluded`` tiles are left out).
        tile_size_m: Tile edge, metres (``grid.tile_size_m``).
        hold_out: Tile ids that are test whatever the rule says, and take no part in it (the
            tiles of ``sn8``).

    Returns:
        The blocks; every kept tile is test where no kept tile has damage.

    Raises:
        ValueError: If a column is missing.
    """
    kept = _kept_centres(index, tile_size_m)
    held = kept["tile_id"].isin(list(hold_out)).to_numpy()
    damaged = kept[kept["has_damage"].to_numpy() & ~held]
    if damaged.empty:
        return all_test(index, tile_size_m)
    take = math.ceil(len(damaged) / 3)
    cut = float(damaged["easting_m"].to_numpy()[len(damaged) - take])
    east = (kept["easting_m"].to_numpy() >= cut) & ~held
    return Blocks(validation=tuple(kept.loc[east, "tile_id"]),
                  test=tuple(kept.loc[~east, "tile_id"]), cut_easting_m=cut,
                  damaged=len(damaged))


def all_test(index: pd.DataFrame, tile_size_m: float) -> Blocks:
    """Every kept tile of the index in the test block (``sn8``)."""
    kept = _kept_centres(index, tile_size_m)
    return Blocks(validation=(), test=tuple(kept["tile_id"]), cut_easting_m=None,
                  damaged=int(kept["has_damage"].sum()))


def flown_tiles(blocks: Blocks, damage_px: Mapping[str, int], only: Sequence[str] | None,
                max_tiles: int | None) -> dict[str, list[str]]:
    """The tiles to fly per block: all, or those of ``only``, at most ``max_tiles`` per block
    (the most damaged first, then by id).

    Returns:
        ``{block: [tile_id, …]}`` in block order (east to west), empty blocks left out.
    """
    out: dict[str, list[str]] = {}
    for block, ids in ((VALIDATION, blocks.validation), (TEST, blocks.test)):
        chosen = [t for t in ids if only is None or t in set(only)]
        if max_tiles is not None:
            keep = set(sorted(chosen, key=lambda t: (-int(damage_px.get(t, 0)), t))[:max_tiles])
            chosen = [t for t in chosen if t in keep]
        if chosen:
            out[block] = chosen
    return out


@dataclass
class RealStore:
    """One real store, read and split into blocks.

    Attributes:
        name: ``aoi15`` or ``sn8``.
        folder: Its tile store folder (``…/data/tiles``).
        build: Its fingerprint record (:func:`floodrl.experiment.real_stores.fingerprint`).
        rebuilt: Whether it was built by this run.
        tiles: Every kept tile, by id.
        classes: ``tile_id → class``.
        index: The tile index (polygons, metres).
        blocks: Its blocks.
    """

    name: str
    folder: Path
    build: dict[str, Any]
    rebuilt: bool
    tiles: dict[str, Tile]
    classes: dict[str, str]
    index: gpd.GeoDataFrame
    blocks: Blocks


def _read_store(name: str, folder: Path, build: dict[str, Any], rebuilt: bool,
                params: Params, hold_out: Sequence[str] = ()) -> RealStore:
    target = read_target_store(folder, params)
    index = read_tile_index(folder / paths.TILE_INDEX.name)
    tile_size_m = params.grid.tile_size_m
    blocks = (validation_block(index, tile_size_m, hold_out) if name == AOI15
              else all_test(index, tile_size_m))
    tiles = {t.tile_id: t for t in [*target.train, *target.val, *target.test]}
    missing = sorted(set(blocks.validation + blocks.test) - set(tiles))
    if missing:
        raise ValueError(f"{folder}: index lists kept tile {missing[0]} that no store holds")
    return RealStore(name=name, folder=folder, build=build, rebuilt=rebuilt, tiles=tiles,
                     classes=target.classes, index=index, blocks=blocks)


def _fly(tiles: Sequence[Tile], methods: Mapping[str, Predictor | MethodFactory],
         params: Params, seeds: Sequence[int], classes: Mapping[str, str]) -> pd.DataFrame:
    """Every method on every tile and seed (the evaluate stage's environment settings)."""
    return run_episodes(tiles, dict(methods), seeds, fleet=params.fleet, sensor=params.sensor,
                        observation=params.observation, reward=params.reward,
                        spawn=params.spawn, spawn_mode=params.spawn.test,
                        tile_classes=classes,
                        deterministic=params.evaluate.deterministic).rows


def _trained_methods(params: Params, root: Path, tiles: Sequence[Tile],
                     prior: PriorModel | None, artifacts: BaselineArtifacts | None
                     ) -> dict[str, Predictor | MethodFactory]:
    """The agent, its clone (as the evaluate stage flies it), the Lawnmower and the baselines
    fitted on the training scenario, for ``tiles`` (already carrying the context prior)."""
    methods: dict[str, Predictor | MethodFactory] = {
        AGENT: agent_method(root / paths.MODEL, params, tiles, prior)}
    if ((params.train.imitation != "none" or params.policy.hint_logit)
            and (root / paths.CLONE).is_file()):
        methods[CLONE] = agent_method(root / paths.CLONE, params, tiles, prior)
    methods[LAWNMOWER] = lawnmower_factory(params, tiles[0].size_m[1])
    if artifacts is not None:
        methods.update(baseline_methods(artifacts, params))
    return methods


def _n_targets(tile: Tile, min_grade: int) -> int:
    return int(np.count_nonzero(tile.damage >= min_grade))


def _shown(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` where it lies inside it, else its name only."""
    try:
        return str(Path(path).resolve().relative_to(root.resolve()))
    except ValueError:
        return Path(path).name


def _store_report(store: RealStore, rows: pd.DataFrame, flown: Mapping[str, list[str]],
                  priors: Mapping[str, Mapping[str, Any]], prior_of: Mapping[str, str],
                  prior_sources: Mapping[str, str], context: Mapping[str, Any],
                  params: Params, root: Path) -> dict[str, Any]:
    """``summary.json`` of one store."""
    confidence = params.evaluate.confidence
    blocks = {block: block_summary(rows[rows["block"] == block], f"{store.name}/{block}",
                                   N_BOOT, BOOT_SEED, confidence)
              for block in BLOCKS if block in flown}
    return {
        **context,
        "store": store.name,
        "description": DESCRIPTIONS[store.name],
        "tile_store": _shown(store.folder, root),
        "store_hash": store.build["hash"],
        "store_rebuilt": store.rebuilt,
        "block_rule": VALIDATION_RULE if store.name == AOI15 else
        "every tile is test (no validation block on sn8).",
        "block_tiles": {VALIDATION: list(store.blocks.validation),
                        TEST: list(store.blocks.test)},
        "blocks_detail": store.blocks.as_dict(),
        "flown_tiles": {block: list(ids) for block, ids in flown.items()},
        "tiles_flown": sum(len(ids) for ids in flown.values()),
        "prior_of": dict(prior_of),
        "prior_sources": dict(prior_sources),
        "priors": {block: dict(scores) for block, scores in priors.items()},
        "bootstrap": {"n_boot": N_BOOT, "seed": BOOT_SEED, "confidence": confidence,
                      "interval": "percentile",
                      "resampled": "tiles within their tile class; episode seeds averaged "
                                   "per tile"},
        "blocks": blocks,
    }


def run_real_benchmark(raw_params: Mapping[str, Any], root: Path, data_dir: Path,
                       work_dir: Path, out_dir: Path, n_seeds: int | None = None,
                       tiles: Sequence[str] | None = None, max_tiles: int | None = None
                       ) -> dict[str, dict[str, Any]]:
    """Build the real stores, fly every method on their blocks, write ``out_dir/<store>/``.

    Args:
        raw_params: The ``params.yaml`` mapping the model was trained with (the stores'
            params are it with the overrides of :mod:`floodrl.experiment.real_stores`).
        root: Repository root of the trained model (``models/agent.zip``, ``models/prior.skops``,
            ``models/baselines`` or its training tiles, ``reports/train/metrics.json``).
        data_dir: The shared real files (``../shared/data``).
        work_dir: Where the stores are built and kept (``data/real``).
        out_dir: Output folder (``reports/real``): one folder per store.
        n_seeds: Episodes per tile and method (default ``evaluate.n_seeds``).
        tiles: Fly only these tile ids (any store; default all).
        max_tiles: Fly at most this many tiles per block and store (the most damaged first).

    Returns:
        ``{store: summary}`` (what each ``summary.json`` holds; fractions).

    Raises:
        RealDataMissing: If the real data folder or a file of it is absent (skip).
        ConfigError, ValueError: On bad params or arguments (naming them).
        ModelFileError: If the model is missing, corrupt or made for another environment.
        TileSetError, SourceError, OSError: As the data stages and the stores raise them.
    """
    started = time.perf_counter()
    params = params_from_dict(dict(raw_params))
    if n_seeds is not None:
        if n_seeds < 1:
            raise ValueError(f"--n-seeds: must be ≥ 1, got {n_seeds}")
        params = dataclasses.replace(
            params, evaluate=dataclasses.replace(params.evaluate, n_seeds=n_seeds))
    if max_tiles is not None and max_tiles < 1:
        raise ValueError(f"--max-tiles: must be ≥ 1, got {max_tiles}")
    inputs = real_inputs(data_dir)
    root = Path(root).resolve()
    if not (root / paths.MODEL).is_file():
        raise ModelFileError(f"{root / paths.MODEL}: model file not found (train first: "
                             "`make repro`, or point --root at a trained repository)")
    sn8 = _read_store(SN8, *ensure_store(work_dir, SN8, raw_params, inputs), params)
    stores = {AOI15: _read_store(AOI15, *ensure_store(work_dir, AOI15, raw_params, inputs),
                                 params, hold_out=sn8.blocks.test), SN8: sn8}
    if tiles is not None:
        known = set().union(*(s.tiles for s in stores.values()))
        unknown = sorted(set(tiles) - known)
        if unknown:
            raise ValueError(f"--tiles: no kept tile {unknown[0]!r} in the real stores")
    seeds = [params.evaluate.seed + k for k in range(params.evaluate.n_seeds)]
    min_grade = params.reward.target_min_grade

    # The real prior: fitted on the whole validation block of aoi15, fixed before any flight.
    aoi15 = stores[AOI15]
    real_prior = fit_prior(params, [aoi15.tiles[t] for t in aoi15.blocks.validation], [])
    train_prior = saved_prior(root)
    artifacts: BaselineArtifacts | None = None
    baselines_source = "none"
    if params.baselines.methods:
        artifacts, baselines_source = training_baselines(params, root, train_prior)
        if artifacts.prior is not None and train_prior is None:
            train_prior = artifacts.prior
    prior_sources = {"training_prior": "training scenario, " + (
                         str(paths.PRIOR) if (root / paths.PRIOR).is_file() else baselines_source),
                     "real_prior": f"real: the {len(aoi15.blocks.validation)} tiles of the "
                                   "aoi15 validation block"}
    # The report names paths relative to the repository (no machine path in a result file).
    context = {"model": str(paths.MODEL), "root": ".",
               "agent_label": method_labels(root / paths.TRAIN_METRICS)[AGENT],
               "n_seeds": len(seeds), "seeds": seeds, "baselines": baselines_source}

    reports: dict[str, dict[str, Any]] = {}
    outputs: dict[str, dict[str, Any]] = {}
    for name, store in stores.items():
        damage_px = store.index.set_index(store.index["tile_id"].astype(str))["damage_px"]
        flown = flown_tiles(store.blocks, damage_px.to_dict(), tiles, max_tiles)
        if not flown:
            log.warning("real store %s: no tile to fly (--tiles/--max-tiles); left out", name)
            continue
        block_of = {t: b for b, ids in flown.items() for t in ids}
        order = [store.tiles[t] for ids in flown.values() for t in ids]
        shown = context_tiles(order, params.observation, root / paths.PRIOR, train_prior)
        methods = _trained_methods(params, root, shown, train_prior, artifacts)
        prior_of = {m: "training scenario" for m in methods if m in (PRIOR_LAWNMOWER, GREEDY)}
        if uses_context(params.observation):  # the context channels show the prior
            prior_of.update({m: "training scenario" for m in (AGENT, CLONE) if m in methods})
        log.info("real store %s: %d tiles × %d seeds × %d methods", name, len(order),
                 len(seeds), len(methods) + len(REAL_PRIOR_METHODS))
        rows = _fly(shown, methods, params, seeds, store.classes)
        refit = baseline_methods(BaselineArtifacts(prior=real_prior), params,
                                 methods=list(REAL_PRIOR_METHODS))
        renamed = {f"{m}{REAL_PRIOR_SUFFIX}": f for m, f in refit.items()}
        prior_of.update(dict.fromkeys(renamed, "real validation block (aoi15)"))
        # The planners read a tile's own prior map: these tiles carry the real one.
        rows = pd.concat([rows, _fly(attach_prior(order, real_prior), renamed, params, seeds,
                                     store.classes)], ignore_index=True)
        rows.insert(1, "block", rows["tile_id"].map(block_of))
        priors: dict[str, dict[str, Any]] = {}
        for block, ids in flown.items():
            block_tiles = [store.tiles[t] for t in ids]
            priors[block] = {"real_prior": evaluate_prior(real_prior, block_tiles)}
            if train_prior is not None:
                priors[block] = {"training_prior": evaluate_prior(train_prior, block_tiles),
                                 **priors[block]}
        report = _store_report(store, rows, flown, priors, prior_of, prior_sources, context,
                               params, root)
        seen = sorted(set(block_of) & set(aoi15.blocks.validation)) if name != AOI15 else []
        report["real_prior_fitted_on"] = seen
        report["cautions"] = [
            f"{GREEDY}{REAL_PRIOR_SUFFIX} is in-sample on the validation block (its prior "
            "was fitted there); only its test rows are out of sample"] if name == AOI15 else []
        if seen:
            report["cautions"].append(
                f"the real prior was fitted on the aoi15 validation block, which holds "
                f"{len(seen)} of these tiles ({', '.join(seen)}; without OSM there): "
                f"{GREEDY}{REAL_PRIOR_SUFFIX} is in-sample on them")
        centres = pd.DataFrame({
            "tile_id": store.index["tile_id"].astype(str),
            "easting_m": store.index["x_west"].astype(float) + params.grid.tile_size_m / 2,
            "northing_m": store.index["y_north"].astype(float) - params.grid.tile_size_m / 2,
        }).set_index("tile_id")
        n_targets = {t: _n_targets(store.tiles[t], min_grade) for t in block_of}
        outputs[name] = {"rows": rows, "per_tile": per_tile_table(rows, n_targets, centres),
                         "map": gain_map(store.index, tile_gains(rows), store.blocks.validation,
                                         store.blocks.test,
                                         f"{context['agent_label']} − Lawnmower discovery on "
                                         f"real {name} ({len(seeds)} seeds per tile)")}
        reports[name] = report
    if not reports:
        raise ValueError("--tiles/--max-tiles: no tile to fly in any real store")
    out_dir = Path(out_dir).resolve()
    with staged_outputs(out_dir, [Path(name) for name in reports]) as out:
        for name, report in reports.items():
            folder = out[Path(name)]
            folder.mkdir()
            report["wall_s"] = round(time.perf_counter() - started, 1)
            write_csv_atomic(outputs[name]["rows"], folder / STORE_FILES[0],
                             float_format=CSV_FLOAT_FORMAT)
            write_csv_atomic(outputs[name]["per_tile"], folder / STORE_FILES[1])
            write_json_atomic(folder / STORE_FILES[2], report, default=float)
            write_text_atomic(folder / STORE_FILES[3], store_markdown(report))
            save_figure(outputs[name]["map"], folder / STORE_FILES[4], MAP_DPI)
    log.info("real benchmark: %s in %.0f s", ", ".join(reports), time.perf_counter() - started)
    return reports
