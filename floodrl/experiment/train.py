"""PPO training of the fleet policy (paper section 4), resumable and validated.

:func:`train_agent` trains SB3's PPO (as :class:`~floodrl.experiment.fleet_ppo.FleetPPO`, which
resamples the crops once per decision) on :class:`floodrl.sim.vec_env.BatchedFleetVecEnv` over the
training tiles (a tile drawn per episode, ``spawn.train`` spawns). Every
``train.eval_every_steps`` decisions the current policy flies the validation tiles with the test
spawn (``spawn.test``) and ``train.eval_seeds`` seeds per tile; the best validation so far (most
discovery among those with a crash rate of at most ``train.max_crash_rate``) is kept as the
trained agent. The test tiles are never seen.

Checkpoints (model with optimiser state, the run state of :mod:`floodrl.experiment.resume`:
generators, environments mid-episode, reward normaliser; validation history and best model) are
written every ``train.checkpoint_every_steps`` decisions, rounded up to a rollout boundary, under
a checkpoint folder. A later call with the *same* configuration and tiles resumes from there and
ends, on CPU, with the same model byte for byte as a run never stopped; any other configuration
starts afresh (the folder carries a fingerprint of both).

The work during training (critic warm-up, episode metrics, progress, validation, best-model
keeping, checkpoints) is done by the callbacks of :mod:`floodrl.experiment.callbacks`, which
:func:`train_agent` configures and chains; the validation itself is
:mod:`floodrl.experiment.validation`.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from floodrl import paths
from floodrl.config import Params, apply_profile, as_dict, replace
from floodrl.experiment import resume, stage_inputs
from floodrl.experiment.augment import augment
from floodrl.experiment.callbacks import (
    BEST_FILE,
    MODEL_FILE,
    START_FILE,
    AfterValidationCallback,
    CheckpointCallback,
    ClockCallback,
    CriticWarmupCallback,
    EpisodeMetricsCallback,
    KeepBestCallback,
    ProgressCallback,
    ValidationCallback,
    coverage_floor,
    load_state,
    new_state,
)
from floodrl.experiment.expert_iteration import best_of_k
from floodrl.experiment.fleet_ppo import FleetPPO
from floodrl.experiment.group_relative import fly_groups, group_relative_update
from floodrl.experiment.imitation import clone_behaviour, collect_demonstrations
from floodrl.experiment.methods import greedy_factory, imitation_teacher, lawnmower_factory
from floodrl.experiment.planner_hint import HintVecEnv, sim_bank
from floodrl.experiment.prior_channels import (
    attach_prior,
    attach_prior_lazily,
    fit_prior,
    uses_context,
)
from floodrl.experiment.prior_model import PriorModel
from floodrl.experiment.rollout import Predictor
from floodrl.experiment.served_agent import log_agent_model
from floodrl.experiment.tracking import (
    MlflowWriter,
    log_artifacts,
    log_history,
    log_metrics,
    log_params,
    stage_run,
)
from floodrl.experiment.validation import validate
from floodrl.geo.tiles import LazyTiles
from floodrl.io import staged_outputs, write_atomic, write_csv_atomic, write_json_atomic
from floodrl.policy import FleetPolicy, LateFusionExtractor, policy_kwargs
from floodrl.sim.shield import SafetyShield
from floodrl.sim.vec_env import BatchedFleetVecEnv
from floodrl.tile import Tile, TileSet

# The final outputs of the train stage, written as one set (dvc.yaml's outs of ``train`` but the
# checkpoints, which persist and are written as training goes).
TRAIN_OUTPUTS = (paths.MODEL, paths.CLONE, paths.PRIOR, paths.TRAIN_HISTORY, paths.TRAIN_METRICS,
                 paths.run_record("train"))


@dataclass
class TrainResult:
    """What a training run produced.

    Attributes:
        model_path: The kept (best-on-validation) agent, an SB3 PPO zip.
        num_timesteps: Decisions trained for (summed over environments).
        wall_s: Seconds spent in this call (a resumed run counts only its own part).
        steps_per_s: Training decisions per second in this call.
        best: The validation row of the kept model.
        history: Every validation row (``step``, ``discovery``, ``coverage``, ``crash_rate``, …).
        resumed_from: Decisions already done by the checkpoint resumed from, or 0.
        device: The torch device used.
        baseline: The Lawnmower's validation row, for reference.
    """

    model_path: Path
    num_timesteps: int
    wall_s: float
    steps_per_s: float
    best: dict[str, float]
    history: list[dict[str, float]]
    resumed_from: int
    device: str
    baseline: dict[str, float] = field(default_factory=dict)


def select_device(name: str) -> str:
    """``auto`` → ``cuda`` when available, else ``cpu``; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return "cuda" if th.cuda.is_available() else "cpu"
    if name == "cuda" and not th.cuda.is_available():
        raise ValueError("train.device: cuda requested but torch sees no CUDA device")
    return name


