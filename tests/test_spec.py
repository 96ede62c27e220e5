"""Spec files: the built-in specs load with the documented spaces, and every validation error is one
line naming the file and the field."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import yaml

from cftool.spec import SPEC_DIR, FilterSpec, SpecError, builtin_filters, load_spec, resolve_spec


@pytest.mark.parametrize(
    "name, obs_dim, n_screws, points, n_resonators",
    [("6p2z", 808, 13, 101, 6), ("8p4z", 968, 19, 121, 8)],
)
def test_builtin_specs_load(name, obs_dim, n_screws, points, n_resonators):
    spec = resolve_spec(name)
    assert isinstance(spec, FilterSpec) and spec.name == name
    assert spec == load_spec(SPEC_DIR / f"{name}.yaml")
    assert spec.obs_dim == obs_dim and spec.n_screws == n_screws
    assert spec.grid.points == points and spec.freq_hz().shape == (points,)
    assert spec.n_resonators == n_resonators
    assert len(spec.screw_names) == n_screws and len(set(spec.screw_names)) == n_screws
    M, m_s, m_l = spec.nominal_matrices()
    np.testing.assert_array_equal(M, M.T)
    assert m_s[spec.source_index] > 0 and m_l[spec.load_index] > 0


def test_builtin_filter_names():
    assert {"6p2z", "8p4z"} <= set(builtin_filters())


def test_tunable_ports_add_two_screws():
    assert resolve_spec("8p4z").screw_names[-2:] == ["Kin", "Kout"]
    assert "Kin" not in resolve_spec("6p2z").screw_names


# --- validation errors -------------------------------------------------------------------------


def write_modified(tmp_path: Path, change: Callable[[dict], None], base: str = "6p2z") -> Path:
    """A copy of a built-in spec with ``change`` applied to its parsed YAML, written under ``tmp_path``."""
    raw = yaml.safe_load((SPEC_DIR / f"{base}.yaml").read_text())
    raw = copy.deepcopy(raw)
    change(raw)
    path = tmp_path / f"modified-{base}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def add_coupling_outside(raw: dict) -> None:
    raw["topology"]["couplings"].append([1, 7])  # the filter has resonators 1..6
    raw["nominal"]["couplings"].append(0.1)


CASES = {
    "unknown top-level key": (lambda r: r.__setitem__("colour", "red"), "colour", "unknown key"),
    "unknown nested key": (lambda r: r["nominal"].__setitem__("extra", 1.0), "nominal.extra", "unknown key"),
    "string for a float": (lambda r: r["nominal"].__setitem__("qu", "high"), "nominal.qu", "number"),
    "quoted number for a float": (
        lambda r: r["screws"].__setitem__("resonator_step", "0.3"),
        "screws.resonator_step",
        "number",
    ),
    "coupling outside the topology": (add_coupling_outside, "topology.couplings.7", "outside resonators 1..6"),
    "mask band outside the grid": (
        lambda r: r["masks"][2].__setitem__("band_mhz", [840.0, 884.0]),
        "masks.2.band_mhz",
        "outside the grid",
    ),
    "wrong number of nominal couplings": (
        lambda r: r["nominal"]["couplings"].pop(),
        "nominal.couplings",
        "6 values for 7 topology couplings",
    ),
    "unknown S-parameter": (lambda r: r["masks"][0].__setitem__("parameter", "S33"), "masks.0.parameter", "S11"),
    "negative grid step": (lambda r: r["grid"].__setitem__("step_mhz", -1.0), "grid.step_mhz", "greater than 0"),
    "missing section": (lambda r: r.pop("episode"), "episode", "required"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_validation_error_is_one_line_naming_file_and_field(tmp_path, case):
    change, field, message = CASES[case]
    path = write_modified(tmp_path, change)
    with pytest.raises(SpecError) as info:
        load_spec(path)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(f"{path}: ")
    assert f"field '{field}'" in text
    assert message in text
    # --spec FILE goes through the same loader.
    with pytest.raises(SpecError, match=str(path).replace(".", r"\.")):
        resolve_spec(spec_file=path)


def test_unmodified_copy_loads(tmp_path):
    """The helper itself does not break a spec: an unchanged copy is valid and equal."""
    path = write_modified(tmp_path, lambda raw: None, base="8p4z")
    assert load_spec(path) == resolve_spec("8p4z")


def test_unreadable_yaml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n  grid: {")
    with pytest.raises(SpecError) as info:
        load_spec(bad)
    assert str(bad) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(SpecError, match="no such spec file"):
        load_spec(tmp_path / "missing.yaml")
    not_a_mapping = tmp_path / "list.yaml"
    not_a_mapping.write_text("- 1\n- 2\n")
    with pytest.raises(SpecError, match="mapping"):
        load_spec(not_a_mapping)


def test_resolve_spec_unknown_filter():
    with pytest.raises(SpecError) as info:
        resolve_spec("nosuchfilter")
    text = str(info.value)
    assert "\n" not in text and "nosuchfilter" in text
    assert "6p2z" in text and "8p4z" in text  # says what exists


def test_resolve_spec_needs_exactly_one_source(tmp_path):
    with pytest.raises(SpecError):
        resolve_spec()
    with pytest.raises(SpecError):
        resolve_spec("6p2z", SPEC_DIR / "6p2z.yaml")
