"""``--seeds … --parallel N``: seeds as Ray tasks through a private ``mlflow server`` (cftool.parallel,
cftool.tracking_server).

The Ray tests run a real local Ray (``ray.init(num_cpus=2)``: ``--parallel 2 --threads 1``) and a
real ``mlflow server`` on 127.0.0.1 that cftool starts over the test's SQLite store, with tiny SAC
seeds (a 16-unit network, evaluations on 4 filters). Ray and the server take tens of seconds to start
on the busy 2-core machine, so only one Ray test is in the default run (about 40-70 s there); the
fault, Ctrl-C and cluster tests are marked slow (1-2.5 min each).
"""

from __future__ import annotations

import json
import math
import os
import re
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

runner = CliRunner()
TINY_SAC = [
    "--filter",
    "6p2z",
    "--eval-n",
    "4",
    "--net-arch",
    "16",
    "--buffer-size",
    "2000",
    "--no-progress",
    "--threads",
    "1",
]


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """A working directory of its own (the SQLite store and ./mlruns go there), no tracking URI from outside."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    return tmp_path


def children_of(parent_id: str, uri: str, deleted_too: bool = False) -> list:
    from mlflow.entities import ViewType

    from cftool import tracking

    c = tracking.client(uri)
    experiments = [e.experiment_id for e in c.search_experiments()]
    view = ViewType.ALL if deleted_too else ViewType.ACTIVE_ONLY
    return c.search_runs(experiments, filter_string=f"tags.`mlflow.parentRunId` = '{parent_id}'", run_view_type=view)


def eval_histories(run_id: str, uri: str) -> dict[str, list[tuple[int, float]]]:
    from cftool import tracking

    run = tracking.find_run(run_id, tracking_uri=uri)
    keys = sorted(k for k in run.get().data.metrics if k.startswith("eval/"))
    return {k: [(step, None if math.isnan(value) else value) for step, value in run.metric_history(k)] for k in keys}


def _same_histories(got, want) -> None:
    assert set(got) == set(want)
    for key in want:
        assert [s for s, _ in got[key]] == [s for s, _ in want[key]], key
        for (_, a), (_, b) in zip(got[key], want[key]):
            assert (a is None and b is None) or a == pytest.approx(b, rel=1e-9, abs=1e-12), key


def parent_of(name: str, uri: str):
    from cftool import tracking

    parent = tracking.find_run(name, "6p2z", uri)
    assert tracking.run_kind(parent.tags) == tracking.RUN_KIND_PARENT
    return parent


# --- without Ray ----------------------------------------------------------------------------------


def test_plan_from_cores_and_threads(monkeypatch):
    from cftool import parallel

    monkeypatch.setattr(parallel, "cores", lambda: 8)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert parallel.plan("2", None, None, 10) == parallel.Plan(2, 4, None)  # 8 cores over 2 seeds
    assert parallel.plan("2", 1, None, 10) == parallel.Plan(2, 1, None)
    assert parallel.plan("auto", None, None, 10) == parallel.Plan(8, 1, None)
    assert parallel.plan("auto", 3, None, 10) == parallel.Plan(2, 3, None)
    assert parallel.plan("auto", None, None, 3) == parallel.Plan(3, 1, None)  # never more than the seeds
    assert parallel.plan("16", None, None, 20) == parallel.Plan(16, 1, None)
    # A cluster: one thread per seed unless --threads, auto decided from the cluster's CPUs once connected.
    assert parallel.plan(None, None, "ray://head:10001", 10) == parallel.Plan(None, 1, "ray://head:10001")
    assert parallel.plan("4", 2, "head:6379", 10) == parallel.Plan(4, 2, "head:6379")
    monkeypatch.setenv("RAY_ADDRESS", "head:6379")
    assert parallel.plan("2", None, None, 10) == parallel.Plan(2, 1, "head:6379")
    assert parallel.uses_ray("2", None) and parallel.uses_ray("auto", None) and parallel.uses_ray(None, "head:6379")
    assert not parallel.uses_ray("1", None) and not parallel.uses_ray(None, None)  # RAY_ADDRESS alone: no Ray
    for bad in ("0", "-2", "x", "2.5"):
        with pytest.raises(ValueError, match="--parallel"):
            parallel.parse_parallel(bad)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--parallel", "2"], "--parallel runs the seeds of --seeds side by side: give --seeds too"),
        (["--ray-address", "head:6379"], "--ray-address runs the seeds of --seeds side by side"),
        (["--seeds", "0-1", "--parallel", "0"], "--parallel '0': give the seeds to train at once"),
        (["--seeds", "0-1", "--parallel", "many"], "--parallel 'many'"),
        (["--seeds", "0-1", "--ray-address", "head:6379"], "which cannot write sqlite:///mlflow.db on this one"),
    ],
)
def test_bad_parallel_options_exit_2_with_one_line_and_leave_nothing(folder, args, message):
    result = runner.invoke(app, ["train-sac", *TINY_SAC, "--steps", "100", *args])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and message in lines[0], result.stderr
    assert list(folder.iterdir()) == []  # no store, no artifacts


def test_the_default_path_neither_imports_nor_starts_ray(folder, monkeypatch):
    """``--seeds`` without ``--parallel`` (and with ``--parallel 1``) trains one seed after another
    without Ray: with ``import ray`` made to fail, it still trains; ``--parallel 2`` then says so."""
    monkeypatch.setitem(sys.modules, "ray", None)  # any `import ray` raises ImportError
    store = ["--tracking-uri", f"sqlite:///{folder}/mlflow.db"]
    for extra in ([], ["--parallel", "1"]):
        args = ["train-sac", *TINY_SAC, "--steps", "50", "--eval-every", "50", "--seeds", "0", *store, *extra]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["train-sac", *TINY_SAC, "--steps", "50", "--seeds", "0-1", "--parallel", "2"])
    assert result.exit_code == 1 and "need Ray, which is not installed" in result.stderr, result.output
    # ... and `cftool --help` imports none of it.
    code = "import sys, cftool.cli, cftool.parallel, cftool.tracking_server; assert 'ray' not in sys.modules, 'ray'"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.slow  # the server's imports take most of a minute on the busy 2-core machine before it fails
def test_the_tracking_server_says_why_it_did_not_start(tmp_path):
    """A store the server cannot open: one error with the end of the server's log; nothing left running."""
    from cftool.tracking import TrackingError
    from cftool.tracking_server import LocalTrackingServer

    (tmp_path / "bad.db").write_text("not a database")
    server = LocalTrackingServer(tmp_path / "bad.db", artifact_root=tmp_path / "mlruns")
    with pytest.raises(TrackingError, match="exited with code") as info, server:
        pass
    assert "bad.db" in str(info.value) and server.process is None


