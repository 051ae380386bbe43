"""Local-to-global refinement: batch Levenberg-Marquardt of the whole graph, in a worker process.

GTSAM holds the GIL for the whole of an optimization, so a batch solve in a thread would stall every other
Python thread of the graph node. The worker is a separate process fed with factor records (MessagePack,
no pickle of GTSAM objects); the graph node polls for results and never waits on the incremental path.
"""

from __future__ import annotations

import heapq
import logging
import multiprocessing as mp
import os
import queue
import signal
import time
import weakref
from dataclasses import dataclass, field

import gtsam
import msgspec
import numpy as np

from factors.builders import graph_from_records, pose3_from_array, pose3_from_msg, pose_rows
from factors.records import FactorKind, FactorRecord, RobustKernelKind
from msn_backend.config import Initialization, RefinementConfig
from msn_backend.errors import first_line
from msn_backend.loops import consistency

log = logging.getLogger(__name__)


class RefineRequest(msgspec.Struct):
    request_id: int
    records: list[FactorRecord]
    keys: list[int]
    poses: bytes
    """(N, 7) float64 [x y z qx qy qz qw] initial values, in the order of ``keys``."""
    initialization: str
    max_iterations: int
    relative_error_tol: float
    candidates: list[FactorRecord] = []
    """Loop records for the consistency check (``records`` then holds everything else); none: a plain solve."""
    accepted: list[bool] = []
    """Per candidate: whether the live graph has it (the current graph is ``records`` + those)."""
    proposed: list[bool] = []
    """Per candidate: let through by the incremental layers but not added (held, or refused for want of company)."""
    consistency_phi: float = 1.0
    consistency_limit: float = 22.46
    consistency_fence: float = 50.0
    consistency_budget_s: float = 120.0
    guess_keys: list[int] = []
    guesses: bytes = b""
    """(N, 7) front-end poses for the guess start, in the order of ``guess_keys``."""
    starts_budget_s: float = float("inf")


class RefineReply(msgspec.Struct):
    request_id: int
    keys: list[int]
    poses: bytes
    initial_error: float
    final_error: float
    initialization: str
    """Which initialization won."""
    attempts: dict[str, str]
    """Per initialization: its final error, or why it failed."""
    iterations: int
    duration_s: float
    error: str = ""
    """Non-empty when every attempt failed."""
    checked: bool = False
    """A consistency check ran: ``inliers`` is its verdict, ``final_error`` that of the graph with them."""
    inliers: list[int] = []
    """Indices of the request's candidates the check keeps."""
    candidate_d2: list[float] = []
    """Each candidate's squared Mahalanobis residual at the returned poses."""
    limit: float = 0.0
    """The check's outlier threshold on those residuals."""


@dataclass
class RefineOutcome:
    values: gtsam.Values | None
    initial_error: float
    final_error: float
    initialization: str
    attempts: dict[str, str] = field(default_factory=dict)
    iterations: int = 0
    duration_s: float = 0.0
    error: str = ""
    checked: bool = False
    inliers: list[int] = field(default_factory=list)
    candidate_d2: list[float] = field(default_factory=list)
    limit: float = 0.0


def arrays_to_values(keys: list[int], poses: np.ndarray) -> gtsam.Values:
    v = gtsam.Values()
    for k, row in zip(keys, poses, strict=True):
        v.insert(k, pose3_from_array(row))
    return v


def chordal_initialization(graph: gtsam.NonlinearFactorGraph) -> gtsam.Values:
    """Chordal relaxation of the rotations (``gtsam.InitializePose3``), then translations."""
    return gtsam.InitializePose3.initialize(graph)


def isotropic_chordal(records: list[FactorRecord]) -> gtsam.Values:
    """Chordal initialization of the records' geometry alone, every factor weighted alike.

    ``InitializePose3`` weighs each rotation by its information and throws on graphs where that is close to
    singular: on 2D graphs lifted to 3D with a fixed 1e-4 sigma out of the plane (the lift's sigmas now follow the
    in-plane ones), and on the indoor graph of issue 20.
    Unit weights still make a good start: on MIT, LM from it ends at 20.60 where the estimate, the file's
    vertices, the odometry and LAGO all end at 385.12.
    """
    g = gtsam.NonlinearFactorGraph()
    unit = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
    for r in records:
        if r.kind is FactorKind.DAMPING:
            continue
        T = pose3_from_msg(r.measurement)
        if r.is_between:
            g.add(gtsam.BetweenFactorPose3(r.keys[0], r.keys[1], T, unit))
        else:
            g.add(gtsam.PriorFactorPose3(r.keys[0], T, unit))
    return chordal_initialization(g)


