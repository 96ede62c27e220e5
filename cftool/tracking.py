"""Experiment tracking: the one module of cftool that talks to MLflow.

``import cftool.tracking`` does not import mlflow (about 1–2 s); every function imports it when it
needs it.

Where runs go
    ``--tracking-uri URI`` wins, then the ``MLFLOW_TRACKING_URI`` environment variable, then the
    embedded default ``sqlite:///mlflow.db`` — MLflow 3's own default, set explicitly so it does not
    change with the MLflow version (MLflow falls back to a ``./mlruns`` file store when it finds an
    old one). With a database store, artifacts go to ``./mlruns/<experiment id>/<run id>/artifacts``
    relative to the working directory where the experiment was created (MLflow's default artifact
    root). ``http://host:5000`` selects a tracking server, which is the way to run several trainings
    into one store at once: SQLite tolerates one writer at a time. Writes that meet a locked
    database are retried for up to a minute.

What a run holds
    One experiment per filter (``cftool-6p2z``); run names like ``sac-seed0`` (:func:`run_name`),
    not necessarily unique — a name refers to the newest run of that name in the filter's
    experiment (:func:`find_run`). Params: the whole config dataclass, flattened
    (:func:`cftool.config.flatten_config`). Tags (:func:`standard_tags`): ``algorithm``,
    ``variant``, ``filter``, ``seed``, ``cftool_version``, ``run_kind`` (training, evaluation, parent
    of a multi-seed training, comparison), ``git_commit`` (when the package runs from a git
    checkout; ``git_dirty`` says whether it had uncommitted changes). Metrics are logged
    with ``step`` = environment steps. Artifacts: ``config.yaml``/``config.json``, the spec file the
    run trained on, checkpoints, plots.
"""

from __future__ import annotations

import functools
import logging
import os
import re
import subprocess
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, TypeVar
from urllib.parse import unquote, urlparse

if TYPE_CHECKING:  # pragma: no cover
    from mlflow import MlflowClient
    from mlflow.entities import Run

T = TypeVar("T")

#: MLflow 3's default tracking store, used when neither --tracking-uri nor MLFLOW_TRACKING_URI is set.
DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
#: MLflow's default artifact root for database stores (relative to the working directory).
DEFAULT_ARTIFACT_ROOT = "./mlruns"
TRACKING_URI_ENV = "MLFLOW_TRACKING_URI"
EXPERIMENT_PREFIX = "cftool-"
#: Local copies of checkpoints of runs whose artifact store is remote (a tracking server).
REMOTE_CACHE_DIR = Path("checkpoints")

#: Tag naming what a run is: one of the RUN_KINDS. Runs without it are training runs (older stores).
RUN_KIND_TAG = "run_kind"
RUN_KIND_TRAINING = "training"
RUN_KIND_EVALUATION = "evaluation"  # a `cftool evaluate` run; carries TRAINING_RUN_TAG when it evaluated one
RUN_KIND_PARENT = "parent"  # the parent of a multi-seed (`--seeds`) training; its children are training runs
RUN_KIND_COMPARISON = "comparison"  # a `cftool compare` run (tables and curves as artifacts)
RUN_KINDS = (RUN_KIND_TRAINING, RUN_KIND_EVALUATION, RUN_KIND_PARENT, RUN_KIND_COMPARISON)
#: On an evaluation run: the id of the training run whose checkpoint it evaluated.
TRAINING_RUN_TAG = "training_run_id"


#: The SHA-256 of the spec a run trained (or was evaluated) on: runs of different versions of one
#: filter's spec share the experiment, and ``cftool compare`` keeps them apart by it.
SPEC_HASH_TAG = "spec_sha256"


