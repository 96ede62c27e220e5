"""``--seeds … --parallel N``: the seeds of a multi-seed training side by side, as Ray tasks.

The protocol is the one of :mod:`cftool.multiseed`: one parent run, one child run per seed with the
``mlflow.parentRunId`` tag, the parent's ``child.<seed>`` tags and ``seeds.json``. Each seed is one
Ray task that calls the agent kind's ``train(config, spec_path, …)`` with the same config as the
sequential protocol (:func:`cftool.agents.registry.AgentKind.training`), in a worker process of its
own (``max_calls=1``), with ``threads`` torch threads and as many CPUs reserved by Ray. At most
``parallel`` seeds run at once; the others wait in the driver's queue.

Where the runs go
    With a local SQLite store the seeds never open the file: the driver starts ``mlflow server``
    on it (:class:`cftool.tracking_server.LocalTrackingServer`, 127.0.0.1, a free port, artifacts in
    ``./mlruns`` as without a server), points every worker at it and stops it at the end. A server
    URI (``http://host:port``) or a database server is used as given; on a Ray cluster
    (``--ray-address`` or ``RAY_ADDRESS``) it must be one, since the seeds train on other machines.

A worker that dies
    A seed whose worker process dies (killed, out of memory, its node lost) is submitted again, up to
    ``retries`` times; the new task finds the seed's child run by the parent tag and the seed and
    resumes it from its newest checkpoint (``resume`` of the kind), so a seed has one child run
    whatever happened. A child that died before its first checkpoint holds nothing to resume: it is
    marked FAILED and deleted (MLflow's soft delete; ``mlflow gc`` removes it) and the seed starts
    over. A seed whose training raised is retried the same way once (:data:`RAISED_RETRIES`; a
    lasting error then fails the seed, and the other seeds go on). Whatever happened, no run is left
    RUNNING when the command ends: a child that a raising or abandoned worker could not end is
    marked FAILED (KILLED after a Ctrl-C) once Ray is down.

Ctrl-C
    The driver catches SIGINT and SIGTERM. The first one stops every running seed the way a single
    training stops: each worker's relay thread sends the same signal to its process's main thread,
    where the trainer's handler stops at the next step and saves a checkpoint; seeds not started
    are not started. A second one is passed on as well (the trainers abort, still attempting a
    checkpoint); a third stops waiting and shuts Ray down. The result lists each interrupted seed's
    run to ``--resume``. (Ray's workers block SIGINT and live in process groups of their own, so a
    terminal's Ctrl-C reaches them only through the driver.)

Nothing here imports Ray at import time; ``cftool`` imports this module only for ``--parallel`` > 1
or ``--ray-address``.
"""

from __future__ import annotations

import os
import signal
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from cftool.messages import one_line
from cftool.multiseed import PARENT_RUN_TAG, MultiSeedResult, SeedOutcome, close_parent, format_seeds, open_parent

#: Resubmissions of a seed after its worker died.
DEFAULT_RETRIES = 3
#: Resubmissions of a seed after its training raised (a tracking server's error that outlasted the
#: client's own retries, say): once, resuming from its newest checkpoint; a second error is the seed's.
RAISED_RETRIES = 1
#: Seconds between the driver's looks at its signals, and between a worker's looks at the stop board.
POLL_SECONDS = 0.5
RAY_ADDRESS_ENV = "RAY_ADDRESS"
_NO_URLS = "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"


# --- what to run -----------------------------------------------------------------------------


def parse_parallel(text: str | None) -> int | None:
    """``--parallel``: a count of seeds at once (``"4"`` → 4) or ``"auto"`` (None: from the cores, or
    the cluster's CPUs, and each run's threads). ValueError with one line otherwise."""
    if text is None:
        return 1
    value = str(text).strip().lower()
    if value == "auto":
        return None
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"--parallel {text!r}: give the seeds to train at once (2, 4, …) or auto")
    return int(value)


