"""The life of a tracked training run: create or resume it, stop it cleanly, finish it.

:func:`start_run` creates the MLflow run (tags, params = the whole config, the spec snapshot the run
trains on); :func:`resume_run` opens a run at its newest checkpoint with its own config (options, filter
and spec the user gave must equal the run's own; only the total steps, the thread count and the
checkpoints kept may change).
:func:`execute` runs a :class:`~cftool.training.trainer.Trainer` on either and ends the run:
FINISHED, KILLED after SIGINT/SIGTERM (resumable: the trainer checkpointed), FAILED on an error;
every ending run gets its learning-curve plot and summary metrics.
"""

from __future__ import annotations

import json
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from cftool.training.checkpoints import CHECKPOINT_TAG, STATE_FILE, CheckpointStore
from cftool.training.torch_setup import setup_torch


#: Config fields ``--resume`` may change: the total (``--steps``), and what is about this machine and
#: its disk rather than the run (``--threads``, ``--keep-checkpoints``).
RESUME_MAY_CHANGE = ("total_steps", "threads", "keep_checkpoints")


@dataclass
class TrainResult:
    """What one invocation of training did (a new run, or one resumed)."""

    run_id: str
    run_name: str
    experiment_id: str
    tracking_uri: str
    steps: int  # env steps the run has reached
    total_steps: int
    interrupted: bool
    wall_seconds: float  # this invocation
    evaluations: list[tuple[int, float]]  # (step, success rate) of this invocation
    last_eval: Any = None  # the newest cftool.evaluation.EvaluationResult, if any
    signal: int | None = None  # the signal that stopped the run (SIGINT also for a KeyboardInterrupt)
    run_wall_seconds: float = 0.0  # every invocation of the run so far
    updates: int | None = None  # gradient updates so far, for agents that count them apart from env steps