def set_torch_threads(threads: int) -> int:
    """Set torch's intra-op threads (0 = one per core) and return the number set.

    The simulator and the network take turns in one process, so one thread per core is right;
    more oversubscribes the cores.
    """
    n = threads or os.cpu_count() or 1
    th.set_num_threads(n)
    return n


def tiles_digest(tiles: Sequence[Tile]) -> str:
    """A short hash of tile ids and layers (to tell whether a checkpoint fits these tiles); a
    lazily read store is hashed a shard at a time, to the same digest as its tiles in memory."""
    digest = hashlib.sha256()
    layers = ("dem", "infra", "flood", "damage", "aoi")
    if isinstance(tiles, LazyTiles):
        for lo, arrays in tiles.blocks(layers):
            for j in range(len(arrays["dem"])):
                digest.update(tiles.ids[lo + j].encode())
                for name in layers:
                    digest.update(np.ascontiguousarray(arrays[name][j]).tobytes())
        return digest.hexdigest()[:16]
    for tile in tiles:
        digest.update(tile.tile_id.encode())
        for layer in (tile.dem, tile.infra, tile.flood, tile.damage, tile.aoi):
            digest.update(np.ascontiguousarray(layer).tobytes())
    return digest.hexdigest()[:16]


def training_config(params: Params) -> dict[str, Any]:
    """The sections that determine a training run (what the fingerprint and MLflow log); the
    ``baselines`` section too when the run clones a planner or sees the prior's context
    channels."""
    names = ["fleet", "sensor", "observation", "reward", "spawn", "policy", "ppo", "train"]
    if (params.train.imitation != "none" or uses_context(params.observation)
            or params.policy.hint_logit):
        names.append("baselines")
    return {name: as_dict(getattr(params, name)) for name in names} | {"profile": params.profile}


def fingerprint(params: Params, train_tiles: Sequence[Tile], val_tiles: Sequence[Tile]) -> str:
    """Hash of the training configuration and tiles; a checkpoint resumes only on a match.

    ``train.progress_bar``, ``train.device``, ``train.torch_threads`` and ``train.tile_cache``
    do not change what is learned and are left out, so a run can resume on another device.
    """
    config = training_config(params)
    config["train"] = {k: v for k, v in config["train"].items()
                       if k not in ("progress_bar", "device", "torch_threads", "tile_cache")}
    text = json.dumps(config, sort_keys=True) + tiles_digest(train_tiles) + tiles_digest(val_tiles)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def training_tile_list(tiles: Sequence[Tile], params: Params) -> TileSet:
    """The tiles episodes are drawn from (uniformly): the training tiles (with their dihedral
    variants under ``train.augment: dihedral``), those with any target cell
    ``train.damaged_tile_repeat`` times.

    A :class:`~floodrl.tile.TileSet` of ``(tile, variant)`` entries over ``tiles``: the variants
    are views of their tile and the repeats the same entries, so the list costs no tile memory;
    the simulator keeps one copy of each tile's planes (:mod:`floodrl.sim.planes`). Over a
    lazily read store (:class:`~floodrl.geo.tiles.LazyTiles`) the targets are found a shard of
    the damage layer at a time and the simulator keeps ``train.tile_cache`` tiles' planes."""
    repeat = params.train.damaged_tile_repeat
    grade = params.reward.target_min_grade
    per_tile = 8 if params.train.augment == "dihedral" else 1
    cache: int | None = None
    if isinstance(tiles, LazyTiles):  # a variant has its tile's targets
        targets = tiles.layer_max("damage") >= grade
        ids: list[str] = list(tiles.ids)
        cache = params.train.tile_cache
    else:
        targets = np.array([bool((tile.damage >= grade).any()) for tile in tiles], bool)
        ids = [tile.tile_id for tile in tiles]
    entries = [(i, k) for i in range(len(tiles)) for k in range(per_tile)
               for _ in range(repeat if targets[i] else 1)]
    return TileSet(tiles, entries, cache=cache, ids=ids)


