"""Cavity filter tuning environments; importing this module registers the gymnasium ids.

* ``cftool/CavityFilter-6p2z-v0`` and ``cftool/CavityFilter-8p4z-v0``: one filter
  (:class:`~cftool.envs.single.CavityFilterEnv`); pass ``spec_file=...`` to use any spec.
* ``gym.make_vec(id, num_envs=K, vectorization_mode="vector_entry_point")`` returns the natively
  batched :class:`~cftool.envs.vector.CavityFilterVectorEnv`.
* :func:`~cftool.envs.vector.make_sb3_vec_env` gives the same batched core as a stable-baselines3 VecEnv.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

ENV_IDS = {"6p2z": "cftool/CavityFilter-6p2z-v0", "8p4z": "cftool/CavityFilter-8p4z-v0"}

for _name, _id in ENV_IDS.items():
    if _id not in registry:
        register(
            id=_id,
            entry_point="cftool.envs.single:CavityFilterEnv",
            vector_entry_point="cftool.envs.vector:CavityFilterVectorEnv",
            kwargs={"filter_name": _name},
        )


def __getattr__(name: str):
    # Lazy: importing cftool (and so registering the ids) must not import the environment code.
    if name == "CavityFilterEnv":
        from cftool.envs.single import CavityFilterEnv

        return CavityFilterEnv
    if name == "CavityFilterVectorEnv":
        from cftool.envs.vector import CavityFilterVectorEnv

        return CavityFilterVectorEnv
    if name == "make_sb3_vec_env":
        from cftool.envs.vector import make_sb3_vec_env

        return make_sb3_vec_env
    if name == "TuningCore":
        from cftool.envs.core import TuningCore

        return TuningCore
    raise AttributeError(name)


__all__ = ["ENV_IDS", "CavityFilterEnv", "CavityFilterVectorEnv", "TuningCore", "make_sb3_vec_env"]
