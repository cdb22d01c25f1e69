"""Scratch: the clone with a joint 27-way action head (one Categorical over the fleet's joint
action) instead of one per drone; same demonstrations, epochs and DAgger as the train stage.
usage: joint.py RUN_DIR (a study clone whose models/prior.skops exists)"""
from __future__ import annotations
import sys, time
from pathlib import Path
import numpy as np
import torch as th
from floodrl.config import load_params
from floodrl.experiment.stage_inputs import open_split, load_split
from floodrl.experiment.prior_channels import attach_prior, attach_prior_lazily
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.methods import greedy_factory
from floodrl.experiment.imitation import clone_behaviour, collect_demonstrations
from floodrl.experiment.train import training_tile_list
from floodrl.experiment.diagnose import teacher_agreement
from floodrl.experiment.validation import validate
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim.env import FleetCoverageEnv

root = Path(sys.argv[1])
params = load_params(root / "params.yaml"); cfg = params.train
prior = PriorModel.load(root / "models/prior.skops")
train = attach_prior_lazily(open_split(params, root, "train", cfg.tile_cache), prior)
val = attach_prior(load_split(params, root, "val"), prior)
tiles = training_tile_list(train, params)
env = FleetCoverageEnv(val, fleet=params.fleet, sensor=params.sensor, observation=params.observation,
                       reward=params.reward, spawn=params.spawn)
th.manual_seed(cfg.seed)
base = FleetPolicy(env.observation_space, env.action_space, lambda _: 1e-4, **policy_kwargs("fast"))
N = params.fleet.n_drones
W = th.tensor([3 ** (N - 1 - d) for d in range(N)])


class JointDist:
    def __init__(self, logits):
        self.c = th.distributions.Categorical(logits=logits)
    def log_prob(self, target):
        return self.c.log_prob((target * W).sum(-1))
    def _decode(self, idx):
        return th.stack([(idx // int(W[d])) % 3 for d in range(N)], -1)
    def mode(self):
        return self._decode(self.c.probs.argmax(-1))
    def sample(self):
        return self._decode(self.c.sample())


class Joint(th.nn.Module):
    def __init__(self, base):
        super().__init__()
        self.base = base
        self.head = th.nn.Linear(base.mlp_extractor.latent_dim_pi, 3 ** N)
        self.device = base.device
    def set_training_mode(self, mode):
        self.train(mode)
    def get_distribution(self, obs):
        f = self.base.extract_features(obs)
        if isinstance(f, tuple):
            f = f[0]
        return JointDist(self.head(self.base.mlp_extractor.forward_actor(f)))
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        with th.no_grad():
            o, _ = self.base.obs_to_tensor(observation)
            d = self.get_distribution(o)
            a = d.mode() if deterministic else d.sample()
        return a.numpy(), None


policy = Joint(base)
teacher = greedy_factory(prior, params)
resample = base.features_extractor.resample
t0 = time.time()
demos = collect_demonstrations(tiles, teacher, cfg.imitation_episodes, params, cfg.seed, resample=resample)
show = lambda e, l, a: print(f"epoch {e} loss {l:.3f} acc {a:.3f}", flush=True)
clone_behaviour(policy, demos, cfg.imitation_epochs, params.ppo.batch_size, cfg.imitation_lr, cfg.seed, show)
dep = cfg.imitation_epochs if cfg.dagger_epochs is None else cfg.dagger_epochs
for r in range(cfg.dagger_rounds):
    flown = collect_demonstrations(tiles, teacher, cfg.dagger_episodes, params, cfg.seed + 1 + r,
                                   pilot=policy, resample=resample)
    demos = demos + flown
    clone_behaviour(policy, demos, dep, params.ppo.batch_size, cfg.imitation_lr, cfg.seed + 1 + r, show)
print(f"trained in {time.time() - t0:.0f} s", flush=True)
policy.set_training_mode(False)
v = validate(policy, val, params, 1)
print("val (no variants, 1 seed) disc/cov/shield", round(v["discovery"], 4), round(v["coverage"], 4), round(v["shield_rate"], 4), flush=True)
a = teacher_agreement(policy, teacher, val, params, 4)
from floodrl.experiment.rollout import run_episodes
t = run_episodes(val, {"joint": policy}, [params.evaluate.seed + k for k in range(8)], fleet=params.fleet,
                 sensor=params.sensor, observation=params.observation, reward=params.reward,
                 spawn=params.spawn, spawn_mode=params.spawn.test)
rw = t.rows
print(f"agreement {a:.3f}; val flights (8 seeds) disc {rw.discovery.dropna().mean():.4f} cov "
      f"{rw.coverage.mean():.4f} shield {rw.shield_rate.mean():.4f}", flush=True)
rw.to_csv("/work/exp2/val_joint.csv")
