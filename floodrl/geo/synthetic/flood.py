"""The flood: its extent from the height above the river channel (HAND), and building damage
grades and EMS damage points from flood depth and distance to the river."""

from __future__ import annotations

import math

import numpy as np
import shapely
from rasterio.features import shapes
from rasterio.transform import Affine
from scipy import ndimage
from shapely.geometry import Polygon
from shapely.geometry import shape as as_shape

from floodrl.geo.synthetic.geometry import Arr, Box, Line, Noise, parts
from floodrl.geo.synthetic.settlements import Buildings
from floodrl.geo.synthetic.style import VALLEY_STYLE, SceneStyle
from floodrl.geo.synthetic.terrain import SLOPE_LENGTH_M, Terrain

FLOOD_RES_M = 10.0  # grid on which the flood extent is computed and polygonised
# Damage score: 0.9 tanh(depth / 2.5 m) + 1.2 exp(-distance from the bank / 50 m) + noise.
DESTROYED_SCORE = 1.25
DAMAGED_SCORE = 0.95
GRADES = ("Possibly damaged", "Damaged", "Destroyed")  # EMS names of grades 1, 2, 3


def flood_corridor(terrain: Terrain, flood_height_m: float) -> float:
    """Distance from the river beyond which no ground lies below the flood level, metres.

    The widest floor plus 300 m plus the distance up the lowest valley side at which it rises
    3 m above the flood level (at most 90 % of the lowest relief).
    """
    fh = flood_height_m
    relief_min = float(np.min(terrain.relief))
    return float(np.max(terrain.floor_hw)) + 300.0 + SLOPE_LENGTH_M * (
        -math.log(1.0 - min(fh + 3.0, 0.9 * relief_min) / relief_min)
    ) ** (1 / 1.3)


