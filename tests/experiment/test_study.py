"""The study over training seeds: bootstrap, IQM, probability of improvement, pairing, CLI."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy import stats

from floodrl import paths
from floodrl.experiment import study
from floodrl.experiment.study import (
    Grid,
    Run,
    iqm,
    percentile_interval,
    pool_runs,
    probability_of_improvement,
    read_dvc_experiments,
    read_run_dir,
    resample_counts,
    study_summary,
    weighted_iqm,
    weighted_mean,
    write_study,
)
from pipeline.study import main

METHODS = ("agent", "clone", "greedy_planner", "lawnmower")


def _episodes(rng: np.random.Generator, n_damaged: int = 3, n_empty: int = 2, n_seeds: int = 4,
              methods: tuple[str, ...] = METHODS, gain: float = 0.05) -> pd.DataFrame:
    """An episodes table like the evaluate stage's: every method on the same (tile, seed)."""
    rows = []
    tiles = [(f"D{i}", "important") for i in range(n_damaged)]
    tiles += [(f"E{i}", "empty") for i in range(n_empty)]
    for tile, tile_class in tiles:
        level = rng.uniform(0.3, 0.8)
        for seed in range(100000, 100000 + n_seeds):
            spawn = rng.normal(0, 0.1)
            for method in methods:
                bonus = gain if method == "agent" else 0.0
                rows.append({
                    "method": method, "tile_id": tile, "tile_class": tile_class, "seed": seed,
                    "coverage": float(np.clip(0.7 + 0.01 * bonus + rng.normal(0, 0.01), 0, 1)),
                    "discovery": (float(np.clip(level + spawn + bonus + rng.normal(0, 0.02), 0, 1))
                                  if tile_class == "important" else np.nan),
                    "flood_discovery": 0.5, "survival_steps": 57,
                    "crashed": bool(rng.random() < 0.05), "crash_cause": "",
                    "separation_mean_m": 300.0, "separation_min_m": 100.0,
                    "shield_rate": float(rng.uniform(0, 0.03)), "episode_return": 1.0})
    frame = pd.DataFrame(rows)
    frame["crash_rate"] = frame["crashed"].astype(float)
    return frame


def _runs(n: int = 3, seed: int = 0, **kwargs: object) -> list[Run]:
    rng = np.random.default_rng(seed)
    return [Run(name=f"run{k}", source="test", episodes=_episodes(rng, **kwargs),  # type: ignore[arg-type]
                train_metrics={"best_step": 1000 * (k + 1)}, params={"train": {"seed": k}})
            for k in range(n)]


def _grid(values: list[list[float]], strata: list[int] | None = None) -> Grid:
    arr = np.asarray(values, dtype=np.float64)
    return Grid(values=arr, runs=tuple(f"r{i}" for i in range(arr.shape[0])),
                tiles=tuple(f"t{j}" for j in range(arr.shape[1])),
                strata=np.asarray(strata if strata is not None else [0] * arr.shape[1]))


# --------------------------------------------------------------------------- IQM


def test_iqm_of_a_known_array() -> None:
    assert iqm(np.arange(1, 9)) == pytest.approx(4.5)  # 8 values: drop 1, 2 and 7, 8
    assert iqm([1, 2, 3, 4]) == pytest.approx(2.5)  # drop one at each end
    assert iqm([5.0, np.nan, 1.0, 3.0]) == pytest.approx(3.0)  # NaN left out; 3 values: none cut
    rng = np.random.default_rng(1)
    for n in (1, 5, 7, 33, 100):
        x = rng.random(n)
        assert iqm(x) == pytest.approx(stats.trim_mean(x, 0.25))  # rliable's aggregate_iqm


