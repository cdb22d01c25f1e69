"""The damage prior on synthetic tiles where damage depends on one feature."""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import skops.io
from scipy import ndimage

from floodrl.config import PriorMap
from floodrl.experiment.prior_model import (
    PriorModel,
    evaluate_prior,
    feature_names,
    fit_prior_model,
    static_layers,
    tile_features,
    unmapped,
)
from floodrl.tile import INFRA_BUILDING, INFRA_WATER, Tile

SIZE = 160  # px (320 m)
CONFIG = PriorMap(samples_per_stratum=400, max_iter=40)


def _tile(seed: int, near_m: float = 60.0) -> Tile:
    """Buildings scattered over the tile, a river band at a random row; exactly the buildings
    closer than ``near_m`` to the water are damaged (damage depends on that distance only)."""
    rng = np.random.default_rng(seed)
    infra = np.zeros((SIZE, SIZE), np.uint8)
    river = int(rng.integers(20, SIZE - 20))
    infra[river - 3:river + 3, :] = INFRA_WATER
    for _ in range(90):
        r, c = rng.integers(0, SIZE - 4, 2)
        if abs(r - river) > 6:
            infra[r:r + 4, c:c + 4] = INFRA_BUILDING
    dist_m = ndimage.distance_transform_edt(infra != INFRA_WATER) * 2.0
    damage = ((infra == INFRA_BUILDING) & (dist_m < near_m)).astype(np.uint8) * 2
    dem = rng.integers(0, 255, (SIZE, SIZE)).astype(np.uint8)  # noise: carries no signal
    zeros = np.zeros_like(infra)
    return Tile(f"t{seed}", dem, infra, zeros, damage, np.ones_like(infra))


@pytest.mark.slow
def test_prior_learns_the_one_feature_and_is_calibrated() -> None:
    model = fit_prior_model([_tile(s) for s in range(4)], CONFIG, min_grade=1, seed=0,
                            val_tiles=[_tile(100)])
    val = model.report["val"]
    assert val["roc_auc"] > 0.97, val
    assert val["roc_auc_buildings"] > 0.95, val  # among buildings only distance tells
    assert val["ece"] < 0.02, val
    assert val["mean_prob"] == pytest.approx(val["base_rate"], abs=0.01)
    test = _tile(200)
    prob = model.predict_map(test)
    assert prob.shape == test.shape and prob.dtype == np.float32
    damaged = test.damage > 0
    intact = (test.infra == INFRA_BUILDING) & ~damaged
    assert prob[damaged].mean() > 0.8 and prob[intact].mean() < 0.2
    assert prob[test.infra == 0].mean() < 0.01


def test_prior_never_reads_flood_or_damage(tmp_path: Path) -> None:
    model = fit_prior_model([_tile(s) for s in range(4)], CONFIG, seed=1)
    tile = _tile(7)
    blanked = dataclasses.replace(tile, damage=np.zeros_like(tile.damage),
                                  flood=np.ones_like(tile.flood))
    np.testing.assert_array_equal(model.predict_map(tile), model.predict_map(blanked))
    np.testing.assert_array_equal(model.predict_map(tile), model.predict_map(static_layers(tile)))
    assert not hasattr(static_layers(tile), "damage")
    # Save and load give the same map, to the bit, and the same model.
    path = model.save(tmp_path / "prior.skops")
    loaded = PriorModel.load(path)
    assert loaded.predict_map(tile).tobytes() == model.predict_map(tile).tobytes()
    assert (loaded.config, loaded.min_grade, loaded.train_tiles, loaded.columns, loaded.report) == (
        model.config, model.min_grade, model.train_tiles, model.columns, model.report)
    assert path.read_bytes()[:2] == b"PK"  # a skops zip, not a pickle


def test_features_and_logistic_variant() -> None:
    tile = _tile(3)
    feats = tile_features(tile, CONFIG)
    assert feats.shape == (SIZE * SIZE, len(feature_names(CONFIG)))
    no_water = dataclasses.replace(tile, infra=np.where(tile.infra == INFRA_WATER, 0,
                                                        tile.infra).astype(np.uint8))
    names = feature_names(CONFIG)
    f2 = tile_features(no_water, CONFIG)
    assert np.isnan(f2[:, names.index("dist_water_m")]).all()  # no water: unknown, not 0
    logistic = fit_prior_model([_tile(s) for s in range(4)],
                               dataclasses.replace(CONFIG, model="logistic", max_iter=200))
    assert evaluate_prior(logistic, [_tile(50)])["roc_auc"] > 0.9


