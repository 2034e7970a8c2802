"""A lab's shared services for the tests: PostgreSQL and an MLflow server on it.

PostgreSQL runs from Debian's ``postgresql`` package (``.ci/run`` installs it) in a fresh
data folder on a free port of 127.0.0.1; ``initdb`` refuses root, so as root the cluster
belongs to the package's ``postgres`` user (``runuser``). The MLflow server is
``mlflow server --backend-store-uri postgresql+psycopg://... --artifacts-destination ...``:
the team setup of docs/team.md. Without PostgreSQL the tests skip with the reason, except
under ``CI=true``, where they fail: CI must run them.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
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

import pytest
import yaml

INSTALL = "apt-get install -y postgresql (.ci/run does it)"


def _missing(what: str) -> None:
    """Fail under CI, which must run the team tests; skip on a developer's machine."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{what}: CI must run the team-server tests")
    pytest.skip(what)


def postgres_bindir() -> Path:
    """The folder of ``initdb`` and ``pg_ctl``: on PATH, else Debian's versioned folder."""
    try:
        import psycopg  # noqa: F401  (the driver the MLflow server uses)
    except ImportError:
        _missing("psycopg is not installed: pip install -e '.[dev]'")
    found = shutil.which("pg_ctl")
    if found:
        return Path(found).resolve().parent
    versions = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"),
                      key=lambda p: int(Path(p).parts[-3]))
    if not versions:
        _missing(f"PostgreSQL is not installed: {INSTALL}")
    return Path(versions[-1]).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(check, timeout_s: float, what: str, log: Path | None = None) -> None:
    """Poll ``check()`` until it is true; fail naming ``what`` (and the log's tail)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():
            return
        time.sleep(0.2)
    tail = log.read_text()[-3000:] if log is not None and log.exists() else ""
    pytest.fail(f"{what} not ready after {timeout_s:.0f} s\n{tail}")


class Postgres:
    """A PostgreSQL cluster of its own, database ``mlflow`` owned by user ``mlflow``."""

    def __init__(self) -> None:
        self.bindir = postgres_bindir()
        self.root = Path(tempfile.mkdtemp(prefix="hapticguide-pg-"))  # not under a 0700 tmp
        self.data, self.log = self.root / "data", self.root / "postgres.log"
        self.port = free_port()
        self.owner = pwd.getpwnam("postgres") if os.geteuid() == 0 else None
        if self.owner is not None:
            os.chown(self.root, self.owner.pw_uid, self.owner.pw_gid)
        self._as_owner("initdb", "-D", str(self.data), "-U", "mlflow", "--auth=trust",
                       "-E", "UTF8", "--no-sync")
        self.start()
        self._as_owner("createdb", "-h", "127.0.0.1", "-p", str(self.port), "-U", "mlflow",
                       "mlflow")

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://mlflow@127.0.0.1:{self.port}/mlflow"

    def _as_owner(self, tool: str, *args: str) -> None:
        cmd = [str(self.bindir / tool), *args]
        if self.owner is not None:
            cmd = ["runuser", "-u", "postgres", "--", *cmd]
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=self.root)
        if out.returncode != 0:
            pytest.fail(f"{' '.join(cmd)} failed: {out.stdout}{out.stderr}")

    def _pg_ctl(self, action: str) -> None:
        self._as_owner("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60",
                       "-o", f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1",
                       action)

    def start(self) -> None:
        self._pg_ctl("start")

    def restart(self) -> None:
        self._pg_ctl("restart")

    def close(self) -> None:
        with contextlib.suppress(BaseException):
            self._as_owner("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop")
        shutil.rmtree(self.root, ignore_errors=True)


class MlflowServer:
    """``mlflow server`` on ``backend`` with served artifacts in ``artifacts``, 127.0.0.1."""

    def __init__(self, backend: str, artifacts: Path, log: Path) -> None:
        self.backend, self.artifacts, self.log = backend, artifacts, log
        self.port = free_port()
        self.proc: subprocess.Popen | None = None
        self.start()

    @property
    def uri(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def healthy(self) -> bool:
        try:
            with urllib.request.urlopen(f"{self.uri}/health", timeout=2) as r:
                return r.status == 200
        except (urllib.error.URLError, OSError):
            return False

    def start(self) -> None:
        with self.log.open("a") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", self.backend,
                 "--artifacts-destination", self.artifacts.as_uri(), "--host", "127.0.0.1",
                 "--port", str(self.port), "--workers", "1"],
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                env={**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true"})
        wait_until(lambda: self.proc.poll() is not None or self.healthy(), 180,
                   f"mlflow server on {self.backend}", self.log)
        if self.proc.poll() is not None:
            pytest.fail(f"mlflow server exited with {self.proc.returncode}:\n"
                        f"{self.log.read_text()[-3000:]}")

    def stop(self) -> None:
        """Kill the server and its workers at once (the machine it runs on goes away)."""
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)
        self.proc = None


def sh(cmd: list[str], cwd: Path, env: dict[str, str], check: bool = True,
       timeout: float = 600) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True,
                         timeout=timeout)
    if check and out.returncode != 0:
        pytest.fail(f"{' '.join(cmd)} in {cwd} failed ({out.returncode}):\n"
                    f"{out.stdout[-3000:]}\n{out.stderr[-5000:]}")
    return out


def project_workspace(work: Path, profile: dict[str, dict], env: dict[str, str]) -> Path:
    """A git repository at ``work`` of this project's files (the working tree, so that
    uncommitted work is tested too), with ``profile``'s values over ``params.yaml``'s
    sections, committed."""
    root = Path(__file__).resolve().parents[1]
    files = sh(["git", "ls-files", "-co", "--exclude-standard"], root, env).stdout.split()
    for name in files:
        if (root / name).is_file():
            (work / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / name, work / name)
    data = yaml.safe_load((work / "params.yaml").read_text())
    for section, values in profile.items():
        data[section].update(values)
    (work / "params.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    sh(["git", "init", "-q", "-b", "main"], work, env)
    sh(["git", "add", "-A"], work, env)
    sh(["git", "commit", "-q", "-m", "profile"], work, env)
    return work
