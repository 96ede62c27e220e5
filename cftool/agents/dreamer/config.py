"""The Dreamer run configuration: :class:`DreamerConfig` with its world-model and behaviour section
:class:`ModelConfig`, logged whole as the run's MLflow params and stored as ``config.json``.

The values of new runs come from ``cftool/configs/dreamer.yaml`` (:func:`cftool.configs.resolve`;
why each value: docs/dreamer-6p2z.md). The field defaults here are what a ``config.json`` that
predates a field means (DreamerV2's public settings and the paper's changes), so old runs load and
resume as they trained. Bounds are annotations and cross-field rules pydantic validators
(:func:`cftool.config.check_config`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

from pydantic import AfterValidator, model_validator

from cftool.config import at_least, in_unit_interval, non_negative, one_of, positive
from cftool.runconfig import RunConfig

_DTYPES = one_of("float32", "bfloat16")
_SOURCES = one_of(
    "head",
    "masks",
    "margins",
    note=" (the reward head, the decoded observation's masks, or a head of the mask points' excesses)",
)


@dataclass
class ModelConfig:
    """World model and behaviour networks and their optimisation. The config file's ``experimental``
    block holds the knobs no preset uses (``discrete``, ``unimix``, ``symlog_obs``, ``reward_log_scale``,
    ``termination_head``, ``weight_decay``, ``actor_grad = "reinforce"``, ``actor_entropy``,
    ``slow_target_fraction``; DreamerConfig's ``expl_noise``, ``collect_mode_fraction``), off there."""

    # world model
    units: int = 256  # encoder / decoder / heads hidden width
    encoder_layers: int = 3
    decoder_layers: int = 3
    head_layers: int = 2  # reward / termination heads
    deter: int = 200  # GRU state
    rssm_hidden: int = 200
    stoch: int = 32  # latent variables
    discrete: int = 0  # classes per latent; 0 = Gaussian latents of size ``stoch`` (docs/dreamer-6p2z.md)
    unimix: float = 0.01  # uniform mix of the discrete latents' probabilities
    gaussian_min_std: float = 0.1
    layer_norm: bool = True
    # the hidden layers' products of every network, the fused recurrent loops' included: "float32" or
    # "bfloat16" (DreamerV3's compute dtype; parameters, LayerNorms, output layers and losses stay float32)
    compute_dtype: Annotated[str, _DTYPES] = "float32"
    # "fused" (agents/dreamer/accel, where accel.supports) or "reference" (autograd): the same maths
    backend: Annotated[str, one_of("reference", "fused")] = "fused"
    # "learned" or a fixed σ (1.0: original Dreamer)
    decoder_std: Annotated[str | float, AfterValidator(lambda v: parse_decoder_std(v))] = "learned"
    decoder_min_std: Annotated[float, positive()] = 1e-3
    decoder_max_std: float = 1.0
    decoder_init_std: float = 0.3
    decoder_beta: float = 0.5  # β-NLL weight stop_grad(σ^{2β}) per dimension (0: the plain NLL); see networks.py
    decoder_std_detach: bool = True  # the σ head reads detached decoder features (σ does not steer them)
    symlog_obs: bool = False  # symlog on encoder inputs (the observation lies in [-1, 1] already)
    reward_symlog: bool = True  # reward head regresses symlog(r) (the +100 bonus vs −1…−30 steps)
    reward_loss_scale: float = 1.0
    # k > 0: learn and maximise symlog(k·r), the log-domain reward (RewardHead)
    reward_log_scale: Annotated[float, non_negative(" (0: the reward itself)")] = 0.0
    # imagined rewards: "head" (the reward head), "margins" or "masks" (read through the filter's masks, mask_reward.py)
    reward_source: Annotated[str, _SOURCES] = "head"
    # weight of the mask-point excess head's loss (reward_source "margins")
    excess_loss_scale: Annotated[float, non_negative()] = 1.0
    # excess targets stop at −floor dB: points far inside their masks need no precision
    excess_floor_db: Annotated[float, positive()] = 3.0
    # imagination reads the masks this many dB tighter ("margins" / "masks"): the bonus and the tuned reading need
    # every predicted excess ≤ −margin, so a model error below the margin cannot grant them (the env's masks unchanged)
    mask_margin_db: Annotated[float, non_negative(" (dB the imagined masks are tighter than the spec's)")] = 0.0
    # an imagined state read as tuned ends its rollout, as the env ends the episode (WorldModel.tuned: the
    # masks' reading of the margins / decoded observation, or the reward head above half the success bonus)
    success_terminates: bool = False
    termination_head: bool = False  # the paper drops it: terminal states are goals
    kl_balance: Annotated[float, in_unit_interval()] = 0.8
    kl_free: float = 1.0
    kl_scale: float = 1.0
    model_lr: float = 6e-4  # DreamerV1's; 3e-4 (V2) learned the decoder mean ~1.5x slower in 300 updates
    model_eps: float = 1e-5
    model_clip: float = 100.0
    weight_decay: float = 0.0
    # behaviour
    actor_layers: int = 2
    critic_layers: int = 2
    actor_units: int = 256
    actor_lr: float = 3e-4  # DreamerV2: 8e-5, measured slower on 6p2z (docs/dreamer-6p2z.md)
    critic_lr: float = 3e-4
    ac_eps: float = 1e-5
    ac_clip: float = 100.0
    # "dynamics" (backprop through the model) or "reinforce"
    actor_grad: Annotated[str, one_of("dynamics", "reinforce")] = "dynamics"
    actor_entropy: float = 3e-3  # used only with actor_target_entropy = None (DreamerV2: 1e-4)
    actor_target_entropy: float | None = -1.0  # per action dim: SAC's automatic α (None: the fixed actor_entropy)
    actor_alpha_init: Annotated[float, positive()] = 1.0
    # α's Adam lr: SAC's schedule (1.5e-3 here) let α fall too fast (docs/dreamer-6p2z.md)
    alpha_lr: Annotated[float, positive()] = 5e-4
    # control cost c·‖a‖² per imagined step, in reward units (behavior.py)
    actor_action_cost: Annotated[float, non_negative()] = 0.01
    # penalty on pre-tanh means beyond actor_mean_bound (behavior.mean_penalty)
    actor_mean_reg: Annotated[float, non_negative()] = 1.0
    actor_mean_bound: Annotated[float, positive()] = 1.5  # tanh(1.5) = 0.905: full-size turns stay reachable
    actor_init_std: float = 1.0  # pre-tanh std at initialisation
    actor_min_std: float = 0.05
    actor_max_std: float = 2.0
    critic_symlog: bool = True  # critic regresses symlog(λ-return)
    slow_target_every: int = 100
    slow_target_fraction: float = 1.0
    horizon: int = 12
    discount: float = 0.9  # DreamerV2: 0.99 (docs/dreamer-6p2z.md)
    lambda_: float = 0.95
    imag_starts: int | None = 128  # posterior states the imagination starts from (None: all B·L)

    @model_validator(mode="after")
    def _consistent(self):
        """Cross-field rules (one sentence each, naming the fields)."""
        if not self.decoder_min_std < self.decoder_max_std:
            raise ValueError("need 0 < decoder_min_std < decoder_max_std")
        if not self.decoder_min_std < self.decoder_init_std < self.decoder_max_std:
            raise ValueError("decoder_init_std must lie strictly between decoder_min_std and decoder_max_std")
        if self.reward_source != "head" and self.reward_log_scale > 0:
            raise ValueError(
                f"reward_log_scale applies to the reward head (reward_source 'head'), not to {self.reward_source!r}"
            )
        if self.mask_margin_db > 0 and self.reward_source == "head":
            raise ValueError(
                "mask_margin_db applies to rewards read through the masks (reward_source 'margins' / 'masks')"
            )
        if self.reward_source == "margins" and not self.mask_margin_db < self.excess_floor_db:
            raise ValueError(
                f"mask_margin_db {self.mask_margin_db:g} must be below excess_floor_db {self.excess_floor_db:g}:"
                " the excess head never predicts a point further inside its mask than the floor"
            )
        return self

    @property
    def needs_masks(self) -> bool:
        """Whether the world model needs the filter's masks (:class:`~.mask_reward.MaskReward`): to read
        rewards through them, or the success bonus that says when a reward-head state is tuned."""
        return self.reward_source != "head" or self.success_terminates


@dataclass
class DreamerConfig(RunConfig):
    """One Dreamer training run (``config.json`` of the run rebuilds it on ``--resume``); the run
    schedule fields (steps, evaluation, milestones, seed, threads) are :class:`RunConfig`'s."""

    config_file = "dreamer"  # cftool/configs/dreamer.yaml: the values of new runs (not a field)

    prefill: Annotated[int, non_negative()] = 1000  # random-policy env steps before the first update
    pretrain: Annotated[int, non_negative()] = 100  # updates right after the prefill
    train_every: Annotated[int, at_least(1)] = 5  # env steps per update (used when train_ratio is None)
    # replayed env steps per env step, DreamerV3's meaning (None: from train_every)
    train_ratio: Annotated[float | None, positive(" (replayed env steps per env step)")] = None
    batch_size: Annotated[int, at_least(1)] = 16
    batch_length: Annotated[int, at_least(1)] = 32
    expl_noise: float = 0.0  # extra Gaussian noise on the collected actions
    # share of collected episodes that act with the policy's mode (no sampling)
    collect_mode_fraction: Annotated[float, in_unit_interval()] = 0.0
    # deterministic acting (evaluation): the best of this many candidate actions by one imagined step of the world
    # model (the actor's mode and tanh(μ + plan_noise·σ·ε) draws; ActorCritic.plan); 1: the actor's mode alone
    plan_candidates: Annotated[int, at_least(1, " (1: the actor's mode)")] = 1
    # the candidates' spread around the actor's mean, in units of its pre-tanh σ
    plan_noise: Annotated[float, positive(" (the plan_candidates' spread)")] = 0.3
    # with two or more torch threads, each update's actor-critic half runs on a second thread beside the
    # next update's world-model half, one torch thread each (DreamerAgent.update): the same updates in the
    # same order, the collecting policy one actor update behind; 1.7x faster than two threads sequentially
    overlap_updates: bool = True
    log_every: int = 500  # training losses and throughput
    dataset: str | None = None  # warm-start the replay from this HDF5 (Minari layout) dataset id
    dataset_root: str | None = None
    model: ModelConfig = field(default_factory=ModelConfig)

    @property
    def replay_ratio(self) -> float:
        """Replayed env steps per env step: ``train_ratio``, else batch_size·batch_length / train_every."""
        if self.train_ratio is not None:
            return float(self.train_ratio)
        return self.batch_size * self.batch_length / self.train_every

    @property
    def variant(self) -> str:
        std = self.model.decoder_std
        base = "learned" if std == "learned" else f"fixed{float(std):g}"
        return f"{base}-{self.variant_suffix}" if self.variant_suffix else base

    def validate(self) -> None:
        self.model.decoder_std = parse_decoder_std(self.model.decoder_std)
        super().validate()  # the annotated bounds and the rules (check_config)


def parse_decoder_std(value: Any) -> str | float:
    """``"learned"`` or a positive float (``"1.0"``, ``0.01``)."""
    if isinstance(value, str):
        if value.strip().lower() == "learned":
            return "learned"
        try:
            value = float(value)
        except ValueError:
            raise ValueError(
                f"--decoder-std {value!r}: give 'learned' or a positive number such as 1.0 or 0.01"
            ) from None
    value = float(value)
    if not value > 0:
        raise ValueError(f"--decoder-std {value:g}: a fixed σ must be positive")
    return value


def _with(config: DreamerConfig, overrides: dict[str, Any]) -> DreamerConfig:
    """``config`` with keyword overrides set (None included; ModelConfig's field names go to ``model``)."""
    from cftool.config import set_field

    model_fields = set(ModelConfig.__dataclass_fields__)
    for key, value in overrides.items():
        set_field(config, f"model.{key}" if key in model_fields else key, value, where="keyword")
    return config


def default_config(filter_name: Any, **overrides: Any) -> DreamerConfig:
    """The default run for a filter (a built-in name, a spec file or a FilterSpec), as ``cftool
    train-dreamer`` resolves it (:func:`cftool.configs.resolve`); ``overrides`` are fields
    (``total_steps`` / ``eval_every`` None: the default), ``model=ModelConfig(...)`` is taken as it is."""
    from cftool.configs import resolve

    model = overrides.pop("model", None)
    for key in ("total_steps", "eval_every"):
        if overrides.get(key, 0) is None:
            del overrides[key]
    config = _with(resolve(DreamerConfig, filter_name, validate=False), overrides)
    if model is not None:
        config.model = model
    return config


def tiny_config(filter_name: Any = "6p2z", **overrides: Any) -> DreamerConfig:
    """The ``tiny`` preset: the paper's Dreamer small enough for tests (a few milliseconds per update)."""
    from cftool.configs import resolve

    return _with(resolve(DreamerConfig, filter_name, presets=("tiny",), validate=False), overrides)
