"""The fields every training run has, whatever the agent (a dataclass base; configs are data)."""

from __future__ import annotations

from dataclasses import dataclass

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
        "log_every",
        "threads",
        "seed",
        "variant_suffix",
    }
)


@dataclass
class RunConfig:
    """One training run's schedule and seeds; agents subclass it with their own fields.

    ``step`` everywhere is environment steps (K sub-environments count K per vector step).
    """

    filter: str
    total_steps: int
    eval_every: int  # evaluate (and checkpoint, unless checkpoint_every) every E env steps
    spec_file: str | None = None
    seed: int = 0  # networks, exploration and the training filters (cftool.evaluation.training_seeds)
    num_envs: int = 1
    eval_n: int = 250
    eval_seed: int = 0  # the same evaluation filters for every run and agent
    eval_num_envs: int = 256
    milestone_every: int | None = None  # evaluate on max(eval_n, milestone_n) filters at these multiples and at the end
    milestone_n: int = 1000
    checkpoint_every: int | None = None  # None: at every evaluation
    log_every: int = 1000  # training metrics and throughput
    threads: int | None = None  # torch threads (None: cftool.training.auto_threads)
    variant_suffix: str | None = None  # appended to the variant tag and run name, for ablations

    @property
    def checkpoint_interval(self) -> int:
        return self.checkpoint_every or self.eval_every

    @property
    def final_eval_n(self) -> int:
        """Filters of the evaluation at the end of a run: a milestone's when milestones are on."""
        return max(self.eval_n, self.milestone_n) if self.milestone_every else self.eval_n

    def validate(self) -> None:
        """Raise ValueError (one line) for a setting no run can have."""
        from cftool.evaluation import training_seeds

        for name in ("total_steps", "eval_every", "eval_n", "num_envs", "eval_num_envs", "log_every", "milestone_n"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")
        for name in ("checkpoint_every", "milestone_every", "threads"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be at least 1")
        training_seeds(self.seed, self.num_envs)  # raises for seeds outside the training range
