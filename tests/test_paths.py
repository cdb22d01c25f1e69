"""``dvc.yaml`` and :mod:`floodrl.paths` spell every stage path alike (one source of truth)."""

from __future__ import annotations

from pathlib import Path, PurePosixPath
from typing import Any

import pytest
import yaml

from floodrl import paths

REPO = Path(__file__).resolve().parents[1]
STAGES = ("params", "fetch", "vectors", "tiles", "train", "evaluate", "figures")
# Paths of floodrl.paths that no DVC stage declares, on purpose.
UNDECLARED = {
    paths.CACHE_DIR,  # download cache shared between runs (git-ignored, never a DVC output)
    paths.HPO_DIR,  # the search's own folder: its study and trial work folders follow
    paths.HPO_DB,  # the Optuna study persists between runs of the search
    paths.HPO_WORK_DIR,  # trial work folders, likewise
    paths.DIAGNOSIS,  # pipeline/diagnose.py reads the train stage's models; no stage
    paths.STUDY_DIR,  # pipeline/study.py aggregates DVC experiments; no stage of one run
}


def _entries(items: list[Any]) -> list[str]:
    """Paths of a ``deps``/``outs``/``metrics``/``plots`` list (strings or one-key mappings)."""
    out = []
    for item in items:
        out.extend([item] if isinstance(item, str) else list(item))
    return out


def _declared(dvc_file: Path, stages: tuple[str, ...] | None = None) -> set[PurePosixPath]:
    """Every data path (not code) a DVC file's stages read or write, relative to the repository."""
    spec = yaml.safe_load(dvc_file.read_text())
    found: set[PurePosixPath] = set()
    for name, stage in spec["stages"].items():
        if stages is not None and name not in stages:
            continue
        base = (dvc_file.parent / stage.get("wdir", ".")).resolve().relative_to(REPO)
        for key in ("deps", "outs", "metrics", "plots"):
            found |= {PurePosixPath(base / p) for p in _entries(stage.get(key, []))}
    for key in ("metrics", "plots"):
        found |= {PurePosixPath(p) for p in _entries(spec.get(key, [])) if "/" in p}
    return {p for p in found if p.suffix != ".py"}


def _defined() -> set[PurePosixPath]:
    """Every path :mod:`floodrl.paths` defines, spelled as POSIX paths."""
    defined = {value for value in vars(paths).values() if isinstance(value, Path)}
    defined |= {paths.tile_store(split) for split in paths.SPLITS}
    defined |= {paths.run_record(stage) for stage in ("train", "evaluate", "figures")}
    defined |= {paths.FIGURES_DIR / name for name in paths.FIGURE_FILES.values()}
    return {PurePosixPath(p.as_posix()) for p in defined}


def _covers(path: PurePosixPath, declared: set[PurePosixPath]) -> bool:
    """Whether ``path`` is declared, lies in a declared folder or is a folder of declared paths."""
    return any(path == d or d in path.parents or path in d.parents for d in declared)


def test_every_pipeline_path_of_dvc_yaml_is_one_of_floodrl_paths() -> None:
    stray = _declared(REPO / "dvc.yaml", STAGES) - _defined()
    assert not stray, f"dvc.yaml spells paths that floodrl.paths does not define: {sorted(stray)}"


def test_every_hpo_path_of_hpo_dvc_yaml_is_one_of_floodrl_paths() -> None:
    stray = _declared(REPO / "hpo" / "dvc.yaml") - _defined()
    assert not stray, f"hpo/dvc.yaml spells paths floodrl.paths does not define: {sorted(stray)}"


@pytest.mark.parametrize("path", sorted(_defined() - {PurePosixPath(p.as_posix())
                                                       for p in UNDECLARED}), ids=str)
