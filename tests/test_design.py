"""The nominal design: the stored nominals meet the design margins, the all-pole filter cannot meet the
rejection masks, the synthesis reproduces the ideal response, the screw tolerances are what they say,
and the spec file writer keeps the rest of the file."""

from __future__ import annotations

import math
import re
import shutil

import numpy as np
import pytest
import yaml

from cftool import design
from cftool.design import (
    chebyshev_prototype,
    design_all_pole,
    evaluate_design,
    generalized_chebyshev_reflection_zeros,
    generalized_chebyshev_response,
    lambda_to_mhz,
    realizable_zero_count,
    screw_tolerance_table,
    single_screw_tolerances,
    synthesize,
    transmission_zeros,
)
from cftool.sim import s_parameters
from cftool.sim.filter import FilterModel
from cftool.sim.masks import MaskEvaluator
from cftool.spec import SPEC_DIR, load_spec, resolve_spec

FILTERS = ["6p2z", "8p4z"]


def nominal_vector(spec) -> np.ndarray:
    n = spec.nominal
    return np.concatenate([n.resonators, n.couplings, [n.source_coupling, n.load_coupling]])


def margins_by_role(spec, margins) -> dict[str, list[float]]:
    """Mask margins (dB) grouped as return loss (S11), insertion loss (S21 ≥) and rejection (S21 ≤)."""
    roles: dict[str, list[float]] = {"return_loss": [], "insertion_loss": [], "rejection": []}
    for mask, margin in zip(spec.masks, margins):
        role = "return_loss" if mask.parameter == "S11" else ("insertion_loss" if mask.bound == ">=" else "rejection")
        roles[role].append(float(margin))
    return roles


# --- the stored nominals --------------------------------------------------------------------------


@pytest.mark.parametrize("name", FILTERS)
def test_stored_nominal_meets_the_design_margins(name):
    """RL ≥ 5 dB better than the S11 mask (25 dB), rejection ≥ 1 dB better, IL ≥ 0.2 dB better, at nominal Qu."""
    spec = resolve_spec(name)
    # On the spec's own grid, as the environment measures it ...
    report = MaskEvaluator(spec).evaluate(FilterModel(spec).nominal_response())
    roles = margins_by_role(spec, report.margin_db[0])
    assert min(roles["return_loss"]) >= 5.0
    assert min(roles["rejection"]) >= 1.0
    assert min(roles["insertion_loss"]) >= 0.2
    # ... and between its points (a 10x finer grid).
    fine = evaluate_design(spec, nominal_vector(spec), oversample=10)
    assert fine.return_loss_db >= 25.0 and fine.return_loss_margin_db >= 5.0
    assert fine.worst_rejection_margin_db >= 1.0
    assert fine.insertion_loss_margin_db >= 0.2


@pytest.mark.parametrize("name", FILTERS)
def test_stored_nominal_is_a_26_db_design(name):
    """Designed for 26 dB: the return loss sits at ~26 dB, equiripple in the interior of the band."""
    spec = resolve_spec(name)
    result = evaluate_design(spec, nominal_vector(spec))
    assert 25.9 <= result.return_loss_db <= 26.1
    interior = result.return_loss_peaks_db[1:-1]
    assert len(interior) == spec.n_resonators - 1
    assert max(interior) - min(interior) < 0.1


@pytest.mark.parametrize("name", FILTERS)
def test_stored_nominal_insertion_loss_holds_at_the_lowest_drawn_qu(name):
    spec = resolve_spec(name)
    low_qu = spec.nominal.qu * (1 - spec.non_tunable.qu_rel)
    result = evaluate_design(spec, nominal_vector(spec), low_qu=low_qu)
    il_mask = next(m.level_db for m in spec.masks if m.parameter == "S21" and m.bound == ">=")
    assert result.insertion_loss_low_qu_db >= il_mask - 0.005