def _lm(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    max_iterations: int,
    rel_tol: float,
    deadline: float = float("inf"),
) -> tuple[gtsam.Values, int, bool]:
    """LM as ``optimize()`` runs it, an iteration at a time so that a start can be cut at ``deadline``.

    Returns (values, iterations, cut): a cut start keeps what it reached, which is still a valid estimate.
    """
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(rel_tol)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    error = opt.error()
    while error > params.getErrorTol() and opt.iterations() < max_iterations:
        opt.iterate()
        new = opt.error()
        converged = gtsam.checkConvergence(params, error, new) or not np.isfinite(new)
        error = new
        if converged:
            break
        if time.perf_counter() >= deadline:
            return opt.values(), opt.iterations(), True
    return opt.values(), opt.iterations(), False


def _consecutive(a: int, b: int) -> bool:
    """Keys of two keyframes next to each other in one robot's ids (the key scheme keeps ids in the low bits)."""
    return abs(a - b) == 1


def tree_values(records: list[FactorRecord], seeds: gtsam.Values, fallback: gtsam.Values) -> gtsam.Values:
    """Poses composed along a spanning tree of the between factors, grown from the ``seeds`` (kept as they are).

    The tree prefers edges between consecutive ids (a trajectory's own odometry, whatever order a file lists
    it in), then the best-conditioned (smallest log-determinant of the covariance): it does not depend on the
    streaming order, unlike the odometry the backend composed as keyframes arrived. Keys the tree does not
    reach keep their ``fallback`` value.
    """
    poses: dict[int, gtsam.Pose3] = {k: seeds.atPose3(k) for k in seeds.keys()}
    between = [r for r in records if r.is_between and r.kind is not FactorKind.DAMPING]
    if any(k not in poses for r in between for k in r.keys):
        _grow_tree(between, poses)
    out = gtsam.Values()
    for k, T in poses.items():
        out.insert(k, T)
    for k in fallback.keys():
        if k not in poses:
            out.insert(k, fallback.atPose3(k))
    return out


def _grow_tree(between: list[FactorRecord], poses: dict[int, gtsam.Pose3]) -> None:
    """Prim's growth from the poses there: the cheapest edge to a new key first (costs as in tree_values).

    A measurement is only made a Pose3 when its edge joins the tree: the tree uses one edge per key, a graph
    like parking-garage has four for each.
    """
    covariances = np.asarray([r.covariance for r in between], dtype=float).reshape(-1, 6, 6)
    signs, logdets = np.linalg.slogdet(covariances) if between else (np.empty(0), np.empty(0))
    edges: dict[int, list[tuple[tuple[int, float], int, int, bool]]] = {}
    for n, r in enumerate(between):
        a, b = r.keys
        cost = (0 if _consecutive(a, b) else 1, float(logdets[n]) if signs[n] > 0 else float("inf"))
        edges.setdefault(a, []).append((cost, n, b, False))
        edges.setdefault(b, []).append((cost, n, a, True))
    heap: list[tuple[tuple[int, float], int, int, int, int, bool]] = []
    tie = 0  # first pushed, first taken among equal costs

    def grow(key: int) -> None:
        nonlocal tie
        for cost, n, other, inverse in edges.get(key, ()):
            if other not in poses:
                heapq.heappush(heap, (cost, tie, n, key, other, inverse))
                tie += 1

    for k in list(poses):
        grow(k)
    while heap:
        _, _, n, parent, key, inverse = heapq.heappop(heap)
        if key in poses:
            continue
        T = pose3_from_msg(between[n].measurement)
        poses[key] = poses[parent].compose(T.inverse() if inverse else T)
        grow(key)


