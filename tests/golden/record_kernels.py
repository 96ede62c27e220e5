"""Record the simulator-kernel golden values (tests/golden/kernels.json) from the code on PYTHONPATH.

The values pin the compiled kernels' output bit for bit across refactors of ``cftool/sim/``: S-parameters
of random filters (lane groups, the one-instance remainder, a single filter, lossless, split over two
threads), batched environment rollouts of both built-in filters with fixed actions (observations,
rewards, terminations, mask reports, the measured response), a single environment, counter-based
normals and the direct-solve measurement path.

The last bits depend on how numba came by the machine code, so each case is recorded in two states,
each in its own process: ``fresh`` (an empty cache: every kernel compiled in that process) and
``warm`` (the next process, every kernel loaded from that cache). Both are reproducible, and differ
by rounding (~1e-15) in the one-instance path; a mix (some kernels cached, others not) may give a
third result. numba also compiles for the host CPU (fused multiply-adds, vector width), so the file
stores the CPU and, per case, checksums for a comparison within rounding on another CPU or cache state.
Regenerate only on purpose (a change meant to alter the numbers), and say so in the CHANGELOG:

    python tests/golden/record_kernels.py            # writes tests/golden/kernels.json
    python tests/golden/record_kernels.py --check    # exit 1 when either state differs from the file
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

OUT = Path(__file__).with_name("kernels.json")


def host_cpu() -> dict[str, str]:
    """The CPU numba compiles for: name and the SHA-256 of its feature string."""
    import llvmlite.binding as llvm

    features = llvm.get_host_cpu_features().flatten()
    return {"name": llvm.get_host_cpu_name(), "features_sha256": hashlib.sha256(features.encode()).hexdigest()}


def _random_filters(rng: np.random.Generator, batch: int, n: int, lossless: bool = False):
    """Coupling matrices ``[batch, n, n]`` near an in-line prototype, with cross couplings, port vectors
    and Qu (inf when ``lossless``)."""
    M = np.zeros((batch, n, n))
    idx = np.arange(n - 1)
    M[:, idx, idx + 1] = 0.8 + 0.2 * rng.standard_normal((batch, n - 1))
    M[:, idx[:-1], idx[:-1] + 2] = 0.1 * rng.standard_normal((batch, n - 2))
    M = M + M.transpose(0, 2, 1)
    M[:, np.arange(n), np.arange(n)] = 0.3 * rng.standard_normal((batch, n))
    m_s = np.zeros((batch, n))
    m_l = np.zeros((batch, n))
    m_s[:, 0] = 1.0 + 0.1 * rng.standard_normal(batch)
    m_l[:, -1] = 1.0 + 0.1 * rng.standard_normal(batch)
    qu = np.full((batch, n), np.inf) if lossless else rng.uniform(1500.0, 4000.0, (batch, n))
    return M, m_s, m_l, qu


def _stack(s) -> np.ndarray:
    return np.stack([s.s11, s.s12, s.s21, s.s22])


def _simulator_cases() -> dict[str, np.ndarray]:
    from cftool.sim import _kernels
    from cftool.sim.circuit import s_parameters

    f0, bw = 900e6, 20e6
    freq = np.linspace(850e6, 950e6, 101)
    out = {}
    rng = np.random.default_rng(2024)
    _kernels.set_kernel_threads(1)
    try:
        for n, batch in ((6, 37), (8, 37), (8, 1), (5, 11)):
            out[f"sim_n{n}_b{batch}"] = _stack(s_parameters(*_random_filters(rng, batch, n), f0, bw, freq))
        out["sim_n8_lossless"] = _stack(s_parameters(*_random_filters(rng, 19, 8, lossless=True), f0, bw, freq))
        filters = _random_filters(rng, 77, 8)
        out["sim_n8_b77_1thread"] = _stack(s_parameters(*filters, f0, bw, freq))
        _kernels.set_kernel_threads(2)
        out["sim_n8_b77_2threads"] = _stack(s_parameters(*filters, f0, bw, freq))
    finally:
        _kernels.set_kernel_threads(None)
    return out


def _rollout(name: str, num_envs: int, steps: int) -> dict[str, np.ndarray]:
    """A batched rollout with fixed actions: every third sub-env steers its screws back to θ* (so
    success, the bonus and resets happen), the others act at random; finished sub-envs are reset."""
    from cftool.envs.core import TuningCore
    from cftool.spec import resolve_spec

    core = TuningCore(resolve_spec(name, None), num_envs=num_envs)
    for i in range(num_envs):
        core.seed(i, 1000 + i)
    rng = np.random.default_rng(7)
    obs, report = core.reset()
    rec = {"obs": [obs], "worst": [report.worst_db], "violation": [report.violation_db]}
    rec.update(reward=[], terminated=[], truncated=[])
    steer = np.arange(num_envs) % 3 == 0
    for _ in range(steps):
        actions = rng.uniform(-1.0, 1.0, (num_envs, core.n_screws))
        actions[steer] = np.clip(-core.offsets[steer], -1.0, 1.0)
        result = core.step(actions)
        values = {
            "obs": result.obs,
            "worst": result.report.worst_db,
            "violation": result.report.violation_db,
            "reward": result.reward,
            "terminated": result.terminated,
            "truncated": result.truncated,
        }
        for key, value in values.items():
            rec[key].append(value)
        measured = result.measured
        done = np.flatnonzero(result.terminated | result.truncated)
        if done.size:
            core.reset(done)
    out = {f"env_{name}_{key}": np.stack(values) for key, values in rec.items()}
    out[f"env_{name}_measured"] = _stack(measured)
    out[f"env_{name}_qu"] = core.non_tunables.qu.copy()
    return out


def _single_env(name: str, steps: int) -> dict[str, np.ndarray]:
    from cftool.envs import CavityFilterEnv

    env = CavityFilterEnv(name)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(11)
    observations, rewards = [obs], []
    for _ in range(steps):
        obs, reward, _, _, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        observations.append(obs)
        rewards.append(reward)
    return {f"single_{name}_obs": np.stack(observations), f"single_{name}_reward": np.array(rewards)}


def _kernel_cases() -> dict[str, np.ndarray]:
    """Counter-based normals, and the direct-solve path's measurement (``measure_rows``)."""
    from cftool.envs.core import TuningCore
    from cftool.sim import _kernels
    from cftool.spec import resolve_spec

    rng = np.random.default_rng(5)
    keys = rng.integers(0, 2**64, 9, dtype=np.uint64)
    counters = rng.integers(0, 500, 9).astype(np.int64)
    out = {}
    for stream in (_kernels.NOISE_STREAM, _kernels.JITTER_STREAM):
        normals = np.empty((9, 301))
        _kernels.normals_batch(keys, counters, stream, normals)
        out[f"normals_stream{stream}"] = normals
    core = TuningCore(resolve_spec("8p4z", None), num_envs=9)
    for i in range(9):
        core.seed(i, 50 + i)
    core.reset()
    s = core.clean_response()
    clean = np.ascontiguousarray(_stack(s))
    k, dim = 9, core.obs_dim
    rows = np.array([0, 3, 4, 8], dtype=np.int64)
    obs = np.zeros((k, dim), dtype=np.float32)
    measured = np.zeros((k, dim))
    worst = np.zeros((k, core.masks.n_masks))
    violation = np.zeros((k, core.masks.n_masks))
    tables = core.masks.tables
    _kernels.measure_rows(clean[:, rows], rows, keys, counters, 1e-3, tables, obs, measured, worst, violation)
    out.update(rows_obs=obs, rows_measured=measured, rows_worst=worst, rows_violation=violation)
    return out


