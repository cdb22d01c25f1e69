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

With ``data.synthetic.world.n_scenes > 1`` the same files hold a *world*: that many square
scenes of ``world.scene_km`` km on a grid inside one AOI (whole-km, tile-aligned edges), each
with its own valley (orientation, floor width, meanders, side valleys that may flood), towns on
one or both banks, farms, roads, flood level and damage pattern (a style drawn per scene, see
:mod:`.style`; some scenes stay dry). The default (``n_scenes: 1``) is the single valley, byte
for byte as before.

Like real EMS data, only damaged buildings inside the AOI get a ``builtUpP`` point; most points
lie inside their building's footprint, about 5 % a few metres beside it and about 3 % belong to
buildings missing from the OSM file, so the fusion's nearest-building and fallback paths run
too. On the default 8 km × 6 km config a few tiles hold over 2,000 damaged 2 m pixels while
most hold none. Everything is vectorised (KD-trees, B-spline noise, raster polygonisation): a
200 km² AOI takes seconds.

Modules: :mod:`.geometry` (centre lines, noise), :mod:`.style` (what differs between scenes),
:mod:`.terrain` (valley, river, side valleys), :mod:`.settlements` (roads, villages, farms),
:mod:`.flood` (extent, damage), :mod:`.scene` (draws them in order from the seed; the world's
grid of scenes), :mod:`.writers` (GeoJSON, OSM XML, GeoTIFF).

Usage (the ``fetch`` stage writes into ``data/raw/current/synthetic``)::

    paths = write_synthetic_scenario(raw_dir / "synthetic", params.data.synthetic,
                                     params.data.seed)
    paths.ems_dir, paths.osm, paths.dem
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from floodrl.config import SyntheticData
from floodrl.geo.synthetic.geometry import UTM_CRS
from floodrl.geo.synthetic.scene import build_world
from floodrl.geo.synthetic.writers import EMS_PRODUCT, to_lonlat, write_dem, write_ems, write_osm

__all__ = ["SyntheticPaths", "write_synthetic_scenario", "EMS_PRODUCT", "UTM_CRS"]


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


def write_synthetic_scenario(out_dir: Path, config: SyntheticData, seed: int) -> SyntheticPaths:
    """Generate the synthetic valley (or world) and write it in the raw sources' formats.

    Same ``seed`` and ``config`` give byte-identical files. Each file is written to a
    temporary name and renamed, so a crash leaves no half-written file. ``config`` and ``seed``
    are trusted as validated by :mod:`floodrl.config`.

    Args:
        out_dir: Folder to write into (created if missing); gets ``ems/``, ``osm/``, ``dem/``.
        config: AOI size (km), village and farm counts and the flood level (metres above the
            river channel), or the world of scenes (``config.world``).
        seed: Non-negative integer seed.

    Returns:
        The paths of the EMS folder, the OSM XML file and the DEM GeoTIFF.
    """
    out_dir = Path(out_dir)
    world = build_world(config, int(seed))
    tr = to_lonlat()
    paths = SyntheticPaths(ems_dir=out_dir / "ems", osm=out_dir / "osm" / "synthetic.osm",
                           dem=out_dir / "dem" / "synthetic_dem.tif")
    # The road damage grades draw from a stream of their own, apart from the scene's.
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE35]))
    write_ems(world, paths.ems_dir, rng, tr)
    write_osm(world, paths.osm, tr)
    write_dem(world, paths.dem, tr, config.realism,
              np.random.default_rng(np.random.SeedSequence([int(seed), 0xD3E0])))
    return paths
