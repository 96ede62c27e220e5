"""Configuration dataclasses ↔ plain data: one helper for every agent's config.

Every training command describes its run with a (possibly nested) dataclass. These functions turn
such a dataclass into

* :func:`config_to_dict`: nested plain data (dicts, lists, str/int/float/bool/None) for YAML/JSON
  artifacts,
* :func:`flatten_config`: a flat ``{"a.b.c": "value"}`` mapping of strings for MLflow params
  (nested dataclasses and dicts joined with ``.``, sequences written as JSON),
* :func:`config_from_dict`: the dataclass back from :func:`config_to_dict`'s output (used by
  ``--resume`` to rebuild the exact configuration of a run), tolerating keys added to the
  dataclass later (they take their defaults).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import types
import typing
from pathlib import PurePath
from typing import Any, Callable, Mapping, TypeVar

T = TypeVar("T")

#: MLflow 3 stores param values of up to 6000 characters (older servers: 500); longer values are cut.
MAX_PARAM_VALUE_LENGTH = 6000


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        items = sorted(value, key=repr) if isinstance(value, (set, frozenset)) else value
        return [_plain(v) for v in items]
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, float):
        return value
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return _plain(value.item())
    return str(value)


def config_to_dict(config: Any) -> dict[str, Any]:
    """A dataclass (nested dataclasses, dicts, sequences, paths, enums) as plain nested data."""
    if not (dataclasses.is_dataclass(config) and not isinstance(config, type)):
        raise TypeError(f"expected a dataclass instance, got {type(config).__name__}")
    return _plain(config)


def _param_text(value: Any) -> str:
    if value is None:
        return "None"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, str):
        return value
    return json.dumps(value, sort_keys=False)


def flatten_config(config: Any, sep: str = ".", prefix: str = "") -> dict[str, str]:
    """Flat ``{"section.key": "text"}`` params of a dataclass (or mapping), e.g. for MLflow.

    Nested dataclasses and mappings become dotted keys; lists/tuples are written as JSON
    (``[256, 256]``), ``None`` as ``"None"``, booleans as ``true``/``false``. Values longer than
    :data:`MAX_PARAM_VALUE_LENGTH` are truncated (ending in ``...``).
    """
    data = (
        config_to_dict(config) if dataclasses.is_dataclass(config) and not isinstance(config, type) else _plain(config)
    )
    if not isinstance(data, dict):
        raise TypeError("flatten_config needs a dataclass instance or a mapping")
    out: dict[str, str] = {}

    def walk(node: Mapping[str, Any], path: str) -> None:
        for key, value in node.items():
            name = f"{path}{sep}{key}" if path else str(key)
            if isinstance(value, dict) and value:
                walk(value, name)
            else:
                text = _param_text(value if not isinstance(value, dict) else {})
                if len(text) > MAX_PARAM_VALUE_LENGTH:
                    text = text[: MAX_PARAM_VALUE_LENGTH - 3] + "..."
                out[name] = text

    walk(data, prefix)
    return out


def _convert(tp: Any, value: Any) -> Any:
    """Rebuild ``value`` (plain data) as type ``tp`` where the annotation says how."""
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        for arg in args:  # first alternative that fits
            try:
                converted = _convert(arg, value)
            except (TypeError, ValueError):
                continue
            if _fits(arg, converted):
                return converted
        return value
    if dataclasses.is_dataclass(tp) and isinstance(value, Mapping):
        return config_from_dict(tp, value)
    if origin in (tuple,) and isinstance(value, (list, tuple)):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v) for v in value)
        if args and len(args) == len(value):
            return tuple(_convert(a, v) for a, v in zip(args, value))
        return tuple(value)
    if origin in (list,) and isinstance(value, (list, tuple)):
        (arg,) = typing.get_args(tp) or (Any,)
        return [_convert(arg, v) for v in value]
    if origin in (dict,) and isinstance(value, Mapping):
        return dict(value)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return tp(value)
    if isinstance(tp, type) and issubclass(tp, PurePath):
        return tp(value)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _fits(tp: Any, value: Any) -> bool:
    origin = typing.get_origin(tp) or tp
    if tp is Any:
        return True
    if origin is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(origin, type):
        return isinstance(value, origin)
    return True


def config_from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
    """The dataclass ``cls`` from :func:`config_to_dict` output; unknown keys are an error,
    missing keys take the field defaults (so configs saved by older versions still load)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s): {', '.join(sorted(unknown))}")
    kwargs = {name: _convert(hints.get(name, Any), value) for name, value in data.items()}
    return cls(**kwargs)