def test_every_path_of_floodrl_paths_is_declared_to_dvc(path: PurePosixPath) -> None:
    declared = _declared(REPO / "dvc.yaml") | _declared(REPO / "hpo" / "dvc.yaml")
    assert _covers(path, declared), f"{path}: defined in floodrl.paths, declared by no DVC stage"


def test_the_stages_write_where_dvc_yaml_says() -> None:
    spec = yaml.safe_load((REPO / "dvc.yaml").read_text())
    outs = {name: set(_entries(stage.get("outs", [])))
            for name, stage in spec["stages"].items()}
    assert {paths.MODEL.as_posix(), paths.CLONE.as_posix(), paths.PRIOR.as_posix(),
            paths.CHECKPOINTS.as_posix(),
            paths.TRAIN_HISTORY.as_posix(), paths.TRAIN_METRICS.as_posix(),
            paths.run_record("train").as_posix()} == outs["train"]
    assert {paths.BASELINES_DIR.as_posix(), paths.EPISODES.as_posix(), paths.CURVES.as_posix(),
            paths.DISCOVERY_CURVE.as_posix(), paths.METRICS.as_posix(), paths.HEADLINE.as_posix(),
            paths.PAIRED.as_posix(),
            paths.DECOMPOSITION.as_posix(), paths.DECOMPOSITION_MD.as_posix(),
            paths.run_record("evaluate").as_posix()} == outs["evaluate"]
    assert ({(paths.FIGURES_DIR / name).as_posix() for name in paths.FIGURE_FILES.values()}
            | {paths.run_record("figures").as_posix()}) == outs["figures"]
    assert {paths.tile_store(split).as_posix() for split in paths.SPLITS} | {
        paths.TILE_INDEX.as_posix(), paths.TILES_METRICS.as_posix(),
        paths.FIG1_TILE.as_posix()} == outs["tiles"]
    assert {paths.VECTORS.as_posix(), paths.FUSION_METRICS.as_posix()} == outs["vectors"]
    assert {paths.RAW_DIR.as_posix()} == outs["fetch"]
    assert {paths.PARAMS_OK.as_posix()} == outs["params"]


def test_every_stage_depends_on_the_params_stamp() -> None:
    """DVC runs ``params`` (all of params.yaml validated) before any stage deletes outputs."""
    spec = yaml.safe_load((REPO / "dvc.yaml").read_text())
    assert list(spec["stages"])[0] == "params"
    assert spec["stages"]["params"]["params"] == [{"params.yaml": None}]
    for name, stage in spec["stages"].items():
        if name != "params":
            assert paths.PARAMS_OK.as_posix() in _entries(stage["deps"]), name


def test_relative_given_paths_resolve_in_dvc_temp_experiments(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Inside ``.dvc/tmp/exps/<tmp>`` a relative path is tried against the root, then against
    the workspace DVC copied (``$DVC_ROOT``, or the folder above ``.dvc/tmp/exps``)."""
    workspace = tmp_path / "repo"
    temp = workspace / ".dvc" / "tmp" / "exps" / "tmpab12cd34"
    temp.mkdir(parents=True)
    given = "../shared/data/ems"
    monkeypatch.delenv(paths.DVC_ROOT_ENV, raising=False)
    assert paths.workspace_root(workspace) is None
    assert paths.given_path_candidates(given, workspace) == [workspace / given]
    assert paths.workspace_root(temp) == workspace.resolve()
    assert paths.given_path_candidates(given, temp) == [temp / given,
                                                        workspace.resolve() / given]
    # $DVC_ROOT names the original repository (DVC sets it for --temp and queued runs).
    monkeypatch.setenv(paths.DVC_ROOT_ENV, str(workspace))
    assert paths.workspace_root(temp) == workspace.resolve()
    # A stage run in the workspace itself: DVC_ROOT is the root, nothing else to try.
    assert paths.workspace_root(workspace) is None
    # An absolute path is itself.
    assert paths.given_path_candidates(tmp_path / "x", temp) == [tmp_path / "x"]
