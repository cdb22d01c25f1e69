"""Scratch: fly a run's clone on val (and some train) tiles; the greedy teacher labels each state.
usage: agree.py RUN_DIR [model] [nseeds]"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from floodrl.config import load_params
from floodrl.experiment.methods import agent_method, greedy_factory
from floodrl.experiment.prior_channels import attach_prior
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.rollout import run_episodes
from floodrl.experiment.stage_inputs import load_split, open_split

root = Path(sys.argv[1]); model = sys.argv[2] if len(sys.argv) > 2 else "clone"
nseeds = int(sys.argv[3]) if len(sys.argv) > 3 else 4
params = load_params(root / "params.yaml")
prior = PriorModel.load(root / "models/prior.skops")

class Probe:
    def __init__(self, pilot, teacher):
        self.pilot, self.teacher, self.tstate = pilot, teacher, None
        self.hits = []
    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        t, self.tstate = self.teacher.predict(obs, state=self.tstate, episode_start=episode_start,
                                             deterministic=True)
        a, s = self.pilot.predict(obs, state, episode_start, deterministic)
        self.hits.append((np.asarray(a) == np.asarray(t)).ravel())
        return a, s

def run(tiles, tag):
    pilot = agent_method(root / "models" / f"{model}.zip", params, tiles)
    probes = []
    gf = greedy_factory(prior, params)
    def make(bank):
        p = Probe(pilot, gf(bank)); probes.append(p); return p
    t0 = time.time()
    tab = run_episodes(tiles, {"m": make}, [params.evaluate.seed + k for k in range(nseeds)],
                       fleet=params.fleet, sensor=params.sensor, observation=params.observation,
                       reward=params.reward, spawn=params.spawn, spawn_mode=params.spawn.test)
    hits = np.concatenate([np.concatenate(p.hits) for p in probes])
    r = tab.rows
    print(f"{tag}: agreement {hits.mean():.3f} over {hits.size} drone decisions; discovery "
          f"{r.discovery.dropna().mean():.3f} coverage {r.coverage.mean():.3f} ({time.time()-t0:.0f} s)",
          flush=True)

val = attach_prior(load_split(params, root, "val"), prior)
run(val, "val")
tr = open_split(params, root, "train", 64)
rng = np.random.default_rng(0)
picked = []
for i in rng.permutation(len(tr)):
    t = tr[int(i)]
    if (t.damage >= params.reward.target_min_grade).sum() > 2000:
        picked.append(t)
    if len(picked) == 14:
        break
run(attach_prior(picked, prior), "train")