def apply_overrides(config: Any, assignments: list[str] | tuple[str, ...]) -> list[str]:
    """Set dataclass fields from ``KEY=VALUE`` texts (``--set`` on the command line), in place.

    ``KEY`` is a field path as in :func:`flatten_config` (``model.discount``, ``batch_size``);
    ``VALUE`` is read as YAML (``0.9``, ``true``, ``null``, ``[1, 2]``, a bare word is a string) and
    converted to the field's annotated type. Returns the keys set; raises ``ValueError`` with one
    readable line for an unknown key, a missing ``=`` or a value of the wrong type.
    """
    import yaml

    done = []
    for text in assignments:
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set {text!r}: expected KEY=VALUE, e.g. model.discount=0.9")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        set_field(config, key, value, where="--set", shown=raw)
        done.append(key)
    return done


def set_field(config: Any, key: str, value: Any, where: str = "--set", shown: str | None = None) -> None:
    """Set the field at dotted path ``key`` of a (nested) dataclass to ``value``, converted to the
    field's annotated type, in place: the one setter of ``--set``, command-line options and the
    config files' layers (:mod:`cftool.configs`). ``where`` names the source in errors (one line)."""
    *parents, leaf = key.split(".")
    node = config
    for part in parents:
        fields = {f.name for f in dataclasses.fields(node)} if dataclasses.is_dataclass(node) else set()
        if part not in fields or not dataclasses.is_dataclass(getattr(node, part)):
            raise ValueError(f"{where} {key}: {type(node).__name__} has no section {part!r}")
        node = getattr(node, part)
    fields = {f.name: f for f in dataclasses.fields(node)}
    if leaf not in fields or dataclasses.is_dataclass(getattr(node, leaf)):
        known = ", ".join(sorted(n for n in fields if not dataclasses.is_dataclass(getattr(node, n))))
        raise ValueError(f"{where} {key}: unknown field {leaf!r} of {type(node).__name__} (fields: {known})")
    tp = typing.get_type_hints(type(node)).get(leaf, Any)
    if isinstance(value, str) and _accepts_float(tp):  # YAML 1.1 reads 1e-3 as text
        try:
            value = float(value)
        except ValueError:
            pass
    converted = _convert(tp, value)
    if converted is not None and not _fits_annotation(tp, converted):
        raise ValueError(f"{where} {key}={value if shown is None else shown}: expected {_type_text(tp)}")
    setattr(node, leaf, converted)


def _fits_annotation(tp: Any, value: Any) -> bool:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_fits_annotation(a, value) for a in typing.get_args(tp) if a is not type(None))
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return _fits(tp, value)


def _accepts_float(tp: Any) -> bool:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return any(_accepts_float(a) for a in typing.get_args(tp))
    return tp is float


def _type_text(tp: Any) -> str:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _type_text(a) for a in typing.get_args(tp))
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


# --- declarative validation -------------------------------------------------------------------------
# Config dataclasses state their bounds in their annotations (``Annotated[int, at_least(1)]``) and
# their cross-field rules as pydantic ``model_validator``s; :func:`check_config` validates a config
# with pydantic (as :mod:`cftool.spec` validates spec files) and raises one readable line.


def rule(ok: Callable[[Any], bool], message: str | Callable[[Any], str]):
    """A pydantic ``AfterValidator`` that passes None and values for which ``ok`` holds."""
    from pydantic import AfterValidator

    def check(value):
        if value is not None and not ok(value):
            raise ValueError(message(value) if callable(message) else message)
        return value

    return AfterValidator(check)


def at_least(n: int, note: str = ""):
    return rule(lambda v: v >= n, f"must be at least {n}{note}")


def non_negative(note: str = ""):
    return rule(lambda v: v >= 0, f"must be >= 0{note}")


def positive(note: str = ""):
    return rule(lambda v: v > 0, f"must be positive{note}")


def in_unit_interval():
    return rule(lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]")


def one_of(*values: Any, note: str = ""):
    allowed = " or ".join(repr(v) for v in values)
    return rule(lambda v: v in values, lambda v: f"must be {allowed}{note}, not {v!r}")


_ADAPTERS: dict[type, Any] = {}


def check_config(config: Any) -> None:
    """Validate a config dataclass against its annotated bounds and rules (pydantic); raise
    ``ValueError`` with one line, ``field.path message`` for each problem, on the first failure."""
    from pydantic import TypeAdapter, ValidationError

    cls = type(config)
    if cls not in _ADAPTERS:
        _ADAPTERS[cls] = TypeAdapter(cls)
    try:
        _ADAPTERS[cls].validate_python(config_to_dict(config))
    except ValidationError as exc:
        raise ValueError("; ".join(_error_text(err) for err in exc.errors())) from None


def _error_text(err: Mapping[str, Any]) -> str:
    """One problem as text: ``model.kl_balance must be in [0, 1]``; a rule's own sentence as it is."""
    loc = ".".join(str(p) for p in err["loc"])
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "value_error":  # ours: a field's bound ("must …") or a rule's own sentence
        return f"{loc} {msg}" if loc and msg.startswith("must") else msg
    return f"{loc}: {msg[0].lower()}{msg[1:]}" if loc else msg
