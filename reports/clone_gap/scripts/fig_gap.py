"""Scratch: Fig. 6 of greedy vs clone on the validation tiles where the clone loses most."""
import sys
from pathlib import Path

from floodrl.config import load_params
from floodrl.experiment.figures_episode import fig6_trajectories
from floodrl.experiment.methods import agent_method, greedy_factory
from floodrl.experiment.prior_channels import attach_prior
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.rollout import run_episodes
from floodrl.experiment.stage_inputs import load_split

root = Path(sys.argv[1]); out = Path(sys.argv[2]); ids = sys.argv[3].split(","); seed = int(sys.argv[4])
params = load_params(root / "params.yaml")
prior = PriorModel.load(root / "models/prior.skops")
val = [t for t in attach_prior(load_split(params, root, "val"), prior) if t.tile_id in ids]
methods = {"greedy_planner": greedy_factory(prior, params),
           "clone": agent_method(root / "models/clone.zip", params, val)}
tab = run_episodes(val, methods, [seed], fleet=params.fleet, sensor=params.sensor,
                   observation=params.observation, reward=params.reward, spawn=params.spawn,
                   spawn_mode=params.spawn.test, keep_trajectories=[(t.tile_id, seed) for t in val])
r = tab.rows
for t in val:
    sc = {m: {"discovery": float(r[(r.method == m) & (r.tile_id == t.tile_id)].discovery.iloc[0]),
              "coverage": float(r[(r.method == m) & (r.tile_id == t.tile_id)].coverage.iloc[0])}
          for m in methods}
    fig6_trajectories(t, {m: tab.trajectories[(m, t.tile_id, seed)] for m in methods},
                      out / f"gap_{t.tile_id}_s{seed}.png", footprint_m=params.sensor.footprint_m,
                      scores=sc)
    print(t.tile_id, sc)
