"""Experiment tracking: the one module of cftool that talks to MLflow.

``import cftool.tracking`` does not import mlflow (about 1–2 s); every function imports it when it
needs it.

Where runs go
    ``--tracking-uri URI`` wins, then the ``MLFLOW_TRACKING_URI`` environment variable, then the
    embedded default ``sqlite:///mlflow.db`` — MLflow 3's own default, set explicitly so it does not
    change with the MLflow version (MLflow falls back to a ``./mlruns`` file store when it finds an
    old one). With a database store, artifacts go to ``./mlruns/<experiment id>/<run id>/artifacts``
    relative to the working directory where the experiment was created (MLflow's default artifact
    root). ``http://HOST:PORT`` selects a tracking server, which is the way to run several trainings
    into one store at once: SQLite tolerates one writer at a time. Writes that meet a locked
    database are retried for up to a minute.

What a run holds
    One experiment per filter (``cftool-6p2z``); run names like ``sac-seed0`` (:func:`run_name`),
    not necessarily unique — a name refers to the newest run of that name in the filter's
    experiment (:func:`find_run`). Params: the whole config dataclass, flattened
    (:func:`cftool.config.flatten_config`). Tags (:func:`standard_tags`): ``algorithm``,
    ``variant``, ``filter``, ``seed``, ``cftool_version``, ``run_kind`` (training, evaluation, parent
    of a multi-seed training, comparison), ``git_commit`` (when the package runs from a git
    checkout; ``git_dirty`` says whether it had uncommitted changes), ``cftool.process`` (the
    process training it, :data:`PROCESS_TAG`), ``cftool.machine`` (the CPU and the torch kernels it
    ran on, :data:`MACHINE_TAG`; ``cftool.machine.1``, … for each resumed segment). Metrics are logged
    with ``step`` = environment steps. Artifacts: ``config.yaml``/``config.json``, the spec file the
    run trained on, checkpoints, plots. At its end a run logs the summary metrics
    (:func:`log_summary`): the final success in % with its 95 % interval, the environment steps and
    the number of evaluation filters, a handful of columns for the run list of ``mlflow ui``.

What an experiment holds
    Tags set when cftool creates the experiment, and added to older experiments when cftool next
    writes a run into them or ``cftool ui`` opens them (:func:`get_or_create_experiment`):
    ``mlflow.experimentKind`` = ``custom_model_development`` (MLflow's "machine learning" kind, not
    GenAI traces), a description (``mlflow.note.content``) with links to its views, and run-table
    views ``mlflow.sharedViewState.<key>`` (:data:`VIEW_KEYS`: the training runs, evaluation runs,
    comparisons, all runs) that ``mlflow ui`` opens with ``?viewStateShareKey=<key>``
    (:func:`ui_url`): columns algorithm, variant, seed and the summary metrics. A run's summary is
    also its description (:func:`summary_note`), the first thing its page shows.

Before anything runs
    :func:`check_store` finds an unusable tracking URI in well under a second (a folder that cannot
    hold the SQLite file, nothing listening at a server's address, an unknown scheme) without
    creating anything. Processes that open one new SQLite store at once take turns creating its
    tables (a lock on its folder): MLflow's migrations fail when two run side by side.
"""

from __future__ import annotations

import contextlib
import functools
import json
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

from cftool import hardware
from cftool.messages import one_line as _one_line

if TYPE_CHECKING:  # pragma: no cover
    from mlflow import MlflowClient
    from mlflow.entities import Run

# MLflow 3's telemetry client, when its endpoint cannot be reached (an offline machine), drops itself
# from a background thread and deletes ``_MLFLOW_TELEMETRY_SESSION_ID`` from os.environ; a REST call
# reading the variable at that moment failed with ``KeyError: '_MLFLOW_TELEMETRY_SESSION_ID'`` (a
# ``--parallel`` seed lost to it). cftool sends MLflow no telemetry; set before mlflow is imported, and
# inherited by the tracking server and the Ray workers. A user's own value wins.
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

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
#: On a training run: the artifact folder of its newest checkpoint (``checkpoints/step-N``); a run
#: that stopped before its first checkpoint has none (the value of cftool.training.checkpoints').
CHECKPOINT_TAG = "cftool.checkpoint"

#: MLflow's experiment tag for what an experiment holds; MLflow 3's value for model training
#: (``ExperimentKind.CUSTOM_MODEL_DEVELOPMENT`` of its UI; the other is ``genai_development``).
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
#: Kind values MLflow writes by itself (inferred, or none): cftool replaces them, a kind a person chose stays.
_MACHINE_KINDS = ("", "no_inferred_type", "genai_development_inferred", "custom_model_development_inferred")
#: MLflow's tag for an experiment's (or run's) description, shown on its page.
NOTE_TAG = "mlflow.note.content"
#: The run-table views the UI loads with ``?viewStateShareKey=<key>`` (MLflow's shared-view tags
#: ``mlflow.sharedViewState.<key>``): the training runs (the page ``cftool ui`` opens), every run, the
#: evaluation runs and the comparison runs.
VIEW_KEY = "cftool"
VIEW_KEYS = {VIEW_KEY: RUN_KIND_TRAINING, "cftool-all": None, "cftool-evaluation": RUN_KIND_EVALUATION}
VIEW_KEYS["cftool-comparison"] = RUN_KIND_COMPARISON
SHARED_VIEW_PREFIX = "mlflow.sharedViewState."
SHARED_VIEW_TAG = f"{SHARED_VIEW_PREFIX}{VIEW_KEY}"
#: The query that opens the model-training side of MLflow 3's UI: its sidebar switch (``workflowType``,
#: remembered per browser, GenAI by default) decides the side, whatever the experiment's kind tag says.
ML_WORKFLOW = "workflowType=machine_learning"

