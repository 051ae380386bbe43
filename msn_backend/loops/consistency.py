"""The consistency check: every measured loop weighed against all the others and the odometry.

The incremental layers judge a loop against the estimate of the moment. A false loop that got in bends that
estimate, and the true loops that come after it then look wrong to the gate; a true loop refused for want of
company stays refused. This check looks at the whole graph at once: which set of loops, solved together with the
odometry, explains the measurements best, by truncated least squares (the odometry in full, each loop up to the
price of calling it an outlier)? Sets are proposed by the live graph, by the live graph with the loops the layers
let through, by robust solves (DCS, dynamic covariance scaling) from two starts and by all loops at once, then grown
to what agrees with their solutions and pruned of loops that agree only barely (see :func:`check`). The caller
turns the winning set into retractions and reinstatements.

Pure core: records in, values and indices out. It runs in the refinement worker (and at the end of a session).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import msgspec
import numpy as np

from factors.builders import graph_from_records, pose3_from_msg
from factors.records import FactorRecord, RobustKernelKind
from msn_backend.errors import first_line
from msn_backend.loops import gates

OUTLIER_COST = 2.0
"""Declaring a loop an outlier costs this many times the threshold on d2 (half of it in GTSAM error units)."""
ADD_TRIALS = 10
"""Proposed loops the winning set disagrees with that are tried one by one (most plausible first)."""
PRUNE_TRIALS = 2
PRUNE_SHARE = 0.5
"""A loop in a proposal's set with d2 above this share of the threshold agrees only barely (see check)."""
BORDERLINE = 20.0
"""Loops left out with a residual d2 up to this many times the threshold get the exact innovation test."""
INNOVATION_SHARE = 0.5
"""Innovation tests stop once this share of the check's budget is spent, so that its trials and final solve
still run: a joint marginal costs 90 ms on sphere_bignoise_vertex3, where 921 of them took 85 s of a 122 s check
and the budget then cut the trials."""
ABANDON = 1.5
"""A proposal whose cost is this many times the best one's so far is not refined further."""
PROPOSAL = 30
"""Iterations of each solve while proposals are compared."""
TRIAL = 10
"""Iterations of a trial (one loop more, from a converged solution)."""
START = 25
"""Iterations of a start's solve: it only has to find the basin (with hundreds of conflicting loops, a solve to
convergence took minutes on CSAIL); the proposal's own solves finish the job."""
ARRIVAL_CHUNK = 50
"""Held loops added at a time by the arrival-order start (only with more of them than this)."""
ARRIVAL_SHARE = 0.5
"""The arrival-order start is tried when the best proposal leaves out more than this share of the held loops."""
CLASSIFY_ROUNDS = 4
"""Plain solves of a proposal, each over what agreed with the one before, before its set is taken as it is."""


INNOVATION_FENCE = 20.0
"""A loop of the winning set needs its innovation under this many times the plausible loops' 90th percentile
of residual d2 (see ``without_outlying`` in :func:`check`)."""
INNOVATION_ROUNDS = 2
"""Solves of the winning set without the loops whose innovation is beyond that."""
INNOVATION_SCREEN = 20.0
"""Only loops with a residual above the cap over this get the innovation test (a joint marginal each, 90 ms
on sphere_bignoise_vertex3). A loop's innovation over its residual in the set is 1 + its chain's uncertainty
over its own, in one dimension: 2.0 for sphere2500's false one, 1.25-1.45 for sphere_bignoise_vertex3's tail."""
REVISIT_SPAN = 20
"""Loops the check would add whose ends both lie within this many keyframe ids of another's ends (the same robots)
make one revisit, tested whole (see ``without_outlying_revisits`` in :func:`check`); a loop whose own two ends
are that close is local (see ``without_outlying_local``)."""
LOCAL_ROUNDS = 5
"""Rounds of the local loops' innovation test, each taking out the worst loop of each revisit over the cap."""


@dataclass
class Verdict:
    values: gtsam.Values
    """The plain least-squares solve over ``base`` and the inliers (without their robust kernels)."""
    inliers: list[int]
    """Indices into the candidates."""
    d2: list[float]
    """Each candidate's squared Mahalanobis residual at ``values`` (its own covariance, no kernel)."""
    limit: float
    """The classification's threshold on ``d2`` (:func:`threshold`)."""
    start: str
    """Which proposal won: live, live_proposed, robust_estimate, robust_odometry, all or arrival."""
    consensus: float
    """How many candidates agree with ``values``."""
    attempts: dict[str, str] = field(default_factory=dict)
    """Per proposal: how many loops agree with it and its cost, or why it failed."""
    iterations: int = 0
    duration_s: float = 0.0


class ConsistencyError(RuntimeError):
    pass


