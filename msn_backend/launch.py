"""Start and stop ``msn-backend serve`` as a child process (the demo, the transport benchmark, the tests)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` (loopback by default) nobody listens on now (parallel tests each get their own)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class BackendProcess:
    """``msn-backend serve`` as a child process, ended by its PID in :meth:`stop` (also from ``with``)."""

    def __init__(
        self,
        run_dir: Path,
        port: int,
        *,
        resume: bool = False,
        config: Path | None = None,
        mapping: bool = False,
        extra_args: list[str] | None = None,
        secure: Path | None = None,
    ):
        """``mapping=False`` (pose-graph tests and benchmarks) starts no mapping node, so no torch process;
        ``extra_args`` go to ``serve`` as they are (e.g. ``["--rerun", "live.rrd"]``)."""
        self.run_dir, self.port, self.resume, self.config, self.mapping = run_dir, port, resume, config, mapping
        self.extra_args = list(extra_args or [])
        if secure is not None:  # a directory of ``secure init``: TLS only (see msn_backend.security)
            self.extra_args += ["--secure", str(secure)]
        self.endpoint = f"{'tls' if secure is not None else 'tcp'}/127.0.0.1:{port}"
        self.proc: subprocess.Popen | None = None
        run_dir = Path(run_dir)
        self.log = run_dir.parent / f"{run_dir.name}.serve-{port}-{time.time_ns()}.log"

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
        if not self.mapping:
            cmd.append("--no-mapping")
        if self.config:
            cmd += ["--config", str(self.config)]
        cmd += self.extra_args
        self._out = open(self.log, "w")  # noqa: SIM115 (lives as long as the process)
        self.proc = subprocess.Popen(cmd, stdout=self._out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"backend exited with {self.proc.returncode}:\n{self.log.read_text()}")
            text = self.log.read_text()
            if "msn-backend ready" in text and (not self.mapping or "msn-backend mapping ready" in text):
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

    def stop(self, timeout: float = 30.0) -> None:
        """SIGTERM (serve finishes: final refinement, session files), SIGKILL after ``timeout`` seconds."""
        if self.proc is not None and self.proc.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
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