#: Summary metrics (:func:`log_summary`), logged once at the end of a training or evaluation run.
SUMMARY_SUCCESS = "summary/success_pct"  # final success rate, % of the evaluation filters
SUMMARY_CI_LOW = "summary/ci_low_pct"  # its 95 % Wilson interval, %
SUMMARY_CI_HIGH = "summary/ci_high_pct"
SUMMARY_ENV_STEPS = "summary/env_steps"  # environment steps the agent was trained for
SUMMARY_EVAL_N = "summary/eval_n"  # filters of that evaluation
SUMMARY_METRICS = (SUMMARY_SUCCESS, SUMMARY_CI_LOW, SUMMARY_CI_HIGH, SUMMARY_ENV_STEPS, SUMMARY_EVAL_N)
#: The run-list columns of the cftool views: these tags, then the steps, the success with its interval, n.
VIEW_TAG_COLUMNS = ("algorithm", "variant", "seed")
VIEW_METRIC_COLUMNS = (SUMMARY_ENV_STEPS, SUMMARY_SUCCESS, SUMMARY_CI_LOW, SUMMARY_CI_HIGH, SUMMARY_EVAL_N)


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
#: The shortest start of a run id that :func:`find_run` takes for the run (when no run has it as its name).
_RUN_ID_PREFIX = re.compile(r"^[0-9a-f]{6,31}$")
_LOCK_RETRY_SECONDS = 60.0


class TrackingError(RuntimeError):
    """A tracking problem the user can act on (unreachable store, missing artifact); one-line message."""


class RunNotFound(TrackingError):
    """No run has the id or name that was asked for."""


class RunInUse(TrackingError):
    """A run that a live process on this machine is still training (resuming it would make two writers)."""


class StoreError(TrackingError):
    """A tracking URI that cannot work (:func:`check_store`); ``usage`` marks a malformed URI (exit 2)."""

    def __init__(self, message: str, usage: bool = False):
        super().__init__(message)
        self.usage = usage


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
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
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
        PROCESS_TAG: process_tag(),
        MACHINE_TAG: machine_description(),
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


#: ``host:pid:start`` of the process that trains a run (set when it starts and at each resume; start
#: is the process's start time in clock ticks since boot, so a reused pid is not mistaken for it).
#: A run that MLflow still calls RUNNING is one that a live process trains, or one whose process died
#: without ending it (killed, out of memory, a reboot): :func:`process_state` tells which on this machine.
PROCESS_TAG = "cftool.process"


#: What a run's floats depend on beyond its seed: the CPU and the kernel set torch picked for it
#: (:func:`machine_description`). The same seed repeats exactly on one machine; on another CPU model
#: torch and MKL may pick other vector kernels (AVX2 against AVX512), whose rounding differs, and a
#: long training can then drift to another curve. The tag says which runs are comparable bit for bit.
MACHINE_TAG = "cftool.machine"


def machine_description() -> str:
    """``cpu=<model>; cores=<n>; torch=<version>; kernels=<capability>; blas=<library>;
    bf16=<native|emulated>`` of this machine (the :data:`MACHINE_TAG` value). Torch's parts appear
    only where torch is already imported (a training always has it), so tagging never imports it."""
    import platform
    import sys

    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    parts = [f"cpu={model or platform.processor() or platform.machine() or 'unknown'}", f"cores={os.cpu_count()}"]
    torch = sys.modules.get("torch")
    if torch is not None:
        parts.append(f"torch={torch.__version__}")
        with contextlib.suppress(Exception):  # get_cpu_capability is torch >= 2.0; absent: leave it out
            parts.append(f"kernels={torch.backends.cpu.get_cpu_capability()}")
        with contextlib.suppress(Exception):
            parts.append(f"blas={'mkl' if torch.backends.mkl.is_available() else 'other'}")
        parts.append(f"bf16={'native' if hardware.native_bfloat16() else 'emulated'}")  # model.compute_dtype's speed
    return "; ".join(parts)


def _process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (field 22 of ``/proc/PID/stat``), None where unavailable."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[-1].split()  # the name in parentheses may hold spaces
    return fields[19] if len(fields) > 19 else None


def process_tag(pid: int | None = None) -> str:
    """The :data:`PROCESS_TAG` value of process ``pid`` (this one by default)."""
    import socket

    pid = os.getpid() if pid is None else pid
    return f"{socket.gethostname()}:{pid}:{_process_start(pid) or ''}"


