"""World statistics of the scenario under ``--root`` beside the real event's (EMSR517 AOI15).

Run after ``fetch`` → ``vectors`` → ``tiles``::

    python -m pipeline.world_stats [--params params.yaml] [--root .] [--shared ../shared/data]

Writes ``reports/world_stats.json`` and ``reports/world_stats.md``: the flooded share of the
AOI, points in the flood, the grade mix, the buildings touching the flood, the damage rates of
flooded and dry buildings and the targets share; the clustering statistic ``S_R`` (does a
building's damage predict its neighbours' within R = 50, 100, 200, 400 m beyond what the flood
explains?) against its stratified-permutation null (``--permutations`` per radius, seeded);
the in-world ROC-AUC of the damage prior (``models/prior.skops``, when the train stage wrote it)
and of the flood-extent rule on the validation and test tiles; where damage lies within tiles
(quadrants, inner 50 % square, border band); and the tile counts per split. The real columns
need the real files (``--shared``); without them they are left out with a note. The real
prior figures are quoted from ``../shared/data/SOURCES.md`` (no real tile store is at hand).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from sklearn.metrics import roc_auc_score

from floodrl import paths
from floodrl.cli import USER_ERRORS
from floodrl.config import Grid, Params, load_params
from floodrl.experiment.prior_channels import saved_prior
from floodrl.experiment.prior_model import evaluate_prior
from floodrl.geo.clustering import N_PERMUTATIONS
from floodrl.geo.tiles import read_tiles
from floodrl.geo.world_stats import (
    GRADE_NAMES,
    QUADRANTS,
    REAL_EMS,
    damage_position,
    real_aoi15_damage,
    real_aoi15_stats,
    scenario_stats,
)
from floodrl.io import write_json_atomic, write_text_atomic
from floodrl.tile import Tile

WORLD_STATS = Path("reports/world_stats.json")
WORLD_STATS_MD = Path("reports/world_stats.md")
REAL_EVENT_NOTE = ("real: EMSR517 AOI15 v1 (flood, points, grades over the AOI; building rates "
                   "over the SpaceNet 8 OSM window, 759 real footprints)")
PRIOR_SPLITS = ("val", "test")
# ROC-AUC on the AOI pixels of AOI15 v1's 33 tiles with damage (``local`` scenario, no OSM),
# quoted from ../shared/data/SOURCES.md ("What predicts the real damage ..."): no real tile
# store is at hand to compute them here.
REAL_AUC_QUOTED = {
    "flood_rule_distance": 0.915,  # minus the distance to the EMS flood extent (0 inside)
    "flood_rule_inside": 0.883,  # inside / outside the extent
    "prior_without_flood_val": 0.849,  # a prior fitted on real tiles without the flood extent
    "prior_without_flood_test": 0.810,
}
REAL_AUC_SOURCE = "quoted from ../shared/data/SOURCES.md"


def _pct(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{100 * float(value):.1f} %"


def _num(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:,.1f}" if isinstance(value, float) else f"{value:,}"


def _pct_ci(value: Any, ci: Any) -> str:
    if ci is None or value is None or (isinstance(value, float) and math.isnan(value)):
        return _pct(value)
    return f"{_pct(value)} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def markdown(report: dict[str, Any]) -> str:
    """The report as markdown tables (world vs real)."""
    world, real = report["world"], report.get("real")
    we = world["event"]
    re_ = real["event"] if real else {}
    rw = real["window"] if real else {}
    wc = world.get("clustering") or {}
    rc = (real or {}).get("clustering") or {}
    lines = ["# World statistics vs the real event", "",
             f"Scenario `{world['scenario']}` of the repository's params.yaml; "
             f"{REAL_EVENT_NOTE}.", "",
             "| figure | world | real AOI15 | real SN8 window |", "|---|---|---|---|"]
    rows: list[tuple[str, str, Any, Any, Any]] = [
        ("AOI, km²", "num", we["aoi_km2"], re_.get("aoi_km2"), rw.get("aoi_km2")),
        ("flooded share of the AOI", "pct", we["flood_share"], re_.get("flood_share"),
         rw.get("flood_share")),
        ("damage points", "num", we["n_points"], re_.get("n_points"), rw.get("n_points")),
        ("points inside the flood extent", "pct", we["points_in_flood"],
         re_.get("points_in_flood"), rw.get("points_in_flood")),
        *[(f"grade: {name.replace('_', ' ')}", "pct", we["grade_mix"][name],
           re_.get("grade_mix", {}).get(name), rw.get("grade_mix", {}).get(name))
          for name in GRADE_NAMES],
        ("buildings", "num", we["n_buildings"], None, rw.get("n_buildings")),
        ("buildings touching the flood", "pct", we["touch_share"], None, rw.get("touch_share")),
        ("damage rate of flooded buildings", "pct", we["damage_rate_flooded"], None,
         rw.get("damage_rate_flooded")),
        ("damage rate of dry buildings", "pct", we["damage_rate_dry"], None,
         rw.get("damage_rate_dry")),
        ("buildings that are targets", "pct", we["targets_share"], None, rw.get("targets_share")),
        ("OSM footprints (clustering; damaged = a point within 10 m)", "num",
         wc.get("n_buildings"), None, rc.get("n_buildings")),
        ("footprints damaged (a point within 10 m)", "pct", _share(wc, "n_damaged"), None,
         _share(rc, "n_damaged")),
        ("damage rate of flooded footprints (point within 10 m)", "pct",
         wc.get("damage_rate_flooded"), None, rc.get("damage_rate_flooded")),
        ("damage rate of dry footprints (point within 10 m)", "pct", wc.get("damage_rate_dry"),
         None, rc.get("damage_rate_dry")),
    ]
    for label, kind, *values in rows:
        fmt = _pct if kind == "pct" else _num
        lines.append(f"| {label} | " + " | ".join(fmt(v) for v in values) + " |")
    lines += _clustering_lines(world, real)
    lines += _prior_lines(world)
    lines += ["", "## Where damage lies within tiles (share of damage pixels)", "",
              "Uniform placement gives 25 % per quadrant, 25 % in the inner 50 % square and "
              "36 % in the outer 10 % band; [95 % interval, bootstrap over tiles].", "",
              "| figure | world | real AOI15 |", "|---|---|---|"]
    wp = world["position"]
    rp = real["position"] if real else {}
    for label, key in [("tiles with damage", "tiles"), ("damage pixels", "damage_px")]:
        lines.append(f"| {label} | {_num(wp[key])} | {_num(rp.get(key))} |")
    wci, rci = wp["ci95"], rp.get("ci95", {})
    for q in QUADRANTS:
        lines.append(f"| quadrant {q} | {_pct_ci(wp['quadrants'][q], wci.get(q))} | "
                     f"{_pct_ci(rp.get('quadrants', {}).get(q), rci.get(q))} |")
    for label, key in [("inner 50 % square", "centre"), ("ring around it", "ring"),
                       ("outer 10 % band", "border"),
                       ("inner square, mean over tiles", "centre_tile_mean")]:
        lines.append(f"| {label} | {_pct_ci(wp[key], wci.get(key))} | "
                     f"{_pct_ci(rp.get(key), rci.get(key))} |")
    lines.append(f"| 4 × 4 cells, max / mean | {wp['cells_max_over_mean']:.2f} | "
                 f"{_num(rp.get('cells_max_over_mean'))} |")
    lines += ["", "## Tiles", "", "| split | tiles | with damage | important | empty |",
              "|---|---|---|---|---|"]
    for split, counts in world["tiles"].items():
        lines.append(f"| {split} | {counts['tiles']} | {counts['with_damage']} | "
                     f"{counts['important']} | {counts['empty']} |")
    if real is None:
        lines += ["", f"Real columns left out: {report['real_note']}"]
    return "\n".join(lines) + "\n"


def _share(clustering: dict[str, Any], key: str) -> float | None:
    """``clustering[key]`` over its buildings, or None without the statistic."""
    if not clustering or not clustering.get("n_buildings"):
        return None
    return float(clustering[key]) / float(clustering["n_buildings"])


def _excess_cell(row: dict[str, Any] | None) -> str:
    if row is None or row.get("excess") is None or math.isnan(float(row["excess"])):
        return "–"
    z = row.get("z")
    z_text = "–" if z is None or math.isnan(float(z)) else f"{float(z):+.1f}"
    return f"{float(row['excess']):+.3f} ({z_text})"


def _null_cell(row: dict[str, Any] | None) -> str:
    if row is None or row.get("null_mean") is None or math.isnan(float(row["null_mean"])):
        return "–"
    return (f"{float(row['observed']):+.3f} vs {float(row['null_mean']):+.3f} "
            f"[{float(row['null_low']):+.3f}, {float(row['null_high']):+.3f}]")


def _clustering_lines(world: dict[str, Any], real: dict[str, Any] | None) -> list[str]:
    """The clustering section: ``S_R`` and its excess over the null, world beside real."""
    wc = world.get("clustering")
    rc = (real or {}).get("clustering")
    lines = ["", "## Clustering of damage beyond the flood (S_R against its stratified null)", "",
             "Per building footprint, r_R = share of damaged buildings among the other buildings "
             "whose centroid lies within R m; S_R = mean r_R of the damaged − mean r_R of the "
             "undamaged. The null permutes the damage labels within strata (flooded × signed "
             "distance of the centroid to the flood edge, bins at −60, −20, 0, 20, 60, 150 m). "
             "Positive excess: damage clusters beyond what the flood explains. "
             "[95 % of the null]; z = excess / null sd.", ""]
    some = wc or rc
    if some:
        lines.append(f"{some['n_permutations']} permutations per radius, seed {some['seed']}.")
        lines.append("")
    lines += ["| R | world: S_R vs null | world: excess (z) | real SN8: S_R vs null | "
              "real SN8: excess (z) |", "|---|---|---|---|---|"]
    by_world = {float(r["radius_m"]): r for r in (wc or {}).get("radii", [])}
    by_real = {float(r["radius_m"]): r for r in (rc or {}).get("radii", [])}
    for radius in sorted(set(by_world) | set(by_real)):
        w, r = by_world.get(radius), by_real.get(radius)
        lines.append(f"| {radius:g} m | {_null_cell(w)} | {_excess_cell(w)} | {_null_cell(r)} | "
                     f"{_excess_cell(r)} |")
    if wc is None:
        lines += ["", f"World statistic left out: {world.get('clustering_note', 'not computed')}"]
    return lines


def _auc(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{float(value):.3f}"


def _prior_lines(world: dict[str, Any]) -> list[str]:
    """The ROC-AUC section: the world's prior and flood rule beside the quoted real figures."""
    prior = world.get("prior")
    rule = world.get("flood_rule") or {}
    lines = ["", "## Damage ranking: ROC-AUC over AOI pixels", "",
             f"Real column {REAL_AUC_SOURCE} (AOI15 v1, the AOI pixels of its 33 tiles with "
             "damage).", "",
             "| figure | world val | world test | real AOI15 |", "|---|---|---|---|"]

    def row(label: str, values: list[Any], real_value: Any = None) -> None:
        lines.append(f"| {label} | " + " | ".join(_auc(v) for v in values) +
                     f" | {_auc(real_value)} |")

    if prior is not None:
        row("prior, every tile", [prior[s]["roc_auc"] for s in PRIOR_SPLITS])
        row("prior, every tile, building pixels",
            [prior[s]["roc_auc_buildings"] for s in PRIOR_SPLITS])
        row("prior, tiles with damage", [prior[s]["roc_auc_damaged_tiles"] for s in PRIOR_SPLITS])
    row("flood rule, minus distance to the extent, tiles with damage",
        [rule.get(s, {}).get("roc_auc_distance") for s in PRIOR_SPLITS],
        REAL_AUC_QUOTED["flood_rule_distance"])
    row("flood rule, inside / outside the extent, tiles with damage",
        [rule.get(s, {}).get("roc_auc_inside") for s in PRIOR_SPLITS],
        REAL_AUC_QUOTED["flood_rule_inside"])
    lines.append(f"| real prior fitted without the flood extent (val / test) | – | – | "
                 f"{REAL_AUC_QUOTED['prior_without_flood_val']:.3f} / "
                 f"{REAL_AUC_QUOTED['prior_without_flood_test']:.3f} |")
    if prior is None:
        lines += ["", f"World prior left out: {world.get('prior_note', 'not computed')}"]
    return lines


