"""``cftool ui`` in a real headless browser: the page it prints lists the training runs and their success.

A store of two tiny SAC seeds (one multi-seed training) and one evaluation run, ``cftool ui`` on it
(a subprocess, as a user starts it), then Debian's chromium driven by playwright: the printed URL
must open on the model-training side with the two training runs, their env steps and success, not
the evaluation run; the description's link opens the evaluation runs; a run's page shows the
summary; Ctrl-C stops the server. Screenshots go to docs/images/ (committed, for the README).

Needs ``apt-get install chromium`` and ``pip install playwright`` (no ``playwright install``: the
browser builds it downloads are not reachable here); skipped with the reason otherwise. Slow: the
trainings and the server's start take minutes on the busy 2-core machine.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cftool.cli import app

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
#: The text of each row of the run table (its grid splits a row into a pinned part and the rest: joined by row id).
ROWS = """() => { const out = {}; document.querySelectorAll('[role=row]').forEach(r => {
  const id = r.getAttribute('row-id') || r.getAttribute('row-index'); if (id === null) return;
  out[id] = (out[id] || '') + ' ' + r.innerText; }); return Object.values(out); }"""
IMAGES = Path(__file__).resolve().parent.parent / "docs" / "images"
TINY_SAC = ["--filter", "6p2z", "--eval-n", "4", "--net-arch", "16", "--buffer-size", "2000", "--no-progress"]
TINY_SAC += ["--threads", "1", "--steps", "200", "--eval-every", "100"]
runner = CliRunner()


@pytest.fixture
def store(tmp_path, monkeypatch):
    """Two tiny training runs (``--seeds 0-1``, with their parent) and an evaluation run in ./mlflow.db."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    result = runner.invoke(app, ["train-sac", *TINY_SAC, "--seeds", "0-1"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["evaluate", "--run", "sac-seed0", "--filter", "6p2z", "-n", "8"])
    assert result.exit_code == 0, result.output
    return tmp_path


def _start_ui(folder: Path) -> tuple[subprocess.Popen, list[str]]:
    """``cftool ui --no-browser`` in ``folder``; its stdout lines collect in the returned list."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parent.parent)] + sys.path)}
    env.pop("MLFLOW_TRACKING_URI", None)
    process = subprocess.Popen(
        [sys.executable, "-m", "cftool", "ui", "--no-browser", "--filter", "6p2z"],
        cwd=folder,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True).start()
    return process, lines


def _wait_for(lines: list[str], pattern: str, process: subprocess.Popen, timeout: float = 400.0) -> re.Match:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in list(lines):
            if m := re.search(pattern, line):
                return m
        assert process.poll() is None, "".join(lines)
        time.sleep(0.5)
    raise AssertionError(f"no line matching {pattern!r} within {timeout:g} s: {''.join(lines)}")


def _refused(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    except OSError:
        return True
    return False


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium browser (Debian: apt-get install chromium)")
def test_the_printed_url_lists_the_training_runs_and_their_success(store):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    from cftool import tracking

    uri = f"sqlite:///{store}/mlflow.db"
    runs = {r.info.run_name: r for r in tracking.list_runs("6p2z", uri)}
    assert {"sac-seed0", "sac-seed1", "sac-seeds0,1", "eval-sac-seed0"} <= set(runs)
    process, lines = _start_ui(store)
    try:
        url = _wait_for(lines, r"Training runs on 6p2z \(\d+ runs\): (\S+)", process).group(1)
        port = int(re.search(r":(\d+)/", url).group(1))
        assert port != 5000 and "workflowType=machine_learning" in url
        IMAGES.mkdir(parents=True, exist_ok=True)
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
            page = browser.new_page(viewport={"width": 1600, "height": 640})
            page.goto(url)
            for name in ("sac-seed0", "sac-seed1"):
                page.get_by_text(name, exact=True).first.wait_for(timeout=120_000)
            close = page.get_by_role("button", name="Close")
            if close.count():  # MLflow's assistant panel opens itself on a first visit
                close.first.click()
            time.sleep(1.0)
            text = page.inner_text("body")
            assert "Send your first trace" not in text and "Welcome" not in text  # not the GenAI pages
            rows = page.evaluate(ROWS)
            for name in ("sac-seed0", "sac-seed1"):  # the training runs: steps and success with its interval
                row = next(r for r in rows if name in r.split())
                metrics = runs[name].data.metrics
                cells = row.split()
                assert "sac" in cells and "sb3-default" in cells and name[-1] in cells, row
                for key in ("summary/env_steps", "summary/success_pct", "summary/ci_low_pct", "summary/ci_high_pct"):
                    assert f"{metrics[key]:g}" in cells, (key, row)
            assert "eval-sac-seed0" not in text and "sac-seeds0,1" not in text, text  # evaluation, parent: a click away
            page.screenshot(path=str(IMAGES / "ui-training-runs.png"))

            with page.context.expect_page() as opened:  # the description's links open a tab of their own
                page.get_by_role("link", name="evaluation runs").first.click()
            evaluations = opened.value
            evaluations.set_viewport_size({"width": 1600, "height": 640})
            evaluations.get_by_text("eval-sac-seed0", exact=True).first.wait_for(timeout=60_000)
            assert not [r for r in evaluations.evaluate(ROWS) if "sac-seed1" in r.split()]
            evaluations.screenshot(path=str(IMAGES / "ui-evaluation-runs.png"))
            evaluations.close()

            page.get_by_text("sac-seed0", exact=True).first.click()  # a run's page: its summary
            summary = page.get_by_text(re.compile(r"Success \d+\.\d\d % \(95 % interval")).first
            summary.wait_for(timeout=60_000)
            success = runs["sac-seed0"].data.metrics["summary/success_pct"]
            assert f"Success {success:.2f} %" in summary.inner_text()
            # MLflow opens a run on its GenAI side unless the sidebar switch says Model training (remembered
            # per browser and address): then the description, the summary, comes first.
            run_page = page.url
            page.get_by_text("Model training", exact=True).first.click()  # goes to the experiment's page
            page.wait_for_timeout(2000)
            page.goto(run_page)  # the same address as the click gave: the browser remembers the side
            page.get_by_text("Description", exact=True).first.wait_for(timeout=60_000)
            time.sleep(1.0)
            description = page.get_by_text("Description", exact=True).first.bounding_box()
            metrics_box = page.get_by_text(re.compile(r"^Metrics \(\d+\)$")).first.bounding_box()
            assert description["y"] < metrics_box["y"]
            page.screenshot(path=str(IMAGES / "ui-run-page.png"))
            browser.close()
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)  # Ctrl-C
        code = process.wait(60)
    assert code == 0, "".join(lines)
    assert "Stopped." in "".join(lines) and _refused(port)
