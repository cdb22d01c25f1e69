"""Numba kernels: footprint rasterisation against a brute-force inside test, crop sampling."""

from __future__ import annotations

import math

import numpy as np

from floodrl.sim import kernels

RES = 2.0
H = W = 200  # 400 m grid


def _brute(x: float, y: float, th: float, half: float) -> np.ndarray:
    cols = (np.arange(W) + 0.5) * RES
    rows = H * RES - (np.arange(H) + 0.5) * RES
    dx = cols[None, :] - x
    dy = rows[:, None] - y
    along = dx * math.cos(th) + dy * math.sin(th)
    side = dx * math.sin(th) - dy * math.cos(th)
    return (np.abs(along) <= half) & (np.abs(side) <= half)


def test_stamp_matches_inside_test() -> None:
    rng = np.random.default_rng(0)
    tgt = np.zeros((H, W), np.uint8)
    for _ in range(40):
        x, y = rng.uniform(-50, 450, 2)
        th = rng.uniform(-math.pi, math.pi)
        half = rng.uniform(5, 120)
        cov = np.zeros((H, W), np.uint8)
        gains = np.zeros(4, np.int64)
        kernels.stamp_footprint(cov, tgt, x, y, th, half, RES, gains)
        expected = _brute(x, y, th, half)
        np.testing.assert_array_equal(cov > 0, expected)
        assert gains[0] == expected.sum()


def test_incremental_stamping_equals_full_stamps() -> None:
    rng = np.random.default_rng(1)
    tgt = rng.integers(0, 8, (H, W)).astype(np.uint8)
    x, y, th = 200.0, 200.0, 0.3
    full = np.zeros((H, W), np.uint8)
    inc = np.zeros((H, W), np.uint8)
    g_full = np.zeros(4, np.int64)
    g_inc = np.zeros(4, np.int64)
    kernels.stamp_footprint(full, tgt, x, y, th, 48.0, RES, g_full)
    kernels.stamp_footprint(inc, tgt, x, y, th, 48.0, RES, g_inc)
    for _ in range(300):
        nx, ny = x + 5.0 * math.cos(th), y + 5.0 * math.sin(th)
        nth = th + rng.choice([-1, 0, 1]) * math.radians(3.0)
        kernels.stamp_footprint(full, tgt, nx, ny, nth, 48.0, RES, g_full)
        kernels.stamp_footprint(inc, tgt, nx, ny, nth, 48.0, RES, g_inc, x, y, th)
        x, y, th = nx, ny, nth
        if not (20 < x < 380 and 20 < y < 380):
            th += math.pi  # stay over the grid
    np.testing.assert_array_equal(full, inc)
    np.testing.assert_array_equal(g_full, g_inc)
    assert g_full[0] == (full > 0).sum()
    assert g_full[1] == ((full > 0) & (tgt & 1 > 0)).sum()
    assert g_full[3] == ((full > 0) & (tgt & 4 > 0)).sum()


def _crops(layers: np.ndarray, half_m: float) -> kernels.CropSpec:
    """Layer and coverage crops at 2 m a pixel, no context."""
    return kernels.CropSpec(layers, kernels.NO_CONTEXT, 2.0, 2.0, 0.0, half_m, RES)


def test_render_nearest_sampling() -> None:
    # Heading north with the drone on a cell corner: the crop is a plain window of the grid.
    layers = np.zeros((1, H, W, 4), np.uint8)
    grid = np.arange(H * W, dtype=np.int64).reshape(H, W)
    layers[0, :, :, 0] = grid % 251
    layers[0, :, :, 1] = grid // W % 256
    cov = np.zeros((1, H, W), np.uint8)
    poses = np.array([[[200.0, 200.0, math.pi / 2]]])
    out = np.zeros((1, 4, 16, 16), np.uint8)
    kernels.render_batch(poses, np.array([0], np.int64), cov, np.zeros(1, np.int64),
                         np.zeros(1, np.int64), _crops(layers, 16.0), out)
    # Row 0 of the crop is 15 m ahead: grid row (400 - 215) / 2 = 92; column 0 is 15 m left.
    np.testing.assert_array_equal(out[0, 0], layers[0, 92:108, 92:108, 0])
    np.testing.assert_array_equal(out[0, 1], layers[0, 92:108, 92:108, 1])
    assert (out[0, 3] == 0).all()


