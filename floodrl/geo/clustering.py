"""Does damage cluster between buildings beyond what the flood explains?

The statistic of ``../shared/data/SOURCES.md`` ("What predicts the real damage, how it
clusters..."), computed the same way for a synthetic world and for the real SN8 window:

* Per building: *damaged* when a graded damage point lies within :data:`NEAR_POINT_M` (10 m) of
  its footprint; *flooded* when the footprint touches the flood extent; its signed distance to
  the flood edge (centroid to the extent's boundary, negative for flooded buildings).
* ``r_R``: the share of damaged buildings among the *other* buildings whose centroid lies within
  R metres of the building's centroid (buildings with no such neighbour are left out).
* ``S_R`` = mean ``r_R`` of the damaged buildings − mean ``r_R`` of the undamaged ones.
* The null permutes the damage labels within strata (flooded × signed-distance bins at
  :data:`STRATUM_EDGES_M`), so it keeps how damage depends on the flood and the distance to its
  edge and breaks only the neighbourhood structure beyond that. The report gives the excess of
  the observed ``S_R`` over the null mean and its z score.

Positive excess at small R means damage clusters at the scale of a street or a block more than
the flood explains (the real event: +0.196 at 50 m, z +12.6); a world whose damage is drawn
independently from building to building given the flood shows none.

The neighbours are found once per radius (a k-d tree) as a sparse matrix, and all permutations
are scored at once as sparse matrix–matrix products, so hundreds of permutations over tens of
thousands of buildings take seconds.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy import sparse
from scipy.spatial import cKDTree

RADII_M = (50.0, 100.0, 200.0, 400.0)
NEAR_POINT_M = 10.0  # a point this close to a footprint (m) damages the building
STRATUM_EDGES_M = (-60.0, -20.0, 0.0, 20.0, 60.0, 150.0)  # signed distance to the flood edge
N_PERMUTATIONS = 300
_CHUNK = 64  # permutations scored per sparse product (bounds memory at n_buildings × 64)


@dataclass(frozen=True)
class BuildingLabels:
    """What the clustering statistic needs of each building.

    Attributes:
        xy: ``(n, 2)`` footprint centroids, metres (metric CRS).
        damaged: ``(n,)`` a graded point lies within the rule's distance of the footprint.
        flooded: ``(n,)`` the footprint touches the flood extent.
        edge_distance_m: ``(n,)`` distance of the centroid to the flood extent's boundary, m,
            negative for flooded buildings; ``+inf`` for every building without a flood.
    """

    xy: NDArray[np.float64]
    damaged: NDArray[np.bool_]
    flooded: NDArray[np.bool_]
    edge_distance_m: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.damaged)


@dataclass(frozen=True)
class RadiusExcess:
    """``S_R`` at one radius against its stratified-permutation null.

    Attributes:
        radius_m: R, metres.
        observed: ``S_R`` of the real labels (difference of two shares, in [-1, 1]).
        null_mean: Mean ``S_R`` over the permutations.
        null_sd: Standard deviation of the null (population, ``ddof=0``).
        null_low: 2.5 % quantile of the null.
        null_high: 97.5 % quantile of the null.
        excess: ``observed - null_mean``.
        z: ``excess / null_sd`` (NaN where the null does not vary, e.g. when every building
            neighbours every other).
        n_scored: Buildings with at least one neighbour within R (those the means run over).
    """

    radius_m: float
    observed: float
    null_mean: float
    null_sd: float
    null_low: float
    null_high: float
    excess: float
    z: float
    n_scored: int


@dataclass(frozen=True)
class ClusteringStats:
    """The clustering statistic over a set of buildings, with the labels' summary.

    Attributes:
        n_buildings: Buildings considered.
        n_damaged: Of them damaged (a point within ``near_m``).
        n_flooded: Of them touching the flood extent.
        damage_rate_flooded: Share of the flooded buildings that are damaged (NaN without any).
        damage_rate_dry: Share of the other buildings that are damaged (NaN without any).
        near_m: The damage rule's distance, metres.
        n_permutations: Permutations of the null.
        seed: Seed of the permutations.
        radii: One :class:`RadiusExcess` per radius.
    """

    n_buildings: int
    n_damaged: int
    n_flooded: int
    damage_rate_flooded: float
    damage_rate_dry: float
    near_m: float
    n_permutations: int
    seed: int
    radii: list[RadiusExcess]

    def as_dict(self) -> dict[str, Any]:
        """Plain mapping for JSON (NaN stays NaN; write with ``nan_as_null``)."""
        return asdict(self)


def building_labels(buildings: Iterable[shapely.Geometry], points: Iterable[shapely.Geometry],
                    flood: Iterable[shapely.Geometry], near_m: float = NEAR_POINT_M
                    ) -> BuildingLabels:
    """Label building footprints damaged / flooded and measure their distance to the flood edge.

    Args:
        buildings: Footprint polygons, metric CRS.
        points: Graded damage points, same CRS.
        flood: Flood-extent polygons, same CRS (may be empty: no building is flooded).
        near_m: A point at most this far from a footprint (m) makes it damaged.
    """
    footprints = np.asarray(list(buildings), dtype=object)
    values = np.asarray(list(points), dtype=object)
    n = len(footprints)
    damaged = np.zeros(n, dtype=bool)
    if n and len(values):
        _, hit = shapely.STRtree(footprints).query(values, predicate="dwithin", distance=near_m)
        damaged[hit] = True
    polygons = np.asarray(list(flood), dtype=object)
    polygons = polygons[~shapely.is_missing(polygons)] if len(polygons) else polygons
    extent = (shapely.union_all(shapely.make_valid(polygons)) if len(polygons)
              else shapely.Polygon())
    centroids = shapely.centroid(footprints) if n else np.zeros(0, dtype=object)
    xy = shapely.get_coordinates(centroids).reshape(n, 2).astype(np.float64)
    if extent.is_empty or n == 0:
        flooded = np.zeros(n, dtype=bool)
        distance = np.full(n, np.inf)
    else:
        shapely.prepare(extent)
        flooded = shapely.intersects(extent, footprints)
        distance = _edge_distance(centroids, shapely.boundary(extent))
        distance = np.where(flooded, -distance, distance)
    return BuildingLabels(xy=xy, damaged=damaged, flooded=flooded, edge_distance_m=distance)


def _edge_distance(centroids: NDArray[np.object_], edge: shapely.Geometry) -> NDArray[np.float64]:
    """Distance of each centroid to ``edge`` (lines), m; ``+inf`` for an empty centroid.

    The edge is cut into short pieces so that a tree finds the nearest stretch of it (the
    distance to a whole, long ring would walk every vertex for every building).
    """
    pieces = _split_lines(shapely.get_parts(edge), 32)
    out = np.full(len(centroids), np.inf)
    if len(pieces) == 0:
        return out
    index, dist = shapely.STRtree(pieces).query_nearest(centroids, return_distance=True,
                                                        all_matches=False)
    out[index[0]] = dist
    return out


def _split_lines(lines: NDArray[np.object_], max_vertices: int) -> NDArray[np.object_]:
    """``lines`` as line strings of at most ``max_vertices`` vertices each (sharing ends)."""
    out: list[shapely.Geometry] = []
    for line in lines:
        coords = shapely.get_coordinates(line)
        if len(coords) < 2:
            continue
        step = max_vertices - 1
        for start in range(0, len(coords) - 1, step):
            out.append(shapely.LineString(coords[start:start + step + 1]))
    return np.asarray(out, dtype=object)


def strata(flooded: NDArray[np.bool_], edge_distance_m: NDArray[np.float64],
           edges_m: Sequence[float] = STRATUM_EDGES_M) -> NDArray[np.int64]:
    """Stratum of each building: ``10 × flooded + bin`` of its signed edge distance.

    Bins are ``np.digitize`` of ``edge_distance_m`` (m) on ``edges_m``: bin ``i`` holds
    ``edges_m[i-1] <= d < edges_m[i]`` (0 below the first edge, ``len(edges_m)`` from the last).
    """
    bins = np.digitize(np.asarray(edge_distance_m, dtype=np.float64), np.asarray(edges_m))
    return np.asarray(flooded, dtype=np.int64) * 10 + bins.astype(np.int64)


def neighbour_matrix(xy: NDArray[np.float64], radius_m: float) -> sparse.csr_matrix:
    """``(n, n)`` 0/1 matrix of the pairs of distinct points at most ``radius_m`` apart.

    Points at the same place are neighbours of each other; a point is never its own.
    """
    n = len(xy)
    if n < 2:
        return sparse.csr_matrix((n, n), dtype=np.float64)
    pairs = cKDTree(xy).query_pairs(radius_m, output_type="ndarray")
    rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
    return sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))


def neighbour_statistic(adjacency: sparse.csr_matrix, labels: NDArray[np.bool_]
                        ) -> NDArray[np.float64]:
    """``S_R`` of one or many labelings: mean neighbour damage rate, damaged − undamaged.

    Args:
        adjacency: :func:`neighbour_matrix` at R.
        labels: ``(n,)`` or ``(n, k)`` damage labels (one labeling per column).

    Returns:
        ``()`` or ``(k,)`` statistic; NaN where no scored building is damaged or none is not.
    """
    lab = np.asarray(labels, dtype=np.float64)
    single = lab.ndim == 1
    lab = lab[:, None] if single else lab
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    ok = degree > 0
    rate = (adjacency @ lab)[ok] / degree[ok, None]
    hit = lab[ok]
    n_hit = hit.sum(axis=0)
    n_miss = ok.sum() - n_hit
    with np.errstate(invalid="ignore", divide="ignore"):
        value = (rate * hit).sum(axis=0) / n_hit - (rate * (1.0 - hit)).sum(axis=0) / n_miss
    value = np.where((n_hit > 0) & (n_miss > 0), value, np.nan)
    return value[0] if single else value


def permuted_labels(labels: NDArray[np.bool_], stratum: NDArray[np.int64], n: int,
                    rng: np.random.Generator) -> NDArray[np.bool_]:
    """``(len(labels), n)`` labelings, each ``labels`` permuted within every stratum.

    Each permutation draws ``rng.permutation`` of each stratum's labels in the order of
    ``np.unique(stratum)`` (as ``../shared/tools/real_damage_stats.py`` does), so the count of
    damaged buildings per stratum is kept.
    """
    labels = np.asarray(labels, dtype=bool)
    groups = [np.flatnonzero(stratum == s) for s in np.unique(stratum)]
    out = np.empty((len(labels), n), dtype=bool)
    for k in range(n):
        for idx in groups:
            out[idx, k] = rng.permutation(labels[idx])
    return out


def clustering_stats(labels: BuildingLabels, radii_m: Sequence[float] = RADII_M,
                     n_permutations: int = N_PERMUTATIONS, seed: int = 0,
                     near_m: float = NEAR_POINT_M) -> ClusteringStats:
    """``S_R`` at every radius against the stratified-permutation null.

    Each radius draws its own ``n_permutations`` permutations, in the order of ``radii_m``,
    from one generator seeded with ``seed`` (as ``../shared/tools/real_damage_stats.py`` does,
    so that its figures come out exactly with ``seed=0``).

    Args:
        labels: The buildings (:func:`building_labels`).
        radii_m: The radii R, metres.
        n_permutations: Permutations of the null (at least 2 for a spread).
        seed: Seed of the permutations.
        near_m: The damage rule's distance the labels were made with (m; reported only).

    Raises:
        ValueError: If ``n_permutations`` < 1.
    """
    if n_permutations < 1:
        raise ValueError(f"n_permutations: must be >= 1, got {n_permutations}")
    damaged, flooded = labels.damaged, labels.flooded
    rng = np.random.default_rng(seed)
    stratum = strata(flooded, labels.edge_distance_m)
    results = []
    for radius in radii_m:
        nulls = permuted_labels(damaged, stratum, n_permutations, rng)
        adjacency = neighbour_matrix(labels.xy, float(radius))
        observed = float(neighbour_statistic(adjacency, damaged))
        null = np.concatenate([neighbour_statistic(adjacency, nulls[:, s:s + _CHUNK])
                               for s in range(0, n_permutations, _CHUNK)])
        results.append(_excess(float(radius), observed, null, adjacency))
    nan = float("nan")
    return ClusteringStats(
        n_buildings=len(labels),
        n_damaged=int(damaged.sum()),
        n_flooded=int(flooded.sum()),
        damage_rate_flooded=float(damaged[flooded].mean()) if flooded.any() else nan,
        damage_rate_dry=float(damaged[~flooded].mean()) if (~flooded).any() else nan,
        near_m=float(near_m),
        n_permutations=int(n_permutations),
        seed=int(seed),
        radii=results,
    )


def _excess(radius: float, observed: float, null: NDArray[np.float64],
            adjacency: sparse.csr_matrix) -> RadiusExcess:
    """The observed statistic against its null at one radius."""
    n_scored = int(np.count_nonzero(np.diff(adjacency.indptr)))
    finite = null[np.isfinite(null)]
    if len(finite) == 0 or not np.isfinite(observed):
        nan = float("nan")
        return RadiusExcess(radius, observed, nan, nan, nan, nan, nan, nan, n_scored)
    mean, sd = float(finite.mean()), float(finite.std())
    low, high = (float(q) for q in np.quantile(finite, [0.025, 0.975]))
    # Where every building neighbours every other, no permutation changes S_R: sd is 0 up to
    # rounding, and z is undefined.
    z = (observed - mean) / sd if sd > 1e-12 else float("nan")
    return RadiusExcess(radius, observed, mean, sd, low, high, observed - mean, float(z),
                        n_scored)
