"""The shared training layer (cftool.training) and the agent registry, for SAC and Dreamer alike:
schedules, resume that restores everything, SIGTERM in a real subprocess, seeds that never touch
evaluation filters, a third agent kind that `evaluate` loads untouched, and an import graph without
cycles."""

from __future__ import annotations

import ast
import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cftool.agents.dreamer.config import tiny_config
from cftool.spec import SPEC_DIR
from cftool.training import Every

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()
SAC_TINY = ["--eval-n", "4", "--net-arch", "32,32", "--buffer-size", "5000", "--no-progress", "--threads", "1"]


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


# --- schedules -----------------------------------------------------------------------------------


def test_every_keeps_the_grid_across_a_resume_and_jumps():
    every = Every(4000, 6000)  # a run resumed at 6000 keeps the 4000-step grid
    assert [s for s in range(6001, 16001) if every.due(s)] == [8000, 12000, 16000]
    jumpy = Every(10, 0)
    assert [s for s in (3, 9, 25, 29, 30, 31) if jumpy.due(s)] == [25, 30]  # several multiples at once: due once
    never = Every(None, 0)
    assert not any(never.due(s) for s in range(0, 1000, 7))


def test_train_ratio_gives_the_updates_it_promises():
    from cftool.training.dreamer import target_updates

    c = tiny_config("6p2z", prefill=20, pretrain=2, batch_size=2, batch_length=8)  # 16 replayed steps per update
    c.train_ratio = 8.0  # one update every 2 env steps
    assert [target_updates(c, s) for s in (0, 19, 20, 21, 22, 60)] == [0, 0, 2, 2, 3, 22]
    assert c.replay_ratio == 8.0
    c.train_ratio = None  # the fallback: one update every train_every steps
    assert target_updates(c, 60) == 2 + 40 // 5 and c.replay_ratio == 16 / 5


