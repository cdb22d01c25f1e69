"""The whole synthetic scene in memory: AOI, terrain, roads, buildings, flood and damage.

:func:`build_scene` draws every part in a fixed order, each concern from its own random
stream, so the scene depends on the seed and the config alone. :func:`build_world` lays many
such scenes, each with a style of its own (:mod:`.style`), on a grid inside one AOI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from rasterio.transform import Affine
from shapely.geometry import Polygon, box

from floodrl.config import SyntheticData, SyntheticRealism, SyntheticWorld
from floodrl.geo.synthetic.flood import (
    FLOOD_RES_M,
    damage_points,
    flood_corridor,
    flood_grid,
    flood_polygons,
)
from floodrl.geo.synthetic.geometry import Arr, Box, Line, Noise, inside, parts, smoothstep
from floodrl.geo.synthetic.settlements import (
    Buildings,
    Road,
    farms,
    filter_buildings,
    forest_tracks,
    valley_roads,
    villages,
)
from floodrl.geo.synthetic.style import VALLEY_STYLE, SceneStyle, draw_style
from floodrl.geo.synthetic.terrain import Terrain, valley_terrain

ORIGIN_E = 355_000.0  # south-west corner of the AOI's bounding box, metres (near the real Ahr)
ORIGIN_N = 5_590_000.0
GEN_MARGIN_M = 500.0  # features are generated this far beyond the AOI's bounding box
DEM_MARGIN_M = 600.0  # the DEM covers the AOI box plus this; the noise fields cover the DEM
OSM_MARGIN_M = 300.0  # the OSM extract covers the AOI box plus this, like a bbox query
WORLD_AOI_INSET_M = 1.0  # the world's AOI lies this far inside its whole-km outer edges
WORLD_FLOOD_MARGIN_M = 300.0  # a world scene's flood is computed this far beyond its box


@dataclass
class Scene:
    """The generated valley, in metres (EPSG:25832)."""

    aoi: Polygon
    aoi_box: Box
    region: Box  # the AOI box plus GEN_MARGIN_M
    terrain: Terrain
    roads: list[Road]
    streams: list[Line]
    buildings: Buildings
    in_osm: Arr  # bool per building
    points: Arr  # (P, 2) EMS damage points, metres
    point_building: Arr  # building index of each point
    point_grade: Arr  # 1..3
    point_src: Arr  # EMS or_src_id
    flood: list[tuple[Polygon, str]]
    flood_grid: tuple[Arr, Affine]  # class raster (0 dry, 1 flooded area, 2 trace) + transform
    depth: Arr  # flood depth at each building's centre, metres (0 where dry)
    bank: Arr  # distance of each building's centre from the river bank, metres
    osm_clip: Box  # the part of the OSM extract this scene's features fill, metres
    style: SceneStyle = VALLEY_STYLE


@dataclass
class World:
    """Scenes side by side in one AOI (a single scene for the default valley).

    Attributes:
        aoi: The assessed area (one polygon), metres.
        aoi_box: Its bounding box, metres.
        scenes: The scenes, row by row from the north-west; their ``osm_clip`` boxes tile the
            OSM extract without overlap.
        known_area: Where the OSM building layer is known (complete or partial blocks), metres;
            None = everywhere (no declared extent is written).
        dem_void: The box without DEM, metres, or None.
    """

    aoi: Polygon
    aoi_box: Box
    scenes: list[Scene]
    known_area: shapely.Geometry | None = None
    dem_void: Box | None = None


def aoi_polygon(rng: np.random.Generator, width: float, height: float) -> Polygon:
    """A mostly rectangular AOI of ``width`` × ``height`` metres from the origin: edges
    jittered inward, one or two corners cut off."""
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


def build_scene(config: SyntheticData, seed: int) -> Scene:
    """Generate the whole scene in memory, in metres (EPSG:25832).

    Each concern (valley, noise, villages, farms, damage, points, tracks, flood patches) draws
    from its own child of one ``SeedSequence``, so the scene depends on the seed alone. The
    valley stream is shared by the AOI, the terrain and the valley roads, in that order.

    Args:
        config: AOI size (km), village and farm counts and the flood level (metres above the
            river channel).
        seed: Non-negative integer seed.
    """
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(
        [int(seed), 0x5E17_A4D2]).spawn(9)]
    width, height = config.width_km * 1000.0, config.height_km * 1000.0
    aoi_box = (ORIGIN_E, ORIGIN_N, ORIGIN_E + width, ORIGIN_N + height)
    aoi = aoi_polygon(rngs[0], width, height)
    style = SceneStyle(flood_height_m=config.flood_height_m)
    if config.realism.damage_field_sd > 0:
        # As on the real event (SN8 window): about a quarter of the buildings touch the flood
        # (the main road at the foot of the slope, villages climbing it), about 70 % of those
        # are damaged and about 10 % of dry ones, those near the flood's edge.
        style = SceneStyle(flood_height_m=config.flood_height_m, road_offset=0.97,
                           p_wet=0.85, p_near=0.35, near_m=0.0, near_decay_m=50.0)
    osm_clip = (aoi_box[0] - OSM_MARGIN_M, aoi_box[1] - OSM_MARGIN_M,
                aoi_box[2] + OSM_MARGIN_M, aoi_box[3] + OSM_MARGIN_M)
    n_tracks = max(1, int(round(config.width_km * config.height_km / 5.0)))
    return _populate(rngs[:8], aoi, aoi_box, style, config.n_villages, config.n_farms, n_tracks,
                     osm_clip, realism=config.realism, real_rng=rngs[8])


def _populate(rngs: list[np.random.Generator], aoi: Polygon, aoi_box: Box, style: SceneStyle,
              n_villages: int, n_farms: int, n_tracks: int, osm_clip: Box,
              spare_rng: np.random.Generator | None = None, own_box: bool = False,
              realism: SyntheticRealism | None = None,
              real_rng: np.random.Generator | None = None) -> Scene:
    """Terrain, roads, buildings, flood and damage of one scene over ``aoi_box``.

    Args:
        rngs: The scene's eight streams (valley, noise, villages, farms, damage, points,
            tracks, flood patches); the valley stream may have drawn the AOI already.
        aoi: The scene's part of the assessed area, metres.
        aoi_box: Its bounding box, metres.
        style: The scene's knobs.
        n_villages: Villages to place.
        n_farms: Farmsteads to place.
        n_tracks: Forest tracks to draw.
        osm_clip: The box of the OSM extract this scene fills, metres.
        spare_rng: Draws the field that spares stretches of the valley (world scenes only).
        own_box: Keep only buildings whose centre lies inside ``osm_clip`` (world scenes,
            whose neighbours fill the boxes beside it).
        realism: The hidden damage field and the velocity proxy (None: neither).
        real_rng: Draws the hidden damage field (with ``realism``).
    """
    r_geo, r_noise, r_vil, r_farm, r_dmg, r_pts, r_tracks, r_flood = rngs
    width, height = aoi_box[2] - aoi_box[0], aoi_box[3] - aoi_box[1]
    region = (aoi_box[0] - GEN_MARGIN_M, aoi_box[1] - GEN_MARGIN_M,
              aoi_box[2] + GEN_MARGIN_M, aoi_box[3] + GEN_MARGIN_M)
    centre = np.array([(aoi_box[0] + aoi_box[2]) / 2, (aoi_box[1] + aoi_box[3]) / 2])
    radius = 0.5 * math.hypot(width, height) + DEM_MARGIN_M + 3000.0
    terrain = valley_terrain(r_geo, r_noise, aoi_box, region, centre, radius, style)
    streams = terrain.streams()
    network = valley_roads(r_geo, terrain, style)
    roads = network.roads

    # Villages: most on the main road in the valley floor, the rest up the side-valley roads.
    village = villages(r_vil, n_villages, aoi_box, region, terrain, network, style)
    forest_tracks(r_tracks, n_tracks, roads, terrain.axis, aoi_box, centre)
    # Farms: scattered near roads and tracks, away from river and villages, each with a track.
    farm = farms(r_farm, n_farms, aoi_box, terrain.river, roads, village,
                 style.farm_margin_m)
    buildings = filter_buildings(Buildings.concat([village, farm]), roads, terrain.river,
                                 terrain.river_hw, streams, region)
    if own_box:
        # A building belongs to the scene its centre lies in (it may reach over the edge).
        buildings = buildings.take(np.flatnonzero(
            inside(np.stack([buildings.cx, buildings.cy], axis=1), osm_clip)))

    # Flood extent from HAND, connected to the river, split into standing water and traces.
    fh = style.flood_height_m
    corridor = flood_corridor(terrain, fh)
    patches = Noise(r_flood, centre, radius, [(300.0, 0.8), (120.0, 0.6)])
    if style.flooded and own_box:
        # A world scene floods a wider box and keeps its own part, so water that reaches the
        # scene over its edge (its channel just outside) is not lost at the scene's edge.
        m = WORLD_FLOOD_MARGIN_M
        wide = (aoi_box[0] - m, aoi_box[1] - m, aoi_box[2] + m, aoi_box[3] + m)
        classes, _, hand_grid = flood_grid(terrain, wide, fh, corridor, patches,
                                           style.trib_flood_m)
        k = int(round(m / FLOOD_RES_M))
        classes, hand_grid = classes[k:-k, k:-k], hand_grid[k:-k, k:-k]
        transform = Affine(FLOOD_RES_M, 0.0, aoi_box[0], 0.0, -FLOOD_RES_M, aoi_box[3])
        flood = flood_polygons(classes, transform, aoi)
    elif style.flooded:
        classes, transform, hand_grid = flood_grid(terrain, aoi_box, fh, corridor, patches,
                                                   style.trib_flood_m)
        flood = flood_polygons(classes, transform, aoi)
    else:
        classes, transform, hand_grid = _dry_grid(aoi_box)
        flood = []

    spare = None
    if spare_rng is not None:
        field = Noise(spare_rng, centre, radius, [(style.cluster_m, 0.8),
                                                  (style.cluster_m / 2.5, 0.6)])
        xy = np.stack([buildings.cx, buildings.cy], axis=1)
        spare = smoothstep(0.5 + 0.5 * np.tanh(style.cluster_gain * field(xy)
                                               + style.cluster_bias))
    hidden = velocity = None
    velocity_w = 0.0
    if realism is not None and real_rng is not None:
        xy = np.stack([buildings.cx, buildings.cy], axis=1)
        if realism.damage_field_sd > 0:
            lam = realism.damage_field_m
            hidden = realism.damage_field_sd * Noise(real_rng, centre, radius,
                                                     [(lam, 0.85), (lam / 2.5, 0.53)])(xy)
        if realism.velocity_w > 0:
            velocity = velocity_proxy(terrain, xy, style.bank_m, terrain.river_hw,
                                      terrain.river)
            velocity_w = realism.velocity_w
    depth, bank, in_osm, bi, pts, grade, src = damage_points(
        r_dmg, r_pts, buildings, classes, hand_grid, aoi_box, aoi, fh, terrain.river,
        terrain.river_hw, style, spare, streams if style.trib_flood_m > 0 else None,
        hidden, velocity, velocity_w)
    return Scene(aoi=aoi, aoi_box=aoi_box, region=region, terrain=terrain, roads=roads,
                 streams=streams, buildings=buildings, in_osm=in_osm, points=pts,
                 point_building=bi, point_grade=grade, point_src=src, flood=flood,
                 flood_grid=(classes, transform), depth=depth, bank=bank, osm_clip=osm_clip,
                 style=style)


def velocity_proxy(terrain: Terrain, xy: Arr, bank_m: float, river_hw: Arr, river: Line
                   ) -> Arr:
    """A flow-velocity proxy at ``(N, 2)`` points, about 1 on average: faster near the channel
    (``0.5 + exp(-bank distance / bank_m)``) and where the valley floor narrows (the floor's
    median half width over the local one, within [0.5, 2])."""
    _, ia = terrain.axis.tree.query(xy)
    constriction = np.clip(np.median(terrain.floor_hw) / terrain.floor_hw[ia], 0.5, 2.0)
    dr, ir = river.tree.query(xy)
    bank = np.maximum(dr - river_hw[ir], 0.0)
    return constriction * (0.5 + np.exp(-bank / bank_m)) / 1.1


def building_availability(world: World, realism: SyntheticRealism, rng: np.random.Generator
                          ) -> World:
    """Draw the OSM building layer per block: complete, partial or none.

    Blocks of ``realism.building_block_km`` tile the AOI box from its south-west corner. A
    partial block keeps each building with probability ``realism.partial_keep``; a block with
    none drops every building and lies outside ``known_area``. Scenes' ``in_osm`` are updated
    in place (the damage points stay: without a footprint they become fixed squares, as on the
    real AOI15 without OSM).

    Returns:
        ``world`` with ``known_area`` set (None when every block is complete).
    """
    x0, y0, x1, y1 = world.aoi_box
    size = realism.building_block_km * 1000.0
    nx, ny = max(1, math.ceil((x1 - x0) / size)), max(1, math.ceil((y1 - y0) / size))
    u = rng.random((ny, nx))
    keep_u = realism.buildings_complete
    part_u = keep_u + realism.buildings_partial
    state = np.where(u < keep_u, 2, np.where(u < part_u, 1, 0))  # 2 complete, 1 partial, 0 none
    if (state == 2).all():
        return world
    known = [box(x0 + i * size - OSM_MARGIN_M * (i == 0), y0 + j * size - OSM_MARGIN_M * (j == 0),
                 x0 + (i + 1) * size + OSM_MARGIN_M * (i == nx - 1),
                 y0 + (j + 1) * size + OSM_MARGIN_M * (j == ny - 1))
             for j in range(ny) for i in range(nx) if state[j, i] > 0]
    for scene in world.scenes:
        b = scene.buildings
        i = np.clip(((b.cx - x0) // size).astype(np.int64), 0, nx - 1)
        j = np.clip(((b.cy - y0) // size).astype(np.int64), 0, ny - 1)
        where = state[j, i]
        drawn = rng.random(len(b)) < realism.partial_keep
        scene.in_osm = scene.in_osm & ((where == 2) | ((where == 1) & drawn))
    world.known_area = shapely.union_all(known) if known else shapely.Polygon()
    return world


def dem_void(world: World, realism: SyntheticRealism, rng: np.random.Generator) -> World:
    """Set ``world.dem_void``: a band of ``realism.dem_void_share`` of the AOI box's width along
    its west or east edge (drawn), reaching beyond the DEM's margin."""
    if realism.dem_void_share <= 0:
        return world
    x0, y0, x1, y1 = world.aoi_box
    width = realism.dem_void_share * (x1 - x0)
    far = DEM_MARGIN_M + 1000.0
    west = bool(rng.random() < 0.5)
    world.dem_void = ((x0 - far, y0 - far, x0 + width, y1 + far) if west
                      else (x1 - width, y0 - far, x1 + far, y1 + far))
    return world


