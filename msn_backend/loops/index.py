"""Global-descriptor index for place recognition (cosine similarity, exact, numpy).

Exact search over a contiguous float32 matrix: one matrix-vector product per query. At 100k keyframes of 256
dimensions that is 25.6 M multiply-adds, a few milliseconds, so an approximate index would buy little and
cost determinism.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlaceMatch:
    robot: str
    kf_id: int
    score: float
    """Cosine similarity to the query."""


class DescriptorIndex:
    def __init__(self, dim: int | None = None, capacity: int = 1024):
        self.dim = dim
        self._vectors = np.zeros((capacity, dim or 1), dtype=np.float32)
        self._robot_of = np.zeros(capacity, dtype=np.int32)  # index into self._robots
        self._kf_ids = np.zeros(capacity, dtype=np.int64)
        self._rank = np.zeros(capacity, dtype=np.int64)  # position among its robot's keyframes
        self._robots: list[str] = []
        self._robot_index: dict[str, int] = {}
        self._count_per_robot: list[int] = []
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def check(self, descriptor: np.ndarray) -> None:
        """Raise ValueError for a descriptor the index could not take (so a caller can refuse it up front)."""
        d = np.asarray(descriptor, dtype=np.float32).ravel()
        if self.dim is not None and d.size != self.dim:
            raise ValueError(f"descriptor has {d.size} dimensions, the index holds {self.dim}")
        norm = float(np.linalg.norm(d))
        if not np.isfinite(norm) or norm == 0.0:
            raise ValueError("descriptor must be finite and non-zero")

    def _check(self, descriptor: np.ndarray) -> np.ndarray:
        d = np.asarray(descriptor, dtype=np.float32).ravel()
        if self.dim is None:
            self.dim = d.size
            self._vectors = np.zeros((self._vectors.shape[0], d.size), dtype=np.float32)
        if d.size != self.dim:
            raise ValueError(f"descriptor has {d.size} dimensions, the index holds {self.dim}")
        norm = float(np.linalg.norm(d))
        if not np.isfinite(norm) or norm == 0.0:
            raise ValueError("descriptor must be finite and non-zero")
        return d / norm

    def add(self, robot: str, kf_id: int, descriptor: np.ndarray) -> None:
        d = self._check(descriptor)
        if self.size == self._vectors.shape[0]:  # amortized doubling
            grow = self._vectors.shape[0]
            self._vectors = np.vstack([self._vectors, np.zeros_like(self._vectors)])
            self._robot_of = np.concatenate([self._robot_of, np.zeros(grow, dtype=np.int32)])
            self._kf_ids = np.concatenate([self._kf_ids, np.zeros(grow, dtype=np.int64)])
            self._rank = np.concatenate([self._rank, np.zeros(grow, dtype=np.int64)])
        r = self._robot_index.get(robot)
        if r is None:
            r = self._robot_index[robot] = len(self._robots)
            self._robots.append(robot)
            self._count_per_robot.append(0)
        i = self.size
        self._vectors[i] = d
        self._robot_of[i] = r
        self._kf_ids[i] = kf_id
        self._rank[i] = self._count_per_robot[r]
        self._count_per_robot[r] += 1
        self.size += 1

    def query(
        self, robot: str, descriptor: np.ndarray, *, k: int, min_score: float, temporal_gap: int
    ) -> list[PlaceMatch]:
        """Top-k keyframes with cosine >= min_score, leaving out the last ``temporal_gap`` of ``robot``'s own."""
        if self.size == 0 or k <= 0:
            return []
        d = self._check(descriptor)
        scores = self._vectors[: self.size] @ d
        r = self._robot_index.get(robot)
        if r is not None and temporal_gap > 0:
            recent = (self._robot_of[: self.size] == r) & (
                self._rank[: self.size] >= self._count_per_robot[r] - temporal_gap
            )
            scores = np.where(recent, -np.inf, scores)
        eligible = np.flatnonzero(scores >= min_score)
        if eligible.size == 0:
            return []
        top = eligible[np.argsort(-scores[eligible], kind="stable")[:k]]
        return [PlaceMatch(self._robots[self._robot_of[i]], int(self._kf_ids[i]), float(scores[i])) for i in top]
