"""Probe a trained Dreamer: does its world model know what actions do, and where does its policy go?

For ``--n`` evaluation filters (fixed seeds) and a checkpoint (file, folder, or run id / name):

1. **One-step action effects.** From the posterior of the first observation, seven candidate actions
   (the oracle's move, half of it, zero, its opposite, the oracle's move plus noise, and two random
   ones) are applied to fresh copies of the same filters; the table puts the true reward next to the
   prior's predicted reward. ``rank_corr`` is the mean Spearman ρ over filters between the true and
   predicted ranking of the candidates (1: the model orders the actions right).
2. **Open-loop drift.** The predicted reward after 1 and 8 imagined zero actions, against the true
   (unchanged) reward: a model that learned "things get worse" from its own replay drifts here.
3. **Where the policy goes.** The deterministic policy runs ``--steps`` steps; the script prints the
   violation per mask, the reward, and the mean / spread of the true screw offsets over filters
   (unit actions): screws pinned at ±end stop with a small spread mark an end-stop optimum. The
   last actions and the actor's pre-tanh |mean| per screw tell a policy that keeps pushing a
   pinned screw (actions near ±1), and whether its tanh is saturated (|mean| ≫ 3: no gradient).
4. **Ways out, from where the policy stops.** On copies of the filters at that point: the true and
   the predicted reward of the policy's next action, of no move, of turning the pinned screws back
   from their stops, and of moving every screw 10 % / 30 % of the way to θ*. A model that predicts
   the ways out worse than they are has not seen such moves (an exploration problem); one that
   predicts them right while the policy stays put points at the actor.

Run: ``python benchmarks/dreamer_probe.py RUN_OR_CHECKPOINT [--tracking-uri URI] [--n 128] [--steps 12]``.
The last line is machine-readable: ``probe rank_corr=<f> success=<f> reward=<f> pinned_screws=<k>``.
"""

from __future__ import annotations

