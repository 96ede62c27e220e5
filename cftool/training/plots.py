"""The learning-curve artifact every training run gets: success (%) against env steps."""

from __future__ import annotations

from pathlib import Path

LEARNING_CURVE = "plots/learning_curve.png"


def write_learning_curve(run, artifact_file: str = LEARNING_CURVE) -> Path | None:
    """Plot the run's ``eval/success_rate`` in percent, with its 95 % Wilson band, against env steps;
    returns the artifact's local path, or None when the run has no evaluation yet."""
    import numpy as np

    history = run.metric_history("eval/success_rate")
    if not history:
        return None
    low = dict(run.metric_history("eval/success_ci_low"))
    high = dict(run.metric_history("eval/success_ci_high"))
    from matplotlib.figure import Figure  # no pyplot: no backend, no global state

    steps = np.array([s for s, _ in history])
    rate = 100 * np.array([v for _, v in history])
    band_low = 100 * np.array([low.get(s, np.nan) for s in steps])
    band_high = 100 * np.array([high.get(s, np.nan) for s in steps])
    fig = Figure(figsize=(6, 3.5), layout="constrained")
    ax = fig.add_subplot()
    ax.fill_between(steps, band_low, band_high, alpha=0.25, lw=0, label="95 % interval")
    ax.plot(steps, rate, marker="o", ms=3, label="success")
    ax.set(xlabel="environment steps", ylabel="success (%)", ylim=(-2, 102), title=f"{run.name} ({run.run_id[:8]})")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    return run.log_figure(fig, artifact_file)