def test_train_ratio_run_does_that_many_updates(store):
    from cftool.training.dreamer import train_dreamer

    c = tiny_config("6p2z", total_steps=40, eval_every=40)
    c.train_ratio = 16.0  # one update per env step with 2 × 8 sequences
    result = train_dreamer(c, SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    assert result.updates == 2 + (40 - 20) and result.steps == 40
    from cftool import tracking

    assert tracking.find_run(result.run_id, tracking_uri=store).params["train_ratio"] == "16.0"


# --- resume restores everything ------------------------------------------------------------------


def _flat_state(obj):
    """Tensors and arrays of a nested state (state dicts, optimiser states) as numpy, for equality."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().numpy().copy()
    if isinstance(obj, dict):
        return {k: _flat_state(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_flat_state(v) for v in obj]
    return copy.deepcopy(obj)


def _assert_equal(a, b, path="state"):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _assert_equal(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_equal(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=path)
    else:
        assert a == b, path


def test_dreamer_resume_restores_weights_optimisers_replay_and_generators(store, monkeypatch):
    from cftool.agents import registry
    from cftool.training import dreamer as dtrain
    from cftool.training import resume_run

    saved = {}
    real = dtrain.DreamerTrainer.write_checkpoint

    def record(self, folder, step):
        out = real(self, folder, step)
        saved.update(
            agent=_flat_state(self.agent.state_dict()),
            replay=[dict(s.view()) for s in self.agent.replay.streams],
            rng=copy.deepcopy(self.rng.bit_generator.state),
            sizes=self.agent.replay.sizes(),
        )
        saved["replay"] = [{k: np.array(v) for k, v in s.items()} for s in saved["replay"]]
        return out

    monkeypatch.setattr(dtrain.DreamerTrainer, "write_checkpoint", record)
    result = dtrain.train_dreamer(tiny_config("6p2z"), SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    session = resume_run(registry.get("dreamer"), result.run_id, total_steps=100, tracking_uri=store)
    trainer = dtrain._resumed_trainer(False)(session)
    assert trainer.step == 60 and trainer.updates == result.updates
    _assert_equal(_flat_state(trainer.agent.state_dict()), saved["agent"], "agent")  # networks, optimisers, counters
    assert trainer.agent.replay.sizes() == saved["sizes"]
    for got, want in zip(trainer.agent.replay.streams, saved["replay"]):
        for key, value in want.items():
            np.testing.assert_array_equal(got.view()[key], value, err_msg=key)
    assert trainer.rng.bit_generator.state == saved["rng"]


def test_sac_resume_restores_weights_optimisers_replay_and_generators(store, monkeypatch):
    from cftool.agents import registry
    from cftool.agents.sac import config_from_options
    from cftool.training import sac as strainer
    from cftool.training import resume_run

    saved = {}
    real = strainer.SACTrainer.write_checkpoint

    def record(self, folder, step):
        out = real(self, folder, step)
        buffer = self.model.replay_buffer
        saved.update(
            params=_flat_state(self.model.get_parameters()),
            rng=copy.deepcopy(strainer.rng_state(self.model)),
            buffer={f: np.array(getattr(buffer, f)) for f in strainer._BUFFER_FIELDS},
            pos=buffer.pos,
        )
        return out

    monkeypatch.setattr(strainer.SACTrainer, "write_checkpoint", record)
    config = config_from_options("6p2z", steps=200, eval_every=100, eval_n=4, net_arch="16", buffer_size=500, threads=1)
    result = strainer.train_sac(config, SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    session = resume_run(registry.get("sac"), result.run_id, total_steps=300, tracking_uri=store)
    trainer = strainer._resumed_trainer(False)(session)
    assert trainer.step == 200
    _assert_equal(_flat_state(trainer.model.get_parameters()), saved["params"], "params")  # policy and optimisers
    buffer = trainer.model.replay_buffer
    assert buffer.pos == saved["pos"]
    for name, value in saved["buffer"].items():
        np.testing.assert_array_equal(getattr(buffer, name), value, err_msg=name)
    state = strainer.rng_state(trainer.model)
    assert state["python"] == saved["rng"]["python"] and state["action_space"] == saved["rng"]["action_space"]
    np.testing.assert_array_equal(state["torch"].numpy(), saved["rng"]["torch"].numpy())
    np.testing.assert_array_equal(state["numpy"][1], saved["rng"]["numpy"][1])


def test_resume_keeps_the_runs_settings(store):
    from cftool.training.dreamer import train_dreamer
    from cftool.cli import app

    result = train_dreamer(tiny_config("6p2z"), SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    out = runner.invoke(
        app, ["train-dreamer", "--resume", result.run_id, "--steps", "80", "--seed", "1", "--tracking-uri", store]
    )
    assert out.exit_code == 2 and "has --seed 0" in out.output and "keeps its settings" in out.output
    out = runner.invoke(
        app, ["train-dreamer", "--resume", result.run_id, "--set", "model.discount=0.5", "--tracking-uri", store]
    )
    assert out.exit_code == 2 and "--set model.discount 0.9" in out.output
    out = runner.invoke(app, ["train-sac", "--resume", result.run_id, "--steps", "80", "--tracking-uri", store])
    assert out.exit_code == 1 and "is not a SAC run" in out.output
    # The run's own values, and another thread count, are accepted.
    out = runner.invoke(
        app,
        [
            "train-dreamer",
            "--resume",
            result.run_id,
            "--steps",
            "80",
            "--seed",
            "0",
            "--eval-n",
            "4",
            "--threads",
            "1",
            "--no-progress",
            "--tracking-uri",
            store,
        ],
    )
    assert out.exit_code == 0, out.output
    assert "Finished run dreamer-learned-seed0" in out.stdout and "updates" in out.stdout


# --- seeds: what the env_seed tags say is what training used ---------------------------------------


def test_training_draws_only_training_filters_and_tags_them(store, monkeypatch):
    from cftool import tracking
    from cftool.training.dreamer import resume_dreamer, train_dreamer
    from cftool.envs.core import TuningCore
    from cftool.evaluation import evaluation_seeds, is_evaluation_seed

    seen: list[int] = []
    real = TuningCore.seed

    def record(self, index, seed):
        if seed is not None:
            seen.append(int(seed))
        return real(self, index, seed)

    monkeypatch.setattr(TuningCore, "seed", record)
    cfg = tiny_config("6p2z", seed=3)
    result = train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    resume_dreamer(result.run_id, total_steps=90, tracking_uri=store, progress=False)
    tags = tracking.find_run(result.run_id, tracking_uri=store).tags
    training = sorted(s for s in seen if not is_evaluation_seed(s))
    first, second = int(tags["env_seed"]), int(tags["env_seed.1"])
    assert training == sorted([first, first + 1, second, second + 1])  # 2 envs per segment, nothing else
    assert first == 3 * 10_000_000 and second == first + 2  # training seeds of seed 3, fresh ones after the resume
    assert set(s for s in seen if is_evaluation_seed(s)) <= set(int(s) for s in evaluation_seeds(0, cfg.eval_n))


def test_runs_record_the_machine_of_each_segment(store, monkeypatch):
    """The CPU and torch's kernel set are tagged at the start and again at each resume, under its segment."""
    from cftool import tracking
    from cftool.training.dreamer import resume_dreamer, train_dreamer

    here = tracking.machine_description()
    assert f"torch={torch.__version__}" in here and f"kernels={torch.backends.cpu.get_cpu_capability()}" in here
    assert here.startswith("cpu=") and f"cores={os.cpu_count()}" in here
    native = torch.ops.mkldnn._is_mkldnn_bf16_supported()
    assert here.endswith(f"; bf16={'native' if native else 'emulated'}")
    result = train_dreamer(tiny_config("6p2z", seed=0), SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    assert tracking.find_run(result.run_id, tracking_uri=store).tags[tracking.MACHINE_TAG] == here
    monkeypatch.setattr(tracking, "machine_description", lambda: "cpu=Other; kernels=AVX2")  # the resume elsewhere
    resume_dreamer(result.run_id, total_steps=90, tracking_uri=store, progress=False)
    tags = tracking.find_run(result.run_id, tracking_uri=store).tags
    assert tags[tracking.MACHINE_TAG] == here and tags[f"{tracking.MACHINE_TAG}.1"] == "cpu=Other; kernels=AVX2"


def test_a_dataset_of_evaluation_filters_is_refused_before_a_run_exists(tmp_path, monkeypatch):
    from cftool.cli import app

    monkeypatch.chdir(tmp_path)
    out = runner.invoke(
        app,
        [
            "evaluate",
            "--policy",
            "random",
            "--filter",
            "6p2z",
            "--n",
            "3",
            "--num-envs",
            "3",
            "--save-dataset",
            "cftool/evalset-v0",
            "--root",
            str(tmp_path / "data"),
            "--tracking-uri",
            f"sqlite:///{tmp_path / 'eval.db'}",
        ],
    )
    assert out.exit_code == 0, out.output
    uri = f"sqlite:///{tmp_path / 'train.db'}"
    out = runner.invoke(
        app,
        [
            "train-dreamer",
            "--filter",
            "6p2z",
            "--dataset",
            "cftool/evalset-v0",
            "--dataset-root",
            str(tmp_path / "data"),
            "--tracking-uri",
            uri,
        ],
    )
    assert out.exit_code == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "evaluation filters" in lines[0] and "test set" in lines[0]
    assert not (tmp_path / "train.db").exists()  # nothing was created


# --- SIGTERM in a real subprocess ------------------------------------------------------------------


def _wait_for(proc, pattern: str, timeout: float = 240.0) -> str:
    """Read the subprocess's stderr until a line contains ``pattern``."""
    deadline = time.time() + timeout
    seen = []
    while time.time() < deadline:
        line = proc.stderr.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        seen.append(line)
        if pattern in line:
            return line
    proc.kill()
    raise AssertionError(f"no {pattern!r} in the subprocess's output: {''.join(seen)[-2000:]}")


def _sigterm_then_resume(cmd, command, tmp_path, uri):
    from cftool import tracking

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    _wait_for(proc, "success")  # the first evaluation (and its checkpoint) is done; training goes on
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 143, err
    assert "SIGTERM: stopping" in err and f"continue with: cftool {command} --resume" in err
    run = tracking.list_runs("6p2z", uri)[0]
    tracked = tracking.find_run(run.info.run_id, tracking_uri=uri)
    assert tracked.get().info.status == "KILLED"
    step = int(tracked.tags["cftool.checkpoint_step"])
    assert 0 < step < 100_000
    resumed = subprocess.run(
        [
            sys.executable,
            "-m",
            "cftool",
            command,
            "--resume",
            run.info.run_id,
            "--steps",
            str(step + 40),
            "--no-progress",
            "--tracking-uri",
            uri,
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"at step {step:,d} of {step + 40:,d}" in resumed.stderr
    again = tracking.find_run(run.info.run_id, tracking_uri=uri)
    assert again.get().info.status == "FINISHED" and int(again.tags["cftool.checkpoint_step"]) == step + 40


def test_sigterm_stops_train_sac_with_a_checkpoint_and_resume_continues(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cmd = [
        sys.executable,
        "-m",
        "cftool",
        "train-sac",
        "--filter",
        "6p2z",
        "--steps",
        "100000",
        "--eval-every",
        "100",
        "--learning-starts",
        "50",
        "--tracking-uri",
        uri,
        *SAC_TINY,
    ]
    _sigterm_then_resume(cmd, "train-sac", tmp_path, uri)


def test_sigterm_stops_train_dreamer_with_a_checkpoint_and_resume_continues(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    script = (
        "import sys; from cftool.cli import main; "
        "sys.argv = ['cftool', 'train-dreamer', '--filter', '6p2z', '--steps', '100000',"
        " '--eval-every', '30', '--eval-n', '4', '--prefill', '20', "
        "'--no-progress', '--threads', '1', '--tracking-uri', %r]"
        + "".join(f" + ['--set', {kv!r}]" for kv in _TINY_DREAMER_SETS)
        + "; main()"
    ) % uri
    _sigterm_then_resume([sys.executable, "-c", script], "train-dreamer", tmp_path, uri)


#: ``--set`` assignments that make the default Dreamer config tiny (the fields tiny_config changes).
_TINY_DREAMER_SETS = [
    "model.units=32",
    "model.encoder_layers=1",
    "model.decoder_layers=1",
    "model.head_layers=1",
    "model.deter=16",
    "model.rssm_hidden=16",
    "model.stoch=4",
    "model.actor_layers=1",
    "model.critic_layers=1",
    "model.actor_units=32",
    "model.horizon=3",
    "model.imag_starts=16",
    "pretrain=2",
    "batch_size=2",
    "batch_length=8",
    "num_envs=2",
    "eval_num_envs=4",
    "milestone_every=null",
    "log_every=10",
]


# --- the registry: a third agent kind ------------------------------------------------------------


class _ConstantPolicy:
    """A toy trained agent: always the action stored in its checkpoint file."""

    def __init__(self, action, n_screws):
        self.action = np.full(n_screws, action, dtype=np.float32)
        self.obs_dim = None

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.tile(self.action, (len(observation), 1)), state


def test_a_registered_kind_is_evaluated_by_run_without_touching_evaluate(store):
    from cftool import tracking
    from cftool.agents import registry
    from cftool.cli import app
    from cftool.spec import resolve_spec
    from cftool.training import CheckpointStore

    spec = resolve_spec("6p2z")
    kind = registry.AgentKind(
        name="toy",
        label="Toy",
        checkpoint_file="toy.json",
        load=lambda path, config: _ConstantPolicy(json.loads(Path(path).read_text())["action"], spec.n_screws),
        is_model_file=lambda path: path.name == "toy.json",
        variant_of=lambda config: "constant",
    )
    registry.register(kind)
    try:
        tags = tracking.standard_tags("toy", "6p2z", 0, "constant")
        run = tracking.start_run("6p2z", "toy-seed0", tags=tags, tracking_uri=store)
        run.write_text("spec/6p2z.yaml", (SPEC_DIR / "6p2z.yaml").read_text())
        run.set_tags({"spec_artifact": "spec/6p2z.yaml"})
        CheckpointStore(run).write_bytes("checkpoints/step-000000500/toy.json", b'{"action": 0.0}')
        CheckpointStore(run).publish("checkpoints/step-000000500", 500)
        run.finish()
        out = runner.invoke(
            app, ["evaluate", "--run", "toy-seed0", "--n", "4", "--num-envs", "4", "--json", "--tracking-uri", store]
        )
        assert out.exit_code == 0, out.output
        payload = json.loads(out.stdout)
        assert (payload["algorithm"], payload["variant"], payload["step"], payload["n"]) == ("toy", "constant", 500, 4)
        zero = runner.invoke(
            app,
            [
                "evaluate",
                "--policy",
                "zero",
                "--filter",
                "6p2z",
                "--n",
                "4",
                "--num-envs",
                "4",
                "--json",
                "--tracking-uri",
                store,
            ],
        )
        assert json.loads(zero.stdout)["mean_return"] == pytest.approx(
            payload["mean_return"]
        )  # the toy never turns a screw
    finally:
        registry.unregister("toy")


# --- the import graph ----------------------------------------------------------------------------


def _imports(path: Path, module: str) -> set[str]:
    """cftool modules that ``module`` imports anywhere in its file (top level and inside functions)."""
    found = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("cftool"))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            if base.startswith("cftool"):
                found.add(base)
                found.update(f"{base}.{a.name}" for a in node.names)
    return found


def test_the_import_graph_of_cftool_has_no_cycle():
    modules = {}
    for path in (ROOT / "cftool").rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        modules[name] = path
    graph = {m: {d for d in _imports(p, m) if d in modules and d != m} for m, p in modules.items()}
    # A package's __init__ importing its own submodules is how packages are built, not a cycle between layers.
    graph = {
        m: {d for d in deps if not (modules[m].name == "__init__.py" and d.startswith(m + "."))}
        for m, deps in graph.items()
    }
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d) :] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


# --- bad inputs of the training commands: one line, nothing left behind ---------------------------


def _one_error_line(out, code: int = 2) -> str:
    assert out.exit_code == code, out.output
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), out.stderr
    return lines[0]


def test_warm_start_datasets_that_cannot_be_used_leave_no_run(tmp_path, monkeypatch):
    from cftool.cli import app
    from cftool.collect import collect
    from cftool.spec import resolve_spec

    monkeypatch.chdir(tmp_path)
    root = tmp_path / "data"
    collect(resolve_spec("8p4z"), "random", 2, "cftool/other-filter-v0", root=root, num_envs=2, seed=0)
    corrupt = root / "cftool" / "corrupt-v0" / "data"
    corrupt.mkdir(parents=True)
    (corrupt.parent / "metadata.json").write_text("{not json")
    (corrupt / "main_data.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    uri = f"sqlite:///{tmp_path / 'train.db'}"
    cases = {
        "cftool/other-filter-v0": "observations of 968",
        "cftool/corrupt-v0": "--dataset cftool/corrupt-v0",
        "cftool/missing-v0": "--dataset cftool/missing-v0",
    }
    for dataset, message in cases.items():
        out = runner.invoke(
            app,
            [
                "train-dreamer",
                "--filter",
                "6p2z",
                "--dataset",
                dataset,
                "--dataset-root",
                str(root),
                "--tracking-uri",
                uri,
            ],
        )
        assert message in _one_error_line(out), dataset
    assert not (tmp_path / "train.db").exists() and not (tmp_path / "mlruns").exists()


def test_resume_errors(store):
    from cftool import tracking
    from cftool.cli import app

    run = tracking.start_run(
        "6p2z",
        "dreamer-learned-seed0",
        tags=tracking.standard_tags("dreamer", "6p2z", 0, "learned"),
        tracking_uri=store,
    )
    run.finish("KILLED")  # stopped before its first checkpoint
    line = _one_error_line(
        runner.invoke(app, ["train-dreamer", "--resume", run.run_id, "--tracking-uri", store]), code=1
    )
    assert "no checkpoint" in line
    line = _one_error_line(runner.invoke(app, ["train-sac", "--resume", "no-such-run", "--tracking-uri", store]))
    assert "no run with id or name 'no-such-run'" in line
    line = _one_error_line(runner.invoke(app, ["train-sac", "--filter", "6p2z", "--seeds", "0-2", "--seed", "1"]))
    assert "drop --seed" in line


def test_process_state_tells_a_live_process_from_a_gone_one():
    from cftool import tracking

    assert tracking.process_state(tracking.process_tag()) == "alive"
    done = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        tag = tracking.process_tag(done.pid)
        assert tracking.process_state(tag) == "alive"
    finally:
        done.kill()
        done.wait()
    assert tracking.process_state(tag) == "gone"
    host, pid, start = tracking.process_tag().rsplit(":", 2)
    assert tracking.process_state(f"{host}:{pid}:{int(start) + 1}") == "gone"  # a reused pid is not it
    assert tracking.process_state(f"another-host:{pid}:{start}") == "unknown"
    for tag in (None, "", "garbage", f"{host}:x:1"):
        assert tracking.process_state(tag) == "unknown"


def test_resume_refuses_a_run_its_live_process_still_trains_and_takes_over_a_gone_one(store):
    """A run left RUNNING: resuming it beside the process that still trains it would make two writers
    of one run (refused, exit 1, the run untouched); once that process is gone, resume goes on."""
    from cftool import tracking
    from cftool.training.dreamer import train_dreamer
    from cftool.cli import app

    result = train_dreamer(tiny_config("6p2z"), SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    run = tracking.find_run(result.run_id, tracking_uri=store)
    assert run.tags[tracking.PROCESS_TAG] == tracking.process_tag()
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        run.set_tags({tracking.PROCESS_TAG: tracking.process_tag(other.pid)})
        run.mark_running()  # as if ``other`` were still training it
        args = ["train-dreamer", "--resume", result.run_id, "--steps", "80", "--tracking-uri", store, "--no-progress"]
        line = _one_error_line(runner.invoke(app, args), code=1)
        assert f"still being trained by process {other.pid} on this machine" in line
        assert run.get().info.status == "RUNNING" and int(run.get().data.params["total_steps"]) == 60
    finally:
        other.kill()
        other.wait()
    out = runner.invoke(app, args)
    assert out.exit_code == 0, out.output
    assert "its process is gone" in out.output
    resumed = tracking.find_run(result.run_id, tracking_uri=store)
    assert resumed.get().info.status == "FINISHED" and resumed.tags[tracking.PROCESS_TAG] == tracking.process_tag()


def test_milestones_evaluate_on_more_filters_and_at_the_end(store):
    from cftool import tracking
    from cftool.training.dreamer import train_dreamer

    cfg = tiny_config("6p2z", total_steps=70, eval_every=20, milestone_every=40, milestone_n=6, eval_n=3)
    result = train_dreamer(cfg, SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    run = tracking.find_run(result.run_id, tracking_uri=store)
    # eval_n at 20 and 60, milestone_n at the multiple of 40 and at the end (70, off the grid)
    assert run.metric_history("eval/n") == [(20, 3.0), (40, 6.0), (60, 3.0), (70, 6.0)]
    assert result.last_eval.n == 6


def test_train_dreamer_refuses_to_resume_a_sac_run(store):
    from cftool.agents import sac
    from cftool.training import sac as sac_training
    from cftool.cli import app

    config = sac.config_from_options(
        "6p2z", steps=60, eval_every=60, eval_n=2, net_arch="8", buffer_size=200, threads=1
    )
    result = sac_training.train_sac(config, SPEC_DIR / "6p2z.yaml", tracking_uri=store, progress=False)
    line = _one_error_line(
        runner.invoke(app, ["train-dreamer", "--resume", result.run_id, "--steps", "90", "--tracking-uri", store]),
        code=1,
    )
    assert "is not a Dreamer run" in line