def flood_grid(terrain: Terrain, aoi_box: Box, fh: float, corridor: float,
               patch_noise: Noise, trib_fh: float = 0.0) -> tuple[Arr, Affine, Arr]:
    """Flood classes on a ``FLOOD_RES_M`` grid over the AOI box (row 0 north).

    Cells below the flood level ``fh`` (metres above the channel) that connect to the channel
    are flooded; low ones where ``patch_noise`` is high hold standing water, the rest traces.
    With ``trib_fh > 0`` the side valleys' streams flood too, up to ``trib_fh`` metres above
    the stream (:func:`stream_hand`), along their lower 70 %.

    Returns:
        ``(H, W)`` uint8 classes (0 dry, 1 flooded area, 2 flood trace), the grid's affine
        transform (EPSG:25832) and the ``(H, W)`` HAND in metres (``inf`` far from the river;
        where a stream floods, the height that gives its depth: ``fh`` minus the depth).
    """
    x0, y0, x1, y1 = aoi_box
    nx = int(math.ceil((x1 - x0) / FLOOD_RES_M))
    ny = int(math.ceil((y1 - y0) / FLOOD_RES_M))
    xs = x0 + (np.arange(nx) + 0.5) * FLOOD_RES_M
    ys = y1 - (np.arange(ny) + 0.5) * FLOOD_RES_M
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    # Blocks of 10 × 10 cells farther than the corridor from the river are skipped whole.
    block = 10
    bx = x0 + (np.arange(-(-nx // block)) + 0.5) * block * FLOOD_RES_M
    by = y1 - (np.arange(-(-ny // block)) + 0.5) * block * FLOOD_RES_M
    bgx, bgy = np.meshgrid(bx, by)
    d_block, _ = terrain.river.tree.query(
        np.stack([bgx.ravel(), bgy.ravel()], axis=1),
        distance_upper_bound=corridor + block * FLOOD_RES_M, workers=-1)
    near = np.isfinite(d_block).reshape(len(by), len(bx))
    near = np.repeat(np.repeat(near, block, axis=0), block, axis=1)[:ny, :nx].ravel()
    idx = np.flatnonzero(near)
    hand_flat = np.full(len(pts), np.inf)
    dr = np.full(len(pts), np.inf)
    hw = np.full(len(pts), np.inf)
    hand_flat[idx], dr[idx], hw[idx] = terrain.hand(pts[idx], corridor)
    channel = (dr < hw).reshape(ny, nx)
    sources = channel
    if trib_fh > 0:
        # A stream's flood of depth trib_fh - h counts as the river's of the same depth.
        h_stream, on_stream = stream_hand(terrain, pts, trib_fh)
        hand_flat = np.minimum(hand_flat, h_stream + (fh - trib_fh))
        sources = channel | on_stream.reshape(ny, nx)
    hand = hand_flat.reshape(ny, nx)
    wet = hand < fh
    labels, _ = ndimage.label(wet)
    seeds = np.unique(labels[sources & wet])
    connected = np.isin(labels, seeds[seeds > 0])
    event = connected & ~channel
    # Standing water stays in low patches; elsewhere the receded flood left traces.
    low = np.flatnonzero((event & (hand < 0.55 * fh)).ravel())
    standing = np.zeros(ny * nx, dtype=bool)
    standing[low] = patch_noise(pts[low]) > 0.35
    classes = np.where(standing.reshape(ny, nx), 1, np.where(event, 2, 0)).astype(np.uint8)
    transform = Affine(FLOOD_RES_M, 0.0, x0, 0.0, -FLOOD_RES_M, y1)
    return classes, transform, hand


def stream_hand(terrain: Terrain, pts: Arr, trib_fh: float) -> tuple[Arr, Arr]:
    """Height above the nearest point of a side valley's stream, near its lower 70 %.

    The stream's level is the terrain's height on the side valley's centre line, so the
    plateau roughness that the side valley's floor follows cancels out.

    Args:
        terrain: The scene's terrain.
        pts: ``(N, 2)`` cell centres, metres.
        trib_fh: Water level above the streams, metres (sets how far from a stream to look).

    Returns:
        ``(N,)`` heights in metres (``inf`` where no stream is near) and ``(N,)`` whether the
        cell lies on a stream (within one cell of its line).
    """
    out = np.full(len(pts), np.inf)
    on = np.zeros(len(pts), dtype=bool)
    for trib in terrain.tributaries:
        reach = trib.floor_m + trib_fh / trib.side_slope + 2 * FLOOD_RES_M
        lo = trib.line.xy.min(axis=0) - reach
        hi = trib.line.xy.max(axis=0) + reach
        near = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
        if len(near) == 0:
            continue
        d, i = trib.line.tree.query(pts[near], distance_upper_bound=reach, workers=-1)
        ok = np.isfinite(d)
        ok[ok] = (trib.line.t[i[ok]] > 40.0) & (trib.line.t[i[ok]] < 0.7 * trib.line.length)
        if not ok.any():
            continue
        level = terrain.elevation(trib.line.xy)
        cells = near[ok]
        h = terrain.elevation(pts[cells]) - level[i[ok]]
        out[cells] = np.minimum(out[cells], h)
        on[cells] |= d[ok] < FLOOD_RES_M
    return out, on


def flood_polygons(classes: Arr, transform: Affine, aoi: Polygon) -> list[tuple[Polygon, str]]:
    """The flood classes as simplified polygons inside the AOI with their EMS notation.

    Polygons of the ``(H, W)`` class raster (see :func:`flood_grid`) are simplified by 7 m and
    clipped to the AOI; parts under 400 m² are dropped.
    """
    out: list[tuple[Polygon, str]] = []
    names = {1: "Flooded area", 2: "Flood trace"}
    for geom, value in shapes(classes, mask=classes > 0, connectivity=4, transform=transform):
        poly = as_shape(geom).simplify(7.0, preserve_topology=True)
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
        for part in parts(poly.intersection(aoi), Polygon):
            if part.area >= 400.0:
                out.append((part, names[int(value)]))
    return out


def damage_points(r_dmg: np.random.Generator, r_pts: np.random.Generator,
                  buildings: Buildings, classes: Arr, hand_grid: Arr, aoi_box: Box,
                  aoi: Polygon, fh: float, river: Line, river_hw: Arr,
                  style: SceneStyle = VALLEY_STYLE, spare: Arr | None = None,
                  streams: list[Line] | None = None, hidden: Arr | None = None,
                  velocity: Arr | None = None, velocity_w: float = 0.0
                  ) -> tuple[Arr, Arr, Arr, Arr, Arr, Arr, Arr]:
    """Damage grades and EMS points from flood depth at each building and its bank distance.

    A flooded building gets a point with probability ``style.p_wet`` (0.93 by default), one
    less than ``style.near_m`` above the water line ``style.p_near`` (0.2), any other
    ``style.p_far`` (0.002: interpreters' false alarms); only centres inside the AOI count.
    With ``style.near_decay_m > 0`` a dry building's chance is instead ``style.p_near`` ×
    ``exp(-d / near_decay_m)`` at a distance ``d`` from the nearest flooded cell.
    ``spare`` (per building, in [0, 1]) multiplies the first two, so some stretches of a
    valley are spared. Points lie inside the footprint, 5 % of them 1–7 m outside it; 3 % of
    the buildings with a point are left out of OSM. ``streams``, where given, count as banks
    (3 m half width) beside the river's.

    ``hidden`` (per building, logits) is a spatially correlated field no input shows (debris,
    flow paths): it shifts the chance of a point of each flooded or near building in logits,
    and every grade score by a quarter of it. ``velocity`` (per building, about 1 on average)
    is a flow-velocity proxy: the score's depth term reads ``(1 - velocity_w) · depth +
    velocity_w · depth · velocity``, the flow intensity that sets flash-flood damage more than
    depth alone.

    Returns:
        Per building: flood depth (m) and distance from the bank (m) and whether OSM holds it;
        per point: building index, ``(P, 2)`` position (m), grade 1–3 and EMS ``or_src_id``.
    """
    n_b = len(buildings)
    col = np.floor((buildings.cx - aoi_box[0]) / FLOOD_RES_M).astype(np.int64)
    row = np.floor((aoi_box[3] - buildings.cy) / FLOOD_RES_M).astype(np.int64)
    on_grid = (col >= 0) & (col < classes.shape[1]) & (row >= 0) & (row < classes.shape[0])
    wet = np.zeros(n_b, dtype=bool)
    hand_b = np.full(n_b, np.inf)
    wet[on_grid] = classes[row[on_grid], col[on_grid]] > 0
    hand_b[on_grid] = hand_grid[row[on_grid], col[on_grid]]
    dr, ir = river.tree.query(np.stack([buildings.cx, buildings.cy], axis=1))
    bank = np.maximum(dr - river_hw[ir], 0.0)
    for stream in streams or []:
        ds, _ = stream.tree.query(np.stack([buildings.cx, buildings.cy], axis=1))
        bank = np.minimum(bank, np.maximum(ds - 3.0, 0.0))
    depth = np.where(wet, np.clip(fh - hand_b, 0.0, None), 0.0)
    intensity = depth if velocity is None else depth * (1.0 - velocity_w + velocity_w * velocity)
    # Deep, fast water near the channel destroys; shallow water far from it leaves buildings
    # possibly damaged.
    score = (style.depth_w * np.tanh(intensity / style.depth_m)
             + style.bank_w * np.exp(-bank / style.bank_m)
             + r_dmg.normal(0.0, style.score_noise, n_b))
    if hidden is not None:
        score = score + 0.25 * hidden
    grade = np.where(score > DESTROYED_SCORE, 3, np.where(score > DAMAGED_SCORE, 2, 1))
    if style.near_decay_m > 0:
        # Dry buildings near the flood: p_near decaying with the distance to the nearest
        # flooded cell (as measured on the real event: none beyond ~100 m).
        gap = ndimage.distance_transform_edt(classes == 0) * FLOOD_RES_M
        dist = np.full(n_b, np.inf)
        dist[on_grid] = gap[row[on_grid], col[on_grid]]
        near = ~wet & (dist < 6.0 * style.near_decay_m)
        p_near = style.p_near * np.exp(-dist / style.near_decay_m)
    else:
        near = ~wet & (hand_b < fh + style.near_m)
        p_near = np.full(n_b, style.p_near)
    p_point = np.where(wet, style.p_wet, np.where(near, p_near, style.p_far))
    if spare is not None:
        p_point = np.where(wet | near, p_point * spare, p_point)
    if hidden is not None:
        logit = np.log(np.clip(p_point, 1e-6, 1 - 1e-6)) - np.log1p(-np.clip(p_point, 1e-6,
                                                                            1 - 1e-6))
        # Near the flood only: far from it a point is an interpreter's false alarm.
        p_point = np.where(wet | near, 1.0 / (1.0 + np.exp(-(logit + hidden))), p_point)
    grade = np.where(wet, grade, np.where(r_dmg.random(n_b) < 0.1, 2, 1))
    centre_in = shapely.contains_xy(aoi, buildings.cx, buildings.cy)
    has_point = (r_dmg.random(n_b) < p_point) & centre_in

    # EMS points: mostly inside the footprint, some a few metres outside, some buildings
    # missing from OSM (the fusion then falls back to a fixed square).
    bi = np.flatnonzero(has_point)
    m = len(bi)
    outside = r_pts.random(m) < 0.05
    lx = r_pts.uniform(-0.35, 0.35, m) * buildings.w[bi]
    ly = r_pts.uniform(-0.35, 0.35, m) * buildings.d[bi]
    pt_side = r_pts.choice([-1.0, 1.0], m)
    across = r_pts.random(m) < 0.5
    gap = r_pts.uniform(1.0, 7.0, m)
    lx = np.where(outside & ~across, pt_side * (buildings.w[bi] / 2 + gap), lx)
    ly = np.where(outside & across, pt_side * (buildings.d[bi] / 2 + gap), ly)
    c, s = np.cos(buildings.angle[bi]), np.sin(buildings.angle[bi])
    pts = np.stack([buildings.cx[bi] + c * lx - s * ly, buildings.cy[bi] + s * lx + c * ly], 1)
    keep = shapely.contains_xy(aoi, pts[:, 0], pts[:, 1])
    bi, pts = bi[keep], pts[keep]
    in_osm = np.ones(n_b, dtype=bool)
    in_osm[bi[r_pts.random(len(bi)) < 0.03]] = False
    src = np.where(r_pts.random(len(bi)) < 0.07, 4, 994)
    return depth, bank, in_osm, bi, pts, grade[bi], src
