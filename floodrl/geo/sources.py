"""Readers of the raw sources in their real formats, reprojected to the project CRS.

* Copernicus EMS rapid-mapping vector products: a folder or a vector zip of GeoJSON or shapefile
  layers named ``<product>_<layer>_r<n>_v<n>.<ext>`` (``areaOfInterestA``, ``builtUpP``,
  ``observedEventA``, ``transportationL``, ``hydrographyA``, ``hydrographyL``).
* OpenStreetMap (or any all-buildings layer): ``.osm`` / ``.osm.pbf`` (GDAL's OSM driver), or
  ``.gpkg`` / ``.geojson`` with ``building``, ``highway``, ``waterway`` and ``natural`` columns
  (as osmnx writes them). A layer without any ``building`` tag is a building layer: its polygons
  are buildings, tags or not (SpaceNet 8's OSM footprints carry only ``id`` and ``flooded``).
  Each source supplies the layers it has; :func:`load_sources` says which one gave which. The
  source's extent (the ``.osm`` ``<bounds>``, else the convex hull of its features) is kept, so
  tiles outside it are not mistaken for tiles without buildings. A polygon file beside the OSM
  file named ``<osm file name>.extent.geojson`` (e.g. ``city.osm.extent.geojson``), when present,
  declares that extent instead: the area where the building layer is complete (kind
  ``declared``; an extract whose buildings are mapped only in parts).
* DEM: GeoTIFF (e.g. Copernicus GLO-30) or SRTM ``.hgt``, any CRS.

Every reader returns GeoDataFrames in the target CRS and raises :class:`SourceError` with a
one-line message naming the file and the problem. Before any transform, a layer's coordinates
must be possible in its declared CRS (longitude/latitude within ±180°/±90° for a geographic CRS;
within the area of use of the declared CRS and of the target CRS, give or take
:data:`AREA_OF_USE_MARGIN_DEG`), and finite after it. Invalid geometries (a self-intersecting
ring, say) are repaired with ``shapely.make_valid`` and a warning naming the file and the count;
polygons stay polygons (parts that collapse to lines or points are dropped).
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
import pyproj
import shapely
from pyproj.exceptions import CRSError, ProjError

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
# Values of damage_gra that say "no damage grade" (EMS data model): ignored without a warning.
NOT_GRADED = ("No visible damage", "Not Applicable")
# A layer may lie this far (degrees of longitude/latitude) outside a CRS's area of use (a UTM
# zone is used a few degrees beyond its 6° band; data in the wrong CRS lands far further off).
AREA_OF_USE_MARGIN_DEG = 5.0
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
    """OSM features in the target CRS (polygons; lines are buffered by their class width).

    Attributes:
        buildings: Building footprints (every building, damaged or not), possibly empty.
        roads: Road polygons, possibly empty.
        water: Water polygons, possibly empty.
        extent: The area the source describes, one polygon in the target CRS (metres), or None
            for a source with no feature and no bounds.
        extent_kind: How ``extent`` was found: ``"bounds"`` (the ``.osm`` ``<bounds>`` element)
            or ``"hull"`` (convex hull of the features, for GeoJSON / GPKG / PBF), or
            ``"declared"`` (the polygons of :func:`extent_sidecar`).
    """

    buildings: gpd.GeoDataFrame
    roads: gpd.GeoDataFrame
    water: gpd.GeoDataFrame
    extent: shapely.Geometry | None = None
    extent_kind: str = "hull"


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

    def layer_sources(self) -> dict[str, str]:
        """Which source gives each context layer: ``buildings`` ``"osm"`` or ``"none"`` (the
        EMS damage points are targets, never buildings); ``roads`` and ``water`` ``"osm"`` where
        the OSM source holds any, else ``"ems"`` (``transportationL`` geometry,
        ``hydrographyA/L``) where a product holds any, else ``"none"``."""
        osm = self.osm
        out = {"buildings": "osm" if osm is not None and len(osm.buildings) else "none"}
        for layer in ("roads", "water"):
            if osm is not None and len(getattr(osm, layer)):
                out[layer] = "osm"
            elif any(len(getattr(p, layer)) for p in self.ems):
                out[layer] = "ems"
            else:
                out[layer] = "none"
        return out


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


def _crs_name(crs: pyproj.CRS) -> str:
    """``EPSG:25832``, ``OGC:CRS84``, or the CRS's own name when it has no authority code."""
    authority = crs.to_authority()
    return ":".join(authority) if authority else crs.name


