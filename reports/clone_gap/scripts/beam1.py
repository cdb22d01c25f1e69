"""Scratch: the greedy planner with beam 1 (each drone's own best sequence, no joint choice) vs default, val tiles."""
import dataclasses
import sys
from pathlib import Path

from floodrl.config import load_params
from floodrl.experiment.methods import greedy_factory
from floodrl.experiment.prior_channels import attach_prior
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.rollout import run_episodes
from floodrl.experiment.stage_inputs import load_split

root = Path(sys.argv[1])
params = load_params(root / "params.yaml")
prior = PriorModel.load(root / "models/prior.skops")
val = attach_prior(load_split(params, root, "val"), prior)
methods = {"greedy": greedy_factory(prior, params)}
for beam in (1, 2):
    cfg = dataclasses.replace(params.baselines.greedy, beam=beam)
    p2 = dataclasses.replace(params, baselines=dataclasses.replace(params.baselines, greedy=cfg))
    methods[f"beam{beam}"] = greedy_factory(prior, p2)
t = run_episodes(val, methods, [params.evaluate.seed + k for k in range(8)], fleet=params.fleet,
                 sensor=params.sensor, observation=params.observation, reward=params.reward,
                 spawn=params.spawn, spawn_mode=params.spawn.test)
r = t.rows
print(r.groupby("method")[["coverage", "shield_rate"]].mean().join(
    r.dropna(subset=["discovery"]).groupby("method")[["discovery"]].mean()))