def ray_address(option: str | None) -> str | None:
    """The Ray cluster to run on: ``--ray-address``, else ``$RAY_ADDRESS``, else None (a local Ray)."""
    return option or os.environ.get(RAY_ADDRESS_ENV) or None


def uses_ray(parallel: str | None, address_option: str | None) -> bool:
    """Whether ``--parallel``/``--ray-address`` ask for Ray (``--parallel`` above 1 or auto, or an address)."""
    return bool(address_option) or parse_parallel(parallel) != 1


def cores() -> int:
    """The cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class Plan:
    """How the seeds share the machines: ``parallel`` seeds at once (None: decided from the cluster's
    CPUs once connected), ``threads`` torch threads each (= the CPUs Ray reserves per seed)."""

    parallel: int | None
    threads: int
    address: str | None

    def describe(self) -> str:
        where = f"the Ray cluster at {self.address}" if self.address else "a local Ray"
        at_once = "as many at once as the cluster has CPUs for" if self.parallel is None else f"{self.parallel} at once"
        return f"on {where}, {at_once}, {self.threads} torch thread{'s' if self.threads != 1 else ''} each"


def plan(parallel: str | None, threads: int | None, address_option: str | None, n_seeds: int) -> Plan:
    """Resolve ``--parallel``, ``--threads`` and the Ray address for ``n_seeds`` seeds.

    Locally ``--parallel N`` gives each seed ``cores // N`` threads (at least 1) unless ``--threads``
    says otherwise, and ``--parallel auto`` runs ``cores // threads`` seeds (1 thread each by
    default). On a cluster a seed takes 1 thread unless ``--threads`` says otherwise; ``auto`` fills the
    cluster's CPUs. Never more seeds at once than there are seeds."""
    count = parse_parallel(parallel) if parallel is not None else (None if address_option else 1)
    address = ray_address(address_option)
    if address:
        per_run = threads or 1
    elif count is None:
        per_run = threads or 1
        count = max(1, cores() // per_run)
    else:
        per_run = threads or max(1, cores() // count)
    if count is not None:
        count = max(1, min(count, n_seeds))
    return Plan(count, per_run, address)


def _is_local_store(uri: str) -> bool:
    from cftool import tracking

    return uri.startswith("sqlite:") or tracking.local_path_of(uri) is not None


# --- in the worker ---------------------------------------------------------------------------


@dataclass
class SeedReport:
    """What one task did for one seed: its TrainResult (None: not started, a stop came first);
    ``resumed``: it continued the seed's existing child run; ``replaced``: the id of a child run
    without a checkpoint that it deleted before starting over."""

    seed: int
    result: Any = None
    resumed: bool = False
    replaced: str | None = None


@dataclass
class LoggedEvaluation:
    """A run's final evaluation read back from its ``eval/*`` metrics (for a seed whose worker died
    after the run finished): what the seeds table and the summary metrics read of an evaluation."""

    n: int
    success_rate: float
    ci_low: float
    ci_high: float
    mean_return: float
    mean_steps: float


class _Board:
    """What the driver tells every worker (a Ray actor): where the runs go once the parent run exists
    (:meth:`publish`), and the stop requests (:meth:`request`: 1 stop, 2 abort)."""

    def __init__(self):
        self.level, self.signum = 0, int(signal.SIGINT)
        self.start: tuple[str, dict, str] | None = None  # (parent run id, the children's tags, tracking URI)

    def publish(self, parent_run_id: str, tags: dict, uri: str) -> None:
        self.start = (parent_run_id, dict(tags), uri)

    def request(self, level: int, signum: int) -> None:
        self.level, self.signum = max(self.level, int(level)), int(signum)

    def state(self) -> tuple[int, int]:
        return self.level, self.signum

    def start_info(self) -> tuple[int, tuple[str, dict, str] | None]:
        return self.level, self.start


class _StopRelay:
    """In a worker, around the training: a thread that turns the driver's stop requests (the board's
    level: 1 stop, 2 abort) into signals to this process's main thread, where the trainer's
    :class:`~cftool.training.lifecycle.StopFlag` handles them. Ray's workers block SIGINT: it is
    unblocked here and blocked again after. A stop that arrives outside the trainer's handler (before
    it starts, after it ends) is only noted in :attr:`late`."""

    def __init__(self, board, poll: float = POLL_SECONDS):
        self.board = board
        self.poll = poll
        self.late: int | None = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._previous: dict[int, Any] = {}
        self._mask = None

    def _note(self, signum, frame) -> None:
        self.late = signum

    def __enter__(self) -> "_StopRelay":
        if threading.current_thread() is not threading.main_thread():
            return self  # signals go to the main thread only: nothing to relay to
        self._main = threading.get_ident()
        self._mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._note)
        self._thread = threading.Thread(target=self._relay, name="cftool-stop-relay", daemon=True)
        self._thread.start()
        return self

    def _relay(self) -> None:
        import ray

        sent = 0
        while not self._done.wait(self.poll):
            try:
                level, signum = ray.get(self.board.state.remote(), timeout=30)
            except Exception:  # noqa: BLE001 - the driver went away: Ray ends this worker anyway
                continue
            while sent < min(level, 2) and not self._done.is_set():
                signal.pthread_kill(self._main, signum)
                sent += 1

    def __exit__(self, *exc) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join()
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        if self._mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, self._mask)


