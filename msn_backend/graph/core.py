"""iSAM2 wrapper fed with factor records.

Pure core: no Zenoh, no files. One :meth:`GraphCore.update` per batch. Records are the source of truth; the
iSAM2 object is a cache that :meth:`GraphCore.rebuild` recreates from them, which is also how the core
recovers from an ``IndeterminantLinearSystemException`` (with a damping prior near the failing key) and how
a batch refinement result re-seeds it.
"""

from __future__ import annotations

import logging
import re
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors.builders import msg_from_pose3, prior_record, to_gtsam
from factors.records import FactorKind, FactorRecord, Origin
from msn_backend.config import GraphConfig
from msn_backend.errors import first_line

log = logging.getLogger(__name__)

_INDETERMINANT_RE = re.compile(r"near variable\s*\n?\s*(\d+)")
MAX_RECOVERIES_PER_UPDATE = 8
MARGINAL_MAX_NEW_KEYS = 4
"""Up to this many new keys per update, each one's estimate comes from its marginal. A backlog batch adds a
chain of keys reaching deep below the root, and one back-substitution serves them all for less (parking-garage:
marginals cost a third of the back-substitutions at 2 keys per update, as much at 8, three times as much at 32)."""
_NO_PARENTS = gtsam.VectorValues()
RECENT_KEYS = 10
"""A rebuild orders the keys the last updates added last, as iSAM2's incremental ordering does: the next poses
attach to them, and with them at the root an update re-eliminates only the top of the tree. (sphere2500 rebuilt
at 1500, 1800 and 2100 poses: the next 300 updates took 3.1, 2.9 and 5.1 s; with a plain COLAMD ordering 3.7,
5.1 and 9.0 s; without the rebuild 5.5, 6.3 and 6.9 s. Any count from 6 to 16 gained, in no clear order.)"""
REORDER_BASELINE_UPDATES = 20
"""Updates after a rebuild whose mean count of re-eliminated variables is the baseline for the reorder rule."""


class GraphCoreError(RuntimeError):
    """An update the graph cannot take; the graph is as it was before it."""


class GraphCoreBroken(RuntimeError):
    """The graph's state is lost (a broken invariant): the process should stop and be resumed from its journal."""


@dataclass
class UpdateResult:
    version: int
    added_records: list[int]
    removed_records: list[int]
    duration_s: float
    recoveries: list[int] = field(default_factory=list)
    """Keys near which an indeterminant system was damped during this update."""
    new_keys: list[int] = field(default_factory=list)
    """Keys that entered the graph with this update."""
    reeliminated: int = 0
    """Variables iSAM2 re-eliminated (what an update costs, roughly)."""


@dataclass
class Changes:
    """What moved since the previous :meth:`GraphCore.changes` call."""

    version: int
    moved: list[int]
    """Keys already reported before whose estimate moved more than ``change_tolerance`` (a superset)."""
    new: list[int]
    """Keys that entered the graph since the previous call."""


def isam2_params(cfg: GraphConfig) -> gtsam.ISAM2Params:
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(cfg.isam2.relinearize_threshold)
    p.relinearizeSkip = cfg.isam2.relinearize_skip
    p.setFactorization(cfg.isam2.factorization.value)
    p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(cfg.isam2.wildfire_threshold))
    return p


def indeterminant_key(exc: BaseException) -> int | None:
    """The key GTSAM names in an IndeterminantLinearSystemException, or None for other errors."""
    text = str(exc)
    if "Indeterminant linear system" not in text and "Indeterminate linear system" not in text:
        return None
    m = _INDETERMINANT_RE.search(text)
    return int(m.group(1)) if m else None