def golden_arrays() -> dict[str, np.ndarray]:
    """Every pinned case: name → array (the same names, shapes and dtypes as kernels.json records)."""
    out = _simulator_cases()
    out.update(_rollout("6p2z", 19, 8))
    out.update(_rollout("8p4z", 19, 8))
    out.update(_single_env("6p2z", 5))
    out.update(_kernel_cases())
    return out


def _floats(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    return (a.view(np.float64) if np.iscomplexobj(a) else a).astype(np.float64).ravel()


def describe(a: np.ndarray) -> dict:
    """SHA-256 of the bytes, and checksums for a tolerance comparison on another CPU: the sum of |x|
    and a sum weighted by cos(index) over the finite values, and the positions of the non-finite ones."""
    a = np.ascontiguousarray(a)
    x = _floats(a)
    finite = np.isfinite(x)
    w = np.cos(np.arange(x.size))
    return {
        "shape": list(a.shape),
        "dtype": str(a.dtype),
        "sha256": hashlib.sha256(a.tobytes()).hexdigest(),
        "abs_sum": float(np.abs(x[finite]).sum()),
        "weighted_sum": float((w[finite] * x[finite]).sum()),
        "nonfinite": np.flatnonzero(~finite).tolist(),
    }


def record_states() -> dict[str, dict[str, dict]]:
    """``{"fresh": cases, "warm": cases}``, each from its own process sharing one new numba cache."""
    states = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for state in ("fresh", "warm"):
            command = [sys.executable, __file__, "--emit"]
            done = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
            states[state] = json.loads(done.stdout)
    return states


def compare(states: dict, record: dict) -> list[str]:
    """The cases of ``states`` that differ from ``record``: by hash on the recording CPU, else beyond
    rounding (checksums within 1e-9 of the values' size)."""
    same_cpu = host_cpu() == record["cpu"]
    bad = []
    for state, cases in states.items():
        for name, got in cases.items():
            want = record["states"][state].get(name) if same_cpu else record["states"]["fresh"].get(name)
            layout_differs = want is None or any(got[k] != want[k] for k in ("shape", "dtype", "nonfinite"))
            bits_differ = not layout_differs and same_cpu and got["sha256"] != want["sha256"]
            if layout_differs or bits_differ or not within_rounding(got, want):
                bad.append(f"{state}:{name}")
        if set(cases) != set(record["states"][state]):
            bad.append(f"{state}: cases {sorted(set(cases) ^ set(record['states'][state]))}")
    return bad


def within_rounding(got: dict, want: dict, rel: float = 1e-9) -> bool:
    """The two descriptions' checksums agree to ``rel`` of the values' size."""
    scale = want["abs_sum"] + 1.0
    return all(abs(got[k] - want[k]) <= rel * scale for k in ("abs_sum", "weighted_sum"))


def main() -> None:
    if sys.argv[1:] == ["--emit"]:  # one state, in this process, as JSON on stdout
        print(json.dumps({k: describe(v) for k, v in golden_arrays().items()}))
        return
    states = record_states()
    if sys.argv[1:] == ["--check"]:
        bad = compare(states, json.loads(OUT.read_text()))
        print("differs: " + ", ".join(bad) if bad else "every case equals the recorded values", file=sys.stderr)
        sys.exit(1 if bad else 0)
    OUT.write_text(json.dumps({"cpu": host_cpu(), "states": states}, indent=1) + "\n")
    print(f"wrote {OUT} ({len(states['fresh'])} cases, fresh and warm)", file=sys.stderr)


if __name__ == "__main__":
    main()
