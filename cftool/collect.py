"""``cftool collect``: play a policy on the batched environment and store the episodes as a dataset.

Episode ``j`` of a dataset collected with ``--seed s`` is played on the filter drawn from
``np.random.default_rng(training_seeds(s, N)[j])`` — the instance ``CavityFilterEnv.reset(seed=...)``
draws — whatever ``--num-envs`` is. Episodes are stored in the order they finish (the HDF5 group
index), each with its ``seed`` attribute.

Resuming: after an interruption the dataset lists the episodes that were completely written (see
:mod:`cftool.data.writer`); ``resume=True`` plays exactly the seeds of ``training_seeds(s, N)`` that
are not listed yet, so the finished dataset holds the same set of seeds — and, for a deterministic
policy (``zero``, ``oracle``, a trained agent), the same episodes — as an uninterrupted run. A
stochastic policy (``random``) gets a fresh generator per session (seeded from ``s`` and the number of
episodes already listed), so resumed episodes do not repeat the action sequences of earlier ones.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cftool.data import (
    DatasetError,
    DatasetExistsError,
    DatasetWriter,
    data_dir,
    parse_dataset_id,
    read_metadata,
)
from cftool.data.metadata import author, env_spec_json
from cftool.data.minari_format import MAIN_DATA_FILE, METADATA_FILE
from cftool.spec import FilterSpec

#: How episode seeds are derived from ``--seed`` (recorded in the metadata).
SEED_SCHEME = "cftool.evaluation.training_seeds"


class CollectError(Exception):
    """A collection that cannot start or go on; one line. ``usage`` marks argument errors (exit 2)."""

    def __init__(self, message: str, usage: bool = False):
        super().__init__(message)
        self.usage = usage


@dataclass
class CollectProgress:
    """Passed to the progress callback after each finished episode (of this session)."""

    done: int  # episodes finished in this session
    total: int  # episodes this session plays
    steps: int  # steps of the finished episodes
    successes: int
    elapsed_s: float
    already: int = 0  # episodes the dataset listed before this session

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.elapsed_s if self.elapsed_s > 0 else 0.0


@dataclass
class CollectResult:
    dataset_id: str
    path: Path  # the dataset's data/ folder
    total_episodes: int  # listed in the dataset now
    total_steps: int
    new_episodes: int  # written in this session
    new_steps: int
    successes: int  # of the new episodes
    elapsed_s: float
    resumed: bool = False
    discarded: int = 0  # partial groups of an interrupted write that were removed
    notes: list[str] = field(default_factory=list)

    @property
    def steps_per_s(self) -> float:
        return self.new_steps / self.elapsed_s if self.elapsed_s > 0 else 0.0


def dataset_exists(path: Path) -> bool:
    return (path / METADATA_FILE).exists() or (path / MAIN_DATA_FILE).exists()


def spec_from_metadata(metadata: dict[str, Any]) -> FilterSpec:
    """The filter spec a cftool dataset was collected with (stored in full in its metadata)."""
    raw = (metadata.get("cftool") or {}).get("spec")
    if not isinstance(raw, dict):
        raise DatasetError("the dataset metadata holds no cftool filter spec")
    return FilterSpec.model_validate(_tuples(raw))


def _tuples(value):
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def _close_ids(dataset_id: str, root: str | Path | None) -> str:
    """`` (did you mean X?)`` for a dataset id under ``root`` that is close to ``dataset_id``, else ``""``."""
    import difflib

    base = data_dir(dataset_id, root).parents[len(Path(dataset_id).parts)]
    try:
        ids = [str(p.parent.parent.relative_to(base)) for p in base.glob(f"*/*/data/{METADATA_FILE}")]
        ids += [p.parent.parent.name for p in base.glob(f"*/data/{METADATA_FILE}")]
    except OSError:
        return ""
    close = difflib.get_close_matches(dataset_id, ids, n=1, cutoff=0.8)
    return f" (did you mean {close[0]}?)" if close else ""


def _session_seed(seed: int, already: int) -> int:
    """The policy's seed for a session that starts with ``already`` episodes listed."""
    if already == 0:
        return seed
    return int(np.random.SeedSequence([seed, already]).generate_state(1)[0])


