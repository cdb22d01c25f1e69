"""Training throughput of the default PPO loop, split by phase (not a timed test).

Definitions:

* **decision** = one env step of one copy of the fleet (all ``N`` drones choose an action), the
  unit of SB3's ``num_timesteps`` and of ``reports/train/metrics.json``'s ``steps_per_s``.
* Rates are **wall-clock** decisions per second of ``PPO.learn`` (rollouts and updates), over
  whole rollouts after an untimed warm-up one; the process's CPU time is printed beside them,
  with the load average, since the machine may be shared. Each timed rollout is its own
  ``learn`` call, so setups can be interleaved (the default beside the reference and the old
  default, and beside every candidate) and a changing load hits them alike; the learning rate
  is therefore the constant ``ppo.learning_rate`` instead of the linear schedule (the same
  work).

The loop measured is the default training loop of :func:`floodrl.experiment.train.train_agent`,
built from ``params.yaml`` with its profile applied: ``make_training_env`` (``train.n_envs`` copies
in a :class:`~floodrl.sim.vec_env.BatchedFleetVecEnv` over ``training_tile_list``, i.e. the
dihedral variants, damaged tiles repeated), ``VecNormalize`` on the reward,
:class:`~floodrl.experiment.fleet_ppo.FleetPPO` (SB3's PPO whose rollouts resample the crops to
the network's input once per decision and store that in the rollout buffer, under
``torch.inference_mode``) with the ``ppo.*`` defaults and :class:`~floodrl.policy.FleetPolicy`
with ``policy.arch`` (its context CNN without the pooling that is the identity at 32 px), torch
threads
from ``train.torch_threads`` (:func:`~floodrl.experiment.train.set_torch_threads`) and the
per-step callbacks (critic warm-up, episode metrics, progress, clock). Left out: the validation
and checkpoint callbacks (every 20,000 decisions; the initial validation of a cloned start is
12.9 s of the 57.9 s that ``make repro`` reports as 177 decisions/s).

Tiles are made in memory (:func:`floodrl.sim.fixtures.make_tile`, 500 x 500 px at 2 m, villages
and empty tiles), with the damage prior fitted on them and attached
(:mod:`floodrl.experiment.prior_channels`) for the context channels: no ``make repro`` needed.

Phases (each in seconds per 1,000 decisions and as a share of the total):

1. ``simulator``: ``BatchedFleetVecEnv.step_wait`` (physics, rendering, auto-resets).
2. ``policy inference``: the policy's forward passes in the rollouts (``forward`` and the
   bootstrap ``predict_values`` calls) and ``FleetPPO.policy_input`` (the resample before them).
3. ``gradient update``: ``PPO.train``.
4. ``other``: the rest of ``learn`` (rollout buffer, ``VecNormalize``, callbacks, GAE, tensor
   conversions).

Reference in the same run: SB3's plain ``MultiInputPolicy`` (``CombinedExtractor``: NatureCNN on
the image) on the same environment with the same PPO settings (SB3's ``PPO``). Beside them the
**old default** (``--no-old`` skips it): SB3's ``PPO`` with ``FleetPolicy``, the extractor
resampling the 96 px crops in every forward pass (every rollout step, every minibatch of every
epoch) from a buffer of 96 px crops, the context pool computed; ``--check`` shows the default's
rollouts are the old default's bit for bit (``tests/experiment/test_fleet_ppo.py`` also the
weights after updates). ``--candidates`` measures speed-ups prototyped here (monkeypatches and
subclasses, nothing in ``floodrl`` changed), each beside the default measured in the same run;
``--profile`` prints a cProfile of the default loop.

The train stage's memory on many training tiles is ``benchmarks/train_memory.py``'s (measured on
a tile store of 1,000 training tiles, beside 10).

Usage::

    python benchmarks/train_throughput.py [--rounds 4] [--no-reference] [--no-old] [--check]
        [--candidates all] [--candidate-rounds 3] [--profile]

The last line is ``train decisions/s: <N>``.

Findings with FleetPPO the default (2-core machine shared with another session and a training
run, 2026-12-21, 1-minute load 3.5-4.5 during the run, i.e. about half the two cores for it):

* Default loop (FleetPPO) 193 decisions/s beside the old default's 121 (x1.59) and the SB3
  ``MultiInputPolicy`` reference's 49 (x3.97), interleaved in the same run; per 1,000 decisions
  the default's simulator 1.27 s, inference 1.14 s, update 2.70 s (52 %), other 0.07 s, the old
  default's update 5.55 s (67 %) and other 0.40 s. ``--check``: the old default's rollouts bit
  for bit; batched_bootstrap gave them here too (it need not: a batch of 5 rounds otherwise than
  5 batches of 1); channels_last values 2.8e-7 apart. A second run (load 4.0-4.7): 153 beside
  92 (x1.67) and 40 (x3.81). Peak RSS 2.0-2.2 GB with the three loops in one process.
* Left (same math, other rounding, so not the default): ``channels_last`` x1.27 (update
  2.70 -> 2.22 s per 1k); ``combined`` (batched_bootstrap + channels_last + sim_threads) x1.18;
  ``sim_threads`` x0.88 at this load (both cores busy already).

Findings before FleetPPO (the old default then; 2026-12, load 1.0-1.6; the gains are ratios to a
default interleaved beside each candidate, which spread by about ±10 % run to run; the
candidates resample_in_env, inference_mode and pool_identity are the default now):

* Default loop 208 decisions/s (SB3 ``MultiInputPolicy`` reference 105); per 1,000 decisions
  simulator 0.79 s, inference 0.81 s, update 3.04 s (63 %), other 0.15 s. cProfile: the
  antialiased 96 -> 32 px resample is 24 % of the loop (in every rollout step and again in
  every minibatch of every epoch), conv backward 19 %, the Numba step 14 %, conv forward 12 %,
  the rollout buffer's copies of the 96 px observations 13 %; the callbacks cost nothing
  measurable (``no_callbacks`` x0.93).
* ``resample_in_env`` (same rollouts, bit for bit: ``--check``) x1.43-1.60; ``crop_32``
  (crops rendered at 32 px, nearest) x1.98, simulator 0.79 -> 0.28 s per 1k; ``channels_last``
  x1.06-1.14; ``sim_threads`` simulator -30 %; ``pool_identity``, ``inference_mode``,
  ``batched_bootstrap``, ``torch_compile`` x1.03-1.06 (noise); ``threads_1`` x0.78 on a quiet
  machine, x1.25 at load 6; ``batch_1024`` x0.79; ``epochs_2`` x1.30.
* Together: ``combined`` (all that keep the computation) x1.96-2.18 (351-488/s);
  ``combined+crop_32`` x2.64-2.73 (543-563/s); ``combined+crop_32+epochs_2`` x2.72-2.98
  (573-652/s). After them the update is 53-64 % of the time, most of it convolution backward.
* Memory (before the tiles were read lazily and their variants viewed, 2026-12): 1.67 GB +
  128 MB per training tile, the variants materialised and copied per simulator; now
  ``benchmarks/train_memory.py``.
"""

