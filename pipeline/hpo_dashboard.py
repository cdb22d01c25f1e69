"""Open an HPO study in optuna-dashboard, checked first, or rebuilt from its ``trials.csv``.

Usage::

    python -m pipeline.hpo_dashboard [--db URL_OR_PATH] [--study NAME] [--port 8080]
    python -m pipeline.hpo_dashboard --trials reports/hpo_cpu12/trials.csv [--out DB] [--no-serve]

Without ``--trials`` it serves the search's own study (``hpo.storage``, by default
``sqlite:///hpo/optuna.db``) once it is there; a missing, empty or non-Optuna database is one
line naming the file, and no file is created. With ``--trials`` it first rebuilds the study of a
kept report into ``--out`` (default: ``optuna.db`` beside the CSV; the study is named as in the
``mlflow.json`` there, else ``hpo.study``). The dashboard listens on 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import optuna

from floodrl.cli import USER_ERRORS, error_line
from floodrl.config import load_params, replace
from floodrl.experiment.hpo_dashboard import checked_storage, rebuild_study
from floodrl.experiment.hpo_study import HpoError, storage_url


def _study_name(trials: Path, default: str) -> str:
    """The study named by the run record beside a kept report, else ``default``."""
    record = trials.parent / "mlflow.json"
    if record.is_file():
        try:
            name = json.loads(record.read_text()).get("study")
        except (json.JSONDecodeError, AttributeError):
            name = None
        if isinstance(name, str) and name:
            return name
    return default


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, check or rebuild the study, serve it; 0 on success, 1 on a user
    error."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."))
    parser.add_argument("--db", help="storage URL or SQLite file (default: hpo.storage, or "
                        "sqlite:///hpo/optuna.db)")
    parser.add_argument("--trials", type=Path, help="rebuild the study from this trials.csv")
    parser.add_argument("--out", type=Path, help="database to rebuild into (default: "
                        "optuna.db beside --trials)")
    parser.add_argument("--study", help="study name (default: the record beside --trials, "
                        "else hpo.study)")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--no-serve", action="store_true", help="check or rebuild only")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        root = args.root.resolve()
        params = load_params(args.params if args.params.is_absolute() else root / args.params)
        if args.trials is not None:
            if args.db is not None:
                raise HpoError("--db and --trials: give one (--out names the rebuilt database)")
            trials = args.trials if args.trials.is_absolute() else root / args.trials
            out = args.out or trials.with_name("optuna.db")
            out = out if out.is_absolute() else root / out
            name = args.study or _study_name(trials, params.hpo.study)
            study = rebuild_study(trials, out, name, params.hpo, params)
            print(f"rebuilt study {name!r} ({len(study.trials)} trials) into {out}")
            url = f"sqlite:///{out.as_posix()}"
        else:
            given = args.db or params.hpo.storage
            if given and "://" not in given:
                given = f"sqlite:///{given}"
            url = storage_url(replace(params.hpo, storage=given) if given else params.hpo, root)
            checked_storage(url, args.study)
        if args.no_serve:
            return 0
        try:
            import optuna_dashboard  # optional dependency (the dev extra)
        except ImportError:
            raise HpoError("optuna-dashboard is not installed: pip install -e '.[dev]'") from None
        print(f"optuna-dashboard on http://127.0.0.1:{args.port} over {url} (Ctrl-C stops)")
        optuna_dashboard.run_server(url, host="127.0.0.1", port=args.port)
    except USER_ERRORS as error:
        print(f"error: {error_line(error)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