def _span(low: float, high: float) -> str:
    return f"{low:.6g}..{high:.6g}"


def _lonlat_bounds(bounds: np.ndarray, crs: pyproj.CRS) -> np.ndarray | None:
    """``(west, south, east, north)`` in degrees of ``bounds`` given in ``crs``; None if they
    do not transform to finite longitudes and latitudes."""
    if crs.is_geographic:
        return bounds
    try:
        to_lonlat = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
        west, south, east, north = (float(v) for v in bounds)
        lonlat = np.array(to_lonlat.transform_bounds(west, south, east, north, densify_pts=21))
    except (ProjError, CRSError, ValueError):
        return None
    return lonlat if np.isfinite(lonlat).all() else None


def _outside_area_of_use(lonlat: np.ndarray, crs: pyproj.CRS) -> str | None:
    """The area of use of ``crs`` (as text) when ``lonlat`` lies far outside it, else None."""
    area = crs.area_of_use
    if area is None:
        return None
    margin = AREA_OF_USE_MARGIN_DEG
    west, south, east, north = lonlat
    far = south < area.south - margin or north > area.north + margin
    if area.west <= area.east:  # an area across the antimeridian is checked in latitude only
        far = far or west < area.west - margin or east > area.east + margin
    if not far:
        return None
    return f"lon {_span(area.west, area.east)}, lat {_span(area.south, area.north)}"


def check_coordinates(frame: gpd.GeoDataFrame, path: str | Path, what: str, target: str) -> None:
    """Refuse coordinates that cannot be what the layer's CRS says, before any transform.

    Catches metres read as longitude/latitude (a GeoJSON without ``crs`` member, or one that
    declares CRS84, holding projected coordinates) and longitude/latitude declared in a
    projected CRS: a transform of such values gives infinite or meaningless coordinates.

    Args:
        frame: The layer as read, with its declared CRS; null and empty geometries removed.
        path: File path or GDAL virtual path, for the message.
        what: Layer name, for the message.
        target: The CRS the layer is reprojected to (``grid.crs``).

    Raises:
        SourceError: Naming the file, the layer, the CRS and the coordinates' range, if they
            are not finite, beyond ±180° / ±90° in a geographic CRS, or far outside the area of
            use of the declared or the target CRS.
    """
    if frame.empty:
        return
    crs = pyproj.CRS.from_user_input(frame.crs)
    name = _crs_name(crs)
    bounds = np.asarray(frame.total_bounds, dtype=float)
    where = f"coordinates x {_span(bounds[0], bounds[2])}, y {_span(bounds[1], bounds[3])}"
    prefix = f"{path}: {what}:"
    if not np.isfinite(bounds).all():
        raise SourceError(f"{prefix} coordinates are not finite (CRS {name})")
    if crs.is_geographic and (
        np.abs(bounds[[0, 2]]).max() > 180 or np.abs(bounds[[1, 3]]).max() > 90
    ):
        raise SourceError(
            f"{prefix} {where} cannot be longitude/latitude in {name} (beyond ±180°/±90°; "
            "projected coordinates without a crs member, or with the wrong one?)"
        )
    lonlat = _lonlat_bounds(bounds, crs)
    if lonlat is None:
        raise SourceError(f"{prefix} {where} are outside what {name} can transform")
    at = f"lon {_span(lonlat[0], lonlat[2])}, lat {_span(lonlat[1], lonlat[3])}"
    area = _outside_area_of_use(lonlat, crs)
    if area is not None:
        raise SourceError(
            f"{prefix} {where} in {name} lie at {at}, far outside the area of use of {name} "
            f"({area}); is the declared CRS right?"
        )
    try:
        target_crs = pyproj.CRS.from_user_input(target)
    except CRSError:
        raise SourceError(f"grid.crs: {target!r} is not a CRS pyproj knows") from None
    area = _outside_area_of_use(lonlat, target_crs)
    if area is not None:
        raise SourceError(
            f"{prefix} {where} in {name} lie at {at}, far outside the area of use of grid.crs "
            f"{_crs_name(target_crs)} ({area}); is the layer's CRS right (or grid.crs)?"
        )


