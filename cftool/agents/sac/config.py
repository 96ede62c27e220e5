"""SAC's run configuration: SB3's own hyperparameters plus the shared run schedule."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Annotated, Any

from cftool.config import at_least, one_of
from cftool.runconfig import RunConfig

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

    config_file = "sac"  # cftool/configs/sac.yaml: the values of new runs (not a field)

    eval_n: Annotated[int, at_least(1)] = 500
    log_every: int = 1000  # training losses, episode statistics and steps/s
    sac: SACHyperparams = field(default_factory=SACHyperparams)
    #: The hidden layers' products in the training step: "float32" (SB3's arithmetic) or "bfloat16"
    #: (about 2.5x the update speed on a CPU with native bfloat16; its own variant, ``sb3-default-bf16``).
    compute_dtype: Annotated[str, one_of(*COMPUTE_DTYPES)] = "float32"


def default_config(filter_name: Any, **overrides: Any) -> SACConfig:
    """The default run for a filter (a built-in name, a spec file or a FilterSpec), as ``cftool
    train-sac`` resolves it (:func:`cftool.configs.resolve`); ``overrides`` are fields (None: not
    given), ``sac=SACHyperparams(...)`` is taken as it is."""
    from cftool.configs import resolve

    hyper = overrides.pop("sac", None)
    config = resolve(SACConfig, filter_name, options=overrides, validate=False)  # None: the default
    if hyper is not None:
        config.sac = hyper
    return config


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
    filter_name: Any,
    steps: int | None = None,
    net_arch: str | None = None,
    learning_starts: int | None = None,
    buffer_size: int | None = None,
    presets: tuple[str, ...] = (),
    **fields: Any,
) -> SACConfig:
    """The config of ``cftool train-sac`` with these options (None: not given; ``fields`` are further
    config fields such as ``seed``, ``eval_every``, ``milestone_every``), validated."""
    from cftool.configs import resolve

    options = {
        "total_steps": steps,
        "sac.net_arch": parse_net_arch(net_arch),
        "sac.learning_starts": learning_starts,
        "sac.buffer_size": buffer_size,
        **fields,
    }
    return resolve(SACConfig, filter_name, presets=presets, options=options)