from __future__ import annotations

import os

# Torch's OpenMP workers wait passively (as floodrl.experiment sets it); before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import dataclasses  # noqa: E402
import io  # noqa: E402
import pstats  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from numba import njit  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.buffers import RolloutBuffer  # noqa: E402
from stable_baselines3.common.callbacks import CallbackList  # noqa: E402
from stable_baselines3.common.logger import Logger  # noqa: E402
from stable_baselines3.common.utils import obs_as_tensor  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv, VecNormalize  # noqa: E402

from floodrl.config import Params, apply_profile, as_dict, load_params, replace  # noqa: E402
from floodrl.experiment.callbacks import (  # noqa: E402
    ClockCallback,
    CriticWarmupCallback,
    EpisodeMetricsCallback,
    ProgressCallback,
)
from floodrl.experiment.fleet_ppo import FleetPPO  # noqa: E402
from floodrl.experiment.prior_channels import attach_prior, fit_prior, uses_context  # noqa: E402
from floodrl.experiment.tracking import MlflowWriter  # noqa: E402
from floodrl.experiment.train import (  # noqa: E402
    make_training_env,
    select_device,
    set_torch_threads,
    training_tile_list,
)
from floodrl.policy import FleetPolicy, policy_kwargs  # noqa: E402
from floodrl.sim import kernels  # noqa: E402
from floodrl.sim.fixtures import make_tile  # noqa: E402
from floodrl.sim.vec_env import BatchedFleetVecEnv  # noqa: E402
from floodrl.tile import Tile  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PHASES = ("sim", "infer", "update", "other")
PHASE_NAMES = {"sim": "simulator", "infer": "policy inference", "update": "gradient update",
               "other": "other"}
