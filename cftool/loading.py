"""Load a trained agent — from a training run or a checkpoint — as a policy on a filter.

One place for `evaluate`, `collect --policy` and anything else that plays a trained agent; the kind of
agent (SAC, Dreamer, or any kind registered later) comes from :mod:`cftool.agents.registry`:

* :func:`from_run` — a training run: its ``algorithm`` tag names the kind, its newest checkpoint (or
  the one at ``step``) is loaded, and the filter is the spec snapshot stored with the run.
* :func:`from_checkpoint` — a checkpoint folder or model file: the kind is detected from the files;
  the filter is the one given, else the spec snapshot stored next to the checkpoint. A checkpoint in a
  run's artifact folder of the store is linked to that run.
* :func:`load_agent` — either, by reference, checked against the spaces of a given filter.

Everything that cannot be loaded raises :class:`TargetError` with one line.
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cftool.agents import registry
from cftool.messages import one_line
from cftool.spec import FilterSpec

_STEP_DIR = re.compile(r"^step-(\d+)$")


class TargetError(Exception):
    """An agent or policy that cannot be loaded or played; one line. ``usage`` marks argument
    errors (exit 2); others are runtime failures (exit 1)."""

    def __init__(self, message: str, usage: bool = True):
        super().__init__(message)
        self.usage = usage


@dataclass
class Target:
    """What one evaluation or collection plays, on which filter, and where it came from."""

    policy: Any  # a cftool.agents.base.Policy
    spec: FilterSpec
    policy_name: str  # the baseline's name, or the kind of a trained agent ("sac", "dreamer")
    algorithm: str
    variant: str
    step: int = 0  # environment steps of the checkpoint (0 for a baseline)
    training_seed: int | None = None
    training_run_id: str | None = None
    training_run_name: str | None = None
    checkpoint: str | None = None  # the checkpoint (artifact folder of a run, or the path given)
    spec_text: str | None = None  # the spec file the filter came from (an artifact of the evaluation)
    spec_file_name: str | None = None

    @property
    def label(self) -> str:
        """``sac-seed0 at step 300``, ``random``, ``sac checkpoint …/step-000000300 at step 300``."""
        if self.training_run_name:
            return f"{self.training_run_name} at step {self.step:,d}"
        if self.checkpoint:
            return f"{self.algorithm} checkpoint {self.checkpoint} at step {self.step:,d}"
        return self.policy_name

    @property
    def run_name(self) -> str:
        """The evaluation run's name: ``eval-<training run name>`` or ``eval-<policy>``."""
        if self.training_run_name:
            return f"eval-{self.training_run_name}"
        if self.checkpoint:
            return f"eval-{self.algorithm}-{Path(self.checkpoint).name}"
        return f"eval-{self.policy_name}"


def _int_or_none(value: Any) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def _acting_threads() -> int:
    """Torch threads for acting (the cores other processes leave free) and flushed denormals."""
    from cftool.training.torch_setup import setup_torch

    return setup_torch(None)


def _load(kind, model_file: Path, config: dict | None):
    policy = kind.load(model_file, config)
    if hasattr(policy, "threads"):
        policy.threads = _acting_threads()
    else:
        _acting_threads()
    return policy


def resolve_spec_file(
    filter_name: str | None, spec_file: str | Path | None
) -> tuple[FilterSpec, str | None, str | None]:
    """(spec, its file's text, its file name) for ``--filter``/``--spec``."""
    from cftool.spec import SPEC_DIR, SpecError, resolve_spec

    try:
        spec = resolve_spec(filter_name, spec_file)
    except SpecError as exc:
        raise TargetError(str(exc)) from None
    path = Path(spec_file) if spec_file is not None else SPEC_DIR / f"{filter_name}.yaml"
    try:
        return spec, path.read_text(), path.name
    except OSError:
        return spec, None, None


