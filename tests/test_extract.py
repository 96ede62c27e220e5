"""The coupling-matrix extraction tuner (cftool.agents.extract)."""

from __future__ import annotations

import numpy as np
import pytest

from cftool.agents.base import make_policy
from cftool.agents.extract import ExtractionModel, ExtractionPolicy
from cftool.envs.core import TuningCore
from cftool.envs.observation import observation_to_s
from cftool.evaluation import evaluate_policy
from cftool.sim.filter import FilterModel, NonTunables
from cftool.spec import resolve_spec


@pytest.fixture(scope="module")
def spec6():
    return resolve_spec("6p2z")


def _instance(spec, seed: int, qu: float, port_scale: tuple[float, float]):
    """A random detuned instance with nominal non-tunables except a common Qu and (non-tunable) ports.

    Returns the measured S-parameters ``[4, F]`` and the true fit vector ``x`` ``[n_fit]``.
    """
    model = FilterModel(spec)
    offsets, _ = model.sample(np.random.default_rng(seed), 1)
    nt = model.nominal_non_tunables(1)
    nt = NonTunables(np.full_like(nt.qu, qu), np.array([port_scale]), nt.parasitic, nt.drift_mhz)
    s = model.response(offsets, nt)
    measured = np.stack([s.s11[0], s.s12[0], s.s21[0], s.s22[0]])
    fm = ExtractionModel(spec)
    x = fm.x_nominal.copy()
    x[fm.tunable_index] = model.parameters(offsets)[0]
    if not spec.screws.tunable_ports:
        x[fm.port_slice] *= np.asarray(port_scale)
    x[fm.loss_slice] = fm.loss_scale / qu
    return measured, x


