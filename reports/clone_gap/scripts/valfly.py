"""Scratch: fly greedy and each run's clone/agent on the validation tiles, same episodes.

usage: valfly.py OUT.csv NSEEDS RUN_DIR[:model] ...   (params/prior from the first run dir)
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from floodrl.config import load_params
from floodrl.experiment.methods import agent_method, greedy_factory
from floodrl.experiment.prior_channels import attach_prior
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.rollout import run_episodes
from floodrl.experiment.stage_inputs import load_split

out, nseeds, runs = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
root = Path(runs[0].split(":")[0])
params = load_params(root / "params.yaml")
prior = PriorModel.load(root / "models/prior.skops")
split = sys.argv[0] and __import__("os").environ.get("SPLIT", "val")
val = attach_prior(load_split(params, root, split), prior)
methods = {}
if __import__("os").environ.get("GREEDY", "1") == "1":
    methods["greedy"] = greedy_factory(prior, params)
for r in runs:
    d, _, m = r.partition(":")
    m = m or "clone"
    methods[f"{Path(d).name}:{m}"] = agent_method(Path(d) / "models" / f"{m}.zip", params, val)
seeds = [params.evaluate.seed + k for k in range(nseeds)]
t0 = time.time()
t = run_episodes(val, methods, seeds, fleet=params.fleet, sensor=params.sensor,
                 observation=params.observation, reward=params.reward, spawn=params.spawn,
                 spawn_mode=params.spawn.test)
rows = t.rows
rows.to_csv(out)
dmg = rows[rows.tile_class != "empty"] if "empty" in set(rows.tile_class) else rows
print(f"{time.time()-t0:.0f} s")
print(rows.groupby("method")[["coverage", "shield_rate"]].mean().join(
    rows.dropna(subset=["discovery"]).groupby("method")[["discovery"]].mean()))