def test_wide_layer_window_shows_damage_only_inside_the_footprint() -> None:
    # A 64 m window around a 32 m footprint: the flood/damage channel reads layer 2 (damage)
    # in the central 16 x 16 pixels and layer 3 (flood only) in the ring around them.
    layers = np.zeros((1, H, W, 4), np.uint8)
    layers[0, :, :, 2] = 200
    layers[0, :, :, 3] = 85
    cov = np.zeros((1, H, W), np.uint8)
    poses = np.array([[[200.0, 200.0, 0.7]]])
    out = np.zeros((1, 4, 32, 32), np.uint8)
    kernels.render_batch(poses, np.array([0], np.int64), cov, np.zeros(1, np.int64),
                         np.zeros(1, np.int64), _crops(layers, 16.0), out)
    assert kernels.footprint_crop_range(32, 2.0, 16.0) == (8, 23)
    inner = np.zeros((32, 32), bool)
    inner[8:24, 8:24] = True
    assert (out[0, 2][inner] == 200).all()
    assert (out[0, 2][~inner] == 85).all()
    # The paper's window (the footprint itself) is damage everywhere.
    assert kernels.footprint_crop_range(96, 2.0, 96.0) == (0, 95)


def test_target_codes() -> None:
    flood = np.array([[1, 0, 0, 0, 1]], np.uint8)
    damage = np.array([[0, 1, 2, 3, 3]], np.uint8)
    assert kernels.target_codes(flood, damage, 1).tolist() == [[1, 2, 2, 4, 5]]
    assert kernels.target_codes(flood, damage, 2).tolist() == [[1, 0, 2, 4, 5]]


def _blocks_by_hand(cov: np.ndarray, tgt: np.ndarray, blocks: int) -> np.ndarray:
    """``critic_blocks`` of one env in NumPy: ``tgt`` already in the env's frame."""
    h, w = cov.shape
    rows = np.arange(h) * blocks // h
    cols = np.arange(w) * blocks // w
    out = np.zeros((2, blocks, blocks))
    free = cov == 0
    weight = np.where(tgt & kernels.TARGET_DAMAGED, 1.0,
                      np.where(tgt & kernels.TARGET_DESTROYED, 1.5, 0.0)) * free
    for i in range(blocks):
        for j in range(blocks):
            cell = (rows[:, None] == i) & (cols[None, :] == j)
            out[0, i, j] = free[cell].mean()
            out[1, i, j] = math.log1p(weight[cell].sum()) / 8.0
    return out


def test_critic_blocks_by_hand_in_every_variant() -> None:
    from floodrl.tile import turn_view

    rng = np.random.default_rng(5)
    side, blocks = 30, 4  # 30 / 4 is not whole: blocks of 7 and 8 cells
    damage = rng.choice(np.array([0, 1, 2, 3], np.uint8), size=(side, side), p=[.7, .1, .1, .1])
    stored = kernels.target_codes(rng.integers(0, 2, (side, side)).astype(np.uint8), damage, 1)
    targets = stored[None]
    cov = (rng.random((8, side, side)) < 0.4).astype(np.uint8) * kernels.COVERED
    env_k = np.arange(8, dtype=np.int64)
    out = np.empty((8, 2, blocks, blocks), np.float32)
    kernels.critic_blocks(cov, targets, np.zeros(8, np.int64), env_k, np.arange(8), out)
    for k in range(8):
        expected = _blocks_by_hand(cov[k], turn_view(stored, k), blocks)
        np.testing.assert_allclose(out[k], expected, rtol=1e-6, err_msg=f"variant {k}")
    # Covering everything leaves nothing to find.
    kernels.critic_blocks(np.full_like(cov, kernels.COVERED), targets, np.zeros(8, np.int64),
                          env_k, np.arange(8), out)
    assert not out.any()
