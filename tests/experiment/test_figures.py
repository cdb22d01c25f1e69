"""The paper figures: legends of the categorical layers, off-map and "no DEM" on Fig. 2, axes
of Fig. 4 that do not magnify gaps, swaths and scores on Fig. 6, and the GIF's clock."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.patches import PathPatch
from numpy.typing import NDArray

from floodrl.config import Params
from floodrl.experiment.figures import (
    MIN_AXIS_SPAN,
    axis_range,
    episode_scores,
    fig1_figure,
    fig4_figure,
)
from floodrl.experiment.figures_episode import (
    EMPTY_COLOR,
    OFF_MAP_COLOR,
    annotate_frame,
    episode_frames,
    episode_gif,
    fig2_figure,
    fig6_figure,
    frame_caption,
    observation_rgba,
    off_map_mask,
    swath_path,
)
from floodrl.experiment.figures_style import DAMAGE_GRADES, DRONE_COLORS, NO_DEM_TEXT
from floodrl.experiment.rollout import run_episodes
from floodrl.planners.lawnmower import LawnmowerPlanner
from floodrl.sim.fixtures import make_tile
from floodrl.tile import Tile

TILE_PX = 300  # 600 m


def _params() -> Params:
    params = Params()
    return dataclasses.replace(params, fleet=dataclasses.replace(params.fleet, horizon_s=12.0))


@pytest.fixture(scope="module")
def tile() -> Tile:
    return make_tile("village", TILE_PX, 5)


def _no_dem(tile: Tile) -> Tile:
    return dataclasses.replace(tile, dem=np.zeros_like(tile.dem), tile_id="no-dem")


def _texts(fig: Any) -> list[str]:
    return [t.get_text() for ax in fig.get_axes() for t in ax.texts]


def test_fig1_has_a_legend_entry_per_damage_grade(tile: Tile) -> None:
    fig = fig1_figure(tile)
    legends = [[t.get_text() for t in legend.get_texts()]
               for sub in fig.subfigs for legend in sub.legends]
    damage = [entries for entries in legends if any("destroyed" in e for e in entries)]
    assert len(damage) == 1 and len(damage[0]) == len(DAMAGE_GRADES)
    for grade, name in DAMAGE_GRADES.items():
        assert f"{grade} {name}" in damage[0]
    assert ["background", "building", "road", "water"] in legends
    # One colour bar only (the continuous DEM), not one per categorical layer.
    assert sum(ax.get_label() == "<colorbar>" for ax in fig.get_axes()) == 1
    assert NO_DEM_TEXT not in _texts(fig)


def test_fig1_and_fig2_say_no_dem(tile: Tile) -> None:
    assert NO_DEM_TEXT in _texts(fig1_figure(_no_dem(tile)))
    assert NO_DEM_TEXT in _texts(fig2_figure(_no_dem(tile), _params(), seed=0, decisions=2))
    assert NO_DEM_TEXT not in _texts(fig2_figure(tile, _params(), seed=0, decisions=2))


def test_off_map_mask_follows_the_crop_geometry() -> None:
    # Heading north (up = north) 10 m from the west edge: the crop's left (west) side is off.
    mask = off_map_mask(np.array([10.0, 300.0, math.pi / 2]), window_m=200.0, crop_px=20,
                        map_w=600.0, map_h=600.0)
    assert mask.shape == (20, 20)
    assert mask[:, :9].all() and not mask[:, 9:].any()  # pixel centres x = 10 + (j - 9.5)·10
    centre = off_map_mask(np.array([300.0, 300.0, 0.3]), 200.0, 20, 600.0, 600.0)
    assert not centre.any()
    # Heading east at the north edge: the crop's left side is north, off the map.
    north = off_map_mask(np.array([300.0, 595.0, 0.0]), 200.0, 20, 600.0, 600.0)
    assert north[:, 0].all() and not north[:, -1].any()


def test_off_map_is_drawn_apart_from_nothing_there() -> None:
    channel = np.zeros((4, 4), np.uint8)
    off = np.zeros((4, 4), bool)
    off[:, 0] = True
    for cmap in ("gray", "magma"):
        rgba = observation_rgba(channel, off, cmap)
        assert tuple(rgba[0, 0]) == to_rgba(OFF_MAP_COLOR)
        assert tuple(rgba[0, 1]) == pytest.approx(to_rgba(EMPTY_COLOR), abs=0.02)
        assert not np.allclose(rgba[0, 0], rgba[0, 1], atol=0.1)


def test_fig2_legend_names_off_map(tile: Tile) -> None:
    fig = fig2_figure(tile, _params(), seed=0, decisions=2)
    entries = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
    assert any(e.startswith("off map") for e in entries)
    assert any(e.startswith("0: nothing there") for e in entries)


def test_axis_range_keeps_small_gaps_small() -> None:
    lo, hi = axis_range([72.0, 74.5])  # the 72–74.5 % axis of the issue
    assert hi - lo >= MIN_AXIS_SPAN >= 20 and lo <= 72.0 and hi >= 74.5
    assert axis_range([99.0, 100.0]) == (80.0, 100.0)  # kept inside 0–100 %
    assert axis_range([0.0, 1.0]) == (0.0, 20.0)
    wide = axis_range([10.0, 90.0])
    assert wide[0] <= 10.0 and wide[1] >= 90.0
    assert axis_range([math.nan]) == (0.0, 100.0)


def _lawnmower_table(tile: Tile, params: Params, seeds: list[int]) -> Any:
    def factory(bank: Any) -> LawnmowerPlanner:
        return LawnmowerPlanner(params.fleet, params.sensor, TILE_PX * 2.0)

    return run_episodes([tile], {"lawnmower": factory, "other": factory}, seeds,
                        fleet=params.fleet, sensor=params.sensor,
                        observation=params.observation, reward=params.reward,
                        spawn=params.spawn, keep_trajectories=[(tile.tile_id, seeds[0])])


def test_fig4_axes_span_at_least_twenty_points(tile: Tile) -> None:
    table = _lawnmower_table(tile, _params(), [0, 1])
    ax = fig4_figure(table.rows, 0.95).get_axes()[0]
    for lo, hi in (ax.get_xlim(), ax.get_ylim()):
        assert hi - lo >= MIN_AXIS_SPAN
        assert 0.0 <= lo and hi <= 100.0
    assert f"{MIN_AXIS_SPAN:g} points" in ax.get_title()


def test_swath_is_the_path_buffered_by_half_the_footprint() -> None:
    xy = np.array([[100.0, 100.0], [100.0, 300.0], [100.0, 300.0]])  # a repeated pose
    verts = swath_path(xy, 50.0).vertices
    x, y = verts[:, 0], verts[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
    assert area == pytest.approx((200.0 + 50.0) * 50.0, rel=1e-3)  # square ends
    assert x.min() == pytest.approx(75.0) and y.max() == pytest.approx(325.0)


def test_fig6_has_swaths_scores_and_dark_drones(tile: Tile) -> None:
    params = _params()
    table = _lawnmower_table(tile, params, [0])
    scores = episode_scores(table.rows, tile.tile_id, 0)
    assert set(scores) == {"lawnmower", "other"}
    trajectories = {m: table.trajectories[(m, tile.tile_id, 0)] for m in scores}
    fig = fig6_figure(tile, trajectories, params.sensor.footprint_m, scores,
                      labels={"lawnmower": "Lawnmower"})
    axes = [ax for ax in fig.get_axes() if ax.get_visible()]
    disc = scores["lawnmower"]["discovery"]
    assert axes[0].get_title().startswith("Lawnmower\ndiscovery")
    assert f"discovery {100 * disc:.0f} %" in axes[0].get_title()
    n_drones = params.fleet.n_drones
    for ax in axes:
        assert sum(isinstance(p, PathPatch) for p in ax.patches) == n_drones
    for color in DRONE_COLORS[:n_drones]:
        r, g, b, _ = to_rgba(color)
        assert 0.2126 * r + 0.7152 * g + 0.0722 * b < 0.6  # no white or pale drone


def test_frame_caption() -> None:
    assert frame_caption(12.0, 45.0, 0.4) == "t = 12.0 s / 45 s · discovery 40 %"
    assert frame_caption(0.0, 45.0, math.nan) == "t = 0.0 s / 45 s · discovery n/a (no targets)"


def test_annotate_frame_adds_a_header_with_text() -> None:
    frame = np.full((200, 240, 3), 128, np.uint8)
    out = annotate_frame(frame, "agent · tile x", frame_caption(3.2, 45.0, 0.1))
    header = out.shape[0] - 200
    assert out.shape[1:] == (240, 3) and header > 0
    np.testing.assert_array_equal(out[header:], frame)
    assert (out[:header] < 100).any()  # dark text on the white strip


class _Straight:
    def __init__(self, n: int) -> None:
        self.n = n

    def predict(self, observation: dict[str, NDArray[Any]], state: Any = None,
                episode_start: Any = None, deterministic: bool = True) -> tuple[Any, Any]:
        return np.ones((len(observation["vector"]), self.n), np.int64), None


def test_gif_frames_carry_the_clock(tile: Tile, tmp_path: Path) -> None:
    params = _params()  # a 12 s mission: 15 decisions of 0.8 s
    agent = _Straight(params.fleet.n_drones)
    frames, captions = episode_frames(tile, agent, params, 0, every=5, label="agent (test)")
    assert captions[0].startswith("t = 0.0 s / 12 s · discovery ")
    assert captions[1].startswith("t = 4.0 s / 12 s")
    assert captions[-1].startswith("t = 12.0 s / 12 s")
    found = [float(c.rsplit(" ", 2)[-2]) for c in captions if c.endswith(" %")]
    assert len(found) == len(captions) and found == sorted(found)  # running discovery
    assert len({f.shape for f in frames}) == 1 and frames[0].shape[0] > TILE_PX
    path = episode_gif(tile, agent, params, 0, tmp_path / "e.gif", every=5)
    assert len(iio.imread(path)) == len(frames)
