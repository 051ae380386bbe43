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
