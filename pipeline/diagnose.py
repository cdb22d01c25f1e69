"""Diagnose the trained agent against its start: sampled vs argmax return, entropy, KL drift.

Usage::

    python -m pipeline.diagnose [--params params.yaml] [--root .] [--n-seeds N]

Reads ``models/agent.zip`` and, where the train stage cloned a planner, ``models/clone.zip``
(without unpickling), flies the validation tiles (never the test tiles) and writes
``reports/train/diagnosis.json`` (:mod:`floodrl.experiment.diagnose`), and prints it. Where
``train.imitation`` names a teacher, or the agent is a residual policy over the planner
(``policy.hint_logit``), the greedy planner (flown on ``models/prior.skops``) is flown too and
labels both policies' flights (its validation metrics and their ``teacher_agreement``). Not a
DVC stage: it adds validation flights that ``make repro`` does not need.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from floodrl import paths
from floodrl.cli import USER_ERRORS, error_line
from floodrl.config import load_params
from floodrl.experiment.diagnose import diagnose
from floodrl.experiment.methods import agent_method, greedy_factory
from floodrl.experiment.planner_hint import HintedFactory
from floodrl.experiment.prior_channels import context_tiles, saved_prior
from floodrl.experiment.stage_inputs import load_split
from floodrl.experiment.train import validation_tiles
from floodrl.io import write_atomic


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, diagnose and write the report; 1 on a user error."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."))
    parser.add_argument("--n-seeds", type=int, default=None,
                        help="episodes per validation tile and flight (default: train.eval_seeds)")
    args = parser.parse_args(argv)
    try:
        root = args.root.resolve()
        params = load_params(args.params if args.params.is_absolute() else root / args.params)
        n_seeds = params.train.eval_seeds if args.n_seeds is None else args.n_seeds
        if n_seeds < 1:
            raise ValueError(f"--n-seeds: must be ≥ 1, got {n_seeds}")
        prior = saved_prior(root)
        tiles = validation_tiles(context_tiles(load_split(params, root, "val"),
                                               params.observation, root / paths.PRIOR, prior),
                                 params)
        agent = agent_method(root / paths.MODEL, params, tiles, prior)
        clone = (agent_method(root / paths.CLONE, params, tiles, prior)
                 if (root / paths.CLONE).is_file() else None)
        teacher = None
        if isinstance(agent, HintedFactory):
            # The planner whose advice the residual policy corrects, on the prior already read.
            teacher = agent.planner_for
        elif params.train.imitation != "none" and prior is not None:
            teacher = greedy_factory(prior, params)
        report = diagnose(agent, clone, tiles, params, n_seeds, teacher)
    except USER_ERRORS as error:
        print(f"error: {error_line(error)}", file=sys.stderr)
        return 1
    text = json.dumps(report, indent=2) + "\n"
    write_atomic(root / paths.DIAGNOSIS, lambda tmp: tmp.write_text(text))
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
