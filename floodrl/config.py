"""Typed sections of ``params.yaml``, validated by their type hints.

Each section is a frozen pydantic dataclass mirroring one top-level section of
``params.yaml``, in the file's order. The type hints carry every rule: ``Literal`` types list
the allowed values, ``Field`` constraints the ranges, and a ``model_validator`` the few rules
that relate several fields. The file is parsed and validated once, at the edge
(:func:`load_params`); library functions take the section they need, never the whole file,
and trust it. Unknown keys, wrong types and out-of-range values raise :class:`ConfigError`
with a one-line message naming the dotted parameter, e.g. ``params: fleet.n_drones: must be
>= 1``. Sections are stdlib-compatible dataclasses: ``dataclasses.replace`` (validated again),
``dataclasses.asdict`` and ``dataclasses.fields`` work on them.

Numbers follow the YAML the file is written in: a float parameter takes an integer (``60`` is
``60.0``) and a YAML 1.1 exponent string (``5e-5``); an integer parameter takes an integral
float (``2.0``); booleans are never numbers and numbers never strings. Every float parameter is
finite: ``.inf`` and ``.nan`` are refused (``must be a finite number``), whatever its range.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
import types
from collections.abc import Callable
from dataclasses import field
from pathlib import Path
from typing import (
    Annotated,
    Any,
    Literal,
    Self,
    TypeVar,
    Union,
    dataclass_transform,
    get_args,
    get_origin,
)

import annotated_types
import pydantic
import pydantic.dataclasses
import yaml
from pydantic import (
    AllowInfNan,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

T = TypeVar("T")


class ConfigError(ValueError):
    """A parameter is missing, unknown, of the wrong type or out of range."""


# --- Scalar types -----------------------------------------------------------------------------

_YAML11_FLOAT = re.compile(r"[-+]?(\d+(\.\d*)?|\.\d+)[eE][-+]?\d+")


def _to_float(value: Any) -> Any:
    # PyYAML reads YAML 1.1, where 5e-5 (no dot) is a string; YAML 1.2 (DVC) a number.
    if isinstance(value, str) and _YAML11_FLOAT.fullmatch(value.strip()):
        return float(value)
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return float(value)
    return value  # the strict check refuses it (booleans included)


def _to_int(value: Any) -> Any:
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return int(value)
    return value


# Finite: no length, weight, time or rate of the study means anything at .inf or .nan (and
# .inf breaks arithmetic downstream: `grid.tile_size_m: .inf` was an OverflowError).
Float = Annotated[float, BeforeValidator(_to_float), Strict(), AllowInfNan(False)]
Int = Annotated[int, BeforeValidator(_to_int), Strict()]
Str = Annotated[str, Strict()]
Bool = Annotated[bool, Strict()]
Key = Annotated[str, BeforeValidator(str)]  # mapping keys: YAML may read `1:` as an integer

PositiveFloat = Annotated[Float, Field(gt=0)]
NonNegativeFloat = Annotated[Float, Field(ge=0)]
FinitePositiveFloat = Annotated[Float, Field(gt=0, allow_inf_nan=False)]
Fraction = Annotated[Float, Field(ge=0, le=1)]
PositiveInt = Annotated[Int, Field(ge=1)]
NonNegativeInt = Annotated[Int, Field(ge=0)]


# --- Allowed values ---------------------------------------------------------------------------

Scenario = Literal["synthetic", "ahr2021", "local"]
SpawnStrategy = Literal["uniform_sector", "gaussian_formation"]
FormationEdge = Literal["random", "north", "east", "south", "west"]
Arch = Literal["paper", "fast"]
LrSchedule = Literal["constant", "linear"]
ShieldMode = Literal["policy", "env", "none"]
Teacher = Literal["none", "greedy"]
Augmentation = Literal["none", "dihedral"]
Device = Literal["auto", "cpu", "cuda"]
PriorModel = Literal["hgb", "logistic"]
Calibration = Literal["isotonic", "none"]
SplitMode = Literal["stratified", "all_test"]
BaselineMethod = Literal["fixed_pattern", "prior_lawnmower", "greedy_planner", "greedy_value"]
ProfileSection = Literal["policy", "ppo", "train", "evaluate", "figures"]
HpoSection = Literal["ppo", "reward"]
HpoObjective = Literal["discovery", "coverage", "survival_steps"]

SCENARIOS: tuple[str, ...] = get_args(Scenario)
SPAWNS: tuple[str, ...] = get_args(SpawnStrategy)
FORMATION_EDGES: tuple[str, ...] = get_args(FormationEdge)
ARCHS: tuple[str, ...] = get_args(Arch)
LR_SCHEDULES: tuple[str, ...] = get_args(LrSchedule)
DEVICES: tuple[str, ...] = get_args(Device)
PRIOR_MODELS: tuple[str, ...] = get_args(PriorModel)
CALIBRATIONS: tuple[str, ...] = get_args(Calibration)
BASELINE_METHODS: tuple[str, ...] = get_args(BaselineMethod)
PROFILE_SECTIONS: tuple[str, ...] = get_args(ProfileSection)
HPO_SECTIONS: tuple[str, ...] = get_args(HpoSection)
HPO_OBJECTIVES: tuple[str, ...] = get_args(HpoObjective)

# What the error message calls a value of each choice ("unknown device 'tpu'; ...").
_NOUNS: dict[Any, str] = {
    Scenario: "scenario", SpawnStrategy: "spawn", FormationEdge: "edge", Arch: "architecture",
    LrSchedule: "schedule", ShieldMode: "shield mode", Teacher: "teacher",
    Augmentation: "augmentation", Device: "device", PriorModel: "model",
    Calibration: "calibration", BaselineMethod: "method",
}

SYNTHETIC_MAX_AREA_KM2 = 1000.0
SYNTHETIC_MAX_ASPECT = 20.0
SYNTHETIC_VILLAGES_PER_KM2 = 10
SYNTHETIC_FARMS_PER_KM2 = 50
SHIELD_MAX_DRONES = 6  # the shield enumerates 3^N joint actions per env
SHIELD_MAX_HORIZON = 4


# --- Sections ---------------------------------------------------------------------------------

_CONFIG = ConfigDict(extra="forbid")


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, pydantic.Field))
def _section(prefix: str) -> Callable[[type[T]], type[T]]:
    """Make a class a frozen params section whose errors name keys under ``prefix``.

    ``prefix`` is the section's dotted place in ``params.yaml`` (``baselines.greedy``), used
    when the section is built directly; validated inside :class:`Params` the error locations
    give the place.
    """
    def decorate(cls: type[T]) -> type[T]:
        section: Any = pydantic.dataclasses.dataclass(frozen=True, config=_CONFIG)(cls)
        validate = section.__init__

        @functools.wraps(validate)
        def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
            try:
                validate(self, *args, **kwargs)
            except ValidationError as error:
                raise ConfigError(_message(error, section, prefix)) from None

        section.__init__ = __init__
        return section  # type: ignore[no-any-return]

    return decorate


def _require(condition: bool, key: str, problem: str) -> None:
    """Inside a validator: fail with ``problem`` at ``key`` (dotted, relative to the section)."""
    if not condition:
        raise PydanticCustomError("config", "{problem}", {"key": key, "problem": problem})


@_section("data.synthetic.realism")
class SyntheticRealism:
    """What makes the synthetic world as uncertain as a real event (each knob 0 = off).

    The flood is computed on the true terrain; the DEM the files hold (what the agent and the
    prior see) is that terrain seen as real DEMs are: averaged over ``dem_res_m`` cells, with
    an error per cell and a void band. Damage follows flow intensity (depth × a velocity proxy
    from the distance to the channel and the valley's constriction) plus a hidden spatially
    correlated field (debris, flow paths) that no input shows. The building layer (OSM) is
    complete, partial or missing per block, and the OSM file declares where it is known.

    Attributes:
        dem_res_m: Cell of the written DEM, metres (0 = the exact terrain on the 1″ grid).
        dem_noise_m: Standard deviation of the written DEM's error per cell, metres.
        dem_void_share: Share of the AOI's width, along its west or east edge, without DEM.
        building_block_km: Side of the blocks whose building layer is drawn, whole kilometres.
        buildings_complete: Share of blocks whose OSM holds every building.
        buildings_partial: Share of blocks whose OSM holds ``partial_keep`` of them (the rest
            of the blocks hold none: the building layer is unknown there).
        partial_keep: Share of buildings a partial block holds.
        damage_field_m: Wavelength of the hidden damage field, metres.
        damage_field_sd: Its standard deviation, in logits of a building's damage probability
            (and in units of the damage-grade score).
        velocity_w: Weight of the flow intensity (depth × velocity proxy) in the grade score,
            against depth alone (0 = depth only).
    """

    dem_res_m: NonNegativeFloat = 90.0
    dem_noise_m: NonNegativeFloat = 4.0
    dem_void_share: Annotated[Float, Field(ge=0, le=0.9)] = 0.25
    building_block_km: PositiveInt = 1
    buildings_complete: Fraction = 0.3
    buildings_partial: Fraction = 0.3
    partial_keep: Fraction = 0.5
    damage_field_m: PositiveFloat = 45.0
    damage_field_sd: NonNegativeFloat = 2.5
    velocity_w: Fraction = 0.5

    @model_validator(mode="after")
    def _shares(self) -> Self:
        _require(self.buildings_complete + self.buildings_partial <= 1.0, "buildings_partial",
                 "buildings_complete + buildings_partial must be <= 1")
        return self


@_section("data.synthetic.world")
class SyntheticWorld:
    """A world of many distinct valley scenes in one AOI (issue 12); off by default.

    With ``n_scenes > 1`` the synthetic scenario lays ``n_scenes`` square scenes of
    ``scene_km`` × ``scene_km`` on a grid (``columns`` per row, row by row from the north-west)
    inside one AOI with whole-kilometre, tile-aligned edges. Each scene draws its own valley
    (orientation, floor width, meanders, side valleys), towns, farms, roads, flood level and
    damage pattern from the seed. The single-valley keys of ``data.synthetic`` (``width_km``,
    ``height_km``, ``n_villages``, ``n_farms``, ``flood_height_m``) then do not apply.

    Attributes:
        n_scenes: Scenes in the world; 1 = the single valley of ``data.synthetic`` (today's).
        scene_km: Side of one scene, whole kilometres (>= 2).
        columns: Scenes per row; 0 = ``ceil(sqrt(n_scenes))``.
        villages_per_km2: Mean villages per km² of a scene (Poisson), in [0, 2].
        farms_per_km2: Mean farmsteads per km² of a scene (Poisson), in [0, 20].
        flood_height_min_m: Lowest water level above the channel a scene draws, metres.
        flood_height_max_m: Highest one (uniform in between), metres, <= 50.
        dry_scenes: Share of scenes with no flood and no damage at all, in [0, 1].
    """

    n_scenes: PositiveInt = 1
    scene_km: Annotated[Int, Field(ge=2)] = 4
    columns: NonNegativeInt = 0
    villages_per_km2: Annotated[Float, Field(ge=0, le=2)] = 0.45
    farms_per_km2: Annotated[Float, Field(ge=0, le=20)] = 4.0
    flood_height_min_m: Annotated[Float, Field(gt=0, le=50)] = 2.0
    flood_height_max_m: Annotated[Float, Field(gt=0, le=50)] = 5.0
    dry_scenes: Fraction = 0.1

    @model_validator(mode="after")
    def _fits(self) -> Self:
        area = self.n_scenes * self.scene_km ** 2
        _require(area <= SYNTHETIC_MAX_AREA_KM2, "n_scenes",
                 f"{self.n_scenes} scenes of {self.scene_km} km × {self.scene_km} km cover "
                 f"{area:g} km², more than {SYNTHETIC_MAX_AREA_KM2:g} km²")
        _require(self.columns <= self.n_scenes, "columns",
                 f"more columns than the {self.n_scenes} scenes")
        _require(self.flood_height_min_m <= self.flood_height_max_m, "flood_height_min_m",
                 "must be <= flood_height_max_m")
        return self

    @property
    def n_columns(self) -> int:
        """Scenes per row of the world grid."""
        return self.columns or math.ceil(math.sqrt(self.n_scenes))

    @property
    def n_rows(self) -> int:
        """Rows of the world grid (the last one possibly part-filled)."""
        return math.ceil(self.n_scenes / self.n_columns)


@_section("data.synthetic")
class SyntheticData:
    """The procedural Ahr-like valley, or a world of many such scenes (``world``).

    Attributes:
        width_km: AOI extent east-west in kilometres (>= 1).
        height_km: AOI extent north-south in kilometres (>= 1; the AOI at most 1000 km² and at
            most 20 times as long as wide).
        n_villages: Villages along the valley roads (at most 10 per km²).
        n_farms: Scattered farmsteads (at most 50 per km²).
        flood_height_m: Water level above the river channel, metres, in (0, 50].
        world: Many scenes in one AOI instead of the single valley (``world.n_scenes > 1``).
        realism: The observed DEM, building-layer availability and damage process.
    """

    width_km: Annotated[Float, Field(ge=1)] = 8.0
    height_km: Annotated[Float, Field(ge=1)] = 6.0
    n_villages: NonNegativeInt = 9
    n_farms: NonNegativeInt = 40
    flood_height_m: Annotated[Float, Field(gt=0, le=50)] = 3.0
    world: SyntheticWorld = field(default_factory=SyntheticWorld)
    realism: SyntheticRealism = field(default_factory=SyntheticRealism)

    @model_validator(mode="after")
    def _fits(self) -> Self:
        area = self.width_km * self.height_km
        _require(area <= SYNTHETIC_MAX_AREA_KM2, "width_km/height_km",
                 f"AOI of {area:g} km² exceeds {SYNTHETIC_MAX_AREA_KM2:g} km²")
        aspect = max(self.width_km, self.height_km) / min(self.width_km, self.height_km)
        _require(aspect <= SYNTHETIC_MAX_ASPECT, "width_km/height_km",
                 f"aspect ratio above {SYNTHETIC_MAX_ASPECT:g}")
        _require(self.n_villages <= SYNTHETIC_VILLAGES_PER_KM2 * area, "n_villages",
                 f"too many for a {area:g} km² AOI (at most {SYNTHETIC_VILLAGES_PER_KM2} "
                 "per km²)")
        _require(self.n_farms <= SYNTHETIC_FARMS_PER_KM2 * area, "n_farms",
                 f"too many for a {area:g} km² AOI (at most {SYNTHETIC_FARMS_PER_KM2} per km²)")
        return self


@_section("data.ahr2021.products[<i>]")
class EmsProduct:
    """One Copernicus EMS vector package.

    Attributes:
        name: Product name, e.g. ``EMSR517_AOI15_GRA_PRODUCT_r1_RTP01_v1``.
        url: Download URL of the vector zip.
        sha256: Expected SHA-256 of the zip, or None to trust on first use.
        member_sha256: Expected SHA-256 of individual members of the zip, by member name.
    """

    name: Str
    url: Str
    sha256: Str | None = None
    member_sha256: dict[Key, Str] = field(default_factory=dict)


@_section("data.ahr2021")
class Ahr2021Data:
    """Sources of the real 2021 Ahr valley event.

    Attributes:
        products: The EMS vector packages.
        dem_url_template: URL of a Copernicus DEM tile, with ``{lat}`` and ``{lon}``.
        overpass_date: Date of the OSM snapshot queried from Overpass (ISO 8601).
        retries: Download retries (>= 0).
        backoff_s: First wait between retries, seconds (>= 0).
        timeout_s: Timeout of one request, seconds (> 0).
    """

    products: list[EmsProduct] = field(default_factory=list)
    dem_url_template: Str = (
        "https://copernicus-dem-30m.s3.amazonaws.com/Copernicus_DSM_COG_10_{lat}_00_{lon}_00_DEM/"
        "Copernicus_DSM_COG_10_{lat}_00_{lon}_00_DEM.tif"
    )
    overpass_date: Str = "2021-07-01T00:00:00Z"
    retries: NonNegativeInt = 5
    backoff_s: NonNegativeFloat = 1.0
    timeout_s: PositiveFloat = 60.0


def _one_or_many(value: Any) -> Any:
    """``data.local.ems``: one path or a list of paths, always kept as a list."""
    if isinstance(value, str):
        return [value]
    if value is None or isinstance(value, list):
        return value
    raise PydanticCustomError("config", "{problem}", {
        "key": "", "problem": f"expected a string or a list of strings, got {value!r}"})


@_section("data.local")
class LocalData:
    """Files a user already has. Paths are relative to the repository root.

    Attributes:
        ems: One EMS product (folder or vector zip) or a list of them (e.g. a grading map and
            its monitoring update, or several AOIs), kept as a list: fused into one tile set,
            the product of each tile recorded in the tile index (``product``).
        osm: Optional OSM file (``.osm``, ``.osm.pbf``, ``.gpkg``, ``.geojson``).
        dem: Optional DEM (GeoTIFF or SRTM ``.hgt``).
    """

    ems: Annotated[list[Str] | None, BeforeValidator(_one_or_many)] = None
    osm: Str | None = None
    dem: Str | None = None


@_section("data")
class Data:
    """Which disaster to turn into tiles.

    Attributes:
        scenario: ``synthetic``, ``ahr2021`` or ``local`` (which needs ``local.ems``).
        seed: Non-negative seed of the synthetic scene.
    """

    scenario: Scenario = "synthetic"
    seed: NonNegativeInt = 2021
    synthetic: SyntheticData = field(default_factory=SyntheticData)
    ahr2021: Ahr2021Data = field(default_factory=Ahr2021Data)
    local: LocalData = field(default_factory=LocalData)

    @model_validator(mode="after")
    def _local_needs_ems(self) -> Self:
        _require(self.scenario != "local" or bool(self.local.ems), "local.ems",
                 "required when data.scenario=local")
        return self


@_section("grid")
class Grid:
    """The raster grid every layer is resampled to.

    Attributes:
        crs: Projected CRS of all layers (the paper uses UTM 32N, EPSG:25832).
        resolution_m: Pixel size in metres.
        tile_size_m: Edge of a square tile in metres, a whole multiple of ``resolution_m``.
    """

    crs: Str = "EPSG:25832"
    resolution_m: PositiveFloat = 2.0
    tile_size_m: PositiveFloat = 1000.0

    @model_validator(mode="after")
    def _whole_tiles(self) -> Self:
        ratio = self.tile_size_m / self.resolution_m
        _require(abs(ratio - round(ratio)) < 1e-9, "tile_size_m",
                 "must be a whole multiple of grid.resolution_m")
        return self

    @property
    def tile_px(self) -> int:
        """Tile edge in pixels."""
        return int(round(self.tile_size_m / self.resolution_m))


@_section("fusion")
class Fusion:
    """Matching EMS damage points to building footprints (metres)."""

    max_distance_m: NonNegativeFloat = 15.0
    fallback_size_m: PositiveFloat = 12.0


@_section("tiles.<split>")
class SplitCounts:
    """Tiles per class in one held-out split."""

    important: NonNegativeInt = 3
    empty: NonNegativeInt = 2


@_section("tiles")
class Tiles:
    """Tile selection and the stratified split.

    ``min_osm_coverage`` keeps only tiles with at least this fraction of their area inside the
    OSM source's extent (its ``.osm`` ``<bounds>``, else the hull of its features), so a partial
    OSM source does not make the tiles outside it look empty of buildings; 0 keeps all.

    ``split``: ``stratified`` draws ``val`` and ``test`` (the rest trains); ``all_test`` puts
    every kept tile in the test split (a tile store only flown by a model trained elsewhere,
    ``pipeline.transfer``). ``test_products``: EMS products (names as in the tile index's
    ``product``) whose tiles are the whole test split; ``test``'s counts are then unused and
    ``val`` is drawn from the other products' tiles.
    """

    min_aoi_fraction: Fraction = 0.25
    min_osm_coverage: Fraction = 0.0
    important_min_damage_px: PositiveInt = 1000
    split_seed: Int = 7
    split: SplitMode = "stratified"
    test_products: list[Str] = field(default_factory=list)
    val: SplitCounts = field(default_factory=lambda: SplitCounts(important=2, empty=2))
    test: SplitCounts = field(default_factory=lambda: SplitCounts(important=3, empty=3))
    figure_tile: Str | None = None

    @model_validator(mode="after")
    def _one_test_rule(self) -> Self:
        _require(self.split == "stratified" or not self.test_products, "test_products",
                 "cannot be combined with tiles.split=all_test")
        return self


@_section("fleet")
class Fleet:
    """The fixed-wing fleet (paper section 2.3).

    Attributes:
        n_drones: Drones N (>= 1; at most 6 with the safety shield).
        speed_mps: Airspeed, m/s (finite, > 0).
        altitude_m: Flight altitude, metres.
        yaw_rate_dps: Turn rate, degrees per second (finite, > 0).
        dt_s: Physics step, seconds (finite, > 0).
        action_repeat: Physics steps per decision (>= 1).
        horizon_s: Mission length, seconds (finite, > 0).
        min_separation_m: Closest allowed distance between two drones, metres.
        safety_shield: Run every joint action through :class:`floodrl.sim.shield.SafetyShield`
            (replaced by the closest provably crash-free one when unsafe). Off in the paper and
            by default here; ``params.yaml`` turns it on for every method alike.
        shield_horizon_decisions: Free decisions the shield searches before its escape plan
            (1..4).
    """

    n_drones: PositiveInt = 3
    speed_mps: FinitePositiveFloat = 25.0
    altitude_m: Float = 200.0
    yaw_rate_dps: FinitePositiveFloat = 15.0
    dt_s: FinitePositiveFloat = 0.2
    action_repeat: PositiveInt = 4
    horizon_s: FinitePositiveFloat = 45.0
    min_separation_m: NonNegativeFloat = 50.0
    safety_shield: Bool = False
    shield_horizon_decisions: Annotated[Int, Field(ge=1, le=SHIELD_MAX_HORIZON)] = 2

    @model_validator(mode="after")
    def _shield_fits(self) -> Self:
        _require(not self.safety_shield or self.n_drones <= SHIELD_MAX_DRONES, "n_drones",
                 f"the shield handles 1..{SHIELD_MAX_DRONES} drones (fleet.safety_shield)")
        return self


@_section("sensor")
class Sensor:
    """The downward camera: a square ground footprint aligned with the heading."""

    footprint_m: PositiveFloat = 192.0
    fov_deg: Float = 50.0


@_section("observation")
class Observation:
    """Egocentric crops (paper section 2.4).

    Attributes:
        crop_px: Side of every crop, pixels (P, >= 8).
        coverage_window_m: Side of the coverage-history window, metres.
        layer_window_m: Side of the DEM/infrastructure/flood window, metres; None = the camera
            footprint (the paper: 192 m at 2 m per pixel). Wider, the ring outside the footprint
            shows the static priors and the flood extent but no damage grades.
        context_window_m: Side of a second, coarse window per drone, metres; None = none (the
            paper). With it every drone gets three more channels: the damage prior of the
            tile's static layers (``Tile.prior``) over the layer window, and the prior and the
            coverage history over this window, so damage-prone areas beyond the crops can be
            seen.
        revealed_damage: The flood/damage channel also shows the damage grades of the cells the
            fleet has already covered, outside the current footprint (False: flood only there,
            the paper): a memory of what the sensor revealed, as the greedy planner keeps one.
            Damage still reaches the policy only through the footprint as it flew.
    """

    crop_px: Annotated[Int, Field(ge=8)] = 96
    coverage_window_m: PositiveFloat = 500.0
    layer_window_m: PositiveFloat | None = None
    context_window_m: PositiveFloat | None = None
    revealed_damage: Bool = False

    @property
    def channels_per_drone(self) -> int:
        """Image channels per drone: 4, or 7 with the context window (the damage prior over
        the layer window, and the prior and coverage over the context window)."""
        return 4 if self.context_window_m is None else 7


@_section("reward")
class Reward:
    """Weights of eq. 3. Penalties (``time``, ``crash``) are given as positive magnitudes.

    Attributes:
        pixel: Per newly covered 2 m cell (dense exploration term).
        flood: Per newly seen flood cell.
        damaged: Per newly seen cell of damage grade ``target_min_grade``..2.
        destroyed: Per newly seen cell of damage grade 3 (``flood < damaged < destroyed``).
        survival: Per decision (env step) survived.
        time: Penalty per decision, subtracted.
        crash: Penalty when the episode ends by a crash (border or separation), subtracted.
        completion: Bonus when the fleet reaches the mission horizon.
        target_min_grade: Lowest damage grade (1 possibly damaged, 2 damaged, 3 destroyed) that
            counts as a target, for the semantic reward and the discovery rate.
    """

    pixel: NonNegativeFloat = 1e-4
    flood: NonNegativeFloat = 0.02
    damaged: NonNegativeFloat = 0.05
    destroyed: NonNegativeFloat = 0.10
    survival: NonNegativeFloat = 0.01
    time: NonNegativeFloat = 0.005
    crash: NonNegativeFloat = 500.0
    completion: NonNegativeFloat = 50.0
    target_min_grade: Annotated[Int, Field(ge=1, le=3)] = 1

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        _require(self.flood < self.damaged < self.destroyed, "flood/damaged/destroyed",
                 "must be ordered flood < damaged < destroyed")
        return self


@_section("spawn")
class Spawn:
    """Spawn strategies (paper section 4.3). Distances in metres, all >= 0.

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

    train: SpawnStrategy = "uniform_sector"
    test: SpawnStrategy = "gaussian_formation"
    formation_spacing_m: NonNegativeFloat = 250.0
    sigma_lateral_m: NonNegativeFloat = 25.0
    sigma_longitudinal_m: NonNegativeFloat = 25.0
    edge_margin_m: NonNegativeFloat = 100.0
    formation_depth_m: NonNegativeFloat = 100.0
    formation_edge: FormationEdge = "random"
    sector_depth_m: NonNegativeFloat = 0.0
    min_spawn_separation_m: NonNegativeFloat = 100.0


@_section("policy")
class Policy:
    """The policy network (paper section 3.5).

    Attributes:
        arch: ``paper`` — the paper's late-fusion CNN on 96×96 crops (for a GPU); ``fast`` — a
            small late-fusion CNN on crops averaged down inside the network (for a CPU).
        hint_logit: 0 = off. ``β > 0`` = a residual policy over the greedy planner (not in the
            paper): the observation carries the planner's joint action, the logits get ``β``
            on it, and the action head starts at zero, so training starts from the planner
            itself instead of a clone of it (:mod:`floodrl.experiment.planner_hint`).
    """

    arch: Arch = "fast"
    hint_logit: Annotated[Float, Field(ge=0, le=20)] = 0.0


@_section("ppo")
class Ppo:
    """Stable-Baselines3 PPO hyperparameters (names as in ``stable_baselines3.PPO``).

    Attributes:
        learning_rate: Adam step size.
        n_steps: Decisions collected per environment per rollout.
        batch_size: Minibatch size in samples (>= 2).
        n_epochs: Passes over each rollout.
        gamma: Discount per decision (0.8 s), in (0, 1].
        gae_lambda: GAE parameter, in [0, 1].
        clip_range: PPO clipping of the probability ratio.
        ent_coef: Entropy bonus weight.
        vf_coef: Value-loss weight.
        max_grad_norm: Gradient clipping norm.
        target_kl: Early stop of an update past this KL, or None.
        lr_schedule: ``constant``, or ``linear`` (from ``learning_rate`` down to 0 at the last
            step, which steadies the policy the best-model selection picks from).
        normalize_reward: Scale rewards by a running estimate of the return's standard
            deviation (SB3 ``VecNormalize(norm_obs=False)``); observations are never normalised.
    """

    learning_rate: PositiveFloat = 5e-4
    n_steps: PositiveInt = 64
    batch_size: Annotated[Int, Field(ge=2)] = 256
    n_epochs: PositiveInt = 3
    gamma: Annotated[Float, Field(gt=0, le=1)] = 0.97
    gae_lambda: Fraction = 0.95
    clip_range: PositiveFloat = 0.2
    ent_coef: NonNegativeFloat = 0.002
    vf_coef: NonNegativeFloat = 0.5
    max_grad_norm: PositiveFloat = 0.5
    target_kl: PositiveFloat | None = None
    lr_schedule: LrSchedule = "linear"
    normalize_reward: Bool = True


@_section("train")
class Train:
    """The training run.

    Attributes:
        total_timesteps: Environment decisions to train for (summed over environments).
        n_envs: Environments stepped together in one process.
        damaged_tile_repeat: Training tiles with any target cell are drawn this many times as
            often as the others (1 = uniform). Most tiles of an AOI are empty; the targets the
            agent must learn to find are on few of them.
        augment: ``dihedral``: train on the 8 rotations and reflections of every training tile
            (:mod:`floodrl.experiment.augment`); ``none``: on the tiles as they are.
        val_augment: Validate on the 8 variants of every validation tile too (a less noisy
            model selection from few validation tiles; the test tiles are never augmented).
        seed: Seed of PPO, the networks and the training environments.
        shield: How training meets ``fleet.safety_shield`` (validation and test always fly
            the environment's shield as configured). ``none`` (default): no shield in
            training; the agent learns to avoid crashes itself (validation: 0 crashes, the
            shield overriding 0.2-3 % of its decisions). ``policy``: the policy's sampled
            actions pass the shield before they are flown *and stored*, so PPO learns from the
            actions actually flown (measured: it never learns to avoid unsafe proposals, whose
            probability no update touches; the shield then overrides ~50 % of its greedy
            actions). ``env``: the training environments shield the actions and PPO learns from
            its proposals (measured: it leans on the shield, coverage fell to 30-50 %).
        imitation: ``greedy``: before PPO, clone the greedy planner's decisions on the training
            tiles (:mod:`floodrl.experiment.imitation`; its prior map is fitted on the training
            tiles); ``none``: PPO from a random policy (the paper).
        imitation_episodes: Teacher episodes recorded (training spawn, training tiles).
        imitation_epochs: Passes of behaviour cloning over them.
        imitation_lr: Adam step size of the behaviour cloning.
        dagger_rounds: DAgger rounds after the cloning: each flies the clone for
            ``dagger_episodes`` episodes, labels every decision with the teacher's action,
            adds them to the demonstrations and clones again (0 = plain cloning).
        dagger_episodes: Episodes flown by the clone per DAgger round.
        dagger_epochs: Passes over all demonstrations after each DAgger round (the fit goes on
            from the clone's weights); None = ``imitation_epochs``.
        exit_iterations: Expert-iteration rounds after the clone
            (:mod:`floodrl.experiment.expert_iteration`), each validated like a PPO step
            (0 = none). Their decisions count towards ``total_timesteps``.
        exit_starts: Training starts searched per round.
        exit_samples: Sampled flights of the policy per start (beside one of the teacher).
        exit_epochs: Passes over a round's kept flights.
        exit_lr: Adam step size of those passes.
        grpo_iterations: Group-relative iterations after the clone (and expert iteration)
            (:mod:`floodrl.experiment.group_relative`), each validated like a PPO step
            (0 = none). Their decisions count towards ``total_timesteps``.
        grpo_starts: Training starts flown per iteration.
        grpo_samples: Sampled flights per start (a group; at least 2), beside one argmax flight.
        grpo_epochs: Passes over an iteration's sampled decisions.
        grpo_lr: Adam step size of those passes.
        grpo_kl: Weight of ``KL(clone ‖ policy)`` in the update (nats).
        min_val_gain: What a later checkpoint must add to the start's validation (the
            clone's; the kept one's where training does not validate at step 0) to replace
            the kept one, which it must also beat (a fraction): discovery, or coverage where
            neither reaches the coverage floor; validations on a few tiles differ by about a
            point from noise.
        critic_warmup_steps: PPO decisions during which only the value head learns (the
            policy and the shared feature extractor frozen), so that the first updates of a
            cloned policy do not follow the advantages of an untrained critic.
        critic_blocks: 0 = the value head reads the actor's features (SB3's). ``B`` > 0 = a
            privileged critic (:class:`floodrl.policy.PrivilegedValueHead`) that also reads the
            mission time left and, per block of a ``B × B`` grid over the map, the uncovered
            share and the undiscovered targets (from the hidden damage layer: only the value
            reads it, and the agent flies without it); the mission's horizon then ends an
            episode without the time-limit bootstrap, since this critic knows the time left.
        torch_threads: Threads torch may use; 0 = one per CPU core.
        tile_cache: Training tiles the train stage holds in memory at once (read from the
            store when an episode draws one, the least recently used dropped; each costs
            about 5 MB: layers, prior map and the simulator's planes). At least the number of
            training tiles keeps all of them, read once; what is learned does not depend on it.
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        eval_every_steps: Validation every this many decisions; the best model is kept.
        eval_seeds: Episodes per validation tile at each validation.
        max_crash_rate: A validation counts for the best model only when its crash rate is at
            most this ...
        max_coverage_deficit: ... and its coverage at most this below the Lawnmower's on the
            same validation episodes (a fraction; discovery bought by covering less is not
            what the study compares). If none qualifies, the safest, then best-covering one is
            kept.
        checkpoint_every_steps: A resumable checkpoint every this many decisions, taken at the
            next rollout boundary (a multiple of ``ppo.n_steps × train.n_envs``).
        progress_bar: Show a tqdm progress bar on stderr.
    """

    total_timesteps: PositiveInt = 240_000
    n_envs: PositiveInt = 16
    damaged_tile_repeat: PositiveInt = 4
    augment: Augmentation = "dihedral"
    val_augment: Bool = True
    seed: Int = 0
    shield: ShieldMode = "none"
    imitation: Teacher = "none"
    imitation_episodes: PositiveInt = 160
    imitation_epochs: NonNegativeInt = 4
    imitation_lr: PositiveFloat = 1e-3
    dagger_rounds: NonNegativeInt = 0
    dagger_episodes: PositiveInt = 120
    dagger_epochs: PositiveInt | None = None
    exit_iterations: NonNegativeInt = 0
    exit_starts: PositiveInt = 96
    exit_samples: PositiveInt = 6
    exit_epochs: PositiveInt = 3
    exit_lr: PositiveFloat = 3e-4
    grpo_iterations: NonNegativeInt = 0
    grpo_starts: PositiveInt = 32
    grpo_samples: Annotated[Int, Field(ge=2)] = 8
    grpo_epochs: PositiveInt = 3
    grpo_lr: PositiveFloat = 1e-4
    grpo_kl: NonNegativeFloat = 0.05
    min_val_gain: Fraction = 0.0
    critic_warmup_steps: NonNegativeInt = 0
    critic_blocks: Annotated[Int, Field(ge=0, le=64)] = 0
    torch_threads: NonNegativeInt = 0
    tile_cache: PositiveInt = 64
    device: Device = "auto"
    eval_every_steps: PositiveInt = 20_000
    eval_seeds: PositiveInt = 2
    max_crash_rate: Fraction = 0.05
    max_coverage_deficit: Fraction = 0.02
    checkpoint_every_steps: PositiveInt = 20_000
    progress_bar: Bool = True


@_section("evaluate")
class Evaluate:
    """The test evaluation (paper section 5.2).

    Attributes:
        n_seeds: Episodes per test tile and method.
        seed: First episode seed; episode ``k`` of every tile uses ``seed + k`` for every method,
            so all methods meet the same spawns.
        deterministic: Take the policy's most likely action instead of sampling.
        confidence: Level of the reported intervals, in (0, 1).
    """

    n_seeds: PositiveInt = 20
    seed: NonNegativeInt = 100_000
    deterministic: Bool = True
    confidence: Annotated[Float, Field(gt=0, lt=1)] = 0.95


@_section("figures")
class Figures:
    """The paper figures.

    Attributes:
        tile: Test tile id for Fig. 2, 6 and the GIF; None = the test tile with most damage.
        seed: Episode seed of Fig. 2, 6 and the GIF (an evaluation seed offset).
        n_spawn_samples: Episodes drawn per spawn strategy for Fig. 3.
        gif_fps: Frames per second of the GIF.
        gif_every: Keep every this many decisions as a GIF frame.
        dpi: Resolution of the PNG figures (>= 20).
    """

    tile: Str | None = None
    seed: NonNegativeInt = 0
    n_spawn_samples: PositiveInt = 40
    gif_fps: PositiveInt = 12
    gif_every: PositiveInt = 1
    dpi: Annotated[Int, Field(ge=20)] = 110


@_section("hpo.space.<section>.<key>")
class SearchDim:
    """One dimension of the HPO search space (paper Table 1), as declared in ``params.yaml``.

    Either ``value`` (a fixed value, not searched) or a range ``low``..``high`` (inclusive),
    sampled uniformly, log-uniformly (``log``) or on the grid ``low, low + step, …`` (``step``).
    What depends on the parameter it sets (its section, whether it is an integer) is checked
    by :class:`Hpo`.

    Attributes:
        low: Lower bound, in the unit of the target parameter.
        high: Upper bound.
        log: Sample log-uniformly (``low`` must be > 0).
        step: Grid step (> 0); exclusive with ``log``.
        value: Fixed value; exclusive with a range.
        above: Another parameter of the same section: the sampled value is then a positive
            increment added to that parameter's value (``destroyed = damaged + increment``),
            which keeps ordered weights ordered by construction.
    """

    low: Float | None = None
    high: Float | None = None
    log: Bool = False
    step: PositiveFloat | None = None
    value: Float | None = None
    above: Str | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> Self:
        if self.value is not None:
            _require(self.low is None and self.high is None and self.step is None
                     and not self.log and self.above is None, "", "a fixed value takes no range")
            return self
        _require(self.low is not None and self.high is not None, "",
                 "needs low and high, or a fixed value")
        assert self.low is not None and self.high is not None
        _require(self.low <= self.high, "", f"low {self.low} > high {self.high}")
        _require(not (self.log and self.step is not None), "", "log and step are exclusive")
        _require(not self.log or self.low > 0, "", "log sampling needs low > 0")
        _require(self.above is None or self.low > 0, "", "an increment (above) needs low > 0")
        return self


@_section("hpo")
class Hpo:
    """The multi-objective search over PPO and reward parameters (paper sections 4.1–4.2).

    Attributes:
        study: Optuna study name (not empty).
        storage: Optuna storage URL (``sqlite:///…``, ``postgresql://…``) or a journal file
            path (``….log``); None = ``sqlite:///<repo>/hpo/optuna.db``.
        n_trials: Completed trials the study should hold; every worker stops once it does.
        timesteps: Training decisions per trial (summed over environments).
        eval_every_steps: Validation interval within a trial (decisions).
        eval_seeds: Episodes per validation tile at each validation of a trial.
        seed: Seed of the TPE sampler (trial ``k`` of a fresh local study is reproducible).
        n_startup_trials: Random trials before TPE starts modelling.
        candidates: Pareto-front trials retrained and tested (Fig. 4).
        retrain_seed: First training seed of the retrained candidates (fresh: not ``train.seed``).
        retrain_timesteps: Training decisions of a retrained candidate; None =
            ``train.total_timesteps``.
        imitation: ``train.imitation`` of the trials and retrained candidates: ``none`` (the
            paper's search, PPO from scratch) or ``greedy`` (each clones the planner first,
            about 3 min more per trial on 2 cores).
        heartbeat_interval_s: A running trial records a heartbeat this often (seconds).
        grace_period_s: A running trial without a heartbeat for this long is failed and
            retried (its worker died); longer than ``heartbeat_interval_s``.
        max_retry: Retries of a trial whose worker died.
        space: ``section → parameter → SearchDim`` over ``ppo`` and ``reward``; only numeric
            parameters, reward weights >= 0, integer bounds for integer parameters.
        order: Reward weights that must increase strictly (``flood < damaged < destroyed``);
            a sample violating it is rejected before any training. The ranges must allow it.
    """

    study: Str = "floodrl-moo"
    storage: Str | None = None
    n_trials: PositiveInt = 20
    timesteps: PositiveInt = 60_000
    eval_every_steps: PositiveInt = 20_000
    eval_seeds: PositiveInt = 2
    seed: Int = 0
    n_startup_trials: NonNegativeInt = 8
    candidates: PositiveInt = 4
    retrain_seed: Int = 1_000
    retrain_timesteps: PositiveInt | None = None
    imitation: Teacher = "none"
    heartbeat_interval_s: PositiveInt = 60
    grace_period_s: PositiveInt = 180
    max_retry: NonNegativeInt = 2
    space: dict[Key, dict[Key, SearchDim]] = field(default_factory=dict)
    order: list[Str] = field(default_factory=list)

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        _require(bool(self.study.strip()), "study", "must not be empty")
        _require(self.grace_period_s > self.heartbeat_interval_s, "grace_period_s",
                 "must be longer than hpo.heartbeat_interval_s")
        targets: dict[str, Any] = {"ppo": Ppo(), "reward": Reward()}
        for section, dims in self.space.items():
            _require(section in HPO_SECTIONS, f"space.{section}",
                     f"unknown section; expected one of {', '.join(HPO_SECTIONS)}")
            for key, dim in dims.items():
                _check_dim(f"space.{section}.{key}", section, key, dim, dims, targets[section])
        _require(len(self.order) != 1, "order", "needs at least two reward weights")
        weights = {f.name for f in dataclasses.fields(Reward)}
        for key in self.order:
            _require(key in weights and isinstance(getattr(Reward(), key), float),
                     f"order.{key}", "not a reward weight")
        for lower, upper in zip(self.order, self.order[1:], strict=False):
            lo, hi = _dim_bounds(self, lower), _dim_bounds(self, upper)
            _require(lo[0] < hi[1], "order",
                     f"{lower} can never be below {upper} within their ranges")
        return self


def _check_dim(key_path: str, section: str, key: str, dim: SearchDim,
               siblings: dict[str, SearchDim], default: Any) -> None:
    """Check one search dimension against the section field it sets (its default)."""
    names = {f.name for f in dataclasses.fields(default)}
    _require(key in names, key_path, f"unknown {section} parameter")
    current = getattr(default, key)
    _require(not isinstance(current, bool) and isinstance(current, (int, float)), key_path,
             "only numeric parameters can be searched")
    if dim.value is not None:
        return
    assert dim.low is not None and dim.high is not None  # SearchDim checked the range
    if isinstance(current, int):
        _require(float(dim.low).is_integer() and float(dim.high).is_integer()
                 and (dim.step is None or float(dim.step).is_integer()), key_path,
                 "an integer parameter needs integer low, high and step")
    if section == "reward":
        _require(dim.low >= 0, key_path, "reward weights are >= 0 (penalties are magnitudes)")
    if dim.above is not None:
        _require(dim.above in names and dim.above != key, key_path,
                 f"above: {dim.above!r} is not another {section} parameter")
        base = siblings.get(dim.above)
        _require(base is None or base.above is None, key_path,
                 f"above: {dim.above!r} is itself an increment")


def _dim_bounds(hpo: Hpo, key: str) -> tuple[float, float]:
    """Smallest and largest value a reward weight can take under ``hpo.space``."""
    dims = hpo.space.get("reward", {})
    dim = dims.get(key)
    if dim is None:
        value = float(getattr(Reward(), key))
        return value, value
    if dim.value is not None:
        return float(dim.value), float(dim.value)
    assert dim.low is not None and dim.high is not None
    lo, hi = float(dim.low), float(dim.high)
    if dim.above is not None:
        base_lo, base_hi = _dim_bounds(hpo, dim.above)
        lo, hi = lo + base_lo, hi + base_hi
    return lo, hi


@_section("baselines.prior")
class PriorMap:
    """The per-pixel damage prior fitted on the training tiles' static layers.

    Attributes:
        model: ``hgb`` (scikit-learn HistGradientBoosting) or ``logistic`` (logistic regression).
        samples_per_stratum: Pixels drawn per (tile, infra class, damaged or not) stratum; each
            carries the weight ``stratum size / drawn`` so the fit sees the true class balance.
        max_samples: At most this many pixels in all: with many training tiles each stratum
            gets ``min(samples_per_stratum, max_samples // (8 · tiles))`` (8 strata a tile), so
            the sample's memory and the fit's time stop growing with the tiles.
        density_radii_m: Half-sides of the square windows of the building-density features.
        calibration: ``isotonic`` (on out-of-fold predictions, folds grouped by tile) or ``none``.
        max_iter: Boosting iterations (``hgb``) or solver iterations (``logistic``).
        cap_distance_m: Distances to water, roads and buildings are clipped to this.
        unknown_copies: Each training tile whose building layer is known is also sampled as if
            it were unknown (building band erased, ``building_known`` 0), so the prior learns
            what the other layers say where nobody mapped the buildings (a real AOI without
            OSM) from every tile, not only from the few the world leaves unmapped.
        exclude_features: Feature columns the prior does not use (names of
            :func:`floodrl.experiment.prior_model.feature_names`, e.g. the fine terrain
            features a 90 m DEM cannot resolve).
    """

    model: PriorModel = "hgb"
    samples_per_stratum: Annotated[Int, Field(ge=10)] = 1500
    max_samples: Annotated[Int, Field(ge=1000)] = 2_000_000
    density_radii_m: list[PositiveFloat] = field(default_factory=lambda: [50.0, 150.0])
    calibration: Calibration = "isotonic"
    max_iter: PositiveInt = 80
    cap_distance_m: PositiveFloat = 1000.0
    unknown_copies: Bool = True
    exclude_features: list[Str] = field(default_factory=list)


@_section("baselines.fixed_pattern")
class FixedPattern:
    """The open-loop flight plan found by cross-entropy search on the training tiles.

    Attributes:
        iterations: Cross-entropy iterations.
        population: Schedules drawn per iteration (>= 4).
        elite_frac: Fraction of the population that refits the distribution, in (0, 0.5].
        smoothing: Weight of the new elite frequencies in the distribution update, in (0, 1].
        noise_samples: Noisy test spawns every schedule is flown from (common to all schedules).
        library_size: Best distinct schedules kept; at test time the first one that flies the
            actual spawn without a crash is used.
        border_margin_m: A schedule must keep this far inside the map, metres.
        separation_margin_m: ...and this far beyond ``fleet.min_separation_m`` between drones.
        coverage_weight: Weight of the coverage fraction added to the mean discovery (breaks
            ties where the training tiles hold no damage).
        search_res_m: Cell size of the grid the search scores coverage on, metres (the
            physics and the safety checks are exact whatever it is).
        layout_offsets: Lane offsets of the Lawnmower layouts (orientation, offset, strip
            assignment) scored first; the best one seeds the schedule search and is the
            fallback plan. 0 skips that stage.
    """

    iterations: PositiveInt = 40
    population: Annotated[Int, Field(ge=4)] = 96
    elite_frac: Annotated[Float, Field(gt=0, le=0.5)] = 0.1
    smoothing: Annotated[Float, Field(gt=0, le=1)] = 0.7
    noise_samples: PositiveInt = 8
    library_size: PositiveInt = 8
    border_margin_m: NonNegativeFloat = 5.0
    separation_margin_m: NonNegativeFloat = 5.0
    coverage_weight: NonNegativeFloat = 0.05
    search_res_m: PositiveFloat = 8.0
    layout_offsets: NonNegativeInt = 5


@_section("baselines.prior_lawnmower")
class PriorLawnmower:
    """The Lawnmower fitted per tile to the prior map.

    Attributes:
        offsets: Lateral offsets of the lane set tried per orientation (spread over one swath).
        border_margin_m: A plan must keep this far inside the map, metres.
        separation_margin_m: ...and this far beyond ``fleet.min_separation_m`` between drones.
        max_coverage_loss: A layout may cover at most this fraction of the tile less than the
            plain Lawnmower flown from the same spawn.
    """

    offsets: PositiveInt = 7
    border_margin_m: NonNegativeFloat = 5.0
    separation_margin_m: NonNegativeFloat = 5.0
    max_coverage_loss: Fraction = 0.03


@_section("baselines.greedy")
class Greedy:
    """The receding-horizon planner on the prior map. Weights and distances are >= 0.

    Attributes:
        depth: Decisions searched ahead (1..6; the joint tree has ``3^(N·depth)`` leaves).
        beam: Sequences kept per drone after its own tree is scored (joint search over these).
        plan_res_m: Cell size of the planning grid, metres.
        coverage_weight: Value of one newly covered 2 m pixel, in expected damaged pixels.
        lookahead_m: Length of the corridor ahead of each leaf whose value is added.
        lookahead_weight: Weight of that corridor's value.
        update_radius_m: Half-side of the window in which revealed damage rescales the prior.
        update_strength: Pseudo-count (expected damaged pixels) that damps that rescaling.
        escape_straight_m: Straight flight before the escape circle of the second escape kind
            (finite; also the safety shield's longest straight escape).
        border_margin_m: Planned poses keep this far inside the map, metres.
        separation_margin_m: ...and this far beyond ``fleet.min_separation_m`` between drones.
    """

    depth: Annotated[Int, Field(ge=1, le=6)] = 4
    beam: PositiveInt = 8
    plan_res_m: PositiveFloat = 8.0
    coverage_weight: NonNegativeFloat = 0.01
    lookahead_m: NonNegativeFloat = 200.0
    lookahead_weight: NonNegativeFloat = 0.25
    update_radius_m: NonNegativeFloat = 50.0
    update_strength: NonNegativeFloat = 4.0
    escape_straight_m: Annotated[NonNegativeFloat, Field(allow_inf_nan=False)] = 200.0
    border_margin_m: NonNegativeFloat = 5.0
    separation_margin_m: NonNegativeFloat = 10.0


@_section("baselines.greedy_value")
class GreedyValue:
    """The greedy planner with a value at its search leaves, chosen by its training returns.

    A leaf's value is ``scale`` times the value-map mass of the drone's own cells per distance
    ring and bearing sector ahead of the plan's last pose, weighted by ``rings`` and by one of
    ``sectors`` (:func:`floodrl.planners.greedy.leaf_features`). Every ``(scale, sectors)``
    pair, and the plain planner, is flown on training tiles; successive halving keeps the better
    half each round on fresh tiles until one is left (:mod:`floodrl.experiment.leaf_value`).

    Attributes:
        scales: Leaf-value scales tried (> 0).
        rings: Weight of each distance ring (0-150, 150-300, 300-500, 500-800 m), >= 0.
        sectors: Sector profiles tried: weights of (ahead, side, behind), >= 0.
        tiles: Training tiles with damage flown per round.
        other_tiles: Training tiles without (or with little) damage flown per round.
        seeds: Episodes per tile per round (test spawn).
        seed: Draws the tiles and episode seeds.
        prior_holdout: Share of the training tiles kept out of a prior refitted on the rest for
            the halving, which then flies only the held-out tiles: the candidates are ranked on
            a prior map that has not seen the tiles, as on test (0 = fly the given prior on all
            training tiles).
    """

    scales: list[PositiveFloat] = field(default_factory=lambda: [1.0, 3.0, 6.0])
    rings: list[NonNegativeFloat] = field(default_factory=lambda: [1.0, 1.0, 1.0, 1.0])
    sectors: list[list[NonNegativeFloat]] = field(
        default_factory=lambda: [[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    tiles: PositiveInt = 24
    other_tiles: NonNegativeInt = 8
    seeds: PositiveInt = 2
    seed: Int = 0
    prior_holdout: Annotated[Float, Field(ge=0, lt=1)] = 0.0

    @model_validator(mode="after")
    def _check(self) -> Self:
        _require(len(self.rings) == 4, "rings",
                 f"expected 4 ring weights (one per ring), got {len(self.rings)}")
        _require(all(len(p) == 3 for p in self.sectors), "sectors",
                 "each profile needs 3 weights (ahead, side, behind)")
        _require(bool(self.scales) and bool(self.sectors), "scales/sectors",
                 "needs at least one scale and one sector profile")
        return self


@_section("baselines")
class Baselines:
    """Baselines fitted on the training tiles (fixed pattern, prior Lawnmower, greedy planner).

    Attributes:
        methods: Which baselines the evaluation flies (``greedy_value``, which adds minutes of
            flights on the training tiles, only when listed).
        seed: Seed of the prior model's sampling and of the cross-entropy search.
        prior: The damage prior map.
        fixed_pattern: The open-loop plan search.
        prior_lawnmower: The prior-fitted Lawnmower.
        greedy: The receding-horizon planner.
        greedy_value: Its leaf value learned from training returns (method ``greedy_value``).
    """

    methods: list[BaselineMethod] = field(
        default_factory=lambda: [m for m in get_args(BaselineMethod) if m != "greedy_value"])
    seed: Int = 0
    prior: PriorMap = field(default_factory=PriorMap)
    fixed_pattern: FixedPattern = field(default_factory=FixedPattern)
    prior_lawnmower: PriorLawnmower = field(default_factory=PriorLawnmower)
    greedy: Greedy = field(default_factory=Greedy)
    greedy_value: GreedyValue = field(default_factory=GreedyValue)


@_section("")
class Params:
    """All of ``params.yaml``, in its order. Sections without a class stay raw in ``extra``.

    Attributes:
        profile: Name of the profile :func:`apply_profile` applies (``quick``, ``paper``).
        profiles: ``name → {section → {key: value}}`` over :data:`PROFILE_SECTIONS`.
        extra: Top-level sections of ``params.yaml`` that no class describes, as parsed.
    """

    data: Data = field(default_factory=Data)
    grid: Grid = field(default_factory=Grid)
    fusion: Fusion = field(default_factory=Fusion)
    tiles: Tiles = field(default_factory=Tiles)
    fleet: Fleet = field(default_factory=Fleet)
    sensor: Sensor = field(default_factory=Sensor)
    observation: Observation = field(default_factory=Observation)
    reward: Reward = field(default_factory=Reward)
    spawn: Spawn = field(default_factory=Spawn)
    profile: Str = "quick"
    profiles: dict[Key, Any] = field(default_factory=lambda: {"quick": {}})
    policy: Policy = field(default_factory=Policy)
    ppo: Ppo = field(default_factory=Ppo)
    train: Train = field(default_factory=Train)
    evaluate: Evaluate = field(default_factory=Evaluate)
    figures: Figures = field(default_factory=Figures)
    hpo: Hpo = field(default_factory=Hpo)
    baselines: Baselines = field(default_factory=Baselines)
    extra: dict[str, Any] = field(default_factory=dict)


# --- Error messages ---------------------------------------------------------------------------

_UNKNOWN_KEY = {"unexpected_keyword_argument", "extra_forbidden"}
_BOUNDS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}
_EXPECTED = {
    "float_type": "a number", "float_parsing": "a number",
    "int_type": "an integer", "int_parsing": "an integer", "int_from_float": "an integer",
    "string_type": "a string", "bool_type": "true/false", "bool_parsing": "true/false",
    "dict_type": "a mapping", "dataclass_type": "a mapping", "dataclass_args_type": "a mapping",
    "list_type": "a list",
}
_MISSING = {"missing", "missing_argument", "missing_keyword_only_argument"}
_SYMBOLS = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}


def _message(error: ValidationError, root: Any, prefix: str) -> str:
    """One line naming the dotted key of the first problem of ``error``.

    Args:
        error: Raised validating ``root`` (a section class).
        root: The section class validated.
        prefix: Dotted place of ``root`` in ``params.yaml`` ("" for :class:`Params`).
    """
    errors = error.errors(include_url=False)
    first = next((e for e in errors if e["type"] in _UNKNOWN_KEY), errors[0])
    loc, kind, ctx = tuple(first["loc"]), first["type"], first.get("ctx") or {}
    if kind == "config":
        return f"params: {_dotted(prefix, (*loc, ctx['key']))}: {ctx['problem']}"
    name = _dotted(prefix, loc)
    if kind in _UNKNOWN_KEY:
        return f"params: unknown key {name}"
    value = first.get("input")
    if kind in _EXPECTED:
        problem = f"expected {_EXPECTED[kind]}, got {value!r}"
    elif kind in _MISSING:
        problem = "required"
    elif kind == "finite_number":
        problem = "must be a finite number"
    elif kind == "literal_error":
        choice, _, _ = _target(root, loc)
        choices = (", ".join(str(c) for c in get_args(choice)) if get_origin(choice) is Literal
                   else ctx.get("expected", ""))
        problem = f"unknown {_NOUNS.get(choice, 'value')} {value!r}; expected one of {choices}"
    elif kind in _BOUNDS:
        problem = _range(root, loc, ctx)
    else:
        problem = str(first["msg"])
    return f"params: {name}: {problem}"


def _dotted(prefix: str, loc: tuple[Any, ...]) -> str:
    """``fleet.n_drones``, ``baselines.methods[0]`` from a pydantic error location."""
    out = prefix
    for part in loc:
        if part in ("", "[key]"):
            continue
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out = f"{out}.{part}" if out else str(part)
    return out


def _peel(tp: Any) -> tuple[Any, list[Any], bool]:
    """``tp`` without ``Annotated`` and ``| None``; its constraint metadata; whether nullable."""
    metadata: list[Any] = []
    nullable = False
    while True:
        origin = get_origin(tp)
        if origin is Annotated:
            tp, *extra = get_args(tp)
            for item in extra:
                metadata.extend(item.metadata if isinstance(item, FieldInfo) else [item])
        elif origin in (Union, types.UnionType) and type(None) in get_args(tp):
            nullable = True
            tp = next(a for a in get_args(tp) if a is not type(None))
        else:
            return tp, metadata, nullable


def _target(root: Any, loc: tuple[Any, ...]) -> tuple[Any, list[Any], bool]:
    """The type at ``loc`` below section class ``root``, with its metadata (see :func:`_peel`)."""
    tp, metadata, nullable = root, [], False
    parts = list(loc)
    for i, part in enumerate(parts):
        if part == "[key]":
            continue
        base = _peel(tp)[0]
        fields = getattr(base, "__pydantic_fields__", None)
        if fields is not None and part in fields:
            info = fields[part]
            tp, metadata = info.annotation, list(info.metadata)
        elif get_origin(base) is dict:
            key_tp, value_tp = get_args(base)
            tp, metadata = (key_tp if parts[i + 1:i + 2] == ["[key]"] else value_tp), []
        elif get_origin(base) is list:
            tp, metadata = get_args(base)[0], []
        else:
            return None, [], False
    tp, more, nullable = _peel(tp)
    return tp, metadata + more, nullable


def _range(root: Any, loc: tuple[Any, ...], ctx: dict[str, Any]) -> str:
    """``must be >= 1``, ``must be in (0, 1]``, ``must be in 1..4`` for the field at ``loc``."""
    tp, metadata, nullable = _target(root, loc)
    bounds = dict(ctx)
    for item in metadata:
        if isinstance(item, annotated_types.Ge | annotated_types.Gt | annotated_types.Le
                      | annotated_types.Lt):
            bounds.update(dataclasses.asdict(item))
    lo = next(((k, bounds[k]) for k in ("ge", "gt") if k in bounds), None)
    hi = next(((k, bounds[k]) for k in ("le", "lt") if k in bounds), None)
    if lo and hi and tp is int and (lo[0], hi[0]) == ("ge", "le"):
        text = f"must be in {lo[1]:g}..{hi[1]:g}"
    elif lo and hi:
        text = f"must be in {'[('[lo[0] == 'gt']}{lo[1]:g}, {hi[1]:g}{'])'[hi[0] == 'lt']}"
    else:
        kind, bound = lo or hi or ("", 0)  # a bound error always names its bound
        text = f"must be {_SYMBOLS.get(kind, kind)} {bound:g}"
    return f"{text} (or null)" if nullable else text


# --- Loading ----------------------------------------------------------------------------------


def from_dict(cls: type[T], values: Any, prefix: str = "") -> T:
    """Build section ``cls`` from a mapping, rejecting unknown keys.

    Args:
        cls: A section class.
        values: The mapping, as parsed from YAML.
        prefix: Dotted name of the section, for error messages.

    Returns:
        The validated instance.

    Raises:
        ConfigError: On an unknown key, a wrong type or a value out of range.
    """
    try:
        return pydantic.TypeAdapter(cls).validate_python(values)
    except ValidationError as error:
        raise ConfigError(_message(error, cls, prefix)) from None


def params_from_dict(raw: dict[str, Any]) -> Params:
    """Validate a whole ``params.yaml`` mapping; sections without a class go to ``extra``."""
    known = {f.name for f in dataclasses.fields(Params)} - {"extra"}
    typed = {k: v for k, v in raw.items() if k in known}
    extra = {k: v for k, v in raw.items() if k not in known}
    return from_dict(Params, {**typed, "extra": extra})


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


def replace(section: T, **changes: Any) -> T:
    """A copy of a params section (or of :class:`Params`) with ``changes``, validated again.

    Raises:
        ConfigError: If a changed value is invalid.
    """
    return dataclasses.replace(section, **changes)  # type: ignore[type-var]


def as_dict(section: Any) -> dict[str, Any]:
    """A params section (or :class:`Params`) as plain nested dicts and lists."""
    return dataclasses.asdict(section)
