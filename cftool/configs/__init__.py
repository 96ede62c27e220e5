"""Run configurations as data: ``dreamer.yaml`` and ``sac.yaml`` beside this module, and the one
resolver that turns them into a run's config object (for the CLI, ``--resume`` and the Python API).

Each file has a ``defaults`` block (every field of the config), an ``experimental`` block (knobs that
are off, merged into the defaults), ``spec_rules`` (settings that follow the filter's size — its
screws, observation size, mask points — never its name) and named ``presets``. :func:`resolve`
layers them: defaults → spec rules → presets in order → command-line options → ``--set KEY=VALUE``.
This module imports no agent: the config class (``config_file`` names its YAML) is passed in.
"""

from __future__ import annotations

import copy
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping, Sequence

CONFIG_DIR = Path(__file__).resolve().parent
SECTIONS = ("defaults", "experimental", "spec_rules", "presets")
#: What a spec rule may bound (see :func:`spec_quantities`).
QUANTITIES = ("screws", "observation", "mask_points")


@lru_cache(maxsize=None)
def config_data(name: str) -> dict[str, Any]:
    """The parsed ``<name>.yaml`` (cached; treat as read-only)."""
    import yaml

    path = CONFIG_DIR / f"{name}.yaml"
    data = yaml.safe_load(path.read_text())
    unknown = set(data) - set(SECTIONS)
    if unknown or not isinstance(data.get("defaults"), dict):
        raise ValueError(f"{path}: needs a 'defaults' block and only {', '.join(SECTIONS)} (not {sorted(unknown)})")
    for rule in data.get("spec_rules") or []:
        bounds = rule.get("when") or {}
        if set(rule) != {"when", "set"} or set(bounds) - set(QUANTITIES):
            raise ValueError(f"{path}: a spec rule has 'when' ({', '.join(QUANTITIES)}) and 'set': {rule}")
    return data


def flat(mapping: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested blocks as dotted keys: ``{"model": {"units": 32}}`` → ``{"model.units": 32}``."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flat(value, f"{name}."))
        else:
            out[name] = value
    return out


def config_class(kind: Any) -> type:
    """The config dataclass of ``kind``: an AgentKind (its ``config_class``) or the class itself."""
    cls = getattr(kind, "config_class", None) or kind
    if not isinstance(getattr(cls, "config_file", None), str):
        raise TypeError(f"{kind!r} names no config file (a config class with a 'config_file' attribute)")
    return cls


def file_name(kind: Any) -> str:
    """The config file's name for ``kind``: a name (``"dreamer"``) as it is, else its class's ``config_file``."""
    return kind if isinstance(kind, str) else config_class(kind).config_file


def preset_names(kind: Any) -> tuple[str, ...]:
    """The presets of ``kind``'s config file, in the file's order (``kind``: a name, an AgentKind or a class)."""
    return tuple(config_data(file_name(kind)).get("presets") or {})


def spec_quantities(spec: Any) -> dict[str, int]:
    """What a spec rule may bound: ``screws`` (the action size), ``observation`` (its size) and
    ``mask_points`` (grid points under a mask, summed over the masks)."""
    return {
        "screws": int(spec.n_screws),
        "observation": int(spec.obs_dim),
        "mask_points": int(spec.mask_point_masks().sum()),
    }


def _holds(bounds: Mapping[str, Mapping[str, int]], quantities: Mapping[str, int]) -> bool:
    for name, limits in bounds.items():
        value = quantities[name]
        if ("min" in limits and value < limits["min"]) or ("max" in limits and value > limits["max"]):
            return False
    return True


def default_values(kind: Any, spec: Any) -> dict[str, Any]:
    """The dotted ``{key: value}`` of the defaults, the experimental block and the spec rules for ``spec``."""
    data = config_data(file_name(kind))
    values = {**flat(data["defaults"]), **flat(data.get("experimental") or {})}
    quantities = spec_quantities(spec)
    for rule in data.get("spec_rules") or []:
        if _holds(rule["when"], quantities):
            values.update(flat(rule["set"]))
    return values


def load_spec_arg(spec: Any):
    """A FilterSpec as it is; a path to a spec file, or a built-in filter's name, loaded (SpecError: one line)."""
    from cftool.spec import load_spec, resolve_spec

    if hasattr(spec, "n_screws"):
        return spec
    if isinstance(spec, Path) or str(spec).endswith((".yaml", ".yml")):
        return load_spec(spec)
    return resolve_spec(str(spec))


def resolve(
    kind: Any,
    spec: Any = None,
    presets: Sequence[str] = (),
    options: Mapping[str, Any] | None = None,
    sets: Sequence[str] = (),
    base: Any = None,
    validate: bool = True,
) -> Any:
    """The config of a run of ``kind`` (an AgentKind or its config class) on ``spec`` (a FilterSpec,
    a spec file or a built-in filter's name): the file's defaults and spec rules, then ``presets``
    in order, then ``options`` (``{"model.decoder_std": 1.0}``; None means not given), then ``sets``
    (``--set KEY=VALUE`` texts). ``base``: start from this config (a run's own, on ``--resume``)
    instead of the defaults and rules. Raises ValueError (one line) for an unknown preset or key,
    a value of the wrong type or, with ``validate``, a config no run can have."""
    from cftool.config import apply_overrides, set_field

    cls = config_class(kind)
    data = config_data(cls.config_file)
    if base is None:
        spec = load_spec_arg(spec)
        values = default_values(cls, spec)
        config = cls(filter=spec.name, total_steps=values.pop("total_steps"), eval_every=values.pop("eval_every"))
        for key, value in values.items():
            set_field(config, key, value, where=f"{cls.config_file}.yaml:")
    else:
        config = copy.deepcopy(base)
    known = data.get("presets") or {}
    for name in presets:
        if name not in known:
            raise ValueError(f"--preset {name!r}: no such {cls.config_file} preset (presets: {', '.join(known)})")
        for key, value in flat(known[name]).items():
            set_field(config, key, value, where=f"--preset {name}:")
    if presets:
        config.presets = tuple(presets)
    for key, value in (options or {}).items():
        if value is not None:
            set_field(config, key, value, where="option")
    apply_overrides(config, list(sets or ()))
    if validate:
        config.validate()
    return config


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value)
    return str(value)


def _condition(bounds: Mapping[str, Mapping[str, int]]) -> str:
    parts = []
    for name, limits in bounds.items():
        what = name.replace("_", " ")
        if "min" in limits and "max" in limits:
            parts.append(f"{limits['min']}-{limits['max']} {what}")
        elif "min" in limits:
            parts.append(f"{limits['min']} or more {what}")
        else:
            parts.append(f"at most {limits['max']} {what}")
    return " and ".join(parts)


def default_text(kind: Any, key: str, none: str = "none") -> str:
    """The default of ``key`` as ``--help`` shows it, read from the config file alone (no agent, no spec
    is imported): ``32000; 100000 for 14 or more screws`` (``none`` stands for a null default)."""
    data = config_data(file_name(kind))
    values = {**flat(data["defaults"]), **flat(data.get("experimental") or {})}
    if key not in values:
        raise KeyError(f"{key} is not a field of {file_name(kind)}.yaml")
    text = none if values[key] is None else _text(values[key])
    for rule in data.get("spec_rules") or []:
        ruled = flat(rule["set"])
        if key in ruled:
            shown = none if ruled[key] is None else _text(ruled[key])
            text += f"; {shown} for {_condition(rule['when'])}"
    return text
