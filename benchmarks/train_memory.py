"""Peak resident memory of the train stage on many training tiles (issue 12: at most 3 GB on
1,000), measured, not extrapolated.

For each tile count (a small reference, default 10, and ``--tiles``, default 1,000) the benchmark
writes a synthetic tile store under a work folder through the tiles stage's own writer
(:func:`floodrl.geo.tiles.write_zarr`): a few distinct 500 × 500 px scenes
(:func:`floodrl.sim.fixtures.make_tile`, villages with damage and empty tiles, ``--damaged-share``
of them villages) written under many tile ids, from arrays mapped to a scratch file, so that
writing 1,000 tiles takes little memory. A fresh subprocess (``PYTHONPATH`` = this checkout, so
it measures this checkout's ``floodrl`` whatever is installed) then runs the train stage's data
path on that store with ``params.yaml`` (its profile applied):

1. :func:`floodrl.experiment.train.training_inputs`, as ``run_train`` calls it: the training split
   read lazily (``train.tile_cache`` tiles in memory), the validation tiles, the damage prior
   fitted on every training tile (``baselines.prior.max_samples`` pixels at most) and attached to
   a tile when it is read;
2. :func:`floodrl.experiment.train.train_agent` for one PPO rollout and update
   (``total_timesteps = ppo.n_steps × train.n_envs``): the fingerprint over both splits, the
   training env over ``training_tile_list``, the policy, the imitation (the recorded teacher
   episodes and DAgger rounds of ``train.*``), the validation at step 0 and after the update,
   and the checkpoint.

The teacher is a stand-in that flies straight (``--teacher straight``, the default): who labels
the decisions changes neither the demonstrations' size nor the tiles the bank reads, and the
greedy planner's own state does not grow with tiles; ``--teacher greedy`` flies the real one
(minutes more). The child's peak resident memory (``VmHWM``, :func:`peak_rss_gb`) is read at the
boundaries of the parts, so the growth each part adds is printed beside the total.

Usage::

    python benchmarks/train_memory.py [--tiles 1000] [--reference 10] [--damaged-share 0.3]
        [--teacher straight|greedy] [--quick] [--workdir DIR]

``--quick`` shrinks the imitation and the rollout (smoke tests only: not the stage's memory).
The last line is ``train peak RSS GB at <tiles> tiles: <M>``.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's floodrl, not an installed one

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from floodrl import paths  # noqa: E402
from floodrl.config import Params, apply_profile, load_params, replace  # noqa: E402
from floodrl.experiment.methods import imitation_teacher  # noqa: E402
from floodrl.experiment.train import set_torch_threads, train_agent, training_inputs  # noqa: E402
from floodrl.geo.tiles import TileSet, write_zarr  # noqa: E402
from floodrl.sim.fixtures import make_tile  # noqa: E402
from floodrl.tile import Tile  # noqa: E402

LAYERS = ("dem", "infra", "flood", "damage", "aoi", "dem_m")
N_SCENES = 4  # distinct villages and as many empty scenes
GOAL_GB = 3.0


def peak_rss_gb() -> float:
    """Peak resident memory of this process so far, GB: ``VmHWM`` of ``/proc/self/status``.

    ``ru_maxrss`` would be wrong here: Linux carries the high-water mark of the address space a
    process had before ``execve`` into it, so a child started by this driver would report the
    driver's peak (with its store-writing buffers) as its own. ``ru_maxrss`` (KiB) is the
    fallback where there is no ``/proc``.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e9
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def stage_params(quick: bool) -> Params:
    """``params.yaml`` with its profile applied, trained for one rollout and update (validated
    at its start and end, one checkpoint); ``quick`` shrinks imitation and rollout."""
    params = apply_profile(load_params(ROOT / "params.yaml"))
    if quick:
        params = replace(params, ppo=replace(params.ppo, n_steps=16, batch_size=32, n_epochs=1),
                         train=replace(params.train, n_envs=4, imitation_episodes=4,
                                       imitation_epochs=1, dagger_rounds=min(
                                           1, params.train.dagger_rounds),
                                       dagger_episodes=4, dagger_epochs=1, eval_seeds=1,
                                       val_augment=False))
    total = params.ppo.n_steps * params.train.n_envs
    return replace(params, train=replace(params.train, total_timesteps=total,
                                         eval_every_steps=total, checkpoint_every_steps=total,
                                         progress_bar=False))


