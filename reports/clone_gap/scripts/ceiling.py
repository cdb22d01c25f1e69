"""Scratch: how often two nearly equal greedy planners agree on the first one's flights."""
import dataclasses
import sys
from pathlib import Path

from floodrl.config import load_params
from floodrl.experiment.diagnose import teacher_agreement
from floodrl.experiment.methods import greedy_factory
from floodrl.experiment.prior_channels import attach_prior
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.stage_inputs import load_split

root = Path(sys.argv[1])
params = load_params(root / "params.yaml")
prior = PriorModel.load(root / "models/prior.skops")
val = attach_prior(load_split(params, root, "val"), prior)
g = greedy_factory(prior, params)
for field, value in (("coverage_weight", 0.011), ("lookahead_weight", 0.275), ("update_strength", 4.4)):
    cfg = dataclasses.replace(params.baselines.greedy, **{field: value})
    p2 = dataclasses.replace(params, baselines=dataclasses.replace(params.baselines, greedy=cfg))
    g2 = greedy_factory(prior, p2)
    a = teacher_agreement(g2, g, val, params, 4)
    print(f"{field} x1.1: agreement with the default planner {a:.3f}", flush=True)
