"""The procedural Ahr-like valley (scenario ``synthetic``), written in the real sources' formats.

A seeded generator builds, in metres in EPSG:25832 near the real Ahr, a winding main valley with
ridges and side valleys, a river in the valley floor, a main road beside it, side-valley roads,
village streets and farm/forest tracks, villages of rectangular buildings aligned with their
streets, scattered farms, a flood extent from the height above the river channel (HAND) and
building damage grades from flood depth and distance to the river. It then writes exactly what
the real sources deliver, so the same readers consume it:

* ``ems/SYNTH001_AOI01_GRA_PRODUCT_<layer>_r1_v1.json`` — Copernicus EMS-style GeoJSON in
  CRS84 lon/lat (layers ``areaOfInterestA``, ``builtUpP``, ``observedEventA``,
  ``transportationL``, ``hydrographyA``) with the real property names and values;
* ``osm/synthetic.osm`` — OSM XML 0.6 with buildings, highways and waterways;
* ``dem/synthetic_dem.tif`` — a float32 GeoTIFF in EPSG:4326 on the Copernicus GLO-30 grid
  (1″ × 1.5″ at this latitude), nodata -32768.

The valley's orientation, meanders and village positions are drawn from the seed, so rivers and
villages fall anywhere inside any 1 km tile: there is no bias toward tile centres.

Like real EMS data, only damaged buildings inside the AOI get a ``builtUpP`` point; most points
lie inside their building's footprint, about 5 % a few metres beside it and about 3 % belong to
buildings missing from the OSM file, so the fusion's nearest-building and fallback paths run
too. On the default 8 km × 6 km config a few tiles hold over 2,000 damaged 2 m pixels while
most hold none. Everything is vectorised (KD-trees, B-spline noise, raster polygonisation): a
200 km² AOI takes seconds.

Usage::

    paths = write_synthetic_scenario(Path("data/raw/synthetic"), params.data.synthetic, seed)
    paths.ems_dir, paths.osm, paths.dem
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
import shapely
from numpy.typing import NDArray
from pyproj import Transformer
from rasterio.features import shapes
from rasterio.transform import Affine
from scipy import ndimage
from scipy.spatial import cKDTree
from shapely.geometry import LineString, Point, Polygon, box
from shapely.geometry import shape as as_shape

from floodrl.config import SyntheticData

__all__ = ["SyntheticPaths", "write_synthetic_scenario", "EMS_PRODUCT", "UTM_CRS"]

Arr = NDArray[Any]

UTM_CRS = "EPSG:25832"
EMS_PRODUCT = "SYNTH001_AOI01_GRA_PRODUCT"
ORIGIN_E = 355_000.0  # south-west corner of the AOI's bounding box, metres (near the real Ahr)
ORIGIN_N = 5_590_000.0
MAX_AREA_KM2 = 1000.0
GEN_MARGIN_M = 500.0  # features are generated this far beyond the AOI's bounding box
OSM_MARGIN_M = 300.0  # the OSM extract covers the AOI box plus this, like a bbox query
DEM_MARGIN_M = 600.0
FLOOD_RES_M = 10.0  # grid on which the flood extent is computed and polygonised
STEP_M = 5.0  # vertex spacing of the generated centre lines
CHANNEL_DEPTH_M = 1.2  # river water level below the valley-floor base
SLOPE_LENGTH_M = 320.0  # e-folding length of the valley sides
MAX_RELIEF_M = 240.0  # highest plateau above the valley floor (before roughness), metres
AXIS_CAP_M = 3000.0  # distances from the valley axis are capped here (plateau beyond)
DEM_DLAT = 1.0 / 3600.0  # Copernicus GLO-30 spacing between 50° and 60° N: 1″ × 1.5″
DEM_DLON = 1.5 / 3600.0
DEM_NODATA = -32768.0
# Damage score: 0.9 tanh(depth / 2.5 m) + 1.2 exp(-distance from the bank / 50 m) + noise.
DESTROYED_SCORE = 1.25
DAMAGED_SCORE = 0.95
# Plateau and slope roughness: (wavelength in metres, amplitude in metres) per octave.
HILL_OCTAVES = [(4000.0, 30.0), (2000.0, 20.0), (1000.0, 10.0), (500.0, 5.0), (250.0, 2.5),
                (120.0, 1.2)]

ROAD_HALF_WIDTH_M = {"primary": 4.0, "secondary": 3.0, "residential": 2.75, "track": 1.5}
ROAD_INFO = {
    "primary": "21120-Primary Road",
    "secondary": "21121-Secondary Road",
    "residential": "21122-Local Road",
    "track": "21124-Cart Track",
}
RESIDENTIAL_TAGS = ("house", "detached", "residential", "apartments", "farm")
GRADES = ("Possibly damaged", "Damaged", "Destroyed")


@dataclass(frozen=True)
class SyntheticPaths:
    """Where :func:`write_synthetic_scenario` put the raw files.

    Attributes:
        ems_dir: Folder with the EMS-style GeoJSON layers.
        osm: OSM XML file.
        dem: GeoTIFF DEM.
    """

    ems_dir: Path
    osm: Path
    dem: Path


# --------------------------------------------------------------------------------------------
# Geometry primitives


class _Line:
    """A densely sampled centre line in metres, with arc length, unit tangents and normals.

    Attributes:
        xy: ``(N, 2)`` vertices, metres (EPSG:25832).
        t: ``(N,)`` arc length from the first vertex, metres.
        tangent: ``(N, 2)`` unit tangents.
        normal: ``(N, 2)`` unit normals (tangent rotated +90°).
    """

    def __init__(self, xy: Arr) -> None:
        self.xy = np.asarray(xy, dtype=np.float64)
        seg = np.hypot(*np.diff(self.xy, axis=0).T)
        self.t = np.concatenate([[0.0], np.cumsum(seg)])
        tan = np.gradient(self.xy, axis=0)
        tan /= np.maximum(np.hypot(tan[:, 0], tan[:, 1]), 1e-12)[:, None]
        self.tangent = tan
        self.normal = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
        self._tree: cKDTree | None = None

    @property
    def length(self) -> float:
        """Total length in metres."""
        return float(self.t[-1])

    @property
    def tree(self) -> cKDTree:
        """KD-tree of the vertices (built on first use)."""
        if self._tree is None:
            self._tree = cKDTree(self.xy)
        return self._tree

    def sample(self, t: Arr) -> tuple[Arr, Arr, Arr]:
        """Points, unit tangents and unit normals at arc lengths ``t`` (metres)."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.length)
        xy = np.stack([np.interp(t, self.t, self.xy[:, 0]), np.interp(t, self.t, self.xy[:, 1])],
                      axis=1)
        tan = np.stack([np.interp(t, self.t, self.tangent[:, 0]),
                        np.interp(t, self.t, self.tangent[:, 1])], axis=1)
        tan /= np.maximum(np.hypot(tan[:, 0], tan[:, 1]), 1e-12)[:, None]
        return xy, tan, np.stack([-tan[:, 1], tan[:, 0]], axis=1)

    def resampled(self, step: float = STEP_M) -> _Line:
        """The same line with vertices every ``step`` metres."""
        n = max(2, int(math.ceil(self.length / step)) + 1)
        xy, _, _ = self.sample(np.linspace(0.0, self.length, n))
        return _Line(xy)

    def piece(self, t0: float, t1: float) -> _Line:
        """The part between arc lengths ``t0`` and ``t1`` (metres)."""
        n = max(2, int(math.ceil((t1 - t0) / STEP_M)) + 1)
        xy, _, _ = self.sample(np.linspace(t0, t1, n))
        return _Line(xy)


