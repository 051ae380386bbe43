"""``msn-backend serve``: the graph node as a Zenoh service.

One Zenoh router session. Inbound samples, queries and liveliness changes are buffered by Zenoh's own FIFO
channels (in Rust, without the GIL), and the main thread pulls them: decode + validate, then
:class:`~msn_backend.backend.Backend` (journal, records, iSAM2), then publish poses, events and acks. So
nothing waits on the GIL that GTSAM holds during an update, and the Backend is only ever touched by one
thread. When samples pile up, the worker takes them as one batch and makes one iSAM2 update.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec
import zenoh

from msn_backend import schema
from msn_backend.backend import Backend, InputRejected
from msn_backend.config import Config, load_config
from msn_backend.errors import first_line
from msn_backend.schema import Ack, Event, EventKind, SchemaError
from msn_backend.storage.session import CONFIG
from msn_backend.wire import INBOUND_KINDS, Keys, zenoh_config

if TYPE_CHECKING:
    from msn_backend.viz.rerun_live import LiveRecording

log = logging.getLogger(__name__)

MAX_BATCH = 256
POLL_S = 0.0005
LINGER_S = 0.0005
"""A burst (keyframe, odometry, loops) is taken as one update while its messages come at most this far apart..."""
MAX_LINGER_S = 0.005
"""...for at most this long (a burst split in two made the next pose wait behind a loop-only update)."""
HOLD_S = 0.005
"""Measurements between poses the graph has (the tail of a burst that came apart, a loop detector's loops) wait
this long for the next keyframe, so that one iSAM2 update takes both: alone, they cost an update of their own
that the next pose waits behind (15-36 ms on sphere2500, 10-30 times per closed-loop run)."""
GC_FREEZE_EVERY_UPDATES = 500
"""The graph node moves what it has built so far (records, keyframes, loops: almost nothing of it is ever cyclic
garbage) out of the cyclic collector's reach after this many updates. Python's full collections scan every tracked
object and come each time the heap grew by a quarter: with 8 load robots, in process, a full collection at 48,000
poses stopped the graph node for 0.44 s (the longest step: 0.51 s), and frozen every 500 updates for 0.08 s (the
longest step 0.10 s). What is frozen and later freed by its reference count goes as before; only a cycle among
frozen objects would stay."""
CHANNEL = 100_000
EXIT_FATAL = 70
"""Exit status after a fatal error (EX_SOFTWARE): the journal is intact, ``serve --resume`` carries on."""
CHORES_LINGER_S = 0.002
"""After an update, how long input may pre-empt the chores (housekeeping, publishing what else moved): a
front-end answers its new pose with the next one, and that should not wait behind a map-sized PoseUpdate or a
snapshot."""
CHORES_POLL_S = 0.0001
"""Polling while it waits, finer than ``POLL_S``: the next pose's wait starts here."""


class GraphNode:
    def __init__(self, cfg: Config, backend: Backend, session: zenoh.Session, rerun: LiveRecording | None = None):
        self.cfg = cfg
        self.rerun = rerun
        """``serve --rerun``: logged from the main loop after publishing, throttled (never in a Zenoh callback)."""
        self.backend = backend
        self.keys = Keys(cfg.zenoh.prefix)
        self.stop = threading.Event()
        self.endpoints: list[str] = []
        """Where the router listens (said in the ready line)."""
        self.interrupted = False
        """Stopped by SIGINT (Ctrl-C) rather than SIGTERM."""
        self._acked: dict[str, int] = {}
        self._published_version = 0  # graph version of the last full PoseUpdate (after --resume: all poses once)
        self._fresh: tuple[int, set[int]] = (0, set())  # (version, keys) of the last new-poses publish
        # When what moved was last published, and when the backend's housekeeping last ran: from the start, not
        # from 0, which made them overdue at once on a machine up for longer than moved_poses_max_delay_s.
        self._moved_at = self._housekept_at = time.monotonic()
        self._frozen_at = -GC_FREEZE_EVERY_UPDATES  # the graph version at the last gc.freeze()
        self._stash: list = []  # samples taken while deciding whether to do the chores
        self._held_since: float | None = None  # when uncommitted measurements began to wait for a keyframe
        self._started = time.time()
        self.backend.on_event = self._publish_event
        self._session = session

    # -- lifecycle ----------------------------------------------------------------------------------------

    def run(self) -> int:
        session = self._session
        try:
            inbound = session.declare_subscriber(self.keys.inbound_all, zenoh.handlers.FifoChannel(CHANNEL))
            queries_state = session.declare_queryable(self.keys.state, zenoh.handlers.FifoChannel(64))
            queries_graph = session.declare_queryable(self.keys.graph, zenoh.handlers.FifoChannel(64))
            alive = session.liveliness().declare_subscriber(
                self.keys.alive_all, zenoh.handlers.FifoChannel(1024), history=True
            )
            # Ready means ready: front-ends that see the token find no worker booting beside their stream.
            self.backend.wait_ready()
            token = session.liveliness().declare_token(self.keys.backend_alive)
            state = self.state()
            where = f"on {', '.join(self.endpoints) or 'no endpoint'}, session {state['run_dir']}"
            print(f"msn-backend ready {where}: {json.dumps(state)}", flush=True)
            try:
                while not self.stop.is_set():
                    busy = self._step(inbound, queries_state, queries_graph, alive)
                    if not busy:
                        time.sleep(POLL_S)
            except Exception as exc:  # noqa: BLE001 - a broken invariant: stop now, a supervisor restarts us
                log.critical("fatal: %s: %s", type(exc).__name__, exc, exc_info=True)
                run_dir = self.backend.run_dir or "RUN_DIR"
                print(
                    f"msn-backend fatal: {type(exc).__name__}: {exc}; the journal is kept, "
                    f"resume with: msn-backend serve --resume --run-dir {run_dir}",
                    file=sys.stderr,
                    flush=True,
                )
                self.backend.abort()
                token.undeclare()
                return EXIT_FATAL
            # Finish what Zenoh has already delivered, then stop intake. Anything later is unacknowledged,
            # so its front-end keeps it in its outbox and sends it to the next backend.
            while self._step(inbound, queries_state, queries_graph, alive, samples_only=True):
                pass
            inbound.undeclare()
            summary = self.backend.close()
            self._publish_poses()  # the final refinement
            self._publish_acks(force=True)
            if self.rerun is not None:
                self.rerun.update(self.backend, self._published_version, force=True)
                print(f"msn-backend rerun: {json.dumps(self.rerun.close())}", flush=True)
                self.rerun = None
            print(f"msn-backend stopped: {json.dumps(summary)}", flush=True)
            token.undeclare()
            return 0
        finally:
            session.close()

    def request_stop(self, signum: int | None = None, _frame=None) -> None:
        self.interrupted = signum == signal.SIGINT
        self.stop.set()

    # -- one round of work --------------------------------------------------------------------------------

    def _step(self, inbound, queries_state, queries_graph, alive, samples_only: bool = False) -> bool:
        samples, self._stash = self._stash, []
        samples += self._drain(inbound, MAX_BATCH - len(samples))
        # A front-end sends a pose as a burst (keyframe, odometry, loops): linger while it keeps coming, so one
        # update takes the whole burst instead of splitting it over two iSAM2 updates.
        deadline = time.monotonic() + MAX_LINGER_S
        while samples and len(samples) < MAX_BATCH and time.monotonic() < deadline:
            time.sleep(LINGER_S)
            more = self._drain(inbound, MAX_BATCH - len(samples))
            if not more:
                break
            samples += more
        for s in samples:
            self._ingest(s)
        if self._commit_due(bool(samples), final=samples_only):
            result = self.backend.commit(housekeeping=False)
            if result is not None:
                self._publish_new(result.new_keys)
            # Acks before the back-substitution and the chores (a snapshot or a re-seed takes seconds at tens of
            # thousands of poses): what the commit made durable is acknowledged now, not after them.
            self._publish_acks()
            if result is not None:
                self._settle(inbound)
        if samples_only:
            self.backend.housekeeping()
        else:
            self._chores(inbound, idle=not samples)
        self._publish_acks()
        if self.rerun is not None:  # throttled: most calls return at once
            self.rerun.update(self.backend, self._published_version)
        busy = bool(samples or self._stash)  # while measurements are held, the loop polls as when idle
        if samples_only:
            return busy
        while (q := queries_state.try_recv()) is not None:
            q.reply(self.keys.state, json.dumps(self.state()), encoding=zenoh.Encoding("application/json"))
            busy = True
        while (q := queries_graph.try_recv()) is not None:
            snap = msgspec.msgpack.encode(self.backend.snapshot())
            q.reply(self.keys.graph, snap, encoding=zenoh.Encoding("application/msgpack;msn.Snapshot/1"))
            busy = True
        while (a := alive.try_recv()) is not None:
            parsed = self.keys.parse(str(a.key_expr))
            robot, source = (parsed[0], parsed[2]) if parsed else ("", str(a.key_expr))
            online = a.kind == zenoh.SampleKind.PUT
            self.backend.emit(
                EventKind.FRONTEND_ONLINE if online else EventKind.FRONTEND_OFFLINE,
                f"front-end {source} of {robot} {'connected' if online else 'disconnected'}",
                robot=robot,
                source=source,
            )
            busy = True
        return busy

    def _commit_due(self, got_samples: bool, final: bool) -> bool:
        """Commit what came, unless it only relates known poses and may wait (``HOLD_S``) for a keyframe."""
        b = self.backend
        if not (got_samples or self._held_since is not None):
            return b.commit_wanted  # idle: loops left to decide or to put in when the input stopped
        if final or b.uncommitted_keyframes or not b.uncommitted:
            self._held_since = None
            return True
        now = time.monotonic()
        if self._held_since is None:
            self._held_since = now
        if now - self._held_since < HOLD_S:
            return False
        self._held_since = None
        return True

    @staticmethod
    def _drain(inbound, limit: int = MAX_BATCH) -> list:
        samples = []
        while len(samples) < limit and (s := inbound.try_recv()) is not None:
            samples.append(s)
        return samples

    def _ingest(self, sample) -> None:
        key = str(sample.key_expr)
        parsed = self.keys.parse(key)
        robot = parsed[0] if parsed else ""
        try:
            if parsed is None or parsed[1] != "in" or parsed[2] not in INBOUND_KINDS:
                raise SchemaError("key", f"not an inbound key expression: {key}")
            raw = sample.payload.to_bytes()
            msg = schema.decode_with_encoding(raw, str(sample.encoding), max_bytes=self.cfg.storage.max_message_bytes)
            if type(msg).__name__ not in INBOUND_KINDS[parsed[2]]:
                raise SchemaError("type", f"{type(msg).__name__} does not belong on {key}", type(msg).__name__)
            if msg.robot != robot:
                raise SchemaError("robot", f"message robot {msg.robot!r} differs from key robot {robot!r}")
        except SchemaError as exc:
            self.backend.refuse_undecodable(f"{key}: {exc}", robot, exc.field)
            return
        except Exception as exc:  # noqa: BLE001 - whatever one sample does, it is refused, not the service
            log.exception("decoding a sample on %s failed", key)
            self.backend.refuse_undecodable(f"{key}: internal error: {type(exc).__name__}: {exc}", robot, "internal")
            return
        with contextlib.suppress(InputRejected, SchemaError):  # the backend has emitted the event with the reason
            self.backend.submit(msg, raw=raw)

    # -- outputs ------------------------------------------------------------------------------------------

    def _put(self, key: str, msg: msgspec.Struct) -> None:
        """Poses, anchors and events are state a consumer cannot rebuild (the mapping node takes a keyframe when
        its first pose arrives), so they block rather than drop when a link is congested, as Zenoh's default
        would; an ack is superseded by the next one, so it may drop."""
        if self._session is not None:
            cc = zenoh.CongestionControl.DROP if isinstance(msg, Ack) else zenoh.CongestionControl.BLOCK
            self._session.put(
                key,
                schema.encode(msg),
                encoding=zenoh.Encoding(schema.encoding_of(type(msg))),
                express=True,
                congestion_control=cc,
            )

    def _publish_event(self, ev: Event) -> None:
        if ev.kind is EventKind.INPUT_REJECTED or ev.kind is EventKind.RECOVERY:
            log.warning("%s: %s", ev.kind.value, ev.message)
        self._put(self.keys.out(ev.robot or "backend", "events"), ev)

    def _publish_new(self, keys: list[int]) -> None:
        """The poses an update added, at once and in a small message: a tracker waits for exactly those. What
        else moved follows in :meth:`_publish_poses`, which need not find out before these go."""
        version = self.backend.graph_version
        self._fresh = (version, set(keys))
        self._publish_keys(version, keys)

    def _settle(self, inbound) -> None:
        """Back-substitute while the front-ends take in their new poses, unless input is already waiting.

        A tracker's next pose then finds a relinearization step that does not also do the back-substitution of
        ten updates, and a moved-poses publish finds it done: on sphere2500, in-process, the update p99 falls
        from 31 to 22 ms for 2 ms of back-substitution after each update. Under a backlog the relinearization
        steps do it, once for many updates."""
        if (s := inbound.try_recv()) is not None:
            self._stash.append(s)
            return
        self.backend.settle()

    def _chores(self, inbound, idle: bool) -> None:
        """Housekeeping (snapshots, refinement results and triggers) and publishing what else moved (loop
        closures, applied refinements), after the new poses are out.

        They wait while input keeps coming (it is served first), up to ``zenoh.moved_poses_max_delay_s``; an
        overdue one then runs, one per step, so that no message waits behind both."""
        housekeeping = self.backend.housekeeping_due()
        moved = self.backend.graph_version != self._published_version
        if not (housekeeping or moved):
            return
        now = time.monotonic()
        cap = self.cfg.zenoh.moved_poses_max_delay_s
        overdue = [
            (since, chore)
            for since, chore, due in (
                (self._housekept_at, self._housekeeping, housekeeping),
                (self._moved_at, self._publish_poses, moved),
            )
            if due and now - since >= cap
        ]
        if not idle and overdue:
            min(overdue, key=lambda o: o[0])[1]()
            return
        if not idle and not self._input_pauses(inbound):
            return
        if housekeeping:
            self._housekeeping()
        self._publish_poses()

    def _housekeeping(self) -> None:
        self._housekept_at = time.monotonic()
        self.backend.housekeeping()
        self._freeze_garbage_collection()

    def _freeze_garbage_collection(self) -> None:
        """See :data:`GC_FREEZE_EVERY_UPDATES`; counted in graph versions (an update or a re-seed each), and a
        resumed session's replay counts as its first ones."""
        version = self.backend.graph_version
        if version - self._frozen_at >= GC_FREEZE_EVERY_UPDATES:
            self._frozen_at = version
            gc.freeze()

    def _input_pauses(self, inbound) -> bool:
        """Whether no input arrives within ``CHORES_LINGER_S`` (what does arrive is kept for the next step)."""
        deadline = time.monotonic() + CHORES_LINGER_S
        while (s := inbound.try_recv()) is None:
            if time.monotonic() >= deadline:
                return True
            time.sleep(CHORES_POLL_S)
        self._stash.append(s)
        return False

    def _publish_poses(self) -> None:
        """Everything that changed since the last call, except the poses :meth:`_publish_new` has just sent at
        this very graph version."""
        if self.backend.graph_version == self._published_version:
            return
        self._published_version = self.backend.graph_version
        self._moved_at = time.monotonic()
        changes = self.backend.moved()
        fresh_version, fresh = self._fresh
        if fresh_version != changes.version:  # a later version (an applied refinement) may have moved them
            fresh = set()
        keys = changes.moved + [k for k in changes.new if k not in fresh]
        self._publish_keys(changes.version, keys)

    def _publish_keys(self, version: int, keys: list[int]) -> None:
        for out in self.backend.estimates(version, keys):
            self._put(self.keys.out(out.robot, out.kind), out.msg)

    def _publish_acks(self, force: bool = False) -> None:
        # A source that re-sends what is acknowledged already (a restarted front-end, the same stream run
        # again) lost the acks it had: it gets them again.
        again = self.backend.take_duplicate_sources()
        for source, robot, seq in self.backend.ack_points():
            if seq >= 0 and (force or source in again or seq > self._acked.get(source, -1)):
                self._acked[source] = seq
                self._put(self.keys.out(robot, "ack"), Ack(source=source, seq=seq))

    def state(self) -> dict:
        s = self.backend.summary(error_max_age_s=STATE_ERROR_MAX_AGE_S)
        s.update(
            uptime_s=time.time() - self._started,
            acked=dict(self._acked),
            run_dir=str(self.backend.run_dir) if self.backend.run_dir else None,
        )
        return s


STATE_ERROR_MAX_AGE_S = 5.0
"""A state query's graph error may be this old: computing it is a back-substitution over every pose."""


class BridgeProcess:
    """The ROS 2 bridge (``msn-backend ros2-bridge``) as a child process of ``serve --ros2``; like the mapping
    node, it stops by itself when ``serve`` is gone."""

    def __init__(self, config: Path, endpoint: str, prefix: str):
        cmd = [sys.executable, "-m", "msn_backend.cli", "ros2-bridge", "--connect", endpoint, "--config", str(config)]
        cmd += ["--prefix", prefix, "--parent-pid", str(os.getpid())]
        self.proc = subprocess.Popen(cmd)

    def stop(self) -> None:
        _stop_child(self.proc)


def _stop_child(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


class MappingProcess:
    """The mapping node as a child process of ``serve``, connected as a Zenoh client to the graph node's router.

    It watches its parent's PID and stops by itself if ``serve`` dies without stopping it (SIGKILL)."""

    def __init__(self, run_dir: Path, endpoint: str):
        cmd = [sys.executable, "-m", "msn_backend.cli", "map", "--connect", endpoint]
        cmd += ["--config", str(run_dir / CONFIG), "--run-dir", str(run_dir), "--parent-pid", str(os.getpid())]
        self.proc = subprocess.Popen(cmd)

    def stop(self) -> None:
        _stop_child(self.proc)


def pick_ports(endpoints: list[str]) -> list[str]:
    """``tcp/127.0.0.1:0`` (any port) becomes a free port now, so that the mapping node, the bridge and the
    printed endpoint all know where the router listens."""
    from msn_backend.launch import free_port

    out = []
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if proto in ("tcp", "tls") and port == "0":
            ep = f"{proto}/{host}:{free_port(host.strip('[]'))}"
        out.append(ep)
    return out


def mapping_endpoint(listen: list[str], connect: list[str]) -> str:
    """Where a local client reaches the backend's router: its first listen endpoint (on loopback)."""
    for ep in listen or connect:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if proto in ("tcp", "tls") and port and port != "0":
            return f"{proto}/{'127.0.0.1' if host in ('0.0.0.0', '[::]') else host}:{port}"
    raise ValueError(f"no TCP or TLS endpoint with a fixed port to start the mapping node on (listen {listen})")


def _router_config(cfg: Config, listen: list[str] | None, zenoh_file, secure) -> tuple[zenoh.Config, list[str]]:
    """The router's Zenoh config and the endpoints it listens on. Secure: TLS only, from the enrolment
    (``msn_backend.security``); a tcp/ endpoint of the config becomes the tls/ one on the same address."""
    if secure is None:
        log.warning(
            "insecure mode: any client that reaches %s may write and read every robot's data "
            "(msn-backend secure init makes a secure setup)",
            ", ".join(listen or cfg.zenoh.listen),
        )
        return zenoh_config(cfg.zenoh, listen=listen, config_file=zenoh_file), list(listen or cfg.zenoh.listen)
    if zenoh_file is not None:
        raise ValueError("--secure makes the whole Zenoh config; leave out --zenoh-config")
    from msn_backend import security

    endpoints = list(listen or [ep.replace("tcp/", "tls/", 1) for ep in cfg.zenoh.listen])
    return zenoh.Config.from_json5(json.dumps(security.server_config(secure, endpoints, cfg.zenoh.prefix))), endpoints


def serve(
    cfg: Config,
    run_dir: str | Path,
    *,
    resume: bool = False,
    listen: list[str] | None = None,
    zenoh_file: str | Path | None = None,
    mapping: bool = True,
    rerun: str | None = None,
    secure: str | Path | None = None,
    ros2: str | None = None,
) -> int:
    """``rerun``: a ``.rrd`` path or a loopback viewer address to stream the graph to (see ``rerun_live``).
    ``secure``: a directory of ``msn-backend secure init``: TLS only, enrolled clients only. ``ros2``: start the
    ROS 2 bridge with the ``ros2`` section of this preset ('': the session's own config)."""
    if ros2 is not None and secure is not None:
        raise ValueError("--ros2 with --secure is not supported yet: the bridge has no enrolled identity")
    if ros2 is not None:  # a preset the bridge cannot run fails before anything opens
        from frontends.ros2_inputs import check_input

        for n, inp in enumerate((load_config(ros2) if ros2 else cfg).ros2.inputs):
            check_input(inp, f"{ros2 or 'the config'}: ros2.inputs[{n}]")
    if rerun is not None:  # imported only here: rerun costs half a second to import
        from msn_backend.viz.rerun_live import LiveRecording, parse_destination

        parse_destination(rerun)  # a bad destination fails before anything opens
    # zenoh_config: multicast and gossip scouting off, loopback endpoints from the config (or the given file).
    # The session opens first, so a busy port leaves no half-made run directory behind.
    # Where the mapping node will connect, checked before anything opens (an ephemeral port cannot be reached).
    listen = pick_ports(listen) if listen else None
    zc, endpoints = _router_config(cfg, listen, zenoh_file, secure)
    endpoint = mapping_endpoint(endpoints, cfg.zenoh.connect) if mapping or ros2 is not None else None
    if secure is not None and endpoint is not None:
        from msn_backend.wire import use_identity

        use_identity(secure, "mapping")  # the mapping node (a child) joins with its own identity
    try:
        session = zenoh.open(zc)
    except zenoh.ZError as exc:
        raise RuntimeError(f"cannot open the Zenoh session on {', '.join(endpoints)}: {first_line(exc)}") from None
    mode = "TLS, enrolled clients only" if secure is not None else "insecure"
    print(f"msn-backend listening on {', '.join(endpoints) or 'no endpoint'} ({mode})", flush=True)
    try:
        if resume:
            from msn_backend.cliapp import ProgressLine

            with ProgressLine("resuming: journal entries replayed") as progress:
                backend = Backend.resume(run_dir, cfg, progress=progress)
        else:
            backend = Backend.create(cfg, run_dir)
    except BaseException:
        session.close()
        raise
    try:
        live = LiveRecording.open(rerun, backend.run_dir) if rerun else None
    except BaseException:
        session.close()
        backend.close()
        raise
    node = GraphNode(cfg, backend, session, rerun=live)
    node.endpoints = endpoints
    signal.signal(signal.SIGINT, node.request_stop)
    signal.signal(signal.SIGTERM, node.request_stop)
    children: list[MappingProcess | BridgeProcess] = []
    if mapping and endpoint is not None and backend.run_dir is not None:
        children.append(MappingProcess(backend.run_dir, endpoint))
    if ros2 is not None and endpoint is not None:
        preset = Path(ros2) if ros2 else (backend.run_dir / CONFIG if backend.run_dir else None)
        if preset is None:
            raise ValueError("--ros2 without a preset needs a run directory")
        children.append(BridgeProcess(preset, endpoint, cfg.zenoh.prefix))
    try:
        rc = node.run()
        # Ctrl-C, after the same complete shutdown as SIGTERM: 130 as every command; a supervisor's SIGTERM: 0.
        return 130 if rc == 0 and node.interrupted else rc
    finally:
        if node.rerun is not None:  # run() failed before closing it
            node.rerun.close()
        for child in reversed(children):
            child.stop()
