"""Typed sections of ``params.yaml``.

Each dataclass mirrors one top-level section of ``params.yaml``. The file is parsed and
validated once, at the edge (:func:`load_params`); library functions take the section they
need, never the whole file. Unknown keys, wrong types and out-of-range values raise
:class:`ConfigError` with a one-line message naming the parameter.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, Union

import yaml

SCENARIOS = ("synthetic", "ahr2021", "local")
SPAWNS = ("uniform_sector", "gaussian_formation")


class ConfigError(ValueError):
    """A parameter is missing, unknown, of the wrong type or out of range."""


def _require(condition: bool, name: str, problem: str) -> None:
    if not condition:
        raise ConfigError(f"params: {name}: {problem}")


@dataclass(frozen=True)
class SyntheticData:
    """The procedural Ahr-like valley.

    Attributes:
        width_km: AOI extent east-west in kilometres.
        height_km: AOI extent north-south in kilometres.
        n_villages: Villages along the valley roads.
        n_farms: Scattered farmsteads.
        flood_height_m: Water level above the river channel, metres.
    """

    width_km: float = 8.0
    height_km: float = 6.0
    n_villages: int = 9
    n_farms: int = 40
    flood_height_m: float = 4.0

    def __post_init__(self) -> None:
        _require(self.width_km >= 1 and self.height_km >= 1, "data.synthetic.width_km/height_km",
                 "must be at least 1 km")
        _require(self.width_km * self.height_km <= 1000, "data.synthetic.width_km/height_km",
                 "AOI larger than 1000 km²")
        _require(self.n_villages >= 0 and self.n_farms >= 0, "data.synthetic.n_villages/n_farms",
                 "must be >= 0")
        _require(self.flood_height_m > 0, "data.synthetic.flood_height_m", "must be > 0")


@dataclass(frozen=True)
class EmsProduct:
    """One Copernicus EMS vector package.

    Attributes:
        name: Product name, e.g. ``EMSR517_AOI15_GRA_PRODUCT_r1_RTP01_v1``.
        url: Download URL of the vector zip.
        sha256: Expected SHA-256 of the zip, or None to trust on first use.
        member_sha256: Expected SHA-256 of individual members of the zip, by member name.
    """

    name: str
    url: str
    sha256: str | None = None
    member_sha256: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Ahr2021Data:
    """Sources of the real 2021 Ahr valley event."""

    products: list[EmsProduct] = field(default_factory=list)
    dem_url_template: str = (
        "https://copernicus-dem-30m.s3.amazonaws.com/Copernicus_DSM_COG_10_{lat}_00_{lon}_00_DEM/"
        "Copernicus_DSM_COG_10_{lat}_00_{lon}_00_DEM.tif"
    )
    overpass_date: str = "2021-07-01T00:00:00Z"
    retries: int = 5
    backoff_s: float = 1.0
    timeout_s: float = 60.0

    def __post_init__(self) -> None:
        _require(self.retries >= 0, "data.ahr2021.retries", "must be >= 0")
        _require(self.backoff_s >= 0, "data.ahr2021.backoff_s", "must be >= 0")
        _require(self.timeout_s > 0, "data.ahr2021.timeout_s", "must be > 0")


@dataclass(frozen=True)
class LocalData:
    """Files a user already has. Paths are relative to the repository root."""

    ems: str | None = None
    osm: str | None = None
    dem: str | None = None


@dataclass(frozen=True)
class Data:
    """Which disaster to turn into tiles."""

    scenario: str = "synthetic"
    seed: int = 2021
    synthetic: SyntheticData = field(default_factory=SyntheticData)
    ahr2021: Ahr2021Data = field(default_factory=Ahr2021Data)
    local: LocalData = field(default_factory=LocalData)

    def __post_init__(self) -> None:
        _require(self.scenario in SCENARIOS, "data.scenario",
                 f"unknown scenario {self.scenario!r}; expected one of {', '.join(SCENARIOS)}")
        if self.scenario == "local":
            _require(self.local.ems is not None, "data.local.ems",
                     "required when data.scenario=local")


@dataclass(frozen=True)
class Grid:
    """The raster grid every layer is resampled to.

    Attributes:
        crs: Projected CRS of all layers (the paper uses UTM 32N, EPSG:25832).
        resolution_m: Pixel size in metres.
        tile_size_m: Edge of a square tile in metres.
    """

    crs: str = "EPSG:25832"
    resolution_m: float = 2.0
    tile_size_m: float = 1000.0

    def __post_init__(self) -> None:
        _require(self.resolution_m > 0, "grid.resolution_m", "must be > 0")
        _require(self.tile_size_m > 0, "grid.tile_size_m", "must be > 0")
        ratio = self.tile_size_m / self.resolution_m
        _require(abs(ratio - round(ratio)) < 1e-9, "grid.tile_size_m",
                 "must be a whole multiple of grid.resolution_m")

    @property
    def tile_px(self) -> int:
        """Tile edge in pixels."""
        return int(round(self.tile_size_m / self.resolution_m))


@dataclass(frozen=True)
class Fusion:
    """Matching EMS damage points to building footprints (metres)."""

    max_distance_m: float = 15.0
    fallback_size_m: float = 12.0

    def __post_init__(self) -> None:
        _require(self.max_distance_m >= 0, "fusion.max_distance_m", "must be >= 0")
        _require(self.fallback_size_m > 0, "fusion.fallback_size_m", "must be > 0")


@dataclass(frozen=True)
class SplitCounts:
    """Tiles per class in one held-out split."""

    important: int = 3
    empty: int = 2

    def __post_init__(self) -> None:
        _require(self.important >= 0 and self.empty >= 0, "tiles.<split>", "counts must be >= 0")


@dataclass(frozen=True)
class Tiles:
    """Tile selection and the stratified split."""

    min_aoi_fraction: float = 0.25
    important_min_damage_px: int = 2000
    split_seed: int = 7
    val: SplitCounts = field(default_factory=SplitCounts)
    test: SplitCounts = field(default_factory=SplitCounts)
    figure_tile: str | None = None

    def __post_init__(self) -> None:
        _require(0.0 <= self.min_aoi_fraction <= 1.0, "tiles.min_aoi_fraction", "must be in [0, 1]")
        _require(self.important_min_damage_px >= 1, "tiles.important_min_damage_px", "must be >= 1")


@dataclass(frozen=True)
class Fleet:
    """The fixed-wing fleet (paper section 2.3)."""

    n_drones: int = 3
    speed_mps: float = 25.0
    altitude_m: float = 200.0
    yaw_rate_dps: float = 15.0
    dt_s: float = 0.2
    action_repeat: int = 4
    horizon_s: float = 45.0
    min_separation_m: float = 50.0

    def __post_init__(self) -> None:
        _require(self.n_drones >= 1, "fleet.n_drones", "must be >= 1")
        _require(self.speed_mps > 0, "fleet.speed_mps", "must be > 0")
        _require(self.yaw_rate_dps > 0, "fleet.yaw_rate_dps", "must be > 0")
        _require(self.dt_s > 0, "fleet.dt_s", "must be > 0")
        _require(self.action_repeat >= 1, "fleet.action_repeat", "must be >= 1")
        _require(self.horizon_s > 0, "fleet.horizon_s", "must be > 0")
        _require(self.min_separation_m >= 0, "fleet.min_separation_m", "must be >= 0")


@dataclass(frozen=True)
class Sensor:
    """The downward camera: a square ground footprint aligned with the heading."""

    footprint_m: float = 192.0
    fov_deg: float = 50.0

    def __post_init__(self) -> None:
        _require(self.footprint_m > 0, "sensor.footprint_m", "must be > 0")


@dataclass(frozen=True)
class Observation:
    """Egocentric crops (paper section 2.4)."""

    crop_px: int = 96
    coverage_window_m: float = 500.0

    def __post_init__(self) -> None:
        _require(self.crop_px >= 8, "observation.crop_px", "must be >= 8")
        _require(self.coverage_window_m > 0, "observation.coverage_window_m", "must be > 0")


@dataclass(frozen=True)
class Reward:
    """Weights of eq. 3. Penalties (``time``, ``crash``) are given as positive magnitudes.

    Attributes:
        pixel: Per newly covered 2 m cell (dense exploration term).
        flood: Per newly seen flood cell.
        damaged: Per newly seen cell of damage grade ``target_min_grade``..2.
        destroyed: Per newly seen cell of damage grade 3.
        survival: Per decision (env step) survived.
        time: Penalty per decision, subtracted.
        crash: Penalty when the episode ends by a crash (border or separation), subtracted.
        completion: Bonus when the fleet reaches the mission horizon.
        target_min_grade: Lowest damage grade (1 possibly damaged, 2 damaged, 3 destroyed) that
            counts as a target, for the semantic reward and the discovery rate.
    """

    pixel: float = 1e-4
    flood: float = 0.02
    damaged: float = 0.05
    destroyed: float = 0.10
    survival: float = 0.01
    time: float = 0.005
    crash: float = 500.0
    completion: float = 50.0
    target_min_grade: int = 1

    def __post_init__(self) -> None:
        for name in ("pixel", "flood", "damaged", "destroyed", "survival", "time", "crash",
                     "completion"):
            _require(getattr(self, name) >= 0, f"reward.{name}",
                     "must be >= 0 (penalties are positive magnitudes)")
        _require(self.flood < self.damaged < self.destroyed, "reward.flood/damaged/destroyed",
                 "must be ordered flood < damaged < destroyed")
        _require(self.target_min_grade in (1, 2, 3), "reward.target_min_grade",
                 "must be 1, 2 or 3")


FORMATION_EDGES = ("random", "north", "east", "south", "west")


@dataclass(frozen=True)
class Spawn:
    """Spawn strategies (paper section 4.3). Distances in metres.

    Attributes:
        train: Strategy used for training (``uniform_sector``).
        test: Strategy used for evaluation (``gaussian_formation``).
        formation_spacing_m: Spacing of the ideal formation points along the entry edge.
        sigma_lateral_m: Gaussian noise along the entry edge (gaussian_formation).
        sigma_longitudinal_m: Gaussian noise across the entry edge, along the heading.
        edge_margin_m: uniform_sector: positions along an edge are drawn from
            U[edge_margin_m, L - edge_margin_m] (0 gives the paper's U[0, L]).
        formation_depth_m: Depth of the ideal formation points inside the entry edge.
        formation_edge: Entry edge of gaussian_formation: ``random`` (drawn per episode) or
            one of ``north``, ``east``, ``south``, ``west``.
        sector_depth_m: Depth inside the edge at which uniform_sector drones start (0 = on it).
        min_spawn_separation_m: A draw with any pair closer than this is redrawn.
    """

    train: str = "uniform_sector"
    test: str = "gaussian_formation"
    formation_spacing_m: float = 250.0
    sigma_lateral_m: float = 25.0
    sigma_longitudinal_m: float = 25.0
    edge_margin_m: float = 100.0
    formation_depth_m: float = 100.0
    formation_edge: str = "random"
    sector_depth_m: float = 0.0
    min_spawn_separation_m: float = 100.0

    def __post_init__(self) -> None:
        for name in ("train", "test"):
            _require(getattr(self, name) in SPAWNS, f"spawn.{name}",
                     f"unknown spawn {getattr(self, name)!r}; expected one of {', '.join(SPAWNS)}")
        _require(self.sigma_lateral_m >= 0 and self.sigma_longitudinal_m >= 0,
                 "spawn.sigma_*", "must be >= 0")
        _require(self.formation_spacing_m >= 0, "spawn.formation_spacing_m", "must be >= 0")
        for name in ("edge_margin_m", "formation_depth_m", "sector_depth_m",
                     "min_spawn_separation_m"):
            _require(getattr(self, name) >= 0, f"spawn.{name}", "must be >= 0")
        _require(self.formation_edge in FORMATION_EDGES, "spawn.formation_edge",
                 f"unknown edge {self.formation_edge!r}; expected one of "
                 f"{', '.join(FORMATION_EDGES)}")


@dataclass(frozen=True)
class Params:
    """All of ``params.yaml``. Sections later issues add are kept as raw mappings in ``extra``."""

    data: Data = field(default_factory=Data)
    grid: Grid = field(default_factory=Grid)
    fusion: Fusion = field(default_factory=Fusion)
    tiles: Tiles = field(default_factory=Tiles)
    fleet: Fleet = field(default_factory=Fleet)
    sensor: Sensor = field(default_factory=Sensor)
    observation: Observation = field(default_factory=Observation)
    reward: Reward = field(default_factory=Reward)
    spawn: Spawn = field(default_factory=Spawn)
    # Default factories are lambdas: these sections are defined further down the module.
    profile: str = "quick"
    profiles: dict[str, Any] = field(default_factory=lambda: {"quick": {}})
    policy: Policy = field(default_factory=lambda: Policy())
    ppo: Ppo = field(default_factory=lambda: Ppo())
    train: Train = field(default_factory=lambda: Train())
    evaluate: Evaluate = field(default_factory=lambda: Evaluate())
    figures: Figures = field(default_factory=lambda: Figures())
    extra: dict[str, Any] = field(default_factory=dict)


T = TypeVar("T")


def _convert(value: Any, annotation: Any, name: str) -> Any:
    """Convert a YAML value to ``annotation``, raising ConfigError naming ``name``."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        return _convert(value, non_none[0], name)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"params: {name}: expected a mapping, got {value!r}")
        return from_dict(annotation, value, prefix=name)  # type: ignore[arg-type]
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"params: {name}: expected a list, got {value!r}")
        return [_convert(v, args[0], f"{name}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"params: {name}: expected a mapping, got {value!r}")
        return {str(k): _convert(v, args[1], f"{name}.{k}") for k, v in value.items()}
    if annotation is Any:
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"params: {name}: expected true/false, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"params: {name}: expected a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"params: {name}: expected an integer, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"params: {name}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], values: dict[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys.

    Args:
        cls: A dataclass type.
        values: The mapping, as parsed from YAML.
        prefix: Dotted name of the section, for error messages.

    Returns:
        The validated instance.

    Raises:
        ConfigError: On an unknown key, a wrong type or a value out of range.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - fields)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"params: unknown key {where}{unknown[0]}")
    kwargs = {
        key: _convert(value, hints[key], f"{prefix}.{key}" if prefix else key)
        for key, value in values.items()
    }
    try:
        return cls(**kwargs)
    except TypeError as error:
        raise ConfigError(f"params: {prefix or cls.__name__}: {error}") from None