def _curve(start: Arr, heading: float, length: float, rng: np.random.Generator,
           wiggle_rad: float, wavelength_m: float) -> _Line:
    """A gently winding line from ``start``: heading oscillates by ``wiggle_rad`` radians."""
    n = max(2, int(length / STEP_M) + 1)
    t = np.linspace(0.0, length, n)
    phase = rng.uniform(0, 2 * np.pi)
    head = heading + wiggle_rad * (np.sin(2 * np.pi * t / wavelength_m + phase) - np.sin(phase))
    steps = np.stack([np.cos(head), np.sin(head)], axis=1) * (length / (n - 1))
    xy = np.asarray(start, dtype=np.float64)[None, :] + np.concatenate(
        [[[0.0, 0.0]], np.cumsum(steps[:-1], axis=0)])
    return _Line(xy)


class _Noise:
    """Multi-octave value noise: seeded random lattices read as cubic B-spline coefficients.

    Each octave's lattice is rotated by a random angle, so no direction is preferred. The sum
    has about unit standard deviation when the amplitudes' squares sum to one.

    Args:
        rng: Random generator.
        centre: ``(2,)`` centre of the area the field must cover, metres.
        radius_m: Half extent of that area, metres (points beyond read the lattice's edge).
        octaves: ``(wavelength_m, amplitude)`` pairs.
    """

    _BSPLINE_STD = 151.0 / 315.0  # std of a 2-D cubic B-spline with unit-variance coefficients

    def __init__(self, rng: np.random.Generator, centre: Arr, radius_m: float,
                 octaves: list[tuple[float, float]]) -> None:
        self.centre = np.asarray(centre, dtype=np.float64)
        self.radius = float(radius_m)
        self.octaves: list[tuple[float, float, Arr, Arr]] = []
        for lam, amp in octaves:
            n = int(math.ceil(2 * self.radius / lam)) + 4
            ang = rng.uniform(0, 2 * np.pi)
            rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
            values = rng.standard_normal((n, n))
            self.octaves.append((lam, amp / self._BSPLINE_STD, rot, values))

    def __call__(self, pts: Arr) -> Arr:
        """Field values at ``(N, 2)`` points (metres, EPSG:25832)."""
        rel_t = (np.asarray(pts, dtype=np.float64) - self.centre).T.copy()
        out = np.zeros(rel_t.shape[1])
        for lam, amp, rot, values in self.octaves:
            # Lattice coordinates as a contiguous (2, N) array, as map_coordinates wants them.
            ij = (rot.T / lam) @ rel_t
            ij += self.radius / lam + 1.5
            out += amp * ndimage.map_coordinates(values, ij, order=3, mode="nearest",
                                                 prefilter=False)
        return out


def _smoothstep(x: Arr) -> Arr:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# --------------------------------------------------------------------------------------------
# The scene


@dataclass
class _Tributary:
    line: _Line  # from the river outward, metres
    z0: float  # floor height at the confluence, metres
    rise_m: float  # floor rise from the mouth to the head, metres
    concavity: float  # exponent of the long profile (> 1: gentle near the mouth)
    floor_m: float  # half width of the flat floor, metres
    side_slope: float  # rise of the sides, m/m
    reach_m: float  # beyond this distance the side valley cannot undercut the main terrain


@dataclass
class _Road:
    kind: str  # primary | secondary | residential | track
    line: _Line
    tags: dict[str, str]


class _Terrain:
    """Analytic terrain: main valley, side valleys, plateau noise and the river channel."""

    def __init__(self, axis: _Line, width_field: _Noise, relief_field: _Noise,
                 floor_plane: tuple[float, Arr, Arr], river: _Line, river_hw: Arr, river_z: Arr,
                 tributaries: list[_Tributary], hills: _Noise, terrace: _Noise) -> None:
        self.axis = axis
        self.width_field, self.relief_field, self.floor_plane = (width_field, relief_field,
                                                                 floor_plane)
        self.river, self.river_hw, self.river_z = river, river_hw, river_z
        self.tributaries = tributaries
        self.hills, self.terrace = hills, terrace

    def elevation(self, pts: Arr) -> Arr:
        """Surface height (water level over the channel) at ``(N, 2)`` points, metres."""
        # Beyond AXIS_CAP_M the valley side has levelled out to the plateau (to < 1 mm), and a
        # bounded query is much faster for far points.
        dv, _ = self.axis.tree.query(pts, distance_upper_bound=AXIS_CAP_M, workers=-1)
        dv = np.minimum(dv, AXIS_CAP_M)
        wf = _floor_half_width(self.width_field, pts)
        u = np.maximum(dv - wf, 0.0)
        ter = 0.5 + 0.5 * np.clip(self.terrace(pts) / 1.5, -1.0, 1.0)
        # The floor rises gently from the axis to the foot of the slopes, unevenly along the
        # valley, so part of the floor stays dry at a given water level.
        floor = 0.3 + 2.6 * np.clip(dv / wf, 0.0, 1.0) * (0.2 + 0.8 * ter)
        z = (_floor_base(self.floor_plane, pts) + floor
             + _relief(self.relief_field, pts) * (1.0 - np.exp(-((u / SLOPE_LENGTH_M) ** 1.3))))
        for trib in self.tributaries:
            # Only points in the side valley's reach box need the (costlier) tree query.
            lo = trib.line.xy.min(axis=0) - trib.reach_m
            hi = trib.line.xy.max(axis=0) + trib.reach_m
            near = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
            if len(near) == 0:
                continue
            d, i = trib.line.tree.query(pts[near], distance_upper_bound=trib.reach_m,
                                        workers=-1)
            hit = np.isfinite(d)
            ok, d, i = near[hit], d[hit], i[hit]
            zt = (trib.z0 + trib.rise_m * (trib.line.t[i] / trib.line.length) ** trib.concavity
                  + trib.side_slope * np.maximum(d - trib.floor_m, 0.0))
            # A smooth minimum rounds the rims of the side valleys on the slopes; on the main
            # floor (k → 0) it is the plain minimum, so the floor keeps its height.
            k = 0.5 + 12.0 * _smoothstep(u[ok] / 200.0)
            zo = z[ok]
            z[ok] = np.minimum(zo, zt) - k * np.log1p(np.exp(-np.abs(zo - zt) / k))
        z += self.hills(pts) * _smoothstep(u / 250.0)
        dr, ir = self.river.tree.query(pts, distance_upper_bound=40.0, workers=-1)
        wet = np.isfinite(dr)
        wet[wet] = dr[wet] < self.river_hw[ir[wet]]
        z[wet] = np.minimum(z[wet], self.river_z[ir[wet]])
        return z

    def hand(self, pts: Arr, corridor_m: float) -> tuple[Arr, Arr, Arr]:
        """Height above the nearest river point, distance to the river and its half width.

        Points farther than ``corridor_m`` from the river get ``inf`` for all three.
        """
        dr, ir = self.river.tree.query(pts, distance_upper_bound=corridor_m, workers=-1)
        ok = np.isfinite(dr)
        hand = np.full(len(pts), np.inf)
        hw = np.full(len(pts), np.inf)
        hand[ok] = self.elevation(pts[ok]) - self.river_z[ir[ok]]
        hw[ok] = self.river_hw[ir[ok]]
        return hand, dr, hw


@dataclass
class _Buildings:
    """Rectangular footprints: centre, size (along, across the street), rotation, OSM tag."""

    cx: Arr
    cy: Arr
    w: Arr
    d: Arr
    angle: Arr
    tag: Arr  # object array of OSM building values
    residential: Arr  # bool: EMS "11-Residential Buildings"

    @staticmethod
    def empty() -> _Buildings:
        z = np.zeros(0)
        return _Buildings(z, z, z, z, z, np.zeros(0, dtype=object), np.zeros(0, dtype=bool))

    @staticmethod
    def concat(parts: list[_Buildings]) -> _Buildings:
        parts = [p for p in parts if len(p.cx)] or [_Buildings.empty()]
        return _Buildings(*[np.concatenate([getattr(p, f) for p in parts])
                            for f in ("cx", "cy", "w", "d", "angle", "tag", "residential")])

    def take(self, idx: Arr) -> _Buildings:
        return _Buildings(self.cx[idx], self.cy[idx], self.w[idx], self.d[idx], self.angle[idx],
                          self.tag[idx], self.residential[idx])

    def __len__(self) -> int:
        return len(self.cx)

    def corners(self) -> Arr:
        """``(N, 4, 2)`` corner coordinates, metres, counter-clockwise."""
        lx = np.array([-0.5, 0.5, 0.5, -0.5])[None, :] * self.w[:, None]
        ly = np.array([-0.5, -0.5, 0.5, 0.5])[None, :] * self.d[:, None]
        c, s = np.cos(self.angle)[:, None], np.sin(self.angle)[:, None]
        return np.stack([self.cx[:, None] + c * lx - s * ly, self.cy[:, None] + s * lx + c * ly],
                        axis=2)

    def polygons(self) -> Arr:
        return shapely.polygons(self.corners())


