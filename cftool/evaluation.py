"""The one evaluation engine every agent uses.

:func:`run_episodes` plays one episode per seed on the batched core; :func:`evaluate_policy` turns
that into a success rate with a 95 % Wilson interval, the mean return, the mean number of steps of
the successful episodes and the failures per mask. Episode ``j`` of an evaluation with seed ``s``
draws its filter from ``np.random.default_rng(evaluation_seeds(s, n)[j])`` — the same filter
``CavityFilterEnv.reset(seed=...)`` would draw — so results do not depend on ``num_envs`` and the
same seed gives the same evaluation filters for every agent.

Seed ranges: training environments are seeded below 2**31 (:func:`training_seeds`: training seed t
owns the 10 million seeds from t·10**7), evaluation episodes at 2**31 and above
(:func:`evaluation_seeds`: evaluation seed s owns the 10 million from 2**31 + s·10**7), so they never
overlap. Evaluation seed 0 draws the *test* filters results are reported on; every other evaluation
seed draws *validation* filters, for choosing settings (:func:`filter_set`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from cftool.data.episode import Episode
from cftool.envs.core import TuningCore
from cftool.spec import FilterSpec

_SEEDS_PER_RUN = 10_000_000
_EVAL_BASE = 2**31


def training_seeds(seed: int, n: int) -> np.ndarray:
    """``n`` environment seeds for training run ``seed`` (all below 2**31)."""
    if not 0 <= seed < _EVAL_BASE // _SEEDS_PER_RUN or n > _SEEDS_PER_RUN:
        raise ValueError(f"training seed must be in 0..{_EVAL_BASE // _SEEDS_PER_RUN - 1}")
    return seed * _SEEDS_PER_RUN + np.arange(n, dtype=np.int64)


def evaluation_seeds(seed: int, n: int) -> np.ndarray:
    """``n`` episode seeds of evaluation ``seed`` (all at or above 2**31, disjoint from training)."""
    if seed < 0 or n > _SEEDS_PER_RUN:
        raise ValueError("evaluation seed must be >= 0 and n <= 1e7")
    return _EVAL_BASE + seed * _SEEDS_PER_RUN + np.arange(n, dtype=np.int64)


#: The evaluation seed of the test filters; any other evaluation seed draws validation filters.
TEST_EVAL_SEED = 0


def filter_set(eval_seed: int) -> str:
    """``"test"`` for the evaluation seed of the test filters (0), ``"validation"`` for any other."""
    return "test" if int(eval_seed) == TEST_EVAL_SEED else "validation"


def filter_set_label(eval_seed: int) -> str:
    """``"test (eval seed 0)"``, ``"validation (eval seed 1)"``: which filters a number comes from."""
    return f"{filter_set(eval_seed)} (eval seed {int(eval_seed)})"


def successes_artifact(eval_seed: int, step: int) -> str:
    """Artifact path of the per-filter successes of an in-training evaluation at ``step`` env steps
    (a bool ``.npy`` of shape ``[n]``: entry j is the filter of ``evaluation_seeds(eval_seed, n)[j]``),
    which paired comparisons of two runs on the same filters read."""
    return f"evaluations/eval-seed-{int(eval_seed)}/step-{int(step)}.npy"


def is_evaluation_seed(seed: int) -> bool:
    """Whether an episode seed is one of the evaluation filters (never to be trained on)."""
    return int(seed) >= _EVAL_BASE


@dataclass
class EpisodeSummary:
    seed: int
    success: bool
    length: int  # steps taken
    episode_return: float
    final_violation_db: np.ndarray  # [n_masks] at the last step


class _EpisodeBuffers:
    """Per-slot trajectory arrays ``[k, horizon(+1), ...]`` filled a step at a time with one fancy
    index per field (measured on 8p4z collection: per-env Python lists and ``np.asarray`` at the
    end cost ~11 µs an env step, as much as the batched simulator itself)."""

    def __init__(self, k: int, horizon: int, obs_dim: int, n_screws: int, n_masks: int):
        self.length = np.zeros(k, dtype=int)
        self.obs = np.zeros((k, horizon + 1, obs_dim), np.float32)
        self.act = np.zeros((k, horizon, n_screws), np.float32)
        self.rew = np.zeros((k, horizon))
        self.term = np.zeros((k, horizon), bool)
        self.trunc = np.zeros((k, horizon), bool)
        self.succ = np.zeros((k, horizon), bool)
        self.viol = np.zeros((k, horizon, n_masks))

    def start(self, slots: np.ndarray, obs: np.ndarray) -> None:
        self.length[slots] = 0
        self.obs[slots, 0] = obs[slots]

    def add(self, slots: np.ndarray, obs, actions, reward, terminated, truncated, success, violation) -> None:
        t = self.length[slots]
        if len(slots) == len(self.length) and (t == t[0]).all():  # all in step: slices (0.20 ms vs 0.25, 256 8p4z)
            s = int(t[0])
            self.obs[:, s + 1] = obs
            self.act[:, s] = actions
            self.rew[:, s] = reward
            self.term[:, s] = terminated
            self.trunc[:, s] = truncated
            self.succ[:, s] = success
            self.viol[:, s] = violation
            self.length += 1
            return
        self.obs[slots, t + 1] = obs[slots]
        self.act[slots, t] = actions[slots]
        self.rew[slots, t] = reward[slots]
        self.term[slots, t] = terminated[slots]
        self.trunc[slots, t] = truncated[slots]
        self.succ[slots, t] = success[slots]
        self.viol[slots, t] = violation[slots]
        self.length[slots] = t + 1

    def record(self, i: int, seed: int) -> Episode:
        n = int(self.length[i])
        return Episode(
            observations=self.obs[i, : n + 1].copy(),
            actions=self.act[i, :n].copy(),
            rewards=self.rew[i, :n].copy(),
            terminations=self.term[i, :n].copy(),
            truncations=self.trunc[i, :n].copy(),
            infos={"success": self.succ[i, :n].copy(), "violation_db": self.viol[i, :n].copy()},
            seed=int(seed),
        )


def run_episodes(
    policy,
    spec: FilterSpec,
    seeds: Sequence[int],
    num_envs: int = 256,
    record: bool = False,
    on_episode: Callable[[Episode], None] | None = None,
    progress: Callable[[EpisodeSummary], None] | None = None,
    deterministic: bool = True,
) -> list[EpisodeSummary]:
    """Play one episode per seed with ``policy`` on ``min(num_envs, len(seeds))`` batched filters.

    Returns the summaries in seed order; ``on_episode`` (recorded trajectories) and ``progress``
    are called as episodes finish.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        return []
    k = max(1, min(num_envs, len(seeds)))
    core = TuningCore(spec, num_envs=k)
    uses_true_state = getattr(policy, "uses_true_state", False)
    summaries: list[EpisodeSummary | None] = [None] * len(seeds)
    next_episode = 0
    slot_episode = np.full(k, -1)
    returns = np.zeros(k)
    buffers = _EpisodeBuffers(k, spec.episode.horizon, spec.obs_dim, spec.n_screws, len(spec.masks)) if record else None

    def start(slots: np.ndarray):
        nonlocal next_episode
        assigned = []
        for i in slots:
            if next_episode >= len(seeds):
                slot_episode[i] = -1
                continue
            core.seed(i, seeds[next_episode])
            slot_episode[i] = next_episode
            next_episode += 1
            assigned.append(i)
        return np.asarray(assigned, dtype=int)

    slots = start(np.arange(k))
    obs, report = core.reset()
    returns[:] = 0.0
    if record:
        buffers.start(slots, obs)
    episode_start = np.ones(k, dtype=bool)
    state: Any = None
    while (slot_episode >= 0).any():
        if uses_true_state:
            policy.observe_true_state(core.batch_info(report))
        actions, state = policy.predict(obs, state, episode_start, deterministic)
        actions = np.clip(np.asarray(actions, dtype=np.float32).reshape(k, spec.n_screws), -1.0, 1.0)
        result = core.step(actions)
        report = result.report
        returns += result.reward
        done = result.terminated | result.truncated
        obs = result.obs
        active = slot_episode >= 0
        if record:
            buffers.add(
                np.flatnonzero(active),
                obs,
                actions,
                result.reward,
                result.terminated,
                result.truncated,
                report.tuned,
                report.violation_db,
            )
        finished = np.flatnonzero(done & active)
        for i in finished:
            j = int(slot_episode[i])
            summary = EpisodeSummary(
                seeds[j],
                bool(result.terminated[i]),
                int(core.steps[i]),
                float(returns[i]),
                report.violation_db[i].copy(),
            )
            summaries[j] = summary
            if record and on_episode is not None:
                on_episode(buffers.record(i, seeds[j]))
            if progress is not None:
                progress(summary)
        episode_start = np.zeros(k, dtype=bool)
        new_slots = start(finished)  # finished slots take the next seed, or go idle when none is left
        # Only slots with a new seed reset. Idle slots keep stepping their last filter, ignored, and are
        # never reset: a reset would make a stateful policy (the extraction tuner) start afresh for
        # nothing — measured: 8p4z with extraction took 31 min for 200 filters, dominated by idle slots.
        restart = np.asarray(new_slots, dtype=int)
        if restart.size:
            new_obs, new_report = core.reset(restart)
            obs = obs.copy()
            obs[restart] = new_obs
            report = _merge_report(report, new_report, restart)
            returns[restart] = 0.0
            episode_start[restart] = True
            if record:
                buffers.start(restart, obs)
    return [s for s in summaries if s is not None]


