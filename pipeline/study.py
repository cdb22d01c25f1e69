"""The study over training seeds: several runs' test episodes aggregated into reports/study/.

Usage::

    python -m pipeline.study --dvc-exps [NAME ...] [--baseline REV]
    python -m pipeline.study --runs DIR [DIR ...]
                             [--out DIR] [--n-boot N] [--seed S] [--confidence C] [--root DIR]
                             [--subject METHOD]

``--dvc-exps`` reads every finished DVC experiment of the repository at ``--root`` (or the named
ones) from its Git ref: run the seeds first with ``dvc exp run --queue -S train.seed=K`` for each
``K`` and ``dvc queue start``. ``--runs`` reads folders that each hold ``reports/eval/
episodes.csv`` (and ``reports/train/metrics.json``, ``params.yaml`` when present). Both may be
given together. ``--subject`` studies another method than the agent (its pairs then read
``<subject>-greedy_planner`` …). Writes ``reports/study/`` whole (see
:mod:`floodrl.experiment.study`) and prints its tables.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from floodrl import paths
from floodrl.cli import USER_ERRORS
from floodrl.experiment.study import (
    AGENT,
    BOOT_SEED,
    CONFIDENCE,
    N_BOOT,
    read_dvc_experiments,
    read_run_dir,
    summary_markdown,
    write_study,
)


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and write the study; 0 on success, 1 on a user error."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("."),
                        help="repository root (default: .)")
    parser.add_argument("--runs", type=Path, nargs="+", default=[], metavar="DIR",
                        help="run folders, each holding reports/eval/episodes.csv")
    parser.add_argument("--dvc-exps", nargs="*", default=None, metavar="NAME",
                        help="read finished DVC experiments (all, or these names/refs/commits)")
    parser.add_argument("--baseline", help="with --dvc-exps: only experiments of this baseline "
                        "commit (needed when experiments of several baselines exist)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"output folder (default: <root>/{paths.STUDY_DIR.as_posix()})")
    parser.add_argument("--n-boot", type=int, default=N_BOOT,
                        help=f"bootstrap resamples (default {N_BOOT})")
    parser.add_argument("--seed", type=int, default=BOOT_SEED,
                        help=f"bootstrap seed (default {BOOT_SEED})")
    parser.add_argument("--confidence", type=float, default=CONFIDENCE,
                        help=f"interval level (default {CONFIDENCE})")
    parser.add_argument("--subject", default=AGENT,
                        help=f"the method compared with the others (default {AGENT}; e.g. "
                        "greedy_value)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("matplotlib").setLevel(logging.WARNING)
    try:
        root = args.root.resolve()
        if not args.runs and args.dvc_exps is None:
            raise ValueError("study: give --runs DIR ... or --dvc-exps")
        if args.n_boot < 1:
            raise ValueError(f"--n-boot: must be ≥ 1, got {args.n_boot}")
        if not 0 < args.confidence < 1:
            raise ValueError(f"--confidence: must be in (0, 1), got {args.confidence}")
        names = [d.resolve().name for d in args.runs]
        runs = [read_run_dir(d, name if names.count(name) == 1 else str(d))
                for d, name in zip(args.runs, names, strict=True)]
        if args.dvc_exps is not None:
            runs += read_dvc_experiments(root, args.dvc_exps, args.baseline)
        out = args.out if args.out is not None else root / paths.STUDY_DIR
        summary = write_study(runs, out, args.n_boot, args.seed, args.confidence,
                              subject=args.subject)
    except USER_ERRORS as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    logging.getLogger(__name__).info("wrote %s", out)
    print(summary_markdown(summary), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