def _building_tags(rng: np.random.Generator, n: int) -> tuple[Arr, Arr]:
    """OSM ``building`` values of village buildings and whether EMS counts them residential."""
    values = np.array(["house", "yes", "detached", "residential", "apartments", "commercial",
                       "retail", "garage", "church"], dtype=object)
    tag = rng.choice(values, size=n, p=[0.42, 0.32, 0.07, 0.04, 0.05, 0.05, 0.02, 0.025, 0.005])
    # EMS interpreters call most untagged ("yes") village buildings residential.
    residential = np.isin(tag, RESIDENTIAL_TAGS) | ((tag == "yes") & (rng.random(n) < 0.85))
    return tag, residential


def _along(rng: np.random.Generator, line: _Line, t0: float, t1: float, road_hw: float,
           centre_t: float, spread_m: float, density: float, back_row: float = 0.0) -> _Buildings:
    """Building lots on both sides of ``line`` between arc lengths ``t0`` and ``t1`` (metres).

    Lots are 12–24 m apart; a lot is built with probability ``density`` falling off as a
    Gaussian of width ``spread_m`` around ``centre_t``; with probability ``back_row`` a second
    building stands behind the first (courtyard farms and rear houses of the Ahr villages).
    """
    if t1 - t0 < 10:
        return _Buildings.empty()
    gaps = rng.uniform(12.0, 24.0, int((t1 - t0) / 12.0) + 2)
    t = t0 + np.cumsum(gaps)
    t = t[t < t1]
    parts = []
    n = len(t)
    xy, tan, nor = line.sample(t)
    heading = np.arctan2(tan[:, 1], tan[:, 0])
    for side in (-1.0, 1.0):
        p = density * np.exp(-0.5 * ((t - centre_t) / spread_m) ** 2)
        keep = rng.random(n) < p
        behind = keep & (rng.random(n) < back_row)
        dist = road_hw + rng.uniform(3.0, 10.0, n)
        for row in (keep, behind):
            big = rng.random(n) < 0.14
            w = np.where(big, rng.uniform(15.0, 25.0, n), rng.uniform(8.0, 15.0, n))
            d = np.where(big, rng.uniform(12.0, 22.0, n), rng.uniform(8.0, 13.0, n))
            centre = xy + side * nor * (dist + d / 2)[:, None]
            dist = dist + d + rng.uniform(4.0, 10.0, n)
            angle = heading + rng.normal(0.0, 0.04, n)
            tag, res = _building_tags(rng, n)
            tag = np.where(big & (tag == "garage"), "yes", tag)
            parts.append(_Buildings(centre[:, 0], centre[:, 1], w, d, angle, tag, res).take(row))
    return _Buildings.concat(parts)


@dataclass
class _Scene:
    aoi: Polygon
    aoi_box: tuple[float, float, float, float]
    region: tuple[float, float, float, float]
    terrain: _Terrain
    roads: list[_Road]
    streams: list[_Line]
    buildings: _Buildings
    in_osm: Arr  # bool per building
    points: Arr  # (P, 2) EMS damage points, metres
    point_building: Arr  # building index of each point
    point_grade: Arr  # 1..3
    point_src: Arr  # EMS or_src_id
    flood: list[tuple[Polygon, str]]
    flood_grid: tuple[Arr, Affine]  # class raster (0 dry, 1 flooded area, 2 trace) + transform
    depth: Arr  # flood depth at each building's centre, metres (0 where dry)
    bank: Arr  # distance of each building's centre from the river bank, metres


def _aoi_polygon(rng: np.random.Generator, width: float, height: float) -> Polygon:
    """A mostly rectangular AOI: edges jittered inward, one or two corners cut off."""
    x0, y0, x1, y1 = ORIGIN_E, ORIGIN_N, ORIGIN_E + width, ORIGIN_N + height
    cuts = {int(c): rng.uniform(100.0, min(600.0, 0.3 * min(width, height)), 2)
            for c in rng.choice(4, size=int(rng.integers(1, 3)), replace=False)}
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    ring: list[tuple[float, float]] = []
    for k in range(4):
        (ax, ay), (bx, by) = corners[k], corners[(k + 1) % 4]
        ex, ey = (bx - ax), (by - ay)
        length = math.hypot(ex, ey)
        ux, uy = ex / length, ey / length
        nx, ny = -uy, ux  # inward normal for a counter-clockwise ring
        start = cuts[k][1] if k in cuts else 0.0
        end = length - (cuts[(k + 1) % 4][0] if (k + 1) % 4 in cuts else 0.0)
        n = max(2, int((end - start) / rng.uniform(250.0, 600.0)) + 1)
        s = np.linspace(start, end, n)[:-1]
        inset = rng.uniform(2.0, 60.0, len(s))
        ring.extend((ax + ux * a + nx * b, ay + uy * a + ny * b) for a, b in zip(s, inset,
                                                                                   strict=True))
        if (k + 1) % 4 in cuts:
            ring.append((ax + ux * end + nx * 2.0, ay + uy * end + ny * 2.0))
    # Keep every vertex strictly inside the box, so the AOI's bounds never spill into a
    # further row or column of 1 km tiles after a lon/lat round trip.
    xy = np.array(ring)
    xy[:, 0] = np.clip(xy[:, 0], x0 + 2.0, x1 - 2.0)
    xy[:, 1] = np.clip(xy[:, 1], y0 + 2.0, y1 - 2.0)
    poly = Polygon(xy)
    return poly if poly.is_valid else poly.buffer(0)


def _valley_axis(rng: np.random.Generator, aoi_box: tuple[float, float, float, float],
                 region: tuple[float, float, float, float]) -> tuple[_Line, Arr]:
    """The main valley's centre line (random orientation and meanders, crossing the AOI) and
    its mean direction as a ``(2,)`` unit vector."""
    theta = rng.uniform(0.0, np.pi)
    d = np.array([math.cos(theta), math.sin(theta)])
    n = np.array([-d[1], d[0]])
    x0, y0, x1, y1 = aoi_box
    p0 = np.array([x0 + (x1 - x0) * rng.uniform(0.25, 0.75),
                   y0 + (y1 - y0) * rng.uniform(0.25, 0.75)])
    rx0, ry0, rx1, ry1 = region
    proj = (np.array([[rx0, ry0], [rx1, ry0], [rx1, ry1], [rx0, ry1]]) - p0) @ d
    s = np.arange(proj.min() - 2500.0, proj.max() + 2500.0, STEP_M)
    lam = rng.uniform(1800.0, 5500.0, 3)
    amp = rng.uniform(0.3, 1.0, 3)
    # Keep the bend radius above ~350 m so offset roads and the river never fold over.
    scale = min(1.0 / (350.0 * float(np.sum(amp * (2 * np.pi / lam) ** 2))),
                450.0 / float(np.sum(amp)))
    amp *= scale * rng.uniform(0.6, 1.0)
    phase = rng.uniform(0, 2 * np.pi, 3)
    f = np.sum(amp[:, None] * (np.sin(2 * np.pi * s[None, :] / lam[:, None] + phase[:, None])
                               - np.sin(phase)[:, None]), axis=0)
    return _Line(p0[None, :] + s[:, None] * d[None, :] + f[:, None] * n[None, :]).resampled(), d


