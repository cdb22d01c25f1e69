"""What the paper's figures share: method labels and colours, categorical legends of the tile
layers, the map background, the env a figure flies, and the atomic save.

World frame as in :mod:`floodrl.sim.kernels`: metres from the tile's south-west corner, ``x``
east, ``y`` north; tile row 0 is the north edge, so layers are drawn with ``origin="upper"`` and
``extent=(0, W, 0, H)``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from floodrl.config import Params
from floodrl.experiment.methods import AGENT, CLONE, LAWNMOWER
from floodrl.io import atomic_path
from floodrl.sim.env import FleetCoverageEnv
from floodrl.tile import INFRA_BUILDING, INFRA_ROAD, INFRA_WATER, Tile

METHOD_COLORS = {AGENT: "tab:blue", CLONE: "tab:cyan", LAWNMOWER: "tab:red"}
# The agent's label says what made it (reports/train/metrics.json "agent_label", see
# method_labels); "agent" when that file is absent.
METHOD_LABELS = {AGENT: "agent", CLONE: "clone (step 0)", LAWNMOWER: "Lawnmower"}
# Drone paths: saturated colours with a dark outline (see figures_episode), legible on light
# terrain, on flood water and on damage alike; none is white or pale.
DRONE_COLORS = ("#e7298a", "#1b9e77", "#7b3294", "#d95f02", "#1f78b4")

# Damage grades of tile.damage (EMS grading), grade 0 (none) drawn transparent.
DAMAGE_GRADES = {1: "possibly damaged", 2: "damaged", 3: "destroyed"}
DAMAGE_COLORS = {1: "#ffd08a", 2: "#ff8c00", 3: "#b33c00"}
DAMAGE_CMAP = ListedColormap(["#00000000", *DAMAGE_COLORS.values()])
# Bands of tile.infra (floodrl.tile): value -> (name, colour); background drawn black.
INFRA_CLASSES = {0: ("background", "#000000"), INFRA_BUILDING: ("building", "#8c8c8c"),
                 INFRA_ROAD: ("road", "#c8c8c8"), INFRA_WATER: ("water", "#ffffff")}
FLOOD_CLASSES = {0: ("dry", "#f7fbff"), 1: ("flooded (EMS extent)", "#08306b")}
FLOOD_OVERLAY = "#1f77b4"
NO_DEM_TEXT = "no DEM"


def method_labels(train_metrics: Path) -> dict[str, str]:
    """Legend labels, the agent's from the train stage's metrics (e.g. ``clone + ExIt``)."""
    labels = dict(METHOD_LABELS)
    if train_metrics.is_file():
        label = json.loads(train_metrics.read_text()).get("agent_label")
        if isinstance(label, str) and label:
            labels[AGENT] = f"agent ({label})"
    return labels


def save_figure(fig: Figure, path: Path, dpi: int) -> Path:
    """Save ``fig`` to ``path`` atomically, in the format its suffix names (PNG without one)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=path.suffix.lstrip(".") or "png")
    return path


def has_dem(tile: Tile) -> bool:
    """Whether the tile has terrain: a tile built without a DEM has 0 everywhere
    (:mod:`floodrl.geo.sources` notes "no DEM")."""
    return bool(np.any(tile.dem))


def write_no_dem(ax: Any) -> None:
    """Write :data:`NO_DEM_TEXT` across the middle of ``ax`` (a terrain panel without terrain)."""
    ax.text(0.5, 0.5, NO_DEM_TEXT, transform=ax.transAxes, ha="center", va="center",
            fontsize=14, color="black",
            bbox={"boxstyle": "round", "facecolor": "white", "edgecolor": "0.5"})


def class_handles(classes: Mapping[int, tuple[str, str]]) -> list[Patch]:
    """Legend patches ``value: (name, colour)`` of a categorical layer, in value order."""
    return [Patch(facecolor=color, edgecolor="0.4", label=name)
            for _, (name, color) in sorted(classes.items())]


def damage_handles() -> list[Patch]:
    """One legend patch per damage grade 1–3 (grade 0, no damage, is not drawn)."""
    return class_handles({g: (f"{g} {name}", DAMAGE_COLORS[g])
                          for g, name in DAMAGE_GRADES.items()})


def class_image(layer: np.ndarray, classes: Mapping[int, tuple[str, str]]) -> np.ndarray:
    """``(H, W, 4)`` float RGBA of a categorical ``(H, W)`` layer, one colour per class value
    (a lookup table, no per-pixel Python); values not in ``classes`` are transparent."""
    table = np.zeros((256, 4))
    for value, (_, color) in classes.items():
        table[value] = ListedColormap([color])(0)
    return np.asarray(table[np.asarray(layer, np.uint8)])


def extent(tile: Tile) -> tuple[float, float, float, float]:
    """``(0, W, 0, H)``: the tile's extent in metres, for ``imshow``."""
    h, w = tile.size_m
    return (0.0, w, 0.0, h)


def background(ax: Any, tile: Tile) -> None:
    """Terrain in grey, infrastructure faint, flood in blue and damage in orange; "no DEM"
    written when the tile has no terrain."""
    ext = extent(tile)
    ax.imshow(tile.dem, cmap="gray", origin="upper", extent=ext, alpha=0.9, vmin=0, vmax=255)
    infra = np.ma.masked_equal(tile.infra, 0)
    ax.imshow(infra, cmap="bone", origin="upper", extent=ext, alpha=0.45, vmin=0, vmax=255)
    flood = np.ma.masked_equal(tile.flood, 0)
    ax.imshow(flood, cmap=ListedColormap([FLOOD_OVERLAY]), origin="upper", extent=ext,
              alpha=0.45)
    damage = np.ma.masked_equal(tile.damage, 0)
    ax.imshow(damage, cmap=DAMAGE_CMAP, origin="upper", extent=ext, vmin=0, vmax=3,
              interpolation="nearest")
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def fleet_env(tiles: Sequence[Tile], params: Params, spawn_mode: str,
              render_mode: str | None = None) -> FleetCoverageEnv:
    """A single env on ``tiles`` with ``params``' sections and the given spawn mode."""
    return FleetCoverageEnv(list(tiles), fleet=params.fleet, sensor=params.sensor,
                            observation=params.observation, reward=params.reward,
                            spawn=params.spawn, spawn_mode=spawn_mode, render_mode=render_mode)
