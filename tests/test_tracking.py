"""``cftool.tracking`` and ``cftool.config``: lazy import, URI resolution, params, tags, run lookup."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import pytest

from cftool import tracking
from cftool.config import apply_overrides, config_from_dict, config_to_dict, flatten_config


# --- config helpers (no MLflow) -----------------------------------------------------------------


@dataclass
class Inner:
    lr: float = 3e-4
    layers: tuple[int, ...] = (256, 256)
    mode: str | float = "auto"
    extra: Optional[int] = None


@dataclass
class Outer:
    name: str = "x"
    flag: bool = True
    path: Path = Path("/tmp/a")
    inner: Inner = field(default_factory=Inner)
    table: dict = field(default_factory=lambda: {"a": 1, "b": {"c": 2.5}})


def test_apply_overrides_sets_nested_fields_with_their_types():
    config = Outer()
    keys = apply_overrides(
        config, ["inner.lr=1e-3", "flag=false", "inner.layers=[64, 64]", "inner.mode=0.5", "inner.extra=3", "name=run"]
    )
    assert keys == ["inner.lr", "flag", "inner.layers", "inner.mode", "inner.extra", "name"]
    assert config.inner.lr == 1e-3 and isinstance(config.inner.lr, float)
    assert config.flag is False and config.inner.layers == (64, 64) and config.inner.mode == 0.5
    assert config.inner.extra == 3 and config.name == "run"
    apply_overrides(config, ["inner.extra=null", "inner.mode=auto", "inner.lr=2"])
    assert config.inner.extra is None and config.inner.mode == "auto" and config.inner.lr == 2.0


@pytest.mark.parametrize(
    "text, message",
    [
        ("inner.lrr=1", "unknown field 'lrr' of Inner"),
        ("innr.lr=1", "no section 'innr'"),
        ("flag=maybe", "expected bool"),
        ("inner.extra=1.5", "expected int"),
        ("inner=3", "unknown field 'inner'"),
        ("lr", "expected KEY=VALUE"),
    ],
)
def test_apply_overrides_rejects_bad_assignments_in_one_line(text, message):
    config = Outer()
    with pytest.raises(ValueError, match=message) as info:
        apply_overrides(config, [text])
    assert "\n" not in str(info.value)
    assert config == Outer()  # nothing half-set


def test_flatten_config_joins_nested_keys_and_writes_plain_text():
    params = flatten_config(Outer())
    assert params == {
        "name": "x",
        "flag": "true",
        "path": "/tmp/a",
        "inner.lr": "0.0003",
        "inner.layers": "[256, 256]",
        "inner.mode": "auto",
        "inner.extra": "None",
        "table.a": "1",
        "table.b.c": "2.5",
    }
    assert all(isinstance(v, str) for v in params.values())


def test_flatten_config_truncates_overlong_values():
    @dataclass
    class Big:
        text: str = "y" * 10_000

    value = flatten_config(Big())["text"]
    assert len(value) == 6000 and value.endswith("...")


def test_config_round_trips_through_json():
    original = Outer(name="z", flag=False, inner=Inner(lr=1e-3, layers=(64, 32), mode=0.2, extra=7))
    data = json.loads(json.dumps(config_to_dict(original)))
    rebuilt = config_from_dict(Outer, data)
    assert rebuilt == original
    assert isinstance(rebuilt.inner.layers, tuple) and isinstance(rebuilt.path, Path)


def test_config_from_dict_defaults_missing_keys_and_rejects_unknown_ones():
    assert config_from_dict(Outer, {"name": "q"}) == Outer(name="q")
    with pytest.raises(ValueError, match="unknown Outer field"):
        config_from_dict(Outer, {"nope": 1})


def test_sac_config_round_trips():
    from cftool.agents.sac import SACHyperparams, default_config

    config = default_config("6p2z", seed=3, sac=SACHyperparams(net_arch=(64, 64), ent_coef=0.1))
    again = config_from_dict(type(config), json.loads(json.dumps(config_to_dict(config))))
    assert again == config and dataclasses.asdict(again) == dataclasses.asdict(config)


# --- tracking without a store --------------------------------------------------------------------


def test_importing_tracking_does_not_import_mlflow():
    code = (
        "import sys, cftool.tracking, cftool.config, cftool.agents.sac; "
        "print('mlflow' in sys.modules, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_tracking_uri_precedence(monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert tracking.resolve_tracking_uri() == "sqlite:///mlflow.db" == tracking.DEFAULT_TRACKING_URI
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://example:5000")
    assert tracking.resolve_tracking_uri() == "http://example:5000"
    assert tracking.resolve_tracking_uri("sqlite:///other.db") == "sqlite:///other.db"


def test_names():
    assert tracking.experiment_name("6p2z") == "cftool-6p2z"
    assert tracking.run_name("sac", 0) == "sac-seed0"
    assert tracking.run_name("dreamer", 4, variant="learned") == "dreamer-learned-seed4"


def test_standard_tags():
    from cftool import __version__

    tags = tracking.standard_tags("sac", "6p2z", 2, variant="sb3-default", extra={"total_steps": 100})
    assert tags["algorithm"] == "sac" and tags["variant"] == "sb3-default"
    assert tags["filter"] == "6p2z" and tags["seed"] == "2" and tags["total_steps"] == "100"
    assert tags["cftool_version"] == __version__


def test_standard_tags_record_the_git_commit_and_dirty_state(tmp_path, monkeypatch, request):
    """A checkout made here (git_state looks at the folder above the package): its HEAD commit is
    tagged, clean and then dirty; outside a checkout no commit tag is written. (git_state is cached
    per process: cleared at each change, and afterwards, so other tests see the real checkout.)"""
    request.addfinalizer(tracking.git_state.cache_clear)
    checkout = tmp_path / "checkout"
    (checkout / "cftool").mkdir(parents=True)
    (checkout / "cftool" / "tracking.py").write_text("# tracked\n")

    def git(*args: str) -> str:
        command = ["git", "-C", str(checkout), "-c", "user.name=t", "-c", "user.email=t@example.com", *args]
        return subprocess.run(command, capture_output=True, text=True, check=True).stdout.strip()

    git("init", "-q")
    git("add", "cftool/tracking.py")
    git("commit", "-q", "-m", "first")
    head = git("rev-parse", "HEAD")
    monkeypatch.setattr(tracking, "__file__", str(checkout / "cftool" / "tracking.py"))
    tracking.git_state.cache_clear()
    assert tracking.git_state() == (head, False) and len(head) == 40
    tags = tracking.standard_tags("sac", "6p2z", 0)
    assert tags["git_commit"] == tags["mlflow.source.git.commit"] == head and tags["git_dirty"] == "false"
    (checkout / "cftool" / "tracking.py").write_text("# changed after the commit\n")
    tracking.git_state.cache_clear()
    assert tracking.standard_tags("sac", "6p2z", 0)["git_dirty"] == "true"
    git("commit", "-q", "-am", "second")
    tracking.git_state.cache_clear()
    second = tracking.standard_tags("sac", "6p2z", 0)
    assert second["git_commit"] == git("rev-parse", "HEAD") != head and second["git_dirty"] == "false"
    monkeypatch.setattr(tracking, "__file__", str(tmp_path / "elsewhere" / "cftool" / "tracking.py"))
    tracking.git_state.cache_clear()
    assert tracking.git_state() == (None, None)
    assert not {"git_commit", "git_dirty", "mlflow.source.git.commit"} & set(tracking.standard_tags("sac", "6p2z", 0))


def test_local_path_of():
    assert tracking.local_path_of("/a/b/artifacts") == Path("/a/b/artifacts")
    assert tracking.local_path_of("file:///a/b%20c/artifacts") == Path("/a/b c/artifacts")
    assert tracking.local_path_of("mlflow-artifacts:/1/abc/artifacts") is None
    assert tracking.local_path_of("s3://bucket/x") is None


# --- against a temporary SQLite store -----------------------------------------------------------


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One SQLite store for the module (creating its tables takes MLflow several seconds)."""
    root = tmp_path_factory.mktemp("tracking")
    return root, f"sqlite:///{root}/mlflow.db"