def _floor_half_width(field: _Noise, pts: Arr) -> Arr:
    """Half width of the flat valley floor at ``(N, 2)`` points, 90–230 m."""
    return 160.0 + 58.0 * np.clip(field(pts), -1.2, 1.2)


def _relief(field: _Noise, pts: Arr) -> Arr:
    """Height of the plateau above the valley floor at ``(N, 2)`` points, 130–240 m."""
    return 185.0 + (MAX_RELIEF_M - 185.0) / 1.3 * np.clip(field(pts), -1.3, 1.3)


def _floor_base(plane: tuple[float, Arr, Arr], pts: Arr) -> Arr:
    """Valley-floor base height at ``(N, 2)`` points: a plane sloping down the valley, metres."""
    z0, gradient, origin = plane
    return z0 - (pts - origin) @ gradient


def _inside(pts: Arr, box_: tuple[float, float, float, float], shrink: float = 0.0) -> Arr:
    return ((pts[:, 0] > box_[0] + shrink) & (pts[:, 0] < box_[2] - shrink)
            & (pts[:, 1] > box_[1] + shrink) & (pts[:, 1] < box_[3] - shrink))


def _stratified(rng: np.random.Generator, idx: Arr, n: int) -> Arr:
    """``n`` entries of ``idx`` spread evenly but at random offsets (no fixed positions)."""
    if n <= 0 or len(idx) == 0:
        return np.zeros(0, dtype=np.int64)
    k = ((np.arange(n) + rng.uniform(0.15, 0.85, n)) * len(idx) / n).astype(np.int64)
    return np.asarray(idx)[np.clip(k, 0, len(idx) - 1)]


def _build_scene(config: SyntheticData, seed: int) -> _Scene:
    """Generate the whole scene in memory, in metres (EPSG:25832).

    Each concern (valley, noise, villages, farms, damage, points, tracks, flood patches) draws
    from its own child of one ``SeedSequence``, so the scene depends on the seed alone.
    """
    streams_rng = [np.random.default_rng(s) for s in np.random.SeedSequence(
        [int(seed), 0x5E17_A4D2]).spawn(8)]
    r_geo, r_noise, r_vil, r_farm, r_dmg, r_pts, r_tracks, r_flood = streams_rng
    width, height = config.width_km * 1000.0, config.height_km * 1000.0
    aoi_box = (ORIGIN_E, ORIGIN_N, ORIGIN_E + width, ORIGIN_N + height)
    region = (aoi_box[0] - GEN_MARGIN_M, aoi_box[1] - GEN_MARGIN_M,
              aoi_box[2] + GEN_MARGIN_M, aoi_box[3] + GEN_MARGIN_M)
    aoi = _aoi_polygon(r_geo, width, height)

    # Main valley. Floor width, relief and the floor's downstream slope are smooth fields in
    # space, not functions of distance along the valley, so the terrain has no creases where
    # two bends of the valley are equally near.
    axis, direction = _valley_axis(r_geo, aoi_box, region)
    t = axis.t
    centre = np.array([(aoi_box[0] + aoi_box[2]) / 2, (aoi_box[1] + aoi_box[3]) / 2])
    radius = 0.5 * math.hypot(width, height) + DEM_MARGIN_M + 3000.0
    width_field = _Noise(r_geo, centre, radius, [(6000.0, 0.8), (3000.0, 0.6)])
    relief_field = _Noise(r_geo, centre, radius, [(8000.0, 0.8), (4000.0, 0.6)])
    floor_plane = (float(r_geo.uniform(160.0, 230.0)),
                   direction * float(r_geo.choice([-1.0, 1.0]) * r_geo.uniform(0.002, 0.004)),
                   centre)
    wf = _floor_half_width(width_field, axis.xy)
    relief = _relief(relief_field, axis.xy)
    zf = _floor_base(floor_plane, axis.xy)

    # River: meanders inside the floor; same vertex indexing as the axis.
    lam1 = r_geo.uniform(380.0, 800.0)
    lam2 = lam1 * r_geo.uniform(2.1, 3.3)
    wave = (0.7 * np.sin(2 * np.pi * t / lam1 + r_geo.uniform(0, 2 * np.pi))
            + 0.3 * np.sin(2 * np.pi * t / lam2 + r_geo.uniform(0, 2 * np.pi)))
    offset_r = (0.45 * wf - 15.0) * wave
    river = _Line(axis.xy + offset_r[:, None] * axis.normal)
    river_hw = 7.0 + 4.0 * (0.5 + 0.5 * np.sin(2 * np.pi * t / r_geo.uniform(3000.0, 8000.0)
                                              + r_geo.uniform(0, 2 * np.pi)))
    river_z = zf - CHANNEL_DEPTH_M

    # Side valleys, evenly spread along the part of the axis inside the generation region.
    inside = np.flatnonzero(_inside(axis.xy, region, 200.0))
    in_len = len(inside) * STEP_M
    n_trib = max(2, int(round(in_len / 1300.0)))
    tributaries: list[_Tributary] = []
    sides = r_geo.choice([-1, 1], size=n_trib)
    if np.all(sides == sides[0]):
        sides[-1] = -sides[0]
    for k, ic in enumerate(_stratified(r_geo, inside, n_trib)):
        out = int(sides[k]) * axis.normal[ic]
        heading = math.atan2(out[1], out[0]) + r_geo.uniform(-0.7, 0.7)
        length = r_geo.uniform(1500.0, 4000.0)
        line = _curve(river.xy[ic], heading, length, r_geo, r_geo.uniform(0.1, 0.35),
                      r_geo.uniform(600.0, 1500.0))
        slope = r_geo.uniform(0.25, 0.4)
        floor = r_geo.uniform(15.0, 35.0)
        tributaries.append(_Tributary(
            line=line, z0=float(zf[ic] + 1.0),
            rise_m=float(relief[ic] * r_geo.uniform(1.0, 1.15)),
            concavity=float(r_geo.uniform(0.9, 1.25)),
            # Beyond the reach the side valley's surface clears the highest possible terrain
            # (relief varies in space, the floor slopes) by > 60 m, so cutting it off there
            # leaves no step.
            floor_m=floor, side_slope=slope, reach_m=floor + (MAX_RELIEF_M + 100.0) / slope))
    terrain = _Terrain(axis, width_field, relief_field, floor_plane, river, river_hw, river_z,
                       tributaries,
                       hills=_Noise(r_noise, centre, radius, HILL_OCTAVES),
                       terrace=_Noise(r_noise, centre, radius, [(1500.0, 0.8), (700.0, 0.6)]))

    # Roads: the main road on one side of the floor, clear of the river's meander belt.
    roads: list[_Road] = []
    main_side = float(r_geo.choice([-1.0, 1.0]))
    main = _Line(axis.xy + (main_side * 0.72 * wf)[:, None] * axis.normal)
    roads.append(_Road("primary", main, {"highway": "primary", "ref": "B 267",
                                         "name": "Talstraße"}))
    streams: list[_Line] = []
    side_roads: list[_Line] = []
    for k, trib in enumerate(tributaries):
        ic = int(river.tree.query(trib.line.xy[0])[1])
        streams.append(trib.line.piece(min(40.0, trib.line.length / 2), 0.85 * trib.line.length))
        if k >= 2 and r_geo.random() > 0.8:
            continue
        off = trib.line.xy + r_geo.choice([-1.0, 1.0]) * (trib.floor_m * 0.4 + 10.0) \
            * trib.line.normal
        start = np.searchsorted(trib.line.t, 60.0)
        last_dir = trib.line.tangent[-1]
        tail = off[-1] + np.outer(np.arange(1, 81) * STEP_M, last_dir)
        xy = np.concatenate([main.xy[ic:ic + 1], off[start:], tail])
        road = _Line(xy).resampled()
        side_roads.append(road)
        roads.append(_Road("secondary", road, {"highway": "secondary", "ref": f"L {80 + k}"}))

    # Villages: most on the main road in the valley floor, the rest up the side-valley roads.
    village = _villages(r_vil, config.n_villages, aoi_box, region, axis, wf, main, main_side,
                        river, river_hw, side_roads, roads)

    # Forest tracks climb from the valley roads onto the plateau.
    n_tracks = max(1, int(round(config.width_km * config.height_km / 5.0)))
    trunk = np.concatenate([r.line.xy for r in roads if r.kind in ("primary", "secondary")])
    trunk = trunk[_inside(trunk, aoi_box)]
    if len(trunk) == 0:
        trunk = np.array([centre])
    for p in trunk[r_tracks.integers(len(trunk), size=n_tracks)]:
        _, iv = axis.tree.query(p)
        away = p - axis.xy[iv]
        heading = math.atan2(away[1], away[0]) if np.hypot(*away) > 1 else r_tracks.uniform(
            0, 2 * np.pi)
        track = _curve(p, heading + r_tracks.uniform(-0.9, 0.9), r_tracks.uniform(900.0, 2600.0),
                       r_tracks, r_tracks.uniform(0.2, 0.6), r_tracks.uniform(500.0, 1500.0))
        roads.append(_Road("track", track, {"highway": "track", "tracktype": "grade3"}))

    # Farms: scattered near roads and tracks, away from river and villages, each with a track.
    farms = _farms(r_farm, config.n_farms, aoi_box, river, roads, village)

    buildings = _filter_buildings(_Buildings.concat([village, farms]), roads, river, river_hw,
                                  streams, region)

    # Flood extent from HAND, connected to the river, split into standing water and traces.
    fh = config.flood_height_m
    corridor = float(np.max(wf)) + 300.0 + SLOPE_LENGTH_M * (
        -math.log(1.0 - min(fh + 3.0, 0.9 * float(np.min(relief))) / float(np.min(relief)))
    ) ** (1 / 1.3)
    patches = _Noise(r_flood, centre, radius, [(300.0, 0.8), (120.0, 0.6)])
    classes, transform, hand_grid = _flood_grid(terrain, aoi_box, fh, corridor, patches)
    flood = _flood_polygons(classes, transform, aoi)

    depth, bank, in_osm, bi, pts, grade, src = _damage_points(
        r_dmg, r_pts, buildings, classes, hand_grid, aoi_box, aoi, fh, river, river_hw)
    return _Scene(aoi=aoi, aoi_box=aoi_box, region=region, terrain=terrain, roads=roads,
                  streams=streams, buildings=buildings, in_osm=in_osm, points=pts,
                  point_building=bi, point_grade=grade, point_src=src, flood=flood,
                  flood_grid=(classes, transform), depth=depth, bank=bank)


