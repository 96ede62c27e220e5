"""The ``cftool`` command line: a thin layer that parses options and calls the library.

Heavy packages (torch, mlflow, stable-baselines3, matplotlib) are imported inside the commands so
``cftool --help`` stays instant.
"""

from __future__ import annotations

import copy
import functools
import sys
from pathlib import Path
from typing import Optional, Tuple

import typer
from typer.core import TyperGroup

try:  # typer 0.2x carries its own copy of click, whose exceptions its parser raises
    from typer._click import exceptions as _click_errors
except ImportError:  # pragma: no cover - a typer that runs on the click package
    from click import exceptions as _click_errors


class _CftoolGroup(TyperGroup):
    """cftool's command group: a usage error that click finds (an unknown option, a value out of
    range) is one ``Error: ...`` line, as every error cftool finds itself, and flags show no
    ``<bool>`` type in ``--help``."""

    def get_command(self, ctx, cmd_name: str):
        command = super().get_command(ctx, cmd_name)
        if command is not None:
            _untyped_flags(command, ctx)
            command.format_help = functools.partial(_format_command_help, command)  # readable at 80 columns
        return command

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        _untyped_flags(self, _HelpNames(self.context_settings.get("help_option_names", ["--help"])))
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _click_errors.NoArgsIsHelpError as exc:  # the help is printed already
            sys.exit(exc.exit_code)
        except _click_errors.ClickException as exc:
            ctx = getattr(exc, "ctx", None)
            usage = isinstance(exc, _click_errors.UsageError) and ctx is not None
            hint = f" (see: {ctx.command_path} --help)" if usage else ""
            typer.echo(f"Error: {' '.join(exc.format_message().split())}{hint}", err=True)
            sys.exit(exc.exit_code)
        except typer.Abort:
            typer.echo("Aborted.", err=True)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


class _HelpNames:
    """What ``Command.get_help_option`` reads of a context, for the group's own help option."""

    def __init__(self, names):
        self.help_option_names = list(names)


def _untyped_flags(command, ctx) -> None:
    """Give the flags of ``command`` (its help option included) an empty metavar: typer 0.29 shows
    ``<bool>`` beside every flag, as if it took a value."""
    params = list(command.params)
    if ctx is not None:
        help_option = command.get_help_option(ctx)  # cached on the command: the one its help shows
        if help_option is not None:
            params.append(help_option)
    for param in params:
        is_flag = getattr(param, "param_type_name", "") == "option" and getattr(param, "is_flag", False)
        if is_flag and param.metavar is None:
            param.metavar = ""


def _format_command_help(command, ctx, formatter) -> None:
    """A command's ``--help`` as typer draws it (usage, description, a panel of options), with the
    options in two columns, names and help, instead of typer's six (long, short, negative names,
    type, help): at 80 columns those left each option's help ~18 characters and cut words such as
    ``$MLFLOW_TRACKING_URI`` with "…". The names column takes at most 36 % of the panel (names wrap
    at spaces), so the help keeps ~47 characters at 80 columns; a word too long for it is folded,
    never cut. The texts are click's help records (defaults, ranges, ``[required]`` included)."""
    from rich.console import Console
    from rich.padding import Padding
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    console = Console(highlight=False)
    console.print(Padding(Text(command.get_usage(ctx), style="bold"), 1))
    if command.help:
        paragraphs = [" ".join(p.split()) for p in command.help.split("\n\n") if p.strip()]
        console.print(Padding(Text("\n\n".join(paragraphs)), (0, 1, 1, 1)))
    panels: dict[str, list[tuple[str, str]]] = {"Arguments": [], "Options": []}
    for param in command.get_params(ctx):
        if getattr(param, "hidden", False):
            continue
        if param.param_type_name == "argument":
            extra = " [required]" if param.required else ""
            panels["Arguments"].append((param.human_readable_name, (getattr(param, "help", None) or "") + extra))
        elif (record := param.get_help_record(ctx)) is not None:
            panels["Options"].append(record)
    inner = console.width - 4  # the panel's border and padding
    longest = max((len(name) for rows in panels.values() for name, _ in rows), default=0)
    names_width = max(1, min(longest, max(16, int(inner * 0.36))))
    for title, rows in panels.items():
        if not rows:
            continue
        table = Table.grid(padding=(0, 2))
        table.add_column(width=names_width, overflow="fold")
        table.add_column(ratio=1, overflow="fold")
        for name, text in rows:
            table.add_row(_styled_names(name), Text(text))
        console.print(Panel(table, title=title, title_align="left", border_style="dim", padding=(0, 1)))


def _styled_names(names: str):
    """``-f, --filter <str>`` with the option names in bold cyan and the value's metavar in yellow;
    ``<int range>`` is shown as ``<int>`` (the help text ends with the range, e.g. ``[x>=1]``)."""
    from rich.text import Text

    text = Text()
    for k, token in enumerate(names.replace(" range>", ">").split(" ")):
        style = "bold cyan" if token.startswith("-") else "dim" if token == "/" else "yellow"
        text.append((" " if k else "") + token, style=style)
    return text


