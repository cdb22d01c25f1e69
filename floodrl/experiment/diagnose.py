"""Why fine-tuning does or does not move a cloned policy: the diagnosis of issue 12, item 3.1.

For a trained agent and the clone it started from (``models/agent.zip``, ``models/clone.zip``),
:func:`diagnose` flies the validation tiles (their dihedral variants when ``train.val_augment``,
test spawn, validation seeds) and reports, per policy:

- ``argmax`` and ``sampled``: the mean validation metrics flown with the most likely action and
  with actions sampled from the policy (what PPO's rollouts see). A sampled return far below the
  argmax return means on-policy samples explore a worse policy than the one that is kept.
- ``entropy``: the mean entropy of the action distribution per drone and decision, in nats, on
  the states the argmax flight visits (``ln 3 ≈ 1.099`` is uniform over the three actions).

and ``kl_clone_to_agent``: the mean ``KL(clone ‖ agent)`` per drone and decision on the states the
agent visits (nats; 0 when fine-tuning left the policy where it started), with the share of
decisions where the two argmax actions differ. The critic's explained variance over PPO is in
the train stage's MLflow run (SB3's ``train/explained_variance``, one point per update).

With the ``teacher`` the clone imitated (the greedy planner on the saved prior), the report also
holds the teacher's own validation metrics and, per policy, ``teacher_agreement``
(:func:`teacher_agreement`): the share of drone decisions on the policy's own argmax flights
where its action is the one the teacher takes in that state, the teacher labelling along as in
DAgger. The cloning's fit accuracy is measured on the states it was fitted on; this is the
accuracy on states it was not, so the two apart say whether the clone generalises.

A residual policy over the planner (``policy.hint_logit``: a
:class:`~floodrl.experiment.planner_hint.HintedFactory`, the agent and its step-0 model alike)
is diagnosed on the observations it flies on: at every decision a planner of the probe's own
gives the advice once, and the agent's and the clone's distributions are both read on that
advised observation.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from numpy.typing import NDArray

from floodrl.config import Params
from floodrl.experiment.planner_hint import HintedFactory, with_hint
from floodrl.experiment.rollout import LoadedAgent, MethodFactory, Predictor, controller_for
from floodrl.experiment.validation import validate
from floodrl.tile import Tile

# The metrics of a validation row kept in the diagnosis.
KEPT = ("discovery", "coverage", "episode_return", "crash_rate", "shield_rate")

# A policy diagnosed: a loaded agent, or a residual policy over the planner (its factory).
Policy = LoadedAgent | HintedFactory
PlannerFor = Callable[[Sequence[Any]], Any]


def _parts(policy: Policy) -> tuple[LoadedAgent, PlannerFor | None]:
    """The network's agent and, for a residual policy, the factory of its advising planner."""
    if isinstance(policy, HintedFactory):
        return policy.agent, policy.planner_for
    return policy, None