# --- on a real local Ray and a real mlflow server ------------------------------------------------


def _server_port(stderr: str) -> int:
    match = re.search(r"through mlflow server http://127\.0\.0\.1:(\d+)", stderr)
    assert match, stderr
    return int(match.group(1))


def _refused(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    except OSError:
        return True
    return False


def test_two_seeds_in_parallel_through_the_server_equal_the_sequential_seeds(folder):
    import ray

    args = ["train-sac", *TINY_SAC, "--steps", "200", "--eval-every", "100", "--seeds", "0-1"]
    sequential_uri = f"sqlite:///{folder}/sequential.db"
    t0 = time.perf_counter()
    result = runner.invoke(app, [*args, "--tracking-uri", sequential_uri])
    assert result.exit_code == 0, result.output
    print(f"sequential --seeds 0-1: {time.perf_counter() - t0:.1f} s")

    t0 = time.perf_counter()
    result = runner.invoke(app, [*args, "--parallel", "2"])  # the default store: ./mlflow.db
    print(f"parallel --seeds 0-1: {time.perf_counter() - t0:.1f} s")
    assert result.exit_code == 0, result.output
    assert "on a local Ray, 2 at once, 1 torch thread each" in result.stderr
    uri = f"sqlite:///{folder}/mlflow.db"  # absolute: cftool caches one client per URI text
    # The server and Ray are gone.
    assert _refused(_server_port(result.stderr)) and not ray.is_initialized()
    parent = parent_of("sac-seeds0,1", uri)
    assert parent.get().info.status == "FINISHED" and parent.tags["seeds"] == "0,1"
    summary = {row["seed"]: row for row in json.loads(parent.fetch("seeds.json").read_text())["runs"]}
    children = {int(r.data.tags["seed"]): r for r in children_of(parent.run_id, uri)}
    assert sorted(children) == [0, 1] and sorted(summary) == [0, 1]
    sequential_parent = parent_of("sac-seeds0,1", sequential_uri)
    sequential = {int(r.data.tags["seed"]): r for r in children_of(sequential_parent.run_id, sequential_uri)}
    assert parent.params == sequential_parent.params
    for seed, child in children.items():
        assert child.info.run_name == f"sac-seed{seed}" and child.info.status == "FINISHED"
        assert parent.tags[f"child.{seed}"] == child.info.run_id == summary[seed]["run_id"]
        assert child.data.tags["cftool.checkpoint"] == "checkpoints/step-000000200"
        # Artifacts where the sequential path puts them: ./mlruns/<experiment>/<run>/artifacts.
        artifacts = Path(child.info.artifact_uri)
        assert artifacts == (folder / "mlruns" / child.info.experiment_id / child.info.run_id / "artifacts")
        assert (artifacts / "checkpoints" / "step-000000200" / "model.zip").is_file()
        # The same training as the sequential seed: every eval/* number at every evaluation, the same params.
        histories = eval_histories(child.info.run_id, uri)
        assert [s for s, _ in histories["eval/success_rate"]] == [100, 200] and "eval/mean_return" in histories
        # Equal to float rounding: numba's kernels differ in the last bits between a process that
        # compiled them and one that loaded them from the cache (tests/test_kernels.py), as the
        # sequential seeds (this process) and the Ray workers may on a fresh machine.
        _same_histories(histories, eval_histories(sequential[seed].info.run_id, sequential_uri))
        assert child.data.params == sequential[seed].data.params


def _workers(name: str) -> list[int]:
    """Pids of Ray worker processes running the task ``name`` (their title is ``ray::<name>``)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                title = (entry / "cmdline").read_bytes().split(b"\0")[0]
            except OSError:
                continue
            if title == f"ray::{name}".encode():
                pids.append(int(entry.name))
    return pids


def _checkpoints(folder: Path, seed: int) -> list[int]:
    """Steps of the checkpoints the run of ``seed`` has written so far (read from ./mlruns)."""
    steps = []
    for config in folder.glob("mlruns/*/*/artifacts/config.json"):
        if json.loads(config.read_text()).get("seed") == seed:
            steps += [int(p.parent.name.split("-")[1]) for p in config.parent.glob("checkpoints/step-*/state.json")]
    return sorted(steps)


@pytest.mark.slow
def test_a_worker_killed_mid_seed_is_retried_from_its_checkpoint_into_the_same_run(folder):
    """SIGKILL to seed 1's worker once it has a checkpoint: Ray reports the dead worker, the seed is
    submitted again and resumes its own child run from the checkpoint; one child run per seed."""
    from cftool import tracking

    killed: dict[str, int] = {}

    def kill_seed1_after_its_first_checkpoint():
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and not killed:
            steps, pids = _checkpoints(folder, 1), _workers("seed1")
            if steps and pids:
                killed["step"] = steps[-1]
                os.kill(pids[0], signal.SIGKILL)
                killed["pid"] = pids[0]
            time.sleep(0.2)

    killer = threading.Thread(target=kill_seed1_after_its_first_checkpoint, daemon=True)
    killer.start()
    args = ["train-sac", *TINY_SAC, "--steps", "1500", "--eval-every", "100", "--seeds", "0-1", "--parallel", "2"]
    result = runner.invoke(app, args)
    killer.join(5)
    assert result.exit_code == 0, result.output
    assert killed and killed["step"] < 1500, killed
    print(f"killed seed 1's worker (pid {killed['pid']}) after its checkpoint at step {killed['step']}")
    retry = "Seed 1: its worker died (WorkerCrashedError); retrying from its last checkpoint (attempt 2 of 4)"
    assert retry in result.stderr
    assert "Seed 1 finished (resumed after its worker died)" in result.stderr
    uri = f"sqlite:///{folder}/mlflow.db"  # absolute: cftool caches one client per URI text
    parent = parent_of("sac-seeds0,1", uri)
    assert parent.get().info.status == "FINISHED"
    everything = children_of(parent.run_id, uri, deleted_too=True)
    assert sorted(int(r.data.tags["seed"]) for r in everything) == [0, 1]  # one child run each, none deleted
    seed1 = next(r for r in everything if r.data.tags["seed"] == "1")
    assert seed1.info.status == "FINISHED" and parent.tags["child.1"] == seed1.info.run_id
    run = tracking.find_run(seed1.info.run_id, tracking_uri=uri)
    # It went on from the checkpoint: the second segment (a resume) wrote the last checkpoint, at the end.
    assert run.tags["cftool.checkpoint_step"] == "1500" and "env_seed.1" in run.tags
    state = json.loads(run.fetch("checkpoints/step-000001500/state.json").read_text())
    assert state["segment"] == 1
    assert run.metric_history("eval/success_rate")[-1][0] == 1500


@pytest.mark.slow
def test_ctrl_c_stops_every_seed_with_a_checkpoint_and_prints_the_resume_commands(folder):
    """SIGINT to the command's process group (what a terminal's Ctrl-C does) once both seeds have a
    checkpoint: exit 130, both runs KILLED with a checkpoint, one --resume line per seed, the server gone."""
    from cftool import tracking

    command = [
        sys.executable,
        "-m",
        "cftool",
        "train-sac",
        *TINY_SAC,
        "--steps",
        "5000",
        "--eval-every",
        "100",
        "--seeds",
        "0-1",
        "--parallel",
        "2",
    ]
    process = subprocess.Popen(
        command, cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and not (_checkpoints(folder, 0) and _checkpoints(folder, 1)):
            assert process.poll() is None, process.communicate()
            time.sleep(0.5)
        os.killpg(process.pid, signal.SIGINT)
        stdout, stderr = process.communicate(timeout=300)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 130, stderr
    assert "Ctrl-C: stopping 2 running seed(s) at their next step to save a checkpoint (again to abort)" in stderr
    uri = f"sqlite:///{folder}/mlflow.db"  # absolute: cftool caches one client per URI text
    parent = parent_of("sac-seeds0,1", uri)
    assert parent.get().info.status == "KILLED"
    for child in children_of(parent.run_id, uri):
        run = tracking.find_run(child.info.run_id, tracking_uri=uri)
        step = int(run.tags["cftool.checkpoint_step"])
        assert child.info.status == "KILLED" and 0 < step < 5000
        resume = f"continue it with: cftool train-sac --resume {child.info.run_id}"
        assert f"Interrupted seed {child.data.tags['seed']}: checkpoint saved; {resume}" in stderr
    assert _refused(_server_port(stderr))
    assert "Seeds not trained yet" not in stderr  # both had started
    ids = sorted(r.info.run_id for r in children_of(parent.run_id, uri))
    assert all(run_id in stdout for run_id in ids)  # the seeds table and its "Run ids:" line


def test_a_seed_whose_worker_died_after_its_last_checkpoint_is_read_back_from_its_run(tmp_path):
    """The worker died between the run's final checkpoint and its report: the retry does not train (the
    run has all its steps) but reads the result back and ends the run as execute() would have: learning
    curve, summary metrics, FINISHED."""
    from cftool import parallel, tracking

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    tags = tracking.standard_tags("sac", "6p2z", 1, "sb3-default")
    run = tracking.start_run("6p2z", "sac-seed1", tags=tags, tracking_uri=uri)
    run.log_metrics(
        {"eval/success_rate": 0.25, "eval/success_ci_low": 0.05, "eval/success_ci_high": 0.7, "eval/n": 4}, 100
    )
    run.log_metrics(
        {
            "eval/success_rate": 0.5,
            "eval/success_ci_low": 0.15,
            "eval/success_ci_high": 0.85,
            "eval/n": 4,
            "eval/mean_return": -300.0,
            "time/wall_seconds": 42.0,
        },
        200,
    )
    run.set_tags({"cftool.checkpoint": "checkpoints/step-000000200", "cftool.checkpoint_step": "200"})
    result = parallel._finished_result(run.run_id, uri, 200)
    assert (result.run_id, result.steps, result.total_steps, result.interrupted) == (run.run_id, 200, 200, False)
    assert result.evaluations == [(100, 0.25), (200, 0.5)] and result.run_wall_seconds == 42.0
    ev = result.last_eval
    assert (ev.success_rate, ev.ci_low, ev.ci_high, ev.n, ev.mean_return) == (0.5, 0.15, 0.85, 4, -300.0)
    info = run.get()
    assert info.info.status == "FINISHED"
    assert info.data.metrics[tracking.SUMMARY_SUCCESS] == 50.0 and info.data.metrics[tracking.SUMMARY_EVAL_N] == 4
    assert (run.local_artifact_dir / "plots" / "learning_curve.png").is_file()


@pytest.mark.slow
def test_a_worker_killed_before_its_first_checkpoint_starts_the_seed_over_in_one_active_run(folder):
    """SIGKILL to seed 1's worker once its run exists but before any checkpoint: nothing to resume, so
    the retry marks that run FAILED, deletes it and trains the seed afresh; the parent points at the new run."""
    killed: dict[str, int] = {}

    def started(seed: int) -> bool:
        configs = folder.glob("mlruns/*/*/artifacts/config.json")
        return any(json.loads(c.read_text()).get("seed") == seed for c in configs)

    def kill_seed1_once_its_run_exists():
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and not killed:
            pids = _workers("seed1")
            if pids and started(1) and not _checkpoints(folder, 1):
                os.kill(pids[0], signal.SIGKILL)
                killed["pid"] = pids[0]
            time.sleep(0.05)

    killer = threading.Thread(target=kill_seed1_once_its_run_exists, daemon=True)
    killer.start()
    result = runner.invoke(
        app, ["train-sac", *TINY_SAC, "--steps", "300", "--eval-every", "300", "--seeds", "0-1", "--parallel", "2"]
    )
    killer.join(5)
    assert result.exit_code == 0, result.output
    assert killed, "seed 1 checkpointed before it could be killed"
    uri = f"sqlite:///{folder}/mlflow.db"
    parent = parent_of("sac-seeds0,1", uri)
    active = {r.data.tags["seed"]: r for r in children_of(parent.run_id, uri)}
    everything = children_of(parent.run_id, uri, deleted_too=True)
    assert sorted(active) == ["0", "1"] and len(everything) == 3
    dead = next(r for r in everything if r.info.run_id not in {a.info.run_id for a in active.values()})
    assert dead.data.tags["seed"] == "1" and dead.info.status == "FAILED" and dead.info.lifecycle_stage == "deleted"
    assert "cftool.checkpoint" not in dead.data.tags
    assert active["1"].info.status == "FINISHED" and parent.tags["child.1"] == active["1"].info.run_id


@pytest.mark.slow
def test_on_a_ray_cluster_through_a_team_server_with_proxied_artifacts(folder):
    """The cluster set-up of the README on one machine: ``ray start --head`` (2 CPUs), ``mlflow server
    --artifacts-destination`` (artifacts uploaded over HTTP, as from other nodes), then ``--ray-address``
    ``--tracking-uri http://…`` ``--parallel auto``. Seed 1's worker is killed after its first checkpoint:
    its retry downloads the checkpoint and resumes the same run."""
    from cftool import tracking
    from cftool.tracking_server import free_port

    bin_dir = Path(sys.executable).parent
    ray_port, server_port = free_port(), free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    head = subprocess.Popen(
        [
            str(bin_dir / "ray"),
            "start",
            "--head",
            "--port",
            str(ray_port),
            "--num-cpus",
            "2",
            "--include-dashboard",
            "false",
            "--block",
        ],
        cwd=folder,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mlflow",
            "server",
            "--backend-store-uri",
            f"sqlite:///{folder}/team.db",
            "--artifacts-destination",
            str(folder / "mlartifacts"),
            "--host",
            "127.0.0.1",
            "--port",
            str(server_port),
            "--workers",
            "1",
        ],
        cwd=folder,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    uri = f"http://127.0.0.1:{server_port}"
    killed: dict[str, int] = {}

    def kill_seed1_after_its_first_checkpoint():
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and not killed:
            try:
                runs = tracking.list_runs("6p2z", uri, filter_string="tags.seed = '1'")
            except Exception:  # noqa: BLE001 - the server is still starting
                runs = []
            pids = _workers("seed1")
            if pids and any(r.data.tags.get("cftool.checkpoint") for r in runs):
                os.kill(pids[0], signal.SIGKILL)
                killed["pid"] = pids[0]
            time.sleep(0.3)

    try:
        deadline = time.monotonic() + 300
        while _refused(server_port) or _refused(ray_port):
            assert time.monotonic() < deadline and head.poll() is None and server.poll() is None
            time.sleep(0.5)
        time.sleep(2)  # the server's port opens before it serves
        killer = threading.Thread(target=kill_seed1_after_its_first_checkpoint, daemon=True)
        killer.start()
        result = runner.invoke(
            app,
            [
                "train-sac",
                *TINY_SAC,
                "--steps",
                "1500",
                "--eval-every",
                "100",
                "--seeds",
                "0-1",
                "--parallel",
                "auto",
                "--ray-address",
                f"127.0.0.1:{ray_port}",
                "--tracking-uri",
                uri,
            ],
        )
        killer.join(5)
        assert result.exit_code == 0, result.output
        assert f"on the Ray cluster at 127.0.0.1:{ray_port}, 2 at once, 1 torch thread each" in result.stderr
        assert killed and "Seed 1 finished (resumed after its worker died)" in result.stderr, result.stderr
        parent = tracking.find_run("sac-seeds0,1", "6p2z", uri)
        children = children_of(parent.run_id, uri, deleted_too=True)
        assert sorted(r.data.tags["seed"] for r in children) == ["0", "1"]
        for child in children:
            assert child.info.status == "FINISHED" and child.info.artifact_uri.startswith("mlflow-artifacts:")
            run = tracking.find_run(child.info.run_id, tracking_uri=uri)
            assert run.tags["cftool.checkpoint_step"] == "1500"
            # The checkpoint went to the server's artifact destination, over HTTP.
            stored = folder / "mlartifacts" / child.info.experiment_id / child.info.run_id / "artifacts"
            assert (stored / "checkpoints" / "step-000001500" / "model.zip").is_file()
        seed1 = tracking.find_run(next(r.info.run_id for r in children if r.data.tags["seed"] == "1"), tracking_uri=uri)
        assert "env_seed.1" in seed1.tags  # resumed: a second segment
    finally:
        for process in (head, server):
            try:
                os.killpg(process.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for process in (head, server):
            try:
                process.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