@pytest.fixture
def in_store(store, monkeypatch):
    root, uri = store
    monkeypatch.chdir(root)  # MLflow's default artifact root ./mlruns is relative to the cwd
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return root, uri


def test_run_params_tags_metrics_and_artifacts(in_store):
    root, uri = in_store
    config = Outer(inner=Inner(layers=(8, 8)))
    tags = tracking.standard_tags("sac", "6p2z", 0)
    run = tracking.start_run("6p2z", "sac-seed0", tags=tags, config=config, tracking_uri=uri)

    mlflow_run = run.get()
    assert mlflow_run.info.run_name == "sac-seed0"
    experiment = run.client.get_experiment(run.experiment_id)
    assert experiment.name == "cftool-6p2z"
    assert run.params == flatten_config(config)
    for key, value in tags.items():
        assert run.tags[key] == value

    run.log_metrics({"eval/success_rate": 0.5, "eval/mean_steps": float("nan"), "skip": None}, step=100)
    run.log_metrics({"eval/success_rate": 0.75}, step=200)
    assert run.metric_history("eval/success_rate") == [(100, 0.5), (200, 0.75)]
    assert run.metric_history("skip") == []

    # Artifacts live in the run's local artifact folder under ./mlruns of the working directory.
    local = run.local_artifact_dir
    assert local is not None and local.is_relative_to(root / "mlruns")
    assert json.loads((local / "config.json").read_text()) == json.loads(json.dumps(config_to_dict(config)))
    assert (local / "config.yaml").is_file()
    run.write_text("plots/note.txt", "hello")
    assert run.fetch("plots/note.txt").read_text() == "hello"
    with pytest.raises(tracking.TrackingError, match="no artifact"):
        run.fetch("missing.txt")
    run.finish()
    assert run.get().info.status == "FINISHED"


