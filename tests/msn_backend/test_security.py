"""Enrolment, TLS and access control on loopback: real Zenoh sessions, certificates made here."""

import json
import os
import shutil
import stat
import subprocess
import sys
import time

import pytest
import zenoh

from frontends.client import BackendClient
from frontends.posegraph import read_pose_graph, stream
from msn_backend import schema, security
from msn_backend.launch import BackendProcess, free_port
from msn_backend.schema import Ack
from msn_backend.security import SecurityError
from msn_backend.storage.journal import MessageEntry, read_journal
from msn_backend.storage.session import JOURNAL
from msn_backend.wire import client_config
from tests.conftest import data_file

SETTLE_S = 0.5
"""Time for a publication to cross the router (loopback)."""


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    root = tmp_path_factory.mktemp("pki")
    security.enrol(root / "sec", ["r1", "r2"], ["v1"])
    security.enrol(root / "rogue", ["r1"])  # another CA, with its own "r1"
    return root


@pytest.fixture(scope="module")
def router(pki):
    """The backend's router, configured as ``serve --secure`` configures it; it answers state queries."""
    port = free_port()
    cfg = security.server_config(pki / "sec", [f"tls/127.0.0.1:{port}"])
    # server_config: router on a tls/127.0.0.1 endpoint only, multicast and gossip scouting off
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
    got: list[tuple[str, bytes]] = []
    sub = session.declare_subscriber("msn/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    q = session.declare_queryable("msn/backend/state", lambda query: query.reply(query.key_expr, b"{}"))
    yield session, f"tls/127.0.0.1:{port}", got
    q.undeclare()
    sub.undeclare()
    session.close()


def _connect(endpoint: str, pki, *, sec="sec", name="r1", tls_overrides=None, auth=True):
    """A client session as :func:`client_config` makes it, optionally broken in one place."""
    ident = security.identity(pki / sec, name)
    cfg = client_config([endpoint], ident)  # client mode on the loopback endpoint, multicast and gossip scouting off
    cfg.insert_json5("connect/timeout_ms", "2000")
    for key, value in (tls_overrides or {}).items():
        cfg.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    if not auth:
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": None, "password": None}))
    return zenoh.open(cfg)


def test_enrolment_writes_private_keys_and_refuses_to_overwrite(pki):
    d = pki / "sec"
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for name in ["ca", "backend", "mapping", "r1", "r2", "v1"]:
        assert stat.S_IMODE((d / f"{name}.key").stat().st_mode) == 0o600
    assert stat.S_IMODE((d / "users.txt").stat().st_mode) == 0o600
    assert security.roles(d) == {
        "backend": security.Role.BACKEND, "mapping": security.Role.MAPPING, "r1": security.Role.ROBOT,
        "r2": security.Role.ROBOT, "v1": security.Role.VIEWER,
    }  # fmt: skip
    with pytest.raises(SecurityError, match="already exists"):
        security.enrol(d, ["r3"])
    with pytest.raises(SecurityError, match="letters, digits"):
        security.enrol(pki / "bad", ["r/1"])


def test_a_wrong_or_missing_file_is_one_line_naming_it(pki, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(pki / "sec", broken)
    with pytest.raises(SecurityError, match="no identity 'r9'"):
        security.identity(broken, "r9")
    shutil.copy(pki / "rogue" / "r1.pem", broken / "r1.pem")  # a certificate of another CA, with its own key
    shutil.copy(pki / "rogue" / "r1.key", broken / "r1.key")
    with pytest.raises(SecurityError, match="not signed by the CA"):
        security.identity(broken, "r1")
    shutil.copy(pki / "sec" / "r1.pem", broken / "r1.pem")  # the right certificate, the wrong key
    with pytest.raises(SecurityError, match="does not belong"):
        security.identity(broken, "r1")
    (broken / "v1.password").write_text("guessed")
    with pytest.raises(SecurityError, match="not the password enrolled for 'v1'"):
        security.identity(broken, "v1")
    (broken / "r2.password").unlink()
    with pytest.raises(SecurityError, match="r2.password: password of 'r2' not found"):
        security.identity(broken, "r2")
    with pytest.raises(SecurityError, match="tls/ endpoints only"):
        client_config(["tcp/127.0.0.1:7447"], security.identity(pki / "sec", "r1"))


def _open_refused_client(how: str, endpoint: str, pki, tmp_path) -> zenoh.Session:
    """A client that is not enrolled, one way or another (each one is a whole, valid client config)."""
    rogue = pki / "rogue"
    if how == "plain tcp":
        cfg = client_config([endpoint.replace("tls/", "tcp/")])
        cfg.insert_json5("connect/timeout_ms", "2000")
        return zenoh.open(cfg)
    if how == "rogue CA":
        return _connect(endpoint, pki, tls_overrides={"root_ca_certificate": str(rogue / "ca.pem")})
    if how == "no client certificate":
        return _connect(endpoint, pki, tls_overrides={"connect_certificate": None, "connect_private_key": None})
    if how == "rogue certificate":  # the rogue CA's "r1", trusting the real CA and with r1's real password
        cert = {"connect_certificate": str(rogue / "r1.pem"), "connect_private_key": str(rogue / "r1.key")}
        return _connect(endpoint, pki, tls_overrides=cert)
    if how == "no credentials":
        return _connect(endpoint, pki, auth=False)
    wrong = tmp_path / "wrong"  # a robot's copy: no users.txt, so only the backend can tell
    shutil.copytree(pki / "sec", wrong)
    (wrong / "users.txt").unlink()
    (wrong / "r1.password").write_text("not-the-password")
    return _connect(endpoint, pki, sec=str(wrong))


@pytest.mark.parametrize(
    "how",
    ["plain tcp", "rogue CA", "no client certificate", "rogue certificate", "no credentials", "wrong password"],
)
def test_clients_that_are_not_enrolled_are_refused(router, pki, how, tmp_path):
    _, endpoint, _ = router
    with pytest.raises(zenoh.ZError, match="Unable to connect"):  # refused, not a config the client got wrong
        _open_refused_client(how, endpoint, pki, tmp_path).close()


def test_a_robot_writes_only_its_own_inputs_and_nobody_forges_an_ack(router, pki):
    session, endpoint, got = router
    r1, r2 = _connect(endpoint, pki, name="r1"), _connect(endpoint, pki, name="r2")
    try:
        seen_by_r2: list[str] = []
        sub = r2.declare_subscriber("msn/r2/out/ack", lambda s: seen_by_r2.append(s.payload.to_bytes().decode()))
        time.sleep(SETTLE_S)
        got.clear()
        r1.put("msn/r1/in/keyframe", b"mine")
        r1.put("msn/r2/in/keyframe", b"r2's")  # another robot's input
        r1.put("msn/r2/out/ack", b"forged")  # an ack only the backend may send
        time.sleep(SETTLE_S)
        assert got == [("msn/r1/in/keyframe", b"mine")]
        session.put("msn/r2/out/ack", b"backend")
        time.sleep(SETTLE_S)
        assert seen_by_r2 == ["backend"]
        sub.undeclare()
    finally:
        r1.close()
        r2.close()


def test_a_forged_ack_leaves_the_victims_outbox_as_it_was(router, pki):
    """The same ack from the backend empties it: the one from another robot never arrives."""
    session, endpoint, _ = router
    victim = BackendClient([endpoint], robot="r1", source="victim", identity=security.identity(pki / "sec", "r1"))
    forger = _connect(endpoint, pki, name="r2")
    try:
        time.sleep(SETTLE_S)
        for batch in stream(read_pose_graph(data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")), "r1", "victim"):
            for msg in batch:
                victim.send(msg)
        sent = victim.pending
        ack = schema.encode(Ack(source="victim", seq=sent - 1))
        forger.put("msn/r1/out/ack", ack)
        time.sleep(SETTLE_S)
        assert victim.pending == sent > 0
        session.put("msn/r1/out/ack", ack)
        assert victim.wait_acked(timeout=5.0) and victim.pending == 0
    finally:
        forger.close()
        victim.close()


def test_a_viewer_may_query_but_not_write(router, pki):
    session, endpoint, got = router
    viewer = _connect(endpoint, pki, name="v1")
    robot = _connect(endpoint, pki, name="r1")
    try:
        replies = [r for r in viewer.get("msn/backend/state", timeout=5.0) if r.ok is not None]
        assert [r.ok.payload.to_bytes() for r in replies] == [b"{}"]
        assert [r for r in robot.get("msn/backend/state", timeout=1.0) if r.ok is not None] == []
        got.clear()
        viewer.put("msn/r1/in/keyframe", b"viewer")
        time.sleep(SETTLE_S)
        assert got == []
    finally:
        viewer.close()
        robot.close()


def test_serve_secure_takes_the_enrolled_stream_whole_and_nothing_from_an_impostor(pki, tmp_path):
    """The real service with its mapping node (joined with its own identity), real front-end clients, and the
    viewer's ``inspect --live``. r2 sends keyframes as robot r1: nothing of it reaches the journal."""
    graph = read_pose_graph(data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o"))
    run = tmp_path / "run"
    with BackendProcess(run, free_port(), secure=pki / "sec", mapping=True) as backend:
        impostor = BackendClient([backend.endpoint], robot="r1", source="impostor",
                                 identity=security.identity(pki / "sec", "r2"))  # fmt: skip
        with BackendClient([backend.endpoint], robot="r1", source="r1-fe",
                           identity=security.identity(pki / "sec", "r1")) as client:  # fmt: skip
            for batch in stream(graph, robot="r1", source="impostor"):
                for msg in batch:
                    impostor.send(msg)
            for batch in stream(graph, robot="r1", source="r1-fe"):
                for msg in batch:
                    client.send(msg)
            assert client.wait_acked(timeout=60)
        assert not impostor.wait_acked(timeout=1.0) and impostor.pending > 0
        impostor.close()
        live = subprocess.run(
            [sys.executable, "-m", "msn_backend.cli", "inspect", "--live", backend.endpoint, "--json",
             "--secure", str(pki / "sec"), "--identity", "v1"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert live.returncode == 0, live.stderr
        assert json.loads(live.stdout)["poses"] == len(graph.pose_ids)
        assert "insecure mode" not in backend.output()
        assert f"msn-backend listening on {backend.endpoint} (TLS, enrolled clients only)" in backend.output()
    journal = read_journal(run / JOURNAL)
    sources = {schema.decode(e.data, e.message_type).source for e in journal.entries if isinstance(e, MessageEntry)}
    assert sources == {"r1-fe"}


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--secure", "{sec}", "--identity", "nobody"], "no identity 'nobody' (enrolled: backend, mapping, r1"),
        (["--identity", "r1"], "--identity r1 needs --secure DIR"),
        (["--secure", "{rogue}", "--identity", "r2"], "no identity 'r2'"),
    ],
)
def test_a_front_end_with_a_wrong_identity_says_so_in_one_line(pki, args, says):
    argv = [a.format(sec=pki / "sec", rogue=pki / "rogue") for a in args]
    path = data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")
    env = {k: v for k, v in os.environ.items() if k not in ("MSN_SECURE_DIR", "MSN_IDENTITY")}
    out = subprocess.run(
        [sys.executable, "-m", "frontends.cli", "graph", str(path), "--connect", "tls/127.0.0.1:1", *argv],
        capture_output=True, text=True, timeout=60, env=env,
    )  # fmt: skip
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], out.stderr