def test_bad_input(tmp_path: Path) -> None:
    undamaged = dataclasses.replace(_tile(0), damage=np.zeros((SIZE, SIZE), np.uint8))
    with pytest.raises(ValueError, match="both damaged and undamaged"):
        fit_prior_model([undamaged], CONFIG)
    with pytest.raises(ValueError, match="no training tiles"):
        fit_prior_model([], CONFIG)
    with pytest.raises(ValueError, match="not found"):
        PriorModel.load(tmp_path / "missing.pkl")
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="corrupt"):
        PriorModel.load(tmp_path / "bad.pkl")


class _PicklePayload:
    """Unpickling this creates the file ``marker`` (what a crafted prior.pkl would do instead)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, tuple[str, str]]:
        return (open, (self.marker, "w"))


class _Toucher:
    """Building one creates ``marker``; skops saves it as a constructor call with that path."""

    def __init__(self, marker: str) -> None:
        self.marker = marker
        Path(marker).touch()

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (type(self), (self.marker,))


def _refused(path: Path, match: str) -> None:
    with pytest.raises(ValueError, match=match) as caught:
        PriorModel.load(path)
    assert "\n" not in str(caught.value) and str(path) in str(caught.value)


def test_a_crafted_prior_file_runs_no_code(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    # The old format: a pickle whose loading opens a file (pickle.load would have run it).
    for name in ("prior.pkl", "prior.skops"):
        (tmp_path / name).write_bytes(pickle.dumps(_PicklePayload(marker)))
        _refused(tmp_path / name, "corrupt prior model file \\(not a skops archive")
        assert not marker.exists()
    # A skops file with a type outside the trusted list, whose construction touches a file.
    model = fit_prior_model([_tile(s) for s in range(2)], dataclasses.replace(CONFIG, max_iter=5))
    payload = {"classifier": _Toucher(str(marker)), "calibrator": model.calibrator,
               "meta": "{}"}
    marker.unlink()
    crafted = tmp_path / "crafted.skops"
    crafted.write_bytes(skops.io.dumps(payload))
    _refused(crafted, r"crafted\.skops: prior model file holds untrusted types "
                      r"\(.*_Toucher\); refusing")
    assert not marker.exists()
    skops.io.load(crafted, trusted=skops.io.get_untrusted_types(file=crafted))
    assert marker.exists()  # the payload is live: trusting its type would have run it


def test_max_samples_caps_the_sample_on_many_tiles() -> None:
    tiles = [_tile(s) for s in range(6)]
    config = dataclasses.replace(CONFIG, model="logistic", calibration="none", max_iter=50)
    copies = 2  # each tile also as if its building layer were unknown (unknown_copies)
    full = fit_prior_model(tiles, config, seed=0)
    assert full.report["samples_per_stratum"] == 400  # 6 × 8 × 2 × 400 < 2,000,000: unchanged
    same = fit_prior_model(tiles, dataclasses.replace(config, max_samples=6 * 8 * copies * 400),
                           seed=0)
    np.testing.assert_array_equal(same.predict_map(tiles[0]), full.predict_map(tiles[0]))
    capped = fit_prior_model(tiles, dataclasses.replace(config, max_samples=6 * 8 * copies * 50),
                             seed=0)
    assert capped.report["samples_per_stratum"] == 50
    assert capped.report["n_samples"] <= 6 * 8 * copies * 50 < full.report["n_samples"]
    # Weighted back to the strata's sizes: the base rate is the tiles', capped or not.
    assert capped.report["base_rate"] == pytest.approx(full.report["base_rate"], rel=1e-9)


def _flood_tile() -> Tile:
    """A 40 × 40 px tile: the flood extent over columns 20-39, a DEM void over rows 0-9,
    buildings in the north-west corner, the building layer unknown in the south half."""
    n = 40
    infra = np.zeros((n, n), np.uint8)
    infra[12:16, 2:6] = INFRA_BUILDING
    flood = np.zeros((n, n), np.uint8)
    flood[:, 20:] = 1
    dem_m = np.full((n, n), 100.0, np.float32)
    dem_m[:10] = 0.0  # no DEM there
    known = np.ones((n, n), np.uint8)
    known[20:] = 0
    zeros = np.zeros((n, n), np.uint8)
    return Tile("flood", zeros, infra, flood, zeros, np.ones_like(zeros), dem_m=dem_m,
                known=known)


def test_flood_extent_building_known_and_dem_void_features() -> None:
    tile = _flood_tile()
    names = feature_names(CONFIG)
    f = tile_features(tile, CONFIG).reshape(40, 40, len(names))

    def col(name: str) -> np.ndarray:
        return f[..., names.index(name)]

    np.testing.assert_array_equal(col("in_flood"), tile.flood)
    # Signed distance to the edge (2 m pixels): +2 m per pixel outside, − inside.
    assert col("flood_edge_m")[5, 19] == pytest.approx(2.0)
    assert col("flood_edge_m")[5, 10] == pytest.approx(20.0)
    assert col("flood_edge_m")[5, 20] == pytest.approx(-2.0)
    assert col("flood_edge_m")[5, 29] == pytest.approx(-20.0)
    np.testing.assert_array_equal(col("building_known"), tile.known)
    for name in ("dem", "dem_m_local"):
        assert np.isnan(col(name)[:10]).all() and np.isfinite(col(name)[10:]).all()
    # No flood anywhere: the edge distance is the cap (far), never NaN.
    dry = dataclasses.replace(tile, flood=np.zeros_like(tile.flood))
    edge = tile_features(dry, CONFIG)[:, names.index("flood_edge_m")]
    assert (edge == CONFIG.cap_distance_m).all()
    # A tile without `known` is known everywhere.
    unknown_free = dataclasses.replace(tile, known=None)
    assert (tile_features(unknown_free, CONFIG)[:, names.index("building_known")] == 1).all()


def test_static_layers_carry_flood_and_known_but_not_damage() -> None:
    tile = _flood_tile()
    static = static_layers(tile)
    assert static.flood is tile.flood and static.known is tile.known
    assert not hasattr(static, "damage")


def test_unmapped_erases_the_building_band_and_marks_it_unknown() -> None:
    tile = _flood_tile()
    unmapped_layers = unmapped(static_layers(tile))
    assert not (unmapped_layers.infra == INFRA_BUILDING).any()
    assert (unmapped_layers.known == 0).all()
    assert (tile.infra == INFRA_BUILDING).any()  # the tile itself is untouched


def _flooded_tile(seed: int) -> Tile:
    """Damage only on buildings inside the flood extent (a band of columns)."""
    tile = _tile(seed)
    flood = np.zeros_like(tile.infra)
    flood[:, : SIZE // 2] = 1
    damage = ((tile.infra == INFRA_BUILDING) & (flood > 0)).astype(np.uint8)
    return dataclasses.replace(tile, flood=flood, damage=damage)


@pytest.mark.slow
def test_unknown_copies_teach_the_flood_where_buildings_are_unmapped() -> None:
    tiles = [_flooded_tile(s) for s in range(3)]
    with_copies = fit_prior_model(tiles, CONFIG, seed=0)
    without = fit_prior_model(tiles, dataclasses.replace(CONFIG, unknown_copies=False), seed=0)
    assert with_copies.report["n_samples"] > without.report["n_samples"]
    test = _flooded_tile(9)
    blind = dataclasses.replace(test, infra=np.where(test.infra == INFRA_BUILDING, 0,
                                                     test.infra).astype(np.uint8),
                                known=np.zeros_like(test.infra))
    inside = blind.flood > 0
    prob = with_copies.predict_map(blind)
    # With the building layer unknown, the flood extent still ranks the damage.
    assert prob[inside].mean() > 2 * prob[~inside].mean()
    assert evaluate_prior(with_copies, [blind])["roc_auc"] > 0.75


def test_flood_features_are_monotone_in_the_fitted_model() -> None:
    model = fit_prior_model([_flooded_tile(s) for s in range(2)], CONFIG, seed=0)
    names = [feature_names(CONFIG)[i] for i in (model.columns or [])]
    constraints = dict(zip(names, model.classifier.monotonic_cst, strict=True))
    assert constraints["in_flood"] == 1 and constraints["flood_edge_m"] == -1