def _polygonal(geometry: np.ndarray) -> np.ndarray:
    return np.isin(shapely.get_type_id(geometry), (3, 6))  # Polygon, MultiPolygon


def repair_geometries(frame: gpd.GeoDataFrame, path: str | Path, what: str) -> gpd.GeoDataFrame:
    """Repair invalid geometries with ``shapely.make_valid``, with a warning.

    Polygons are repaired with the ``structure`` method and stay polygonal (a bow-tie becomes
    its two triangles; parts that collapse to lines or points are dropped, and a polygon with
    no area left is removed). Valid geometries are returned untouched.

    Args:
        frame: A layer in any CRS; null geometries removed.
        path: File path or GDAL virtual path, for the warning.
        what: Layer name, for the warning.
    """
    geometry = frame.geometry.values
    invalid = ~shapely.is_valid(geometry)
    if not invalid.any():
        return frame
    broken = np.asarray(geometry[invalid], dtype=object)
    polygons = _polygonal(broken)
    repaired = np.empty(len(broken), dtype=object)
    repaired[polygons] = shapely.make_valid(
        broken[polygons], method="structure", keep_collapsed=False
    )
    repaired[~polygons] = shapely.make_valid(broken[~polygons])
    fixed = np.asarray(geometry, dtype=object).copy()
    fixed[invalid] = repaired
    frame = frame.set_geometry(gpd.GeoSeries(fixed, index=frame.index, crs=frame.crs))
    emptied = shapely.is_empty(fixed)
    logger.warning(
        "%s: %s: %d invalid geometries repaired with make_valid (first: %s)%s",
        path,
        what,
        int(invalid.sum()),
        shapely.is_valid_reason(broken[0]),
        f"; {int(emptied.sum())} had no area left and were removed" if emptied.any() else "",
    )
    return frame[~emptied]


def to_target_crs(
    frame: gpd.GeoDataFrame, path: str | Path, what: str, crs: str
) -> gpd.GeoDataFrame:
    """Check a layer's coordinates, reproject it to ``crs`` and repair invalid geometries.

    Raises:
        SourceError: If the coordinates cannot be in the declared CRS (see
            :func:`check_coordinates`) or are not finite after the transform.
    """
    frame = frame[frame.geometry.notna() & ~frame.geometry.is_empty]
    check_coordinates(frame, path, what, crs)
    source = _crs_name(pyproj.CRS.from_user_input(frame.crs))
    frame = frame.to_crs(crs)
    coords = shapely.get_coordinates(frame.geometry.values)
    bad = ~np.isfinite(coords).all(axis=1)
    if bad.any():
        raise SourceError(
            f"{path}: {what}: {int(bad.sum())} coordinates are not finite after the transform "
            f"from {source} to grid.crs {crs}"
        )
    return repair_geometries(frame, path, what)


