"""A cheaper SAC training step on CPU: stable-baselines3's SAC, same algorithm, same defaults.

:class:`FastSAC` subclasses ``stable_baselines3.SAC`` and overrides only *how* a gradient step
(``train``) and an action (``predict``) are computed; the hyperparameters, the random draws and the
update rules are SB3's. Use it exactly like ``SAC`` (``FastSAC("MlpPolicy", env, ...)``,
``FastSAC.load(path, env=env)``); its ``model.zip`` is an ordinary SB3 SAC checkpoint that plain
``stable_baselines3.SAC.load`` reads (nothing FastSAC-specific is saved).

What differs from plain SB3, and why the algorithm is unchanged:

* **Hand-written backward passes instead of autograd, and none that SAC throws away.** SB3's
  ``actor_loss.backward()`` runs through both critics and forms the critics' weight gradients
  (discarded: the critic optimiser zeroes them before its next step) and the gradient with respect
  to the whole critic input, observation *and* action, of which only the action part reaches the
  actor. Here the actor loss back-propagates through the critics to the action only (first layer:
  ``B x A`` instead of ``B x (D + A)``) and forms no critic weight gradient: on 8p4z (``D = 968``)
  that removes 4 of the 15 ``B x D x H`` products of a step, 2.56 -> 1.98 GFLOP per update. Every
  other gradient is SB3's, term for term: MSE critic loss, min over critics, tanh squashing with
  SB3's ``1e-6``, log-std clamp (gradient inside the bounds only), reparameterised Gaussian,
  entropy-coefficient loss. One difference in form: the Gaussian's ``-(g - mu)^2 / (2 std^2)``
  with ``g = mu + eps * std`` is ``-eps^2 / 2`` for every ``mu``, ``std``, so its gradient is
  exactly zero; autograd forms two opposite terms and cancels them, here neither is formed.
* **Both critics in one matrix product per layer.** They take the same input, so the first layers
  of the two Q-networks are one ``2H x (D + A)`` product and the hidden layers a batched ``bmm``;
  the actor's passes on ``obs`` and ``next_obs`` are one product on ``2B`` rows (same weights).
  The first layer's observation and action columns are multiplied separately (no concatenated
  input) and its weight gradient is formed in contiguous memory, then copied into the
  ``D + A = 987``-float rows (written there directly, the product ran 1.5x slower). These are the
  same sums in another order: results differ from SB3's by float rounding only.
* **Flat parameters, gradients and Adam state.** Each optimiser's parameters (actor, critics, log
  entropy coefficient) and the target critics live in one flat tensor each; the SB3 module
  parameters and ``torch.optim.Adam``'s state (``step``, ``exp_avg``, ``exp_avg_sq``) are views
  into them, so ``state_dict``, ``save`` and ``load`` see the usual tensors. The Adam step is torch's
  own fused CPU Adam kernel (what ``Adam(fused=True)`` runs; SB3's default on CPU is the per-tensor
  loop) on the flat tensors, with each param group's ``lr``, ``betas`` and ``eps``: one pass over
  memory instead of seven, per tensor. The Polyak update is SB3's two in-place ops, on one tensor.
* **Replay sampling without copies.** The same two ``np.random.randint`` calls pick the same rows;
  ``torch.index_select`` gathers them from zero-copy views of SB3's numpy buffer into reused batch
  tensors (SB3 copies twice: numpy fancy indexing, then ``th.tensor``).
* **Random numbers in SB3's order.** The two ``normal_`` draws of a step (actor on ``obs``, then on
  ``next_obs``) and the acting draw have SB3's shapes and order on torch's default generator, so a
  seeded FastSAC run follows plain SB3's run to float rounding (``tests/test_sac_fast.py``: the
  first update's gradients agree to 1e-4 of their scale, the weights after 20 updates to a tenth of
  one Adam step).
* **A leaner** ``predict``: the ops of SB3's actor forward (``F.linear``, ``relu``, clamp, ``exp``,
  ``mu + eps * std``, ``tanh``, ``unscale_action``) without the distribution objects and their
  argument checks: bit-identical actions.

**Optional bfloat16 products** (``FastSAC.compute_dtype = "bfloat16"``; SB3 and the default are
float32). The hidden layers of actor and critics then multiply in bfloat16, as DreamerV3 computes
and as cftool's Dreamer does on 6p2z: their weights are cast to bfloat16 copies before each use
(the critic's again after its Adam step), their activations and the products of their backward
pass are bfloat16 (oneDNN accumulates each product in float32 and rounds the result). Parameters,
gradients, Adam, the output layers (the Q-values, the actor's mean and log-std), the losses and the
acting policy stay float32. It is not SB3's arithmetic (a test bounds the difference of one update),
so a run in it is its own variant (``sb3-default-bf16``); on a CPU with native bfloat16 products
(AVX-512 BF16, AMX) those products are about 4x faster than float32's.

Anything else (gSDE, a network that is not a ReLU MLP, a shared features extractor, n-step or
memory-optimised replay, ``VecNormalize``, an optimiser that is not plain Adam, a GPU) falls back to
SB3's own ``train`` / ``predict``; :attr:`FastSAC.fast_path` says which path the last step took, or
why the fast one does not apply (a cftool training run carries it as its ``sac_step`` tag).

``torch.compile`` is not used: measured on the 2-core machine with torch 2.13, compiling the
critics' forward took 18 s and ran slower than eager (7.2 against 6.3 ms), compiling SB3's actor
and critics took 52 s for no change in step time, and compiling the whole step failed in
functionalization (it writes into views of the flat buffers). The step is matrix products (MKL)
with a few element-wise passes between them; there is little for inductor to fuse.

Imports torch and stable-baselines3: import it where SB3 is imported, after
:func:`cftool.training.setup_torch` (which must run before torch is first imported).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN
from torch import nn
from torch.nn import functional as F

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))  # as torch.distributions.Normal.log_prob writes it
_SQUASH_EPS = 1e-6  # SquashedDiagGaussianDistribution's epsilon
_FUSED_ADAM = hasattr(torch, "_fused_adam_")  # torch's fused CPU Adam kernel (torch >= 2.4)
#: ``FastSAC.compute_dtype`` names -> the hidden layers' product dtype (None: float32 throughout).
COMPUTE_DTYPES = {"float32": None, "bfloat16": torch.bfloat16}


def _no_mark(name: str) -> None:
    pass


class _Unsupported(Exception):
    """The model uses a feature the fast step does not implement (SB3's own step is used)."""


# --- flat buffers ----------------------------------------------------------------------------------


class _Packed:
    """Parameters, gradients and Adam state of one optimiser in flat tensors.

    ``params`` (in the order the caller chose for its layout) become views into ``flat``; the
    optimiser's state entries become views into ``exp_avg`` / ``exp_avg_sq`` / ``steps``, so
    ``optimizer.state_dict()`` and ``torch.optim.Adam.step`` keep working on the same storage.
    """

    def __init__(self, params: list[torch.Tensor], optimizer: torch.optim.Optimizer):
        if len(optimizer.param_groups) != 1:
            raise _Unsupported("optimizer with several parameter groups")
        group = optimizer.param_groups[0]
        if {id(p) for p in group["params"]} != {id(p) for p in params} or len(group["params"]) != len(params):
            raise _Unsupported("optimizer parameters differ from the network's")
        if type(optimizer) is not torch.optim.Adam:
            raise _Unsupported(f"optimizer {type(optimizer).__name__} (only torch.optim.Adam)")
        for key, ok in (
            ("weight_decay", 0),
            ("amsgrad", False),
            ("maximize", False),
            ("capturable", False),
            ("differentiable", False),
            ("decoupled_weight_decay", False),
        ):
            if group.get(key, ok) != ok:
                raise _Unsupported(f"Adam with {key}={group.get(key)!r}")
        if any(p.dtype != torch.float32 or p.device.type != "cpu" for p in params):
            raise _Unsupported("parameters that are not float32 on the CPU")
        self.optimizer = optimizer
        self.group = group
        self.params = params
        sizes = [p.numel() for p in params]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).tolist()
        n = self.offsets[-1]
        self.flat = torch.empty(n)
        self.grad = torch.zeros(n)
        self.exp_avg = torch.zeros(n)
        self.exp_avg_sq = torch.zeros(n)
        self.steps = torch.zeros(len(params))
        states = [optimizer.state.get(p, {}) for p in params]
        started = [len(s) > 0 for s in states]
        if any(started) and not all(started):
            raise _Unsupported("optimizer state for some parameters only")
        if all(started):
            step_values = {float(s["step"]) for s in states}
            if len(step_values) != 1:
                raise _Unsupported("parameters at different Adam steps")
        for i, (p, state) in enumerate(zip(params, states)):
            view = self.view(self.flat, i)
            with torch.no_grad():
                view.copy_(p.detach())
            p.data = view
            if state:
                self.view(self.exp_avg, i).copy_(state["exp_avg"])
                self.view(self.exp_avg_sq, i).copy_(state["exp_avg_sq"])
                self.steps[i] = float(state["step"])
            optimizer.state[p] = {
                "step": self.steps[i],
                "exp_avg": self.view(self.exp_avg, i),
                "exp_avg_sq": self.view(self.exp_avg_sq, i),
            }
        self._check = self._pointers()

    def view(self, buffer: torch.Tensor, i: int) -> torch.Tensor:
        return buffer[self.offsets[i] : self.offsets[i + 1]].view(self.params[i].shape)

    def span(self, buffer: torch.Tensor, first: int, count: int, shape: tuple[int, ...]) -> torch.Tensor:
        """Parameters ``first .. first + count - 1`` (consecutive in the layout) as one tensor."""
        return buffer[self.offsets[first] : self.offsets[first + count]].view(shape)

    def _pointers(self) -> tuple[int, ...]:
        ptrs = []
        state = self.optimizer.state
        for p in self.params:
            s = state.get(p)
            if s is None or "exp_avg" not in s:
                return ()
            ptrs += [p.data_ptr(), s["exp_avg"].data_ptr(), s["exp_avg_sq"].data_ptr(), s["step"].data_ptr()]
        return tuple(ptrs)

    def intact(self) -> bool:
        """Whether parameters and optimiser state are still the views (``load`` replaces state tensors)."""
        return self.optimizer.param_groups[0] is self.group and self._pointers() == self._check

    def adam_step(self) -> None:
        """One ``torch.optim.Adam`` step of all parameters from the flat gradient: torch's fused CPU
        kernel, or (torch without it) the single-tensor path's ops on the flat tensors."""
        g = self.group
        beta1, beta2 = g["betas"]
        lr, eps = float(g["lr"]), g["eps"]
        self.steps += 1
        if _FUSED_ADAM:
            # What Adam(fused=True) runs: the same update in one pass over memory (instead of seven).
            torch._fused_adam_(
                [self.flat],
                [self.grad],
                [self.exp_avg],
                [self.exp_avg_sq],
                [],
                [self.steps[0]],
                lr=lr,
                beta1=beta1,
                beta2=beta2,
                weight_decay=0.0,
                eps=eps,
                amsgrad=False,
                maximize=False,
            )
            return
        step = float(self.steps[0])
        self.exp_avg.lerp_(self.grad, 1 - beta1)
        self.exp_avg_sq.mul_(beta2).addcmul_(self.grad, self.grad, value=1 - beta2)
        bias_correction1 = 1 - beta1**step
        bias_correction2 = 1 - beta2**step
        step_size = lr / bias_correction1
        bias_correction2_sqrt = bias_correction2**0.5
        denom = torch.sqrt(self.exp_avg_sq).div_(bias_correction2_sqrt).add_(eps)
        self.flat.addcdiv_(self.exp_avg, denom, value=-step_size)