app = typer.Typer(
    name="cftool",
    cls=_CftoolGroup,
    help="Train, evaluate and compare reinforcement-learning agents that tune microwave cavity filters.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _print_version(value: bool) -> None:
    if value:
        from cftool import __version__

        typer.echo(f"cftool {__version__}")
        raise typer.Exit()


@app.callback()
def _main_options(
    version: bool = typer.Option(
        False, "--version", is_eager=True, callback=_print_version, help="Print cftool's version and exit."
    ),
) -> None:
    """Train, evaluate and compare reinforcement-learning agents that tune microwave cavity filters."""


FilterOption = typer.Option(None, "--filter", "-f", help="Built-in filter: 6p2z or 8p4z.")
SpecOption = typer.Option(None, "--spec", help="A filter spec YAML file (instead of --filter).", dir_okay=False)


def fail(message: str, code: int = 2) -> None:
    """Print one line to stderr and exit (2: usage error, 1: runtime failure)."""
    typer.echo(f"Error: {message}", err=True)
    raise typer.Exit(code)


DatasetRootOption = typer.Option(
    None,
    "--dataset-root",
    file_okay=False,
    help="Dataset root folder (default: $MINARI_DATASETS_PATH or ~/.minari/datasets).",
)
#: The option's older name, still taken (not shown in --help).
DatasetRootAlias = typer.Option(None, "--root", file_okay=False, hidden=True)


def _dataset_root(root: Optional[Path], alias: Optional[Path]) -> Optional[Path]:
    """``--dataset-root``, or its old name ``--root``; both with different folders is an error."""
    if root is not None and alias is not None and root != alias:
        fail(
            f"--dataset-root {root} and --root {alias} name two folders: give --dataset-root alone "
            "(--root is its old name)"
        )
    return root if root is not None else alias


def check_tracking_store(tracking_uri: Optional[str]) -> str:
    """:func:`cftool.tracking.check_store`, or exit with its one line (2 for a malformed URI, else 1)."""
    from cftool.tracking import StoreError, check_store

    try:
        return check_store(tracking_uri)
    except StoreError as exc:
        fail(str(exc), code=2 if exc.usage else 1)


def load_filter_spec(filter_name: Optional[str], spec_file: Optional[Path]):
    """Resolve ``--filter``/``--spec`` to a validated spec, or exit 2 with one line."""
    from cftool.spec import SpecError, resolve_spec

    try:
        return resolve_spec(filter_name, spec_file)
    except SpecError as exc:
        fail(str(exc))


@app.command()
def simulate(
    filter_name: Optional[str] = FilterOption,
    spec_file: Optional[Path] = SpecOption,
    detuned: bool = typer.Option(
        False, "--detuned", help="Simulate an i.i.d. detuned instance, as the environment draws it."
    ),
    seed: Optional[int] = typer.Option(
        None,
        "--seed",
        min=0,
        help="Seed of the detuned instance (same seed, same instance as env.reset(seed=...)); "
        "default 0. Needs --detuned.",
    ),
    plot: Optional[Path] = typer.Option(
        None, "--plot", help="Write a network-analyser style plot (PNG).", dir_okay=False
    ),
    touchstone: Optional[Path] = typer.Option(
        None, "--touchstone", help="Write the response as a Touchstone .s2p file.", dir_okay=False
    ),
    json_output: bool = typer.Option(False, "--json", help="Print the results as JSON instead of a table."),
    measured: bool = typer.Option(
        False,
        "--measured",
        help="The environment's noisy measurement (what the agent observes) instead of the noise-free response; "
        "needs --detuned.",
    ),
    apply_turns: Optional[Path] = typer.Option(
        None,
        "--apply-turns",
        help="Turn the detuned filter's screws first: a turns file or a cftool tune session (degrees per screw, "
        "one entry per step); the measurement after them, as the environment's episode sees it. Implies --measured.",
        dir_okay=False,
    ),
    touchstone_format: str = typer.Option(
        "ri", "--touchstone-format", help="--touchstone data format: ri, ma (magnitude/angle) or db (dB/angle)."
    ),
) -> None:
    """Simulate a filter's response and check it against its masks."""
    spec = load_filter_spec(filter_name, spec_file)
    if seed is not None and not detuned:
        fail("--seed selects a detuned instance: add --detuned (the nominal filter has no seed)")
    turns = _simulate_turns(spec, detuned, measured, apply_turns, touchstone_format)
    if touchstone is not None and touchstone.suffix.lower() != ".s2p":
        fail(f"--touchstone {touchstone}: a two-port Touchstone file must end in .s2p")
    if plot is not None and plot.suffix.lower().lstrip(".") not in _PLOT_FORMATS:
        fail(f"--plot {plot}: unsupported image format; use one of {', '.join('.' + f for f in _PLOT_FORMATS)}")

    from cftool import simulate as sim

    if turns is None:
        result = sim.simulate(spec, detuned=detuned, seed=seed)
    else:
        result = sim.measure_after_turns(spec, sim.DEFAULT_SEED if seed is None else seed, turns)
    if touchstone is not None:
        write = lambda: sim.write_touchstone(result, touchstone, touchstone_format.lower())  # noqa: E731
        _write_output("Touchstone file", touchstone, write)
    if plot is not None:
        _write_output("plot", plot, lambda: sim.write_plot(result, plot))

    if json_output:
        import json

        tolerances = None
        try:
            tolerances = sim.single_screw_tolerances(spec)
        except Exception as exc:  # noqa: BLE001 - report, keep the rest of the JSON usable
            typer.echo(f"Warning: single-screw tolerances unavailable ({type(exc).__name__}: {exc})", err=True)
        typer.echo(json.dumps(result.to_dict(tolerances), allow_nan=False))
        return
    _print_mask_table(result, written=[p for p in (touchstone, plot) if p is not None])


def _simulate_turns(spec, detuned: bool, measured: bool, apply_turns: Optional[Path], form: str):
    """``simulate --measured/--apply-turns``: the turns (unit actions per step) to apply, None for the
    noise-free response; exits 2 with one line on a bad option or turns file."""
    from cftool.sim.network import TOUCHSTONE_FORMS

    if form.lower() not in TOUCHSTONE_FORMS:
        fail(f"--touchstone-format {form}: expected one of {', '.join(TOUCHSTONE_FORMS)}")
    if not (measured or apply_turns is not None):
        return None
    if not detuned:
        fail(
            f"{'--apply-turns' if apply_turns is not None else '--measured'} simulates a detuned filter: add --detuned"
        )
    if apply_turns is None:
        return []
    from cftool.bench import BenchError, load_turns

    try:
        return load_turns(apply_turns, spec)
    except BenchError as exc:
        fail(str(exc))


#: Image formats ``--plot`` writes (all handled by matplotlib's Agg canvas).
_PLOT_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg")


def _write_output(what: str, path: Path, write) -> None:
    """Run ``write()``; an unwritable path ends the command with one line and exit code 1."""
    try:
        write()
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else " ".join(str(exc).split())
        fail(f"cannot write {what} {path}: {reason}", code=1)


def _print_mask_table(result, written: list[Path]) -> None:
    """The ``simulate`` report: one row per mask requirement, then the verdict."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{result.spec.name} ({result.status})", title_justify="left")
    table.add_column("Mask", no_wrap=True)
    table.add_column("Worst dB", justify="right")
    table.add_column("Threshold", justify="right")
    table.add_column("Margin dB", justify="right")
    table.add_column("Result", justify="center")
    for row in result.mask_rows():
        worst = "n/a" if row["worst_db"] is None else f"{row['worst_db']:.2f}"
        margin = "n/a" if row["margin_db"] is None else f"{row['margin_db']:+.2f}"
        verdict = "[green]PASS[/green]" if row["passed"] else "[red]FAIL[/red]"
        table.add_row(row["label"], worst, f"{row['bound']} {row['level_db']:g}", margin, verdict)
    console = Console()
    console.print(table)
    failed = sum(not row["passed"] for row in result.mask_rows())
    if result.tuned:
        console.print(f"[bold green]Tuned[/bold green]: all {len(result.spec.masks)} requirements met.")
    else:
        console.print(f"[bold red]Not tuned[/bold red]: {failed} of {len(result.spec.masks)} requirements fail.")
    for path in written:
        console.print(f"Wrote {path}")


@app.command()
def collect(
    filter_name: Optional[str] = FilterOption,
    spec_file: Optional[Path] = SpecOption,
    policy: Optional[str] = typer.Option(
        None,
        "--policy",
        "-p",
        help="random, zero, oracle, tuned-angles, extract (coupling-matrix extraction tuner), or a trained agent"
        " (checkpoint path, or MLflow run id or name). With --resume: the stored one.",
    ),
    episodes: int = typer.Option(
        ..., "--episodes", "-n", min=1, help="Episodes the dataset should hold (with --resume: in total)."
    ),
    dataset_id: str = typer.Option(
        ...,
        "--dataset-id",
        help="Minari dataset id namespace/name-vN (namespace optional), e.g. cftool/6p2z-random-v0.",
    ),
    root: Optional[Path] = DatasetRootOption,
    root_alias: Optional[Path] = DatasetRootAlias,
    num_envs: int = typer.Option(256, "--num-envs", min=1, help="Filters simulated together in one batch."),
    seed: Optional[int] = typer.Option(
        None,
        "--seed",
        min=0,
        max=213,
        help="Seed of the episode filters, 0–213 (default 0): episode j plays training filter j of this seed, as"
        " training run --seed does. Each seed owns 10 million training filters below the evaluation filters,"
        " which is where 213 comes from.",
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Continue an interrupted (or smaller) dataset up to --episodes."
    ),
    tracking_uri: Optional[str] = typer.Option(
        None,
        "--tracking-uri",
        help="MLflow store of a --policy run (default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db in the working"
        " directory).",
    ),
) -> None:
    """Collect trajectories into an HDF5 (Minari layout) dataset."""
    from cftool.data import DatasetError, DatasetIdError, data_dir, parse_dataset_id

    root = _dataset_root(root, root_alias)
    try:
        parse_dataset_id(dataset_id)
    except DatasetIdError as exc:
        fail(str(exc))
    if policy is not None and _names_a_run(policy):
        check_tracking_store(tracking_uri)
    spec = None
    if filter_name is not None or spec_file is not None or not resume:
        spec = load_filter_spec(filter_name, spec_file)

    from cftool.collect import CollectError, collect as run_collect

    path = data_dir(dataset_id, root)
    with _CollectProgress() as bar:
        try:
            result = run_collect(
                spec,
                policy,
                episodes,
                dataset_id,
                root=root,
                num_envs=num_envs,
                seed=seed,
                resume=resume,
                spec_file=spec_file,
                progress=bar.update,
                tracking_uri=tracking_uri,
            )
        except CollectError as exc:
            bar.stop()
            fail(str(exc), code=2 if exc.usage else 1)
        except DatasetError as exc:
            bar.stop()
            fail(str(exc), code=1)
        except OSError as exc:
            bar.stop()
            reason = exc.strerror or " ".join(str(exc).split()) or type(exc).__name__
            fail(f"cannot write dataset {dataset_id} at {path}: {reason}{_kept(path)}", code=1)
        except KeyboardInterrupt:
            bar.stop()
            fail(f"interrupted{_kept(path)}", code=130)
    for note in result.notes:
        typer.echo(note)
    if result.discarded:
        typer.echo(f"Removed {result.discarded} partly written episode group(s) of the interrupted run.")
    if result.new_episodes:
        rate = result.successes / result.new_episodes
        typer.echo(
            f"Wrote {_plural(result.new_episodes, 'episode')} ({result.new_steps} steps, success {rate:.1%}) "
            f"in {result.elapsed_s:.1f} s "
            f"({result.steps_per_s:,.0f} steps/s)."
        )
    typer.echo(
        f"Dataset {result.dataset_id}: {_plural(result.total_episodes, 'episode')}, {result.total_steps} steps "
        f"in {result.path}"
    )


def _names_a_run(policy: str) -> bool:
    """Whether ``collect --policy`` names an MLflow run (not a baseline, not a checkpoint file)."""
    from cftool.agents.base import POLICY_NAMES

    return policy not in POLICY_NAMES and not Path(policy).exists()


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _kept(path: Path) -> str:
    """'; the N episodes written so far are kept (...)' for a dataset that has metadata, else ''."""
    from cftool.data import DatasetError, read_metadata

    try:
        n = read_metadata(path)["total_episodes"]
    except DatasetError:
        return ""
    return f"; the {_plural(n, 'episode')} written so far {'is' if n == 1 else 'are'} kept (continue with --resume)"


class _CollectProgress:
    """The collect bar on stderr (:class:`cftool.progress.ProgressBar`): episodes, steps/s, success so far."""

    def __init__(self):
        from cftool.progress import ProgressBar

        text = "episodes · {task.fields[rate]} steps/s · success {task.fields[success]}"
        self.bar = ProgressBar("collect", 0, (text,), bold=False)
        self.stop = self.bar.stop

    def __enter__(self):
        return self

    def update(self, state) -> None:
        if not self.bar.started:  # the total is known with the first report
            self.bar.total = state.total
            self.bar.start(rate="0", success="-")
        success = f"{state.successes / state.done:.1%}" if state.done else "-"
        self.bar.update(state.done, rate=f"{state.steps_per_s:,.0f}", success=success)

    def __exit__(self, *exc) -> None:
        self.stop()


def _check_seeds_options(
    seeds: Optional[str],
    seed: Optional[int],
    resume: Optional[str],
    parallel: Optional[str] = None,
    ray_address: Optional[str] = None,
) -> None:
    """``--seeds`` starts new runs: not with ``--seed`` (one run) or ``--resume`` (an existing run);
    ``--parallel`` and ``--ray-address`` spread the seeds of ``--seeds``, so they need it."""
    if seeds is None:
        for option, value in (("--parallel", parallel), ("--ray-address", ray_address)):
            if value is not None:
                fail(
                    f"{option} runs the seeds of --seeds side by side: give --seeds too "
                    f"(e.g. --seeds 0-9 {option} {value})"
                )
        return
    if seed is not None:
        fail("--seeds trains every seed it lists: drop --seed (or give --seeds alone, e.g. --seeds 0-9)")
    if resume is not None:
        fail("--seeds starts new runs: resume an interrupted seed with --resume RUN alone")


def _train_seeds(
    command: str,
    kind,
    config,
    seeds_text: str,
    tracking_uri: Optional[str],
    train,
    spec_path=None,
    parallel: Optional[str] = None,
    ray_address: Optional[str] = None,
) -> None:
    """Train ``config`` for every seed of ``--seeds`` under one parent run (:mod:`cftool.multiseed`;
    side by side on Ray with ``--parallel`` > 1 or ``--ray-address``: :mod:`cftool.parallel`),
    print the seeds' final success as a table, and exit 130/143 when a seed was interrupted (1 when
    one failed)."""
    import dataclasses

    from cftool.config import flatten_config
    from cftool.multiseed import format_seeds, parse_seeds, train_seeds

    seed_list = parse_seeds(seeds_text)  # ValueError: one line, exit 2
    on_ray = parallel is not None or ray_address is not None
    if on_ray:
        from cftool import parallel as par

        on_ray = par.uses_ray(parallel, ray_address)  # ValueError for a bad --parallel: one line, exit 2
    if on_ray:
        plan = par.plan(parallel, config.threads, ray_address, len(seed_list))
        config.threads = plan.threads
    configs = {}
    for s in seed_list:
        configs[s] = dataclasses.replace(config, seed=s)
        configs[s].validate()
    params = {**flatten_config(config), "seed": format_seeds(seed_list)}
    if on_ray:
        try:
            multi = par.train_seeds_parallel(kind, configs, spec_path, plan, tracking_uri=tracking_uri, params=params)
        except par.ClusterError as exc:
            fail(str(exc), code=1)
    else:
        multi = train_seeds(
            kind.name,
            kind.variant_of(config),
            config.filter,
            seed_list,
            lambda s, tags: train(configs[s], tags),
            tracking_uri,
            params=params,
        )
    _print_seeds_table(multi)
    uri = f" --tracking-uri {tracking_uri}" if tracking_uri else ""
    if on_ray and (multi.interrupted or multi.failed):
        for seed, message in sorted(multi.failed.items()):
            typer.echo(f"Seed {seed} failed: {message}", err=True)
        for seed, run_id in multi.resumable.items():
            typer.echo(
                f"Interrupted seed {seed}: checkpoint saved; continue it with: cftool {command} --resume {run_id}{uri}",
                err=True,
            )
        if multi.remaining:
            typer.echo(
                f"Seeds not trained yet: {format_seeds(multi.remaining)}; "
                f"start them with --seeds {format_seeds(multi.remaining)} "
                "and the same options.",
                err=True,
            )
        raise typer.Exit(1 if multi.failed and not multi.interrupted else 128 + (multi.signal or 2))
    if multi.interrupted:
        lines = []
        if multi.interrupted_run_id is not None:
            lines.append(
                f"Interrupted seed {multi.interrupted_seed}: checkpoint saved; "
                f"continue it with: cftool {command} --resume {multi.interrupted_run_id}{uri}"
            )
        else:
            lines.append("Interrupted before the seed in progress saved a checkpoint.")
        if multi.remaining:
            lines.append(
                f"Seeds not trained yet: {format_seeds(multi.remaining)}; "
                f"start them with --seeds {format_seeds(multi.remaining)} and the same options."
            )
        for line in lines:
            typer.echo(line, err=True)
        raise typer.Exit(128 + (multi.signal or 2))


def _clock(seconds: float) -> str:
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes // 60}h {minutes % 60:02d}m {secs:02d}s" if minutes >= 60 else f"{minutes}m {secs:02d}s"


def _print_seeds_table(multi) -> None:
    """Seed, run, steps, final success [95 % interval] on n filters, time — one row per started seed."""
    from rich.console import Console
    from rich.table import Table

    rows = multi.summary()
    table = Table(title=f"{multi.parent_name} (parent run {multi.parent_run_id})", title_justify="left")
    for name, justify in (
        ("seed", "right"),
        ("run", "left"),
        ("steps", "right"),
        ("final success", "right"),
        ("95 % interval", "right"),
        ("n", "right"),
        ("time", "right"),
    ):
        table.add_column(name, justify=justify, no_wrap=True)
    rates = []
    for row in rows:
        rate = row["success_rate"]
        steps = f"{row['steps']:,d}" + (" (interrupted)" if row["interrupted"] else "")
        if rate is None:
            success, interval, n = "–", "–", "–"
        else:
            rates.append(rate)
            success, interval, n = (
                f"{100 * rate:.1f} %",
                f"[{100 * row['ci_low']:.1f}, {100 * row['ci_high']:.1f}]",
                str(row["eval_n"]),
            )
        table.add_row(str(row["seed"]), row["run_name"], steps, success, interval, n, _clock(row["wall_seconds"]))
    console = Console()
    console.print(table)
    if rates:
        console.print(
            f"Mean final success over {len(rates)} seed(s): {100 * sum(rates) / len(rates):.1f} %", highlight=False
        )
    ids = ", ".join(f"seed {row['seed']}: {row['run_id']}" for row in rows)
    console.print(f"Run ids: {ids}", highlight=False, soft_wrap=True)


def _report_training(command: str, result, tracking_uri: Optional[str]) -> None:
    """The end-of-run summary both training commands print; exits 130/143 after an interruption."""
    uri = f" --tracking-uri {tracking_uri}" if tracking_uri else ""
    if result.interrupted:
        typer.echo(
            f"Interrupted at step {result.steps:,d} of {result.total_steps:,d}: checkpoint saved; "
            f"continue with: cftool {command} --resume {result.run_id}{uri}",
            err=True,
        )
        raise typer.Exit(128 + (result.signal or 2))  # 130 after Ctrl-C, 143 after SIGTERM
    ev = result.last_eval
    score = (
        ""
        if ev is None
        else f"; success {100 * ev.success_rate:.1f} % [{100 * ev.ci_low:.1f}, {100 * ev.ci_high:.1f}] "
        f"on {ev.n} filters"
    )
    took = _clock(result.wall_seconds)
    if result.run_wall_seconds > result.wall_seconds + 1:  # a resumed run
        took += f" (the run: {_clock(result.run_wall_seconds)})"
    updates = "" if result.updates is None else f", {result.updates:,d} updates"
    typer.echo(
        f"Finished run {result.run_name} (id {result.run_id}): {result.steps:,d} steps{updates} in {took}{score}"
    )


def _names_a_variant(kind, config, key: str, settings: list[str]) -> bool:
    """Whether ``--set KEY=…`` alone gives ``config`` another variant tag (SAC's ``compute_dtype``,
    Dreamer's ``model.decoder_std``): such a run does not join the variant of the defaults."""
    from cftool.config import apply_overrides

    alone = copy.deepcopy(config)
    apply_overrides(alone, [text for text in settings if text.partition("=")[0].strip() == key])
    return kind.variant_of(alone) != kind.variant_of(config)


def _new_run_config(kind, filter_name, spec_file, presets, given, steps, threads, settings):
    """(config, spec path) of a new run: :func:`cftool.configs.resolve` with the command's presets,
    options and ``--set``, validated; then a note on stderr when ``--set`` mixes a run into a variant's runs."""
    from cftool.configs import resolve
    from cftool.spec import SPEC_DIR
    from cftool.runconfig import RUN_ONLY_FIELDS

    spec = load_filter_spec(filter_name, spec_file)
    spec_path = spec_file if spec_file is not None else SPEC_DIR / f"{filter_name}.yaml"
    values = {key: value for key, value in given.values()}
    values.update(total_steps=steps, threads=threads, spec_file=None if spec_file is None else str(spec_file))
    before = resolve(kind, spec, presets, values, validate=False)
    config = resolve(kind, base=before, sets=settings)  # validated: a bad value fails before the note below
    changed = dict.fromkeys(text.partition("=")[0].strip() for text in settings)
    mixed = [key for key in changed if key not in RUN_ONLY_FIELDS and not _names_a_variant(kind, before, key, settings)]
    if config.variant_suffix is None and mixed:
        typer.echo(
            f"Note: --set changed {', '.join(mixed)} without --set variant_suffix=NAME: "
            f"this run joins the '{kind.variant_of(config)}' runs, and 'cftool compare' compares "
            "only those trained with the settings of the variant's newest run.",
            err=True,
        )
    return config, spec_path


def _train_command(
    command: str,
    kind_name: str,
    *,
    filter_name,
    spec_file,
    steps,
    eval_every,
    seed,
    seeds,
    resume,
    tracking_uri,
    threads,
    settings,
    progress,
    options: dict,
    presets=None,
    parallel=None,
    ray_address=None,
) -> None:
    """What ``train-sac`` and ``train-dreamer`` share: a new run (``--seed`` or ``--seeds``) or
    ``--resume``, the same option rules, errors and end-of-run summary; the config of a new run is
    :func:`cftool.configs.resolve`'s (defaults → spec rules → presets → options → ``--set``).

    ``options``: ``{"--option": (config attribute path, value or None)}`` of the command's own options."""
    from cftool.agents import registry
    from cftool.tracking import RunNotFound, TrackingError

    kind = registry.get(kind_name)
    _check_seeds_options(seeds, seed, resume, parallel, ray_address)
    check_tracking_store(tracking_uri)  # an unusable store: one line now, before torch loads or a run exists
    options = {**options, "--seed": ("seed", seed), "--eval-every": ("eval_every", eval_every)}
    given = {name: pair for name, pair in options.items() if pair[1] is not None}
    presets, settings = list(presets or []), list(settings or [])
    module = kind.training()
    try:
        if resume is not None:
            if spec_file is not None:  # it must be the run's own: a file that is not a spec fails here
                load_filter_spec(filter_name, spec_file)
            result = module.resume(
                resume,
                total_steps=steps,
                filter_name=filter_name,
                tracking_uri=tracking_uri,
                progress=progress,
                options=given,
                settings=settings,
                threads=threads,
                spec_file=spec_file,
                presets=presets,
            )
        else:
            config, spec_path = _new_run_config(kind, filter_name, spec_file, presets, given, steps, threads, settings)
            if seeds is not None:
                _train_seeds(
                    command,
                    kind,
                    config,
                    seeds,
                    tracking_uri,
                    lambda c, tags: module.train(
                        c, spec_path, tracking_uri=tracking_uri, progress=progress, extra_tags=tags
                    ),
                    spec_path=spec_path,
                    parallel=parallel,
                    ray_address=ray_address,
                )
                return
            result = module.train(config, spec_path, tracking_uri=tracking_uri, progress=progress)
    except (RunNotFound, ValueError) as exc:
        fail(" ".join(str(exc).split()))
    except TrackingError as exc:  # a store that cannot be used: a usage error when the URI itself is wrong
        fail(str(exc), code=2 if getattr(exc, "usage", False) else 1)
    except OSError as exc:  # e.g. an unreadable spec or dataset
        fail(" ".join(str(exc).split()), code=1)
    _report_training(command, result, tracking_uri)


#: The arguments every training command passes on to :func:`_train_command` unchanged.
SHARED_TRAIN_ARGS = (
    "filter_name",
    "spec_file",
    "steps",
    "eval_every",
    "seed",
    "seeds",
    "resume",
    "tracking_uri",
    "threads",
    "settings",
    "progress",
    "presets",
    "parallel",
    "ray_address",
)


def _default(kind: str, key: str, none: str = "none") -> str:
    """``default …`` of a training option, read from ``cftool/configs/<kind>.yaml`` (the spec rules included)."""
    from cftool.configs import default_text

    return f"default: {default_text(kind, key, none)}"


def steps_option(kind: str):
    """``--steps`` of a training command with its defaults."""
    return typer.Option(
        None,
        "--steps",
        min=1,
        help=f"The run's total environment steps, at most 10^9 ({_default(kind, 'total_steps')});"
        " with --resume, its new total.",
    )


def eval_every_option(kind: str):
    """``--eval-every`` of a training command with its defaults."""
    return typer.Option(
        None, "--eval-every", min=1, help=f"Evaluate and checkpoint every E env steps ({_default(kind, 'eval_every')})."
    )


def eval_n_option(kind: str):
    """``--eval-n`` of a training command with its default."""
    return typer.Option(
        None, "--eval-n", min=1, help=f"Evaluation filters per evaluation ({_default(kind, 'eval_n')})."
    )


def seed_option(kind: str):
    """``--seed`` of a training command."""
    return typer.Option(
        None,
        "--seed",
        min=0,
        max=213,
        help=f"Training seed, 0–213 ({_default(kind, 'seed')}): networks, exploration and the training filters."
        " Each seed owns 10 million training filters below the evaluation filters, which is where 213 comes from.",
    )


def num_envs_option(kind: str):
    return typer.Option(
        None,
        "--num-envs",
        min=1,
        help=f"Filters stepped together; each counts as an env step ({_default(kind, 'num_envs')}).",
    )


def threads_option(kind: str):
    return typer.Option(
        None,
        "--threads",
        "--torch-threads",
        min=1,
        help=f"Torch threads ({_default(kind, 'threads', 'the cores other processes leave free')}).",
    )


def milestone_every_option(kind: str):
    return typer.Option(
        None,
        "--milestone-every",
        min=1,
        help="Evaluate on --milestone-n filters at these multiples and at the end "
        f"({_default(kind, 'milestone_every', 'off')}).",
    )


def milestone_n_option(kind: str):
    return typer.Option(
        None, "--milestone-n", min=1, help=f"Evaluation filters at milestones ({_default(kind, 'milestone_n')})."
    )


def keep_checkpoints_option(kind: str):
    return typer.Option(
        None,
        "--keep-checkpoints",
        metavar="K",
        min=0,
        help="Keep the newest K checkpoints and those at milestones, delete older ones; 0 keeps all, and K may"
        f" change on --resume ({_default(kind, 'keep_checkpoints')}).",
    )


def preset_option(kind: str):
    """``--preset NAME`` (repeatable) with the names of the kind's config file."""
    from cftool.configs import preset_names

    return typer.Option(
        None,
        "--preset",
        metavar="NAME",
        help=f"A named variant of cftool/configs/{kind}.yaml, repeatable, applied in order before the other"
        f" options and --set: {', '.join(preset_names(kind))}.",
    )


SeedsOption = typer.Option(
    None,
    "--seeds",
    metavar="SEEDS",
    help="Train several seeds, each its own run under one parent run: 0-9, 0,3,5 or 4 (not with --seed or --resume).",
)
ParallelOption = typer.Option(
    None,
    "--parallel",
    metavar="N",
    help="Train N seeds of --seeds at once, as Ray tasks "
    "(auto: the cores, or the cluster's CPUs, over --threads; default 1: one"
    " after another, without Ray). A local SQLite store is served by an mlflow server for the time.",
)
RayAddressOption = typer.Option(
    None,
    "--ray-address",
    metavar="ADDR",
    help="Run the seeds of --seeds on this Ray cluster (default: $RAY_ADDRESS when --parallel is given, "
    "else a local Ray);"
    " needs --tracking-uri http://HOST:PORT of an mlflow server every node reaches.",
)
TrackingUriOption = typer.Option(
    None,
    "--tracking-uri",
    help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db in the working directory).",
)
ResumeOption = typer.Option(
    None,
    "--resume",
    metavar="RUN",
    help="Continue run RUN (id or name) from its newest checkpoint up to --steps, "
    "with its own settings (options given must equal them, --filter and --spec included; "
    "--threads and --keep-checkpoints may change).",
)
SetOption = typer.Option(
    None,
    "--set",
    metavar="KEY=VALUE",
    help="Set any config field, repeatable: the run's params in MLflow "
    "(e.g. --set eval_seed=1); add --set variant_suffix=NAME"
    " to keep an ablation apart in 'cftool compare'.",
)
ProgressOption = typer.Option(
    True,
    "--progress/--no-progress",
    help="Show the progress bar (else a line per log interval; evaluations are printed either way).",
)
#: The config field each training option sets (``--help`` shows its default from the config file).
DREAMER_OPTION_KEYS = {
    "--steps": "total_steps",
    "--decoder-std": "model.decoder_std",
    "--seed": "seed",
    "--num-envs": "num_envs",
    "--prefill": "prefill",
    "--train-every": "train_every",
    "--train-ratio": "train_ratio",
    "--eval-every": "eval_every",
    "--eval-n": "eval_n",
    "--milestone-every": "milestone_every",
    "--milestone-n": "milestone_n",
    "--dataset": "dataset",
    "--dataset-root": "dataset_root",
    "--keep-checkpoints": "keep_checkpoints",
    "--threads": "threads",
}
SAC_OPTION_KEYS = {
    "--steps": "total_steps",
    "--seed": "seed",
    "--num-envs": "num_envs",
    "--eval-every": "eval_every",
    "--eval-n": "eval_n",
    "--milestone-every": "milestone_every",
    "--milestone-n": "milestone_n",
    "--net-arch": "sac.net_arch",
    "--learning-starts": "sac.learning_starts",
    "--buffer-size": "sac.buffer_size",
    "--keep-checkpoints": "keep_checkpoints",
    "--threads": "threads",
}


