"""Filter specifications: the YAML files under ``specs/``, validated on load.

A spec holds everything that defines one filter type: the frequency grid, the masks a tuned filter
must meet, the coupling topology and its nominal (tuned) values, the screw model, the ranges of the
detuning and of the non-tunable parameters, the measurement noise and the episode horizon. A user
adds a filter by writing such a file and passing ``--spec FILE`` wherever ``--filter NAME`` works.

Units: frequencies in MHz, levels in dB, coupling values in the normalised units of the coupling
matrix (``M_ij = BW_ij/BW``), port couplings as ``m = √R``; screw steps are the change of a
parameter per unit action (one unit = 1080° of screw rotation).
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


def _spec_dir() -> Path:
    """The built-in spec folder: the repository's ``specs/``, installed as package ``cftool.specs``."""
    from importlib.resources import files

    try:  # by name: a data folder, not a module cftool depends on (and not a layer of the import contract)
        return Path(str(files("cftool.specs")))
    except ImportError:  # running from a source tree without installing
        return Path(__file__).resolve().parent.parent / "specs"


SPEC_DIR = _spec_dir()
#: Degrees of screw rotation per unit action.
DEGREES_PER_UNIT_ACTION = 1080.0


class SpecError(ValueError):
    """A spec file that cannot be used; the message is one line naming the file and the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Band(_Strict):
    start_mhz: float
    stop_mhz: float

    @model_validator(mode="after")
    def _ordered(self):
        if not self.stop_mhz > self.start_mhz:
            raise ValueError("stop_mhz must be greater than start_mhz")
        return self


class Grid(_Strict):
    start_mhz: float = Field(gt=0)
    stop_mhz: float = Field(gt=0)
    step_mhz: float = Field(gt=0)

    @model_validator(mode="after")
    def _ordered(self):
        if not self.stop_mhz > self.start_mhz:
            raise ValueError("stop_mhz must be greater than start_mhz")
        return self

    @property
    def points(self) -> int:
        return int(round((self.stop_mhz - self.start_mhz) / self.step_mhz)) + 1

    def freq_mhz(self) -> np.ndarray:
        return self.start_mhz + self.step_mhz * np.arange(self.points)


class Mask(_Strict):
    """One requirement: ``parameter`` in dB must stay on the ``bound`` side of ``level_db`` over ``band_mhz``."""

    parameter: Literal["S11", "S21"]
    band_mhz: tuple[float, float]
    bound: Literal["<=", ">="]
    level_db: float

    @property
    def label(self) -> str:
        lo, hi = self.band_mhz
        return f"{self.parameter} {self.bound} {self.level_db:g} dB @ {lo:g}-{hi:g} MHz"


class Topology(_Strict):
    """Which resonators couple (1-based pairs) and where the ports attach."""

    couplings: tuple[tuple[int, int], ...]
    source: int = 1
    load: int | None = None  # default: the last resonator


class Nominal(_Strict):
    """The tuned filter: resonator offsets M_ii, the couplings in topology order, port couplings, Qu."""

    resonators: tuple[float, ...]
    couplings: tuple[float, ...]
    source_coupling: float = Field(gt=0)
    load_coupling: float = Field(gt=0)
    qu: float = Field(gt=0)


class Crosstalk(_Strict):
    coupling_to_resonator: float = Field(0.0, ge=0)  # ΔM_ii per ΔM_ij of a coupling screw, both ends
    resonator_to_coupling: float = Field(0.0, ge=0)  # relative Δk per resonator-screw step, adjacent couplings


class Screws(_Strict):
    """The screw model: p = p_nominal + S·g(θ − θ*), g(d) = d + nonlinearity·d², θ in unit actions."""

    resonator_step: float = Field(gt=0)  # ΔM_ii per unit action
    coupling_step: float = Field(gt=0)  # relative Δ|M_ij| per unit action
    tunable_ports: bool = False
    port_step: float = Field(0.0, ge=0)  # relative Δm per unit action (when tunable)
    crosstalk: Crosstalk = Crosstalk()
    nonlinearity: float = Field(0.0, ge=0)
    end_stop: float = Field(gt=0)  # travel either side of the tuned angle, unit actions


class Detuning(_Strict):
    """Initial detuning of each episode: uniform ± these, converted to screw offsets."""

    resonator: float = Field(ge=0)  # ± ΔM_ii
    coupling: float = Field(ge=0)  # ± relative
    port: float = Field(0.0, ge=0)  # ± relative (tunable ports only)


class NonTunable(_Strict):
    """Per-instance parameters no screw reaches, drawn uniformly at every reset."""

    qu_rel: float = Field(0.0, ge=0, lt=1)  # Qu = nominal·(1 ± qu_rel)
    port_rel: float = Field(0.0, ge=0, lt=1)  # non-tunable port couplings ·(1 ± port_rel)
    parasitic: float = Field(0.0, ge=0)  # ± couplings between resonators |i−j| ≤ 2 outside the topology
    drift_mhz: float = Field(0.0, ge=0)  # ± common shift of every resonance


class Noise(_Strict):
    """Per-step stochasticity: complex Gaussian measurement noise and jitter of the non-tunables."""

    measurement: float = Field(0.0, ge=0)  # std of Re and Im of each S-parameter (1e-3 ≈ −60 dB)
    qu_jitter_rel: float = Field(0.0, ge=0)
    port_jitter_rel: float = Field(0.0, ge=0)
    drift_jitter_mhz: float = Field(0.0, ge=0)


class Episode(_Strict):
    horizon: int = Field(gt=0)
    success_bonus: float = 100.0
    reward_scale: float | None = Field(None, gt=0)  # default: 1/(number of mask points) → −mean violation


class FilterSpec(_Strict):
    """A validated filter specification (see the module docstring for units)."""

    name: str
    description: str = ""
    grid: Grid
    passband: Band
    masks: tuple[Mask, ...]
    topology: Topology
    nominal: Nominal
    screws: Screws
    detuning: Detuning
    non_tunable: NonTunable = NonTunable()
    noise: Noise = Noise()
    episode: Episode

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, ignored_types=(cached_property,))

    @model_validator(mode="after")
    def _consistent(self):
        n = len(self.nominal.resonators)
        if n < 2:
            raise _field_error("nominal.resonators", "a filter needs at least two resonators")
        seen = set()
        for k, (i, j) in enumerate(self.topology.couplings):
            if not (1 <= i <= n and 1 <= j <= n) or i == j:
                raise _field_error(f"topology.couplings.{k}", f"pair ({i}, {j}) is outside resonators 1..{n}")
            if frozenset((i, j)) in seen:
                raise _field_error(f"topology.couplings.{k}", f"pair ({i}, {j}) is listed twice")
            seen.add(frozenset((i, j)))
        if len(self.nominal.couplings) != len(self.topology.couplings):
            raise _field_error(
                "nominal.couplings",
                f"{len(self.nominal.couplings)} values for {len(self.topology.couplings)} topology couplings",
            )
        for name, port in (("topology.source", self.topology.source), ("topology.load", self.topology.load)):
            if port is not None and not 1 <= port <= n:
                raise _field_error(name, f"resonator {port} is outside 1..{n}")
        lo, hi = self.grid.start_mhz, self.grid.stop_mhz
        for name, (a, b) in [("passband", (self.passband.start_mhz, self.passband.stop_mhz))] + [
            (f"masks.{k}.band_mhz", m.band_mhz) for k, m in enumerate(self.masks)
        ]:
            if not (lo <= a < b <= hi):
                raise _field_error(name, f"band {a:g}-{b:g} MHz is outside the grid {lo:g}-{hi:g} MHz")
        if not self.masks:
            raise _field_error("masks", "at least one mask is needed")
        for k, m in enumerate(self.masks):
            f = self.grid.freq_mhz()
            if not np.any((f >= m.band_mhz[0] - 1e-9) & (f <= m.band_mhz[1] + 1e-9)):
                raise _field_error(f"masks.{k}.band_mhz", "no grid point falls inside the band")
        if self.screws.tunable_ports and self.screws.port_step <= 0:
            raise _field_error("screws.port_step", "must be > 0 when screws.tunable_ports is true")
        return self

    # --- derived quantities -------------------------------------------------------------------
    @property
    def n_resonators(self) -> int:
        return len(self.nominal.resonators)

    @property
    def load_index(self) -> int:
        """0-based index of the resonator the load couples to."""
        return (self.topology.load or self.n_resonators) - 1

    @property
    def source_index(self) -> int:
        return self.topology.source - 1

    @property
    def coupling_pairs(self) -> np.ndarray:
        """0-based resonator pairs of the topology couplings, ``[n_couplings, 2]``."""
        return np.asarray(self.topology.couplings, dtype=int).reshape(-1, 2) - 1

    @property
    def n_screws(self) -> int:
        return self.n_resonators + len(self.topology.couplings) + (2 if self.screws.tunable_ports else 0)

    @property
    def screw_names(self) -> list[str]:
        names = [f"R{i + 1}" for i in range(self.n_resonators)]
        names += [f"K{i}-{j}" for i, j in self.topology.couplings]
        if self.screws.tunable_ports:
            names += ["Kin", "Kout"]
        return names

    def freq_hz(self) -> np.ndarray:
        return self.grid.freq_mhz() * 1e6

    @property
    def f0_hz(self) -> float:
        """Geometric centre of the passband, in Hz."""
        return float(np.sqrt(self.passband.start_mhz * self.passband.stop_mhz) * 1e6)

    @property
    def bw_hz(self) -> float:
        return float((self.passband.stop_mhz - self.passband.start_mhz) * 1e6)

    @property
    def obs_dim(self) -> int:
        return 8 * self.grid.points

    def mask_point_masks(self) -> np.ndarray:
        """Boolean ``[n_masks, freq]``: which grid points each mask constrains."""
        f = self.grid.freq_mhz()
        return np.stack([(f >= m.band_mhz[0] - 1e-9) & (f <= m.band_mhz[1] + 1e-9) for m in self.masks])

    def nominal_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tuned filter as (M ``[N, N]``, m_S ``[N]``, m_L ``[N]``)."""
        n = self.n_resonators
        M = np.diag(np.asarray(self.nominal.resonators, dtype=float))
        for (i, j), value in zip(self.coupling_pairs, self.nominal.couplings):
            M[i, j] = M[j, i] = value
        m_s, m_l = np.zeros(n), np.zeros(n)
        m_s[self.source_index] = self.nominal.source_coupling
        m_l[self.load_index] = self.nominal.load_coupling
        return M, m_s, m_l