def _mlp_linears(seq: nn.Module, what: str) -> list[nn.Linear]:
    """The Linear layers of ``Linear, ReLU, Linear, ReLU, ...`` (SB3's ``create_mlp`` with ReLU)."""
    mods = list(seq.children()) if isinstance(seq, nn.Sequential) else None
    if not mods:
        raise _Unsupported(f"{what}: not a non-empty nn.Sequential")
    linears = mods[0::2]
    acts = mods[1::2]
    if not all(type(m) is nn.Linear for m in linears) or not all(type(m) is nn.ReLU for m in acts):
        raise _Unsupported(f"{what}: only Linear/ReLU MLPs are supported")
    return linears


# --- the fast step -------------------------------------------------------------------------------


class _FastStep:
    """The packed networks and reusable batch buffers of one model."""

    def __init__(self, model: SAC):
        if model.use_sde:
            raise _Unsupported("gSDE")
        if getattr(model, "_vec_normalize_env", None) is not None:
            raise _Unsupported("VecNormalize")
        if getattr(model, "n_steps", 1) != 1:
            raise _Unsupported("n-step returns")
        buf = model.replay_buffer
        if type(buf) is not ReplayBuffer or buf.optimize_memory_usage:
            raise _Unsupported(f"replay buffer {type(buf).__name__} (only a plain ReplayBuffer)")
        policy, actor, critic, target = model.policy, model.actor, model.critic, model.critic_target
        if model.batch_norm_stats or model.batch_norm_stats_target:
            raise _Unsupported("batch-norm statistics")
        if getattr(critic, "share_features_extractor", False):
            raise _Unsupported("a features extractor shared by actor and critic")
        obs_space = model.observation_space
        if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
            raise _Unsupported("observations that are not a flat Box")
        for fe in (actor.features_extractor, critic.features_extractor, target.features_extractor):
            if type(fe) is not FlattenExtractor:
                raise _Unsupported(f"features extractor {type(fe).__name__}")
        if not isinstance(model.action_space, spaces.Box):
            raise _Unsupported("non-Box actions")
        if type(actor.mu) is not nn.Linear or type(actor.log_std) is not nn.Linear:
            raise _Unsupported("actor heads that are not Linear layers")
        self.policy, self.actor, self.critic, self.target = policy, actor, critic, target
        self.D = int(obs_space.shape[0])
        self.A = int(np.prod(model.action_space.shape))

        # Actor: latent layers, then the mu and log_std heads side by side (one (2A, H) matrix).
        self.actor_linears = _mlp_linears(actor.latent_pi, "actor")
        heads = [actor.mu.weight, actor.log_std.weight, actor.mu.bias, actor.log_std.bias]
        actor_params = [t for lin in self.actor_linears for t in (lin.weight, lin.bias)] + heads
        if {id(p) for p in actor.parameters()} != {id(p) for p in actor_params}:
            raise _Unsupported("actor parameters beyond its MLP and heads")

        # Critic and target: layer k of every Q-network consecutive (stacked weights, then biases).
        def critic_layout(c) -> tuple[list[torch.Tensor], list[tuple[int, int]], int]:
            nets = [_mlp_linears(q, "critic") for q in c.q_networks]
            shapes = {tuple((lin.in_features, lin.out_features) for lin in net) for net in nets}
            if len(shapes) != 1 or nets[0][-1].out_features != 1 or len(nets[0]) < 2:
                raise _Unsupported("critics with different or non-standard architectures")
            params = []
            for k in range(len(nets[0])):
                params += [net[k].weight for net in nets] + [net[k].bias for net in nets]
            if {id(p) for p in c.parameters()} != {id(p) for p in params}:
                raise _Unsupported("critic parameters beyond its MLPs")
            return params, list(shapes.pop()), len(nets)

        critic_params, self.sizes, self.C = critic_layout(critic)
        target_params, target_sizes, target_count = critic_layout(target)
        if (target_sizes, target_count) != (self.sizes, self.C):
            raise _Unsupported("target critics that differ from the critics")
        if self.sizes[0][0] != self.D + self.A:
            raise _Unsupported("critic input is not observation + action")
        self._bind_buffer(buf)  # checks the buffer's arrays (before anything is repacked)

        # Everything is supported: move the parameters and optimiser states into flat buffers.
        self.pa = _Packed(actor_params, actor.optimizer)
        self.pc = _Packed(critic_params, critic.optimizer)
        # The target has no optimiser: a flat buffer with its parameters as views.
        self.target_params = target_params
        self.target_flat = torch.empty(self.pc.flat.numel())
        for i, p in enumerate(target_params):
            view = self.pc.view(self.target_flat, i)
            view.copy_(p.detach())
            p.data = view
        self._target_check = tuple(p.data_ptr() for p in target_params)
        # Entropy coefficient: learned (its log, with its own Adam) or fixed.
        self.pe = None
        if model.ent_coef_optimizer is not None:
            self.pe = _Packed([model.log_ent_coef], model.ent_coef_optimizer)
        self.model = model
        self.batch = -1
        # Views of the flat buffers, layer by layer (made once: views of views cost Python time).
        self.actor_w, self.actor_g = self.actor_layers(self.pa.flat), self.actor_layers(self.pa.grad)
        self.critic_w, self.critic_g = self.critic_layers(self.pc.flat), self.critic_layers(self.pc.grad)
        self.target_w = self.critic_layers(self.target_flat)
        self.critic_w_act = self.critic_w[0][0][:, self.D :]  # first-layer columns of the action
        # bfloat16 products: low-precision copies of the hidden layers (the output layers are the
        # float32 views themselves), refreshed from the float32 parameters before each use.
        self.compute_dtype = getattr(model, "compute_dtype", "float32")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"compute_dtype must be one of {sorted(COMPUTE_DTYPES)}, not {self.compute_dtype!r}")
        self.low = COMPUTE_DTYPES[self.compute_dtype]
        if self.low is not None:
            self.actor_low = self._low_copies(self.actor_w)
            self.critic_low = self._low_copies(self.critic_w)
            self.target_low = self._low_copies(self.target_w)
            self.critic_low_act = self.critic_low[0][0][:, self.D :]

    def _low_copies(self, layers):
        """``layers`` with every layer but the last as a copy in the low-precision dtype."""
        return [(w.to(self.low), b.to(self.low)) for w, b in layers[:-1]] + [layers[-1]]

    @staticmethod
    def _refresh(low, layers) -> None:
        """Copy the float32 weights of ``layers`` into their low-precision copies ``low``."""
        for (lw, lb), (w, b) in zip(low[:-1], layers[:-1]):
            lw.copy_(w)
            lb.copy_(b)

    # -- layout views --
    def actor_layers(self, buf: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        pa = self.pa
        out = [(pa.view(buf, 2 * k), pa.view(buf, 2 * k + 1)) for k in range(len(self.actor_linears))]
        n = 2 * len(self.actor_linears)
        hidden = self.actor_linears[-1].out_features
        out.append((pa.span(buf, n, 2, (2 * self.A, hidden)), pa.span(buf, n + 2, 2, (2 * self.A,))))
        return out

    def critic_layers(self, buf: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Layer 0: ``(C*H, D+A)`` and ``(C*H, 1)``; layer k > 0: ``(C, out, in)`` and ``(C, out, 1)``."""
        C, pc, out = self.C, self.pc, []
        for k, (n_in, n_out) in enumerate(self.sizes):
            first = 2 * C * k
            if k == 0:
                out.append((pc.span(buf, first, C, (C * n_out, n_in)), pc.span(buf, first + C, C, (C * n_out, 1))))
            else:
                out.append((pc.span(buf, first, C, (C, n_out, n_in)), pc.span(buf, first + C, C, (C, n_out, 1))))
        return out

    def _bind_buffer(self, buf: ReplayBuffer) -> None:
        fields = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
        arrays = [getattr(buf, f) for f in fields]
        if any(a.dtype != np.float32 for a in arrays) or not all(a.flags.c_contiguous for a in arrays):
            raise _Unsupported("replay buffer arrays that are not contiguous float32")
        self.buffer = buf
        self._arrays = arrays
        rows = buf.buffer_size * buf.n_envs
        self.t_obs = torch.from_numpy(buf.observations).view(rows, self.D)
        self.t_next = torch.from_numpy(buf.next_observations).view(rows, self.D)
        self.t_act = torch.from_numpy(buf.actions).view(rows, self.A)
        self.t_rew = torch.from_numpy(buf.rewards).view(rows)
        self.t_done = torch.from_numpy(buf.dones).view(rows)
        self.t_timeout = torch.from_numpy(buf.timeouts).view(rows)

    def intact(self) -> bool:
        m = self.model
        buf = m.replay_buffer
        pe = self.pe
        return (
            m.policy is self.policy
            and m.actor is self.actor
            and m.critic is self.critic
            and m.critic_target is self.target
            and self.pa.optimizer is m.actor.optimizer
            and self.pc.optimizer is m.critic.optimizer
            and self.pa.intact()
            and self.pc.intact()
            and (
                pe is None
                if m.ent_coef_optimizer is None
                else pe is not None
                and pe.optimizer is m.ent_coef_optimizer
                and pe.params[0] is m.log_ent_coef
                and pe.intact()
            )
            and tuple(p.data_ptr() for p in self.target_params) == self._target_check
            and buf is self.buffer
            and getattr(m, "compute_dtype", "float32") == self.compute_dtype
            and all(
                getattr(buf, f) is a
                for f, a in zip(
                    ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"), self._arrays
                )
            )
        )

    def _alloc(self, B: int) -> None:
        self.batch = B
        self.obs2 = torch.empty(2 * B, self.D)  # rows [0, B): obs, [B, 2B): next_obs
        self.eps2 = torch.empty(2 * B, self.A)
        self.act = torch.empty(B, self.A)
        self.rew = torch.empty(B)
        self.done = torch.empty(B)
        self.timeout = torch.empty(B)
        self.d_heads = torch.empty(B, 2 * self.A)
        hidden = self.sizes[0][1]
        grad_dtype = self.low or torch.float32  # the first layer's weight-gradient products
        self.gw_obs = torch.empty(self.C * hidden, self.D, dtype=grad_dtype)
        self.gw_act = torch.empty(self.C * hidden, self.A, dtype=grad_dtype)
        if self.low is not None:
            self.obs2_low = torch.empty(2 * B, self.D, dtype=self.low)

    # -- one gradient step --
    def step(
        self,
        B: int,
        gamma: float,
        tau: float,
        target_entropy: float,
        update_target: bool,
        ent_coef_tensor: torch.Tensor | None,
        mark=None,
    ) -> tuple[torch.Tensor, ...]:
        """One SAC gradient step on a batch of ``B``; ``mark(name)``, if given, is called after each
        part (the profile of ``benchmarks/sac_step.py``)."""
        mark = mark or _no_mark
        if self.batch != B:
            self._alloc(B)
        A, C = self.A, self.C
        buf = self.buffer

        # Replay sample: SB3's two randint calls, then gathers straight into the batch tensors.
        upper = buf.buffer_size if buf.full else buf.pos
        batch_inds = np.random.randint(0, upper, size=B)
        env_inds = np.random.randint(0, high=buf.n_envs, size=(B,))
        rows = torch.from_numpy(batch_inds * buf.n_envs + env_inds)
        obs, next_obs = self.obs2[:B], self.obs2[B:]
        torch.index_select(self.t_obs, 0, rows, out=obs)
        torch.index_select(self.t_next, 0, rows, out=next_obs)
        torch.index_select(self.t_act, 0, rows, out=self.act)
        torch.index_select(self.t_rew, 0, rows, out=self.rew)
        torch.index_select(self.t_done, 0, rows, out=self.done)
        torch.index_select(self.t_timeout, 0, rows, out=self.timeout)
        dones = self.done * (1 - self.timeout)

        # SB3's draws: actor on obs, then actor on next_obs (Normal.rsample: empty(shape).normal_()).
        self.eps2[:B].normal_()
        self.eps2[B:].normal_()
        mark("replay sample + noise")

        low = self.low
        if low is None:
            alayers, clayers, tlayers, obs2 = self.actor_w, self.critic_w, self.target_w, self.obs2
        else:  # bfloat16 products: this step's copies of the weights and the observations
            alayers, clayers, tlayers = self.actor_low, self.critic_low, self.target_low
            self._refresh(alayers, self.actor_w)
            self._refresh(clayers, self.critic_w)
            self._refresh(tlayers, self.target_w)
            obs2 = self.obs2_low.copy_(self.obs2)
            mark("bfloat16 copies")
        obs_in, next_obs_in = obs2[:B], obs2[B:]
        act_in = self.act if low is None else self.act.to(low)

        with torch.no_grad():
            # Actor forward on obs and next_obs at once (the actor's weights are the same for both).
            h = obs2
            acts = [h]
            for w, b in alayers[:-1]:
                h = torch.addmm(b, h, w.t()).relu_()
                acts.append(h)
            w, b = alayers[-1]
            ms = torch.addmm(b, h.to(w.dtype), w.t())
            mu, raw_log_std = ms[:, :A], ms[:, A:]
            log_std = raw_log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
            std = log_std.exp()
            gauss = mu + self.eps2 * std
            action = gauss.tanh()
            log_prob = (-((gauss - mu) ** 2) / (2 * std**2) - std.log() - _LOG_SQRT_2PI).sum(dim=1)
            log_prob -= torch.log(1 - action**2 + _SQUASH_EPS).sum(dim=1)
            a_pi, lp_pi = action[:B], log_prob[:B]
            next_a, next_lp = action[B:], log_prob[B:]
            mark("actor forward (obs + next_obs)")

            # Entropy coefficient (its value before this step's update is used below, as in SB3).
            if self.pe is not None:
                log_alpha = self.pe.flat
                alpha = torch.exp(log_alpha)
                lp_target = lp_pi + target_entropy
                ent_loss = -(log_alpha * lp_target).mean()
                torch.mean(lp_target, dim=0, keepdim=True, out=self.pe.grad).neg_()
                self.pe.adam_step()
            else:
                alpha = ent_coef_tensor
                ent_loss = None
            mark("entropy coefficient (loss, Adam)")

            # Target: min over target critics at (next_obs, next action) minus the entropy term.
            next_q = self._critic_forward(tlayers, next_obs_in, next_a.to(obs2.dtype))[0]
            next_q = next_q.min(dim=0).values.view(B) - alpha * next_lp
            target_q = self.rew + (1 - dones) * gamma * next_q
            mark("target critics forward")

            # Critic loss and its gradient.
            q, hidden = self._critic_forward(clayers, obs_in, act_in, keep=True)
            diff = q.view(C, B) - target_q
            critic_loss = 0.5 * (diff * diff).mean(dim=1).sum()
            mark("critics forward (critic loss)")
            self._critic_backward(clayers, diff.view(C, 1, B) * (1.0 / B), hidden, obs_in, act_in)
            mark("critics backward")
            self.pc.adam_step()
            if low is not None:
                self._refresh(clayers, self.critic_w)  # the actor loss reads the updated critics
            mark("critic Adam")

            # Actor loss: min over the updated critics at (obs, a_pi); gradient to the action only.
            q_pi, hidden = self._critic_forward(clayers, obs_in, a_pi.to(obs2.dtype), keep=True)
            min_q, argmin = q_pi.min(dim=0)
            actor_loss = (alpha * lp_pi - min_q.view(B)).mean()
            mark("critics forward (actor loss)")
            dq = torch.zeros_like(q_pi).scatter_(0, argmin.unsqueeze(0), -1.0 / B)
            d_action = self._critic_backward(clayers, dq, hidden)
            mark("critics backward to the action")
            self._actor_backward(d_action, alpha / B, acts, alayers, a_pi, self.eps2[:B], std[:B], raw_log_std[:B])
            mark("actor backward")
            self.pa.adam_step()
            mark("actor Adam")

            if update_target:
                self.target_flat.mul_(1 - tau)
                torch.add(self.target_flat, self.pc.flat, alpha=tau, out=self.target_flat)
            mark("target Polyak update")
        return critic_loss, actor_loss, alpha, ent_loss

    def _critic_forward(self, layers, obs: torch.Tensor, actions: torch.Tensor, keep: bool = False):
        """Q-values ``(C, 1, B)`` of all critics (``layers``: critic or target) at ``(obs, actions)``,
        feature-major (hidden ``(C, H, B)``). The first layer's weight splits into its observation and
        action columns (SB3 multiplies the concatenated input: the same sums, without concatenating)."""
        C, B, D = self.C, obs.shape[0], self.D
        w, b = layers[0]
        z = torch.addmm(b, w[:, :D], obs.t()).addmm_(w[:, D:], actions.t())
        h = z.relu_().view(C, -1, B)
        hidden = [h]
        for w, b in layers[1:-1]:
            h = torch.baddbmm(b, w, h).relu_()
            hidden.append(h)
        w, b = layers[-1]
        return torch.baddbmm(b, w, h.to(w.dtype)), (hidden if keep else None)

    def _critic_backward(
        self,
        layers,
        dq: torch.Tensor,
        hidden: list[torch.Tensor],
        obs: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
    ):
        """Back-propagate ``dq`` ``(C, 1, B)`` through ``layers`` (the critics, or their bfloat16
        copies). With the input ``(obs, actions)``: write the critic's float32 weight gradients.
        Without: return the float32 gradient with respect to the action ``(B, A)`` only."""
        grads = self.critic_g if obs is not None else None
        d = dq
        for k in range(len(layers) - 1, 0, -1):
            w = layers[k][0]
            d = d.to(w.dtype)  # a no-op in float32; bfloat16 below the output layer
            h = hidden[k - 1]
            h = h if h.dtype == d.dtype else h.to(d.dtype)
            if grads is not None:
                if grads[k][0].dtype == d.dtype:
                    torch.bmm(d, h.transpose(1, 2), out=grads[k][0])
                    torch.sum(d, dim=2, keepdim=True, out=grads[k][1])
                else:
                    grads[k][0].copy_(torch.bmm(d, h.transpose(1, 2)))
                    grads[k][1].copy_(d.sum(dim=2, keepdim=True, dtype=torch.float32))
            # The output layer (one unit): an outer product, cheaper as a broadcast than as a bmm.
            back = w.transpose(1, 2) * d if w.shape[1] == 1 else torch.bmm(w.transpose(1, 2), d)
            d = torch.ops.aten.threshold_backward(back, h, 0)
        d = d.view(-1, d.shape[-1])  # (C*H, B)
        if grads is not None:
            d = d.to(obs.dtype)
            # Into contiguous products first: written straight into the (C*H, D + A) gradient,
            # whose rows are D + A = 987 floats apart on 8p4z, the product ran 1.5x slower.
            gw = grads[0][0]
            gw[:, : self.D] = torch.mm(d, obs, out=self.gw_obs)
            gw[:, self.D :] = torch.mm(d, actions, out=self.gw_act)
            if d.dtype == grads[0][1].dtype:
                torch.sum(d, dim=1, keepdim=True, out=grads[0][1])
            else:
                grads[0][1].copy_(d.sum(dim=1, keepdim=True, dtype=torch.float32))
            return None
        w_act = self.critic_w_act if layers is self.critic_w else self.critic_low_act
        return torch.mm(d.to(w_act.dtype).t(), w_act).to(torch.float32)

    def _actor_backward(self, d_action, c, acts, alayers, action, eps, std, raw_log_std) -> None:
        """Gradient of ``mean(alpha * log_prob - min_q)`` into the actor's flat gradient; ``c`` is
        ``alpha / B`` (d loss / d log_prob per row), ``d_action`` is d loss / d action."""
        A, B = self.A, action.shape[0]
        one_minus_a2 = 1 - action**2
        # log_prob's squash term -sum log(1 - a^2 + eps), then tanh's derivative (1 - a^2).
        d_gauss = (d_action + c * (2 * action) / (one_minus_a2 + _SQUASH_EPS)) * one_minus_a2
        d_heads = self.d_heads
        d_heads[:, :A] = d_gauss  # d mu
        # d log_std = (d_gauss * eps - c / std) * std; clamp passes the gradient inside its bounds only.
        inside = (raw_log_std >= LOG_STD_MIN) & (raw_log_std <= LOG_STD_MAX)
        d_heads[:, A:] = (d_gauss * eps * std - c) * inside
        grads = self.actor_g
        d = d_heads
        for k in range(len(alayers) - 1, -1, -1):
            w = alayers[k][0]
            d = d.to(w.dtype)  # a no-op in float32; bfloat16 below the heads
            x = acts[k][:B]
            x = x if x.dtype == d.dtype else x.to(d.dtype)
            if grads[k][0].dtype == d.dtype:
                torch.mm(d.t(), x, out=grads[k][0])
                torch.sum(d, dim=0, out=grads[k][1])
            else:
                grads[k][0].copy_(torch.mm(d.t(), x))
                grads[k][1].copy_(d.sum(dim=0, dtype=torch.float32))
            if k > 0:
                d = torch.ops.aten.threshold_backward(torch.mm(d, w), x, 0)

    # -- acting --
    def act_forward(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """SB3's ``actor(obs, deterministic)`` with the same ops (bit-identical)."""
        h = obs
        for lin in self.actor_linears:
            h = F.relu(F.linear(h, lin.weight, lin.bias))
        mean = F.linear(h, self.actor.mu.weight, self.actor.mu.bias)
        if deterministic:
            return torch.tanh(mean)
        log_std = torch.clamp(F.linear(h, self.actor.log_std.weight, self.actor.log_std.bias), LOG_STD_MIN, LOG_STD_MAX)
        std = torch.ones_like(mean) * log_std.exp()
        eps = torch.empty(mean.shape, dtype=mean.dtype).normal_()
        return torch.tanh(mean + eps * std)


class FastSAC(SAC):
    """stable-baselines3 SAC with a cheaper training and acting step on CPU (module docstring).

    Same constructor, defaults, ``learn``, ``save`` and ``load`` as ``SAC``; saved models are plain
    SB3 SAC models."""

    _fast: _FastStep | None = None
    _fast_refused: tuple[int, int] | None = None  # (policy, replay buffer) the fast step refused
    fast_path: str = "not run yet"  # "fast", or "SB3 (<why the fast step does not apply>)"
    #: The hidden layers' product dtype in the fast training step, a :data:`COMPUTE_DTYPES` name
    #: (not saved: ``model.zip`` stays SB3's; cftool sets it from the run's config).
    compute_dtype: str = "float32"

    def _setup_model(self) -> None:
        super()._setup_model()
        self._fast = None
        self._fast_refused = None

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_fast", "_fast_refused", "fast_path", "compute_dtype"]

    def _fast_step(self) -> _FastStep | None:
        """The packed fast step, (re)built when parameters, optimiser state or replay buffer were
        replaced (``load``, ``set_parameters``, ``load_replay_buffer``); None where it does not apply."""
        fast = self._fast
        if fast is not None and fast.intact():
            return fast
        self._fast = None
        key = (id(self.policy), id(self.replay_buffer))
        if self._fast_refused == key:
            return None
        try:
            if self.device.type != "cpu":
                raise _Unsupported(f"device {self.device} (the fast step is for the CPU)")
            self._fast = _FastStep(self)
        except _Unsupported as exc:
            self._fast_refused = key
            self.fast_path = f"SB3 ({exc})"
            return None
        return self._fast

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        fast = self._fast_step()
        if fast is None:
            return super().train(gradient_steps, batch_size)
        self.fast_path = "fast"
        # No set_training_mode(True): the fast step calls no module, and a ReLU MLP has no mode.
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        ent_coef_losses, ent_coefs, actor_losses, critic_losses = [], [], [], []
        for gradient_step in range(gradient_steps):
            critic_loss, actor_loss, alpha, ent_loss = fast.step(
                batch_size,
                self.gamma,
                self.tau,
                float(self.target_entropy),
                gradient_step % self.target_update_interval == 0,
                None if self.ent_coef_optimizer is not None else self.ent_coef_tensor,
            )
            critic_losses.append(critic_loss.item())
            actor_losses.append(actor_loss.item())
            ent_coefs.append(alpha.item())
            if ent_loss is not None:
                ent_coef_losses.append(ent_loss.item())

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if len(ent_coef_losses) > 0:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        shape = self.observation_space.shape
        fast = None
        if (
            isinstance(observation, np.ndarray)
            and observation.dtype == np.float32
            and observation.ndim in (len(shape), len(shape) + 1)
            and observation.shape[-len(shape) :] == shape
        ):
            fast = self._fast_step()
        if fast is None:
            return super().predict(observation, state, episode_start, deterministic)
        if self.policy.training:
            self.policy.set_training_mode(False)
        vectorized = observation.ndim == len(shape) + 1
        obs = torch.as_tensor(observation if vectorized else observation[None])
        with torch.no_grad():
            actions = fast.act_forward(obs, deterministic)
        actions = actions.numpy().reshape((-1, *self.action_space.shape))
        actions = self.policy.unscale_action(actions)  # SAC's actor always squashes
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, state
