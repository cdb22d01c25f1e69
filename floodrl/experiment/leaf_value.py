"""A value at the greedy planner's search leaves, chosen by the planner's returns on training tiles.

The greedy planner (:mod:`floodrl.planners.greedy`) searches 4 decisions (3.2 s) of a 45 s
mission; beyond that horizon it sees only a short corridor ahead. Its *leaf value* adds, at the
last pose of every searched plan, ``w · φ``: ``φ`` the planner's own value map (prior plus
revealed damage, never the hidden damage) summed over the drone's own cells in distance rings ×
bearing sectors (:func:`floodrl.planners.greedy.leaf_features`), ``w`` = scale × ring weight ×
sector weight.

Which ``w`` is learned from the environment's returns on the training tiles by successive
halving (Jamieson and Talwalkar 2016) over the candidates of ``baselines.greedy_value`` (every
scale × sector profile, and the plain planner, ``w = 0``): each round flies the survivors on
fresh training tiles and seeds (the same for all), ranks them by their mean discovery over all
rounds so far and keeps the better half, until one is left. A regression of the damage revealed
after each decision on ``φ`` was tried first: it fitted (R² 0.5) but planned worse than the
plain planner on validation (89.6 % against 93.1 % discovery), since it valued what lies within
the horizon again.

The prior map is fitted on the training tiles, so on them it is better than on unseen tiles;
ranked there, candidates that steer to far prior mass win (in the 5-seed study every seed
chose a leaf value that found 1 to 3.6 points more than the plain planner on training tiles,
and 0.9 points less on test). ``prior_holdout`` ranks them instead on tiles a prior refitted
on the other training tiles has not seen.

The damage of the training tiles enters only through the returns that rank the candidates;
what the planner reads when it flies is its value map alone.

::

    value = fit_leaf_value(train_tiles, prior, params)
    planner.search = planner.search.with_leaf_value(value.weights)
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from floodrl.config import GreedyValue, Params
from floodrl.experiment.methods import greedy_factory
from floodrl.experiment.prior_channels import attach_prior, fit_prior
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.rollout import MethodFactory, run_episodes
from floodrl.io import write_text_atomic
from floodrl.planners.greedy import LEAF_FEATURES, LEAF_RINGS_M, LEAF_SECTORS
from floodrl.tile import Tile

log = logging.getLogger(__name__)

FORMAT = "floodrl.leaf_value/1"


@dataclass
class LeafValue:
    """The chosen leaf-value weights.

    Attributes:
        weights: ``(LEAF_FEATURES,)`` non-negative weights the planner plans with (ring-major:
            ring ``k``, sector ``s`` at ``k · LEAF_SECTORS + s``); all zero = the plain planner.
        candidate: Name of the chosen candidate (``plain`` or ``s<scale>-<sector profile>``).
        history: Per round: the candidates flown, their mean training discovery so far, the
            episodes and seconds.
    """

    weights: NDArray[np.float64]
    candidate: str = ""
    history: list[dict[str, Any]] = field(default_factory=list)

    def save(self, path: Path) -> Path:
        """Write the weights as JSON (atomically)."""
        body = {"format": FORMAT, "rings_m": list(LEAF_RINGS_M), "sectors": LEAF_SECTORS,
                "weights": [float(w) for w in self.weights], "candidate": self.candidate,
                "history": self.history}
        write_text_atomic(Path(path), json.dumps(body, indent=2) + "\n")
        return Path(path)

    @staticmethod
    def load(path: Path) -> LeafValue:
        """Read what :meth:`save` wrote.

        Raises:
            ValueError: If the file is unreadable, of another format or feature layout, or its
                weights are not finite and non-negative.
        """
        try:
            body = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: unreadable leaf value ({error})") from None
        if not isinstance(body, dict) or body.get("format") != FORMAT:
            raise ValueError(f"{path}: not a leaf value file (format {FORMAT!r} expected)")
        if (list(body.get("rings_m", [])) != list(LEAF_RINGS_M)
                or body.get("sectors") != LEAF_SECTORS):
            raise ValueError(f"{path}: leaf features of another layout (rings "
                             f"{body.get('rings_m')}, sectors {body.get('sectors')}); refit")
        w = np.asarray(body.get("weights", []), np.float64)
        if w.shape != (LEAF_FEATURES,) or not np.isfinite(w).all() or (w < 0).any():
            raise ValueError(f"{path}: expected {LEAF_FEATURES} finite non-negative weights")
        return LeafValue(weights=w, candidate=str(body.get("candidate", "")),
                         history=list(body.get("history", [])))


def candidate_weights(cfg: GreedyValue) -> dict[str, NDArray[np.float64]]:
    """Name → ``(LEAF_FEATURES,)`` weights of every candidate, the plain planner first."""
    out = {"plain": np.zeros(LEAF_FEATURES, np.float64)}
    rings = np.asarray(cfg.rings, np.float64)
    for scale in cfg.scales:
        for profile in cfg.sectors:
            sec = np.asarray(profile, np.float64)
            name = f"s{scale:g}-" + "/".join(f"{v:g}" for v in profile)
            out[name] = (float(scale) * rings[:, None] * sec[None, :]).reshape(-1)
    return out


def damage_pixels(tile: Tile, min_grade: int) -> int:
    """Pixels of ``tile`` at damage grade ``min_grade`` or more (a training tile's label)."""
    return int(np.count_nonzero(np.asarray(tile.damage) >= min_grade))


def fit_leaf_value(train_tiles: Sequence[Tile], prior: PriorModel, params: Params,
                   min_damage_px: int = 1, val_tiles: Sequence[Tile] = ()) -> LeafValue:
    """Choose the leaf value on the training tiles by successive halving (module docstring).

    With ``baselines.greedy_value.prior_holdout`` > 0 that share of the training tiles is drawn
    out, a prior is refitted on the others (:func:`~floodrl.experiment.prior_channels.
    fit_prior`) and the halving flies the drawn-out tiles on it: ranked on tiles their prior has
    not seen, as the test tiles are. ``prior`` is then not used.

    Args:
        train_tiles: The training split (a lazy store is fine: tiles are read as drawn).
        prior: The damage prior the planner flies on (fitted on these tiles).
        params: All parameters (environment sections, ``baselines.greedy``, ``baselines.prior``
            and ``baselines.greedy_value``).
        min_damage_px: Damage pixels that make a tile one "with damage".
        val_tiles: Only score a refitted prior (its report).

    Raises:
        ValueError: Without training tiles, or with too few to hold some out.
    """
    if not train_tiles:
        raise ValueError("baselines.greedy_value: no training tiles")
    cfg: GreedyValue = params.baselines.greedy_value
    min_grade = int(params.reward.target_min_grade)
    rng = np.random.default_rng(cfg.seed)
    if cfg.prior_holdout > 0:
        order = rng.permutation(len(train_tiles))
        n_out = int(round(cfg.prior_holdout * len(train_tiles)))
        if not 0 < n_out < len(train_tiles):
            raise ValueError(f"baselines.greedy_value.prior_holdout: {cfg.prior_holdout} of "
                             f"{len(train_tiles)} training tiles leaves none to hold out or "
                             "none to fit the prior on")
        prior = fit_prior(params, [train_tiles[int(i)] for i in order[n_out:]], val_tiles)
        train_tiles = [train_tiles[int(i)] for i in np.sort(order[:n_out])]
    counts = np.array([damage_pixels(t, min_grade) for t in train_tiles])
    threshold = max(1, int(min_damage_px))
    damaged, others = np.flatnonzero(counts >= threshold), np.flatnonzero(counts < threshold)
    cands = candidate_weights(cfg)
    alive = list(cands)
    sums = dict.fromkeys(cands, 0.0)
    counted = dict.fromkeys(cands, 0)
    history: list[dict[str, Any]] = []
    fresh_d, fresh_o = rng.permutation(damaged), rng.permutation(others)
    while len(alive) > 1:  # the plain planner and at least one weighting
        started = time.perf_counter()
        # Fresh tiles each round while they last, then drawn again.
        nd, no = min(int(cfg.tiles), len(damaged)), min(int(cfg.other_tiles), len(others))
        if len(fresh_d) < nd:
            fresh_d = np.concatenate([fresh_d, rng.permutation(damaged)])
        if len(fresh_o) < no:
            fresh_o = np.concatenate([fresh_o, rng.permutation(others)])
        pick = np.concatenate([fresh_d[:nd], fresh_o[:no]]).astype(np.int64)
        fresh_d, fresh_o = fresh_d[nd:], fresh_o[no:]
        tiles = attach_prior([train_tiles[int(i)] for i in pick], prior)
        seeds = [int(s) for s in rng.integers(0, 2**31 - 1, int(cfg.seeds))]
        methods: dict[str, MethodFactory] = {
            name: greedy_factory(prior, params, None if name == "plain" else cands[name])
            for name in alive}
        rows = run_episodes(tiles, methods, seeds, fleet=params.fleet, sensor=params.sensor,
                            observation=params.observation, reward=params.reward,
                            spawn=params.spawn, spawn_mode=params.spawn.test).rows
        rows = rows[rows.discovery.notna()]
        for name, group in rows.groupby("method"):
            sums[str(name)] += float(group.discovery.sum())
            counted[str(name)] += int(len(group))
        means = {n: sums[n] / counted[n] if counted[n] else -math.inf for n in alive}
        # Ties keep the earlier candidate (the plain planner first).
        ranked = sorted(alive, key=lambda n: -means[n])
        history.append({"round": len(history), "tiles": int(len(tiles)),
                        "episodes": int(len(rows)),
                        "mean_discovery": {n: round(means[n], 5) for n in ranked},
                        "seconds": round(time.perf_counter() - started, 1)})
        log.info("leaf value, round %d: best %s (training discovery %.3f of %d candidates)",
                 len(history) - 1, ranked[0], means[ranked[0]], len(alive))
        # Without any damaged episode there is nothing to rank by: keep the first.
        alive = ranked[:(len(alive) + 1) // 2] if counted[ranked[0]] else ranked[:1]
    best = alive[0]
    return LeafValue(weights=cands[best], candidate=best, history=history)
