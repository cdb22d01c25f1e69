"""Fly the model trained here on the real Ahr tiles: the real benchmark (no DVC stage).

Usage::

    python -m pipeline.real [--data ../shared/data] [--work data/real] [--out reports/real]
                            [--root .] [--params params.yaml] [--n-seeds N]
                            [--tiles ID,ID,...] [--max-tiles K]

Builds (or reuses, when built from the same params and input files) two real tile stores under
``--work`` from the shared real files in ``--data`` (``aoi15``: EMSR517 AOI15 without OSM;
``sn8``: its tiles inside the SpaceNet 8 OSM window), fixes the validation block of ``aoi15``
by the rule of :mod:`floodrl.experiment.real_benchmark` (the easternmost third of the tiles
with damage, and every kept tile as far east; the rest is test), flies the agent, its clone,
the Lawnmower, the ``baselines.methods`` and ``greedy_planner+real_prior`` (the greedy planner
on a prior fitted on that validation block) on both blocks, and writes
``--out/<store>/{episodes.csv,per_tile.csv,summary.json,summary.md,gain_map.png}``; prints the
tables. ``--data``, ``--work`` and ``--out`` are relative to ``--root``. Where the real data
folder or a file it needs is absent, prints one line ``pipeline.real: skipped: <reason>`` and
exits 0. ``--tiles`` / ``--max-tiles`` (per block and store, most damaged first) only limit
which tiles are flown, for a quick check.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from floodrl.cli import USER_ERRORS, error_line, stage_logging
from floodrl.config import load_params
from floodrl.experiment.real_benchmark import RealDataMissing, run_real_benchmark
from floodrl.experiment.real_report import store_markdown


def _under(root: Path, path: Path) -> Path:
    return path if path.is_absolute() else root / path


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, run the real benchmark and print its tables; 1 on a user error,
    0 (one ``skipped`` line) without the real data."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("../shared/data"),
                        help="the shared real files (default: ../shared/data)")
    parser.add_argument("--work", type=Path, default=Path("data/real"),
                        help="where the real tile stores are built and kept")
    parser.add_argument("--out", type=Path, default=Path("reports/real"), help="output folder")
    parser.add_argument("--root", type=Path, default=Path("."),
                        help="repository root of the trained model (default: .)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--n-seeds", type=int, default=None,
                        help="episodes per tile and method (default: evaluate.n_seeds)")
    parser.add_argument("--tiles", default=None,
                        help="comma-separated tile ids: fly only these (a quick check)")
    parser.add_argument("--max-tiles", type=int, default=None,
                        help="fly at most K tiles per block and store (most damaged first)")
    args = parser.parse_args(argv)
    stage_logging()
    try:
        root = args.root.resolve()
        params_file = _under(root, args.params)
        load_params(params_file)  # validated first: a bad value is one line naming its key
        raw = yaml.safe_load(params_file.read_text())
        tiles = None
        if args.tiles is not None:
            tiles = [t.strip() for t in args.tiles.split(",") if t.strip()]
            if not tiles:
                raise ValueError("--tiles: no tile id given")
        reports = run_real_benchmark(raw, root, _under(root, args.data),
                                     _under(root, args.work), _under(root, args.out),
                                     n_seeds=args.n_seeds, tiles=tiles,
                                     max_tiles=args.max_tiles)
    except RealDataMissing as reason:
        print(f"pipeline.real: skipped: {reason}")
        return 0
    except USER_ERRORS as error:
        print(f"error: {error_line(error)}", file=sys.stderr)
        return 1
    for report in reports.values():
        print(store_markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
