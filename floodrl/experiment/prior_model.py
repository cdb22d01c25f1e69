"""A per-pixel damage prior fitted on what responders have before take-off (for the baselines).

The prior answers "how likely is this 2 m pixel to be a damaged building?" from what is known
before a flight: the infrastructure class, the terrain, the height above the nearest water, the
distances to water, roads and buildings and the local building density, the EMS flood extent
(inside it or not, and the signed distance to its edge: the strongest real predictor, see
``../shared/data/SOURCES.md``) and whether the building layer is known there at all (a pixel
outside the OSM extent without a building is unmapped, not empty). It never looks at the pixel's
position in the tile (that would fit where the generator puts damage, not why), nor at the damage
layer (revealed only by flying). A DEM void (``dem_m`` 0, the stores' "no DEM") gives NaN terrain
features. The label is ``damage >= reward.target_min_grade``, the same targets the discovery rate
counts.

The model is scikit-learn's ``HistGradientBoostingClassifier`` (or a logistic regression) fitted on
a stratified sample of the training tiles' AOI pixels — per tile, infra class and label at most
``samples_per_stratum`` pixels (fewer on many tiles, ``max_samples`` in all), each weighted by
``stratum size / drawn`` so the fit sees the true class balance — and calibrated by isotonic
regression on out-of-fold predictions with the folds grouped by tile. :func:`evaluate_prior`
reports ROC-AUC (all pixels and building pixels only), Brier score and expected calibration error
on other tiles (the validation split).

:meth:`PriorModel.save` writes the fitted estimators with skops (``skops.io``, a zip of JSON and
``.npy`` arrays, not a pickle) and the rest of the model as JSON beside them;
:meth:`PriorModel.load` builds only the types of :data:`TRUSTED_TYPES` and skops' own defaults
(scikit-learn estimators, NumPy arrays, builtins), so a crafted prior file cannot run code.
"""

from __future__ import annotations

import dataclasses
import json
import math
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import skops.io
from numpy.typing import NDArray
from scipy import ndimage
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.impute import SimpleImputer
from sklearn.isotonic import IsotonicRegression
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score
from sklearn.pipeline import Pipeline, make_pipeline
from sklearn.preprocessing import StandardScaler

from floodrl.config import PriorMap, as_dict, from_dict
from floodrl.io import atomic_path
from floodrl.tile import INFRA_BUILDING, INFRA_ROAD, INFRA_WATER, Tile

INFRA_CLASSES = (0, INFRA_BUILDING, INFRA_ROAD, INFRA_WATER)
N_STRATA = 2 * len(INFRA_CLASSES)  # per tile: infra class × damaged or not
# Types a prior file may hold beyond skops' defaults (checked before anything is built): the
# trees of HistGradientBoostingClassifier and the dtype SimpleImputer keeps.
TRUSTED_TYPES = ["sklearn.ensemble._hist_gradient_boosting.predictor.TreePredictor",
                 "numpy.dtype"]
PRIOR_FORMAT = "floodrl-prior/2"  # 2: flood-extent and building-known features


def feature_names(config: PriorMap) -> tuple[str, ...]:
    """Names of the feature columns of :func:`tile_features`, in order."""
    density = tuple(f"building_density_{int(round(r))}m" for r in config.density_radii_m)
    return ("is_background", "is_building", "is_road", "is_water", "dem", "dem_m_local",
            "height_above_water_m", "dist_water_m", "dist_road_m", "dist_building_m",
            *density, "in_flood", "flood_edge_m", "building_known")


# Monotone constraints of the gradient-boosting prior, by feature: damage never falls towards
# and into the flood extent (what holds on every real event, whatever the world taught).
MONOTONE = {"in_flood": 1, "flood_edge_m": -1}
# Feature groups that may interact in the gradient-boosting prior (every group with
# `building_known`); across groups its logit is additive. A world teaches how buildings, the
# flood and the terrain each shift the odds, not one joint rule of them all, which carries to
# an event whose mix of the three the world never drew (a dry building by the flood's edge).
INTERACTION_GROUPS = (
    ("is_background", "is_building", "is_road", "is_water", "dist_building_m",
     "building_density_*"),
    ("in_flood", "flood_edge_m"),
    ("dem", "dem_m_local", "height_above_water_m", "dist_water_m"),
    ("dist_road_m",),
)