def _own_options(keys: dict[str, str], values: dict[str, object]) -> dict:
    """``{"--option": (config key, value)}`` of a command's own options (the shared ones are passed apart)."""
    shared = {"--steps", "--seed", "--eval-every", "--threads"}
    return {option: (key, values[option]) for option, key in keys.items() if option not in shared}


@app.command("train-dreamer")
def train_dreamer(
    filter_name: Optional[str] = FilterOption,
    spec_file: Optional[Path] = SpecOption,
    presets: Optional[list[str]] = preset_option("dreamer"),
    steps: Optional[int] = steps_option("dreamer"),
    decoder_std: Optional[str] = typer.Option(
        None,
        "--decoder-std",
        help="Decoder σ: 'learned' (mean and a bounded diagonal σ, Gaussian NLL) or a fixed value"
        f" (1.0: original Dreamer; 0.01) ({_default('dreamer', 'model.decoder_std')}).",
    ),
    seed: Optional[int] = seed_option("dreamer"),
    seeds: Optional[str] = SeedsOption,
    parallel: Optional[str] = ParallelOption,
    ray_address: Optional[str] = RayAddressOption,
    num_envs: Optional[int] = num_envs_option("dreamer"),
    prefill: Optional[int] = typer.Option(
        None,
        "--prefill",
        min=0,
        help=f"Random-policy env steps before the first update ({_default('dreamer', 'prefill')}).",
    ),
    train_every: Optional[int] = typer.Option(
        None,
        "--train-every",
        min=1,
        help=f"Env steps per update, when no --train-ratio is given ({_default('dreamer', 'train_every')}).",
    ),
    train_ratio: Optional[float] = typer.Option(
        None,
        "--train-ratio",
        min=0.001,
        help="Replayed env steps per env step (DreamerV3's train ratio): "
        "updates of batch-size × batch-length steps; overrides --train-every "
        f"({_default('dreamer', 'train_ratio', 'from --train-every')}).",
    ),
    eval_every: Optional[int] = eval_every_option("dreamer"),
    eval_n: Optional[int] = eval_n_option("dreamer"),
    milestone_every: Optional[int] = milestone_every_option("dreamer"),
    milestone_n: Optional[int] = milestone_n_option("dreamer"),
    keep_checkpoints: Optional[int] = keep_checkpoints_option("dreamer"),
    tracking_uri: Optional[str] = TrackingUriOption,
    resume: Optional[str] = ResumeOption,
    dataset: Optional[str] = typer.Option(
        None,
        "--dataset",
        metavar="ID",
        help="Warm-start the replay from an HDF5 dataset written by 'cftool collect' "
        f"({_default('dreamer', 'dataset')}).",
    ),
    dataset_root: Optional[Path] = typer.Option(
        None,
        "--dataset-root",
        file_okay=False,
        help="Dataset root folder "
        f"({_default('dreamer', 'dataset_root', '$MINARI_DATASETS_PATH or ~/.minari/datasets')}).",
    ),
    threads: Optional[int] = threads_option("dreamer"),
    settings: Optional[list[str]] = SetOption,
    progress: bool = ProgressOption,
) -> None:
    """Train the Dreamer agent (learned-variance decoder), tracked in MLflow."""
    shared = {name: value for name, value in locals().items() if name in SHARED_TRAIN_ARGS}
    from cftool.agents.dreamer import config as dcfg

    try:
        std = None if decoder_std is None else dcfg.parse_decoder_std(decoder_std)
    except ValueError as exc:
        fail(str(exc))
    values = {
        "--decoder-std": std,
        "--num-envs": num_envs,
        "--prefill": prefill,
        "--train-every": train_every,
        "--train-ratio": train_ratio,
        "--eval-n": eval_n,
        "--milestone-every": milestone_every,
        "--milestone-n": milestone_n,
        "--keep-checkpoints": keep_checkpoints,
        "--dataset": dataset,
        "--dataset-root": None if dataset_root is None else str(dataset_root),
    }
    _train_command("train-dreamer", "dreamer", options=_own_options(DREAMER_OPTION_KEYS, values), **shared)