import argparse
import copy

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="agent.pt, a checkpoint folder, or a run id / name")
    parser.add_argument("--tracking-uri", default=None)
    parser.add_argument("--n", type=int, default=128, help="evaluation filters")
    parser.add_argument("--steps", type=int, default=12, help="policy steps for the final-state report")
    args = parser.parse_args()

    import torch
    from scipy.stats import spearmanr

    from cftool.training.dreamer import load_dreamer_policy
    from cftool.agents.oracle import OraclePolicy
    from cftool.envs.vector import CavityFilterVectorEnv
    from cftool.evaluation import evaluation_seeds

    torch.set_num_threads(1)
    agent = load_dreamer_policy(args.checkpoint, tracking_uri=args.tracking_uri)
    cfg = agent.config
    env_kwargs = {"spec_file": cfg.spec_file} if cfg.spec_file else {"filter_name": cfg.filter}
    n, seeds = args.n, [int(s) for s in evaluation_seeds(0, args.n)]

    def fresh():
        env = CavityFilterVectorEnv(num_envs=n, **env_kwargs)
        obs, info = env.reset(seed=seeds)
        return env, obs, info

    env, obs0, info0 = fresh()
    spec = env.filter_spec
    oracle = OraclePolicy(spec)
    oracle.observe_true_state(info0)
    a_oracle, _ = oracle.predict(obs0)
    wm, rssm = agent.wm, agent.wm.rssm
    with torch.no_grad():
        post, _ = rssm.obs_step(
            rssm.initial(n),
            torch.zeros(n, agent.action_dim),
            wm.encoder(torch.as_tensor(obs0)),
            torch.ones(n, dtype=torch.bool),
            sample=False,
        )
    rng = np.random.default_rng(0)
    candidates = {
        "oracle": a_oracle,
        "half oracle": 0.5 * a_oracle,
        "zero": np.zeros_like(a_oracle),
        "minus oracle": -a_oracle,
        "oracle + noise 0.3": np.clip(a_oracle + rng.normal(0, 0.3, a_oracle.shape), -1, 1),
        "random U(-1, 1)": rng.uniform(-1, 1, a_oracle.shape),
        "random U(-0.3, 0.3)": rng.uniform(-0.3, 0.3, a_oracle.shape),
    }
    true, pred = [], []
    print(f"{cfg.filter}, {n} filters, checkpoint at {agent.updates:,d} updates")
    print(f"{'one step from the first observation':36s} {'true reward':>12s} {'predicted':>10s}")
    for name, action in candidates.items():
        action = action.astype(np.float32)
        _, reward, *_ = fresh()[0].step(action)
        with torch.no_grad():
            prior = rssm.img_step(post, torch.as_tensor(action), sample=False)
            predicted = wm.reward(rssm.feat(prior)).numpy()
        true.append(np.clip(reward, -30, None))
        pred.append(np.clip(predicted, -30, None))
        print(f"  {name:34s} {true[-1].mean():12.2f} {pred[-1].mean():10.2f}")
    true_arr, pred_arr = np.array(true), np.array(pred)
    rank_corr = float(np.nanmean([spearmanr(true_arr[:, i], pred_arr[:, i]).statistic for i in range(n)]))
    print(f"rank_corr (Spearman, mean over filters) {rank_corr:.3f}")

    with torch.no_grad():
        state, drift = {"deter": post["deter"], "stoch": post["stoch"]}, []
        for _ in range(8):
            state = rssm.img_step(state, torch.zeros(n, agent.action_dim), sample=False)
            drift.append(float(wm.reward(rssm.feat(state)).mean()))
    print(
        f"zero actions, imagined: {drift[0]:.2f} after 1 step, {drift[-1]:.2f} after 8 (true {true_arr[2].mean():.2f})"
    )

    env, obs, info = fresh()
    state, start, done = None, np.ones(n, bool), np.zeros(n, bool)
    for _ in range(args.steps):
        action, state = agent.predict(obs, state, start, deterministic=True)
        action = np.where(done[:, None], 0.0, action).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        done |= terminated
        start = np.zeros(n, bool)
    offsets = np.asarray(info["offsets"])
    stop = spec.screws.end_stop
    pinned = np.flatnonzero(np.abs(offsets).mean(0) > 0.95 * stop)
    np.set_printoptions(precision=2, suppress=True, linewidth=120)
    print(f"after {args.steps} policy steps: success {done.mean():.3f}, reward {reward.mean():.2f}")
    print(f"  violation per mask (dB summed): {info['violation_db'].mean(0)}")
    print(f"  screw offsets mean: {offsets.mean(0)}")
    print(f"  screw offsets std:  {offsets.std(0)}")
    print(f"  pinned at the ±{stop:g} end stops: {[spec.screw_names[i] for i in pinned]}")
    with torch.no_grad():  # the last decision's pre-tanh means: a pinned screw pushed by a saturated actor has |μ| ≫ 3
        mean, _ = agent.ac.actor.dist(rssm.feat(state[0]))
    print(f"  last actions mean:  {action.mean(0)}")
    print(f"  actor pre-tanh |mean|: {mean.abs().mean(0).numpy()}")

    # 4. Ways out: true (on copies of the filters) against predicted one-step rewards from here.
    next_action, next_state = agent.predict(obs, state, start, deterministic=True)
    sign = np.sign(offsets)
    ways = {"the policy's next action": next_action, "no move": np.zeros_like(next_action)}
    for turn in (0.25, 0.5, 1.0):
        move = np.zeros_like(next_action)
        move[:, pinned] = -turn * sign[:, pinned]
        ways[f"pinned screws back {turn:g}"] = move
    for frac in (0.1, 0.3):
        ways[f"every screw {frac:.0%} toward θ*"] = np.clip(-frac * offsets, -1.0, 1.0)
    print(f"{'ways out, from there':36s} {'true reward':>12s} {'predicted':>10s}")
    for name, action in ways.items():
        action = np.where(done[:, None], 0.0, action).astype(np.float32)
        _, true_reward, *_ = copy.deepcopy(env).step(action)
        with torch.no_grad():
            prior = rssm.img_step(next_state[0], torch.as_tensor(action), sample=False)
            predicted = wm.reward(rssm.feat(prior)).numpy()
        live = ~done
        print(f"  {name:34s} {np.clip(true_reward[live], -30, None).mean():12.3f} {predicted[live].mean():10.3f}")
    print(
        f"probe rank_corr={rank_corr:.3f} success={done.mean():.3f} "
        f"reward={reward.mean():.3f} pinned_screws={len(pinned)}"
    )


if __name__ == "__main__":
    main()
