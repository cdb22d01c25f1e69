"""DVC stage ``figures``: the paper's Fig. 1–6 and an episode GIF into reports/figures/."""

import sys

from floodrl.cli import stage_main
from floodrl.experiment.figures import run_figures

if __name__ == "__main__":
    sys.exit(stage_main(__doc__ or "", run_figures))
