"""From simulator to bench: a trained agent proposes the next screw turns from a measured response.

An engineer measures the filter on a network analyser, exports a two-port Touchstone file, and asks
the agent for the next turns; turns the screws; measures again. :class:`Tuner` is that loop's agent
side (the library behind ``cftool tune``, usable from a lab-automation script)::

    from cftool.bench import Tuner, read_touchstone

    tuner = Tuner.from_run("dreamer-seed0")           # a training run (id or name), or Tuner.from_checkpoint
    answer = tuner.step(read_touchstone("measured.s2p"))
    for turn in answer.turns:                          # screw, degrees (+ = clockwise), direction
        print(turn.screw, turn.degrees, turn.direction)
    tuner.save("tune-session.json")                    # recurrent state, step count, previous action, turns

A measurement (a :class:`skrf.Network` or :class:`~cftool.sim.network.SParameters` of one filter) is
checked (two ports, 50 Ω, finite, covering the spec's grid), optionally de-embedded of the connectors'
delay (``port_delay_ps``, one way, per port), resampled to the spec's grid (linear in Re/Im) and turned
into the observation by the environment's own measurement kernel
(:meth:`cftool.envs.core.TuningCore.observe`), so a file holding the response an episode measured gives
that episode's observation and the agent's actions of that episode. 1 unit action = the spec's
:data:`~cftool.spec.DEGREES_PER_UNIT_ACTION` degrees; a positive turn is clockwise.
"""

from __future__ import annotations

import base64
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cftool.sim.network import SParameters
from cftool.spec import DEGREES_PER_UNIT_ACTION, FilterSpec

SESSION_FORMAT = "cftool-tune-session"
SESSION_VERSION = 1
#: The model's (and the environment's) port reference impedance, ohms.
REFERENCE_OHMS = 50.0
#: Detuned instances drawn to calibrate the "far outside the training distribution" check.
CALIBRATION_INSTANCES = 4096
CALIBRATION_SEED = 20260101


class BenchError(ValueError):
    """A measurement or session that cannot be used; one line. The CLI exits 2 with it."""


# --- the measurement ----------------------------------------------------------------------------------
def read_touchstone(path: str | Path):
    """A Touchstone file as a :class:`skrf.Network` (any frequency unit, RI/MA/DB); :class:`BenchError`
    when it does not exist or does not parse."""
    import skrf

    path = Path(path)
    if not path.is_file():
        raise BenchError(f"--touchstone {path}: no such file")
    try:
        return skrf.Network(str(path))
    except Exception as exc:  # noqa: BLE001 - skrf raises many kinds for a malformed file
        reason = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise BenchError(f"--touchstone {path}: not a readable Touchstone file ({reason})") from None


def _as_arrays(measurement) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(freq Hz ``[N]``, S ``[N, 4]`` in S11, S12, S21, S22 order, z0 ``[N, ports]``, name)."""
    if isinstance(measurement, SParameters):
        if measurement.batch_size != 1:
            raise BenchError(f"a measurement is one filter; got a batch of {measurement.batch_size}")
        s = measurement.stacked()[0]
        return np.asarray(measurement.freq_hz, float), s, np.full((len(s), 2), REFERENCE_OHMS), "measurement"
    name = getattr(measurement, "name", None) or "measurement"
    if measurement.nports != 2:
        what = "a one-port file (S11 only)" if measurement.nports == 1 else f"a {measurement.nports}-port file"
        raise BenchError(f"{name}: {what}; tune needs a two-port measurement (S11, S21, S12, S22)")
    s = measurement.s
    stacked = np.stack([s[:, 0, 0], s[:, 0, 1], s[:, 1, 0], s[:, 1, 1]], axis=-1)
    return np.asarray(measurement.f, float), stacked, np.asarray(measurement.z0), name


def _renormalized(measurement, z0: np.ndarray, name: str, warnings: list[str]):
    """``measurement`` at the model's 50 Ω reference (renormalised, with a warning, when it is not)."""
    if np.allclose(z0, REFERENCE_OHMS, rtol=1e-9, atol=0.0):
        return measurement
    values = ", ".join(f"{v:g}" for v in np.unique(np.round(np.real(z0), 6))[:4])
    warnings.append(
        f"{name}: reference impedance {values} ohm, not the model's {REFERENCE_OHMS:g} ohm: renormalised to "
        f"{REFERENCE_OHMS:g} ohm (check the analyser's port setting if that is unexpected)"
    )
    network = measurement.copy()
    network.renormalize(REFERENCE_OHMS)
    return network


