"""Transient tracking-server errors are retried, MLflow's telemetry is off, no child run is left RUNNING.

Issue 37: ``--seeds 0-1 --parallel 2`` lost a seed to ``MlflowException: API request to …/runs/log-batch
failed with exception '_MLFLOW_TELEMETRY_SESSION_ID'`` (MLflow 3.18's telemetry thread, offline,
deletes that environment variable while a request reads it) and left a child RUNNING. The slow
end-to-end test with Ray is in tests/test_parallel_retry.py.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from cftool import tracking

TELEMETRY_ERROR = (
    "API request to http://127.0.0.1:41234/api/2.0/mlflow/runs/log-batch failed with exception "
    "'_MLFLOW_TELEMETRY_SESSION_ID'"
)


@pytest.fixture
def uri(tmp_path, monkeypatch):
    monkeypatch.setattr(tracking, "_TRANSIENT_DELAY_S", 0.0)
    return f"sqlite:///{tmp_path}/mlflow.db"


def _failing(monkeypatch, c, errors):
    """Make ``c.log_batch`` raise ``errors`` one after another, then work; returns the call count."""
    calls = {"n": 0}
    original = c.log_batch

    def log_batch(*args, **kwargs):
        calls["n"] += 1
        if errors:
            raise errors.pop(0)
        return original(*args, **kwargs)

    monkeypatch.setattr(c, "log_batch", log_batch)
    return calls


def test_a_server_error_in_the_middle_of_a_training_is_retried(uri, monkeypatch):
    from mlflow.exceptions import MlflowException, RestException

    run = tracking.start_run("retry6", "sac-seed0", tracking_uri=uri)
    server_error = RestException(
        {"error_code": "INTERNAL_ERROR", "message": "KeyError: '_MLFLOW_TELEMETRY_SESSION_ID'"}
    )
    assert server_error.get_http_status_code() == 500
    errors = [MlflowException(TELEMETRY_ERROR), server_error, ConnectionResetError(104, "Connection reset by peer")]
    calls = _failing(monkeypatch, run.client, errors)
    run.log_metrics({"eval/success_rate": 0.5}, step=100)
    assert calls["n"] == 4
    assert run.metric_history("eval/success_rate") == [(100, 0.5)]  # logged once


def test_an_error_about_the_call_is_not_retried_and_a_lasting_one_gives_up(uri, monkeypatch):
    from mlflow.exceptions import MlflowException, RestException

    run = tracking.start_run("retry6", "sac-seed1", tracking_uri=uri)
    bad = RestException({"error_code": "INVALID_PARAMETER_VALUE", "message": "bad metric"})
    calls = _failing(monkeypatch, run.client, [bad])
    with pytest.raises(RestException):
        run.log_metrics({"x": 1.0}, step=1)
    assert calls["n"] == 1
    calls = _failing(monkeypatch, run.client, [MlflowException(TELEMETRY_ERROR) for _ in range(10)])
    with pytest.raises(MlflowException, match="failed with exception"):
        run.log_metrics({"x": 1.0}, step=1)
    assert calls["n"] == tracking._TRANSIENT_ATTEMPTS
    assert not tracking.is_transient(RuntimeError("no such run"))


def test_mlflow_telemetry_is_off_in_cftool_and_its_tracking_server(tmp_path, monkeypatch):
    # A process as a user starts it: no pytest or CI variables (MLflow turns telemetry off for those itself).
    env = {k: v for k, v in os.environ.items() if k not in ("PYTEST_CURRENT_TEST", "CI", "MLFLOW_DISABLE_TELEMETRY")}
    code = (
        "import cftool.tracking, mlflow\n"
        "from mlflow.telemetry.client import get_telemetry_client\n"
        "print('telemetry', get_telemetry_client())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "telemetry None" in out.stdout

    from cftool import tracking_server

    seen = {}

    class Popen:
        def __init__(self, command, env, **kwargs):
            seen["env"] = env

    monkeypatch.setattr(tracking_server.subprocess, "Popen", Popen)
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "false")  # even against a user's setting: the server's own
    server = tracking_server.LocalTrackingServer(tmp_path / "mlflow.db")
    server.start()
    server._cleanup()
    assert seen["env"]["MLFLOW_DISABLE_TELEMETRY"] == "true" and seen["env"]["DO_NOT_TRACK"] == "true"


def test_children_left_running_by_their_workers_are_ended(uri):
    from cftool.multiseed import PARENT_RUN_TAG, open_parent
    from cftool.parallel import _Driver

    parent, _ = open_parent("sac", "sb3-default", "retry6", [0, 1], uri)
    children = [
        tracking.start_run("retry6", f"sac-seed{s}", tags={PARENT_RUN_TAG: parent.run_id, "seed": s}, tracking_uri=uri)
        for s in (0, 1)
    ]
    other = tracking.start_run("retry6", "sac-seed0", tracking_uri=uri)  # not a child: left alone
    children[1].finish("FINISHED")
    driver = object.__new__(_Driver)  # the driver's state that end_children reads, without Ray
    driver.parent, driver.uri = parent, uri
    driver.end_children(0, "FAILED")
    assert [c.get().info.status for c in children] == ["FAILED", "FINISHED"]
    assert other.get().info.status == "RUNNING"
