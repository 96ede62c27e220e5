"""``cftool evaluate`` and ``--seeds``: reproducible numbers, the evaluation run's tags and metrics,
trained agents loaded from runs and checkpoints, datasets, figures, one-line errors, and the
multi-seed protocol (a parent run with one child run per seed).

Everything runs in-process (typer's CliRunner) in one temporary MLflow store, with tiny sizes:
SAC runs of 100 steps with a 16x16 network, a 60-step Dreamer, evaluations on 4 to 20 filters.
"""

from __future__ import annotations

import json
import os
import signal
import numpy as np
import pytest
from typer.testing import CliRunner

from cftool.cli import app
from cftool.evaluation import evaluate_policy, evaluation_seeds, wilson_interval
from cftool.spec import SPEC_DIR, resolve_spec

runner = CliRunner()
SPEC = resolve_spec("6p2z")
#: The tiny preset (cftool/configs/dreamer.yaml) for 40 steps, evaluations at 20 and 40.
TINY_DREAMER = ["--preset", "tiny", "--steps", "40", "--eval-every", "20"]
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
KEYS = {
    "success_rate",
    "ci_low",
    "ci_high",
    "mean_steps",
    "mean_return",
    "n",
    "seed",
    "failures_per_mask",
    "policy",
    "filter",
    "training_run_id",
    "step",
    "successes",
    "evaluation_run_id",
}
VARYING = {"wall_seconds", "evaluation_run_id"}  # all other fields must repeat exactly


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    return root, f"sqlite:///{root}/mlflow.db"


@pytest.fixture
def uri(store, monkeypatch):
    root, uri = store
    monkeypatch.chdir(root)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return uri


@pytest.fixture(scope="module")
def seeds_run(store):
    """``train-sac --seeds 0-1``: trained once, used by the --seeds test and the --run tests."""
    root, uri = store
    cwd = os.getcwd()
    os.chdir(root)
    try:
        result = runner.invoke(app, ["train-sac", *TINY_SAC, "--seeds", "0-1", "--tracking-uri", uri])
    finally:
        os.chdir(cwd)
    assert result.exit_code == 0, result.output
    return result


def evaluate(*args: str, uri: str):
    return runner.invoke(app, ["evaluate", *args, "--tracking-uri", uri, "--no-progress"])


def evaluate_json(*args: str, uri: str) -> dict:
    result = evaluate(*args, "--json", uri=uri)
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)  # the JSON object and nothing else


def numbers(payload: dict) -> dict:
    return {k: v for k, v in payload.items() if k not in VARYING}


# --- baselines -----------------------------------------------------------------------------------


def test_random_policy_json_is_reproducible_and_matches_the_engine(uri):
    args = ["--policy", "random", "--filter", "6p2z", "--n", "20", "--seed", "3", "--num-envs", "8"]
    first, again = evaluate_json(*args, uri=uri), evaluate_json(*args, uri=uri)
    assert KEYS <= set(first)
    assert numbers(first) == numbers(again)
    assert first["evaluation_run_id"] != again["evaluation_run_id"]
    assert (first["policy"], first["filter"], first["n"], first["seed"], first["step"], first["training_run_id"]) == (
        "random",
        "6p2z",
        20,
        3,
        0,
        None,
    )
    # The numbers are the shared engine's on the evaluation filters of seed 3, the policy seeded with it.
    from cftool.agents.base import make_policy

    direct = evaluate_policy(make_policy("random", SPEC, seed=3), SPEC, n=20, seed=3, num_envs=8)
    assert first["mean_return"] == pytest.approx(direct.mean_return, rel=1e-12)
    assert first["successes"] == direct.successes and first["success_rate"] == direct.successes / 20
    assert (first["ci_low"], first["ci_high"]) == pytest.approx(wilson_interval(direct.successes, 20))
    assert first["failures_per_mask"] == direct.failures_per_mask
    other = evaluate_json(
        "--policy", "random", "--filter", "6p2z", "--n", "20", "--seed", "4", "--num-envs", "8", uri=uri
    )
    assert other["mean_return"] != first["mean_return"]


