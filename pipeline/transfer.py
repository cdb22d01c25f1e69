"""Fly the model trained here on another scenario's tile store (transfer; no DVC stage).

Usage::

    python -m pipeline.transfer --tiles DIR --out reports/transfer/NAME
                                [--params params.yaml] [--root .] [--n-seeds N] [--name TITLE]

``DIR`` is the ``data/tiles`` folder another scenario's ``tiles`` stage wrote (``train.zarr``,
``val.zarr``, ``test.zarr``, ``index.gpkg``; same ``grid.tile_size_m`` and
``grid.resolution_m``). The agent (``models/agent.zip``) with its prior
(``models/prior.skops``), the Lawnmower and the baselines fitted on this scenario
(``models/baselines``) fly that store's test tiles; where the store has training tiles, the
prior-based baselines fly again on a prior fitted on them (``…+target_prior``). Writes
``episodes.csv``, ``metrics.json``, ``transfer.json`` and ``transfer.md`` (tile-level
intervals) into ``--out`` and prints the table. Models and tile stores are read without
unpickling (see ``pipeline/evaluate.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from floodrl.cli import USER_ERRORS, error_line, stage_logging
from floodrl.config import load_params
from floodrl.experiment.transfer import markdown_report, run_transfer


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, fly the transfer and print its table; 1 on a user error."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--tiles", type=Path, required=True,
                        help="the other scenario's tile store folder (its data/tiles)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."),
                        help="repository root of the trained model (default: .)")
    parser.add_argument("--n-seeds", type=int, default=None,
                        help="episodes per tile and method (default: evaluate.n_seeds)")
    parser.add_argument("--name", default=None, help="report title (default: --out's name)")
    args = parser.parse_args(argv)
    stage_logging()
    try:
        root = args.root.resolve()
        params = load_params(args.params if args.params.is_absolute() else root / args.params)
        if args.n_seeds is not None:
            if args.n_seeds < 1:
                raise ValueError(f"--n-seeds: must be ≥ 1, got {args.n_seeds}")
            params = dataclasses.replace(
                params, evaluate=dataclasses.replace(params.evaluate, n_seeds=args.n_seeds))
        report = run_transfer(params, root, args.tiles.resolve(), args.out, args.name)
    except USER_ERRORS as error:
        print(f"error: {error_line(error)}", file=sys.stderr)
        return 1
    print(markdown_report(report), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