def to_grid(measurement, spec: FilterSpec, port_delay_ps=(0.0, 0.0)) -> tuple[SParameters, list[str]]:
    """The measurement checked, de-embedded and resampled to the spec's grid: (SParameters ``[1, F]``,
    warnings). Raises :class:`BenchError` (one line) for what cannot be used: not two ports, NaN/inf
    values, a band that does not cover the grid. ``port_delay_ps``: the one-way delay (ps) of each
    port's connector/cable, removed from the phase (reflections see it twice, transmission once per port)."""
    warnings: list[str] = []
    _, _, z0, name = _as_arrays(measurement)
    if not isinstance(measurement, SParameters):
        measurement = _renormalized(measurement, z0, name, warnings)
    freq, s, _, name = _as_arrays(measurement)
    bad = ~np.isfinite(s).all(axis=1) | ~np.isfinite(freq)
    if bad.any():
        at = freq[np.flatnonzero(bad)[0]] / 1e6
        raise BenchError(
            f"{name}: {int(bad.sum())} frequency point(s) with NaN or infinite values (first at {at:g} MHz)"
        )
    order = np.argsort(freq, kind="stable")
    freq, s = freq[order], s[order]
    if np.any(np.diff(freq) <= 0):
        raise BenchError(f"{name}: repeated frequency points")
    grid = spec.freq_hz()
    step = float(np.min(np.diff(grid))) if len(grid) > 1 else 1.0
    tol = 1e-6 * step
    if freq[0] > grid[0] + tol or freq[-1] < grid[-1] - tol:
        raise BenchError(
            f"{name}: covers {freq[0] / 1e6:g}-{freq[-1] / 1e6:g} MHz, which does not cover filter {spec.name}'s "
            f"grid {grid[0] / 1e6:g}-{grid[-1] / 1e6:g} MHz: measure the whole band"
        )
    inside = freq[(freq >= grid[0] - step) & (freq <= grid[-1] + step)]
    widest = float(np.max(np.diff(inside))) if len(inside) > 1 else np.inf
    if widest > step * (1 + 1e-6):
        warnings.append(
            f"{name}: points up to {widest / 1e6:g} MHz apart, coarser than filter {spec.name}'s {step / 1e6:g} MHz "
            "grid: the response between them is interpolated; measure with at least the grid's points"
        )
    s = _de_embedded(freq, s, port_delay_ps)
    resampled = [np.interp(grid, freq, s[:, p].real) + 1j * np.interp(grid, freq, s[:, p].imag) for p in range(4)]
    return SParameters(grid, *(r[None, :] for r in resampled)), warnings


def _de_embedded(freq: np.ndarray, s: np.ndarray, port_delay_ps) -> np.ndarray:
    """``s`` ``[N, 4]`` with the ports' one-way delays (ps) taken out of the phase: S11·e^{jω2τ1},
    S22·e^{jω2τ2}, S21 and S12·e^{jω(τ1+τ2)} (a delay line multiplies by e^{−jωτ})."""
    t1, t2 = (float(t) * 1e-12 for t in port_delay_ps)
    if t1 == 0.0 and t2 == 0.0:
        return s
    w = 2.0 * np.pi * freq
    factors = np.stack(
        [np.exp(2j * w * t1), np.exp(1j * w * (t1 + t2)), np.exp(1j * w * (t1 + t2)), np.exp(2j * w * t2)]
    )
    return s * factors.T


def port_delays(values) -> tuple[float, float]:
    """``--port-delay``: none → (0, 0); one value → both ports; two → port 1, port 2 (ps)."""
    values = [float(v) for v in (values or ())]
    if len(values) > 2:
        raise BenchError(f"--port-delay takes one value (both ports) or two (port 1, port 2), got {len(values)}")
    if any(not np.isfinite(v) for v in values):
        raise BenchError("--port-delay must be a finite number of picoseconds")
    return (0.0, 0.0) if not values else (values[0], values[-1])


_CALIBRATION: dict[str, tuple[np.ndarray, float]] = {}


