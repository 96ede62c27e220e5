"""``cftool tune`` / :mod:`cftool.bench`: the closed loop through Touchstone files equals the environment's
episode, the session file, every input check, ``simulate --apply-turns`` and ``cftool design``.

The closed loop: the detuned filter of seed S is simulated as the environment measures it at step k
(:func:`cftool.simulate.measure_after_turns` replays ``reset(seed=S)`` with the turns so far, so the
file holds the very noisy response the episode observes: noise and jitter are functions of the
episode key and the step count), written as ``.s2p``, read back by the tuner, whose turns (degrees,
from the session file) are applied for the next file. The actions must equal those of
:func:`cftool.evaluation.run_episodes` on seed S for the same agent (a tiny SAC and a tiny Dreamer run,
trained in seconds), in RI, MA and dB format and on a 4x finer grid.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

from cftool.cli import app
from cftool.spec import SPEC_DIR, resolve_spec

runner = CliRunner()
SPEC = resolve_spec("6p2z")
TINY_SAC = "--filter 6p2z --steps 100 --eval-every 100 --eval-n 4 --net-arch 16,16 --buffer-size 1000 --no-progress"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One temporary store with a tiny SAC run and a tiny Dreamer run (planning with 4 candidates, so the
    session must carry the planning draws too): {"uri", "sac", "dreamer", "root"}."""
    from cftool import tracking
    from cftool.agents.dreamer.config import tiny_config
    from cftool.training.dreamer import train_dreamer

    root = tmp_path_factory.mktemp("bench")
    uri = f"sqlite:///{root}/mlflow.db"
    cwd = os.getcwd()
    os.chdir(root)
    try:
        result = runner.invoke(
            app, ["train-sac", *TINY_SAC.split(), "--torch-threads", "1", "--seed", "3", "--tracking-uri", uri]
        )
        assert result.exit_code == 0, result.output
        dreamer = train_dreamer(
            tiny_config("6p2z", plan_candidates=4), SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False
        )
    finally:
        os.chdir(cwd)
    sac = tracking.list_runs("6p2z", uri, filter_string="tags.algorithm = 'sac'")[0].info.run_id
    return {"uri": uri, "sac": sac, "dreamer": dreamer.run_id, "root": root}


@pytest.fixture
def uri(store, monkeypatch):
    monkeypatch.chdir(store["root"])
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return store["uri"]


def env_episode(policy, seed: int):
    """The evaluation's episode of ``seed``: (actions ``[T, m]``, terminated)."""
    from cftool.evaluation import run_episodes

    records = []
    summary = run_episodes(policy, SPEC, [seed], num_envs=1, record=True, on_episode=records.append)[0]
    return records[0].actions, summary.success


def finer(sparams, factor: int = 4):
    """The response on a grid ``factor`` times finer that holds every grid point (in between: linear)."""
    from cftool.sim.network import SParameters

    f = sparams.freq_hz
    fine = np.interp(np.arange((len(f) - 1) * factor + 1) / factor, np.arange(len(f)), f)
    parts = [np.interp(fine, f, p.real) + 1j * np.interp(fine, f, p.imag) for p in sparams.stacked()[0].T]
    return SParameters(fine, *(p[None] for p in parts))


def file_loop(tuner, seed: int, tmp_path, form: str = "ri", fine: bool = False, steps: int | None = None):
    """The loop through files: (actions ``[T, m]`` read back from the session's turns, tuned), for at most
    ``steps`` measurements (default: the horizon)."""
    from cftool.bench import load_turns, read_touchstone
    from cftool.simulate import measure_after_turns

    session, measured = tmp_path / f"session-{form}-{fine}.json", tmp_path / f"measured-{form}-{fine}.s2p"
    tuner.reset()
    turns: list[np.ndarray] = []
    for k in range(steps or SPEC.episode.horizon):
        sim = measure_after_turns(SPEC, seed, turns)
        (finer(sim.sparams) if fine else sim.sparams).write_touchstone(measured, form=form)
        if k:
            tuner.load(session)
        answer = tuner.step(read_touchstone(measured))
        tuner.save(session)
        if answer.tuned:
            return np.asarray(turns), True
        turns = load_turns(session, SPEC)
        assert len(turns) == k + 1 and np.array_equal(turns[-1], answer.action.astype(np.float64))
    return np.asarray(turns), measure_after_turns(SPEC, seed, turns).tuned