def tree_seeds(records: list[FactorRecord], initial: gtsam.Values) -> gtsam.Values:
    """The gauge of a tree start: the keys with priors, where ``initial`` has them (else its smallest key)."""
    seeds = gtsam.Values()
    for r in records:
        if r.kind is FactorKind.PRIOR and initial.exists(r.keys[0]) and not seeds.exists(r.keys[0]):
            seeds.insert(r.keys[0], initial.atPose3(r.keys[0]))
    if seeds.size() == 0 and initial.size() > 0:
        k = min(initial.keys())
        seeds.insert(k, initial.atPose3(k))
    return seeds


@dataclass
class Starts:
    """What a multi-start refinement may begin from besides the estimate it is given."""

    records: list[FactorRecord] | None = None
    """The graph's records, for the spanning-tree start (none: no tree start)."""
    guesses: gtsam.Values | None = None
    """The front-ends' own poses (``T_world_cam`` of each keyframe), in the estimate's frame (none: no such start)."""
    budget_s: float = float("inf")
    """Seconds for the starts after the estimate's, together: a start cut at it is reported as such."""


def _start_names(initialization: Initialization, starts: Starts) -> list[str]:
    if initialization is not Initialization.BEST:
        return [initialization.value]
    names = [Initialization.ESTIMATE.value, Initialization.CHORDAL.value]
    if starts.records is not None:
        names.append(Initialization.TREE.value)
    if starts.guesses is not None and starts.guesses.size() > 0:
        names.append(Initialization.GUESS.value)
    return names


def _start_values(name: str, graph, initial: gtsam.Values, starts: Starts) -> tuple[gtsam.Values, str]:
    """The start's values, and a note on how they were made (empty: as named)."""
    if name == Initialization.ESTIMATE.value:
        return initial, ""
    if name == Initialization.CHORDAL.value:
        if starts.records is None:
            return chordal_initialization(graph), ""
        # The relaxation of the Gaussian objective: InitializePose3 drops a robust factor's weight (a pose that
        # only a kerneled loop reaches is indeterminate to it), so the loops count here at their full weight.
        gaussian = [msgspec.structs.replace(r, kernel=RobustKernelKind.NONE, kernel_param=0.0) for r in starts.records]
        try:
            return chordal_initialization(graph_from_records(gaussian)), ""
        except RuntimeError as exc:
            return isotropic_chordal(starts.records), f" (unit weights: {first_line(exc)})"
    if starts.records is None:
        raise ValueError(f"the {name} start needs the graph's records")
    if name == Initialization.TREE.value:
        return tree_values(starts.records, tree_seeds(starts.records, initial), initial), ""
    if starts.guesses is None:
        raise ValueError("the guess start needs the front-ends' poses")
    return tree_values(starts.records, starts.guesses, initial), ""


def refine(
    records: list[FactorRecord],
    initial: gtsam.Values,
    initialization: Initialization,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-7,
    starts: Starts | None = None,
) -> RefineOutcome:
    """Batch LM over ``records``; with BEST from every start (the tree over these records), keeping the lowest."""
    t0 = time.perf_counter()
    starts = starts or Starts()
    if starts.records is None:
        starts = Starts(records, starts.guesses, starts.budget_s)
    graph = graph_from_records(records)
    out = refine_graph(graph, initial, initialization, max_iterations, relative_error_tol, starts)
    out.duration_s = time.perf_counter() - t0
    return out


SCREEN_TOL = 1e-3
"""Relative tolerance of the starts after the first until one beats the best so far (then it runs to the full
tolerance): LM's last steps before such a stop gain far less than 0.1 %, so a start it leaves above the best
would not end below it by more than that, and on parking-garage the three extra starts cost about a third."""


