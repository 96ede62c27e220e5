"""One registry of trained-agent kinds: everything `evaluate`, `collect`, `--seeds` and `compare`
need to know about an agent, so that adding a kind touches none of them.

A kind registers itself on import (``cftool.agents.sac``, ``cftool.agents.dreamer``); lookups import
the built-in kinds first. A kind is light to register: its ``load`` imports torch or SB3 when called.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

#: Modules that register the built-in kinds.
BUILTIN_KIND_MODULES = ("cftool.agents.sac", "cftool.agents.dreamer")
BUILTIN_KIND_NAMES = ("sac", "dreamer")


@dataclass(frozen=True)
class AgentKind:
    """A trained-agent kind.

    ``load(model_file, config)`` returns a :class:`cftool.agents.base.Policy` from the kind's model
    file in a checkpoint folder; ``config`` is the run's ``config.json`` as a dict when one is found
    (the run's, or the one beside the checkpoint), else None. ``is_model_file(path)`` recognises a
    single model file given by path. ``variant_of(config)`` is the ``variant`` tag of a run trained
    with ``config`` (a config object or its dict; None for a bare checkpoint).
    """

    name: str  # the ``algorithm`` tag of its runs
    label: str  # for people: "SAC", "Dreamer"
    checkpoint_file: str  # the model file inside each ``checkpoints/step-N/`` folder
    load: Callable[[Path, dict | None], Any]
    is_model_file: Callable[[Path], bool]
    variant_of: Callable[[Any], str]
    config_class: type | None = None  # the RunConfig subclass of its training runs
    train_command: str | None = None  # the cftool command that trains it
    train_module: str | None = None  # module with train(config, spec_path, …) and resume(run_ref, …) (TrainResult)
    #: A variant that run names leave out: None, every variant is in the name ("dreamer-learned-seed0");
    #: SAC's "sb3-default": "sac-seed0", and what follows it for the others ("sac-bf16-seed0").
    default_variant: str | None = None
    run_tags: Callable[[Any], dict[str, Any]] = field(default=lambda config: {})  # extra tags of a new run

    def variant_of_config(self, config: Any) -> str:
        return self.variant_of(config)

    def name_part(self, variant: str | None) -> str | None:
        """The part of a run name that says ``variant`` (None: the name leaves it out)."""
        if not variant or variant == self.default_variant:
            return None
        prefix = f"{self.default_variant}-"
        return variant[len(prefix) :] if self.default_variant and variant.startswith(prefix) else variant

    def training(self):
        """The module that trains this kind (imported on first use), or None for a kind that is only loaded."""
        return None if self.train_module is None else importlib.import_module(self.train_module)


_KINDS: dict[str, AgentKind] = {}
_loaded_builtins = False


def register(kind: AgentKind) -> AgentKind:
    """Add (or replace) ``kind``; returns it."""
    _KINDS[kind.name] = kind
    return kind


def unregister(name: str) -> None:
    _KINDS.pop(name, None)


def _builtins() -> None:
    global _loaded_builtins
    if not _loaded_builtins:
        _loaded_builtins = True
        for module in BUILTIN_KIND_MODULES:
            importlib.import_module(module)


def kinds() -> dict[str, AgentKind]:
    """Every registered kind by name: the built-in kinds first (SAC, Dreamer), whatever imported
    first, then the others in the order they registered."""
    _builtins()
    builtin = [k for k in BUILTIN_KIND_NAMES if k in _KINDS]
    return {name: _KINDS[name] for name in builtin + [k for k in _KINDS if k not in builtin]}


def names() -> tuple[str, ...]:
    return tuple(kinds())


def get(name: str | None) -> AgentKind | None:
    """The kind of ``algorithm`` tag ``name``, or None."""
    return kinds().get(name or "")


def detect(path: Path) -> tuple[AgentKind, Path] | None:
    """(kind, model file) of a checkpoint folder or model file, or None when no kind recognises it."""
    all_kinds = kinds().values()
    if path.is_dir():
        for kind in all_kinds:
            if (path / kind.checkpoint_file).is_file():
                return kind, path / kind.checkpoint_file
        return None
    for kind in all_kinds:
        if kind.is_model_file(path):
            return kind, path
    return None