@pytest.mark.parametrize("kind", ["sac", "dreamer"])
def test_closed_loop_through_files_equals_the_environment(kind, store, uri, tmp_path):
    """RI on the spec's grid over the whole episode, bit for bit; MA, dB and a 4x finer grid over its first
    30 steps (the test's time), to float tolerance (MA/dB round the phase through degrees)."""
    from cftool.bench import Tuner

    tuner = Tuner.from_run(store[kind], tracking_uri=uri)
    seed = 11
    expected, success = env_episode(tuner.policy, seed)
    actions, tuned = file_loop(tuner, seed, tmp_path)
    session = json.loads((tmp_path / "session-ri-False.json").read_text())
    if kind == "dreamer":  # the recurrent state and the planning draws go through the session file
        assert tuner.policy.config.plan_candidates == 4 and session["plan_generator"] and session["recurrent_state"]
    else:
        assert session["recurrent_state"] is None
    assert actions.shape == expected.shape  # the same number of steps (to tuned, or the horizon)
    assert np.array_equal(actions, expected) and tuned == success
    for form, fine in (("ma", False), ("db", False), ("ri", True)):
        actions, _ = file_loop(tuner, seed, tmp_path, form, fine, steps=30)
        np.testing.assert_allclose(actions, expected[:30], rtol=0, atol=1e-5, err_msg=f"{kind} {form} fine={fine}")


def test_closed_loop_stops_where_the_environment_is_tuned(tmp_path):
    """An agent that tunes (the classical extraction tuner, which sees only the observation): the loop
    through files says "tuned" after the environment's number of steps, with the environment's actions."""
    from cftool.agents.base import make_policy
    from cftool.loading import Target
    from cftool.bench import Tuner

    policy = make_policy("extract", SPEC)
    seed = 12
    expected, success = env_episode(policy, seed)
    assert success and 0 < len(expected) < 10
    tuner = Tuner(Target(policy, SPEC, "extract", "extract", "default", checkpoint="extract"))
    actions, tuned = file_loop(tuner, seed, tmp_path)
    assert tuned and actions.shape == expected.shape
    np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-6)


def tune(*args: str, uri: str):
    return runner.invoke(app, ["tune", *args, "--tracking-uri", uri])


def simulate(*args: str):
    result = runner.invoke(app, ["simulate", "--filter", "6p2z", "--detuned", "--seed", "11", *args])
    assert result.exit_code == 0, result.output
    return result


def test_three_call_cli_session_follows_the_episode(store, uri, tmp_path):
    """simulate --measured → tune --new → simulate --apply-turns SESSION → tune → ...: the session's turns are
    the episode's first three actions, the report names every screw, --plot and --json work."""
    from cftool.bench import Tuner, load_turns

    measured, session = tmp_path / "m.s2p", tmp_path / "session.json"
    simulate("--measured", "--touchstone", str(measured))
    first = tune("--run", store["sac"], "--touchstone", str(measured), "--state", str(session), "--new", uri=uri)
    assert first.exit_code == 0, first.output
    assert "measurement 1 of the session" in first.stdout and all(n in first.stdout for n in SPEC.screw_names)
    for k in (2, 3):
        simulate("--apply-turns", str(session), "--touchstone", str(measured))
        extra = ["--plot", str(tmp_path / "tune.png")] if k == 3 else ["--json"]
        call = tune("--run", store["sac"], "--touchstone", str(measured), "--state", str(session), *extra, uri=uri)
        assert call.exit_code == 0, call.output
    assert (tmp_path / "tune.png").stat().st_size > 10_000
    data = json.loads(session.read_text())
    assert (data["steps"], data["filter"], data["agent"]) == (3, "6p2z", store["sac"])
    expected, _ = env_episode(Tuner.from_run(store["sac"], tracking_uri=uri).policy, 11)
    assert np.array_equal(np.asarray(load_turns(session, SPEC)), expected[:3])
    assert data["previous_action"] == expected[2].tolist()