FENCE_QUANTILE = 90.0
FENCE_MIN_LOOPS = 10
"""Fewer plausible loops than this measure no scale: the chi-square limit alone decides."""


def threshold(d2: list[float] | np.ndarray, limit: float, fence: float) -> float:
    """Residual d2 above which a loop disagrees: ``limit``, or less where the loops' own scale says so.

    ``limit`` is a chi-square quantile: beyond it a loop disagrees with its own covariance. Front-ends often
    overstate covariances (the true loops of M3500, intel and CSAIL sit at d2 ~ 0.02-0.08 at the optimum, a
    hundredth of what chi-square expects), and then a false loop hides under the limit: on intel one such loop
    put a quarter on the error of the whole map. So the limit is also capped at ``fence`` times the 90th
    percentile of the plausible loops' d2. At the optimum of the field's graphs the largest true residual is 2.3
    (smallGrid3D) to 39.7 (parking-garage) times that percentile; false loops of the Vertigo benchmark start at
    3.3 (a local one on M3500 that nearly is a true loop) and mostly far above 10.
    """
    scale = loops_scale(d2, limit)
    if fence <= 0 or scale is None:
        return limit
    return float(min(limit, fence * scale))


def loops_scale(d2: list[float] | np.ndarray, limit: float) -> float | None:
    """The plausible loops' (d2 under ``limit``) 90th percentile of d2; None with too few of them to tell."""
    d2 = np.asarray(d2, dtype=float)
    plausible = d2[d2 <= limit]
    if plausible.size < FENCE_MIN_LOOPS:
        return None
    return float(np.percentile(plausible, FENCE_QUANTILE))


def residual_d2(record: FactorRecord, values: gtsam.Values) -> float:
    a, b = record.keys
    T_est = values.atPose3(a).between(values.atPose3(b))
    return gates.residual_d2(pose3_from_msg(record.measurement), np.reshape(record.covariance, (6, 6)), T_est)


