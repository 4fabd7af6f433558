"""Fixtures that start the server under test on a free loopback port and stop it afterwards.

Environment (tests/python/run.sh sets all of them for the real `atvla serve`):
- ATVLA_SERVER_CMD: command line of the server under test. "{port}" is replaced by the port; without
  it, "--port PORT" is appended. Default: the atvla-serve stub_server example binary.
- ATVLA_SLOW_SERVER_CMD: command line of a server whose inference takes "{sleep_ms}" milliseconds
  (placeholders "{port}" and "{sleep_ms}"). Default: the stub_server example with --sleep-ms.
- ATVLA_EXPECT_REFINED=1: the server under test is `atvla serve --tau 0`: every reply must say that
  refinement happened (fired, refined, a box), and its metadata must name an AtVLA policy.
- CARGO_TARGET_DIR: where cargo put the example binary (default: <repo>/target).

Flags both servers take (`--api-key`) are appended to the command line; the stub is also started
beside the configured server for the tests that run against both.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import shlex
import signal
import socket
import subprocess
import time
import urllib.request

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
HOST = "127.0.0.1"


def stub_binary() -> pathlib.Path:
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / "debug" / "examples" / "stub_server"


def default_cmd() -> str:
    return f"{shlex.quote(str(stub_binary()))} --port {{port}}"


def default_slow_cmd() -> str:
    return f"{shlex.quote(str(stub_binary()))} --port {{port}} --sleep-ms {{sleep_ms}}"


def uses_default_server() -> bool:
    return not os.environ.get("ATVLA_SERVER_CMD")


def expect_refined() -> bool:
    return os.environ.get("ATVLA_EXPECT_REFINED", "") not in ("", "0")


def server_template(kind: str) -> str:
    """"configured": the server under test; "stub": the stub_server example."""
    if kind == "stub":
        return default_cmd()
    return os.environ.get("ATVLA_SERVER_CMD") or default_cmd()


def slow_server_template(kind: str) -> str:
    if kind == "stub":
        return default_slow_cmd()
    return os.environ.get("ATVLA_SLOW_SERVER_CMD") or default_slow_cmd()


def server_kinds() -> list[str]:
    """The configured server, and the stub beside it when the configured one is something else."""
    return ["configured"] if uses_default_server() else ["configured", "stub"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def wait_healthy(port: int, proc: subprocess.Popen, log: pathlib.Path, timeout_s: float = 300.0) -> None:
    """Polls /healthz: openpi-client 0.1.2 does not retry a refused connection."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{log.read_text()[-4000:]}")
        try:
            with urllib.request.urlopen(f"http://{HOST}:{port}/healthz", timeout=1) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"server not healthy after {timeout_s} s:\n{log.read_text()[-4000:]}")


class ServerProcess:
    def __init__(self, template: str, log: pathlib.Path, **fields: object) -> None:
        self.port = free_port()
        if "{port}" not in template:
            template += " --port {port}"
        # str.replace, not str.format: a command may contain JSON braces.
        cmd = template.replace("{port}", str(self.port))
        for key, value in fields.items():
            cmd = cmd.replace("{" + key + "}", str(value))
        self.log = log
        self._log_file = open(log, "w")
        # A new session so that a `cargo run` wrapper and its child are stopped together.
        self.proc = subprocess.Popen(
            shlex.split(cmd), cwd=ROOT, stdout=self._log_file, stderr=subprocess.STDOUT, start_new_session=True
        )
        try:
            wait_healthy(self.port, self.proc, log)
        except Exception:
            self.stop()
            raise

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log_file.close()


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    """The server under test, shared by the fast tests."""
    s = ServerProcess(os.environ.get("ATVLA_SERVER_CMD") or default_cmd(), tmp_path_factory.mktemp("srv") / "server.log")
    yield s
    s.stop()


def _require(template: str) -> None:
    exe = shlex.split(template)[0]
    if exe == str(stub_binary()) and not stub_binary().exists():
        raise RuntimeError(f"{exe} not built (cargo build -p atvla-serve --example stub_server)")


@pytest.fixture
def slow_server_factory(tmp_path_factory):
    """Starts servers whose inference takes sleep_ms (stopped at the end of the test); kind as in
    server_template."""
    started: list[ServerProcess] = []

    def start(sleep_ms: int, kind: str = "configured") -> ServerProcess:
        template = slow_server_template(kind)
        _require(template)
        s = ServerProcess(template, tmp_path_factory.mktemp("slow") / "server.log", sleep_ms=sleep_ms)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


@pytest.fixture
def server_factory(tmp_path_factory):
    """Starts a server of the given kind with extra flags (e.g. --api-key)."""
    started: list[ServerProcess] = []

    def start(kind: str, *flags: str) -> ServerProcess:
        template = server_template(kind) + " " + " ".join(shlex.quote(f) for f in flags)
        _require(template)
        s = ServerProcess(template, tmp_path_factory.mktemp(kind) / "server.log")
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()
