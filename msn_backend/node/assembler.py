"""The assembler: what an accepted message adds to the graph, decided in one step and carried out in another.

:meth:`Assembler.plan` checks a message against what the graph holds (its keyframes, which source owns each
robot, what the key scheme can hold, a keyframe's descriptor and features) and returns the records it would add;
it may refuse, and changes nothing. :meth:`Assembler.apply` carries a plan out and cannot refuse. The backend
journals a message between the two, so a replay of the journal applies the same plans in the same order, and an
exception in bookkeeping can never come after a message is on disk.

It also owns the records waiting for a pose to hang from (:meth:`ready` hands them to the graph with initial
values) and the gauge of each robot: the first robot's prior fixes the map, a later robot's weak prior keeps its
graph solvable until an inter-robot factor joins it to that map (:meth:`join`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from factors.builders import anchor_record, pose3_from_msg, prior_record, record_from_prior, record_from_relative
from factors.covariance import isotropic
from factors.keys import KeyScheme, KeySchemeError
from factors.records import FactorKind, FactorRecord, Origin
from msn_backend import schema
from msn_backend.config import GraphConfig, MapperConfig
from msn_backend.errors import InputRejected
from msn_backend.loops.verify import FeatureSet
from msn_backend.schema import Keyframe, LoopCandidate, PosePrior, RelativeKind, RelativePose
from msn_backend.submaps.allocation import AllocationReason, Allocator


@dataclass
class KeyframeState:
    robot: str
    id: int
    key: int
    stamp_ns: int
    T_world_cam: schema.Pose
    descriptor: np.ndarray | None = None
    """Only between validation and the loop closer (see Backend._propose_loops)."""
    features: FeatureSet | None = None
    submap: tuple[int, AllocationReason] | None = None
    """The submap this keyframe opens (its anchor), decided when it is validated."""
    intrinsics: schema.Intrinsics | None = None
    """Only until the submap allocator has seen it (keyframes with images)."""


@dataclass(frozen=True)
class Plan:
    """What one message adds: its records (numbered from the assembler's next record id) and, for a new
    keyframe, its state."""

    msg: schema.InboundMessage
    records: list[FactorRecord]
    keyframe: KeyframeState | None = None


class KeyframeMissing(InputRejected):
    """The message refers to a keyframe the graph does not have (yet): not final; the caller decides how long
    it waits for it."""

    def __init__(self, msg: object, field: str, robot: str, kf_id: int):
        super().__init__(msg, field, f"unknown keyframe {robot}/{kf_id}", final=False)


class Assembler:
    def __init__(
        self,
        graph: GraphConfig,
        submaps: MapperConfig,
        *,
        trust_frontend_loops: bool,
        check_descriptor: Callable[[np.ndarray], None],
    ):
        """``check_descriptor`` raises ValueError for a descriptor the loop closer's index cannot take."""
        self.graph_cfg, self.submap_cfg = graph, submaps
        self.trust_frontend_loops = trust_frontend_loops
        self.check_descriptor = check_descriptor
        self.keys = KeyScheme()
        self.keyframes: dict[tuple[str, int], KeyframeState] = {}
        self.last_keyframe: dict[str, KeyframeState] = {}
        """Each robot's newest keyframe (in arrival order): where a restarted front-end carries on from."""
        self.owners: dict[str, str] = {}
        """Robot -> the source that sent its first keyframe: only it may send the robot's keyframes and odometry."""
        self.submap_anchors: dict[tuple[str, int], int] = {}
        """(robot, submap id) -> its anchor keyframe id."""
        self.waiting: list[FactorRecord] = []
        """Records with no endpoint in the graph yet."""
        self.next_record_id = 0
        self.joined: set[str] = set()
        """Robots tied to the first robot's map (their weak prior is gone)."""
        self._refused_keyframes: dict[tuple[str, int], str] = {}  # (robot, id) -> why (what refers to it is refused)
        self._robots_with_prior: set[str] = set()
        self._weak_priors: dict[str, int] = {}  # robot -> record id of its weak gauge prior
        self._robot_links: set[tuple[str, str]] = set()
        self._allocators: dict[str, Allocator] = {}  # per robot, for keyframes with images (neural submaps)

    # -- plan: may refuse, changes nothing ----------------------------------------------------------------

    def plan(self, msg: schema.InboundMessage) -> Plan:
        """The records ``msg`` adds. Raises :class:`InputRejected` (:class:`KeyframeMissing` for a keyframe that
        may still come) and changes no state."""
        try:
            if isinstance(msg, Keyframe):
                return self._plan_keyframe(msg)
            if isinstance(msg, RelativePose):
                return self._plan_relative(msg)
            if isinstance(msg, PosePrior):
                kf = self.keyframe(msg, msg.robot, msg.id, "id")
                return Plan(msg, [record_from_prior(self.next_record_id, msg, kf.key)])
            if isinstance(msg, LoopCandidate):
                self.keyframe(msg, msg.robot, msg.query_id, "query_id")
                self.keyframe(msg, msg.match_robot or msg.robot, msg.match_id, "match_id")
                return Plan(msg, [])
        except KeySchemeError as exc:  # an id or a robot the key scheme cannot hold (e.g. nanosecond ids)
            raise InputRejected(msg, "id", str(exc)) from exc
        raise InputRejected(msg, "type", f"unsupported message type {type(msg).__name__}")

    def keyframe(self, msg: object, robot: str, kf_id: int, field: str) -> KeyframeState:
        """The keyframe ``msg`` refers to in ``field``, or a refusal: for good if its keyframe was refused."""
        kf = self.keyframes.get((robot, kf_id))
        if kf is not None:
            return kf
        refused = self._refused_keyframes.get((robot, kf_id))
        if refused is not None:
            raise InputRejected(msg, field, f"keyframe {robot}/{kf_id} was refused (as {refused})")
        raise KeyframeMissing(msg, field, robot, kf_id)

    def _plan_keyframe(self, msg: Keyframe) -> Plan:
        g = self.graph_cfg
        existing = self.keyframes.get((msg.robot, msg.id))
        if existing is not None:
            if existing.stamp_ns == msg.stamp_ns and existing.T_world_cam == msg.T_world_cam:
                return Plan(msg, [])
            raise InputRejected(msg, "id", f"keyframe {msg.robot}/{msg.id} already exists with different content")
        key = self.keys.peek_pose(msg.robot, msg.id)  # the robot's label is handed out once it is accepted
        owner = self.owners.get(msg.robot)
        if owner is not None and owner != msg.source:
            raise InputRejected(
                msg, "source", f"robot {msg.robot}'s keyframes come from source {owner}, not {msg.source} "
                "(give this front-end a robot name of its own)",
            )  # fmt: skip
        kf = KeyframeState(msg.robot, msg.id, key, msg.stamp_ns, msg.T_world_cam)
        # What loop closure will need from it, checked now: nothing may fail after the message is journaled.
        try:
            if msg.descriptor is not None:
                kf.descriptor = msg.descriptor.to_numpy()
                self.check_descriptor(kf.descriptor)
        except ValueError as exc:
            raise InputRejected(msg, "descriptor", str(exc)) from None
        try:
            if msg.features is not None:
                kf.features = FeatureSet.from_msg(msg.features, msg.intrinsics)
        except ValueError as exc:
            raise InputRejected(msg, "features", str(exc)) from None
        records = []
        if msg.robot not in self._robots_with_prior:
            # The first keyframe of each robot fixes its gauge. A later robot's prior goes once a loop joins it
            # to the first robot's map (join); until then it only keeps its graph solvable.
            first = not self._robots_with_prior
            cov = (
                isotropic(g.prior_sigma_rot, g.prior_sigma_trans)
                if first
                else isotropic(g.other_robot_prior_sigma, g.other_robot_prior_sigma)
            )
            origin = Origin(msg.source, msg.seq, "Keyframe", msg.robot)
            records.append(prior_record(self.next_record_id, key, msg.T_world_cam, cov, origin=origin))
        records += self._anchor_records(msg, kf, self.next_record_id + len(records))
        return Plan(msg, records, kf)

    def _plan_relative(self, msg: RelativePose) -> Plan:
        (ra, ia), (rb, ib) = schema.endpoints(msg)
        a = self.keyframe(msg, ra, ia, "from_id")
        b = self.keyframe(msg, rb, ib, "to_id")
        owner = self.owners.get(ra)
        if msg.kind is RelativeKind.ODOMETRY and owner != msg.source:
            raise InputRejected(
                msg, "source", f"odometry of robot {ra} comes from source {owner}, not {msg.source} "
                "(other sources may send loops)",
            )  # fmt: skip
        if msg.kind is RelativeKind.LOOP and not self.trust_frontend_loops:
            return Plan(msg, [])  # the loop closer decides on it
        g = self.graph_cfg
        record = record_from_relative(self.next_record_id, msg, a.key, b.key, g.loop_kernel, g.loop_kernel_param)
        return Plan(msg, [record])

    def _new_allocator(self) -> Allocator:
        c = self.submap_cfg
        return Allocator(c.delta_dist, c.delta_vis, c.half_extent_m, c.far_m)

    def _anchor_records(self, msg: Keyframe, kf: KeyframeState, record_id: int) -> list[FactorRecord]:
        """A keyframe with an image that opens a submap anchors it: the ``s`` node, tied by a tight factor.

        Decided here, from the tracking poses of the robot's keyframes in arrival order, so a journal replay
        makes the same submaps. Pose-only keyframes (a pose graph) never make submaps."""
        if msg.rgb is None or msg.intrinsics is None:
            return []
        kf.intrinsics = msg.intrinsics
        allocator = self._allocators.get(msg.robot)
        if allocator is None:
            allocator = self._new_allocator()  # a new robot's: apply makes and keeps its own
        reason = allocator.decide(msg.intrinsics, pose3_from_msg(msg.T_world_cam).matrix())
        if reason is None:
            return []
        kf.submap = (allocator.count, reason)
        sigma = self.submap_cfg.anchor_sigma
        identity = schema.Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])
        origin = Origin(msg.source, msg.seq, "Keyframe", msg.robot)
        key_submap = self.keys.peek_submap(msg.robot, allocator.count)
        return [anchor_record(record_id, kf.key, key_submap, identity, isotropic(sigma, sigma), origin=origin)]

    # -- apply: cannot refuse -----------------------------------------------------------------------------

    def apply(self, plan: Plan) -> None:
        """Carry out a plan of :meth:`plan`, made against the state as it still is."""
        msg, kf, records = plan.msg, plan.keyframe, plan.records
        assert not records or records[0].id == self.next_record_id, "a plan is applied as it was made"
        if kf is not None:
            self.keys.label(kf.robot)  # a new robot's label, now that its first keyframe is in
            self.owners.setdefault(kf.robot, msg.source)
            self.keyframes[(kf.robot, kf.id)] = kf
            self.last_keyframe[kf.robot] = kf
            self._allocate(kf)
            if records and records[0].kind is FactorKind.PRIOR:  # the gauge prior of a robot's first keyframe
                if self._robots_with_prior:
                    self._weak_priors[kf.robot] = records[0].id
                else:
                    self.joined.add(kf.robot)
                self._robots_with_prior.add(kf.robot)
        self.waiting.extend(records)
        self.next_record_id += len(records)

    def _allocate(self, kf: KeyframeState) -> None:
        if kf.intrinsics is None:
            return
        allocator = self._allocators.get(kf.robot)
        if allocator is None:
            allocator = self._allocators[kf.robot] = self._new_allocator()
        decision = allocator.add(kf.id, kf.intrinsics, pose3_from_msg(kf.T_world_cam).matrix())
        kf.intrinsics = None
        assert (decision.reason is None) == (kf.submap is None)
        if kf.submap is not None:
            self.submap_anchors[(kf.robot, decision.submap_id)] = kf.id

    def refuse_keyframe(self, robot: str, kf_id: int, by: str) -> None:
        """A keyframe refused for good (``by``: its message): what refers to it is refused too."""
        self._refused_keyframes.setdefault((robot, kf_id), by)

    def take_id(self) -> int:
        """The next record id, for a record the backend makes itself (a loop the closer accepted)."""
        self.next_record_id += 1
        return self.next_record_id - 1

    def enqueue(self, records: list[FactorRecord]) -> None:
        """Records that enter the graph with the next update (numbered by :meth:`take_id`)."""
        self.waiting.extend(records)

    # -- into the graph -----------------------------------------------------------------------------------

    def ready(
        self, has_key: Callable[[int], bool], pose: Callable[[int], gtsam.Pose3]
    ) -> tuple[list[FactorRecord], dict[int, gtsam.Pose3]]:
        """Records that can enter the graph now, and initial values for their new keys.

        A new key is initialized by composing a between-factor measurement with an endpoint that already has
        a value (the current estimate, or a value made earlier in this batch), so odometry chains and records
        that arrived out of order all resolve.
        """
        values: dict[int, gtsam.Pose3] = {}

        def known(k: int) -> bool:
            return k in values or has_key(k)

        def value(k: int) -> gtsam.Pose3 | None:
            if k in values:
                return values[k]
            return pose(k) if has_key(k) else None

        ready: list[FactorRecord] = []
        waiting = self.waiting
        progress = True
        while waiting and progress:
            progress = False
            still: list[FactorRecord] = []
            for r in waiting:
                if not r.is_between:
                    if not known(r.keys[0]):
                        values[r.keys[0]] = pose3_from_msg(r.measurement)
                    ready.append(r)
                    progress = True
                    continue
                ka, kb = r.keys
                if known(ka) and known(kb):
                    ready.append(r)  # both ends known (a loop closure): no estimate needed
                    progress = True
                    continue
                va, vb = value(ka), value(kb)
                if va is None and vb is None:
                    still.append(r)
                    continue
                T = pose3_from_msg(r.measurement)
                if vb is None:
                    values[kb] = va.compose(T)
                else:
                    values[ka] = vb.compose(T.inverse())
                ready.append(r)
                progress = True
            waiting = still
        self.waiting = waiting
        ready.sort(key=lambda r: r.id)
        return ready, values

    def same_frame(self, robot_a: str, robot_b: str) -> bool:
        """Whether two robots' poses are in one frame (the same robot, or both joined to the map)."""
        return robot_a == robot_b or (robot_a in self.joined and robot_b in self.joined)

    def join(self, ready: list[FactorRecord]) -> tuple[list[FactorRecord], list[int], list[str]]:
        """Drop the weak gauge prior of every robot that inter-robot factors now tie to the first robot's map.

        The weak prior only keeps a lone robot's graph solvable; once a loop places it in the shared map, the
        prior would just pull it towards its own arbitrary start. Returns ``ready`` without those priors, their
        record ids (to remove where they are already in the graph) and the robots that joined.
        """
        for r in ready:
            if r.is_between:
                ra, rb = self.keys.decode(r.keys[0])[1], self.keys.decode(r.keys[1])[1]
                if ra != rb:
                    self._robot_links.add((ra, rb))
        if not self._robot_links or not self.joined:
            return ready, [], []
        component = set(self.joined)
        grew = True
        while grew:
            grew = False
            for a, b in self._robot_links:
                if (a in component) != (b in component):
                    component |= {a, b}
                    grew = True
        drop = [self._weak_priors.pop(robot) for robot in component - self.joined if robot in self._weak_priors]
        newly = sorted(component - self.joined)
        self.joined = component
        dropped = set(drop)
        return [r for r in ready if r.id not in dropped], drop, newly
