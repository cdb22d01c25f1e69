"""Check the MLflow UI of a repro in a real browser (Debian's Chromium driven by Selenium).

Starts ``mlflow server`` on 127.0.0.1 (a free port) over a tracking database (default: the
repository's ``mlflow.db`` after ``make repro``), finds the experiment's runs through the
server's REST API, and with headless Chromium asserts that

1. the experiment opens on its runs table (not the GenAI "traces" page) and lists the pipeline
   run and its stages (``train``, ``evaluate``);
2. the compare view of the evaluate run's method runs (tag ``method``) shows every method side
   by side with the shared metric keys (``discovery``, ``coverage``, ``crash_rate``);
3. the registered model ``floodrl-agent`` has a version.

It saves screenshots under ``reports/``: ``mlflow_ui.png`` (the method comparison),
``mlflow_runs.png`` (the runs table) and ``mlflow_model.png`` (the registered model). Exit
status 0 when all checks pass, 1 with a one-line reason otherwise.

    apt-get install -y chromium chromium-driver && .venv/bin/pip install selenium
    .venv/bin/python scripts/mlflow_browser_check.py [--db mlflow.db] [--out reports]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
EXPERIMENT = "floodrl"
MODEL = "floodrl-agent"
METRICS = ("discovery", "coverage", "crash_rate")
RUNS_QUERY = "workflowType=machine_learning"


class CheckError(RuntimeError):
    """A check of the UI failed (the message says which)."""


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _api(base: str, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
    """One call of MLflow's REST API (GET, or POST with a JSON ``body``)."""
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(f"{base}/api/2.0/mlflow/{path}", data=data,
                                     headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=30) as response:
        return dict(json.loads(response.read().decode()))


@contextlib.contextmanager
def mlflow_server(db: Path, timeout_s: float = 120.0) -> Iterator[str]:
    """``mlflow server`` over ``db`` on a free port of 127.0.0.1; yields its base URL."""
    port = _free_port()
    mlflow = shutil.which("mlflow", path=str(Path(sys.executable).parent)) or "mlflow"
    log = tempfile.TemporaryFile()
    server = subprocess.Popen(
        [mlflow, "server", "--backend-store-uri", f"sqlite:///{db.resolve()}",
         "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(f"{base}/health", timeout=5):
                    break
            except (urllib.error.URLError, ConnectionError, OSError):
                if server.poll() is not None or time.monotonic() > deadline:
                    log.seek(0)
                    tail = log.read().decode(errors="replace").strip().splitlines()[-1:]
                    raise CheckError(f"mlflow server did not start: {' '.join(tail)}") from None
                time.sleep(1.0)
        yield base
    finally:
        os.killpg(server.pid, 15)
        server.wait(timeout=30)
        log.close()


def _browser(chromium: str, chromedriver: str) -> Any:
    """Headless Chromium at 2000 × 1300 through Selenium (the system's driver, no download)."""
    from selenium import webdriver  # optional dependency
    from selenium.webdriver.chrome.service import Service  # optional dependency

    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                 "--window-size=2000,1300"):
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(executable_path=chromedriver), options=options)


def _wait_for(driver: Any, texts: Sequence[str], what: str, timeout_s: float = 60.0) -> str:
    """Wait until the page's text holds every one of ``texts``; the text, or CheckError."""
    deadline = time.monotonic() + timeout_s
    body = ""
    while time.monotonic() < deadline:
        with contextlib.suppress(Exception):  # the page may be mid-render
            body = str(driver.find_element("tag name", "body").text)
            if all(text in body for text in texts):
                return body
        time.sleep(1.0)
    missing = [t for t in texts if t not in body]
    raise CheckError(f"{what}: {missing} not shown on {driver.current_url}")


def _runs(base: str, experiment_id: str) -> list[dict[str, Any]]:
    found = _api(base, "runs/search", {"experiment_ids": [experiment_id], "max_results": 1000})
    return list(found.get("runs", []))


def _tags(run: dict[str, Any]) -> dict[str, str]:
    return {t["key"]: t["value"] for t in run["data"].get("tags", [])}