def _errors(fm: ExtractionModel, x: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    n, c = fm.n, fm.c
    return {
        "M_ii": float(np.max(np.abs(x[:n] - truth[:n]))),
        "coupling_rel": float(np.max(np.abs(x[n : n + c] / truth[n : n + c] - 1.0))),
        "port_rel": float(np.max(np.abs(x[fm.port_slice] / truth[fm.port_slice] - 1.0))),
        "qu_rel": float(abs(fm.qu(x)[0, 0] / fm.qu(truth)[0, 0] - 1.0)),
    }


def test_observation_layout_matches_the_environment(spec6):
    core = TuningCore(spec6, num_envs=3)
    for i in range(3):
        core.seed(i, 10 + i)
    core.reset()
    result = core.step(np.zeros((3, spec6.n_screws)))
    s = observation_to_s(result.obs, spec6.grid.points)
    m = result.measured
    expected = np.clip(np.stack([m.s11, m.s12, m.s21, m.s22], axis=1), -1 - 1j, 1 + 1j)
    assert s.shape == (3, 4, spec6.grid.points)
    np.testing.assert_allclose(s.real, np.clip(expected.real, -1, 1), atol=1e-6)
    np.testing.assert_allclose(s.imag, np.clip(expected.imag, -1, 1), atol=1e-6)


@pytest.mark.parametrize("name, seed", [("6p2z", 5), ("8p4z", 7)])
def test_extraction_recovers_known_parameters_noiseless(name, seed):
    """Stated tolerance, noiseless: |ΔM_ii| < 1e-3, couplings and ports < 1e-3 relative, Qu within 2 %."""
    spec = resolve_spec(name)
    measured, truth = _instance(spec, seed, qu=0.85 * spec.nominal.qu, port_scale=(1.02, 0.98))
    policy = ExtractionPolicy(spec, seed=0)
    x, rms = policy.cold_fit(measured[None])
    x, rms = policy.fit_model.fit(x[0], measured, max_nfev=100)  # scipy polish of the multi-start result
    err = _errors(policy.fit_model, x, truth)
    assert rms < 1e-6
    assert err["M_ii"] < 1e-3 and err["coupling_rel"] < 1e-3 and err["port_rel"] < 1e-3, err
    assert err["qu_rel"] < 0.02, err


def test_extraction_stays_close_under_measurement_noise(spec6):
    """Stated tolerance with the environment's noise (σ = spec.noise.measurement per component):
    |ΔM_ii| < 2e-3, couplings and ports < 0.3 % relative, Qu within 2 %; the residual is the noise.
    (Measured on seeds 5-9: at most 6e-4, 1e-3 and 0.2 %.)"""
    measured, truth = _instance(spec6, 11, qu=1.15 * spec6.nominal.qu, port_scale=(0.98, 1.02))
    sigma = spec6.noise.measurement
    rng = np.random.default_rng(0)
    noisy = measured + sigma * (rng.standard_normal(measured.shape) + 1j * rng.standard_normal(measured.shape))
    policy = ExtractionPolicy(spec6, seed=0)
    x, rms = policy.cold_fit(noisy[None])
    x, rms = policy.fit_model.fit(x[0], noisy, max_nfev=100)
    err = _errors(policy.fit_model, x, truth)
    assert 0.8 * sigma < rms < 1.2 * sigma
    assert err["M_ii"] < 2e-3 and err["coupling_rel"] < 3e-3 and err["port_rel"] < 3e-3, err
    assert err["qu_rel"] < 0.02, err


def test_warm_batched_fit_tracks_a_screw_turn(spec6):
    """After a known turn, the batched warm fit from the screw model's prediction lands on the new parameters."""
    model = FilterModel(spec6)
    fm = ExtractionModel(spec6)
    rng = np.random.default_rng(3)
    offsets = 0.5 * rng.uniform(-1, 1, (4, spec6.n_screws))
    turned = offsets + rng.uniform(-0.3, 0.3, offsets.shape)
    nt = model.nominal_non_tunables(4)
    s = model.response(turned, nt)
    measured = np.stack([s.s11, s.s12, s.s21, s.s22], axis=1)
    x_true = np.repeat(fm.x_nominal[None], 4, axis=0)
    x_true[:, fm.tunable_index] = model.parameters(turned)
    x0 = x_true.copy()  # the prediction is exact up to the turn's error: start from the pre-turn parameters
    x0[:, fm.tunable_index] = model.parameters(offsets)
    x, rms = fm.fit_batch(x0, measured, iterations=8)
    assert np.max(np.abs(x - x_true)[:, fm.tunable_index]) < 1e-5
    assert np.all(rms < 1e-6)


def test_action_map_reduces_a_known_parameter_error(spec6):
    model = FilterModel(spec6)
    policy = ExtractionPolicy(spec6, target="nominal")
    rng = np.random.default_rng(4)
    # Within one action: the Gauss–Newton turn undoes the offsets exactly (cross-talk, nonlinearity included).
    d = 0.6 * rng.uniform(-1, 1, (5, spec6.n_screws))
    p = model.parameters(d)
    turn = policy.screw_turns(p, np.repeat(policy.p_nominal[None], 5, axis=0), d)
    np.testing.assert_allclose(turn, -d, atol=1e-8)
    # Beyond the action range: clipped to [-1, 1], and the parameter error still shrinks.
    d_far = model.detune_range * rng.uniform(-1, 1, (20, spec6.n_screws))
    p_far = model.parameters(d_far)
    turn = policy.screw_turns(p_far, np.repeat(policy.p_nominal[None], 20, axis=0), d_far)
    assert np.all(np.abs(turn) <= 1.0) and np.any(np.abs(turn) == 1.0)
    before = np.linalg.norm(p_far - policy.p_nominal, axis=1)
    after = np.linalg.norm(model.parameters(d_far + turn) - policy.p_nominal, axis=1)
    assert np.all(after < before)
    # The screw Jacobian includes the nonlinearity: it differs from the plain sensitivity away from θ*.
    J = policy.screw_jacobian(d[:1])[0]
    np.testing.assert_allclose(J, model.sensitivity * (1 + 2 * spec6.screws.nonlinearity * d[0]), atol=1e-8)


def test_make_policy_extract_and_it_never_reads_the_true_state(spec6, monkeypatch):
    policy = make_policy("extract", spec6, seed=1)
    assert isinstance(policy, ExtractionPolicy)
    assert policy.uses_true_state is False and not hasattr(policy, "observe_true_state")

    def forbidden(*args, **kwargs):
        raise AssertionError("the extraction tuner must not see the true state")

    monkeypatch.setattr(TuningCore, "batch_info", forbidden)
    monkeypatch.setattr(TuningCore, "info", forbidden)
    # Measured: 16/16 of these evaluation filters tune (mean ≈ 2.8 steps); assert a clear majority.
    result = evaluate_policy(policy, spec6, n=16, seed=0, num_envs=16)
    assert result.successes >= 13, result.to_dict()
    assert result.mean_steps < 10


def test_mask_target_meets_the_masks_where_the_nominal_does_not(spec6):
    """Non-tunable ports 3 % low: the nominal tunables miss the margined masks; the mask target meets
    them, and the true filter (screw model at the target, same ports) passes the spec's masks."""
    from cftool.sim.masks import MaskEvaluator

    policy = ExtractionPolicy(spec6, target="masks")
    fm, target = policy.fit_model, policy.mask_target
    x = fm.x_nominal.copy()
    x[fm.port_slice] *= 0.97
    no_correction = np.zeros((1, 4, fm.n_freq))
    assert target.hinge(policy.p_nominal[None], x[None], no_correction).max() > 0.5
    p = target.solve(policy.p_nominal, x, no_correction[0])
    assert target.hinge(p[None], x[None], no_correction).max() == 0.0
    model = FilterModel(spec6)
    d = policy.solve_screws(p[None], np.zeros((1, spec6.n_screws)), steps=6)
    nt = model.nominal_non_tunables(1)
    nt = NonTunables(nt.qu, np.array([[0.97, 0.97]]), nt.parasitic, nt.drift_mhz)
    report = MaskEvaluator(spec6).evaluate(model.response(d, nt))
    assert report.tuned[0] and report.margin_db[0, 0] > 0.5  # S11 with room to spare