def test_evaluation_run_has_the_tags_params_metrics_and_artifacts(uri):
    from cftool import tracking

    payload = evaluate_json(
        "--policy", "zero", "--filter", "6p2z", "--n", "12", "--seed", "5", "--num-envs", "4", uri=uri
    )
    run = tracking.find_run(payload["evaluation_run_id"], tracking_uri=uri)
    assert run.name == "eval-zero" and run.get().info.status == "FINISHED"
    assert run.get().info.experiment_id == tracking.get_or_create_experiment("6p2z", uri)
    tags = run.tags
    assert tracking.run_kind(tags) == tracking.RUN_KIND_EVALUATION
    assert (tags["algorithm"], tags["variant"], tags["filter"], tags["seed"], tags["eval_seed"]) == (
        "zero",
        "default",
        "6p2z",
        "5",
        "5",
    )
    assert tracking.TRAINING_RUN_TAG not in tags
    assert {k: run.params[k] for k in ("n", "seed", "num_envs", "step")} == {
        "n": "12",
        "seed": "5",
        "num_envs": "4",
        "step": "0",
    }
    for key, value in (
        ("eval/success_rate", payload["success_rate"]),
        ("eval/success_ci_low", payload["ci_low"]),
        ("eval/success_ci_high", payload["ci_high"]),
        ("eval/mean_return", payload["mean_return"]),
        ("eval/n", 12),
    ):
        assert run.metric_history(key) == [(0, pytest.approx(value))], key
    ((step, mean_steps),) = run.metric_history("eval/mean_steps")
    assert (
        payload["mean_steps"] is None and step == 0 and np.isnan(mean_steps)
    )  # no success: NaN in MLflow, null in JSON
    assert json.loads(run.fetch("evaluation.json").read_text()) == payload
    rows = run.fetch("episodes.csv").read_text().splitlines()
    assert rows[0] == "seed,success,steps,return" and len(rows) == 13
    assert [int(r.split(",")[0]) for r in rows[1:]] == [int(s) for s in evaluation_seeds(5, 12)]
    assert np.mean([float(r.split(",")[3]) for r in rows[1:]]) == pytest.approx(payload["mean_return"], rel=1e-5)
    assert run.fetch("spec/6p2z.yaml").read_text() == (SPEC_DIR / "6p2z.yaml").read_text()


def test_save_dataset_and_figure(uri, tmp_path):
    from cftool.data import open_dataset

    figure = tmp_path / "episodes.png"
    args = [
        "--policy",
        "zero",
        "--filter",
        "6p2z",
        "--n",
        "6",
        "--num-envs",
        "4",
        "--save-dataset",
        "cftool/eval-zero-v0",
        "--root",
        str(tmp_path),
        "--figure",
        str(figure),
    ]
    payload = evaluate_json(*args, uri=uri)
    with open_dataset("cftool/eval-zero-v0", tmp_path) as ds:
        episodes = list(ds)
        assert len(episodes) == 6 and ds.cftool["seed_scheme"] == "cftool.evaluation.evaluation_seeds"
        assert ds.cftool["evaluation"]["policy"] == "zero"
    assert sorted(ep.seed for ep in episodes) == [int(s) for s in evaluation_seeds(0, 6)]
    assert sum(ep.success for ep in episodes) == payload["successes"]
    assert np.mean([ep.rewards.sum() for ep in episodes]) == pytest.approx(payload["mean_return"], rel=1e-9)
    for ep in episodes:
        assert ep.observations.shape == (len(ep) + 1, SPEC.obs_dim) and ep.actions.shape == (len(ep), SPEC.n_screws)
        assert not ep.actions.any()  # the zero policy
    data = figure.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width > 1000 and height > 600  # 3 episodes x 5 steps of panels
    # The same dataset id again: refused before anything is evaluated.
    result = evaluate(*args, uri=uri)
    assert result.exit_code == 1 and "already exists" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_figure_steps_and_observation_response():
    from cftool.envs.observation import observation_sparams
    from cftool.envs.single import CavityFilterEnv
    from cftool.evaluate import figure_steps

    assert (
        figure_steps(100) == [0, 1, 2, 3, 100] and figure_steps(2) == [0, 1, 2] and figure_steps(4) == [0, 1, 2, 3, 4]
    )
    env = CavityFilterEnv(spec=SPEC)
    obs, _ = env.reset(seed=7)
    s = observation_sparams(SPEC, obs)
    o = obs.reshape(SPEC.grid.points, 4, 2)
    np.testing.assert_allclose(s.s21[0], o[:, 2, 0] + 1j * o[:, 2, 1])
    np.testing.assert_allclose(s.s11[0], o[:, 0, 0] + 1j * o[:, 0, 1])
    np.testing.assert_allclose(s.freq_mhz, SPEC.grid.freq_mhz())


