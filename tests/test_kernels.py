"""The compiled kernels of ``cftool/sim``: pinned outputs, one mask evaluation, the cache, the compile notice."""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cftool.sim import jit
from cftool.sim.masks import MaskEvaluator
from cftool.sim.network import SParameters
from cftool.spec import resolve_spec

REPO = Path(__file__).resolve().parent.parent
GOLDEN = REPO / "tests" / "golden"
SIM = REPO / "cftool" / "sim"


def _recorder():
    spec = importlib.util.spec_from_file_location("record_kernels", GOLDEN / "record_kernels.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --- outputs pinned before the split of _kernels.py ---------------------------------------------------------
def _golden() -> dict:
    return json.loads((GOLDEN / "kernels.json").read_text())


def test_outputs_equal_the_recorded_golden_values_to_rounding():
    """Simulator S-parameters, batched and single env rollouts, normals and the direct-solve measurement
    equal what the code before the split produced (tests/golden/record_kernels.py), in whatever state
    this process's numba cache is: checksums within 1e-9 of the values' size (rounding is ~1e-15)."""
    recorder = _recorder()
    fresh = _golden()["states"]["fresh"]
    arrays = recorder.golden_arrays()
    assert sorted(arrays) == sorted(fresh)
    for name, array in arrays.items():
        got, want = recorder.describe(array), fresh[name]
        assert (got["shape"], got["dtype"], got["nonfinite"]) == (want["shape"], want["dtype"], want["nonfinite"]), name
        assert recorder.within_rounding(got, want), f"{name}: {got['abs_sum']} != {want['abs_sum']}"


@pytest.mark.slow
def test_outputs_equal_the_recorded_golden_values_bit_for_bit():
    """In a new process with an empty numba cache (every kernel compiled there), and in the next one (every
    kernel loaded from that cache), every case equals the recorded one bit for bit (on the recording CPU)."""
    command = [sys.executable, str(GOLDEN / "record_kernels.py"), "--check"]
    done = subprocess.run(command, check=False, capture_output=True, text=True, timeout=1200, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]


def test_golden_cases_cover_every_kernel_path():
    """The pinned rollouts reach success (bonus and termination) and the lane and one-instance paths."""
    golden = _golden()["states"]["fresh"]
    for name in ("6p2z", "8p4z"):
        assert golden[f"env_{name}_terminated"]["abs_sum"] >= 1  # some sub-env reached the success bonus
        assert golden[f"env_{name}_obs"]["shape"][1] % jit.LANES != 0  # lane groups and a remainder
    assert golden["sim_n8_b1"]["shape"][1] == 1
    assert golden["sim_n8_b77_1thread"]["sha256"] == golden["sim_n8_b77_2threads"]["sha256"]


def test_golden_check_detects_a_change():
    """The comparison the tests rely on fails for a changed value, hash or shape."""
    recorder = _recorder()
    a = np.linspace(-1.0, 1.0, 50)
    want = recorder.describe(a)
    assert recorder.within_rounding(recorder.describe(a * (1 + 1e-14)), want)
    assert not recorder.within_rounding(recorder.describe(a + np.eye(1, 50, 7)[0] * 1e-4), want)
    record = {"cpu": recorder.host_cpu(), "states": {"fresh": {"x": want}}}
    assert recorder.compare({"fresh": {"x": want}}, record) == []
    assert recorder.compare({"fresh": {"x": recorder.describe(a * (1 + 1e-14))}}, record) == ["fresh:x"]  # bits differ
    assert recorder.compare({"fresh": {"x": recorder.describe(a[:-1])}}, record) == ["fresh:x"]


# --- the split keeps every public name where its importers find it ---------------------------------------------
def test_former_module_reexports_the_kernels_themselves():
    from cftool.sim import (
        _kernels,
        assembly,
        eigensolver,
        measurement,
        random_normals,
        threads,
    )

    owners = {
        "prepared_batch": assembly,
        "pole_residue_batch": eigensolver,
        "LANES": jit,
        "measure_batch": measurement,
        "measure_rows": measurement,
        "PARALLEL_MIN_BATCH": threads,
        "kernel_threads": threads,
        "run_split": threads,
        "set_kernel_threads": threads,
        "JITTER_STREAM": random_normals,
        "NOISE_STREAM": random_normals,
        "normals_batch": random_normals,
    }
    assert sorted(_kernels.__all__) == sorted(owners)
    for name, owner in owners.items():
        assert getattr(_kernels, name) is getattr(owner, name), name
    # The thread setting made through the old name is the one the split uses.
    try:
        _kernels.set_kernel_threads(3)
        assert threads.kernel_threads() == 3
    finally:
        _kernels.set_kernel_threads(None)


def _dispatchers(module):
    from numba.core.registry import CPUDispatcher

    found = [v for v in vars(module).values() if isinstance(v, CPUDispatcher)]
    return [v for v in found if v.py_func.__module__ == module.__name__]


def test_every_kernel_file_stamps_the_shared_cache():
    """Each module of cftool/sim that defines compiled functions is in KERNEL_SOURCES, and each of its
    functions caches under the joint stamp, so an edit to a callee in another file recompiles its callers."""
    assert jit.KernelCache is not None, "numba's cache classes changed: kernels fall back to per-file stamps"
    seen = set()
    for path in sorted(p for p in SIM.glob("*.py") if p.stem != "__init__"):
        module = importlib.import_module(f"cftool.sim.{path.stem}")
        dispatchers = _dispatchers(module)
        if dispatchers:
            seen.add(path.name)
        for d in dispatchers:
            assert isinstance(d._cache, jit.KernelCache), f"{path.stem}.{d.__name__}"
            assert d._cache._impl.locator.get_source_stamp()[1] == jit.SOURCES_STAMP
    assert seen == set(jit.KERNEL_SOURCES) - {"jit.py"}


def test_sources_stamp_follows_every_file(tmp_path):
    names = ("a.py", "b.py")
    for name in names:
        (tmp_path / name).write_text("x = 1\n")
    before = jit.sources_stamp(tmp_path, names)
    assert jit.sources_stamp(tmp_path, names) == before
    (tmp_path / "b.py").write_text("x = 2\n")
    changed = jit.sources_stamp(tmp_path, names)
    assert changed != before
    (tmp_path / "b.py").unlink()
    assert jit.sources_stamp(tmp_path, names) not in (before, changed)
    assert jit.SOURCES_STAMP == jit.sources_stamp(SIM)


# --- one mask evaluation -------------------------------------------------------------------------------------
def _reference_masks(spec, s: SParameters) -> tuple[np.ndarray, np.ndarray]:
    """Worst point and summed violation per mask, written out in numpy from the definition (dB of |S|)."""
    worst = np.empty((s.batch_size, len(spec.masks)))
    violation = np.empty_like(worst)
    for k, (mask, points) in enumerate(zip(spec.masks, spec.mask_point_masks())):
        values = s.db(mask.parameter)[:, points]
        excess = values - mask.level_db if mask.bound == "<=" else mask.level_db - values
        worst[:, k] = values.max(axis=1) if mask.bound == "<=" else values.min(axis=1)
        violation[:, k] = np.maximum(excess, 0.0).sum(axis=1)
    return worst, violation


def _rollout_results(name: str, num_envs: int, steps: int, seed: int):
    from cftool.envs.core import TuningCore

    spec = resolve_spec(name)
    core = TuningCore(spec, num_envs=num_envs)
    for i in range(num_envs):
        core.seed(i, seed + i)
    core.reset()
    rng = np.random.default_rng(seed)
    steer = np.arange(num_envs) % 2 == 0  # half steer to θ* (some succeed), half act at random
    results = []
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (num_envs, spec.n_screws))
        actions[steer] = np.clip(-core.offsets[steer] + 0.02 * rng.standard_normal((steer.sum(), spec.n_screws)), -1, 1)
        result = core.step(actions)
        results.append(result)
        done = np.flatnonzero(result.terminated | result.truncated)
        if done.size:
            core.reset(done)
    return spec, core, results


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_mask_evaluator_is_the_rewards_evaluation(name):
    """On random instances, MaskEvaluator on the measured response gives the env's mask report and
    reward bit for bit: violations, worst points and success per mask."""
    spec, core, results = _rollout_results(name, 37, 4, seed=300)
    evaluator = MaskEvaluator(spec)
    passed_any = failed_any = 0
    for result in results:
        report = evaluator.evaluate(result.measured)
        np.testing.assert_array_equal(report.violation_db, result.report.violation_db)
        np.testing.assert_array_equal(report.worst_db, result.report.worst_db)
        np.testing.assert_array_equal(report.passed, result.report.passed)
        np.testing.assert_array_equal(report.tuned, result.terminated)
        reward = np.where(report.tuned, core.success_bonus, -core.reward_scale * report.total_violation_db)
        np.testing.assert_array_equal(reward, result.reward)
        passed_any += int(report.passed.sum())
        failed_any += int((~report.passed).sum())
    assert passed_any and failed_any
    assert any(r.terminated.any() for r in results)