class _Probe:
    """A controller that flies ``pilot`` and records, at every decision, the entropy of its
    action distribution and, with a ``reference``, ``KL(reference ‖ pilot)`` and whether the two
    argmax actions differ (per drone).

    With ``planner_for`` (residual policies) it is flown through :meth:`for_bank`, which gives
    each bank of environments a planner whose advice both policies read; ``sample`` flies
    sampled actions instead of the argmax ones ``validate`` asks for.
    """

    def __init__(self, pilot: LoadedAgent, reference: LoadedAgent | None = None,
                 planner_for: PlannerFor | None = None, sample: bool = False) -> None:
        self.pilot = pilot
        self.reference = reference
        self.planner_for = planner_for
        self.planner: Any = None
        self.sample = sample
        self.entropy: list[NDArray[np.float64]] = []
        self.kl: list[NDArray[np.float64]] = []
        self.differ: list[NDArray[np.bool_]] = []

    def for_bank(self, bank: Sequence[Any]) -> _Probe:
        """This probe (the same records) with a planner of its own for ``bank``."""
        view = copy.copy(self)  # shallow: the record lists are shared
        view.planner = self.planner_for(bank) if self.planner_for is not None else None
        return view

    @property
    def flown(self) -> Predictor | MethodFactory:
        """What ``validate`` flies: the probe, or its per-bank factory for residual policies."""
        return self.for_bank if self.planner_for is not None else self

    def _categoricals(self, agent: LoadedAgent, observation: dict[str, NDArray[Any]]
                      ) -> list[th.distributions.Categorical]:
        obs, _ = agent.policy.obs_to_tensor(observation)
        dist = agent.policy.get_distribution(obs)  # type: ignore[arg-type]
        # SB3's MultiCategoricalDistribution: one Categorical per drone.
        return list(dist.distribution)  # type: ignore[attr-defined, arg-type]

    def predict(self, observation: dict[str, NDArray[Any]], state: Any = None,
                episode_start: NDArray[np.bool_] | None = None,
                deterministic: bool = True) -> tuple[NDArray[Any], Any]:
        """``pilot``'s actions ``(B, N)``; the statistics of this batch are recorded."""
        if self.planner is not None:  # once per decision: the planner advances its record
            observation = with_hint(self.planner, observation, episode_start)
        with th.no_grad():
            own = self._categoricals(self.pilot, observation)
            self.entropy.append(th.stack([c.entropy() for c in own], 1).double().numpy())
            if self.reference is not None:
                ref = self._categoricals(self.reference, observation)
                self.kl.append(th.stack([th.distributions.kl_divergence(r, c)
                                         for r, c in zip(ref, own, strict=True)], 1)
                               .double().numpy())
                self.differ.append(th.stack([r.probs.argmax(-1) != c.probs.argmax(-1)
                                             for r, c in zip(ref, own, strict=True)], 1)
                                   .numpy())
        return self.pilot.predict(observation, state, episode_start,
                                  deterministic and not self.sample)


class _Labelled:
    """A controller that flies ``pilot`` while ``teacher``, fed the same observations and episode
    starts with its own recurrent state, records whether it would take the same action (per
    drone)."""

    def __init__(self, pilot: Predictor, teacher: Predictor) -> None:
        self.pilot = pilot
        self.teacher = teacher
        self.teacher_state: Any = None
        self.agree: list[NDArray[np.bool_]] = []

    def predict(self, observation: dict[str, NDArray[Any]], state: Any = None,
                episode_start: NDArray[np.bool_] | None = None,
                deterministic: bool = True) -> tuple[NDArray[Any], Any]:
        """``pilot``'s actions ``(B, N)``; the teacher's agreement with them is recorded."""
        label, self.teacher_state = self.teacher.predict(
            observation, state=self.teacher_state, episode_start=episode_start,
            deterministic=True)
        action, state = self.pilot.predict(observation, state, episode_start, deterministic)
        self.agree.append(np.asarray(action) == np.asarray(label))
        return action, state


def teacher_agreement(pilot: Predictor | MethodFactory, teacher: MethodFactory,
                      val_tiles: Sequence[Tile], params: Params, n_seeds: int) -> float:
    """The share of drone decisions on ``pilot``'s argmax validation flights (``n_seeds``
    episodes per tile) where its action equals the action ``teacher`` takes in the same state.

    Args:
        pilot: The policy flown (or a factory building it per bank of environments).
        teacher: A factory building the labelling controller per bank (it may keep state, as
            the greedy planner does; it never flies).
        val_tiles: The tiles flown.
        params: Environment sections and spawn.
        n_seeds: Episodes per tile.
    """
    built: list[_Labelled] = []

    def make(bank: Sequence[Any]) -> _Labelled:
        labelled = _Labelled(controller_for(pilot, bank), teacher(bank))
        built.append(labelled)
        return labelled

    validate(make, val_tiles, params, n_seeds)
    return _mean([a for labelled in built for a in labelled.agree])


def _mean(chunks: Sequence[NDArray[Any]]) -> float:
    return float(np.concatenate([c.ravel() for c in chunks]).mean()) if chunks else math.nan


def same_weights(a: LoadedAgent, b: LoadedAgent) -> bool:
    """Whether two loaded agents hold the same network (the same policy class and residual
    weight ``hint_logit``, every tensor of their state equal): then they fly alike, and the
    diagnosis flies one of them."""
    if type(a.policy) is not type(b.policy) or (
            getattr(a.policy, "hint_logit", 0.0) != getattr(b.policy, "hint_logit", 0.0)):
        return False
    left, right = a.policy.state_dict(), b.policy.state_dict()
    return left.keys() == right.keys() and all(
        left[k].shape == right[k].shape and th.equal(left[k], right[k]) for k in left)