def spec_hash(text: str) -> str:
    """The :data:`SPEC_HASH_TAG` value of a spec file: the SHA-256 of its parsed content (canonical
    JSON), so editing a comment does not make it another spec. Text that does not parse as a YAML
    mapping is hashed as it is."""
    import hashlib
    import json

    import yaml

    try:
        content = yaml.safe_load(text)
    except yaml.YAMLError:
        content = None
    if isinstance(content, dict):
        text = json.dumps(content, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def spec_hashes(text: str) -> set[str]:
    """Every :data:`SPEC_HASH_TAG` value a run of this spec file may carry: the content hash, and
    the hash of the file's exact text that runs logged before cftool hashed the content."""
    import hashlib

    return {spec_hash(text), hashlib.sha256(text.encode()).hexdigest()}


def is_run_id(text: str) -> bool:
    """Whether ``text`` has the form of an MLflow run id (32 lowercase hex digits)."""
    return bool(_RUN_ID.match(text))


def run_kind(tags: Mapping[str, str]) -> str:
    """What a run is, from its tags (runs without the tag are training runs)."""
    return tags.get(RUN_KIND_TAG, RUN_KIND_TRAINING)

_RUN_ID = re.compile(r"^[0-9a-f]{32}$")
_LOCK_RETRY_SECONDS = 60.0


class TrackingError(RuntimeError):
    """A tracking problem the user can act on (unreachable store, missing artifact); one-line message."""


class RunNotFound(TrackingError):
    """No run has the id or name that was asked for."""


# --- configuration -------------------------------------------------------------------------------


def resolve_tracking_uri(uri: str | None = None) -> str:
    """``uri`` if given, else ``$MLFLOW_TRACKING_URI``, else :data:`DEFAULT_TRACKING_URI`."""
    if uri:
        return uri
    return os.environ.get(TRACKING_URI_ENV) or DEFAULT_TRACKING_URI


def experiment_name(filter_name: str) -> str:
    """The experiment that holds every run on one filter: ``cftool-<filter>``."""
    return f"{EXPERIMENT_PREFIX}{filter_name}"


def run_name(algorithm: str, seed: int, variant: str | None = None) -> str:
    """``sac-seed0``; with a variant ``dreamer-learned-seed3``."""
    parts = [algorithm] + ([variant] if variant else []) + [f"seed{seed}"]
    return "-".join(parts)


@functools.lru_cache(maxsize=1)
def git_state() -> tuple[str | None, bool | None]:
    """(commit, dirty) of the git checkout cftool runs from, or (None, None) when not in one."""
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return None, None
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=5
        )
        dirty = bool(status.stdout.strip()) if status.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None, None
    return (commit or None), dirty


def standard_tags(
    algorithm: str, filter_name: str, seed: int, variant: str | None = None, extra: Mapping[str, Any] | None = None
) -> dict[str, str]:
    """The tags every cftool run carries (see the module docstring)."""
    from cftool import __version__

    tags = {
        "algorithm": algorithm,
        "variant": variant or "default",
        "filter": filter_name,
        "seed": str(seed),
        "cftool_version": __version__,
        RUN_KIND_TAG: RUN_KIND_TRAINING,
    }
    commit, dirty = git_state()
    if commit:
        tags["git_commit"] = commit
        tags["mlflow.source.git.commit"] = commit
        if dirty is not None:
            tags["git_dirty"] = "true" if dirty else "false"
    for key, value in (extra or {}).items():
        tags[key] = str(value)
    return tags


# --- MLflow plumbing -----------------------------------------------------------------------------


def quiet_mlflow() -> None:
    """Keep MLflow's INFO chatter (database creation, alembic migrations), its deprecation warnings
    and its artifact progress bars off the console; MLflow's errors still show, and failures
    surface as exceptions. Called after ``import mlflow``, which installs its own log handlers."""
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    for name in ("mlflow", "alembic", "sqlalchemy", "huey"):
        logging.getLogger(name).setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", module=r"mlflow(\.|$)")
    warnings.filterwarnings("ignore", module=r"alembic(\.|$)")


def _is_locked(exc: BaseException) -> bool:
    text = str(exc).lower()
    return "database is locked" in text or "database table is locked" in text


def _retry(call: Callable[[], T], what: str = "MLflow call") -> T:
    """Run ``call``, retrying while SQLite reports a locked database (another writer)."""
    deadline = time.monotonic() + _LOCK_RETRY_SECONDS
    delay = 0.1
    while True:
        try:
            return call()
        except Exception as exc:  # noqa: BLE001 - only lock errors are retried
            if not _is_locked(exc) or time.monotonic() > deadline:
                raise
            time.sleep(delay)
            delay = min(delay * 2, 2.0)


@functools.lru_cache(maxsize=8)
def _client(uri: str) -> "MlflowClient":
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from mlflow import MlflowClient
    quiet_mlflow()
    return MlflowClient(tracking_uri=uri)