def _damage_points(r_dmg: np.random.Generator, r_pts: np.random.Generator,
                   buildings: _Buildings, classes: Arr, hand_grid: Arr,
                   aoi_box: tuple[float, float, float, float], aoi: Polygon, fh: float,
                   river: _Line, river_hw: Arr) -> tuple[Arr, Arr, Arr, Arr, Arr, Arr, Arr]:
    """Damage grades and EMS points from flood depth at each building and its bank distance.

    A flooded building gets a point with probability 0.93, one just above the water line 0.2,
    any other 0.002 (interpreters' false alarms); only centres inside the AOI count. Points
    lie inside the footprint, 5 % of them 1–7 m outside it; 3 % of the buildings with a point
    are left out of OSM.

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
    depth = np.where(wet, np.clip(fh - hand_b, 0.0, None), 0.0)
    # Deep water and the fast current near the channel destroy; shallow water far from it
    # leaves buildings possibly damaged.
    score = (0.9 * np.tanh(depth / 2.5) + 1.2 * np.exp(-bank / 50.0)
             + r_dmg.normal(0.0, 0.2, n_b))
    grade = np.where(score > DESTROYED_SCORE, 3, np.where(score > DAMAGED_SCORE, 2, 1))
    near = ~wet & (hand_b < fh + 1.5)
    p_point = np.where(wet, 0.93, np.where(near, 0.2, 0.002))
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


def _villages(r_vil: np.random.Generator, n_vil: int, aoi_box: tuple[float, float, float, float],
              region: tuple[float, float, float, float], axis: _Line, wf: Arr, main: _Line,
              main_side: float, river: _Line, river_hw: Arr, side_roads: list[_Line],
              roads: list[_Road]) -> _Buildings:
    """Village buildings; their streets are appended to ``roads``.

    About 80 % of the villages (as many as fit, one per ~650 m of valley) sit on the main road
    in the valley floor, spread along it at random offsets; each has side streets and often a
    bridge and a street on the far bank. The rest sit on the side-valley roads, above the flood.
    """
    aoi_idx = np.flatnonzero(_inside(main.xy, aoi_box, 150.0))
    capacity = max(1, int(len(aoi_idx) * STEP_M / 650.0))
    n_main = min(n_vil, capacity, max(1, int(round(0.8 * n_vil)))) if n_vil else 0
    parts: list[_Buildings] = []
    river_tree = river.tree
    for ic in _stratified(r_vil, aoi_idx, n_main):
        tc = float(main.t[ic])
        half = r_vil.uniform(250.0, 600.0)
        parts.append(_along(r_vil, main, tc - half, tc + half, ROAD_HALF_WIDTH_M["primary"],
                            tc, half / 1.3, 0.95, back_row=0.4))
        if r_vil.random() < 0.75:
            # A bridge and a street along the far bank, like the two halves of an Ahr village.
            h2 = half * r_vil.uniform(0.5, 0.9)
            i0, i1 = np.searchsorted(main.t, [tc - h2, tc + h2])
            far_off = -main_side * r_vil.uniform(0.6, 0.7) * wf
            far = _Line(axis.xy[i0:i1] + far_off[i0:i1, None] * axis.normal[i0:i1])
            if far.length > 60.0:
                ends = np.stack([main.xy[ic], axis.xy[ic] + far_off[ic] * axis.normal[ic]])
                roads.append(_Road("residential", _Line(ends).resampled(),
                                   {"highway": "residential", "bridge:name": "Ahrbrücke"}))
                roads.append(_Road("residential", far, {"highway": "residential"}))
                parts.append(_along(r_vil, far, 0.0, far.length, ROAD_HALF_WIDTH_M["residential"],
                                    far.length / 2, far.length / 2.5, 0.9, back_row=0.3))
        n_streets = max(1, int(round(2 * half / 90.0)))
        for ts in tc - half + 25 + (np.arange(n_streets) + r_vil.uniform(0.1, 0.9, n_streets)) \
                * (2 * half - 50) / n_streets:
            p, _, nor = main.sample(np.array([ts]))
            out = float(r_vil.choice([-1.0, 1.0])) * nor[0]
            street = _curve(p[0], math.atan2(out[1], out[0]) + r_vil.uniform(-0.35, 0.35),
                            r_vil.uniform(80.0, 280.0), r_vil, r_vil.uniform(0.0, 0.3), 400.0)
            dr, ir = river_tree.query(street.xy)
            bad = np.flatnonzero((dr < river_hw[ir] + 22.0) | ~_inside(street.xy, region))
            end = int(bad[0]) if len(bad) else len(street.xy)
            if end * STEP_M < 45.0:
                continue
            street = _Line(street.xy[:end])
            roads.append(_Road("residential", street, {"highway": "residential"}))
            parts.append(_along(r_vil, street, 10.0, street.length - 4.0,
                                ROAD_HALF_WIDTH_M["residential"], street.length / 2,
                                1e9, 0.85, back_row=0.2))
    for _ in range(n_vil - n_main):
        if not side_roads:
            break
        road = side_roads[int(r_vil.integers(len(side_roads)))]
        if road.length < 400.0:
            continue
        tc = r_vil.uniform(250.0, max(300.0, 0.75 * road.length))
        half = r_vil.uniform(120.0, 300.0)
        parts.append(_along(r_vil, road, tc - half, tc + half, ROAD_HALF_WIDTH_M["secondary"],
                            tc, half / 1.3, 0.85))
        p, _, nor = road.sample(np.array([tc]))
        out = float(r_vil.choice([-1.0, 1.0])) * nor[0]
        street = _curve(p[0], math.atan2(out[1], out[0]) + r_vil.uniform(-0.3, 0.3),
                        r_vil.uniform(80.0, 200.0), r_vil, 0.2, 400.0)
        roads.append(_Road("residential", street, {"highway": "residential"}))
        parts.append(_along(r_vil, street, 10.0, street.length - 4.0,
                            ROAD_HALF_WIDTH_M["residential"], street.length / 2, 1e9, 0.8))
    return _Buildings.concat(parts)


def _farms(rng: np.random.Generator, n_farms: int, aoi_box: tuple[float, float, float, float],
           river: _Line, roads: list[_Road], village: _Buildings) -> _Buildings:
    """Farmsteads of 2–5 buildings around a yard, 70–320 m off a road, linked by a track."""
    if n_farms == 0 or not roads:
        return _Buildings.empty()
    road_xy = np.concatenate([r.line.xy for r in roads])
    road_nor = np.concatenate([r.line.normal for r in roads])
    road_tree = cKDTree(road_xy)
    n_cand = 40 * n_farms + 100
    at = rng.integers(len(road_xy), size=n_cand)
    cand = (road_xy[at] + road_nor[at] * (rng.choice([-1.0, 1.0], n_cand)
                                          * rng.uniform(70.0, 320.0, n_cand))[:, None])
    d_river, _ = river.tree.query(cand)
    d_road, _ = road_tree.query(cand)
    ok = (d_river > 90.0) & (d_road > 60.0) & _inside(cand, aoi_box, 60.0)
    if len(village):
        d_vil, _ = cKDTree(np.stack([village.cx, village.cy], 1)).query(cand)
        ok &= d_vil > 130.0
    chosen: list[int] = []
    for kc in np.flatnonzero(ok):
        if all(math.dist(cand[kc], cand[j]) > 250.0 for j in chosen):
            chosen.append(int(kc))
            if len(chosen) == n_farms:
                break
    slots = np.array([[-25.0, 25.0], [-25.0, -25.0], [6.0, 28.0], [6.0, -28.0], [-52.0, 0.0],
                      [-25.0, 0.0]])
    parts = []
    for k in chosen:
        yard, target = cand[k], road_xy[at[k]]
        length = float(np.hypot(*(target - yard)))
        u = (target - yard) / max(length, 1e-9)
        base = math.atan2(u[1], u[0])
        n = int(rng.integers(2, 6))
        pick = rng.permutation(len(slots))[:n]
        kind = np.array(["farm"] + list(rng.choice(["barn", "farm_auxiliary", "shed", "yes"],
                                                   size=n - 1, p=[0.4, 0.25, 0.2, 0.15])),
                        dtype=object)
        big = np.isin(kind, ["barn", "farm_auxiliary"])
        w = np.where(big, rng.uniform(14.0, 25.0, n), rng.uniform(8.0, 15.0, n))
        d = np.where(big, rng.uniform(10.0, 18.0, n), rng.uniform(8.0, 12.0, n))
        c, s = math.cos(base), math.sin(base)
        off = slots[pick]
        cx = yard[0] + c * off[:, 0] - s * off[:, 1]
        cy = yard[1] + s * off[:, 0] + c * off[:, 1]
        angle = base + rng.choice([0.0, np.pi / 2], n) + rng.normal(0.0, 0.05, n)
        parts.append(_Buildings(cx, cy, w, d, angle, kind, kind == "farm"))
        track = _Line(yard[None, :] + np.outer(
            np.linspace(0.0, 1.0, max(2, int(length / STEP_M) + 1)), target - yard))
        roads.append(_Road("track", track, {"highway": "track", "tracktype": "grade2"}))
    return _Buildings.concat(parts)


def _chunks(line: _Line, n: int = 60) -> Iterator[Arr]:
    for a in range(0, len(line.xy) - 1, n - 1):
        yield line.xy[a:a + n]


def _filter_buildings(b: _Buildings, roads: list[_Road], river: _Line, river_hw: Arr,
                      streams: list[_Line], region: tuple[float, float, float, float]
                      ) -> _Buildings:
    """Drop buildings on roads, in the river or streams, outside the region, or overlapping."""
    if len(b) == 0:
        return b
    keep = _inside(np.stack([b.cx, b.cy], 1), region, 30.0)
    obstacles: list[Any] = []
    for road in roads:
        hw = ROAD_HALF_WIDTH_M[road.kind] + 1.0
        obstacles += [LineString(c).buffer(hw, quad_segs=2) for c in _chunks(road.line)]
    for a in range(0, len(river.xy) - 1, 59):
        chunk = river.xy[a:a + 60]
        obstacles.append(LineString(chunk).buffer(float(np.max(river_hw[a:a + 60])) + 5.0,
                                                  quad_segs=2))
    for stream in streams:
        obstacles += [LineString(c).buffer(4.0, quad_segs=2) for c in _chunks(stream)]
    polys = b.polygons()
    hit = shapely.STRtree(obstacles).query(polys, predicate="intersects")[0]
    keep[hit] = False
    idx = np.flatnonzero(keep)
    b = b.take(idx)
    polys = polys[idx]
    pairs = shapely.STRtree(polys).query(polys, predicate="dwithin", distance=1.5)
    pairs = pairs[:, pairs[0] < pairs[1]]
    alive = np.ones(len(b), dtype=bool)
    # Earlier buildings (village lots on the main road) win over later ones; pairs are visited
    # in order of their first index, whose fate is settled by then.
    for i, j in pairs[:, np.lexsort((pairs[1], pairs[0]))].T:
        if alive[i]:
            alive[j] = False
    return b.take(np.flatnonzero(alive))


def _flood_grid(terrain: _Terrain, aoi_box: tuple[float, float, float, float], fh: float,
                corridor: float, patch_noise: _Noise) -> tuple[Arr, Affine, Arr]:
    """Flood classes on a ``FLOOD_RES_M`` grid over the AOI box (row 0 north).

    Returns:
        ``(H, W)`` uint8 classes (0 dry, 1 flooded area, 2 flood trace), the grid's affine
        transform (EPSG:25832) and the ``(H, W)`` HAND in metres (``inf`` far from the river).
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
    hand = hand_flat.reshape(ny, nx)
    channel = (dr < hw).reshape(ny, nx)
    wet = hand < fh
    labels, _ = ndimage.label(wet)
    seeds = np.unique(labels[channel & wet])
    connected = np.isin(labels, seeds[seeds > 0])
    event = connected & ~channel
    # Standing water stays in low patches; elsewhere the receded flood left traces.
    low = np.flatnonzero((event & (hand < 0.55 * fh)).ravel())
    standing = np.zeros(ny * nx, dtype=bool)
    standing[low] = patch_noise(pts[low]) > 0.35
    classes = np.where(standing.reshape(ny, nx), 1, np.where(event, 2, 0)).astype(np.uint8)
    transform = Affine(FLOOD_RES_M, 0.0, x0, 0.0, -FLOOD_RES_M, y1)
    return classes, transform, hand