CANDIDATES = ("old_default", "batched_bootstrap", "sim_threads", "channels_last", "threads_1",
              "threads_split", "torch_compile", "no_callbacks", "batch_512", "batch_1024",
              "epochs_2", "crop_32", "combined")
# Candidates that change what is learned (a PPO hyperparameter, the observation), not only how
# fast: crop_32 renders the crops at the network's 32 px input (nearest sampling, no antialiasing)
# instead of 96 px resampled by the network.
CHANGES_ALGORITHM = {"batch_512": "changes PPO", "batch_1024": "changes PPO",
                     "epochs_2": "changes PPO", "crop_32": "changes the observation"}
# The same arithmetic in another order: other rounding (values ~1e-7 apart), so not the default's
# rollouts bit for bit once a sampled action flips (check_candidates measures it).
OTHER_ROUNDING = {"batched_bootstrap": "other rounding", "channels_last": "other rounding"}
# The candidates that keep the computation (up to rounding), together; the ones that keep it bit
# for bit (resample once per decision, inference_mode, the identity pool left out) are the
# default now (FleetPPO), and old_default is the loop before them (SB3's PPO, pool computed).
COMBINED = ("batched_bootstrap", "sim_threads", "channels_last")


# ---- timing ---------------------------------------------------------------------------------
class Timers:
    """Seconds accumulated per phase by wrapped callables (wall clock)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def reset(self) -> None:
        """Forget what was accumulated (after the warm-up)."""
        self.seconds = {}

    def wrap(self, fn: Callable[..., Any], key: str) -> Callable[..., Any]:
        """``fn``, adding its wall time to ``key``."""

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[key] = self.seconds.get(key, 0.0) + time.perf_counter() - t0

        return timed


def load_average() -> float:
    """The 1-minute load average (0 where the platform has none)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0


def peak_rss_gb() -> float:
    """Peak resident memory of this process so far, GB (``ru_maxrss`` is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


# ---- tiles ----------------------------------------------------------------------------------
def base_tiles(n_village: int, n_empty: int, seed: int = 0) -> list[Tile]:
    """Distinct in-memory scenes of the real shape (500 x 500 px at 2 m)."""
    return ([make_tile("village", seed=seed + i) for i in range(n_village)]
            + [make_tile("empty", seed=seed + 1000 + i) for i in range(n_empty)])


def with_prior(params: Params, train: Sequence[Tile], others: Sequence[Sequence[Tile]] = ()
               ) -> tuple[list[Tile], list[list[Tile]], float]:
    """``train`` (and ``others``) with the prior fitted on ``train`` attached, as ``run_train``
    does when the context channels are on; returns the fit's seconds too."""
    t0 = time.perf_counter()
    prior = fit_prior(params, train, [])
    fit_s = time.perf_counter() - t0
    if not uses_context(params.observation):
        return list(train), [list(o) for o in others], fit_s
    return attach_prior(train, prior), [attach_prior(o, prior) for o in others], fit_s


# ---- candidate speed-ups (prototypes) and the old default ------------------------------------
class BatchedBootstrapPPO(FleetPPO):
    """FleetPPO bootstrapping the truncated episodes' values in one batched call instead of one
    forward pass per finished env (the same arithmetic; another batch size rounds otherwise)."""

    def bootstrap_truncated(self, rewards: np.ndarray, dones: np.ndarray,
                            infos: list[dict[str, Any]]) -> None:
        """One value call for every truncated episode of the step."""
        boot = [i for i, done in enumerate(dones)
                if done and infos[i].get("terminal_observation") is not None
                and infos[i].get("TimeLimit.truncated", False)]
        if not boot:
            return
        terminal = {key: np.stack([infos[i]["terminal_observation"][key] for i in boot])
                    for key in infos[boot[0]]["terminal_observation"]}
        with th.inference_mode():
            values = self.policy.predict_values(
                obs_as_tensor(terminal, self.device))[:, 0]  # type: ignore[arg-type]
        rewards[boot] += self.gamma * values.cpu().numpy()


