"""The Dreamer configuration: one dataclass, logged whole as the run's MLflow params.

Defaults follow DreamerV2's public ``dmc_proprio`` configuration (RSSM deter 200 / hidden 200,
discrete 32×32 latents, KL balance 0.8, free nats 1, model lr 3e-4, actor/critic lr 8e-5,
batch 16 × 50, one update every 5 env steps, imagination horizon 15, γ 0.99, λ 0.95, actor
entropy 1e-4, gradient clip 100), made leaner for 2-core CPUs (measured, one thread on a loaded
2-core machine: the DreamerV2 sizes take ~3.5 s per update, these ~0.7 s): 3 × 256 encoder/decoder
layers, 32 latents of 16 classes, 2 × 256 actor/critic, batch 16 × 32, imagination horizon 12 from
128 of the batch's posterior states, with the paper's changes: fully
connected encoder/decoder, no termination head, and ``decoder_std = "learned"``.

Three defaults differ from DreamerV2's after measurement on 6p2z (one seed each; success was 0 %
in all of those runs, so these are measured on returns and on the world model's accuracy):

* ``discount`` 0.9 and ``actor_entropy`` 3e-3 (DreamerV2: 0.99 and 1e-4; the paper names exactly
  these two as its most influential settings): evaluation return at 16k steps −174 against −907
  with DreamerV2's values (6p2z with its former 4.0 end stops, 1000 filters; random policy −832).
* Gaussian latents (``discrete = 0``, 32 dimensions) instead of 32 × 16 classes: a world model trained
  on the same replay (1500 updates, fixed data) ranks the true one-step effect of seven candidate
  actions per filter with Spearman ρ 0.60 against 0.42, reconstructs with MSE 0.019 against 0.025,
  and updates ~25 % faster.

Four behaviour-learning defaults come from measuring why the actor failed (6p2z, seed 0, 1000
filters; before them every variant tuned 0 % at 16k and 32k): its policy drove several coupling
screws into their end stops in the first steps of every episode and left them there (pre-tanh means
of 5–6, tanh saturated), though the reward improves monotonically on the way back to the nominal
screws. A screw pushed against its stop changes nothing, so the model's gradient for it is zero
and nothing pulled the actor back. With SAC's automatic entropy coefficient
(``actor_target_entropy`` −1 a screw, α from 1 — SAC explores almost at random until its critic
knows better), a control cost of 0.01·‖a‖² on imagined steps (``actor_action_cost``) and a penalty
on pre-tanh means beyond ±1.5 (``actor_mean_reg``), the learned-σ Dreamer tuned 0.8 % at 24k,
17.6 % at 28k (250 filters) and **57.1 % [54.0, 60.1] at 32k**, against 0 % for σ = 1.0 with the same
settings and 0 % for SAC at 30k and 35k — but seeds 1–3 tuned 0 %, 20.3 % and 0 % at 32k. The cost
alone, the penalty alone and the two together (also with extra exploration noise) still left the
screws pinned at 16k; the automatic coefficient alone was not measured.

``alpha_lr`` 5e-4 instead of SAC's schedule (3e-4 an update × 5 env steps an update = 1.5e-3) made
that robust. On the seeds that tuned nothing, the world model predicted the ways out of the pinned
states worse than they are (seed 3 at 32k, from where its policy stops: moving every screw 30 % of
the way to θ* truly improves the reward from −0.251 to −0.137, the model predicts −0.415 against
−0.273 for no move; ``benchmarks/dreamer_probe.py``), because the near-deterministic policy (α 0.15
at 8k) never tried such moves. With the slower rate α is 0.51 at 8k and 0.27 at 16k, the
policy stays broader, and at 32k (1000 filters) seeds 0–3 tune 28.6 %, 59.4 %, 54.8 % and 58.1 %
(mean 50.2 %, against 19.4 % at 1.5e-3).

Actor and critic learn at 3e-4 (DreamerV2: 8e-5): the policy follows the world model faster. On
6p2z seeds 0–2 it tuned more filters at 16k on every seed and more at 32k on average, though not on
every seed (the numbers are in the CHANGELOG).

The filter presets (:data:`FILTER_PRESETS`) end imagined rollouts at states read as tuned
(``success_terminates``): with the reward head, imagination went on past success and a state read as
tuned earned the +100 bonus on every further step, so the critic's value grew to several times the
largest possible return, and 8p4z seed 2 lost its policy after 99.6 % at 80k (0.0 % at 100k; with
the rollouts ending there, 100.0 %). On 6p2z the imagined reward is read through the masks from a
head of the per-point excesses (``reward_source = "margins"``), masks tightened by 1 dB
(``mask_margin_db``), at a replay ratio of 256: without the margin the high ratio learned fast and then
collapsed (seeds 0–2: 0.4–20.8 % at 16k after up to 95.2 % at 12k); with it, seeds 0–2 tuned 92.8 %,
100 % and 100 % at 16k and none lost it. With the margin the 6p2z preset replays at 512 (one update
per env step; DreamerV3's ratio for low-dimensional control): seed 0, which tuned 93.7 % at 16k at
256, tunes 100 % of 250 filters at 12k and 100 % of 1000 at 16k and 32k; seeds 1 and 2 100 % at 16k.

On 6p2z the deterministic (evaluation) action is the best of ``plan_candidates`` = 16 candidates by
one imagined step (:meth:`~.behavior.ActorCritic.plan`): on the same checkpoints and filters it tuned
2.8 / 72.8 / 94.7 % at 8k / 12k / 16k on seed 0 (the actor's mode: 0.8 / 65.2 / 93.7 %) and 60.0 /
84.0 / 100 % on seed 1 (24.8 / 82.0 / 100 %). 8p4z was not measured with it and keeps the mode.

On 6p2z the hidden layers' products run in bfloat16 (``model.compute_dtype``, as DreamerV3 computes;
parameters, LayerNorms, output layers — the decoder's mean and σ among them, whose σ falls to 1e-3 —
losses and optimiser stay float32): on a CPU with AVX-512 BF16 that made an update 1.41× (two
threads) and 1.56× (one) faster, and the default run alone reached 32k in 43 min instead of 58, with
the same success on seeds 0–2 (CHANGELOG). 8p4z was not measured with it and keeps float32.

The learned decoder σ is per observation dimension and state dependent, bounded in log space:
``log σ = log σ_min + (log σ_max − log σ_min) · sigmoid(raw)``, initialised at ``decoder_init_std``.
A log-space bound gives σ the same speed at every scale (the gradient w.r.t. log σ of the Gaussian
NLL is ``1 − (x−μ)²/σ²`` per dimension), so σ follows the reconstruction error down to the
measurement-noise floor (1e-3). The plain NLL stalls the decoder *mean* at the data mean (measured;
see :mod:`.networks`), so by default each dimension's NLL is weighted by ``stop_grad(σ^{2β})``,
β = ``decoder_beta`` = 0.5 (β-NLL), and the σ head reads detached features.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from cftool.runconfig import RunConfig

#: Per-filter defaults that fit the paper (Dreamer: 99.72 % on 6p2z at 32k steps, 93.69 % on 8p4z at 70k).
DEFAULT_STEPS = {"6p2z": 32_000, "8p4z": 100_000}
DEFAULT_EVAL_EVERY = {"6p2z": 4_000, "8p4z": 10_000}
#: Large evaluations (``milestone_n`` filters) at these multiples, e.g. the paper's 16k and 32k.
DEFAULT_MILESTONE_EVERY = {"6p2z": 16_000, "8p4z": 50_000}
FALLBACK_STEPS = 32_000
#: Per-filter settings on top of the dataclass defaults, as DreamerV3 keeps per-domain configs: each
#: is what measured best on that filter (module docstring; numbers in the CHANGELOG). Other filters
#: (``--spec``) get :data:`FALLBACK_PRESET`. A ``--set`` or command-line option overrides them.
FILTER_PRESETS: dict[str, dict[str, Any]] = {
    "6p2z": {
        "train_every": 1,  # a replay ratio of 512 with 16 × 32 sequences
        "model.reward_source": "margins",
        "model.mask_margin_db": 1.0,
        "model.success_terminates": True,
        "plan_candidates": 16,  # evaluation acts with the best of 16 actions by one imagined step
        "model.compute_dtype": "bfloat16",  # the hidden layers' products in bfloat16 (DreamerV3's compute dtype)
    },
    "8p4z": {"model.success_terminates": True},
}
FALLBACK_PRESET: dict[str, Any] = {"model.success_terminates": True}


@dataclass
class ModelConfig:
    """World model and behaviour networks and their optimisation."""

    # world model
    units: int = 256  # encoder / decoder / heads hidden width
    encoder_layers: int = 3
    decoder_layers: int = 3
    head_layers: int = 2  # reward / termination heads
    deter: int = 200  # GRU state
    rssm_hidden: int = 200
    stoch: int = 32  # latent variables
    discrete: int = 0  # classes per latent; 0 = Gaussian latents of size ``stoch`` (measured better, see above)
    unimix: float = 0.01  # uniform mix of the discrete latents' probabilities
    gaussian_min_std: float = 0.1
    layer_norm: bool = True
    # the hidden layers' products of every network, the fused recurrent loops' included: "float32" or
    # "bfloat16" (DreamerV3's compute dtype; parameters, LayerNorms, output layers and losses stay float32)
    compute_dtype: str = "float32"
    backend: str = "fused"  # "fused" (agents/dreamer/accel, where accel.supports) or "reference" (autograd): same maths
    decoder_std: str | float = "learned"  # "learned" or a fixed σ (1.0: original Dreamer)
    decoder_min_std: float = 1e-3
    decoder_max_std: float = 1.0
    decoder_init_std: float = 0.3
    decoder_beta: float = 0.5  # β-NLL weight stop_grad(σ^{2β}) per dimension (0: the plain NLL); see networks.py
    decoder_std_detach: bool = True  # the σ head reads detached decoder features (σ does not steer them)
    symlog_obs: bool = False  # symlog on encoder inputs (the observation lies in [-1, 1] already)
    reward_symlog: bool = True  # reward head regresses symlog(r) (the +100 bonus vs −1…−30 steps)
    reward_loss_scale: float = 1.0
    reward_log_scale: float = 0.0  # k > 0: learn and maximise symlog(k·r), the log-domain reward (RewardHead)
    # imagined rewards: "head" (the reward head), "margins" or "masks" (read through the filter's masks, mask_reward.py)
    reward_source: str = "head"
    excess_loss_scale: float = 1.0  # weight of the mask-point excess head's loss (reward_source "margins")
    excess_floor_db: float = 3.0  # excess targets stop at −floor dB: points far inside their masks need no precision
    # imagination reads the masks this many dB tighter ("margins" / "masks"): the bonus and the tuned reading need
    # every predicted excess ≤ −margin, so a model error below the margin cannot grant them (the env's masks unchanged)
    mask_margin_db: float = 0.0
    # an imagined state read as tuned ends its rollout, as the env ends the episode (WorldModel.tuned: the
    # masks' reading of the margins / decoded observation, or the reward head above half the success bonus)
    success_terminates: bool = False
    termination_head: bool = False  # the paper drops it: terminal states are goals
    kl_balance: float = 0.8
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
    actor_lr: float = 3e-4  # DreamerV2: 8e-5, measured slower on 6p2z (see the module docstring)
    critic_lr: float = 3e-4
    ac_eps: float = 1e-5
    ac_clip: float = 100.0
    actor_grad: str = "dynamics"  # "dynamics" (backprop through the model) or "reinforce"
    actor_entropy: float = 3e-3  # used only with actor_target_entropy = None (DreamerV2: 1e-4)
    actor_target_entropy: float | None = -1.0  # per action dim: SAC's automatic α (None: the fixed actor_entropy)
    actor_alpha_init: float = 1.0
    alpha_lr: float = 5e-4  # α's Adam lr: SAC's schedule (1.5e-3 here) let α fall too fast; see the module docstring
    actor_action_cost: float = 0.01  # control cost c·‖a‖² per imagined step, in reward units (behavior.py)
    actor_mean_reg: float = 1.0  # penalty on pre-tanh means beyond actor_mean_bound (behavior.mean_penalty)
    actor_mean_bound: float = 1.5  # tanh(1.5) = 0.905: full-size turns stay reachable
    actor_init_std: float = 1.0  # pre-tanh std at initialisation
    actor_min_std: float = 0.05
    actor_max_std: float = 2.0
    critic_symlog: bool = True  # critic regresses symlog(λ-return)
    slow_target_every: int = 100
    slow_target_fraction: float = 1.0
    horizon: int = 12
    discount: float = 0.9  # DreamerV2: 0.99 (see the module docstring)
    lambda_: float = 0.95
    imag_starts: int | None = 128  # posterior states the imagination starts from (None: all B·L)

    @property
    def needs_masks(self) -> bool:
        """Whether the world model needs the filter's masks (:class:`~.mask_reward.MaskReward`): to read
        rewards through them, or the success bonus that says when a reward-head state is tuned."""
        return self.reward_source != "head" or self.success_terminates


@dataclass
class DreamerConfig(RunConfig):
    """One Dreamer training run (``config.json`` of the run rebuilds it on ``--resume``); the run
    schedule fields (steps, evaluation, milestones, seed, threads) are :class:`RunConfig`'s."""

    prefill: int = 1000  # random-policy env steps before the first update
    pretrain: int = 100  # updates right after the prefill
    train_every: int = 5  # env steps per update (used when train_ratio is None)
    train_ratio: float | None = None  # replayed env steps per env step, DreamerV3's meaning (None: from train_every)
    batch_size: int = 16
    batch_length: int = 32
    expl_noise: float = 0.0  # extra Gaussian noise on the collected actions
    collect_mode_fraction: float = 0.0  # share of collected episodes that act with the policy's mode (no sampling)
    # deterministic acting (evaluation): the best of this many candidate actions by one imagined step of the world
    # model (the actor's mode and tanh(μ + plan_noise·σ·ε) draws; ActorCritic.plan); 1: the actor's mode alone
    plan_candidates: int = 1
    plan_noise: float = 0.3  # the candidates' spread around the actor's mean, in units of its pre-tanh σ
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
        super().validate()
        for name in ("train_every", "batch_size", "batch_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")
        if self.prefill < 0 or self.pretrain < 0:
            raise ValueError("prefill and pretrain must be >= 0")
        if self.plan_candidates < 1 or not self.plan_noise > 0:
            raise ValueError("plan_candidates must be at least 1 (1: the actor's mode) and plan_noise positive")
        if not 0.0 <= self.collect_mode_fraction <= 1.0:
            raise ValueError("collect_mode_fraction must be in [0, 1]")
        if self.train_ratio is not None and not self.train_ratio > 0:
            raise ValueError("train_ratio must be positive (replayed env steps per env step)")
        self.model.decoder_std = parse_decoder_std(self.model.decoder_std)
        m = self.model
        if not 0 < m.decoder_min_std < m.decoder_max_std:
            raise ValueError("need 0 < decoder_min_std < decoder_max_std")
        if not m.decoder_min_std < m.decoder_init_std < m.decoder_max_std:
            raise ValueError("decoder_init_std must lie strictly between decoder_min_std and decoder_max_std")
        if m.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', not {m.compute_dtype!r}")
        if m.backend not in ("reference", "fused"):
            raise ValueError(f"model.backend must be 'reference' or 'fused', not {m.backend!r}")
        if m.actor_grad not in ("dynamics", "reinforce"):
            raise ValueError("actor_grad must be 'dynamics' or 'reinforce'")
        if not m.actor_alpha_init > 0 or not m.alpha_lr > 0:
            raise ValueError("actor_alpha_init and alpha_lr must be positive")
        if m.actor_action_cost < 0:
            raise ValueError("actor_action_cost must be >= 0")
        if m.actor_mean_reg < 0 or m.actor_mean_bound <= 0:
            raise ValueError("actor_mean_reg must be >= 0 and actor_mean_bound > 0")
        if m.reward_log_scale < 0:
            raise ValueError("reward_log_scale must be >= 0 (0: the reward itself)")
        if m.reward_source not in ("head", "masks", "margins"):
            raise ValueError(
                "reward_source must be 'head' (the reward head), 'masks' (the decoded observation's) or 'margins'"
                " (a head of the mask points' excesses)"
            )
        if m.reward_source != "head" and m.reward_log_scale > 0:
            raise ValueError(
                f"reward_log_scale applies to the reward head (reward_source 'head'), not to {m.reward_source!r}"
            )
        if m.excess_loss_scale < 0 or not m.excess_floor_db > 0:
            raise ValueError("excess_loss_scale must be >= 0 and excess_floor_db > 0")
        if m.mask_margin_db < 0:
            raise ValueError("mask_margin_db must be >= 0 (dB the imagined masks are tighter than the spec's)")
        if m.mask_margin_db > 0 and m.reward_source == "head":
            raise ValueError(
                "mask_margin_db applies to rewards read through the masks (reward_source 'margins' / 'masks')"
            )
        if m.reward_source == "margins" and not m.mask_margin_db < m.excess_floor_db:
            raise ValueError(
                f"mask_margin_db {m.mask_margin_db:g} must be below excess_floor_db {m.excess_floor_db:g}:"
                " the excess head never predicts a point further inside its mask than the floor"
            )
        if not 0.0 <= m.kl_balance <= 1.0:
            raise ValueError("kl_balance must be in [0, 1]")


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