SB3_NETWORK = "SB3's 256,256"


@app.command("train-sac")
def train_sac(
    filter_name: Optional[str] = FilterOption,
    spec_file: Optional[Path] = SpecOption,
    presets: Optional[list[str]] = preset_option("sac"),
    steps: Optional[int] = steps_option("sac"),
    seed: Optional[int] = seed_option("sac"),
    seeds: Optional[str] = SeedsOption,
    parallel: Optional[str] = ParallelOption,
    ray_address: Optional[str] = RayAddressOption,
    num_envs: Optional[int] = num_envs_option("sac"),
    eval_every: Optional[int] = eval_every_option("sac"),
    eval_n: Optional[int] = eval_n_option("sac"),
    milestone_every: Optional[int] = milestone_every_option("sac"),
    milestone_n: Optional[int] = milestone_n_option("sac"),
    keep_checkpoints: Optional[int] = keep_checkpoints_option("sac"),
    tracking_uri: Optional[str] = TrackingUriOption,
    resume: Optional[str] = ResumeOption,
    net_arch: Optional[str] = typer.Option(
        None,
        "--net-arch",
        help=f"Hidden layers of actor and critics, e.g. 64,64 ({_default('sac', 'sac.net_arch', SB3_NETWORK)}).",
    ),
    learning_starts: Optional[int] = typer.Option(
        None,
        "--learning-starts",
        min=0,
        help=f"Random steps before learning starts, SB3's ({_default('sac', 'sac.learning_starts')}).",
    ),
    buffer_size: Optional[int] = typer.Option(
        None, "--buffer-size", min=1, help=f"Replay buffer size, SB3's ({_default('sac', 'sac.buffer_size')})."
    ),
    threads: Optional[int] = threads_option("sac"),
    settings: Optional[list[str]] = typer.Option(
        None,
        "--set",
        metavar="KEY=VALUE",
        help="Set any config field, repeatable, SB3's hyperparameters included: "
        "--set sac.learning_rate=1e-3 --set sac.batch_size=512"
        " (the run's params in MLflow); add --set variant_suffix=NAME to keep an ablation apart in 'cftool compare'.",
    ),
    progress: bool = ProgressOption,
) -> None:
    """Train the stable-baselines3 SAC baseline (SB3's defaults), tracked in MLflow."""
    shared = {name: value for name, value in locals().items() if name in SHARED_TRAIN_ARGS}
    from cftool.agents import sac

    try:
        arch = sac.parse_net_arch(net_arch)
    except ValueError as exc:
        fail(str(exc))
    values = {
        "--num-envs": num_envs,
        "--eval-n": eval_n,
        "--milestone-every": milestone_every,
        "--milestone-n": milestone_n,
        "--keep-checkpoints": keep_checkpoints,
        "--net-arch": arch,
        "--learning-starts": learning_starts,
        "--buffer-size": buffer_size,
    }
    _train_command("train-sac", "sac", options=_own_options(SAC_OPTION_KEYS, values), **shared)


