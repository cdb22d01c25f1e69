"""DVC stage ``train``: PPO on the training tiles, best model kept on the validation tiles."""

import sys

from floodrl.cli import stage_main
from floodrl.experiment.train import run_train

if __name__ == "__main__":
    sys.exit(stage_main(__doc__ or "", run_train))
