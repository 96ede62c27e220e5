"""The ``cftool`` command line: a thin layer that parses options and calls the library.

Heavy packages (torch, mlflow, stable-baselines3, matplotlib) are imported inside the commands so
``cftool --help`` stays instant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    name="cftool",
    help="Train, evaluate and compare reinforcement-learning agents that tune microwave cavity filters.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

FilterOption = typer.Option(None, "--filter", "-f", help="Built-in filter: 6p2z or 8p4z.")
SpecOption = typer.Option(None, "--spec", help="A filter spec YAML file (instead of --filter).", dir_okay=False)


def fail(message: str, code: int = 2) -> None:
    """Print one line to stderr and exit (2: usage error, 1: runtime failure)."""
    typer.echo(f"Error: {message}", err=True)
    raise typer.Exit(code)


def load_filter_spec(filter_name: Optional[str], spec_file: Optional[Path]):
    """Resolve ``--filter``/``--spec`` to a validated spec, or exit 2 with one line."""
    from cftool.spec import SpecError, resolve_spec

    try:
        return resolve_spec(filter_name, spec_file)
    except SpecError as exc:
        fail(str(exc))


def _not_built(command: str) -> None:
    fail(f"'cftool {command}' is not built yet in this version of cftool", code=2)


@app.command()
def simulate(
    filter_name: Optional[str] = FilterOption,
    spec_file: Optional[Path] = SpecOption,
    detuned: bool = typer.Option(False, "--detuned", help="Simulate an i.i.d. detuned instance, as the environment draws it."),
    seed: int = typer.Option(0, "--seed", help="Seed of the detuned instance (same seed, same instance as env.reset(seed=...))."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write a network-analyser style plot (PNG).", dir_okay=False),
    touchstone: Optional[Path] = typer.Option(None, "--touchstone", help="Write the response as a Touchstone .s2p file.", dir_okay=False),
    json_output: bool = typer.Option(False, "--json", help="Print the results as JSON instead of a table."),
) -> None:
    """Simulate a filter's response and check it against its masks."""
    _not_built("simulate")


@app.command()
def collect() -> None:
    """Collect trajectories into an HDF5 (Minari layout) dataset."""
    _not_built("collect")


@app.command("train-dreamer")
def train_dreamer() -> None:
    """Train the Dreamer agent (learned-variance decoder)."""
    _not_built("train-dreamer")


@app.command("train-sac")
def train_sac() -> None:
    """Train the stable-baselines3 SAC baseline."""
    _not_built("train-sac")


@app.command()
def evaluate() -> None:
    """Evaluate an agent on i.i.d. detuned filters."""
    _not_built("evaluate")


@app.command()
def compare() -> None:
    """Sample-complexity tables and learning curves from the tracked runs."""
    _not_built("compare")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