def _flood_polygons(classes: Arr, transform: Affine, aoi: Polygon) -> list[tuple[Polygon, str]]:
    out: list[tuple[Polygon, str]] = []
    names = {1: "Flooded area", 2: "Flood trace"}
    for geom, value in shapes(classes, mask=classes > 0, connectivity=4, transform=transform):
        poly = as_shape(geom).simplify(7.0, preserve_topology=True)
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
        for part in _polygon_parts(poly.intersection(aoi)):
            if part.area >= 400.0:
                out.append((part, names[int(value)]))
    return out


def _polygon_parts(geom: Any) -> list[Polygon]:
    if isinstance(geom, Polygon):
        return [] if geom.is_empty else [geom]
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in _polygon_parts(g)]
    return []


def _line_parts(geom: Any) -> list[LineString]:
    if isinstance(geom, LineString):
        return [] if geom.is_empty else [geom]
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in _line_parts(g)]
    return []


# --------------------------------------------------------------------------------------------
# Writers


def _to_lonlat() -> Transformer:
    return Transformer.from_crs(UTM_CRS, "EPSG:4326", always_xy=True)


def _atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """Write via ``write(tmp)`` to a temporary name next to ``path``, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _num(v: float) -> str:
    return repr(round(float(v), 9))


def _ring_json(lonlat: Arr) -> str:
    return "[ " + ", ".join(f"[ {_num(x)}, {_num(y)} ]" for x, y in lonlat) + " ]"


def _geometry_json(geom: Any, tr: Transformer) -> str:
    """GeoJSON of a shapely Point/LineString/Polygon in metres, written in lon/lat."""

    def ll(coords: Any) -> Arr:
        xy = np.asarray(coords, dtype=np.float64)[:, :2]
        lon, lat = tr.transform(xy[:, 0], xy[:, 1])
        return np.stack([lon, lat], axis=1)

    if isinstance(geom, Point):
        (x, y), = ll(geom.coords)
        return f'{{ "type": "Point", "coordinates": [ {_num(x)}, {_num(y)} ] }}'
    if isinstance(geom, LineString):
        return f'{{ "type": "LineString", "coordinates": {_ring_json(ll(geom.coords))} }}'
    if isinstance(geom, Polygon):
        geom = shapely.orient_polygons(geom)
        rings = [geom.exterior, *geom.interiors]
        body = ", ".join(_ring_json(ll(r.coords)) for r in rings)
        return f'{{ "type": "Polygon", "coordinates": [ {body} ] }}'
    raise TypeError(f"unsupported geometry {geom.geom_type}")


def _write_geojson(path: Path, features: Iterable[tuple[dict[str, Any], Any]],
                   tr: Transformer) -> None:
    """Write a FeatureCollection in the layout GDAL gives the real EMS files (CRS84)."""
    lines = []
    for props, geom in features:
        body = json.dumps(props, ensure_ascii=False, separators=(", ", ": "))
        lines.append(f'{{ "type": "Feature", "properties": {{ {body[1:-1]} }}, '
                     f'"geometry": {_geometry_json(geom, tr)} }}')
    text = ("{\n"
            '"type": "FeatureCollection",\n'
            f'"name": "{path.stem}",\n'
            '"crs": { "type": "name", "properties": { "name": '
            '"urn:ogc:def:crs:OGC:1.3:CRS84" } },\n'
            '"features": [\n' + ",\n".join(lines) + "\n]\n}\n")
    _atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def _segments(line: LineString, length_m: float = 250.0) -> list[LineString]:
    """Split a line into pieces of about ``length_m`` metres (EMS maps roads in segments)."""
    xy = np.asarray(line.coords)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    n = max(1, int(round(cum[-1] / length_m)))
    cuts = np.searchsorted(cum, np.linspace(0.0, cum[-1], n + 1)[1:-1])
    bounds = [0, *[int(c) for c in cuts], len(xy) - 1]
    out = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if b > a:
            out.append(LineString(xy[a:b + 1]).simplify(0.5))
    return out


def _write_ems(scene: _Scene, ems_dir: Path, rng: np.random.Generator, tr: Transformer) -> None:
    def name(layer: str) -> Path:
        return ems_dir / f"{EMS_PRODUCT}_{layer}_r1_v1.json"

    _write_geojson(name("areaOfInterestA"), [({
        "emsr_id": "SYNTH001", "glide_no": "Not Applicable", "area_id": "01",
        "locality": "Synthetic Ahr valley", "map_type": "Grading"}, scene.aoi)], tr)

    b = scene.buildings
    points = []
    for k, (x, y) in enumerate(scene.points):
        i = int(scene.point_building[k])
        points.append(({
            "obj_type": ("11-Residential Buildings" if b.residential[i]
                         else "12-Non-residential Buildings"),
            "name": "Unknown", "info": "997-Not Applicable",
            "damage_gra": GRADES[int(scene.point_grade[k]) - 1],
            "det_method": "Photo-interpretation", "notation": "Building point",
            "or_src_id": int(scene.point_src[k]), "dmg_src_id": 4,
            "cd_value": "Not Applicable"}, Point(x, y)))
    _write_geojson(name("builtUpP"), points, tr)

    _write_geojson(name("observedEventA"), [({
        "event_type": "5-Flood", "obj_desc": "Riverine flood",
        "det_method": "Photo-interpretation", "notation": notation, "dmg_src_id": 4,
        "area": round(poly.area / 1e4, 12)}, poly) for poly, notation in scene.flood], tr)

    classes, transform = scene.flood_grid
    inv = ~transform
    roads = []
    for road in scene.roads:
        for part in _line_parts(LineString(road.line.xy).intersection(scene.aoi)):
            for seg in _segments(part):
                mx, my = seg.interpolate(0.5, normalized=True).coords[0]
                col, row = (int(math.floor(v)) for v in inv @ (mx, my))
                wet = (0 <= row < classes.shape[0] and 0 <= col < classes.shape[1]
                       and classes[row, col] > 0)
                grade = (str(rng.choice(GRADES, p=[0.4, 0.45, 0.15])) if wet
                         else "No visible damage")
                roads.append(({
                    "obj_type": "211-Highways, Streets and Roads",
                    "name": road.tags.get("name", "Unknown"), "info": ROAD_INFO[road.kind],
                    "damage_gra": grade, "det_method": "Photo-interpretation",
                    "notation": "Not Applicable", "or_src_id": 994, "dmg_src_id": 4,
                    "cd_value": "Not Applicable"}, seg))
    _write_geojson(name("transportationL"), roads, tr)

    river = _river_polygon(scene.terrain)
    water = [({"obj_type": "BH140-River", "name": "Unknown", "notation": "Not Applicable",
               "or_src_id": 994, "cd_value": "Not Applicable"}, part.simplify(0.5))
             for part in _polygon_parts(river.intersection(scene.aoi))]
    _write_geojson(name("hydrographyA"), water, tr)


def _river_polygon(terrain: _Terrain, a: int = 0, b: int | None = None) -> Polygon:
    """The river channel between vertices ``a`` and ``b`` as a polygon (banks at half width)."""
    river = terrain.river
    sl = slice(a, b)
    xy, nor, hw = river.xy[sl], river.normal[sl], terrain.river_hw[sl]
    left = xy + nor * hw[:, None]
    right = xy - nor * hw[:, None]
    poly = Polygon(np.concatenate([left, right[::-1], left[:1]]))
    return poly if poly.is_valid else shapely.make_valid(poly)


class _OsmWriter:
    """Collects nodes and ways and writes OSM XML 0.6 (nodes first, ids ascending)."""

    def __init__(self, tr: Transformer) -> None:
        self.tr = tr
        self.node_lines: list[str] = []
        self.way_lines: list[str] = []
        self.next_node = 1
        self.next_way = 1

    def way(self, xy: Arr, tags: dict[str, str], closed: bool = False) -> None:
        """Add a way through ``(N, 2)`` metre coordinates (``closed``: repeat the first node)."""
        if closed and np.allclose(xy[0], xy[-1], rtol=0.0, atol=1e-6):
            xy = xy[:-1]
        lon, lat = self.tr.transform(xy[:, 0], xy[:, 1])
        ids = range(self.next_node, self.next_node + len(xy))
        self.next_node += len(xy)
        self.node_lines += [f'  <node id="{i}" visible="true" version="1" lat="{la:.7f}" '
                            f'lon="{lo:.7f}"/>' for i, la, lo in zip(ids, lat, lon, strict=True)]
        refs = list(ids) + ([ids[0]] if closed else [])
        self.way_lines.append(f'  <way id="{self.next_way}" visible="true" version="1">')
        self.way_lines += [f'    <nd ref="{r}"/>' for r in refs]
        self.way_lines += [f'    <tag k="{k}" v="{_xml_escape(v)}"/>' for k, v in sorted(
            tags.items())]
        self.way_lines.append("  </way>")
        self.next_way += 1

    def text(self, bounds: tuple[float, float, float, float]) -> str:
        minlon, minlat, maxlon, maxlat = bounds
        head = ['<?xml version="1.0" encoding="UTF-8"?>',
                '<osm version="0.6" generator="floodrl synthetic" '
                'copyright="synthetic data, no OpenStreetMap content">',
                f'  <bounds minlat="{minlat:.7f}" minlon="{minlon:.7f}" maxlat="{maxlat:.7f}" '
                f'maxlon="{maxlon:.7f}"/>']
        return "\n".join(head + self.node_lines + self.way_lines + ["</osm>", ""])


def _xml_escape(v: str) -> str:
    return (v.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")
            .replace(">", "&gt;"))


def _lonlat_bounds(tr: Transformer, bbox: tuple[float, float, float, float]
                   ) -> tuple[float, float, float, float]:
    """Lon/lat bounds of a metre box (edges densified, as a UTM box maps to a curved quad)."""
    x0, y0, x1, y1 = bbox
    s = np.linspace(0.0, 1.0, 21)
    xs = np.concatenate([x0 + (x1 - x0) * s, np.full(21, x1), x0 + (x1 - x0) * s, np.full(21, x0)])
    ys = np.concatenate([np.full(21, y0), y0 + (y1 - y0) * s, np.full(21, y1), y0 + (y1 - y0) * s])
    lon, lat = tr.transform(xs, ys)
    return float(np.min(lon)), float(np.min(lat)), float(np.max(lon)), float(np.max(lat))


def _write_osm(scene: _Scene, path: Path, tr: Transformer) -> None:
    x0, y0, x1, y1 = scene.aoi_box
    obox = (x0 - OSM_MARGIN_M, y0 - OSM_MARGIN_M, x1 + OSM_MARGIN_M, y1 + OSM_MARGIN_M)
    clip = box(*obox)
    w = _OsmWriter(tr)
    b = scene.buildings
    corners = b.corners()
    inside = _inside(np.stack([b.cx, b.cy], 1), obox) & scene.in_osm
    for i in np.flatnonzero(inside):
        tags = {"building": str(b.tag[i])}
        if b.tag[i] in ("house", "detached", "apartments", "residential"):
            tags["building:levels"] = "3" if b.tag[i] == "apartments" else "2"
        w.way(corners[i], tags, closed=True)
    for road in scene.roads:
        for part in _line_parts(LineString(road.line.xy).intersection(clip)):
            xy = np.asarray(part.simplify(0.5).coords)
            for a in range(0, len(xy) - 1, 999):
                w.way(xy[a:a + 1000], road.tags)
    terrain = scene.terrain
    river_line = LineString(terrain.river.xy).intersection(clip)
    for part in _line_parts(river_line):
        xy = np.asarray(part.simplify(0.5).coords)
        for a in range(0, len(xy) - 1, 999):
            w.way(xy[a:a + 1000], {"waterway": "river", "name": "Synthetische Ahr"})
    # The channel as riverbank areas of about 1 km each, as mappers split long rivers.
    n = len(terrain.river.xy)
    for a in range(0, n - 1, 200):
        poly = _river_polygon(terrain, a, min(a + 201, n))
        for part in _polygon_parts(poly.intersection(clip)):
            ring = np.asarray(shapely.orient_polygons(part.simplify(0.5)).exterior.coords)
            if len(ring) >= 4:
                w.way(ring, {"natural": "water", "water": "river"}, closed=True)
    for stream in scene.streams:
        for part in _line_parts(LineString(stream.xy).intersection(clip)):
            w.way(np.asarray(part.simplify(0.5).coords), {"waterway": "stream"})
    text = w.text(_lonlat_bounds(tr, obox))
    _atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def _write_dem(scene: _Scene, path: Path, tr: Transformer) -> None:
    x0, y0, x1, y1 = scene.aoi_box
    lon0, lat0, lon1, lat1 = _lonlat_bounds(tr, (x0 - DEM_MARGIN_M, y0 - DEM_MARGIN_M,
                                                 x1 + DEM_MARGIN_M, y1 + DEM_MARGIN_M))
    # Snap to the global arc-second grid, like the Copernicus tiles.
    west = math.floor(lon0 / DEM_DLON) * DEM_DLON
    north = math.ceil(lat1 / DEM_DLAT) * DEM_DLAT
    width = int(math.ceil((lon1 - west) / DEM_DLON))
    height = int(math.ceil((north - lat0) / DEM_DLAT))
    lon = west + (np.arange(width) + 0.5) * DEM_DLON
    lat = north - (np.arange(height) + 0.5) * DEM_DLAT
    glon, glat = np.meshgrid(lon, lat)
    to_utm = Transformer.from_crs("EPSG:4326", UTM_CRS, always_xy=True)
    ex, ny = to_utm.transform(glon.ravel(), glat.ravel())
    z = scene.terrain.elevation(np.stack([ex, ny], axis=1)).reshape(height, width)
    z = np.round(z, 2).astype(np.float32)
    transform = Affine(DEM_DLON, 0.0, west, 0.0, -DEM_DLAT, north)

    def write(tmp: Path) -> None:
        with rasterio.open(tmp, "w", driver="GTiff", width=width, height=height, count=1,
                           dtype="float32", crs="EPSG:4326", transform=transform,
                           nodata=DEM_NODATA, compress="deflate", predictor=3, tiled=True,
                           blockxsize=256, blockysize=256) as dst:
            dst.write(z, 1)
            dst.set_band_description(1, "elevation (m), synthetic")
            dst.update_tags(1, units="metre")

    _atomic_write(path, write)


# --------------------------------------------------------------------------------------------
# Public entry point


def _validate(config: SyntheticData, seed: int) -> None:
    if not isinstance(config, SyntheticData):
        raise ValueError(f"data.synthetic: expected SyntheticData, got {type(config).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"data.seed: must be a non-negative integer, got {seed!r}")
    if not (config.width_km >= 1 and config.height_km >= 1):
        raise ValueError("data.synthetic.width_km/height_km: must be at least 1 km")
    area = config.width_km * config.height_km
    if area > MAX_AREA_KM2:
        raise ValueError(f"data.synthetic.width_km/height_km: AOI of {area:g} km² exceeds "
                         f"{MAX_AREA_KM2:g} km²")
    if max(config.width_km, config.height_km) / min(config.width_km, config.height_km) > 20:
        raise ValueError("data.synthetic.width_km/height_km: aspect ratio above 20")
    if config.n_villages > 10 * area or config.n_farms > 50 * area:
        raise ValueError(f"data.synthetic.n_villages/n_farms: too many for a {area:g} km² AOI "
                         "(at most 10 villages and 50 farms per km²)")
    if not 0 < config.flood_height_m <= 50:
        raise ValueError("data.synthetic.flood_height_m: must be in (0, 50] metres")


def write_synthetic_scenario(out_dir: Path, config: SyntheticData, seed: int) -> SyntheticPaths:
    """Generate the synthetic valley and write it in the raw formats of the real sources.

    Same ``seed`` and ``config`` give byte-identical files. Each file is written to a
    temporary name and renamed, so a crash leaves no half-written file.

    Args:
        out_dir: Folder to write into (created if missing); gets ``ems/``, ``osm/``, ``dem/``.
        config: AOI size (km), village and farm counts and the flood level (metres above the
            river channel).
        seed: Non-negative integer seed.

    Returns:
        The paths of the EMS folder, the OSM XML file and the DEM GeoTIFF.

    Raises:
        ValueError: On an invalid config or seed (the message names the parameter).
    """
    _validate(config, seed)
    out_dir = Path(out_dir)
    scene = _build_scene(config, int(seed))
    tr = _to_lonlat()
    paths = SyntheticPaths(ems_dir=out_dir / "ems", osm=out_dir / "osm" / "synthetic.osm",
                           dem=out_dir / "dem" / "synthetic_dem.tif")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE35]))
    _write_ems(scene, paths.ems_dir, rng, tr)
    _write_osm(scene, paths.osm, tr)
    _write_dem(scene, paths.dem, tr)
    return paths

