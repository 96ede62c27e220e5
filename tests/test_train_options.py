"""Training options a new user meets (issue 37): a warm start from a collected dataset through
``train-dreamer --dataset``, ``--resume`` that refuses another filter or spec, ``--steps`` bounded,
checkpoint retention (``--keep-checkpoints``), and the tag that says which SAC step ran (issue 35).

Tiny configurations only: each test trains for seconds."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cftool.agents.dreamer.config import tiny_config
from cftool.cli import app
from cftool.spec import SPEC_DIR

runner = CliRunner()
CUSTOM = Path(__file__).resolve().parent.parent / "examples" / "custom_filter.yaml"
SAC_TINY = ["--eval-n", "4", "--net-arch", "32,32", "--buffer-size", "5000", "--no-progress", "--threads", "1"]


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def _one_error_line(out, code: int = 2) -> str:
    assert out.exit_code == code, out.output
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), out.stderr
    return lines[0]


def _step_folders(run) -> list[int]:
    return sorted(int(p.name.split("-")[1]) for p in (run.local_artifact_dir / "checkpoints").glob("step-*"))


def _tiny_sac(store, steps=300, eval_every=300, use_sde=False, **overrides):
    from cftool.agents import sac
    from cftool.training.sac import train_sac

    config = sac.config_from_options(
        "6p2z", steps=steps, eval_every=eval_every, eval_n=2, net_arch="8", buffer_size=500, threads=1, **overrides
    )
    config.sac.use_sde = use_sde
    return train_sac(config, SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)


# --- 1. train-dreamer --dataset: a real warm start ----------------------------------------------


def test_train_dreamer_warm_starts_its_replay_from_a_collected_dataset(store, tmp_path, monkeypatch):
    """``cftool collect`` writes a dataset; ``train-dreamer --dataset`` puts every one of its
    episodes into the replay before the first env step (it crashed on every dataset before)."""
    from cftool import tracking
    from cftool.training.dreamer import DreamerTrainer
    from cftool.data import open_dataset

    root = tmp_path / "data"
    args = ["--filter", "6p2z", "--policy", "random", "--episodes", "4", "--num-envs", "2"]
    out = runner.invoke(app, ["collect", *args, "--dataset-id", "cftool/warm-v0", "--dataset-root", str(root)])
    assert out.exit_code == 0, out.output
    with open_dataset("cftool/warm-v0", root) as ds:
        episodes, steps = ds.total_episodes, ds.total_steps
    assert episodes == 4 and steps > 0

    at_start = {}
    original = DreamerTrainer.loop

    def loop(self):
        replay = self.agent.replay
        at_start.update(step=self.step, rows=replay.rows, streams=len(replay.streams), last=replay.streams[-1].size)
        return original(self)

    monkeypatch.setattr(DreamerTrainer, "loop", loop)
    out = runner.invoke(
        app,
        ["train-dreamer", "--filter", "6p2z", "--preset", "tiny", "--steps", "40", "--eval-every", "20"]
        + ["--dataset", "cftool/warm-v0", "--dataset-root", str(root)]
        + ["--no-progress", "--threads", "1", "--tracking-uri", store],
    )
    assert out.exit_code == 0, out.output
    assert f"Warm start: {episodes} episodes ({steps:,d} steps)" in out.output
    # Before the first env step: the dataset's rows (one per step plus each episode's first) in a stream of their own.
    assert at_start == {"step": 0, "rows": steps + episodes, "streams": 2 + 1, "last": steps + episodes}
    run = tracking.find_run(out.stdout.split("(id ")[1].split(")")[0], tracking_uri=store)
    assert run.get().info.status == "FINISHED"
    assert run.tags["dataset_episodes"] == str(episodes) and run.tags["dataset_steps"] == str(steps)
    assert run.params["dataset"] == "cftool/warm-v0"


# --- 2. --resume refuses another filter or spec ---------------------------------------------------


def _assert_untouched(run, before: dict) -> None:
    from cftool.training import CHECKPOINT_TAG

    info = run.get()
    assert info.info.status == before["status"] and info.data.tags[CHECKPOINT_TAG] == before["checkpoint"]


def _snapshot(run) -> dict:
    from cftool.training import CHECKPOINT_TAG

    info = run.get()
    return {"status": info.info.status, "checkpoint": info.data.tags[CHECKPOINT_TAG]}


@pytest.mark.parametrize("command", ["train-dreamer", "train-sac"])
def test_resume_refuses_another_filter_or_spec(store, tmp_path, command):
    from cftool import tracking
    from cftool.training.dreamer import train_dreamer

    if command == "train-dreamer":
        result = train_dreamer(tiny_config("6p2z"), SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    else:
        result = _tiny_sac(store, steps=150, eval_every=150)
    run = tracking.find_run(result.run_id, tracking_uri=store)
    before = _snapshot(run)
    base = [command, "--resume", result.run_id, "--steps", "400", "--tracking-uri", store, "--no-progress"]

    line = _one_error_line(runner.invoke(app, [*base, "--filter", "8p4z"]))
    assert "trains on filter 6p2z, not --filter 8p4z" in line and "drop --filter" in line
    line = _one_error_line(runner.invoke(app, [*base, "--spec", str(CUSTOM)]))
    assert f"trains on filter 6p2z, not --spec {CUSTOM}" in line and "drop --spec" in line
    edited = tmp_path / "6p2z.yaml"  # the run's filter by name, another filter by content
    text = (SPEC_DIR / "6p2z.yaml").read_text()
    edited.write_text(text.replace("qu: 3000.0", "qu: 2500.0", 1))
    assert edited.read_text() != text
    line = _one_error_line(runner.invoke(app, [*base, "--spec", str(edited)]))
    assert "differs from it" in line and "drop --spec" in line
    _assert_untouched(run, before)
    assert len(list(tracking.list_runs("6p2z", store))) == 1  # nothing new

    # The run's own filter and spec are accepted (they change nothing).
    out = runner.invoke(app, [*base, "--filter", "6p2z"] + (["--threads", "1"] if command == "train-sac" else []))
    assert out.exit_code == 0, out.output
    out = runner.invoke(app, [*base[:4], "500", *base[5:], "--spec", str(SPEC_DIR / "6p2z.yaml")])
    assert out.exit_code == 0, out.output


# --- 3. --steps bounded, checkpoints retained ---------------------------------------------------


@pytest.mark.parametrize("command", ["train-dreamer", "train-sac"])
def test_steps_over_the_limit_are_refused_before_anything_exists(store, tmp_path, command):
    for steps in ("99999999999999999999999", "1000000001"):
        out = runner.invoke(app, [command, "--filter", "6p2z", "--steps", steps, "--tracking-uri", store])
        line = _one_error_line(out)
        assert "over the limit of 1,000,000,000 env steps" in line, line
    out = runner.invoke(app, [command, "--filter", "6p2z", "--set", "total_steps=2000000000", "--tracking-uri", store])
    assert "over the limit" in _one_error_line(out)
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "mlruns").exists()


def test_resume_to_steps_over_the_limit_is_refused(store):
    from cftool.training.dreamer import train_dreamer

    result = train_dreamer(tiny_config("6p2z"), SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    out = runner.invoke(
        app, ["train-dreamer", "--resume", result.run_id, "--steps", "10000000000", "--tracking-uri", store]
    )
    assert "over the limit" in _one_error_line(out)


def test_kept_steps_rule():
    from cftool.training.checkpoints import kept_steps

    steps = list(range(10, 101, 10))
    assert kept_steps(steps, 100, 3, None) == {80, 90, 100}
    assert kept_steps(steps, 100, 3, 40) == {40, 80, 90, 100}
    assert kept_steps(steps, 100, 0, 40) == set(steps)  # 0 keeps all
    assert kept_steps(steps, 60, 2, None) == {50, 60, 70, 80, 90, 100}  # beyond the newest: left alone
    assert kept_steps(steps, 100, 1, None) == {100}


def test_dreamer_keeps_the_newest_k_and_the_milestones_also_when_resumed_from_an_older_store(store):
    """A run that kept every checkpoint (as every run did before retention, its config.json without
    the field) resumed with ``--keep-checkpoints 2``: the newest 2 and the milestone steps stay; the
    newest one resumes again."""
    from cftool import tracking
    from cftool.training.dreamer import train_dreamer

    config = tiny_config("6p2z", total_steps=70, eval_every=10, milestone_every=40, milestone_n=4, keep_checkpoints=2)
    result = train_dreamer(config, SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    run = tracking.find_run(result.run_id, tracking_uri=store)
    assert _step_folders(run) == [40, 60, 70] and run.params["keep_checkpoints"] == "2"
    assert len(list((run.local_artifact_dir / "checkpoints" / "replay").glob("*.npz"))) == 7  # replay: all chunks

    config = tiny_config("6p2z", total_steps=70, eval_every=10, milestone_every=40, milestone_n=4, keep_checkpoints=0)
    old = tracking.find_run(
        train_dreamer(config, SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False).run_id, tracking_uri=store
    )
    assert _step_folders(old) == [10, 20, 30, 40, 50, 60, 70]
    path = old.local_artifact_dir / "config.json"
    data = json.loads(path.read_text())
    del data["keep_checkpoints"]  # written before the field existed
    path.write_text(json.dumps(data))
    args = ["train-dreamer", "--resume", old.run_id, "--tracking-uri", store, "--no-progress"]
    out = runner.invoke(app, [*args, "--steps", "90", "--keep-checkpoints", "2"])
    assert out.exit_code == 0, out.output
    assert _step_folders(old) == [40, 80, 90]
    assert json.loads(path.read_text())["keep_checkpoints"] == 2
    out = runner.invoke(app, [*args, "--steps", "100", "--keep-checkpoints", "1"])  # the newest is there to resume
    assert out.exit_code == 0, out.output
    assert _step_folders(old) == [40, 80, 100]  # 80: a milestone (a multiple of 40) as 40 is


def test_sac_keeps_the_newest_checkpoint_and_every_replay_chunk(store):
    from cftool import tracking

    out = runner.invoke(
        app,
        ["train-sac", "--filter", "6p2z", "--steps", "300", "--eval-every", "100", "--keep-checkpoints", "1"]
        + [*SAC_TINY, "--tracking-uri", store],
    )
    assert out.exit_code == 0, out.output
    run = tracking.find_run("sac-seed0", "6p2z", store)
    assert _step_folders(run) == [300]
    assert len(list((run.local_artifact_dir / "checkpoints" / "replay").glob("*.npz"))) == 3
    out = runner.invoke(app, ["train-sac", "--resume", run.run_id, "--steps", "400", "--tracking-uri", store])
    assert out.exit_code == 0, out.output
    assert _step_folders(run) == [400]
    from cftool.training.sac import load_sac_policy

    assert load_sac_policy(run.run_id, tracking_uri=store).num_timesteps == 400


def test_keep_checkpoints_must_not_be_negative(store, tmp_path):
    out = runner.invoke(app, ["train-sac", "--filter", "6p2z", "--keep-checkpoints", "-1", "--tracking-uri", store])
    assert "--keep-checkpoints" in _one_error_line(out)
    out = runner.invoke(app, ["train-sac", "--filter", "6p2z", "--set", "keep_checkpoints=-1", "--tracking-uri", store])
    assert "keep_checkpoints must be at least 0" in _one_error_line(out)
    assert not (tmp_path / "mlflow.db").exists()


# --- 4. (issue 35) which SAC step ran -----------------------------------------------------------


def test_the_run_says_which_sac_step_ran(store):
    from cftool import tracking

    fast = tracking.find_run(_tiny_sac(store, steps=150, eval_every=150).run_id, tracking_uri=store)
    assert fast.tags["sac_step"] == "fast" and fast.tags["sac_step_detail"] == "fast"
    sb3 = tracking.find_run(
        _tiny_sac(store, steps=150, eval_every=150, seed=1, use_sde=True).run_id, tracking_uri=store
    )
    assert sb3.tags["sac_step"] == "sb3" and sb3.tags["sac_step_detail"] == "SB3 (gSDE)"


def test_retention_on_a_store_whose_artifacts_are_uploaded(store, tmp_path, monkeypatch):
    """A remote artifact store (the run's artifacts not a local folder): checkpoints are written to
    ``./checkpoints/<run id>/`` and uploaded; pruning lists and deletes them through MLflow's artifact
    repository and removes the upload copy (here MLflow's file repository stands in for a server's)."""
    from cftool import tracking
    from cftool.training.dreamer import train_dreamer

    monkeypatch.setattr(tracking.TrackedRun, "local_artifact_dir", property(lambda self: None))
    config = tiny_config("6p2z", total_steps=40, eval_every=10, keep_checkpoints=1)
    result = train_dreamer(config, SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    run = tracking.find_run(result.run_id, tracking_uri=store)
    listed = run.client.list_artifacts(run.run_id, "checkpoints")
    assert sorted(info.path for info in listed if info.is_dir) == ["checkpoints/replay", "checkpoints/step-000000040"]
    uploaded = tracking.local_path_of(run.artifact_uri) / "checkpoints"
    assert sorted(p.name for p in uploaded.iterdir()) == ["replay", "step-000000040"]
    cache = tmp_path / "checkpoints" / run.run_id / "checkpoints"
    assert sorted(p.name for p in cache.iterdir()) == ["replay", "step-000000040"]
