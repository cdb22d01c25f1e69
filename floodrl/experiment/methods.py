"""The controllers the experiment compares, by name, and the factories that build them.

A *method* is what :func:`floodrl.experiment.rollout.run_episodes` flies: a ready controller
with SB3's batched ``predict`` (the trained agent) or a :data:`~floodrl.experiment.rollout.
MethodFactory` building one for a bank of environments (the planners, which need the map size
and, for the prior-based ones, the tiles the bank plays). Training (the Lawnmower beside each
validation, the imitation teacher), evaluation, HPO and the figures all take their methods from
here:

* :data:`AGENT` — the trained agent (:func:`agent_method`);
* :data:`CLONE` — its start, the behaviour clone of ``train.imitation`` (the same loader);
* :data:`LAWNMOWER` — the boustrophedon sweep of the paper (:func:`lawnmower_factory`);
* :data:`FIXED_PATTERN`, :data:`PRIOR_LAWNMOWER`, :data:`GREEDY`, :data:`GREEDY_VALUE` — the
  baselines built from the artifacts :func:`floodrl.experiment.baselines.fit_baselines` fits on
  the training tiles (:func:`baseline_methods`; the last is the greedy planner with the leaf
  value of :mod:`floodrl.experiment.leaf_value`);
* the imitation teacher of ``train.imitation`` (:func:`imitation_teacher`), the greedy planner.

The prior-based planners see the prior map through :class:`PriorMaps`, which reads only the
*static layers* (infrastructure, DEM) of the tile an env plays; the hidden damage of a test tile
never reaches them.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from floodrl import paths
from floodrl.config import Params
from floodrl.experiment.planner_hint import HintedFactory
from floodrl.experiment.prior_channels import fit_prior
from floodrl.experiment.prior_model import PriorModel, static_layers
from floodrl.experiment.rollout import (
    LoadedAgent,
    MethodFactory,
    ModelFileError,
    Predictor,
    load_agent,
)
from floodrl.planners.fixed_pattern import FixedPatternPlan, FixedPatternPlanner
from floodrl.planners.greedy import GreedyPlanner
from floodrl.planners.lawnmower import LawnmowerPlanner
from floodrl.planners.prior_lawnmower import PriorLawnmowerPlanner
from floodrl.sim.env import FleetCoverageEnv
from floodrl.tile import Tile

# Method names: the ``method`` column of the episode table and the keys of ``baselines.methods``.
AGENT = "agent"
CLONE = "clone"  # the agent's policy at step 0: the clone of train.imitation
LAWNMOWER = "lawnmower"
FIXED_PATTERN = "fixed_pattern"
PRIOR_LAWNMOWER = "prior_lawnmower"
GREEDY = "greedy_planner"
GREEDY_VALUE = "greedy_value"  # the greedy planner + a leaf value learned from training returns


class FittedBaselines(Protocol):
    """What the baseline factories read of the fitted artifacts.

    :class:`floodrl.experiment.baselines.BaselineArtifacts` is one; the teacher builds the
    greedy planner from a prior alone.
    """

    @property
    def prior(self) -> PriorModel | None:
        """The damage prior, or None when not fitted."""
        ...

    @property
    def fixed_plan(self) -> FixedPatternPlan | None:
        """The open-loop plan library, or None when not fitted."""
        ...

    @property
    def leaf_weights(self) -> NDArray[np.float64] | None:
        """The greedy planner's learned leaf-value weights (as planned with), or None."""
        ...


def agent_method(model_path: Path, params: Params, tiles: Sequence[Tile],
                 prior: PriorModel | None = None) -> LoadedAgent | HintedFactory:
    """The trained agent at ``model_path``, read for the environment it will fly (nothing in
    the file is unpickled, see :func:`~floodrl.experiment.rollout.load_agent`).

    Args:
        model_path: The SB3 PPO zip (``models/agent.zip``).
        params: All parameters (the environment sections build the probe env; ``baselines``
            the planner of a residual policy).
        tiles: The tiles to fly; the first one builds a probe env with ``spawn.test``.
        prior: The prior saved beside the model, already read (a residual policy's planner
            uses it); read from ``prior.skops`` beside the model when None and needed.

    Returns:
        The loaded model (a :class:`~floodrl.experiment.rollout.Predictor`), or for a residual
        policy over the greedy planner (:mod:`floodrl.experiment.planner_hint`) a factory
        giving it, per bank of environments, a planner on the prior saved beside it
        (``prior.skops``).

    Raises:
        ModelFileError: If the model is missing, corrupt or made for another environment, or
            a residual policy has no readable prior beside it.
    """
    agent = load_agent(model_path, probe_env(params, tiles))
    if not agent.policy.hint_logit:
        return agent
    if prior is not None:
        return HintedFactory(agent, greedy_factory(prior, params))
    prior_path = Path(model_path).parent / paths.PRIOR.name
    try:
        prior = PriorModel.load(prior_path)
    except (OSError, ValueError) as error:
        raise ModelFileError(f"{prior_path}: a residual policy over the greedy planner needs "
                             f"the prior it was trained with ({error})") from None
    return HintedFactory(agent, greedy_factory(prior, params))


