"""Live Rerun streaming of the graph node (``msn-backend serve --rerun DEST``): to a ``.rrd`` file or a viewer.

The same entity paths, colours and blueprint as the offline recording (:mod:`msn_backend.viz.rerun_recording`),
so a live stream and ``inspect --rrd`` look the same. The graph node calls :meth:`LiveRecording.update` from its
main loop after publishing poses, never from a Zenoh callback; the update is throttled (at most every
``min_interval_s``, and never more than :data:`MAX_DUTY` of the loop's time however large the graph grows), and
each one logs the current estimate: per robot the trajectory and keyframes, the graph's edges by kind, refused
loops in red, submap anchors (and bounds where the run directory has them), and scalars on the ``graph_version``
and ``wall_time`` timelines.

A viewer address must be on loopback; nothing is spawned. When no viewer listens there, streaming is off with a
warning and the service runs on (Rerun's own gRPC client would otherwise wait seconds for a connection).
"""

from __future__ import annotations

import logging
import socket
import time
from pathlib import Path
from types import SimpleNamespace
from urllib.parse import urlsplit

import numpy as np
import rerun as rr

from factors.builders import pose_rows
from factors.keys import SUBMAP_CHR
from factors.records import FactorKind
from msn_backend.viz.rerun_recording import APPLICATION_ID, COLOURS, _submap_boxes, blueprint

log = logging.getLogger(__name__)

DEFAULT_MIN_INTERVAL_S = 0.2
"""At most 5 logs a second."""
MAX_DUTY = 0.05
"""The interval grows with the measured cost of a log, so logging takes at most this share of the loop's time."""
LOOPBACK = {"127.0.0.1", "localhost", "::1"}
VERSION_TIMELINE = "graph_version"
WALL_TIMELINE = "wall_time"
GRPC_SCHEMES = ("rerun+http", "rerun", "rerun+https")
KIND_CODES = {kind: i for i, kind in enumerate(FactorKind)}


def parse_destination(dest: str) -> tuple[str, str]:
    """``("file", path)`` for a path ending in ``.rrd``, ``("grpc", url)`` for a viewer on loopback.

    Rerun 0.41 speaks gRPC only (``rerun+http://HOST:PORT/proxy``); ``tcp://HOST:PORT`` is taken as shorthand
    for that URL (the old TCP protocol is gone from the SDK)."""
    dest = dest.strip()
    if dest.endswith(".rrd") and "://" not in dest:
        return "file", dest
    parts = urlsplit(dest)
    if parts.scheme == "tcp":
        parts = urlsplit(f"rerun+http://{parts.netloc}/proxy")
        log.info("--rerun %s: rerun-sdk 0.41 connects over gRPC, using %s", dest, parts.geturl())
    if parts.scheme not in GRPC_SCHEMES:
        raise ValueError(
            f"--rerun {dest!r}: expected a file path ending in .rrd or a viewer address on loopback such as "
            "rerun+http://127.0.0.1:9876/proxy (or tcp://127.0.0.1:9876)"
        )
    if parts.hostname not in LOOPBACK:
        raise ValueError(f"--rerun {dest!r}: the viewer must be on loopback (127.0.0.1, localhost, ::1)")
    if parts.port is None:
        raise ValueError(f"--rerun {dest!r}: give the viewer's port, e.g. rerun+http://127.0.0.1:9876/proxy")
    return "grpc", parts._replace(path="/proxy").geturl()


def viewer_listening(url: str, timeout_s: float = 0.5) -> bool:
    parts = urlsplit(url)
    try:
        with socket.create_connection((parts.hostname, parts.port), timeout=timeout_s):
            return True
    except OSError:
        return False


