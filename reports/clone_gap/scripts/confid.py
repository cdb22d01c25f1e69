"""Scratch: on the clone's own val flights, the clone's probability of its own and of the teacher's action."""
import sys
from pathlib import Path
import numpy as np
import torch as th
from floodrl.config import load_params
from floodrl.experiment.stage_inputs import load_split
from floodrl.experiment.prior_channels import attach_prior
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.methods import agent_method, greedy_factory
from floodrl.experiment.validation import validate
root = Path(sys.argv[1])
params = load_params(root / "params.yaml")
prior = PriorModel.load(root / "models/prior.skops")
val = attach_prior(load_split(params, root, "val"), prior)
clone = agent_method(root / "models/clone.zip", params, val)
g = greedy_factory(prior, params)
rec = []
class P:
    def __init__(self, t): self.t, self.s = t, None
    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        lab, self.s = self.t.predict(obs, state=self.s, episode_start=episode_start, deterministic=True)
        with th.no_grad():
            o, _ = clone.policy.obs_to_tensor(obs)
            probs = th.stack([c.probs for c in clone.policy.get_distribution(o).distribution], 1).numpy()
        a, _ = clone.predict(obs, state, episode_start, True)
        lab = np.asarray(lab)
        rec.append((probs, np.asarray(a), lab))
        return a, None
validate(lambda bank: P(g(bank)), val, params, 4)
pr = np.concatenate([r[0] for r in rec]); a = np.concatenate([r[1] for r in rec]); lab = np.concatenate([r[2] for r in rec])
p_own = np.take_along_axis(pr, a[..., None], -1)[..., 0]
p_lab = np.take_along_axis(pr, lab[..., None], -1)[..., 0]
agree = a == lab
print(f"agreement {agree.mean():.3f}; clone's p(own action): agree {p_own[agree].mean():.3f}, "
      f"disagree {p_own[~agree].mean():.3f}; p(teacher's action) where they disagree "
      f"{p_lab[~agree].mean():.3f}")
for lo, hi in ((0, .5), (.5, .7), (.7, .9), (.9, 1.01)):
    m = (p_own >= lo) & (p_own < hi)
    print(f"  clone p(own) in [{lo}, {hi}): {m.mean():.3f} of decisions, agreement {agree[m].mean():.3f}")
both = ~agree
print("teacher straight(1) share where disagree:", (lab[both] == 1).mean(), " clone straight share:", (a[both] == 1).mean())