class StopFlag:
    """The first Ctrl-C (SIGINT) or SIGTERM asks the training to stop at the next step (it then
    checkpoints); a second one raises KeyboardInterrupt (the checkpoint is still attempted).
    Installable from the main thread only; elsewhere only KeyboardInterrupt stops the training."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_request: Callable[[], None] | None = None):
        self.requested = False
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}
        self._on_request = on_request

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signum = signum
        if self._on_request is not None:
            self._on_request()

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}
        return False


@dataclass
class RunSession:
    """A run opened for training: new (``folder`` None) or resumed from checkpoint ``folder``."""

    run: Any  # cftool.tracking.TrackedRun
    config: Any  # the agent's RunConfig subclass
    spec: Any  # the FilterSpec of the run's spec snapshot
    kind: Any  # the cftool.agents.registry.AgentKind
    console: Any
    threads: int
    step: int = 0  # env steps at the start of this invocation
    segment: int = 0  # 0 for the first invocation, +1 per resume (fresh training seeds each)
    folder: str | None = None  # the checkpoint resumed from
    state: dict[str, Any] = field(default_factory=dict)  # its state.json
    description: str = ""  # what trains, for the start line ("SAC", "Dreamer (decoder σ learned)")
    details: str = ""  # the agent's own schedule, appended to the start line

    @property
    def resumed(self) -> bool:
        return self.folder is not None

    @property
    def store(self) -> CheckpointStore:
        return CheckpointStore(self.run)

    @property
    def env_seed(self) -> int:
        """The training seed of the first sub-environment in this segment."""
        return env_seed(self.config.seed, self.config.num_envs, self.segment)


def env_seed(seed: int, num_envs: int, segment: int) -> int:
    """Segment g of a run (0 = first, +1 per resume) starts its filters from fresh training seeds:
    the ``num_envs·g``-th of :func:`cftool.evaluation.training_seeds` (disjoint from evaluation seeds)."""
    from cftool.evaluation import training_seeds

    return int(training_seeds(seed, num_envs * (segment + 1))[num_envs * segment])


def make_console(console=None):
    """Rich console on stderr (results go to stdout)."""
    if console is not None:
        return console
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True)


def _finish_quietly(run, status: str) -> None:
    try:
        run.finish(status)
    except Exception:  # noqa: BLE001 - the original error matters more
        pass


def start_run(
    kind,
    config,
    spec_path: str | Path,
    tracking_uri: str | None = None,
    console=None,
    extra_tags: Mapping[str, Any] | None = None,
    on_run: Callable[[Any], None] | None = None,
) -> RunSession:
    """Create the tracked run of a new training of ``kind`` (an AgentKind) with ``config``.

    Every input is checked before the run exists (the config, the spec file, the tracking store), so a
    start that fails on its inputs leaves nothing behind. ``extra_tags`` are added to the run's tags
    (e.g. ``mlflow.parentRunId`` for a seed of ``--seeds``); ``on_run`` sees the run once it exists."""
    from cftool import tracking
    from cftool.spec import load_spec

    config.validate()
    spec_path = Path(spec_path)
    text = spec_path.read_text()
    load_spec(spec_path)  # raises SpecError before any run exists
    console = make_console(console)
    threads = setup_torch(config.threads)
    uri = tracking.check_store(tracking_uri)  # an unusable store fails now, in seconds, with one line
    variant = kind.variant_of_config(config)
    tags = tracking.standard_tags(
        kind.name,
        config.filter,
        config.seed,
        variant=variant,
        extra={
            tracking.SPEC_HASH_TAG: tracking.spec_hash(text),
            "total_steps": config.total_steps,
            "torch_threads": threads,
            "env_seed": env_seed(config.seed, config.num_envs, 0),
            **({"presets": ",".join(config.presets)} if getattr(config, "presets", ()) else {}),
            **kind.run_tags(config),
            **(extra_tags or {}),
        },
    )
    name = tracking.run_name(kind.name, config.seed, kind.name_part(variant))
    run = tracking.start_run(config.filter, name, tags=tags, config=config, tracking_uri=uri)
    if on_run is not None:
        on_run(run)
    try:
        artifact = f"spec/{spec_path.name}"
        spec = load_spec(run.write_text(artifact, text))  # train on exactly the stored snapshot
        run.set_tags({"spec_artifact": artifact})
    except BaseException:
        _finish_quietly(run, "FAILED")
        raise
    return RunSession(run, config, spec, kind, console, threads)


def run_spec_file(run, filter_name: str) -> Path:
    """The local path of the spec snapshot a run trained on (its ``spec_artifact`` tag, or the
    ``spec/<filter>.yaml`` of runs that predate the tag)."""
    return run.fetch(run.tags.get("spec_artifact") or f"spec/{filter_name}.yaml")


def resume_run(
    kind,
    run_ref: str,
    total_steps: int | None = None,
    filter_name: str | None = None,
    tracking_uri: str | None = None,
    console=None,
    options: Mapping[str, tuple[str, Any]] | None = None,
    settings: Sequence[str] | None = None,
    threads: int | None = None,
    spec_file: str | Path | None = None,
    presets: Sequence[str] = (),
) -> RunSession:
    """Open run ``run_ref`` (id or name) of ``kind`` at its newest checkpoint, with its own config.

    ``options``: ``{"--eval-n": ("eval_n", 8), …}``, ``presets`` and ``settings`` (``--set KEY=VALUE``
    texts) the user gave, laid over the run's config by :func:`cftool.configs.resolve`; each must equal
    the run's own value (a resumed run keeps its settings: ValueError otherwise), and so must
    ``filter_name`` (``--filter``, which also narrows a name lookup) and ``spec_file`` (``--spec``: the
    same content as the run's spec snapshot). ``total_steps`` (default: the run's own) must lie beyond
    the checkpoint; :data:`RESUME_MAY_CHANGE` may differ from the run's (they are about this machine
    and its disk, not the run)."""
    from cftool import tracking
    from cftool.config import config_from_dict
    from cftool.spec import load_spec

    console = make_console(console)
    wanted_spec = None
    if spec_file is not None:
        wanted_spec = load_spec(spec_file)  # a missing or invalid file fails before the store is read
        filter_name = filter_name or wanted_spec.name
    run = tracking.find_run(run_ref, filter_name, tracking_uri, require_checkpoint=True)
    if run.lookup_note:
        console.print(f"[yellow]Note: {run.lookup_note}[/yellow]")
    tags = run.tags
    who = f"run {run.name} ({run.run_id})"
    if tags.get("algorithm") != kind.name:
        raise tracking.TrackingError(f"{who} is not a {kind.label} run (algorithm={tags.get('algorithm')!r})")
    folder = tags.get(CHECKPOINT_TAG)
    if not folder:
        raise tracking.TrackingError(f"{who} has no checkpoint to resume from")
    config = config_from_dict(kind.config_class, json.loads(run.fetch("config.json").read_text()))
    if filter_name is not None and filter_name != config.filter:
        option = "--spec" if wanted_spec is not None else "--filter"
        given = f"--spec {spec_file} (filter {filter_name})" if wanted_spec is not None else f"--filter {filter_name}"
        raise ValueError(
            f"{who} trains on filter {config.filter}, not {given}: a resumed run keeps its filter (drop {option})"
        )
    _keep_settings(who, kind, config, options, presets, settings)
    state = CheckpointStore(run).read_json(f"{folder}/{STATE_FILE}")
    step = int(state["step"])
    if total_steps is not None:
        config.total_steps = total_steps
    if config.total_steps <= step:
        raise ValueError(f"{who} is already at step {step:,d}: pass --steps larger than that to continue it")
    if threads is not None:
        config.threads = threads
    config.validate()
    snapshot = run_spec_file(run, config.filter)
    spec = load_spec(snapshot)
    if spec_file is not None and tracking.spec_hash(Path(spec_file).read_text()) != tracking.spec_hash(
        Path(snapshot).read_text()
    ):
        raise ValueError(
            f"{who} trains on its own snapshot of filter {config.filter}'s spec, and {spec_file} differs from it: "
            "a resumed run keeps its spec (drop --spec)"
        )
    _take_over_if_running(run, who, console)
    used = setup_torch(config.threads)
    return RunSession(
        run,
        config,
        spec,
        kind,
        console,
        used,
        step=step,
        segment=int(state.get("segment", 0)) + 1,
        folder=folder,
        state=state,
    )


def _take_over_if_running(run, who: str, console) -> None:
    """A run MLflow still marks RUNNING: refused (:class:`~cftool.tracking.RunInUse`) while the process
    that trains it lives on this machine; otherwise taken over with a warning."""
    from cftool import tracking

    if run.get().info.status != "RUNNING":
        return
    owner = run.tags.get(tracking.PROCESS_TAG)
    owner_state = tracking.process_state(owner)
    if owner_state == "alive" and owner != tracking.process_tag():
        pid = owner.rsplit(":", 2)[1]
        raise tracking.RunInUse(
            f"{who} is still being trained by process {pid} on this machine: stop it first "
            f"(Ctrl-C in its terminal, or kill {pid}: it saves a checkpoint), then resume"
        )
    why = (
        "its process is gone: killed or crashed before it could end the run"
        if owner_state == "gone"
        else "a crashed process, or one still training it on another machine"
    )
    console.print(f"[yellow]Warning: {who} is marked RUNNING ({why}).[/yellow]")


def _keep_settings(who: str, kind, config, options, presets, settings) -> None:
    """The options (``{"--eval-n": ("eval_n", 8), …}``), presets and ``--set`` texts given on
    ``--resume``, laid over the run's ``config`` by :func:`cftool.configs.resolve`, must equal it
    (ValueError naming those that differ), except :data:`RESUME_MAY_CHANGE`; a ``keep_checkpoints``
    given is taken into ``config``."""
    from cftool.config import flatten_config
    from cftool.configs import resolve

    values = {attribute: value for attribute, value in (options or {}).values()}
    wanted = resolve(kind, base=config, presets=presets, options=values, sets=settings or (), validate=False)
    own, asked = flatten_config(config), flatten_config(wanted)
    differ = [key for key in asked if asked[key] != own.get(key) and key not in RESUME_MAY_CHANGE]
    if differ:
        names = {"presets": "--preset", **{attribute: option for option, (attribute, _) in (options or {}).items()}}
        shown = ", ".join(f"{names.get(key, '--set ' + key)} {own.get(key)}" for key in differ)
        raise ValueError(
            f"{who} has {shown}: a resumed run keeps its settings "
            "(only --steps, --threads and --keep-checkpoints may change)"
        )
    config.keep_checkpoints = wanted.keep_checkpoints


def execute(session: RunSession, make_trainer: Callable[[RunSession], Any], progress: bool = True) -> TrainResult:
    """Build the trainer (``make_trainer(session)``: the agent, its environment, its restored state)
    and run it to the run's total steps or a stop; then end the run (see the module docstring).

    A resumed run's checkpoint is loaded before the run is touched: a checkpoint that cannot be
    loaded leaves the run as it was."""
    from cftool import tracking

    run, config, console = session.run, session.config, session.console
    trainer = None
    if session.resumed:
        trainer = make_trainer(session)
        run.mark_running()
    try:
        if trainer is None:
            trainer = make_trainer(session)
            console.print(
                f"Run [bold]{run.name}[/bold] (id {run.run_id}) in experiment {tracking.experiment_name(config.filter)}"
                f" at {tracking.describe_uri(run.tracking_uri)}:"
                f" {session.description or session.kind.label} on {config.filter},"
                f" {config.total_steps:,d} steps, {config.num_envs} env(s),"
                f" evaluation every {config.eval_every:,d} steps"
                f" on {config.eval_n} filters{session.details} ({session.threads} torch threads)",
                highlight=False,
            )
        else:
            run.write_config_files(config)
            run.set_tags(
                {
                    tracking.PROCESS_TAG: tracking.process_tag(),
                    f"{tracking.MACHINE_TAG}.{session.segment}": tracking.machine_description(),
                    "total_steps": config.total_steps,
                    "torch_threads": session.threads,
                    f"env_seed.{session.segment}": session.env_seed,
                }
            )
            counters = f" ({trainer.updates:,d} updates)" if trainer.updates is not None else ""
            console.print(
                f"Resuming run [bold]{run.name}[/bold] (id {run.run_id}) at step {session.step:,d} "
                f"of {config.total_steps:,d}"
                f"{counters} from {session.folder}",
                highlight=False,
            )
        result = trainer.train()
    except BaseException:
        _finish_quietly(run, "FAILED")
        raise
    _learning_curve_quietly(run, console)
    if result.last_eval is not None:
        try:
            tracking.log_summary(run, result.last_eval, result.steps)
        except Exception as exc:  # noqa: BLE001 - a finished training stands without its summary metrics
            console.print(f"[yellow]Warning: no summary metrics ({type(exc).__name__}: {exc})[/yellow]")
    run.finish("KILLED" if result.interrupted else "FINISHED")
    return result


def _learning_curve_quietly(run, console) -> None:
    from cftool.training.plots import write_learning_curve

    try:
        write_learning_curve(run)
    except Exception as exc:  # noqa: BLE001 - a missing plot must not fail a finished training
        console.print(f"[yellow]Warning: no learning-curve plot ({type(exc).__name__}: {exc})[/yellow]")


@dataclass(frozen=True)
class EntryPoints:
    """A kind's ``train`` and ``resume`` (the registry's ``AgentKind.training()`` module exposes them):
    the shared lifecycle around the kind's own trainer builders, written once for every kind.

    ``new_trainer(progress)`` and ``resumed_trainer(progress)`` return builders ``(RunSession) →
    Trainer`` (for :func:`execute`); ``describe(config)`` gives the start line's (description,
    details); ``check(config, spec_path)`` checks inputs of a new run beyond its config and spec (e.g.
    a warm-start dataset) before the run exists."""

    kind_name: str
    new_trainer: Callable[[bool], Callable[[RunSession], Any]]
    resumed_trainer: Callable[[bool], Callable[[RunSession], Any]]
    describe: Callable[[Any], tuple[str, str]] = lambda config: ("", "")
    check: Callable[[Any, Path], None] | None = None

    def _kind(self):
        from cftool.agents import registry

        return registry.get(self.kind_name)

    def train(
        self,
        config,
        spec_path: str | Path,
        tracking_uri: str | None = None,
        progress: bool = True,
        console=None,
        on_run: Callable[[Any], None] | None = None,
        extra_tags: Mapping[str, Any] | None = None,
    ) -> TrainResult:
        """Train from scratch into a new MLflow run. Inputs are checked before the run exists;
        ``extra_tags`` are added to its tags (e.g. the parent link of a seed of ``--seeds``),
        ``on_run`` sees the run once it exists."""
        config.validate()
        if self.check is not None:
            self.check(config, Path(spec_path))
        session = start_run(
            self._kind(),
            config,
            spec_path,
            tracking_uri=tracking_uri,
            console=console,
            extra_tags=extra_tags,
            on_run=on_run,
        )
        session.description, session.details = self.describe(config)
        return execute(session, self.new_trainer(progress), progress)

    def resume(
        self,
        run_ref: str,
        total_steps: int | None = None,
        filter_name: str | None = None,
        tracking_uri: str | None = None,
        progress: bool = True,
        console=None,
        options: Mapping[str, tuple[str, Any]] | None = None,
        settings: Sequence[str] | None = None,
        threads: int | None = None,
        spec_file: str | Path | None = None,
        presets: Sequence[str] = (),
    ) -> TrainResult:
        """Continue run ``run_ref`` from its newest checkpoint up to ``total_steps`` (default: the run's
        own), in the same MLflow run with the same counters (:func:`resume_run` for the rules)."""
        session = resume_run(
            self._kind(),
            run_ref,
            total_steps,
            filter_name,
            tracking_uri,
            console,
            options,
            settings,
            threads,
            spec_file=spec_file,
            presets=presets,
        )
        return execute(session, self.resumed_trainer(progress), progress)
