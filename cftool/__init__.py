"""cftool: train, evaluate and compare RL agents that tune microwave cavity filters."""

__version__ = "0.1.0"
