"""Every command's errors as a user meets them: one line on stderr that says what to do, exit 1 for a failure and
2 for usage or config, 130 for Ctrl-C, and never a traceback (``-v`` brings it back)."""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from msn_backend.launch import free_port
from tests.conftest import data_file

pytestmark = pytest.mark.timeout(180)
BACKEND = [sys.executable, "-m", "msn_backend.cli"]
FRONTEND = [sys.executable, "-m", "frontends.cli"]


def run(cmd: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def one_line_error(p: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in p.stderr, p.stderr
    errors = [line for line in p.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, p.stderr
    return errors[0]


def test_a_port_in_use_is_one_line_saying_what_to_do(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = run([*BACKEND, "serve", "--run-dir", str(tmp_path / "run"), "--no-mapping", "--listen",
                 f"tcp/127.0.0.1:{port}"])  # fmt: skip
    assert p.returncode == 1
    line = one_line_error(p)
    assert "Address already in use" in line and "--listen" in line and ".rs:" not in line  # no Rust source path
    assert not (tmp_path / "run").exists()  # nothing half-made


def test_a_run_dir_that_cannot_be_written_is_one_line(tmp_path):
    p = run([*BACKEND, "serve", "--run-dir", "/sys/msn-test/run", "--no-mapping", "--listen",
             f"tcp/127.0.0.1:{free_port()}"])  # fmt: skip
    assert p.returncode == 1 and "permission denied: /sys/msn-test" in one_line_error(p)


@pytest.mark.parametrize(
    ("cmd", "code", "says"),
    [
        ([*BACKEND, "inspect", "/nonexistent/run"], 1, "/nonexistent/run"),
        ([*FRONTEND, "graph", "/nonexistent.g2o", "--connect", "tcp/127.0.0.1:1"], 1, "/nonexistent.g2o"),
        (
            [
                *FRONTEND,
                "graph",
                str(data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")),
                "--connect",
                "tcp/127.0.0.1:1",
                "--timeout",
                "1",
            ],
            1,
            "no backend reachable at tcp/127.0.0.1:1",
        ),  # fmt: skip
    ],
)
def test_common_mistakes_are_one_line_with_the_right_exit_code(cmd, code, says):
    p = run(cmd)
    assert p.returncode == code and says in one_line_error(p)


def test_a_config_typo_is_a_usage_error(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("graph:\n  prior_sigma_rott: 1.0\n")
    p = run([*BACKEND, "serve", "--config", str(bad), "--run-dir", str(tmp_path / "run"), "--no-mapping"])
    assert p.returncode == 2 and "did you mean 'prior_sigma_rot'" in one_line_error(p)


def test_verbose_brings_the_traceback_back():
    p = run([*BACKEND, "-v", "inspect", "/nonexistent/run"])
    assert p.returncode == 1 and "Traceback" in p.stderr


def test_any_port_is_picked_and_said(tmp_path):
    proc = subprocess.Popen([*BACKEND, "serve", "--run-dir", str(tmp_path / "run"), "--no-mapping", "--listen",
                             "tcp/127.0.0.1:0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert line.startswith("msn-backend listening on tcp/127.0.0.1:") and ":0 " not in line, line
        port = int(line.split("tcp/127.0.0.1:")[1].split()[0])
        with socket.create_connection(("127.0.0.1", port), timeout=10):
            pass  # the router listens there
        ready = proc.stdout.readline()
        assert ready.startswith(f"msn-backend ready on tcp/127.0.0.1:{port}, session {tmp_path / 'run'}: "), ready
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)


def test_ctrl_c_on_a_stream_exits_130_quietly_and_says_what_was_acknowledged(backend_process):
    backend = backend_process()
    graph = data_file("posegraphs/sphere2500/sphere2500.g2o")
    # As from a terminal: a runner started in the background (``make test &``) ignores SIGINT, its children inherit
    # that, and Python then leaves Ctrl-C ignored (as a nohup'd front-end should).
    proc = subprocess.Popen([*FRONTEND, "graph", str(graph), "--connect", backend.endpoint, "--rate", "100"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        time.sleep(4.0)  # well into the stream (2500 poses at 100 per second)
        os.kill(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted after" in err and err.strip().endswith("interrupted"), err


def test_resume_says_how_far_the_replay_is_and_the_report_is_plain_text_in_a_pipe(tmp_path, backend_process):
    from frontends.graph_stream import stream_to_backend

    backend = backend_process(tmp_path / "run")
    assert stream_to_backend(data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o"), [backend.endpoint])["all_acked"]
    backend.stop()
    resumed = backend_process(tmp_path / "run", resume=True)
    resumed.stop()
    assert "resuming: journal entries replayed:" in resumed.output()
    # Piped, the report is plain text: no colour codes, and x:robot:3 stays itself (Rich reads :robot: as an emoji).
    p = run([*BACKEND, "inspect", str(tmp_path / "run")])
    assert p.returncode == 0 and "x:robot:" in p.stdout and "\x1b[" not in p.stdout and "\U0001f916" not in p.stdout


def test_ctrl_c_on_serve_finishes_the_session_and_exits_130(backend_process, tmp_path):
    backend = backend_process(tmp_path / "run")
    backend.signal(signal.SIGINT)
    assert backend.wait(timeout=60) == 130
    assert (tmp_path / "run" / "summary.json").is_file() and "Traceback" not in backend.output()
