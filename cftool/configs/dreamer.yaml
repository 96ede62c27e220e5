# Dreamer's run configuration, resolved by cftool.configs.resolve: defaults (with experimental), then the
# spec_rules that hold for the filter, then --preset NAME in order, then command-line options, then --set.
# One comment line per value; the measurements behind the values: docs/dreamer-6p2z.md, docs/speed.md.

defaults:
  # --- the run's schedule (env steps; filters of up to 13 screws: larger ones get spec_rules below)
  total_steps: 32000  # the paper's 6p2z budget (docs/dreamer-6p2z.md)
  eval_every: 4000  # evaluate and checkpoint every 4k steps
  eval_n: 250  # filters per evaluation
  eval_seed: 0  # the evaluation filters (the same for every run and agent)
  eval_num_envs: 256  # evaluation filters simulated together
  milestone_every: 16000  # 1000 filters at 16k and 32k, the paper's reported steps
  milestone_n: 1000  # filters at milestones and at the end
  checkpoint_every: null  # null: at every evaluation
  keep_checkpoints: 40  # the newest 40 checkpoints and the milestones stay (0: all; docs/training.md)
  log_every: 500  # training losses and throughput
  seed: 0  # networks, exploration and the training filters
  num_envs: 1  # filters stepped together
  threads: null  # torch threads (null: the cores other processes leave free)
  spec_file: null  # set by --spec
  variant_suffix: null  # appended to the variant tag and run name (ablations)
  presets: []  # set by --preset
  # --- collection and replay
  prefill: 1000  # random-policy steps before the first update
  pretrain: 100  # updates right after the prefill
  train_every: 1  # one update per env step: replay ratio 512 with 16 × 32 (docs/dreamer-6p2z.md)
  train_ratio: null  # null: from train_every
  batch_size: 16  # sequences per update
  batch_length: 32  # steps per sequence
  dataset: null  # warm-start the replay from this dataset id (cftool collect)
  dataset_root: null  # its root folder (null: $MINARI_DATASETS_PATH or ~/.minari/datasets)
  # --- acting
  plan_candidates: 16  # evaluation acts with the best of 16 actions by one imagined step (docs/dreamer-6p2z.md)
  plan_noise: 0.3  # the candidates' spread, in the actor's pre-tanh σ
  overlap_updates: true  # actor-critic half beside the next world-model half on two threads (docs/speed.md)
  model:
    # --- world model
    units: 256  # encoder / decoder / head width (leaner than DreamerV2 for 2-core CPUs, docs/speed.md)
    encoder_layers: 3  # fully connected encoder (the paper)
    decoder_layers: 3  # fully connected decoder (the paper)
    head_layers: 2  # reward / excess heads
    deter: 200  # GRU state (DreamerV2)
    rssm_hidden: 200  # RSSM hidden width (DreamerV2)
    stoch: 32  # Gaussian latents (docs/dreamer-6p2z.md: better ranked actions than 32 × 16 classes)
    gaussian_min_std: 0.1  # the latents' σ floor
    layer_norm: true  # LayerNorm in every hidden layer
    compute_dtype: bfloat16  # hidden layers' products in bfloat16, 1.4-1.6× faster (docs/speed.md)
    backend: fused  # hand-written backward passes (agents/dreamer/accel) where they apply; reference: autograd
    decoder_std: learned  # the paper's learned decoder σ (sigma1 / sigma001 presets: fixed)
    decoder_min_std: 1.0e-3  # σ floor: the measurement noise
    decoder_max_std: 1.0  # σ ceiling
    decoder_init_std: 0.3  # σ at initialisation
    decoder_beta: 0.5  # β-NLL weight stop_grad(σ^2β) (the plain NLL stalls the mean, docs/dreamer-6p2z.md)
    decoder_std_detach: true  # the σ head reads detached features
    reward_symlog: true  # the reward head regresses symlog(r)
    reward_loss_scale: 1.0  # the reward head's loss weight
    reward_source: margins  # imagined rewards read through the masks from a head of point excesses (docs/dreamer-6p2z.md)
    excess_loss_scale: 1.0  # the excess head's loss weight
    excess_floor_db: 3.0  # excess targets stop 3 dB inside their masks
    mask_margin_db: 1.0  # imagination reads the masks 1 dB tighter: no collapse at ratio 512 (docs/dreamer-6p2z.md)
    success_terminates: true  # an imagined tuned state ends its rollout (docs/dreamer-6p2z.md)
    kl_balance: 0.8  # DreamerV2
    kl_free: 1.0  # free nats (DreamerV2)
    kl_scale: 1.0  # the KL loss weight
    model_lr: 6.0e-4  # DreamerV1's (3e-4 learned the decoder mean 1.5× slower)
    model_eps: 1.0e-5  # Adam ε
    model_clip: 100.0  # gradient norm clip
    # --- behaviour
    actor_layers: 2  # actor hidden layers
    critic_layers: 2  # critic hidden layers
    actor_units: 256  # actor / critic width
    actor_lr: 3.0e-4  # DreamerV2: 8e-5, slower on 6p2z (docs/dreamer-6p2z.md)
    critic_lr: 3.0e-4  # as the actor
    ac_eps: 1.0e-5  # Adam ε
    ac_clip: 100.0  # gradient norm clip
    actor_target_entropy: -1.0  # SAC's automatic α, −1 a screw (docs/dreamer-6p2z.md: screws pinned at their stops without it)
    actor_alpha_init: 1.0  # α at initialisation
    alpha_lr: 5.0e-4  # α's learning rate (SAC's 1.5e-3 let α fall too fast, docs/dreamer-6p2z.md)
    actor_action_cost: 0.01  # control cost c·‖a‖² per imagined step
    actor_mean_reg: 1.0  # penalty on pre-tanh means beyond actor_mean_bound
    actor_mean_bound: 1.5  # tanh(1.5) = 0.905: full turns stay reachable
    actor_init_std: 1.0  # pre-tanh σ at initialisation
    actor_min_std: 0.05  # pre-tanh σ floor
    actor_max_std: 2.0  # pre-tanh σ ceiling
    critic_symlog: true  # the critic regresses symlog(λ-return)
    slow_target_every: 100  # updates between slow-critic copies
    horizon: 12  # imagined steps
    discount: 0.9  # DreamerV2: 0.99; the paper names it among the most influential (docs/dreamer-6p2z.md)
    lambda_: 0.95  # λ-return
    imag_starts: 128  # posterior states imagination starts from (null: all of the batch)