@dataclass(frozen=True)
class StaticLayers:
    """What a planner may know of a tile before flying it: the maps a responder holds (terrain,
    infrastructure, the EMS flood extent, where the building layer is known); no damage.

    Attributes:
        tile_id: The tile's id.
        dem: ``(H, W)`` uint8 normalised terrain (0 = AOI minimum, 255 = AOI maximum).
        infra: ``(H, W)`` uint8 infrastructure bands (0, 84 buildings, 168 roads, 255 water).
        resolution_m: Pixel size, metres.
        dem_m: Optional ``(H, W)`` float32 terrain height, metres (0 = no DEM there).
        flood: Optional ``(H, W)`` uint8 EMS flood extent in {0, 1} (None: no flood known).
        known: Optional ``(H, W)`` uint8 building-layer mask in {0, 1} (None: known everywhere).
    """

    tile_id: str
    dem: NDArray[np.uint8]
    infra: NDArray[np.uint8]
    resolution_m: float = 2.0
    dem_m: NDArray[np.float32] | None = field(default=None, repr=False)
    flood: NDArray[np.uint8] | None = field(default=None, repr=False)
    known: NDArray[np.uint8] | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` in pixels."""
        return (int(self.infra.shape[0]), int(self.infra.shape[1]))


def static_layers(tile: Tile) -> StaticLayers:
    """The static layers of ``tile`` (drops damage and aoi)."""
    return StaticLayers(tile_id=tile.tile_id, dem=tile.dem, infra=tile.infra,
                        resolution_m=float(tile.resolution_m), dem_m=tile.dem_m,
                        flood=tile.flood, known=tile.known)


def _distance_m(mask: NDArray[np.bool_], res: float, cap: float) -> NDArray[np.float32]:
    """Distance from every pixel centre to the nearest ``mask`` pixel, metres (NaN without any)."""
    if not mask.any():
        return np.full(mask.shape, np.nan, np.float32)
    dist = ndimage.distance_transform_edt(~mask) * res
    return np.minimum(dist, cap).astype(np.float32)


def tile_features(layers: StaticLayers | Tile, config: PriorMap) -> NDArray[np.float32]:
    """Per-pixel features of one tile, ``(H·W, F)`` float32 in row-major pixel order.

    Columns (:func:`feature_names`): one-hot infra class; ``dem`` (0..255, AOI-normalised);
    ``dem_m_local`` (terrain minus the tile's median, metres; the uint8 DEM stands in where no
    metric DEM exists); ``height_above_water_m`` (terrain minus the terrain at the nearest water
    pixel; NaN on a tile without water); the three terrain columns are NaN in a DEM void
    (``dem_m`` 0); distances to water, roads and buildings in metres, clipped to
    ``cap_distance_m`` (NaN where the tile has none); building density (fraction of building
    pixels) in square windows of half-side ``density_radii_m``; ``in_flood`` (0/1, the EMS flood
    extent); ``flood_edge_m`` (signed distance to the extent's edge, metres: positive outside,
    negative inside, ``cap_distance_m`` on a tile without flood); ``building_known`` (0/1). NaN
    is a value the gradient-boosting model handles natively; the logistic model imputes it.

    Raises:
        ValueError: If the layers differ in shape.
    """
    static = layers if isinstance(layers, StaticLayers) else static_layers(layers)
    infra = np.asarray(static.infra)
    dem = np.asarray(static.dem)
    if infra.shape != dem.shape or infra.ndim != 2:
        raise ValueError(f"tile {static.tile_id}: infra {infra.shape} and dem {dem.shape} "
                         "must be equal 2-D shapes")
    res = float(static.resolution_m)
    cap = float(config.cap_distance_m)
    height = (np.asarray(static.dem_m, np.float64) if static.dem_m is not None
              else dem.astype(np.float64))
    void = (np.asarray(static.dem_m) <= 0.0) if static.dem_m is not None else None
    if void is not None and void.any():
        height = np.where(void, np.nan, height)
    water = infra == INFRA_WATER
    road = infra == INFRA_ROAD
    building = infra == INFRA_BUILDING
    columns: list[NDArray[Any]] = [infra == c for c in INFRA_CLASSES]
    columns.append(np.where(void, np.nan, dem) if void is not None else dem.astype(np.float32))
    median = np.nanmedian(height) if np.isfinite(height).any() else np.nan
    columns.append((height - median).astype(np.float32))
    if water.any():
        _, (rows, cols) = ndimage.distance_transform_edt(~water, return_indices=True)
        columns.append((height - height[rows, cols]).astype(np.float32))
    else:
        columns.append(np.full(infra.shape, np.nan, np.float32))
    columns.extend(_distance_m(m, res, cap) for m in (water, road, building))
    frac = building.astype(np.float32)
    for radius in config.density_radii_m:
        size = max(1, 2 * int(round(radius / res)) + 1)
        columns.append(ndimage.uniform_filter(frac, size=size, mode="constant"))
    flood = (np.asarray(static.flood) > 0 if static.flood is not None
             else np.zeros(infra.shape, bool))
    columns.append(flood)
    columns.append(_signed_edge_m(flood, res, cap))
    columns.append(np.ones(infra.shape, bool) if static.known is None
                   else np.asarray(static.known) > 0)
    return np.stack([np.asarray(c, np.float32).ravel() for c in columns], axis=1)


def _signed_edge_m(mask: NDArray[np.bool_], res: float, cap: float) -> NDArray[np.float32]:
    """Signed distance to the edge of ``mask``, metres: positive outside (to the nearest mask
    pixel), negative inside (to the nearest pixel outside), within ``±cap``; ``cap`` everywhere
    without any mask pixel and ``-cap`` where all of the tile is inside."""
    if not mask.any():
        return np.full(mask.shape, cap, np.float32)
    if mask.all():
        return np.full(mask.shape, -cap, np.float32)
    outside = ndimage.distance_transform_edt(~mask) * res
    inside = ndimage.distance_transform_edt(mask) * res
    return np.clip(np.where(mask, -inside, outside), -cap, cap).astype(np.float32)


def damage_labels(tile: Tile, min_grade: int) -> NDArray[np.bool_]:
    """``(H·W,)`` bool, pixels whose damage grade counts as a target."""
    return (tile.damage >= min_grade).ravel()


def unmapped(layers: StaticLayers) -> StaticLayers:
    """``layers`` as a source without buildings shows them: the building band erased to
    background and the building layer unknown everywhere."""
    infra = np.where(layers.infra == INFRA_BUILDING, 0, layers.infra).astype(np.uint8)
    return dataclasses.replace(layers, infra=infra, known=np.zeros(layers.shape, np.uint8))


def _sample_tile(tile: Tile, config: PriorMap, min_grade: int, rng: np.random.Generator,
                 per_stratum: int, unknown: bool = False
                 ) -> tuple[NDArray[np.float32], NDArray[np.bool_], NDArray[np.float64]]:
    """Stratified weighted sample of one tile's AOI pixels (at most ``per_stratum`` of each
    stratum): features, labels, weights; with ``unknown``, of the tile as :func:`unmapped`
    shows it."""
    static = unmapped(static_layers(tile)) if unknown else static_layers(tile)
    feats = tile_features(static, config)
    labels = damage_labels(tile, min_grade)
    inside = (tile.aoi > 0).ravel()
    infra = static.infra.ravel()
    picks: list[NDArray[np.int64]] = []
    weights: list[NDArray[np.float64]] = []
    for c in INFRA_CLASSES:
        for label in (False, True):
            idx = np.flatnonzero(inside & (infra == c) & (labels == label))
            if idx.size == 0:
                continue
            take = min(idx.size, per_stratum)
            chosen = rng.choice(idx, size=take, replace=False) if take < idx.size else idx
            picks.append(chosen)
            weights.append(np.full(take, idx.size / take))
    if not picks:
        empty = np.zeros(0, np.int64)
        return feats[empty], labels[empty], np.zeros(0)
    index = np.concatenate(picks)
    return feats[index], labels[index], np.concatenate(weights)


def _make_classifier(config: PriorMap, seed: int, columns: Sequence[int] | None = None) -> Any:
    """The classifier of ``config.model``; ``columns`` (indices into :func:`feature_names`) are
    the features it will see, in order, for the monotone constraints of :data:`MONOTONE`."""
    if config.model == "hgb":
        names = feature_names(config)
        used = list(range(len(names)) if columns is None else columns)
        monotone = [MONOTONE.get(names[i], 0) for i in used]
        interaction = _interaction_sets([names[i] for i in used])
        # 63 bins: weighted binning costs per bin and the features need no finer split. No early
        # stopping: on a weighted sample this imbalanced, its held-out loss stops the fit after
        # ~10 trees, long before the flood and building groups are learnt.
        return HistGradientBoostingClassifier(max_iter=config.max_iter, learning_rate=0.1,
                                              early_stopping=False,
                                              max_bins=63, max_leaf_nodes=31,
                                              min_samples_leaf=40,
                                              l2_regularization=1.0, random_state=seed,
                                              monotonic_cst=monotone if any(monotone) else None,
                                              interaction_cst=interaction)
    return make_pipeline(SimpleImputer(strategy="median", keep_empty_features=True),
                         StandardScaler(), LogisticRegression(max_iter=config.max_iter))


def _interaction_sets(names: Sequence[str]) -> list[set[int]]:
    """:data:`INTERACTION_GROUPS` as sets of positions in ``names`` (each with
    ``building_known``); a feature in no group forms a set of its own."""
    def member(name: str, group: Sequence[str]) -> bool:
        return any(name == g or (g.endswith("*") and name.startswith(g[:-1])) for g in group)

    known = [i for i, n in enumerate(names) if n == "building_known"]
    sets = [set(known) | {i for i, n in enumerate(names) if member(n, g)}
            for g in INTERACTION_GROUPS]
    grouped = set().union(*sets)
    sets += [{i} for i in range(len(names)) if i not in grouped]
    return [s for s in sets if s]


def _fit(clf: Any, x: NDArray[np.float32], y: NDArray[np.bool_], w: NDArray[np.float64]) -> Any:
    if hasattr(clf, "steps"):
        clf.fit(x, y, logisticregression__sample_weight=w)
    else:
        clf.fit(x, y, sample_weight=w)
    return clf


@dataclass
class PriorModel:
    """A fitted damage prior.

    Attributes:
        config: The settings it was fitted with.
        min_grade: Damage grades ``>= min_grade`` are the positive class.
        classifier: The fitted scikit-learn classifier (``predict_proba``).
        calibrator: Fitted ``IsotonicRegression`` mapping raw to calibrated probabilities, or
            None.
        train_tiles: Ids of the tiles it was fitted on.
        report: Fit statistics (sample sizes, base rate, out-of-fold AUC) and, after
            :func:`fit_prior_model` with validation tiles, the validation metrics.
        columns: Feature columns the classifier uses (those not constant over the training
            sample; a constant column carries nothing), or None for all.
        odds_scale: Factor on the classifier's odds that undoes the class balancing of its
            fit, applied where there is no calibrator (the calibrator maps raw scores itself).
    """

    config: PriorMap
    min_grade: int
    classifier: Any
    calibrator: Any = None
    train_tiles: list[str] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)
    columns: list[int] | None = None
    odds_scale: float = 1.0

    def predict_proba(self, features: NDArray[np.float32]) -> NDArray[np.float32]:
        """Calibrated damage probabilities of feature rows ``(M, F)`` -> ``(M,)`` float32."""
        if features.shape[0] == 0:
            return np.zeros(0, np.float32)
        if self.columns is not None:
            features = features[:, self.columns]
        raw = self.classifier.predict_proba(features)[:, 1]
        if self.calibrator is not None:
            raw = self.calibrator.predict(raw)
        elif self.odds_scale != 1.0:
            raw = raw * self.odds_scale / (raw * self.odds_scale + 1.0 - raw)
        return np.clip(raw, 0.0, 1.0).astype(np.float32)

    def predict_map(self, layers: StaticLayers | Tile) -> NDArray[np.float32]:
        """``(H, W)`` float32 damage probability of every pixel of a tile (row 0 = north).

        Only the static layers are read, also when a full :class:`~floodrl.tile.Tile` is given.
        """
        static = layers if isinstance(layers, StaticLayers) else static_layers(layers)
        return self.predict_proba(tile_features(static, self.config)).reshape(static.shape)

    def save(self, path: Path) -> Path:
        """Write the model to ``path`` in the skops format (temp file, then rename).

        The estimators go through ``skops.io``; settings, ids, columns and the fit report are
        one JSON string beside them (NaN kept).
        """
        path = Path(path)
        meta = {"format": PRIOR_FORMAT, "config": as_dict(self.config),
                "min_grade": int(self.min_grade), "train_tiles": list(self.train_tiles),
                "report": self.report,
                "columns": None if self.columns is None else [int(c) for c in self.columns],
                "odds_scale": float(self.odds_scale)}
        payload = {"classifier": self.classifier, "calibrator": self.calibrator,
                   "meta": json.dumps(meta, default=_json_scalar)}
        with atomic_path(path) as tmp:
            tmp.write_bytes(skops.io.dumps(payload))
        return path

    @staticmethod
    def load(path: Path) -> PriorModel:
        """Read a model written by :meth:`save`, building only trusted types (no pickle).

        Raises:
            ValueError: If the file is missing, is not a prior model file (an old pickle
                included), is corrupt, or holds a type outside skops' defaults and
                :data:`TRUSTED_TYPES`.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"{path}: prior model file not found")
        if not zipfile.is_zipfile(path):
            raise ValueError(f"{path}: corrupt prior model file (not a skops archive; a pickle "
                             "from an older floodrl is no longer loaded: re-run `dvc repro train`)")
        try:
            untrusted = sorted(set(skops.io.get_untrusted_types(file=path)) - set(TRUSTED_TYPES))
            if untrusted:
                raise ValueError(f"{path}: prior model file holds untrusted types "
                                 f"({', '.join(untrusted[:3])}); refusing to load it")
            payload = skops.io.load(path, trusted=TRUSTED_TYPES)
            meta = json.loads(payload["meta"])
            if meta.get("format") != PRIOR_FORMAT:
                raise ValueError(f"format {meta.get('format')!r}")
            config = from_dict(PriorMap, meta["config"], "baselines.prior")
            classifier, calibrator = payload["classifier"], payload["calibrator"]
            columns = meta["columns"]
            odds_scale = float(meta.get("odds_scale", 1.0))
        except ValueError as error:
            if str(error).startswith(f"{path}:"):
                raise
            raise ValueError(f"{path}: corrupt prior model file ({_first_line(error)})") from None
        except Exception as error:
            raise ValueError(f"{path}: corrupt prior model file ({_first_line(error)})") from None
        if not isinstance(classifier, HistGradientBoostingClassifier | Pipeline) or not (
                calibrator is None or isinstance(calibrator, IsotonicRegression)):
            raise ValueError(f"{path}: not a prior model (classifier {type(classifier).__name__},"
                             f" calibrator {type(calibrator).__name__})")
        return PriorModel(config=config, min_grade=int(meta["min_grade"]), classifier=classifier,
                          calibrator=calibrator, train_tiles=[str(t) for t in meta["train_tiles"]],
                          report=dict(meta["report"]),
                          columns=None if columns is None else [int(c) for c in columns],
                          odds_scale=odds_scale)


def _json_scalar(value: Any) -> Any:
    """NumPy scalars and arrays in the fit report as JSON numbers and lists."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"prior model: cannot save {type(value).__name__} in the report")


def _first_line(error: BaseException) -> str:
    return str(error).splitlines()[0] if str(error) else type(error).__name__


def fit_prior_model(train_tiles: Sequence[Tile], config: PriorMap, min_grade: int = 1,
                    seed: int = 0, val_tiles: Sequence[Tile] = ()) -> PriorModel:
    """Fit and calibrate the damage prior on ``train_tiles`` only.

    Args:
        train_tiles: Tiles to fit on (the training split).
        config: Model settings.
        min_grade: Lowest damage grade counted as damaged (``reward.target_min_grade``).
        seed: Seed of the pixel sampling and the model.
        val_tiles: Optional held-out tiles; their metrics go to ``report["val"]``.

    Returns:
        The fitted model.

    Raises:
        ValueError: Without training tiles, or when they hold no damaged or no undamaged pixel.
    """
    if not train_tiles:
        raise ValueError("prior model: no training tiles")
    rng = np.random.default_rng(seed)
    copies = 2 if config.unknown_copies else 1
    per_stratum = min(config.samples_per_stratum,
                      max(1, config.max_samples // (N_STRATA * copies * len(train_tiles))))
    xs, ys, ws, groups = [], [], [], []
    ids: list[str] = []  # read once: the tiles may be read lazily from their store
    for g, tile in enumerate(train_tiles):
        ids.append(tile.tile_id)
        mapped = tile.known is None or bool(tile.known.any())
        for unknown in (False, True)[:copies if mapped else 1]:
            x, y, w = _sample_tile(tile, config, min_grade, rng, per_stratum, unknown)
            xs.append(x)
            ys.append(y)
            ws.append(w)
            groups.append(np.full(len(y), g))
    x_all = np.concatenate(xs)
    y_all = np.concatenate(ys)
    w_all = np.concatenate(ws)
    g_all = np.concatenate(groups)
    if y_all.all() or not y_all.any():
        raise ValueError("prior model: the training tiles need both damaged and undamaged "
                         f"pixels (grade >= {min_grade}); got "
                         f"{int(y_all.sum())} damaged of {len(y_all)} sampled")
    names = feature_names(config)
    strays = sorted(set(config.exclude_features) - set(names))
    if strays:
        raise ValueError(f"baselines.prior.exclude_features: no feature {strays[0]!r} "
                         f"(features: {', '.join(names)})")
    columns = [i for i in range(x_all.shape[1])
               if _varies(x_all[:, i]) and names[i] not in config.exclude_features]
    if not columns:
        raise ValueError("prior model: every feature is constant over the training tiles")
    x_all = x_all[:, columns]
    # The trees fit on class-balanced weights (mean 1): on the true balance (~1:300) the
    # boosting's leaf values run away and a fit may collapse to a constant. The calibration
    # (or, without one, `odds_scale`) maps back to the true probabilities.
    balance = float(np.sum(w_all[~y_all]) / np.sum(w_all[y_all]))
    w_fit = np.where(y_all, w_all * balance, w_all)
    w_fit /= w_fit.mean()
    report: dict[str, Any] = {
        "n_train_tiles": len(train_tiles),
        "n_samples": int(len(y_all)),
        "samples_per_stratum": per_stratum,
        "n_positive_samples": int(y_all.sum()),
        "base_rate": float(np.sum(w_all * y_all) / np.sum(w_all)),
        "features": [names[i] for i in columns],
        "model": config.model,
        "calibration": config.calibration,
    }
    calibrator = None
    positive_tiles = np.unique(g_all[y_all])
    if config.calibration == "isotonic" and len(positive_tiles) >= 2:
        # Folds grouped by tile, with the damaged tiles spread over the folds, so every
        # out-of-fold prediction comes from a model that never saw that tile.
        n_folds = min(3, len(positive_tiles))
        fold_of = np.zeros(len(train_tiles), np.int64)
        order = rng.permutation(len(train_tiles))
        pos_set = set(positive_tiles.tolist())
        ranked = [t for t in order if t in pos_set] + [t for t in order if t not in pos_set]
        for k, t in enumerate(ranked):
            fold_of[t] = k % n_folds
        folds = fold_of[g_all]
        oof = np.zeros(len(y_all))
        for k in range(n_folds):
            fit_mask = folds != k
            clf = _fit(_make_classifier(config, seed, columns), x_all[fit_mask], y_all[fit_mask],
                       w_fit[fit_mask])
            oof[~fit_mask] = clf.predict_proba(x_all[~fit_mask])[:, 1]
        calibrator = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip")
        calibrator.fit(oof, y_all.astype(np.float64), sample_weight=w_all)
        report["oof_roc_auc"] = float(roc_auc_score(y_all, oof, sample_weight=w_all))
        report["calibration_folds"] = n_folds
    classifier = _fit(_make_classifier(config, seed, columns), x_all, y_all, w_fit)
    model = PriorModel(config=config, min_grade=min_grade, classifier=classifier,
                       calibrator=calibrator, train_tiles=ids,
                       report=report, columns=columns, odds_scale=1.0 / balance)
    if val_tiles:
        model.report["val"] = evaluate_prior(model, val_tiles)
    return model


def _varies(column: NDArray[np.float32]) -> bool:
    """Whether a feature column takes more than one value (NaN counts as a value)."""
    finite = column[np.isfinite(column)]
    n_values = (np.unique(finite).size if finite.size else 0) + int(finite.size < column.size)
    return n_values > 1


def _ece(y: NDArray[np.bool_], p: NDArray[np.float64], n_bins: int = 10) -> float:
    """Expected calibration error over equal-width probability bins."""
    bins = np.minimum((p * n_bins).astype(np.int64), n_bins - 1)
    total = 0.0
    for b in range(n_bins):
        mask = bins == b
        if mask.any():
            total += mask.sum() * abs(float(y[mask].mean()) - float(p[mask].mean()))
    return total / max(len(y), 1)


def evaluate_prior(model: PriorModel, tiles: Sequence[Tile]) -> dict[str, Any]:
    """Discrimination and calibration of the prior on ``tiles`` (every AOI pixel).

    Returns:
        ``roc_auc`` (all AOI pixels), ``roc_auc_buildings`` (building pixels only: how well it
        ranks buildings, the harder question), ``brier``, ``ece`` (10 bins), ``base_rate``,
        ``mean_prob``, ``n_pixels``, ``n_damaged``. AUCs are NaN when one class is absent.
    """
    ys, ps, bs = [], [], []
    for tile in tiles:
        inside = (tile.aoi > 0).ravel()
        ys.append(damage_labels(tile, model.min_grade)[inside])
        ps.append(model.predict_map(tile).ravel()[inside].astype(np.float64))
        bs.append((tile.infra == INFRA_BUILDING).ravel()[inside])
    y = np.concatenate(ys) if ys else np.zeros(0, bool)
    p = np.concatenate(ps) if ps else np.zeros(0)
    b = np.concatenate(bs) if bs else np.zeros(0, bool)

    def auc(mask: NDArray[np.bool_]) -> float:
        yy = y[mask]
        if yy.size == 0 or yy.all() or not yy.any():
            return math.nan
        return float(roc_auc_score(yy, p[mask]))

    return {
        "roc_auc": auc(np.ones(len(y), bool)),
        "roc_auc_buildings": auc(b),
        "brier": float(np.mean((p - y) ** 2)) if len(y) else math.nan,
        "ece": float(_ece(y, p)) if len(y) else math.nan,
        "base_rate": float(y.mean()) if len(y) else math.nan,
        "mean_prob": float(p.mean()) if len(y) else math.nan,
        "n_pixels": int(len(y)),
        "n_damaged": int(y.sum()),
    }