def _children(parent_run_id: str, seed: int, filter_name: str, uri: str) -> list:
    """The seed's child runs under the parent (not deleted), newest first."""
    from cftool import tracking

    query = f"tags.`{PARENT_RUN_TAG}` = '{parent_run_id}' and tags.seed = '{seed}'"
    return tracking.list_runs(filter_name, uri, filter_string=query)


def _finished_result(run_id: str, uri: str, total_steps: int):
    """The TrainResult of a child run that trained all its steps (checkpoint at ``total_steps``) but whose
    worker died before reporting it: its last evaluation from the metrics; if the worker died before the
    run ended, its learning curve, summary metrics and FINISHED."""
    from cftool import tracking
    from cftool.training import TrainResult

    run = tracking.find_run(run_id, tracking_uri=uri)
    info = run.get()
    metrics = info.data.metrics
    last_eval = None
    if "eval/success_rate" in metrics:
        last_eval = LoggedEvaluation(
            n=int(metrics.get("eval/n", 0)),
            success_rate=metrics["eval/success_rate"],
            ci_low=metrics.get("eval/success_ci_low", float("nan")),
            ci_high=metrics.get("eval/success_ci_high", float("nan")),
            mean_return=metrics.get("eval/mean_return", float("nan")),
            mean_steps=metrics.get("eval/mean_steps", float("nan")),
        )
    if info.info.status != "FINISHED":  # what execute() does after training
        from cftool.training.plots import write_learning_curve

        try:
            write_learning_curve(run)
        except Exception:  # noqa: BLE001 - a missing plot must not fail a finished training
            pass
        if last_eval is not None:
            tracking.log_summary(run, last_eval, total_steps)
        run.finish("FINISHED")
    history = run.metric_history("eval/success_rate")
    return TrainResult(
        run_id=run.run_id,
        run_name=run.name,
        experiment_id=run.experiment_id,
        tracking_uri=uri,
        steps=total_steps,
        total_steps=total_steps,
        interrupted=False,
        wall_seconds=0.0,
        evaluations=history,
        last_eval=last_eval,
        run_wall_seconds=float(metrics.get("time/wall_seconds", 0.0)),
    )


def _warm_up() -> None:
    """The imports every training needs (seconds each on a busy machine), done while the driver waits
    for the tracking server."""
    import mlflow  # noqa: F401
    import torch  # noqa: F401

    import cftool.envs  # noqa: F401 - the simulator (numba)