def validation_tiles(tiles: Sequence[Tile], params: Params) -> list[Tile]:
    """The tiles validations fly: the validation tiles, with their dihedral variants when
    ``train.val_augment``."""
    return augment(tiles, "dihedral" if params.train.val_augment else "none")


class LinearSchedule:
    """Learning rate falling linearly from ``start`` to 0 over training (SB3 schedule)."""

    def __init__(self, start: float) -> None:
        self.start = start

    def __call__(self, progress_remaining: float) -> float:
        """SB3 passes the fraction of training left, 1 → 0."""
        return self.start * max(progress_remaining, 0.0)


def make_training_env(tiles: Sequence[Tile], params: Params, seed: int) -> VecEnv:
    """The batched training environment (``spawn.train`` spawns, a tile drawn per episode;
    the environment's safety shield only with ``train.shield: env``)."""
    fleet = params.fleet
    if fleet.safety_shield and params.train.shield != "env":
        fleet = replace(fleet, safety_shield=False)
    return BatchedFleetVecEnv(training_tile_list(tiles, params), params.train.n_envs,
                              fleet=fleet,
                              sensor=params.sensor, observation=params.observation,
                              reward=params.reward, spawn=params.spawn,
                              spawn_mode=params.spawn.train, seed=seed)


def train_agent(train_tiles: Sequence[Tile], val_tiles: Sequence[Tile], params: Params,
                model_path: Path, checkpoint_dir: Path,
                baseline: Predictor | Callable[[Sequence[Any]], Predictor] | None = None,
                on_validation: Callable[[dict[str, float]], None] | None = None,
                teacher: Callable[[Sequence[Any]], Any] | None = None,
                clone_path: Path | None = None,
                hint_planner: Callable[[Sequence[Any]], Any] | None = None) -> TrainResult:
    """Train (or resume training) the fleet policy.

    Args:
        train_tiles: Tiles the episodes are drawn from.
        val_tiles: Tiles for model selection (never the test tiles).
        params: All parameters, with the profile applied (:func:`floodrl.config.apply_profile`).
        model_path: Where the kept agent is written (an SB3 PPO zip).
        checkpoint_dir: Resumable checkpoints; kept between runs.
        baseline: A controller (or factory) validated once for reference (the Lawnmower).
        on_validation: Called with every validation row.
        teacher: Controller factory cloned before PPO when ``train.imitation`` is not
            ``none`` (fresh runs only; a resumed run has its cloned start in the checkpoint),
            and searched against in expert iteration (``train.exit_iterations``).
        clone_path: Where the policy at step 0 (the clone, or the untrained start) is
            written, for evaluation beside the trained agent; None = not written.
        hint_planner: With ``policy.hint_logit > 0``, the planner factory whose advice the
            observations carry (:mod:`floodrl.experiment.planner_hint`), called with the
            training envs and with each validation bank.

    Returns:
        The :class:`TrainResult`; the MLflow run, if one is active, received the curves.

    Raises:
        ValueError: Without training or validation tiles, without a teacher when
            ``train.imitation`` asks for one, or without a planner (or with imitation) when
            ``policy.hint_logit`` asks for the planner's advice.
    """
    if not train_tiles:
        raise ValueError("train: no training tiles")
    if not val_tiles:
        raise ValueError("train: no validation tiles")
    cfg = params.train
    hint = params.policy.hint_logit
    if hint and cfg.imitation != "none":
        raise ValueError(f"policy.hint_logit={hint}: the policy starts from the planner "
                         f"itself; set train.imitation: none (got {cfg.imitation!r})")
    if hint and hint_planner is None:
        raise ValueError(f"policy.hint_logit={hint}: no planner was given for the advice")
    val_tiles = validation_tiles(val_tiles, params)
    device = select_device(cfg.device)
    set_torch_threads(cfg.torch_threads)
    fp = fingerprint(params, train_tiles, val_tiles)
    state = load_state(checkpoint_dir, fp)
    resuming = state is not None
    checkpoint_dir.mkdir(parents=True, exist_ok=True)

    venv: VecEnv = make_training_env(train_tiles, params, cfg.seed)
    if hint and hint_planner is not None:
        venv = HintVecEnv(venv, hint_planner(sim_bank(venv)))
    if params.ppo.normalize_reward:  # its statistics, on resume, from the run state
        venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=params.ppo.gamma)
    if state is not None:
        model = FleetPPO.load(checkpoint_dir / MODEL_FILE, env=venv, device=device)
        resumed_from = int(model.num_timesteps)
        state["wall_s_before"] = float(state.get("wall_s", 0.0))
    else:
        hp = as_dict(params.ppo)
        hp.pop("normalize_reward")
        if hp.pop("lr_schedule") == "linear":
            hp["learning_rate"] = LinearSchedule(params.ppo.learning_rate)
        model = FleetPPO(FleetPolicy, venv, seed=cfg.seed, device=device, verbose=0,
                         policy_kwargs=policy_kwargs(params.policy.arch, cfg.critic_blocks,
                                                     hint),
                         **hp)
        resumed_from = 0
        state = new_state(fp, cfg.eval_every_steps, cfg.checkpoint_every_steps)
        if cfg.imitation != "none":
            state["imitation"] = _imitate(model, train_tiles, params, teacher)
        write_atomic(checkpoint_dir / START_FILE, lambda tmp: model.save(tmp))
    model.set_logger(Logger(None, [MlflowWriter()]))
    if params.fleet.safety_shield and cfg.shield == "policy":
        height_m, width_m = train_tiles[0].size_m
        policy = model.policy
        if not isinstance(policy, FleetPolicy):
            raise ValueError(f"{checkpoint_dir / MODEL_FILE}: not a FleetPolicy model")
        policy.action_shield = SafetyShield(params.fleet, (width_m, height_m),
                                            params.fleet.shield_horizon_decisions)

    if baseline is not None and not state.get("baseline"):
        state["baseline"] = validate(baseline, val_tiles, params, cfg.eval_seeds)
        log_metrics({f"val_lawnmower/{k}": v for k, v in state["baseline"].items()}, step=0)

    clock = ClockCallback(before_s=state["wall_s_before"])
    remaining = cfg.total_timesteps - int(model.num_timesteps)
    # SB3 stops at the first whole rollout at or past the total: the bar's total is that step.
    rollout = params.ppo.n_steps * cfg.n_envs
    planned = int(model.num_timesteps) + max(0, -(-remaining // rollout)) * rollout
    progress = ProgressCallback(planned, enabled=cfg.progress_bar)
    keep_best = KeepBestCallback(checkpoint_dir, state, cfg.max_crash_rate,
                                 coverage_floor(state.get("baseline"), cfg.max_coverage_deficit),
                                 cfg.min_val_gain)
    validation = ValidationCallback(val_tiles, params, state, clock, callback_after_eval=keep_best,
                                    progress=progress,
                                    validate_at_start=bool(state.get("imitation")) or bool(hint),
                                    hint_planner=hint_planner if hint else None)
    checkpoint = CheckpointCallback(checkpoint_dir, state, cfg.checkpoint_every_steps, clock,
                                    validation)
    chain: list[BaseCallback] = [CriticWarmupCallback(cfg.critic_warmup_steps),
                                 EpisodeMetricsCallback(), progress, clock, validation, checkpoint]
    after = None if on_validation is None else AfterValidationCallback(validation, on_validation)
    if after is not None:
        chain.append(after)
    callbacks = CallbackList(chain)
    t0 = time.monotonic()
    if resuming:
        # Last, as PPO.load reseeded every generator: the run continues where it stopped.
        resume.load(checkpoint_dir, model, state["resume"])
    elif cfg.exit_iterations:
        if teacher is None:
            raise ValueError(f"train.exit_iterations={cfg.exit_iterations}: no teacher was given")
        _expert_iteration(model, train_tiles, params, teacher, validation)
    if not resuming and cfg.grpo_iterations:
        _group_relative(model, train_tiles, params, validation)
    if not resuming and (cfg.exit_iterations or cfg.grpo_iterations):
        # The search phases' decisions count towards train.total_timesteps.
        remaining = cfg.total_timesteps - int(model.num_timesteps)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=callbacks,
                    reset_num_timesteps=False, log_interval=1, progress_bar=False)
    wall = time.monotonic() - t0
    trained_here = int(model.num_timesteps) - resumed_from
    if remaining <= 0:
        callbacks.init_callback(model)  # learn() did not run, so bind the callbacks here
    clock.t0 = t0
    # A final validation, unless the last one was at this very step.
    history = validation.history
    if not history or history[-1]["step"] < model.num_timesteps:
        validation.validate()
    checkpoint.save()
    if after is not None:
        after.flush()
    venv.close()

    best_file = checkpoint_dir / BEST_FILE
    write_atomic(model_path, lambda tmp: shutil.copyfile(best_file, tmp))
    if clone_path is not None:
        start_file = checkpoint_dir / START_FILE
        if not start_file.is_file():
            raise ValueError(f"{start_file}: the checkpoint has no start model; remove "
                             f"{checkpoint_dir} to train afresh")
        write_atomic(clone_path, lambda tmp: shutil.copyfile(start_file, tmp))
    assert keep_best.best is not None  # the final validation ran or an earlier one was kept
    return TrainResult(model_path=model_path, num_timesteps=int(model.num_timesteps),
                       wall_s=wall, steps_per_s=trained_here / max(wall, 1e-9),
                       best=dict(keep_best.best), history=list(validation.history),
                       resumed_from=resumed_from, device=device,
                       baseline=dict(state.get("baseline") or {}))


def _start_search_phase(model: PPO, train_tiles: Sequence[Tile], params: Params,
                        validation: ValidationCallback
                        ) -> tuple[Sequence[Tile], Callable[[th.Tensor], th.Tensor] | None]:
    """Bind ``validation`` to ``model``, validate the start if nothing was yet, and return the
    training tiles as PPO draws them and the policy's input resampler (None without one)."""
    validation.init_callback(model)
    validation.num_timesteps = int(model.num_timesteps)
    if not validation.history:
        validation.validate()
    extractor = model.policy.features_extractor
    resample = extractor.resample if isinstance(extractor, LateFusionExtractor) else None
    return training_tile_list(train_tiles, params), resample


def _expert_iteration(model: PPO, train_tiles: Sequence[Tile], params: Params,
                      teacher: Callable[[Sequence[Any]], Any],
                      validation: ValidationCallback) -> None:
    """``train.exit_iterations`` rounds of best-of-K search and distillation
    (:mod:`floodrl.experiment.expert_iteration`), each followed by a validation at the
    decisions flown so far (``model.num_timesteps``); the start is validated first."""
    cfg = params.train
    tiles, resample = _start_search_phase(model, train_tiles, params, validation)
    for round_ in range(cfg.exit_iterations):
        found = best_of_k(model.policy, teacher, tiles, params, cfg.exit_starts,
                          cfg.exit_samples, cfg.seed + 1000 + round_, resample=resample,
                          progress=cfg.progress_bar)
        fit = clone_behaviour(model.policy, found.demos, cfg.exit_epochs,
                              params.ppo.batch_size, cfg.exit_lr, cfg.seed + 1000 + round_)
        model.num_timesteps += found.decisions
        log_metrics({"exit/policy_wins": found.policy_wins / found.starts,
                     "exit/teacher_return": found.teacher_return,
                     "exit/sample_return": found.sample_return,
                     "exit/kept_return": found.kept_return,
                     "exit/accuracy": fit[-1]["accuracy"]}, step=model.num_timesteps)
        print(f"expert iteration {round_ + 1}/{cfg.exit_iterations}: policy beat the teacher "
              f"on {found.policy_wins}/{found.starts} starts, kept return "
              f"{found.kept_return:.1f} (teacher {found.teacher_return:.1f}, samples "
              f"{found.sample_return:.1f})", file=sys.stderr, flush=True)
        validation.num_timesteps = int(model.num_timesteps)
        validation.validate()
    # PPO's first validation comes a full interval after the search's last one.
    validation.state["next_eval"] = int(model.num_timesteps) + cfg.eval_every_steps


def _group_relative(model: PPO, train_tiles: Sequence[Tile], params: Params,
                    validation: ValidationCallback) -> None:
    """``train.grpo_iterations`` group-relative updates
    (:mod:`floodrl.experiment.group_relative`) against the frozen start (the clone), each
    followed by a validation at the decisions flown so far; the start is validated first."""
    cfg = params.train
    tiles, resample = _start_search_phase(model, train_tiles, params, validation)
    reference = copy.deepcopy(model.policy)
    reference.set_training_mode(False)
    for parameter in reference.parameters():
        parameter.requires_grad_(False)
    for it in range(cfg.grpo_iterations):
        seed = cfg.seed + 2000 + it
        batch = fly_groups(model.policy, tiles, params, cfg.grpo_starts, cfg.grpo_samples, seed,
                           resample=resample, progress=cfg.progress_bar)
        fit = group_relative_update(model.policy, reference, batch, cfg.grpo_epochs,
                                    params.ppo.batch_size, cfg.grpo_lr, params.ppo.clip_range,
                                    cfg.grpo_kl, seed)
        model.num_timesteps += batch.decisions
        log_metrics({"grpo/sample_return": batch.sample_return,
                     "grpo/argmax_return": batch.argmax_return,
                     "grpo/kl_to_clone": fit["kl"], "grpo/clip_fraction": fit["clip_fraction"]},
                    step=model.num_timesteps)
        print(f"GRPO {it + 1}/{cfg.grpo_iterations}: sampled return {batch.sample_return:.1f}, "
              f"argmax {batch.argmax_return:.1f}, KL to the clone {fit['kl']:.4f}",
              file=sys.stderr, flush=True)
        validation.num_timesteps = int(model.num_timesteps)
        validation.validate()
    validation.state["next_eval"] = int(model.num_timesteps) + cfg.eval_every_steps


def _imitate(model: PPO, train_tiles: Sequence[Tile], params: Params,
             teacher: Callable[[Sequence[Any]], Any] | None) -> dict[str, Any]:
    """Behaviour-clone ``teacher`` into ``model.policy`` (``train.imitation``)."""
    cfg = params.train
    if teacher is None:
        raise ValueError(f"train.imitation={cfg.imitation!r}: no teacher was given")
    # The tiles PPO trains on (damaged ones repeated, dihedral variants): demonstrations
    # from the few damaged tiles in one orientation only taught the clone where damage lay.
    tiles = training_tile_list(train_tiles, params)
    started = time.perf_counter()
    extractor = model.policy.features_extractor
    # Demonstrations stored at the network's input size: the same values, far less memory.
    resample = extractor.resample if isinstance(extractor, LateFusionExtractor) else None
    demos = collect_demonstrations(tiles, teacher, cfg.imitation_episodes, params, cfg.seed,
                                   resample=resample, progress=cfg.progress_bar)
    history: list[dict[str, float]] = []

    def show(epoch: int, loss: float, accuracy: float) -> None:
        epochs_done = len(history)  # of the fits before this one
        log_metrics({"imitation/loss": loss, "imitation/accuracy": accuracy},
                    step=epochs_done + epoch)
        print(f"imitation: epoch {epochs_done + epoch} loss {loss:.3f} accuracy {accuracy:.3f}",
              file=sys.stderr, flush=True)

    history += clone_behaviour(model.policy, demos, cfg.imitation_epochs,
                               params.ppo.batch_size, cfg.imitation_lr, cfg.seed, show)
    dagger_epochs = cfg.imitation_epochs if cfg.dagger_epochs is None else cfg.dagger_epochs
    for round_ in range(cfg.dagger_rounds):
        flown = collect_demonstrations(tiles, teacher, cfg.dagger_episodes, params,
                                       cfg.seed + 1 + round_, pilot=model,
                                       resample=resample, progress=cfg.progress_bar)
        demos = demos + flown
        history += clone_behaviour(model.policy, demos, dagger_epochs,
                                   params.ppo.batch_size, cfg.imitation_lr, cfg.seed + 1 + round_,
                                   show)
    report = {"teacher": cfg.imitation, "decisions": len(demos), "episodes": demos.episodes,
              "dagger_rounds": cfg.dagger_rounds, "record_s": round(demos.seconds, 1),
              "clone_s": round(time.perf_counter() - started - demos.seconds, 1),
              "history": history}
    log_metrics({"imitation/record_s": demos.seconds, "imitation/decisions": float(len(demos))})
    return report


def agent_label(params: Params, result: TrainResult) -> str:
    """What made the kept agent: ``greedy + residual PPO`` or ``greedy (residual at zero)``
    with the planner's advice (``policy.hint_logit``), ``PPO`` (from scratch), ``clone`` (the
    kept model is the step-0 clone), or the clone and the phases up to the kept one, in order:
    ``clone + ExIt``, ``clone + GRPO``, ``clone + ExIt + GRPO``, ``clone + PPO``, ``clone +
    ExIt + GRPO + PPO``…"""
    step = result.best["step"]
    if params.policy.hint_logit:
        return "greedy + residual PPO" if step > 0 else "greedy (residual at zero)"
    if params.train.imitation == "none":
        return "PPO" if step > 0 else "untrained"
    name = f"{params.train.imitation} clone"
    if step <= 0:
        return name
    cfg = params.train
    phases = [("ExIt", cfg.exit_iterations), ("GRPO", cfg.grpo_iterations)]
    label, first = name, 1
    for phase, rounds in phases:
        if not rounds:
            continue
        label += f" + {phase}"
        steps = [row["step"] for row in result.history[first:first + rounds]]
        first += rounds
        if step <= max(steps, default=0.0):
            return label
    return f"{label} + PPO"


def training_inputs(params: Params, root: Path) -> tuple[LazyTiles, list[Tile], PriorModel]:
    """What the train stage trains on: the training split read lazily from its store
    (``train.tile_cache`` tiles in memory at once), the validation tiles in memory, and the
    damage prior fitted on the training tiles (every run: seconds, and a resumed run sees the
    same), attached to every tile (to a training tile when it is read) for the context
    channels.

    Args:
        params: All parameters, with the profile applied.
        root: The repository root (the stores under ``data/tiles``).

    Raises:
        floodrl.geo.tiles.TileSetError: If a store is missing, unreadable or of another grid.
    """
    train_tiles = stage_inputs.open_split(params, root, "train", params.train.tile_cache)
    val_tiles = stage_inputs.load_split(params, root, "val")
    prior = fit_prior(params, train_tiles, val_tiles)
    if uses_context(params.observation):
        train_tiles = attach_prior_lazily(train_tiles, prior)
        val_tiles = attach_prior(val_tiles, prior)
    return train_tiles, val_tiles, prior


def run_train(params: Params, root: Path) -> dict[str, Any]:
    """Stage ``train``: PPO on the training tiles, the best model on the validation tiles.

    Writes ``models/agent.zip``, ``models/prior.skops`` (the damage prior of the context
    channels and the teacher, fitted on the training tiles), ``reports/train/history.csv``
    (one row per validation),
    ``reports/train/metrics.json`` and ``reports/mlflow/train.json``, and registers the agent as
    the MLflow model ``floodrl-agent`` (:mod:`floodrl.experiment.served_agent`); checkpoints live in
    ``models/checkpoints`` (a DVC output with ``persist: true``, so a re-run after a kill
    resumes).
    """
    params = apply_profile(params)
    # The final outputs are written aside and moved into place together at the end
    # (floodrl.io.OutputSet); the checkpoints are not part of the set.
    with staged_outputs(root, TRAIN_OUTPUTS) as out:
        train_tiles, val_tiles, prior = training_inputs(params, root)
        prior.save(out[paths.PRIOR])
        logged = stage_inputs.sections(
            params, ("profile", *stage_inputs.ENV_SECTIONS, "policy", "ppo", "train"))
        with stage_run("train", logged, root, params.data.scenario,
                       record=out[paths.run_record("train")]):
            log_params({"n_train_tiles": len(train_tiles), "n_val_tiles": len(val_tiles)})
            result = train_agent(train_tiles, val_tiles, params, out[paths.MODEL],
                                 root / paths.CHECKPOINTS,
                                 baseline=lawnmower_factory(params, val_tiles[0].size_m[1]),
                                 teacher=imitation_teacher(params, train_tiles, val_tiles, prior),
                                 clone_path=out[paths.CLONE],
                                 hint_planner=greedy_factory(prior, params))
            write_csv_atomic(pd.DataFrame(result.history), out[paths.TRAIN_HISTORY],
                             float_format="%.6g")
            best = {k: v for k, v in result.best.items() if k not in ("step", "wall_s")}
            metrics = {
                "steps": result.num_timesteps,
                "wall_s": round(result.wall_s, 1),
                "steps_per_s": round(result.steps_per_s, 1),
                "resumed_from": result.resumed_from,
                "device": result.device,
                "arch": params.policy.arch,
                "best_step": int(result.best["step"]),
                "agent_label": agent_label(params, result),
                "val": {"agent": best, "lawnmower": result.baseline},
            }
            write_json_atomic(out[paths.TRAIN_METRICS], metrics)
            log_metrics({"train_wall_s": result.wall_s, "train_steps_per_s": result.steps_per_s,
                         "best_step": result.best["step"],
                         **{f"best_val/{k}": v for k, v in best.items()}})
            # Validation rows of the runs this one resumed were logged to those runs: here too,
            # so this run's val/ curves are whole; the Lawnmower's line reaches the last step.
            log_history([r for r in result.history if r["step"] <= result.resumed_from], "val/")
            if result.baseline and result.history:
                log_history([{**result.baseline, "step": result.history[-1]["step"]}],
                            "val_lawnmower/")
            log_agent_model(out[paths.MODEL], params, val_tiles, root)
            log_artifacts([out[paths.PRIOR]], "model")
            log_artifacts([out[paths.TRAIN_HISTORY], out[paths.TRAIN_METRICS]], "train")
    return metrics
