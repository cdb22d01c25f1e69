"""RGB pictures of an episode: map layers, coverage, footprints and trajectories (for GIFs)."""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from floodrl.tile import INFRA_BUILDING, INFRA_ROAD, INFRA_WATER, Tile

# One colour per drone (RGB), cycled for larger fleets.
DRONE_COLOURS = ((230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48),
                 (145, 30, 180), (70, 240, 240), (240, 50, 230))
_GRADE_COLOURS = np.array([[0, 0, 0], [255, 200, 0], [255, 120, 0], [200, 0, 0]], np.float32)


def render_map(tile: Tile, coverage: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
    """Base picture of a tile: shaded terrain, infrastructure, flood (blue), damage (yellow to
    red); cells not yet covered are darkened.

    Args:
        tile: The tile.
        coverage: Optional ``(H, W)`` coverage grid (nonzero = covered).

    Returns:
        ``(H, W, 3)`` uint8 RGB, row 0 = north.
    """
    dem = tile.dem.astype(np.float32)
    img = np.repeat((90.0 + 0.45 * dem)[:, :, None], 3, axis=2)
    img[tile.infra == INFRA_BUILDING] = (150, 140, 130)
    img[tile.infra == INFRA_ROAD] = (70, 70, 70)
    flooded = tile.flood > 0
    img[flooded] = 0.45 * img[flooded] + 0.55 * np.array([40, 110, 230], np.float32)
    img[tile.infra == INFRA_WATER] = (20, 60, 180)
    damaged = tile.damage > 0
    img[damaged] = _GRADE_COLOURS[np.minimum(tile.damage[damaged], 3)]
    if coverage is not None:
        img[coverage == 0] *= 0.55
    return np.clip(img, 0, 255).astype(np.uint8)


def _to_px(x: NDArray[np.float64], y: NDArray[np.float64], map_h: float, res: float,
           scale: int) -> NDArray[np.int32]:
    cols = x / res * scale
    rows = (map_h - y) / res * scale
    return np.round(np.stack([cols, rows], axis=-1)).astype(np.int32)


def render_episode(tile: Tile, coverage: NDArray[np.uint8] | None,
                   trajectory: NDArray[np.float32], footprint_m: float,
                   scale: int = 1) -> NDArray[np.uint8]:
    """Picture of an episode so far.

    Args:
        tile: The tile flown.
        coverage: ``(H, W)`` coverage grid, or None.
        trajectory: ``(T + 1, N, 3)`` ``(x_m, y_m, heading_rad)`` poses.
        footprint_m: Sensor footprint side, metres (drawn at the last pose).
        scale: Output pixels per tile pixel.

    Returns:
        ``(H·scale, W·scale, 3)`` uint8 RGB.
    """
    base = render_map(tile, coverage)
    if scale != 1:
        # Block upscaling (nearest): each tile pixel becomes scale x scale output pixels.
        base = np.repeat(np.repeat(base, scale, axis=0), scale, axis=1)
    img = np.ascontiguousarray(base)
    res = tile.resolution_m
    map_h = tile.shape[0] * res
    traj = np.asarray(trajectory, np.float64)
    half = 0.5 * footprint_m
    for d in range(traj.shape[1]):
        colour = DRONE_COLOURS[d % len(DRONE_COLOURS)]
        pts = _to_px(traj[:, d, 0], traj[:, d, 1], map_h, res, scale)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, max(1, scale), cv2.LINE_AA)
        x, y, th = traj[-1, d]
        c, s = math.cos(th), math.sin(th)
        corners = np.array([(x + fx * c * half + rx * s * half, y + fx * s * half - rx * c * half)
                            for fx, rx in ((1, 1), (1, -1), (-1, -1), (-1, 1))])
        box = _to_px(corners[:, 0], corners[:, 1], map_h, res, scale)
        cv2.polylines(img, [box.reshape(-1, 1, 2)], True, colour, max(1, scale), cv2.LINE_AA)
        centre = _to_px(np.array([x]), np.array([y]), map_h, res, scale)[0]
        cv2.circle(img, (int(centre[0]), int(centre[1])), 3 * scale, colour, -1, cv2.LINE_AA)
    return img
