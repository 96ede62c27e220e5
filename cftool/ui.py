"""``cftool ui``: MLflow's web UI on the store the other commands use, opened on a filter's training runs.

What it does, in order, each check before anything starts:

1. The store: ``--tracking-uri``, ``$MLFLOW_TRACKING_URI`` or ``sqlite:///mlflow.db``
   (:func:`cftool.tracking.check_store`); a SQLite file that does not exist is an error (nothing
   has been tracked there, and looking must not create it). A tracking server (``http://…``) is
   not started again: the URL on it is printed.
2. The port: ``--port`` must be free (one line if not); without it the store's own port
   (:func:`preferred_port`, the same each time) if free, else one the kernel picks.
3. The experiments (``cftool-<filter>``; ``--filter`` picks one, else every one, the newest first):
   each gets the tags of this cftool (:func:`cftool.tracking.get_or_create_experiment`: the
   model-training kind, the run-table views, a description with links to them), and each finished
   run with summary metrics but no description gets one (:func:`cftool.tracking.summary_note`), so
   stores written by an older cftool open the same way.
4. ``mlflow server`` on the store (:class:`cftool.tracking_server.LocalTrackingServer`: 127.0.0.1,
   one worker, no telemetry, artifacts read where the runs wrote them), then the URL of the training
   runs of the filter (:func:`cftool.tracking.ui_url`) is printed and, where a browser can show it,
   opened. Ctrl-C (or SIGTERM) stops the server and returns.

Why the URL carries ``workflowType=machine_learning``: MLflow 3.18's UI picks its GenAI or
model-training side from that query or from the browser's memory of its sidebar switch (GenAI at
first), not from the experiment's ``mlflow.experimentKind`` tag, which cftool sets all the same.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
from dataclasses import dataclass
from typing import Callable

from cftool import tracking
from cftool.tracking import TrackingError


class UIError(TrackingError):
    """A reason ``cftool ui`` cannot start (one line); ``usage`` marks a bad option (exit 2)."""

    def __init__(self, message: str, usage: bool = False):
        super().__init__(message)
        self.usage = usage


@dataclass
class Experiment:
    """A filter's experiment as ``cftool ui`` opens it."""

    filter_name: str
    experiment_id: str
    runs: int
    newest: int  # start time of its newest run, ms since the epoch (0: none)


def check_port(port: int, host: str = "127.0.0.1") -> None:
    """Raise :class:`UIError` if ``port`` cannot be listened on at ``host`` (in use, or reserved)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does: a closing socket is no user
        try:
            sock.bind((host, port))
        except PermissionError:
            raise UIError(f"port {port} needs privileges to listen on: give one above 1023, or no --port") from None
        except OSError as exc:
            raise UIError(
                f"port {port} on {host} is in use ({exc.strerror or exc}): give another --port, or none for a free one"
            ) from None


#: The range of the port ``cftool ui`` prefers for a store (:func:`preferred_port`).
PORT_RANGE = (20000, 30000)


def preferred_port(uri: str) -> int | None:
    """The port of this store's UI when it is free, else None (then a free one): the same store gets
    the same address each time, so the browser keeps what it remembers per address (the UI's
    GenAI/Model training switch, the columns a user chose). Derived from the store's URI."""
    import hashlib

    lo, hi = PORT_RANGE
    port = lo + int.from_bytes(hashlib.sha256(tracking.describe_uri(uri).encode()).digest()[:4], "big") % (hi - lo)
    try:
        check_port(port)
    except UIError:
        return None
    return port


def _filter_of(name: str) -> str:
    return name[len(tracking.EXPERIMENT_PREFIX) :]


def experiments(uri: str, filter_name: str | None) -> list[Experiment]:
    """The ``cftool-*`` experiments of the store (the filter's alone with ``filter_name``), newest run
    first; :class:`UIError` when there is none (naming the filters there are)."""
    c = tracking.client(uri)
    found = tracking._retry(lambda: c.search_experiments(filter_string=f"name LIKE '{tracking.EXPERIMENT_PREFIX}%'"))
    out = []
    for exp in found:
        runs = tracking.list_runs(_filter_of(exp.name), uri)
        newest = max((r.info.start_time or 0 for r in runs), default=0)
        out.append(Experiment(_filter_of(exp.name), exp.experiment_id, len(runs), newest))
    out.sort(key=lambda e: (-e.newest, e.filter_name))
    where = tracking.describe_uri(uri)
    if filter_name is not None:
        chosen = [e for e in out if e.filter_name == filter_name]
        if not chosen:
            there = ", ".join(e.filter_name for e in out) or "none"
            raise UIError(f"no runs on filter {filter_name!r} in {where} (filters with runs there: {there})")
        return chosen
    if not out:
        raise UIError(f"no cftool runs in {where}: train one first (cftool train-sac --filter 6p2z ...)")
    return out