class LiveRecording:
    """One recording stream of the running graph node; only the graph node's main thread touches it."""

    def __init__(self, rec: rr.RecordingStream, target: str, min_interval_s: float = DEFAULT_MIN_INTERVAL_S):
        self.rec, self.target, self.min_interval_s = rec, target, min_interval_s
        self.interval_s = min_interval_s
        self.costs_s: list[float] = []
        """Wall time of every log, for the summary at close."""
        self._logged_version = -1
        self._last = -np.inf
        self._latencies_seen = 0
        self._off = False
        self._kf_sig: tuple | None = None
        self._kf: dict[str, np.ndarray] = {}  # robot -> keys of its keyframes by stamp
        self._rec_sig: tuple | None = None
        self._edges: tuple[np.ndarray, np.ndarray, np.ndarray] = (np.zeros(0, int),) + (np.zeros(0, np.uint64),) * 2
        self._run_dir: Path | None = None

    @classmethod
    def open(
        cls, dest: str, run_dir: Path | None = None, min_interval_s: float = DEFAULT_MIN_INTERVAL_S
    ) -> LiveRecording | None:
        """The recording, or None (with a warning) when no viewer listens at ``dest``."""
        kind, target = parse_destination(dest)
        name = run_dir.name if run_dir is not None else "memory"
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"msn-live-{name}-{time.time_ns()}")
        if kind == "file":
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            rec.save(target, default_blueprint=blueprint())
        else:
            if not viewer_listening(target):
                log.warning(
                    "--rerun %s: no Rerun viewer listens there; live streaming is off, the backend runs on "
                    "(start `rerun` first, or give a .rrd file)",
                    target,
                )
                return None
            rec.connect_grpc(target, default_blueprint=blueprint())
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("metrics/error", rr.SeriesLines(colors=[(230, 120, 40)], names=["graph error"]), static=True)
        rec.log("metrics/factors", rr.SeriesLines(colors=[(120, 120, 120)], names=["factors"]), static=True)
        rec.log("metrics/update_ms", rr.SeriesLines(colors=[(70, 120, 255)], names=["iSAM2 update (ms)"]),
                static=True)  # fmt: skip
        rec.log("metrics/rerun_log_ms", rr.SeriesLines(colors=[(90, 90, 90)], names=["rerun log (ms)"]), static=True)
        live = cls(rec, target, min_interval_s)
        live._run_dir = run_dir
        return live

    # -- the graph node's main loop ---------------------------------------------------------------------

    def update(self, backend, version: int, force: bool = False) -> bool:
        """Log the graph at ``version`` when it is new and the throttle allows (always with ``force``)."""
        if self._off or version <= 0 or version == self._logged_version:  # 0: nothing committed yet
            return False
        if not force and time.monotonic() - self._last < self.interval_s:
            return False
        t0 = time.perf_counter()
        try:
            self._log(backend, version)
        except Exception as exc:  # a visualization problem must never stop the graph node
            log.warning("rerun live streaming to %s stopped: %s", self.target, exc)
            self._off = True
            return False
        cost = time.perf_counter() - t0
        self.costs_s.append(cost)
        self._logged_version = version
        self._last = time.monotonic()
        self.interval_s = max(self.min_interval_s, cost / MAX_DUTY)
        return True

    def close(self) -> dict:
        """Flush and close; returns the cost summary (also for the ``msn-backend rerun`` line)."""
        costs = np.asarray(self.costs_s) * 1e3
        summary = {
            "target": self.target,
            "logs": int(costs.size),
            "graph_version": self._logged_version,
            "p50_log_ms": float(np.percentile(costs, 50)) if costs.size else 0.0,
            "max_log_ms": float(costs.max()) if costs.size else 0.0,
            "total_log_s": float(costs.sum() / 1e3),
        }
        try:
            self.rec.flush(timeout_sec=5.0)
        except Exception as exc:
            log.warning("rerun: not everything reached %s: %s", self.target, exc)
        self.rec.disconnect()
        return summary

    # -- what one log holds -----------------------------------------------------------------------------

    def _log(self, backend, version: int) -> None:
        rec, core = self.rec, backend.core
        estimate = core.estimate()
        key_list, rows = pose_rows(estimate)
        keys = np.asarray(key_list, dtype=np.uint64)
        if not len(keys):
            return
        rec.set_time(VERSION_TIMELINE, sequence=version)
        rec.set_time(WALL_TIMELINE, timestamp=time.time())

        def positions(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            idx = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
            return rows[idx, :3], keys[idx] == k

        for robot, kf_keys in self._keyframes(backend).items():
            pts, ok = positions(kf_keys)
            pts = pts[ok]
            if len(pts):
                rec.log(
                    f"world/trajectory/{robot}", rr.LineStrips3D([pts], colors=[COLOURS["trajectory"]], radii=[0.02])
                )
                rec.log(f"world/keyframes/{robot}", rr.Points3D(pts, radii=[0.04]))

        records = core.records
        kind_codes, k0, k1 = self._between(records)
        p0, ok0 = positions(k0)
        p1, ok1 = positions(k1)
        for kind, code in KIND_CODES.items():
            mine = (kind_codes == code) & ok0 & ok1
            if mine.any() or kind is FactorKind.LOOP:  # an empty loop edge set clears loops the graph dropped
                name = "loops/accepted" if kind is FactorKind.LOOP else kind.value
                segs = np.stack([p0[mine], p1[mine]], axis=1)
                rec.log(f"world/edges/{name}", rr.LineStrips3D(segs, colors=[COLOURS[kind.value]]))

        rejected = [lp for lp in backend.loops.loops if lp.status.value == "rejected"]
        if rejected:
            a, ok_a = positions(np.array([lp.key_from for lp in rejected], dtype=np.uint64))
            b, ok_b = positions(np.array([lp.key_to for lp in rejected], dtype=np.uint64))
            ok = ok_a & ok_b
            labels = [f"loop {lp.loop_id}: {lp.layer.value}" for lp, o in zip(rejected, ok, strict=True) if o]
            segs = np.stack([a[ok], b[ok]], axis=1)
            rec.log("world/edges/loops/rejected", rr.LineStrips3D(segs, colors=[COLOURS["rejected"]], labels=labels))

        kinds, _, _ = backend.keys.split(keys)
        is_anchor = kinds == ord(SUBMAP_CHR)
        if is_anchor.any():
            rec.log("world/submaps/anchors", rr.Points3D(rows[is_anchor, :3], colors=[COLOURS["submap"]], radii=[0.08]))
            self._log_bounds(keys, rows)

        error = float(core.measured_error(estimate)) if records else 0.0
        new = backend.latency.count - self._latencies_seen
        latencies = list(backend.latency.recent)[-new:] if new > 0 else []
        self._latencies_seen = backend.latency.count
        rec.log("metrics/error", rr.Scalars(error))
        rec.log("metrics/factors", rr.Scalars(float(len(records))))
        if latencies:
            rec.log("metrics/update_ms", rr.Scalars(1e3 * max(latencies)))
        if self.costs_s:
            rec.log("metrics/rerun_log_ms", rr.Scalars(1e3 * self.costs_s[-1]))
        decided = [lp.status.value for lp in backend.loops.loops]
        rec.log(
            "report",
            rr.TextDocument(
                f"# live: {self._run_dir or 'backend'}\n\ngraph version {version}: {len(keys)} keys, "
                f"{len(records)} factors, error {error:.6g}\n\nloop decisions: {decided.count('accepted')} accepted, "
                f"{decided.count('rejected')} rejected, {decided.count('pending')} pending\n",
                media_type=rr.MediaType.MARKDOWN,
            ),
        )

    def _keyframes(self, backend) -> dict[str, np.ndarray]:
        """Per robot, its keyframes' keys ordered by stamp (the offline trajectory's order), cached."""
        kfs = backend.keyframes
        sig = (len(kfs), next(reversed(kfs), None))
        if sig != self._kf_sig:
            by_robot: dict[str, list] = {}
            for kf in sorted(kfs.values(), key=lambda k: (k.robot, k.stamp_ns, k.id)):
                by_robot.setdefault(kf.robot, []).append(kf.key)
            self._kf = {r: np.asarray(k, dtype=np.uint64) for r, k in by_robot.items()}
            self._kf_sig = sig
        return self._kf

    def _between(self, records) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(kind codes, from keys, to keys) of the between records; rebuilt only when the records changed (ids
        are unique, new ones come last, so count and last id tell)."""
        sig = (len(records), records[-1].id if records else None)
        if sig != self._rec_sig:
            between = [r for r in records if r.is_between]
            self._edges = (
                np.array([KIND_CODES[r.kind] for r in between], dtype=int),
                np.array([r.keys[0] for r in between], dtype=np.uint64),
                np.array([r.keys[1] for r in between], dtype=np.uint64),
            )
            self._rec_sig = sig
        return self._edges

    def _log_bounds(self, keys: np.ndarray, rows: np.ndarray) -> None:
        """Offloaded submaps' bounds, as the offline recording draws them (``submaps/<id>/meta.json``)."""
        if self._run_dir is None or not (self._run_dir / "submaps").is_dir():
            return
        row_of = dict(zip(keys.tolist(), range(len(keys)), strict=True))
        view = SimpleNamespace(run_dir=self._run_dir, pose_row=lambda k: rows[row_of[k]] if k in row_of else None)
        try:  # the mapping node may be writing one right now: skip this round
            centres, halves, quats, labels = _submap_boxes(view)
        except (OSError, ValueError, KeyError):
            return
        if len(centres):
            self.rec.log("world/submaps/bounds", rr.Boxes3D(centers=centres, half_sizes=halves, quaternions=quats,
                                                            labels=labels, colors=[COLOURS["submap"]]))  # fmt: skip
