"""Evidence over training seeds and tiles: the study of ``reports/study/``.

A *run* is one training seed's pipeline output: its episodes table
(``reports/eval/episodes.csv``: every method flies the same ``(tile, episode seed)`` episodes),
its training summary (``reports/train/metrics.json``) and, when known, its ``params.yaml``. Runs
come from plain folders (:func:`read_run_dir`) or from the Git refs DVC keeps for finished
experiments (:func:`read_dvc_experiments`). The step-0 behaviour clone enters as one more method,
``clone``, in a run's episodes table; runs without it simply give no ``agent-clone`` comparison.

Scores
    For a method, a metric, a run ``r`` and a test tile ``t`` the *cell score* ``X[r, t]`` is the
    mean over that run's episodes on ``t``. Discovery exists only on tiles with targets (NaN
    elsewhere, as the evaluate stage writes it), so its cells cover those tiles only.

Paired differences
    ``D[r, t]`` is the mean over episode seeds of ``agent − other`` on the ``(run, tile, episode
    seed)`` keys both methods flew: spawn-to-spawn and tile-to-tile variance cancel.

Bootstrap
    Runs and tiles are *crossed* factors (every run flies every tile), so a resample draws
    ``R`` runs with replacement and, within each tile class (``important``/``empty``/…, the
    strata the test split is built from), as many tiles as the class holds, with replacement;
    the statistic is taken over the cells weighted by ``(times run drawn) × (times tile
    drawn)`` (Owen's pigeonhole bootstrap, 2007). The same runs are drawn for both sides of a
    comparison, so the agent of run ``r`` stays paired with its own clone. Episode seeds are not
    resampled: each cell mean carries their noise already, and resampling the lower level of a
    nested design as well would count its variance twice. Intervals are percentile intervals.
    Unlike rliable's task-stratified bootstrap, which redraws runs per task independently, the
    run draw is shared by all tiles: a training seed that is good on one tile tends to be good
    on all, and that correlation is part of the uncertainty of the mean.

IQM
    rliable's interquartile mean (``scipy.stats.trim_mean(x, 0.25)`` over the pooled run × tile
    cells: the ``⌊n/4⌋`` lowest and highest of ``n`` dropped); in a resample the cells carry
    integer weights and the trimmed mean is taken over that multiset.

Probability of improvement
    rliable's definition (Agarwal et al., NeurIPS 2021):
    ``P(X > Y) = 1/T Σ_t 1/(R_x R_y) Σ_i Σ_j S(x_it, y_jt)`` with ``S = 1`` if ``x`` is better,
    ``1/2`` on a tie and ``0`` else (per tile the Mann–Whitney ``U / (R_x R_y)``); for
    ``crash_rate`` and ``shield_rate`` *better* is *lower*.

Every resample is drawn from ``numpy.random.default_rng(seed)`` afresh for each statistic, so
results are deterministic given the seed and statistics on the same cells share their resamples.
"""

from __future__ import annotations

import io
import json
import logging
import math
import re
import subprocess
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from matplotlib.figure import Figure
from numpy.typing import NDArray

from floodrl import paths
from floodrl.experiment.stats import mean_ci
from floodrl.io import atomic_dir, write_csv_atomic, write_json_atomic, write_text_atomic

log = logging.getLogger(__name__)

AGENT = "agent"
CLONE = "clone"  # the agent at step 0 (the behaviour clone before RL), flown by evaluate
GREEDY = "greedy_planner"
LAWNMOWER = "lawnmower"
PAIRS = ((AGENT, GREEDY), (AGENT, LAWNMOWER), (AGENT, CLONE))


def pairs_of(subject: str = AGENT) -> tuple[tuple[str, str], ...]:
    """The comparisons of a study of method ``subject`` (:data:`PAIRS` for the agent)."""
    return tuple((subject, other) for _, other in PAIRS)

METRICS = ("discovery", "coverage", "crash_rate", "shield_rate")
LOWER_IS_BETTER = frozenset({"crash_rate", "shield_rate"})
N_BOOT = 10_000
BOOT_SEED = 0
CONFIDENCE = 0.95
KEYS = ("run", "tile_id", "seed")
# Finished experiments: refs/exps/<baseline sha[:2]>/<baseline sha[2:]>/<name> (DVC 3.x).
_EXP_REF = re.compile(r"^refs/exps/([0-9a-f]{2})/([0-9a-f]{38})/([^/]+)$")
_CELLS_PER_CHUNK = 65_536  # resamples × cells per block of the bootstrap (fits the CPU cache)


@dataclass(frozen=True)
class Run:
    """One training run's outputs.

    Attributes:
        name: Unique label (a DVC experiment name or the folder's name).
        source: Where it was read (a folder, or ``<ref>@<sha>``).
        episodes: The run's episodes table (columns of ``reports/eval/episodes.csv``).
        train_metrics: ``reports/train/metrics.json`` (``best_step`` …), if present.
        params: The run's ``params.yaml``, if present.
    """

    name: str
    source: str
    episodes: pd.DataFrame
    train_metrics: Mapping[str, Any] | None = None
    params: Mapping[str, Any] | None = None

    @property
    def train_seed(self) -> int | None:
        """``train.seed`` of the run's params, if known."""
        seed = ((self.params or {}).get("train") or {}).get("seed")
        return None if seed is None else int(seed)


# --------------------------------------------------------------------------- reading runs


def _read_episodes(data: str | bytes | Path, where: str) -> pd.DataFrame:
    try:
        frame = pd.read_csv(io.BytesIO(data) if isinstance(data, bytes) else data)
    except pd.errors.EmptyDataError:
        raise ValueError(f"{where}: empty episodes table") from None
    if frame.empty:
        raise ValueError(f"{where}: no episodes in the table")
    return frame


