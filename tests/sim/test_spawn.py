"""Spawn strategies: edges, inward headings, separation, formation noise, seeding."""

from __future__ import annotations

import math

import numpy as np
import pytest

from floodrl.config import Spawn
from floodrl.sim.spawn import check_spawn_feasible, check_spawn_mode, spawn_poses

L = 1000.0


def _pair_min(poses: np.ndarray) -> float:
    d = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=-1)
    return float(d[np.triu_indices(len(poses), 1)].min())


def _inward(poses: np.ndarray) -> np.ndarray:
    """Whether a step along each heading moves towards the map centre."""
    step = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=1)
    to_centre = np.array([L / 2, L / 2]) - poses[:, :2]
    return (step * to_centre).sum(axis=1) > 0


def test_uniform_sector_on_edges_heading_inward() -> None:
    spawn = Spawn()
    rng = np.random.default_rng(0)
    edges_seen = set()
    for _ in range(200):
        poses = spawn_poses("uniform_sector", rng, 3, L, L, spawn)
        assert _inward(poses).all()
        on_edge = np.isclose(poses[:, 0], 0) | np.isclose(poses[:, 0], L) | np.isclose(
            poses[:, 1], 0) | np.isclose(poses[:, 1], L)
        assert on_edge.all()
        assert _pair_min(poses) >= spawn.min_spawn_separation_m
        along = np.where(np.isclose(poses[:, 0], 0) | np.isclose(poses[:, 0], L),
                         poses[:, 1], poses[:, 0])
        assert ((along >= spawn.edge_margin_m) & (along <= L - spawn.edge_margin_m)).all()
        edges_seen.update(np.round(poses[:, 2] / (math.pi / 2)).astype(int) % 4)
    assert edges_seen == {0, 1, 2, 3}


def test_gaussian_formation_near_ideal_points() -> None:
    spawn = Spawn(formation_edge="south")
    rng = np.random.default_rng(1)
    draws = np.stack([spawn_poses("gaussian_formation", rng, 3, L, L, spawn)
                      for _ in range(400)])
    assert np.allclose(draws[:, :, 2], math.pi / 2)  # heading north, inward
    mean = draws[:, :, :2].mean(axis=0)
    np.testing.assert_allclose(mean[:, 0], [250.0, 500.0, 750.0], atol=5.0)
    np.testing.assert_allclose(mean[:, 1], 100.0, atol=5.0)
    std = draws[:, :, :2].std(axis=0)
    np.testing.assert_allclose(std, 25.0, rtol=0.2)


def test_random_formation_edge_and_seeding() -> None:
    spawn = Spawn()
    a = spawn_poses("gaussian_formation", np.random.default_rng(7), 3, L, L, spawn)
    b = spawn_poses("gaussian_formation", np.random.default_rng(7), 3, L, L, spawn)
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(2)
    headings = {int(round(spawn_poses("gaussian_formation", rng, 3, L, L, spawn)[0, 2]
                          / (math.pi / 2))) % 4 for _ in range(60)}
    assert headings == {0, 1, 2, 3}


def test_bad_spawns() -> None:
    with pytest.raises(ValueError, match="unknown spawn"):
        check_spawn_mode("circle")
    with pytest.raises(ValueError, match="formation_spacing_m"):
        check_spawn_feasible("gaussian_formation", 6, L, L, Spawn())
    with pytest.raises(ValueError, match="edge_margin_m"):
        check_spawn_feasible("uniform_sector", 3, L, L, Spawn(edge_margin_m=600.0))
    with pytest.raises(ValueError, match="formation_edge"):
        Spawn(formation_edge="up")
