"""The common frame of every ``pipeline`` CLI: params, logging, one-line errors."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from floodrl.config import ConfigError, Params, load_params

# Errors a user can act on: printed as one line, exit status 1, no traceback. OSError covers a
# read-only folder or a full disk (``error: reports/eval/episodes.csv: permission denied``).
USER_ERRORS: tuple[type[BaseException], ...] = (
    ConfigError,
    ValueError,
    FileNotFoundError,
    RuntimeError,
    OSError,
)


def error_line(error: BaseException) -> str:
    """The one-line message of a user error (without the ``error:`` prefix).

    An :class:`OSError` from the system names its file (relative to the working folder when it
    lies inside it) and the problem in lower case: ``reports/metrics.json: permission denied``.
    """
    if isinstance(error, OSError) and error.strerror and isinstance(error.filename, str):
        name = error.filename
        relative = os.path.relpath(name)
        if relative != os.pardir and not relative.startswith(os.pardir + os.sep):
            name = relative
        problem = error.strerror[:1].lower() + error.strerror[1:]
        return f"{name}: {problem}"
    return str(error)


def stage_logging() -> None:
    """INFO logging as the stage CLIs print it, with the geodata and plotting libraries'
    chatter held to warnings."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("pyogrio", "fiona", "rasterio", "matplotlib"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def stage_main(
    description: str, run: Callable[[Params, Path], Any], argv: list[str] | None = None
) -> int:
    """Parse ``--params``/``--root``, validate the params once, run one stage.

    Args:
        description: One line for ``--help``.
        run: The stage: ``run(params, root)``.
        argv: Arguments (default: ``sys.argv[1:]``).

    Returns:
        Process exit status (0 on success, 1 on a user error).
    """
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."))
    args = parser.parse_args(argv)
    stage_logging()
    try:
        params = load_params(
            args.root / args.params if not args.params.is_absolute() else args.params
        )
        run(params, args.root.resolve())
    except USER_ERRORS as error:
        print(f"error: {error_line(error)}", file=sys.stderr)
        return 1
    return 0