def training_range(spec: FilterSpec) -> tuple[np.ndarray, float]:
    """(per mask the lowest margin dB, the largest total violation dB) over :data:`CALIBRATION_INSTANCES`
    detuned instances as episodes start (seeded: the same thresholds every call). A first measurement
    beyond either — every mask worse than any start, or more violation in all than any start — is far
    outside what the agent was trained on (measured on 6p2z: the largest total is 813 dB, the median 443;
    an open circuit gives 1649, a through line 2450)."""
    key = spec_digest(spec)
    if key not in _CALIBRATION:
        from cftool.sim.filter import FilterModel
        from cftool.sim.masks import MaskEvaluator

        model = FilterModel(spec)
        offsets, nt = model.sample(np.random.default_rng(CALIBRATION_SEED), CALIBRATION_INSTANCES)
        report = MaskEvaluator(spec).evaluate(model.response(offsets, nt))
        _CALIBRATION[key] = (np.nanmin(report.margin_db, axis=0), float(report.total_violation_db.max()))
    return _CALIBRATION[key]


def far_outside(spec: FilterSpec, margins: np.ndarray, total_violation_db: float) -> str | None:
    """Why a response (its mask margins ``[n_masks]`` and total violation, dB) is far outside the detuned
    filters the agent was trained on (:func:`training_range`), or None when it is not."""
    lowest, largest = training_range(spec)
    if not (np.all(margins < lowest) or total_violation_db > largest):
        return None
    return (
        f"mask margins {', '.join(f'{m:+.1f}' for m in margins)} dB, total violation {total_violation_db:.0f} dB "
        f"(the detuned filters it was trained on: at most {largest:.0f} dB, and per mask no worse than "
        f"{', '.join(f'{m:+.1f}' for m in lowest)} dB); is this the right filter, are the cables and the "
        "calibration right?"
    )


def spec_digest(spec: FilterSpec) -> str:
    """A short hash of the filter's whole spec: a session refuses another filter with the same name."""
    return hashlib.sha256(spec.model_dump_json().encode()).hexdigest()[:16]


# --- the agent's answer -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Turn:
    """One screw's proposed turn: ``unit`` in actions (±1 = the maximum angle), ``degrees`` signed (+ = clockwise)."""

    screw: str
    unit: float
    degrees: float

    @property
    def direction(self) -> str:
        return "clockwise" if self.degrees > 0 else "counter-clockwise" if self.degrees < 0 else "-"


@dataclass
class TuneStep:
    """The answer to one measurement: ``step`` is the measurement's number in the session (0 = first),
    ``turns`` empty when the filter meets every mask (nothing to turn)."""

    step: int
    turns: list[Turn]
    action: np.ndarray | None  # [m] unit actions, None when tuned
    margins_db: dict[str, float]
    passed: dict[str, bool]
    tuned: bool
    sparams: SParameters  # the measurement on the spec's grid (de-embedded)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "tuned": self.tuned,
            "turns": [{"screw": t.screw, "degrees": t.degrees, "direction": t.direction} for t in self.turns],
            "margins_db": {k: (None if not np.isfinite(v) else float(v)) for k, v in self.margins_db.items()},
            "warnings": list(self.warnings),
        }