def process_state(tag: str | None) -> str:
    """``alive`` (the process of :data:`PROCESS_TAG` value ``tag`` still runs), ``gone`` (it does not),
    or ``unknown`` (no tag, another machine, or no ``/proc`` to look in)."""
    import socket

    if not tag or tag.count(":") < 2:
        return "unknown"
    host, pid, start = tag.rsplit(":", 2)
    if host != socket.gethostname() or not pid.isdigit() or not start or not Path("/proc/self/stat").exists():
        return "unknown"
    return "alive" if _process_start(int(pid)) == start else "gone"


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


#: Attempts at a call that met a transient tracking-server error (:func:`is_transient`), and the first pause.
_TRANSIENT_ATTEMPTS = 5
_TRANSIENT_DELAY_S = 0.5
_TRANSIENT_TEXT = re.compile(
    r"API request to \S+ failed with (exception|timeout exception|error code 5\d\d)|connection (reset|aborted|refused)"
    r"|max retries exceeded|remote end closed connection",
    re.IGNORECASE,
)


def is_transient(exc: BaseException) -> bool:
    """Whether an error of an MLflow call is a tracking server's passing trouble, worth another try: a
    5xx answer (MLflow's own retries of 500–504 used up, or a server error returned as JSON), a reset
    or refused connection, a timeout, a request that failed inside the client (the telemetry
    ``KeyError`` of MLflow 3.18). Errors about the call itself (4xx, a missing run) are not."""
    if isinstance(exc, (ConnectionError, TimeoutError)):
        return True
    status = getattr(exc, "get_http_status_code", None)
    if type(exc).__name__ == "RestException" and callable(status):
        with contextlib.suppress(Exception):
            return int(status()) >= 500
    return bool(_TRANSIENT_TEXT.search(str(exc)))


def _retry(call: Callable[[], T], what: str = "MLflow call") -> T:
    """Run ``call``, retrying while SQLite reports a locked database (another writer, for up to a
    minute) and, :data:`_TRANSIENT_ATTEMPTS` times in all with doubling pauses (0.5 s, 1 s, … 7.5 s
    in total), after a transient tracking-server error (:func:`is_transient`). Logging a batch again
    after a lost answer is harmless: MLflow's stores ignore a metric or tag logged twice alike."""
    deadline = time.monotonic() + _LOCK_RETRY_SECONDS
    delay = 0.1
    transient = 0
    while True:
        try:
            return call()
        except Exception as exc:  # noqa: BLE001 - only lock and transient errors are retried
            if _is_locked(exc) and time.monotonic() <= deadline:
                time.sleep(delay)
                delay = min(delay * 2, 2.0)
                continue
            transient += 1
            if transient >= _TRANSIENT_ATTEMPTS or not is_transient(exc):
                raise
            time.sleep(_TRANSIENT_DELAY_S * 2 ** (transient - 1))


@functools.lru_cache(maxsize=8)
def _client(uri: str) -> "MlflowClient":
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from mlflow import MlflowClient
    quiet_mlflow()
    with store_creation_lock(uri):  # the client creates a new store's tables
        return MlflowClient(tracking_uri=uri)


@contextlib.contextmanager
def store_creation_lock(uri: str):
    """Hold an exclusive lock on the folder of a SQLite store while MLflow opens it (and, for a new
    file, creates its tables and runs its migrations): two processes migrating one new database at
    once fail with alembic's "Online migration expected to match one row". A lock on the folder, not
    on a file beside the database, leaves nothing behind. A no-op for other stores, for a folder that
    does not exist (MLflow's own error follows) and where ``fcntl`` is missing (Windows)."""
    path = sqlite_store_path(uri)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        fcntl = None
    fd = None
    if path is not None and fcntl is not None:
        try:
            fd = os.open(path.absolute().parent, os.O_RDONLY)
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            if fd is not None:
                os.close(fd)
            fd = None
    try:
        yield
    finally:
        if fd is not None:
            os.close(fd)  # releases the lock


def client(tracking_uri: str | None = None) -> "MlflowClient":
    """An ``MlflowClient`` for the resolved tracking URI (cached per URI)."""
    return _client(resolve_tracking_uri(tracking_uri))


def describe_uri(uri: str) -> str:
    """The URI, with the absolute path of a relative SQLite file (``sqlite:///mlflow.db (/work/mlflow.db)``)."""
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        return f"{uri} ({Path(uri[len('sqlite:///') :]).resolve()})"
    return uri


