"""A private ``mlflow server`` over a local SQLite store, for trainings that write from several processes.

SQLite takes one writer at a time; parallel seeds (``--seeds … --parallel N``) write through one
tracking server instead, the one process that opens the file. :class:`LocalTrackingServer` starts
``mlflow server`` on 127.0.0.1 at a free port with:

* ``--backend-store-uri sqlite:///<absolute path>``: the store the command was given;
* ``--default-artifact-root <working directory>/mlruns`` and ``--no-serve-artifacts``: a new
  experiment's artifacts go to ``./mlruns/<experiment id>/<run id>/artifacts``, where MLflow puts
  them without a server (existing experiments keep the location they were created with), and the
  trainings write them straight into that folder, as they do without a server;
* ``--workers 1``: one server process, so one writer of the file;
* ``MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false``: no job runner (MLflow 3's GenAI jobs; eight more
  processes that training does not need); ``MLFLOW_DISABLE_TELEMETRY=true``: no telemetry.

The server runs in its own session (a Ctrl-C in the terminal reaches the training, which still needs
the server to save its checkpoints, not the server), dies with the process that started it (Linux:
``PR_SET_PDEATHSIG``), and logs to a temporary file whose tail is the error when it fails to start.
Startup took 53 s on the 2-core machine at load 9 (most of it importing the server), a few seconds idle.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Callable

from cftool.tracking import DEFAULT_ARTIFACT_ROOT, TrackingError

#: Seconds to wait for the server to answer ``/health`` (its imports are slow on a busy machine).
STARTUP_TIMEOUT_S = 300.0
#: Seconds a stopped server gets to exit before it is killed.
STOP_TIMEOUT_S = 15.0
HOST = "127.0.0.1"
#: The server's environment beyond the caller's: no telemetry (MLflow 3.18's telemetry thread, offline,
#: deletes an environment variable that request handlers read: errors of 500 in the middle of a training).
SERVER_ENV = {"MLFLOW_DISABLE_TELEMETRY": "true", "DO_NOT_TRACK": "true"}


def free_port(host: str = HOST) -> int:
    """A TCP port nothing listens on now (the kernel's pick for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Ask Linux to send SIGTERM to this process when its parent dies (mlflow forwards it to uvicorn)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


class LocalTrackingServer:
    """``mlflow server`` on ``store`` (a SQLite file) at ``http://127.0.0.1:<free port>``; see the module
    docstring. :meth:`start` launches it and returns at once (start Ray meanwhile), :meth:`wait`
    returns its URI once it answers, :meth:`stop` ends it; as a context manager: start and wait, stop."""

    def __init__(
        self,
        store: str | Path,
        artifact_root: str | Path | None = None,
        timeout: float = STARTUP_TIMEOUT_S,
        port: int | None = None,
        backend_uri: str | None = None,
    ):
        self.store = Path(store).absolute()
        self.artifact_root = Path(artifact_root if artifact_root is not None else DEFAULT_ARTIFACT_ROOT).absolute()
        self.timeout = timeout
        #: The port asked for (None: a free one at each start); ``backend_uri``: a database URI instead of ``store``.
        self.fixed_port = port
        self._backend_uri = backend_uri
        self.port: int | None = None
        self.process: subprocess.Popen | None = None
        self._log_dir: str | None = None

    @property
    def uri(self) -> str:
        return f"http://{HOST}:{self.port}"

    @property
    def backend_uri(self) -> str:
        return self._backend_uri or f"sqlite:///{self.store}"

    def command(self) -> list[str]:
        return [
            sys.executable,
            "-m",
            "mlflow",
            "server",
            "--backend-store-uri",
            self.backend_uri,
            "--default-artifact-root",
            str(self.artifact_root),
            "--no-serve-artifacts",
            "--host",
            HOST,
            "--port",
            str(self.port),
            "--workers",
            "1",
        ]

    def start(self) -> None:
        """Launch the server (returns at once)."""
        self.port = self.fixed_port or free_port()
        self._log_dir = tempfile.mkdtemp(prefix="cftool-mlflow-server-")
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "PYTHONUNBUFFERED": "1"}
        env.update(SERVER_ENV)
        env.pop("MLFLOW_TRACKING_URI", None)
        with open(self.log_path, "wb") as log:
            linux = sys.platform.startswith("linux")
            self.process = subprocess.Popen(  # noqa: PLW1509 - prctl only, before exec
                self.command(),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
                preexec_fn=_die_with_parent if linux else None,
            )

    @property
    def log_path(self) -> Path:
        return Path(self._log_dir or tempfile.gettempdir()) / "server.log"

    def log_tail(self, lines: int = 5) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(line.strip() for line in text[-lines:])

    def wait(self, cancelled: Callable[[], bool] | None = None) -> str:
        """Block until the server answers ``GET /health`` with 200; returns its URI. Raises
        :class:`~cftool.tracking.TrackingError` (with the end of its log) if it exits or stays silent,
        KeyboardInterrupt (after stopping it) as soon as ``cancelled()`` is true."""
        if self.process is None:
            raise RuntimeError("wait() before start()")
        deadline = time.monotonic() + self.timeout
        restarts = 0
        while True:
            code = self.process.poll()
            if code is not None:
                tail = self.log_tail()
                in_use = "address already in use" in tail.lower()
                if in_use and self.fixed_port is None and restarts < 3:  # the free port was taken meanwhile
                    restarts += 1
                    self._cleanup()
                    self.start()
                    continue
                self._cleanup()
                if in_use:
                    raise TrackingError(
                        f"port {self.port} on {HOST} is in use: give another --port, or none for a free one"
                    )
                raise TrackingError(f"mlflow server on {self.backend_uri} exited with code {code} at start: {tail}")
            try:
                with urllib.request.urlopen(f"{self.uri}/health", timeout=2) as response:
                    if response.status == 200:
                        return self.uri
            except (urllib.error.URLError, OSError):
                pass
            if cancelled is not None and cancelled():
                self.stop()
                raise KeyboardInterrupt
            if time.monotonic() > deadline:
                tail = self.log_tail()
                self.stop()
                silent = f"did not answer within {self.timeout:g} s"
                raise TrackingError(f"mlflow server on {self.backend_uri} {silent}: {tail}")
            time.sleep(0.25)

    def terminate(self) -> None:
        """Ask the server to stop (SIGTERM to its process group) without waiting; :meth:`stop` waits."""
        if self.process is not None and self.process.poll() is None:
            try:
                os.killpg(self.process.pid, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):
                pass

    def stop(self) -> None:
        """SIGTERM to the server's process group (the mlflow command and its uvicorn), SIGKILL after
        :data:`STOP_TIMEOUT_S`; removes its log. Safe to call twice."""
        process, self.process = self.process, None
        if process is not None and process.poll() is None:
            try:
                os.killpg(process.pid, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(process.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
                process.wait()
        if process is not None:  # uvicorn may outlive the mlflow command by a moment: then end the group
            deadline = time.monotonic() + 5.0
            while _group_alive(process.pid) and time.monotonic() < deadline:
                time.sleep(0.1)
            if _group_alive(process.pid):
                try:
                    os.killpg(process.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        self._cleanup()

    def _cleanup(self) -> None:
        if self._log_dir is not None:
            shutil.rmtree(self._log_dir, ignore_errors=True)
            self._log_dir = None

    def __enter__(self) -> "LocalTrackingServer":
        self.start()
        try:
            self.wait()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