@pytest.mark.parametrize("name", ["6p2z", "8p4z"])
def test_mask_evaluation_meets_its_definition(name):
    """The compiled evaluation equals the definition (numpy, dB of |S|) to rounding on random detuned
    clean responses and measured ones, with the same pass/fail per mask."""
    spec, core, results = _rollout_results(name, 24, 2, seed=900)
    evaluator = MaskEvaluator(spec)
    for s in (core.clean_response(), results[-1].measured, core.model.nominal_response()):
        report = evaluator.evaluate(s)
        worst, violation = _reference_masks(spec, s)
        np.testing.assert_allclose(report.worst_db, worst, rtol=0, atol=1e-9)
        np.testing.assert_allclose(report.violation_db, violation, rtol=1e-12, atol=1e-9)
        margin = evaluator.sign * (evaluator.levels - worst)
        np.testing.assert_array_equal(report.passed, margin >= 0)


def test_mask_evaluation_of_a_constructed_response():
    """A flat response: every point of a violated mask misses it by the same dB, so the sum is exact."""
    spec = resolve_spec("6p2z")
    f = spec.freq_hz()
    ones = np.ones((1, f.size), dtype=complex)
    s11 = ones * 10 ** (-12 / 20)  # −12 dB: misses the S11 ≤ −20 dB passband mask by 8 dB at every point
    s21 = ones * 10 ** (-1 / 20)  # −1 dB: meets the passband ≥ −1.5 dB, misses each stopband ≤ −35 by 34 dB
    report = MaskEvaluator(spec).evaluate(SParameters(f, s11, s21, s21, s11))
    for k, (mask, points) in enumerate(zip(spec.masks, spec.mask_point_masks())):
        level = -12.0 if mask.parameter.upper() in ("S11", "S22") else -1.0
        miss = max(level - mask.level_db if mask.bound == "<=" else mask.level_db - level, 0.0)
        assert report.worst_db[0, k] == pytest.approx(level, abs=1e-12)
        assert report.violation_db[0, k] == pytest.approx(miss * points.sum(), rel=1e-12, abs=1e-12)
        assert report.passed[0, k] == (miss == 0.0)
    assert not report.tuned[0]


