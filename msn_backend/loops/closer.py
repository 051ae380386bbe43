"""Loop closure: place recognition, verification and the layered outlier rejection, one decision per loop.

Pure orchestration over the pure parts (index, verify, gates). The backend feeds it keyframes and front-end
loops at submit time and asks it for decisions at commit time, when both ends of a loop have an estimate.
Every loop ends as one :class:`Loop` with the layer and the numbers that decided it, for events and the audit.
"""

from __future__ import annotations

import bisect
import enum
import logging
import zlib
from dataclasses import dataclass, field
from typing import Protocol

import gtsam
import networkx as nx
import numpy as np

from factors.builders import msg_from_pose3
from factors.records import Origin
from msn_backend.config import LoopConfig
from msn_backend.loops import gates
from msn_backend.loops.index import DescriptorIndex
from msn_backend.loops.verify import FeatureSet, verify
from msn_backend.schema import Pose

log = logging.getLogger(__name__)

REGATE_FACTOR = 2.0
"""Loops the gate refused are gated again once the noise scale is this many times what they were judged at."""
CHAIN_MARGIN = 4.0
"""The odometry chain's bound refuses a loop outright only this far beyond the gate (it is linearized at the
composed odometry, not at the estimate)."""
CHAIN_EXACT_SPAN = 20
"""Over at most this many keyframes the chain's bound refuses a loop without :data:`CHAIN_MARGIN`: a few steps of
composed odometry linearize as well as the estimate does, while an estimate that false loops have bent inflates the
joint marginal there. With 500 local false loops on M3500 and intel, 17 and 16 of them (and no true loop) were
over the gate by the chain yet under it by the joint marginal (whose d2 was up to 50 times smaller), and the
joint marginals of the others cost the slowest updates 10-64 ms each."""


class LoopSource(enum.StrEnum):
    PLACE_RECOGNITION = "place_recognition"
    """Found by the backend's descriptor index and verified by its RANSAC."""
    CANDIDATE = "candidate"
    """A front-end's LoopCandidate, verified by the backend."""
    FRONTEND = "frontend"
    """A front-end's already verified RelativePose (kind loop)."""


class LoopStatus(enum.StrEnum):
    PENDING = "pending"
    ACCEPTED = "accepted"
    REJECTED = "rejected"
    HELD = "held"
    """Passed the incremental layers, but the map does not agree with it yet: the consistency check decides."""


class LoopLayer(enum.StrEnum):
    VERIFICATION = "verification"
    MAHALANOBIS = "mahalanobis"
    PCM = "pcm"
    POST_CHECK = "post_check"
    CONSISTENCY = "consistency"
    """The check of every measured loop against all the others (a refinement's): retracts and reinstates."""
    NONE = "none"
    """Accepted with every rejection layer switched off."""


@dataclass
class Oriented:
    """A loop as every decision sees it: from its newer keyframe to its older one, whichever way it was written.

    Newer is the keyframe that reached the backend later. Reversing a measurement is exact (see
    :func:`gates.reversed_measurement`), so a decision cannot depend on the direction a front-end chose.
    """

    robot_new: str
    id_new: int
    key_new: int
    robot_old: str
    id_old: int
    key_old: int
    T_new_old: gtsam.Pose3
    cov: np.ndarray
    info: np.ndarray | None = field(init=False, repr=False)
    """``cov`` inverted once: every update's post-check scores the loop again."""
    measurement: Pose = field(init=False, repr=False)
    cov_flat: list[float] = field(init=False, repr=False)
    """The factor's measurement and covariance as a record holds them, made once: every consistency check
    writes every loop's record (9,600 loops at 40,000 poses), and a Pose costs 9 us to make."""

    def __post_init__(self) -> None:
        self.info = gates.information(self.cov)
        self.measurement = msg_from_pose3(self.T_new_old)
        self.cov_flat = np.asarray(self.cov, dtype=float).ravel().tolist()

    def residual_d2(self, T_est_new_old: gtsam.Pose3) -> float:
        """:func:`gates.residual_d2` of the measurement against an estimate of T_new_old."""
        return gates.residual_d2_info(self.T_new_old, self.info, T_est_new_old)