# --- trained agents ------------------------------------------------------------------------------


def test_seeds_make_a_parent_run_with_one_child_per_seed(seeds_run, uri):
    from cftool import tracking

    runs = tracking.list_runs("6p2z", uri)
    parents = [r for r in runs if tracking.run_kind(r.data.tags) == tracking.RUN_KIND_PARENT]
    assert len(parents) == 1
    parent = parents[0]
    tags = parent.data.tags
    assert (tags["algorithm"], tags["variant"], tags["filter"], tags["seeds"]) == ("sac", "sb3-default", "6p2z", "0,1")
    assert parent.info.status == "FINISHED" and parent.info.run_name == "sac-seeds0,1"
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert sorted(r.data.tags["seed"] for r in children) == ["0", "1"]
    for child in children:
        assert tracking.run_kind(child.data.tags) == tracking.RUN_KIND_TRAINING and child.info.status == "FINISHED"
        assert child.data.tags["cftool.checkpoint"] == "checkpoints/step-000000100"
        assert tags[f"child.{child.data.tags['seed']}"] == child.info.run_id
    assert parent.data.params["seed"] == "0,1" and parent.data.params["total_steps"] == "100"
    summary = json.loads(tracking.find_run(parent.info.run_id, tracking_uri=uri).fetch("seeds.json").read_text())
    assert [r["seed"] for r in summary["runs"]] == [0, 1] and summary["remaining"] == []
    assert "sac-seed0" in seeds_run.stdout and "sac-seed1" in seeds_run.stdout and "final success" in seeds_run.stdout
    # The parent holds no checkpoint: evaluate points at its seeds.
    result = evaluate("--run", parent.info.run_id, uri=uri)
    assert result.exit_code == 2 and "parent of a multi-seed training" in result.stderr


def test_evaluate_run_loads_the_checkpoint_and_links_the_training_run(seeds_run, uri):
    from cftool import tracking
    from cftool.training.sac import load_sac_policy

    training = tracking.find_run("sac-seed1", "6p2z", uri)
    payload = evaluate_json("--run", "sac-seed1", "--filter", "6p2z", "--n", "10", uri=uri)
    assert (payload["policy"], payload["training_run_id"], payload["step"]) == ("sac", training.run_id, 100)
    direct = evaluate_policy(load_sac_policy(training.run_id, tracking_uri=uri), SPEC, n=10, seed=0)
    assert payload["mean_return"] == pytest.approx(direct.mean_return, rel=1e-9)
    run = tracking.find_run(payload["evaluation_run_id"], tracking_uri=uri)
    tags = run.tags
    assert run.name == "eval-sac-seed1" and tags[tracking.TRAINING_RUN_TAG] == training.run_id
    assert (tags["algorithm"], tags["variant"], tags["seed"], tags[tracking.RUN_KIND_TAG]) == (
        "sac",
        "sb3-default",
        "1",
        "evaluation",
    )
    assert run.metric_history("eval/success_rate") == [
        (100, pytest.approx(payload["success_rate"]))
    ]  # step = the checkpoint's env step
    # No source: the newest finished training run (not the evaluation or parent runs logged since).
    assert evaluate_json("--n", "10", uri=uri)["training_run_id"] == training.run_id
    # The checkpoint folder itself: detected as SAC, linked to its run, the same numbers.
    folder = training.local_artifact_dir / "checkpoints/step-000000100"
    from_folder = evaluate_json("--checkpoint", str(folder), "--n", "10", uri=uri)
    assert numbers(from_folder) | {"checkpoint": None} == numbers(payload) | {"checkpoint": None}
    assert (
        evaluate_json("--checkpoint", str(folder / "model.zip"), "--filter", "6p2z", "--n", "10", uri=uri)[
            "mean_return"
        ]
        == payload["mean_return"]
    )


