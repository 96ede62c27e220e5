"""Faster execution of the Dreamer update (``model.backend = "fused"``), apart from the algorithm.

The maths are those of :mod:`..rssm`, :mod:`..world_model` and :mod:`..behavior` (the reference
backend, autograd); this package only changes how they run:

* :mod:`.fused`     the posterior loop and the imagination as autograd Functions with hand-written
  backward passes
* :mod:`.overlap`   each update's actor–critic half on a second thread beside the next world-model half
* :mod:`.allocator` glibc keeps freed memory for the next update

:func:`supports` is the one check of what the fused backend covers; a config asking for it where it
does not runs the reference backend (:func:`backend_used`, logged as the run's
``dreamer_backend_used`` tag). Torch is imported by the submodules, not here.
"""

from __future__ import annotations

BACKENDS = ("reference", "fused")


def supports(model) -> bool:
    """Whether the fused backend covers a :class:`~..config.ModelConfig`: Gaussian latents
    (``discrete = 0``) and dynamics gradients (``actor_grad = "dynamics"``)."""
    return model.discrete == 0 and model.actor_grad == "dynamics"


def backend_used(model) -> str:
    """The backend a :class:`~..config.ModelConfig` runs: its ``backend``, or "reference" where the fused
    one does not cover it (:func:`supports`)."""
    return "fused" if model.backend == "fused" and supports(model) else "reference"
