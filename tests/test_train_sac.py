"""``cftool train-sac``: tracked evaluations, checkpoints that load back, resume, Ctrl-C.

Tiny sizes (300 steps, 8 evaluation filters, a 32x32 network) keep every test well under a minute;
the defaults stay SB3's. The commands run in-process with ``--torch-threads 1``: torch is usually
imported by earlier tests, before ``OMP_WAIT_POLICY=PASSIVE`` could be set, and spinning OpenMP
threads on a busy machine made a 300-step run take minutes instead of seconds.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cftool.agents import sac
from cftool.training import sac as sac_training
from cftool.cli import app

runner = CliRunner()
TINY = ["--eval-n", "8", "--net-arch", "32,32", "--buffer-size", "5000", "--no-progress", "--torch-threads", "1"]


# --- configuration -------------------------------------------------------------------------------


def test_hyperparameters_are_sb3_defaults():
    from stable_baselines3 import SAC

    signature = inspect.signature(SAC.__init__).parameters
    for f in dataclasses.fields(sac.SACHyperparams):
        if f.name == "net_arch":
            assert f.default is None  # SB3's own network
            continue
        assert signature[f.name].default == f.default, f.name


def test_per_filter_defaults_fit_the_paper():
    c6 = sac.config_from_options("6p2z")
    assert (c6.total_steps, c6.eval_every, c6.eval_n, c6.seed, c6.num_envs) == (100_000, 5_000, 500, 0, 1)
    assert c6.sac == sac.SACHyperparams()
    c8 = sac.config_from_options("8p4z")
    assert (c8.total_steps, c8.eval_every) == (1_000_000, 25_000)
    custom = sac.config_from_options("examples/custom_filter.yaml", steps=2000)  # 7 screws: 6p2z's schedule
    assert (custom.total_steps, custom.eval_every) == (2000, 5000)
    assert sac.config_from_options("6p2z", net_arch="64, 32").sac.net_arch == (64, 32)
    with pytest.raises(ValueError, match="--net-arch"):
        sac.parse_net_arch("64,x")


# --- replay-buffer checkpoints (no MLflow) ------------------------------------------------------


class FolderRun:
    """The part of :class:`cftool.tracking.TrackedRun` the checkpointer uses, on a plain folder."""

    def __init__(self, root: Path):
        self.root = root
        self.tags: dict[str, str] = {}

    def path(self, name):
        p = self.root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def commit(self, name):
        pass

    def write_text(self, name, text):
        p = self.path(name)
        p.write_text(text)
        return p

    def set_tags(self, tags):
        self.tags.update({k: str(v) for k, v in tags.items()})

    def fetch(self, name):
        return self.root / name


@pytest.mark.parametrize("num_envs", [1, 3])
def test_incremental_replay_checkpoints_restore_the_buffer_exactly(tmp_path, num_envs):
    """Chunks written at every checkpoint rebuild the buffer, also after it wrapped around."""
    from stable_baselines3 import SAC

    from cftool.spec import resolve_spec

    from cftool.training import setup_torch, step_dir

    setup_torch(1)
    env = sac_training.make_env(resolve_spec("6p2z"), num_envs, base_seed=0)
    model = SAC(
        "MlpPolicy", env, buffer_size=60, learning_starts=1000, policy_kwargs={"net_arch": [8]}, seed=0, device="cpu"
    )
    run = FolderRun(tmp_path)
    ckpt = sac_training.Checkpointer(run)
    for total in (30, 75, 200, 231):  # the buffer (60 // num_envs rows) wraps, once between two checkpoints
        model.learn(total - model.num_timesteps, reset_num_timesteps=False)
        state = {"step": model.num_timesteps, **ckpt.save(model, step_dir(model.num_timesteps), model.num_timesteps)}
    assert (tmp_path / step_dir(231) / "model.zip").is_file() and (tmp_path / step_dir(231) / "rng.pkl").is_file()

    fresh = SAC(
        "MlpPolicy", env, buffer_size=60, learning_starts=1000, policy_kwargs={"net_arch": [8]}, seed=1, device="cpu"
    )
    restored = sac_training.Checkpointer.restore_buffer(run, fresh, state)
    a, b = model.replay_buffer, fresh.replay_buffer
    assert (b.pos, b.full) == (a.pos, a.full) and a.full
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
    assert restored.rows_total == ckpt.rows_total == model.num_timesteps // num_envs


# --- the command ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_sac")
    return root, f"sqlite:///{root}/mlflow.db"


@pytest.fixture
def in_store(store, monkeypatch):
    root, uri = store
    monkeypatch.chdir(root)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return root, uri


def _train(*args):
    result = runner.invoke(app, ["train-sac", *args])
    return result


def _eval_steps(run):
    return [step for step, _ in run.metric_history("eval/success_rate")]


def test_tiny_run_logs_evaluations_checkpoints_and_resumes(in_store):
    from cftool import tracking
    from cftool.evaluation import evaluate_policy
    from cftool.spec import resolve_spec

    root, uri = in_store
    result = _train(
        "--filter", "6p2z", "--steps", "300", "--eval-every", "100", "--seed", "0", "--tracking-uri", uri, *TINY
    )
    assert result.exit_code == 0, result.output
    assert "Finished run sac-seed0" in result.stdout

    run = tracking.find_run("sac-seed0", "6p2z", uri)
    assert _eval_steps(run) == [100, 200, 300]
    for key in ("eval/success_ci_low", "eval/success_ci_high", "eval/mean_return", "eval/mean_steps"):
        assert [s for s, _ in run.metric_history(key)] == [100, 200, 300], key
    for key in ("train/actor_loss", "train/critic_loss", "train/ent_coef", "time/steps_per_second"):
        assert run.metric_history(key), key
    tags = run.tags
    assert (tags["algorithm"], tags["filter"], tags["seed"], tags["variant"]) == ("sac", "6p2z", "0", "sb3-default")
    assert tags[sac_training.CHECKPOINT_TAG] == "checkpoints/step-000000300"
    params = run.params
    assert (
        params["total_steps"] == "300"
        and params["sac.learning_rate"] == "0.0003"
        and params["sac.net_arch"] == "[32, 32]"
    )
    assert run.get().info.status == "FINISHED"

    # Checkpoints are artifacts, on local disk under the run's artifact folder (./mlruns of the cwd).
    artifacts = run.local_artifact_dir
    assert artifacts.is_relative_to(root / "mlruns")
    for step in (100, 200, 300):
        assert (artifacts / f"checkpoints/step-{step:09d}/model.zip").is_file()
    assert (artifacts / "spec/6p2z.yaml").is_file() and (artifacts / "config.yaml").is_file()
    assert (artifacts / "plots/learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # The checkpoint loads back into a policy that the evaluation engine runs.
    spec = resolve_spec("6p2z")
    policy = sac_training.load_sac_policy(run.run_id, tracking_uri=uri)
    assert policy.num_timesteps == 300
    first = evaluate_policy(policy, spec, n=4, seed=0)
    assert first.n == 4 and first.successes == int(first.success.sum()) == round(4 * first.success_rate)
    from cftool.envs.single import CavityFilterEnv
    from cftool.evaluation import evaluation_seeds

    env = CavityFilterEnv(spec=spec)  # each evaluation episode replayed alone, by the policy's own actions
    for seed, ret, length, success in zip(evaluation_seeds(0, 4), first.returns, first.lengths, first.success):
        obs, _ = env.reset(seed=int(seed))
        rewards, terminated, truncated = [], False, False
        while not (terminated or truncated):
            action, _ = policy.predict(obs[None], deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action[0])
            rewards.append(reward)
        assert (len(rewards), terminated) == (length, success) and sum(rewards) == pytest.approx(ret, rel=1e-5)
    again = evaluate_policy(
        sac_training.load_sac_policy(artifacts / "checkpoints/step-000000300/model.zip"), spec, n=4, seed=0
    )
    np.testing.assert_array_equal(first.returns, again.returns)
    assert (
        sac_training.load_sac_policy("sac-seed0", step=100, tracking_uri=uri, filter_name="6p2z").num_timesteps == 100
    )

    # --resume continues the same run from step 300 to the new total; metrics continue at 400, 500.
    result = _train(
        "--resume",
        "sac-seed0",
        "--filter",
        "6p2z",
        "--steps",
        "500",
        "--eval-every",
        "100",  # same --eval-every: allowed
        "--tracking-uri",
        uri,
        "--no-progress",
        "--torch-threads",
        "1",
    )
    assert result.exit_code == 0, result.output
    assert "at step 300 of 500" in result.output
    run = tracking.find_run(run.run_id, tracking_uri=uri)
    assert _eval_steps(run) == [100, 200, 300, 400, 500]
    assert run.tags[sac_training.CHECKPOINT_TAG] == "checkpoints/step-000000500"
    assert run.tags["total_steps"] == "500" and run.params["total_steps"] == "300"  # MLflow params are immutable
    assert json.loads(run.fetch("config.json").read_text())["total_steps"] == 500
    state = json.loads(run.fetch("checkpoints/step-000000500/state.json").read_text())
    assert state["rows_total"] == 500 and state["segment"] == 1
    assert [c["end"] for c in state["chunks"]] == [100, 200, 300, 400, 500]
    assert sac_training.load_sac_policy(run.run_id, tracking_uri=uri).num_timesteps == 500
    assert len(tracking.list_runs("6p2z", tracking_uri=uri, filter_string="attributes.run_name = 'sac-seed0'")) == 1

    # A resumed run keeps its settings, and --steps must go beyond the checkpoint.
    result = _train("--resume", run.run_id, "--steps", "600", "--eval-n", "9", "--tracking-uri", uri)
    assert result.exit_code == 2 and "has --eval-n 8" in result.output
    result = _train("--resume", run.run_id, "--steps", "400", "--tracking-uri", uri)
    assert result.exit_code == 2 and "already at step 500" in result.output
    result = _train("--resume", "no-such-run", "--tracking-uri", uri)
    assert result.exit_code == 2 and "no run with id or name 'no-such-run'" in result.output


def _interrupt_on_evaluation(monkeypatch, at_call: int, how: str):
    """Make the ``at_call``-th evaluation press Ctrl-C (SIGINT), send SIGTERM, or raise KeyboardInterrupt."""
    import cftool.evaluation as evaluation

    real = evaluation.evaluate_policy
    calls = {"n": 0}

    def evaluate(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == at_call:
            if how == "keyboardinterrupt":
                raise KeyboardInterrupt
            os.kill(os.getpid(), {"sigint": signal.SIGINT, "sigterm": signal.SIGTERM}[how])
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate_policy", evaluate)


@pytest.mark.parametrize("how", ["sigint", "keyboardinterrupt", "sigterm"])
def test_ctrl_c_saves_a_checkpoint_and_resume_continues(in_store, monkeypatch, how):
    """Ctrl-C and SIGTERM stop at the next step; a KeyboardInterrupt (a second Ctrl-C) right away."""
    from cftool import tracking

    _, uri = in_store
    seed = {"sigint": "1", "keyboardinterrupt": "2", "sigterm": "3"}[how]
    _interrupt_on_evaluation(monkeypatch, at_call=2, how=how)
    result = _train(
        "--filter", "6p2z", "--steps", "400", "--eval-every", "100", "--seed", seed, "--tracking-uri", uri, *TINY
    )
    assert result.exit_code == (143 if how == "sigterm" else 130), result.output
    lines = [line for line in result.stderr.splitlines() if line.startswith("Interrupted")]
    assert len(lines) == 1 and "checkpoint saved" in lines[0] and "--resume" in lines[0]

    run = tracking.find_run(f"sac-seed{seed}", "6p2z", uri)
    assert run.get().info.status == "KILLED"
    step = int(run.tags[sac_training.CHECKPOINT_STEP_TAG])
    # Either way the checkpoint is at step 200 and holds exactly 200 transitions.
    if how != "keyboardinterrupt":  # the signal stops training at the next step: the evaluation at 200 completes
        assert _eval_steps(run) == [100, 200] and step == 200
    else:  # the exception leaves the evaluation at 200 unfinished
        assert _eval_steps(run) == [100] and step == 200
    state = json.loads(run.fetch(f"checkpoints/step-{step:09d}/state.json").read_text())
    assert state["rows_total"] == step

    monkeypatch.undo()
    monkeypatch.chdir(in_store[0])
    result = _train("--resume", run.run_id, "--tracking-uri", uri, "--no-progress", "--torch-threads", "1")
    assert result.exit_code == 0, result.output
    assert _eval_steps(tracking.find_run(run.run_id, tracking_uri=uri))[-2:] == [300, 400]
    assert sac_training.load_sac_policy(run.run_id, tracking_uri=uri).num_timesteps == 400


def test_usage_errors_exit_2(in_store):
    _, uri = in_store
    result = _train("--steps", "10", "--tracking-uri", uri)
    assert result.exit_code == 2 and "--filter" in result.output
    result = _train("--filter", "6p2z", "--net-arch", "a,b", "--tracking-uri", uri)
    assert result.exit_code == 2 and "--net-arch" in result.output
    custom = str(Path(__file__).resolve().parent.parent / "examples" / "custom_filter.yaml")
    result = _train("--resume", "x", "--spec", custom, "--tracking-uri", uri)  # a --spec must be the run's own
    assert result.exit_code == 2 and "no run with id or name 'x'" in result.output


def test_bfloat16_products_are_their_own_variant_and_survive_resume(in_store, monkeypatch):
    """``--set compute_dtype=bfloat16``: the start line says so, the run is tagged
    ``sb3-default-bf16`` (compare keeps it apart from SB3's arithmetic), its training steps run the
    bfloat16 products, and a resume continues in them (model.zip does not carry the setting)."""
    from cftool import tracking
    from cftool.agents.sac.fast import FastSAC

    _, uri = in_store
    seen = []
    original = FastSAC.train

    def train(self, gradient_steps, batch_size=64):
        original(self, gradient_steps, batch_size)
        seen.append((self.fast_path, self._fast.compute_dtype if self._fast else None))

    monkeypatch.setattr(FastSAC, "train", train)
    args = ["--filter", "6p2z", "--seed", "1", "--eval-every", "150", "--tracking-uri", uri, *TINY]
    result = _train(*args, "--steps", "150", "--set", "compute_dtype=bfloat16")
    assert result.exit_code == 0, result.output
    assert "bfloat16 products" in " ".join(result.output.split())
    assert "variant_suffix" not in result.output  # compute_dtype names its own variant: no note
    run = tracking.find_run("sac-bf16-seed1", "6p2z", uri)  # the variant is in the name; SB3's is not
    assert run.tags["variant"] == "sb3-default-bf16" and run.params["compute_dtype"] == "bfloat16"
    assert seen and set(seen) == {("fast", "bfloat16")}
    seen.clear()
    result = _train("--resume", run.run_id, "--steps", "300", "--tracking-uri", uri, "--no-progress")
    assert result.exit_code == 0, result.output
    assert seen and set(seen) == {("fast", "bfloat16")}
    assert _eval_steps(tracking.find_run(run.run_id, tracking_uri=uri)) == [150, 300]


def test_compute_dtype_is_validated(in_store):
    _, uri = in_store
    result = _train("--filter", "6p2z", "--set", "compute_dtype=float16", "--tracking-uri", uri)
    assert result.exit_code == 2 and "compute_dtype must be 'float32' or 'bfloat16'" in result.output