# --- the tuner ----------------------------------------------------------------------------------------
class Tuner:
    """A trained agent playing one tuning episode on a real (or simulated) filter, one measurement at a
    time, as the environment's evaluation plays it (deterministic actions, the recurrent state carried,
    ``episode_start`` on the first measurement). Build it with :meth:`from_run` or :meth:`from_checkpoint`."""

    def __init__(self, target):
        self.target = target
        self.spec: FilterSpec = target.spec
        self.policy = target.policy
        self._core = None
        self.reset()

    @classmethod
    def from_run(cls, run: str, tracking_uri: str | None = None) -> "Tuner":
        """The newest checkpoint of training run ``run`` (id or name); :class:`BenchError` if not loadable."""
        from cftool import tracking
        from cftool.loading import TargetError, from_run

        uri = tracking.resolve_tracking_uri(tracking_uri)
        store = tracking.sqlite_store_path(uri)
        if store is not None and not store.is_file():  # do not create a store to look in it
            raise BenchError(
                f"--run {run}: no tracking store {uri} (give --tracking-uri, or run where the training's mlflow.db is)"
            )
        try:
            return cls(from_run(tracking.find_run(run, tracking_uri=uri, require_checkpoint=True)))
        except (TargetError, tracking.TrackingError) as exc:
            raise BenchError(str(exc)) from None

    @classmethod
    def from_checkpoint(cls, path, filter_name=None, spec_file=None, tracking_uri=None) -> "Tuner":
        """A checkpoint file or folder (its filter: the spec stored with it, else ``filter_name``/``spec_file``)."""
        from cftool.loading import TargetError, from_checkpoint

        try:
            return cls(from_checkpoint(Path(path), filter_name, spec_file, tracking_uri))
        except TargetError as exc:
            raise BenchError(str(exc)) from None

    @property
    def agent_id(self) -> str:
        """The training run's id, else the checkpoint's path: what a session belongs to."""
        return self.target.training_run_id or str(self.target.checkpoint)

    def reset(self) -> None:
        """Start a new episode (the next measurement is the first)."""
        self.steps = 0
        self.state: Any = None
        self.previous_action: np.ndarray | None = None
        self.history: list[np.ndarray] = []
        self.tuned = False
        if hasattr(self.policy, "_plan_generator"):  # Dreamer's planning draws restart with a rollout
            self.policy._plan_generator = None

    def step(self, measurement, port_delay_ps=(0.0, 0.0), force: bool = False) -> TuneStep:
        """The turns for the filter as ``measurement`` (a :class:`skrf.Network` or :class:`SParameters`)
        shows it now, and the masks' margins. Raises :class:`BenchError` for an unusable measurement,
        and for a first measurement far outside the detuned filters the agent was trained on
        (:func:`far_outside`: another filter, a cable off) unless ``force``; later, that is a warning
        (the agent's own turns may have led there)."""
        from cftool.envs.core import TuningCore

        sparams, warnings = to_grid(measurement, self.spec, port_delay_ps)
        if self._core is None:
            self._core = TuningCore(self.spec, num_envs=1)
        obs, report = self._core.observe(sparams)
        margins = report.margin_db[0]
        labels = [m.label for m in self.spec.masks]
        outside = far_outside(self.spec, margins, float(report.total_violation_db[0]))
        if outside is not None:
            if self.steps == 0 and not force:
                raise BenchError(
                    f"the measurement is far outside the training distribution: {outside} (--force to tune anyway)"
                )
            warnings.append(f"far outside the training distribution: {outside}")
        if self.steps >= self.spec.episode.horizon:
            warnings.append(
                f"measurement {self.steps + 1} is past the agent's training episodes of {self.spec.episode.horizon} "
                "turns: its proposals there are untested"
            )
        answer = TuneStep(
            self.steps,
            [],
            None,
            dict(zip(labels, map(float, margins))),
            dict(zip(labels, map(bool, report.passed[0]))),
            bool(report.tuned[0]),
            sparams,
            warnings,
        )
        self.tuned = answer.tuned
        if answer.tuned:
            return answer
        episode_start = np.array([self.steps == 0])
        actions, self.state = self.policy.predict(obs, None if self.steps == 0 else self.state, episode_start, True)
        action = np.clip(np.asarray(actions, dtype=np.float32).reshape(self.spec.n_screws), -1.0, 1.0)
        answer.action = action
        answer.turns = [
            Turn(name, float(a), float(a) * DEGREES_PER_UNIT_ACTION) for name, a in zip(self.spec.screw_names, action)
        ]
        self.previous_action = action
        self.history.append(action)
        self.steps += 1
        return answer

    # --- the session file ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The session as JSON-ready data: who (run, filter), where (step count, previous action, the
        agent's recurrent state, its planning draws) and the turns proposed so far (degrees, in order)."""
        names = self.spec.screw_names
        generator = getattr(self.policy, "_plan_generator", None)
        return {
            "format": SESSION_FORMAT,
            "version": SESSION_VERSION,
            "agent": self.agent_id,
            "run_name": self.target.training_run_name,
            "algorithm": self.target.algorithm,
            "checkpoint_step": self.target.step,
            "filter": self.spec.name,
            "spec_digest": spec_digest(self.spec),
            "screws": names,
            "degrees_per_unit_action": DEGREES_PER_UNIT_ACTION,
            "steps": self.steps,
            "tuned": self.tuned,
            "previous_action": None if self.previous_action is None else self.previous_action.tolist(),
            "recurrent_state": _encode(self.state),
            "plan_generator": None
            if generator is None
            else base64.b64encode(generator.get_state().numpy().tobytes()).decode(),
            "turns": [
                {n: float(a) * DEGREES_PER_UNIT_ACTION for n, a in zip(names, action)} for action in self.history
            ],
        }

    def save(self, path: str | Path) -> Path:
        """Write the session (atomically: a failed write leaves the previous session)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        tmp.replace(path)
        return path

    def restore(self, data: dict[str, Any], where: str = "session") -> None:
        """Continue the session ``data`` (from :meth:`to_dict`); :class:`BenchError` when it belongs to
        another run or filter, or is not a session."""
        if not isinstance(data, dict) or data.get("format") != SESSION_FORMAT:
            raise BenchError(f"{where}: not a cftool tune session file")
        if data.get("agent") != self.agent_id:
            raise BenchError(
                f"{where} belongs to agent {data.get('agent')} ({data.get('run_name')}), not {self.agent_id}: "
                "give its --run, or --new to start a new session"
            )
        if data.get("filter") != self.spec.name or data.get("spec_digest") != spec_digest(self.spec):
            raise BenchError(
                f"{where} is a session of filter {data.get('filter')} (spec {data.get('spec_digest')}), not "
                f"{self.spec.name} (spec {spec_digest(self.spec)}): --new to start a new session"
            )
        self.reset()
        self.steps = int(data["steps"])
        self.tuned = bool(data.get("tuned", False))
        previous = data.get("previous_action")
        self.previous_action = None if previous is None else np.asarray(previous, dtype=np.float32)
        self.state = _decode(data.get("recurrent_state"))
        self.history = [
            np.asarray([t.get(n, 0.0) / DEGREES_PER_UNIT_ACTION for n in self.spec.screw_names], dtype=np.float32)
            for t in data.get("turns", [])
        ]
        if data.get("plan_generator") is not None and hasattr(self.policy, "_plan_generator"):
            import torch

            raw = np.frombuffer(base64.b64decode(data["plan_generator"]), dtype=np.uint8).copy()
            self.policy._plan_generator = torch.Generator()
            self.policy._plan_generator.set_state(torch.from_numpy(raw))

    def load(self, path: str | Path) -> None:
        """Continue the session in file ``path`` (see :meth:`restore`)."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise BenchError(f"--state {path}: cannot read the session ({' '.join(str(exc).split())[:160]})") from None
        try:
            self.restore(data, f"--state {path}")
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, BenchError):
                raise
            raise BenchError(f"--state {path}: a damaged session file ({type(exc).__name__}: {exc})") from None