@app.command()
def evaluate(
    run: Optional[str] = typer.Option(
        None, "--run", metavar="RUN", help="A training run (id or name): its newest checkpoint, or the one at --step."
    ),
    checkpoint: Optional[Path] = typer.Option(
        None,
        "--checkpoint",
        help="A checkpoint file or folder: SAC (model.zip) or Dreamer (agent.pt), detected from its content.",
    ),
    policy: Optional[str] = typer.Option(
        None,
        "--policy",
        "-p",
        help="A baseline policy by name, as cftool.agents.base.make_policy knows them "
        "(an unknown name lists them); needs --filter or --spec.",
    ),
    filter_name: Optional[str] = typer.Option(
        None,
        "--filter",
        "-f",
        help="Built-in filter (6p2z, 8p4z) to evaluate on; with --run or no source, only narrows the run search.",
    ),
    spec_file: Optional[Path] = SpecOption,
    n: int = typer.Option(10_000, "--n", "-n", help="Evaluation filters (one episode each)."),
    seed: int = typer.Option(
        0,
        "--seed",
        help="Evaluation seed: the same seed gives the same filters (never training ones) and the same numbers.",
    ),
    num_envs: int = typer.Option(256, "--num-envs", help="Filters simulated together in one batch."),
    step: Optional[int] = typer.Option(
        None, "--step", help="With --run: the checkpoint at this environment step (default: the newest)."
    ),
    tracking_uri: Optional[str] = typer.Option(
        None,
        "--tracking-uri",
        help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db in the working directory).",
    ),
    save_dataset: Optional[str] = typer.Option(
        None,
        "--save-dataset",
        metavar="ID",
        help="Keep the trajectories as a Minari-layout HDF5 dataset namespace/name-vN.",
    ),
    root: Optional[Path] = DatasetRootOption,
    root_alias: Optional[Path] = DatasetRootAlias,
    figure: Optional[Path] = typer.Option(
        None,
        "--figure",
        dir_okay=False,
        help="Draw the first evaluation episodes step by step (the paper's Figure 3) into FILE.png.",
    ),
    json_output: bool = typer.Option(
        False, "--json", help="Print the results as one JSON object (and nothing else) on stdout."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar on stderr."),
    plan: Optional[int] = typer.Option(
        None,
        "--plan",
        metavar="N",
        help="Dreamer: act with the best of N candidate actions by one imagined step of its world model "
        "(plan_candidates; default: as the run was trained; 1: the actor's mode alone).",
    ),
) -> None:
    """Evaluate an agent on n i.i.d. detuned filters and log an evaluation run."""
    import contextlib
    import json

    from cftool import evaluate as ev

    root = _dataset_root(root, root_alias)
    notes: list[str] = []
    try:
        ev.check_options(n, seed, num_envs, figure, save_dataset)
        check_tracking_store(tracking_uri)
        target = ev.resolve_target(
            run, checkpoint, policy, filter_name, spec_file, step, seed, tracking_uri, notes=notes
        )
        if plan is not None:
            ev.set_planning(target, plan)
    except ev.EvaluateError as exc:
        fail(str(exc), code=2 if exc.usage else 1)
    except KeyboardInterrupt:
        fail("interrupted before the evaluation started; nothing was logged", code=130)
    for note in notes:
        typer.echo(f"Note: {note}", err=True)
    from cftool.data import DatasetError, data_dir
    from cftool.tracking import TrackingError

    bar = ev.EvaluationProgress(n, description=f"evaluate {target.label}") if progress else None
    try:
        with bar if bar is not None else contextlib.nullcontext():
            outcome = ev.evaluate(
                target,
                n=n,
                seed=seed,
                num_envs=num_envs,
                tracking_uri=tracking_uri,
                dataset_id=save_dataset,
                root=root,
                figure=figure,
                progress=bar.update if bar is not None else None,
            )
    except ev.EvaluateError as exc:
        fail(str(exc), code=2 if exc.usage else 1)
    except (DatasetError, TrackingError) as exc:
        fail(str(exc), code=1)
    except OSError as exc:
        reason = exc.strerror or " ".join(str(exc).split()) or type(exc).__name__
        where = f"dataset {save_dataset} at {data_dir(save_dataset, root)}" if save_dataset else "the evaluation"
        fail(f"cannot write {where}: {reason}{_kept(data_dir(save_dataset, root)) if save_dataset else ''}", code=1)
    except KeyboardInterrupt:
        kept = _kept(data_dir(save_dataset, root)).replace(" (continue with --resume)", "") if save_dataset else ""
        fail(f"interrupted; nothing was logged{kept}", code=130)
    if json_output:
        typer.echo(json.dumps(outcome.payload, allow_nan=False))
    else:
        ev.print_report(outcome)
    if outcome.error is not None:
        fail(outcome.error, code=1)


