"""The graph node's logic without transport: validate -> journal -> records -> iSAM2 -> refinement.

The Zenoh service (``msn-backend serve``) and the in-process benchmark drive the same :class:`Backend`:
``submit`` each message, ``commit`` once per batch. Everything that changes the graph is journaled in the
order it happened (messages, commit points, applied refinements), so replaying a journal rebuilds the same
graph, bit for bit.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import time
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np

from factors.builders import (
    between_record,
    compose_rows,
    msg_from_pose3,
    pose3_from_msg,
    pose_rows,
)
from factors.keys import POSE_CHR, SUBMAP_CHR, KeyScheme
from factors.records import FactorKind, FactorRecord, Origin, RobustKernelKind
from msn_backend import schema
from msn_backend.config import Config, Initialization
from msn_backend.errors import InputRejected
from msn_backend.graph.core import Changes, GraphCore, GraphCoreError, UpdateResult
from msn_backend.graph.latency import LatencySketch
from msn_backend.graph.refine import (
    RefinementWorker,
    Starts,
    arrays_to_values,
    refine_checked,
    refine_graph,
    reply_from_outcome,
)
from msn_backend.loops import consistency
from msn_backend.loops.closer import Loop, LoopCloser, LoopLayer, LoopStatus
from msn_backend.node import outputs
from msn_backend.node.assembler import Assembler, KeyframeMissing, KeyframeState, Plan
from msn_backend.node.intake import Seen, SeqLedger
from msn_backend.node.refinement import RefinementSchedule
from msn_backend.schema import (
    Event,
    EventKind,
    Keyframe,
    LoopCandidate,
    PosePrior,
    RelativeKind,
    RelativePose,
    SchemaError,
)
from msn_backend.storage.journal import (
    CommitEntry,
    Entry,
    Journal,
    JournalContents,
    MessageEntry,
    RefinementEntry,
    RefusalEntry,
    RekernelEntry,
)
from msn_backend.storage.recorder import SessionRecorder
from msn_backend.storage.session import KeyframeInfo, LoopAudit, SessionDir, Snapshot

log = logging.getLogger(__name__)


KERNEL_TOLERANCE = 0.1
"""An accepted loop's kernel parameter this far (relative) from today's noise scale's gets a new record at close."""
UNKNOWN_KEYFRAME_WAIT_S = 30.0
"""How long a message that refers to a keyframe the graph lacks is refused unacknowledged (re-sent by its
front-end) before it is refused for good."""


class SubmitStatus(enum.Enum):
    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"


