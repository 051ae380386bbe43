"""Key expressions (DESIGN 3.1) and Zenoh session configuration, shared by the backend and the front-ends.

Every session this project opens goes through :func:`zenoh_config`: multicast and gossip scouting are off
unless a config file explicitly turns them on, and endpoints come from the config (loopback by default).
"""

from __future__ import annotations

import json
import logging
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
    lst = zc.listen if listen is None else listen
    con = zc.connect if connect is None else connect
    if lst or not config_file:
        cfg.insert_json5("listen/endpoints", json.dumps(lst))
    if con or not config_file:
        cfg.insert_json5("connect/endpoints", json.dumps(con))
    return cfg


def client_config(connect: list[str]) -> zenoh.Config:
    """A client session that connects to the given routers and never scouts."""
    return zenoh_config(ZenohConfig(mode="client", listen=[], connect=list(connect)))


class BackendUnreachable(RuntimeError):
    pass


def open_client(connect: list[str], wait_s: float | None = None) -> zenoh.Session:
    """A client session (:func:`client_config`); while no router answers at ``connect`` (the backend is not up
    yet, or restarting), it retries, says so once, and gives up only after ``wait_s`` (None: never).

    Once open, Zenoh reconnects by itself when the router goes away and comes back."""
    deadline = None if wait_s is None else time.monotonic() + wait_s
    delay, said = 0.05, False
    while True:
        try:
            return zenoh.open(client_config(connect))
        except zenoh.ZError as exc:
            reason = str(exc).split(" at ")[0].strip()  # without the Rust source path
            if deadline is not None and time.monotonic() >= deadline:
                raise BackendUnreachable(f"no backend reachable at {', '.join(connect)} ({reason})") from None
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
