"""A per-pixel damage prior fitted on the static layers the agent sees (for the baselines).

The prior answers "how likely is this 2 m pixel to be a damaged building?" from what is known
before a flight: the infrastructure class, the terrain, the height above the nearest water, the
distances to water, roads and buildings and the local building density. It never looks at the
pixel's position in the tile (that would fit where the generator puts damage, not why), nor at the
flood or damage layers (those are revealed only by flying). The label is ``damage >=
reward.target_min_grade``, the same targets the discovery rate counts.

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
PRIOR_FORMAT = "floodrl-prior/1"


def feature_names(config: PriorMap) -> tuple[str, ...]:
    """Names of the feature columns of :func:`tile_features`, in order."""
    density = tuple(f"building_density_{int(round(r))}m" for r in config.density_radii_m)
    return ("is_background", "is_building", "is_road", "is_water", "dem", "dem_m_local",
            "height_above_water_m", "dist_water_m", "dist_road_m", "dist_building_m",
            *density)


@dataclass(frozen=True)
class StaticLayers:
    """What a planner may know of a tile before flying it: no flood, no damage.

    Attributes:
        tile_id: The tile's id.
        dem: ``(H, W)`` uint8 normalised terrain (0 = AOI minimum, 255 = AOI maximum).
        infra: ``(H, W)`` uint8 infrastructure bands (0, 84 buildings, 168 roads, 255 water).
        resolution_m: Pixel size, metres.
        dem_m: Optional ``(H, W)`` float32 terrain height, metres.
    """

    tile_id: str
    dem: NDArray[np.uint8]
    infra: NDArray[np.uint8]
    resolution_m: float = 2.0
    dem_m: NDArray[np.float32] | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` in pixels."""
        return (int(self.infra.shape[0]), int(self.infra.shape[1]))


def static_layers(tile: Tile) -> StaticLayers:
    """The static layers of ``tile`` (drops flood, damage and aoi)."""
    return StaticLayers(tile_id=tile.tile_id, dem=tile.dem, infra=tile.infra,
                        resolution_m=float(tile.resolution_m), dem_m=tile.dem_m)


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
    pixel; NaN on a tile without water); distances to water, roads and buildings in metres,
    clipped to ``cap_distance_m`` (NaN where the tile has none); building density (fraction of
    building pixels) in square windows of half-side ``density_radii_m``. NaN is a value the
    gradient-boosting model handles natively; the logistic model imputes it.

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
    water = infra == INFRA_WATER
    road = infra == INFRA_ROAD
    building = infra == INFRA_BUILDING
    columns: list[NDArray[Any]] = [infra == c for c in INFRA_CLASSES]
    columns.append(dem.astype(np.float32))
    columns.append((height - np.median(height)).astype(np.float32))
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
    return np.stack([np.asarray(c, np.float32).ravel() for c in columns], axis=1)


def damage_labels(tile: Tile, min_grade: int) -> NDArray[np.bool_]:
    """``(H·W,)`` bool, pixels whose damage grade counts as a target."""
    return (tile.damage >= min_grade).ravel()


def _sample_tile(tile: Tile, config: PriorMap, min_grade: int, rng: np.random.Generator,
                 per_stratum: int) -> tuple[NDArray[np.float32], NDArray[np.bool_],
                                            NDArray[np.float64]]:
    """Stratified weighted sample of one tile's AOI pixels (at most ``per_stratum`` of each
    stratum): features, labels, weights."""
    feats = tile_features(tile, config)
    labels = damage_labels(tile, min_grade)
    inside = (tile.aoi > 0).ravel()
    infra = tile.infra.ravel()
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


def _make_classifier(config: PriorMap, seed: int) -> Any:
    if config.model == "hgb":
        # 63 bins: weighted binning costs per bin and the features need no finer split.
        return HistGradientBoostingClassifier(max_iter=config.max_iter, learning_rate=0.1,
                                              max_bins=63, max_leaf_nodes=31,
                                              min_samples_leaf=40,
                                              l2_regularization=1.0, random_state=seed)
    return make_pipeline(SimpleImputer(strategy="median", keep_empty_features=True),
                         StandardScaler(), LogisticRegression(max_iter=config.max_iter))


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
    """

    config: PriorMap
    min_grade: int
    classifier: Any
    calibrator: Any = None
    train_tiles: list[str] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)
    columns: list[int] | None = None

    def predict_proba(self, features: NDArray[np.float32]) -> NDArray[np.float32]:
        """Calibrated damage probabilities of feature rows ``(M, F)`` -> ``(M,)`` float32."""
        if features.shape[0] == 0:
            return np.zeros(0, np.float32)
        if self.columns is not None:
            features = features[:, self.columns]
        raw = self.classifier.predict_proba(features)[:, 1]
        if self.calibrator is not None:
            raw = self.calibrator.predict(raw)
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
                "columns": None if self.columns is None else [int(c) for c in self.columns]}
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
                          columns=None if columns is None else [int(c) for c in columns])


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
    per_stratum = min(config.samples_per_stratum,
                      max(1, config.max_samples // (N_STRATA * len(train_tiles))))
    xs, ys, ws, groups = [], [], [], []
    ids: list[str] = []  # read once: the tiles may be read lazily from their store
    for g, tile in enumerate(train_tiles):
        ids.append(tile.tile_id)
        x, y, w = _sample_tile(tile, config, min_grade, rng, per_stratum)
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
    columns = [i for i in range(x_all.shape[1]) if _varies(x_all[:, i])]
    if not columns:
        raise ValueError("prior model: every feature is constant over the training tiles")
    x_all = x_all[:, columns]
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
            clf = _fit(_make_classifier(config, seed), x_all[fit_mask], y_all[fit_mask],
                       w_all[fit_mask])
            oof[~fit_mask] = clf.predict_proba(x_all[~fit_mask])[:, 1]
        calibrator = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip")
        calibrator.fit(oof, y_all.astype(np.float64), sample_weight=w_all)
        report["oof_roc_auc"] = float(roc_auc_score(y_all, oof, sample_weight=w_all))
        report["calibration_folds"] = n_folds
    classifier = _fit(_make_classifier(config, seed), x_all, y_all, w_all)
    model = PriorModel(config=config, min_grade=min_grade, classifier=classifier,
                       calibrator=calibrator, train_tiles=ids,
                       report=report, columns=columns)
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