class ThreadedSim:
    """``kernels.step_render_batch`` compiled again with ``nogil=True`` and run on halves of the
    envs in two threads (the kernel steps and renders env by env, each env in its own rows of
    the fleet arrays, so halves are independent): the simulator then uses both cores instead of
    one. Installed in :mod:`floodrl.sim.kernels` for the candidate's run only."""

    def __init__(self, n_threads: int = 2) -> None:
        self.n_threads = n_threads
        self.kernel = njit(nogil=True)(kernels.step_render_batch.py_func)
        self.pool = ThreadPoolExecutor(n_threads)
        self.original = kernels.step_render_batch

    def __call__(self, fa: kernels.FleetArrays, actions: np.ndarray, physics: Any, res: float,
                 crops: kernels.CropSpec, out: np.ndarray) -> None:
        """The kernel's arguments; the per-env arrays (all but ``targets``) are split."""
        cuts = np.linspace(0, fa.poses.shape[0], self.n_threads + 1).astype(int)
        jobs = [self.pool.submit(
            self.kernel,
            fa._replace(**{name: getattr(fa, name)[a:b] for name in fa._fields
                           if name != "targets"}),
            actions[a:b], physics, res, crops, out[a:b])
            for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a]
        for job in jobs:
            job.result()

    def install(self) -> None:
        """Use it for every ``FleetSimulator.step``."""
        kernels.step_render_batch = self  # type: ignore[assignment]

    def uninstall(self) -> None:
        """Back to the original kernel."""
        kernels.step_render_batch = self.original


def restore_pool(extractor: Any) -> None:
    """Put back the context CNN's ``AdaptiveAvgPool2d(4)`` that the extractor leaves out where
    its input map is already 4 x 4 (the old default computed it: the same values)."""
    cnn = getattr(extractor, "context_cnn", None)
    if cnn is None:
        return
    for i, layer in enumerate(cnn):
        if isinstance(layer, th.nn.Identity):
            cnn[i] = th.nn.AdaptiveAvgPool2d(4)


# ---- the loop ---------------------------------------------------------------------------------
@dataclasses.dataclass
class Setup:
    """A PPO model on an instrumented environment, and what its timed rollouts took.

    Attributes:
        name: Label printed.
        model: The PPO model (its env, policy and ``train`` timed by :attr:`timers`).
        timers: The phases' seconds of the current rollout.
        params: All parameters (the callbacks read ``train``).
        use_callbacks: Run the default loop's per-step callbacks.
        enter, leave: Called around each of this setup's rollouts (global switches such as
            torch's thread count or the simulator's kernel, so setups can be interleaved).
        decisions, wall_s, cpu_s, phases, loads: Sums over the timed rollouts.
    """

    name: str
    model: PPO
    timers: Timers
    params: Params
    use_callbacks: bool = True
    enter: Callable[[], None] = lambda: None
    leave: Callable[[], None] = lambda: None
    decisions: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    phases: dict[str, float] = dataclasses.field(default_factory=dict)
    loads: list[float] = dataclasses.field(default_factory=list)

    @property
    def rate(self) -> float:
        """Decisions per wall-clock second over the timed rollouts."""
        return self.decisions / max(self.wall_s, 1e-9)

    def rollout(self, timed: bool = True, profiler: cProfile.Profile | None = None) -> None:
        """One ``learn`` of one rollout and its update (``n_steps × n_envs`` decisions)."""
        model = self.model
        n = model.n_steps * model.n_envs
        first = model.num_timesteps == 0
        self.enter()
        self.timers.reset()
        load = load_average()
        cpu0, wall0 = time.process_time(), time.perf_counter()
        if profiler is not None:
            profiler.enable()
        try:
            model.learn(n, callback=callbacks(self.params, n) if self.use_callbacks else None,
                        reset_num_timesteps=first)
        finally:
            if profiler is not None:
                profiler.disable()
            wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
            self.leave()
        if not timed:
            return
        self.decisions += n
        self.wall_s += wall
        self.cpu_s += cpu
        rest = wall
        for key in ("sim", "infer", "update"):
            spent = self.timers.seconds.get(key, 0.0)
            self.phases[key] = self.phases.get(key, 0.0) + spent
            rest -= spent
        self.phases["other"] = self.phases.get("other", 0.0) + rest
        self.loads.append(max(load, load_average()))