def get_or_create_experiment(filter_name: str, tracking_uri: str | None = None) -> str:
    """The id of the filter's experiment, created (with MLflow's default artifact root) if missing,
    with the :func:`experiment_tags`; an existing experiment gets those it lacks."""
    c = client(tracking_uri)
    name = experiment_name(filter_name)
    try:
        exp = _retry(lambda: c.get_experiment_by_name(name))
        if exp is not None:
            if exp.lifecycle_stage == "deleted":
                _retry(lambda: c.restore_experiment(exp.experiment_id))
            _update_experiment_tags(c, exp, filter_name)
            return exp.experiment_id
        try:
            experiment_id = _retry(lambda: c.create_experiment(name, tags=experiment_tags(filter_name)))
            note = experiment_note(filter_name, experiment_id)  # with links to its views, which need its id
            _retry(lambda: c.set_experiment_tag(experiment_id, NOTE_TAG, note))
            return experiment_id
        except Exception:  # noqa: BLE001 - created concurrently by another process
            exp = _retry(lambda: c.get_experiment_by_name(name))
            if exp is None:
                raise
            _update_experiment_tags(c, exp, filter_name)
            return exp.experiment_id
    except TrackingError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise TrackingError(
            f"cannot open tracking store {describe_uri(resolve_tracking_uri(tracking_uri))}: {_one_line(exc)}"
        ) from exc


def view_state(kind: str | None = RUN_KIND_TRAINING) -> str:
    """The JSON of a cftool run-table view (:data:`VIEW_KEYS`): the runs of one ``kind`` (all with
    None, and then a run_kind column), columns algorithm, variant, seed, summary/env_steps,
    summary/success_pct with its interval, summary/eval_n, wide enough for their names (column keys
    in MLflow's form, ``metrics.`summary/success_pct```; widths in pixels), sorted by run name; checked
    on MLflow 3.18's UI in a headless browser (tests/test_ui_browser.py)."""
    tags = [f"tags.`{tag}`" for tag in ((RUN_KIND_TAG,) if kind is None else ()) + VIEW_TAG_COLUMNS]
    metrics = [f"metrics.`{key}`" for key in VIEW_METRIC_COLUMNS]
    wide = {SUMMARY_SUCCESS: 160, SUMMARY_CI_HIGH: 140, SUMMARY_EVAL_N: 110}  # pixels: each name in full
    widths = {**{key: 90 for key in tags}, **{f"metrics.`{key}`": wide.get(key, 130) for key in VIEW_METRIC_COLUMNS}}
    state: dict[str, Any] = {"selectedColumns": tags + metrics, "columnOrder": tags + metrics, "columnWidths": widths}
    state["searchFilter"] = "" if kind is None else f"tags.{RUN_KIND_TAG} = '{kind}'"
    # Sorted by name (algorithm, variant, seed), which also lists the seeds of a multi-seed training as
    # runs of their own: MLflow 3.18 nests children under a collapsed parent only when runs are sorted
    # by creation time. Every run: newest first, nested. (A view's runsExpanded is ignored by the UI.)
    if kind is None:
        state["orderByKey"], state["orderByAsc"] = "attributes.start_time", False
    else:
        state["orderByKey"], state["orderByAsc"] = "tags.`mlflow.runName`", True
    return json.dumps(state, separators=(",", ":"))


def view_link(experiment_id: str, key: str = VIEW_KEY) -> str:
    """The in-page address (``#/experiments/…``) of one of an experiment's views, model-training side."""
    return f"#/experiments/{experiment_id}/runs?viewStateShareKey={key}&{ML_WORKFLOW}"


#: How every description cftool writes on an experiment begins (one a person wrote is left alone).
_NOTE_START = "cftool runs on the "


def experiment_note(filter_name: str, experiment_id: str | None = None) -> str:
    """The experiment's description in ``mlflow ui`` (Markdown): what its runs are, where to look,
    and with ``experiment_id`` links to its views of training, evaluation, comparison and all runs."""
    links = ""
    if experiment_id is not None:
        views = {VIEW_KEY: "training runs", "cftool-evaluation": "evaluation runs"}
        views.update({"cftool-comparison": "comparisons", "cftool-all": "all runs"})
        links = " · ".join(f"[{label}]({view_link(experiment_id, key)})" for key, label in views.items()) + "\n\n"
    return links + (
        f"{_NOTE_START}{filter_name} cavity filter. The tag run_kind says what a run is: training, "
        "evaluation (cftool evaluate), parent (of a multi-seed training, its seeds nested under it) or comparison "
        "(cftool compare). The summary/ metrics are a run's final evaluation: success in % with its 95 % Wilson "
        "interval, the environment steps the agent trained for and the number of evaluation filters; "
        "eval/success_rate over env steps is the "
        "learning curve. The comparison of agents is in the newest comparison run's artifacts: summary.md (the "
        "sample-complexity table) and curves.png (success against env steps). `cftool ui` opens these views."
    )


def experiment_tags(filter_name: str, experiment_id: str | None = None) -> dict[str, str]:
    """The tags cftool gives a filter's experiment (see the module docstring)."""
    tags = {"filter": filter_name, EXPERIMENT_KIND_TAG: EXPERIMENT_KIND}
    tags[NOTE_TAG] = experiment_note(filter_name, experiment_id)
    tags.update({f"{SHARED_VIEW_PREFIX}{key}": view_state(kind) for key, kind in VIEW_KEYS.items()})
    return tags