def _await_start(board) -> tuple[str, dict, str] | None:
    """(parent run id, tags, URI) once the driver publishes them; None if it asks to stop first."""
    import time

    import ray

    while True:
        level, start = ray.get(board.start_info.remote())
        if level > 0:
            return None
        if start is not None:
            return start
        time.sleep(0.2)


def _seed_task(kind_name: str, config, spec_name: str, spec_text: str, board) -> SeedReport:
    """One seed in a Ray worker: train it into a new child run, or resume its child run when one
    exists (a retry after its worker died); see the module docstring. Submitted before the parent
    run exists, it imports what training needs, then waits for the driver's go (:class:`_Board`)."""
    import tempfile

    from cftool import tracking
    from cftool.agents import registry
    from cftool.training.checkpoints import CHECKPOINT_STEP_TAG, CHECKPOINT_TAG

    seed = int(config.seed)
    module = registry.get(kind_name).training()
    _warm_up()
    start = _await_start(board)
    report = SeedReport(seed)
    if start is None:
        return report
    parent_run_id, tags, uri = start
    existing = _children(parent_run_id, seed, config.filter, uri)
    resumable = next((r for r in existing if r.data.tags.get(CHECKPOINT_TAG)), None)
    with tempfile.TemporaryDirectory(prefix="cftool-seed-") as tmp, _StopRelay(board) as relay:
        if resumable is not None:
            report.resumed = True
            step = int(resumable.data.tags.get(CHECKPOINT_STEP_TAG, 0))
            if step >= config.total_steps:
                report.result = _finished_result(resumable.info.run_id, uri, config.total_steps)
            elif relay.late is None:
                report.result = module.resume(
                    resumable.info.run_id,
                    total_steps=config.total_steps,
                    tracking_uri=uri,
                    progress=False,
                    threads=config.threads,
                )
            return report
        for run in existing:  # died before its first checkpoint: nothing to resume
            client = tracking.client(uri)
            client.set_terminated(run.info.run_id, status="FAILED")
            client.delete_run(run.info.run_id)
            report.replaced = run.info.run_id
        spec_path = Path(tmp) / spec_name  # the same file name: the run stores its spec as spec/<name>
        spec_path.write_text(spec_text)
        if relay.late is None:
            report.result = module.train(config, spec_path, tracking_uri=uri, progress=False, extra_tags=tags)
    return report


# --- in the driver ---------------------------------------------------------------------------


class _DriverStop:
    """SIGINT and SIGTERM in the driver: each raises :attr:`level` (1 stop, 2 abort, 3 stop
    waiting) and none raises an exception. Installed from the main thread only."""

    def __init__(self):
        self.level = 0
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        self.level += 1
        self.signum = self.signum or signum

    def __enter__(self) -> "_DriverStop":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}


def _import_ray():
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")  # every seed's lines, not "[repeated 2x across cluster]"
    try:
        import ray
    except ImportError as exc:  # a dependency of cftool: missing only from a broken install
        message = f"--parallel and --ray-address need Ray, which is not installed ({exc}): pip install ray"
        raise ClusterError(message) from exc
    return ray


def _connect(plan_: Plan) -> bool:
    """Start a local Ray with ``parallel × threads`` CPUs, or connect to the cluster; returns whether
    this call started it (and so shuts it down). A Ray already initialised in this process is used."""
    import logging

    ray = _import_ray()

    if ray.is_initialized():
        return False
    if plan_.address:
        try:
            ray.init(address=plan_.address, logging_level=logging.WARNING, log_to_driver=True)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            why = " ".join(str(exc).split())[:300]
            raise ClusterError(f"cannot reach the Ray cluster at {plan_.address}: {why}") from exc
    else:
        ray.init(
            address="local",
            num_cpus=plan_.parallel * plan_.threads,
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=True,
        )
    return True


class ClusterError(RuntimeError):
    """The Ray cluster cannot be reached (the CLI exits 1 with this line)."""