def build(name: str, params: Params, tiles: Sequence[Tile], reference: bool = False,
          options: Sequence[str] = ()) -> Setup:
    """The default training loop's model and environment (as ``train_agent`` builds them), with
    the phases timed; ``reference`` swaps in SB3's ``MultiInputPolicy``; ``options`` are
    candidate speed-ups (names of :data:`CANDIDATES`)."""
    cfg = params.train
    timers = Timers()
    raw = make_training_env(tiles, params, cfg.seed)
    assert isinstance(raw, BatchedFleetVecEnv)
    raw.step_wait = timers.wrap(raw.step_wait, "sim")  # type: ignore[method-assign]
    venv: VecEnv = raw
    if params.ppo.normalize_reward:
        venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=params.ppo.gamma)
    hp = as_dict(params.ppo)
    hp.pop("normalize_reward")
    # A constant learning rate (train_agent's falls linearly over the whole run): each timed
    # rollout is its own short learn() call, over which the schedule would fall to 0.
    hp.pop("lr_schedule")
    for option in options:
        if option.startswith("batch_"):
            hp["batch_size"] = int(option.split("_")[1])
        if option.startswith("epochs_"):
            hp["n_epochs"] = int(option.split("_")[1])
    device = select_device(cfg.device)
    cls: type[PPO] = FleetPPO
    if reference or "old_default" in options:
        cls = PPO
    elif "batched_bootstrap" in options:
        cls = BatchedBootstrapPPO
    if reference:
        model = cls("MultiInputPolicy", venv, seed=cfg.seed, device=device, verbose=0, **hp)
    else:
        model = cls(FleetPolicy, venv, seed=cfg.seed, device=device, verbose=0,
                    policy_kwargs=policy_kwargs(params.policy.arch), **hp)
    if "old_default" in options:
        restore_pool(model.policy.features_extractor)
    if "channels_last" in options:
        model.policy.to(memory_format=th.channels_last)  # type: ignore[call-overload]
    if "torch_compile" in options:
        model.policy.features_extractor.compile(dynamic=True)
    model.set_logger(Logger(None, [MlflowWriter()]))
    policy = model.policy
    policy.forward = timers.wrap(policy.forward, "infer")  # type: ignore[method-assign]
    policy.predict_values = timers.wrap(policy.predict_values, "infer")  # type: ignore[method-assign]
    model.train = timers.wrap(model.train, "update")  # type: ignore[method-assign]
    if isinstance(model, FleetPPO):  # the resample, once per decision, before forward
        model.policy_input = timers.wrap(model.policy_input, "infer")  # type: ignore[method-assign]
    setup = Setup(name, model, timers, params, use_callbacks="no_callbacks" not in options)
    threads = th.get_num_threads()
    if "threads_split" in options:
        collect = model.collect_rollouts

        def one_thread_rollouts(*args: Any, **kwargs: Any) -> bool:
            th.set_num_threads(1)
            try:
                return bool(collect(*args, **kwargs))
            finally:
                th.set_num_threads(threads)

        model.collect_rollouts = one_thread_rollouts  # type: ignore[method-assign]
    if "threads_1" in options:
        setup.enter = lambda: th.set_num_threads(1)
        setup.leave = lambda: th.set_num_threads(threads)
    if "sim_threads" in options:
        sim = ThreadedSim()
        setup.enter, setup.leave = sim.install, sim.uninstall
    return setup


def callbacks(params: Params, total: int) -> CallbackList:
    """The default loop's per-step callbacks (no validation or checkpoint, no bar drawn)."""
    return CallbackList([CriticWarmupCallback(params.train.critic_warmup_steps),
                         EpisodeMetricsCallback(), ProgressCallback(total, enabled=False),
                         ClockCallback(before_s=0.0)])