def test_session_refuses_another_run_or_filter(store, uri, tmp_path):
    measured, session = tmp_path / "m.s2p", tmp_path / "session.json"
    simulate("--measured", "--touchstone", str(measured))
    assert tune("--run", store["sac"], "--touchstone", str(measured), "--state", str(session), uri=uri).exit_code == 0
    other = tune("--run", store["dreamer"], "--touchstone", str(measured), "--state", str(session), uri=uri)
    assert other.exit_code == 2 and "belongs to agent" in other.output and "--new" in other.output, other.output
    data = json.loads(session.read_text())
    assert data["agent"] == store["sac"]  # the refused call left the session as it was
    data["spec_digest"] = "0123456789abcdef"
    session.write_text(json.dumps(data))
    again = tune("--run", store["sac"], "--touchstone", str(measured), "--state", str(session), uri=uri)
    assert again.exit_code == 2 and "a session of filter 6p2z (spec 0123456789abcdef)" in again.output, again.output
    fresh = tune("--run", store["dreamer"], "--touchstone", str(measured), "--state", str(session), "--new", uri=uri)
    assert fresh.exit_code == 0 and json.loads(session.read_text())["agent"] == store["dreamer"], fresh.output


def network(seed: int = 11):
    """The episode's first measurement of ``seed`` as a scikit-rf Network (50 ohm)."""
    from cftool.simulate import measure_after_turns

    return measure_after_turns(SPEC, seed, []).sparams.to_skrf(0, name="m")


def _one_port(tmp_path):
    import skrf

    n = network()
    path = tmp_path / "m.s1p"
    skrf.Network(frequency=n.frequency, s=n.s[:, :1, :1], name="m").write_touchstone(str(path))
    return path


def _narrow_band(tmp_path):
    path = tmp_path / "m.s2p"
    network()["850-940mhz"].write_touchstone(str(path))
    return path


def _nan(tmp_path):
    path = tmp_path / "m.s2p"
    network().write_touchstone(str(path))
    lines = path.read_text().splitlines()
    data = [i for i, line in enumerate(lines) if line[:1].isdigit()]
    fields = lines[data[40]].split()
    lines[data[40]] = " ".join([fields[0], "nan", *fields[2:]])
    path.write_text("\n".join(lines) + "\n")
    return path


def _open_circuit(tmp_path):
    import skrf

    n = network()
    s = np.zeros_like(n.s)
    s[:, 0, 0] = s[:, 1, 1] = 1.0
    s[:, 0, 1] = s[:, 1, 0] = 1e-3
    path = tmp_path / "m.s2p"
    skrf.Network(frequency=n.frequency, s=s, name="m").write_touchstone(str(path))
    return path


@pytest.mark.parametrize(
    "make, message",
    [
        (_one_port, "a one-port file (S11 only); tune needs a two-port measurement"),
        (_narrow_band, "covers 850-940 MHz, which does not cover filter 6p2z's grid 850-950 MHz"),
        (_nan, "1 frequency point(s) with NaN or infinite values (first at 890 MHz)"),
        (_open_circuit, "far outside the training distribution"),
        (lambda tmp_path: tmp_path / "missing.s2p", "missing.s2p: no such file"),
    ],
    ids=["one-port", "band", "nan", "far-outside", "missing"],
)
def test_unusable_measurements_exit_2_with_one_line_and_no_session(make, message, store, uri, tmp_path):
    path, session = make(tmp_path), tmp_path / "session.json"
    result = tune("--run", store["sac"], "--touchstone", str(path), "--state", str(session), uri=uri)
    assert result.exit_code == 2 and message in result.output, result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    assert not session.exists()