def _update_experiment_tags(c: "MlflowClient", exp, filter_name: str) -> None:
    """Give an experiment the tags of this cftool that it lacks: the kind (unless a person chose one),
    the description (unless a person wrote one) and the current cftool views."""
    tags = dict(exp.tags or {})
    wanted = experiment_tags(filter_name, exp.experiment_id)
    missing = {
        key: value for key, value in wanted.items() if key.startswith(SHARED_VIEW_PREFIX) and tags.get(key) != value
    }
    if tags.get(EXPERIMENT_KIND_TAG, "") in _MACHINE_KINDS:
        missing[EXPERIMENT_KIND_TAG] = wanted[EXPERIMENT_KIND_TAG]
    note = tags.get(NOTE_TAG, "")
    if note != wanted[NOTE_TAG] and (not note or note.startswith(_NOTE_START) or "](#/experiments/" in note[:400]):
        missing[NOTE_TAG] = wanted[NOTE_TAG]
    if "filter" not in tags:
        missing["filter"] = filter_name
    for key, value in missing.items():
        _retry(lambda key=key, value=value: c.set_experiment_tag(exp.experiment_id, key, value))


def ui_url(experiment_id: str, server: str, key: str = VIEW_KEY) -> str:
    """The address of an experiment's run list in ``mlflow ui`` at ``server`` (``http://HOST:PORT``)
    with one of the cftool views (:data:`VIEW_KEYS`; the training runs by default) on the model-training
    side of the UI (MLflow 3.18 opens on the GenAI side unless told)."""
    return f"{server.rstrip('/')}/{view_link(experiment_id, key)}"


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
    #: What a name lookup passed over to find this run (:func:`find_run` with ``require_checkpoint``), else None.
    lookup_note: str | None = field(default=None, repr=False, compare=False)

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
        items = [
            Metric(str(k), float(v), now, int(step))
            for k, v in metrics.items()
            if v is not None and not _not_a_number(v)
        ]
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
            raise TrackingError(
                f"cannot download artifact {artifact_file!r} of run {self.run_id}: {_one_line(exc)}"
            ) from exc
        return Path(out)

    # --- lifecycle ---
    def mark_running(self) -> None:
        _retry(lambda: self.client.update_run(self.run_id, status="RUNNING"))

    def finish(self, status: str = "FINISHED") -> None:
        """End the run: ``FINISHED``, ``KILLED`` (interrupted; resumable) or ``FAILED``."""
        _retry(lambda: self.client.set_terminated(self.run_id, status=status))


def summary_metrics(evaluation: Any, env_steps: int) -> dict[str, float]:
    """The :data:`SUMMARY_METRICS` of a run whose final evaluation is ``evaluation`` (anything with
    ``success_rate``, ``ci_low``, ``ci_high`` as fractions and ``n``, such as
    :class:`cftool.evaluation.EvaluationResult`), after ``env_steps`` environment steps of training.
    Success and its interval are in %, rounded to 0.01 % (what a person reads on the run list; the
    ``eval/`` metrics keep the exact fractions); without an evaluation (a run stopped before its
    first) only the env steps."""
    metrics = {SUMMARY_ENV_STEPS: float(env_steps)}
    if evaluation is not None:
        metrics.update(
            {
                SUMMARY_SUCCESS: round(100.0 * float(evaluation.success_rate), 2),
                SUMMARY_CI_LOW: round(100.0 * float(evaluation.ci_low), 2),
                SUMMARY_CI_HIGH: round(100.0 * float(evaluation.ci_high), 2),
                SUMMARY_EVAL_N: float(evaluation.n),
            }
        )
    return metrics


def log_summary(run: TrackedRun, evaluation: Any, env_steps: int) -> dict[str, float]:
    """Log the summary metrics (:func:`summary_metrics`) at ``step`` = ``env_steps``: called once at
    the end of a training run with its last evaluation, and by ``cftool evaluate`` with its result
    (``env_steps`` = the checkpoint's step, 0 for a baseline). They are the columns of the cftool
    view of ``mlflow ui`` (:func:`view_state`). Returns what was logged."""
    metrics = summary_metrics(evaluation, env_steps)
    run.log_metrics(metrics, step=int(env_steps))
    run.set_tags({NOTE_TAG: summary_note(metrics)})
    return metrics


def summary_note(metrics: Mapping[str, float]) -> str:
    """A run's description from its summary metrics (Markdown), the first thing its page in ``mlflow ui``
    shows (its metrics table sorts summary/ among the last): ``**Success 98.40 %** (95 % interval
    97.50–99.00 %) on 1000 evaluation filters after 50,000 env steps``."""
    steps = f"{int(metrics.get(SUMMARY_ENV_STEPS, 0)):,} env steps"
    if SUMMARY_SUCCESS not in metrics:
        return f"No evaluation yet, after {steps}."
    interval = f"95 % interval {metrics[SUMMARY_CI_LOW]:.2f}–{metrics[SUMMARY_CI_HIGH]:.2f} %"
    n = int(metrics.get(SUMMARY_EVAL_N, 0))
    return f"**Success {metrics[SUMMARY_SUCCESS]:.2f} %** ({interval}) on {n} evaluation filters after {steps}."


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
    path = uri[len("sqlite:///") :].split("?", 1)[0]
    return Path(path) if path and path != ":memory:" else None


