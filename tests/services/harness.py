"""The one server harness of the service tests (and of benchmarks/bench_serving.py): a real corridor
server, `corridor serve` (uvicorn) on an ephemeral loopback port with embedded Ray (:class:`Server`);
the module-scoped fixtures most test modules want, one server per module and a client of it
(:func:`module_server`, :func:`module_client`); and waiting for a job's state (:func:`wait_for`)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[2]
CORRIDOR = str(Path(sys.executable).with_name("corridor"))
WRITE = "write-token-0123456789abcdef"
READ = "read-token-0123456789abcdef"
OTHER_WRITE = "other-write-token-0123456789"  # a second write token: what the first submits is not its own


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, home: Path, registry: Path, **settings):
        self.home, self.registry, self.settings = home, registry, settings
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None
        self.log = home / "server.log"

    def start(self, timeout: float = 90) -> "Server":
        env = {**os.environ, "CORRIDOR_HOME": str(self.home), "CORRIDOR_PORT": str(self.port),
               "CORRIDOR_TOKENS": json.dumps({WRITE: "write", READ: "read", OTHER_WRITE: "write"}), "CORRIDOR_POLICY_REGISTRY": str(self.registry),
               "CORRIDOR_JOB_POLL_S": "0.2"}
        env.update({f"CORRIDOR_{k.upper()}": str(v) for k, v in self.settings.items()})
        self.home.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen([CORRIDOR, "serve"], cwd=REPO, env=env, stdout=open(self.log, "ab"), stderr=subprocess.STDOUT,
                                     start_new_session=True)
        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"server exited {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        self.kill()
        raise AssertionError(f"server not ready in {timeout} s:\n{self.log.read_text()[-3000:]}")

    def stop(self, sig=signal.SIGTERM, timeout: float = 60) -> None:
        """SIGTERM: uvicorn's graceful shutdown; SIGKILL to the whole process group: a crash."""
        if self.proc is None:
            return
        if sig == signal.SIGKILL:
            os.killpg(self.proc.pid, signal.SIGKILL)
        else:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self.proc = None

    def kill(self) -> None:
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(10)
            self.proc = None

    def client(self, token: str | None = WRITE) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=60)


def module_server(*, datasets: tuple[str, ...] = (), **settings):
    """A module-scoped ``server`` fixture: one real server for the module's tests, started with these
    settings (``CORRIDOR_*``), with copies of the session's ``random_dataset`` under the names in
    ``datasets`` in its home before it starts. Assign it in the module: ``server = module_server()``."""
    import pytest  # here, not at the top: the benchmarks import this module without pytest

    @pytest.fixture(scope="module")
    def server(request, tmp_path_factory, policy_registry):
        home = tmp_path_factory.mktemp(request.module.__name__.rpartition(".")[2]) / "home"
        for name in datasets:
            shutil.copytree(request.getfixturevalue("random_dataset"), home / "datasets" / name)
        srv = Server(home, policy_registry, **settings).start()
        yield srv
        srv.kill()

    return server


def module_client(token: str | None = WRITE):
    """A module-scoped fixture: an HTTP client of the module's ``server`` with ``token`` (write by default)."""
    import pytest

    @pytest.fixture(scope="module")
    def client(server):
        with server.client(token) as c:
            yield c

    return client


def wait_for(client: httpx.Client, path: str, done=lambda body: body["state"] not in ("queued", "running"), timeout: float = 240):
    deadline = time.time() + timeout
    while time.time() < deadline:
        body = client.get(path).raise_for_status().json()
        if done(body):
            return body
        time.sleep(0.3)
    raise AssertionError(f"{path} not done in {timeout} s: {body}")
