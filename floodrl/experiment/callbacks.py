"""The callbacks of a training run, one job each, composed with SB3's ``CallbackList``.

:func:`floodrl.experiment.train.train_agent` chains them in this order, which is the order of
their work at every step:

1. :class:`CriticWarmupCallback` freezes everything but the value head for the first
   ``train.critic_warmup_steps`` decisions.
2. :class:`EpisodeMetricsCallback` logs the metrics of every finished training episode.
3. :class:`ProgressCallback` draws the progress bar.
4. :class:`ClockCallback` measures the run's wall-clock time and its decisions per second.
5. :class:`ValidationCallback` validates every ``train.eval_every_steps`` decisions; its child
   :class:`KeepBestCallback` keeps the best validation and its model.
6. :class:`CheckpointCallback` writes a resumable checkpoint at the first rollout boundary after
   every validation and every ``train.checkpoint_every_steps`` decisions.
7. :class:`AfterValidationCallback` hands each validation row to the caller, once a checkpoint
   holds it.

The callbacks share one checkpoint state (:data:`CheckpointState`), the JSON document
``state.json`` of the checkpoint folder, which :func:`load_state` reads back.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch as th
from stable_baselines3.common.callbacks import BaseCallback, EventCallback
from tqdm import tqdm

from floodrl.config import Params
from floodrl.experiment import resume
from floodrl.experiment.planner_hint import HintedFactory
from floodrl.experiment.tracking import log_metrics
from floodrl.experiment.validation import is_better, validate
from floodrl.io import write_atomic, write_json_atomic
from floodrl.tile import Tile

# The checkpoint folder: model with optimiser state, the rest of the run state
# (floodrl.experiment.resume: generators, environments, reward normaliser), state, best model.
STATE_FILE = "state.json"
MODEL_FILE = "model.zip"
BEST_FILE = "best_model.zip"
# The policy at step 0 (the clone of train.imitation, or the untrained start).
START_FILE = "start_model.zip"
RESUME_FILE = resume.RESUME_FILE
# The last rollout observations (16 × 110 KB, twice with VecNormalize) would triple a model
# file (and are pickled there): they go to resume.npz, compressed, instead.
_UNSAVED = ["_last_obs", "_last_original_obs", "_last_episode_starts"]
_EPISODE_METRICS = ("coverage", "discovery", "flood_discovery", "survival_steps")

# The checkpoint's state.json: fingerprint, num_timesteps, history (validation rows), best (the
# kept row), next_eval and next_checkpoint (decisions), baseline (the Lawnmower's validation
# row), wall_s_before and wall_s (seconds), imitation (the cloning report) when cloned, resume
# (the JSON part of floodrl.experiment.resume's run state) and files (SHA-256 of model.zip and
# resume.npz: state.json, written last, commits the checkpoint).
CheckpointState = dict[str, Any]


def new_state(fingerprint: str, eval_every_steps: int,
              checkpoint_every_steps: int) -> CheckpointState:
    """The state of a fresh run (its keys in the order ``state.json`` lists them)."""
    return {"fingerprint": fingerprint, "num_timesteps": 0, "history": [], "best": None,
            "next_eval": eval_every_steps, "next_checkpoint": checkpoint_every_steps,
            "baseline": None, "wall_s_before": 0.0}


def load_state(checkpoint_dir: Path, fingerprint: str) -> CheckpointState | None:
    """The checkpoint state if it belongs to this ``fingerprint`` and its files are whole, else
    None (folder cleared: a fresh run, which is deterministic, ends as the resumed one would)."""
    state_path = checkpoint_dir / STATE_FILE
    if state_path.is_file():
        try:
            state = json.loads(state_path.read_text())
        except (OSError, json.JSONDecodeError):
            state = None
        if (isinstance(state, dict) and state.get("fingerprint") == fingerprint
                and "resume" in state and resume.files_intact(checkpoint_dir, state.get("files"))):
            return state
    if checkpoint_dir.exists():
        shutil.rmtree(checkpoint_dir)
    return None


def coverage_floor(baseline: Mapping[str, float] | None, max_coverage_deficit: float) -> float:
    """The least coverage a kept validation needs: the baseline's minus the allowed deficit
    (``-inf`` without a baseline coverage)."""
    base = baseline or {}
    coverage = base.get("coverage")
    return coverage - max_coverage_deficit if coverage is not None else -math.inf


class CriticWarmupCallback(BaseCallback):
    """Trains only the value head for the first ``warmup_steps`` decisions.

    Args:
        warmup_steps: Decisions (summed over environments) with every other policy parameter
            frozen; a resumed run past them trains everything from its start.
    """

    def __init__(self, warmup_steps: int) -> None:
        super().__init__()
        self.warmup_steps = warmup_steps
        self.critic_only = False

    def set_critic_only(self, critic_only: bool) -> None:
        """Freeze (or thaw) every policy parameter but the value head's."""
        value_net = self.model.policy.value_net
        assert isinstance(value_net, th.nn.Module)
        value_head = {id(p) for p in value_net.parameters()}
        for param in self.model.policy.parameters():
            if id(param) not in value_head:
                param.requires_grad_(not critic_only)
        self.critic_only = critic_only

    def _on_training_start(self) -> None:
        self.set_critic_only(self.num_timesteps < self.warmup_steps)

    def _on_step(self) -> bool:
        if self.critic_only and self.num_timesteps >= self.warmup_steps:
            self.set_critic_only(False)
        return True

    def _on_training_end(self) -> None:
        self.set_critic_only(False)