def flood_rule_auc(tiles: list[Tile], min_grade: int = 1) -> dict[str, Any]:
    """ROC-AUC of the flood-extent rule over the AOI pixels of the tiles holding damage.

    The rule scores a pixel by minus its distance to the tile's flood layer (0 inside; metres,
    within the tile) and, coarser, by inside / outside; no parameter is fitted.

    Args:
        tiles: Tiles of one split.
        min_grade: Lowest damage grade counted as damaged.

    Returns:
        ``roc_auc_distance``, ``roc_auc_inside`` (NaN where one class is absent), ``n_tiles``
        (tiles with damage), ``n_pixels``, ``n_damaged``.
    """
    ys: list[NDArray[np.bool_]] = []
    ds: list[NDArray[np.float64]] = []
    used = 0
    for tile in tiles:
        damaged = tile.damage >= min_grade
        if not damaged.any():
            continue
        used += 1
        inside = tile.aoi > 0
        flood = tile.flood > 0
        if flood.any():
            distance = ndimage.distance_transform_edt(~flood) * tile.resolution_m
        else:
            distance = np.full(flood.shape, np.inf)
        ys.append(damaged[inside])
        ds.append(np.asarray(distance, dtype=np.float64)[inside])
    y = np.concatenate(ys) if ys else np.zeros(0, bool)
    d = np.concatenate(ds) if ds else np.zeros(0)
    nan = float("nan")
    both = y.size > 0 and y.any() and not y.all()
    finite = np.where(np.isfinite(d), d, np.nanmax(d[np.isfinite(d)], initial=0.0) + 1.0)
    return {
        "roc_auc_distance": float(roc_auc_score(y, -finite)) if both else nan,
        "roc_auc_inside": float(roc_auc_score(y, (d == 0).astype(np.float64))) if both else nan,
        "n_tiles": used, "n_pixels": int(y.size), "n_damaged": int(y.sum()),
    }


