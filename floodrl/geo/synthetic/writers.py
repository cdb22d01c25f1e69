"""Writers of the raw files in the real sources' formats, by hand for byte-stable output.

* :func:`write_ems` — Copernicus EMS-style GeoJSON layers in CRS84 lon/lat, in the layout GDAL
  gives the real EMS files;
* :func:`write_osm` — OSM XML 0.6 (nodes first, ids ascending), and where the world's building
  layer is not known everywhere the declared extent beside it
  (``<name>.extent.geojson``, see :func:`floodrl.geo.sources.extent_sidecar`);
* :func:`write_dem` — a float32 GeoTIFF in EPSG:4326 on the Copernicus GLO-30 grid, the terrain
  as a real DEM shows it (:class:`floodrl.config.SyntheticRealism`).

Every file is written under a temporary name and renamed (:mod:`floodrl.io`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
import shapely
from pyproj import Transformer
from rasterio.transform import Affine
from scipy import ndimage
from scipy.spatial import cKDTree
from shapely.geometry import LineString, Point, Polygon, box

from floodrl.config import SyntheticRealism
from floodrl.geo.synthetic.flood import GRADES
from floodrl.geo.synthetic.geometry import UTM_CRS, Arr, Box, inside, parts
from floodrl.geo.synthetic.scene import DEM_MARGIN_M, OSM_MARGIN_M, Scene, World
from floodrl.io import write_atomic, write_text_atomic

EMS_PRODUCT = "SYNTH001_AOI01_GRA_PRODUCT"
DEM_DLAT = 1.0 / 3600.0  # Copernicus GLO-30 spacing between 50° and 60° N: 1″ × 1.5″
DEM_DLON = 1.5 / 3600.0
DEM_NODATA = -32768.0
ROAD_INFO = {
    "primary": "21120-Primary Road",
    "secondary": "21121-Secondary Road",
    "residential": "21122-Local Road",
    "track": "21124-Cart Track",
}


def to_lonlat() -> Transformer:
    """The transformer from the scene's metres (EPSG:25832) to lon/lat (x = longitude)."""
    return Transformer.from_crs(UTM_CRS, "EPSG:4326", always_xy=True)


def _num(v: float) -> str:
    """A coordinate as written: the shortest repr of the value rounded to 9 decimals."""
    return repr(round(float(v), 9))


def _ring_json(lonlat: Arr) -> str:
    """A GeoJSON coordinate array of ``(N, 2)`` lon/lat pairs."""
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
    write_text_atomic(path, text)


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


def write_ems(world: World, ems_dir: Path, rng: np.random.Generator, tr: Transformer) -> None:
    """Write the five EMS layers of ``world`` into ``ems_dir`` (one product for all scenes).

    Layers ``areaOfInterestA`` (the AOI), ``builtUpP`` (damage points), ``observedEventA``
    (flood polygons), ``transportationL`` (roads inside the AOI in ~250 m segments; a segment
    whose midpoint is flooded gets a grade drawn from ``rng``) and ``hydrographyA`` (the river
    channel), with the real products' property names and values; each scene's features are
    clipped to its own part of the AOI, scene after scene.

    Args:
        world: The generated scenes.
        ems_dir: Target folder (created if missing).
        rng: Draws the road damage grades, in road and segment order.
        tr: Transformer from metres to lon/lat (:func:`to_lonlat`).
    """
    def name(layer: str) -> Path:
        return ems_dir / f"{EMS_PRODUCT}_{layer}_r1_v1.json"

    _write_geojson(name("areaOfInterestA"), [({
        "emsr_id": "SYNTH001", "glide_no": "Not Applicable", "area_id": "01",
        "locality": "Synthetic Ahr valley", "map_type": "Grading"}, world.aoi)], tr)

    points = []
    for scene in world.scenes:
        b = scene.buildings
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
        "area": round(poly.area / 1e4, 12)}, poly)
        for scene in world.scenes for poly, notation in scene.flood], tr)

    roads = []
    for scene in world.scenes:
        roads += _road_segments(scene, rng)
    _write_geojson(name("transportationL"), roads, tr)

    water = [({"obj_type": "BH140-River", "name": "Unknown", "notation": "Not Applicable",
               "or_src_id": 994, "cd_value": "Not Applicable"}, part.simplify(0.5))
             for scene in world.scenes
             for part in parts(scene.terrain.river_polygon().intersection(scene.aoi), Polygon)]
    _write_geojson(name("hydrographyA"), water, tr)


