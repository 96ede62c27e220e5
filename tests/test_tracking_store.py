"""``cftool.tracking`` as ``mlflow ui`` users and failed starts meet it, on real SQLite stores in
temporary folders: the experiment's kind, description and run-table view, the summary metrics,
name lookup that skips runs without a checkpoint, :func:`check_store` on unusable URIs (each in
well under 10 s, creating nothing), and two processes creating one new store at once.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import textwrap
import time
from types import SimpleNamespace

import pytest

from cftool import tracking


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One SQLite store for the module (creating its tables takes MLflow several seconds)."""
    root = tmp_path_factory.mktemp("tracking-store")
    return root, f"sqlite:///{root}/mlflow.db"


@pytest.fixture
def uri(store, monkeypatch):
    root, uri = store
    monkeypatch.chdir(root)  # MLflow's default artifact root ./mlruns is relative to the cwd
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return uri


# --- the experiment as mlflow ui shows it --------------------------------------------------------


def test_new_experiment_opens_as_model_training_with_the_cftool_view(uri):
    experiment_id = tracking.get_or_create_experiment("kind6", uri)
    tags = tracking.client(uri).get_experiment(experiment_id).tags
    # MLflow 3.18's value (mlflow/server/js: ExperimentKind.CUSTOM_MODEL_DEVELOPMENT; assistant skill docs)
    assert tags["mlflow.experimentKind"] == "custom_model_development"
    assert tags["filter"] == "kind6"
    assert "run_kind" in tags["mlflow.note.content"] and "summary.md" in tags["mlflow.note.content"]
    view = json.loads(tags["mlflow.sharedViewState.cftool"])
    expected = [
        "tags.`algorithm`",
        "tags.`variant`",
        "tags.`seed`",
        "metrics.`summary/env_steps`",
        "metrics.`summary/success_pct`",
        "metrics.`summary/ci_low_pct`",
        "metrics.`summary/ci_high_pct`",
        "metrics.`summary/eval_n`",
    ]
    assert view["selectedColumns"] == expected and view["columnOrder"] == expected
    assert set(view["columnWidths"]) == set(expected)
    # the training runs, sorted by name: not nested under their (collapsed) multi-seed parent
    assert view["searchFilter"] == "tags.run_kind = 'training'" and view["orderByKey"] == "tags.`mlflow.runName`"
    every = json.loads(tags["mlflow.sharedViewState.cftool-all"])
    assert every["searchFilter"] == "" and every["selectedColumns"][0] == "tags.`run_kind`"
    assert (
        json.loads(tags["mlflow.sharedViewState.cftool-evaluation"])["searchFilter"] == "tags.run_kind = 'evaluation'"
    )
    link = f"(#/experiments/{experiment_id}/runs?viewStateShareKey=cftool-evaluation&workflowType=machine_learning)"
    assert f"[evaluation runs]{link}" in tags["mlflow.note.content"]
    url = tracking.ui_url(experiment_id, "http://127.0.0.1:23456/")
    query = "viewStateShareKey=cftool&workflowType=machine_learning"  # the cftool columns, the model-training side
    assert url == f"http://127.0.0.1:23456/#/experiments/{experiment_id}/runs?{query}"


def test_older_experiment_gets_the_tags_when_cftool_next_uses_it(uri):
    c = tracking.client(uri)
    old_id = c.create_experiment(
        tracking.experiment_name("older6"), tags={"filter": "older6"}
    )  # as cftool made it before
    assert "mlflow.experimentKind" not in c.get_experiment(old_id).tags
    run = tracking.start_run("older6", "sac-seed0", tracking_uri=uri)
    assert run.experiment_id == old_id
    tags = c.get_experiment(old_id).tags
    assert tags["mlflow.experimentKind"] == "custom_model_development"
    assert tags["mlflow.sharedViewState.cftool"] == tracking.view_state()
    assert tags["mlflow.note.content"] == tracking.experiment_note("older6", old_id)


def test_a_kind_or_description_a_person_chose_stays(uri):
    c = tracking.client(uri)
    chosen = {"filter": "chosen6", "mlflow.experimentKind": "genai_development", "mlflow.note.content": "my notes"}
    experiment_id = c.create_experiment(tracking.experiment_name("chosen6"), tags=chosen)
    tracking.get_or_create_experiment("chosen6", uri)
    tags = c.get_experiment(experiment_id).tags
    assert tags["mlflow.experimentKind"] == "genai_development" and tags["mlflow.note.content"] == "my notes"
    # an inferred kind is MLflow's guess, not a choice: replaced
    c.set_experiment_tag(experiment_id, "mlflow.experimentKind", "genai_development_inferred")
    tracking.get_or_create_experiment("chosen6", uri)
    assert c.get_experiment(experiment_id).tags["mlflow.experimentKind"] == "custom_model_development"


