"""Flights on a blank tile: the covered-cell sums."""

from __future__ import annotations

import numpy as np

from floodrl.planners.flights import covered_sums


def test_covered_sums_are_the_masked_sums() -> None:
    rng = np.random.default_rng(0)
    covered = rng.random((7, 40, 30)) < 0.4
    weights = rng.random((40, 30))
    got = covered_sums(covered, weights)
    assert got.shape == (7,) and got.dtype == np.float64
    np.testing.assert_allclose(got, [weights[c].sum() for c in covered], rtol=1e-12)
    # float32 weights and no flights.
    np.testing.assert_allclose(covered_sums(covered, weights.astype(np.float32)), got, rtol=1e-6)
    assert covered_sums(covered[:0], weights).shape == (0,)
