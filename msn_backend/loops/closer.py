"""Loop closure: place recognition, verification and the layered outlier rejection, one decision per loop.

Pure orchestration over the pure parts (index, verify, gates). The backend feeds it keyframes and front-end
loops at submit time and asks it for decisions at commit time, when both ends of a loop have an estimate.
Every loop ends as one :class:`Loop` with the layer and the numbers that decided it, for events and the audit.
"""

from __future__ import annotations

import enum
import zlib
from dataclasses import dataclass, field
from typing import Protocol

import gtsam
import networkx as nx
import numpy as np

from factors.records import Origin
from msn_backend.config import LoopConfig
from msn_backend.loops import gates
from msn_backend.loops.index import DescriptorIndex
from msn_backend.loops.verify import FeatureSet, verify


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


class LoopLayer(enum.StrEnum):
    VERIFICATION = "verification"
    MAHALANOBIS = "mahalanobis"
    PCM = "pcm"
    POST_CHECK = "post_check"
    NONE = "none"
    """Accepted with every rejection layer switched off."""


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

    def decide(self, status: LoopStatus, layer: LoopLayer, reason: str) -> Loop:
        self.status, self.layer, self.reason = status, layer, reason
        return self


class EstimateView(Protocol):
    """What the closer reads from the graph."""

    def has_key(self, key: int) -> bool: ...
    def pose(self, key: int) -> gtsam.Pose3: ...
    def marginal_covariance(self, key: int) -> np.ndarray: ...


@dataclass
class _Step:
    to_id: int
    T: gtsam.Pose3
    cov: np.ndarray