@app.command()
def compare(
    filter_name: Optional[str] = typer.Option(
        None,
        "--filter",
        "-f",
        help="The filter whose runs to compare: 6p2z, 8p4z, or the name of a spec file's filter "
        "(its experiment cftool-<filter>).",
    ),
    spec_file: Optional[Path] = typer.Option(
        None, "--spec", help="Compare the runs of this spec file's filter (instead of --filter).", dir_okay=False
    ),
    targets: str = typer.Option(
        "0.9,0.99", "--targets", help="Success-rate targets for the steps-to-target columns, each in (0, 1]."
    ),
    out: Optional[Path] = typer.Option(
        None,
        "--out",
        file_okay=False,
        help="Folder for summary.csv, summary.md, curves.csv, curves.png (default: compare-<filter>).",
    ),
    tracking_uri: Optional[str] = typer.Option(
        None,
        "--tracking-uri",
        help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db in the working directory).",
    ),
    log_x: bool = typer.Option(False, "--log-x", help="Logarithmic env-step axis in curves.png."),
    no_log: bool = typer.Option(False, "--no-log", help="Write the files only; do not log a comparison run to MLflow."),
    all_specs: bool = typer.Option(
        False,
        "--all-specs",
        help="Pool runs of every version of the filter's spec file "
        "(default: only runs of the current file, by its SHA-256).",
    ),
    pool_settings: bool = typer.Option(
        False,
        "--pool-settings",
        help="Pool every run of a variant whatever its settings (default: only the runs trained with the "
        "settings of the variant's newest run; the others are listed as notes).",
    ),
    paired: Optional[Tuple[str, str]] = typer.Option(
        None,
        "--paired",
        metavar="RUN_A RUN_B",
        help="Compare two runs (ids or names; training or evaluation runs) filter by filter on the same "
        "evaluation filters: McNemar's exact test. Prints the paired table only.",
    ),
    step: Optional[int] = typer.Option(
        None, "--step", help="With --paired: the env step of both evaluations (default: the highest both have)."
    ),
) -> None:
    """Sample-complexity tables and learning curves from the tracked runs."""
    from cftool import compare as cmp

    if step is not None and paired is None:
        fail("--step picks the evaluations of --paired RUN_A RUN_B: give --paired too")
    if step is not None and step < 0:
        fail("--step must be >= 0")

    if filter_name is not None and spec_file is not None:
        fail("give either --filter or --spec, not both")
    if filter_name is None and spec_file is None:
        fail("give --filter NAME (e.g. 6p2z) or --spec FILE")
    from cftool.spec import SPEC_DIR

    if spec_file is not None:
        filter_name = load_filter_spec(None, spec_file).name
    spec_path = spec_file if spec_file is not None else SPEC_DIR / f"{filter_name}.yaml"
    spec_sha256 = None
    if not all_specs and spec_path.is_file():
        from cftool.tracking import spec_hashes

        spec_sha256 = spec_hashes(spec_path.read_text())
    try:
        target_values = cmp.parse_targets(targets)
    except cmp.CompareError as exc:
        fail(str(exc))

    import os
    import sys

    from rich.console import Console

    from cftool import tracking

    uri = check_tracking_store(tracking_uri)
    if spec_file is None and not spec_path.is_file():
        _check_filter_has_runs(filter_name, uri)
    if paired is not None:
        _compare_paired(filter_name, paired, step, uri)
        return
    try:
        data = cmp.load_store(filter_name, uri, spec_sha256=spec_sha256, pool_settings=pool_settings)
        comparison = cmp.compare(data, target_values)
    except cmp.CompareError as exc:
        fail(f"{exc} in {tracking.describe_uri(uri)}", code=1)
    except tracking.TrackingError as exc:
        fail(str(exc), code=1)
    except Exception as exc:  # noqa: BLE001 - an unreachable or broken store: one line, not a traceback
        fail(f"cannot read tracking store {tracking.describe_uri(uri)}: {' '.join(str(exc).split())[:300]}", code=1)
    for note in comparison.notes:
        typer.echo(f"Note: {note}", err=True)
    wide = not sys.stdout.isatty() and not os.environ.get("COLUMNS")  # a file or pipe: do not wrap the table at 80
    console = Console(width=cmp.PIPE_WIDTH if wide else None)
    console.print(cmp.rich_table(comparison))
    if comparison.seeds is not None and len(comparison.seeds):
        console.print(cmp.rich_seed_table(comparison))
    out_dir = out if out is not None else Path(f"compare-{filter_name}")
    paths: list[Path] = []
    _write_output(
        "comparison files in", out_dir, lambda: paths.extend(cmp.write_outputs(comparison, out_dir, log_x=log_x))
    )
    typer.echo(f"Wrote {', '.join(p.name for p in paths)} to {out_dir}")
    if no_log:
        return
    try:
        run = cmp.log_comparison(comparison, paths, uri)
    except Exception as exc:  # noqa: BLE001 - the files are written; say why the run is not
        fail(
            f"cannot log the comparison run to {tracking.describe_uri(uri)}: {' '.join(str(exc).split())[:300]}", code=1
        )
    typer.echo(f"Logged comparison run {run.run_id} in experiment {tracking.experiment_name(filter_name)}")