def split_rankings(root: Path, grid: Grid, min_grade: int = 1) -> dict[str, Any]:
    """The flood rule's and the saved prior's ROC-AUC on the validation and test tiles.

    Args:
        root: Repository root (``data/tiles/{val,test}.zarr``, ``models/prior.skops``).
        grid: The grid the tiles were cut on.
        min_grade: Lowest damage grade counted as damaged by the flood rule (the prior uses
            its own).

    Returns:
        ``flood_rule`` per split (:func:`flood_rule_auc`); ``prior`` per split
        (:func:`floodrl.experiment.prior_model.evaluate_prior`, plus ``roc_auc_damaged_tiles``
        over the tiles with damage and ``n_tiles``), or None with ``prior_note`` where the
        train stage has not written the prior.

    Raises:
        TileSetError: If a split store is missing or unreadable.
        ValueError: If the prior file is corrupt or holds untrusted types.
    """
    model = saved_prior(root)
    out: dict[str, Any] = {"flood_rule": {}, "prior": {} if model is not None else None}
    for split in PRIOR_SPLITS:
        tiles = read_tiles(root / paths.tile_store(split), grid.tile_px, grid.resolution_m)
        out["flood_rule"][split] = flood_rule_auc(tiles, min_grade)
        if model is not None:
            metrics = dict(evaluate_prior(model, tiles))
            damaged = [t for t in tiles if (t.damage >= model.min_grade).any()]
            metrics["roc_auc_damaged_tiles"] = (evaluate_prior(model, damaged)["roc_auc"]
                                                if damaged else float("nan"))
            metrics["n_tiles"] = len(tiles)
            out["prior"][split] = metrics
    if model is None:
        out["prior_note"] = f"{root / paths.PRIOR} not found (run the train stage)"
    return out


