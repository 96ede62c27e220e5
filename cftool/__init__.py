"""cftool: train, evaluate and compare RL agents that tune microwave cavity filters."""

__version__ = "0.1.0"

# Registers the gymnasium ids cftool/CavityFilter-6p2z-v0 and -8p4z-v0 (entry points stay lazy).
from cftool import envs as _envs  # noqa: E402,F401
