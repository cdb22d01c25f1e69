"""Fig. 4 of the HPO selection: candidates and the Lawnmower on the test tiles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from floodrl.experiment.hpo_figure import _bounded_error, fig4_candidates


def _episodes() -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = []
    for method, disc in (("trial_3", 0.55), ("trial_7", 0.6), ("lawnmower", 0.45)):
        for seed in range(6):
            rows.append({"method": method, "tile_class": "important", "seed": seed,
                         "coverage": 0.6 + rng.normal(0, 0.02),
                         "discovery": disc + rng.normal(0, 0.05),
                         "flood_discovery": 0.5, "survival_steps": 56.0, "crash_rate": 0.0,
                         "separation_mean_m": 250.0, "separation_min_m": 120.0})
    return pd.DataFrame(rows)


def test_fig4_marks_the_chosen_candidate(tmp_path: Path) -> None:
    path = fig4_candidates(_episodes(), "trial_7", tmp_path / "fig4.png", dpi=40)
    assert path.stat().st_size > 1000 and not list(tmp_path.glob(".*"))
    with pytest.raises(ValueError, match="chosen method 'trial_9'"):
        fig4_candidates(_episodes(), "trial_9", tmp_path / "x.png")


def test_error_bars_stay_inside_zero_to_hundred_percent() -> None:
    np.testing.assert_allclose(_bounded_error(0.02, 0.1)[:, 0], [2.0, 10.0])
    np.testing.assert_allclose(_bounded_error(0.95, 0.1)[:, 0], [10.0, 5.0])
    np.testing.assert_allclose(_bounded_error(0.5, float("nan"))[:, 0], [0.0, 0.0])