def run(params: Params, root: Path, shared: Path, n_permutations: int = N_PERMUTATIONS,
        seed: int = 0) -> dict[str, Any]:
    """Compute the report and write it under ``root``.

    Args:
        params: The run's parameters (grid, tiles, fusion, reward.target_min_grade).
        root: Repository root of the pipeline run.
        shared: Folder of the real files (``../shared/data``); real columns left out without.
        n_permutations: Permutations of the clustering statistic's null per radius (0 leaves
            the statistic out).
        seed: Seed of the permutations.
    """
    crs = params.grid.crs
    world = scenario_stats(root, crs, n_permutations, seed)
    world.update(split_rankings(root, params.grid, params.reward.target_min_grade))
    report: dict[str, Any] = {"world": world,
                              "real_auc_quoted": {**REAL_AUC_QUOTED, "source": REAL_AUC_SOURCE}}
    if (shared / REAL_EMS).exists():
        real = real_aoi15_stats(shared, crs, n_permutations, seed)
        damage = real_aoi15_damage(shared, params.grid, params.tiles, params.fusion)
        real["position"] = damage_position([damage]).as_dict()
        real["kept_tiles"] = int(len(damage))
        real["tiles_with_damage"] = int(np.count_nonzero(damage.reshape(len(damage), -1).any(1)))
        report["real"] = real
    else:
        report["real"] = None
        report["real_note"] = f"{shared / REAL_EMS} not found"
    write_json_atomic(root / WORLD_STATS, report, default=float, nan_as_null=True)
    write_text_atomic(root / WORLD_STATS_MD, markdown(report))
    return report


def main(argv: list[str] | None = None) -> int:
    """Parse ``--params``/``--root``/``--shared``/``--permutations``/``--seed`` and write the
    report; 1 on a user error."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."))
    parser.add_argument("--shared", type=Path, default=None,
                        help="folder of the real files (default: <root>/../shared/data)")
    parser.add_argument("--permutations", type=int, default=N_PERMUTATIONS,
                        help="permutations of the clustering null per radius (0: leave it out)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the permutations")
    args = parser.parse_args(argv)
    if args.permutations < 0:
        parser.error(f"--permutations: must be >= 0, got {args.permutations}")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    root = args.root.resolve()
    shared = args.shared if args.shared is not None else root / ".." / "shared" / "data"
    try:
        params = load_params(args.params if args.params.is_absolute() else root / args.params)
        report = run(params, root, shared, args.permutations, args.seed)
    except USER_ERRORS as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
