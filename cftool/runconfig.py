"""The fields every training run has, whatever the agent (a dataclass base; configs are data)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from cftool.config import at_least, check_config, rule

#: The most environment steps a run may have: beyond it a run would not end in any machine's lifetime
#: (``--steps`` is checked against it before anything runs).
MAX_TOTAL_STEPS = 10**9
#: Checkpoints a run keeps besides its milestones (the newest ones). Measured on default-size agents
#: after an update: SAC 12.3 MB (6p2z) and 14.2 MB (8p4z) a checkpoint, Dreamer 23.3 and 23.0 MB. 40
#: keeps every checkpoint of the default runs (SAC 8p4z has the most: 40) and at most 40 × 14.2 MB =
#: 0.57 GB of a SAC 8p4z run however often it checkpoints (Dreamer: 0.93 GB plus its milestones). The
#: replay chunks are not checkpoints: the newest checkpoint needs them all (SAC: 7.8 kB an 8p4z step).
DEFAULT_KEEP_CHECKPOINTS = 40
_at_most_steps = rule(
    lambda v: v <= MAX_TOTAL_STEPS,
    lambda v: f"total_steps (--steps) {v:,d} is over the limit of {MAX_TOTAL_STEPS:,d} env steps",
)

#: Fields that say how a run is evaluated, logged or computed, not what is trained: ``--set`` on them
#: needs no variant name of its own, and ``--threads`` may change on ``--resume``.
RUN_ONLY_FIELDS = frozenset(
    {
        "total_steps",
        "eval_every",
        "eval_n",
        "eval_seed",
        "eval_num_envs",
        "milestone_every",
        "milestone_n",
        "checkpoint_every",
        "keep_checkpoints",
        "log_every",
        "threads",
        "seed",
        "variant_suffix",
        "presets",  # what the presets set is in the other fields
    }
)


@dataclass
class RunConfig:
    """One training run's schedule and seeds; agents subclass it with their own fields.

    ``step`` everywhere is environment steps (K sub-environments count K per vector step).
    """

    filter: str
    total_steps: Annotated[int, at_least(1), _at_most_steps]
    eval_every: Annotated[int, at_least(1)]  # evaluate (and checkpoint, unless checkpoint_every) every E env steps
    spec_file: str | None = None
    seed: int = 0  # networks, exploration and the training filters (cftool.evaluation.training_seeds)
    num_envs: Annotated[int, at_least(1)] = 1
    eval_n: Annotated[int, at_least(1)] = 250
    eval_seed: int = 0  # the same evaluation filters for every run and agent
    eval_num_envs: Annotated[int, at_least(1)] = 256
    # evaluate on max(eval_n, milestone_n) filters at these multiples and at the end
    milestone_every: Annotated[int | None, at_least(1)] = None
    milestone_n: Annotated[int, at_least(1)] = 1000
    checkpoint_every: Annotated[int | None, at_least(1)] = None  # None: at every evaluation
    # the newest K (0: all) and the milestones stay
    keep_checkpoints: Annotated[int, at_least(0, " (0 keeps every checkpoint)")] = DEFAULT_KEEP_CHECKPOINTS
    log_every: Annotated[int, at_least(1)] = 1000  # training metrics and throughput
    threads: Annotated[int | None, at_least(1)] = None  # torch threads (None: cftool.training.auto_threads)
    variant_suffix: str | None = None  # appended to the variant tag and run name, for ablations
    presets: tuple[str, ...] = ()  # the named presets of the config file the run was resolved with (cftool.configs)

    @property
    def checkpoint_interval(self) -> int:
        return self.checkpoint_every or self.eval_every

    @property
    def final_eval_n(self) -> int:
        """Filters of the evaluation at the end of a run: a milestone's when milestones are on."""
        return max(self.eval_n, self.milestone_n) if self.milestone_every else self.eval_n

    def validate(self) -> None:
        """Raise ValueError (one line) for a setting no run can have (the annotated bounds, the seed range)."""
        from cftool.evaluation import training_seeds

        check_config(self)
        training_seeds(self.seed, self.num_envs)  # raises for seeds outside the training range