def test_far_outside_is_a_warning_with_force_and_after_the_first_measurement(store, uri, tmp_path):
    from cftool.bench import Tuner, read_touchstone

    result = tune("--run", store["sac"], "--touchstone", str(_open_circuit(tmp_path)), "--force", uri=uri)
    assert result.exit_code == 0 and "Warning: far outside the training distribution" in result.stderr
    tuner = Tuner.from_run(store["sac"], tracking_uri=uri)
    from cftool.simulate import measure_after_turns

    assert not tuner.step(measure_after_turns(SPEC, 11, []).sparams).warnings  # a detuned start, as SParameters
    answer = tuner.step(read_touchstone(_open_circuit(tmp_path)))  # after a turn: warned, not refused
    assert any("far outside" in w for w in answer.warnings) and answer.turns


def test_reference_impedance_is_renormalised_with_a_warning(tmp_path):
    from cftool.bench import to_grid

    n = network()
    other = n.copy()
    other.renormalize(75.0)
    path = tmp_path / "m75.s2p"
    other.write_touchstone(str(path), r_ref=75.0)
    from cftool.bench import read_touchstone

    read = read_touchstone(path)
    assert np.allclose(read.z0, 75.0)
    sparams, warnings = to_grid(read, SPEC)
    assert any("reference impedance 75 ohm" in w and "renormalised to 50 ohm" in w for w in warnings), warnings
    reference, none = to_grid(n, SPEC)
    assert not none
    np.testing.assert_allclose(sparams.stacked(), reference.stacked(), rtol=0, atol=1e-12)


def test_coarse_file_warns_that_it_is_interpolated():
    from cftool.bench import to_grid

    _, warnings = to_grid(network()[::2], SPEC)
    assert any("coarser than filter 6p2z's 1 MHz grid" in w for w in warnings), warnings


def test_port_delay_is_de_embedded(tmp_path):
    """A measurement behind 35 ps (port 1) and 80 ps (port 2) of line, de-embedded, is the filter's own."""
    from cftool.bench import port_delays, read_touchstone, to_grid

    n = network()
    w = 2 * np.pi * n.f
    t1, t2 = 35e-12, 80e-12
    delayed = n.copy()
    delayed.s[:, 0, 0] *= np.exp(-2j * w * t1)
    delayed.s[:, 1, 1] *= np.exp(-2j * w * t2)
    delayed.s[:, 0, 1] *= np.exp(-1j * w * (t1 + t2))
    delayed.s[:, 1, 0] *= np.exp(-1j * w * (t1 + t2))
    path = tmp_path / "delayed.s2p"
    delayed.write_touchstone(str(path))
    reference, _ = to_grid(n, SPEC)
    raw, _ = to_grid(read_touchstone(path), SPEC)
    assert np.abs(raw.s11 - reference.s11).max() > 0.1  # the delay turns the phase
    fixed, _ = to_grid(read_touchstone(path), SPEC, port_delays([35, 80]))
    np.testing.assert_allclose(fixed.stacked(), reference.stacked(), rtol=0, atol=1e-12)
    assert port_delays([20]) == (20.0, 20.0) and port_delays(None) == (0.0, 0.0)


def test_bad_options_exit_2_with_one_line(store, uri, tmp_path):
    measured = tmp_path / "m.s2p"
    simulate("--measured", "--touchstone", str(measured))
    turns = tmp_path / "turns.json"
    turns.write_text(json.dumps({"filter": "6p2z", "turns": [{"R9": 10.0}]}))
    for args, message in (
        (
            [
                "tune",
                "--run",
                store["sac"],
                "--touchstone",
                str(measured),
                "--port-delay",
                "1",
                "--port-delay",
                "2",
                "--port-delay",
                "3",
                "--tracking-uri",
                uri,
            ],
            "--port-delay takes one value (both ports) or two",
        ),
        (["tune", "--touchstone", str(measured)], "give the agent with --run or --checkpoint"),
        (["simulate", "--filter", "6p2z", "--measured"], "--measured simulates a detuned filter: add --detuned"),
        (["simulate", "--filter", "6p2z", "--detuned", "--touchstone-format", "xy"], "--touchstone-format xy"),
        (["simulate", "--filter", "6p2z", "--detuned", "--apply-turns", str(turns)], "unknown screw(s) R9"),
        (["simulate", "--filter", "8p4z", "--detuned", "--apply-turns", str(turns)], "turns for filter 6p2z, not 8p4z"),
    ):
        result = runner.invoke(app, args)
        assert result.exit_code == 2 and message in result.output, (args, result.output)
        assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1, result.output


