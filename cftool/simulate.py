"""Simulate one filter instance and check it against its masks (the library behind ``cftool simulate``).

The nominal (tuned) filter is :meth:`FilterModel.nominal_response`. A detuned instance is drawn exactly
as the environment draws the instance of ``reset(seed=N)``::

    rng = np.random.default_rng(seed)
    offsets, nt = FilterModel(spec).sample(rng, 1)      # the first draw from the fresh generator
    sparams = model.response(offsets, nt)               # noise-free

so ``cftool simulate --detuned --seed N`` shows the filter an agent starts from after ``reset(seed=N)``.

Example::

    from cftool.spec import resolve_spec
    from cftool.simulate import simulate

    result = simulate(resolve_spec("8p4z"), detuned=True, seed=3)
    result.tuned, result.to_dict()["masks"]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cftool.sim.filter import FilterModel, NonTunables
from cftool.sim.masks import MaskEvaluator, MaskReport
from cftool.sim.network import SParameters
from cftool.spec import DEGREES_PER_UNIT_ACTION, FilterSpec

#: Seed of ``--detuned`` when no ``--seed`` is given.
DEFAULT_SEED = 0


def draw_instance(spec: FilterSpec, seed: int, model: FilterModel | None = None) -> tuple[np.ndarray, NonTunables]:
    """Screw offsets ``[1, m]`` and non-tunables of the detuned instance of ``seed`` (as ``env.reset(seed=seed)``)."""
    model = model or FilterModel(spec)
    return model.sample(np.random.default_rng(seed), 1)


@dataclass(frozen=True)
class SimulationResult:
    """One simulated instance: its response, its mask report and how it was drawn."""

    spec: FilterSpec
    sparams: SParameters  # batch of one
    report: MaskReport  # batch of one
    detuned: bool
    seed: int | None  # None for the nominal filter
    offsets: np.ndarray  # [m] screw offsets from the tuned angles, unit actions (zeros for nominal)
    turns: int | None = None  # the environment's noisy measurement after this many turns (None: noise-free)

    @property
    def tuned(self) -> bool:
        return bool(self.report.tuned[0])

    @property
    def status(self) -> str:
        status = ("detuned" if self.detuned else "nominal") + (f", seed {self.seed}" if self.seed is not None else "")
        if self.turns is not None:
            status += f", measured after {self.turns} turn{'' if self.turns == 1 else 's'}"
        return status

    def mask_rows(self) -> list[dict[str, Any]]:
        """One dict per mask requirement, in spec order."""
        rows = []
        for k, mask in enumerate(self.spec.masks):
            rows.append(
                {
                    "label": mask.label,
                    "parameter": mask.parameter,
                    "band_mhz": [float(mask.band_mhz[0]), float(mask.band_mhz[1])],
                    "bound": mask.bound,
                    "level_db": float(mask.level_db),
                    "worst_db": _finite(self.report.worst_db[0, k]),
                    "margin_db": _finite(self.report.margin_db[0, k]),
                    "passed": bool(self.report.passed[0, k]),
                }
            )
        return rows

    def to_dict(self, tolerances: dict[str, float] | None = None) -> dict[str, Any]:
        """A JSON-ready summary; ``tolerances`` as from :func:`single_screw_tolerances` (or None)."""
        return {
            "filter": self.spec.name,
            "detuned": self.detuned,
            "seed": self.seed,
            "tuned": self.tuned,
            "masks": self.mask_rows(),
            "single_screw_tolerances": tolerances_to_dict(tolerances),
        }


def simulate(spec: FilterSpec, detuned: bool = False, seed: int | None = None) -> SimulationResult:
    """Simulate the nominal filter, or the detuned instance of ``seed`` (default :data:`DEFAULT_SEED`)."""
    if seed is not None and not detuned:
        raise ValueError("a seed selects a detuned instance: pass detuned=True")
    model = FilterModel(spec)
    if detuned:
        seed = DEFAULT_SEED if seed is None else int(seed)
        offsets, nt = draw_instance(spec, seed, model)
        sparams = model.response(offsets, nt)
    else:
        offsets = np.zeros((1, model.n_screws))
        sparams = model.nominal_response()
    report = MaskEvaluator(spec).evaluate(sparams)
    return SimulationResult(spec, sparams, report, detuned, seed if detuned else None, offsets[0])


def measure_after_turns(spec: FilterSpec, seed: int, actions: list[np.ndarray]) -> SimulationResult:
    """The environment's measurement of the detuned instance of ``seed`` after the screw turns
    ``actions`` (one ``[m]`` array of unit actions per step, in order): the episode of
    ``env.reset(seed=seed)`` replayed with those actions, noise and jitter included (they are
    functions of the episode key and the step count), so the response is the one the environment
    observes at that step, bit for bit — a simulated bench for ``cftool tune``. No actions: the
    measurement after the reset."""
    from cftool.envs.core import TuningCore

    core = TuningCore(spec, num_envs=1)
    core.seed(0, int(seed))
    _, report = core.reset()
    for action in actions:
        report = core.step(np.asarray(action, dtype=np.float64).reshape(1, spec.n_screws)).report
    sparams = core.current_measured()
    return SimulationResult(spec, sparams, report, True, int(seed), core.offsets[0].copy(), turns=len(actions))


def single_screw_tolerances(spec: FilterSpec) -> dict[str, float]:
    """Screw name → smallest offset (unit actions) at which that screw alone fails the spec.

    Delegates to :func:`cftool.design.single_screw_tolerances` (imported here, lazily).
    """
    from cftool.design import single_screw_tolerances as compute

    return compute(spec)


def tolerances_to_dict(tolerances: dict[str, float] | None) -> dict[str, dict[str, float | None]] | None:
    """``{screw: {"unit_actions": t, "degrees": t·1080}}``; non-finite values (never fails) become None."""
    if tolerances is None:
        return None
    out = {}
    for name, value in tolerances.items():
        t = _finite(value)
        out[str(name)] = {"unit_actions": t, "degrees": None if t is None else t * DEGREES_PER_UNIT_ACTION}
    return out


def write_touchstone(result: SimulationResult, path: str | Path, form: str = "ri") -> Path:
    """Write the simulated instance as a Touchstone ``.s2p`` file (``form``: ri, ma or db)."""
    return result.sparams.write_touchstone(path, index=0, form=form)


def write_plot(result: SimulationResult, path: str | Path, dpi: int = 120) -> Path:
    """Write a network-analyser style plot of the simulated instance (PNG or any format matplotlib knows)."""
    from cftool.plotting import plot_response

    path = Path(path)
    fig = plot_response(result.spec, result.sparams, 0, title=plot_title(result))
    fig.savefig(path, dpi=dpi)
    return path


def plot_title(result: SimulationResult) -> str:
    state = "tuned" if result.tuned else "not tuned"
    return f"{result.spec.name} — {result.status} — {state}"


def _finite(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None
