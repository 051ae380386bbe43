"""Client library every front-end uses to talk to a backend over Zenoh.

```python
with BackendClient(["tcp/127.0.0.1:7447"], robot="r1", source="tracker") as client:
    client.send(client.stamp(Keyframe, id=0, T_world_cam=pose))
    client.send(client.stamp(RelativePose, kind="odometry", from_id=0, to_id=1, T_from_to=T, covariance=cov))
    client.wait_acked(timeout=10)
```

Every message gets ``source``, a ``seq`` (0, 1, 2, ...) and a stamp, and stays in the outbox until the
backend's ``Ack`` covers it. When the backend's liveliness token reappears (a restart), or when a message has
waited too long, the outbox is sent again; the backend de-duplicates on ``(source, seq)``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

import msgspec
import zenoh

from msn_backend import schema
from msn_backend.schema import Ack, Event, EventKind, PoseUpdate
from msn_backend.wire import Keys, inbound_kind, open_client

log = logging.getLogger(__name__)
MAX_REFUSALS_LOGGED = 20


class BackendClient:
    def __init__(
        self,
        connect: list[str],
        robot: str,
        source: str | None = None,
        *,
        prefix: str = "msn",
        resend_after_s: float = 5.0,
        on_pose_update: Callable[[PoseUpdate], None] | None = None,
        on_event: Callable[[Event], None] | None = None,
        first_seq: int = 0,
        connect_wait_s: float | None = None,
        on_ack: Callable[[int], None] | None = None,
        identity=None,
    ):
        """``connect_wait_s``: how long to wait for a reachable backend at start (None: as long as it takes);
        ``on_ack``: called with each new acknowledged seq (on Zenoh's thread: keep it short); ``identity``: a
        :class:`msn_backend.security.Identity` to connect as (default: the environment's, else insecure)."""
        self.on_ack = on_ack
        self.robot = robot
        self.source = source or f"{robot}-frontend"
        self.keys = Keys(prefix)
        self.resend_after_s = resend_after_s
        self.on_pose_update = on_pose_update
        self.on_event = on_event
        self._seq = first_seq
        self._lock = threading.Lock()
        self._outbox: OrderedDict[int, tuple[str, bytes, str, float]] = OrderedDict()
        self._acked = first_seq - 1
        self._last_ack_at = -float("inf")
        self._acked_cv = threading.Condition(self._lock)
        self.backend_online = threading.Event()
        self.resends = 0
        self.refused: list[Event] = []
        """The backend's refusals of this client's messages, with their reasons (also logged as warnings)."""
        # client_config: client mode, multicast and gossip scouting off, only the given (loopback) endpoints.
        self._session = open_client(connect, connect_wait_s, identity)
        self._token = self._session.liveliness().declare_token(self.keys.alive(robot, self.source))
        self._subs = [
            self._session.declare_subscriber(self.keys.out(robot, "ack"), self._on_ack),
            self._session.declare_subscriber(self.keys.out(robot, "poses"), self._on_poses),
            self._session.declare_subscriber(self.keys.out(robot, "events"), self._on_event),
            self._session.liveliness().declare_subscriber(self.keys.backend_alive, self._on_backend, history=True),
        ]
        self._stop = threading.Event()
        self._timer = threading.Thread(target=self._resend_loop, name="msn-client-resend", daemon=True)
        self._timer.start()

    # -- sending ------------------------------------------------------------------------------------------

    def stamp(self, cls: type, **fields):
        """A message of ``cls`` with this client's robot, source, next seq and the current time."""
        with self._lock:
            seq = self._seq
            self._seq += 1
        fields.setdefault("robot", self.robot)
        fields.setdefault("stamp_ns", time.time_ns())
        return cls(source=self.source, seq=seq, **fields)

    def send(self, msg: msgspec.Struct) -> None:
        """Validate, keep in the outbox, publish. Raises SchemaError on a message the backend would refuse."""
        schema.validate(msg)
        if msg.source != self.source:
            raise ValueError(f"message source {msg.source!r} is not this client's {self.source!r}")
        with self._lock:
            self._seq = max(self._seq, msg.seq + 1)
        self._enqueue(msg)

    def _enqueue(self, msg: msgspec.Struct) -> None:
        """Into the outbox and onto the wire (``msg`` validated already)."""
        key = self.keys.inbound(msg.robot, inbound_kind(msg))
        entry = (key, schema.encode(msg), schema.encoding_of(type(msg)), time.monotonic())
        with self._lock:
            self._outbox[msg.seq] = entry
        self._publish(entry)

    def send_next(self, msg: msgspec.Struct) -> msgspec.Struct:
        """Send ``msg`` as this client's next seq, whatever seq it carries. Validated before a seq is taken, so a
        message the backend would refuse leaves no gap in the acknowledged sequence (the bridge's converters)."""
        schema.validate(msg)
        with self._lock:
            msg = msgspec.structs.replace(msg, source=self.source, seq=self._seq)
            self._seq += 1
        self._enqueue(msg)
        return msg

    def _publish(self, entry: tuple[str, bytes, str, float]) -> None:
        key, data, encoding, _ = entry
        # BLOCK: never drop a measurement under congestion; express: do not wait to fill a batch.
        self._session.put(
            key,
            data,
            encoding=zenoh.Encoding(encoding),
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )

    def resend(self) -> int:
        """Publish everything still unacknowledged; returns how many."""
        with self._lock:
            pending = list(self._outbox.items())
            now = time.monotonic()
            for seq, (k, d, e, _) in pending:
                self._outbox[seq] = (k, d, e, now)
        try:
            for _, entry in pending:
                self._publish(entry)
        except zenoh.ZError:
            if self._stop.is_set():  # closing: what is left stays unacknowledged, as it would have anyway
                return 0
            raise
        self.resends += len(pending)
        return len(pending)

    # -- acknowledgements ---------------------------------------------------------------------------------

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._outbox)

    @property
    def acked(self) -> int:
        return self._acked

    def wait_acked(self, timeout: float | None = None, seq: int | None = None, stalled: bool = False) -> bool:
        """Block until the backend acknowledged everything sent (or up to ``seq``). ``stalled``: ``timeout``
        counts from the last new ack, so a busy backend that is still getting through the stream is waited for,
        and only one that stopped acknowledging is given up on."""
        target = (self._seq - 1) if seq is None else seq
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._acked_cv:
            last = self._acked
            while self._acked < target:
                if stalled and timeout is not None and self._acked > last:
                    last, deadline = self._acked, time.monotonic() + timeout
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._acked_cv.wait(timeout=0.5 if left is None else min(left, 0.5))
        return True

    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = schema.decode(sample.payload.to_bytes(), Ack)
        except schema.SchemaError:
            return
        if ack.source != self.source:
            return
        with self._acked_cv:
            if ack.seq > self._acked:
                self._acked = ack.seq
                self._last_ack_at = time.monotonic()
                for seq in [s for s in self._outbox if s <= ack.seq]:
                    del self._outbox[seq]
                self._acked_cv.notify_all()
        if self.on_ack is not None:
            self.on_ack(ack.seq)

    def _on_poses(self, sample: zenoh.Sample) -> None:
        if self.on_pose_update is not None:
            self.on_pose_update(schema.decode(sample.payload.to_bytes(), PoseUpdate))

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = schema.decode(sample.payload.to_bytes(), Event)
        except schema.SchemaError:
            return
        if ev.kind is EventKind.INPUT_REJECTED and ev.source == self.source:
            self.refused.append(ev)
            if len(self.refused) <= MAX_REFUSALS_LOGGED:
                log.warning("refused by the backend: %s", ev.message)
            elif len(self.refused) == MAX_REFUSALS_LOGGED + 1:
                log.warning("more refusals follow; not logging them one by one")
        if self.on_event is not None:
            self.on_event(ev)

    def _on_backend(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            was_online = self.backend_online.is_set()
            self.backend_online.set()
            if not was_online or self.pending:
                threading.Thread(target=self.resend, daemon=True).start()  # not on Zenoh's callback thread
        else:
            self.backend_online.clear()

    def _resend_loop(self) -> None:
        """Send the outbox again when acks have stalled for ``resend_after_s`` with messages waiting: something
        was lost (a message that never arrived holds the ack point). While acks advance, the backend is only
        behind, and sending everything again would put the whole outbox on top of its backlog."""
        while not self._stop.wait(min(1.0, self.resend_after_s)):
            if not self.backend_online.is_set():
                continue
            now = time.monotonic()
            with self._lock:
                oldest = next(iter(self._outbox.values()), None)
                stale = oldest is not None and now - oldest[3] > self.resend_after_s
                stalled = now - self._last_ack_at > self.resend_after_s
            if stale and stalled:
                self.resend()

    # -- lifecycle ----------------------------------------------------------------------------------------

    def wait_backend(self, timeout: float = 10.0) -> bool:
        return self.backend_online.wait(timeout)

    def close(self) -> None:
        self._stop.set()
        self._timer.join(timeout=2)
        for s in self._subs:
            s.undeclare()
        self._token.undeclare()
        self._session.close()

    def __enter__(self) -> BackendClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