def refine_graph(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    initialization: Initialization,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-7,
    starts: Starts | None = None,
) -> RefineOutcome:
    """:func:`refine` on a built graph (in the graph node: iSAM2's own factors, nothing rebuilt).

    With BEST, LM runs from the estimate, from chordal initialization, from a spanning tree of the records and
    from the front-ends' guesses, and the lowest error wins: iSAM2's estimate and any one start can sit in a
    local minimum that another start avoids (sphere_bignoise: 3.76e6 from the file's vertices, 1.49e6 from
    chordal). A start that fails is reported in ``attempts``; the ones after the first share ``budget_s`` and
    are screened (:data:`SCREEN_TOL`).
    """
    t0 = time.perf_counter()
    starts = starts or Starts()
    initial_error = graph.error(initial)
    best: tuple[float, gtsam.Values, str, int] | None = None
    attempts: dict[str, str] = {}
    deadline = float("inf")
    for n, name in enumerate(_start_names(initialization, starts)):
        if n == 1:
            deadline = time.perf_counter() + starts.budget_s
        if time.perf_counter() >= deadline:
            attempts[name] = f"skipped: the starts' budget of {starts.budget_s:g} s is spent"
            continue
        screened = best is not None and relative_error_tol < SCREEN_TOL
        try:
            start, note = _start_values(name, graph, initial, starts)
            tol = SCREEN_TOL if screened else relative_error_tol
            result, iters, cut = _lm(graph, start, max_iterations, tol, deadline)
            err = graph.error(result)
            if screened and not cut and np.isfinite(err) and err < best[0]:
                result, more, cut = _lm(graph, result, max_iterations, relative_error_tol, deadline)  # the winner
                iters, err, screened = iters + more, graph.error(result), False
        except (RuntimeError, ValueError) as exc:
            attempts[name] = f"failed: {first_line(exc)}"
            continue
        if not np.isfinite(err):
            attempts[name] = "failed: non-finite error"
            continue
        attempts[name] = f"{err:.9g}{note}" + (f" (cut at the budget after {iters} iterations)" if cut else "")
        attempts[name] += f" (screened at {SCREEN_TOL:g})" if screened and not cut else ""
        if best is None or err < best[0]:
            best = (err, result, name, iters, cut)
    if best is None:
        return RefineOutcome(
            None, initial_error, initial_error, "", attempts, 0, time.perf_counter() - t0, "all initializations failed"
        )
    err, result, name, iters, cut = best
    if cut:
        # The winner runs on past the budget: its values re-seed the live graph, whose estimate is one Gauss-Newton
        # step from them, and from a solve cut short that step can go far (GTSAM's w20000: the tree start, cut at
        # 340.5, re-seeded to an estimate at 57,977).
        result, more, _ = _lm(graph, result, max_iterations, relative_error_tol)
        iters, err = iters + more, graph.error(result)
        attempts[name] += f"; {more} more iterations past it: {err:.9g}"
    return RefineOutcome(result, initial_error, err, name, attempts, iters, time.perf_counter() - t0)


def refine_checked(
    base: list[FactorRecord],
    candidates: list[FactorRecord],
    accepted: list[bool],
    proposed: list[bool],
    initial: gtsam.Values,
    phi: float,
    limit: float,
    fence: float,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-7,
    budget_s: float = float("inf"),
    chordal: bool = False,
) -> RefineOutcome:
    """The consistency check over ``candidates`` (see :mod:`msn_backend.loops.consistency`) as a refinement.

    ``chordal``: also solve all candidates from the chordal relaxation of the whole graph (the final check).

    The graph node passes ``base`` without its damping priors. With them (while damping stayed for ever) CSAIL
    ended nearer its optimum (error ratio 1.006 against 1.017); since re-seeds drop damping once the graph is
    determined, the check with them anchors its solution where the estimate was at each recovery:
    ``kitti_00_2d`` fed in batches ended at error 211.5 with them and 49.161 without (twice each), and
    ``bench pgo`` on CSAIL is at its optimum without them (ratio 1.0000; 1.0108 before damping left).
    """
    t0 = time.perf_counter()
    current = graph_from_records(base + [r for r, a in zip(candidates, accepted, strict=True) if a])
    initial_error = current.error(initial)
    all_starts = {}
    if chordal:
        try:
            all_starts["all_chordal"], _ = _start_values(
                Initialization.CHORDAL.value, None, initial, Starts(base + candidates)
            )
        except RuntimeError as exc:
            log.info("the check's chordal start failed: %s", first_line(exc))
    loop_free = tree_values(base, tree_seeds(base, initial), initial)
    try:
        v = consistency.check(
            base, candidates, accepted, initial, proposed, phi, limit, fence, max_iterations, relative_error_tol,
            budget_s, all_starts, loop_free,
        )  # fmt: skip
    except consistency.ConsistencyError as exc:
        return RefineOutcome(None, initial_error, initial_error, "", {}, 0, time.perf_counter() - t0, str(exc))
    final_error = graph_from_records(base + [candidates[i] for i in v.inliers]).error(v.values)
    attempts = {f"check_{k}": a for k, a in v.attempts.items()}
    return RefineOutcome(
        v.values, initial_error, final_error, f"check_{v.start}", attempts, v.iterations,
        time.perf_counter() - t0, checked=True, inliers=v.inliers, candidate_d2=v.d2, limit=v.limit,
    )  # fmt: skip


