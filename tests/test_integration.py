"""End to end: a real pose graph streamed through the real backend (worker process, journal, iSAM2)."""

import json
import subprocess
import sys

import pytest

from benchmarks import pgo
from tests.conftest import DATA, data_file


def cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``msn-backend ARGS`` in a child process, as a user would."""
    out = subprocess.run([sys.executable, "-m", "msn_backend.cli", *args], capture_output=True, text=True, timeout=300)
    if check and out.returncode != 0:
        # The child's own words, so that a CI log says why it failed.
        pytest.fail(f"msn-backend {' '.join(args)} exited {out.returncode}\n{out.stdout[-3000:]}\n{out.stderr[-6000:]}")
    return out


def test_small_grid_streamed_matches_batch_lm(cfg, tmp_path):
    path = data_file("posegraphs/smallGrid3D/smallGrid3D.g2o")
    result = pgo.run(path, cfg, run_dir=tmp_path / "run", baseline=False)
    assert result["poses"] == 125 and result["factors"] == 297 + 1
    assert result["error_ratio"] <= 1.001
    assert result["refinements_started"] >= 1
    assert (tmp_path / "run" / "journal.msnj").is_file()


@pytest.mark.parametrize("kernel", ["none"])
def test_bench_cli_prints_json_last(tmp_path, kernel):
    path = data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(f"graph:\n  loop_kernel: {kernel}\n")
    out = cli("bench", "pgo", str(path), "--json", "--config", str(cfg_file))
    result = json.loads(out.stdout.strip().splitlines()[-1])
    for key in [
        "benchmark",
        "dataset",
        "poses",
        "factors",
        "final_error",
        "batch_error",
        "batch_attempts",
        "error_ratio",
        "file_error",
        "loops_in_file",
        "loops_kept",
        "p50_update_ms",
        "p99_update_ms",
        "total_s",
        "raw_isam2_total_s",
        "overhead_ratio",
        "refinements",
    ]:
        assert key in result, key
    assert result["benchmark"] == "pgo" and result["poses"] == 9
    # With no kernel the graph is the plain least-squares one GTSAM's own LM solves (SOURCE.md: 9.31391).
    assert result["batch_error"] == pytest.approx(9.31391, rel=1e-4)
    assert result["error_ratio"] <= 1.001


def test_cli_rejects_bad_config(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("graph:\n  kernal: huber\n")
    out = cli("config", "--config", str(bad), check=False)
    assert out.returncode == 2 and "graph.kernal" in out.stderr


def test_demo_runs_the_service_end_to_end(tmp_path):
    path = data_file("posegraphs/smallGrid3D/smallGrid3D.g2o")
    run = tmp_path / "demo"
    out = cli("demo", "--dataset", str(path), "--run-dir", str(run))
    assert "125 poses, 298 factors" in out.stdout and "all acknowledged: True" in out.stdout
    ratio = float(out.stdout.split("error ratio")[1].split()[0])
    assert ratio <= 1.001
    assert (run / "summary.json").is_file() and list((run / "snapshots").glob("*.msgpack"))


def test_bench_transport_json(tmp_path):
    path = data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")
    out = cli("bench", "transport", str(path), "--repeat", "2", "--tls", "--ros2", "--json")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    for key in [
        "tls_e2e_p99_ms",
        "tls_msgs_per_s",
        "tls_e2e_p99_ratio",
        "ros2_e2e_p99_ms",
        "ros2_e2e_p99_ratio",
        "e2e_p50_ms",
        "e2e_p99_ms",
        "msgs_per_s",
        "msgs_per_s_4_frontends",
        "total_s",
        "inproc_total_s",
        "overhead_ratio",
    ]:
        assert key in result and result[key] > 0, key
    assert result["benchmark"] == "transport" and result["e2e_samples"] == 9
    assert len(result["e2e_p99_runs_ms"]) == len(result["inproc_p99_runs_ms"]) == 2


def test_rgbd_demo_runs_the_whole_system(tmp_path):
    """``make demo`` on the living-room frames: backend + mapping node + tracked replay, ATE, PSNR, a .rrd."""
    if not (DATA / "rgbd" / "open3d_livingroom1_clean_micro").is_dir():
        pytest.skip("the living-room RGB-D frames are not in ../shared/data")
    run = tmp_path / "demo"
    out = cli("demo", "--run-dir", str(run), "--map-s", "1")
    assert "211 frames tracked" in out.stdout and "all acknowledged: True" in out.stdout
    ate_cm = float(out.stdout.split("ATE")[1].split()[0])
    assert ate_cm < 3.0  # the tracker alone reaches about 1 cm on these frames
    psnr = float(out.stdout.split("PSNR")[1].split()[0])
    assert psnr > 10.0  # a map that renders the room at all, after a short training
    assert (run / "session.rrd").is_file() and list((run / "submaps").glob("*/field.safetensors"))
