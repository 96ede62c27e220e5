"""SAC's run configuration: SB3's own hyperparameters plus the shared run schedule."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from cftool.runconfig import RunConfig

#: Per-filter defaults that fit the paper (SAC: 99.93 % on 6p2z at 100k steps, 98.95 % on 8p4z at 1M).
DEFAULT_STEPS = {"6p2z": 100_000, "8p4z": 1_000_000}
DEFAULT_EVAL_EVERY = {"6p2z": 5_000, "8p4z": 25_000}
DEFAULT_EVAL_N = 500
#: For filters without a per-filter default (user spec files).
FALLBACK_STEPS = 100_000
#: The ``variant`` tag of every SAC run (SB3's defaults).
VARIANT = "sb3-default"
#: ``compute_dtype`` values (the same names as :data:`cftool.agents.sac.fast.COMPUTE_DTYPES`, which imports torch).
COMPUTE_DTYPES = ("float32", "bfloat16")


@dataclass
class SACHyperparams:
    """stable-baselines3 SAC's constructor arguments, at SB3's defaults (a test checks they match
    the installed SB3). ``net_arch=None`` is SB3's default network (two layers of 256 units)."""

    learning_rate: float = 3e-4
    buffer_size: int = 1_000_000
    learning_starts: int = 100
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.99
    train_freq: int = 1
    gradient_steps: int = 1
    ent_coef: str | float = "auto"
    target_update_interval: int = 1
    target_entropy: str | float = "auto"
    use_sde: bool = False
    sde_sample_freq: int = -1
    use_sde_at_warmup: bool = False
    net_arch: tuple[int, ...] | None = None

    def sb3_kwargs(self) -> dict[str, Any]:
        kwargs = dataclasses.asdict(self)
        net_arch = kwargs.pop("net_arch")
        if net_arch is not None:
            kwargs["policy_kwargs"] = {"net_arch": list(net_arch)}
        return kwargs


@dataclass
class SACConfig(RunConfig):
    """One SAC training run (logged as the run's params; ``config.json`` rebuilds it on resume)."""

    eval_n: int = DEFAULT_EVAL_N
    log_every: int = 1000  # training losses, episode statistics and steps/s
    sac: SACHyperparams = field(default_factory=SACHyperparams)
    #: The hidden layers' products in the training step: "float32" (SB3's arithmetic) or "bfloat16"
    #: (about 2.5x the update speed on a CPU with native bfloat16; its own variant, ``sb3-default-bf16``).
    compute_dtype: str = "float32"

    def validate(self) -> None:
        super().validate()
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', not {self.compute_dtype!r}")


def default_config(filter_name: str, **overrides: Any) -> SACConfig:
    """The paper-sized defaults for a filter (6p2z: 100k steps, eval every 5k; 8p4z: 1M, 25k)."""
    steps = overrides.pop("total_steps", None) or DEFAULT_STEPS.get(filter_name, FALLBACK_STEPS)
    eval_every = overrides.pop("eval_every", None) or DEFAULT_EVAL_EVERY.get(filter_name, max(1, steps // 20))
    sac = overrides.pop("sac", None) or SACHyperparams()
    return SACConfig(filter=filter_name, total_steps=steps, eval_every=eval_every, sac=sac, **overrides)


def parse_net_arch(text: str | None) -> tuple[int, ...] | None:
    """``"64,64"`` → ``(64, 64)``; None stays None (SB3's default network)."""
    if text is None:
        return None
    try:
        sizes = tuple(int(part) for part in text.replace(" ", "").split(",") if part)
    except ValueError:
        sizes = ()
    if not sizes or any(n < 1 for n in sizes):
        raise ValueError(f"--net-arch {text!r}: give positive layer sizes separated by commas, e.g. 64,64")
    return sizes


def config_from_options(
    filter_name: str,
    steps: int | None = None,
    spec_file: str | None = None,
    seed: int | None = None,
    num_envs: int | None = None,
    eval_every: int | None = None,
    eval_n: int | None = None,
    net_arch: str | None = None,
    learning_starts: int | None = None,
    buffer_size: int | None = None,
    **overrides: Any,
) -> SACConfig:
    """The config of ``cftool train-sac``: options left out (None) take the defaults; ``overrides``
    are further RunConfig fields (``milestone_every``, ``threads``, …)."""
    hyper = SACHyperparams(net_arch=parse_net_arch(net_arch))
    if learning_starts is not None:
        hyper.learning_starts = learning_starts
    if buffer_size is not None:
        hyper.buffer_size = buffer_size
    given = {"spec_file": spec_file, "sac": hyper}
    for name, value in (("seed", seed), ("num_envs", num_envs), ("eval_n", eval_n), *overrides.items()):
        if value is not None:
            given[name] = value
    config = default_config(filter_name, total_steps=steps, eval_every=eval_every, **given)
    config.validate()
    return config