def test_collect_plays_a_trained_agent_from_a_run_or_a_checkpoint(seeds_run, uri, tmp_path, monkeypatch):
    """``collect --policy <run or checkpoint>``: the stored actions are the agent's own (deterministic SAC)."""
    from cftool import tracking
    from cftool.training.sac import load_sac_policy
    from cftool.data import open_dataset

    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    training = tracking.find_run("sac-seed0", "6p2z", uri)
    folder = training.local_artifact_dir / "checkpoints/step-000000100"
    model = load_sac_policy(folder)
    for ref, name in ((training.run_id, "by-run-v0"), (str(folder), "by-folder-v0")):
        result = runner.invoke(
            app,
            [
                "collect",
                "--filter",
                "6p2z",
                "--policy",
                ref,
                "--episodes",
                "3",
                "--num-envs",
                "3",
                "--dataset-id",
                f"cftool/{name}",
                "--root",
                str(tmp_path),
            ],
        )
        assert result.exit_code == 0, result.output
        episodes = list(open_dataset(f"cftool/{name}", tmp_path).episodes())
        assert len(episodes) == 3
        first = episodes[0]
        expected, _ = model.predict(first.observations[:-1], deterministic=True)
        np.testing.assert_allclose(first.actions, np.clip(expected, -1, 1), atol=1e-6)
    bad = runner.invoke(
        app,
        [
            "collect",
            "--filter",
            "8p4z",
            "--policy",
            training.run_id,
            "--episodes",
            "1",
            "--dataset-id",
            "cftool/bad-v0",
            "--root",
            str(tmp_path),
        ],
    )
    assert bad.exit_code == 2 and "does not fit 8p4z" in bad.output and "Traceback" not in bad.output, bad.output
    unknown = runner.invoke(
        app,
        [
            "collect",
            "--filter",
            "6p2z",
            "--policy",
            "no-such-agent",
            "--episodes",
            "1",
            "--dataset-id",
            "cftool/bad-v0",
            "--root",
            str(tmp_path),
        ],
    )
    assert (
        unknown.exit_code == 2 and "unknown policy" in unknown.output and len(unknown.stderr.strip().splitlines()) == 1
    ), unknown.output


def test_evaluate_a_dreamer_run_and_checkpoint(uri):
    from cftool.agents.dreamer.config import tiny_config
    from cftool.training.dreamer import train_dreamer

    trained = train_dreamer(tiny_config("6p2z"), SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False)
    payload = evaluate_json("--run", trained.run_id, "--n", "4", "--num-envs", "4", uri=uri)
    assert (payload["policy"], payload["variant"], payload["step"], payload["training_run_id"]) == (
        "dreamer",
        "learned",
        60,
        trained.run_id,
    )
    from cftool import tracking

    folder = tracking.find_run(trained.run_id, tracking_uri=uri).local_artifact_dir / "checkpoints/step-000000060"
    again = evaluate_json("--checkpoint", str(folder / "agent.pt"), "--n", "4", "--num-envs", "4", uri=uri)
    assert (again["policy"], again["training_run_id"], again["step"]) == ("dreamer", trained.run_id, 60)
    assert again["mean_return"] == pytest.approx(payload["mean_return"], rel=1e-6)
    assert payload["plan_candidates"] == 1  # as trained

    # --plan N: the same agent acting with the best of N candidates; repeatable, logged, and kept out of compare
    planned = evaluate_json("--run", trained.run_id, "--n", "4", "--num-envs", "4", "--plan", "8", uri=uri)
    assert planned["plan_candidates"] == 8 and planned["mean_return"] != payload["mean_return"]
    repeat = evaluate_json("--run", trained.run_id, "--n", "4", "--num-envs", "4", "--plan", "8", uri=uri)
    assert numbers(repeat) == numbers(planned)
    eval_run = tracking.find_run(planned["evaluation_run_id"], tracking_uri=uri)
    assert eval_run.params["plan_candidates"] == "8"
    from cftool.compare import load_store

    data = load_store("6p2z", uri)
    used = set(data.evaluations["run_id"])
    assert payload["evaluation_run_id"] in used and planned["evaluation_run_id"] not in used
    assert (
        f"left out 2 evaluation run(s) of training run {trained.run_id[:8]} that acted with plan_candidates=8 "
        "(the training run's: 1); they measure another policy"
    ) in data.notes  # planned and repeat
    for args, message in (
        (["--policy", "random", "--filter", "6p2z", "--plan", "4"], "--plan applies to Dreamer agents"),
        (["--run", trained.run_id, "--plan", "0"], "--plan 0: give at least 1 candidate"),
    ):
        bad = evaluate(*args, "--n", "4", uri=uri)
        assert bad.exit_code == 2 and message in bad.output and "Traceback" not in bad.output, bad.output