def read_vector(path: str | Path, crs: str, what: str = "layer") -> gpd.GeoDataFrame:
    """Read one vector layer and reproject it to ``crs``.

    Args:
        path: File path or GDAL virtual path.
        crs: Target CRS, e.g. ``"EPSG:25832"``.
        what: Short description for error messages.

    Raises:
        SourceError: If the file cannot be read (truncated, corrupt), has no CRS, or holds
            coordinates its CRS cannot have (see :func:`to_target_crs`).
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
    return to_target_crs(frame, path, what, crs)


def _text_key(value: object) -> str:
    """A text attribute (``damage_gra``, ``notation``) without case, with whitespace collapsed."""
    return " ".join(str(value).split()).casefold()


_GRADE_KEYS = {_text_key(name): grade for name, grade in DAMAGE_GRADES.items()}
_GRADE_KEYS.update({_text_key(name): 0 for name in NOT_GRADED})


def _grade(values: pd.Series, path: str, what: str = "builtUpP") -> np.ndarray:
    """Damage grades 1–3 of ``damage_gra`` values (0 = not graded), case and spaces ignored.

    Values that are neither a grade nor one of :data:`NOT_GRADED` (other words, numbers,
    nulls) are counted and named in a warning and get 0.

    Raises:
        SourceError: If no value at all is a known one.
    """
    known = np.zeros(len(values), dtype=bool)
    grades = np.zeros(len(values), dtype=np.uint8)
    for i, value in enumerate(values):
        if isinstance(value, str) and _text_key(value) in _GRADE_KEYS:
            known[i] = True
            grades[i] = _GRADE_KEYS[_text_key(value)]
    if len(values) and not known.any():
        raise SourceError(
            f"{path}: {what}: no damage_gra value is a damage grade "
            f"({_value_counts(values)}; expected {', '.join(DAMAGE_GRADES)} or "
            f"{', '.join(NOT_GRADED)})"
        )
    if not known.all():
        logger.warning(
            "%s: %s: %d of %d points with an unknown damage_gra ignored: %s",
            path,
            what,
            int((~known).sum()),
            len(values),
            _value_counts(values[~known]),
        )
    return grades


def _value_counts(values: pd.Series, limit: int = 8) -> str:
    """``'Severe' × 3, None × 2, …`` of the most frequent values (nulls as None)."""
    counts = pd.Series([None if _is_null(v) else v for v in values], dtype=object)
    table = counts.value_counts(dropna=False)
    shown = [f"{v!r} × {n}" for v, n in table.head(limit).items()]
    more = len(table) - limit
    return ", ".join(shown) + (f" and {more} more values" if more > 0 else "")


def _is_null(value: object) -> bool:
    return value is None or (isinstance(value, float) and np.isnan(value)) or value is pd.NA


def _buffer_lines(frame: gpd.GeoDataFrame, widths_m: np.ndarray) -> gpd.GeoDataFrame:
    """Turn line features into polygons of the given full widths (metres); polygons pass."""
    geometry = frame.geometry.values
    is_line = np.isin(shapely.get_type_id(geometry), (1, 2, 5))  # LineString, LinearRing, Multi
    buffered = geometry.copy()
    if is_line.any():
        buffered[is_line] = shapely.buffer(geometry[is_line], widths_m[is_line] / 2.0, quad_segs=2)
    return gpd.GeoDataFrame({"geometry": buffered}, geometry="geometry", crs=frame.crs)


def _check_aoi(aoi: gpd.GeoDataFrame, path: str) -> None:
    """An AOI is polygons with an area: refuse an empty layer, points or lines."""
    if aoi.empty:
        raise SourceError(f"{path}: areaOfInterestA holds no polygon")
    types = aoi.geometry.geom_type
    other = ~types.isin(["Polygon", "MultiPolygon"])
    if other.any():
        found = ", ".join(sorted(set(types[other])))
        raise SourceError(
            f"{path}: areaOfInterestA: {int(other.sum())} of {len(aoi)} features are not "
            f"polygons ({found}); the AOI must be polygons with an area"
        )
    if not (aoi.area > 0).any():
        raise SourceError(f"{path}: areaOfInterestA: the polygons have no area")


def read_ems_product(path: Path, crs: str) -> EmsProduct:
    """Read one EMS product (folder or zip) into the target CRS.

    Damage points outside the AOI are dropped with a warning. ``damage_gra`` is read without
    regard to case and spaces; points marked No visible damage / Not Applicable are ignored,
    and points with any other value are ignored with a warning that names the values.

    Raises:
        SourceError: On unreadable layers, a layer without CRS or with coordinates its CRS
            cannot have, an AOI that is not polygons, no or an empty damage-point layer, or a
            layer in which no ``damage_gra`` value is known.
    """
    layers = find_ems_layers(path)
    if "builtUpP" not in layers:
        raise SourceError(f"{path}: no builtUpP (damage points) layer found")
    aoi = read_vector(layers["areaOfInterestA"], crs, "areaOfInterestA")
    _check_aoi(aoi, layers["areaOfInterestA"])
    raw_points = read_vector(layers["builtUpP"], crs, "builtUpP")
    if raw_points.empty:
        raise SourceError(f"{layers['builtUpP']}: builtUpP has no features (no damage points)")
    if "damage_gra" not in raw_points.columns:
        raise SourceError(f"{layers['builtUpP']}: builtUpP has no damage_gra attribute")
    points = raw_points.explode(index_parts=False)
    points = points[points.geometry.geom_type == "Point"].copy()
    points["grade"] = _grade(points["damage_gra"], layers["builtUpP"])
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
            notation = events["notation"].map(_text_key)  # case and spaces aside
            events = events[notation.isin([_text_key(n) for n in FLOOD_NOTATIONS])]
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


def _has_tag(frame: pd.DataFrame, name: str) -> bool:
    """Whether any feature carries the OSM tag ``name`` (a column, or in ``other_tags``)."""
    return bool((_column(frame, name) != "").any())


def _classify_osm(frame: gpd.GeoDataFrame, crs: str) -> OsmLayers:
    """Split OSM features into buildings, roads and water by their tags.

    Without any ``building`` tag in the whole layer, every polygon that is not tagged as water
    is a building (a footprint layer such as SpaceNet 8's, whose only columns are ``id`` and
    ``flooded``; no attribute is read, the ``flooded`` label least of all).
    """
    building = _column(frame, "building")
    highway = _column(frame, "highway")
    waterway = _column(frame, "waterway")
    natural = _column(frame, "natural")
    geometry_type = frame.geometry.geom_type
    is_area = geometry_type.isin(["Polygon", "MultiPolygon"])
    water_area = ((natural == "water") | (waterway == "riverbank")) & is_area
    if (building != "").any():
        buildings = frame[(building != "") & (building != "no") & is_area]
    else:
        buildings = frame[is_area & ~water_area]
    roads = frame[(highway != "") & ~is_area]
    road_widths = highway[roads.index].map(ROAD_WIDTH_M).fillna(DEFAULT_ROAD_WIDTH_M).to_numpy()
    water_lines = frame[(waterway != "") & ~is_area]
    water_widths = (
        waterway[water_lines.index].map(WATERWAY_WIDTH_M).fillna(DEFAULT_WATERWAY_WIDTH_M)
    ).to_numpy()
    water_areas = frame[water_area]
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


_BOUNDS = re.compile(r"<bounds\b([^>]*)/?>")
_BOUND_ATTR = re.compile(r"""\b(minlat|minlon|maxlat|maxlon)\s*=\s*["']([^"']+)["']""")


def osm_xml_bounds(path: Path, head_bytes: int = 1 << 16
                   ) -> tuple[float, float, float, float] | None:
    """``(minlon, minlat, maxlon, maxlat)`` of the ``<bounds>`` element of an OSM XML file.

    Only the file's head is read (the element comes before the first node in OSM XML 0.6).

    Returns:
        The bounds in degrees, or None when the head holds no complete, finite ``<bounds>``.
    """
    with open(path, "rb") as fh:
        head = fh.read(head_bytes).decode("utf-8", errors="replace")
    match = _BOUNDS.search(head)
    if match is None:
        return None
    attrs = dict(_BOUND_ATTR.findall(match.group(1)))
    try:
        values = tuple(float(attrs[k]) for k in ("minlon", "minlat", "maxlon", "maxlat"))
    except (KeyError, ValueError):
        return None
    minlon, minlat, maxlon, maxlat = values
    if not np.isfinite(values).all() or maxlon <= minlon or maxlat <= minlat:
        return None
    return minlon, minlat, maxlon, maxlat


def _bounds_polygon(bounds: tuple[float, float, float, float], crs: str) -> shapely.Geometry:
    """A lon/lat box as one polygon in ``crs`` (edges densified: a box maps to a curved quad)."""
    box = shapely.segmentize(shapely.box(*bounds), max_segment_length=0.001)
    return gpd.GeoSeries([box], crs="EPSG:4326").to_crs(crs).iloc[0]


def _hull(frame: gpd.GeoDataFrame) -> shapely.Geometry | None:
    """Convex hull of all features (target CRS), or None without a feature with an area."""
    if frame.empty:
        return None
    hull = shapely.convex_hull(shapely.union_all(frame.geometry.values))
    return hull if shapely.area(hull) > 0 else None


def extent_sidecar(path: Path) -> Path:
    """Where the declared building extent of an OSM file lies: ``<name>.extent.geojson``
    beside it (polygons, any CRS; absent = the ``<bounds>`` or the hull)."""
    return path.with_name(path.name + ".extent.geojson")


def read_osm(path: Path, crs: str) -> OsmLayers:
    """Read OSM buildings, highways and water from a local file.

    A layer with no ``building`` tag at all is read as a building layer (every polygon not
    tagged as water is a building; see :func:`_classify_osm`). The extent of the source is the
    ``.osm`` ``<bounds>`` when the file has one, else the convex hull of its features, unless
    an :func:`extent_sidecar` declares it.

    Args:
        path: ``.osm`` / ``.osm.pbf`` (read with GDAL's OSM driver) or ``.gpkg`` / ``.geojson``
            with OSM tag columns, or a plain polygon layer of building footprints.
        crs: Target CRS.

    Raises:
        SourceError: If the file is missing or unreadable, or holds coordinates its CRS cannot
            have.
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
        frame = to_target_crs(frame, path, "OSM features", crs)
    elif name.endswith((".gpkg", ".geojson", ".json")):
        frame = read_vector(path, crs, "OSM features")
    else:
        raise SourceError(f"{path}: unsupported OSM format (use .osm, .osm.pbf, .gpkg, .geojson)")
    layers = _classify_osm(frame, crs)
    bounds = osm_xml_bounds(path) if name.endswith(".osm") else None
    sidecar = extent_sidecar(path)
    if sidecar.exists():
        declared = read_vector(sidecar, crs, "OSM building extent")
        union = shapely.union_all(declared.geometry.values) if len(declared) else None
        layers.extent = union if union is not None and shapely.area(union) > 0 else None
        layers.extent_kind = "declared"
    elif bounds is not None:
        layers.extent, layers.extent_kind = _bounds_polygon(bounds, crs), "bounds"
    else:
        layers.extent, layers.extent_kind = _hull(frame), "hull"
    return layers


def load_sources(
    ems_paths: list[Path], osm_path: Path | None, dem_paths: list[Path], crs: str
) -> Sources:
    """Read every source of a scenario.

    Missing optional sources become warnings: a layer the OSM source lacks (all of them without
    one, or with a valid but empty file) comes from the EMS products (roads from
    ``transportationL`` geometry, water from ``hydrographyA/L``); without buildings from OSM the
    infra layer has no buildings and every damage point becomes a fixed square target; without a
    DEM the terrain layer stays 0. :meth:`Sources.layer_sources` says which source gave which.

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
        notes.append("no OSM source: no buildings in the infra layer, roads/water from EMS "
                     "layers, fixed-size damage footprints")
    else:
        osm = read_osm(Path(osm_path), crs)
        for layer in ("buildings", "roads", "water"):
            if not len(getattr(osm, layer)):
                fallback = "none" if layer == "buildings" else "the EMS layers"
                notes.append(f"{osm_path}: OSM source holds no {layer}; {layer} from {fallback}")
    for path in dem_paths:
        if not Path(path).exists():
            raise SourceError(f"{path}: DEM file not found")
    if not dem_paths:
        notes.append("no DEM: the terrain layer is 0 everywhere")
    for note in notes:
        logger.warning(note)
    return Sources(ems=ems, osm=osm, dem_paths=[Path(p) for p in dem_paths], warnings=notes)