def _field_error(field: str, message: str) -> ValueError:
    return ValueError(f"[{field}] {message}")


def builtin_filters() -> list[str]:
    """Names of the spec files shipped in ``specs/``."""
    return sorted(p.stem for p in SPEC_DIR.glob("*.yaml"))


def load_spec(path: str | Path) -> FilterSpec:
    """Load and validate a spec file; raises :class:`SpecError` with one line naming file and field."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SpecError(f"{path}: no such spec file") from None
    except UnicodeDecodeError as exc:  # a binary file (an image, an archive) given as --spec
        raise SpecError(f"{path}: not a text file (byte {exc.start} is not UTF-8); a spec file is YAML text") from None
    except (OSError, yaml.YAMLError) as exc:
        raise SpecError(f"{path}: not readable YAML ({' '.join(str(exc).split())})") from None
    if not isinstance(raw, dict):
        raise SpecError(f"{path}: a spec file must be a YAML mapping")
    try:
        return FilterSpec.model_validate(_tuples(raw))
    except ValidationError as exc:
        raise SpecError(f"{path}: {_validation_message(exc)}") from None


def _tuples(value):
    """YAML gives lists; the strict models take tuples for fixed-size sequences."""
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def _validation_message(exc: ValidationError) -> str:
    """The first error of a spec file's validation, as ``field 'loc': message (and N more)``; a
    misspelt key is named with its close match (:func:`_unknown_key`)."""
    errors = exc.errors()
    unknown = next((e for e in errors if e["type"] == "extra_forbidden"), None)
    if unknown is not None:  # a misspelt key also makes its right spelling "missing": name the typo
        return _unknown_key(unknown["loc"], errors)
    err = errors[0]
    loc = ".".join(str(p) for p in err["loc"])
    msg = err["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    if msg.startswith("[") and "] " in msg:  # our own field errors carry their field
        field, msg = msg[1:].split("] ", 1)
        loc = field
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"field '{loc}': {msg}{more}" if loc else f"{msg}{more}"


def _unknown_key(loc: tuple, errors: list[dict]) -> str:
    """``field 'maskz': unknown key (did you mean 'masks'?)``: the closest key the model takes at
    that place, preferring one reported missing there; a missing key so explained is not counted
    among the other errors."""
    import difflib

    parent, key = tuple(loc[:-1]), str(loc[-1])
    missing = [str(e["loc"][-1]) for e in errors if e["type"] == "missing" and tuple(e["loc"][:-1]) == parent]
    close = difflib.get_close_matches(key, missing, n=1, cutoff=0.6) or difflib.get_close_matches(
        key, [k for k in _keys_at(parent) if k != key], n=1, cutoff=0.6
    )
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    explained = {(*parent, close[0])} if close and close[0] in missing else set()
    others = sum(1 for e in errors if tuple(e["loc"]) not in explained | {tuple(loc)})
    more = f" (and {others} more)" if others else ""
    return f"field '{'.'.join(str(p) for p in loc)}': unknown key{hint}{more}"


def _keys_at(loc: tuple) -> list[str]:
    """The keys the spec model takes at ``loc`` (e.g. ``("masks", 0)``: a mask's keys); [] if unknown."""
    import typing

    model: type[BaseModel] = FilterSpec
    for part in loc:
        if isinstance(part, int):
            continue  # an item of a tuple field: its model was found with the field
        field = model.model_fields.get(str(part))
        if field is None:
            return []
        annotation = field.annotation
        while typing.get_args(annotation) and not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            annotation = next((a for a in typing.get_args(annotation) if a is not type(None) and a is not Ellipsis))
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            return []
        model = annotation
    return list(model.model_fields)


def resolve_spec(filter_name: str | None = None, spec_file: str | Path | None = None) -> FilterSpec:
    """The spec for ``--filter NAME`` (a built-in) or ``--spec FILE``; exactly one must be given."""
    if spec_file is not None and filter_name is not None:
        raise SpecError("give either --filter or --spec, not both")
    if spec_file is not None:
        return load_spec(spec_file)
    if filter_name is None:
        raise SpecError(f"give --filter ({', '.join(builtin_filters())}) or --spec FILE")
    path = SPEC_DIR / f"{filter_name}.yaml"
    if not path.is_file():
        raise SpecError(
            f"unknown filter {filter_name!r}; built-in filters: {', '.join(builtin_filters())} (or --spec FILE)"
        )
    return load_spec(path)