def probe_env(params: Params, tiles: Sequence[Tile]) -> FleetCoverageEnv:
    """An environment on the first of ``tiles`` with ``spawn.test`` (its spaces are those of
    every environment the agent flies; its observations those of an evaluation)."""
    return FleetCoverageEnv(list(tiles[:1]), fleet=params.fleet, sensor=params.sensor,
                            observation=params.observation, reward=params.reward,
                            spawn=params.spawn, spawn_mode=params.spawn.test)


def lawnmower_factory(params: Params, map_size_m: float) -> MethodFactory:
    """A factory building the Lawnmower for a bank of environments.

    Args:
        params: All parameters (``fleet``, ``sensor``).
        map_size_m: Side of the (square) tiles, metres.
    """
    def make(bank: Sequence[Any]) -> Predictor:
        return LawnmowerPlanner(params.fleet, params.sensor, map_size_m)

    return make


class PriorMaps:
    """Prior maps of the tiles a bank of envs plays, from their static layers only (cached).

    Args:
        model: The fitted prior.
        bank: The environments (:class:`~floodrl.sim.env.FleetCoverageEnv`) of one evaluation;
            env ``i``'s current tile is read from its simulator.
        max_cached: Predicted maps kept (least recently used dropped first; 4 MB each at
            1,000 × 1,000 px). The default, ``max(16, 2 × len(bank))``, holds every env's
            current and previous tile, so memory does not grow with the tiles a long training
            run draws.
    """

    def __init__(self, model: PriorModel, bank: Sequence[Any], max_cached: int | None = None
                 ) -> None:
        self.model = model
        self.bank = list(bank)
        self.max_cached = max(16, 2 * len(self.bank)) if max_cached is None else max_cached
        if self.max_cached < 1:
            raise ValueError(f"PriorMaps: max_cached must be >= 1, got {self.max_cached}")
        self._cache: OrderedDict[str, NDArray[np.float32]] = OrderedDict()

    def tile_of(self, env_index: int) -> Tile:
        """The tile env ``env_index`` is playing."""
        env = self.bank[env_index]
        sim = getattr(env, "sim", None)
        if sim is None:
            raise ValueError(f"prior hook: env {env_index} has no simulator (expected a "
                             "FleetCoverageEnv)")
        return sim.tiles[int(sim.env_tile[0])]

    def __call__(self, env_index: int) -> NDArray[np.float32]:
        """``(H, W)`` prior of env ``env_index``'s tile (static layers only).

        A tile that carries its prior (``Tile.prior``, attached from this same model by
        :func:`floodrl.experiment.prior_channels.attach_prior`, and turned with the tile by
        :mod:`floodrl.experiment.augment`, which the model's distance and density features
        commute with) is used as it is: predicting every dihedral variant again cost the
        imitation stage minutes.
        """
        tile = self.tile_of(env_index)
        if tile.prior is not None:
            return np.ascontiguousarray(tile.prior, np.float32)  # a variant's is a view
        static = static_layers(tile)
        if static.tile_id in self._cache:
            self._cache.move_to_end(static.tile_id)
            return self._cache[static.tile_id]
        prior = self.model.predict_map(static)
        self._cache[static.tile_id] = prior
        if len(self._cache) > self.max_cached:
            self._cache.popitem(last=False)
        return prior


def _map_size(bank: Sequence[Any]) -> tuple[float, float, float]:
    """Width and height (metres) and pixel size (metres) of the tiles a bank of envs plays."""
    sim = bank[0].sim
    return float(sim.map_w), float(sim.map_h), float(sim.res)