def _road_segments(scene: Scene, rng: np.random.Generator) -> list[tuple[dict[str, Any], Any]]:
    """The EMS road features of one scene: its roads inside its AOI in ~250 m segments, a
    flooded segment's grade drawn from ``rng``."""
    classes, transform = scene.flood_grid
    inv = ~transform
    roads: list[tuple[dict[str, Any], Any]] = []
    for road in scene.roads:
        for part in parts(LineString(road.line.xy).intersection(scene.aoi), LineString):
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
    return roads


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

    def text(self, bounds: Box) -> str:
        """The XML document with ``(minlon, minlat, maxlon, maxlat)`` as its bounds."""
        minlon, minlat, maxlon, maxlat = bounds
        head = ['<?xml version="1.0" encoding="UTF-8"?>',
                '<osm version="0.6" generator="floodrl synthetic" '
                'copyright="synthetic data, no OpenStreetMap content">',
                f'  <bounds minlat="{minlat:.7f}" minlon="{minlon:.7f}" maxlat="{maxlat:.7f}" '
                f'maxlon="{maxlon:.7f}"/>']
        return "\n".join(head + self.node_lines + self.way_lines + ["</osm>", ""])


def _xml_escape(v: str) -> str:
    """``v`` escaped for an XML attribute value in double quotes."""
    return (v.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")
            .replace(">", "&gt;"))


def _lonlat_bounds(tr: Transformer, bbox: Box) -> Box:
    """Lon/lat bounds of a metre box (edges densified, as a UTM box maps to a curved quad)."""
    x0, y0, x1, y1 = bbox
    s = np.linspace(0.0, 1.0, 21)
    xs = np.concatenate([x0 + (x1 - x0) * s, np.full(21, x1), x0 + (x1 - x0) * s, np.full(21, x0)])
    ys = np.concatenate([np.full(21, y0), y0 + (y1 - y0) * s, np.full(21, y1), y0 + (y1 - y0) * s])
    lon, lat = tr.transform(xs, ys)
    return float(np.min(lon)), float(np.min(lat)), float(np.max(lon)), float(np.max(lat))


def write_osm(world: World, path: Path, tr: Transformer) -> None:
    """Write the OSM extract of ``world`` (the AOI box plus ``OSM_MARGIN_M``) as OSM XML.

    Buildings present in OSM, roads, the river line, the channel as riverbank areas and the
    side-valley streams, as ways clipped to the extract (at most 1,000 nodes each); each
    scene fills its own box of the extract (``Scene.osm_clip``), scene after scene within
    each kind of feature.
    """
    x0, y0, x1, y1 = world.aoi_box
    obox = (x0 - OSM_MARGIN_M, y0 - OSM_MARGIN_M, x1 + OSM_MARGIN_M, y1 + OSM_MARGIN_M)
    w = _OsmWriter(tr)
    for scene in world.scenes:
        b = scene.buildings
        corners = b.corners()
        in_extract = inside(np.stack([b.cx, b.cy], 1), scene.osm_clip) & scene.in_osm
        for i in np.flatnonzero(in_extract):
            tags = {"building": str(b.tag[i])}
            if b.tag[i] in ("house", "detached", "apartments", "residential"):
                tags["building:levels"] = "3" if b.tag[i] == "apartments" else "2"
            w.way(corners[i], tags, closed=True)
    for scene in world.scenes:
        clip = box(*scene.osm_clip)
        for road in scene.roads:
            for part in parts(LineString(road.line.xy).intersection(clip), LineString):
                xy = np.asarray(part.simplify(0.5).coords)
                for a in range(0, len(xy) - 1, 999):
                    w.way(xy[a:a + 1000], road.tags)
    for scene in world.scenes:
        river_line = LineString(scene.terrain.river.xy).intersection(box(*scene.osm_clip))
        for part in parts(river_line, LineString):
            xy = np.asarray(part.simplify(0.5).coords)
            for a in range(0, len(xy) - 1, 999):
                w.way(xy[a:a + 1000], {"waterway": "river", "name": "Synthetische Ahr"})
    # The channel as riverbank areas of about 1 km each, as mappers split long rivers.
    for scene in world.scenes:
        clip = box(*scene.osm_clip)
        terrain = scene.terrain
        n = len(terrain.river.xy)
        for a in range(0, n - 1, 200):
            poly = terrain.river_polygon(a, min(a + 201, n))
            for part in parts(poly.intersection(clip), Polygon):
                ring = np.asarray(shapely.orient_polygons(part.simplify(0.5)).exterior.coords)
                if len(ring) >= 4:
                    w.way(ring, {"natural": "water", "water": "river"}, closed=True)
    for scene in world.scenes:
        clip = box(*scene.osm_clip)
        for stream in scene.streams:
            for part in parts(LineString(stream.xy).intersection(clip), LineString):
                w.way(np.asarray(part.simplify(0.5).coords), {"waterway": "stream"})
    text = w.text(_lonlat_bounds(tr, obox))
    write_text_atomic(path, text)
    sidecar = path.with_name(path.name + ".extent.geojson")
    if world.known_area is not None:
        known = world.known_area.intersection(box(*obox))
        _write_geojson(sidecar, [({"known": "buildings"}, part)
                                 for part in parts(known, Polygon)], tr)
    elif sidecar.exists():
        sidecar.unlink()