def read_run_dir(path: Path, name: str | None = None) -> Run:
    """One run from a folder holding ``reports/eval/episodes.csv`` (a repository root or a copy
    of its reports), with ``reports/train/metrics.json`` and ``params.yaml`` when present.

    Raises:
        FileNotFoundError: If the folder or its episodes table is missing.
        ValueError: If the table is empty.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"--runs: no folder {path}")
    table = path / paths.EPISODES
    if not table.is_file():
        raise FileNotFoundError(f"--runs: {path} holds no {paths.EPISODES.as_posix()}")
    metrics_file = path / paths.TRAIN_METRICS
    params_file = path / "params.yaml"
    train_metrics = json.loads(metrics_file.read_text()) if metrics_file.is_file() else None
    if train_metrics is None:
        log.warning("%s: no %s", path, paths.TRAIN_METRICS.as_posix())
    params = yaml.safe_load(params_file.read_text()) if params_file.is_file() else None
    return Run(name=name or path.resolve().name, source=str(path),
               episodes=_read_episodes(table, str(table)), train_metrics=train_metrics,
               params=params)


def _git(root: Path, *args: str) -> subprocess.CompletedProcess[bytes]:
    try:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, check=False)
    except FileNotFoundError:
        raise RuntimeError("--dvc-exps: git is not installed") from None


def _git_file(root: Path, rev: str, path: Path) -> bytes | None:
    done = _git(root, "cat-file", "blob", f"{rev}:{path.as_posix()}")
    return done.stdout if done.returncode == 0 else None


def experiment_refs(root: Path) -> list[tuple[str, str, str, str]]:
    """Every finished DVC experiment of the repository at ``root``.

    DVC 3 commits an experiment's Git-tracked results (the ``cache: false`` outputs among them)
    on top of its baseline and keeps the commit under
    ``refs/exps/<baseline[:2]>/<baseline[2:]>/<name>``; queued and failed ones live under
    ``refs/exps/celery/…`` and are skipped.

    Returns:
        ``(name, ref, commit, baseline)`` per experiment, sorted by name.

    Raises:
        ValueError: If ``root`` is not a Git repository.
    """
    done = _git(root, "for-each-ref", "--format=%(objectname) %(refname)", "refs/exps")
    if done.returncode != 0:
        raise ValueError(f"--dvc-exps: {root} is not a Git repository "
                         f"({done.stderr.decode().strip()})")
    found = []
    for line in done.stdout.decode().splitlines():
        sha, _, ref = line.partition(" ")
        match = _EXP_REF.match(ref)
        if match:
            found.append((match.group(3), ref, sha, match.group(1) + match.group(2)))
    return sorted(found)


def read_dvc_experiments(root: Path, names: Sequence[str] = (),
                         baseline: str | None = None) -> list[Run]:
    """Runs from the finished DVC experiments of the repository at ``root``.

    Args:
        root: The repository.
        names: Experiments to read (names, refs or commit prefixes); all when empty.
        baseline: Only experiments of this baseline commit (any revision Git resolves).

    Returns:
        The runs, ordered by ``train.seed`` (then name).

    Raises:
        ValueError: If no experiment matches, a name matches none, the experiments come from
            several baselines and none was chosen, or an experiment lacks its episodes table.
    """
    refs = experiment_refs(root)
    if baseline is not None:
        done = _git(root, "rev-parse", "--verify", f"{baseline}^{{commit}}")
        if done.returncode != 0:
            raise ValueError(f"--baseline: no commit {baseline!r} in {root}")
        base_sha = done.stdout.decode().strip()
        refs = [r for r in refs if r[3] == base_sha]
    if names:
        chosen: list[tuple[str, str, str, str]] = []
        for want in names:
            hits = [r for r in refs if want in (r[0], r[1]) or r[2].startswith(want.lower())]
            if not hits:
                raise ValueError(f"--dvc-exps: no finished experiment {want!r} in {root}")
            chosen.extend(h for h in hits if h not in chosen)
        refs = chosen
    if not refs:
        raise ValueError(f"--dvc-exps: no finished DVC experiment in {root}"
                         + (f" on baseline {baseline}" if baseline else "")
                         + " (run `dvc exp run --queue -S train.seed=K` and `dvc queue start`)")
    baselines = sorted({r[3] for r in refs})
    if len(baselines) > 1:
        raise ValueError(f"--dvc-exps: experiments of {len(baselines)} baselines "
                         f"({', '.join(b[:7] for b in baselines)}); choose one with --baseline "
                         "or name the experiments")
    runs = []
    for name, ref, sha, _ in refs:
        table = _git_file(root, sha, paths.EPISODES)
        if table is None:
            raise ValueError(f"--dvc-exps: experiment {name} ({sha[:7]}) has no "
                             f"{paths.EPISODES.as_posix()}")
        metrics = _git_file(root, sha, paths.TRAIN_METRICS)
        params = _git_file(root, sha, Path("params.yaml"))
        runs.append(Run(name=name, source=f"{ref}@{sha[:7]}",
                        episodes=_read_episodes(table, f"experiment {name}"),
                        train_metrics=json.loads(metrics) if metrics else None,
                        params=yaml.safe_load(params) if params else None))
    return sorted(runs, key=lambda r: (r.train_seed is None, r.train_seed or 0, r.name))


def pool_runs(runs: Sequence[Run], subject: str = AGENT) -> pd.DataFrame:
    """The runs' episodes in one table with a ``run`` column, checked for pairing.

    Rows are sorted by method, tile and seed within each run (runs keep their order), so no
    result depends on the order of a table's rows. ``crash_rate`` is derived from ``crashed``
    where absent; a missing ``shield_rate`` becomes
    NaN (logged); a missing ``tile_class`` puts every tile in one stratum.

    Raises:
        ValueError: Without runs, on duplicate run names, a missing column, a run without
            episodes of ``subject`` (the method studied), a repeated ``(method, tile, seed)``
            in a run, or a tile whose class differs between runs.
    """
    if not runs:
        raise ValueError("study: no runs given")
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ValueError(f"study: two runs are named {dup!r}")
    frames = []
    for run in runs:
        frame = run.episodes.copy()
        if "crash_rate" not in frame and "crashed" in frame:
            frame["crash_rate"] = frame["crashed"].astype(float)
        for column in ("method", "tile_id", "seed", "discovery", "coverage", "crash_rate"):
            if column not in frame:
                raise ValueError(f"run {run.name}: episodes table lacks column {column!r}")
        if "shield_rate" not in frame:
            log.warning("run %s: no shield_rate column (NaN)", run.name)
            frame["shield_rate"] = math.nan
        if "tile_class" not in frame:
            frame["tile_class"] = "all"
        if subject not in set(frame["method"]):
            raise ValueError(f"run {run.name}: no episodes of method {subject!r}")
        repeated = frame.duplicated(["method", "tile_id", "seed"])
        if repeated.any():
            row = frame[repeated].iloc[0]
            raise ValueError(f"run {run.name}: method {row['method']} flew tile "
                             f"{row['tile_id']} seed {row['seed']} twice (pairing is ambiguous)")
        frame = frame[["method", "tile_id", "tile_class", "seed", *METRICS]].copy()
        frame["tile_id"] = frame["tile_id"].astype(str)
        frame["tile_class"] = frame["tile_class"].astype(str)
        frame["seed"] = frame["seed"].astype(np.int64)
        for metric in METRICS:
            frame[metric] = pd.to_numeric(frame[metric], errors="coerce").astype(np.float64)
        frame.insert(0, "run", run.name)
        # A canonical row order: results do not depend on the order of the table's rows.
        frames.append(frame.sort_values(["method", "tile_id", "seed"], kind="stable"))
    pooled = pd.concat(frames, ignore_index=True)
    classes = pooled.groupby("tile_id")["tile_class"].nunique()
    if (classes > 1).any():
        tile = classes[classes > 1].index[0]
        raise ValueError(f"study: tile {tile} has different classes in different runs "
                         "(runs of different test splits)")
    return pooled


# --------------------------------------------------------------------------- grids of cells


@dataclass(frozen=True)
class Grid:
    """Cell scores of one quantity: ``values[r, t]`` over runs × tiles.

    Attributes:
        values: ``(n_runs, n_tiles)`` cell means; NaN where the run has no score on the tile.
        runs: Run names, ``(n_runs,)``.
        tiles: Tile ids, ``(n_tiles,)``, sorted.
        strata: ``(n_tiles,)`` stratum index (tile class) of each tile.
    """

    values: NDArray[np.float64]
    runs: tuple[str, ...]
    tiles: tuple[str, ...]
    strata: NDArray[np.int64]


def _grid(cells: pd.Series, pooled: pd.DataFrame, runs: Sequence[str]) -> Grid:
    """A :class:`Grid` from a ``(run, tile_id)``-indexed series; all-NaN tiles are dropped."""
    cells = cells[np.isfinite(cells.to_numpy(np.float64))]
    table = cells.unstack("tile_id")
    order = [r for r in runs if r in table.index]
    table = table.reindex(index=order, columns=sorted(table.columns))
    classes = pooled.drop_duplicates("tile_id").set_index("tile_id")["tile_class"]
    names = sorted(set(classes))
    strata = np.array([names.index(classes[t]) for t in table.columns], dtype=np.int64)
    return Grid(values=table.to_numpy(np.float64), runs=tuple(order),
                tiles=tuple(str(t) for t in table.columns), strata=strata)


def _run_order(pooled: pd.DataFrame) -> list[str]:
    return [str(r) for r in pd.unique(pooled["run"])]


def method_grid(pooled: pd.DataFrame, method: str, metric: str) -> Grid:
    """Cell means of one method's ``metric`` (episodes with a NaN value are left out)."""
    rows = pooled[pooled["method"] == method]
    return _grid(rows.groupby(["run", "tile_id"])[metric].mean(), pooled, _run_order(pooled))