class GraphCore:
    def __init__(self, cfg: GraphConfig):
        self.cfg = cfg
        self.version = 0
        self._records: dict[int, FactorRecord] = {}
        self._slot: dict[int, int] = {}  # record id -> iSAM2 factor index
        self._isam = gtsam.ISAM2(isam2_params(cfg))
        # Sorted keys of the graph (iSAM2's delta block order) in a buffer that doubles, so a stream of
        # new keys costs amortized O(1) per key, not a copy of every key per update.
        self._key_buf = np.zeros(64, dtype=np.uint64)
        self._nkeys = 0
        self._recent: deque[int] = deque(maxlen=RECENT_KEYS)  # the keys the last updates added, oldest first
        # Keys and iSAM2 delta at the previous changes() call: one vector diff finds what moved since, so
        # updates nobody publishes cost nothing, and a burst of updates costs one diff.
        self._mark_keys = np.zeros(0, dtype=np.uint64)
        self._mark_delta = np.zeros((0, 6))
        self._rebuilt_since_mark = False
        self._next_damping_id = -1  # damping records use negative ids, apart from input records
        # Keys the last update added, at their linearization point: iSAM2 never relinearizes a key in the update
        # that adds it. Their estimate is that point retracted by the mean of their marginal, which the Bayes
        # tree gives from the cliques near its root (the new keys sit there), not from a back-substitution.
        self._fresh: dict[int, gtsam.Pose3] = {}
        # Poses asked for since the estimate last changed: one update's loops share their newer end, and the gate,
        # the post-check and the outputs each ask for it. Cleared wherever _fresh is.
        self._poses: dict[int, gtsam.Pose3] = {}
        self._pinned: gtsam.Values | None = None  # see _pin_if_better
        # The reorder rule (see _reorder_due): re-eliminations right after the last rebuild, and the excess since.
        self._baseline: list[int] = []
        self._excess = 0.0
        self.reorders = 0
        self.removed: list[FactorRecord] = []
        self.recoveries = 0

    # -- queries ------------------------------------------------------------------------------------------

    @property
    def records(self) -> list[FactorRecord]:
        """Active records in insertion order."""
        return list(self._records.values())

    def record(self, record_id: int) -> FactorRecord | None:
        """The active record of that id (None: removed, or never added)."""
        return self._records.get(record_id)

    def has_key(self, key: int) -> bool:
        return self._isam.valueExists(key)

    def pose(self, key: int) -> gtsam.Pose3:
        """The estimate of one pose.

        For a key the last update added, the exact solution from its marginal (0.05 ms). Any other key pays
        iSAM2's back-substitution of every clique the updates since the last one touched; a stream that only
        asks for its newest pose (to initialize the next one, to publish it) leaves that work to the
        relinearization steps, which do it once for ten updates, or to :meth:`settle` when there is time.
        """
        T = self._poses.get(key)
        if T is not None:
            return T
        if self._pinned is not None:
            return self._pinned.atPose3(key)
        theta = self._fresh.get(key) if len(self._fresh) <= MARGINAL_MAX_NEW_KEYS else None
        if theta is None:
            T = self._isam.calculateEstimatePose3(key)
        else:
            T = theta.retract(self._isam.marginalFactor(key).solve(_NO_PARENTS).at(key))
        self._poses[key] = T
        return T

    def settle(self) -> None:
        """Run iSAM2's pending back-substitution now, for a caller with time to spare.

        Updates leave it pending (see :meth:`pose`); otherwise the next relinearization step does it for every
        update since, on that update's critical path (about 12 ms each on sphere2500), and so does the next
        :meth:`estimate`. When nothing is pending it costs next to nothing.
        """
        if self._nkeys:
            self._isam.calculateEstimatePose3(int(self._key_buf[0]))  # getDelta() in C++, without copying delta

    def marginal_covariance(self, key: int) -> np.ndarray:
        """6x6 marginal covariance of a pose in its tangent space ([rot, trans]), from iSAM2's Bayes tree."""
        return np.asarray(self._isam.marginalCovariance(key))

    def joint_marginal_covariance(self, key_a: int, key_b: int) -> np.ndarray:
        """12x12 joint marginal covariance of two poses, blocks in the order (a, b), from iSAM2's Bayes tree."""
        return np.asarray(self._isam.jointMarginalCovariance([key_a, key_b]).fullMatrix())

    def joint_marginal_covariances(self, pairs: list[tuple[int, int]]) -> list[np.ndarray]:
        """:meth:`joint_marginal_covariance` of several pairs from one query over all their keys: a query's cost
        is the Bayes tree's paths between the keys, which the loops of one burst share (at 6,000 poses, 34.3 ms
        for two keys and 34.9 ms for six)."""
        jm = self._isam.jointMarginalCovariance(sorted({k for pair in pairs for k in pair}))
        return [np.block([[jm.at(a, a), jm.at(a, b)], [jm.at(b, a), jm.at(b, b)]]) for a, b in pairs]

    def factor_graph(self) -> gtsam.NonlinearFactorGraph:
        """iSAM2's factors: exactly the active records (removed slots are null, which GTSAM skips).

        The live graph, not a copy: read it (batch solvers copy what they keep), never add to it.
        """
        return self._isam.getFactorsUnsafe()

    @property
    def damping(self) -> list[int]:
        """Ids of the damping priors in the graph (the core's own records, from recoveries)."""
        return [rid for rid, r in self._records.items() if r.kind is FactorKind.DAMPING]

    def measured_records(self) -> list[FactorRecord]:
        """:attr:`records` without the damping priors: what was measured."""
        return [r for r in self._records.values() if r.kind is not FactorKind.DAMPING]

    def measured_graph(self) -> gtsam.NonlinearFactorGraph:
        """iSAM2's factors without the damping priors: the graph of what was measured, for batch solves and
        the errors a session reports (a damping prior is the solver's crutch, not a measurement)."""
        if not self.damping:
            return self.factor_graph()
        return self._graph_of(self.measured_records())

    def measured_error(self, values: gtsam.Values | None = None) -> float:
        """:meth:`error` of the measured factors only (see :meth:`measured_graph`)."""
        return self.measured_graph().error(self.estimate() if values is None else values)

    def estimate(self) -> gtsam.Values:
        if self._pinned is not None:
            return gtsam.Values(self._pinned)
        return self._isam.calculateEstimate()

    @property
    def _keys(self) -> np.ndarray:
        return self._key_buf[: self._nkeys]

    def keys(self) -> list[int]:
        return [int(k) for k in self._keys]

    @property
    def num_keys(self) -> int:
        """How many variables the graph has (without building :meth:`keys`' list: 0.25 ms at 2500)."""
        return int(self._nkeys)

    def error(self, values: gtsam.Values | None = None) -> float:
        """GTSAM error (0.5 * sum of squared whitened residuals, robust loss where set) of the active graph."""
        # iSAM2's own factor graph holds exactly the active records (removed slots are null and skipped).
        return self._isam.getFactorsUnsafe().error(self.estimate() if values is None else values)

    # -- updates ------------------------------------------------------------------------------------------

    def update(
        self,
        new_records: Iterable[FactorRecord] = (),
        new_values: dict[int, gtsam.Pose3] | None = None,
        remove: Iterable[int] = (),
    ) -> UpdateResult:
        """One iSAM2 update: add records (with initial values for keys new to the graph), remove records."""
        t0 = time.perf_counter()
        new_records = list(new_records)
        new_values = dict(new_values or {})
        remove = [rid for rid in remove if rid in self._records]
        for r in new_records:
            if r.id in self._records:
                raise GraphCoreError(f"record {r.id} is already in the graph")
            for k in r.keys:
                if k not in new_values and not self._isam.valueExists(k):
                    raise GraphCoreError(f"record {r.id} ({r.kind}) needs an initial value for key {k}")
        graph = gtsam.NonlinearFactorGraph()
        for r in new_records:
            graph.add(to_gtsam(r))
        values = gtsam.Values()
        for k, T in new_values.items():
            values.insert(k, T)
        slots_to_remove = [self._slot[rid] for rid in remove]
        recoveries: list[int] = []
        reeliminated = 0
        self._fresh, self._poses, self._pinned = {}, {}, None
        try:
            result = self._isam.update(graph, values, slots_to_remove)
        except RuntimeError as exc:
            key = indeterminant_key(exc)
            before = self._estimate_with(new_values)
            saved = self._saved()
            for r in new_records:
                self._records[r.id] = r
            self._drop(remove)
            try:
                if key is None:
                    raise GraphCoreError(f"iSAM2 update failed: {first_line(exc)}") from exc
                recoveries = self._recover(key, before)
            except GraphCoreError:
                self._restore(saved, before)
                raise
        else:
            for r, slot in zip(new_records, result.getNewFactorsIndices(), strict=True):
                self._records[r.id] = r
                self._slot[r.id] = slot
            self._drop(remove)
            self._fresh, self._poses = new_values, {}
            reeliminated = result.getVariablesReeliminated()
        self._add_keys(new_values)
        if self._reorder_due(reeliminated):
            self.rebuild()
            self.reorders += 1
        self.version += 1
        return UpdateResult(
            version=self.version,
            added_records=[r.id for r in new_records],
            removed_records=remove,
            duration_s=time.perf_counter() - t0,
            recoveries=recoveries,
            new_keys=sorted(new_values),
            reeliminated=reeliminated,
        )

    def iterate(self, iterations: int = 1) -> list[int]:
        """Extra Gauss-Newton steps with forced relinearization (after a large correction, such as a loop
        closing a long drift, one iSAM2 update leaves the estimate short of the optimum). Returns the keys an
        indeterminant system was damped near."""
        params = gtsam.ISAM2UpdateParams()
        params.force_relinearize = True
        self._fresh, self._poses, self._pinned = {}, {}, None
        recoveries: list[int] = []
        for _ in range(iterations):
            try:
                self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), params)
            except RuntimeError as exc:  # relinearized, a weakly tied key can turn singular
                key = indeterminant_key(exc)
                seed = self.estimate()
                saved = self._saved()
                try:
                    if key is None:
                        raise GraphCoreError(f"iSAM2 relinearization failed: {first_line(exc)}") from exc
                    recoveries = self._recover(key, seed)
                except GraphCoreError:
                    self._restore(saved, seed)  # the steps are only a refinement: stop them
                break
        self.version += 1
        return recoveries

    def rebuild(self, values: gtsam.Values | None = None) -> None:
        """Fresh iSAM2 from the active records, linearized at ``values`` (default: the current estimate)."""
        seed = self._estimate_with({}) if values is None else values
        ordered = list(self._records.values())
        graph = self._graph_of(ordered)
        keys = {k for r in ordered for k in r.keys}
        if seed.size() == len(keys) and all(seed.exists(k) for k in keys):
            used = seed  # the usual case: a key per pose the graph has (a copy cost 0.14-0.4 s at 24,000 poses)
        else:
            used = gtsam.Values()
            for k in sorted(keys):
                used.insert(k, seed.atPose3(k))
        last = gtsam.KeyGroupMap()
        for k in self._recent:
            if used.exists(k):
                last.insert2(k, 1)
        params = gtsam.ISAM2UpdateParams()
        params.constrainedKeys = last
        isam = gtsam.ISAM2(isam2_params(self.cfg))
        self._fresh, self._poses, self._pinned = {}, {}, None
        self._baseline, self._excess = [], 0.0
        result = isam.update(graph, used, params)
        self._isam = isam
        self._rebuilt_since_mark = True
        self._slot = {r.id: s for r, s in zip(ordered, result.getNewFactorsIndices(), strict=True)}

    def reseed(
        self, values: gtsam.Values, remove: Iterable[int] = (), add: Iterable[FactorRecord] = ()
    ) -> UpdateResult:
        """Replace the linearization point with a batch result; keys missing from it keep their estimates.

        ``remove`` and ``add`` change records in the same rebuild (loops a consistency check retracted or
        reinstated); added records may only join keys the graph has. Damping priors go with every re-seed where
        the graph is determined without them (they are temporary); where it is not, they all stay.
        """
        t0 = time.perf_counter()
        before = self.estimate()
        seed = gtsam.Values(values)
        for k in before.keys():
            if not seed.exists(k):
                seed.insert(k, before.atPose3(k))
        add = list(add)
        for r in add:
            if r.id in self._records:
                raise GraphCoreError(f"record {r.id} is already in the graph")
            missing = [k for k in r.keys if not seed.exists(k)]
            if missing:
                raise GraphCoreError(f"record {r.id} ({r.kind}) joins keys the graph does not have: {missing}")
        removed = [rid for rid in remove if rid in self._records]
        self._drop(removed)
        damping = {rid: self._records.pop(rid) for rid in self.damping}
        for r in add:
            self._records[r.id] = r
        recoveries: list[int] = []
        try:
            self.rebuild(seed)
        except RuntimeError as exc:
            if indeterminant_key(exc) is None:
                raise
            self._records.update(damping)  # not determined without them yet: they stay
            try:
                self.rebuild(seed)
            except RuntimeError as exc:  # a batch point can leave a weakly tied key singular where iSAM2's was not
                key = indeterminant_key(exc)
                if key is None:
                    raise
                recoveries = self._recover(key, seed)
        self._pin_if_better()
        self.version += 1
        return UpdateResult(
            version=self.version,
            added_records=[r.id for r in add],
            removed_records=removed,
            duration_s=time.perf_counter() - t0,
            recoveries=recoveries,
        )

    # -- internals ----------------------------------------------------------------------------------------

    def _pin_if_better(self) -> None:
        """Keep the seed (iSAM2's linearization point right after the rebuild) as the estimate, until the graph
        next changes, where iSAM2's step from it is worse.

        After a re-seed iSAM2's estimate is one Gauss-Newton step from the seed, undamped. On a graph whose
        information is nearly singular that step can go far from a batch optimum the seed is at (GTSAM's w20000:
        a final refinement at 339.9 re-seeded to an estimate at 58,367). Measured on the measured factors, as
        every refinement is; on replay the same comparison pins the same seed.
        """
        graph = self.measured_graph()
        seed = self._isam.getLinearizationPoint()
        if graph.error(seed) < graph.error(self._isam.calculateEstimate()):
            self._pinned = seed

    def _reorder_due(self, reeliminated: int) -> bool:
        """Whether the Bayes tree has drifted far enough from a good ordering to pay for a rebuild.

        iSAM2 reorders only the part of the tree an update touches; over a long run with loops the rest of the
        ordering goes stale and updates re-eliminate more and more. A rebuild costs about one elimination of every
        key; it is due once updates have re-eliminated ``reorder_factor`` times the keys more than they did just
        after the last one. The factor is well above 1 because the excess also counts what the graph's growth and
        its loops add, which no rebuild removes (at 1 and 3, parking-garage rebuilt 18 and 9 times for nothing).
        Where a rebuild does not help, the next baseline is as high, so few follow. The rule counts variables, not
        seconds, so a journal replay rebuilds at the same updates. (Default 20, sphere2500: 4 rebuilds, the stream
        31.4 -> 21.3 s, update p99 39.6 -> 30.8 ms; parking-garage: 1 rebuild of 0.03 s; smallGrid3D: none.)
        """
        factor = self.cfg.isam2.reorder_factor
        if factor <= 0:
            return False
        if len(self._baseline) < REORDER_BASELINE_UPDATES:
            self._baseline.append(reeliminated)
            return False
        self._excess += max(0.0, reeliminated - sum(self._baseline) / len(self._baseline))
        return self._excess >= factor * self._nkeys

    def _estimate_with(self, new_values: dict[int, gtsam.Pose3]) -> gtsam.Values:
        est = self.estimate()
        for k, T in new_values.items():
            if not est.exists(k):
                est.insert(k, T)
        return est

    def _drop(self, record_ids: list[int]) -> None:
        for rid in record_ids:
            self.removed.append(self._records.pop(rid))
            self._slot.pop(rid, None)

    def _recover(self, key: int, seed: gtsam.Values) -> list[int]:
        """Damp the failing key and rebuild from the records; repeat while keys fail.

        GTSAM names the variable where elimination broke down. That can be a neighbour of the key with no
        information (one tied only by a loop whose robust weight went to zero), or a key whose damping is
        still too weak to pass GTSAM's conditioning check: a key named again gets a ten times tighter
        damping prior, and the keys sharing a factor with it are damped too.
        """
        damped: list[int] = []
        times: dict[int, int] = {}
        pending = [key]
        for _ in range(MAX_RECOVERIES_PER_UPDATE):
            self.recoveries += 1
            for k in pending:
                self._damp(k, seed, self.cfg.damping_sigma / 10.0 ** times.get(k, 0))
                times[k] = times.get(k, 0) + 1
                damped.append(k)
            log.warning("indeterminant linear system near key(s) %s: damping prior added, rebuilding", pending)
            try:
                self.rebuild(seed)
                return damped
            except RuntimeError as exc:
                nxt = indeterminant_key(exc)
                if nxt is None:
                    raise
            pending = [nxt]
            if nxt in times:
                pending += sorted({k for r in self._records.values() if nxt in r.keys for k in r.keys} - set(times))
        raise GraphCoreError(f"graph stays indeterminant after damping keys {damped}")

    def _graph_of(self, records: list[FactorRecord]) -> gtsam.NonlinearFactorGraph:
        """The records' factors. Factors are immutable: iSAM2's own are shared, and only those it never had are
        built (records of an update that failed, damping priors)."""
        old = self._isam.getFactorsUnsafe()
        graph = gtsam.NonlinearFactorGraph()
        for r in records:
            slot = self._slot.get(r.id)
            graph.add(old.at(slot) if slot is not None else to_gtsam(r))
        return graph

    def _saved(self) -> tuple:
        """What :meth:`_restore` goes back to."""
        return dict(self._records), dict(self._slot), len(self.removed), self._next_damping_id

    def _restore(self, saved: tuple, seed: gtsam.Values) -> None:
        """Back to the graph before an update that failed: its records out, the removed ones in, rebuilt.

        That graph was solvable, so the rebuild is too; if it is not, the core is broken and says so."""
        self._records, self._slot, n_removed, self._next_damping_id = saved
        del self.removed[n_removed:]
        try:
            self.rebuild(seed)
        except RuntimeError as exc:
            raise GraphCoreBroken(f"the graph before the failed update cannot be rebuilt: {exc}") from exc

    def _damp(self, key: int, seed: gtsam.Values, sigma: float) -> None:
        at = seed.atPose3(key) if seed.exists(key) else gtsam.Pose3()
        damping = prior_record(
            self._next_damping_id,
            key,
            msg_from_pose3(at),
            np.eye(6) * sigma * sigma,
            kind=FactorKind.DAMPING,
            origin=Origin(message="recovery"),
        )
        self._next_damping_id -= 1
        self._records[damping.id] = damping

    def _add_keys(self, new_values: dict[int, gtsam.Pose3]) -> None:
        if not new_values:
            return
        self._recent.extend(sorted(new_values))
        added = np.array(sorted(new_values), dtype=np.uint64)
        n = self._nkeys
        if n == 0 or added[0] > self._key_buf[n - 1]:  # the common case: ids grow
            if n + added.size > self._key_buf.size:
                grown = np.zeros(max(2 * self._key_buf.size, n + added.size), dtype=np.uint64)
                grown[:n] = self._key_buf[:n]
                self._key_buf = grown
            self._key_buf[n : n + added.size] = added
            self._nkeys = n + added.size
        else:  # robots interleave: merge into the sorted keys (a copy, not union1d's sort of all of them)
            keys = self._keys
            at = np.searchsorted(keys, added)
            new = (at >= n) | (keys[np.minimum(at, n - 1)] != added)
            self._key_buf = np.insert(keys, at[new], added[new])
            self._nkeys = self._key_buf.size

    def changes(self) -> Changes:
        """Keys that moved or entered the graph since the previous call (the publisher's view).

        Every estimate change shows up in iSAM2's delta, so one diff against the delta of the previous call
        finds them; a relinearized key gets a reset delta and is reported too (a harmless over-report). After a
        rebuild (recovery, refinement) the linearization point is new and every known key is reported.
        """
        keys = self._keys
        delta = np.asarray(self._isam.getDelta().vector()).reshape(-1, 6)
        if delta.shape[0] != keys.size:
            raise GraphCoreError(f"delta has {delta.shape[0]} blocks for {keys.size} keys (non-Pose3 variable?)")
        old = self._mark_keys
        rows_old = np.searchsorted(keys, old)
        if self._rebuilt_since_mark:
            moved = old
        else:
            moved = old[np.abs(delta[rows_old] - self._mark_delta).max(axis=1, initial=0.0) > self.cfg.change_tolerance]
        is_new = np.ones(keys.size, dtype=bool)
        is_new[rows_old] = False
        self._mark_keys, self._mark_delta, self._rebuilt_since_mark = keys, delta, False
        return Changes(self.version, moved.tolist(), keys[is_new].tolist())