# --- cftool tune: the next screw turns from a measured Touchstone file (cftool.bench) --------------------
@app.command()
def tune(
    run: Optional[str] = typer.Option(
        None, "--run", metavar="RUN", help="The training run (id or name) whose agent tunes."
    ),
    checkpoint: Optional[Path] = typer.Option(
        None,
        "--checkpoint",
        help="A checkpoint file or folder instead of --run (its filter: stored with it, or --filter/--spec).",
    ),
    filter_name: Optional[str] = typer.Option(
        None, "--filter", "-f", help="With --checkpoint: the filter, when none is stored with it."
    ),
    spec_file: Optional[Path] = SpecOption,
    touchstone: Path = typer.Option(
        ..., "--touchstone", help="The measured two-port Touchstone file (.s2p).", dir_okay=False
    ),
    state: Path = typer.Option(
        Path("tune-session.json"),
        "--state",
        help="The session file: the agent's state between measurements.",
        dir_okay=False,
    ),
    new: bool = typer.Option(
        False, "--new", help="Start a new session (the measurement is the first of a new filter)."
    ),
    plot: Optional[Path] = typer.Option(
        None, "--plot", help="Draw the measurement, the masks and the turns (PNG).", dir_okay=False
    ),
    port_delay: Optional[list[float]] = typer.Option(
        None,
        "--port-delay",
        metavar="PS",
        help="Connector delay to remove, one way, in ps: once (both ports) or twice (port 1, port 2).",
    ),
    force: bool = typer.Option(
        False, "--force", help="Tune a first measurement far outside the training distribution anyway."
    ),
    json_output: bool = typer.Option(False, "--json", help="Print the answer as one JSON object on stdout."),
    tracking_uri: Optional[str] = typer.Option(
        None,
        "--tracking-uri",
        help="MLflow tracking URI of --run (default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db here).",
    ),
) -> None:
    """Propose the next screw turns for a measured filter, with a trained agent (one call per measurement)."""
    import json

    from cftool import bench

    if (run is None) == (checkpoint is None):
        fail("give the agent with --run or --checkpoint (one of them)")
    if plot is not None and plot.suffix.lower().lstrip(".") not in _PLOT_FORMATS:
        fail(f"--plot {plot}: unsupported image format; use one of {', '.join('.' + f for f in _PLOT_FORMATS)}")
    try:
        delays = bench.port_delays(port_delay)
        measured = bench.read_touchstone(touchstone)
        if run is not None:
            check_tracking_store(tracking_uri)
            tuner = bench.Tuner.from_run(run, tracking_uri)
        else:
            tuner = bench.Tuner.from_checkpoint(checkpoint, filter_name, spec_file, tracking_uri)
        if state.exists() and not new:
            tuner.load(state)
        answer = tuner.step(measured, delays, force=force)
    except bench.BenchError as exc:
        fail(str(exc))
    for warning in answer.warnings:
        typer.echo(f"Warning: {warning}", err=True)
    written = [state]
    _write_output("session file", state, lambda: tuner.save(state))
    if plot is not None:
        _write_output("plot", plot, lambda: bench.write_plot(answer, tuner, plot))
        written.append(plot)
    if json_output:
        typer.echo(json.dumps(answer.to_dict(), allow_nan=False))
    else:
        bench.print_answer(answer, tuner, written)