def test_simulate_apply_turns_is_the_episode_measurement(tmp_path):
    """``simulate --apply-turns`` writes what the environment measures after those turns (noise included)."""
    from cftool.bench import read_touchstone, to_grid
    from cftool.envs.core import TuningCore

    turns = tmp_path / "turns.json"
    actions = [np.linspace(-0.2, 0.2, SPEC.n_screws), np.full(SPEC.n_screws, 0.05)]
    degrees = [{n: float(a) * 1080.0 for n, a in zip(SPEC.screw_names, step)} for step in actions]
    turns.write_text(json.dumps({"turns": degrees}))
    for form in ("ri", "db"):
        path = tmp_path / f"m-{form}.s2p"
        simulate("--apply-turns", str(turns), "--touchstone", str(path), "--touchstone-format", form)
        core = TuningCore(SPEC, 1)
        core.seed(0, 11)
        core.reset()
        for a in actions:
            result = core.step(a[None])
        sparams, _ = to_grid(read_touchstone(path), SPEC)
        np.testing.assert_allclose(
            sparams.stacked(), result.measured.stacked(), rtol=0, atol=0 if form == "ri" else 1e-12
        )


def small_spec(path):
    """A three-pole, one-zero triplet (designs in seconds), with a placeholder nominal to design."""
    import yaml

    raw = yaml.safe_load((SPEC_DIR / "6p2z.yaml").read_text())
    raw.update(name="3p1z", description="Three-pole, one-zero triplet (a test filter).")
    raw["grid"] = {"start_mhz": 860.0, "stop_mhz": 940.0, "step_mhz": 2.0}
    raw["masks"] = [
        {"parameter": "S11", "band_mhz": [890.0, 910.0], "bound": "<=", "level_db": -20.0},
        {"parameter": "S21", "band_mhz": [890.0, 910.0], "bound": ">=", "level_db": -1.5},
        {"parameter": "S21", "band_mhz": [920.0, 940.0], "bound": "<=", "level_db": -20.0},
    ]
    raw["topology"] = {"couplings": [[1, 2], [2, 3], [1, 3]], "source": 1, "load": 3}
    raw["nominal"] = {
        "resonators": [0.0, 0.0, 0.0],
        "couplings": [1.0, 1.0, 0.1],
        "source_coupling": 1.0,
        "load_coupling": 1.0,
        "qu": 3000.0,
    }
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def test_design_command_reports_and_writes_a_nominal_that_meets_the_masks(tmp_path):
    from cftool.simulate import simulate as simulate_spec
    from cftool.spec import load_spec

    path = small_spec(tmp_path / "3p1z.yaml")
    assert not simulate_spec(load_spec(path)).tuned  # the placeholder nominal
    result = runner.invoke(app, ["design", "--spec", str(path), "--write"])
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith("3p1z: generalised Chebyshev synthesis (3 poles, 1 transmission zeros, 26 dB)")
    assert "single-screw tolerances" in result.stdout and f"wrote {path}" in result.stdout
    spec = load_spec(path)
    printed = result.stdout.split("resonators  ")[1].splitlines()[0]
    assert printed == "[" + ", ".join(f"{v:g}" for v in spec.nominal.resonators) + "]"
    assert simulate_spec(spec).tuned and f"cftool design --spec {path} --write" in path.read_text()


def test_design_bad_inputs_exit_2_with_one_line(tmp_path):
    for args, message in (
        (["design", "--filter", "9p9z"], "9p9z"),
        (["design", "--filter", "6p2z", "--return-loss", "-3"], "--return-loss -3: give a return loss in dB"),
    ):
        result = runner.invoke(app, args)
        assert result.exit_code == 2 and message in result.output, result.output
        assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("command", ["tune", "design"])
def test_help_shows_no_bool_type_for_flags(command):
    result = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and "<bool>" not in result.stdout and "--help" in result.stdout