@dataclass
class Loop:
    loop_id: int
    source: LoopSource
    robot_from: str
    id_from: int
    robot_to: str
    id_to: int
    key_from: int
    key_to: int
    T_from_to: gtsam.Pose3 | None
    """Maps points of the ``to`` keyframe into the ``from`` keyframe (None when verification failed)."""
    covariance: np.ndarray | None
    origin: Origin
    status: LoopStatus = LoopStatus.PENDING
    layer: LoopLayer = LoopLayer.NONE
    reason: str = ""
    numbers: dict[str, float] = field(default_factory=dict)
    record_id: int = -1
    oriented: Oriented | None = None
    """Set once the loop has a measurement."""
    sent: tuple[list[float], list[float]] | None = None
    """T_from_to as [x y z qx qy qz qw] and the covariance row-major, set with ``oriented``: every snapshot lists
    every loop's audit."""

    def decide(self, status: LoopStatus, layer: LoopLayer, reason: str) -> Loop:
        self.status, self.layer, self.reason = status, layer, reason
        return self


class EstimateView(Protocol):
    """What the closer reads from the graph."""

    def has_key(self, key: int) -> bool: ...
    def pose(self, key: int) -> gtsam.Pose3: ...
    def joint_marginal_covariance(self, key_a: int, key_b: int) -> np.ndarray: ...
    def joint_marginal_covariances(self, pairs: list[tuple[int, int]]) -> list[np.ndarray]: ...


JOINT_BATCH = 8
"""Loops whose joint marginals one Bayes-tree query computes at most (see :class:`_Joints`)."""
JOINT_NEAR = 20
"""Only loops whose ends are this close (in keys: the same robots, ids this far apart) share a query: the keys of
far-apart loops span much of the Bayes tree, and one query over them costs nearly what their separate ones do.
Measured under 8 robots' load (9,600 poses), the gate's joint marginals took 2.38 s asked pair by pair, 1.79 s
shared among any loops of a call, 1.63 s shared among near ones only."""


class _Joints:
    """The gate's joint marginals during one :meth:`LoopCloser.decide`: the graph does not change meanwhile, so a
    loop that needs one also asks for those of the next loops to be gated (a place recognizer sends its loops in
    bursts, and one query over their keys costs about what one pair does). What a query cannot solve, each pair
    then asks alone, and so does every pair after it in the same call: one ill-conditioned pair fails only itself,
    and costs one failed query, not one for every batch it would join."""

    def __init__(self, view: EstimateView, pairs: list[tuple[int, int]]):
        self.view, self.pairs, self.batch = view, pairs, JOINT_BATCH
        self.cache: dict[tuple[int, int], np.ndarray] = {}

    def __call__(self, key_new: int, key_old: int) -> np.ndarray:
        pair = (key_new, key_old)
        if pair not in self.cache:
            i = self.pairs.index(pair) if pair in self.pairs else len(self.pairs)
            near = [
                p
                for p in self.pairs[i + 1 :]
                if p not in self.cache and p != pair
                and abs(p[0] - key_new) <= JOINT_NEAR and abs(p[1] - key_old) <= JOINT_NEAR
            ]  # fmt: skip
            batch = [pair] + near[: self.batch - 1]
            if len(batch) == 1:
                return self.view.joint_marginal_covariance(key_new, key_old)
            try:
                self.cache.update(zip(batch, self.view.joint_marginal_covariances(batch), strict=True))
            except RuntimeError:
                self.batch = 1
                return self.view.joint_marginal_covariance(key_new, key_old)
        return self.cache[pair]


@dataclass
class _Step:
    to_id: int
    T: gtsam.Pose3
    cov: np.ndarray