def test_weighted_iqm_counts_each_cell_by_its_run_and_tile_weights() -> None:
    rng = np.random.default_rng(2)
    values = rng.random((3, 4))
    v = np.array([[2.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    w = np.array([[1.0, 3.0, 0.0, 0.0], [0.0, 2.0, 1.0, 1.0]])
    got = weighted_iqm(values, v, w)
    for b in range(2):
        multiset = np.repeat(values.ravel(), np.outer(v[b], w[b]).ravel().astype(int))
        assert got[b] == pytest.approx(stats.trim_mean(multiset, 0.25))
    # {1, 1, 2, 3}: drop one at each end -> (1 + 2) / 2
    assert weighted_iqm(np.array([[1.0, 2.0, 3.0]]), np.ones((1, 1)),
                        np.array([[2.0, 1.0, 1.0]]))[0] == pytest.approx(1.5)


# --------------------------------------------------------------------------- bootstrap


def test_bootstrap_over_two_tiles_matches_the_enumerated_distribution() -> None:
    # One run, two tiles with paired differences 0.1 and 0.3: the tile draws (t0, t0), (t0, t1),
    # (t1, t0), (t1, t1) are equally likely, so the mean is 0.1, 0.2 or 0.3 w.p. 1/4, 1/2, 1/4.
    grid = _grid([[0.1, 0.3]])
    v, w = resample_counts(20_000, 1, grid.strata, seed=3)
    samples = np.round(weighted_mean(grid.values, v, w), 9)
    freq = {k: c / samples.size for k, c in Counter(samples.tolist()).items()}
    assert set(freq) == {0.1, 0.2, 0.3}
    assert freq[0.1] == pytest.approx(0.25, abs=0.015)
    assert freq[0.2] == pytest.approx(0.50, abs=0.015)
    assert freq[0.3] == pytest.approx(0.25, abs=0.015)
    point, ci = study.bootstrap(study._mean_of(grid), grid, 20_000, 3)
    assert point == pytest.approx(0.2)
    assert ci == pytest.approx([0.1, 0.3])


def test_crossed_bootstrap_of_runs_and_tiles_matches_the_enumeration() -> None:
    # Two runs × two tiles: 4 equally likely run draws × 4 tile draws. By hand, e.g. the mean is 2
    # for runs {0, 1} × tiles {0, 1} (p = 1/2 · 1/2) or runs {1, 1} × tiles {0, 0} (p = 1/16):
    # P(2) = 5/16; the extremes 0 and 5 have p = 1/16 each (> 2.5 %), so they bound the interval.
    d = np.array([[0.0, 1.0], [2.0, 5.0]])
    exact: Counter[float] = Counter()
    for runs in itertools.product(range(2), repeat=2):
        for tiles in itertools.product(range(2), repeat=2):
            exact[float(np.mean([d[r, t] for r in runs for t in tiles]))] += 1 / 16
    assert exact[2.0] == pytest.approx(5 / 16)
    grid = _grid(d.tolist())
    v, w = resample_counts(40_000, 2, grid.strata, seed=4)
    samples = weighted_mean(grid.values, v, w)
    got = Counter(np.round(samples, 9).tolist())
    assert set(got) == set(exact)
    for value, p in exact.items():
        assert got[value] / samples.size == pytest.approx(p, abs=0.01), value
    assert percentile_interval(samples) == [0.0, 5.0]
    assert study.bootstrap(study._mean_of(grid), grid, 40_000, 4) == (2.0, [0.0, 5.0])


def test_a_constant_difference_has_a_zero_width_interval() -> None:
    grid = _grid([[0.04, 0.04, 0.04], [0.04, 0.04, 0.04]])
    point, ci = study.bootstrap(study._mean_of(grid), grid, 2_000, 0)
    assert point == pytest.approx(0.04)
    assert ci == pytest.approx([0.04, 0.04])


def test_tiles_are_resampled_within_their_class() -> None:
    _, w = resample_counts(500, 2, np.array([0, 0, 1]), seed=5)
    assert (w[:, :2].sum(axis=1) == 2).all() and (w[:, 2] == 1).all()
    # One tile per class and one run: nothing to resample, the interval is the point.
    grid = _grid([[0.2, 0.9]], strata=[0, 1])
    assert study.bootstrap(study._mean_of(grid), grid, 500, 5) == (
        pytest.approx(0.55), pytest.approx([0.55, 0.55]))


def test_resamples_are_deterministic_given_the_seed() -> None:
    a = resample_counts(300, 3, np.array([0, 1, 1]), seed=7)
    b = resample_counts(300, 3, np.array([0, 1, 1]), seed=7)
    c = resample_counts(300, 3, np.array([0, 1, 1]), seed=8)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[1], c[1])


# --------------------------------------------------------------------------- P(improvement)


def test_probability_of_improvement_on_a_known_case() -> None:
    # tile 0: both agent runs beat both others -> 1; tile 1: 0.1 loses twice, 0.6 ties twice ->
    # (0 + 0 + 0.5 + 0.5) / 4; mean over tiles (1 + 0.25) / 2.
    x = np.array([[0.9, 0.1], [0.8, 0.6]])
    y = np.array([[0.5, 0.6], [0.5, 0.6]])
    assert probability_of_improvement(x, y) == pytest.approx(0.625)
    assert probability_of_improvement(y, y) == pytest.approx(0.5)  # all ties
    # Lower is better (crash rate): tile 0 -> 0, tile 1 -> (1 + 1 + 0.5 + 0.5) / 4.
    assert probability_of_improvement(x, y, lower_is_better=True) == pytest.approx(0.375)


def test_probability_of_improvement_is_rliables_mann_whitney_mean() -> None:
    rng = np.random.default_rng(9)
    x, y = rng.random((5, 7)).round(1), rng.random((5, 7)).round(1)  # rounding makes ties
    expected = np.mean([stats.mannwhitneyu(x[:, t], y[:, t], alternative="greater").statistic
                        / 25 for t in range(7)])
    assert probability_of_improvement(x, y) == pytest.approx(expected)


# --------------------------------------------------------------------------- the summary


def _json(summary: dict[str, object]) -> str:
    return json.dumps(summary, sort_keys=True, default=float)


def test_shuffled_rows_give_the_same_study() -> None:
    runs = _runs(2, n_damaged=3, n_empty=2)
    shuffled = [Run(r.name, r.source, r.episodes.sample(frac=1.0, random_state=11),
                    r.train_metrics, r.params) for r in runs]
    assert _json(study_summary(runs, n_boot=400)) == _json(study_summary(shuffled, n_boot=400))


def test_differences_are_paired_on_run_tile_and_episode_seed() -> None:
    # The agent beats the Lawnmower by exactly 0.05 on every episode while episodes differ by a
    # lot: only a difference taken on the same (run, tile, seed) is exactly 0.05 in every resample.
    rng = np.random.default_rng(0)
    runs = []
    for k, base in enumerate(_runs(2, methods=("lawnmower",), n_damaged=4, n_empty=0)):
        lawn = base.episodes.assign(discovery=rng.uniform(0.1, 0.9, len(base.episodes)))
        agent = lawn.assign(method="agent", discovery=lawn["discovery"] + 0.05)
        table = pd.concat([agent.sample(frac=1.0, random_state=k), lawn], ignore_index=True)
        runs.append(Run(base.name, base.source, table))
    paired = study_summary(runs, n_boot=500)["paired"]["agent-lawnmower"]["discovery"]
    assert paired["mean"] == pytest.approx(0.05)
    assert paired["ci95"] == pytest.approx([0.05, 0.05])


def test_summary_has_the_issues_shape_with_fractions() -> None:
    summary = study_summary(_runs(3), n_boot=300)
    assert summary["n_seeds"] == 3 and summary["test_tiles_with_damage"] == 3
    assert set(summary["methods"]) == set(METHODS)
    for method in METHODS:
        for metric in study.METRICS:
            cell = summary["methods"][method][metric]
            assert 0.0 <= cell["mean"] <= 1.0 and 0.0 <= cell["iqm"] <= 1.0
            low, high = cell["mean_ci95"]
            assert low <= cell["mean"] <= high
    assert set(summary["paired"]) == {"agent-greedy_planner", "agent-lawnmower", "agent-clone"}
    for pair in summary["paired"].values():
        for metric in study.METRICS:
            cell = pair[metric]
            assert isinstance(cell["mean"], float) and len(cell["ci95"]) == 2
            assert len(cell["ci95_t_tiles"]) == 2 and cell["better"] in ("higher", "lower")
            assert cell["ci95"][0] <= cell["mean"] <= cell["ci95"][1]
            assert 0.0 <= cell["prob_improvement"] <= 1.0
    assert summary["paired"]["agent-lawnmower"]["discovery"]["mean"] == pytest.approx(
        summary["methods"]["agent"]["discovery"]["mean"]
        - summary["methods"]["lawnmower"]["discovery"]["mean"])
    # Discovery only on the tiles with targets; coverage on all of them.
    assert summary["methods"]["agent"]["discovery"]["n_tiles"] == 3
    assert summary["methods"]["agent"]["coverage"]["n_tiles"] == 5
    assert [r["train_seed"] for r in summary["runs"]] == [0, 1, 2]
    assert summary["params_differing"] == ["train.seed"]


def test_runs_without_clone_episodes_give_no_agent_clone_pair() -> None:
    summary = study_summary(_runs(2, methods=("agent", "greedy_planner", "lawnmower")),
                            n_boot=200)
    assert "agent-clone" not in summary["paired"]
    assert "clone" in summary["missing_pairs"]["agent-clone"]
    assert set(summary["paired"]) == {"agent-greedy_planner", "agent-lawnmower"}


def test_another_method_can_be_the_subject(tmp_path: Path) -> None:
    """A study of the planner with the learned leaf value: its runs need no agent, its pairs
    read ``greedy_value-<other>`` and equal the agent study of the same numbers."""
    runs = _runs(2, methods=("agent", "greedy_planner", "lawnmower"))
    renamed = [Run(r.name, r.source, r.episodes.replace({"method": {"agent": "greedy_value"}}),
                   r.train_metrics, r.params) for r in runs]
    summary = write_study(renamed, tmp_path / "study", n_boot=200, subject="greedy_value")
    assert summary["subject"] == "greedy_value"
    assert set(summary["paired"]) == {"greedy_value-greedy_planner", "greedy_value-lawnmower"}
    assert "greedy_value-clone" in summary["missing_pairs"]
    plain = study_summary(runs, n_boot=200)
    assert (summary["paired"]["greedy_value-greedy_planner"]["discovery"]
            == plain["paired"]["agent-greedy_planner"]["discovery"])
    assert (tmp_path / "study" / "paired_tiles.png").is_file()
    with pytest.raises(ValueError, match="greedy_value"):
        study_summary(runs, n_boot=200, subject="greedy_value")


def test_bad_tables_are_refused_in_one_line() -> None:
    with pytest.raises(ValueError, match="no runs"):
        pool_runs([])
    run = _runs(1)[0]
    twice = Run("r", "t", pd.concat([run.episodes, run.episodes.iloc[:1]]))
    with pytest.raises(ValueError, match="twice"):
        pool_runs([twice])
    with pytest.raises(ValueError, match="no episodes of method 'agent'"):
        pool_runs([Run("r", "t", run.episodes[run.episodes["method"] != "agent"])])
    with pytest.raises(ValueError, match="lacks column 'coverage'"):
        pool_runs([Run("r", "t", run.episodes.drop(columns="coverage"))])


# --------------------------------------------------------------------------- reading, CLI


def _write_run(folder: Path, run: Run) -> Path:
    (folder / paths.EPISODES).parent.mkdir(parents=True, exist_ok=True)
    run.episodes.to_csv(folder / paths.EPISODES, index=False)
    (folder / paths.TRAIN_METRICS).parent.mkdir(parents=True, exist_ok=True)
    (folder / paths.TRAIN_METRICS).write_text(json.dumps(run.train_metrics))
    (folder / "params.yaml").write_text(yaml.safe_dump(run.params))
    return folder


def test_missing_or_empty_runs_are_one_line_errors(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(FileNotFoundError, match="no folder"):
        read_run_dir(tmp_path / "nowhere")
    assert main(["--runs", str(tmp_path / "nowhere")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: --runs: no folder") and err.count("\n") == 1
    (tmp_path / paths.EPISODES).parent.mkdir(parents=True)
    (tmp_path / paths.EPISODES).write_text("")
    assert main(["--runs", str(tmp_path)]) == 1
    assert "empty episodes table" in capsys.readouterr().err
    assert main(["--root", str(tmp_path)]) == 1
    assert "give --runs" in capsys.readouterr().err


def test_cli_writes_the_study_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dirs = [_write_run(tmp_path / run.name, run) for run in _runs(3)]
    out = tmp_path / paths.STUDY_DIR
    assert main(["--runs", *map(str, dirs), "--root", str(tmp_path), "--n-boot", "300"]) == 0
    assert "| agent |" in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} == {
        "summary.json", "summary.md", "per_tile.csv", "per_tile_paired.csv",
        "paired_tiles.png", "profile_discovery.png"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_seeds"] == 3 and summary["bootstrap"]["n_boot"] == 300
    assert [r["best_step"] for r in summary["runs"]] == [1000, 2000, 3000]
    tiles = pd.read_csv(out / "per_tile.csv")
    assert len(tiles) == 5 * len(METHODS) and (tiles["n_runs"] == 3).all()
    assert tiles.loc[tiles["tile_class"] == "empty", "discovery"].isna().all()
    paired = pd.read_csv(out / "per_tile_paired.csv")
    disc = paired[(paired["pair"] == "agent-lawnmower") & (paired["metric"] == "discovery")]
    assert len(disc) == 3 and (disc["ci_low"] <= disc["mean"]).all()
    assert (disc["mean"] <= disc["ci_high"]).all()
    assert (out / "paired_tiles.png").read_bytes()[:4] == b"\x89PNG"


def _git(repo: Path, *args: str) -> str:
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.org",
           "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@example.org"}
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True,
                          text=True, env=env).stdout.strip()


def test_dvc_experiments_are_read_from_their_git_refs(tmp_path: Path) -> None:
    """DVC 3 keeps a finished experiment as a commit on its baseline under
    ``refs/exps/<sha[:2]>/<sha[2:]>/<name>`` (checked with DVC 3.67); built here with plain Git."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "README").write_text("x")
    _git(repo, "add", "-A")
    _git(repo, "commit", "-qm", "baseline")
    base = _git(repo, "rev-parse", "HEAD")
    for run in _runs(2):
        _write_run(repo, run)
        _git(repo, "add", "-A")
        _git(repo, "commit", "-qm", run.name)
        _git(repo, "update-ref", f"refs/exps/{base[:2]}/{base[2:]}/{run.name}", "HEAD")
        _git(repo, "reset", "-q", "--hard", base)
    _git(repo, "update-ref", "refs/exps/celery/stash", base)  # the queue: not an experiment
    runs = read_dvc_experiments(repo)
    assert [r.name for r in runs] == ["run0", "run1"]
    assert [r.train_seed for r in runs] == [0, 1]
    assert runs[1].train_metrics == {"best_step": 2000}
    assert [r.name for r in read_dvc_experiments(repo, ["run1"])] == ["run1"]
    with pytest.raises(ValueError, match="no finished experiment 'nope'"):
        read_dvc_experiments(repo, ["nope"])
    # An experiment of another baseline: ambiguous until one is chosen.
    (repo / "README").write_text("y")
    _git(repo, "commit", "-qam", "new baseline")
    other = _git(repo, "rev-parse", "HEAD")
    _git(repo, "update-ref", f"refs/exps/{other[:2]}/{other[2:]}/late", f"refs/exps/{base[:2]}/"
         f"{base[2:]}/run0")
    with pytest.raises(ValueError, match="2 baselines"):
        read_dvc_experiments(repo)
    assert len(read_dvc_experiments(repo, baseline=base)) == 2
    assert main(["--dvc-exps", "--baseline", base, "--root", str(repo), "--n-boot", "100"]) == 0
    assert json.loads((repo / paths.STUDY_DIR / "summary.json").read_text())["n_seeds"] == 2