def newest_training_run(filter_name: str | None, tracking_uri: str | None):
    """The newest FINISHED training run of a registered kind with a checkpoint (of ``filter_name`` if given)."""
    from cftool import tracking
    from cftool.training.checkpoints import CHECKPOINT_TAG

    uri = tracking.resolve_tracking_uri(tracking_uri)
    try:
        runs = tracking.list_runs(filter_name, uri, filter_string="attributes.status = 'FINISHED'")
    except Exception as exc:  # noqa: BLE001 - an unreachable or broken store
        raise tracking.TrackingError(
            f"cannot search tracking store {tracking.describe_uri(uri)}: {one_line(exc)}"
        ) from None
    known = registry.names()
    for run in runs:
        tags = run.data.tags
        if (
            tracking.run_kind(tags) == tracking.RUN_KIND_TRAINING
            and tags.get("algorithm") in known
            and tags.get(CHECKPOINT_TAG)
        ):
            return tracking.TrackedRun(
                run.info.run_id, uri, run.info.experiment_id, run.info.run_name, run.info.artifact_uri
            )
    where = f"of filter {filter_name} " if filter_name else ""
    raise tracking.RunNotFound(
        f"no finished training run {where}with a checkpoint in {tracking.describe_uri(uri)}; "
        "give --run, --checkpoint or --policy"
    )


def from_run(run, step: int | None = None, filter_name: str | None = None) -> Target:
    """The agent of training run ``run`` (a TrackedRun) at its newest checkpoint, or at ``step``."""
    from cftool import tracking
    from cftool.spec import SpecError, load_spec
    from cftool.training.checkpoints import CHECKPOINT_STEP_TAG, CHECKPOINT_TAG, step_dir

    tags = run.tags
    kind_tag = tracking.run_kind(tags)
    who = f"run {run.name} ({run.run_id})"
    if kind_tag == tracking.RUN_KIND_PARENT:
        raise TargetError(
            f"{who} is the parent of a multi-seed training: evaluate one of its seeds (its child runs) instead"
        )
    if kind_tag != tracking.RUN_KIND_TRAINING:
        raise TargetError(f"{who} is {'an' if kind_tag[0] in 'aeiou' else 'a'} {kind_tag} run, not a training run")
    algorithm = tags.get("algorithm")
    kind = registry.get(algorithm)
    if kind is None:
        raise TargetError(f"{who} has algorithm {algorithm!r}; cftool loads {', '.join(registry.names())} runs")
    if filter_name is not None and tags.get("filter") != filter_name:
        raise TargetError(f"{who} trained on filter {tags.get('filter')!r}, not {filter_name!r}")
    newest = tags.get(CHECKPOINT_TAG)
    if not newest:
        raise TargetError(f"{who} has no checkpoint (it stopped before its first one)")
    folder = step_dir(step) if step is not None else newest
    try:
        model_file = run.fetch(f"{folder}/{kind.checkpoint_file}")
    except tracking.TrackingError:
        if step is None:
            raise TargetError(
                f"{who}: its checkpoint {folder}/{kind.checkpoint_file} is missing from the run's artifacts",
                usage=False,
            ) from None
        raise TargetError(
            f"{who} has no checkpoint at step {step:,d} "
            f"(its newest is at step {int(tags.get(CHECKPOINT_STEP_TAG, 0)):,d})"
        ) from None
    match = _STEP_DIR.match(Path(folder).name)
    ckpt_step = step if step is not None else int(tags.get(CHECKPOINT_STEP_TAG) or (match.group(1) if match else 0))
    spec_artifact = tags.get("spec_artifact") or f"spec/{tags.get('filter')}.yaml"
    try:
        spec_path = run.fetch(spec_artifact)
        spec = load_spec(spec_path)
    except (tracking.TrackingError, SpecError) as exc:
        raise TargetError(f"{who}: cannot read the spec stored with the run ({exc})", usage=False) from None
    try:
        config = json.loads(run.fetch("config.json").read_text())
    except (tracking.TrackingError, OSError, ValueError):
        config = None
    try:
        policy = _load(kind, Path(model_file), config)
    except Exception as exc:  # noqa: BLE001 - a corrupt checkpoint
        raise TargetError(
            f"{who}: cannot load the checkpoint {folder} ({type(exc).__name__}: {one_line(exc)})", usage=False
        ) from None
    target = Target(
        policy,
        spec,
        policy_name=kind.name,
        algorithm=kind.name,
        variant=tags.get("variant", "default"),
        step=int(ckpt_step),
        training_seed=_int_or_none(tags.get("seed")),
        training_run_id=run.run_id,
        training_run_name=run.name,
        checkpoint=folder,
        spec_text=Path(spec_path).read_text(),
        spec_file_name=Path(spec_artifact).name,
    )
    check_dims(target)
    return target


