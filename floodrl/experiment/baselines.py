"""Baselines that know what the agent knows: fitted on the training tiles, evaluated beside it.

Three controllers separate the sources of a method's discovery:

* ``fixed_pattern`` — the best open-loop plan for the training tiles: dataset bias alone
  (:mod:`floodrl.planners.fixed_pattern`);
* ``prior_lawnmower`` — the Lawnmower with its lanes fitted per tile to the prior map: priors
  without search (:mod:`floodrl.planners.prior_lawnmower`);
* ``greedy_planner`` — receding-horizon search on the prior map updated by the damage channel:
  priors plus on-line search (:mod:`floodrl.planners.greedy`);
* ``greedy_value`` — the same search with a value at its leaves learned from its own returns on
  the training tiles: what learning adds to the planner (:mod:`floodrl.experiment.leaf_value`);

and :mod:`floodrl.experiment.replay` adds to every episode row (of any method) the discovery its
path would have made on the other test tiles and the difference, the *adaptation*.

This module fits what they need (:func:`fit_baselines`: the damage prior and the fixed-pattern
plan library), saves and loads it (:class:`BaselineArtifacts`, ``models/baselines``) and flies
them in one call (:func:`evaluate_baselines`); :mod:`floodrl.experiment.methods` builds the
controllers from the artifacts::

    artifacts = fit_baselines(train_tiles, val_tiles, params)          # once, training data only
    methods = {"agent": agent, "lawnmower": lawnmower_factory(...),
               **baseline_methods(artifacts, params)}
    table = run_episodes(test_tiles, methods, seeds, ...,
                         keep_trajectories=all_pairs(test_tiles, seeds))
    rows = add_adaptation(table.rows, table.trajectories, test_tiles,
                          params.sensor.footprint_m, params.reward.target_min_grade)

:func:`evaluate_baselines` does exactly this in one call.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from floodrl.config import Params
from floodrl.experiment.leaf_value import LeafValue, fit_leaf_value
from floodrl.experiment.methods import (
    FIXED_PATTERN,
    GREEDY,
    GREEDY_VALUE,
    PRIOR_LAWNMOWER,
    baseline_methods,
)
from floodrl.experiment.prior_channels import fit_prior
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.replay import add_adaptation
from floodrl.experiment.rollout import EpisodeTable, MethodFactory, Predictor, run_episodes
from floodrl.io import atomic_path, write_text_atomic
from floodrl.planners.fixed_pattern import (
    FixedPatternPlan,
    Physics,
    fit_fixed_pattern,
    formation_spawns,
    schedule_of,
)
from floodrl.planners.lawnmower import LawnmowerPlanner
from floodrl.tile import Tile

log = logging.getLogger(__name__)

BASELINE_COLUMNS = ("method", "tile_id", "seed", "coverage", "discovery", "flood_discovery",
                    "survival_steps", "crashed", "separation_mean_m", "separation_min_m",
                    "cross_tile_discovery", "adaptation")


@dataclass
class BaselineArtifacts:
    """What :func:`fit_baselines` fits on the training tiles.

    Attributes:
        prior: The damage prior (None when no method needs it).
        fixed_plan: The open-loop plan library (None when ``fixed_pattern`` is not run).
        leaf_value: The greedy planner's learned leaf value (None when ``greedy_value`` is not
            run).
        report: Fit statistics: prior validation metrics (ROC-AUC, Brier, ECE), the plan's
            training discovery, timings.
    """

    prior: PriorModel | None = None
    fixed_plan: FixedPatternPlan | None = None
    leaf_value: LeafValue | None = None
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def leaf_weights(self) -> NDArray[np.float64] | None:
        """The leaf-value weights the ``greedy_value`` planner plans with, or None."""
        return None if self.leaf_value is None else self.leaf_value.weights

    def save(self, folder: Path) -> dict[str, str]:
        """Write ``prior.skops``, ``fixed_pattern.npz``, ``leaf_value.json`` and
        ``baselines.json`` into ``folder``.

        Returns:
            Name → path of every file written.
        """
        folder = Path(folder)
        out: dict[str, str] = {}
        if self.prior is not None:
            out["prior"] = str(self.prior.save(folder / "prior.skops"))
        if self.fixed_plan is not None:
            plan = self.fixed_plan
            layout = plan.layout or (-1, 0.0, ())
            with atomic_path(folder / "fixed_pattern.npz") as tmp:
                np.savez_compressed(tmp, schedules=plan.schedules, scores=plan.scores,
                                    train_discovery=plan.train_discovery,
                                    train_coverage=plan.train_coverage,
                                    size_m=np.float64(plan.size_m),
                                    history=np.asarray(plan.history, np.float64),
                                    layout_turn=np.int64(layout[0]),
                                    layout_offset_m=np.float64(layout[1]),
                                    layout_strips=np.asarray(layout[2], np.int64))
            out["fixed_pattern"] = str(folder / "fixed_pattern.npz")
        if self.leaf_value is not None:
            out["leaf_value"] = str(self.leaf_value.save(folder / "leaf_value.json"))
        # No trailing newline and NaN kept as NaN, as the file has always been written.
        write_text_atomic(folder / "baselines.json",
                          json.dumps(self.report, indent=2, default=_json_default))
        out["report"] = str(folder / "baselines.json")
        return out

    @staticmethod
    def load(folder: Path) -> BaselineArtifacts:
        """Read what :meth:`save` wrote (missing parts stay None).

        Raises:
            ValueError: If the folder is missing or a file is corrupt.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"{folder}: baselines folder not found (run fit_baselines)")
        prior_path = folder / "prior.skops"
        prior = PriorModel.load(prior_path) if prior_path.exists() else None
        plan = None
        path = folder / "fixed_pattern.npz"
        if path.exists():
            try:
                with np.load(path) as z:
                    turn = int(z["layout_turn"])
                    plan = FixedPatternPlan(
                        schedules=z["schedules"].astype(np.int8), scores=z["scores"],
                        train_discovery=z["train_discovery"], train_coverage=z["train_coverage"],
                        size_m=float(z["size_m"]), history=z["history"].tolist(),
                        layout=None if turn < 0 else (turn, float(z["layout_offset_m"]),
                                                      tuple(int(s) for s in
                                                            z["layout_strips"])))
            except (OSError, KeyError, ValueError) as error:
                raise ValueError(f"{path}: corrupt fixed-pattern file ({error})") from None
        leaf_path = folder / "leaf_value.json"
        leaf = LeafValue.load(leaf_path) if leaf_path.exists() else None
        report: dict[str, Any] = {}
        if (folder / "baselines.json").exists():
            report = json.loads((folder / "baselines.json").read_text())
        return BaselineArtifacts(prior=prior, fixed_plan=plan, leaf_value=leaf, report=report)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def fit_baselines(train_tiles: Sequence[Tile], val_tiles: Sequence[Tile], params: Params,
                  methods: Sequence[str] | None = None,
                  prior: PriorModel | None = None) -> BaselineArtifacts:
    """Fit the prior model and the fixed pattern on the training tiles only.

    Args:
        train_tiles: The training split (fits the prior and the plan).
        val_tiles: The validation split (only scores the prior: ROC-AUC etc.).
        params: All parameters (``baselines``, ``fleet``, ``sensor``, ``spawn``, ``reward``).
        methods: Baselines to prepare (default ``params.baselines.methods``).
        prior: A prior already fitted on these training tiles (the train stage's
            ``models/prior.skops``); fitted here when None.

    Returns:
        The fitted artifacts.

    Raises:
        ValueError: Without training tiles, or when the fixed pattern's spawn is not
            ``gaussian_formation``.
    """
    if not train_tiles:
        raise ValueError("baselines: no training tiles")
    cfg = params.baselines
    methods = list(cfg.methods if methods is None else methods)
    report: dict[str, Any] = {"methods": methods}
    artifacts = BaselineArtifacts(report=report)
    if PRIOR_LAWNMOWER in methods or GREEDY in methods or GREEDY_VALUE in methods:
        artifacts.prior = fit_prior(params, train_tiles, val_tiles) if prior is None else prior
        report["prior"] = dict(artifacts.prior.report)
    if GREEDY_VALUE in methods:
        assert artifacts.prior is not None
        artifacts.leaf_value = fit_leaf_value(train_tiles, artifacts.prior, params,
                                              params.tiles.important_min_damage_px, val_tiles)
        report["greedy_value"] = {"candidate": artifacts.leaf_value.candidate,
                                  "history": artifacts.leaf_value.history}
    if FIXED_PATTERN in methods:
        if params.spawn.test != "gaussian_formation":
            raise ValueError(f"baselines.fixed_pattern: needs spawn.test=gaussian_formation, "
                             f"got {params.spawn.test!r}")
        size_px = train_tiles[0].shape[0]
        res = float(train_tiles[0].resolution_m)
        physics = Physics.of(params.fleet, params.sensor)
        nominal = formation_spawns(1, physics, size_px * res, params.spawn,
                                   np.random.default_rng(cfg.seed))[0]
        # The Lawnmower's own actions from the ideal spawn seed the search.
        lawn = schedule_of(LawnmowerPlanner(params.fleet, params.sensor, size_px * res),
                           nominal, params.fleet, params.sensor, size_px, res)
        order = np.argsort(nominal[:, 0], kind="stable")
        plan = fit_fixed_pattern(train_tiles, params.fleet, params.sensor, params.spawn,
                                 params.reward, cfg.fixed_pattern, cfg.seed,
                                 initial=[lawn[order]])
        artifacts.fixed_plan = plan
        report["fixed_pattern"] = {**plan.report, "best_score": float(plan.scores[0]),
                                   "train_discovery": float(plan.train_discovery[0]),
                                   "train_coverage": float(plan.train_coverage[0]),
                                   "history": plan.history}
        log.info("fixed pattern: training discovery %.3f", plan.train_discovery[0])
    return artifacts