def paired_frame(pooled: pd.DataFrame, method: str, other: str) -> pd.DataFrame:
    """Episodes both methods flew, joined on ``(run, tile_id, seed)``.

    Returns:
        Columns ``run, tile_id, tile_class, seed`` and ``<metric>_a`` (``method``),
        ``<metric>_b`` (``other``), ``<metric>_d`` (their difference) per metric.
    """
    keys = list(KEYS)
    a = pooled.loc[pooled["method"] == method, [*keys, "tile_class", *METRICS]]
    b = pooled.loc[pooled["method"] == other, [*keys, *METRICS]]
    joined = a.merge(b, on=keys, how="inner", suffixes=("_a", "_b"), validate="one_to_one")
    for metric in METRICS:
        joined[f"{metric}_d"] = joined[f"{metric}_a"] - joined[f"{metric}_b"]
    return joined


def paired_grids(pairs: pd.DataFrame, pooled: pd.DataFrame, metric: str
                 ) -> tuple[Grid, Grid, Grid]:
    """Cell means of ``a``, ``b`` and ``a − b`` over the paired episodes with both values.

    The three grids share runs, tiles and mask (a cell is valid where the difference is).
    """
    ok = pairs[np.isfinite(pairs[f"{metric}_d"].to_numpy(np.float64))]
    groups = ok.groupby(["run", "tile_id"])
    runs = _run_order(pooled)
    return tuple(_grid(groups[f"{metric}_{s}"].mean(), pooled, runs)  # type: ignore[return-value]
                 for s in ("a", "b", "d"))


# --------------------------------------------------------------------------- bootstrap


