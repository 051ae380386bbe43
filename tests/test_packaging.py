"""What ``pip install .`` promises against what ``make`` installs: ranges in ``pyproject.toml``, exact pins in the
lock files, and every pin inside its range."""

import tomllib
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parent.parent


def pins() -> dict[str, str]:
    out = {}
    for lock in ("requirements.lock", "requirements-dev.lock"):
        for line in (ROOT / lock).read_text().splitlines():
            line = line.split("#")[0].strip()
            if line:
                name, _, version = line.partition("==")
                out[name.strip().lower().replace("_", "-")] = version.strip()
    return out


def test_every_direct_dependency_is_a_range_that_its_lock_pin_satisfies():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    locked = pins()
    reqs = [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["dev"]]
    for r in project["dependencies"]:
        assert "==" not in r, f"{r}: pyproject.toml takes ranges, the lock files take exact pins"
    for r in reqs:
        name = r.name.lower().replace("_", "-")
        assert name in locked, f"{r.name} is not in the lock files"
        assert r.specifier.contains(locked[name]), f"{r.name}=={locked[name]} is outside {r.specifier}"


def test_the_license_the_package_declares_ships_with_it():
    assert "Apache License" in (ROOT / "LICENSE").read_text()
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["license"] == {"text": "Apache-2.0"}


def test_a_wheel_installed_elsewhere_serves_and_runs_the_pose_graph_demo(tmp_path):
    """``pip install`` of the wheel, then the commands from a folder that is not the repository: the presets come
    from the package (``configs/`` is not there), and every process imports the installed copy."""
    import os
    import subprocess
    import sys

    from tests.conftest import data_file

    wheels, site, elsewhere = tmp_path / "wheels", tmp_path / "site", tmp_path / "elsewhere"
    elsewhere.mkdir()
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--quiet"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(ROOT)], check=True,
                   timeout=300)  # fmt: skip
    (wheel,) = wheels.glob("msn_backend-*.whl")
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True, timeout=300)
    env = {**os.environ, "PYTHONPATH": str(site)}

    def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, *args], cwd=elsewhere, env=env, capture_output=True, text=True,
                              timeout=timeout)  # fmt: skip

    where = run("-c", "import msn_backend, frontends; print(msn_backend.__file__, frontends.__file__)")
    assert where.returncode == 0 and where.stdout.count(str(site)) == 2, where
    assert run("-m", "msn_backend.cli", "config").returncode == 0
    preset = run("-c", "from msn_backend.config import load_config as c; print(c('trust-frontend-loops').loops)")
    assert "trust_frontend_loops=True" in preset.stdout, preset.stderr
    demo = run("-m", "msn_backend.cli", "demo", "--dataset", str(data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")),
               "--run-dir", "runs/demo")  # fmt: skip
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert (elsewhere / "runs" / "demo" / "summary.json").is_file()
    assert run("-m", "frontends.cli", "check", str(data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o"))).returncode == 0