@pytest.mark.parametrize("name", FILTERS)
def test_stored_nominal_places_zeros_on_both_sides(name):
    spec = resolve_spec(name)
    M, _, _ = spec.nominal_matrices()
    zeros = transmission_zeros(M, spec.source_index, spec.load_index)
    assert len(zeros) == realizable_zero_count(spec)
    assert np.abs(zeros.imag).max() < 1e-9
    f = lambda_to_mhz(zeros.real, spec.f0_hz, spec.bw_hz)
    assert (f < spec.passband.start_mhz).sum() == (f > spec.passband.stop_mhz).sum() == len(f) // 2
    # Cross couplings far from 0: the screw model scales coupling steps by the nominal magnitude.
    cross = [abs(k) for (i, j), k in zip(spec.topology.couplings, spec.nominal.couplings) if abs(i - j) != 1]
    assert min(cross) > 0.05


@pytest.mark.parametrize("name", FILTERS)
def test_spec_file_records_the_design(name):
    text = (SPEC_DIR / f"{name}.yaml").read_text()
    assert "provisional" not in text
    assert text.count(design.DESIGN_BLOCK_START) == 1 and text.count(design.DESIGN_BLOCK_END) == 1
    assert f"python -m cftool.design --filter {name} --write" in text
    assert "All-pole" in text and "Single-screw tolerances" in text


# --- the all-pole filter -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", FILTERS)
def test_all_pole_prototype_fails_the_rejection_masks(name):
    """The lossy Chebyshev prototype at the mask's own return loss (20 dB) — the most rejection an
    equiripple all-pole filter of this order has — fails every stopband mask."""
    spec = resolve_spec(name)
    k, m_s, m_l = chebyshev_prototype(spec.n_resonators, 20.0)
    M = np.diag(k, 1) + np.diag(k, -1)
    ports_s, ports_l = np.zeros(spec.n_resonators), np.zeros(spec.n_resonators)
    ports_s[0], ports_l[-1] = m_s, m_l
    s = s_parameters(M, ports_s, ports_l, spec.nominal.qu, spec.f0_hz, spec.bw_hz, spec.freq_hz())
    roles = margins_by_role(spec, MaskEvaluator(spec).evaluate(s).margin_db[0])
    assert max(roles["rejection"]) < -3.0
    assert min(roles["return_loss"]) >= -0.01  # it does meet the passband masks


@pytest.mark.parametrize("name", FILTERS)
def test_optimised_all_pole_filter_fails_the_rejection_masks(name):
    """Optimised like the design (polished at nominal Qu) but without margins and without zeros."""
    spec = resolve_spec(name)
    result = design_all_pole(spec, oversample=5, resolution_db=0.05)
    assert result.all_pole and not result.zeros_mhz
    assert all(abs(k) < 1e-12 for (i, j), k in zip(spec.topology.couplings, result.couplings) if abs(i - j) != 1)
    assert result.return_loss_db >= 20.0 - 1e-3
    assert result.worst_rejection_margin_db < -3.0
    assert max(result.rejection_margin_db.values()) < 0.0


# --- synthesis -------------------------------------------------------------------------------------


def test_reflection_zeros_without_finite_zeros_are_chebyshev_nodes():
    for order in (3, 6, 8):
        k = np.arange(1, order + 1)
        expected = np.sort(np.cos((2 * k - 1) * np.pi / (2 * order)))
        np.testing.assert_allclose(generalized_chebyshev_reflection_zeros(order, []), expected, atol=1e-13)


def test_ideal_all_pole_response_equals_the_prototype():
    order, rl = 6, 26.0
    k, m_s, m_l = chebyshev_prototype(order, rl)
    M = np.diag(k, 1) + np.diag(k, -1)
    ports_s, ports_l = np.zeros(order), np.zeros(order)
    ports_s[0], ports_l[-1] = m_s, m_l
    lam = np.linspace(-4, 4, 801)
    s = s_parameters(M, ports_s, ports_l, np.inf, 900e6, 20e6, lambda_to_mhz(lam, 900e6, 20e6) * 1e6)
    s11, s21 = generalized_chebyshev_response(lam, order, rl)
    np.testing.assert_allclose(np.abs(s.s21[0]) ** 2, s21, atol=1e-10)
    np.testing.assert_allclose(np.abs(s.s11[0]) ** 2, s11, atol=1e-10)