def client(tracking_uri: str | None = None) -> "MlflowClient":
    """An ``MlflowClient`` for the resolved tracking URI (cached per URI)."""
    return _client(resolve_tracking_uri(tracking_uri))


def describe_uri(uri: str) -> str:
    """The URI, with the absolute path of a relative SQLite file (``sqlite:///mlflow.db (/work/mlflow.db)``)."""
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        return f"{uri} ({Path(uri[len('sqlite:///'):]).resolve()})"
    return uri


def get_or_create_experiment(filter_name: str, tracking_uri: str | None = None) -> str:
    """The id of the filter's experiment, created (with MLflow's default artifact root) if missing."""
    c = client(tracking_uri)
    name = experiment_name(filter_name)
    try:
        exp = _retry(lambda: c.get_experiment_by_name(name))
        if exp is not None:
            if exp.lifecycle_stage == "deleted":
                _retry(lambda: c.restore_experiment(exp.experiment_id))
            return exp.experiment_id
        try:
            return _retry(lambda: c.create_experiment(name, tags={"filter": filter_name}))
        except Exception:  # noqa: BLE001 - created concurrently by another process
            exp = _retry(lambda: c.get_experiment_by_name(name))
            if exp is None:
                raise
            return exp.experiment_id
    except TrackingError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise TrackingError(f"cannot open tracking store {describe_uri(resolve_tracking_uri(tracking_uri))}: {_one_line(exc)}") from exc


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:300] + ("..." if len(text) > 300 else "")


def local_path_of(uri: str) -> Path | None:
    """The local directory of an artifact URI (plain path or ``file://``), or None if remote."""
    parsed = urlparse(uri)
    if parsed.scheme == "file":
        return Path(unquote(parsed.path))
    if parsed.scheme == "" or (len(parsed.scheme) == 1 and os.name == "nt"):  # plain (or drive-letter) path
        return Path(uri)
    return None


# --- runs ----------------------------------------------------------------------------------------


