"""Dreamer (after DreamerV2) with a learned-variance decoder: the paper's agent (its section 3).

Modules, composed by :class:`~cftool.agents.dreamer.agent.DreamerAgent`:

* :mod:`.config`   :class:`DreamerConfig` (per-filter defaults, a tiny test config)
* :mod:`.networks` MLP encoder, Gaussian decoder (``decoder_std`` learned or fixed), reward and
  optional termination heads
* :mod:`.rssm`     the recurrent state-space model (GRU deterministic state; discrete or Gaussian
  stochastic latents), KL balancing and free nats
* :mod:`.behavior` actor–critic on imagined latent rollouts (tanh-Gaussian actor, critic with a
  slow target, λ-returns, entropy bonus)
* :mod:`.replay`   sequence replay on numpy (one stream per sub-environment), warm start from an
  HDF5 dataset
* :mod:`.train`    the training loop on the batched environment (tracking, evaluation, checkpoints)

Torch is imported by the submodules, not here.
"""

from cftool.agents.dreamer.config import DreamerConfig, default_config, tiny_config

__all__ = ["DreamerConfig", "default_config", "tiny_config"]