class EpisodeMetricsCallback(BaseCallback):
    """Logs the mean ``episode/…`` metrics (coverage, discovery, survival, crash rate) of the
    training episodes that end at each step, from the environments' ``info["metrics"]``."""

    def _on_step(self) -> bool:
        infos = self.locals.get("infos", [])
        dones = self.locals.get("dones", [])
        for done, info in zip(dones, infos, strict=False):
            metrics = info.get("metrics") if done else None
            if not metrics:
                continue
            for key in _EPISODE_METRICS:
                value = metrics.get(key)
                if value is not None and math.isfinite(float(value)):
                    self.logger.record_mean(f"episode/{key}", float(value))
            self.logger.record_mean("episode/crash_rate", float(bool(metrics.get("crashed"))))
        return True


class ProgressCallback(BaseCallback):
    """A tqdm bar on stderr over the run's decisions, showing the last validation.

    Args:
        total: Decisions the run will have made at its end (whole rollouts; a resumed run's bar
            starts where it stopped).
        enabled: Draw the bar (``train.progress_bar``).
    """

    def __init__(self, total: int, enabled: bool) -> None:
        super().__init__()
        self.total = total
        self.enabled = enabled
        self.bar: tqdm | None = None

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total, initial=self.num_timesteps, unit="step",
                        desc="train", file=sys.stderr, dynamic_ncols=True, mininterval=2.0,
                        smoothing=0.0,  # the mean rate: the first steps include compilation
                        disable=not self.enabled)

    def _on_step(self) -> bool:
        if self.bar is not None:
            self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def show(self, row: Mapping[str, float]) -> None:
        """Show a validation row's discovery, coverage and crash rate beside the bar."""
        if self.bar is not None:
            self.bar.set_postfix(val_disc=f"{row['discovery']:.3f}",
                                 val_cov=f"{row['coverage']:.3f}",
                                 val_crash=f"{row['crash_rate']:.2f}")


class ClockCallback(BaseCallback):
    """The run's wall-clock time, and ``time/steps_per_s`` logged at every rollout's end.

    Args:
        before_s: Seconds spent by the runs this one resumes.

    Attributes:
        t0: ``time.monotonic()`` at which this call's part started (set at training start).
    """

    def __init__(self, before_s: float) -> None:
        super().__init__()
        self.before_s = before_s
        self.t0 = time.monotonic()
        self.steps0 = 0

    def _on_training_start(self) -> None:
        self.t0 = time.monotonic()
        self.steps0 = self.num_timesteps

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        elapsed = max(time.monotonic() - self.t0, 1e-9)
        self.logger.record("time/steps_per_s", (self.num_timesteps - self.steps0) / elapsed)

    def wall_s(self) -> float:
        """Seconds of the whole run so far, the resumed runs' included."""
        return float(self.before_s + time.monotonic() - self.t0)


