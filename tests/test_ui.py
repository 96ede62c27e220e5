"""``cftool ui`` without a browser: its errors, what it writes into a store, what it prints, Ctrl-C.

The real server in a real browser is tests/test_ui_browser.py (slow); here the server is replaced
by a stand-in where the flow, not MLflow's UI, is under test.
"""

from __future__ import annotations

import inspect
import socket
import time

import pytest
from typer.testing import CliRunner

from cftool import tracking, ui
from cftool.cli import app

runner = CliRunner()


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A store with a filter's experiment made by an older cftool: one training run with summary
    metrics but no description and no run_kind, one evaluation run."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    c = tracking.client(uri)
    experiment_id = c.create_experiment("cftool-ui6", tags={"filter": "ui6"})
    old = c.create_run(experiment_id, run_name="sac-seed0", tags={"algorithm": "sac", "seed": "0"})
    run = tracking.TrackedRun(old.info.run_id, uri, experiment_id, "sac-seed0")
    run.log_metrics({"summary/success_pct": 75.0, "summary/ci_low_pct": 50.5, "summary/ci_high_pct": 90.0}, 400)
    run.log_metrics({"summary/env_steps": 400.0, "summary/eval_n": 8.0}, 400)
    run.finish("FINISHED")
    tracking.start_run("ui6", "eval-sac-seed0", tags={"run_kind": "evaluation"}, tracking_uri=uri).finish()
    return uri


def _one_line_error(result, code: int, *words: str) -> None:
    assert result.exit_code == code, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    for word in words:
        assert word in lines[0], lines[0]


def test_no_store_there_is_one_line_and_creates_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    result = runner.invoke(app, ["ui", "--no-browser"])
    _one_line_error(result, 1, "no tracking store", "mlflow.db")
    assert list(tmp_path.iterdir()) == []
    result = runner.invoke(app, ["ui", "--tracking-uri", f"sqlite:///{tmp_path}/nofolder/x.db"])
    _one_line_error(result, 1, "does not exist")
    (tmp_path / "notes.db").write_text("not a database")
    _one_line_error(runner.invoke(app, ["ui", "--tracking-uri", "sqlite:///notes.db"]), 1, "not a SQLite database")
    _one_line_error(runner.invoke(app, ["ui", "--tracking-uri", "bogus://x"]), 2, "unknown scheme")


def test_a_port_in_use_or_out_of_range_is_one_line_within_seconds(store):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        t0 = time.perf_counter()
        result = runner.invoke(app, ["ui", "--no-browser", "--port", str(port), "--tracking-uri", store])
        _one_line_error(result, 1, f"port {port}", "in use", "--port")
        assert time.perf_counter() - t0 < 10
    _one_line_error(runner.invoke(app, ["ui", "--port", "70000"]), 2, "1 to 65535")
    # nothing was written before the error: the old run still has no description
    old = next(r.data.tags for r in tracking.list_runs("ui6", store) if r.info.run_name == "sac-seed0")
    assert "mlflow.note.content" not in old and "run_kind" not in old


def test_an_unknown_filter_names_the_filters_there(store):
    # (an absolute URI: MLflow keeps one store per URI text, and sqlite:///mlflow.db was another test's folder)
    result = runner.invoke(app, ["ui", "--filter", "9p9z", "--no-browser", "--tracking-uri", store])
    _one_line_error(result, 1, "'9p9z'", "ui6")


def test_ui_url_has_no_built_in_port():
    assert inspect.signature(tracking.ui_url).parameters["server"].default is inspect.Parameter.empty
    url = tracking.ui_url("7", "http://127.0.0.1:23456", "cftool-evaluation")
    assert (
        url
        == "http://127.0.0.1:23456/#/experiments/7/runs?viewStateShareKey=cftool-evaluation&workflowType=machine_learning"
    )


class FakeServer:
    """Stands in for LocalTrackingServer: answers at once, then the user presses Ctrl-C."""

    instances: list["FakeServer"] = []

    def __init__(self, store, timeout=None, port=None, backend_uri=None):
        self.store, self.port, self.stopped = store, port or 41234, False
        self.process = self
        FakeServer.instances.append(self)

    def start(self):
        pass

    def wait(self, cancelled=None):
        return f"http://127.0.0.1:{self.port}"

    def poll(self):
        raise KeyboardInterrupt  # Ctrl-C while serving

    def log_tail(self):
        return ""

    def stop(self):
        self.stopped = True


def test_ui_brings_an_older_store_up_prints_the_views_and_stops_on_ctrl_c(store, monkeypatch):
    from cftool import tracking_server

    monkeypatch.setattr(tracking_server, "LocalTrackingServer", FakeServer)
    opened = []
    monkeypatch.setattr(ui, "open_in_browser", lambda url: opened.append(url) or True)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)  # as the other commands take it
    result = runner.invoke(app, ["ui", "--filter", "ui6"])
    assert result.exit_code == 0, result.output
    server = FakeServer.instances[-1]
    assert server.stopped and str(server.store).endswith("mlflow.db")
    assert ui.PORT_RANGE[0] <= server.port < ui.PORT_RANGE[1]  # the store's own port, not 5000
    experiment = tracking.client(store).get_experiment_by_name("cftool-ui6")
    url = tracking.ui_url(experiment.experiment_id, f"http://127.0.0.1:{server.port}")
    assert f"Training runs on ui6 (2 runs): {url}" in result.output
    assert opened == [url] and "Stopped." in result.output
    assert "viewStateShareKey=cftool-evaluation" in result.output
    # the experiment: model training, the cftool views; the old run: a description and its run_kind
    tags = experiment.tags
    assert tags["mlflow.experimentKind"] == "custom_model_development" and "mlflow.sharedViewState.cftool" in tags
    old = next(r.data.tags for r in tracking.list_runs("ui6", store) if r.info.run_name == "sac-seed0")
    assert old["run_kind"] == "training"
    assert old["mlflow.note.content"].startswith("**Success 75.00 %** (95 % interval 50.50–90.00 %) on 8 evaluation")
    # the same store, the same port (the browser's memory of the UI's settings is per address)
    assert ui.preferred_port(store) == server.port
    result = runner.invoke(app, ["ui", "--no-browser"])
    assert result.exit_code == 0 and FakeServer.instances[-1].port == server.port