def draw_counts(rng: np.random.Generator, shape: tuple[int, ...], n: int,
                dtype: type[np.number[Any]] = np.float64) -> NDArray[Any]:
    """How often each of ``n`` items is drawn in ``n`` draws with replacement, for every index
    of ``shape``: a ``(*shape, n)`` array of counts (a multinomial with equal probabilities)."""
    size = int(np.prod(shape))
    out = np.empty((size, n), dtype=dtype)
    block = max(1, (1 << 20) // n)
    for start in range(0, size, block):
        rows = min(block, size - start)
        picks = rng.integers(0, n, size=(rows, n)) + n * np.arange(rows)[:, None]
        out[start:start + rows] = np.bincount(picks.ravel(), minlength=rows * n).reshape(rows, n)
    return out.reshape(*shape, n)


@lru_cache(maxsize=16)
def _resample_counts(n_boot: int, n_runs: int, strata: tuple[int, ...], seed: int
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    rng = np.random.default_rng(seed)
    groups = np.asarray(strata, dtype=np.int64)
    v = draw_counts(rng, (n_boot,), n_runs)
    w = np.zeros((n_boot, groups.size), dtype=np.float64)
    for stratum in np.unique(groups):
        idx = np.flatnonzero(groups == stratum)
        w[:, idx] = draw_counts(rng, (n_boot,), idx.size)
    v.flags.writeable = False
    w.flags.writeable = False
    return v, w


def resample_counts(n_boot: int, n_runs: int, strata: NDArray[np.integer] | Sequence[int],
                    seed: int = BOOT_SEED) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """How often each run and each tile is drawn in each of ``n_boot`` resamples.

    Runs are drawn ``n_runs`` times with replacement; tiles within each stratum as many times
    as the stratum holds tiles, with replacement. The same arguments give the same (read-only,
    cached) arrays.

    Args:
        n_boot: Resamples.
        n_runs: Runs.
        strata: ``(n_tiles,)`` stratum of each tile.
        seed: Seed of ``numpy.random.default_rng``.

    Returns:
        ``(V, W)``: ``(n_boot, n_runs)`` and ``(n_boot, n_tiles)`` counts (as floats).
    """
    if n_boot < 1:
        raise ValueError(f"n_boot: must be ≥ 1, got {n_boot}")
    if n_runs < 1:
        raise ValueError(f"n_runs: must be ≥ 1, got {n_runs}")
    return _resample_counts(int(n_boot), int(n_runs),
                            tuple(int(s) for s in np.asarray(strata).ravel()), int(seed))


def _chunks(n_boot: int, cells: int) -> list[slice]:
    step = max(1, _CELLS_PER_CHUNK // max(cells, 1))
    return [slice(i, min(i + step, n_boot)) for i in range(0, n_boot, step)]


def weighted_mean(values: NDArray[np.float64], v: NDArray[np.float64],
                  w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Mean of the valid cells weighted by ``v[b, r] · w[b, t]``, per resample ``b``.

    Args:
        values: ``(n_runs, n_tiles)``, NaN = no cell.
        v: ``(n_boot, n_runs)`` run weights.
        w: ``(n_boot, n_tiles)`` tile weights.

    Returns:
        ``(n_boot,)``; NaN where a resample holds no valid cell.
    """
    valid = np.isfinite(values)
    x = np.where(valid, values, 0.0)
    num = np.einsum("br,rt,bt->b", v, x, w, optimize=True)
    den = np.einsum("br,rt,bt->b", v, valid.astype(np.float64), w, optimize=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def weighted_iqm(values: NDArray[np.float64], v: NDArray[np.float64],
                 w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Interquartile mean of the valid cells, each counted ``v[b, r] · w[b, t]`` times.

    With integer weights this is ``scipy.stats.trim_mean(multiset, 0.25)``: of ``N`` items the
    ``g = ⌊N/4⌋`` lowest and highest are dropped and the rest averaged, i.e.
    ``(F(N − g) − F(g)) / (N − 2g)`` with ``F(c)`` the sum of the ``c`` smallest items.

    Args:
        values: ``(n_runs, n_tiles)``, NaN = no cell.
        v: ``(n_boot, n_runs)`` integer run weights.
        w: ``(n_boot, n_tiles)`` integer tile weights.

    Returns:
        ``(n_boot,)``; NaN where a resample holds no valid cell.
    """
    r_idx, t_idx = np.nonzero(np.isfinite(values))
    x = values[r_idx, t_idx]
    order = np.argsort(x, kind="stable")
    x, r_idx, t_idx = x[order], r_idx[order], t_idx[order]
    out = np.full(v.shape[0], np.nan)
    if x.size == 0:
        return out
    for part in _chunks(v.shape[0], x.size):
        weight = v[part][:, r_idx]
        weight *= w[part][:, t_idx]  # (b, k): copies of each cell, cells sorted by value
        upto = np.cumsum(weight, axis=1)  # items up to and including cell k
        weight *= x
        sums = np.cumsum(weight, axis=1)  # their sum
        total = upto[:, -1]
        cut = np.floor(0.25 * total)
        rows = np.arange(upto.shape[0])

        def smallest(c: NDArray[np.float64], upto: NDArray[np.float64] = upto,
                     sums: NDArray[np.float64] = sums, rows: NDArray[np.intp] = rows
                     ) -> NDArray[np.float64]:
            """Sum of the ``c[b]`` smallest items of each resample."""
            k = np.minimum((upto < c[:, None]).sum(axis=1), x.size - 1)  # cell of item c
            before = np.where(k > 0, upto[rows, k - 1], 0.0)
            sum_before = np.where(k > 0, sums[rows, k - 1], 0.0)
            return sum_before + (c - before) * x[k]

        with np.errstate(invalid="ignore", divide="ignore"):
            out[part] = np.where(total > 0, (smallest(total - cut) - smallest(cut))
                                 / np.maximum(total - 2 * cut, 1.0), np.nan)
    return out


def weighted_probability_of_improvement(x: NDArray[np.float64], y: NDArray[np.float64],
                                        v: NDArray[np.float64], w: NDArray[np.float64],
                                        lower_is_better: bool = False) -> NDArray[np.float64]:
    """rliable's probability that ``x`` beats ``y``, with runs and tiles weighted.

    Per tile ``t``: ``Σ_ij v_i v_j S(x_it, y_jt) / Σ_ij v_i v_j`` over valid pairs, ``S`` = 1
    (better), ½ (tie), 0 (worse); then the ``w``-weighted mean over tiles with a valid pair.

    Args:
        x: ``(n_runs, n_tiles)`` cell scores of the first method (NaN = none).
        y: ``(n_runs, n_tiles)`` cell scores of the second, same runs and tiles.
        v: ``(n_boot, n_runs)`` run weights (one draw for both methods: runs stay paired).
        w: ``(n_boot, n_tiles)`` tile weights.
        lower_is_better: Whether a lower score is better (crash, shield rate).

    Returns:
        ``(n_boot,)``; NaN where a resample holds no valid pair.
    """
    if x.shape != y.shape:
        raise ValueError(f"probability of improvement: shapes {x.shape} and {y.shape} differ")
    sign = -1.0 if lower_is_better else 1.0
    n_runs, n_tiles = x.shape
    diff = sign * (x[:, None, :] - y[None, :, :])  # (i, j, t)
    pair_ok = np.isfinite(diff)
    score = np.where(pair_ok, (diff > 0) + 0.5 * (diff == 0), 0.0).reshape(n_runs, -1)
    mask = pair_ok.astype(np.float64).reshape(n_runs, -1)
    out = np.empty(v.shape[0])
    for part in _chunks(v.shape[0], n_runs * n_tiles):
        vp = v[part][:, :, None]
        num = ((v[part] @ score).reshape(-1, n_runs, n_tiles) * vp).sum(axis=1)  # (b, t)
        den = ((v[part] @ mask).reshape(-1, n_runs, n_tiles) * vp).sum(axis=1)
        tile_ok = den > 0
        per_tile = np.where(tile_ok, num / np.where(tile_ok, den, 1.0), 0.0)
        weight = w[part] * tile_ok
        total = weight.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[part] = np.where(total > 0, (weight * per_tile).sum(axis=1) / total, np.nan)
    return out


def _ones(grid: Grid) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    n_runs, n_tiles = grid.values.shape
    return np.ones((1, n_runs)), np.ones((1, n_tiles))


def iqm(values: NDArray[np.floating] | Sequence[float]) -> float:
    """Interquartile mean of the finite values (rliable's ``aggregate_iqm``)."""
    x = np.asarray(values, dtype=np.float64).reshape(1, -1)
    return float(weighted_iqm(x, np.ones((1, 1)), np.ones((1, x.shape[1])))[0])


def probability_of_improvement(x: NDArray[np.float64], y: NDArray[np.float64],
                               lower_is_better: bool = False) -> float:
    """rliable's ``P(X > Y)`` over ``(n_runs, n_tiles)`` cell scores (NaN = no cell)."""
    n_runs, n_tiles = np.shape(x)
    return float(weighted_probability_of_improvement(
        np.asarray(x, np.float64), np.asarray(y, np.float64), np.ones((1, n_runs)),
        np.ones((1, n_tiles)), lower_is_better)[0])


def percentile_interval(samples: NDArray[np.float64],
                        confidence: float = CONFIDENCE) -> list[float]:
    """Two-sided percentile interval ``[low, high]`` of bootstrap samples (NaN ones ignored)."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: must be in (0, 1), got {confidence}")
    ok = samples[np.isfinite(samples)]
    if ok.size == 0:
        return [math.nan, math.nan]
    low, high = np.percentile(ok, [50 * (1 - confidence), 50 * (1 + confidence)])
    return [float(low), float(high)]


def bootstrap(statistic: Callable[[NDArray[np.float64], NDArray[np.float64]],
                                  NDArray[np.float64]],
              grid: Grid, n_boot: int = N_BOOT, seed: int = BOOT_SEED,
              confidence: float = CONFIDENCE) -> tuple[float, list[float]]:
    """Point estimate and percentile interval of ``statistic(v, w)`` over ``grid``'s cells.

    Args:
        statistic: Maps run and tile weights ``(b, n_runs)``, ``(b, n_tiles)`` to ``(b,)``.
        grid: The cells (its shape and strata define the resampling).
        n_boot: Resamples.
        seed: Bootstrap seed.
        confidence: Interval level.

    Returns:
        ``(estimate, [low, high])``; NaN for an empty grid.
    """
    if grid.values.size == 0:
        return math.nan, [math.nan, math.nan]
    point = float(statistic(*_ones(grid))[0])
    v, w = resample_counts(n_boot, grid.values.shape[0], grid.strata, seed)
    return point, percentile_interval(statistic(v, w), confidence)


# --------------------------------------------------------------------------- the study


_Statistic = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


def _mean_of(grid: Grid) -> _Statistic:
    return lambda v, w: weighted_mean(grid.values, v, w)


def _improvement_of(a: Grid, b: Grid, lower_is_better: bool) -> _Statistic:
    return lambda v, w: weighted_probability_of_improvement(a.values, b.values, v, w,
                                                            lower_is_better)


_Memo = dict[tuple[Any, ...], tuple[float, NDArray[np.float64]]]


def _iqm_boot(grid: Grid, n_boot: int, seed: int, memo: _Memo
              ) -> tuple[float, NDArray[np.float64]]:
    """IQM of ``grid`` and its bootstrap samples, computed once per grid content."""
    key = (grid.values.tobytes(), grid.values.shape, grid.strata.tobytes(), n_boot, seed)
    if key not in memo:
        if grid.values.size == 0:
            memo[key] = (math.nan, np.full(n_boot, np.nan))
        else:
            v, w = resample_counts(n_boot, grid.values.shape[0], grid.strata, seed)
            memo[key] = (float(weighted_iqm(grid.values, *_ones(grid))[0]),
                         weighted_iqm(grid.values, v, w))
    return memo[key]


def _method_stats(pooled: pd.DataFrame, method: str, n_boot: int, seed: int,
                  confidence: float, memo: _Memo) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for metric in METRICS:
        grid = method_grid(pooled, method, metric)
        mean, mean_ci = bootstrap(_mean_of(grid), grid, n_boot, seed, confidence)
        mid, samples = _iqm_boot(grid, n_boot, seed, memo)
        out[metric] = {"mean": mean, "iqm": mid, "mean_ci95": mean_ci,
                       "iqm_ci95": percentile_interval(samples, confidence),
                       "n_runs": len(grid.runs), "n_tiles": len(grid.tiles)}
    return out


def _pair_stats(pooled: pd.DataFrame, method: str, other: str, n_boot: int, seed: int,
                confidence: float, memo: _Memo) -> dict[str, dict[str, Any]]:
    pairs = paired_frame(pooled, method, other)
    out: dict[str, dict[str, Any]] = {}
    for metric in METRICS:
        a, b, d = paired_grids(pairs, pooled, metric)
        lower = metric in LOWER_IS_BETTER
        mean, ci = bootstrap(_mean_of(d), d, n_boot, seed, confidence)
        (iqm_a, boot_a), (iqm_b, boot_b) = (_iqm_boot(g, n_boot, seed, memo) for g in (a, b))
        poi, poi_ci = bootstrap(_improvement_of(a, b, lower), d, n_boot, seed, confidence)
        n_eps = int(np.isfinite(pairs[f"{metric}_d"].to_numpy(np.float64)).sum())
        # Cross-check: a Student-t interval over the per-tile mean differences (runs averaged).
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            per_tile = np.nanmean(d.values, axis=0) if d.values.size else np.array([])
        t_mean, t_half = mean_ci(per_tile, confidence)
        out[metric] = {"mean": mean, "ci95": ci,
                       "ci95_t_tiles": [t_mean - t_half, t_mean + t_half],
                       "iqm_diff": iqm_a - iqm_b,
                       "iqm_diff_ci95": percentile_interval(boot_a - boot_b, confidence),
                       "prob_improvement": poi, "prob_improvement_ci95": poi_ci,
                       "better": "lower" if lower else "higher", "n_runs": len(d.runs),
                       "n_tiles": len(d.tiles), "n_episodes": n_eps}
    return out


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def params_differing(runs: Sequence[Run]) -> list[str]:
    """Dotted params keys whose values differ between the runs that carry params."""
    flats = [_flatten(r.params) for r in runs if r.params]
    if len(flats) < 2:
        return []
    keys = sorted(set().union(*flats))
    return [k for k in keys if len({json.dumps(f.get(k), sort_keys=True) for f in flats}) > 1]


def _methods(pooled: pd.DataFrame, subject: str = AGENT) -> list[str]:
    """The methods present, the compared ones first (the subject, clone, greedy,
    Lawnmower)."""
    present = {str(m) for m in pooled["method"].unique()}
    known = list(dict.fromkeys(m for m in (subject, AGENT, CLONE, GREEDY, LAWNMOWER)
                               if m in present))
    return known + sorted(present - set(known))


def _run_record(run: Run, pooled: pd.DataFrame) -> dict[str, Any]:
    rows = pooled[pooled["run"] == run.name]
    best = (run.train_metrics or {}).get("best_step")
    return {"name": run.name, "source": run.source, "train_seed": run.train_seed,
            "best_step": None if best is None else int(best),
            "methods": sorted(str(m) for m in rows["method"].unique()),
            "n_episodes": int(len(rows))}


MIN_TILES = 10  # fewer damaged test tiles than this: percentile intervals come out too narrow


def _cautions(runs: Sequence[Run], pooled: pd.DataFrame, differ: Sequence[str],
              n_damaged: int) -> list[str]:
    """What a reader of the study should know before trusting its intervals."""
    out = []
    seeds = [r.train_seed for r in runs if r.train_seed is not None]
    if len(set(seeds)) < len(seeds):
        out.append(f"runs share a train.seed ({sorted(seeds)}): they are not independent seeds")
    if set(differ) - {"train.seed"}:
        out.append(f"runs differ in params other than train.seed: {list(differ)}")
    if len(runs) < 5:
        out.append(f"{len(runs)} runs: fewer than the 5 training seeds a study needs")
    if n_damaged < MIN_TILES:
        out.append(f"{n_damaged} test tiles with damage: a bootstrap over so few tiles gives "
                   "intervals narrower than they should be (use ≥ 25)")
    with_clone = set(pooled.loc[pooled["method"] == CLONE, "run"])
    if with_clone and len(with_clone) < len(runs):
        out.append(f"only {len(with_clone)} of {len(runs)} runs have clone episodes: "
                   "agent-clone pairs those runs only")
    zero = [r.name for r in runs if (r.train_metrics or {}).get("best_step") == 0]
    if zero:
        out.append(f"best_step is 0 in {len(zero)} of {len(runs)} runs ({', '.join(zero)}): "
                   "there the kept agent is the step-0 clone")
    return out


def study_summary(runs: Sequence[Run], n_boot: int = N_BOOT, seed: int = BOOT_SEED,
                  confidence: float = CONFIDENCE, pooled: pd.DataFrame | None = None,
                  subject: str = AGENT) -> dict[str, Any]:
    """The content of ``reports/study/summary.json`` (fractions in 0..1).

    Shape: ``n_seeds``, ``test_tiles_with_damage``, ``methods[<method>][<metric>]`` with
    ``mean``, ``iqm``, ``mean_ci95``, ``iqm_ci95``; ``paired["agent-<other>"][<metric>]`` with
    ``mean``, ``ci95`` (the bootstrap), ``ci95_t_tiles`` (a Student-t interval over per-tile
    means, a cross-check), ``iqm_diff``, ``iqm_diff_ci95``, ``prob_improvement`` (+ ``_ci95``);
    ``missing_pairs`` names comparisons without data (e.g. no run has ``clone`` episodes);
    ``runs`` and ``bootstrap`` say what was aggregated and how, ``warnings`` what limits the
    evidence (few seeds or tiles, shared seeds, differing params, agent = clone).
    ``subject`` is the method compared (default the agent; ``paired`` keys then read
    ``<subject>-<other>``).

    Raises:
        ValueError: As :func:`pool_runs`.
    """
    pooled = pool_runs(runs, subject) if pooled is None else pooled
    agent = pooled[pooled["method"] == subject]
    damaged = agent.loc[np.isfinite(agent["discovery"].to_numpy(np.float64)), "tile_id"]
    present = _methods(pooled, subject)
    differ = params_differing(runs)
    cautions = _cautions(runs, pooled, differ, int(damaged.nunique()))
    for caution in cautions:
        log.warning("%s", caution)
    memo: _Memo = {}
    summary: dict[str, Any] = {
        "subject": subject,
        "n_seeds": len(runs),
        "test_tiles_with_damage": int(damaged.nunique()),
        "test_tiles": int(agent["tile_id"].nunique()),
        "episodes_per_tile": int(agent.groupby(["run", "tile_id"]).size().median()),
        "runs": [_run_record(r, pooled) for r in runs],
        "params_differing": differ,
        "warnings": cautions,
        "bootstrap": {"n_boot": n_boot, "seed": seed, "confidence": confidence,
                      "interval": "percentile",
                      "resampled": "runs, and tiles within tile classes (crossed); episode "
                                   "seeds averaged per (run, tile) cell"},
        "methods": {m: _method_stats(pooled, m, n_boot, seed, confidence, memo)
                    for m in present},
        "paired": {},
        "missing_pairs": {},
    }
    for method, other in pairs_of(subject):
        key = f"{method}-{other}"
        if other not in present:
            summary["missing_pairs"][key] = f"no run has episodes of method {other!r}"
            continue
        summary["paired"][key] = _pair_stats(pooled, method, other, n_boot, seed, confidence,
                                             memo)
    return summary


def per_tile_table(pooled: pd.DataFrame) -> pd.DataFrame:
    """Per tile and method: the mean of each metric over runs × episode seeds.

    Columns: ``tile_id, tile_class, method, n_runs, n_episodes`` and :data:`METRICS`.
    """
    groups = pooled.groupby(["tile_id", "tile_class", "method"])
    table = groups[list(METRICS)].mean()
    table.insert(0, "n_episodes", groups.size())
    table.insert(0, "n_runs", groups["run"].nunique())
    return table.reset_index().sort_values(["tile_class", "tile_id", "method"],
                                           ignore_index=True)


def per_tile_paired(pooled: pd.DataFrame, n_boot: int = N_BOOT, seed: int = BOOT_SEED,
                    confidence: float = CONFIDENCE, subject: str = AGENT) -> pd.DataFrame:
    """Per comparison, metric and tile: the paired mean difference with a bootstrap interval.

    On one tile, runs and episode seeds are crossed (every run flies the same spawns), so a
    resample draws runs and seeds with replacement and weights each episode by the product.

    Returns:
        Columns ``pair, metric, tile_id, tile_class, mean, ci_low, ci_high, n_runs,
        n_episodes``.
    """
    rows = []
    present = _methods(pooled, subject)
    for method, other in pairs_of(subject):
        if other not in present:
            continue
        pairs = paired_frame(pooled, method, other)
        for metric in METRICS:
            ok = pairs[np.isfinite(pairs[f"{metric}_d"].to_numpy(np.float64))]
            if ok.empty:
                continue
            values, tiles = _cube(ok, f"{metric}_d")
            means, lows, highs = _tile_intervals(values, n_boot, seed, confidence)
            classes = ok.drop_duplicates("tile_id").set_index("tile_id")["tile_class"]
            finite = np.isfinite(values)
            for k, tile in enumerate(tiles):
                rows.append({"pair": f"{method}-{other}", "metric": metric, "tile_id": tile,
                             "tile_class": classes[tile], "mean": means[k], "ci_low": lows[k],
                             "ci_high": highs[k],
                             "n_runs": int(finite[k].any(axis=1).sum()),
                             "n_episodes": int(finite[k].sum())})
    return pd.DataFrame(rows, columns=["pair", "metric", "tile_id", "tile_class", "mean",
                                       "ci_low", "ci_high", "n_runs", "n_episodes"])


def _cube(frame: pd.DataFrame, column: str) -> tuple[NDArray[np.float64], list[str]]:
    """``frame[column]`` as a ``(tiles, runs, seeds)`` array (NaN where not flown), tiles
    sorted, and the tile ids."""
    t_code, tiles = pd.factorize(frame["tile_id"], sort=True)
    r_code, runs = pd.factorize(frame["run"], sort=True)
    s_code, seeds = pd.factorize(frame["seed"], sort=True)
    cube = np.full((len(tiles), len(runs), len(seeds)), np.nan)
    cube[t_code, r_code, s_code] = frame[column].to_numpy(np.float64)
    return cube, [str(t) for t in tiles]


@lru_cache(maxsize=4)
def _tile_draws(n_boot: int, n_runs: int, n_tiles: int, n_seeds: int, seed: int
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Run counts ``(n_boot, n_runs)`` and per-tile seed counts ``(n_boot, n_tiles, n_seeds)``
    (small integers, kept compact)."""
    rng = np.random.default_rng(seed)
    v = draw_counts(rng, (n_boot,), n_runs)
    u = draw_counts(rng, (n_boot, n_tiles), n_seeds, np.uint16 if n_seeds < 1 << 16 else np.int64)
    v.flags.writeable = False
    u.flags.writeable = False
    return v, u


def _tile_intervals(values: NDArray[np.float64], n_boot: int, seed: int, confidence: float
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Mean and percentile interval per tile of a ``(tiles, runs, seeds)`` cube (NaN = none)."""
    n_tiles, n_runs, n_seeds = values.shape
    valid = np.isfinite(values)
    x = np.where(valid, values, 0.0)
    mask = valid.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = x.sum(axis=(1, 2)) / mask.sum(axis=(1, 2))
    v, u = _tile_draws(n_boot, n_runs, n_tiles, n_seeds, seed)
    x = x.transpose(1, 0, 2).reshape(n_runs, -1)  # (runs, tiles · seeds)
    mask = mask.transpose(1, 0, 2).reshape(n_runs, -1)
    samples = np.empty((n_boot, n_tiles))
    for part in _chunks(n_boot, n_tiles * n_seeds):
        weight = u[part].reshape(-1, n_tiles * n_seeds).astype(np.float64)
        num = ((v[part] @ x) * weight).reshape(-1, n_tiles, n_seeds).sum(axis=2)
        den = ((v[part] @ mask) * weight).reshape(-1, n_tiles, n_seeds).sum(axis=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            samples[part] = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    bounds = np.array([percentile_interval(samples[:, k], confidence) for k in range(n_tiles)])
    return means, bounds[:, 0], bounds[:, 1]


# --------------------------------------------------------------------------- figures and text


_PAIR_COLORS = {GREEDY: "tab:green", LAWNMOWER: "tab:red", CLONE: "tab:purple"}


def paired_tiles_figure(tiles: pd.DataFrame, summary: Mapping[str, Any],
                        metric: str = "discovery") -> Figure:
    """Per-tile paired differences (points, with intervals) of each comparison, tiles sorted by
    the difference, over the study-level mean and its interval (band), in points (×100)."""
    pairs = [p for p in summary["paired"] if not tiles[tiles["pair"] == p].empty]
    fig = Figure(figsize=(4.2 * max(len(pairs), 1), 3.6), layout="constrained")
    axes = fig.subplots(1, max(len(pairs), 1), squeeze=False)[0]
    for ax, pair in zip(axes, pairs, strict=False):
        sub = tiles[(tiles["pair"] == pair) & (tiles["metric"] == metric)]
        sub = sub.sort_values("mean", ignore_index=True)
        stat = summary["paired"][pair][metric]
        color = _PAIR_COLORS.get(pair.split("-", 1)[1], "tab:blue")
        pos = np.arange(len(sub))
        if stat["mean"] is not None and np.isfinite(stat["mean"]):
            low, high = (100 * np.nan_to_num(c) for c in stat["ci95"])
            ax.axhspan(low, high, color=color, alpha=0.15, lw=0)
            ax.axhline(100 * stat["mean"], color=color, lw=1)
        err = 100 * np.vstack([sub["mean"] - sub["ci_low"], sub["ci_high"] - sub["mean"]])
        ax.errorbar(pos, 100 * sub["mean"], yerr=np.nan_to_num(err), fmt="o", ms=3,
                    color=color, ecolor=color, elinewidth=0.8, capsize=0)
        ax.axhline(0, color="black", lw=0.6, ls="--")
        ax.set_xticks([])
        ax.set_xlabel(f"test tiles ({len(sub)}), sorted")
        ax.set_ylabel(f"{metric} difference (points)")
        ci = stat["ci95"]
        ax.set_title(f"{pair}\n{100 * stat['mean']:+.1f} pts "
                     f"[{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}], n={summary['n_seeds']} runs",
                     fontsize=9)
    return fig


def profile_figure(pooled: pd.DataFrame, metric: str = "discovery",
                   subject: str = AGENT) -> Figure:
    """Performance profile: the share of run × tile cells with a score above ``τ``, per method."""
    fig = Figure(figsize=(5.0, 3.6), layout="constrained")
    ax = fig.subplots()
    taus = np.linspace(0.0, 1.0, 201)
    for method in _methods(pooled, subject):
        cells = method_grid(pooled, method, metric).values
        cells = cells[np.isfinite(cells)]
        if cells.size:
            ax.plot(100 * taus, (cells[None, :] > taus[:, None]).mean(axis=1), label=method,
                    lw=1.8 if method == subject else 1.0)
    ax.set_xlabel(f"{metric} τ (%)")
    ax.set_ylabel(f"share of run × tile cells with {metric} > τ")
    ax.legend(fontsize=8)
    return fig


def _pct(value: Any) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{100 * value:.1f}"


def _pct_ci(ci: Sequence[Any]) -> str:
    return f"[{_pct(ci[0])}, {_pct(ci[1])}]"


def summary_markdown(summary: Mapping[str, Any]) -> str:
    """The study's tables as Markdown (percent), for the README and the closing note."""
    lines = [f"{summary['n_seeds']} runs (training seeds) × {summary['test_tiles']} test tiles "
             f"({summary['test_tiles_with_damage']} with damage) × "
             f"{summary['episodes_per_tile']} episodes; 95 % percentile intervals from "
             f"{summary['bootstrap']['n_boot']} resamples of runs and tiles (t over tiles: a "
             "Student-t interval over per-tile means, for comparison).", "",
             "| method | discovery mean [95 % CI] | discovery IQM | coverage mean | "
             "crash rate | shield rate |", "|---|---|---|---|---|---|"]
    for method, stats in summary["methods"].items():
        d = stats["discovery"]
        lines.append(f"| {method} | {_pct(d['mean'])} {_pct_ci(d['mean_ci95'])} | "
                     f"{_pct(d['iqm'])} | {_pct(stats['coverage']['mean'])} | "
                     f"{_pct(stats['crash_rate']['mean'])} | "
                     f"{_pct(stats['shield_rate']['mean'])} |")
    lines += ["", "| paired | metric | mean difference [95 % CI] (points) | t over tiles | "
              f"IQM difference | P({summary.get('subject', AGENT)} better) [95 % CI] |",
              "|---|---|---|---|---|---|"]
    for pair, stats in summary["paired"].items():
        for metric, s in stats.items():
            poi = s["prob_improvement"]
            poi_text = "–" if poi is None or not np.isfinite(poi) else (
                f"{poi:.2f} [{s['prob_improvement_ci95'][0]:.2f}, "
                f"{s['prob_improvement_ci95'][1]:.2f}]")
            lines.append(f"| {pair} | {metric} | {_pct(s['mean'])} {_pct_ci(s['ci95'])} | "
                         f"{_pct_ci(s['ci95_t_tiles'])} | {_pct(s['iqm_diff'])} | {poi_text} |")
    for pair, why in summary["missing_pairs"].items():
        lines.append(f"\n{pair}: not computed, {why}.")
    return "\n".join(lines) + "\n"


def write_study(runs: Sequence[Run], out_dir: Path, n_boot: int = N_BOOT,
                seed: int = BOOT_SEED, confidence: float = CONFIDENCE,
                dpi: int = 120, subject: str = AGENT) -> dict[str, Any]:
    """Aggregate ``runs`` and write the study folder atomically (replaced whole).

    Writes ``summary.json`` (:func:`study_summary`), ``per_tile.csv``
    (:func:`per_tile_table`), ``per_tile_paired.csv`` (:func:`per_tile_paired`),
    ``summary.md`` (:func:`summary_markdown`), ``paired_tiles.png`` and
    ``profile_discovery.png``; ``subject`` is the method compared with the others.

    Returns:
        The summary.
    """
    pooled = pool_runs(runs, subject)
    summary = study_summary(runs, n_boot, seed, confidence, pooled=pooled, subject=subject)
    tiles = per_tile_paired(pooled, n_boot, seed, confidence, subject)
    with atomic_dir(Path(out_dir)) as tmp:
        write_json_atomic(tmp / "summary.json", summary)
        write_csv_atomic(per_tile_table(pooled), tmp / "per_tile.csv")
        write_csv_atomic(tiles, tmp / "per_tile_paired.csv")
        write_text_atomic(tmp / "summary.md", summary_markdown(summary))
        if summary["paired"]:
            paired_tiles_figure(tiles, summary).savefig(tmp / "paired_tiles.png", dpi=dpi)
        profile_figure(pooled, subject=subject).savefig(tmp / "profile_discovery.png", dpi=dpi)
    return summary