# ---- the stores -------------------------------------------------------------------------------
def scenes(tile_px: int) -> tuple[list[Tile], list[Tile]]:
    """Distinct villages (with damage) and empty scenes of the stage's tile size."""
    return ([make_tile("village", tile_px, seed) for seed in range(N_SCENES)],
            [make_tile("empty", tile_px, 1000 + seed) for seed in range(N_SCENES)])


def write_split(path: Path, tiles: Sequence[Tile], scratch: Path) -> Path:
    """A split store of ``tiles``, each under its own id (``tiles`` may repeat a scene), written
    by :func:`floodrl.geo.tiles.write_zarr` from arrays mapped to files under ``scratch``."""
    n = len(tiles)
    h, w = tiles[0].shape
    layers: dict[str, np.ndarray] = {}
    for name in LAYERS:
        dtype = np.float32 if name == "dem_m" else np.uint8
        layers[name] = np.lib.format.open_memmap(scratch / f"{path.stem}-{name}.npy", "w+",
                                                 dtype, (n, h, w))
        for i in range(n):
            layers[name][i] = getattr(tiles[i], name)
    table = pd.DataFrame({
        "tile_id": [f"E{300 + i % 40}_N{5600 - i // 40}" for i in range(n)],
        "x_west": [(300 + i % 40) * 1000.0 for i in range(n)],
        "y_north": [(5601 - i // 40) * 1000.0 for i in range(n)],
    })
    write_zarr(TileSet(layers=layers, table=table, crs="EPSG:25832",
                       resolution_m=tiles[0].resolution_m), path)
    del layers  # unmaps the scratch files (removed by the caller)
    return path


def write_stores(root: Path, n_tiles: int, damaged_share: float, tile_px: int) -> int:
    """The train and val stores of a run under ``root``; returns the training tiles with
    damage (the first ones)."""
    villages, empty = scenes(tile_px)
    n_damaged = int(round(n_tiles * damaged_share))
    scratch = Path(tempfile.mkdtemp(prefix="scratch-", dir=root))
    try:
        train = [villages[i % N_SCENES] for i in range(n_damaged)] + [
            empty[i % N_SCENES] for i in range(n_tiles - n_damaged)]
        write_split(root / paths.tile_store("train"), train, scratch)
        write_split(root / paths.tile_store("val"),
                    [make_tile("village", tile_px, 50), make_tile("empty", tile_px, 1050)],
                    scratch)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return n_damaged


# ---- the measured process ---------------------------------------------------------------------
class StraightTeacher:
    """A stand-in teacher with SB3's batched ``predict``: every drone flies straight."""

    def __init__(self, bank: Sequence[Any]) -> None:
        self.n_drones = bank[0].sim.n_drones

    def predict(self, obs: dict[str, np.ndarray], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """Action 1 (straight) for every drone of every env."""
        return np.ones((len(obs["vector"]), self.n_drones), np.int64), state


def child(root: Path, teacher_name: str, quick: bool) -> dict[str, Any]:
    """The train stage's data path on the stores under ``root``; peak RSS after each part."""
    marks: list[tuple[str, float, float]] = []
    t0 = time.perf_counter()

    def mark(part: str) -> None:
        marks.append((part, peak_rss_gb(), time.perf_counter() - t0))

    mark("imports")
    params = stage_params(quick)
    set_torch_threads(params.train.torch_threads)
    train, val, prior = training_inputs(params, root)
    mark("prior fit (training_inputs)")
    real = imitation_teacher(params, train, val, prior) if teacher_name == "greedy" else None
    calls = []

    def teacher(bank: Sequence[Any]) -> Any:
        calls.append(1)
        mark("env + policy" if len(calls) == 1 else f"imitation, recording {len(calls) - 1}")
        return StraightTeacher(bank) if real is None else real(bank)

    rows = []

    def on_validation(row: dict[str, float]) -> None:
        rows.append(row)
        mark("imitation + validation at 0" if len(rows) == 1 else "PPO rollout + update")

    result = train_agent(train, val, params, root / "models" / "agent.zip",
                         root / "models" / "checkpoints", on_validation=on_validation,
                         teacher=teacher)
    mark("end")
    return {"marks": marks, "steps": result.num_timesteps, "tiles": len(train),
            "tile_reads": train.reads, "tile_cache": params.train.tile_cache,
            "prior_samples": prior.report.get("n_samples"),
            "samples_per_stratum": prior.report.get("samples_per_stratum"),
            "seconds": round(time.perf_counter() - t0, 1)}


# ---- the driver -------------------------------------------------------------------------------
def measure(n_tiles: int, args: argparse.Namespace, workdir: Path) -> dict[str, Any]:
    """Write the stores of ``n_tiles`` training tiles and measure the child on them."""
    root = workdir / f"{n_tiles}-tiles"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    started = time.perf_counter()
    params = stage_params(args.quick)
    n_damaged = write_stores(root, n_tiles, args.damaged_share, params.grid.tile_px)
    write_s = time.perf_counter() - started
    command = [sys.executable, __file__, "--child", str(root), "--teacher", args.teacher]
    if args.quick:
        command.append("--quick")
    proc = subprocess.run(command, capture_output=True, text=True, check=False,
                          env=os.environ | {"PYTHONPATH": str(ROOT)})
    if proc.returncode != 0:
        raise SystemExit(f"train_memory: the {n_tiles}-tile run failed:\n{proc.stderr[-3000:]}")
    row: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    row.update(n_tiles=n_tiles, n_damaged=n_damaged, write_s=round(write_s, 1),
               peak_gb=max(gb for _, gb, _ in row["marks"]))
    shutil.rmtree(root, ignore_errors=True)
    return row


def report(row: dict[str, Any], reference: dict[str, Any] | None) -> None:
    """Print one count's peak and what each part added to the running peak."""
    parts, before = [], 0.0
    for part, gb, at_s in row["marks"]:
        parts.append(f"{part} {gb - before:+.2f} ({at_s:.0f} s)")
        before = gb
    print(f"{row['n_tiles']} training tiles ({row['n_damaged']} with damage; store written in "
          f"{row['write_s']:.0f} s; tile_cache {row['tile_cache']}, {row['tile_reads']} tile "
          f"reads; prior sample {row['prior_samples']} pixels, {row['samples_per_stratum']} "
          f"per stratum; {row['steps']} PPO decisions; {row['seconds']:.0f} s): "
          f"peak RSS {row['peak_gb']:.2f} GB")
    print(f"  running peak GB by part: {', '.join(parts)}")
    if reference is not None:
        grown = (row["peak_gb"] - reference["peak_gb"]) / (row["n_tiles"] - reference["n_tiles"])
        print(f"  beside {reference['n_tiles']} tiles ({reference['peak_gb']:.2f} GB): "
              f"{grown * 1e3:+.2f} MB per training tile")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiles", type=int, default=1000, help="training tiles measured")
    parser.add_argument("--reference", type=int, default=10,
                        help="training tiles of the reference measured in the same run (0: none)")
    parser.add_argument("--damaged-share", type=float, default=0.3,
                        help="share of training tiles with damage (300 of 1,000: the study scale)")
    parser.add_argument("--teacher", choices=("straight", "greedy"), default="straight",
                        help="the imitation's teacher: a stand-in flying straight, or the greedy "
                             "planner")
    parser.add_argument("--quick", action="store_true",
                        help="a short imitation and rollout (smoke tests only)")
    parser.add_argument("--workdir", type=Path, default=None,
                        help="where the stores are written (default: a temporary folder)")
    parser.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.teacher, args.quick)))
        return
    if args.tiles < 1 or not 0.0 < args.damaged_share <= 1.0:
        raise SystemExit("train_memory: --tiles must be >= 1 and --damaged-share in (0, 1]")
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; teacher "
          f"{args.teacher}{'; QUICK (not the stage)' if args.quick else ''}")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="floodrl-train-memory-"))
    try:
        reference = None
        if args.reference and args.reference != args.tiles:
            reference = measure(args.reference, args, workdir)
            report(reference, None)
        row = measure(args.tiles, args, workdir)
        report(row, reference)
    finally:
        if args.workdir is None:
            shutil.rmtree(workdir, ignore_errors=True)
    verdict = "within" if row["peak_gb"] <= GOAL_GB else "OVER"
    print(f"goal {GOAL_GB:.0f} GB: {verdict}")
    print(f"train peak RSS GB at {args.tiles} tiles: {row['peak_gb']:.2f}")


if __name__ == "__main__":
    main()
