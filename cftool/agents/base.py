"""The policy interface every agent implements, and the simple baselines.

A policy follows stable-baselines3's ``predict`` signature, so an SB3 model *is* a policy::

    actions, state = policy.predict(observation, state, episode_start, deterministic=True)

``observation`` is ``[K, obs_dim]`` float32 (K filters at once), ``actions`` ``[K, m]`` in [−1, 1];
``episode_start`` ``[K]`` bool marks sub-environments that begin a new episode (recurrent policies
reset their ``state`` there). Baselines that are allowed the hidden true state (the oracle) set
``uses_true_state = True``; the runner then calls ``observe_true_state(info)`` with the batched
``info`` arrays (``offsets``, ``qu``, ``port_scale``, ``parasitic``, ``drift_mhz``) before ``predict``.
No learning agent may use it.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from cftool.spec import FilterSpec


@runtime_checkable
class Policy(Protocol):
    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]: ...


class RandomPolicy:
    """Uniform random screw turns in [−1, 1]^m (seeded)."""

    uses_true_state = False

    def __init__(self, spec: FilterSpec, seed: int = 0):
        self.n_screws = spec.n_screws
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        k = np.asarray(observation).shape[0]
        return self.rng.uniform(-1.0, 1.0, (k, self.n_screws)).astype(np.float32), state


class ZeroPolicy:
    """Never touches a screw: measures whether the untouched detuned filter ever meets the spec."""

    uses_true_state = False

    def __init__(self, spec: FilterSpec, seed: int = 0):
        self.n_screws = spec.n_screws

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.zeros((np.asarray(observation).shape[0], self.n_screws), dtype=np.float32), state


class ReturnToTunedPolicy:
    """Turns every screw back to its tuned angle θ* (knows the true offsets; a calibration baseline).

    Shows how much of the task is undoing the detuning: with varying non-tunables the tuned setting
    differs per instance, so returning to θ* is not always enough.
    """

    uses_true_state = True

    def __init__(self, spec: FilterSpec, seed: int = 0):
        self.offsets: np.ndarray | None = None

    def observe_true_state(self, info: dict[str, np.ndarray]) -> None:
        self.offsets = np.asarray(info["offsets"])

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.clip(-self.offsets, -1.0, 1.0).astype(np.float32), state


BASELINES = {"random": RandomPolicy, "zero": ZeroPolicy, "tuned-angles": ReturnToTunedPolicy}
#: Every policy name :func:`make_policy` knows.
POLICY_NAMES = (*BASELINES, "oracle", "extract")


def make_policy(name: str, spec: FilterSpec, seed: int = 0):
    """A baseline by name: ``random``, ``zero``, ``tuned-angles``, ``oracle`` or ``extract``.

    ``extract`` is the classical model-based tuner (coupling-matrix extraction,
    :class:`cftool.agents.extract.ExtractionPolicy`); it sees only the observation.
    """
    if name == "oracle":
        from cftool.agents.oracle import OraclePolicy

        return OraclePolicy(spec, seed=seed)
    if name == "extract":
        from cftool.agents.extract import ExtractionPolicy

        return ExtractionPolicy(spec, seed=seed)
    try:
        return BASELINES[name](spec, seed=seed)
    except KeyError:
        raise ValueError(f"unknown policy {name!r}; expected one of: {', '.join(POLICY_NAMES)}") from None