@dataclass
class TrackedRun:
    """One MLflow run, written through :class:`MlflowClient` (no global "active run" state)."""

    run_id: str
    tracking_uri: str
    experiment_id: str = ""
    name: str = ""
    _artifact_uri: str = field(default="", repr=False)

    @property
    def client(self) -> "MlflowClient":
        return client(self.tracking_uri)

    # --- reading ---
    def get(self) -> "Run":
        return _retry(lambda: self.client.get_run(self.run_id))

    @property
    def tags(self) -> dict[str, str]:
        return dict(self.get().data.tags)

    @property
    def params(self) -> dict[str, str]:
        return dict(self.get().data.params)

    def metric_history(self, key: str) -> list[tuple[int, float]]:
        """``[(step, value), …]`` of one metric, sorted by step (then by logging time)."""
        history = _retry(lambda: self.client.get_metric_history(self.run_id, key))
        return [(m.step, m.value) for m in sorted(history, key=lambda m: (m.step, m.timestamp))]

    # --- writing ---
    def log_params(self, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        items = [Param(str(k), str(v)) for k, v in params.items()]
        for i in range(0, len(items), 100):
            _retry(lambda: self.client.log_batch(self.run_id, params=items[i : i + 100]))

    def log_config(self, config: Any) -> None:
        """Params = the flattened config; ``config.yaml`` and ``config.json`` as artifacts."""
        from cftool.config import flatten_config

        self.log_params(flatten_config(config))
        self.write_config_files(config)

    def write_config_files(self, config: Any) -> None:
        """``config.json`` (exact, for :func:`cftool.config.config_from_dict`) and ``config.yaml``
        (for people). Params are immutable in MLflow: a resumed run with a new total rewrites
        these files and its ``total_steps`` tag, its params keep the values it started with."""
        import json

        import yaml

        from cftool.config import config_to_dict

        data = config_to_dict(config)
        self.write_text("config.json", json.dumps(data, indent=2, allow_nan=True) + "\n")
        self.write_text("config.yaml", yaml.safe_dump(data, sort_keys=False))

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        from mlflow.entities import RunTag

        items = [RunTag(str(k), str(v)) for k, v in tags.items()]
        if items:
            _retry(lambda: self.client.log_batch(self.run_id, tags=items))

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        """Log ``metrics`` at ``step`` (environment steps); None and non-numbers are skipped, NaN is
        kept (e.g. ``eval/mean_steps`` before the first success) so every metric has every step."""
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(str(k), float(v), now, int(step)) for k, v in metrics.items() if v is not None and not _not_a_number(v)]
        for i in range(0, len(items), 1000):
            _retry(lambda: self.client.log_batch(self.run_id, metrics=items[i : i + 1000]))

    # --- artifacts ---
    @property
    def artifact_uri(self) -> str:
        if not self._artifact_uri:
            self._artifact_uri = self.get().info.artifact_uri
        return self._artifact_uri

    @property
    def local_artifact_dir(self) -> Path | None:
        """The run's artifact folder when the artifact store is on this machine, else None."""
        return local_path_of(self.artifact_uri)

    @property
    def local_dir(self) -> Path:
        """Where this process writes the run's artifact files: the artifact folder itself for a local
        store, else a local copy under ``./checkpoints/<run id>/`` that :meth:`commit` uploads."""
        local = self.local_artifact_dir
        return local if local is not None else (REMOTE_CACHE_DIR / self.run_id).resolve()

    def path(self, artifact_file: str) -> Path:
        """Local path of ``artifact_file`` (parent folders created); write there, then :meth:`commit`."""
        target = self.local_dir / artifact_file
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def commit(self, artifact_file: str) -> None:
        """Make a file written at :meth:`path` an artifact (a no-op for local stores, whose artifact
        folder *is* the file's folder; an upload for remote ones)."""
        if self.local_artifact_dir is not None:
            return
        local = self.local_dir / artifact_file
        parent = str(Path(artifact_file).parent)
        _retry(lambda: self.client.log_artifact(self.run_id, str(local), None if parent == "." else parent))

    def write_text(self, artifact_file: str, text: str) -> Path:
        target = self.path(artifact_file)
        _atomic_write_text(target, text)
        self.commit(artifact_file)
        return target

    def log_figure(self, figure, artifact_file: str, dpi: int = 120) -> Path:
        """Save a matplotlib figure as an artifact (format from the file name, e.g. ``plots/x.png``)."""
        target = self.path(artifact_file)
        tmp = target.with_name(f".tmp{os.getpid()}-{target.name}")
        figure.savefig(tmp, dpi=dpi, bbox_inches="tight")
        os.replace(tmp, target)
        self.commit(artifact_file)
        return target

    def log_artifact(self, local_path: str | Path, artifact_path: str | None = None) -> None:
        """Copy an existing file or folder into the run's artifacts (under ``artifact_path``)."""
        local_path = Path(local_path)
        if local_path.is_dir():
            _retry(lambda: self.client.log_artifacts(self.run_id, str(local_path), artifact_path))
        else:
            _retry(lambda: self.client.log_artifact(self.run_id, str(local_path), artifact_path))

    def fetch(self, artifact_file: str) -> Path:
        """A local path of an artifact (the file itself for local stores, a download otherwise)."""
        local = self.local_artifact_dir
        if local is not None:
            path = local / artifact_file
            if not path.exists():
                raise TrackingError(f"run {self.run_id} has no artifact {artifact_file!r}")
            return path
        cached = self.local_dir / artifact_file
        if cached.exists():
            return cached
        cached.parent.mkdir(parents=True, exist_ok=True)
        try:
            out = _retry(lambda: self.client.download_artifacts(self.run_id, artifact_file, str(cached.parent)))
        except Exception as exc:  # noqa: BLE001
            raise TrackingError(f"cannot download artifact {artifact_file!r} of run {self.run_id}: {_one_line(exc)}") from exc
        return Path(out)

    # --- lifecycle ---
    def mark_running(self) -> None:
        _retry(lambda: self.client.update_run(self.run_id, status="RUNNING"))

    def finish(self, status: str = "FINISHED") -> None:
        """End the run: ``FINISHED``, ``KILLED`` (interrupted; resumable) or ``FAILED``."""
        _retry(lambda: self.client.set_terminated(self.run_id, status=status))


