"""``--parallel``: a seed whose training raised (a tracking-server error) is retried once, nothing left RUNNING.

The error is injected into the Ray workers through a ``sitecustomize`` module on their PYTHONPATH
(they inherit the driver's environment): seed 0's first training raises when it logs its evaluation
at step 200, and ending its run as FAILED fails too, so its run is left RUNNING, as in issue 37.
The driver must end that run, resume the seed from its checkpoint into the same run and finish.
Slow: Ray and the tracking server start in about a minute on the busy 2-core machine.
"""

from __future__ import annotations

import os
import textwrap

import pytest
from typer.testing import CliRunner

from cftool.cli import app

runner = CliRunner()
TINY_SAC = ["--filter", "6p2z", "--eval-n", "4", "--net-arch", "16", "--buffer-size", "2000", "--no-progress"]
TINY_SAC += ["--threads", "1", "--steps", "200", "--eval-every", "100"]

INJECT = textwrap.dedent(
    '''
    """Test injection (tests/test_parallel_retry.py): seed 0 raises once at its step-200 evaluation."""
    import os
    from pathlib import Path

    _MARKER = os.environ.get("CFTOOL_TEST_INJECT")
    if _MARKER:
        from cftool import tracking

        _log_metrics, _finish = tracking.TrackedRun.log_metrics, tracking.TrackedRun.finish

        def log_metrics(self, metrics, step):
            marker = Path(_MARKER)
            if self.name == "sac-seed0" and step >= 200 and "eval/success_rate" in metrics and not marker.exists():
                marker.write_text("raised")
                raise RuntimeError("injected: the tracking server answered 500")
            return _log_metrics(self, metrics, step)

        def finish(self, status="FINISHED"):
            marker = Path(_MARKER)
            if status == "FAILED" and marker.exists() and marker.read_text() == "raised":
                marker.write_text("left running")
                raise RuntimeError("injected: the run could not be ended")
            return _finish(self, status)

        tracking.TrackedRun.log_metrics = log_metrics
        tracking.TrackedRun.finish = finish
    '''
)


@pytest.mark.slow
def test_a_seed_whose_training_raised_is_retried_once_and_nothing_is_left_running(tmp_path, monkeypatch):
    from mlflow.entities import ViewType

    from cftool import tracking

    inject = tmp_path / "inject"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(INJECT)
    marker = tmp_path / "marker"
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(inject), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("CFTOOL_TEST_INJECT", str(marker))
    result = runner.invoke(app, ["train-sac", *TINY_SAC, "--seeds", "0-1", "--parallel", "2"])
    output = result.output  # stdout and stderr, interleaved
    assert result.exit_code == 0, output
    assert marker.read_text() == "left running", output  # the injection ran, in a worker, both parts
    said = " ".join(output.split())  # the console wraps long lines
    assert "Seed 0 raised RuntimeError: injected: the tracking server answered 500; retrying it once" in said

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    c = tracking.client(uri)
    experiment = c.get_experiment_by_name("cftool-6p2z")
    runs = c.search_runs([experiment.experiment_id], run_view_type=ViewType.ALL)
    assert not [r.info.run_name for r in runs if r.info.status == "RUNNING"]
    parent = next(r for r in runs if r.data.tags.get("run_kind") == "parent")
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert parent.info.status == "FINISHED"
    active = {r.data.tags["seed"]: r for r in children if r.info.lifecycle_stage == "active"}
    assert sorted(active) == ["0", "1"] and all(r.info.status == "FINISHED" for r in active.values())
    assert active["0"].data.tags["cftool.checkpoint"] == "checkpoints/step-000000200"
    assert parent.data.tags["child.0"] == active["0"].info.run_id