# Knobs no preset and no measurement uses, off here; each has a test that switching it on changes training.
experimental:
  expl_noise: 0.0  # extra Gaussian noise on collected actions
  collect_mode_fraction: 0.0  # share of collected episodes acting with the policy's mode
  model:
    discrete: 0  # classes per latent (0: Gaussian latents of size stoch)
    unimix: 0.01  # uniform mix of the discrete latents' probabilities
    symlog_obs: false  # symlog on the encoder's inputs (observations lie in [-1, 1])
    reward_log_scale: 0.0  # k > 0: learn and maximise symlog(k·r) (reward head only)
    termination_head: false  # the paper drops it: terminal states are goals
    weight_decay: 0.0  # AdamW weight decay of the world model
    actor_grad: dynamics  # backpropagation through the model (DreamerV2); reinforce: score-function gradients
    actor_entropy: 3.0e-3  # fixed entropy bonus, used with actor_target_entropy null
    slow_target_fraction: 1.0  # Polyak fraction of each slow-critic copy

# Settings that follow the filter's size, never its name: every rule whose bounds hold applies, in order.
# Bounds (min / max, inclusive) on screws (the action size), observation (its size) and mask_points.
spec_rules:
  - when: {screws: {min: 14}}  # 8p4z (19 screws) and larger: the paper's 8p4z budget (docs/results-8p4z.md)
    set: {total_steps: 100000, eval_every: 10000, milestone_every: 50000}

# Named variants, applied in the order given (--preset NAME, repeatable).
presets:
  paper:  # the paper's own Dreamer: reward head, no planner, no mask reading, learned σ (docs/dreamer-6p2z.md)
    variant_suffix: paper
    plan_candidates: 1
    model: {reward_source: head, mask_margin_db: 0.0, success_terminates: false, decoder_std: learned}
  reward-head:  # the former default of 8p4z and spec files, behind the 8p4z results (docs/results-8p4z.md)
    variant_suffix: reward-head
    train_every: 5
    plan_candidates: 1
    model: {reward_source: head, mask_margin_db: 0.0, success_terminates: true, compute_dtype: float32}
  sigma1:  # the original Dreamer's fixed decoder σ = 1 (the paper's ablation)
    model: {decoder_std: 1.0}
  sigma001:  # a fixed decoder σ = 0.01 (the paper's ablation)
    model: {decoder_std: 0.01}
  tiny:  # the paper's Dreamer at test size: seconds per run, for smoke tests (tests' tiny_config)
    total_steps: 60
    eval_every: 30
    eval_n: 4
    eval_num_envs: 4
    milestone_every: null
    log_every: 10
    num_envs: 2
    threads: 1
    prefill: 20
    pretrain: 2
    train_every: 5
    batch_size: 2
    batch_length: 8
    plan_candidates: 1
    model:
      units: 32
      encoder_layers: 1
      decoder_layers: 1
      head_layers: 1
      deter: 16
      rssm_hidden: 16
      stoch: 4
      discrete: 4
      compute_dtype: float32
      reward_source: head
      mask_margin_db: 0.0
      success_terminates: false
      actor_layers: 1
      critic_layers: 1
      actor_units: 32
      horizon: 3
      imag_starts: 16
      slow_target_every: 2