def test_summary_metrics_are_percent_at_the_env_step(uri):
    run = tracking.start_run("summary6", "sac-seed0", tracking_uri=uri)
    evaluation = SimpleNamespace(success_rate=0.875, ci_low=0.8412345, ci_high=0.9251, n=400)
    logged = tracking.log_summary(run, evaluation, 32_000)
    assert logged == {
        "summary/success_pct": 87.5,
        "summary/ci_low_pct": 84.12,  # rounded to 0.01 %
        "summary/ci_high_pct": 92.51,
        "summary/env_steps": 32_000.0,
        "summary/eval_n": 400.0,
    }
    metrics = run.get().data.metrics
    for key, value in logged.items():
        assert metrics[key] == pytest.approx(value)
        assert run.metric_history(key) == [(32_000, pytest.approx(value))]
    assert set(tracking.SUMMARY_METRICS) == set(logged)
    # the run's description, the first thing its page shows on the model-training side of mlflow ui
    note = "**Success 87.50 %** (95 % interval 84.12–92.51 %) on 400 evaluation filters after 32,000 env steps."
    assert run.tags["mlflow.note.content"] == note
    # a run stopped before its first evaluation: only the env steps
    early = tracking.start_run("summary6", "sac-seed1", tracking_uri=uri)
    assert tracking.log_summary(early, None, 150) == {"summary/env_steps": 150.0}
    assert set(early.get().data.metrics) == {"summary/env_steps"}
    assert early.tags["mlflow.note.content"] == "No evaluation yet, after 150 env steps."


# --- name lookup ---------------------------------------------------------------------------------


def test_name_lookup_skips_newer_runs_without_a_checkpoint_and_says_so(uri):
    good = tracking.start_run(
        "lookup6",
        "dreamer-learned-seed0",
        tags={tracking.CHECKPOINT_TAG: "checkpoints/step-000004000"},
        tracking_uri=uri,
    )
    good.finish()
    time.sleep(0.01)
    failed = tracking.start_run(
        "lookup6", "dreamer-learned-seed0", tracking_uri=uri
    )  # a start that failed on its inputs
    failed.finish("FAILED")

    plain = tracking.find_run("dreamer-learned-seed0", "lookup6", uri)
    assert plain.run_id == failed.run_id and plain.lookup_note is None  # without the option: the newest, as before
    found = tracking.find_run("dreamer-learned-seed0", "lookup6", uri, require_checkpoint=True)
    assert found.run_id == good.run_id
    assert found.lookup_note == (
        f"skipped a newer run named 'dreamer-learned-seed0' without a checkpoint: {failed.run_id} (FAILED); "
        f"using run {good.run_id} (FINISHED, checkpoints/step-000004000)"
    )
    # an id means that run, checkpoint or not
    by_id = tracking.find_run(failed.run_id, "lookup6", uri, require_checkpoint=True)
    assert by_id.run_id == failed.run_id and by_id.lookup_note is None


def test_name_lookup_without_any_checkpoint_returns_the_newest(uri):
    first = tracking.start_run("lookup6", "sac-seed7", tracking_uri=uri)
    first.finish("FAILED")
    time.sleep(0.01)
    second = tracking.start_run("lookup6", "sac-seed7", tracking_uri=uri)
    second.finish("KILLED")
    found = tracking.find_run("sac-seed7", "lookup6", uri, require_checkpoint=True)
    assert found.run_id == second.run_id and found.lookup_note is None  # its caller says it has no checkpoint


def test_list_runs_of_a_missing_store_creates_nothing(tmp_path):
    db = tmp_path / "mlflow.db"
    assert tracking.list_runs("6p2z", f"sqlite:///{db}") == []
    assert not db.exists()


# --- unusable stores -----------------------------------------------------------------------------


def unusable_uris(tmp_path):
    """The four forms of the issue: (uri, words of the reason)."""
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    return [
        ("sqlite:////proc/m.db", "cannot create the database file in /proc"),
        ("http://127.0.0.1:9", "nothing answers there"),
        ("foo://bar", "unknown scheme 'foo'"),
        (f"sqlite:///{afile}/m.db", f"{afile} is a file, not a folder"),
    ]


