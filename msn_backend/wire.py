"""Key expressions (DESIGN 3.1) and Zenoh session configuration, shared by the backend and the front-ends.

Every session this project opens goes through :func:`zenoh_config`: multicast and gossip scouting are off
unless a config file explicitly turns them on, and endpoints come from the config (loopback by default).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from msn_backend.config import ZenohConfig

log = logging.getLogger(__name__)

INBOUND_KINDS = {
    "keyframe": ("Keyframe",),
    "odometry": ("RelativePose",),
    "loop": ("RelativePose", "LoopCandidate"),
    "prior": ("PosePrior",),
}
"""Inbound key suffix -> the message types it may carry (told apart by the Zenoh encoding)."""


@dataclass(frozen=True)
class Keys:
    prefix: str = "msn"

    def inbound(self, robot: str, kind: str) -> str:
        return f"{self.prefix}/{robot}/in/{kind}"

    @property
    def inbound_all(self) -> str:
        return f"{self.prefix}/*/in/*"

    def out(self, robot: str, kind: str) -> str:
        return f"{self.prefix}/{robot}/out/{kind}"

    def out_all(self, kind: str) -> str:
        return f"{self.prefix}/*/out/{kind}"

    def inbound_kind_all(self, kind: str) -> str:
        return f"{self.prefix}/*/in/{kind}"

    def alive(self, robot: str, source: str) -> str:
        return f"{self.prefix}/{robot}/alive/{source}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/*/alive/*"

    @property
    def backend_alive(self) -> str:
        return f"{self.prefix}/backend/alive"

    @property
    def state(self) -> str:
        return f"{self.prefix}/backend/state"

    @property
    def graph(self) -> str:
        return f"{self.prefix}/backend/graph"

    @property
    def render(self) -> str:
        """Queryable of the mapping node: a RenderRequest in, a RenderReply (colour + depth) out."""
        return f"{self.prefix}/backend/render"

    @property
    def map_state(self) -> str:
        """Queryable of the mapping node: JSON with its submaps (state, anchor, T_world_submap, keyframes)."""
        return f"{self.prefix}/backend/map"

    @property
    def map_cloud(self) -> str:
        """Queryable of the mapping node: a MapCloud (points on the submaps' surfaces) out."""
        return f"{self.prefix}/backend/cloud"

    @property
    def mapping_alive(self) -> str:
        return f"{self.prefix}/backend/alive_mapping"

    def parse(self, key: str) -> tuple[str, str, str] | None:
        """``prefix/<robot>/<in|out|alive>/<kind>`` -> (robot, direction, kind), or None."""
        parts = str(key).split("/")
        if len(parts) != 4 or parts[0] != self.prefix:
            return None
        return parts[1], parts[2], parts[3]


def inbound_kind(msg) -> str:
    """The ``in/<kind>`` a message travels on."""
    name = type(msg).__name__
    if name == "RelativePose":
        return "odometry" if msg.kind == "odometry" else "loop"
    return {"Keyframe": "keyframe", "LoopCandidate": "loop", "PosePrior": "prior"}[name]


def zenoh_config(
    zc: ZenohConfig,
    *,
    mode: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A Zenoh config from our typed section (or a JSON5 file), loopback-safe by default."""
    cfg = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    if not config_file:
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
        cfg.insert_json5("scouting/gossip/enabled", json.dumps(zc.gossip_scouting))
    if mode or not config_file:  # a config file keeps its own mode unless told otherwise
        cfg.insert_json5("mode", json.dumps(mode or zc.mode))
    # A config file keeps its own endpoints (and TLS settings) unless told otherwise: replacing a tls/ endpoint
    # with the section's default tcp/ one sent passwords in clear text.
    if listen is not None or not config_file:
        cfg.insert_json5("listen/endpoints", json.dumps(zc.listen if listen is None else listen))
    if connect is not None or not config_file:
        cfg.insert_json5("connect/endpoints", json.dumps(zc.connect if connect is None else connect))
    return cfg


SECURE_DIR_ENV, IDENTITY_ENV = "MSN_SECURE_DIR", "MSN_IDENTITY"
"""Where a process (and the processes it starts) finds its identity: a secure directory and a name in it."""


def identity_from_env():
    """The identity :envvar:`MSN_SECURE_DIR` and :envvar:`MSN_IDENTITY` name, or None (the insecure mode)."""
    directory, name = os.environ.get(SECURE_DIR_ENV), os.environ.get(IDENTITY_ENV)
    if not directory:
        return None
    from msn_backend import security

    if not name:
        raise security.SecurityError(f"{SECURE_DIR_ENV} is set but {IDENTITY_ENV} is not: say who this client is")
    return security.identity(directory, name)


def use_identity(directory: str | Path | None, name: str | None) -> None:
    """Make every client session of this process, and of the processes it starts, this identity."""
    if directory is None:
        if name is None:
            return
        if not os.environ.get(SECURE_DIR_ENV):
            from msn_backend import security

            raise security.SecurityError(f"--identity {name} needs --secure DIR (or {SECURE_DIR_ENV})")
    else:
        os.environ[SECURE_DIR_ENV] = str(directory)
    if name is not None:
        os.environ[IDENTITY_ENV] = name
    identity_from_env()  # a missing file or a wrong certificate is one clear line now, not a timeout later


def _insert(cfg: zenoh.Config, tree: dict, path: str = "") -> None:
    for k, v in tree.items():
        key = f"{path}/{k}" if path else k
        if isinstance(v, dict):
            _insert(cfg, v, key)
        else:
            cfg.insert_json5(key, json.dumps(v))


def client_config(connect: list[str], identity=None) -> zenoh.Config:
    """A client session that connects to the given routers and never scouts; with an identity (given, or from
    the environment: :func:`use_identity`), over TLS with its certificate and credential."""
    cfg = zenoh_config(ZenohConfig(mode="client", listen=[], connect=list(connect)))
    ident = identity or identity_from_env()
    if ident is not None:
        from msn_backend import security

        for ep in connect:
            if not ep.startswith("tls/"):
                raise security.SecurityError(f"{ep}: a secure client connects to tls/ endpoints only")
        _insert(cfg, security.client_tls(ident))
    return cfg


class BackendUnreachable(RuntimeError):
    pass


def open_client(connect: list[str], wait_s: float | None = None, identity=None) -> zenoh.Session:
    """A client session (:func:`client_config`); while no router answers at ``connect`` (the backend is not up
    yet, or restarting), it retries, says so once, and gives up only after ``wait_s`` (None: never).

    Once open, Zenoh reconnects by itself when the router goes away and comes back."""
    deadline = None if wait_s is None else time.monotonic() + wait_s
    delay, said = 0.05, False
    while True:
        try:
            return zenoh.open(client_config(connect, identity))
        except zenoh.ZError as exc:
            reason = str(exc).split(" at ")[0].strip()  # without the Rust source path
            if deadline is not None and time.monotonic() >= deadline:
                who = "" if (identity or identity_from_env()) is None else " (or it refused this identity)"
                raise BackendUnreachable(f"no backend reachable at {', '.join(connect)}{who} ({reason})") from None
            if not said:
                log.warning("no backend reachable at %s yet (%s); waiting for it", ", ".join(connect), reason)
                said = True
        time.sleep(delay)
        delay = min(2 * delay, 1.0)


def get_one(session: zenoh.Session, key: str, payload: bytes | None = None, timeout_s: float = 10.0) -> bytes:
    """The first reply of a queryable; an error reply or none at all is a RuntimeError naming the key."""
    for reply in session.get(key, payload=payload, timeout=timeout_s):
        if reply.ok is None:
            raise RuntimeError(f"{key}: the backend replied with an error: {reply.err.payload.to_string()}")
        return reply.ok.payload.to_bytes()
    raise RuntimeError(f"{key}: no reply within {timeout_s:g} s (is a backend running there?)")


def query(endpoint: str, key: str, payload: bytes | None = None, timeout_s: float = 10.0) -> bytes:
    """:func:`get_one` on a client session of its own (loopback client config, scouting off)."""
    session = zenoh.open(client_config([endpoint]))
    try:
        return get_one(session, key, payload, timeout_s)
    finally:
        session.close()
