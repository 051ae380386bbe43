"""``msn-backend bench robust``: the robust-SLAM outlier benchmark on a real pose graph, streamed incrementally.

The protocol of Suenderhauf and Protzel's Vertigo (also used by the RRR, DCS and GNC papers): false loop closures
are added to a real pose graph with the file's own loop information, and the spoiled graph is solved. Here it is
streamed through the backend with its default configuration, pose by pose as a robot would send it, and the
result is scored against the outlier-free graph: ``error_ratio`` is the estimate's error on the clean graph (the
file's own Gaussian factors, no kernel) over the clean graph's batch optimum, ``ate_rmse_m`` the position error
against that optimum. The same file is solved by batch baselines in the same run: LM, Huber LM, DCS LM and GNC with
truncated least squares (GTSAM's ``GncLMOptimizer``), all from the odometry chain.

False loops (:func:`spoil`), as Vertigo's generator makes them: two poses, and a measurement claiming they nearly
coincide (translation N(0, 0.3 m) per axis, rotation N(0, 10 deg) per axis, planar for 2D graphs), with the
information of a loop of the file. ``random``: any two poses; ``local``: 2-20 poses apart; ``group``: runs of 10
between two stretches of trajectory, made mutually consistent along the file's odometry (stronger than Vertigo's
groups, which repeat one measurement, and exactly what pairwise consistency cannot refuse).
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import time
from collections.abc import Callable
from pathlib import Path

import gtsam
import numpy as np

from benchmarks.loops import ate_m
from benchmarks.pgo import feed, odometry_values
from factors.builders import gaussian_noise, msg_from_pose3, pose3_from_msg
from frontends.posegraph import Edge, PoseGraph, plan, read_pose_graph, stream
from msn_backend import schema
from msn_backend.backend import Backend
from msn_backend.config import Config
from msn_backend.errors import first_line
from msn_backend.loops import gates
from msn_backend.loops.closer import LoopStatus

Progress = Callable[[int, int], None]
GROUP_SIZE = 10
LOCAL_SPAN = 20
FALSE_TRANS_SIGMA_M = 0.3
FALSE_ROT_SIGMA_RAD = np.radians(10.0)
ROBOT = "robot"
MAX_DRAWS = 100
"""Draws per false loop before spoil gives up (a ``keep`` that refuses nearly everything)."""


class OutlierKind(enum.StrEnum):
    RANDOM = "random"
    LOCAL = "local"
    GROUP = "group"


def is_odometry(e: Edge) -> bool:
    return abs(e.j - e.i) == 1


def spoil(
    graph: PoseGraph, kind: OutlierKind, count: int, seed: int, keep: Callable[[Edge], bool] | None = None
) -> list[Edge]:
    """``count`` false loops for ``graph`` (see the module docstring); deterministic for a seed.

    ``keep``: a draw it refuses is skipped and the drawing goes on, so the loops it keeps are those of the plain
    draw, in order, and more of them follow (:func:`refuted_by`)."""
    rng = np.random.default_rng(seed)
    ids = graph.pose_ids
    n = len(ids)
    loops = [e for e in graph.edges if not is_odometry(e)] or list(graph.edges)
    chain = {e.i: e for e in graph.edges if e.j == e.i + 1}
    size = GROUP_SIZE if kind is OutlierKind.GROUP else 1
    out: list[Edge] = []
    for _ in range(MAX_DRAWS * count):
        if len(out) >= count:
            break
        g = min(size, count - len(out))
        a = int(rng.integers(0, n - g))
        if kind is OutlierKind.LOCAL:
            b = int(rng.integers(a, min(n - g, a + LOCAL_SPAN + 1)))
        else:
            b = int(rng.integers(0, n - g))
        a, b = min(a, b), max(a, b)
        b = max(b, a + 2)  # never an odometry pair
        if b + g > n:
            continue
        if graph.planar:
            x, y, th = rng.normal(0.0, FALSE_TRANS_SIGMA_M, 2).tolist() + [rng.normal(0.0, FALSE_ROT_SIGMA_RAD)]
            z = gtsam.Pose3(gtsam.Rot3.Rz(th), np.array([x, y, 0.0]))
        else:
            t, r = rng.normal(0.0, FALSE_TRANS_SIGMA_M, 3), rng.normal(0.0, FALSE_ROT_SIGMA_RAD, 3)
            z = gtsam.Pose3(gtsam.Rot3.RzRyRx(r[0], r[1], r[2]), t)
        cov = loops[int(rng.integers(len(loops)))].covariance
        T_a, T_b = gtsam.Pose3(), gtsam.Pose3()  # T_{a, a+k} and T_{b, b+k} along the file's odometry
        for k in range(g):
            ia, ib = ids[a + k], ids[b + k]
            edge = Edge(ia, ib, msg_from_pose3(T_a.inverse().compose(z).compose(T_b)), cov.copy(), -1)
            if keep is None or keep(edge):
                out.append(edge)
            if k + 1 < g:
                step_a, step_b = chain.get(ia), chain.get(ib)
                if step_a is None or step_b is None:
                    break  # the stretch leaves the chain: the group ends here
                T_a = T_a.compose(pose3_from_msg(step_a.T_i_j))
                T_b = T_b.compose(pose3_from_msg(step_b.T_i_j))
    if len(out) < count:
        raise ValueError(f"only {len(out)} of {count} false loops drawn in {MAX_DRAWS * count} draws")
    return out[:count]


def reversed_edge(e: Edge) -> Edge:
    T, cov = gates.reversed_measurement(pose3_from_msg(e.T_i_j), e.covariance)
    return Edge(e.j, e.i, msg_from_pose3(T), cov, e.line)


def with_edges(graph: PoseGraph, edges: list[Edge]) -> PoseGraph:
    out = copy.copy(graph)
    out.edges = edges
    return out


def write_g2o(graph: PoseGraph, path: str | Path) -> None:
    """The graph as a g2o file (planar graphs as VERTEX_SE2 / EDGE_SE2), for other solvers and ``bench pgo``."""
    lines = []
    for i, p in sorted(graph.vertices.items()):
        T = pose3_from_msg(p)
        if graph.planar:
            lines.append(f"VERTEX_SE2 {i} {T.x():.17g} {T.y():.17g} {T.rotation().yaw():.17g}")
        else:
            lines.append(f"VERTEX_SE3:QUAT {i} " + " ".join(f"{v:.17g}" for v in [*p.t, *p.q]))
    for e in graph.edges:
        T = pose3_from_msg(e.T_i_j)
        if graph.planar:
            idx = [3, 4, 2]  # [x, y, theta] in the lifted [rx ry rz tx ty tz]
            info = np.linalg.inv(e.covariance[np.ix_(idx, idx)])
            upper = [info[r, c] for r in range(3) for c in range(r, 3)]
            values = [T.x(), T.y(), T.rotation().yaw(), *upper]
            lines.append(f"EDGE_SE2 {e.i} {e.j} " + " ".join(f"{v:.17g}" for v in values))
        else:
            swap = [3, 4, 5, 0, 1, 2]  # GTSAM [rot, trans] -> g2o [trans, rot]
            info = np.linalg.inv(e.covariance)[np.ix_(swap, swap)]
            upper = [info[r, c] for r in range(6) for c in range(r, 6)]
            values = [*e.T_i_j.t, *e.T_i_j.q, *upper]
            lines.append(f"EDGE_SE3:QUAT {e.i} {e.j} " + " ".join(f"{v:.17g}" for v in values))
    Path(path).write_text("\n".join(lines) + "\n")


# -- scoring ---------------------------------------------------------------------------------------------


def file_graph(
    graph: PoseGraph, key: Callable[[int], int], start: gtsam.Values, loop_kernel=None
) -> gtsam.NonlinearFactorGraph:
    """The file's own factors (a tight prior on the first pose fixes the gauge, as the backend does)."""
    g = gtsam.NonlinearFactorGraph()
    first = key(plan(graph)[0].pose_id)
    g.add(gtsam.PriorFactorPose3(first, start.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    for e in graph.edges:
        model = gaussian_noise(e.covariance)
        if loop_kernel is not None and not is_odometry(e):
            model = gtsam.noiseModel.Robust.Create(loop_kernel, model)
        g.add(gtsam.BetweenFactorPose3(key(e.i), key(e.j), pose3_from_msg(e.T_i_j), model))
    return g


def _lm(graph: gtsam.NonlinearFactorGraph, start: gtsam.Values) -> gtsam.Values:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-9)
    return gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()


def best_optimum(graph: gtsam.NonlinearFactorGraph, start: gtsam.Values) -> tuple[gtsam.Values, dict[str, str]]:
    """The lowest of LM from ``start`` and from chordal initialisation (each may fail: reported)."""
    found: list[tuple[float, gtsam.Values]] = []
    attempts: dict[str, str] = {}
    for name in ("odometry", "chordal"):
        try:
            init = start if name == "odometry" else gtsam.InitializePose3.initialize(graph)
            values = _lm(graph, init)
            err = graph.error(values)
            attempts[name] = f"{err:.9g}"
            found.append((err, values))
        except RuntimeError as exc:
            attempts[name] = f"failed: {first_line(exc)}"
    if not found:
        raise RuntimeError(f"no batch optimum of the clean graph could be computed: {attempts}")
    return min(found, key=lambda f: f[0])[1], attempts


@dataclasses.dataclass
class Score:
    error_ratio: float
    ate_rmse_m: float


class Scorer:
    """Scores an estimate against the clean graph's optimum."""

    def __init__(self, clean: PoseGraph, key: Callable[[int], int]):
        self.keys = [key(i) for i in clean.pose_ids]
        start = odometry_values(clean, key)
        self.graph = file_graph(clean, key, start)
        self.optimum, self.attempts = best_optimum(self.graph, start)
        self._set_reference()

    def _set_reference(self) -> None:
        self.optimum_error = self.graph.error(self.optimum)
        self._ref = np.stack([self.optimum.atPose3(k).matrix() for k in self.keys])

    def consider(self, name: str, start: gtsam.Values) -> None:
        """One more start for the clean graph's optimum: LM from ``start`` (the backend's own run of the clean
        graph), kept where it ends lower. MIT's odometry and chordal starts end at 385.12 (chordal throws) while
        its optimum is 20.60: divided by the former, a ratio flatters every estimate 19 times."""
        try:
            values = _lm(self.graph, start)
        except RuntimeError as exc:
            self.attempts[name] = f"failed: {first_line(exc)}"
            return
        err = self.graph.error(values)
        self.attempts[name] = f"{err:.9g}"
        if err < self.optimum_error:
            self.optimum = values
            self._set_reference()

    def __call__(self, values: gtsam.Values) -> Score:
        est = np.stack([values.atPose3(k).matrix() for k in self.keys])
        return Score(self.graph.error(values) / self.optimum_error, ate_m(self._ref, est))


PLAUSIBLE_P = 0.999
"""Chi-square quantile of :func:`innovations` under which a false loop is one its own noise model explains."""


def innovations(edges: list[Edge], score: Scorer, key: Callable[[int], int]) -> dict[str, float]:
    """Each edge's innovation against the clean graph, "i->j": d2 of its measurement at the clean optimum under
    its own covariance plus the two poses' relative covariance there (their joint marginal).

    Vertigo's generator draws a measurement near the identity and never checks it against the map. Two poses a few
    steps apart where the robot hardly moved then get a "false" loop that is a fair sample of its own noise model
    given the true map (CSAIL with 500 local false loops: 410 -> 412 at 2.27, chi-square(3)'s median, while 4 of
    CSAIL's 128 true loops are above it). No test on the measurements and their covariances refuses such a loop
    without refusing those true loops with it.
    """
    innovation = innovation_of(score, key)
    return {f"{e.i}->{e.j}": innovation(e) for e in edges}


def innovation_of(score: Scorer, key: Callable[[int], int]) -> Callable[[Edge], float]:
    """An edge's innovation against ``score``'s clean graph (see :func:`innovations`); its marginals computed once."""
    marginals = gtsam.Marginals(score.graph, score.optimum)

    def innovation(e: Edge) -> float:
        a, b = key(e.i), key(e.j)
        T = score.optimum.atPose3(a).between(score.optimum.atPose3(b))
        rel = gates.relative_covariance(T, marginals.jointMarginalCovariance([a, b]).fullMatrix())
        return gates.residual_d2(pose3_from_msg(e.T_i_j), e.covariance + rel, T)

    return innovation


def plausible_limit(planar: bool) -> float:
    """The innovation under which a false loop is one its own noise model explains (3 DoF planar, 6 in 3D)."""
    return gates.chi2_threshold(PLAUSIBLE_P, 3 if planar else 6)


def refuted_by(clean: PoseGraph) -> Callable[[Edge], bool]:
    """Whether a false loop's innovation against ``clean`` is over :func:`plausible_limit` (for
    ``spoil(..., keep=...)``): a loop its own noise model refutes, given the true map."""
    key = lambda i: i  # noqa: E731
    innovation, limit = innovation_of(Scorer(clean, key), key), plausible_limit(clean.planar)
    return lambda e: innovation(e) > limit


# -- baselines -------------------------------------------------------------------------------------------


def baselines(spoiled: PoseGraph, key: Callable[[int], int], cfg: Config, score: Scorer) -> dict:
    """Batch solvers on the spoiled file from its odometry; a baseline that fails is reported, never fatal."""
    start = odometry_values(spoiled, key)
    M = gtsam.noiseModel.mEstimator
    out: dict[str, float | str] = {}
    runs = {
        "lm": lambda: _lm(file_graph(spoiled, key, start), start),
        "huber_lm": lambda: _lm(file_graph(spoiled, key, start, M.Huber.Create(cfg.graph.loop_kernel_param)), start),
        "dcs_lm": lambda: _lm(file_graph(spoiled, key, start, M.DCS.Create(1.0)), start),
        "gnc_tls": lambda: _gnc(file_graph(spoiled, key, start), start, spoiled),
    }
    for name, solve in runs.items():
        t0 = time.perf_counter()
        try:
            s = score(solve())
            out[f"{name}_error_ratio"], out[f"{name}_ate_m"] = s.error_ratio, s.ate_rmse_m
        except RuntimeError as exc:
            out[f"{name}_error"] = first_line(exc)
        out[f"{name}_s"] = time.perf_counter() - t0
    return out


def _gnc(graph: gtsam.NonlinearFactorGraph, start: gtsam.Values, spoiled: PoseGraph) -> gtsam.Values:
    """GNC-TLS over the whole graph with the gauge prior and the odometry as known inliers."""
    params = gtsam.GncLMParams()
    known = [0] + [n + 1 for n, e in enumerate(spoiled.edges) if is_odometry(e)]
    params.setKnownInliers(known)
    return gtsam.GncLMOptimizer(graph, start, params).optimize()


# -- the run ---------------------------------------------------------------------------------------------


def _stream(graph: PoseGraph, cfg: Config, progress: Progress | None) -> tuple[Backend, list, dict, gtsam.Values]:
    """The graph through an in-process backend as a robot streams it; (backend, messages, summary, live estimate)."""
    batches = list(stream(graph, robot=ROBOT))
    encoded = [[(type(m).__name__, schema.encode(m)) for m in batch] for batch in batches]
    backend = Backend.create(cfg, None)
    backend.wait_ready()
    feed(backend, encoded, progress)
    live = backend.core.estimate()
    summary = backend.close()
    return backend, [m for batch in batches for m in batch], summary, live


def false_loop_seqs(spoiled: PoseGraph, messages: list, false_ids: set[int]) -> set[int]:
    """The seqs of the loop messages that carry one of the edges ``false_ids`` (by ``id``), matched along the
    streaming plan and not by their two poses: a file can hold a true loop between the same two poses as a false
    one (M3500 has 1856 -> 1861, 2512 -> 2545, 2935 -> 2944 and 3392 -> 3396, all drawn at 500 false loops), and
    matched by pair the true one counts as false."""
    loop_messages = (m for m in messages if isinstance(m, schema.RelativePose) and m.kind is schema.RelativeKind.LOOP)
    out: set[int] = set()
    for step in plan(spoiled):
        for e, m in zip(step.loops, loop_messages, strict=False):
            if (m.from_id, m.to_id) != (e.i, e.j):
                raise RuntimeError(f"loop message {m.from_id} -> {m.to_id} does not follow the plan's {e.i} -> {e.j}")
            if id(e) in false_ids:
                out.add(m.seq)
    return out


def run(
    path: str | Path,
    cfg: Config,
    kind: OutlierKind = OutlierKind.RANDOM,
    count: int = 100,
    seed: int = 0,
    reverse: bool = False,
    progress: Progress | None = None,
    with_baselines: bool = True,
    write: str | Path | None = None,
    refutable_only: bool = False,
) -> dict:
    """``write``: also save the spoiled graph there as g2o (``bench pgo FILE --clean ORIGINAL`` scores it).
    ``refutable_only``: only false loops whose own noise model refutes them given the clean map
    (:func:`refuted_by`); Vertigo's generator does not ask."""
    path = Path(path)
    clean = read_pose_graph(path, cfg.graph.planar_lift_scale)
    false_edges = spoil(clean, kind, count, seed, keep=refuted_by(clean) if refutable_only else None)
    spoiled = with_edges(clean, clean.edges + false_edges)
    if reverse:  # every loop written newer -> older (g2o files write older -> newer)
        spoiled = with_edges(spoiled, [e if is_odometry(e) else reversed_edge(e) for e in spoiled.edges])
    if write is not None:
        write_g2o(spoiled, write)
    false_ids = {id(e) for e in spoiled.edges[len(clean.edges) :]}

    t0 = time.perf_counter()
    backend, messages, summary, live = _stream(spoiled, cfg, progress)
    ours_s = time.perf_counter() - t0
    key = lambda i: backend.keys.pose(ROBOT, i)  # noqa: E731
    score = Scorer(clean, key)

    false_seqs = false_loop_seqs(spoiled, messages, false_ids)
    n_true = sum(isinstance(m, schema.RelativePose) and m.kind is schema.RelativeKind.LOOP for m in messages) - len(
        false_seqs
    )
    loops = backend.loops.loops
    accepted = [lp for lp in loops if lp.status is LoopStatus.ACCEPTED]
    accepted_false = sum(lp.origin.seq in false_seqs for lp in accepted)
    accepted_true = len(accepted) - accepted_false
    estimate = backend.core.estimate()
    by_layer: dict[str, int] = {}
    for lp in loops:
        if lp.status is LoopStatus.REJECTED:
            name = f"{lp.layer.value}_{'false' if lp.origin.seq in false_seqs else 'true'}"
            by_layer[name] = by_layer.get(name, 0) + 1

    t0 = time.perf_counter()
    clean_backend, _, clean_summary, _ = _stream(clean, cfg, None)
    clean_s = time.perf_counter() - t0
    clean_estimate = clean_backend.core.estimate()
    score.consider("clean_run", clean_estimate)  # before anything is scored: one reference for every figure
    ours, ours_live = score(estimate), score(live)
    try:
        innovation = innovations(false_edges, score, key)
        limit = plausible_limit(clean.planar)
        plausibility = {"false_loops_plausible": sum(v <= limit for v in innovation.values())}
    except RuntimeError as exc:  # the clean graph's marginals: an ill-conditioned graph reports, never stops
        innovation, plausibility = {}, {"innovations_failed": first_line(exc)}
    in_false = {
        f"{min(lp.id_from, lp.id_to)}->{max(lp.id_from, lp.id_to)}" for lp in accepted if lp.origin.seq in false_seqs
    }
    out = {
        "benchmark": "robust",
        "dataset": path.name,
        "kind": kind.value,
        "count": count,
        "seed": seed,
        "reverse": reverse,
        "refutable_only": refutable_only,
        "poses": len(clean.pose_ids),
        "true_loops": n_true,
        "false_loops": len(false_seqs),
        "error_ratio": ours.error_ratio,
        "ate_rmse_m": ours.ate_rmse_m,
        "live_error_ratio": ours_live.error_ratio,
        "live_ate_rmse_m": ours_live.ate_rmse_m,
        "loop_precision": accepted_true / len(accepted) if accepted else float("nan"),
        "loop_recall": accepted_true / n_true if n_true else float("nan"),
        "accepted_false": accepted_false,
        **plausibility,
        "accepted_false_innovations": {n: innovation[n] for n in sorted(in_false) if n in innovation},
        "rejected_by_layer": by_layer,
        "retractions": summary["loops_retracted"],
        "reinstatements": summary["loops_reinstated"],
        "confirmations": summary["loops_confirmed"],
        "p99_update_ms": summary["p99_update_ms"],
        "clean_p99_update_ms": clean_summary["p99_update_ms"],
        "p99_ratio": summary["p99_update_ms"] / clean_summary["p99_update_ms"],
        "clean_run_error_ratio": score(clean_estimate).error_ratio,
        "optimum_error": score.optimum_error,
        "optimum_attempts": score.attempts,
        "ours_total_s": ours_s,
        "clean_total_s": clean_s,
    }
    if with_baselines:
        out.update(baselines(spoiled, key, cfg, score))
    return out