def _not_a_number(value: Any) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return True
    return False


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def start_run(
    filter_name: str,
    name: str,
    tags: Mapping[str, Any] | None = None,
    config: Any = None,
    tracking_uri: str | None = None,
) -> TrackedRun:
    """Create a run in the filter's experiment; with ``config``, log it (params + config files)."""
    uri = resolve_tracking_uri(tracking_uri)
    experiment_id = get_or_create_experiment(filter_name, uri)
    c = client(uri)
    run = _retry(lambda: c.create_run(experiment_id, run_name=name, tags={k: str(v) for k, v in (tags or {}).items()}))
    tracked = TrackedRun(run.info.run_id, uri, experiment_id, run.info.run_name, run.info.artifact_uri)
    if config is not None:
        tracked.log_config(config)
    return tracked


def _cftool_experiments(c: "MlflowClient", filter_name: str | None) -> list[str]:
    if filter_name is not None:
        exp = _retry(lambda: c.get_experiment_by_name(experiment_name(filter_name)))
        return [exp.experiment_id] if exp is not None else []
    exps = _retry(lambda: c.search_experiments(filter_string=f"name LIKE '{EXPERIMENT_PREFIX}%'"))
    return [e.experiment_id for e in exps]


def sqlite_store_path(uri: str) -> Path | None:
    """The file of a ``sqlite:///`` tracking URI (None for other stores and in-memory SQLite)."""
    if not uri.startswith("sqlite:///"):
        return None
    path = uri[len("sqlite:///"):].split("?", 1)[0]
    return Path(path) if path and path != ":memory:" else None


def _require_existing_store(uri: str, what: str) -> None:
    """A lookup in a SQLite store that does not exist raises :class:`RunNotFound` instead of
    letting MLflow create an empty ``mlflow.db`` as a side effect of a typo."""
    path = sqlite_store_path(uri)
    if path is not None and not path.exists():
        raise RunNotFound(f"{what}: there is no tracking store at {describe_uri(uri)}")


def find_run(ref: str, filter_name: str | None = None, tracking_uri: str | None = None) -> TrackedRun:
    """A run by id, or by name: the newest run of that name in the filter's experiment (in every
    ``cftool-*`` experiment when ``filter_name`` is None). Raises :class:`TrackingError` if none."""
    uri = resolve_tracking_uri(tracking_uri)
    _require_existing_store(uri, f"no run with id or name {ref!r}")
    c = client(uri)
    try:
        if is_run_id(ref):
            try:
                run = _retry(lambda: c.get_run(ref))
            except Exception as exc:  # noqa: BLE001 - not an id after all: try it as a name
                if "RESOURCE_DOES_NOT_EXIST" not in str(getattr(exc, "error_code", "")) and "not found" not in str(exc).lower():
                    raise
            else:
                return TrackedRun(run.info.run_id, uri, run.info.experiment_id, run.info.run_name, run.info.artifact_uri)
        experiment_ids = _cftool_experiments(c, filter_name)
        runs = []
        if experiment_ids:
            quoted = ref.replace("\\", "\\\\").replace("'", "\\'")
            runs = _retry(
                lambda: c.search_runs(
                    experiment_ids,
                    filter_string=f"attributes.run_name = '{quoted}'",
                    order_by=["attributes.start_time DESC"],
                    max_results=1,
                )
            )
    except TrackingError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise TrackingError(f"cannot search tracking store {describe_uri(uri)}: {_one_line(exc)}") from exc
    if not runs:
        where = f"experiment {experiment_name(filter_name)}" if filter_name else "any cftool experiment"
        raise RunNotFound(f"no run with id or name {ref!r} in {where} of {describe_uri(uri)}")
    run = runs[0]
    return TrackedRun(run.info.run_id, uri, run.info.experiment_id, run.info.run_name, run.info.artifact_uri)


def list_runs(filter_name: str | None = None, tracking_uri: str | None = None, filter_string: str = "") -> list["Run"]:
    """Every run of the filter's experiment (or of all ``cftool-*`` experiments), newest first."""
    c = client(tracking_uri)
    experiment_ids = _cftool_experiments(c, filter_name)
    if not experiment_ids:
        return []
    out: list[Run] = []
    token = None
    while True:
        page = _retry(
            lambda: c.search_runs(experiment_ids, filter_string=filter_string, order_by=["attributes.start_time DESC"], max_results=1000, page_token=token)
        )
        out.extend(page)
        token = page.token
        if not token:
            return out