def _encode(value: Any) -> Any:
    """A policy's recurrent state (nested tuples/dicts of torch tensors or arrays) as JSON, exactly."""
    if value is None:
        return None
    if isinstance(value, dict):
        return {"dict": {k: _encode(v) for k, v in value.items()}}
    if isinstance(value, (tuple, list)):
        return {"tuple": [_encode(v) for v in value]}
    if type(value).__module__.startswith("torch"):
        return {
            "torch": str(value.dtype).removeprefix("torch."),
            "shape": list(value.shape),
            "data": value.flatten().tolist(),
        }
    array = np.asarray(value)
    return {"numpy": array.dtype.str, "shape": list(array.shape), "data": array.flatten().tolist()}


def _decode(data: Any) -> Any:
    if data is None:
        return None
    if "dict" in data:
        return {k: _decode(v) for k, v in data["dict"].items()}
    if "tuple" in data:
        return tuple(_decode(v) for v in data["tuple"])
    if "torch" in data:
        import torch

        return torch.tensor(data["data"], dtype=getattr(torch, data["torch"])).reshape(data["shape"])
    return np.asarray(data["data"], dtype=np.dtype(data["numpy"])).reshape(data["shape"])


def load_turns(path: str | Path, spec: FilterSpec) -> list[np.ndarray]:
    """The turns of a turns file (a ``cftool tune`` session, or ``{"filter": ..., "turns": [...]}``, or the
    bare list), each step ``{screw: degrees}`` (screws left out: 0) or a list of degrees in screw order,
    as unit actions ``[m]``. :class:`BenchError` for another filter, an unknown screw or a bad value."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise BenchError(f"--apply-turns {path}: cannot read it ({' '.join(str(exc).split())[:160]})") from None
    if isinstance(data, dict):
        if data.get("filter") not in (None, spec.name):
            raise BenchError(f"--apply-turns {path}: turns for filter {data['filter']}, not {spec.name}")
        data = data.get("turns")
    if not isinstance(data, list):
        raise BenchError(f'--apply-turns {path}: expected a list of turns (one per step) under "turns"')
    names, out = spec.screw_names, []
    for k, step in enumerate(data):
        if isinstance(step, dict):
            unknown = sorted(set(step) - set(names))
            if unknown:
                raise BenchError(f"--apply-turns {path}: step {k} turns unknown screw(s) {', '.join(unknown)}")
            step = [step.get(n, 0.0) for n in names]
        try:
            degrees = np.asarray(step, dtype=np.float64)
        except (TypeError, ValueError):
            degrees = np.full(0, np.nan)
        if degrees.shape != (len(names),) or not np.isfinite(degrees).all():
            raise BenchError(f"--apply-turns {path}: step {k} is not {len(names)} finite angles in degrees")
        out.append(degrees / DEGREES_PER_UNIT_ACTION)
    return out


# --- the report ---------------------------------------------------------------------------------------
def print_answer(answer: TuneStep, tuner: Tuner, written: list[Path]) -> None:
    """``cftool tune``'s report: the turns (one row per screw), the masks' margins, what to do next."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    spec = tuner.spec
    after = f"after {answer.step} turn{'' if answer.step == 1 else 's'}"
    console.print(f"{spec.name}, measurement {answer.step + 1} of the session ({after}); agent {tuner.target.label}")
    if answer.turns:
        turns = Table(title="Turn the screws", title_justify="left")
        for column, justify in (("Screw", "left"), ("Turn deg", "right"), ("Direction", "left"), ("Turns", "right")):
            turns.add_column(column, justify=justify, no_wrap=True)
        for t in answer.turns:
            turns.add_row(t.screw, f"{t.degrees:+.1f}", t.direction, f"{t.degrees / 360.0:+.3f}")
        console.print(turns)
    masks = Table(title="The masks now", title_justify="left")
    for column, justify in (("Mask", "left"), ("Margin dB", "right"), ("Result", "center")):
        masks.add_column(column, justify=justify, no_wrap=True)
    for label, margin in answer.margins_db.items():
        verdict = "[green]PASS[/green]" if answer.passed[label] else "[red]FAIL[/red]"
        masks.add_row(label, "n/a" if not np.isfinite(margin) else f"{margin:+.2f}", verdict)
    console.print(masks)
    failed = sum(not p for p in answer.passed.values())
    if answer.tuned:
        console.print(
            f"[bold green]Tuned[/bold green]: all {len(answer.passed)} requirements met after {answer.step} "
            f"turn{'' if answer.step == 1 else 's'}: stop turning."
        )
    else:
        console.print(
            f"[bold red]Not tuned[/bold red]: {failed} of {len(answer.passed)} requirements fail. Turn the screws "
            f"as above (+ = clockwise, {DEGREES_PER_UNIT_ACTION:g} deg = the agent's largest turn), measure again "
            "and call tune again."
        )
    for path in written:
        console.print(f"Wrote {path}")


def write_plot(answer: TuneStep, tuner: Tuner, path: str | Path, dpi: int = 120) -> Path:
    """The measurement against the masks (network-analyser style) with the proposed turns beside it."""
    from cftool.plotting import plot_response

    state = "tuned" if answer.tuned else "not tuned"
    fig = plot_response(
        tuner.spec, answer.sparams, 0, title=f"{tuner.spec.name} — measurement {answer.step + 1} — {state}"
    )
    lines = ["proposed turns (deg)"] + [f"{t.screw:>5s} {t.degrees:+8.1f}" for t in answer.turns]
    if not answer.turns:
        lines = ["tuned: no turns"]
    fig.text(0.995, 0.02, "\n".join(lines), ha="right", va="bottom", family="monospace", fontsize=7)
    fig.savefig(Path(path), dpi=dpi)
    return Path(path)