def fixed_pattern_factory(plan: FixedPatternPlan, params: Params) -> MethodFactory:
    """A factory building the fixed-pattern planner that flies ``plan``."""
    def make(bank: Sequence[Any]) -> Predictor:
        w, _, res = _map_size(bank)
        return FixedPatternPlanner(plan, params.fleet, params.sensor, w,
                                   params.baselines.fixed_pattern, res)

    return make


def prior_lawnmower_factory(prior: PriorModel, params: Params) -> MethodFactory:
    """A factory building the Lawnmower with lanes fitted to ``prior`` per tile."""
    def make(bank: Sequence[Any]) -> Predictor:
        w, h, res = _map_size(bank)
        return PriorLawnmowerPlanner(params.fleet, params.sensor, (w, h),
                                     params.baselines.prior_lawnmower, PriorMaps(prior, bank), res)

    return make


def greedy_factory(prior: PriorModel, params: Params,
                   leaf_weights: NDArray[np.floating] | None = None) -> MethodFactory:
    """A factory building the receding-horizon greedy planner on ``prior`` (warmed up), with
    ``leaf_weights`` at its search leaves when given
    (:meth:`floodrl.planners.greedy.Search.with_leaf_value`)."""
    def make(bank: Sequence[Any]) -> GreedyPlanner:
        w, h, res = _map_size(bank)
        planner = GreedyPlanner(params.fleet, params.sensor, params.observation, (w, h),
                                params.baselines.greedy, PriorMaps(prior, bank), res,
                                params.reward.target_min_grade)
        if leaf_weights is not None:
            planner.search = planner.search.with_leaf_value(np.asarray(leaf_weights))
        planner.warmup()
        return planner

    return make


def baseline_methods(artifacts: FittedBaselines, params: Params,
                     methods: Sequence[str] | None = None) -> dict[str, MethodFactory]:
    """Factories building each baseline for a bank of envs (the form ``run_episodes`` takes).

    Args:
        artifacts: The fitted prior and plan.
        params: All parameters.
        methods: Baselines to build (default ``params.baselines.methods``), in this order.

    Raises:
        ValueError: When a method's artifact is missing (fit it first).
    """
    methods = list(params.baselines.methods if methods is None else methods)
    out: dict[str, MethodFactory] = {}
    if FIXED_PATTERN in methods:
        plan = artifacts.fixed_plan
        if plan is None:
            raise ValueError("baselines: fixed_pattern has no fitted plan (run fit_baselines)")
        out[FIXED_PATTERN] = fixed_pattern_factory(plan, params)
    for name in (PRIOR_LAWNMOWER, GREEDY, GREEDY_VALUE):
        if name in methods and artifacts.prior is None:
            raise ValueError(f"baselines: {name} needs the prior model (run fit_baselines)")
    if GREEDY_VALUE in methods and artifacts.leaf_weights is None:
        raise ValueError(f"baselines: {GREEDY_VALUE} needs the fitted leaf value (run "
                         "fit_baselines)")
    prior = artifacts.prior
    if PRIOR_LAWNMOWER in methods and prior is not None:
        out[PRIOR_LAWNMOWER] = prior_lawnmower_factory(prior, params)
    if GREEDY in methods and prior is not None:
        out[GREEDY] = greedy_factory(prior, params)
    if GREEDY_VALUE in methods and prior is not None:
        out[GREEDY_VALUE] = greedy_factory(prior, params, artifacts.leaf_weights)
    return out


def imitation_teacher(params: Params, train_tiles: Sequence[Tile], val_tiles: Sequence[Tile],
                      prior: PriorModel | None = None) -> MethodFactory | None:
    """The controller factory ``train.imitation`` names (the greedy planner), or None for
    ``none``.

    The teacher flies on ``prior`` when given; otherwise its prior map is fitted on the
    training tiles (``val_tiles`` only score it) when the factory is first called, so a resumed
    run, which has its clone in the checkpoint and never calls it, fits nothing.
    """
    if params.train.imitation == "none":
        return None
    fitted: list[PriorModel] = [] if prior is None else [prior]

    def factory(bank: Sequence[Any]) -> Predictor:
        if not fitted:  # once, at the first call: DAgger calls the factory every round
            fitted.append(fit_prior(params, train_tiles, val_tiles))
        return greedy_factory(fitted[0], params)(bank)

    return factory
