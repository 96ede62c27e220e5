"""What a new user meets on the command line (issue 20): name lookup that skips a failed start, the
summary metrics of an evaluation, unusable tracking URIs found up front with one line, no empty
store left behind, ``-h``/``--version``, help without ``<bool>``, the seed limit explained, one
error style, ``collect --tracking-uri``, ``--dataset-root`` (old name ``--root``), and a truncated
dataset reported as truncated.

Commands run in-process (typer's CliRunner) on one temporary SQLite store with a 100-step SAC run
(16x16 network); the timing checks of unusable URIs also run ``cftool`` as a process.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cftool import tracking
from cftool.cli import app

runner = CliRunner()
TINY_SAC = [
    "--filter",
    "6p2z",
    "--steps",
    "100",
    "--eval-every",
    "100",
    "--eval-n",
    "4",
    "--net-arch",
    "16,16",
    "--buffer-size",
    "1000",
    "--no-progress",
    "--torch-threads",
    "1",
]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("new-user")
    return root, f"sqlite:///{root}/mlflow.db"


@pytest.fixture
def uri(store, monkeypatch):
    root, uri = store
    monkeypatch.chdir(root)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return uri


@pytest.fixture(scope="module")
def trained(store):
    """A finished 100-step SAC run ``sac-seed0`` with a checkpoint, then a newer run of the same name
    that failed before its first checkpoint (as a start with a bad input did)."""
    root, uri = store
    cwd = os.getcwd()
    os.chdir(root)
    try:
        result = runner.invoke(app, ["train-sac", *TINY_SAC, "--tracking-uri", uri])
        assert result.exit_code == 0, result.output
        good = tracking.find_run("sac-seed0", "6p2z", uri)
        assert good.tags.get(tracking.CHECKPOINT_TAG)  # the tag training writes is the one lookup reads
        time.sleep(0.01)
        failed = tracking.start_run(
            "6p2z", "sac-seed0", tags=tracking.standard_tags("sac", "6p2z", 0, "sb3-default"), tracking_uri=uri
        )
        failed.finish("FAILED")
    finally:
        os.chdir(cwd)
    return good, failed


def one_error_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    assert "Traceback" not in result.output
    return lines[0]


# --- MLflow --------------------------------------------------------------------------------------


def test_evaluate_run_name_skips_the_failed_newer_run_and_says_so(uri, trained):
    good, failed = trained
    result = runner.invoke(
        app,
        [
            "evaluate",
            "--run",
            "sac-seed0",
            "--n",
            "4",
            "--num-envs",
            "4",
            "--json",
            "--no-progress",
            "--tracking-uri",
            uri,
        ],
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert payload["training_run_id"] == good.run_id
    note = [line for line in result.stderr.splitlines() if line.startswith("Note: ")]
    assert (
        len(note) == 1
        and f"skipped a newer run named 'sac-seed0' without a checkpoint: {failed.run_id} (FAILED)" in note[0]
    )
    # the evaluation run carries the summary metrics, in %, at the checkpoint's env step
    run = tracking.find_run(payload["evaluation_run_id"], tracking_uri=uri)
    metrics = run.get().data.metrics
    assert metrics["summary/success_pct"] == round(100 * payload["success_rate"], 2)
    assert metrics["summary/ci_low_pct"] == round(100 * payload["ci_low"], 2)
    assert metrics["summary/ci_high_pct"] == round(100 * payload["ci_high"], 2)
    assert metrics["summary/eval_n"] == 4
    assert run.metric_history("summary/env_steps") == [(payload["step"], payload["step"])]
    experiment = tracking.client(uri).get_experiment(run.experiment_id)
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"


def test_collect_policy_run_reads_the_tracking_uri_option(uri, trained, tmp_path):
    good, _ = trained
    args = [
        "collect",
        "--filter",
        "6p2z",
        "--policy",
        good.run_id,
        "--episodes",
        "2",
        "--num-envs",
        "2",
        "--dataset-root",
        str(tmp_path),
    ]
    result = runner.invoke(app, [*args, "--dataset-id", "cftool/6p2z-sac-v0", "--tracking-uri", uri])
    assert result.exit_code == 0, result.output
    metadata = json.loads((tmp_path / "cftool" / "6p2z-sac-v0" / "data" / "metadata.json").read_text())
    assert metadata["cftool"]["policy"] == good.run_id
    other = tmp_path / "other.db"  # another store: the run is looked up there, and none is created
    result = runner.invoke(app, [*args, "--dataset-id", "cftool/6p2z-sac-v1", "--tracking-uri", f"sqlite:///{other}"])
    assert result.exit_code != 0
    assert f"sqlite:///{other}" in one_error_line(result) and not other.exists()


# --- unusable tracking URIs ----------------------------------------------------------------------


def unusable(tmp_path: Path) -> list[tuple[str, int, str]]:
    """The four forms of the issue: (URI, exit code, words of the message)."""
    afile = tmp_path / "afile"
    afile.write_text("a file")
    return [
        ("sqlite:////proc/m.db", 1, "cannot create the database file in /proc"),
        ("http://127.0.0.1:9", 1, "nothing answers there"),
        ("foo://bar", 2, "unknown scheme 'foo'"),
        (f"sqlite:///{afile}/m.db", 1, f"{afile} is a file, not a folder"),
    ]


COMMANDS = {
    "evaluate": ["evaluate", "--policy", "random", "--filter", "6p2z", "--n", "4", "--no-progress"],
    "collect": [
        "collect",
        "--filter",
        "6p2z",
        "--policy",
        "sac-seed0",
        "--episodes",
        "2",
        "--dataset-id",
        "cftool/6p2z-x-v0",
    ],
    "compare": ["compare", "--filter", "6p2z", "--no-log"],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("case", range(4))
def test_unusable_uri_fails_at_once_with_one_line_and_leaves_nothing(tmp_path, monkeypatch, command, case):
    monkeypatch.chdir(tmp_path)
    uri, code, reason = unusable(tmp_path)[case]
    t0 = time.monotonic()
    result = runner.invoke(app, [*COMMANDS[command], "--tracking-uri", uri])
    assert time.monotonic() - t0 < 10
    assert result.exit_code == code, result.output
    line = one_error_line(result)
    assert line.startswith(f"Error: tracking store {uri}: ") and reason in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


@pytest.mark.parametrize("case", range(4))
def test_unusable_uri_fails_within_10_s_from_the_shell(tmp_path, case):
    uri, code, reason = unusable(tmp_path)[case]
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "cftool", *COMMANDS["evaluate"], "--tracking-uri", uri],
        cwd=tmp_path,
        capture_output=True,
        check=False,
        text=True,
        timeout=120,
    )
    assert time.monotonic() - t0 < 10, done.stderr
    assert done.returncode == code and done.stdout == ""
    assert done.stderr.count("\n") == 1 and reason in done.stderr


def test_an_evaluation_against_an_empty_folder_leaves_no_database(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    (tmp_path / "ds" / "cftool" / "6p2z-kept-v0" / "data").mkdir(parents=True)
    (tmp_path / "ds" / "cftool" / "6p2z-kept-v0" / "data" / "metadata.json").write_text("{}")
    for args, message in [
        ([], "no finished training run with a checkpoint"),
        (["--run", "sac-seed0"], "there is no tracking store"),
        (
            [
                "--policy",
                "random",
                "--filter",
                "6p2z",
                "--n",
                "2",
                "--save-dataset",
                "cftool/6p2z-kept-v0",
                "--dataset-root",
                "ds",
            ],
            "already exists",
        ),
    ]:
        result = runner.invoke(app, ["evaluate", *args, "--no-progress"])
        assert result.exit_code != 0 and message in one_error_line(result)
        assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "mlruns").exists()


# --- messages ------------------------------------------------------------------------------------


def test_version_and_short_help():
    from cftool import __version__

    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout == f"cftool {__version__}\n"
    short, long = runner.invoke(app, ["-h"]), runner.invoke(app, ["--help"])
    assert short.exit_code == 0 and short.stdout == long.stdout and "evaluate" in short.stdout
    sub = runner.invoke(app, ["evaluate", "-h"])
    assert sub.exit_code == 0 and "--tracking-uri" in sub.stdout


@pytest.mark.parametrize(
    "command", [[], ["simulate"], ["collect"], ["train-dreamer"], ["train-sac"], ["evaluate"], ["compare"]]
)
def test_help_shows_no_bool_type_for_flags(command):
    result = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    assert "<bool>" not in result.stdout and "--help" in result.stdout


def test_seed_help_explains_the_limit():
    for command in ("collect",):  # the training commands' --seed: the training layer's
        help_text = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"}).stdout
        text = " ".join(re.sub("[│╭╮╰╯─]", " ", help_text).split())  # the words, without the panel's box
        assert "0–213" in text and "10 million" in text, command
    # where 213 comes from: seeds of 10 million training filters each, all below the evaluation seeds (2**31)
    from cftool.evaluation import evaluation_seeds, training_seeds

    assert training_seeds(213, 10_000_000)[-1] < evaluation_seeds(0, 1)[0]
    assert 214 * 10_000_000 <= evaluation_seeds(0, 1)[0] < 215 * 10_000_000  # room for 214 seeds, 0..213
    with pytest.raises(ValueError):
        training_seeds(214, 1)


@pytest.mark.parametrize(
    "args, message",
    [
        (["evaluate", "--n", "-5", "--policy", "random", "--filter", "6p2z"], "--n must be at least 1"),
        (
            ["collect", "--episodes", "-5", "--dataset-id", "cftool/a-b-v0", "--filter", "6p2z"],
            "Invalid value for '--episodes'",
        ),
        (
            ["collect", "--episodes", "2", "--dataset-id", "cftool/a-b-v0", "--seed", "300"],
            "Invalid value for '--seed'",
        ),
        (["simulate", "--bogus"], "No such option: --bogus (see: cftool simulate --help)"),
        (["evaluate", "--n", "many"], "Invalid value for '--n'"),
    ],
)
def test_usage_errors_have_one_style(tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert message in one_error_line(result) and result.stdout == ""


def test_dataset_root_is_the_option_and_root_its_hidden_old_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for command in ("collect", "evaluate"):
        text = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"}).stdout
        assert "--dataset-root" in text and not re.search(r"--root\b", text), command
    base = ["collect", "--filter", "6p2z", "--policy", "zero", "--episodes", "1", "--num-envs", "1"]
    result = runner.invoke(app, [*base, "--dataset-id", "cftool/6p2z-zero-v0", "--root", str(tmp_path / "old")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "old" / "cftool" / "6p2z-zero-v0" / "data" / "metadata.json").is_file()
    result = runner.invoke(app, [*base, "--dataset-id", "cftool/6p2z-zero-v1", "--root", "a", "--dataset-root", "b"])
    assert result.exit_code == 2 and "name two folders" in one_error_line(result)


def test_a_truncated_dataset_is_reported_as_truncated(tmp_path, monkeypatch):
    from cftool.data import DatasetError, open_dataset

    monkeypatch.chdir(tmp_path)
    base = [
        "collect",
        "--filter",
        "6p2z",
        "--policy",
        "random",
        "--num-envs",
        "2",
        "--dataset-id",
        "cftool/6p2z-random-v0",
        "--dataset-root",
        str(tmp_path),
    ]
    assert runner.invoke(app, [*base, "--episodes", "2"]).exit_code == 0
    data = tmp_path / "cftool" / "6p2z-random-v0" / "data" / "main_data.hdf5"
    size = data.stat().st_size
    os.truncate(data, size // 2)
    result = runner.invoke(app, [*base, "--episodes", "4", "--resume"])
    assert result.exit_code == 1
    line = one_error_line(result)
    assert f"the file is truncated (it has {size // 2:,d} of its {size:,d} bytes)" in line and "lock" not in line
    with pytest.raises(DatasetError, match="the file is truncated") as info:
        open_dataset("cftool/6p2z-random-v0", root=tmp_path)
    assert "lock" not in str(info.value)


def test_a_dataset_file_open_in_another_process_is_still_reported_as_locked(tmp_path):
    import h5py

    from cftool.data import DatasetError
    from cftool.data.writer import _open_h5

    path = tmp_path / "main_data.hdf5"
    h5py.File(path, "w").close()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"import h5py, sys, time; f = h5py.File({str(path)!r}, 'a'); print('open', flush=True); time.sleep(120)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(DatasetError, match="locked by another process"):
            _open_h5(path, "a")
    finally:
        holder.kill()
        holder.wait()
