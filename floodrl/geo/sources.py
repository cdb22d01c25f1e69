"""Readers of the raw sources in their real formats, reprojected to the project CRS.

* Copernicus EMS rapid-mapping vector products: a folder or a vector zip of GeoJSON or shapefile
  layers named ``<product>_<layer>_r<n>_v<n>.<ext>`` (``areaOfInterestA``, ``builtUpP``,
  ``observedEventA``, ``transportationL``, ``hydrographyA``, ``hydrographyL``).
* OpenStreetMap: ``.osm`` / ``.osm.pbf`` (GDAL's OSM driver), or ``.gpkg`` / ``.geojson`` with
  ``building``, ``highway``, ``waterway`` and ``natural`` columns (as osmnx writes them).
* DEM: GeoTIFF (e.g. Copernicus GLO-30) or SRTM ``.hgt``, any CRS.

Every reader returns GeoDataFrames in the target CRS and raises :class:`SourceError` with a
one-line message naming the file and the problem.
"""

from __future__ import annotations

import logging
import re
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import shapely

logger = logging.getLogger(__name__)

EMS_LAYERS = (
    "areaOfInterestA",
    "builtUpP",
    "observedEventA",
    "transportationL",
    "hydrographyA",
    "hydrographyL",
)
DAMAGE_GRADES = {"Possibly damaged": 1, "Damaged": 2, "Destroyed": 3}
FLOOD_NOTATIONS = ("Flooded area", "Flood trace")
VECTOR_SUFFIXES = (".json", ".geojson", ".shp")

# Carriageway widths (metres) used to buffer road centre lines; unknown classes get the default.
ROAD_WIDTH_M = {
    "motorway": 12.0,
    "trunk": 10.0,
    "primary": 8.0,
    "secondary": 7.0,
    "tertiary": 6.0,
    "residential": 5.0,
    "service": 4.0,
    "track": 3.0,
    "path": 2.0,
    "footway": 2.0,
}
DEFAULT_ROAD_WIDTH_M = 5.0
WATERWAY_WIDTH_M = {"river": 12.0, "canal": 8.0, "stream": 3.0, "ditch": 2.0, "drain": 2.0}
DEFAULT_WATERWAY_WIDTH_M = 3.0


class SourceError(ValueError):
    """A raw source file is missing, unreadable, or inconsistent."""


@dataclass
class EmsProduct:
    """The layers of one EMS vector product, in the target CRS.

    Attributes:
        name: Product name derived from the file names.
        aoi: Area of interest polygons.
        points: Damage points with an integer ``grade`` column (1–3) and the raw ``damage_gra``.
        flood: Flood polygons (``Flooded area`` and ``Flood trace``), may be empty.
        roads: Road lines from ``transportationL``, may be empty.
        water: Water polygons and lines from ``hydrographyA`` / ``hydrographyL``, may be empty.
        n_points_raw: Number of ``builtUpP`` features before filtering.
    """

    name: str
    aoi: gpd.GeoDataFrame
    points: gpd.GeoDataFrame
    flood: gpd.GeoDataFrame
    roads: gpd.GeoDataFrame
    water: gpd.GeoDataFrame
    n_points_raw: int = 0


@dataclass
class OsmLayers:
    """OSM features in the target CRS (polygons; lines are buffered by their class width)."""

    buildings: gpd.GeoDataFrame
    roads: gpd.GeoDataFrame
    water: gpd.GeoDataFrame


@dataclass
class Sources:
    """Everything the fusion and rasterisation need, in one CRS.

    Attributes:
        ems: One entry per EMS product.
        osm: OSM layers, or None when no OSM source was given.
        dem_paths: DEM rasters (any CRS), possibly empty.
        warnings: Human-readable notes on missing optional sources.
    """

    ems: list[EmsProduct]
    osm: OsmLayers | None
    dem_paths: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _empty(crs: str) -> gpd.GeoDataFrame:
    return gpd.GeoDataFrame({"geometry": gpd.GeoSeries([], crs=crs)}, geometry="geometry", crs=crs)


def _layer_pattern(layer: str) -> re.Pattern[str]:
    return re.compile(rf"(?:^|[_/])({layer})(?:_r\d+_v\d+)?\.(json|geojson|shp)$", re.IGNORECASE)


def find_ems_layers(path: Path) -> dict[str, str]:
    """Locate the EMS layers of a product folder or vector zip.

    Args:
        path: A folder of layer files, or a zip (members may sit in sub-folders).

    Returns:
        Mapping layer name → a path GDAL opens (``/vsizip/`` for zip members).

    Raises:
        SourceError: If ``path`` does not exist or holds no ``areaOfInterestA`` layer.
    """
    if not path.exists():
        raise SourceError(f"{path}: EMS source not found")
    if path.is_file() and zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
        candidates = {name: f"/vsizip/{path.resolve()}/{name}" for name in names}
    elif path.is_dir():
        candidates = {
            p.name: str(p) for p in sorted(path.rglob("*")) if p.suffix.lower() in VECTOR_SUFFIXES
        }
    else:
        raise SourceError(f"{path}: not a folder or a zip of EMS vector layers")
    found: dict[str, str] = {}
    for layer in EMS_LAYERS:
        pattern = _layer_pattern(layer)
        matches = sorted(name for name in candidates if pattern.search(name))
        # Prefer GeoJSON over a shapefile of the same layer (it carries its CRS by definition).
        matches.sort(key=lambda name: name.lower().endswith(".shp"))
        if matches:
            found[layer] = candidates[matches[0]]
    if "areaOfInterestA" not in found:
        raise SourceError(f"{path}: no areaOfInterestA layer found (is this an EMS product?)")
    return found