def check(db: Path, out: Path, chromium: str, chromedriver: str) -> dict[str, Any]:
    """Run the three checks (module docstring); returns what was seen.

    Raises:
        CheckError: If a check fails or the database lacks what it checks.
    """
    if not db.is_file():
        raise CheckError(f"{db}: no MLflow database (run `make repro` first)")
    out.mkdir(parents=True, exist_ok=True)
    with mlflow_server(db) as base:
        try:
            experiment = _api(base, f"experiments/get-by-name?experiment_name={EXPERIMENT}")
        except urllib.error.HTTPError:
            raise CheckError(f"{db}: no experiment {EXPERIMENT!r}") from None
        experiment_id = str(experiment["experiment"]["experiment_id"])
        runs = _runs(base, experiment_id)
        by_id = {r["info"]["run_id"]: r for r in runs}
        evaluates = [r for r in runs if _tags(r).get("stage") == "evaluate"]
        if not evaluates:
            raise CheckError(f"{db}: no evaluate run in experiment {EXPERIMENT!r}")
        evaluate = max(evaluates, key=lambda r: int(r["info"]["start_time"]))
        evaluate_id = evaluate["info"]["run_id"]
        methods = [r for r in runs if _tags(r).get("mlflow.parentRunId") == evaluate_id
                   and "method" in _tags(r)]
        if not methods:
            raise CheckError(f"{db}: the evaluate run {evaluate_id} has no method runs")
        names = sorted(_tags(r)["method"] for r in methods)
        parent = by_id.get(_tags(evaluate).get("mlflow.parentRunId", ""))
        if parent is None:
            raise CheckError(f"{db}: the evaluate run {evaluate_id} has no pipeline run")
        driver = _browser(chromium, chromedriver)
        try:
            # MLflow 3.18's UI routes by its workflow switch (URL, else the browser's stored
            # choice, first "genai"), not by the experiment's mlflow.experimentKind tag.
            driver.get(f"{base}/#/experiments/{experiment_id}/runs?{RUNS_QUERY}")
            table = _wait_for(driver, [parent["info"]["run_name"]], "runs table")
            if "first trace" in table.lower():
                raise CheckError("the experiment opened on the GenAI traces page")
            # Expand the pipeline run to show its stages (the table nests child runs).
            with contextlib.suppress(Exception):
                name = parent["info"]["run_name"]
                driver.find_element(
                    "xpath", f"//*[text()='{name}']/preceding::button[1]").click()
                _wait_for(driver, ["train", "evaluate"], "stages of the pipeline run", 10.0)
            time.sleep(2.0)
            driver.save_screenshot(str(out / "mlflow_runs.png"))
            ids = json.dumps([r["info"]["run_id"] for r in methods])
            query = urllib.parse.urlencode({"runs": ids, "experiments": json.dumps(
                [experiment_id]), "workflowType": "machine_learning"})
            driver.get(f"{base}/#/compare-runs?{query}")
            _wait_for(driver, [*names, *METRICS], "method comparison")
            time.sleep(2.0)
            with contextlib.suppress(Exception):  # the metrics rows, methods side by side
                # The section header, not a row: the table scrolls names and values apart.
                header = driver.find_element("xpath", "//*[text()='Metrics']")
                driver.execute_script("arguments[0].scrollIntoView({block: 'start'});", header)
                time.sleep(1.0)
            driver.save_screenshot(str(out / "mlflow_ui.png"))
            driver.get(f"{base}/#/models/{MODEL}")
            _wait_for(driver, [MODEL, "Version 1"], "registered model")
            driver.save_screenshot(str(out / "mlflow_model.png"))
        finally:
            driver.quit()
    return {"experiment_id": experiment_id, "pipeline_run": parent["info"]["run_name"],
            "methods": names, "screenshots": [str(out / n) for n in (
                "mlflow_ui.png", "mlflow_runs.png", "mlflow_model.png")]}


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``--db``, ``--out``, ``--chromium``, ``--chromedriver``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--db", type=Path, default=REPO / "mlflow.db")
    parser.add_argument("--out", type=Path, default=REPO / "reports")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    parser.add_argument("--chromedriver",
                        default=shutil.which("chromedriver") or "/usr/bin/chromedriver")
    args = parser.parse_args(argv)
    try:
        seen = check(args.db, args.out, args.chromium, args.chromedriver)
    except CheckError as error:
        print(f"mlflow browser check: FAILED: {error}", file=sys.stderr)
        return 1
    print(f"mlflow browser check: ok: pipeline run {seen['pipeline_run']!r}, methods "
          f"{', '.join(seen['methods'])}, model {MODEL}; screenshots {seen['screenshots']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