@dataclass
class Stats:
    updates: int = 0
    messages: int = 0
    duplicates: int = 0
    rejected: int = 0
    refinements_started: int = 0
    refinements_applied: int = 0
    loops_since_refinement: int = 0
    """Loop decisions since the last refinement started (what triggers the next one and its check)."""
    retractions: int = 0
    """Accepted loops a consistency check took out."""
    reinstatements: int = 0
    """Refused loops it put in."""
    confirmations: int = 0
    """Held (or waiting) loops it put in."""
    quarantined: int = 0
    """Records left out because the graph could not take them even after damping."""
    chores: dict[str, list[float]] = field(default_factory=dict)
    """Work of the graph node beside its updates, by name: [count, total s, max s]. It blocks intake as an update
    does, so it is where a latency the updates do not explain comes from."""

    @contextlib.contextmanager
    def chore(self, name: str):
        """Time the block as one run of chore ``name``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            seconds = time.perf_counter() - t0
            c = self.chores.setdefault(name, [0, 0.0, 0.0])
            c[0], c[1], c[2] = c[0] + 1, c[1] + seconds, max(c[2], seconds)


def _audit(lp: Loop) -> LoopAudit:
    return LoopAudit(
        loop_id=lp.loop_id,
        source=lp.source.value,
        robot_from=lp.robot_from,
        id_from=lp.id_from,
        robot_to=lp.robot_to,
        id_to=lp.id_to,
        status=lp.status.value,
        layer=lp.layer.value,
        reason=lp.reason,
        numbers={k: float(v) for k, v in lp.numbers.items()},
        T_from_to=lp.sent[0] if lp.sent is not None else None,
        covariance=lp.sent[1] if lp.sent is not None else None,
        record_id=lp.record_id,
    )


class Backend:
    """One session of the graph node. Use :meth:`create` or :meth:`resume`; call :meth:`close` at the end."""

    def __init__(
        self,
        cfg: Config,
        session: SessionDir | None,
        journal: Journal | None,
        *,
        workers: bool = True,
        recorder: SessionRecorder | None = None,
    ):
        """``recorder``: the session's, as :meth:`create` and :meth:`resume` open it (else one of ``session`` and
        ``journal``)."""
        self.cfg = cfg
        self.recorder = recorder if recorder is not None else SessionRecorder(session, journal)
        self.recorder.on_storage = lambda message: self.emit(EventKind.STORAGE, message)
        self.core = GraphCore(cfg.graph)
        # Only a session that runs consistency checks can hold loops for them.
        self.loops = LoopCloser(cfg.loops, hold_groups=cfg.loops.consistency and cfg.refinement.enabled)
        self.assembler = Assembler(
            cfg.graph,
            cfg.submaps,
            trust_frontend_loops=cfg.loops.trust_frontend_loops,
            check_descriptor=self.loops.index.check,
        )
        self.final_attempts: dict[str, str] = {}
        """Each start of the final refinement: its error, or why it failed (see ``refine_graph``)."""
        self.seqs = SeqLedger()
        self.stats = Stats()
        self.events: deque[Event] = deque(maxlen=10_000)
        self.on_event: Callable[[Event], None] | None = None
        self.latency = LatencySketch()
        """Update latencies (percentiles in fixed memory)."""
        self._error_cache: tuple[int, float, float] = (-1, 0.0, -math.inf)
        """(graph version, measured error, when) of the last error :meth:`summary` computed."""
        self.sources: dict[str, str] = {}
        """Every source seen, with the robot it speaks for (where its acks go)."""
        self._waiting_for_keyframe: dict[tuple[str, int], float] = {}  # (source, seq) -> first refused (monotonic)
        self.duplicate_sources: set[str] = set()
        """Sources that re-sent something already acknowledged since the service last looked (it acks them again)."""
        self._replaying = False
        self._replay_quarantine: set[int] = set()  # record ids the journaled commit being replayed left out
        self._flush_loops = False
        self.schedule = RefinementSchedule(cfg.refinement)
        self._worker: RefinementWorker | None = None
        if workers and cfg.refinement.enabled:
            self._worker = RefinementWorker(cfg.refinement)
        self._check_ids: list[int] = []  # loop ids of the candidates of the consistency check in flight
        self._pooled_seen = 0  # the closer's pooled count at the last commit
        self._verdict_waiting = False  # loops a check put in wait for an update (see commit_wanted)
        self._ack_points: deque[tuple[int, dict[str, int]]] = deque()  # (journal entries, contiguous seqs)
        self._acked: dict[str, int] = {}
        self._closed = False
        self._pending_housekeeping = False
        self._snapshot_updates = 0  # stats.updates at the last periodic snapshot
        self.uncommitted = 0
        """Messages accepted since the last commit..."""
        self.uncommitted_keyframes = 0
        """...and how many of them were keyframes (the rest only relate poses the graph has)."""

    @property
    def keys(self) -> KeyScheme:
        return self.assembler.keys

    @property
    def keyframes(self) -> dict[tuple[str, int], KeyframeState]:
        return self.assembler.keyframes

    @property
    def last_keyframe(self) -> dict[str, KeyframeState]:
        return self.assembler.last_keyframe

    @property
    def submap_anchors(self) -> dict[tuple[str, int], int]:
        return self.assembler.submap_anchors

    @property
    def session(self) -> SessionDir | None:
        return self.recorder.session

    @property
    def journal(self) -> Journal | None:
        return self.recorder.journal

    @property
    def storage_error(self) -> str | None:
        """Why the journal cannot be written, while it cannot."""
        return self.recorder.error

    # -- lifecycle ----------------------------------------------------------------------------------------

    @classmethod
    def create(cls, cfg: Config, run_dir: str | Path | None, *, overwrite: bool = False, workers: bool = True):
        """A new session; ``run_dir=None`` keeps nothing on disk (tests, throw-away benchmarks)."""
        if run_dir is None:
            return cls(cfg, None, None, workers=workers)
        recorder = SessionRecorder.create(run_dir, cfg, overwrite=overwrite)
        return cls(cfg, None, None, workers=workers, recorder=recorder)

    @classmethod
    def resume(cls, run_dir: str | Path, cfg: Config | None = None, *, workers: bool = True, progress=None) -> Backend:
        """Rebuild the graph from the journal of ``run_dir`` and carry on appending to it.

        The session's own ``config.yaml`` is used unless ``cfg`` is given: the same journal under the same
        config gives the same graph. ``progress(done, total)``: called as journal entries are replayed.
        """
        recorder, cfg, contents = SessionRecorder.open(run_dir, cfg)
        backend = cls(cfg, None, None, workers=workers, recorder=recorder)
        backend.replay(contents, progress)
        return backend

    def replay(self, contents: JournalContents, progress=None, after: Callable[[Entry], None] | None = None) -> None:
        """Apply journaled entries in order, without journaling them again; ``after(entry)`` once each is applied
        (an offline reader of the session's history samples the graph there)."""
        if contents.torn is not None:
            t = contents.torn
            self.emit(
                EventKind.RECOVERY,
                f"journal torn at byte {t.offset} ({t.reason}); {t.trailing_bytes} bytes skipped",
                offset=t.offset,
                trailing_bytes=t.trailing_bytes,
            )
        self._replaying = True
        try:
            total = len(contents.entries)
            for done, entry in enumerate(contents.entries, 1):
                if progress is not None:
                    progress(done, total)
                if isinstance(entry, MessageEntry):
                    self.submit(schema.decode(entry.data, entry.message_type), raw=entry.data)
                elif isinstance(entry, CommitEntry):
                    self._replay_quarantine = set(entry.quarantined)
                    self.commit()
                elif isinstance(entry, RefinementEntry):
                    self._apply_refinement(entry)
                elif isinstance(entry, RekernelEntry):
                    self._apply_rekernel(entry)
                elif isinstance(entry, RefusalEntry):
                    self.stats.rejected += 1
                    self._apply_refusal(entry)
                if after is not None:
                    after(entry)
        finally:
            self._replaying = False
        self.recorder.entries = len(contents.entries)
        # What the journal's tail left uncommitted goes in now, journaled like any commit: it decides loops, and
        # a verdict journaled after it refers to them as it left them (unjournaled, the next replay reached that
        # verdict with the loops still waiting, and it put them in twice).
        self.commit(housekeeping=False)
        self._snapshot_updates = self.stats.updates
        self._acked = dict(self.seqs.contiguous)  # replayed entries are on disk: acknowledge them at once
        self.emit(
            EventKind.RECOVERY, f"replayed {len(contents.entries)} journal entries", entries=len(contents.entries)
        )

    def close(self) -> dict:
        """Finish: final refinement, snapshot, trajectories, summary. Returns the summary."""
        if self._closed:
            return {}
        self._closed = True
        self.commit()
        if self.loops.pending:
            self._flush_loops = True  # loops waiting for the last keyframes: decide them, refuse the unsupported
            self.commit()
        rc = self.cfg.refinement
        final = rc.enabled and rc.on_shutdown and bool(self.core.records)
        worker, self._worker = self._worker, None
        if worker is not None:
            # The final refinement supersedes one in flight. It runs here: nothing waits for the incremental
            # path any more, and a short session need not wait for the worker process to boot. The worker
            # dies meanwhile and is reaped after it.
            try:
                if worker.busy and not final:
                    self._handle_reply(worker.poll(timeout=None))
            except RuntimeError as exc:
                log.error("refinement worker failed: %s", exc)
            worker.kill()
        if final:
            self._rekernel_loops()
            self._final_refinement()
            version = self.core.version
            self._final_check()
            if self.core.version != version:
                # The check changed the loops: the graph it leaves is one no start has seen yet, and its own
                # solution starts only from where the estimate was.
                self._final_refinement()
        if worker is not None:
            worker.close(cancel=True)
        summary = self.summary()
        if self.session is not None:
            self.write_snapshot()
            try:
                self.write_trajectories()
                self.session.write_summary(summary)
            except OSError as exc:  # the journal has it all: serve --resume writes them again
                log.error("cannot write the session's trajectories and summary: %s", exc)
        self.recorder.close()
        return summary

    def _final_refinement(self) -> None:
        """The refinement at shutdown, of the measured factors: damping priors never reach it (LM damps itself)."""
        rc = self.cfg.refinement
        estimate = self.core.estimate()
        starts = Starts(self.core.measured_records(), self.guesses(estimate), rc.starts_budget_s)
        args = (rc.final_initialization, rc.max_iterations, rc.relative_error_tol, starts)
        if rc.final_initialization is Initialization.BEST:
            log.info("final refinement: %d poses, trying every start", estimate.size())
        out = refine_graph(self.core.measured_graph(), estimate, *args)
        if out.error and self.core.damping:
            log.warning("final refinement without the damping priors failed (%s); with them", out.error)
            out = refine_graph(self.core.factor_graph(), estimate, *args)
        self.final_attempts = dict(out.attempts)
        self._handle_reply(reply_from_outcome(out), final=True)

    def abort(self) -> None:
        """Stop at once after a fatal error: no final refinement, no outputs; the journal keeps what it has
        (what was acknowledged is durable) and the worker process is killed."""
        if self._closed:
            return
        self._closed = True
        worker, self._worker = self._worker, None
        if worker is not None:
            worker.kill()
            worker.close(cancel=True)
        self.recorder.close()

    def wait_ready(self) -> None:
        """Block until the refinement worker has booted (its imports take a core for a second or so)."""
        if self._worker is None:
            return
        try:
            self._worker.wait_ready()
        except RuntimeError as exc:
            self._worker_failed(exc)

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- intake -------------------------------------------------------------------------------------------

    def submit(self, msg: schema.InboundMessage, raw: bytes | None = None) -> SubmitStatus:
        """Accept one validated message: de-duplicate, check against the graph, journal, turn into records.

        Raises :class:`InputRejected` when the message cannot be used: nothing of it is kept, and a final
        refusal is journaled so that the ack covers its seq. Everything that can refuse runs before the journal
        append (the assembler's plan changes no state); what runs after it cannot refuse, so a replay of the
        journal accepts exactly what was accepted live. While the journal cannot be written (a full disk), new
        input is refused without being kept or acknowledged: its front-end sends it again.
        """
        if raw is None:  # in-process: numpy values and all, made what the wire would have delivered
            msg = schema.canonical(msg)
            raw = schema.encode(msg)
        digest = zlib.crc32(raw)
        seen = self.seqs.check(msg.source, msg.seq, digest)
        if seen is not Seen.NEW:
            if seen is Seen.CONFLICT:
                exc = InputRejected(
                    msg, "seq", f"seq {msg.seq} of {msg.source} was already used by a different message"
                )
                self.stats.rejected += 1
                self._emit_refusal(msg, exc)
                raise exc
            self.stats.duplicates += 1
            self.duplicate_sources.add(msg.source)
            return SubmitStatus.DUPLICATE
        if self.recorder.recording and not self._replaying and not self.recorder.takes_input():
            exc = InputRejected(msg, "storage", f"{self.recorder.error}; not acknowledged, send it again", final=False)
            self._refuse(msg, digest, exc)
            raise exc
        try:
            try:
                plan = self.assembler.plan(msg)
            except KeyframeMissing as exc:
                raise self._missing(msg, exc) from None
            except (InputRejected, SchemaError):
                raise
            except Exception as exc:  # a bug or an input nobody foresaw: this message is refused, not the service
                log.exception("checking %s %s#%s failed", type(msg).__name__, msg.source, msg.seq)
                raise InputRejected(msg, "internal", f"{type(exc).__name__}: {exc}") from exc
        except (InputRejected, SchemaError) as exc:
            self._refuse(msg, digest, exc)
            raise
        if self.recorder.recording and not self._replaying:
            self.recorder.append(MessageEntry(type(msg).__name__, raw))
        self._accept(digest, plan)
        return SubmitStatus.ACCEPTED

    def _accept(self, digest: int, plan: Plan) -> None:
        """The state a journaled message changes. Nothing here may refuse it (see :meth:`submit`)."""
        msg, keyframe = plan.msg, plan.keyframe
        if self._waiting_for_keyframe:
            self._waiting_for_keyframe.pop((msg.source, msg.seq), None)
        self.seqs.record(msg.source, msg.seq, digest)
        self.sources.setdefault(msg.source, msg.robot)
        self.assembler.apply(plan)
        if isinstance(msg, RelativePose) and any(r.kind is FactorKind.ODOMETRY for r in plan.records):
            (ra, ia), (rb, ib) = schema.endpoints(msg)
            if ra == rb and ia != ib:
                self.loops.note_odometry(ra, ia, ib, pose3_from_msg(msg.T_from_to), np.asarray(msg.covariance))
        try:
            self._propose_loops(msg, keyframe)
        except Exception as exc:  # noqa: BLE001 - the message stays; only its loop evidence is lost
            log.exception("loop evidence of %s %s#%s dropped", type(msg).__name__, msg.source, msg.seq)
            self.emit(
                EventKind.LOOP_REJECTED,
                f"loop evidence of {type(msg).__name__} {msg.source}#{msg.seq} dropped: {type(exc).__name__}: {exc}",
                robot=msg.robot,
                source=msg.source,
                seq=msg.seq,
                layer="internal",
            )
        self.stats.messages += 1
        self.uncommitted += 1
        self.uncommitted_keyframes += isinstance(msg, Keyframe)

    def _refuse(self, msg: schema.InboundMessage, digest: int, exc: InputRejected | SchemaError) -> None:
        """Report a refusal; a final one is journaled and its seq counts as handled (the ack covers it)."""
        self.stats.rejected += 1
        self._emit_refusal(msg, exc)
        if not getattr(exc, "final", True) or self._replaying:
            return
        entry = RefusalEntry(
            msg.source, msg.seq, msg.robot, type(msg).__name__, digest, getattr(exc, "field", ""),
            getattr(exc, "reason", str(exc)), msg.id if isinstance(msg, Keyframe) else -1,
        )  # fmt: skip
        if self.recorder.recording:
            self.recorder.append(entry)
        self._apply_refusal(entry)

    def _apply_refusal(self, entry: RefusalEntry) -> None:
        if entry.keyframe_id >= 0:
            self.assembler.refuse_keyframe(entry.robot, entry.keyframe_id, f"{entry.source}#{entry.seq}")
        self.seqs.record(entry.source, entry.seq, entry.digest)
        self.sources.setdefault(entry.source, entry.robot)

    def _emit_refusal(self, msg: schema.InboundMessage, exc: Exception) -> None:
        self.emit(
            EventKind.INPUT_REJECTED,
            str(exc),
            robot=msg.robot,
            source=msg.source,
            seq=msg.seq,
            field=getattr(exc, "field", ""),
            final=int(getattr(exc, "final", True)),
        )

    # -- loop closure -------------------------------------------------------------------------------------

    def _propose_loops(self, msg: schema.InboundMessage, keyframe: KeyframeState | None) -> None:
        """Hand loop evidence to the closer: place recognition for a keyframe, or a front-end's loop."""
        frontend_loop = isinstance(msg, RelativePose) and msg.kind is RelativeKind.LOOP
        if frontend_loop and self.cfg.loops.trust_frontend_loops:
            self.stats.loops_since_refinement += 1
            return
        if isinstance(msg, (RelativePose, PosePrior)) and not frontend_loop:
            return  # odometry and priors, the hot path of every stream, carry no loop evidence
        origin = Origin(msg.source, msg.seq, type(msg).__name__, msg.robot)
        proposed: list[Loop] = []
        if isinstance(msg, Keyframe) and keyframe is not None:
            descriptor, features = keyframe.descriptor, keyframe.features
            keyframe.descriptor = keyframe.features = None  # the closer keeps them; the registry stays small
            proposed = self.loops.add_keyframe(
                msg.robot, msg.id, keyframe.key, descriptor, features, origin, self.keys.pose
            )
        elif isinstance(msg, RelativePose):
            (ra, ia), (rb, ib) = schema.endpoints(msg)
            cov = np.asarray(msg.covariance, dtype=float).reshape(6, 6)
            ka, kb = self.keys.pose(ra, ia), self.keys.pose(rb, ib)
            proposed = [self.loops.add_verified(ra, ia, ka, rb, ib, kb, pose3_from_msg(msg.T_from_to), cov, origin)]
        elif isinstance(msg, LoopCandidate):
            rb = msg.match_robot or msg.robot
            ka, kb = self.keys.pose(msg.robot, msg.query_id), self.keys.pose(rb, msg.match_id)
            proposed = [self.loops.add_candidate(msg.robot, msg.query_id, ka, rb, msg.match_id, kb, msg.score, origin)]
        self._report_loops([lp for lp in proposed if lp.status is not LoopStatus.PENDING])

    def _decide_loops(self, flush: bool = False) -> list[Loop]:
        """Accepted loops of this commit (their records are queued); every decision is reported."""
        decide = self.loops.flush if flush else self.loops.decide
        decided = decide(self.core, self._same_frame)
        accepted = [lp for lp in decided if lp.status is LoopStatus.ACCEPTED]
        for lp in accepted:
            lp.record_id = self.assembler.take_id()
            self.assembler.enqueue([self._loop_record(lp)])
        # Every decision is news for the consistency check: a refused loop may be true and the map bent.
        self.stats.loops_since_refinement += sum(lp.oriented is not None for lp in decided)
        self.stats.loops_since_refinement += self.loops.pooled - self._pooled_seen
        self._pooled_seen = self.loops.pooled
        self._report_loops([lp for lp in decided if lp.status in (LoopStatus.REJECTED, LoopStatus.HELD)])
        return accepted

    def _loop_record(self, lp: Loop, kernel_param: float | None = None, record_id: int | None = None) -> FactorRecord:
        """The loop's factor as sent (its direction, the configured kernel, at today's noise scale unless given),
        under its record id unless given."""
        g = self.cfg.graph
        return between_record(
            lp.record_id if record_id is None else record_id,
            FactorKind.LOOP,
            lp.key_from,
            lp.key_to,
            msg_from_pose3(lp.T_from_to),
            lp.covariance,
            g.loop_kernel,
            self._loop_kernel_param() if kernel_param is None else kernel_param,
            lp.origin,
        )

    def _rekernel_loops(self) -> None:
        """Give the accepted loops whose kernel was set at a noise scale far from today's the kernel of today's.

        A loop's kernel is fixed when it enters the graph, at the noise scale measured then. The scale moves
        with the estimate the loops are gated against, and where the covariances are all too confident a loop
        that got in while it read 1 keeps a kernel a seventh of its residuals: on smallGrid3D with every
        covariance divided by 50, twenty such loops left the session at 1.05 times the file's optimum. The
        final refinement then solves, and the session ends at, the objective of one scale.
        """
        if self.cfg.graph.loop_kernel is RobustKernelKind.NONE:
            return
        param = self._loop_kernel_param()
        stale = []
        for lp in self.loops.loops:
            record = self.core.record(lp.record_id) if lp.status is LoopStatus.ACCEPTED else None
            if record is not None and abs(record.kernel_param - param) > KERNEL_TOLERANCE * param:
                stale.append(lp.loop_id)
        if not stale:
            return
        entry = RekernelEntry(stale, param)
        if self.recorder.recording:
            self.recorder.append(entry)
        self._apply_rekernel(entry)

    def _apply_rekernel(self, entry: RekernelEntry) -> None:
        """Replace the entry's loops' records by ones with its kernel parameter (live and on replay)."""
        loops = [self.loops.loops[i] for i in entry.loop_ids]
        remove = [lp.record_id for lp in loops]
        ids = [self.assembler.take_id() for _ in loops]
        added = [self._loop_record(lp, entry.kernel_param, rid) for lp, rid in zip(loops, ids, strict=True)]
        try:
            result = self.core.update(added, remove=remove)
        except GraphCoreError as exc:  # the core is as it was: the loops keep their records (so does a replay)
            log.error("the loops' new kernels failed: %s", exc)
            return
        for lp, rid in zip(loops, ids, strict=True):
            lp.record_id = rid
        self._emit_recoveries(result)
        self.emit(
            EventKind.REFINEMENT,
            f"{len(loops)} loops given the kernel of the noise scale {self.loops.noise_scale:.3g}"
            f" (parameter {entry.kernel_param:.3g})",
            loops=len(loops),
            kernel_param=entry.kernel_param,
        )

    def _loop_kernel_param(self) -> float:
        """The loop kernel's parameter, in whitened units of the loops' own scale (LoopCloser.noise_scale)."""
        return self.cfg.graph.loop_kernel_param * float(np.sqrt(self.loops.noise_scale))

    def _oriented_record(self, lp: Loop) -> FactorRecord:
        """The same factor written from the loop's newer end."""
        o, g = lp.oriented, self.cfg.graph
        return between_record(
            lp.record_id, FactorKind.LOOP, o.key_new, o.key_old, o.measurement, o.cov_flat,
            g.loop_kernel, self._loop_kernel_param(), lp.origin,
        )  # fmt: skip

    def _same_frame(self, robot_a: str, robot_b: str) -> bool:
        return self.assembler.same_frame(robot_a, robot_b)

    def _post_check(self, accepted: list[Loop]) -> None:
        """Remove this commit's loops when, after the update, the graph still cannot agree with them.

        A true loop that closes a long drift leaves a modest residual once the trajectory bends to it; a false
        one that slipped through fights the odometry and keeps a residual orders of magnitude larger.
        """
        if not accepted:
            return

        def residuals() -> list[float]:
            out = []
            for lp in accepted:
                out.append(self._residual_d2(lp))
            return out

        limit = self.cfg.loops.post_check_chi2 * self.loops.noise_scale
        chi2 = residuals()
        steps = 0
        while self.cfg.loops.post_check and np.mean(chi2) > limit and steps < self.cfg.loops.post_check_iterations:
            # A true loop closing a long drift needs more than one Gauss-Newton step before it agrees.
            self.core.iterate()
            steps += 1
            chi2 = residuals()
        mean = float(np.mean(chi2))
        for lp, c in zip(accepted, chi2, strict=True):
            lp.numbers.update(post_chi2=c, post_mean_chi2=mean, post_iterations=steps)
        if self.cfg.loops.post_check and mean > limit:
            reason = f"after the update the {len(accepted)} newest loops keep a mean chi2 of {mean:.1f} > {limit:g}"
            self.core.update(remove=[lp.record_id for lp in accepted])
            self.core.iterate(steps + 1)  # walk back from where the loops had pulled the estimate
            self.loops.reject_after_update(accepted, reason)
        self._report_loops(accepted)

    def _report_loops(self, loops: list[Loop], retracted: bool = False) -> None:
        for lp in loops:
            accepted = lp.status is LoopStatus.ACCEPTED
            kind = EventKind.LOOP_ACCEPTED if accepted else EventKind.LOOP_REJECTED
            verb = "accepted" if accepted else "rejected"
            if lp.status is LoopStatus.HELD:
                kind, verb = EventKind.LOOP_HELD, "held"
            elif retracted:
                kind, verb = EventKind.LOOP_RETRACTED, "retracted"
            self.emit(
                kind,
                f"loop {lp.robot_from}/{lp.id_from} -> {lp.robot_to}/{lp.id_to} ({lp.source.value}) "
                f"{verb} by {lp.layer.value}: {lp.reason}",
                robot=lp.robot_from,
                source=lp.origin.source,
                seq=lp.origin.seq,
                loop_id=lp.loop_id,
                layer=lp.layer.value,
                loop_source=lp.source.value,
                from_id=lp.id_from,
                to_id=lp.id_to,
                to_robot=lp.robot_to,
                **{k: float(v) for k, v in lp.numbers.items()},
            )

    def _missing(self, msg: schema.InboundMessage, exc: KeyframeMissing) -> InputRejected:
        """The refusal of a message whose keyframe the graph lacks.

        It may still come: from another source, or re-sent by its own after a loss (under load a front-end's
        messages can arrive out of order; refused for good, an odometry edge would cut its robot's chain in
        two). So the message stays unacknowledged and is sent again, and is refused for good only once it has
        waited UNKNOWN_KEYFRAME_WAIT_S.
        """
        where = (msg.source, msg.seq)
        first = self._waiting_for_keyframe.setdefault(where, time.monotonic())
        final = time.monotonic() - first >= UNKNOWN_KEYFRAME_WAIT_S
        if final:
            del self._waiting_for_keyframe[where]
        wait = f" (no Keyframe within {UNKNOWN_KEYFRAME_WAIT_S:g} s)" if final else "; not acknowledged until it comes"
        return InputRejected(msg, exc.field, f"{exc.reason}{wait}", final=final)

    # -- graph updates ------------------------------------------------------------------------------------

    def commit(self, housekeeping: bool = True) -> UpdateResult | None:
        """One iSAM2 update with everything submitted since the last commit.

        With ``housekeeping=False`` the caller publishes the result first and then calls :meth:`housekeeping`
        (snapshots, starting and applying refinements), so no output waits for them.
        """
        t0 = time.perf_counter()
        self.uncommitted = self.uncommitted_keyframes = 0
        self._verdict_waiting = False
        journaling = self.recorder.recording and not self._replaying
        if journaling:  # group commit: the disk works while iSAM2 does
            self.recorder.sync_async()
            self._ack_points.append((self.recorder.appended, dict(self.seqs.contiguous)))
        had_loops = self.loops.pending > 0
        accepted = self._decide_loops(flush=self._flush_loops) if had_loops else []
        outdated = self.loops.outdated()  # gated again at the next commit, against the map without them
        out_ids = {lp.record_id for lp in outdated}
        ready, values = self.assembler.ready(self.core.has_key, self.core.pose)
        if out_ids:  # a reinstated loop's record may still be queued
            ready = [r for r in ready if r.id not in out_ids]
        result = None
        quarantined: list[int] = []
        if ready or outdated:
            ready, remove = self._join_robots(ready)
            result, quarantined = self._update(ready, values, remove + sorted(out_ids))
        if outdated:
            self.core.iterate()  # walk back from where they had pulled the estimate, as the post-check does
            self.stats.retractions += len(outdated)
            self._report_loops(outdated, retracted=True)
        if result is not None:
            self._post_check([lp for lp in accepted if lp.record_id not in quarantined])
            self._emit_recoveries(result)
            self.stats.updates += 1
        if journaling and (result is not None or had_loops or quarantined):  # loop decisions happen at commits
            self.recorder.append(CommitEntry(self.core.version, quarantined))
        if result is not None and not self._replaying:
            self.latency.add(time.perf_counter() - t0)
            self._pending_housekeeping = True
            if housekeeping:
                self.housekeeping()
        return result

    def _update(
        self, ready: list[FactorRecord], values: dict[int, gtsam.Pose3], remove: list[int]
    ) -> tuple[UpdateResult | None, list[int]]:
        """The iSAM2 update of a commit, and the ids of the records it quarantined.

        A batch the graph cannot take even after damping (:class:`GraphCoreError`; the core is as before it) is
        taken one record at a time, and a record that fails alone is quarantined: left out, its message told
        why. Journaled with the commit, the same records are left out on replay, which then goes one at a time
        too, as the live graph did: a session always resumes.
        """
        skip = self._replay_quarantine
        self._replay_quarantine = set()
        if not skip:
            try:
                return self.core.update(ready, values, remove=remove), []
            except GraphCoreError as exc:
                log.warning("update of %d records failed (%s); adding them one at a time", len(ready), exc)
        t0 = time.perf_counter()
        quarantined: list[int] = []
        results: list[UpdateResult] = []
        for r in ready:
            why = "left out as when it was journaled" if r.id in skip else None
            if why is None:
                new = {k: values[k] for k in r.keys if k in values and not self.core.has_key(k)}
                try:
                    results.append(self.core.update([r], new))
                except GraphCoreError as exc:
                    why = str(exc)
            if why is not None:
                self._quarantine(r, why)
                quarantined.append(r.id)
        if remove:  # weak gauge priors of robots that joined the map: out once their links are in
            try:
                results.append(self.core.update(remove=remove))
            except GraphCoreError as exc:
                log.warning("weak gauge priors %s kept: %s", remove, exc)
        if not results:
            return None, quarantined
        return (
            UpdateResult(
                version=self.core.version,
                added_records=[i for u in results for i in u.added_records],
                removed_records=[i for u in results for i in u.removed_records],
                duration_s=time.perf_counter() - t0,
                recoveries=[k for u in results for k in u.recoveries],
                new_keys=sorted({k for u in results for k in u.new_keys}),
                reeliminated=sum(u.reeliminated for u in results),
            ),
            quarantined,
        )

    def _quarantine(self, record: FactorRecord, why: str) -> None:
        o = record.origin
        self.stats.quarantined += 1
        for lp in self.loops.loops:  # a loop the layers accepted: refused after all
            if lp.record_id == record.id and lp.status is LoopStatus.ACCEPTED:
                self.loops.reject_after_update([lp], f"quarantined: {why}")
                self._report_loops([lp])
        self.emit(
            EventKind.INPUT_REJECTED,
            f"{o.message} {o.source}#{o.seq}: its {record.kind.value} factor is quarantined (left out of the graph):"
            f" {why}",
            robot=o.robot,
            source=o.source,
            seq=o.seq,
            field="quarantine",
            record_id=record.id,
        )

    @property
    def commit_wanted(self) -> bool:
        """Whether a commit would do something with no new input: add loops a consistency check put in, or
        decide loops whose keyframes entered the graph at the last commit. While input flows the next commit does
        both; when it stops (the end of a stream), the service commits for them, or they would wait for ever."""
        return self._verdict_waiting or self.loops.decidable(self.core)

    def _emit_recoveries(self, result: UpdateResult) -> None:
        for key in result.recoveries:
            self.emit(
                EventKind.RECOVERY,
                f"indeterminant linear system near {self.keys.describe(key)}: damped and rebuilt",
                key=key,
            )

    def _join_robots(self, ready: list[FactorRecord]) -> tuple[list[FactorRecord], list[int]]:
        """``ready`` without the weak gauge priors of robots it joins to the map, and those priors' record ids
        (see :meth:`Assembler.join`); each join is an event."""
        ready, drop, joined = self.assembler.join(ready)
        for robot in joined:
            self.emit(
                EventKind.ROBOT_JOINED,
                f"robot {robot} joined the shared map; its weak gauge prior is removed",
                robot=robot,
            )
        return ready, drop

    def housekeeping_due(self) -> bool:
        """Whether :meth:`housekeeping` has anything to do now (a snapshot to consider, the worker to check)."""
        if self._replaying:
            return False
        return self._pending_housekeeping or self._worker_check_due(time.perf_counter())

    def _worker_check_due(self, now: float) -> bool:
        return self._worker is not None and self.schedule.check_due(now)

    def housekeeping(self) -> None:
        """Periodic snapshot after updates; refinement results and triggers (cheap to call when idle too)."""
        if self._replaying:
            return
        if self._pending_housekeeping:
            self._pending_housekeeping = False
            every = self.cfg.storage.snapshot_every_updates
            # Counted, not a modulo: the service may run housekeeping only every so many updates.
            if self.session is not None and every > 0 and self.stats.updates - self._snapshot_updates >= every:
                self._snapshot_updates = self.stats.updates
                with self.stats.chore("snapshot"):
                    self.write_snapshot()
        now = time.perf_counter()
        if not self._worker_check_due(now):
            return
        self.schedule.checked(now)
        try:
            if self._worker.busy:
                reply = self._worker.poll()
                if reply is not None:
                    with self.stats.chore("refinement_reply"):
                        self._handle_reply(reply)
            if not self._worker.busy and self.schedule.start_due(
                now, self.stats.loops_since_refinement, self.stats.updates
            ):
                with self.stats.chore("refinement_request"):
                    self._start_refinement()
        except RuntimeError as exc:
            self._worker_failed(exc)

    def _worker_failed(self, exc: Exception) -> None:
        log.error("refinement worker failed: %s; continuing without background refinement", exc)
        self.emit(EventKind.REFINEMENT, f"refinement worker failed: {exc}; continuing incrementally only")
        self._worker.close()
        self._worker = None

    # -- refinement ---------------------------------------------------------------------------------------

    def guesses(self, estimate: gtsam.Values) -> gtsam.Values:
        """:meth:`guess_rows` as Values."""
        return arrays_to_values(*self.guess_rows(estimate))

    def guess_rows(self, estimate: gtsam.Values) -> tuple[list[int], np.ndarray]:
        """The front-ends' own keyframe poses, each robot's moved rigidly onto the estimate at its first keyframe:
        keys and [x y z qx qy qz qw] rows.

        A later robot's ``T_world_cam`` is in its own world frame, and even the first robot's map may have moved
        off its guesses: what a multi-start needs from them is their shape, in the estimate's frame. Vectorized:
        a Pose3 per keyframe cost the graph node 0.25-0.5 s at 24,000 poses, in every request for a multi-start.
        """
        kfs = [kf for kf in self.keyframes.values() if estimate.exists(kf.key)]  # arrival order: first ones first
        rows = np.array([[*kf.T_world_cam.t, *kf.T_world_cam.q] for kf in kfs], dtype=float).reshape(-1, 7)
        robots = np.array([kf.robot for kf in kfs], dtype=object)
        out = np.empty_like(rows)
        for robot in dict.fromkeys(robots):
            mine = np.flatnonzero(robots == robot)
            first = int(mine[0])
            T_world_guess = estimate.atPose3(kfs[first].key).compose(pose3_from_msg(kfs[first].T_world_cam).inverse())
            out[mine] = compose_rows(T_world_guess, rows[mine])
        return [kf.key for kf in kfs], out

    def _start_refinement(self, initialization: Initialization | None = None) -> None:
        rc = self.cfg.refinement
        init = initialization or rc.initialization
        if 0 < rc.large_loop_event <= self.stats.loops_since_refinement:
            init = Initialization.BEST  # a large loop event can leave iSAM2 in a basin that another start avoids
        check = self._check_request()
        if check is None:
            estimate = self.core.estimate()
            guesses = self.guess_rows(estimate) if init in (Initialization.BEST, Initialization.GUESS) else None
            self._worker.submit(self.core.measured_records(), estimate, init, guesses=guesses)
        else:
            base, candidates, accepted, proposed, self._check_ids = check
            self._worker.submit(base, self.core.estimate(), init, candidates, accepted, proposed, self._check_params())
        self.schedule.started(time.perf_counter(), self.stats.updates)
        self.stats.loops_since_refinement = 0
        self.stats.refinements_started += 1

    def _handle_reply(self, reply, final: bool = False) -> None:
        """Apply a refinement that is enough better. ``min_improvement`` spares the live graph a rebuild for
        next to nothing; the final one is applied whenever it is better at all, so a session ends at the best
        estimate it found."""
        if reply is None:
            return
        numbers = {
            "initialization": reply.initialization,
            "iterations": reply.iterations,
            "duration_s": reply.duration_s,
            "batch_initial_error": reply.initial_error,
            "batch_final_error": reply.final_error,
        }
        if reply.error:
            self.schedule.back_off(applied=False)
            self.emit(EventKind.REFINEMENT, f"refinement failed: {reply.error}", **reply.attempts, **numbers)
            return
        if reply.checked and self._apply_verdict(reply, numbers, final):
            return
        threshold = 1.0 - (0.0 if final else self.cfg.refinement.min_improvement)
        if reply.final_error >= reply.initial_error * threshold:
            # The solve barely moved from the estimate it started at: nothing to gain, and no need to hold up
            # the graph node with a whole-graph estimate and two error evaluations (tens of ms on sphere2500).
            self.schedule.back_off(applied=False)
            self.emit(
                EventKind.REFINEMENT,
                f"refinement not applied (it lowered its own start only from {reply.initial_error:.6g} to "
                f"{reply.final_error:.6g})",
                applied=0,
                **reply.attempts,
                **numbers,
            )
            return
        current_values = self.core.estimate()
        candidate = self._merged(
            arrays_to_values(reply.keys, np.frombuffer(reply.poses).reshape(-1, 7)), current_values
        )
        current = self.core.measured_error(current_values)  # what was measured: damping is the solver's, not ours
        proposed = self.core.measured_error(candidate)
        applied = proposed < current * threshold
        self.schedule.back_off(applied)
        if applied:
            if self.recorder.recording:
                self.recorder.append(RefinementEntry(reply.keys, reply.poses, reply.final_error, reply.initialization))
            self._emit_recoveries(self.core.reseed(candidate))
            self.stats.refinements_applied += 1
        self.emit(
            EventKind.REFINEMENT,
            f"refinement {'applied' if applied else 'not applied (no significant improvement)'}: "
            f"error {current:.6g} -> {proposed:.6g}",
            error_before=current,
            error_after=proposed,
            applied=int(applied),
            **reply.attempts,
            **numbers,
        )

    def _merged(self, refined: gtsam.Values, current: gtsam.Values) -> gtsam.Values:
        """Refined poses, plus the current estimate for keys that entered the graph while it ran."""
        merged = gtsam.Values(refined)
        for k in current.keys():
            if not merged.exists(k):
                merged.insert(k, current.atPose3(k))
        return merged

    def _apply_refinement(self, entry: RefinementEntry) -> None:
        """Replay of a journaled refinement; ``reseed`` keeps the estimate of keys the result lacks."""
        if entry.retracted or entry.reinstated:
            self._apply_decisions(entry)
        else:
            self.core.reseed(arrays_to_values(entry.keys, np.frombuffer(entry.poses).reshape(-1, 7)))

    # -- the consistency check ----------------------------------------------------------------------------

    def _check_request(self):
        """What a consistency check weighs: (every record but the accepted loops, each measured loop's record,
        whether the graph has it, whether the layers proposed it, its loop id); None when it is off or there is
        no loop to weigh. Proposed: held for the check, waiting for PCM's company or refused for want of it (all
        passed the Mahalanobis gate)."""
        if not self.cfg.loops.consistency:
            return None
        loops = self.loops.measured()
        if not loops:
            return None
        accepted = [lp.status is LoopStatus.ACCEPTED for lp in loops]
        in_graph = {lp.record_id for lp, a in zip(loops, accepted, strict=True) if a}
        base = [r for r in self.core.measured_records() if r.id not in in_graph]
        # The factors the graph has (a reinstated loop's may still wait for the next update), each written from its
        # newer end: the same factor, and the check's arithmetic then cannot depend on the direction it was sent.
        records = [self._oriented_record(lp) for lp in loops]
        proposed = [lp.status in (LoopStatus.HELD, LoopStatus.PENDING) or lp.layer is LoopLayer.PCM for lp in loops]
        return base, records, accepted, proposed, [lp.loop_id for lp in loops]

    def _check_params(self) -> tuple[float, float, float, float]:
        """DCS phi, the limit on residual d2 (the gate's chi-square quantile), the fence and the time budget."""
        c = self.cfg.loops
        scale = self.loops.noise_scale  # DCS's phi is in d2 units too
        return c.consistency_phi * scale, self.loops.gate_threshold, c.consistency_fence, c.consistency_budget_s

    def _final_check(self) -> None:
        """The consistency check at the end of a session, unless every measured loop is in the graph and agrees
        with the estimate (then a robust solve would keep them all, and a clean graph pays nothing)."""
        check = self._check_request()
        if check is None:
            return
        base, candidates, accepted, proposed, ids = check
        estimate = self.core.estimate()
        phi, limit, fence, budget_s = self._check_params()
        if all(accepted):
            d2 = [consistency.residual_d2(r, estimate) for r in candidates]
            if max(d2) <= consistency.threshold(d2, limit, fence):
                return
        rc = self.cfg.refinement
        out = refine_checked(
            base, candidates, accepted, proposed, estimate, phi, limit, fence, rc.max_iterations, rc.relative_error_tol,
            budget_s, chordal=True,
        )  # fmt: skip
        self._check_ids = ids
        self._handle_reply(reply_from_outcome(out), final=True)

    def _apply_verdict(self, reply, numbers: dict, final: bool = False) -> bool:
        """Turn a check's verdict into retractions and reinstatements; False when it changes no decision.

        Only loops still as they were when the check started change: the graph went on meanwhile.
        """
        ids, self._check_ids = self._check_ids, []
        keep = set(reply.inliers)
        retract: list[tuple[int, float]] = []
        reinstate: list[tuple[int, float]] = []
        for i, (loop_id, d2) in enumerate(zip(ids, reply.candidate_d2, strict=True)):
            status = self.loops.loops[loop_id].status
            if i in keep and status in (LoopStatus.REJECTED, LoopStatus.HELD, LoopStatus.PENDING):
                reinstate.append((loop_id, d2))
            elif i not in keep and status in (LoopStatus.ACCEPTED, LoopStatus.HELD):
                retract.append((loop_id, d2))  # a pooled one the check leaves out still waits for company
        if not retract and not reinstate:
            return False
        # Loops the live estimate agrees with only add factors: they go into the next update, a few milliseconds
        # where a rebuild costs a hundred and more. Anything else re-seeds the graph at the check's solution: a
        # retraction (the loop had bent the map), a loop that closes a drift (one Gauss-Newton step from the old
        # linearization point can diverge on it), and the final check (a session ends at its solution).
        limit = self.loops.gate_threshold
        reseed = (
            final
            or any(self.loops.loops[i].status is LoopStatus.ACCEPTED for i, _ in retract)
            or any(self._disagrees(self.loops.loops[i], limit) for i, _ in reinstate)
        )
        entry = RefinementEntry(
            reply.keys if reseed else [],
            reply.poses if reseed else b"",
            reply.final_error,
            reply.initialization,
            retracted=[i for i, _ in retract],
            reinstated=[i for i, _ in reinstate],
            decision_d2=[d for _, d in retract + reinstate],
            checked_loops=len(ids),
            check_limit=reply.limit,
        )
        before = self.core.measured_error()
        if self.recorder.recording:
            self.recorder.append(entry)
        self._apply_decisions(entry)
        self.schedule.back_off(applied=True)
        self.stats.refinements_applied += 1
        self.emit(
            EventKind.REFINEMENT,
            f"consistency check over {len(ids)} loops applied: {len(retract)} taken out or refused, "
            f"{len(reinstate)} put in; error {before:.6g} -> {reply.final_error:.6g} (the graph changed with them)",
            applied=1,
            out=len(retract),
            put_in=len(reinstate),
            error_before=before,
            error_after=reply.final_error,
            **reply.attempts,
            **numbers,
        )
        return True

    def _residual_d2(self, lp: Loop) -> float:
        """The loop's residual against the estimate, from its newer end (the same whichever way it was sent)."""
        o = lp.oriented
        return o.residual_d2(self.core.pose(o.key_new).between(self.core.pose(o.key_old)))

    def _disagrees(self, lp: Loop, limit: float) -> bool:
        return self._residual_d2(lp) > limit

    def _apply_decisions(self, entry: RefinementEntry) -> None:
        """Retract and reinstate the entry's loops, and re-seed at its poses if it has any (live and on replay)."""
        limit = entry.check_limit
        n = entry.checked_loops
        d2 = iter(entry.decision_d2)
        retracted = [self.loops.loops[i] for i in entry.retracted]
        reinstated = [self.loops.loops[i] for i in entry.reinstated]
        was_in = [lp.status is LoopStatus.ACCEPTED for lp in retracted]  # the others were held: no record
        remove = [lp.record_id for lp, a in zip(retracted, was_in, strict=True) if a]
        for lp in retracted:
            v = next(d2)
            lp.numbers["check_d2"] = v
            self.loops.retract(
                lp, f"residual d2 {v:.3g} > {limit:.3g} at the consistency solution over all {n} measured loops"
            )
        added = []
        for lp in reinstated:
            v = next(d2)
            lp.numbers["check_d2"] = v
            lp.record_id = self.assembler.take_id()
            added.append(self._loop_record(lp))
            verb = "reinstated" if lp.status is LoopStatus.REJECTED else "confirmed"
            self.stats.reinstatements += verb == "reinstated"
            self.stats.confirmations += verb == "confirmed"
            if v <= limit:
                why = f"residual d2 {v:.3g} <= {limit:.3g}"
            else:  # the chi-square tail: cheaper in than out (see consistency.check)
                why = f"residual d2 {v:.3g} in the tail above {limit:.3g}, under the outlier's price"
            self.loops.reinstate(lp, f"{verb}: {why} at the consistency solution over all {n} loops", limit)
        self.stats.retractions += len(remove)
        if entry.keys:
            values = arrays_to_values(entry.keys, np.frombuffer(entry.poses).reshape(-1, 7))
            added, weak_priors = self._join_robots(added)  # an inter-robot loop may join a robot to the map
            self._emit_recoveries(self.core.reseed(values, remove=remove + weak_priors, add=added))
        else:
            assert not remove, "a retraction always re-seeds"
            self.assembler.enqueue(added)  # both ends are in the graph: they enter with the next update
            self._verdict_waiting = bool(added) and not self._replaying
        self._report_loops([lp for lp, a in zip(retracted, was_in, strict=True) if a], retracted=True)
        self._report_loops([lp for lp, a in zip(retracted, was_in, strict=True) if not a] + reinstated)

    # -- outputs ------------------------------------------------------------------------------------------

    def emit(self, kind: EventKind, message: str, *, robot: str = "", source: str = "", seq: int = -1, **details):
        ev = Event(
            stamp_ns=time.time_ns(),
            kind=kind,
            message=message,
            robot=robot,
            source=source,
            seq=seq,
            details={k: v for k, v in details.items() if isinstance(v, int | float | str)},
        )
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def snapshot(self) -> Snapshot:
        keys, poses = pose_rows(self.core.estimate())
        return Snapshot(
            graph_version=self.core.version,
            journal_entries=self.recorder.entries,
            robots=self.keys.robots,
            keyframes=[KeyframeInfo(k.robot, k.id, k.key, k.stamp_ns) for k in self.keyframes.values()],
            records=self.core.records,
            removed=list(self.core.removed),
            keys=keys,
            poses=poses.tobytes(),
            loops=[_audit(lp) for lp in self.loops.loops if lp.status is not LoopStatus.PENDING],
        )

    def write_snapshot(self) -> None:
        self.recorder.write_snapshot(self.snapshot(), self.cfg.storage.snapshots_kept)

    def trajectories(self) -> dict[str, tuple[list[int], np.ndarray]]:
        """Per robot, keyframe stamps and [x y z qx qy qz qw] rows, ordered by stamp."""
        keys, rows = pose_rows(self.core.estimate())
        row_of = dict(zip(keys, range(len(keys)), strict=True))
        out: dict[str, tuple[list[int], list[int]]] = {}
        for kf in sorted(self.keyframes.values(), key=lambda k: (k.robot, k.stamp_ns, k.id)):
            if kf.key in row_of:
                stamps, picks = out.setdefault(kf.robot, ([], []))
                stamps.append(kf.stamp_ns)
                picks.append(row_of[kf.key])
        return {r: (s, rows[picks].reshape(-1, 7)) for r, (s, picks) in out.items()}

    def write_trajectories(self) -> None:
        for robot, (stamps, rows) in self.trajectories().items():
            self.session.write_tum(robot, stamps, rows)

    # -- the facade: all the service uses of the graph node (tests/msn_backend/test_facade.py) --------------

    @property
    def run_dir(self) -> Path | None:
        """The session directory (None: an in-memory backend)."""
        return self.recorder.run_dir

    @property
    def graph_version(self) -> int:
        """Bumped by every change of the estimate (an update, a re-seed)."""
        return self.core.version

    def settle(self) -> None:
        """Back-substitute now what later updates would (the service does it while front-ends are busy)."""
        with self.stats.chore("back_substitution"):
            self.core.settle()

    def moved(self) -> Changes:
        """What changed in the estimate since the last call: keys moved and keys new, at which version."""
        with self.stats.chore("moved"):
            return self.core.changes()

    def estimates(self, version: int, keys: list[int]) -> list[outputs.Outgoing]:
        """The PoseUpdates and SubmapAnchors of ``keys`` at ``version``, per robot, ready to publish."""
        with self.stats.chore("estimates"):
            return outputs.estimates(self.core, self.keys, self.submap_anchors, version, keys)

    def refuse_undecodable(self, message: str, robot: str, field: str) -> None:
        """A sample that never became a message (it did not decode, or it is on the wrong key): counted and said."""
        self.stats.rejected += 1
        self.emit(EventKind.INPUT_REJECTED, message, robot=robot, field=field)

    def take_duplicate_sources(self) -> set[str]:
        """Sources that re-sent acknowledged messages since the last call: they lost their acks and need them again."""
        again, self.duplicate_sources = self.duplicate_sources, set()
        return again

    def ack_points(self) -> list[tuple[str, str, int]]:
        """(source, robot, highest acknowledgeable seq) of every source so far."""
        return [(source, robot, self.acked(source)) for source, robot in list(self.sources.items())]

    def acked(self, source: str) -> int:
        """Highest contiguous seq of ``source`` that is durable in the journal: what an Ack may cover."""
        if not self.recorder.recording:
            return self.seqs.contiguous.get(source, -1)
        self.recorder.sync_async()  # whoever waits for acks keeps the group commit moving
        durable = self.recorder.durable
        while self._ack_points and self._ack_points[0][0] <= durable:
            self._acked = self._ack_points.popleft()[1]
        return self._acked.get(source, -1)

    def flush(self) -> None:
        """Make everything journaled so far durable (and acknowledgeable) now, where the disk lets it."""
        self.recorder.sync()

    def _error(self, max_age_s: float) -> float:
        version, error, at = self._error_cache
        now = time.monotonic()
        if max_age_s <= 0 or (version != self.core.version and now - at >= max_age_s):
            error = self.core.measured_error() if self.core.records else 0.0
            self._error_cache = (self.core.version, error, now)
        return self._error_cache[1]

    def summary(self, error_max_age_s: float = 0.0) -> dict:
        """Counts, the graph's error and latency percentiles. ``error_max_age_s``: the error may be that old (its
        ``error_graph_version`` says of which graph): it needs the full estimate, a back-substitution over every
        pose, which a state query under load must not pay each time (the service's queries pass 5 s)."""

        def pct(q: float) -> float:
            return 1e3 * self.latency.quantile_s(q)

        kinds: dict[str, int] = {}
        for r in self.core.records:
            kinds[r.kind.value] = kinds.get(r.kind.value, 0) + 1
        kinds_of_keys = self.keys.split(self.core.keys())[0] if self.core.keys() else np.zeros(0)
        return {
            "poses": int((kinds_of_keys == ord(POSE_CHR)).sum()),
            "submaps": int((kinds_of_keys == ord(SUBMAP_CHR)).sum()),
            "factors": len(self.core.records),
            "factors_by_kind": kinds,
            "error": self._error(error_max_age_s),
            "error_graph_version": self._error_cache[0],
            "damping_factors": len(self.core.damping),
            "graph_version": self.core.version,
            "updates": self.stats.updates,
            "messages": self.stats.messages,
            "duplicates": self.stats.duplicates,
            "rejected": self.stats.rejected,
            "waiting_records": len(self.assembler.waiting),
            "recoveries": self.core.recoveries,
            "quarantined": self.stats.quarantined,
            "reorders": self.core.reorders,
            "refinements_started": self.stats.refinements_started,
            "refinements_applied": self.stats.refinements_applied,
            "loops_retracted": self.stats.retractions,
            "loops_reinstated": self.stats.reinstatements,
            "loops_confirmed": self.stats.confirmations,
            "loops_held": sum(lp.status is LoopStatus.HELD for lp in self.loops.loops),
            "loop_noise_scale": self.loops.noise_scale,
            "final_attempts": self.final_attempts,
            "robots": {
                robot: {
                    "last_keyframe": kf.id,
                    "stamp_ns": kf.stamp_ns,
                    "T_world_cam": [*kf.T_world_cam.t, *kf.T_world_cam.q],
                }
                for robot, kf in self.last_keyframe.items()
            },
            "p50_update_ms": pct(50),
            "p90_update_ms": pct(90),
            "p99_update_ms": pct(99),
            "max_update_ms": 1e3 * self.latency.max_s,
            "chores": {
                name: {"count": int(n), "total_s": total, "max_ms": 1e3 * longest}
                for name, (n, total, longest) in self.stats.chores.items()
            },
        }
