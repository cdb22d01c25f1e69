"""The figures of one flown episode: Fig. 2 (the observation), Fig. 6 (trajectories with their
sensor swaths and scores) and the episode GIF (title, clock and running discovery per frame).

Figures are built with the object-oriented API (no pyplot); the ``*_figure`` functions return
the :class:`~matplotlib.figure.Figure` (what the tests inspect), the others save it atomically.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import numpy as np
from matplotlib import colormaps, font_manager
from matplotlib import patheffects as pe
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.layout_engine import ConstrainedLayoutEngine
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, PathPatch, Rectangle
from matplotlib.path import Path as MplPath
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont
from shapely.geometry import LineString

from floodrl.config import Params
from floodrl.experiment.figures_style import (
    DRONE_COLORS,
    METHOD_LABELS,
    background,
    damage_handles,
    fleet_env,
    has_dem,
    save_figure,
    write_no_dem,
)
from floodrl.experiment.rollout import controller_for
from floodrl.io import atomic_path
from floodrl.sim.env import layer_window_m
from floodrl.tile import Tile

# Fig. 2: crop pixels outside the tile; not a value of any channel's colour map (gray, magma).
OFF_MAP_COLOR = "#3fa7a0"
# Fig. 2: a channel's 0 ("nothing there", not covered) in both colour maps.
EMPTY_COLOR = "#000000"
SWATH_ALPHA = 0.22
PATH_OUTLINE = [pe.Stroke(linewidth=3.6, foreground="black"), pe.Normal()]


def off_map_mask(pose: NDArray[np.floating[Any]], window_m: float, crop_px: int,
                 map_w: float, map_h: float) -> NDArray[np.bool_]:
    """Which pixels of an egocentric crop sample outside the map.

    The crop geometry of :func:`floodrl.sim.kernels.render_batch`: pixel ``(i, j)`` samples
    ``pos + f·h + u·r`` with ``f = (P/2 − i − ½)·step``, ``u = (j + ½ − P/2)·step``, heading
    ``h = (cos θ, sin θ)``, right ``r = (sin θ, −cos θ)`` and ``step = window_m / P``.

    Args:
        pose: ``(3,)`` ``(x_m, y_m, heading_rad)`` of the drone.
        window_m: Side of the crop, metres.
        crop_px: ``P``, the crop's side in pixels.
        map_w, map_h: The map's size, metres.

    Returns:
        ``(P, P)`` bool, True where the sample point lies outside ``[0, W) × [0, H)``.
    """
    x0, y0, theta = (float(v) for v in pose[:3])
    step = window_m / crop_px
    centres = np.arange(crop_px) + 0.5
    f = (0.5 * crop_px - centres)[:, None] * step
    u = (centres - 0.5 * crop_px)[None, :] * step
    c, s = math.cos(theta), math.sin(theta)
    x = x0 + f * c + u * s
    y = y0 + f * s - u * c
    return np.asarray((x < 0) | (x >= map_w) | (y < 0) | (y >= map_h))


def observation_rgba(channel: NDArray[np.uint8], off_map: NDArray[np.bool_],
                     cmap: str) -> NDArray[np.float64]:
    """``(P, P, 4)`` RGBA of one observation channel: ``cmap`` over 0–255, off-map pixels in
    :data:`OFF_MAP_COLOR` (a channel writes 0, or "covered", there: drawn apart from a real 0)."""
    rgba = np.asarray(colormaps[cmap](np.asarray(channel, np.float64) / 255.0), np.float64)
    rgba[off_map] = to_rgba(OFF_MAP_COLOR)
    return rgba


def fig2_figure(tile: Tile, params: Params, seed: int, decisions: int = 12) -> Figure:
    """Fig. 2: the egocentric channels of drone 1 after ``decisions`` straight decisions.

    The coverage channel spans ``observation.coverage_window_m``, the other three the layer
    window (``observation.layer_window_m``, by default the camera footprint); the yellow dotted
    squares mark the camera footprint on every channel that is wider than it. With
    ``observation.context_window_m`` three more panels show the context channels (the damage
    prior over the layer window, and the prior and coverage over the context window). Crop
    pixels outside the tile are drawn in :data:`OFF_MAP_COLOR`; a tile without DEM has "no
    DEM" written on its terrain panel.
    """
    env = fleet_env([tile], params, params.spawn.test)
    obs, _ = env.reset(seed=seed, options={"tile_index": 0})
    straight = np.ones(params.fleet.n_drones, dtype=np.int64)
    for _ in range(decisions):
        obs, _, terminated, truncated, _ = env.step(straight)
        if terminated or truncated:
            break
    image = obs["image"]
    pose = np.asarray(env.trajectory[-1][0], np.float64)
    map_w, map_h = env.map_size_m
    context_m = params.observation.context_window_m
    layers_m = layer_window_m(params.sensor, params.observation)
    footprint = params.sensor.footprint_m
    crop = params.observation.crop_px
    titles = ["Terrain (DEM)", "Infrastructure (OSM)", "Flood / damage", "Coverage history"]
    windows = [layers_m, layers_m, layers_m, params.observation.coverage_window_m]
    if context_m is not None:
        titles += ["Damage prior", f"Damage prior ({context_m:g} m)",
                   f"Coverage ({context_m:g} m)"]
        windows += [layers_m, context_m, context_m]
    # A little more room than the default between the panels' titles and the suptitle.
    fig = Figure(figsize=(3.75 * len(titles), 4.6), layout=ConstrainedLayoutEngine(h_pad=0.08))
    axes = fig.subplots(1, len(titles))
    for c, (ax, title, window) in enumerate(zip(axes, titles, windows, strict=True)):
        off = off_map_mask(pose, window, crop, map_w, map_h)
        ax.imshow(observation_rgba(image[c], off, "magma" if c in (2, 4, 5) else "gray"),
                  interpolation="nearest")
        ax.set_title(title)
        ax.set_xlabel(f"{window:g} m across")
        ax.set_xticks([])
        ax.set_yticks([])
        if window > footprint:
            side = crop * footprint / window
            corner = (crop - side) / 2 - 0.5
            ax.add_patch(Rectangle((corner, corner), side, side, fill=False,
                                   edgecolor="yellow", linestyle=":", linewidth=2))
    if not has_dem(tile):
        write_no_dem(axes[0])
    fig.legend(handles=[
        Patch(facecolor=OFF_MAP_COLOR, edgecolor="0.4", label="off map (outside the tile)"),
        Patch(facecolor=EMPTY_COLOR, edgecolor="0.4", label="0: nothing there / not covered"),
        Patch(facecolor="white", edgecolor="0.4", label="255: highest / covered"),
        Line2D([], [], color="yellow", linestyle=":", linewidth=2,
               label=f"camera footprint ({footprint:g} m)")],
        loc="outside lower center", ncol=4, fontsize=9)
    fig.suptitle(f"Egocentric observation of drone 1 (heading up), tile {tile.tile_id}: "
                 f"layers over {layers_m:g} m (damage inside the {footprint:g} m footprint), "
                 f"coverage over {params.observation.coverage_window_m:g} m")
    return fig


def fig2_observation(tile: Tile, params: Params, seed: int, path: Path, dpi: int = 110,
                     decisions: int = 12) -> Path:
    """Save :func:`fig2_figure` to ``path``."""
    return save_figure(fig2_figure(tile, params, seed, decisions), path, dpi)


def swath_path(xy: NDArray[np.floating[Any]], width_m: float) -> MplPath:
    """The ground a sensor of side ``width_m`` sweeps along the path ``xy`` (``(T, 2)``,
    metres): the path buffered by half the footprint (square ends), as a matplotlib path (the
    union of the footprints, so overlaps are not drawn twice)."""
    points = np.asarray(xy, np.float64)[:, :2]
    keep = np.r_[True, np.any(np.diff(points, axis=0) != 0, axis=1)]
    points = points[keep]
    if len(points) < 2:
        points = np.vstack([points, points + 1e-6])
    area = LineString(points).buffer(width_m / 2, cap_style="square", join_style="round")
    verts: list[NDArray[np.float64]] = []
    codes: list[np.uint8] = []
    for poly in getattr(area, "geoms", [area]):
        for ring in (poly.exterior, *poly.interiors):
            ring_xy = np.asarray(ring.coords, np.float64)
            verts.append(ring_xy)
            codes += [MplPath.MOVETO, *[MplPath.LINETO] * (len(ring_xy) - 2),
                      MplPath.CLOSEPOLY]
    return MplPath(np.concatenate(verts), codes)


def score_text(scores: Mapping[str, float] | None) -> str:
    """``discovery 40 % · coverage 31 %`` of one episode (fractions in, percent out); ``n/a``
    for a NaN discovery (a tile without targets), empty without scores."""
    if not scores:
        return ""
    parts = []
    for key in ("discovery", "coverage"):
        value = scores.get(key, math.nan)
        parts.append(f"{key} {'n/a' if not np.isfinite(value) else f'{100 * value:.0f} %'}")
    return " · ".join(parts)


def fig6_figure(tile: Tile, trajectories: Mapping[str, NDArray[np.float64]],
                footprint_m: float,
                scores: Mapping[str, Mapping[str, float]] | None = None,
                labels: Mapping[str, str] = METHOD_LABELS) -> Figure:
    """Fig. 6: the fleet's paths of each method on the same tile and spawn.

    Background: terrain (grey), flood water (blue), damaged buildings (orange). Each drone's
    path is drawn with its sensor swath (the ground its ``footprint_m`` camera saw,
    semi-transparent); each panel's title holds that episode's discovery and coverage.

    Args:
        tile: The tile flown.
        trajectories: ``method → (T + 1, N, 3)`` poses (metres, radians).
        footprint_m: The camera footprint's side, metres.
        scores: ``method → {"discovery", "coverage"}`` of the episode (fractions).
        labels: Display names of the methods.
    """
    cols = min(len(trajectories), 3)
    rows = -(-len(trajectories) // cols)
    fig = Figure(figsize=(6.2 * cols, 6.3 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax in axes[len(trajectories):]:
        ax.set_visible(False)
    n_drones = 0
    for ax, (method, traj) in zip(axes, trajectories.items(), strict=False):
        background(ax, tile)
        traj = np.asarray(traj)
        n_drones = max(n_drones, traj.shape[1])
        for d in range(traj.shape[1]):
            color = DRONE_COLORS[d % len(DRONE_COLORS)]
            ax.add_patch(PathPatch(swath_path(traj[:, d, :2], footprint_m), facecolor=color,
                                   edgecolor="none", alpha=SWATH_ALPHA, zorder=2))
            ax.plot(traj[:, d, 0], traj[:, d, 1], color=color, linewidth=2, zorder=3,
                    path_effects=PATH_OUTLINE)
            ax.scatter(traj[0, d, 0], traj[0, d, 1], color=color, marker="o", s=36,
                       edgecolors="black", zorder=4)
        ax.set_aspect("equal")
        score = score_text((scores or {}).get(method))
        ax.set_title(labels.get(method, method) + (f"\n{score}" if score else ""))
    handles: list[Any] = [Line2D([], [], color=DRONE_COLORS[d % len(DRONE_COLORS)],
                                 linewidth=2, path_effects=PATH_OUTLINE, label=f"drone {d + 1}")
                          for d in range(n_drones)]
    handles += [Patch(facecolor="0.5", alpha=SWATH_ALPHA * 2,
                      label=f"sensor swath ({footprint_m:g} m)"),
                Patch(facecolor="#1f77b4", alpha=0.45, label="flood")]
    handles += damage_handles()
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=9)
    fig.suptitle(f"Trajectories on tile {tile.tile_id} (one test episode, same spawn for "
                 "every method)")
    return fig


def fig6_trajectories(tile: Tile, trajectories: Mapping[str, NDArray[np.float64]],
                      path: Path, dpi: int = 110, footprint_m: float = 192.0,
                      scores: Mapping[str, Mapping[str, float]] | None = None,
                      labels: Mapping[str, str] = METHOD_LABELS) -> Path:
    """Save :func:`fig6_figure` to ``path``."""
    return save_figure(fig6_figure(tile, trajectories, footprint_m, scores, labels), path, dpi)


def frame_caption(t_s: float, horizon_s: float, discovery: float) -> str:
    """The clock and score of a GIF frame, e.g. ``t = 12.0 s / 45 s · discovery 40 %``.

    Args:
        t_s: Simulated time flown, seconds.
        horizon_s: The mission's length, seconds.
        discovery: Fraction of the targets seen so far (NaN: the tile has none).
    """
    found = f"{100 * discovery:.0f} %" if np.isfinite(discovery) else "n/a (no targets)"
    return f"t = {t_s:.1f} s / {horizon_s:g} s · discovery {found}"


def _font(size: int) -> ImageFont.FreeTypeFont:
    return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)


def annotate_frame(frame: NDArray[np.uint8], title: str, caption: str) -> NDArray[np.uint8]:
    """The frame under a white header strip holding ``title`` and ``caption`` (two lines).

    Args:
        frame: ``(H, W, 3)`` uint8 RGB.

    Returns:
        ``(H + header, W, 3)`` uint8 RGB; the header is about ``W / 10`` pixels high.
    """
    h, w = frame.shape[:2]
    size = max(10, w // 34)
    header = int(2.6 * size) + 6
    canvas = Image.new("RGB", (w, h + header), "white")
    canvas.paste(Image.fromarray(np.ascontiguousarray(frame[:, :, :3])), (0, header))
    draw = ImageDraw.Draw(canvas)
    draw.text((6, 3), title, fill="black", font=_font(size))
    draw.text((6, 5 + int(1.25 * size)), caption, fill=(40, 40, 40), font=_font(size))
    return np.asarray(canvas)


def episode_frames(tile: Tile, agent: Any, params: Params, seed: int, every: int = 1,
                   label: str = METHOD_LABELS["agent"]
                   ) -> tuple[list[NDArray[np.uint8]], list[str]]:
    """Fly the agent's episode on ``tile`` and picture it (``env.render()``), each frame under a
    header with the method, the tile and the frame's clock and running discovery.

    Args:
        tile: The tile flown (test spawn, seed ``seed``).
        agent: A controller with SB3's batched ``predict``, or a factory building one for the
            episode's environment.
        params: All parameters.
        seed: Episode seed.
        every: Keep every this many decisions as a frame (and the last).
        label: The method's display name, in the title.

    Returns:
        ``(frames, captions)``: ``(H + header, W, 3)`` uint8 RGB frames (the start, then every
        ``every`` decisions) and each one's :func:`frame_caption`.
    """
    env = fleet_env([tile], params, params.spawn.test, render_mode="rgb_array")
    obs, _ = env.reset(seed=seed, options={"tile_index": 0})
    title = f"{label} · tile {tile.tile_id} · seed {seed}"
    frames: list[NDArray[np.uint8]] = []
    captions: list[str] = []

    def picture() -> None:
        metrics = env.sim.metrics(0)
        captions.append(frame_caption(float(metrics["survival_s"]), params.fleet.horizon_s,
                                      float(metrics["discovery"])))
        frames.append(annotate_frame(np.asarray(env.render()), title, captions[-1]))

    picture()
    done, k = False, 0
    controller = controller_for(agent, [env])
    while not done:
        batch = {key: value[None] for key, value in obs.items()}
        action, _ = controller.predict(batch, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(np.asarray(action)[0])
        done = bool(terminated or truncated)
        k += 1
        if k % every == 0 or done:
            picture()
    return frames, captions


def episode_gif(tile: Tile, agent: Any, params: Params, seed: int, path: Path, fps: int = 12,
                every: int = 1, label: str = METHOD_LABELS["agent"]) -> Path:
    """An animated GIF of the agent's episode on ``tile`` (:func:`episode_frames`)."""
    frames, _ = episode_frames(tile, agent, params, seed, every, label)
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=int(1000 / fps), loop=0)
    return path