@pytest.mark.parametrize("case", range(4))
def test_check_store_finds_each_unusable_uri_at_once(tmp_path, case):
    uri, reason = unusable_uris(tmp_path)[case]
    t0 = time.monotonic()
    with pytest.raises(tracking.StoreError) as info:
        tracking.check_store(uri)
    assert time.monotonic() - t0 < 10
    message = str(info.value)
    assert message.startswith(f"tracking store {uri}: ") and reason in message and "\n" not in message
    assert info.value.usage == uri.startswith("foo:")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]  # nothing created, the file untouched


def test_check_store_accepts_usable_stores_and_creates_nothing(tmp_path, uri, monkeypatch):
    assert tracking.check_store(uri) == uri  # an existing MLflow store
    new = tmp_path / "new"
    new.mkdir()
    assert tracking.check_store(f"sqlite:///{new}/m.db") == f"sqlite:///{new}/m.db"
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # MLflow opens a folder store only then
    assert tracking.check_store(str(tmp_path / "filestore")) == str(tmp_path / "filestore")
    assert tracking.check_store("sqlite://") == "sqlite://"  # in memory
    assert list(new.iterdir()) == [] and not (tmp_path / "filestore").exists()


@pytest.mark.parametrize("form", ["plain", "file-uri", "existing"])
def test_a_folder_store_that_mlflow_refuses_is_a_usage_error(tmp_path, monkeypatch, form):
    """MLflow 3.7+ refuses a folder (its file store, "in maintenance mode") with an 81-line traceback
    when the first run is created; check_store says so at once, as a usage error, creating nothing."""
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    folder = tmp_path / "store"
    if form == "existing":
        folder.mkdir()
    uri = f"file://{folder}" if form == "file-uri" else str(folder)
    with pytest.raises(tracking.StoreError) as info:
        tracking.check_store(uri)
    message = str(info.value)
    assert info.value.usage and "\n" not in message
    suggested = f"{folder}/mlflow.db" if form == "existing" else f"{folder}.db"
    assert "MLflow's file store" in message and f"--tracking-uri sqlite:///{suggested}," in message
    assert "MLFLOW_ALLOW_FILE_STORE=true" in message
    assert sorted(p.name for p in tmp_path.iterdir()) == (["store"] if form == "existing" else [])
    assert form != "existing" or not any(folder.iterdir())  # nothing created in it either


def test_check_store_names_what_is_wrong_with_an_existing_file(tmp_path):
    text = tmp_path / "notes.db"
    text.write_text("hello")
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as con:
        con.execute("CREATE TABLE t (x)")
    damaged = tmp_path / "damaged.db"
    damaged.write_bytes(b"SQLite format 3\x00" + b"\xff" * 200)
    cases = [
        (text, "is not a SQLite database"),
        (other, "is a SQLite database but not an MLflow store"),
        (damaged, "damaged SQLite database"),
        (tmp_path, "is a folder, not a database file"),
        (tmp_path / "no" / "such" / "m.db", f"the folder {tmp_path / 'no' / 'such'} does not exist"),
    ]
    for path, reason in cases:
        with pytest.raises(tracking.StoreError, match=reason):
            tracking.check_store(f"sqlite:///{path}")
    with pytest.raises(tracking.StoreError, match="after three slashes") as info:
        tracking.check_store("sqlite://m.db")
    assert info.value.usage


def test_tracking_server_that_does_not_answer_fails_within_the_timeout():
    import socket

    listener = socket.socket()  # accepts connections (backlog) but never answers HTTP
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    port = listener.getsockname()[1]
    try:
        t0 = time.monotonic()
        with pytest.raises(tracking.StoreError, match="no answer within 0.5 s"):
            tracking.check_store(f"http://127.0.0.1:{port}", timeout=0.5)
        assert time.monotonic() - t0 < 5
    finally:
        listener.close()


# --- two processes, one new store ----------------------------------------------------------------


def test_two_processes_creating_one_new_store_at_once_both_succeed(tmp_path):
    """Without the creation lock one of the two failed with alembic's "Online migration expected
    to match one row" (3 tries of 3 on the development machine)."""
    uri = f"sqlite:///{tmp_path}/shared.db"
    code = textwrap.dedent(
        f"""
        import sys, time
        from pathlib import Path
        while not Path({str(tmp_path / "go")!r}).exists():  # start together
            time.sleep(0.01)
        from cftool import tracking
        run = tracking.start_run("race6", "race-" + sys.argv[1], tracking_uri={uri!r})
        run.finish()
        """
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(i)],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    (tmp_path / "go").touch()
    results = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, results):
        assert p.returncode == 0, err[-2000:]
    names = sorted(r.info.run_name for r in tracking.list_runs("race6", uri))
    assert names == ["race-0", "race-1"]