class ValidationCallback(EventCallback):
    """Validates the policy every ``train.eval_every_steps`` decisions (SB3's ``EvalCallback``).

    A validation (:func:`floodrl.experiment.validation.validate`, ``train.eval_seeds`` seeds per
    tile) appends its row, with ``step`` (decisions) and ``wall_s`` (seconds), to the state's
    history, triggers ``callback_after_eval`` (the :class:`KeepBestCallback`), logs the row as
    ``val/…`` metrics and shows it on the progress bar.

    Args:
        val_tiles: The tiles flown.
        params: All parameters (the environment sections and ``train``).
        state: The shared checkpoint state (``history``, ``next_eval``).
        clock: The run's clock (each row's ``wall_s``).
        callback_after_eval: Called after every validation, with this callback as parent.
        progress: Where the last row is shown, or None.
        validate_at_start: Also validate before the first update of a fresh run (a cloned
            policy competes for the best model too).
        hint_planner: For a residual policy over a planner (``policy.hint_logit``), the
            planner factory whose advice the validation flights carry; None = none.

    Attributes:
        last_row: The row of the last validation, or None.
        validated: Whether the last step (or the training start) validated.
    """

    def __init__(self, val_tiles: Sequence[Tile], params: Params, state: CheckpointState,
                 clock: ClockCallback, callback_after_eval: BaseCallback | None = None,
                 progress: ProgressCallback | None = None,
                 validate_at_start: bool = False,
                 hint_planner: Callable[[Sequence[Any]], Any] | None = None) -> None:
        super().__init__(callback_after_eval)
        self.hint_planner = hint_planner
        self.val_tiles = list(val_tiles)
        self.params = params
        self.state = state
        self.clock = clock
        self.progress = progress
        self.validate_at_start = validate_at_start
        self.last_row: dict[str, float] | None = None
        self.validated = False

    @property
    def history(self) -> list[dict[str, float]]:
        """Every validation row of the run (the resumed runs' included)."""
        history: list[dict[str, float]] = self.state["history"]
        return history

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self.validated = False
        if self.validate_at_start and self.num_timesteps == 0 and not self.state["history"]:
            self.validate()

    def _on_step(self) -> bool:
        self.validated = False
        if self.num_timesteps >= self.state["next_eval"]:
            while self.state["next_eval"] <= self.num_timesteps:
                self.state["next_eval"] += self.params.train.eval_every_steps
            self.validate()
        return True

    def validate(self) -> dict[str, float]:
        """Validate now; returns the row (also appended to :attr:`history`)."""
        controller: Any = (self.model if self.hint_planner is None
                           else HintedFactory(self.model, self.hint_planner))
        row = validate(controller, self.val_tiles, self.params, self.params.train.eval_seeds)
        row["step"] = float(self.num_timesteps)
        row["wall_s"] = self.clock.wall_s()
        self.state["history"].append(row)
        self.last_row = row
        self.validated = True
        self._on_event()
        log_metrics({f"val/{k}": v for k, v in row.items() if k != "step"},
                    step=self.num_timesteps)
        if self.progress is not None:
            self.progress.show(row)
        return row


class KeepBestCallback(BaseCallback):
    """Keeps the best validation so far and its model (``best_model.zip``).

    The child of a :class:`ValidationCallback`, triggered after each validation. Rows are ranked
    by :func:`floodrl.experiment.validation.is_better`.

    Args:
        checkpoint_dir: Where ``best_model.zip`` is written (temporary file, then renamed).
        state: The shared checkpoint state (``best``).
        max_crash_rate: ``train.max_crash_rate``.
        min_coverage: The least coverage of a qualifying row (:func:`coverage_floor`).
        min_gain: ``train.min_val_gain``: the discovery a row must add to the start's (step 0,
            the clone) validation, where there is one, else to the kept one's.
    """

    def __init__(self, checkpoint_dir: Path, state: CheckpointState, max_crash_rate: float,
                 min_coverage: float, min_gain: float = 0.0) -> None:
        super().__init__()
        self.dir = checkpoint_dir
        self.state = state
        self.max_crash_rate = max_crash_rate
        self.min_coverage = min_coverage
        self.min_gain = min_gain

    @property
    def best(self) -> dict[str, float] | None:
        """The kept validation row, or None before the first validation."""
        best: dict[str, float] | None = self.state.get("best")
        return best

    def _on_step(self) -> bool:
        parent = self.parent
        assert isinstance(parent, ValidationCallback) and parent.last_row is not None
        row = parent.last_row
        history = self.state["history"]
        start = history[0] if history and history[0]["step"] == 0 else None
        if is_better(row, self.state.get("best"), self.max_crash_rate, self.min_coverage,
                     self.min_gain, reference=start):
            self.state["best"] = row
            write_atomic(self.dir / BEST_FILE, lambda tmp: self.model.save(tmp, exclude=_UNSAVED))
        return True