def _require_existing_store(uri: str, what: str) -> None:
    """A lookup in a SQLite store that does not exist raises :class:`RunNotFound` instead of
    letting MLflow create an empty ``mlflow.db`` as a side effect of a typo."""
    path = sqlite_store_path(uri)
    if path is not None and not path.exists():
        raise RunNotFound(f"{what}: there is no tracking store at {describe_uri(uri)}")


# --- checking a store before anything runs --------------------------------------------------------

#: Seconds :func:`check_store` waits for a tracking server (or a database server) to answer.
STORE_CHECK_TIMEOUT_S = 5.0
#: Database schemes MLflow's SQLAlchemy store takes (a driver may follow: ``postgresql+psycopg2``), with default ports.
_DB_PORTS = {"postgresql": 5432, "mysql": 3306, "mssql": 1433}
#: Other schemes MLflow resolves itself (Databricks workspaces, Unity Catalog).
_OTHER_SCHEMES = ("databricks", "databricks-uc", "uc")
_SQLITE_MAGIC = b"SQLite format 3\x00"


def check_store(tracking_uri: str | None = None, timeout: float = STORE_CHECK_TIMEOUT_S) -> str:
    """Check, before anything runs, that a tracking store can be used, and return its resolved URI.

    Creates nothing (an evaluation against an empty folder leaves no empty database behind) and
    takes milliseconds, or at most ``timeout`` seconds for a server that does not answer. Checked:
    a ``sqlite:///`` file (its folder exists and takes new files; an existing file is a SQLite
    database and, if it has tables, an MLflow store), a tracking server (something answers HTTP at
    its address: MLflow itself retries for minutes), a database server (its port takes a
    connection), a folder (file store: one MLflow still opens, i.e. with ``MLFLOW_ALLOW_FILE_STORE``
    true, else a usage error), the scheme (one MLflow knows). Raises :class:`StoreError` with one
    line that names the URI and what is wrong; ``usage`` is set for a malformed URI.
    """
    uri = resolve_tracking_uri(tracking_uri)
    parsed = urlparse(uri)
    scheme = parsed.scheme.lower()
    base = scheme.split("+", 1)[0]

    def fail(reason: str, usage: bool = False):
        raise StoreError(f"tracking store {describe_uri(uri)}: {reason}", usage=usage)

    if base == "sqlite":
        _check_sqlite(uri, fail)
    elif base in ("http", "https"):
        _check_http(uri, parsed, timeout, fail)
    elif base in _DB_PORTS:
        if not parsed.hostname:
            fail(f"no host in the URI (expected {base}://USER:PASSWORD@HOST:PORT/DATABASE)", usage=True)
        _check_port(parsed.hostname, parsed.port or _DB_PORTS[base], timeout, fail)
    elif scheme in ("", "file") or (len(scheme) == 1 and os.name == "nt"):
        _check_folder(local_path_of(uri), fail)
        if _file_store_refused():
            fail(
                "a folder is MLflow's file store, which MLflow refuses (maintenance mode): use a database, "
                f"e.g. --tracking-uri sqlite:///{_sqlite_suggestion(uri)}, or set MLFLOW_ALLOW_FILE_STORE=true",
                usage=True,
            )
    elif scheme not in _OTHER_SCHEMES and scheme not in _plugin_schemes():
        known = (
            "sqlite:///FILE.db, http(s)://HOST:PORT (a tracking server), postgresql://, mysql://, mssql://, "
            "databricks or a folder"
        )
        fail(f"unknown scheme {scheme!r}; MLflow takes {known}", usage=True)
    return uri


def _file_store_refused() -> bool:
    """Whether MLflow refuses a folder as its tracking store: MLflow 3.7+ raises "in maintenance
    mode" when it opens one, unless ``MLFLOW_ALLOW_FILE_STORE`` is true. Read from MLflow's own
    source text, not by importing it (seconds); an MLflow whose source cannot be read is assumed to
    refuse."""
    from importlib import metadata

    if os.environ.get("MLFLOW_ALLOW_FILE_STORE", "").strip().lower() in ("true", "1"):
        return False
    try:
        source = metadata.distribution("mlflow").locate_file("mlflow/environment_variables.py")
        return "MLFLOW_ALLOW_FILE_STORE" in Path(str(source)).read_text()
    except (metadata.PackageNotFoundError, OSError, UnicodeDecodeError):
        return True


def _sqlite_suggestion(uri: str) -> str:
    """A SQLite file for a file-store URI, as the path after ``sqlite:///``: ``mlflow.db`` in the
    folder if it exists, else the folder's name with ``.db`` (``./store`` → ``store.db``)."""
    path = local_path_of(uri)
    if path is None:
        return "mlflow.db"
    return str(path / "mlflow.db" if path.is_dir() else path.with_name(f"{path.name}.db"))