def default_config(filter_name: str, **overrides: Any) -> DreamerConfig:
    """Paper-sized defaults (6p2z: 32k steps, eval every 4k, 1000 filters at 16k and 32k; 8p4z: 100k)
    with the filter's :data:`FILTER_PRESETS`."""
    steps = overrides.pop("total_steps", None) or DEFAULT_STEPS.get(filter_name, FALLBACK_STEPS)
    eval_every = overrides.pop("eval_every", None) or DEFAULT_EVAL_EVERY.get(filter_name, max(1, steps // 8))
    if "milestone_every" not in overrides:
        overrides["milestone_every"] = DEFAULT_MILESTONE_EVERY.get(filter_name, steps // 2 or None)
    model = overrides.pop("model", None)
    preset = FILTER_PRESETS.get(filter_name, FALLBACK_PRESET)
    top = {k: v for k, v in preset.items() if "." not in k and k not in overrides}
    config = DreamerConfig(
        filter=filter_name, total_steps=steps, eval_every=eval_every, model=model or ModelConfig(), **top, **overrides
    )
    if model is None:  # a ModelConfig passed in is taken as it is
        for key, value in preset.items():
            if key.startswith("model."):
                setattr(config.model, key.removeprefix("model."), value)
    return config


def tiny_config(filter_name: str = "6p2z", **overrides: Any) -> DreamerConfig:
    """A model small enough for tests (a few milliseconds per update)."""
    model = ModelConfig(
        units=32,
        encoder_layers=1,
        decoder_layers=1,
        head_layers=1,
        deter=16,
        rssm_hidden=16,
        stoch=4,
        discrete=4,
        actor_layers=1,
        critic_layers=1,
        actor_units=32,
        horizon=3,
        imag_starts=16,
        slow_target_every=2,
    )
    for key in list(overrides):
        if key in {f.name for f in dataclasses.fields(ModelConfig)}:
            setattr(model, key, overrides.pop(key))
    base = dict(
        total_steps=60,
        eval_every=30,
        prefill=20,
        pretrain=2,
        train_every=5,
        batch_size=2,
        batch_length=8,
        eval_n=4,
        eval_num_envs=4,
        milestone_every=None,
        log_every=10,
        num_envs=2,
        threads=1,
    )
    base.update(overrides)
    return DreamerConfig(filter=filter_name, model=model, **base)