def interleave(setups: Sequence[Setup], rounds: int,
               profile: tuple[Setup, cProfile.Profile] | None = None) -> None:
    """One untimed warm-up rollout each, then ``rounds`` timed rollouts each, interleaved (the
    order reversed every other round) so that a shared machine's changing load hits all alike.
    """
    for setup in setups:
        setup.rollout(timed=False)
    for r in range(rounds):
        for setup in (setups if r % 2 == 0 else list(reversed(setups))):
            profiler = profile[1] if profile is not None and profile[0] is setup else None
            setup.rollout(profiler=profiler)


def report(setup: Setup, base: Setup | None = None) -> None:
    """Decisions/s (wall, per CPU second), load, gain over ``base``; then the phases in seconds
    per 1,000 decisions and as shares of the total."""
    gain = ""
    if base is not None:
        gain = (f"  x{setup.rate / base.rate:.2f} vs default ({base.rate:.0f}/s beside it; "
                f"per CPU s x{setup.decisions / setup.cpu_s / (base.decisions / base.cpu_s):.2f})")
    print(f"{setup.name:<34} {setup.rate:>6.0f} decisions/s  ({setup.decisions / setup.cpu_s:.0f}"
          f" per CPU s, CPU/wall {setup.cpu_s / setup.wall_s:.2f}, {setup.decisions} decisions, "
          f"load {min(setup.loads):.1f}-{max(setup.loads):.1f}){gain}")
    per_k = 1000.0 / setup.decisions
    parts = ", ".join(f"{PHASE_NAMES[k]} {setup.phases[k] * per_k:.2f} s "
                      f"({setup.phases[k] / setup.wall_s:.0%})" for k in PHASES)
    print(f"  per 1k decisions: {parts}; total {setup.wall_s * per_k:.2f} s")


def check_candidates(params: Params, tiles: Sequence[Tile]) -> None:
    """The default loop computes what the old one (SB3's PPO) computes, and the candidates
    that keep the computation how close they come: one rollout of each from the same seeds,
    compared on actions, values, log-probabilities and returns (no update)."""
    def rollout(options: Sequence[str]) -> RolloutBuffer:
        setup = build("check", params, tiles, options=options)
        model = setup.model
        _, callback = model._setup_learn(model.n_steps * model.n_envs, None)
        th.manual_seed(1234)
        model.collect_rollouts(model.env, callback, model.rollout_buffer,  # type: ignore[arg-type]
                               model.n_steps)
        return model.rollout_buffer

    base = rollout(())
    for options in (("old_default",), ("batched_bootstrap",), ("channels_last",)):
        other = rollout(options)
        same = bool(np.array_equal(base.actions, other.actions))
        diffs = {k: float(np.abs(getattr(base, k) - getattr(other, k)).max())
                 for k in ("values", "log_probs", "returns")}
        print(f"check: {'+'.join(options)}: actions equal to the default's {same}, "
              f"max |value diff| {diffs['values']:.2g}, max |return diff| "
              f"{diffs['returns']:.2g}, bit for bit {same and not any(diffs.values())}")