def collect(
    spec: FilterSpec | None,
    policy: str | None,
    episodes: int,
    dataset_id: str,
    root: str | Path | None = None,
    num_envs: int = 256,
    seed: int | None = None,
    resume: bool = False,
    spec_file: str | Path | None = None,
    progress: Callable[[CollectProgress], None] | None = None,
    compression_level: int | None = 1,
    tracking_uri: str | None = None,
) -> CollectResult:
    """Collect ``episodes`` episodes of ``policy`` on ``spec`` into dataset ``dataset_id``.

    ``spec`` and ``policy`` may be ``None`` with ``resume=True`` (the stored ones are used); given,
    they must match the stored ones, as must ``seed``. A ``policy`` that names an MLflow run is
    looked up in ``tracking_uri`` (default: :func:`cftool.tracking.resolve_tracking_uri`).
    Raises :class:`CollectError` (``usage=True`` for argument errors),
    :class:`~cftool.data.DatasetError` for a dataset that exists (without
    ``resume``), is foreign or is corrupt, and ``OSError`` when the disk refuses the data — in
    every case the episodes already listed stay intact.
    """
    from cftool import __version__
    from cftool.agents.base import POLICY_NAMES, make_policy
    from cftool.evaluation import run_episodes, training_seeds

    parse_dataset_id(dataset_id)  # DatasetIdError: a usage error
    if episodes < 1:
        raise CollectError("--episodes must be at least 1", usage=True)
    if num_envs < 1:
        raise CollectError("--num-envs must be at least 1", usage=True)
    path = data_dir(dataset_id, root)
    exists = dataset_exists(path)
    if exists and not resume:
        try:
            listed = f" ({read_metadata(path)['total_episodes']} episodes)"
        except DatasetError:
            listed = ""
        raise DatasetExistsError(
            f"dataset {dataset_id} already exists at {path}{listed}; "
            "add --resume to continue it, or choose another --dataset-id"
        )

    stored: dict[str, Any] | None = None
    if exists:
        metadata = read_metadata(path)
        stored = metadata.get("cftool")
        if not isinstance(stored, dict) or "spec" not in stored or "policy" not in stored:
            raise DatasetError(
                f"{path / METADATA_FILE}: not written by cftool collect (no 'cftool' block); cannot resume it"
            )
        stored_spec = spec_from_metadata(metadata)
        if spec is None:
            spec = stored_spec
        elif spec.model_dump(mode="json") != stored_spec.model_dump(mode="json"):
            raise CollectError(
                f"dataset {dataset_id} was collected on filter {stored_spec.name!r} with a different spec; "
                "resume with the same --filter/--spec (or leave both out)",
                usage=True,
            )
        if policy is None:
            policy = stored["policy"]
        elif policy != stored["policy"]:
            raise CollectError(
                f"dataset {dataset_id} was collected with --policy {stored['policy']}, not {policy}", usage=True
            )
        if seed is None:
            seed = int(stored.get("seed", 0))
        elif seed != int(stored.get("seed", 0)):
            raise CollectError(
                f"dataset {dataset_id} was collected with --seed {stored.get('seed', 0)}, not {seed}", usage=True
            )
    if resume and not exists and spec is None:
        raise CollectError(
            f"no dataset {dataset_id} to resume at {path}{_close_ids(dataset_id, root)}; to start it, "
            "give --filter (or --spec) and --policy",
            usage=True,
        )
    if spec is None:
        raise CollectError("give --filter or --spec", usage=True)
    if policy is None:
        raise CollectError("give --policy (random, zero, oracle, tuned-angles or a trained agent)", usage=True)
    seed = 0 if seed is None else int(seed)
    try:
        all_seeds = [int(s) for s in training_seeds(seed, episodes)]
    except ValueError as exc:
        raise CollectError(str(exc), usage=True) from None

    # Open (or create) the dataset; nothing is modified before this point.
    if exists:
        writer = DatasetWriter.resume(path, compression_level=compression_level)
    else:
        writer = None
    present = set(s for s in (writer.seeds if writer else []) if s is not None)
    already = writer.total_episodes if writer else 0
    todo = [s for s in all_seeds if s not in present]
    try:
        if policy in POLICY_NAMES:
            policy_obj = make_policy(policy, spec, seed=_session_seed(seed, already))
        else:  # a trained agent: a checkpoint file or folder, or an MLflow run id or name
            from cftool.loading import TargetError, load_agent

            try:
                policy_obj = load_agent(policy, spec, tracking_uri)
            except TargetError as exc:
                raise ValueError(
                    f"unknown policy {policy!r}: not a baseline ({', '.join(POLICY_NAMES)}), nor a trained agent: {exc}"
                ) from None
    except (ValueError, KeyError, FileNotFoundError) as exc:
        if writer:
            writer.abort()
        raise CollectError(str(exc).strip("'\""), usage=True) from None
    except Exception:
        if writer:
            writer.abort()
        raise

    session = {
        "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "episodes_before": already,
        "policy_seed": _session_seed(seed, already),
        "num_envs": num_envs,
        "cftool_version": __version__,
    }
    if writer is None:
        from cftool.envs.single import make_spaces

        obs_space, act_space = make_spaces(spec)
        block = {
            "format_version": 1,
            "cftool_version": __version__,
            "filter": spec.name,
            "spec": spec.model_dump(mode="json"),
            "spec_file": None if spec_file is None else str(Path(spec_file).resolve()),
            "policy": policy,
            "seed": seed,
            "seed_scheme": SEED_SCHEME,
            "episodes_requested": episodes,
            "masks": [m.label for m in spec.masks],
            "sessions": [session],
        }
        writer = DatasetWriter.create(
            path,
            dataset_id=dataset_id,
            observation_space=obs_space,
            action_space=act_space,
            algorithm_name=policy,
            author=author(),
            description=(
                f"cftool collect: {policy} policy on the {spec.name} cavity filter ({spec.description})"
            ).strip(),
            env_spec=env_spec_json(spec, Path(spec_file) if spec_file is not None else None),
            extra={"cftool": block},
            compression_level=compression_level,
        )
    else:
        block = dict(writer.metadata["cftool"])
        block["episodes_requested"] = max(int(block.get("episodes_requested", 0)), episodes)
        block["sessions"] = [*block.get("sessions", []), session]
        writer.update_metadata({"cftool": block})

    result = CollectResult(
        dataset_id=dataset_id,
        path=path,
        total_episodes=writer.total_episodes,
        total_steps=writer.total_steps,
        new_episodes=0,
        new_steps=0,
        successes=0,
        elapsed_s=0.0,
        resumed=exists,
        discarded=writer.discarded,
    )
    if already >= episodes or not todo:
        result.notes.append(f"the dataset already holds {already} episodes (≥ {episodes}); nothing to collect")
        writer.close()
        return result

    attrs = {"filter": spec.name, "policy": policy}
    t0 = time.perf_counter()
    state = CollectProgress(done=0, total=len(todo), steps=0, successes=0, elapsed_s=0.0, already=already)

    def on_episode(record) -> None:
        writer.append_episode(record, attrs)

    def on_summary(summary) -> None:
        state.done += 1
        state.steps += int(summary.length)
        state.successes += int(summary.success)
        state.elapsed_s = time.perf_counter() - t0
        if progress is not None:
            progress(state)

    steps_before = writer.total_steps
    if resume and not exists:
        result.notes.append(f"no dataset {dataset_id} yet: started a new one")
    if progress is not None:
        progress(state)
    try:
        run_episodes(policy_obj, spec, todo, num_envs=num_envs, record=True, on_episode=on_episode, progress=on_summary)
        writer.close()
    except BaseException:
        writer.abort()  # queued, unwritten episodes are dropped; the listed ones are flushed
        raise
    result.total_episodes = writer.total_episodes
    result.total_steps = writer.total_steps
    result.new_episodes = writer.total_episodes - already
    result.new_steps = writer.total_steps - steps_before
    result.successes = state.successes
    result.elapsed_s = time.perf_counter() - t0
    return result