def test_mask_evaluation_refuses_another_grid():
    spec = resolve_spec("6p2z")
    f = np.linspace(1e9, 2e9, 7)
    s = np.zeros((1, 7), dtype=complex)
    with pytest.raises(ValueError, match="grid points"):
        MaskEvaluator(spec).evaluate(SParameters(f, s, s, s, s))


# --- the notice before a compile ----------------------------------------------------------------------------
def _fresh_function(module: str):
    """A new compiled function whose ``__module__`` is ``module`` (compiles on its first call)."""
    from numba import njit

    namespace = {"__name__": module}
    exec("def probe(x):\n    return x + 1\n", namespace)  # noqa: S102 (a function of another module, by design)
    return njit(namespace["probe"])


def test_notice_on_a_cftool_compile_only_and_once(monkeypatch, capsys):
    monkeypatch.setattr(jit.COMPILE_LISTENER, "shown", False)
    assert _fresh_function("someone.else")(1) == 2
    assert jit.COMPILE_NOTICE not in capsys.readouterr().err
    assert _fresh_function("cftool.sim.probe")(1) == 2
    assert capsys.readouterr().err.count(jit.COMPILE_NOTICE) == 1
    assert _fresh_function("cftool.sim.probe2")(1.5) == 2.5  # a second compile in the same process
    probe = _fresh_function("cftool.sim.probe3")
    monkeypatch.setattr(jit.COMPILE_LISTENER, "shown", False)
    probe(1)
    probe(2)  # compiled already: no event
    assert capsys.readouterr().err.count(jit.COMPILE_NOTICE) == 1