def prepare(uri: str, chosen: list[Experiment]) -> int:
    """Bring the chosen experiments and their runs up to this cftool's tags (step 3 of the module
    docstring); returns how many runs got a description or a run_kind."""
    updated = 0
    for exp in chosen:
        tracking.get_or_create_experiment(exp.filter_name, uri)
        for run in tracking.list_runs(exp.filter_name, uri):
            tags, metrics = run.data.tags, run.data.metrics
            new = {}
            if tracking.RUN_KIND_TAG not in tags:
                new[tracking.RUN_KIND_TAG] = tracking.run_kind(tags)
            if (
                run.info.status == "FINISHED"
                and tracking.SUMMARY_ENV_STEPS in metrics
                and not tags.get(tracking.NOTE_TAG)
            ):
                new[tracking.NOTE_TAG] = tracking.summary_note(metrics)
            if new:
                tracking.TrackedRun(run.info.run_id, uri).set_tags(new)
                updated += 1
    return updated


def _browser_available() -> bool:
    """Whether ``webbrowser`` would show a page to a person: a desktop session on Linux, any macOS or Windows."""
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def open_in_browser(url: str) -> bool:
    """Open ``url`` in the default browser where there is one; whether it did."""
    if not _browser_available():
        return False
    import webbrowser

    try:
        return bool(webbrowser.open(url, new=2))
    except webbrowser.Error:
        return False


def serve(
    filter_name: str | None = None,
    port: int | None = None,
    tracking_uri: str | None = None,
    browser: bool = True,
    echo: Callable[[str], None] = print,
    timeout: float | None = None,
) -> int:
    """Run ``cftool ui`` (the module docstring) until Ctrl-C; returns 0. Raises :class:`UIError` or
    :class:`~cftool.tracking.TrackingError` (one line) for a store, port or filter it cannot use."""
    from cftool.tracking_server import STARTUP_TIMEOUT_S, LocalTrackingServer

    if port is not None and not 1 <= port <= 65535:
        raise UIError(f"--port {port}: a port is 1 to 65535", usage=True)
    uri = tracking.check_store(tracking_uri)
    scheme = uri.split(":", 1)[0].lower()
    store = tracking.sqlite_store_path(uri)
    if scheme == "sqlite" and (store is None or not store.exists()):
        raise UIError(f"there is no tracking store at {tracking.describe_uri(uri)}: train a run there first")
    if scheme in ("http", "https"):
        if port is not None:
            raise UIError(f"--port: {uri} is a running tracking server; its UI is at its own address", usage=True)
        for exp in experiments(uri, filter_name):
            echo(f"Training runs on {exp.filter_name}: {tracking.ui_url(exp.experiment_id, uri)}")
        return 0
    if port is not None:
        check_port(port)
    chosen = experiments(uri, filter_name)
    port = port if port is not None else preferred_port(uri)
    prepare(uri, chosen)
    server = LocalTrackingServer(
        store if store is not None else ".",
        timeout=timeout or STARTUP_TIMEOUT_S,
        port=port,
        backend_uri=None if store is not None else uri,
    )
    echo(f"Starting mlflow server on {tracking.describe_uri(uri)} ...")
    with _TermAsInterrupt():
        try:
            server.start()
            address = server.wait()
            _announce(address, chosen, browser, echo)
            while server.process is not None and server.process.poll() is None:
                time.sleep(0.5)
            tail = server.log_tail()
            raise TrackingError(f"mlflow server on {tracking.describe_uri(uri)} stopped by itself: {tail}")
        except KeyboardInterrupt:
            echo("Stopping the mlflow server ...")
        finally:
            server.stop()
    echo("Stopped.")
    return 0


def _announce(address: str, chosen: list[Experiment], browser: bool, echo: Callable[[str], None]) -> None:
    """Print the views' URLs (training runs of each experiment; evaluation and comparison runs of the
    first) and open the first in a browser."""
    first = chosen[0]
    url = tracking.ui_url(first.experiment_id, address)
    echo(f"MLflow UI at {address} (Ctrl-C stops it)")
    for exp in chosen:
        echo(f"Training runs on {exp.filter_name} ({exp.runs} runs): {tracking.ui_url(exp.experiment_id, address)}")
    others = {"cftool-evaluation": "evaluation runs", "cftool-comparison": "comparisons", "cftool-all": "all runs"}
    for key, label in others.items():
        echo(f"  {first.filter_name} {label}: {tracking.ui_url(first.experiment_id, address, key)}")
    if browser and open_in_browser(url):
        echo("Opened the training runs in the browser.")


class _TermAsInterrupt:
    """SIGTERM raises KeyboardInterrupt in the main thread while serving, so it stops the server as Ctrl-C does."""

    def __enter__(self):
        import threading

        self._old = None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGTERM, self._raise)
        return self

    @staticmethod
    def _raise(signum, frame):
        raise KeyboardInterrupt

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)
