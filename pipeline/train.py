"""DVC stage ``train``: PPO on the training tiles, best model kept on the validation tiles.

It resumes from models/checkpoints, whose model.zip is a pickle that this stage wrote (the rest
of the run state, resume.npz, is read without pickles): loading a crafted one runs code, so never
put checkpoints there that you do not trust (delete the folder to start afresh).
"""

import sys

from floodrl.cli import stage_main
from floodrl.experiment.train import run_train

if __name__ == "__main__":
    sys.exit(stage_main(__doc__ or "", run_train))