def _dry_grid(aoi_box: Box) -> tuple[Arr, Affine, Arr]:
    """The flood grid of a scene without flood: all dry, HAND ``inf``."""
    x0, y0, x1, y1 = aoi_box
    nx, ny = int(math.ceil((x1 - x0) / FLOOD_RES_M)), int(math.ceil((y1 - y0) / FLOOD_RES_M))
    return (np.zeros((ny, nx), dtype=np.uint8), Affine(FLOOD_RES_M, 0.0, x0, 0.0, -FLOOD_RES_M, y1),
            np.full((ny, nx), np.inf))


def world_boxes(world: SyntheticWorld) -> list[Box]:
    """The scenes' boxes, row by row from the north-west, metres; the world's south-west
    corner is at the origin."""
    size = world.scene_km * 1000.0
    top = ORIGIN_N + world.n_rows * size
    return [(ORIGIN_E + (k % world.n_columns) * size, top - (k // world.n_columns + 1) * size,
             ORIGIN_E + (k % world.n_columns + 1) * size, top - (k // world.n_columns) * size)
            for k in range(world.n_scenes)]


def build_world(config: SyntheticData, seed: int) -> World:
    """The default single valley, or a world of ``config.world.n_scenes`` distinct scenes.

    World scenes each draw their style, village and farm counts and contents from a child of
    one ``SeedSequence``, so scene ``k`` depends on the seed and ``k`` alone (and on its place
    in the grid). Their features are clipped to their own box (the world's outer edges extend
    the OSM extract by :data:`OSM_MARGIN_M`, as for the single valley).

    Args:
        config: The ``data.synthetic`` section.
        seed: Non-negative integer seed.
    """
    if config.world.n_scenes == 1:
        scene = build_scene(config, seed)
        return _observed(World(aoi=scene.aoi, aoi_box=scene.aoi_box, scenes=[scene]), config,
                         seed)
    world = config.world
    boxes = world_boxes(world)
    aoi = shapely.union_all([box(*b) for b in boxes]).buffer(-WORLD_AOI_INSET_M,
                                                             join_style="mitre")
    aoi = max(parts(aoi, Polygon), key=lambda g: g.area)  # a grid of boxes is one polygon
    x0 = min(b[0] for b in boxes)
    y0 = min(b[1] for b in boxes)
    x1 = max(b[2] for b in boxes)
    y1 = max(b[3] for b in boxes)
    scenes = []
    children = np.random.SeedSequence([int(seed), 0x30B1_D5CE]).spawn(world.n_scenes)
    area = world.scene_km ** 2
    for child, scene_box in zip(children, boxes, strict=True):
        streams = [np.random.default_rng(s) for s in child.spawn(11)]
        r_style, r_spare, r_real = streams[8], streams[9], streams[10]
        style = draw_style(r_style, world)
        n_villages = int(r_style.poisson(world.villages_per_km2 * area))
        n_farms = int(r_style.poisson(world.farms_per_km2 * area))
        # The OSM extract reaches OSM_MARGIN_M beyond the world's outer edges only.
        clip = (scene_box[0] - (OSM_MARGIN_M if scene_box[0] <= x0 else 0.0),
                scene_box[1] - (OSM_MARGIN_M if scene_box[1] <= y0 else 0.0),
                scene_box[2] + (OSM_MARGIN_M if scene_box[2] >= x1 else 0.0),
                scene_box[3] + (OSM_MARGIN_M if scene_box[3] >= y1 else 0.0))
        part = aoi.intersection(box(*scene_box))
        part = part if isinstance(part, Polygon) else box(*scene_box).buffer(-WORLD_AOI_INSET_M)
        scenes.append(_populate(streams[:8], part, scene_box, style, n_villages, n_farms,
                                max(1, int(round(area / 5.0))), clip, r_spare, own_box=True,
                                realism=config.realism, real_rng=r_real))
    return _observed(World(aoi=aoi, aoi_box=(x0, y0, x1, y1), scenes=scenes), config, seed)


def _observed(world: World, config: SyntheticData, seed: int) -> World:
    """The world as a responder's sources show it: building availability and the DEM void,
    from a stream of their own."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0B5E_4EED]))
    world = building_availability(world, config.realism, rng)
    return dem_void(world, config.realism, rng)