def test_seeds_on_train_dreamer(uri, monkeypatch):
    from cftool import tracking

    result = runner.invoke(
        app,
        ["train-dreamer", "--filter", "6p2z", *TINY_DREAMER, "--seeds", "5,7", "--no-progress", "--tracking-uri", uri],
    )
    assert result.exit_code == 0, result.output
    parent = tracking.find_run("dreamer-learned-seeds5,7", "6p2z", uri)
    assert tracking.run_kind(parent.tags) == tracking.RUN_KIND_PARENT and parent.tags["variant"] == "learned"
    assert parent.get().info.status == "FINISHED" and parent.tags["seeds"] == "5,7"
    children = tracking.list_runs("6p2z", uri, filter_string=f"tags.`mlflow.parentRunId` = '{parent.run_id}'")
    assert sorted(r.info.run_name for r in children) == ["dreamer-learned-seed5", "dreamer-learned-seed7"]
    # Each seed trained its own 40 steps (evaluations at 20 and 40, a checkpoint at 40) under its own seed,
    # and the parent's summary reports each child's own final evaluation.
    summary = {row["seed"]: row for row in json.loads(parent.fetch("seeds.json").read_text())["runs"]}
    assert sorted(summary) == [5, 7]
    for child in children:
        seed = int(child.data.tags["seed"])
        run = tracking.find_run(child.info.run_id, tracking_uri=uri)
        assert child.info.run_name == f"dreamer-learned-seed{seed}" and run.params["seed"] == str(seed)
        assert child.info.status == "FINISHED" and parent.tags[f"child.{seed}"] == child.info.run_id
        assert [s for s, _ in run.metric_history("eval/success_rate")] == [20, 40]
        assert run.tags["cftool.checkpoint_step"] == "40" and run.params["total_steps"] == "40"
        row = summary[seed]
        assert (row["run_id"], row["steps"], row["total_steps"]) == (child.info.run_id, 40, 40)
        assert (row["interrupted"], row["eval_n"]) == (False, 4)
        logged = [run.metric_history(f"eval/{k}")[-1][1] for k in ("success_rate", "success_ci_low", "success_ci_high")]
        assert [row["success_rate"], row["ci_low"], row["ci_high"]] == logged
        assert f"seed {seed}: {child.info.run_id}" in result.stdout  # the closing "Run ids:" line