class LoopCloser:
    def __init__(self, cfg: LoopConfig, hold_groups: bool = False):
        """``hold_groups``: what PCM lets through waits for the consistency check (see :meth:`_pass`)."""
        self.cfg = cfg
        self.hold_groups = hold_groups
        self.index = DescriptorIndex()
        self.features: dict[tuple[str, int], FeatureSet] = {}
        self.loops: list[Loop] = []
        self._waiting: list[Loop] = []  # proposed, not yet gated (an end has no estimate yet)
        self._pool: list[Loop] = []  # gated, waiting for consistent company (PCM)
        self.pooled = 0
        """How many loops have entered the pool: news for the consistency check, which weighs them too (a lone
        loop at the end of a recording would otherwise wait for company that never comes)."""
        self._pool_changed = False
        self._pairs: dict[tuple[int, int], bool | None] = {}  # PCM verdicts between pooled loops, by loop ids
        self._votes: dict[int, tuple[int, ...]] = {}  # pooled loop -> the accepted neighbours it was last tested with
        # Accepted loops per (newer robot, older robot), sorted by the newer end: PCM's neighbours are a bisect away.
        self._accepted: dict[tuple[str, str], list[Loop]] = {}
        self._odometry: dict[tuple[str, int], _Step] = {}  # (robot, from_id) -> next step of its chain
        self._latest: dict[str, int] = {}  # newest keyframe id per robot
        self._arrival: dict[tuple[str, int], int] = {}  # (robot, id) -> order in which keyframes arrived
        self._chain: dict[tuple[str, int], tuple[int, gtsam.Pose3, np.ndarray]] = {}  # see _extend_chain
        # Robots whose odometry so far is one chain, each edge from the newest keyframe on to a higher id: along
        # it, _chain's prefix sums are every segment PCM asks for (see _segment).
        self._tip: dict[str, int] = {}
        self._branched: set[str] = set()
        self._pcm_threshold = gates.chi2_threshold(cfg.pcm_p)
        self._gate_threshold = gates.chi2_threshold(cfg.mahalanobis_p)
        self._chain_d2: list[float] = []  # sorted: every gated loop's d2 with the odometry chain's uncertainty
        self._noise: float | None = None  # noise_scale, until a loop is gated again
        self._regated_at = 1.0  # the noise scale at which refused loops were last gated again
        self._accepted_scale = 1.0  # at least the largest noise scale an accepted loop was let in at

    @property
    def noise_scale(self) -> float:
        """How much larger than their covariances say the loops' errors are (1 unless clearly more): the
        a-posteriori variance factor of the loops' chain d2 (:func:`gates.variance_factor`). Every chi-square
        threshold of the loop layers is multiplied by it, and the loop kernel's parameter by its square root."""
        if self._noise is None:
            self._noise = gates.variance_factor(self._chain_d2) if self.cfg.noise_scale else 1.0
        return self._noise

    @property
    def gate_threshold(self) -> float:
        """The Mahalanobis gate's chi-square quantile, scaled by :attr:`noise_scale`."""
        return self._gate_threshold * self.noise_scale

    # -- intake (submit time) -----------------------------------------------------------------------------

    def add_keyframe(
        self,
        robot: str,
        kf_id: int,
        key: int,
        descriptor: np.ndarray | None,
        features: FeatureSet | None,
        origin: Origin,
        key_of,
    ) -> list[Loop]:
        """Index the keyframe, query its places, verify each match; returns the loops it proposed."""
        self._latest[robot] = max(kf_id, self._latest.get(robot, kf_id))
        self._arrival.setdefault((robot, kf_id), len(self._arrival))
        if features is not None:
            self.features[(robot, kf_id)] = features
        if descriptor is None:
            return []
        c = self.cfg
        matches = self.index.query(robot, descriptor, k=c.top_k, min_score=c.tau_co, temporal_gap=c.temporal_gap)
        self.index.add(robot, kf_id, descriptor)
        out = []
        for m in matches:
            loop = self._verified(
                LoopSource.PLACE_RECOGNITION, robot, kf_id, key, m.robot, m.kf_id, key_of(m.robot, m.kf_id), origin
            )
            loop.numbers["score"] = m.score
            out.append(loop)
        return out

    def add_candidate(self, robot_from, id_from, key_from, robot_to, id_to, key_to, score, origin) -> Loop:
        loop = self._verified(LoopSource.CANDIDATE, robot_from, id_from, key_from, robot_to, id_to, key_to, origin)
        loop.numbers["score"] = score
        return loop

    def add_verified(self, robot_from, id_from, key_from, robot_to, id_to, key_to, T, cov, origin) -> Loop:
        loop = Loop(len(self.loops), LoopSource.FRONTEND, robot_from, id_from, robot_to, id_to, key_from, key_to,
                    T, np.asarray(cov, dtype=float).reshape(6, 6), origin)  # fmt: skip
        self.loops.append(loop)
        self._orient(loop)
        self._waiting.append(loop)
        return loop

    def note_odometry(self, robot: str, from_id: int, to_id: int, T: gtsam.Pose3, cov: np.ndarray) -> None:
        cov = np.asarray(cov, dtype=float).reshape(6, 6)
        if to_id < from_id:  # written newer -> older (GTSAM's w10000.graph): the same step, reversed exactly
            T, cov = gates.reversed_measurement(T, cov)
            from_id, to_id = to_id, from_id
        if to_id > from_id:
            self._odometry[(robot, from_id)] = _Step(to_id, T, cov)
            self._extend_chain(robot, from_id, to_id, T, cov)
            if self._tip.get(robot, from_id) != from_id:
                self._branched.add(robot)
            self._tip[robot] = to_id

    def _extend_chain(self, robot: str, from_id: int, to_id: int, T: gtsam.Pose3, cov: np.ndarray) -> None:
        """Prefix sums of the odometry chain's covariance, for :meth:`_chain_covariance`.

        Per keyframe along a chain: the composed odometry T_0k from the chain's start and the covariance of that
        composition as a left (start-frame) perturbation, W_0k = sum of Ad(T_0,i+1) C_i Ad(T_0,i+1)^T. Steps add
        up in that frame, so the chain between any two of its keyframes costs two lookups.
        """
        if (robot, to_id) in self._chain:
            return  # a second odometry edge into the same keyframe (a graph file that is not a chain)
        start = self._chain.get((robot, from_id))
        if start is None:
            start = (from_id, gtsam.Pose3(), np.zeros((6, 6)))  # a new chain begins at from_id
            self._chain[(robot, from_id)] = start
        chain, T_0a, W_0a = start
        T_0b = T_0a.compose(T)
        A = T_0b.AdjointMap()
        self._chain[(robot, to_id)] = (chain, T_0b, W_0a + A @ cov @ A.T)

    def _chain_covariance(self, o: Oriented) -> np.ndarray | None:
        """Covariance of T_new_old from the odometry chain between the two keyframes alone, or None.

        Other measurements can only lower the relative uncertainty, so this bounds the joint marginal's from above
        (up to linearization): a loop that fails the gate even with it fails it for certain, at the cost of two
        lookups instead of a joint marginal (50-500 ms between far poses of sphere2500).
        """
        if o.robot_new != o.robot_old:
            return None
        a, b = self._chain.get((o.robot_new, o.id_old)), self._chain.get((o.robot_new, o.id_new))
        if a is None or b is None or a[0] != b[0]:
            return None
        (_, T_0x, W_0x), (_, T_0y, W_0y) = (a, b) if o.id_old < o.id_new else (b, a)
        A = T_0y.inverse().AdjointMap()
        C_xy = A @ (W_0y - W_0x) @ A.T  # of T_xy, in the frame of y (the later keyframe along the chain)
        if o.id_old < o.id_new:  # the chain ran old -> new: T_new_old is its inverse
            return gates.inverse_covariance(T_0x.between(T_0y), C_xy)
        return C_xy

    def _verified(self, source, robot_from, id_from, key_from, robot_to, id_to, key_to, origin) -> Loop:
        loop = Loop(len(self.loops), source, robot_from, id_from, robot_to, id_to, key_from, key_to, None, None, origin)
        self.loops.append(loop)
        q, m = self.features.get((robot_from, id_from)), self.features.get((robot_to, id_to))
        if q is None or m is None:
            return loop.decide(LoopStatus.REJECTED, LoopLayer.VERIFICATION, "no local features to verify with")
        v = verify(q, m, self.cfg, seed=zlib.crc32(f"{robot_from}/{id_from}:{robot_to}/{id_to}".encode()))
        loop.numbers.update(matches=v.matches, inliers=v.inliers, inlier_ratio=v.inlier_ratio)
        if np.isfinite(v.residual_rms):
            loop.numbers["rms"] = v.residual_rms
        if not v.accepted:
            return loop.decide(LoopStatus.REJECTED, LoopLayer.VERIFICATION, f"{v.method.value}: {v.reason}")
        loop.T_from_to = gtsam.Pose3(v.T_query_match)
        loop.covariance = v.covariance
        self._orient(loop)
        self._waiting.append(loop)
        return loop

    def _orient(self, lp: Loop) -> None:
        p = msg_from_pose3(lp.T_from_to)
        lp.sent = (p.t + p.q, np.asarray(lp.covariance, dtype=float).ravel().tolist())
        a = self._arrival.get((lp.robot_from, lp.id_from), lp.id_from)
        b = self._arrival.get((lp.robot_to, lp.id_to), lp.id_to)
        if a >= b:
            lp.oriented = Oriented(lp.robot_from, lp.id_from, lp.key_from, lp.robot_to, lp.id_to, lp.key_to,
                                   lp.T_from_to, lp.covariance)  # fmt: skip
        else:
            T, cov = gates.reversed_measurement(lp.T_from_to, lp.covariance)
            lp.oriented = Oriented(lp.robot_to, lp.id_to, lp.key_to, lp.robot_from, lp.id_from, lp.key_from, T, cov)

    # -- decisions (commit time) --------------------------------------------------------------------------

    def decidable(self, view: EstimateView) -> bool:
        """Whether :meth:`decide` has a loop to gate now (both its ends have estimates)."""
        return any(view.has_key(lp.key_from) and view.has_key(lp.key_to) for lp in self._waiting)

    def decide(self, view: EstimateView, same_frame=lambda robot_a, robot_b: True) -> list[Loop]:
        """Gate every waiting loop whose ends have estimates; returns the loops decided now (either way).

        ``same_frame(a, b)`` says whether two robots' poses already share a map; until they do, their relative
        pose is unobservable and the Mahalanobis gate cannot judge a loop between them (PCM still does).
        """
        decided: list[Loop] = []
        ready = [lp for lp in self._waiting if view.has_key(lp.key_from) and view.has_key(lp.key_to)]
        if not ready:
            return decided
        ready_ids = {lp.loop_id for lp in ready}
        self._waiting = [lp for lp in self._waiting if lp.loop_id not in ready_ids]
        ready += self._regated()
        joints = _Joints(view, [(lp.oriented.key_new, lp.oriented.key_old) for lp in ready])
        fresh: list[Loop] = []
        for lp in ready:
            o = lp.oriented
            if self.cfg.mahalanobis and same_frame(o.robot_new, o.robot_old) and self._gate_or_refuse(view, lp, joints):
                decided.append(lp)
                continue
            if not self.cfg.pcm:
                layer = LoopLayer.MAHALANOBIS if self.cfg.mahalanobis else LoopLayer.NONE
                decided.append(self._pass(lp, layer, "passed"))
                continue
            fresh.append(lp)
        if self.cfg.pcm:
            if fresh:
                self._pool.extend(fresh)
                self.pooled += len(fresh)
                self._pool_changed = True
            decided += self._run_pcm(view)
        return decided

    def _regated(self) -> list[Loop]:
        """Loops the gate refused under a noise scale far below today's, to be gated again: the first loops of a
        graph whose covariances are all too confident are refused before there are enough of them to measure
        the scale (sphere_bignoise_vertex3: 7 of its first loops stayed out)."""
        scale = self.noise_scale
        if scale <= REGATE_FACTOR * self._regated_at:
            return []
        self._regated_at = scale
        again = [
            lp
            for lp in self.loops
            if lp.status is LoopStatus.REJECTED
            and lp.layer is LoopLayer.MAHALANOBIS
            and REGATE_FACTOR * lp.numbers.get("gate_scale", 1.0) < scale
        ]
        for lp in again:
            lp.decide(LoopStatus.PENDING, LoopLayer.NONE, f"gated again at noise scale {scale:.3g}")
        return again

    def outdated(self) -> list[Loop]:
        """Accepted loops let in at a noise scale ``REGATE_FACTOR`` times today's or more: out of the graph (the
        caller removes their records), and gated again at the next commit, against the map without them.

        The scale is measured on the loops gated so far, and the first of them can all be false: on the KITTI
        simulator with look-alikes 2-8 m away, the first 41 loops (every one false, from 7 revisits) looked like
        one chi-square 17,905 times too large, a check let all of them in at that scale, and the scale fell back
        to 1 once the true loops came. The map kept the false loops (error 0 -> 334,957) until a later check
        took them out, about 100 commits later; now 26. The opposite of :meth:`_regated`.
        """
        scale = self.noise_scale
        if self._accepted_scale <= REGATE_FACTOR * scale:
            return []
        at = [(lp, lp.numbers["accept_scale"]) for group in self._accepted.values() for lp in group]
        out = [lp for lp, a in at if a > REGATE_FACTOR * scale]
        self._accepted_scale = max((a for _, a in at if a <= REGATE_FACTOR * scale), default=1.0)
        for lp in out:
            self._unaccept(lp)
            lp.numbers["retractions"] = lp.numbers.get("retractions", 0.0) + 1
            why = f"let in at noise scale {lp.numbers['accept_scale']:.3g}, now {scale:.3g}: gated again"
            lp.decide(LoopStatus.PENDING, LoopLayer.MAHALANOBIS, why)
            self._waiting.append(lp)
        return out

    def _gate_or_refuse(self, view: EstimateView, lp: Loop, joints: _Joints) -> bool:
        """:meth:`_gate`, with a failure of its arithmetic (an estimate or covariance nobody foresaw) refusing that
        loop rather than the commit it is decided in."""
        try:
            return self._gate(view, lp, joints)
        except Exception as exc:  # noqa: BLE001 - one loop's failure, not the graph node's
            log.exception("the Mahalanobis gate failed on loop %d", lp.loop_id)
            lp.decide(LoopStatus.REJECTED, LoopLayer.MAHALANOBIS, f"the gate failed: {type(exc).__name__}: {exc}")
            return True

    def _gate(self, view: EstimateView, lp: Loop, joints: _Joints) -> bool:
        """The Mahalanobis gate; True when it decided the loop (accepted or rejected), False to pass it on.

        A loop the estimate already agrees with within the loop's own covariance needs no more: adding the
        estimate's uncertainty only widens the test (the innovation covariance is never smaller than the
        measurement's), and PCM's company is a weaker test than agreeing with the whole map. Most true loops
        end here without a marginal. The others are judged with the joint marginal of their two poses.
        """
        o = lp.oriented
        T_est = view.pose(o.key_new).between(view.pose(o.key_old))
        d2 = o.residual_d2(T_est)
        lp.numbers["residual_d2"] = d2
        chain = self._chain_covariance(o)
        if chain is not None:
            chain_d2 = gates.gate_d2(o.T_new_old, o.cov, T_est, chain)
            if np.isfinite(chain_d2) and "chain_d2" not in lp.numbers:  # a loop gated again counts once
                bisect.insort(self._chain_d2, chain_d2)
                self._noise = None
            lp.numbers["chain_d2"] = chain_d2
        lp.numbers["gate_scale"] = self.noise_scale
        limit = self.gate_threshold
        if d2 <= limit:
            self._accept(lp, LoopLayer.MAHALANOBIS, f"agrees with the estimate within its own covariance (d2 {d2:.2f})")
            return True
        if chain is not None:
            d2 = chain_d2
            span = abs(o.id_new - o.id_old)
            margin = 1.0 if span <= CHAIN_EXACT_SPAN else CHAIN_MARGIN
            if d2 > margin * limit:
                reason = (
                    f"d2 {d2:.1f} > {margin:g} x {limit:.1f} against the current estimate even"
                    " with the odometry chain's uncertainty"
                )
                lp.decide(LoopStatus.REJECTED, LoopLayer.MAHALANOBIS, reason)
                return True
            if 0 < self.cfg.joint_gate_max_span < span:
                # Far apart along one chain: the joint marginal costs a path through the Bayes tree (up to half a
                # second on sphere2500), and the loop waits for PCM and the consistency check either way.
                lp.numbers["joint_skipped_span"] = float(span)
                return False
        try:
            joint = joints(o.key_new, o.key_old)
        except RuntimeError as exc:  # an ill-conditioned marginal: leave the loop to PCM and the consistency check
            lp.numbers["mahalanobis_failed"] = 1.0
            log.debug("joint marginal failed for loop %d: %s", lp.loop_id, str(exc).strip().splitlines()[:1])
            return False
        d2 = gates.gate_d2(o.T_new_old, o.cov, T_est, gates.relative_covariance(T_est, joint))
        lp.numbers["mahalanobis_d2"] = d2
        if d2 > limit:
            reason = f"d2 {d2:.1f} > {limit:.1f} against the current estimate (joint marginal)"
            lp.decide(LoopStatus.REJECTED, LoopLayer.MAHALANOBIS, reason)
            return True
        return False

    def _pass(self, lp: Loop, layer: LoopLayer, reason: str) -> Loop:
        """A loop the layers let through: accepted, or with ``hold_groups`` held for the consistency check.

        Whatever gets this far disagrees with the estimate (it failed the gate's first test): it closes a drift,
        or it is false, and PCM's company cannot tell which when the false loops come in consistent groups or the
        covariances are loose (a false loop next to true ones passes their cycle test). Let into the live map, a
        false loop bends it, and the gate then refuses the true loops that follow; only the whole graph tells.
        """
        if self.hold_groups:
            return lp.decide(LoopStatus.HELD, layer, f"{reason}; held for the consistency check")
        return self._accept(lp, layer, reason)

    def _accept(self, lp: Loop, layer: LoopLayer, reason: str = "passed", scale: float | None = None) -> Loop:
        """Into the accepted set; ``scale``: the noise scale it was judged at (default: today's)."""
        o = lp.oriented
        lp.numbers["accept_scale"] = self.noise_scale if scale is None else scale
        self._accepted_scale = max(self._accepted_scale, lp.numbers["accept_scale"])
        bisect.insort(self._accepted.setdefault((o.robot_new, o.robot_old), []), lp, key=lambda x: x.oriented.id_new)
        return lp.decide(LoopStatus.ACCEPTED, layer, reason)

    def _unaccept(self, lp: Loop) -> None:
        o = lp.oriented
        group = self._accepted.get((o.robot_new, o.robot_old), [])
        self._accepted[(o.robot_new, o.robot_old)] = [x for x in group if x.loop_id != lp.loop_id]

    def reject_after_update(self, loops: list[Loop], reason: str) -> None:
        for lp in loops:
            self._unaccept(lp)
            lp.decide(LoopStatus.REJECTED, LoopLayer.POST_CHECK, reason)

    # -- the consistency check's verdicts ----------------------------------------------------------------

    def measured(self) -> list[Loop]:
        """What the consistency check weighs: loops with a measurement, decided or waiting for PCM's company (a
        lone loop closing a drift would otherwise wait until keyframes pass its window, or the session ends)."""
        pooled = {lp.loop_id for lp in self._pool}
        return [
            lp
            for lp in self.loops
            if lp.oriented is not None and (lp.status is not LoopStatus.PENDING or lp.loop_id in pooled)
        ]

    def retract(self, lp: Loop, reason: str) -> None:
        """Out of the graph (or, for a held loop, refused)."""
        self._unaccept(lp)
        lp.numbers["retractions"] = lp.numbers.get("retractions", 0.0) + (lp.status is LoopStatus.ACCEPTED)
        lp.decide(LoopStatus.REJECTED, LoopLayer.CONSISTENCY, reason)

    def reinstate(self, lp: Loop, reason: str, limit: float | None = None) -> None:
        """Into the graph: a refused loop the check finds consistent, a held or a pooled one it confirms.

        ``limit``: the check's threshold, which holds the noise scale at the check's request."""
        lp.numbers["reinstatements"] = lp.numbers.get("reinstatements", 0.0) + 1
        if lp.status is LoopStatus.PENDING:  # out of wherever it waits, or it would be decided again
            self._pool = [x for x in self._pool if x.loop_id != lp.loop_id]
            self._waiting = [x for x in self._waiting if x.loop_id != lp.loop_id]
            self._votes.pop(lp.loop_id, None)
        scale = None if limit is None else max(1.0, limit / self._gate_threshold)
        self._accept(lp, LoopLayer.CONSISTENCY, reason, scale)

    # -- pairwise consistency -----------------------------------------------------------------------------

    def _near(self, a: Loop, b: Loop) -> bool:
        """Both ends within the window along their trajectories (same robots on each side)."""
        oa, ob, w = a.oriented, b.oriented, self.cfg.pcm_window
        return (
            oa.robot_new == ob.robot_new
            and oa.robot_old == ob.robot_old
            and abs(oa.id_new - ob.id_new) <= w
            and abs(oa.id_old - ob.id_old) <= w
        )

    def _neighbours(self, lp: Loop) -> list[Loop]:
        """The accepted loops nearest to ``lp`` within the window, at most ``pcm_max_votes`` of them."""
        o, w = lp.oriented, self.cfg.pcm_window
        group = self._accepted.get((o.robot_new, o.robot_old), [])
        lo = bisect.bisect_left(group, o.id_new - w, key=lambda x: x.oriented.id_new)
        hi = bisect.bisect_right(group, o.id_new + w, key=lambda x: x.oriented.id_new)
        near = [x for x in group[lo:hi] if abs(x.oriented.id_old - o.id_old) <= w]
        near.sort(key=lambda x: abs(x.oriented.id_new - o.id_new) + abs(x.oriented.id_old - o.id_old))
        return near[: self.cfg.pcm_max_votes]

    def _segment(self, view: EstimateView, robot: str, key_i: int, id_i: int, key_j: int, id_j: int):
        """T_{i j} along ``robot``'s trajectory (from the estimate) and its odometry-compounded covariance."""
        lo, hi = min(id_i, id_j), max(id_i, id_j)
        a, b = self._chain.get((robot, lo)), self._chain.get((robot, hi))
        if robot not in self._branched and a is not None and b is not None and a[0] == b[0]:
            # One chain: the steps between two of its keyframes are the difference of two prefix sums (two lookups;
            # the walk below composes up to twice PCM's window of steps for each pair of loops it compares).
            (_, T_0lo, W_0lo), (_, T_0hi, W_0hi) = a, b
            A = T_0hi.inverse().AdjointMap()
            T, cov = T_0lo.between(T_0hi), A @ (W_0hi - W_0lo) @ A.T
        else:
            cov = np.zeros((6, 6))
            T = gtsam.Pose3()
            cur = lo
            while cur < hi:
                step = self._odometry.get((robot, cur))
                if step is None or step.to_id > hi:
                    return None
                T, cov = gates.compound(T, cov, step.T, step.cov)
                cur = step.to_id
        T_ij = view.pose(key_i).between(view.pose(key_j))
        if id_i > id_j:  # the chain ran j -> i: its covariance is that of T_{j i}
            cov = gates.inverse_covariance(T, cov)
        return T_ij, cov

    def _consistent(self, view: EstimateView, a: Loop, b: Loop) -> bool | None:
        """None when the pair cannot be compared (no odometry chain between their ends, or its arithmetic
        failed: a pair without a verdict, rather than a commit that fails)."""
        oa, ob = a.oriented, b.oriented
        try:
            seg_a = self._segment(view, oa.robot_new, oa.key_new, oa.id_new, ob.key_new, ob.id_new)
            seg_b = self._segment(view, oa.robot_old, ob.key_old, ob.id_old, oa.key_old, oa.id_old)
            if seg_a is None or seg_b is None:
                return None
            d2 = gates.cycle_d2(oa.T_new_old, oa.cov, seg_a, ob.T_new_old, ob.cov, seg_b)
        except Exception:  # noqa: BLE001
            log.exception("PCM could not compare loops %d and %d", a.loop_id, b.loop_id)
            return None
        return d2 <= self._pcm_threshold * self.noise_scale

    def _pair(self, view: EstimateView, a: Loop, b: Loop) -> bool | None:
        """PCM verdict between two pooled loops, computed once (a pool's pairs are asked at every commit)."""
        ids = (min(a.loop_id, b.loop_id), max(a.loop_id, b.loop_id))
        if ids not in self._pairs:
            self._pairs[ids] = self._consistent(view, a, b) if self._near(a, b) else None
        return self._pairs[ids]

    def _run_pcm(self, view: EstimateView) -> list[Loop]:
        decided: list[Loop] = []
        # 1. A loop next to accepted ones joins them if most of those agree with it, and is refused if most don't.
        still: list[Loop] = []
        for lp in self._pool:
            near = self._neighbours(lp)
            ids = tuple(x.loop_id for x in near)
            if self._votes.get(lp.loop_id) == ids:  # the same neighbours as at the last commit: the same verdict
                still.append(lp)
                continue
            self._votes[lp.loop_id] = ids
            votes = [self._consistent(view, lp, acc) for acc in near]
            yes, no = sum(v is True for v in votes), sum(v is False for v in votes)
            lp.numbers.update(pcm_agree=yes, pcm_disagree=no)
            if yes > no:
                decided.append(self._pass(lp, LoopLayer.PCM, f"consistent with {yes} of {yes + no} accepted loops"))
            elif no > yes:
                reason = f"inconsistent with {no} of {yes + no} accepted loops nearby"
                decided.append(lp.decide(LoopStatus.REJECTED, LoopLayer.PCM, reason))
            else:
                still.append(lp)
        self._pool = still
        # 2. Among the rest: the largest mutually consistent group is accepted once it is big enough.
        if self._pool_changed and len(self._pool) >= self.cfg.pcm_min_group:
            g = nx.Graph()
            g.add_nodes_from(range(len(self._pool)))
            for i in range(len(self._pool)):
                for j in range(i + 1, len(self._pool)):
                    if self._pair(view, self._pool[i], self._pool[j]):
                        g.add_edge(i, j)
            clique, size = nx.max_weight_clique(g, weight=None)
            if size >= self.cfg.pcm_min_group:
                members = set(clique)
                for i in sorted(members):
                    lp = self._pool[i]
                    lp.numbers["pcm_group"] = size
                    decided.append(self._pass(lp, LoopLayer.PCM, f"in a mutually consistent group of {size}"))
                self._pool = [lp for i, lp in enumerate(self._pool) if i not in members]
        self._pool_changed = False
        # 3. Loops whose neighbourhood has passed without forming a group are refused (judged at the newer end:
        # a loop arrives with its newer keyframe, and company can only come from keyframes after it).
        still = []
        for lp in self._pool:
            o = lp.oriented
            latest = self._latest.get(o.robot_new, o.id_new)
            if latest - o.id_new > self.cfg.pcm_window:
                reason = f"no group of {self.cfg.pcm_min_group} consistent loops within {self.cfg.pcm_window} keyframes"
                decided.append(lp.decide(LoopStatus.REJECTED, LoopLayer.PCM, reason))
            else:
                still.append(lp)
        self._pool = still
        live = {lp.loop_id for lp in self._pool}
        self._pairs = {ids: v for ids, v in self._pairs.items() if ids[0] in live and ids[1] in live}
        self._votes = {i: v for i, v in self._votes.items() if i in live}
        return decided

    def flush(self, view: EstimateView, same_frame=lambda robot_a, robot_b: True) -> list[Loop]:
        """At the end of a session: decide what can be, refuse the loops still waiting for company."""
        decided = self.decide(view, same_frame)
        for lp in self._pool + self._waiting:
            reason = "session ended before a consistent group formed"
            decided.append(lp.decide(LoopStatus.REJECTED, LoopLayer.PCM, reason))
        self._pool, self._waiting, self._pairs, self._votes = [], [], {}, {}
        return decided

    @property
    def pending(self) -> int:
        return len(self._pool) + len(self._waiting)
