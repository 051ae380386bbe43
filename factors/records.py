"""Factor records: the source of truth of the graph.

Every factor is first written as a record (kind, keys, measurement, noise, kernel, origin). Records are
journaled, snapshotted, exported and inspected; GTSAM factor objects are a cache rebuilt from them.
"""

from __future__ import annotations

import enum

import msgspec

from msn_backend.schema import Pose


class FactorKind(enum.StrEnum):
    PRIOR = "prior"
    ODOMETRY = "odometry"
    LOOP = "loop"
    SUBMAP_ANCHOR = "submap_anchor"
    SUBMAP_RELATION = "submap_relation"
    DAMPING = "damping"
    """Weak prior the graph core adds itself to recover from an indeterminant linear system."""


class RobustKernelKind(enum.StrEnum):
    NONE = "none"
    HUBER = "huber"
    CAUCHY = "cauchy"
    DCS = "dcs"


class Origin(msgspec.Struct, frozen=True):
    """Which inbound message a record came from (empty source for records the backend made itself)."""

    source: str = ""
    seq: int = -1
    message: str = ""
    robot: str = ""


NO_ORIGIN = Origin()


class FactorRecord(msgspec.Struct, frozen=True):
    id: int
    """Record id, unique and increasing within a session."""
    kind: FactorKind
    keys: list[int]
    """GTSAM keys: [x] for priors, [from, to] for between factors (measurement is T_from_to)."""
    measurement: Pose
    covariance: list[float]
    """6x6 row-major, GTSAM tangent order [rot, trans]."""
    kernel: RobustKernelKind = RobustKernelKind.NONE
    kernel_param: float = 0.0
    origin: Origin = NO_ORIGIN

    @property
    def is_between(self) -> bool:
        return len(self.keys) == 2