def has_spec_snapshot(path: Path) -> bool:
    """Whether a checkpoint sits in a run's artifact folder with one spec snapshot."""
    folder = path if path.is_dir() else path.parent
    if folder.parent.name != "checkpoints":
        return False
    spec_dir = folder.parent.parent / "spec"
    return spec_dir.is_dir() and len(list(spec_dir.glob("*.yaml"))) == 1


def detect_checkpoint(path: Path):
    """(kind, model file) of a checkpoint file or folder; raises :class:`TargetError` when no
    registered kind recognises it."""
    if not path.exists():
        raise TargetError(f"--checkpoint {path}: no such file or folder")
    found = registry.detect(path)
    if found is None:
        files = " nor ".join(f"a {k.label} {k.checkpoint_file}" for k in registry.kinds().values())
        if path.is_dir():
            raise TargetError(f"--checkpoint {path}: not a checkpoint folder (it holds neither {files})")
        raise TargetError(f"--checkpoint {path}: not a checkpoint (neither {files})")
    return found


def from_checkpoint(
    path: Path, filter_name: str | None = None, spec_file: str | Path | None = None, tracking_uri: str | None = None
) -> Target:
    """The agent of a checkpoint folder or model file (see the module docstring)."""
    from cftool.spec import SpecError, load_spec

    kind, model_file = detect_checkpoint(path)
    folder = model_file.parent
    root = folder.parent.parent if folder.parent.name == "checkpoints" else None  # the run's artifact folder
    config: dict[str, Any] | None = None
    if root is not None and (root / "config.json").is_file():
        try:
            config = json.loads((root / "config.json").read_text())
        except (OSError, json.JSONDecodeError):
            config = None
    if filter_name is not None or spec_file is not None:
        spec, text, file_name = resolve_spec_file(filter_name, spec_file)
    else:
        snapshots = sorted((root / "spec").glob("*.yaml")) if root is not None and (root / "spec").is_dir() else []
        if len(snapshots) != 1:
            raise TargetError(
                f"--checkpoint {path}: no spec is stored with it; give the filter with --filter or --spec"
            )
        try:
            spec = load_spec(snapshots[0])
        except SpecError as exc:
            raise TargetError(str(exc)) from None
        text, file_name = snapshots[0].read_text(), snapshots[0].name
    try:
        policy = _load(kind, model_file, config)
    except Exception as exc:  # noqa: BLE001 - not loadable: a broken or foreign file
        raise TargetError(
            f"--checkpoint {path}: cannot load it as a {kind.name} checkpoint ({type(exc).__name__}: {one_line(exc)})"
        ) from None
    target = Target(
        policy,
        spec,
        policy_name=kind.name,
        algorithm=kind.name,
        variant=kind.variant_of(getattr(policy, "config", None) or config),
        step=_checkpoint_step(folder, policy),
        training_seed=_int_or_none((config or {}).get("seed")),
        checkpoint=str((folder if model_file.name == kind.checkpoint_file else model_file).resolve()),
        spec_text=text,
        spec_file_name=file_name,
    )
    run = _run_of_artifacts(root, tracking_uri)
    if run is not None:
        tags = run.tags
        if tags.get("algorithm") == kind.name:
            target.training_run_id, target.training_run_name = run.run_id, run.name
            target.variant = tags.get("variant", target.variant)
            target.training_seed = _int_or_none(tags.get("seed"))
    check_dims(target)
    return target