def _plugin_schemes() -> set[str]:
    """Schemes that installed MLflow plugins add (entry points ``mlflow.tracking_store``)."""
    from importlib.metadata import entry_points

    try:
        return {ep.name.lower() for ep in entry_points(group="mlflow.tracking_store")}
    except Exception:  # noqa: BLE001 - broken package metadata: no plugins
        return set()


def _check_sqlite(uri: str, fail) -> None:
    path = sqlite_store_path(uri)
    if path is None:
        if uri.split("?", 1)[0] in ("sqlite://", "sqlite:///:memory:"):
            return  # in memory
        fail(
            "a SQLite URI names its file after three slashes: sqlite:///mlflow.db (relative) or "
            "sqlite:////abs/mlflow.db",
            usage=True,
        )
    path = path.absolute()
    if path.exists():
        if path.is_dir():
            fail(f"{path} is a folder, not a database file")
        _check_sqlite_file(path, fail)
    else:
        _check_new_file_folder(path.parent, fail, "the database file")


def _check_sqlite_file(path: Path, fail) -> None:
    """An existing file: readable, a SQLite database (or empty), writable, and an MLflow store if it has tables."""
    import sqlite3

    try:
        with open(path, "rb") as f:
            head = f.read(len(_SQLITE_MAGIC))
    except OSError as exc:
        fail(f"cannot read {path}: {exc.strerror or exc}")
    if not head:
        return  # an empty file: MLflow creates the tables in it
    if head != _SQLITE_MAGIC:
        fail(f"{path} is not a SQLite database")
    if not os.access(path, os.W_OK) or not os.access(path.parent, os.W_OK | os.X_OK):
        fail(f"{path} is read-only (MLflow writes to it, and creates a journal file beside it)")
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=1.0)
        try:
            tables = {row[0] for row in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        finally:
            con.close()
    except sqlite3.OperationalError as exc:
        if "locked" in str(exc).lower():
            return  # another process is writing it: a database, in use
        fail(f"cannot read {path} as a database ({exc})")
    except sqlite3.DatabaseError as exc:
        fail(f"{path} is a damaged SQLite database ({exc})")
    if tables and not {"experiments", "runs"} <= tables:
        fail(f"{path} is a SQLite database but not an MLflow store (it has no experiments and runs tables)")


def _check_new_file_folder(folder: Path, fail, what: str) -> None:
    """The folder a new file goes into exists, is a folder, and takes a file (probed with a
    temporary file that is removed at once)."""
    import tempfile

    if not folder.exists():
        ancestor = folder
        while not ancestor.exists() and ancestor != ancestor.parent:
            ancestor = ancestor.parent
        if ancestor.is_file():
            fail(f"{ancestor} is a file, not a folder")
        fail(f"the folder {folder} does not exist")
    if not folder.is_dir():
        fail(f"{folder} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".cftool-check-", dir=folder)
    except OSError as exc:
        fail(f"cannot create {what} in {folder} ({exc.strerror or exc})")
    os.close(fd)
    os.unlink(probe)


def _check_folder(path: Path | None, fail) -> None:
    """A file store (a folder of runs): an existing folder, or one that can be created."""
    if path is None:
        return
    path = path.absolute()
    if path.exists():
        if not path.is_dir():
            fail(f"{path} is a file, not a folder of runs")
        return
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    _check_new_file_folder(ancestor, fail, "the store folder")


def _check_http(uri: str, parsed, timeout: float, fail) -> None:
    """Something answers HTTP at the server's address (any status: a proxy or a login page still
    says a server is there); refused, unresolvable or silent addresses fail within ``timeout``."""
    import socket
    import urllib.error
    import urllib.request

    if not parsed.hostname:
        fail("no host in the URI (expected http://HOST:PORT)", usage=True)
    try:
        _ = parsed.port
    except ValueError:
        fail("the port is not a number", usage=True)
    url = uri.rstrip("/") + "/health"
    port = parsed.port or (443 if parsed.scheme.lower() == "https" else 80)  # the URI's own port, as HTTP reads it
    start = f"is the tracking server running? start one with: mlflow server --port {port}"
    try:
        with urllib.request.urlopen(url, timeout=timeout):
            pass
    except urllib.error.HTTPError:
        return  # something answered
    except (urllib.error.URLError, OSError) as exc:
        reason = exc.reason if isinstance(exc, urllib.error.URLError) else exc
        if isinstance(reason, socket.gaierror):
            fail(f"unknown host {parsed.hostname!r}")
        if isinstance(reason, TimeoutError):
            fail(f"no answer within {timeout:g} s ({start})")
        text = getattr(reason, "strerror", None) or str(reason)
        fail(f"nothing answers there ({text}; {start})")


def _check_port(host: str, port: int, timeout: float, fail) -> None:
    import socket

    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except socket.gaierror:
        fail(f"unknown host {host!r}")
    except TimeoutError:
        fail(f"no answer from {host}:{port} within {timeout:g} s")
    except OSError as exc:
        fail(f"nothing answers at {host}:{port} ({exc.strerror or exc})")


#: How many runs of one name :func:`find_run` looks through for one with a checkpoint.
_NAME_LOOKUP_DEPTH = 200


def find_run(
    ref: str, filter_name: str | None = None, tracking_uri: str | None = None, require_checkpoint: bool = False
) -> TrackedRun:
    """A run by id, or by name: the newest run of that name in the filter's experiment (in every
    ``cftool-*`` experiment when ``filter_name`` is None), or by the first 6 or more digits of its id
    when no run has that name and exactly one id starts with them (as printed in tables and notes).
    Raises :class:`TrackingError` if none, :class:`RunNotFound` also when several ids share the digits.

    With ``require_checkpoint`` a name means the newest run of that name that has a checkpoint
    (:data:`CHECKPOINT_TAG`): newer runs without one (a start that failed on its inputs, a run
    killed before its first checkpoint) are passed over, and ``lookup_note`` of the result says
    which. When no run of the name has a checkpoint, the newest is returned (its caller says that
    it has none). A run id always means that run."""
    uri = resolve_tracking_uri(tracking_uri)
    _require_existing_store(uri, f"no run with id or name {ref!r}")
    where = f"experiment {experiment_name(filter_name)}" if filter_name else "any cftool experiment"
    c = client(uri)
    try:
        if is_run_id(ref):
            try:
                run = _retry(lambda: c.get_run(ref))
            except Exception as exc:  # noqa: BLE001 - not an id after all: try it as a name
                if (
                    "RESOURCE_DOES_NOT_EXIST" not in str(getattr(exc, "error_code", ""))
                    and "not found" not in str(exc).lower()
                ):
                    raise
            else:
                return TrackedRun(
                    run.info.run_id, uri, run.info.experiment_id, run.info.run_name, run.info.artifact_uri
                )
        experiment_ids = _cftool_experiments(c, filter_name)
        runs = []
        if experiment_ids:
            quoted = ref.replace("\\", "\\\\").replace("'", "\\'")
            runs = _retry(
                lambda: c.search_runs(
                    experiment_ids,
                    filter_string=f"attributes.run_name = '{quoted}'",
                    order_by=["attributes.start_time DESC"],
                    max_results=_NAME_LOOKUP_DEPTH if require_checkpoint else 1,
                )
            )
        if not runs and _RUN_ID_PREFIX.match(ref):  # the first digits of a run id, as git takes a commit's
            runs = [r for r in list_runs(filter_name, uri) if r.info.run_id.startswith(ref)]
            if len(runs) > 1:
                listed = ", ".join(r.info.run_id for r in runs[:3]) + (", ..." if len(runs) > 3 else "")
                raise RunNotFound(f"{ref!r} is the start of {len(runs)} run ids in {where}: {listed}; give more digits")
    except TrackingError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise TrackingError(f"cannot search tracking store {describe_uri(uri)}: {_one_line(exc)}") from exc
    if not runs:
        raise RunNotFound(f"no run with id or name {ref!r} in {where} of {describe_uri(uri)}")
    run, note = runs[0], None
    if require_checkpoint:
        with_checkpoint = [i for i, r in enumerate(runs) if r.data.tags.get(CHECKPOINT_TAG)]
        if with_checkpoint and with_checkpoint[0] > 0:
            skipped, run = runs[: with_checkpoint[0]], runs[with_checkpoint[0]]
            listed = ", ".join(f"{r.info.run_id} ({r.info.status})" for r in skipped[:3])
            listed += ", ..." if len(skipped) > 3 else ""
            newer = "a newer run" if len(skipped) == 1 else f"{len(skipped)} newer runs"
            note = (
                f"skipped {newer} named {ref!r} without a checkpoint: {listed}; using run {run.info.run_id} "
                f"({run.info.status}, {run.data.tags[CHECKPOINT_TAG]})"
            )
    info = run.info
    return TrackedRun(info.run_id, uri, info.experiment_id, info.run_name, info.artifact_uri, lookup_note=note)


def has_experiment(filter_name: str, tracking_uri: str | None = None) -> bool:
    """Whether the store holds the filter's experiment; False for a SQLite store whose file does
    not exist (it is not created by looking)."""
    path = sqlite_store_path(resolve_tracking_uri(tracking_uri))
    if path is not None and not path.exists():
        return False
    return bool(_cftool_experiments(client(tracking_uri), filter_name))


def list_runs(filter_name: str | None = None, tracking_uri: str | None = None, filter_string: str = "") -> list["Run"]:
    """Every run of the filter's experiment (or of all ``cftool-*`` experiments), newest first; none
    for a SQLite store whose file does not exist (it is not created by looking)."""
    path = sqlite_store_path(resolve_tracking_uri(tracking_uri))
    if path is not None and not path.exists():
        return []
    c = client(tracking_uri)
    experiment_ids = _cftool_experiments(c, filter_name)
    if not experiment_ids:
        return []
    out: list[Run] = []
    token = None
    while True:
        page = _retry(
            lambda: c.search_runs(
                experiment_ids,
                filter_string=filter_string,
                order_by=["attributes.start_time DESC"],
                max_results=1000,
                page_token=token,
            )
        )
        out.extend(page)
        token = page.token
        if not token:
            return out