_ASSEMBLE = """
import numpy as np
from cftool.sim.filter import FilterModel
from cftool.spec import resolve_spec
model = FilterModel(resolve_spec("6p2z"))
params = model.parameters(np.zeros((2, model.n_screws)))
B, m_s, m_l = model.prepared(params, model.nominal_non_tunables(2))  # the smallest kernel (assembly.py)
print(repr(B.sum()), repr(m_s.sum()))
"""


def _run_python(code: str, cache: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    command = [sys.executable, *args, *(["-c", code] if code else [])]
    return subprocess.run(command, check=False, capture_output=True, text=True, env=env, timeout=600, cwd=REPO)


def test_notice_on_compile_not_on_cache_load(tmp_path):
    """A real kernel in a fresh process: an empty cache compiles (the notice), a warm one loads (none)."""
    first = _run_python(_ASSEMBLE, tmp_path)
    assert first.returncode == 0, first.stderr
    assert first.stderr.count(jit.COMPILE_NOTICE) == 1
    assert any(tmp_path.rglob("*.nbi"))
    second = _run_python(_ASSEMBLE, tmp_path)
    assert second.returncode == 0, second.stderr
    assert jit.COMPILE_NOTICE not in second.stderr
    assert second.stdout == first.stdout


@pytest.mark.slow
def test_first_simulate_of_a_fresh_install_says_it_compiles(tmp_path):
    """``cftool simulate`` with an empty numba cache: the notice once on stderr, stdout still pure JSON;
    the second run loads the kernels and prints no notice."""
    args = ("-m", "cftool.cli", "simulate", "--filter", "6p2z", "--json")
    first = _run_python("", tmp_path, *args)
    assert first.returncode == 0, first.stderr
    assert first.stderr.count(jit.COMPILE_NOTICE) == 1
    json.loads(first.stdout)
    second = _run_python("", tmp_path, *args)
    assert second.returncode == 0, second.stderr
    assert jit.COMPILE_NOTICE not in second.stderr
    # The same report; the last bits may differ (compiled in this process against loaded from the cache).
    before, after = _leaves(json.loads(first.stdout)), _leaves(json.loads(second.stdout))
    assert [x for x in after if not isinstance(x, float)] == [x for x in before if not isinstance(x, float)]
    floats = [[x for x in leaves if isinstance(x, float)] for leaves in (before, after)]
    np.testing.assert_allclose(floats[1], floats[0], rtol=1e-9, atol=1e-9)


def _leaves(value) -> list:
    """The keys and leaves of a JSON value, in order."""
    if isinstance(value, dict):
        return [leaf for key in sorted(value) for leaf in [key, *_leaves(value[key])]]
    if isinstance(value, list):
        return [leaf for item in value for leaf in _leaves(item)]
    return [value]