# --- cftool design: a spec's nominal design (cftool.design) ----------------------------------------------
@app.command()
def design(
    filter_name: Optional[str] = FilterOption,
    spec_file: Optional[Path] = SpecOption,
    return_loss: float = typer.Option(26.0, "--return-loss", help="Target passband return loss, dB."),
    write: bool = typer.Option(False, "--write", help="Rewrite the spec file's nominal block and design comment."),
) -> None:
    """Design a filter's nominal coupling values against its masks and report them (--write stores them)."""
    spec = load_filter_spec(filter_name, spec_file)
    if not 0 < return_loss < 100:
        fail(f"--return-loss {return_loss:g}: give a return loss in dB between 0 and 100")
    from cftool import design as dsg
    from cftool.spec import SPEC_DIR

    path = spec_file if spec_file is not None else SPEC_DIR / f"{spec.name}.yaml"
    if write and not path.is_file():
        fail(f"--write: no spec file {path} to rewrite")
    result, tolerances, report = dsg.design_report(spec, return_loss)
    typer.echo(report)
    if write:
        source = f"--spec {spec_file}" if spec_file is not None else f"--filter {spec.name}"
        _write_output(
            "spec file", path, lambda: dsg.write_design(path, result, tolerances, f"cftool design {source} --write")
        )
        typer.echo(f"wrote {path}")


def _compare_paired(filter_name: str, runs: tuple[str, str], step: int | None, uri: str) -> None:
    """``compare --paired``: print the paired table of two runs (:mod:`cftool.compare_paired`)."""
    from rich.console import Console

    from cftool import compare_paired, tracking

    try:
        result = compare_paired.paired_comparison(filter_name, runs[0], runs[1], step, uri)
    except (compare_paired.PairedError, tracking.RunNotFound) as exc:
        fail(str(exc))
    except tracking.TrackingError as exc:
        fail(str(exc), code=1)
    Console().print(compare_paired.rich_paired_table(result))


def _check_filter_has_runs(filter_name: str, uri: str) -> None:
    """``compare --filter NAME`` of no built-in filter: the name of a spec file's filter, whose
    experiment must be in the store; else exit 2 with "unknown filter" (not "no training runs")."""
    from cftool import tracking
    from cftool.spec import builtin_filters

    try:
        known = tracking.has_experiment(filter_name, uri)
    except Exception as exc:  # noqa: BLE001 - an unreachable or broken store: one line, not a traceback
        fail(f"cannot read tracking store {tracking.describe_uri(uri)}: {' '.join(str(exc).split())[:300]}", code=1)
    if not known:
        fail(
            f"unknown filter {filter_name!r}: not a built-in filter ({', '.join(builtin_filters())}) and no "
            f"experiment {tracking.experiment_name(filter_name)} in {tracking.describe_uri(uri)} "
            "(for a spec file's filter, give --spec FILE)"
        )


# --- cftool ui (a self-contained block: the logic is in cftool/ui.py) ---------------------------


@app.command()
def ui(
    filter_name: Optional[str] = typer.Option(
        None, "--filter", "-f", help="Open the training runs of this filter (default: the filter of the newest run)."
    ),
    port: Optional[int] = typer.Option(
        None,
        "--port",
        help="Port of the UI on 127.0.0.1 (default: the store's own port in 20000-29999 if free, else a free one).",
    ),
    tracking_uri: Optional[str] = typer.Option(
        None,
        "--tracking-uri",
        help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db in the working directory).",
    ),
    no_browser: bool = typer.Option(False, "--no-browser", help="Print the URL only; do not open a browser."),
) -> None:
    """Start MLflow's web UI on the runs (until Ctrl-C) and open the training runs of one filter:
    algorithm, variant, seed, env steps, success % with its 95 % interval; links to the evaluation
    and comparison runs."""
    from cftool import ui as ui_module
    from cftool.tracking import TrackingError

    try:
        ui_module.serve(filter_name, port, tracking_uri, browser=not no_browser, echo=typer.echo)
    except ui_module.UIError as exc:
        fail(str(exc), code=2 if exc.usage else 1)
    except TrackingError as exc:
        fail(str(exc), code=2 if getattr(exc, "usage", False) else 1)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