def params_from_dict(raw: dict[str, Any]) -> Params:
    """Validate a whole ``params.yaml`` mapping; sections without a dataclass go to ``extra``."""
    known = {f.name for f in dataclasses.fields(Params)} - {"extra"}
    typed = {k: v for k, v in raw.items() if k in known}
    extra = {k: v for k, v in raw.items() if k not in known}
    params = from_dict(Params, typed)
    return dataclasses.replace(params, extra=extra)


def load_params(path: str | Path = "params.yaml") -> Params:
    """Read and validate ``params.yaml``.

    Raises:
        ConfigError: If the file is missing, is not YAML, or a value is invalid.
    """
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({str(error).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of sections")
    return params_from_dict(raw)


# --- Learning, evaluation and figures (the experiment issue) --------------------------------

ARCHS = ("paper", "fast")
DEVICES = ("auto", "cpu", "cuda")
PROFILE_SECTIONS = ("policy", "ppo", "train", "evaluate", "figures")


@dataclass(frozen=True)
class Policy:
    """The policy network (paper section 3.5).

    Attributes:
        arch: ``paper`` — the paper's late-fusion CNN on 96×96 crops (for a GPU); ``fast`` — a
            small late-fusion CNN on crops averaged down inside the network (for a CPU).
    """

    arch: str = "fast"

    def __post_init__(self) -> None:
        _require(self.arch in ARCHS, "policy.arch",
                 f"unknown architecture {self.arch!r}; expected one of {', '.join(ARCHS)}")


@dataclass(frozen=True)
class Ppo:
    """Stable-Baselines3 PPO hyperparameters (names as in ``stable_baselines3.PPO``).

    Attributes:
        learning_rate: Adam step size.
        n_steps: Decisions collected per environment per rollout.
        batch_size: Minibatch size in samples.
        n_epochs: Passes over each rollout.
        gamma: Discount per decision (0.8 s).
        gae_lambda: GAE parameter.
        clip_range: PPO clipping of the probability ratio.
        ent_coef: Entropy bonus weight.
        vf_coef: Value-loss weight.
        max_grad_norm: Gradient clipping norm.
        target_kl: Early stop of an update past this KL, or None.
        normalize_reward: Scale rewards by a running estimate of the return's standard
            deviation (SB3 ``VecNormalize(norm_obs=False)``); observations are never normalised.
    """

    learning_rate: float = 3e-4
    n_steps: int = 64
    batch_size: int = 256
    n_epochs: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float | None = None
    normalize_reward: bool = True

    def __post_init__(self) -> None:
        _require(self.learning_rate > 0, "ppo.learning_rate", "must be > 0")
        _require(self.n_steps >= 1, "ppo.n_steps", "must be >= 1")
        _require(self.batch_size >= 2, "ppo.batch_size", "must be >= 2")
        _require(self.n_epochs >= 1, "ppo.n_epochs", "must be >= 1")
        _require(0 < self.gamma <= 1, "ppo.gamma", "must be in (0, 1]")
        _require(0 <= self.gae_lambda <= 1, "ppo.gae_lambda", "must be in [0, 1]")
        _require(self.clip_range > 0, "ppo.clip_range", "must be > 0")
        _require(self.ent_coef >= 0, "ppo.ent_coef", "must be >= 0")
        _require(self.vf_coef >= 0, "ppo.vf_coef", "must be >= 0")
        _require(self.max_grad_norm > 0, "ppo.max_grad_norm", "must be > 0")
        _require(self.target_kl is None or self.target_kl > 0, "ppo.target_kl",
                 "must be > 0 or null")


@dataclass(frozen=True)
class Train:
    """The training run.

    Attributes:
        total_timesteps: Environment decisions to train for (summed over environments).
        n_envs: Environments stepped together in one process.
        seed: Seed of PPO, the networks and the training environments.
        torch_threads: Threads torch may use; 0 = one per CPU core.
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        eval_every_steps: Validation every this many decisions; the best model is kept.
        eval_seeds: Episodes per validation tile at each validation.
        max_crash_rate: A validation counts for the best model only when its crash rate is at
            most this; if none qualifies, the safest (then most discovering) one is kept.
        checkpoint_every_steps: A resumable checkpoint every this many decisions.
        progress_bar: Show a tqdm progress bar on stderr.
    """

    total_timesteps: int = 350_000
    n_envs: int = 16
    seed: int = 0
    torch_threads: int = 2
    device: str = "auto"
    eval_every_steps: int = 25_000
    eval_seeds: int = 4
    max_crash_rate: float = 0.05
    checkpoint_every_steps: int = 25_000
    progress_bar: bool = True

    def __post_init__(self) -> None:
        _require(self.total_timesteps >= 1, "train.total_timesteps", "must be >= 1")
        _require(self.n_envs >= 1, "train.n_envs", "must be >= 1")
        _require(self.torch_threads >= 0, "train.torch_threads", "must be >= 0")
        _require(self.device in DEVICES, "train.device",
                 f"unknown device {self.device!r}; expected one of {', '.join(DEVICES)}")
        _require(self.eval_every_steps >= 1, "train.eval_every_steps", "must be >= 1")
        _require(self.eval_seeds >= 1, "train.eval_seeds", "must be >= 1")
        _require(0 <= self.max_crash_rate <= 1, "train.max_crash_rate", "must be in [0, 1]")
        _require(self.checkpoint_every_steps >= 1, "train.checkpoint_every_steps", "must be >= 1")


@dataclass(frozen=True)
class Evaluate:
    """The test evaluation (paper section 5.2).

    Attributes:
        n_seeds: Episodes per test tile and method.
        seed: First episode seed; episode ``k`` of every tile uses ``seed + k`` for every method,
            so all methods meet the same spawns.
        deterministic: Take the policy's most likely action instead of sampling.
        confidence: Level of the reported intervals.
    """

    n_seeds: int = 20
    seed: int = 100_000
    deterministic: bool = True
    confidence: float = 0.95

    def __post_init__(self) -> None:
        _require(self.n_seeds >= 1, "evaluate.n_seeds", "must be >= 1")
        _require(self.seed >= 0, "evaluate.seed", "must be >= 0")
        _require(0 < self.confidence < 1, "evaluate.confidence", "must be in (0, 1)")


@dataclass(frozen=True)
class Figures:
    """The paper figures.

    Attributes:
        tile: Test tile id for Fig. 2, 6 and the GIF; None = the test tile with most damage.
        seed: Episode seed of Fig. 2, 6 and the GIF (an evaluation seed offset).
        n_spawn_samples: Episodes drawn per spawn strategy for Fig. 3.
        gif_fps: Frames per second of the GIF.
        gif_every: Keep every this many physics steps as a GIF frame.
        dpi: Resolution of the PNG figures.
    """

    tile: str | None = None
    seed: int = 0
    n_spawn_samples: int = 40
    gif_fps: int = 12
    gif_every: int = 4
    dpi: int = 110

    def __post_init__(self) -> None:
        _require(self.seed >= 0, "figures.seed", "must be >= 0")
        _require(self.n_spawn_samples >= 1, "figures.n_spawn_samples", "must be >= 1")
        _require(self.gif_fps >= 1, "figures.gif_fps", "must be >= 1")
        _require(self.gif_every >= 1, "figures.gif_every", "must be >= 1")
        _require(self.dpi >= 20, "figures.dpi", "must be >= 20")


def apply_profile(params: Params) -> Params:
    """Apply ``profiles[profile]`` on top of the learning sections.

    A profile is a mapping ``{section: {key: value}}`` over :data:`PROFILE_SECTIONS`; its values
    replace those of the sections as written in ``params.yaml`` (so under ``profile: paper`` a
    ``-S ppo.x=...`` on a key the profile also sets has no effect). ``quick`` may be empty.

    Raises:
        ConfigError: On an unknown profile, section or key, or a value out of range.
    """
    if params.profile not in params.profiles:
        known = ", ".join(sorted(params.profiles)) or "none defined"
        raise ConfigError(f"params: profile: unknown profile {params.profile!r}; "
                          f"expected one of {known}")
    overrides = params.profiles[params.profile] or {}
    if not isinstance(overrides, dict):
        raise ConfigError(f"params: profiles.{params.profile}: expected a mapping")
    changes: dict[str, Any] = {}
    for section, values in overrides.items():
        name = f"profiles.{params.profile}.{section}"
        if section not in PROFILE_SECTIONS:
            raise ConfigError(f"params: {name}: a profile may only set "
                              f"{', '.join(PROFILE_SECTIONS)}")
        if not isinstance(values, dict):
            raise ConfigError(f"params: {name}: expected a mapping")
        current = dataclasses.asdict(getattr(params, section))
        current.update(values)
        changes[section] = from_dict(type(getattr(params, section)), current, prefix=name)
    return dataclasses.replace(params, **changes)