def _kept(row: dict[str, float]) -> dict[str, float]:
    return {k: round(float(row[k]), 4) for k in KEPT if k in row}


def policy_diagnosis(policy: Policy, val_tiles: Sequence[Tile], params: Params,
                     n_seeds: int) -> dict[str, Any]:
    """``argmax`` and ``sampled`` validation metrics and the mean ``entropy`` (nats per drone
    and decision) of one policy on ``val_tiles`` (``n_seeds`` episodes per tile each)."""
    agent, planner_for = _parts(policy)
    probe = _Probe(agent, planner_for=planner_for)
    argmax = validate(probe.flown, val_tiles, params, n_seeds)
    th.manual_seed(0)  # the sampled flights are reproducible
    sampled = validate(_Probe(agent, planner_for=planner_for, sample=True).flown, val_tiles,
                       params, n_seeds)
    return {"argmax": _kept(argmax), "sampled": _kept(sampled),
            "entropy": round(_mean(probe.entropy), 4)}


def diagnose(agent: Policy, clone: Policy | None, val_tiles: Sequence[Tile],
             params: Params, n_seeds: int, teacher: MethodFactory | None = None
             ) -> dict[str, Any]:
    """The diagnosis of the module docstring.

    Args:
        agent: The kept agent (a loaded agent, or a residual policy over the planner).
        clone: Its start (the behaviour clone, or the residual policy at step 0), or None where
            training started from scratch; a residual policy where the agent is one.
        val_tiles: The tiles flown (the validation tiles, variants included).
        params: All parameters (environment sections, spawn).
        n_seeds: Episodes per tile for each flight (validation seeds ``0 … n−1``).
        teacher: Optional factory of the planner the clone imitated: adds ``"teacher":
            {"argmax": {...}}`` and each policy's ``teacher_agreement``.

    Returns:
        ``{"agent": {...}, "clone": {...}, "kl_clone_to_agent": float, "argmax_differs":
        float, "clone_is_agent": bool, "n_episodes": int}`` (``clone`` and the keys after it
        only with a clone; where the two hold the same weights the clone's figures are the
        agent's, copied).

    Raises:
        ValueError: If only one of ``agent`` and ``clone`` is a residual policy.
    """
    pilot, planner_for = _parts(agent)
    if clone is not None and isinstance(clone, HintedFactory) != (planner_for is not None):
        raise ValueError("diagnose: the agent and its clone must both be residual policies "
                         "over the planner (policy.hint_logit) or neither")
    out: dict[str, Any] = {"n_episodes": len(val_tiles) * n_seeds,
                           "agent": policy_diagnosis(agent, val_tiles, params, n_seeds)}
    # Where the kept agent is its step-0 model (best_step 0) the clone's figures are the
    # agent's: they are copied, not flown again.
    same = clone is not None and same_weights(pilot, _parts(clone)[0])
    if clone is not None:
        if same:
            out["clone"] = copy.deepcopy(out["agent"])
            out["kl_clone_to_agent"], out["argmax_differs"] = 0.0, 0.0
        else:
            out["clone"] = policy_diagnosis(clone, val_tiles, params, n_seeds)
            probe = _Probe(pilot, reference=_parts(clone)[0], planner_for=planner_for)
            validate(probe.flown, val_tiles, params, n_seeds)
            out["kl_clone_to_agent"] = round(_mean(probe.kl), 5)
            out["argmax_differs"] = round(_mean(probe.differ), 4)
        out["clone_is_agent"] = same
    if teacher is not None:
        out["teacher"] = {"argmax": _kept(validate(teacher, val_tiles, params, n_seeds))}
        out["agent"]["teacher_agreement"] = round(
            teacher_agreement(agent, teacher, val_tiles, params, n_seeds), 4)
        if clone is not None:
            out["clone"]["teacher_agreement"] = (
                out["agent"]["teacher_agreement"] if same else round(
                    teacher_agreement(clone, teacher, val_tiles, params, n_seeds), 4))
    return out