def all_pairs(tiles: Sequence[Tile], seeds: Sequence[int]) -> list[tuple[str, int]]:
    """Every ``(tile_id, seed)`` of an evaluation (to keep every trajectory for the replay)."""
    return [(t.tile_id, int(s)) for t in tiles for s in seeds]


@dataclass
class BaselineResult:
    """Output of :func:`evaluate_baselines`.

    Attributes:
        rows: Per-episode rows, the evaluation's columns plus ``cross_tile_discovery`` and
            ``adaptation`` (:data:`BASELINE_COLUMNS` at least).
        table: The episode table (curves for Fig. 5, trajectories for Fig. 6).
        artifacts: The fitted prior and plan.
        decision_ms: Greedy planner decision times (milliseconds, one per env-decision).
    """

    rows: pd.DataFrame
    table: EpisodeTable
    artifacts: BaselineArtifacts
    decision_ms: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))


def evaluate_baselines(train_tiles: Sequence[Tile], val_tiles: Sequence[Tile],
                       test_tiles: Sequence[Tile], params: Params, seeds: Sequence[int],
                       extra_methods: Mapping[str, Predictor | MethodFactory] | None = None,
                       tile_classes: Mapping[str, str] | None = None,
                       artifacts: BaselineArtifacts | None = None,
                       progress: Callable[[int], None] | None = None) -> BaselineResult:
    """Fit (unless given) and fly the baselines — and any other methods — on the test tiles.

    Every method meets the same envs and spawns (:func:`run_episodes`); every trajectory is kept
    and replayed over the other test tiles for the adaptation columns.

    Args:
        train_tiles, val_tiles: Fit the baselines (validation scores the prior only).
        test_tiles: Tiles to evaluate on.
        params: All parameters.
        seeds: Episode seeds (``evaluate.seed + k``).
        extra_methods: More methods flown in the same envs (e.g. ``agent``, ``lawnmower``).
        tile_classes: ``tile_id → class`` for the ``tile_class`` column.
        artifacts: Already fitted artifacts (skips the fit).
        progress: Called after each tile and method with the episodes finished.

    Returns:
        Rows, the episode table, the artifacts and the greedy decision times.
    """
    if artifacts is None:
        artifacts = fit_baselines(train_tiles, val_tiles, params)
    factories = baseline_methods(artifacts, params)
    built: dict[str, Predictor] = {}

    def capture(name: str, factory: MethodFactory) -> MethodFactory:
        def make(bank: Sequence[Any]) -> Predictor:
            built[name] = factory(bank)
            return built[name]

        return make

    methods: dict[str, Predictor | MethodFactory] = dict(extra_methods or {})
    methods.update({name: capture(name, f) for name, f in factories.items()})
    started = time.perf_counter()
    table = run_episodes(test_tiles, methods, seeds, fleet=params.fleet, sensor=params.sensor,
                         observation=params.observation, reward=params.reward,
                         spawn=params.spawn, spawn_mode=params.spawn.test,
                         tile_classes=tile_classes,
                         deterministic=params.evaluate.deterministic,
                         keep_trajectories=all_pairs(test_tiles, seeds), progress=progress)
    rows = add_adaptation(table.rows, table.trajectories, test_tiles, params.sensor.footprint_m,
                          params.reward.target_min_grade)
    table = dataclasses.replace(table, rows=rows)
    decision = np.asarray(getattr(built.get(GREEDY), "decision_s", []), np.float64) * 1000.0
    artifacts.report["evaluation"] = {
        "wall_s": round(time.perf_counter() - started, 1),
        "n_episodes": int(len(rows)),
        "greedy_decision_ms_median": float(np.median(decision)) if decision.size else None,
        "greedy_decision_ms_p99": float(np.percentile(decision, 99)) if decision.size else None,
        "greedy_decision_ms_max": float(decision.max()) if decision.size else None,
        # Decisions with a proven way out / only without margins / in-horizon safe only / none.
        "greedy_status_counts": [int(c) for c in getattr(built.get(GREEDY), "status_counts",
                                                         [])],
    }
    return BaselineResult(rows=rows, table=table, artifacts=artifacts, decision_ms=decision)