def test_find_run_by_id_and_by_name_newest_first(in_store, monkeypatch):
    _, uri = in_store
    first = tracking.start_run("6p2z", "lookup-seed1", tags={"algorithm": "sac"}, tracking_uri=uri)
    time.sleep(0.01)
    second = tracking.start_run("6p2z", "lookup-seed1", tags={"algorithm": "sac"}, tracking_uri=uri)
    other = tracking.start_run("8p4z", "lookup-seed1", tags={"algorithm": "sac"}, tracking_uri=uri)

    assert tracking.find_run(first.run_id, tracking_uri=uri).run_id == first.run_id
    assert tracking.find_run(first.run_id, "6p2z", tracking_uri=uri).name == "lookup-seed1"
    # A name means the newest run of that name in the filter's experiment...
    assert tracking.find_run("lookup-seed1", "6p2z", tracking_uri=uri).run_id == second.run_id
    assert tracking.find_run("lookup-seed1", "8p4z", tracking_uri=uri).run_id == other.run_id
    # ... or in any cftool experiment when no filter is given.
    assert tracking.find_run("lookup-seed1", tracking_uri=uri).run_id == other.run_id
    with pytest.raises(tracking.RunNotFound, match="no run with id or name 'nope'"):
        tracking.find_run("nope", "6p2z", tracking_uri=uri)
    with pytest.raises(tracking.RunNotFound):
        tracking.find_run("0" * 32, tracking_uri=uri)
    names = [r.info.run_name for r in tracking.list_runs("6p2z", tracking_uri=uri)]
    assert names.count("lookup-seed1") == 2
    # The first digits of an id, when they are no run's name and start exactly one id.
    ids = [first.run_id, second.run_id, other.run_id]
    digits = next(n for n in range(6, 33) if sum(i.startswith(first.run_id[:n]) for i in ids) == 1)
    assert tracking.find_run(first.run_id[:digits], tracking_uri=uri).run_id == first.run_id
    assert tracking.find_run(first.run_id[:8], "6p2z", tracking_uri=uri).run_id == first.run_id
    with pytest.raises(tracking.RunNotFound, match="no run with id or name"):
        tracking.find_run(other.run_id[:8], "6p2z", tracking_uri=uri)  # in another filter's experiment
    with pytest.raises(tracking.RunNotFound, match="no run with id or name"):
        tracking.find_run(first.run_id[:5], tracking_uri=uri)  # too short to mean an id
    named = tracking.start_run("6p2z", first.run_id[:8], tags={"algorithm": "sac"}, tracking_uri=uri)
    assert tracking.find_run(first.run_id[:8], "6p2z", tracking_uri=uri).run_id == named.run_id  # a name first
    twins = [SimpleNamespace(info=SimpleNamespace(run_id="abcdef" + c * 26)) for c in "01"]
    monkeypatch.setattr(tracking, "list_runs", lambda *a, **k: twins)
    with pytest.raises(tracking.RunNotFound, match="'abcdef' is the start of 2 run ids.*give more digits"):
        tracking.find_run("abcdef", tracking_uri=uri)


def test_env_var_selects_the_store(in_store, monkeypatch):
    _, uri = in_store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    run = tracking.start_run("6p2z", "env-seed0")
    assert run.tracking_uri == uri
    assert tracking.find_run("env-seed0", "6p2z").run_id == run.run_id


def test_mlflow_chatter_stays_off_the_console(tmp_path):
    """A fresh store (MLflow logs its table creation at INFO) prints nothing."""
    code = (
        "from cftool import tracking\n"
        f"run = tracking.start_run('6p2z', 'quiet-seed0', tracking_uri='sqlite:///{tmp_path}/q.db')\n"
        "run.log_metrics({'a': 1.0}, step=1)\n"
        "run.finish()\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "" and done.stderr == ""


def test_find_run_in_a_missing_sqlite_store_creates_nothing(tmp_path):
    from cftool.tracking import RunNotFound, find_run, sqlite_store_path

    db = tmp_path / "sub" / "mlflow.db"
    uri = f"sqlite:///{db}"
    assert sqlite_store_path(uri) == db and sqlite_store_path("http://host:5000") is None
    with pytest.raises(RunNotFound, match="there is no tracking store at"):
        find_run("some-run", "6p2z", uri)
    assert not db.exists() and not db.parent.exists()
