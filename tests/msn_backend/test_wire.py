import json

import pytest
import zenoh

from msn_backend.config import Config
from msn_backend.wire import Keys, client_config, inbound_kind, zenoh_config
from tests.conftest import REPO


@pytest.mark.parametrize("name", ["router-loopback", "client", "tls-example"])
def test_shipped_zenoh_configs_never_scout(name):
    cfg = zenoh.Config.from_file(str(REPO / "configs" / "zenoh" / f"{name}.json5"))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    if name != "tls-example":
        endpoints = json.loads(cfg.get_json("listen/endpoints")) + json.loads(cfg.get_json("connect/endpoints"))
        assert endpoints and all(e.startswith("tcp/127.0.0.1:") for e in endpoints)


def test_generated_configs_are_loopback_without_scouting():
    for cfg in (zenoh_config(Config().zenoh), client_config(["tcp/127.0.0.1:7447"])):
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
        endpoints = json.loads(cfg.get_json("listen/endpoints")) + json.loads(cfg.get_json("connect/endpoints"))
        assert all(e.startswith("tcp/127.0.0.1:") for e in endpoints)


def test_key_expressions():
    k = Keys("msn")
    assert k.inbound("r1", "odometry") == "msn/r1/in/odometry"
    assert k.parse("msn/r1/out/poses") == ("r1", "out", "poses")
    assert k.parse("other/r1/out/poses") is None and k.parse("msn/r1/poses") is None
    assert zenoh.KeyExpr(k.inbound_all).intersects(zenoh.KeyExpr("msn/r7/in/keyframe"))
    assert not zenoh.KeyExpr(k.alive_all).intersects(zenoh.KeyExpr(k.backend_alive))


def test_inbound_kind():
    from msn_backend.schema import LoopCandidate, RelativeKind, RelativePose

    base = dict(source="s", seq=0, stamp_ns=0, robot="r")
    loop = RelativePose(**base, kind=RelativeKind.LOOP, from_id=0, to_id=1, T_from_to=None, covariance=[])
    assert inbound_kind(loop) == "loop"
    assert inbound_kind(LoopCandidate(**base, query_id=1, match_id=0, score=0.9)) == "loop"


def test_a_zenoh_config_file_keeps_its_tls_endpoints_unless_listen_is_given():
    """The file's tls/ endpoint used to be replaced by the default tcp/ one, sending passwords in clear text."""
    path = REPO / "configs" / "zenoh" / "tls-example.json5"
    kept = zenoh_config(Config().zenoh, config_file=path)
    assert json.loads(kept.get_json("listen/endpoints")) == ["tls/192.0.2.10:7447"]
    assert json.loads(kept.get_json("transport/link/tls/enable_mtls")) is True
    told = zenoh_config(Config().zenoh, listen=["tls/127.0.0.1:7999"], config_file=path)
    assert json.loads(told.get_json("listen/endpoints")) == ["tls/127.0.0.1:7999"]