@pytest.mark.parametrize(
    "name, zeros", [("6p2z", [-1.72, 1.68]), ("8p4z", [-2.1, -1.6, 1.6, 2.1])], ids=["6p2z", "8p4z"]
)
def test_synthesis_realises_the_generalized_chebyshev_response(name, zeros):
    spec = resolve_spec(name)
    x, residual = synthesize(spec, 26.0, zeros)
    assert residual < 1e-9
    n, c = spec.n_resonators, len(spec.topology.couplings)
    M = np.diag(x[:n])
    for (i, j), value in zip(spec.coupling_pairs, x[n : n + c]):
        M[i, j] = M[j, i] = value
    m_s, m_l = np.zeros(n), np.zeros(n)
    m_s[spec.source_index], m_l[spec.load_index] = x[-2], x[-1]
    np.testing.assert_allclose(
        np.sort(transmission_zeros(M, spec.source_index, spec.load_index).real), zeros, atol=1e-8
    )
    lam = np.linspace(-4, 4, 1601)
    s = s_parameters(M, m_s, m_l, np.inf, spec.f0_hz, spec.bw_hz, lambda_to_mhz(lam, spec.f0_hz, spec.bw_hz) * 1e6)
    s11, s21 = generalized_chebyshev_response(lam, n, 26.0, zeros)
    np.testing.assert_allclose(np.abs(s.s21[0]) ** 2, s21, atol=1e-9)
    np.testing.assert_allclose(np.abs(s.s11[0]) ** 2, s11, atol=1e-9)


def test_realizable_zero_count():
    assert realizable_zero_count(resolve_spec("6p2z")) == 2
    assert realizable_zero_count(resolve_spec("8p4z")) == 4
    inline = resolve_spec("6p2z")
    topology = inline.topology.model_copy(update={"couplings": inline.topology.couplings[:5]})
    nominal = inline.nominal.model_copy(update={"couplings": inline.nominal.couplings[:5]})
    assert realizable_zero_count(inline.model_copy(update={"topology": topology, "nominal": nominal})) == 0


# --- single-screw tolerances --------------------------------------------------------------------------


@pytest.mark.parametrize("name", FILTERS)
def test_single_screw_tolerances_bracket_the_failure(name):
    spec = resolve_spec(name)
    tolerances = single_screw_tolerances(spec)
    assert list(tolerances) == spec.screw_names
    values = np.array(list(tolerances.values()))
    assert np.all(np.isfinite(values)) and np.all(values > 0)
    assert values.max() <= spec.screws.end_stop

    model, evaluator = FilterModel(spec), MaskEvaluator(spec)
    m = model.n_screws
    eye = np.eye(m)

    def tuned(scale: float) -> np.ndarray:
        """[m, 2]: does the spec hold with screw s alone at ±scale·tolerance_s?"""
        offsets = np.concatenate([eye * values[:, None] * scale, -eye * values[:, None] * scale])
        report = evaluator.evaluate(model.response(offsets, model.nominal_non_tunables(2 * m)))
        return report.tuned.reshape(2, m).T

    assert tuned(1 - 1e-3).all()  # just inside: passes in both directions
    assert (~tuned(1 + 1e-3)).any(axis=1).all()  # just beyond: fails in at least one direction, every screw


def test_tolerance_table_directions_and_degrees():
    spec = resolve_spec("6p2z")
    table = screw_tolerance_table(spec)
    assert [row.name for row in table] == spec.screw_names
    for row in table:
        assert row.tolerance == min(row.positive, row.negative)
        assert row.degrees == pytest.approx(row.tolerance * 1080.0)
        assert row.failing_mask in MaskEvaluator(spec).labels
    # Resonator screws are the tight ones; the cross couplings, with 7 dB of rejection margin, are loose.
    resonators = [row.tolerance for row in table if row.name.startswith("R")]
    cross = [row.tolerance for row in table if row.name in ("K1-3", "K4-6")]
    assert max(resonators) < min(cross)