def test_ctrl_c_during_seeds_stops_after_the_checkpoint_and_says_how_to_resume(uri, monkeypatch):
    import cftool.evaluation as evaluation
    from cftool import tracking

    real = evaluation.evaluate_policy
    calls = {"n": 0}

    def evaluate_then_ctrl_c(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # seed 3's first evaluation (seed 2 evaluates at steps 100 and 200)
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate_policy", evaluate_then_ctrl_c)
    args = [*TINY_SAC]
    args[args.index("--steps") + 1] = "200"
    result = runner.invoke(app, ["train-sac", *args, "--seeds", "2-4", "--tracking-uri", uri])
    assert result.exit_code == 130, result.output
    seed3 = tracking.find_run("sac-seed3", "6p2z", uri)
    assert seed3.get().info.status == "KILLED" and seed3.tags["cftool.checkpoint_step"] == "100"
    assert f"continue it with: cftool train-sac --resume {seed3.run_id}" in result.stderr
    assert "Seeds not trained yet: 4" in result.stderr
    parent = tracking.find_run(seed3.tags["mlflow.parentRunId"], tracking_uri=uri)
    assert parent.get().info.status == "KILLED" and run_names(uri, "sac-seed4") == []


def run_names(uri: str, name: str) -> list[str]:
    from cftool import tracking

    return [r.info.run_name for r in tracking.list_runs("6p2z", uri, filter_string=f"attributes.run_name = '{name}'")]


# --- errors --------------------------------------------------------------------------------------


@pytest.fixture
def unfinished_run(uri):
    """A training run without a checkpoint (it stopped before its first one)."""
    from cftool import tracking

    run = tracking.start_run(
        "6p2z", "sac-nockpt", tags=tracking.standard_tags("sac", "6p2z", 9, "sb3-default"), tracking_uri=uri
    )
    run.finish("KILLED")
    return run


@pytest.mark.parametrize(
    "args, message",
    [
        (["--run", "no-such-run"], "no run with id or name 'no-such-run'"),
        (["--run", "sac-nockpt"], "has no checkpoint"),
        (["--run", "x", "--policy", "random"], "give one of --run, --checkpoint and --policy"),
        (
            ["--policy", "no-such-policy", "--filter", "6p2z"],
            "unknown policy 'no-such-policy'; expected one of: random",
        ),
        (["--policy", "random"], "needs the filter"),
        (["--policy", "random", "--filter", "6p2z", "--n", "0"], "--n must be at least 1"),
        (["--policy", "random", "--filter", "6p2z", "--seed", "-1"], "--seed must be >= 0"),
        (["--checkpoint", "mlflow.db"], "not a checkpoint (neither a SAC model.zip nor a Dreamer agent.pt)"),
        (["--checkpoint", "no/such/path"], "no such file or folder"),
        (["--policy", "random", "--filter", "6p2z", "--step", "100"], "--step picks a checkpoint of a training run"),
        (["--policy", "random", "--filter", "6p2z", "--figure", "x.gif"], "unsupported image format"),
    ],
)
def test_bad_inputs_exit_2_with_one_line(uri, unfinished_run, args, message):
    result = evaluate(*args, uri=uri)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and message in lines[0], result.stderr
    assert "Traceback" not in result.output and result.stdout == ""


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seeds", "0-1", "--seed", "3"], "drop --seed"),
        (["--seeds", "0-1", "--resume", "sac-seed0"], "--seeds starts new runs"),
        (["--seeds", "3-1"], "runs backwards"),
        (["--seeds", "0,x"], "give seeds as a range"),
        (["--seeds", "1,1"], "seed 1 is given twice"),
        (["--seeds", "0-300"], "out of range"),
    ],
)
def test_bad_seeds_exit_2_with_one_line(uri, args, message):
    result = runner.invoke(app, ["train-sac", "--filter", "6p2z", *args, "--tracking-uri", uri])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr


def test_parse_and_format_seeds():
    from cftool.multiseed import format_seeds, parse_seeds

    assert parse_seeds("0-9") == list(range(10)) and parse_seeds("0,3,5") == [0, 3, 5] and parse_seeds("4") == [4]
    assert parse_seeds("0-2, 7") == [0, 1, 2, 7]
    assert (
        format_seeds(range(10)) == "0-9"
        and format_seeds([0, 3, 5]) == "0,3,5"
        and format_seeds([0, 1, 2, 7, 8]) == "0-2,7,8"
    )
    assert format_seeds([4]) == "4" and format_seeds([0, 1]) == "0,1"


def test_train_dreamer_set_changes_config_fields_and_logs_them(uri, monkeypatch):
    from cftool import tracking

    args = ["train-dreamer", "--filter", "6p2z", *TINY_DREAMER, "--no-progress", "--tracking-uri", uri]
    result = runner.invoke(
        app, [*args, "--set", "model.discount=0.5", "--set", "batch_length=6", "--set", "variant_suffix=g05"]
    )
    assert result.exit_code == 0, result.output
    run = tracking.find_run("dreamer-learned-g05-seed0", "6p2z", uri)
    params = run.get().data.params
    assert params["model.discount"] == "0.5" and params["batch_length"] == "6" and run.tags["variant"] == "learned-g05"
    result = runner.invoke(app, [*args, "--set", "model.horizon=2"])
    assert result.exit_code == 0 and "this run joins the 'learned' runs" in result.stderr
    # A setting that names its own variant (the decoder's σ) is not one that mixes runs.
    result = runner.invoke(app, [*args, "--set", "model.decoder_std=1.0", "--set", "model.horizon=2"])
    assert result.exit_code == 0 and "changed model.horizon without" in result.stderr
    assert "joins the 'fixed1' runs" in result.stderr
    result = runner.invoke(app, [*args, "--set", "model.horizon=two"])
    assert result.exit_code == 2 and "--set model.horizon=two: expected int" in result.stderr
