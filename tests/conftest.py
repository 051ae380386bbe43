"""Shared fixtures. Threads and seeds are fixed so tests behave the same on 2 cores and on CI."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

torch.set_num_threads(1)
torch.manual_seed(0)
random.seed(0)
np.random.seed(0)

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
POSEGRAPHS = DATA / "posegraphs"


def data_file(rel: str) -> Path:
    """A file from ../shared/data; the test is skipped (with the reason) where the folder is absent."""
    path = DATA / rel
    if not path.is_file():
        pytest.skip(f"{path} not present (real data lives in ../shared/data)")
    return path


@pytest.fixture
def cfg():
    from msn_backend.config import load_config

    c = load_config()
    c.refinement.min_interval_s = 0.0
    return c


# -- real backend processes on loopback ------------------------------------------------------------------

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A loopback TCP port nobody listens on now (parallel tests each get their own)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class BackendProcess:
    """``msn-backend serve`` as a child process; always stopped (by its PID) when the test ends."""

    def __init__(self, run_dir: Path, port: int, *, resume: bool = False, config: Path | None = None):
        self.run_dir, self.port, self.resume, self.config = run_dir, port, resume, config
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.proc: subprocess.Popen | None = None
        self.log = run_dir.parent / f"serve-{port}-{time.time_ns()}.log"

    def start(self, timeout: float = 60.0) -> BackendProcess:
        cmd = [
            sys.executable,
            "-m",
            "msn_backend.cli",
            "serve",
            "--run-dir",
            str(self.run_dir),
            "--listen",
            self.endpoint,
        ]
        if self.resume:
            cmd.append("--resume")
        if self.config:
            cmd += ["--config", str(self.config)]
        self._out = open(self.log, "w")  # noqa: SIM115 (lives as long as the process)
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self._out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"backend exited with {self.proc.returncode}:\n{self.log.read_text()}")
            if "msn-backend ready" in self.log.read_text():
                return self
            time.sleep(0.05)
        raise TimeoutError(f"backend not ready after {timeout} s:\n{self.log.read_text()}")

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def wait(self, timeout: float = 60.0) -> int:
        rc = self.proc.wait(timeout=timeout)
        self._out.close()
        return rc

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.proc.wait(timeout=10)
        if self.proc is not None and not self._out.closed:
            self._out.close()

    def output(self) -> str:
        return self.log.read_text()

    def __enter__(self) -> BackendProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


@pytest.fixture
def backend_process(tmp_path):
    """Factory for backend processes; every one it made is stopped at teardown, also on failure."""
    made: list[BackendProcess] = []

    def make(run_dir: Path | None = None, **kw) -> BackendProcess:
        p = BackendProcess(run_dir or tmp_path / "run", kw.pop("port", None) or free_port(), **kw)
        made.append(p)
        return p.start()

    yield make
    for p in made:
        p.stop()