def _elevation(world: World, pts: Arr) -> Arr:
    """Terrain height at ``(N, 2)`` points (metres): each point takes the scene whose box holds
    it, or the nearest scene's beyond the world's boxes."""
    if len(world.scenes) == 1:
        return world.scenes[0].terrain.elevation(pts)
    centres = np.array([[(s.aoi_box[0] + s.aoi_box[2]) / 2, (s.aoi_box[1] + s.aoi_box[3]) / 2]
                        for s in world.scenes])
    # In the max-norm the nearest scene centre is the box that holds a point.
    _, owner = cKDTree(centres).query(pts, p=np.inf)
    z = np.empty(len(pts))
    for k, scene in enumerate(world.scenes):
        mine = np.flatnonzero(owner == k)
        if len(mine):
            z[mine] = scene.terrain.elevation(pts[mine])
    return z


def write_dem(world: World, path: Path, tr: Transformer,
              realism: SyntheticRealism | None = None,
              rng: np.random.Generator | None = None) -> None:
    """Write the terrain over the AOI box plus ``DEM_MARGIN_M`` as a float32 GeoTIFF.

    The grid is EPSG:4326 at 1.5″ × 1″ snapped to whole multiples of the spacing (like the
    Copernicus GLO-30 tiles); heights in metres rounded to 1 cm, deflate-compressed. In a
    world each scene's terrain fills its own box, so heights may step at the scenes' edges
    (which are tile edges). With ``realism`` the terrain is written as a real DEM shows it:
    averaged over cells of ``dem_res_m`` (held constant over each cell, like a coarse DEM
    resampled), each cell off by a normal error of ``dem_noise_m`` (drawn from ``rng``), and
    no data in ``world.dem_void``.
    """
    x0, y0, x1, y1 = world.aoi_box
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
    z = _elevation(world, np.stack([ex, ny], axis=1)).reshape(height, width)
    if realism is not None:
        z = _observed_dem(z, realism, rng or np.random.default_rng(0))
        if world.dem_void is not None:
            z = np.where(inside(np.stack([ex, ny], axis=1), world.dem_void).reshape(z.shape),
                         DEM_NODATA, z)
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

    write_atomic(path, write)


def _observed_dem(z: Arr, realism: SyntheticRealism, rng: np.random.Generator) -> Arr:
    """``(H, W)`` heights on the 1″ grid seen as a DEM of ``realism.dem_res_m`` cells with a
    per-cell error (metres)."""
    cell = max(1, int(round(realism.dem_res_m / (DEM_DLAT * 111_200.0))))
    if cell > 1:
        # Block means, each held over its cell (a coarse DEM as a fine grid shows it).
        h, w = z.shape
        rows, cols = np.arange(h) // cell, np.arange(w) // cell
        sums = np.zeros((rows[-1] + 1, cols[-1] + 1))
        np.add.at(sums, (rows[:, None], cols[None, :]), z)
        counts = np.bincount(rows)[:, None] * np.bincount(cols)[None, :]
        coarse = sums / counts
    else:
        coarse = z.copy()
        rows, cols = np.arange(z.shape[0]), np.arange(z.shape[1])
    if realism.dem_noise_m > 0:
        # Smoothed a little, as a real DEM's error is correlated over neighbouring cells.
        error = ndimage.gaussian_filter(rng.standard_normal(coarse.shape), 0.7)
        coarse = coarse + realism.dem_noise_m * error / max(float(error.std()), 1e-9)
    return coarse[rows[:, None], cols[None, :]]