def _merge_report(report, new_report, rows):
    from cftool.sim.masks import MaskReport

    fields = {}
    for name in ("worst_db", "margin_db", "violation_db", "passed"):
        value = getattr(report, name).copy()
        value[rows] = getattr(new_report, name)
        fields[name] = value
    return MaskReport(**fields)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (scipy's implementation)."""
    if n == 0:
        return 0.0, 1.0
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


@dataclass
class EvaluationResult:
    """Success statistics of one evaluation (per-episode arrays in seed order)."""

    n: int
    successes: int
    success_rate: float
    ci_low: float
    ci_high: float
    mean_return: float
    mean_steps: float  # over successful episodes (nan if none)
    failures_per_mask: dict[str, int]
    returns: np.ndarray = field(repr=False)
    lengths: np.ndarray = field(repr=False)
    success: np.ndarray = field(repr=False)
    seed: int = 0

    def metrics(self, prefix: str = "eval/") -> dict[str, float]:
        """The numbers tracked during training, keyed as ``eval/success_rate`` etc."""
        return {
            f"{prefix}success_rate": self.success_rate,
            f"{prefix}success_ci_low": self.ci_low,
            f"{prefix}success_ci_high": self.ci_high,
            f"{prefix}mean_return": self.mean_return,
            f"{prefix}mean_steps": self.mean_steps,
        }

    def to_dict(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "ci_low": self.ci_low,
            "ci_high": self.ci_high,
            "mean_return": self.mean_return,
            "mean_steps": self.mean_steps,
            "failures_per_mask": dict(self.failures_per_mask),
            "seed": self.seed,
        }


def summarise(spec: FilterSpec, summaries: list[EpisodeSummary], seed: int = 0) -> EvaluationResult:
    n = len(summaries)
    success = np.array([s.success for s in summaries], dtype=bool)
    returns = np.array([s.episode_return for s in summaries], dtype=float)
    lengths = np.array([s.length for s in summaries], dtype=int)
    k = int(success.sum())
    low, high = wilson_interval(k, n)
    labels = [m.label for m in spec.masks]
    failures = {label: 0 for label in labels}
    for s in summaries:
        if not s.success:
            for label, v in zip(labels, s.final_violation_db):
                failures[label] += int(v > 0)
    return EvaluationResult(
        n=n,
        successes=k,
        success_rate=k / n if n else float("nan"),
        ci_low=low,
        ci_high=high,
        mean_return=float(returns.mean()) if n else float("nan"),
        mean_steps=float(lengths[success].mean()) if k else float("nan"),
        failures_per_mask=failures,
        returns=returns,
        lengths=lengths,
        success=success,
        seed=seed,
    )


def evaluate_policy(
    policy,
    spec: FilterSpec,
    n: int = 1000,
    seed: int = 0,
    num_envs: int = 256,
    progress: Callable[[EpisodeSummary], None] | None = None,
    record: bool = False,
    on_episode: Callable[[Episode], None] | None = None,
) -> EvaluationResult:
    """Success rate (95 % Wilson interval) of ``policy`` on ``n`` i.i.d. detuned evaluation filters."""
    summaries = run_episodes(
        policy,
        spec,
        evaluation_seeds(seed, n),
        num_envs=num_envs,
        record=record,
        on_episode=on_episode,
        progress=progress,
    )
    return summarise(spec, summaries, seed=seed)