def reply_from_outcome(out: RefineOutcome, request_id: int = 0) -> RefineReply:
    keys, poses = pose_rows(out.values) if out.values is not None else ([], np.zeros((0, 7)))
    return RefineReply(
        request_id=request_id,
        keys=keys,
        poses=poses.tobytes(),
        initial_error=out.initial_error,
        final_error=out.final_error,
        initialization=out.initialization,
        attempts=out.attempts,
        iterations=out.iterations,
        duration_s=out.duration_s,
        error=out.error,
        checked=out.checked,
        inliers=out.inliers,
        candidate_d2=out.candidate_d2,
        limit=out.limit,
    )


# -- worker process --------------------------------------------------------------------------------------

_REQ = msgspec.msgpack.Decoder(RefineRequest)
_READY = b"ready"  # the worker's first message: its imports are done
PARENT_CHECK_S = 1.0
"""How often an idle worker checks that the process that started it is still alive."""
_ENC = msgspec.msgpack.Encoder()


def _die_with_parent() -> None:
    """Have the kernel kill this process with its parent (Linux): the loop below looks only between two solves,
    and one solve of a large graph ran for minutes after its graph node was killed."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _serve(requests: mp.Queue, replies: mp.Queue, nice: int = 0) -> None:
    # The graph node owns this process: a Ctrl-C or SIGTERM for the process group is the parent's to handle
    # (it finishes with a final refinement here). A parent killed outright (SIGKILL) cannot say so, and the
    # queue's pipe stays open (this process holds its write end too), so the loop watches the parent itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _die_with_parent()
    if nice > 0:
        os.nice(nice)
    parent = mp.parent_process()
    replies.put(_READY)
    while True:
        try:
            raw = requests.get(timeout=PARENT_CHECK_S)
        except queue.Empty:
            if parent is not None and not parent.is_alive():
                return
            continue
        except (EOFError, OSError):
            return
        if raw is None:
            return
        req = _REQ.decode(raw)
        initial = arrays_to_values(req.keys, np.frombuffer(req.poses).reshape(-1, 7))
        if req.candidates:
            out = refine_checked(
                req.records, req.candidates, req.accepted, req.proposed, initial, req.consistency_phi,
                req.consistency_limit, req.consistency_fence, req.max_iterations, req.relative_error_tol,
                req.consistency_budget_s,
            )  # fmt: skip
        else:
            guesses = None
            if req.guess_keys:
                guesses = arrays_to_values(req.guess_keys, np.frombuffer(req.guesses).reshape(-1, 7))
            out = refine(
                req.records, initial, Initialization(req.initialization), req.max_iterations, req.relative_error_tol,
                Starts(req.records, guesses, req.starts_budget_s),
            )  # fmt: skip
        reply = reply_from_outcome(out, req.request_id)
        replies.put(_ENC.encode(reply))


def _kill(proc: mp.process.BaseProcess) -> None:
    if proc.is_alive():
        proc.kill()
        proc.join(timeout=5)


class RefinementWorker:
    """One batch solve at a time in a spawned process; :meth:`poll` never blocks."""

    def __init__(self, cfg: RefinementConfig):
        self.cfg = cfg
        ctx = mp.get_context("spawn")  # never fork a process that runs Zenoh or GTSAM threads
        self._requests: mp.Queue = ctx.Queue()
        self._replies: mp.Queue = ctx.Queue()
        args = (self._requests, self._replies, cfg.worker_nice)
        self._proc = ctx.Process(target=_serve, args=args, daemon=True, name="msn-refine")
        self._proc.start()
        # The worker ignores SIGTERM (the parent shuts it down in order), so multiprocessing's exit handler
        # could not stop it: make sure an owner that never called close() still exits.
        weakref.finalize(self, _kill, self._proc)
        self._next_id = 1
        self._ready = False
        self.in_flight: int | None = None
        self.started_at = 0.0
        self._decoder = msgspec.msgpack.Decoder(RefineReply)

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Block until the worker has booted (a benchmark starts its clock after this, not during the
        worker's imports, which would take a core from the stream)."""
        if self._ready:
            return
        deadline = time.monotonic() + timeout
        while True:
            try:
                raw = self._replies.get(timeout=0.5)
                break
            except queue.Empty:
                if not self._proc.is_alive():
                    code = self._proc.exitcode
                    raise RuntimeError(f"refinement worker died while booting (exit code {code})") from None
                if time.monotonic() >= deadline:
                    raise RuntimeError(f"refinement worker not ready after {timeout} s") from None
        if raw != _READY:
            raise RuntimeError("refinement worker sent a reply before its ready message")
        self._ready = True

    @property
    def busy(self) -> bool:
        return self.in_flight is not None

    def submit(
        self,
        records: list[FactorRecord],
        initial: gtsam.Values,
        initialization: Initialization,
        candidates: list[FactorRecord] = (),
        accepted: list[bool] = (),
        proposed: list[bool] = (),
        check: tuple[float, float, float, float] = (1.0, 22.46, 50.0, 120.0),
        guesses: tuple[list[int], np.ndarray] | None = None,
    ) -> int:
        """A solve of ``records``; with ``candidates`` (loops), the consistency check over them instead, with
        ``check`` = (DCS phi, limit, fence, budget) of :func:`msn_backend.loops.consistency.check`."""
        if self.busy:
            raise RuntimeError("a refinement is already running")
        if not self._proc.is_alive():
            raise RuntimeError(f"refinement worker died (exit code {self._proc.exitcode})")
        keys, poses = pose_rows(initial)
        guess_keys, guess_poses = guesses if guesses is not None else ([], np.zeros((0, 7)))
        req = RefineRequest(
            request_id=self._next_id,
            records=records,
            keys=keys,
            poses=poses.tobytes(),
            initialization=initialization.value,
            max_iterations=self.cfg.max_iterations,
            relative_error_tol=self.cfg.relative_error_tol,
            candidates=list(candidates),
            accepted=list(accepted),
            proposed=list(proposed),
            consistency_phi=check[0],
            consistency_limit=check[1],
            consistency_fence=check[2],
            consistency_budget_s=check[3],
            guess_keys=guess_keys,
            guesses=guess_poses.tobytes(),
            starts_budget_s=self.cfg.starts_budget_s,
        )
        self._requests.put(_ENC.encode(req))
        self.in_flight = self._next_id
        self._next_id += 1
        self.started_at = time.perf_counter()
        return req.request_id

    def poll(self, timeout: float | None = 0.0) -> RefineReply | None:
        """The finished reply, if any; ``timeout=None`` waits for the one in flight."""
        if not self.busy:
            return None
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                raw = self._replies.get(timeout=0.5) if deadline is None else self._replies.get_nowait()
                break
            except queue.Empty:
                if not self._proc.is_alive():
                    self.in_flight = None
                    raise RuntimeError(f"refinement worker died (exit code {self._proc.exitcode})") from None
                if deadline is not None:
                    if time.monotonic() >= deadline:
                        return None
                    time.sleep(min(0.01, max(0.0, deadline - time.monotonic())))
        if raw == _READY:
            self._ready = True
            return self.poll(timeout)  # the reply comes after it
        self.in_flight = None
        return self._decoder.decode(raw)

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def kill(self) -> None:
        """Stop the worker at once without waiting for it to go (:meth:`close` reaps it)."""
        if self._proc.is_alive():
            self._proc.kill()

    def close(self, cancel: bool = False) -> None:
        """Stop the worker after the solve in flight, or at once with ``cancel``."""
        if cancel:
            self.kill()
            self._proc.join(timeout=5)
        if not self._proc.is_alive():
            # Nobody reads the pipe any more: do not let interpreter exit wait on the feeder thread.
            self._requests.cancel_join_thread()
        else:
            self._requests.put(None)
            self._proc.join(timeout=10)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=5)
        self._requests.close()
        self._replies.close()