# --- writing the spec file --------------------------------------------------------------------------


def test_yaml_float_reads_back_as_float():
    for value in (0.0, -0.0, 1e-12, 1.5e-5, -3e-7, 0.000725975, 1.0, 2500.0, 1234567.0, -0.569408):
        text = design._yaml_float(value)
        parsed = yaml.safe_load(f"v: {text}")["v"]
        assert isinstance(parsed, float), text
        assert parsed == pytest.approx(value, rel=1e-5, abs=1e-9)


def test_rewrite_keeps_the_rest_of_the_file(tmp_path):
    source = SPEC_DIR / "6p2z.yaml"
    path = tmp_path / "6p2z.yaml"
    shutil.copy(source, path)
    original = path.read_text()
    spec = load_spec(path)
    # A slightly different design with a "provisional" note in the header, as the spec files had.
    x = nominal_vector(spec) * (1 + 1e-3)
    result = evaluate_design(spec, x, target_return_loss_db=26.0, method="test method")
    tolerances = screw_tolerance_table(spec)
    path.write_text(original.replace("# Units:", "# NOTE: nominal values below are provisional.\n# Units:", 1))
    design.write_design(path, design._rounded(spec, result), tolerances, "python -m cftool.design --spec X --write")
    written = path.read_text()
    assert "provisional" not in written and "test method" in written
    assert written.count(design.DESIGN_BLOCK_START) == 1
    reloaded = load_spec(path)
    np.testing.assert_allclose(nominal_vector(reloaded), x, rtol=1e-5)
    assert reloaded.nominal.qu == spec.nominal.qu
    # Everything but the nominal values and the design block is untouched.
    assert reloaded.model_copy(update={"nominal": spec.nominal}) == spec

    def outside(text: str) -> list[str]:
        lines = text.splitlines()
        start = lines.index("nominal:")
        body = [line for line in lines[start + 6 :]]  # nominal: + 5 fields
        header = [line for line in lines[:start] if line.startswith("# ") and not line.startswith("#   ")]
        return [line for line in lines[:start] if not line.startswith("#")] + body, header[:2]

    assert outside(written)[0] == outside(original)[0]
    assert outside(written)[1] == outside(original)[1]  # the filter's own description lines stay first
    # Writing again gives the same file (the block replaces itself).
    design.write_design(path, design._rounded(spec, result), tolerances, "python -m cftool.design --spec X --write")
    assert path.read_text() == written


def test_rewrite_rejects_text_without_a_nominal_block():
    spec = resolve_spec("6p2z")
    result = evaluate_design(spec, nominal_vector(spec))
    with pytest.raises(ValueError, match="nominal"):
        design.rewrite_spec_text("name: x\n", result, [])


# --- the design, fast (CI) -----------------------------------------------------------------------------

#: A coarser design than the stored one (3x grid instead of 10x, 100 evaluations per fit, 0.05 dB
#: bisection, no all-pole comparison): ~6 s for 6p2z instead of minutes, and close to the stored values.
FAST = dict(oversample=3, max_nfev=100, resolution_db=0.05, with_all_pole=False)


@pytest.fixture(scope="module")
def fast_design():
    spec = resolve_spec("6p2z")
    return spec, design.design_nominal(spec, **FAST)


def test_fast_design_reproduces_the_stored_nominal(fast_design):
    """Run again, coarser, the design lands next to the stored nominal and meets the design margins on
    the 10x grid the stored one was measured on."""
    spec, result = fast_design
    stored = evaluate_design(spec, nominal_vector(spec))
    assert not result.notes and result.all_pole_result is None
    np.testing.assert_allclose(result.vector, nominal_vector(spec), atol=1e-2)
    assert result.return_loss_db == pytest.approx(26.0, abs=0.01)
    assert result.insertion_loss_db == pytest.approx(stored.insertion_loss_db, abs=0.01)
    assert result.worst_rejection_margin_db == pytest.approx(stored.worst_rejection_margin_db, abs=0.3)
    fine = evaluate_design(spec, result.vector, oversample=10)
    assert fine.return_loss_db >= 25.8 and fine.worst_rejection_margin_db >= 1.0
    assert fine.insertion_loss_margin_db >= 0.2
    M, _, _ = design.spec_with_design(spec, result).nominal_matrices()
    zeros = transmission_zeros(M, spec.source_index, spec.load_index).real
    zeros = np.sort(lambda_to_mhz(zeros, spec.f0_hz, spec.bw_hz))
    np.testing.assert_allclose(zeros, stored.zeros_mhz, atol=0.1)  # 883.23 and 916.72 MHz, one each side