class CheckpointCallback(BaseCallback):
    """Writes a resumable checkpoint after every validation and every ``every`` decisions, at
    the next rollout boundary.

    Checkpoints are taken only between rollouts (at a rollout's start, once ``train()`` has
    consumed the last buffer, or at the training's start), so ``every`` is rounded up to a
    multiple of ``n_steps × n_envs``, and a run resumed from any checkpoint ends with the same
    model, byte for byte, as one never stopped (:mod:`floodrl.experiment.resume`). A validation
    is followed by a checkpoint at the next boundary; a kill in between replays the validation
    (deterministically) on resume. Each file is written to a temporary name, then renamed;
    ``state.json`` last, with the digests of the others, so a torn checkpoint is not resumed.

    Args:
        checkpoint_dir: The checkpoint folder (``model.zip``, ``resume.npz``, ``state.json``).
        state: The shared checkpoint state (``next_checkpoint``; all of it is written).
        every: ``train.checkpoint_every_steps`` (decisions).
        clock: The run's clock (the state's ``wall_s``).
        validation: Whose validations are followed by a checkpoint.
    """

    def __init__(self, checkpoint_dir: Path, state: CheckpointState, every: int,
                 clock: ClockCallback, validation: ValidationCallback) -> None:
        super().__init__()
        self.dir = checkpoint_dir
        self.state = state
        self.every = every
        self.clock = clock
        self.validation = validation
        self.saved_rows = len(validation.history)

    def _on_training_start(self) -> None:
        self._on_rollout_start()

    def _on_rollout_start(self) -> None:
        if (len(self.validation.history) > self.saved_rows
                or self.num_timesteps >= self.state["next_checkpoint"]):
            while self.state["next_checkpoint"] <= self.num_timesteps:
                self.state["next_checkpoint"] += self.every
            self.save()

    def _on_step(self) -> bool:
        return True

    def save(self) -> None:
        """Model (with optimiser state), run state and ``state.json``, each atomically (call
        between rollouts only)."""
        write_atomic(self.dir / MODEL_FILE, lambda tmp: self.model.save(tmp, exclude=_UNSAVED))
        self.state["resume"] = resume.save(self.dir, self.model)
        self.state["files"] = resume.digests(self.dir, (MODEL_FILE, RESUME_FILE))
        self.state["num_timesteps"] = int(self.num_timesteps)
        self.state["wall_s"] = self.clock.wall_s()
        write_json_atomic(self.dir / STATE_FILE, self.state)
        self.saved_rows = len(self.validation.history)


class AfterValidationCallback(BaseCallback):
    """Calls ``on_validation`` with each row of ``validation``, once a checkpoint holds it.

    Chained after the :class:`CheckpointCallback`, it hands the rows over at the rollout
    boundary where that one saves; :meth:`flush` hands over the rest (after the final
    checkpoint of a run).

    Args:
        validation: The validations watched (the rows already in its history were handed
            over by the run that checkpointed them).
        on_validation: Called with every validation row.
    """

    def __init__(self, validation: ValidationCallback,
                 on_validation: Callable[[dict[str, float]], None]) -> None:
        super().__init__()
        self.validation = validation
        self.on_validation = on_validation
        self.handed = len(validation.history)

    def flush(self) -> None:
        """Hand over every row not handed over yet."""
        history = self.validation.history
        while self.handed < len(history):
            self.handed += 1
            self.on_validation(history[self.handed - 1])

    def _on_training_start(self) -> None:
        self.flush()

    def _on_rollout_start(self) -> None:
        self.flush()

    def _on_step(self) -> bool:
        return True
