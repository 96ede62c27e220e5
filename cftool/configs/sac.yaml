# SAC's run configuration, resolved by cftool.configs.resolve: defaults, then the spec_rules that hold for
# the filter, then --preset NAME in order, then command-line options, then --set.
# One comment line per value; SB3's hyperparameters are SB3's defaults (a test checks them against SB3).

defaults:
  # --- the run's schedule (env steps; filters of up to 13 screws: larger ones get spec_rules below)
  total_steps: 100000  # the paper's 6p2z budget for SAC
  eval_every: 5000  # evaluate and checkpoint every 5k steps
  eval_n: 500  # filters per evaluation
  eval_seed: 0  # the evaluation filters (the same for every run and agent)
  eval_num_envs: 256  # evaluation filters simulated together
  milestone_every: null  # no milestones (null)
  milestone_n: 1000  # filters at milestones and at the end
  checkpoint_every: null  # null: at every evaluation
  keep_checkpoints: 40  # the newest 40 checkpoints and the milestones stay (0: all; docs/training.md)
  log_every: 1000  # training losses, episode statistics and steps/s
  seed: 0  # networks, exploration and the training filters
  num_envs: 1  # filters stepped together
  threads: null  # torch threads (null: the cores other processes leave free)
  spec_file: null  # set by --spec
  variant_suffix: null  # appended to the variant tag and run name (ablations)
  presets: []  # set by --preset
  compute_dtype: float32  # SB3's arithmetic (the bf16 preset: bfloat16 products, docs/speed.md)
  sac:
    learning_rate: 3.0e-4  # SB3
    buffer_size: 1000000  # SB3
    learning_starts: 100  # SB3
    batch_size: 256  # SB3
    tau: 0.005  # SB3
    gamma: 0.99  # SB3
    train_freq: 1  # SB3
    gradient_steps: 1  # SB3
    ent_coef: auto  # SB3
    target_update_interval: 1  # SB3
    target_entropy: auto  # SB3
    use_sde: false  # SB3
    sde_sample_freq: -1  # SB3
    use_sde_at_warmup: false  # SB3
    net_arch: null  # SB3's network: two layers of 256

# Settings that follow the filter's size, never its name: every rule whose bounds hold applies, in order.
# Bounds (min / max, inclusive) on screws (the action size), observation (its size) and mask_points.
spec_rules:
  - when: {screws: {min: 14}}  # 8p4z (19 screws) and larger: the paper's 8p4z budget for SAC
    set: {total_steps: 1000000, eval_every: 25000}

# Named variants, applied in the order given (--preset NAME, repeatable).
presets:
  bf16:  # bfloat16 products in the training step, about 2.5× the update speed (docs/speed.md)
    compute_dtype: bfloat16