def _checkpoint_step(folder: Path, policy) -> int:
    """The checkpoint's environment step: its ``state.json``, else its folder name, else SB3's counter."""
    try:
        return int(json.loads((folder / "state.json").read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    match = _STEP_DIR.match(folder.name)
    if match:
        return int(match.group(1))
    return int(getattr(policy, "num_timesteps", 0) or 0)


def _run_of_artifacts(root: Path | None, tracking_uri: str | None):
    """The training run whose artifact folder ``root`` is (``…/<run id>/artifacts``), if the store has it."""
    from cftool import tracking

    if root is None or root.name != "artifacts" or not tracking.is_run_id(root.parent.name):
        return None
    try:
        run = tracking.find_run(root.parent.name, tracking_uri=tracking_uri)
        if tracking.run_kind(run.tags) != tracking.RUN_KIND_TRAINING or run.local_artifact_dir is None:
            return None
        if run.local_artifact_dir.resolve() != root.resolve():
            return None
    except Exception:  # noqa: BLE001 - another store's run: play the file without the link
        return None
    return run


def check_dims(target: Target) -> None:
    """A policy trained on another filter fails here, not with a shape error mid-evaluation."""
    policy, spec = target.policy, target.spec
    obs_dim = getattr(policy, "obs_dim", None)
    act_dim = getattr(policy, "action_dim", None)
    if obs_dim is None and getattr(policy, "observation_space", None) is not None:
        obs_dim = int(np.prod(policy.observation_space.shape))
        act_dim = int(np.prod(policy.action_space.shape))
    if obs_dim is not None and (obs_dim, act_dim) != (spec.obs_dim, spec.n_screws):
        raise TargetError(
            f"{target.label} acts on {obs_dim}-dim observations with {act_dim} screws; filter {spec.name} has "
            f"{spec.obs_dim} and {spec.n_screws}: give the filter it was trained on"
        )


def load_agent(ref: str, spec: FilterSpec, tracking_uri: str | None = None):
    """A trained agent as a :class:`cftool.agents.base.Policy`, for playing it on ``spec`` (``cftool
    collect --policy``): ``ref`` is a checkpoint file or folder, else a run id or name. Raises
    :class:`TargetError` (one line) when it cannot be loaded or does not fit ``spec``'s spaces."""
    if Path(ref).exists():
        # the spec stored with the checkpoint's run (to check the spaces), else the built-in filter's
        snapshot = has_spec_snapshot(Path(ref))
        target = from_checkpoint(Path(ref), None if snapshot else spec.name, None, tracking_uri)
    else:
        from cftool import tracking

        uri = tracking.resolve_tracking_uri(tracking_uri)
        store = tracking.sqlite_store_path(uri)
        if store is not None and not store.is_file():  # do not create a store to look in it
            raise TargetError(f"no file {ref!r} and no tracking store {uri} to find a run {ref!r} in")
        try:
            tracked = tracking.find_run(ref, spec.name, uri, require_checkpoint=True)
        except tracking.RunNotFound as exc:
            raise TargetError(f"{exc} (and no file {ref!r})") from None
        except tracking.TrackingError as exc:
            raise TargetError(str(exc), usage=False) from None
        if tracked.lookup_note:
            print(f"Note: {tracked.lookup_note}", file=sys.stderr)
        target = from_run(tracked, None, None)
    if (target.spec.obs_dim, target.spec.n_screws) != (spec.obs_dim, spec.n_screws):
        raise TargetError(
            f"{ref}: the agent was trained on filter {target.spec.name} (observation {target.spec.obs_dim}, "
            f"{target.spec.n_screws} screws), "
            f"which does not fit {spec.name} (observation {spec.obs_dim}, {spec.n_screws} screws)"
        )
    target.spec = spec
    check_dims(target)
    return target.policy