def throughput(args: argparse.Namespace) -> None:
    """The default mode: default loop beside the reference, then candidates, profile."""
    params = apply_profile(load_params(ROOT / "params.yaml"))
    if args.n_steps:
        print(f"NOT THE DEFAULT LOOP: ppo.n_steps {args.n_steps} (--n-steps)")
        params = replace(params, ppo=replace(params.ppo, n_steps=args.n_steps))
    cfg = params.train
    threads = set_torch_threads(cfg.torch_threads)
    names = list(CANDIDATES) if args.candidates == "all" else \
        [c for c in args.candidates.split(",") if c]
    for name in names:
        for part in name.split("+"):
            if part not in CANDIDATES:
                raise SystemExit(f"--candidates: unknown candidate {part!r}; expected "
                                 f"{', '.join(CANDIDATES)}, several joined by +, or all")
    n_village = max(1, round(args.tiles * args.damaged_share))
    tiles, _, fit_s = with_prior(params, base_tiles(n_village, max(0, args.tiles - n_village)))
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; "
          f"{os.cpu_count()} cores; torch threads {threads}; device {select_device(cfg.device)}")
    print(f"default loop: policy.arch {params.policy.arch}, {cfg.n_envs} envs, context channels "
          f"{uses_context(params.observation)}, n_steps {params.ppo.n_steps}, batch "
          f"{params.ppo.batch_size}, {params.ppo.n_epochs} epochs; {len(tiles)} tiles "
          f"({n_village} with damage; prior fitted in {fit_s:.0f} s), "
          f"{len(training_tile_list(tiles, params))} in training_tile_list; {args.rounds} "
          f"timed rollouts of {params.ppo.n_steps * cfg.n_envs} decisions each, interleaved")
    if args.check:
        # Whole episodes (56-57 decisions) end in a rollout of 64 steps: the bootstrap runs.
        check_candidates(replace(params, ppo=replace(params.ppo, n_steps=64)), tiles)
    default = build("default (FleetPPO, FleetPolicy)", params, tiles)
    profiler = cProfile.Profile() if args.profile else None
    setups = [default]
    reference = old = None
    if not args.no_reference:
        reference = build("reference (SB3 MultiInputPolicy)", params, tiles, reference=True)
        setups.append(reference)
    if not args.no_old:
        old = build("old default (SB3 PPO, FleetPolicy)", params, tiles,
                    options=("old_default",))
        setups.append(old)
    interleave(setups, args.rounds, None if profiler is None else (default, profiler))
    for setup in setups:
        report(setup)
    for label, other in (("reference", reference), ("old default", old)):
        if other is not None:
            print(f"default / {label}: x{default.rate / other.rate:.2f}")
    print(f"peak RSS GB: {peak_rss_gb():.2f}")
    if profiler is not None:
        out = io.StringIO()
        stats = pstats.Stats(profiler, stream=out)
        stats.sort_stats("tottime").print_stats(args.profile_rows)
        print(out.getvalue())
    if names:
        print(f"candidates: each interleaved with a fresh default, {args.candidate_rounds} "
              "rollouts each")
    for name in names:
        options = tuple(o for part in name.split("+")
                        for o in (COMBINED if part == "combined" else (part,)))
        changes = sorted({{**CHANGES_ALGORITHM, **OTHER_ROUNDING}[o] for o in options
                          if o in CHANGES_ALGORITHM or o in OTHER_ROUNDING})
        label = f"{name} ({', '.join(changes)})" if changes else name
        changed = params
        if "crop_32" in options:
            changed = replace(params, observation=replace(params.observation, crop_px=32))
        pair = [build("default", params, tiles), build(label, changed, tiles, options=options)]
        interleave(pair, args.candidate_rounds)
        report(pair[1], pair[0])
        print(f"    default beside it: {pair[0].rate:.0f}/s, load "
              f"{min(pair[0].loads):.1f}-{max(pair[0].loads):.1f}")
        del pair
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"train decisions/s: {default.rate:.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4,
                        help="timed rollouts (1,024 decisions each) of the default loop, the "
                             "reference and the old default, interleaved")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the MultiInputPolicy reference")
    parser.add_argument("--no-old", action="store_true",
                        help="skip the old default loop (SB3's PPO) beside the default")
    parser.add_argument("--candidates", default="",
                        help=f"comma-separated speed-ups to measure ({', '.join(CANDIDATES)}; "
                             "several applied together joined by +) or all")
    parser.add_argument("--candidate-rounds", type=int, default=3,
                        help="timed rollouts of each candidate and of the default beside it")
    parser.add_argument("--tiles", type=int, default=8, help="distinct training tiles")
    parser.add_argument("--n-steps", type=int, default=0,
                        help="override ppo.n_steps (smoke tests only: not the default loop)")
    parser.add_argument("--damaged-share", type=float, default=0.5,
                        help="share of training tiles with damage (villages; the rest empty)")
    parser.add_argument("--check", action="store_true",
                        help="check that the default gives the old default's rollouts, and "
                             "how close the candidates come")
    parser.add_argument("--profile", action="store_true",
                        help="cProfile the default loop's timed run")
    parser.add_argument("--profile-rows", type=int, default=25)
    args = parser.parse_args()
    throughput(args)


if __name__ == "__main__":
    main()