def _failure_line(exc: BaseException) -> str:
    """A failed seed's error: the exception type and message (of the task's cause), on one line."""
    cause = getattr(exc, "cause", None) or exc
    return f"{type(cause).__name__}: {one_line(cause)}"


def train_seeds_parallel(
    kind,
    configs: Mapping[int, Any],
    spec_path: str | Path,
    plan_: Plan,
    tracking_uri: str | None = None,
    params: Mapping[str, Any] | None = None,
    retries: int = DEFAULT_RETRIES,
    console=None,
) -> MultiSeedResult:
    """Train the seeds of ``configs`` (seed → the kind's config) as Ray tasks under one parent run; see
    the module docstring. ``params``: the parent's MLflow params. The result's ``tracking_uri`` is the
    store the runs are in (the given one, not the temporary server's address).

    Order: the server starts, then Ray, then the first seeds' tasks (their workers import torch and
    the agent meanwhile); once the server answers the parent run is created and the tasks go on."""
    from cftool import tracking
    from cftool.tracking_server import LocalTrackingServer
    from cftool.training.lifecycle import make_console

    seeds = list(configs)
    if not seeds:
        raise ValueError("--seeds: no seed given")
    first = configs[seeds[0]]
    console = make_console(console)
    uri = tracking.check_store(tracking_uri)
    if plan_.address and _is_local_store(uri):
        raise ValueError(
            f"--ray-address: the seeds train on the cluster's machines, which cannot write {uri} on"
            " this one; give --tracking-uri http://HOST:PORT of an mlflow server that every node"
            " reaches"
        )
    spec_path = Path(spec_path)
    spec_text = spec_path.read_text()
    _import_ray()  # before anything starts
    store = tracking.sqlite_store_path(uri)
    server = LocalTrackingServer(store) if store is not None else None
    started_ray = False
    driver = None
    quiet = os.environ.get(_NO_URLS)
    try:
        if server is not None:
            # MLflow's "View run at" lines would point at a server that is gone after (local workers inherit this).
            os.environ[_NO_URLS] = "true"
            server.start()  # its start (tens of seconds on a busy machine) overlaps Ray's and the workers' imports
        started_ray = _connect(plan_)
        import ray

        if plan_.parallel is None:
            cpus = int(ray.cluster_resources().get("CPU", 1))
            plan_ = Plan(max(1, min(len(seeds), cpus // plan_.threads)), plan_.threads, plan_.address)
        with _DriverStop() as stop:
            driver = _Driver(kind, configs, spec_path.name, spec_text, plan_, retries, console, stop)
            driver.fill()
            worker_uri = server.wait(cancelled=lambda: stop.level > 0) if server is not None else uri
            if stop.level:
                raise KeyboardInterrupt  # before anything exists: nothing to stop or resume
            parent, out = driver.begin(first, worker_uri, params)
            if plan_.address and parent.local_artifact_dir is not None:
                console.print(
                    f"[yellow]Warning: artifacts go to {parent.local_artifact_dir} (the experiment's artifact"
                    " location): every node must see that folder, or the server must proxy artifacts"
                    " (mlflow server --artifacts-destination).[/yellow]"
                )
            served = f" through mlflow server {worker_uri}" if server is not None else ""
            console.print(
                f"Seeds {format_seeds(seeds)} of {kind.label} on {first.filter} {plan_.describe()}; runs in "
                f"{tracking.describe_uri(uri)}{served}; parent run {parent.name} ({parent.run_id})",
                highlight=False,
            )
            driver.loop()
    finally:
        if driver is not None:
            driver.end()
        if started_ray:
            import ray

            ray.shutdown()
        if driver is not None:  # every worker is gone: a child still RUNNING has no one to end it
            driver.end_children(None, "KILLED" if driver.status == "KILLED" or driver.stop.level else "FAILED")
        if server is not None:
            server.stop()
            if quiet is None:
                os.environ.pop(_NO_URLS, None)
            else:
                os.environ[_NO_URLS] = quiet
    out.tracking_uri = uri
    return out


class _Driver:
    """The driver's side of the seeds: keep ``plan.parallel`` seeds running, collect their reports,
    resubmit a seed whose worker died, pass stop requests on (see the module docstring)."""

    def __init__(
        self,
        kind,
        configs: Mapping[int, Any],
        spec_name: str,
        spec_text: str,
        plan_: Plan,
        retries: int,
        console,
        stop: _DriverStop,
    ):
        import ray

        self.kind, self.configs, self.spec_name, self.spec_text = kind, configs, spec_name, spec_text
        self.plan, self.retries, self.console, self.stop = plan_, retries, console, stop
        self.board = ray.remote(num_cpus=0)(_Board).remote()
        self.task = ray.remote(max_calls=1)(_seed_task)  # a fresh worker process per seed, as a command of its own
        self.queue: deque[int] = deque(configs)
        self.running: dict[Any, int] = {}
        self.attempts = {seed: 0 for seed in configs}
        self.raised = {seed: 0 for seed in configs}
        self.told = 0
        self.parent = self.out = None
        self.status = "FAILED"

    def submit(self, seed: int) -> None:
        self.attempts[seed] += 1
        ref = self.task.options(num_cpus=self.plan.threads, max_retries=0, name=f"seed{seed}").remote(
            self.kind.name, self.configs[seed], self.spec_name, self.spec_text, self.board
        )
        self.running[ref] = seed

    def fill(self) -> None:
        while self.stop.level == 0 and self.queue and len(self.running) < self.plan.parallel:
            self.submit(self.queue.popleft())

    def begin(self, config, uri: str, params: Mapping[str, Any] | None):
        """Create the parent run and let the submitted tasks go on."""
        import ray

        seeds = list(self.configs)
        self.parent, self.out = open_parent(self.kind.name, self.kind.variant_of(config), config.filter, seeds, uri)
        if params:
            self.parent.log_params(params)
        self.uri = uri
        tags = {PARENT_RUN_TAG: self.parent.run_id, "parent_seeds": format_seeds(seeds)}
        ray.get(self.board.publish.remote(self.parent.run_id, tags, uri))
        return self.parent, self.out

    def lost(self, seed: int) -> None:
        """A seed that ended without a report while stopping: resumable if its run has a checkpoint."""
        from cftool.multiseed import _resumable_child

        run_id = _resumable_child(self.parent, seed, self.uri)
        if run_id is not None:
            self.out.interrupted_runs[seed] = run_id

    def loop(self) -> None:
        import ray
        from ray.exceptions import RayError, RayTaskError

        stop, out, console = self.stop, self.out, self.console
        while self.queue or self.running:
            self.fill()
            if stop.level > self.told:
                what = "Ctrl-C" if stop.signum == signal.SIGINT else signal.Signals(stop.signum).name
                if stop.level >= 3:
                    console.print(f"[yellow]{what} again: not waiting for the seeds any longer.[/yellow]")
                    break
                ray.get(self.board.request.remote(stop.level, stop.signum))
                out.interrupted, out.signal = True, int(stop.signum)
                then = " (again to abort)" if stop.level == 1 else "; aborting (again to stop waiting)"
                console.print(
                    f"[yellow]{what}: stopping {len(self.running)} running seed(s) at their next step to"
                    f" save a checkpoint{then}...[/yellow]"
                )
                self.told = stop.level
            if not self.running:
                break
            ready, _ = ray.wait(list(self.running), num_returns=1, timeout=POLL_SECONDS)
            for ref in ready:
                seed = self.running.pop(ref)
                try:
                    report: SeedReport = ray.get(ref)
                except RayTaskError as exc:  # the training raised: retried once, then the seed failed
                    if stop.level:
                        self.lost(seed)
                    elif self.raised[seed] < RAISED_RETRIES:
                        self.raised[seed] += 1
                        out.retries[seed] = out.retries.get(seed, 0) + 1
                        self.end_children(seed, "FAILED")  # the error may have kept it from ending its run
                        console.print(
                            f"[yellow]Seed {seed} raised {_failure_line(exc)}; retrying it once from its last"
                            " checkpoint[/yellow]",
                            highlight=False,
                        )
                        self.queue.appendleft(seed)
                    else:
                        out.failed[seed] = _failure_line(exc)
                        console.print(f"[red]Seed {seed} failed: {out.failed[seed]}[/red]", highlight=False)
                        self.end_children(seed, "FAILED")
                    continue
                except RayError as exc:  # the worker died (killed, out of memory, node lost)
                    if stop.level:
                        self.lost(seed)
                    elif self.attempts[seed] <= self.retries:
                        out.retries[seed] = out.retries.get(seed, 0) + 1
                        attempt = f"attempt {self.attempts[seed] + 1} of {self.retries + 1}"
                        console.print(
                            f"[yellow]Seed {seed}: its worker died ({type(exc).__name__}); retrying from"
                            f" its last checkpoint ({attempt})[/yellow]",
                            highlight=False,
                        )
                        self.queue.appendleft(seed)
                    else:
                        out.failed[seed] = f"its worker died {self.attempts[seed]} times ({type(exc).__name__})"
                        console.print(f"[red]Seed {seed} failed: {out.failed[seed]}[/red]", highlight=False)
                        self.lost(seed)
                    continue
                _record(report, self.parent, out, console)
        self.status = "FAILED" if out.failed else ("KILLED" if out.interrupted else "FINISHED")

    def end_children(self, seed: int | None, status: str) -> None:
        """End the child runs still RUNNING (of one ``seed``, or all) with ``status``: runs whose worker
        raised or was abandoned, so that nothing is left RUNNING (quietly: a store that went away)."""
        from cftool import tracking

        if self.parent is None:
            return
        query = f"tags.`{PARENT_RUN_TAG}` = '{self.parent.run_id}' and attributes.status = 'RUNNING'"
        if seed is not None:
            query += f" and tags.seed = '{seed}'"
        try:
            for run in tracking.list_runs(None, self.uri, filter_string=query):
                tracking.TrackedRun(run.info.run_id, self.uri).finish(status)
        except Exception:  # noqa: BLE001 - the runs' own state matters less than the error that led here
            pass

    def end(self) -> None:
        """Tell tasks still waiting to go home; list abandoned seeds (a third Ctrl-C, an error in the
        driver) that have a checkpoint; close the parent run."""
        import ray

        try:
            signum = self.stop.signum or int(signal.SIGINT)
            ray.get(self.board.request.remote(max(1, self.stop.level), signum), timeout=10)
        except Exception:  # noqa: BLE001 - Ray's shutdown ends them anyway
            pass
        if self.parent is None:
            return
        for seed in self.running.values():
            self.lost(seed)
        self.out.outcomes.sort(key=lambda o: o.seed)
        close_parent(self.parent, self.out, self.status)


def _record(report: SeedReport, parent, out: MultiSeedResult, console) -> None:
    """A seed's report into the result and the parent's ``child.<seed>`` tag."""
    result = report.result
    if result is None:  # a stop came before it started
        return
    parent.set_tags({f"child.{report.seed}": result.run_id})
    out.outcomes.append(SeedOutcome(report.seed, result))
    if result.interrupted:
        out.interrupted = True
        out.signal = out.signal or getattr(result, "signal", None) or int(signal.SIGINT)
        out.interrupted_runs[report.seed] = result.run_id
        if out.interrupted_seed is None:
            out.interrupted_seed, out.interrupted_run_id = report.seed, result.run_id
        return
    ev = result.last_eval
    score = "" if ev is None else f": success {100 * ev.success_rate:.1f} % on {ev.n} filters"
    again = " (resumed after its worker died)" if report.resumed else ""
    line = f"Seed {report.seed} finished{again}{score} (run {result.run_name}, {result.run_id})"
    console.print(line, highlight=False)
