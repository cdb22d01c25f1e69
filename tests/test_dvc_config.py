"""The project's DVC configuration: a default remote that works out of the box, offline plots."""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DVC = Path(sys.executable).with_name("dvc")


def _config() -> configparser.ConfigParser:
    parser = configparser.ConfigParser()
    parser.read(REPO / ".dvc" / "config")
    return parser


def test_default_remote_is_a_folder_beside_the_clone() -> None:
    config = _config()
    name = config["core"]["remote"]
    url = config[f"'remote \"{name}\"'"]["url"]
    assert "://" not in url and not os.path.isabs(url), url
    # Relative to .dvc/: the folder sits next to the repository, outside it.
    resolved = (REPO / ".dvc" / url).resolve()
    assert resolved.parent == REPO.parent and resolved.name == "floodrl-dvc-remote"


def test_plots_template_renders_without_the_cdn_scripts() -> None:
    template = REPO / ".dvc" / _config()["plots"]["html_template"]
    text = template.read_text()
    assert "{plot_divs}" in text  # where DVC puts the plots
    assert "{scripts}" not in text  # DVC's CDN <script> tags are never inserted
    for bundle in ("vega.min.js", "vega-lite.min.js", "vega-embed.min.js"):
        assert f'src="../.dvc/plots/vendor/{bundle}"' in text
    assert "/.dvc/plots/vendor/" in (REPO / ".gitignore").read_text().splitlines()
    assert "/dvc_plots/" in (REPO / ".gitignore").read_text().splitlines()


@pytest.mark.slow
@pytest.mark.skipif(not DVC.is_file() or shutil.which("git") is None, reason="needs dvc and git")
def test_push_and_pull_with_the_project_config(tmp_path: Path) -> None:
    """A real ``dvc push`` / ``dvc pull`` through the committed config, in a scratch repo."""
    repo = tmp_path / "clone"
    repo.mkdir()

    def run(*args: str | Path) -> str:
        done = subprocess.run([str(a) for a in args], cwd=repo, check=True, text=True,
                              capture_output=True, env={**os.environ, "DVC_NO_ANALYTICS": "1"})
        return done.stdout + done.stderr

    run("git", "init", "-q")
    run(DVC, "init", "-q")
    shutil.copy(REPO / ".dvc" / "config", repo / ".dvc" / "config")
    (repo / ".dvc" / "plots").mkdir()
    shutil.copy(REPO / ".dvc" / "plots" / "template.html", repo / ".dvc" / "plots")
    (repo / "data.txt").write_text("flood\n")
    run(DVC, "add", "-q", "data.txt")
    assert "1 file pushed" in run(DVC, "push")
    assert any((tmp_path / "floodrl-dvc-remote").rglob("*")), "nothing in the remote folder"
    (repo / "data.txt").unlink()
    shutil.rmtree(repo / ".dvc" / "cache")
    run(DVC, "pull", "-q")
    assert (repo / "data.txt").read_text() == "flood\n"


HPO_OUTS = ("reports/hpo/", "models/hpo_agent.zip")


@pytest.mark.skipif(not DVC.is_file() or shutil.which("git") is None, reason="needs dvc and git")
def test_status_of_a_fresh_clone_says_nothing_of_the_unrun_search(tmp_path: Path) -> None:
    """``hpo/`` is a DVC project of its own: the root's ``dvc status`` leaves the never-run
    search out, while ``dvc --cd hpo status`` still sees its stage (and its missing outputs)."""
    repo = tmp_path / "clone"
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        if (REPO / rel).is_file() and not rel.startswith(("reports/hpo/", "models/")):
            (repo / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, repo / rel)
    env = {**os.environ, "DVC_NO_ANALYTICS": "1", "GIT_AUTHOR_NAME": "t",
           "GIT_AUTHOR_EMAIL": "t@example.org", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@example.org"}

    def run(*args: str | Path) -> str:
        done = subprocess.run([str(a) for a in args], cwd=repo, text=True, capture_output=True,
                              env=env, timeout=300, check=False)
        assert done.returncode == 0, done.stdout + done.stderr
        return done.stdout + done.stderr

    run("git", "init", "-q")
    run("git", "add", "-A")
    run("git", "commit", "-qm", "clone")
    root_status = run(DVC, "status")
    assert "tiles" in root_status  # the default pipeline's own outputs are missing, as they are
    assert not [line for line in root_status.splitlines() if any(o in line for o in HPO_OUTS)]
    assert "hpo/dvc.yaml" not in root_status
    hpo_status = run(DVC, "--cd", "hpo", "status")
    assert "reports/hpo/trials.csv" in hpo_status and "models/hpo_agent.zip" in hpo_status