def test_cli_write_fast(fast_design, tmp_path, capsys, monkeypatch):
    """``python -m cftool.design --spec X --write`` (its ``main``) with the fast design: the spec file is
    rewritten with the design's values, stays valid, meets its masks, and records the command."""
    spec, result = fast_design
    calls = []

    def fast(spec_arg, target, **kwargs):
        calls.append((spec_arg.name, target, kwargs))
        return result

    monkeypatch.setattr(design, "design_nominal", fast)
    path = tmp_path / "6p2z.yaml"
    shutil.copy(SPEC_DIR / "6p2z.yaml", path)
    assert design.main(["--spec", str(path), "--write"]) == 0
    assert calls == [("6p2z", 26.0, {})]
    out = capsys.readouterr().out
    assert "single-screw tolerances" in out and f"wrote {path}" in out
    written = load_spec(path)
    np.testing.assert_allclose(nominal_vector(written), result.vector, rtol=1e-5, atol=1e-8)  # rounded to 6 digits
    assert written.model_copy(update={"nominal": spec.nominal}) == spec  # nothing else changed
    assert MaskEvaluator(written).evaluate(FilterModel(written).nominal_response()).tuned[0]
    text = path.read_text()
    assert f"python -m cftool.design --spec {path} --write" in text and "3x finer grid" in text
    assert text.count(design.DESIGN_BLOCK_START) == 1 and "All-pole" not in text
    # The tolerances written are those of the new nominal.
    table = dict(re.findall(r"([RK][\d-]+) (\d+\.\d{4}) \(", text))
    for name, value in single_screw_tolerances(written).items():
        assert float(table[name]) == pytest.approx(value, abs=5.1e-5)
    # Bad input: one line, exit 2, the file untouched.
    before = path.read_text()
    assert design.main(["--filter", "nosuchfilter", "--write"]) == 2
    assert capsys.readouterr().err.startswith("Error:") and path.read_text() == before


# --- the full design (slow) ---------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", FILTERS)
def test_design_reproduces_the_stored_nominal(name):
    """Repeatable: running the design again gives the stored values (and their numbers)."""
    spec = resolve_spec(name)
    result = design.design_nominal(spec)
    stored = evaluate_design(spec, nominal_vector(spec))
    assert result.return_loss_db == pytest.approx(stored.return_loss_db, abs=0.01)
    assert result.worst_rejection_margin_db == pytest.approx(stored.worst_rejection_margin_db, abs=0.05)
    assert result.insertion_loss_db == pytest.approx(stored.insertion_loss_db, abs=0.01)
    np.testing.assert_allclose(result.vector, nominal_vector(spec), atol=2e-3)
    assert result.all_pole_result.worst_rejection_margin_db < 0
    assert result.all_pole_at_mask_result.worst_rejection_margin_db < 0
    assert not result.notes


@pytest.mark.slow
def test_cli_writes_a_valid_spec(tmp_path, capsys):
    path = tmp_path / "6p2z.yaml"
    shutil.copy(SPEC_DIR / "6p2z.yaml", path)
    assert design.main(["--spec", str(path), "--write"]) == 0
    out = capsys.readouterr().out
    assert "single-screw tolerances" in out and f"wrote {path}" in out
    spec = load_spec(path)
    report = MaskEvaluator(spec).evaluate(FilterModel(spec).nominal_response())
    assert report.tuned[0]
    assert f"python -m cftool.design --spec {path} --write" in path.read_text()
    assert math.isfinite(max(single_screw_tolerances(spec).values()))
