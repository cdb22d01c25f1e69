"""DVC stage ``hpo`` (``dvc --cd hpo repro``): multi-objective search, Pareto front, Fig. 4.

Usage::

    python -m pipeline.hpo [--storage URL] [--n-trials N] [--study NAME] [--timesteps N]
                           [--search-only | --select-only] [--params FILE] [--root DIR]

One machine: ``python -m pipeline.hpo`` searches until the study holds ``hpo.n_trials``
completed trials (SQLite under ``hpo/``), writes ``reports/hpo/pareto_front.csv``, retrains the
front's candidates and draws ``reports/hpo/fig4_candidates.png``. Several machines: start a
PostgreSQL database, run ``python -m pipeline.hpo --storage postgresql://user:pw@host/db
--search-only`` on each, then ``python -m pipeline.hpo --storage ... --select-only`` once.
Browse the study with ``python -m pipeline.hpo_dashboard [--db URL]`` (checked first, on 127.0.0.1).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from floodrl.cli import USER_ERRORS, error_line
from floodrl.config import load_params, replace
from floodrl.experiment.hpo import run_hpo


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and run the stage; 0 on success, 1 on a user error."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."))
    parser.add_argument("--storage", help="Optuna storage URL (default: hpo.storage, or "
                        "sqlite:///hpo/optuna.db)")
    parser.add_argument("--n-trials", type=int, help="completed trials the study should hold "
                        "(default: hpo.n_trials)")
    parser.add_argument("--study", help="study name (default: hpo.study)")
    parser.add_argument("--timesteps", type=int, help="training decisions per trial "
                        "(default: hpo.timesteps)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--search-only", action="store_true",
                      help="run trials and write the front, no retraining (a worker)")
    mode.add_argument("--select-only", action="store_true",
                      help="retrain and test the front's candidates of an existing study")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("matplotlib", "alembic", "urllib3"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        root = args.root.resolve()
        params = load_params(args.params if args.params.is_absolute() else root / args.params)
        overrides = {key: value for key, value in (
            ("storage", args.storage), ("n_trials", args.n_trials), ("study", args.study),
            ("timesteps", args.timesteps)) if value is not None}
        hpo = replace(params.hpo, **overrides)
        run_hpo(params, root, hpo, search=not args.select_only, select=not args.search_only)
    except USER_ERRORS as error:
        print(f"error: {error_line(error)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
