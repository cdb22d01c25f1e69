"""DVC stage ``evaluate``: agent and Lawnmower on every test tile × ``evaluate.n_seeds`` seeds."""

import sys

from floodrl.cli import stage_main
from floodrl.experiment.evaluate import run_evaluate

if __name__ == "__main__":
    sys.exit(stage_main(__doc__ or "", run_evaluate))
