import dataclasses
from pathlib import Path

import pytest

from msn_backend.config import (
    DEFAULT_CONFIG_PATH,
    Config,
    ConfigError,
    FsyncPolicy,
    config_from_dict,
    dump_config,
    iter_field_docs,
    load_config,
)


def test_default_file_matches_dataclass_defaults():
    assert load_config(DEFAULT_CONFIG_PATH) == Config()


def test_every_field_is_documented():
    undocumented = [key for key, text in iter_field_docs() if not text.strip()]
    assert undocumented == []


def test_paper_thresholds():
    c = load_config()
    assert (c.loops.tau_co, c.tracking.tau_flow, c.tracking.n_local) == (0.75, 2.5, 15)
    assert (c.submaps.delta_dist, c.submaps.delta_vis) == (2.0, 0.6)


def test_unknown_key_names_key_and_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("graph:\n  isam2:\n    relinearize_thresh: 0.1\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert str(p) in msg and "graph.isam2.relinearize_thresh" in msg and "relinearize_threshold" in msg


@pytest.mark.parametrize(
    "data, key",
    [
        ({"graph": {"prior_sigma_rot": "small"}}, "graph.prior_sigma_rot"),
        ({"storage": {"fsync": "sometimes"}}, "storage.fsync"),
        ({"refinement": {"enabled": 1}}, "refinement.enabled"),
        ({"storage": {"snapshot_every_updates": 2.5}}, "storage.snapshot_every_updates"),
        ({"zenoh": {"listen": "tcp/127.0.0.1:7447"}}, "zenoh.listen"),
        ({"graph": 3}, "graph"),
    ],
)
def test_mistyped_values(data, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        config_from_dict(data, "x.yaml")


def test_enum_and_roundtrip(tmp_path):
    c = config_from_dict({"storage": {"fsync": "always"}, "graph": {"loop_kernel": "cauchy"}})
    assert c.storage.fsync is FsyncPolicy.ALWAYS
    p = tmp_path / "c.yaml"
    p.write_text(dump_config(c))
    assert load_config(p) == c
    assert dataclasses.asdict(load_config(p)) == dataclasses.asdict(c)


def test_zenoh_defaults_are_loopback_without_scouting():
    z = Config().zenoh
    assert not z.multicast_scouting and not z.gossip_scouting
    assert all(e.startswith("tcp/127.0.0.1:") for e in z.listen)


@pytest.mark.parametrize("preset", sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.yaml")))
def test_every_preset_loads(preset):
    load_config(preset)


def test_serve_resume_runs_under_the_sessions_own_config(tmp_path):
    """``serve --resume`` without ``--config`` replays under the config the session was made with."""
    from msn_backend.backend import Backend
    from msn_backend.cli import serve_config
    from msn_backend.config import load_config

    cfg = load_config()
    cfg.loops.mahalanobis_p = 0.5  # anything but the default
    cfg.refinement.enabled = False
    Backend.create(cfg, tmp_path / "run", workers=False).close()
    resumed = serve_config(None, tmp_path / "run", resume=True)
    assert resumed.loops.mahalanobis_p == 0.5 and not resumed.refinement.enabled
    assert serve_config(None, tmp_path / "run", resume=False).loops.mahalanobis_p == load_config().loops.mahalanobis_p


def test_installed_without_the_repository_the_defaults_come_from_the_dataclasses(monkeypatch, tmp_path):
    """``pip install .`` leaves configs/ behind: serve must still start with the documented defaults."""
    from msn_backend import config as config_module

    monkeypatch.setattr(config_module, "DEFAULT_CONFIG_PATH", tmp_path / "absent" / "default.yaml")
    assert config_module.load_config() == Config()
    with pytest.raises(ConfigError, match="config file not found"):
        config_module.load_config(tmp_path / "typo.yaml")  # a path the user gave must exist


def test_the_package_exports_the_backend_and_its_version():
    import subprocess
    import sys

    import msn_backend
    from msn_backend import Backend, load_config
    from msn_backend.backend import Backend as Direct

    assert Backend is Direct and load_config().graph == Config().graph
    for tool in ("msn_backend.cli", "frontends.cli"):
        out = subprocess.run([sys.executable, "-m", tool, "--version"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and out.stdout.strip().endswith(msn_backend.__version__), out