def read_vector(path: str | Path, crs: str, what: str = "layer") -> gpd.GeoDataFrame:
    """Read one vector layer and reproject it to ``crs``.

    Args:
        path: File path or GDAL virtual path.
        crs: Target CRS, e.g. ``"EPSG:25832"``.
        what: Short description for error messages.

    Raises:
        SourceError: If the file cannot be read (truncated, corrupt) or has no CRS.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            frame = pyogrio.read_dataframe(path)
    except Exception as error:  # pyogrio raises several DataSourceError subclasses
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise SourceError(f"{path}: cannot read {what}: {message}") from None
    if frame.crs is None:
        raise SourceError(f"{path}: {what} has no CRS (missing .prj or crs member)")
    frame = frame[frame.geometry.notna() & ~frame.geometry.is_empty]
    return frame.to_crs(crs)


def _grade(values: pd.Series) -> np.ndarray:
    return np.asarray([DAMAGE_GRADES.get(str(v), 0) for v in values], dtype=np.uint8)


def _buffer_lines(frame: gpd.GeoDataFrame, widths_m: np.ndarray) -> gpd.GeoDataFrame:
    """Turn line features into polygons of the given full widths (metres); polygons pass."""
    geometry = frame.geometry.values
    is_line = np.isin(shapely.get_type_id(geometry), (1, 2, 5))  # LineString, LinearRing, Multi
    buffered = geometry.copy()
    if is_line.any():
        buffered[is_line] = shapely.buffer(geometry[is_line], widths_m[is_line] / 2.0, quad_segs=2)
    return gpd.GeoDataFrame({"geometry": buffered}, geometry="geometry", crs=frame.crs)


def read_ems_product(path: Path, crs: str) -> EmsProduct:
    """Read one EMS product (folder or zip) into the target CRS.

    Damage points outside the AOI are dropped with a warning; points with a grade other than
    Possibly damaged / Damaged / Destroyed are ignored.

    Raises:
        SourceError: On unreadable layers, a layer without CRS, or no damage-point layer.
    """
    layers = find_ems_layers(path)
    if "builtUpP" not in layers:
        raise SourceError(f"{path}: no builtUpP (damage points) layer found")
    aoi = read_vector(layers["areaOfInterestA"], crs, "areaOfInterestA")
    if aoi.empty:
        raise SourceError(f"{layers['areaOfInterestA']}: areaOfInterestA holds no polygon")
    raw_points = read_vector(layers["builtUpP"], crs, "builtUpP")
    if "damage_gra" not in raw_points.columns:
        raise SourceError(f"{layers['builtUpP']}: builtUpP has no damage_gra attribute")
    points = raw_points.explode(index_parts=False)
    points = points[points.geometry.geom_type == "Point"].copy()
    points["grade"] = _grade(points["damage_gra"])
    points = points[points["grade"] > 0]
    aoi_union = shapely.union_all(aoi.geometry.values)
    inside = shapely.intersects(aoi_union, points.geometry.values)
    if not inside.all():
        logger.warning(
            "%s: %d damage points outside the AOI dropped", layers["builtUpP"], int((~inside).sum())
        )
    points = gpd.GeoDataFrame(
        points.loc[inside, ["damage_gra", "grade", "geometry"]], geometry="geometry", crs=crs
    ).reset_index(drop=True)

    flood = _empty(crs)
    if "observedEventA" in layers:
        events = read_vector(layers["observedEventA"], crs, "observedEventA")
        if "notation" in events.columns:
            events = events[events["notation"].isin(FLOOD_NOTATIONS)]
        flood = gpd.GeoDataFrame(events[["geometry"]], geometry="geometry", crs=crs)
    else:
        logger.warning("%s: no observedEventA layer; the flood layer stays empty", path)

    roads = _empty(crs)
    if "transportationL" in layers:
        lines = read_vector(layers["transportationL"], crs, "transportationL")
        if "obj_type" in lines.columns:
            # 211 roads, 214 bridges; 212 railways are not roads for the infra layer.
            lines = lines[lines["obj_type"].astype(str).str.match(r"^21[14]")]
        roads = _buffer_lines(lines, np.full(len(lines), DEFAULT_ROAD_WIDTH_M))

    water_parts = []
    for layer in ("hydrographyA", "hydrographyL"):
        if layer in layers:
            part = read_vector(layers[layer], crs, layer)
            water_parts.append(_buffer_lines(part, np.full(len(part), DEFAULT_WATERWAY_WIDTH_M)))
    water = (
        gpd.GeoDataFrame(pd.concat(water_parts, ignore_index=True), geometry="geometry", crs=crs)
        if water_parts
        else _empty(crs)
    )
    name = Path(layers["areaOfInterestA"]).name.split("_areaOfInterestA")[0]
    return EmsProduct(
        name=name,
        aoi=aoi[["geometry"]],
        points=points,
        flood=flood,
        roads=roads,
        water=water,
        n_points_raw=len(raw_points),
    )


def _column(frame: pd.DataFrame, name: str) -> pd.Series:
    if name in frame.columns:
        return frame[name].astype("string").fillna("")
    if "other_tags" in frame.columns:
        extracted = frame["other_tags"].astype("string").str.extract(rf'"{name}"=>"([^"]*)"')[0]
        return extracted.fillna("")
    return pd.Series([""] * len(frame), index=frame.index, dtype="string")


def _classify_osm(frame: gpd.GeoDataFrame, crs: str) -> OsmLayers:
    building = _column(frame, "building")
    highway = _column(frame, "highway")
    waterway = _column(frame, "waterway")
    natural = _column(frame, "natural")
    geometry_type = frame.geometry.geom_type
    is_area = geometry_type.isin(["Polygon", "MultiPolygon"])
    buildings = frame[(building != "") & (building != "no") & is_area]
    roads = frame[(highway != "") & ~is_area]
    road_widths = highway[roads.index].map(ROAD_WIDTH_M).fillna(DEFAULT_ROAD_WIDTH_M).to_numpy()
    water_lines = frame[(waterway != "") & ~is_area]
    water_widths = (
        waterway[water_lines.index].map(WATERWAY_WIDTH_M).fillna(DEFAULT_WATERWAY_WIDTH_M)
    ).to_numpy()
    water_areas = frame[((natural == "water") | (waterway == "riverbank")) & is_area]
    water = pd.concat(
        [_buffer_lines(water_lines, water_widths.astype(float)), water_areas[["geometry"]]],
        ignore_index=True,
    )
    return OsmLayers(
        buildings=gpd.GeoDataFrame(
            buildings[["geometry"]].reset_index(drop=True), geometry="geometry", crs=crs
        ),
        roads=_buffer_lines(roads, road_widths.astype(float)),
        water=gpd.GeoDataFrame(water, geometry="geometry", crs=crs),
    )


def read_osm(path: Path, crs: str) -> OsmLayers:
    """Read OSM buildings, highways and water from a local file.

    Args:
        path: ``.osm`` / ``.osm.pbf`` (read with GDAL's OSM driver) or ``.gpkg`` / ``.geojson``
            with OSM tag columns.
        crs: Target CRS.

    Raises:
        SourceError: If the file is missing or unreadable.
    """
    if not path.exists():
        raise SourceError(f"{path}: OSM file not found")
    name = path.name.lower()
    if name.endswith(".osm") or name.endswith(".osm.pbf"):
        frames = []
        for layer in ("multipolygons", "lines"):
            try:
                frames.append(pyogrio.read_dataframe(path, layer=layer))
            except Exception as error:
                message = str(error).splitlines()[0] if str(error) else type(error).__name__
                raise SourceError(f"{path}: cannot read OSM layer {layer}: {message}") from None
        frame = gpd.GeoDataFrame(
            pd.concat(frames, ignore_index=True),
            geometry="geometry",
            crs=frames[0].crs or "EPSG:4326",
        )
        frame = frame[frame.geometry.notna()].to_crs(crs)
    elif name.endswith((".gpkg", ".geojson", ".json")):
        frame = read_vector(path, crs, "OSM features")
    else:
        raise SourceError(f"{path}: unsupported OSM format (use .osm, .osm.pbf, .gpkg, .geojson)")
    return _classify_osm(frame, crs)


def load_sources(
    ems_paths: list[Path], osm_path: Path | None, dem_paths: list[Path], crs: str
) -> Sources:
    """Read every source of a scenario.

    Missing optional sources become warnings: without OSM, roads and water come from the EMS
    ``transportationL`` / ``hydrography*`` layers and the fusion falls back to fixed squares;
    without a DEM the terrain layer stays 0.

    Args:
        ems_paths: One or more EMS product folders or zips (at least one).
        osm_path: OSM file, or None.
        dem_paths: DEM rasters, possibly empty.
        crs: Target CRS.
    """
    if not ems_paths:
        raise SourceError("data: no EMS product given")
    notes: list[str] = []
    ems = [read_ems_product(Path(p), crs) for p in ems_paths]
    osm = None
    if osm_path is None:
        notes.append("no OSM source: roads/water from EMS layers, fixed-size building footprints")
    else:
        osm = read_osm(Path(osm_path), crs)
    for path in dem_paths:
        if not Path(path).exists():
            raise SourceError(f"{path}: DEM file not found")
    if not dem_paths:
        notes.append("no DEM: the terrain layer is 0 everywhere")
    for note in notes:
        logger.warning(note)
    return Sources(ems=ems, osm=osm, dem_paths=[Path(p) for p in dem_paths], warnings=notes)