class LoopCloser:
    def __init__(self, cfg: LoopConfig):
        self.cfg = cfg
        self.index = DescriptorIndex()
        self.features: dict[tuple[str, int], FeatureSet] = {}
        self.loops: list[Loop] = []
        self._waiting: list[Loop] = []  # proposed, not yet gated (an end has no estimate yet)
        self._pool: list[Loop] = []  # gated, waiting for consistent company (PCM)
        self._accepted: list[Loop] = []
        self._odometry: dict[tuple[str, int], _Step] = {}  # (robot, from_id) -> next step of its chain
        self._latest: dict[str, int] = {}  # newest keyframe id per robot
        self._pcm_threshold = gates.chi2_threshold(cfg.pcm_p)
        self._gate_threshold = gates.chi2_threshold(cfg.mahalanobis_p)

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
        self._waiting.append(loop)
        return loop

    def note_odometry(self, robot: str, from_id: int, to_id: int, T: gtsam.Pose3, cov: np.ndarray) -> None:
        if to_id > from_id:
            self._odometry[(robot, from_id)] = _Step(to_id, T, np.asarray(cov, dtype=float).reshape(6, 6))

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
        self._waiting.append(loop)
        return loop

    # -- decisions (commit time) --------------------------------------------------------------------------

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
        fresh: list[Loop] = []
        for lp in ready:
            if self.cfg.mahalanobis and same_frame(lp.robot_from, lp.robot_to):
                Ta, Tb = view.pose(lp.key_from), view.pose(lp.key_to)
                T_est = Ta.between(Tb)
                cov_est = gates.relative_covariance(
                    T_est, view.marginal_covariance(lp.key_from), view.marginal_covariance(lp.key_to)
                )
                d2 = gates.gate_d2(lp.T_from_to, lp.covariance, T_est, cov_est)
                lp.numbers["mahalanobis_d2"] = d2
                if d2 > self._gate_threshold:
                    reason = f"d2 {d2:.1f} > {self._gate_threshold:.1f} against the current estimate"
                    decided.append(lp.decide(LoopStatus.REJECTED, LoopLayer.MAHALANOBIS, reason))
                    continue
            if not self.cfg.pcm:
                decided.append(self._accept(lp, LoopLayer.NONE if not self.cfg.mahalanobis else LoopLayer.MAHALANOBIS))
                continue
            fresh.append(lp)
        if self.cfg.pcm:
            self._pool.extend(fresh)
            decided += self._run_pcm(view)
        return decided

    def _accept(self, lp: Loop, layer: LoopLayer, reason: str = "passed") -> Loop:
        self._accepted.append(lp)
        return lp.decide(LoopStatus.ACCEPTED, layer, reason)

    def reject_after_update(self, loops: list[Loop], reason: str) -> None:
        ids = {lp.loop_id for lp in loops}
        self._accepted = [lp for lp in self._accepted if lp.loop_id not in ids]
        for lp in loops:
            lp.decide(LoopStatus.REJECTED, LoopLayer.POST_CHECK, reason)

    # -- pairwise consistency -----------------------------------------------------------------------------

    def _comparable(self, a: Loop, b: Loop) -> bool:
        w = self.cfg.pcm_window
        return (
            a.robot_from == b.robot_from
            and a.robot_to == b.robot_to
            and abs(a.id_from - b.id_from) <= w
            and abs(a.id_to - b.id_to) <= w
        )

    def _segment(self, view: EstimateView, robot: str, key_i: int, id_i: int, key_j: int, id_j: int):
        """T_{i j} along ``robot``'s trajectory (from the estimate) and its odometry-compounded covariance."""
        lo, hi = min(id_i, id_j), max(id_i, id_j)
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
        """None when the pair cannot be compared (no odometry chain between their ends)."""
        seg_a = self._segment(view, a.robot_from, a.key_from, a.id_from, b.key_from, b.id_from)
        seg_b = self._segment(view, a.robot_to, b.key_to, b.id_to, a.key_to, a.id_to)
        if seg_a is None or seg_b is None:
            return None
        d2 = gates.cycle_d2(a.T_from_to, a.covariance, seg_a, b.T_from_to, b.covariance, seg_b)
        return d2 <= self._pcm_threshold

    def _run_pcm(self, view: EstimateView) -> list[Loop]:
        decided: list[Loop] = []
        # 1. A loop next to accepted ones joins them if most of those agree with it, and is refused if most don't.
        still: list[Loop] = []
        for lp in self._pool:
            votes = [self._consistent(view, lp, acc) for acc in self._accepted if self._comparable(lp, acc)]
            yes, no = sum(v is True for v in votes), sum(v is False for v in votes)
            lp.numbers.update(pcm_agree=yes, pcm_disagree=no)
            if yes > no:
                decided.append(self._accept(lp, LoopLayer.PCM, f"consistent with {yes} of {yes + no} accepted loops"))
            elif no > yes:
                reason = f"inconsistent with {no} of {yes + no} accepted loops nearby"
                decided.append(lp.decide(LoopStatus.REJECTED, LoopLayer.PCM, reason))
            else:
                still.append(lp)
        self._pool = still
        # 2. Among the rest: the largest mutually consistent group is accepted once it is big enough.
        if len(self._pool) >= self.cfg.pcm_min_group:
            g = nx.Graph()
            g.add_nodes_from(range(len(self._pool)))
            for i in range(len(self._pool)):
                for j in range(i + 1, len(self._pool)):
                    a, b = self._pool[i], self._pool[j]
                    if self._comparable(a, b) and self._consistent(view, a, b):
                        g.add_edge(i, j)
            clique, size = nx.max_weight_clique(g, weight=None)
            if size >= self.cfg.pcm_min_group:
                members = set(clique)
                for i in sorted(members):
                    lp = self._pool[i]
                    lp.numbers["pcm_group"] = size
                    decided.append(self._accept(lp, LoopLayer.PCM, f"in a mutually consistent group of {size}"))
                self._pool = [lp for i, lp in enumerate(self._pool) if i not in members]
        # 3. Loops whose neighbourhood has passed without forming a group are refused.
        still = []
        for lp in self._pool:
            latest = self._latest.get(lp.robot_from, lp.id_from)
            if latest - lp.id_from > self.cfg.pcm_window:
                reason = f"no group of {self.cfg.pcm_min_group} consistent loops within {self.cfg.pcm_window} keyframes"
                decided.append(lp.decide(LoopStatus.REJECTED, LoopLayer.PCM, reason))
            else:
                still.append(lp)
        self._pool = still
        return decided

    def flush(self, view: EstimateView, same_frame=lambda robot_a, robot_b: True) -> list[Loop]:
        """At the end of a session: decide what can be, refuse the loops still waiting for company."""
        decided = self.decide(view, same_frame)
        for lp in self._pool + self._waiting:
            reason = "session ended before a consistent group formed"
            decided.append(lp.decide(LoopStatus.REJECTED, LoopLayer.PCM, reason))
        self._pool, self._waiting = [], []
        return decided

    @property
    def pending(self) -> int:
        return len(self._pool) + len(self._waiting)
