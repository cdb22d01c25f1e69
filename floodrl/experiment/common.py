"""What the learning stages share: output paths, tile loading, the Lawnmower factory."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from floodrl.config import Params
from floodrl.tile import Tile

TILES_DIR = Path("data/tiles")
TILE_INDEX = TILES_DIR / "index.gpkg"
MODEL = Path("models/agent.zip")
CHECKPOINTS = Path("models/checkpoints")
BASELINES_DIR = Path("models/baselines")
PRIOR = Path("models/prior.pkl")
TRAIN_HISTORY = Path("reports/train/history.csv")
TRAIN_METRICS = Path("reports/train/metrics.json")
EPISODES = Path("reports/eval/episodes.csv")
CURVES = Path("reports/eval/curves.npz")
DISCOVERY_CURVE = Path("reports/eval/discovery_curve.csv")
METRICS = Path("reports/metrics.json")
PAIRED = Path("reports/eval/paired.json")
DECOMPOSITION = Path("reports/eval/decomposition.json")
FIGURES_DIR = Path("reports/figures")
RUNS_DIR = Path("reports/mlflow")
FIGURE_FILES = {
    "fig1": "fig1_layers.png",
    "fig2": "fig2_observation.png",
    "fig3": "fig3_spawns.png",
    "fig4": "fig4_discovery_vs_coverage.png",
    "fig5": "fig5_time_to_discovery.png",
    "fig6": "fig6_trajectories.png",
    "gif": "episode.gif",
}
AGENT, LAWNMOWER = "agent", "lawnmower"
ENV_SECTIONS = ("fleet", "sensor", "observation", "reward", "spawn")


def load_split(params: Params, root: Path, split: str) -> list[Tile]:
    """The tiles of one split, refusing a store made for another grid.

    Raises:
        floodrl.geo.tiles.TileSetError: If the store is missing, unreadable or of another grid
            size or resolution (a ``ValueError``).
    """
    from floodrl.geo.tiles import read_tiles

    return read_tiles(root / TILES_DIR / f"{split}.zarr", expected_tile_px=params.grid.tile_px,
                      expected_resolution_m=params.grid.resolution_m)


def tile_classes(root: Path) -> dict[str, str]:
    """``tile_id → class`` (``important``/``empty``/``other``) from ``data/tiles/index.gpkg``."""
    from floodrl.experiment.evaluate import tile_classes_from_index
    from floodrl.geo.tiles import read_tile_index

    return tile_classes_from_index(read_tile_index(root / TILE_INDEX))


def lawnmower_factory(params: Params, map_size_m: float) -> Any:
    """A factory building the Lawnmower for a bank of environments (see ``run_episodes``)."""
    from floodrl.planners.lawnmower import LawnmowerPlanner

    def make(bank: Sequence[Any]) -> Any:
        return LawnmowerPlanner(params.fleet, params.sensor, map_size_m)

    return make


def sections(params: Params, names: Sequence[str]) -> dict[str, Any]:
    """The named params sections as plain nested mappings (for MLflow), plus the scenario."""
    out: dict[str, Any] = {}
    for name in names:
        value = getattr(params, name)
        is_section = dataclasses.is_dataclass(value) and not isinstance(value, type)
        out[name] = dataclasses.asdict(value) if is_section else value
    out["data"] = {"scenario": params.data.scenario}
    return out


def write_csv(frame: pd.DataFrame, path: Path) -> None:
    """Write ``frame`` as CSV to a temporary file beside ``path``, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    frame.to_csv(tmp, index=False, float_format="%.6g")
    tmp.replace(path)
