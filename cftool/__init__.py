"""cftool: train, evaluate and compare RL agents that tune microwave cavity filters."""

import os as _os

__version__ = "0.1.0"

# Idle OpenMP threads must sleep, not spin: on a busy 2-core machine spinning threads made a SAC
# gradient step 18x slower (590 ms against 33 ms). Set before torch is imported; a user's value wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# Registers the gymnasium ids cftool/CavityFilter-6p2z-v0 and -8p4z-v0 (entry points stay lazy).
from cftool import envs as _envs  # noqa: E402,F401