def lm(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    max_iterations: int,
    relative_error_tol: float,
    deadline: float = float("inf"),
) -> tuple[gtsam.Values, int]:
    """Levenberg-Marquardt, one iteration at a time so that a time budget can stop it between two."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_error_tol)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    error = opt.error()
    for _ in range(max_iterations):
        opt.iterate()
        new = opt.error()
        done = error - new <= relative_error_tol * error or new <= 0.0
        error = new
        if done or time.perf_counter() > deadline:
            break
    return opt.values(), opt.iterations()


@dataclass
class _Proposal:
    name: str
    inliers: list[int]
    values: gtsam.Values
    d2: list[float]
    """What classifies: each candidate's residual d2, a borderline outsider's replaced by its innovation d2."""
    limit: float
    base_error: float
    """GTSAM error of the base (odometry, priors, anchors) at ``values``."""
    residual: list[float]
    """What costs: each candidate's residual d2 at ``values``. The innovation d2 is smaller (it allows for where
    the rest of the graph is uncertain); priced at it, leaving a true loop out came out cheaper than the optimum
    with it (smallGrid3D: two true loops out at 517.47 against the full optimum's 517.93)."""

    @property
    def agreeing(self) -> int:
        """How many candidates agree with the solution (in the set or not)."""
        return sum(v <= self.limit for v in self.d2)

    @property
    def objective(self) -> float:
        """Plain least squares over the set (the base and its loops at their residuals): a loop put in raises it by
        half its innovation d2 (exactly, for a linear model), with no marginal to compute."""
        return self.base_error + 0.5 * float(sum(self.residual[i] for i in self.inliers))

    @property
    def cost(self) -> float:
        """Truncated least squares over everything: the base in full, each loop up to ``OUTLIER_COST`` times the
        threshold (what calling it an outlier costs).

        Counting agreeing loops alone is fooled by a map bent to satisfy a few false loops while the true ones
        still agree within loose covariances (CSAIL: three more loops agreed, at 20 times the odometry strain).
        Pricing an outlier at the threshold itself is fooled the other way: 19 true loops closing a drift that
        the odometry's covariance does not cover cost less as outliers than the strain of closing them.
        """
        cap = OUTLIER_COST * self.limit
        return self.base_error + 0.5 * float(np.minimum(self.residual, cap).sum())


def check(
    base: list[FactorRecord],
    candidates: list[FactorRecord],
    accepted: list[bool],
    initial: gtsam.Values,
    proposed: list[bool] | None = None,
    phi: float = 1.0,
    limit: float = 22.46,
    fence: float = 50.0,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-7,
    budget_s: float = float("inf"),
    all_starts: dict[str, gtsam.Values] | None = None,
    loop_free: gtsam.Values | None = None,
) -> Verdict:
    """Classify ``candidates`` (loop records) against ``base`` (everything else) and each other.

    ``accepted`` marks the candidates the live graph has, ``proposed`` those the incremental layers let through
    but did not add (held for this check, waiting for or refused by PCM for want of company); ``initial`` holds
    every key. The starts: the plain solve of the live set; that of the live set with the proposed loops (a loop
    that closes a drift alone passes no other test: the residual of a loop left out is that of its innovation);
    that of all candidates; and robust solves (DCS, ``phi``) from the estimate and from the loop-free optimum. At
    each, the loops that agree (d2 under :func:`threshold` of ``limit`` and ``fence``, one threshold for all) make a
    proposal: the plain solve over ``base`` and them, grown to what agrees with it and pruned of what agrees only
    barely while its cost (:attr:`_Proposal.cost`) falls. The lowest cost wins, the live set on a tie. A robust
    solve alone would not do: DCS treats a loop whose closure strains the odometry more than about ``phi`` as an
    outlier, true or not (one such loop of CSAIL, ignored, leaves the map 50 times the optimum's error).
    ``all_starts``: more starts for the solve of all candidates (by name; the final check passes the chordal
    relaxation: a graph whose live map is mostly odometry, a fast stream of GTSAM's sphere_bignoise_vertex3,
    leaves LM from the estimate in a basin where 76 true loops disagree).
    ``loop_free``: where the loop-free optimum's solve starts (the caller composes the odometry along a spanning
    tree of ``base``: the optimum itself where ``base`` is a tree); ``initial`` without it. LM from an estimate
    the loops have bent unbends it slowly: 100 iterations and 31 s of a 120 s budget on GTSAM's w20000.
    Raises :class:`ConsistencyError` when no proposal could be solved.
    """
    t0 = time.perf_counter()
    deadline = t0 + budget_s
    innovation_deadline = t0 + INNOVATION_SHARE * budget_s
    attempts: dict[str, str] = {}
    iterations = 0
    # Every solve here is plain least squares over the set it tries, the objective its cost is measured with; a
    # loop's robust kernel is the live graph's insurance, not part of the question which loops are right.
    candidates = [msgspec.structs.replace(r, kernel=RobustKernelKind.NONE, kernel_param=0.0) for r in candidates]

    def lm_of(
        records: list[FactorRecord], start: gtsam.Values, cap: int = max_iterations, finish: bool = False
    ) -> gtsam.Values:
        """``finish``: the winner's solve, which runs past the budget: its values re-seed the live graph, whose
        estimate is then one Gauss-Newton step from them, and from a solve cut short that step can go far
        (GTSAM's w20000: a check's solution at 20.7 re-seeded to an estimate at 32,650)."""
        nonlocal iterations
        if time.perf_counter() > deadline and not finish:
            raise RuntimeError("skipped: out of the check's time budget")
        until = float("inf") if finish else deadline
        values, n = lm(graph_from_records(records), start, min(cap, max_iterations), relative_error_tol, until)
        iterations += n
        return values

    def residuals(values: gtsam.Values) -> list[float]:
        return [residual_d2(r, values) for r in candidates]

    base_graph = graph_from_records(base)

    def innovations(inliers: list[int], values: gtsam.Values, d2: list[float], t: float) -> list[float]:
        """``d2`` with the borderline loops left out judged by their innovation (its covariance from the joint
        marginal of their poses): a true loop left out disagrees by more than its own covariance allows when the
        rest of the graph is uncertain where it connects. Gross outliers (beyond ``BORDERLINE`` times ``t``) keep
        their residual, which only understates it; a joint marginal costs 1-25 ms on the field's graphs.

        Only where the covariances are honest (the fence does not bind): overstated, they overstate the
        estimate's uncertainty as much, and the innovation test then lets false loops by the dozen through
        (intel and CSAIL with 500 false loops).
        """
        if t < limit:
            return d2
        inside = set(inliers)
        border = sorted(  # the most plausible first: the time share may cut the rest
            (i for i, v in enumerate(d2) if i not in inside and t < v <= BORDERLINE * t), key=d2.__getitem__
        )
        if not border or time.perf_counter() > innovation_deadline:
            return d2
        out = list(d2)
        for i, v in innovation_d2(inliers, values, border, innovation_deadline).items():
            out[i] = v
        return out

    def innovation_d2(inliers: list[int], values: gtsam.Values, among: list[int], until: float) -> dict[int, float]:
        """The innovation d2 of each loop of ``among`` at the solution ``values`` of the set ``inliers``, from the
        joint marginal of its poses there (Sigma_rel): r^T (Sigma_loop + Sigma_rel)^-1 r for a loop out of the
        set, r^T (Sigma_loop - Sigma_rel)^-1 r for one in it, which equals its innovation against the set without
        it, with no solve of that set. A loop whose marginal fails, or that ``until`` cuts, is not in the answer."""
        try:
            marginals = gtsam.Marginals(graph_from_records(base + [candidates[i] for i in inliers]), values)
        except RuntimeError:
            return {}
        inside = set(inliers)
        out: dict[int, float] = {}
        for i in among:
            if time.perf_counter() > until:
                break
            r = candidates[i]
            a, b = r.keys
            try:
                joint = marginals.jointMarginalCovariance([a, b]).fullMatrix()
            except RuntimeError:
                continue
            T_est = values.atPose3(a).between(values.atPose3(b))
            rel = gates.relative_covariance(T_est, joint)
            cov = np.reshape(r.covariance, (6, 6)) + (-rel if i in inside else rel)
            if np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0):
                out[i] = gates.residual_d2(pose3_from_msg(r.measurement), cov, T_est)
        return out

    def without_outlying(best: _Proposal) -> _Proposal:
        """The winning set without the loops whose innovation is beyond the loops' scale.

        Sets are compared whole, and a false local loop in a set (two poses a few steps apart said to coincide)
        is only its share of the disagreement. sphere2500 with 100 local false loops: PCM refused 2493 -> 2495 and
        the final check put it back at a residual d2 of 16.4, under the threshold of 22.5, with an innovation (its
        disagreement with the rest of the set, what the gate tests on arrival) of 32.7. The true loops' residuals
        have a 90th percentile of 0.52 (the fence, 50 times it, just does not bind), and their largest innovation
        is 4.8. With 500 local false loops, five more got in at innovations of 15.2-25.3, under chi-square's
        quantile, while the true loops' largest was 6.7 (12.6 times the percentile). So a loop of the set needs an
        innovation under ``INNOVATION_FENCE`` times the percentile. The live graph's loops too: in another run
        with 500, a background check during the stream had let three in early (1 -> 3, 13 -> 15, 27 -> 31, when
        few loops tied those poses), and the final check kept them at residuals of 9.3-20.8 (error ratio 1.027);
        their innovations were 16.9-38.8 against a cap of 10.5, the true loops' largest 6.5. Only where the fence
        does not bind: where it does, the threshold is the fence, and an innovation rule there refused a true loop
        of KITTI 00 (innovation 8.93). With honest covariances the cap is far above the threshold and keeps the
        chi-square tail of true loops: sphere_bignoise_vertex3's largest innovation is 3.9 times the percentile.
        """
        scale = loops_scale(best.residual, limit)
        if fence <= 0 or scale is None:
            return best
        cap = INNOVATION_FENCE * scale
        started, tested = time.perf_counter(), 0
        for _ in range(INNOVATION_ROUNDS):
            screen = cap / INNOVATION_SCREEN
            tested_now = sorted((i for i in best.inliers if best.residual[i] > screen), key=lambda i: -best.residual[i])
            if not tested_now or time.perf_counter() > deadline:
                break
            innovation = innovation_d2(best.inliers, best.values, tested_now, deadline)
            tested += len(innovation)
            out = {i for i, v in innovation.items() if v > cap}
            if not out:
                break
            attempts["outlying_innovation"] = (
                ", ".join(f"{i}: {innovation[i]:.3g}" for i in sorted(out)) + f" > {cap:.3g}"
            )
            try:
                best = solved(best.name, [i for i in best.inliers if i not in out], best.values)
            except RuntimeError as exc:
                attempts["outlying_innovation"] += f"; solve without them failed: {first_line(exc)}"
                break
        if tested:
            attempts["innovations"] = f"{tested} innovations tested ({time.perf_counter() - started:.2f} s)"
        return best

    def with_agreeing(best: _Proposal) -> _Proposal:
        """The winning set with the loops left out that agree with its solution, while the cost falls.

        A proposal's growth stops after ``CLASSIFY_ROUNDS`` solves, and the trials move the solution too: on the
        KITTI 00 simulator, with every loop decided at the end of the stream (the live map was odometry), the
        winner had grown from 160 loops to 1,002 in four rounds and was still growing; 39 true loops agreed with
        its solution (d2 0.9-20.5 against a threshold of 22.5) and stayed out. Before the trials as well as after:
        with look-alikes 2-8 m from their place, the ten trials went to loops that agreed once their neighbours
        were in, and two runs of 13 true loops at d2 10,000 were never tried. Loops are only added here, never
        dropped: the trials let in loops from the chi-square tail, which a regrowth would drop again. Only where
        the fence does not bind: where it does, a loop that agrees barely may be one the pruning took out.
        """
        started, rounds = time.perf_counter(), 0
        for _ in range(CLASSIFY_ROUNDS):
            inside = set(best.inliers)
            agreeing = [i for i, v in enumerate(best.d2) if v <= t and i not in inside]
            if not agreeing or time.perf_counter() > deadline:
                break
            try:
                grown = solved(best.name, sorted(best.inliers + agreeing), best.values)
            except RuntimeError:
                break
            if grown.cost >= best.cost:
                break
            best, rounds = grown, rounds + 1
        if rounds:
            attempts["agreeing"] = (
                f"{len(best.inliers)} loops in after {rounds} rounds with the agreeing ones"
                f" ({time.perf_counter() - started:.2f} s)"
            )
        return best

    def ends_of(i: int) -> tuple[int, int]:
        """Loop ``i``'s keys, lower first (keys of one robot differ by the difference of its keyframe ids; another
        robot's are far apart)."""
        a, b = candidates[i].keys
        return (a, b) if a <= b else (b, a)

    def same_place(i: int, j: int) -> bool:
        """Loops ``i`` and ``j`` have both ends within ``REVISIT_SPAN`` ids of each other's."""
        (a0, a1), (b0, b1) = ends_of(i), ends_of(j)
        return abs(a0 - b0) <= REVISIT_SPAN and abs(a1 - b1) <= REVISIT_SPAN

    def is_local(i: int) -> bool:
        """Loop ``i``'s own two ends lie within ``REVISIT_SPAN`` ids of each other."""
        a, b = ends_of(i)
        return b - a <= REVISIT_SPAN

    def leave_out(best: _Proposal, members: list[int]) -> float | None:
        """The innovation of ``members`` in ``best``: twice the fall of the plain objective without them, from
        the converged solution; None where the solve without them fails (nothing else ties some pose)."""
        try:
            without = solved(best.name, [i for i in best.inliers if i not in members], best.values, TRIAL)
        except RuntimeError:
            return None
        return 2.0 * (best.objective - without.objective)

    def revisits(loops: list[int]) -> list[list[int]]:
        """``loops`` grouped into revisits: chained by ends within ``REVISIT_SPAN`` ids of each other's."""
        ends = {i: ends_of(i) for i in loops}
        group = {i: i for i in loops}

        def root(i: int) -> int:
            while group[i] != i:
                group[i] = group[group[i]]
                i = group[i]
            return i

        by_end = sorted(loops, key=lambda i: ends[i])
        for n, i in enumerate(by_end):  # a sweep along the first end: only neighbours there can chain
            for j in by_end[n + 1 :]:
                if ends[j][0] - ends[i][0] > REVISIT_SPAN:
                    break
                if abs(ends[j][1] - ends[i][1]) <= REVISIT_SPAN:
                    group[root(i)] = root(j)
        members: dict[int, list[int]] = {}
        for i in loops:
            members.setdefault(root(i), []).append(i)
        return list(members.values())

    def without_outlying_revisits(best: _Proposal) -> _Proposal:
        """The winning set without the revisits it would add whose innovation is beyond their loops' threshold.

        Where the fence binds, the price of an outlier is small, and a revisit whose loops agree with the map they
        bend wins on cost: on CSAIL, a group of 10 false loops raised the odometry's error from 8.3 to 102.5 and
        stayed in (error ratio 5.93), as did a false local loop at a residual of 5.45 against a threshold of 11.4
        (1.29). A revisit is one hypothesis (the place was seen again), so it is tested whole: its innovation (twice
        the rise of the plain objective it brings, from the converged solution) must be under its loops' count
        times the threshold. Those two came to 1.70 and 1.47 times that; on the field's clean graphs (CSAIL, intel,
        M3500, MIT, KITTI 00 and 05 in 2D) no revisit passes 0.36 times it. Loops alone, one at a time, do not
        separate: KITTI 00's true loop 3370 -> 2425 has an innovation of 1.47 times the threshold, in a revisit
        of 21 loops at 0.25 times theirs.
        """
        started, out = time.perf_counter(), []
        for members in revisits([i for i in best.inliers if not accepted[i]]):
            if time.perf_counter() > deadline:
                break
            innovation = leave_out(best, members)
            if innovation is not None and innovation > len(members) * t:
                out.append((members, innovation))
        if not out:
            return best
        attempts["outlying_revisits"] = (
            "; ".join(f"{len(m)} loops from {min(m)}: {v:.3g} > {len(m) * t:.3g}" for m, v in out)
            + f" ({time.perf_counter() - started:.2f} s)"
        )
        dropped = {i for m, _ in out for i in m}
        try:
            return solved(best.name, [i for i in best.inliers if i not in dropped], best.values, max_iterations)
        except RuntimeError as exc:
            attempts["outlying_revisits"] += f"; solve without them failed: {first_line(exc)}"
            return best

    def without_outlying_local(best: _Proposal) -> _Proposal:
        """The winning set without its local loops (ends within ``REVISIT_SPAN`` ids) whose innovation is beyond
        ``INNOVATION_FENCE`` times the loops' scale, each judged alone: the cap every loop has where the fence
        does not bind.

        A local loop closes no drift: the odometry between its ends is short and its covariance holds, so its
        innovation (its disagreement with the set without it) means what it means with honest covariances.
        Pooled in a revisit it hides, and the gate lets it in on arrival: intel with 100 local false loops kept
        1504 -> 1506 (two poses said to coincide), 524 -> 526 and 17 -> 19 at innovations of 1.64, 1.18 and
        0.47 times the threshold (0.19 times in 1504 -> 1506's revisit with nine true loops); together they put
        17 % on the map's error. M3500 with 500 kept 2685 -> 2701 at 0.46 times it (0.6 %). On the field's clean
        graphs the true local loops' largest innovation is 0.25 times the threshold (intel, 71 of them; M3500
        0.10, 656), the cap 0.4 times it (with the default fence). A false loop pulls its true neighbours'
        innovations up (1504 -> 1507 to 0.77 times), so each round takes out only the worst of each revisit.
        Loops far apart along the chain are left to the revisit test: one closing a drift alone is beyond the
        threshold itself (KITTI 00's 3370 -> 2425, 1.47 times). A joint marginal each screens; a solve without
        the loop confirms.
        """
        cap = INNOVATION_FENCE * t / fence  # t is the fence times the least bent solution's scale
        started, out = time.perf_counter(), []
        for _ in range(LOCAL_ROUNDS):
            local = [i for i in best.inliers if is_local(i)]
            if not local or time.perf_counter() > deadline:
                break
            screened = innovation_d2(best.inliers, best.values, local, deadline)
            worst: dict[int, tuple[int, float]] = {}  # per revisit: its worst loop confirmed over the cap
            for members in revisits([i for i, v in screened.items() if v > cap]):
                for i in sorted(members, key=lambda i: -screened[i]):
                    if time.perf_counter() > deadline:
                        break
                    innovation = leave_out(best, [i])
                    if innovation is not None and innovation > cap:
                        worst[min(members)] = (i, innovation)
                        break
            if not worst:
                break
            out += worst.values()
            dropped = {i for i, _ in worst.values()}
            try:
                fewer = solved(best.name, [i for i in best.inliers if i not in dropped], best.values, max_iterations)
                # A loop the dropped one had pushed out of its place goes back in once it agrees (intel with 500:
                # 1504 -> 1507, true, at d2 7.8 beside 1504 -> 1506 and 0.20 without it); the next round tests it.
                inside = set(fewer.inliers) | dropped
                back = [j for j, v in enumerate(fewer.d2) if v <= t and j not in inside and any(
                    same_place(j, i) for i in dropped)]  # fmt: skip
                best = solved(best.name, sorted(fewer.inliers + back), fewer.values, max_iterations) if back else fewer
            except RuntimeError as exc:
                attempts["outlying_local_failed"] = f"solve without {sorted(dropped)} failed: {first_line(exc)}"
                break
        if out:
            attempts["outlying_local"] = (
                ", ".join(f"{i}: {v:.3g}" for i, v in out) + f" > {cap:.3g} ({time.perf_counter() - started:.2f} s)"
            )
        return best

    def in_arrival_order(live: list[int], more: list[int]) -> gtsam.Values:
        """The held loops added to the live set a chunk at a time, in the order they came, each chunk kept where
        it agrees with the solution with it."""
        inliers, values = list(live), initial
        for k in range(0, len(more), ARRIVAL_CHUNK):
            trial = sorted(inliers + more[k : k + ARRIVAL_CHUNK])
            values = lm_of(base + [candidates[i] for i in trial], values, TRIAL)
            d2 = residuals(values)
            t_k = threshold(d2, limit, fence)
            inliers = [i for i in trial if d2[i] <= t_k]
        return values

    # Where each proposal starts: its solution, and the d2 of every candidate there.
    starts: list[tuple[str, gtsam.Values, list[float]]] = []

    def attempt(name: str, make) -> None:
        try:
            values = make()
            starts.append((name, values, residuals(values)))
        except RuntimeError as exc:
            attempts[name] = f"failed: {first_line(exc)}"

    live = [i for i, a in enumerate(accepted) if a]
    attempt("live", lambda: lm_of(base + [candidates[i] for i in live], initial))
    if starts and all(accepted) and max(starts[0][2], default=0.0) <= threshold(starts[0][2], limit, fence):
        _, values, d2 = starts[0]  # every loop is in and agrees: nothing to settle
        attempts["live"] = f"{len(candidates)} of {len(candidates)} loops agree"
        return Verdict(values, live, d2, threshold(d2, limit, fence), "live", float(len(live)), attempts,
                       iterations, time.perf_counter() - t0)  # fmt: skip
    more = [i for i, p in enumerate(proposed or []) if p and not accepted[i]]
    if more:
        attempt("live_proposed", lambda: lm_of(base + [candidates[i] for i in sorted(live + more)], initial, START))
    robust = base + [msgspec.structs.replace(r, kernel=RobustKernelKind.DCS, kernel_param=phi) for r in candidates]
    attempt("robust_estimate", lambda: lm_of(robust, initial, START))
    # The loop-free optimum: where the odometry alone puts every pose (a tree solves exactly).
    attempt("robust_odometry", lambda: lm_of(robust, lm_of(base, initial if loop_free is None else loop_free), START))
    # Every loop at once, each with the weight it was sent with: the majority pulls the solution its way, which is
    # how true loops refused against a map that a false one had bent (the gate refuses them all then) win back.
    attempt("all", lambda: lm_of(base + candidates, initial, START))
    for name, values in (all_starts or {}).items():
        attempt(name, lambda values=values: lm_of(base + candidates, values, START))
    if not starts:
        raise ConsistencyError(f"no start could be solved: {attempts}")
    # One scale for all: the least bent solution's. A solution bent by false loops inflates every residual, and
    # judged by its own spread it would pass them all.
    t = min(threshold(d2, limit, fence) for _, _, d2 in starts)

    def solved(
        name: str, inliers: list[int], start: gtsam.Values, cap: int = PROPOSAL, finish: bool = False
    ) -> _Proposal:
        values = lm_of(base + [candidates[i] for i in inliers], start, cap, finish)
        residual = residuals(values)
        d2 = innovations(inliers, values, residual, t)
        return _Proposal(name, inliers, values, d2, t, base_graph.error(values), residual)

    def start_cost(values: gtsam.Values, d2: list[float]) -> float:
        return base_graph.error(values) + 0.5 * float(np.minimum(d2, OUTLIER_COST * t).sum())

    proposals: list[_Proposal] = []
    seen: set[tuple[int, ...]] = set()

    def propose(name: str, values: gtsam.Values, d2: list[float]) -> None:
        best: _Proposal | None = None
        inliers = [i for i, v in enumerate(d2) if v <= t]
        if tuple(inliers) in seen:  # two starts that agree on the set make the same proposal
            attempts[name] = "same set as an earlier proposal"
            return
        seen.add(tuple(inliers))
        started = time.perf_counter()
        try:
            for _ in range(CLASSIFY_ROUNDS):  # grow: what agrees with this solution, next
                prop = solved(name, inliers, best.values if best else values)
                if proposals and prop.cost > ABANDON * min(p.cost for p in proposals):
                    best = prop  # far behind a proposal already made: not worth its solves
                    break
                if best is not None and prop.cost >= best.cost:
                    break
                best = prop
                inliers = [i for i, v in enumerate(prop.d2) if v <= t]
                if inliers == prop.inliers or time.perf_counter() > deadline:
                    break
            behind = bool(proposals) and best is not None and best.cost > ABANDON * min(p.cost for p in proposals)
            for _ in range(PRUNE_TRIALS if t < limit and not behind else 0):
                # Prune: where covariances are overstated (the fence binds), a loop that agrees only barely may be
                # a false one holding the solution where true ones cannot agree. Out it goes while the cost falls.
                # With honest covariances, d2 up to the limit is what true loops have.
                if best is None or time.perf_counter() > deadline:
                    break
                marginal = [i for i in best.inliers if best.d2[i] > PRUNE_SHARE * t]
                if not marginal:
                    break
                fewer = solved(name, [i for i in best.inliers if i not in marginal], best.values)
                regrown = solved(
                    name, [i for i, v in enumerate(fewer.d2) if v <= t and i not in marginal], fewer.values
                )
                if regrown.cost >= best.cost:
                    break
                best = regrown
        except RuntimeError as exc:
            attempts[name] = f"failed: {first_line(exc)}"
        if best is not None:
            attempts[name] = (
                f"{best.agreeing} of {len(candidates)} loops agree, cost {best.cost:.6g}"
                f" ({time.perf_counter() - started:.2f} s)"
            )
            proposals.append(best)

    starts.sort(key=lambda s: start_cost(s[1], s[2]))  # the most promising first; stable: the live set on ties
    for name, values, d2 in starts:
        propose(name, values, d2)
    # The fallback start: the live map far behind (a fast stream, the check at its end) shows every other start a
    # drift that no held loop agrees with, and no set grows from there (the KITTI 05 simulator: the live set won,
    # 618 of 627 true loops refused). Grown by the held loops in the order they came, the live set follows what
    # the live map would have done. Only then: as one start among the others it won on smallGrid3D, now and then,
    # with four true loops out.
    if proposals and len(more) > ARRIVAL_CHUNK:
        leading = min(proposals, key=lambda p: p.cost)
        if sum(leading.d2[i] > t for i in more) > ARRIVAL_SHARE * len(more):
            before = len(starts)
            attempt("arrival", lambda: in_arrival_order(live, more))
            if len(starts) > before:
                propose(*starts[-1])
    if not proposals:
        raise ConsistencyError(f"no proposal could be solved: {attempts}")
    best = min(proposals, key=lambda p: p.cost)  # the first of equals: the live set
    unanimous = [p for p in proposals if p.agreeing == len(candidates) and len(p.inliers) == len(candidates)]
    if unanimous and t >= limit:
        # Every loop in and every one agreeing with its own covariance leaves nothing to call an outlier. The
        # cost would still trade the odometry's strain for loops, and where the all-loop solve sits in a poor
        # local minimum that prices true loops out: MIT from the live estimate reaches 385.12 with all 20 loops
        # agreeing (the optimum is 20.60), and 13 of them out cost less. Only with covariances the fence does
        # not call overstated: loose ones let a bent map agree with everything.
        best = min(unanimous, key=lambda p: p.cost)
        attempts["unanimous"] = f"{best.name}: all {len(candidates)} loops in and agreeing"
    if t >= limit:  # before the trials too: they are for loops that disagree
        best = with_agreeing(best)
    # Trials: a loop the layers let through that no proposal could agree with may close a drift alone (its
    # residual left out is its whole innovation, and DCS ignores it). Each goes in if the cost falls with it.
    # With honest covariances the live graph's loops too: a proposal keeps only what is under the threshold, and
    # sphere_bignoise_vertex3's chi-square tail was live, left out and never tried (3 of 6,448 retracted in one
    # run of bench pgo, file error 1.0012 times the best known; 1.01 to 1.04 times the threshold at that optimum).
    tried_too = set(more) | ({i for i, a in enumerate(accepted) if a} if t >= limit else set())
    trials = sorted((i for i in tried_too if best.d2[i] > t), key=lambda i: best.d2[i])[:ADD_TRIALS]
    # Once in, a loop counts at its residual as long as that is under the outlier's price: with honest
    # covariances (the fence does not bind) that is what truncated least squares keeps. The quantile alone
    # leaves out N (1 - p) true loops of N by chance: 6 of sphere_bignoise_vertex3's 6,448 (d2 1,908-2,279 at
    # the best known optimum against a threshold of 1,888), 0.2 % on its error. Overstated covariances keep the
    # quantile: there the price is what a bent map pays for a false loop.
    admit = OUTLIER_COST * t if t >= limit else t
    started = time.perf_counter()
    for i in trials:
        if time.perf_counter() > deadline:
            break
        try:
            tried = solved(best.name, sorted(best.inliers + [i]), best.values, TRIAL)
        except RuntimeError:
            continue
        # In only if it agrees once in: a false local loop (two poses a few steps apart said to coincide) bends
        # the map a little and lowers the cost while it still disagrees (CSAIL: d2 33.6 -> 14.3 against a
        # threshold of 11.4; two such loops put a third on the map's error). Where the fence binds, its
        # innovation must agree too: the price of an outlier is small there, and intel with 500 random false
        # loops let in one (11 -> 522) that went from a d2 of 93.9 out to 0.24 in, the cost falling by 1.6, at
        # an innovation of 3.9 against a threshold of 3.5 (error ratio 1.082). CSAIL's true loop that closes a
        # drift alone (2,109 out, 0.63 in) has an innovation of 7.0 against 11.4.
        innovation = 2.0 * (tried.objective - best.objective)
        if tried.cost < best.cost and tried.residual[i] <= admit and (t >= limit or innovation <= t):
            best = tried
    if t >= limit:
        best = without_outlying(with_agreeing(best))
    if trials:
        attempts["trials"] = f"{len(trials)} loops tried one by one ({time.perf_counter() - started:.2f} s)"
    try:  # the winner's solve to convergence (a proposal's solves stop early: they only compare)
        best = solved(best.name, best.inliers, best.values, max_iterations, finish=True)
    except RuntimeError as exc:
        attempts["final"] = f"failed: {first_line(exc)}"
    if t < limit:
        best = without_outlying_revisits(without_outlying_local(best))
    return Verdict(best.values, best.inliers, best.d2, t, best.name, float(best.agreeing), attempts,
                   iterations, time.perf_counter() - t0)  # fmt: skip
