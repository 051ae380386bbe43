"""Geometric verification of loop candidates.

Place recognition only says two keyframes look alike; one wrong loop closure bends the whole map. A
candidate is accepted only if enough local feature matches agree on one rigid motion, found by RANSAC
(3D-3D where both keyframes have depth, PnP where only one has), and the motion comes back with a
covariance for the loop factor: 6x6 in GTSAM tangent order ``[rot, trans]`` for the right perturbation
``T_query_match * Exp(xi)``. The 3D-3D pose is refitted with weights from a range-dependent noise model
estimated from the inliers' own residuals, so it is as accurate as the data allows and its covariance holds
about every axis (NEES ~1 per DoF on the KITTI simulator); a robust kernel on the loop factor then only has
to act on what is beyond that noise.

Pure core code: numpy, SciPy and OpenCV only, no transport, no file system.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy.optimize import nnls

from msn_backend.schema import Intrinsics, LocalFeatures

if TYPE_CHECKING:
    from msn_backend.config import LoopConfig

SIGMA_FLOOR_M = 0.01
"""Smallest 3D residual sigma (m): near-perfect data must not yield absurdly tight loop covariances."""
SIGMA_FLOOR_PX = 0.5
"""Smallest reprojection residual sigma (px), for the same reason."""
MAX_CONDITION = 1e8
"""Largest condition number of the Jacobi-scaled Hessian before the geometry counts as degenerate."""
MAX_ROT_SIGMA_RAD = 0.05
"""Largest rotation sigma (about any axis) of a verified loop; beyond it the inliers barely constrain it."""
MIN_SAMPLE_AREA_M2 = 1e-6
"""Triangle area below which a 3-point RANSAC sample is collinear and gives no rotation."""
PNP_CONFIDENCE = 0.999999
"""OpenCV stops early only once this confident; it must be < 1, so the configured count is a maximum."""
VARIANCE_REFITS = 2
"""Rounds of (estimate the range-dependent noise model, weighted refit) after the inliers are fixed."""
MAX_WEIGHT_RATIO = 100.0
"""Largest ratio of the weights of two 3D-3D inliers (a factor of 10 in residual sigma)."""
_BLOCK = 1 << 21
"""Elements per block of the pairwise distance and hypothesis scoring arrays (bounds memory)."""


class VerifyMethod(enum.StrEnum):
    RIGID_3D3D = "3d3d"
    """Both keyframes have depth for the matched features: closed-form rigid fit."""
    PNP = "pnp"
    """One keyframe has depth, the other keypoints and intrinsics: perspective-n-point."""
    NONE = "none"
    """No geometry to verify with."""


@dataclass(frozen=True, eq=False)
class FeatureSet:
    """A keyframe's local features decoded once (the backend keeps one per keyframe)."""

    keypoints: np.ndarray
    """(N, 2) float32 pixels."""
    descriptors: np.ndarray
    """(N, D) float32 unit rows, or uint8 (binary, Hamming)."""
    points_cam: np.ndarray
    """(N, 3) float32 camera-frame points; rows without depth are zeros."""
    has_depth: np.ndarray
    """(N,) bool."""
    intrinsics: Intrinsics | None

    def __post_init__(self) -> None:
        n = self.keypoints.shape[0]
        if self.keypoints.shape != (n, 2):
            raise ValueError(f"keypoints must be (N, 2), got {self.keypoints.shape}")
        if self.descriptors.ndim != 2 or self.descriptors.shape[0] != n:
            raise ValueError(f"descriptors must be ({n}, D), got {self.descriptors.shape}")
        if self.points_cam.shape != (n, 3):
            raise ValueError(f"points_cam must be ({n}, 3), got {self.points_cam.shape}")
        if self.has_depth.shape != (n,) or self.has_depth.dtype != np.bool_:
            raise ValueError(f"has_depth must be ({n},) bool, got {self.has_depth.shape} {self.has_depth.dtype}")

    @property
    def binary(self) -> bool:
        return self.descriptors.dtype == np.uint8

    @classmethod
    def from_msg(cls, features: LocalFeatures, intrinsics: Intrinsics | None) -> FeatureSet:
        """Decode and normalise: float descriptors to unit rows (so L2 ranks like cosine), depth mask to bool."""
        keypoints = np.array(features.keypoints.to_numpy(), dtype=np.float32).reshape(-1, 2)
        n = keypoints.shape[0]
        raw = features.descriptors.to_numpy()
        if raw.dtype == np.uint8:
            descriptors = np.array(raw)
        elif raw.dtype.kind == "f":
            descriptors = np.array(raw, dtype=np.float32)
            norms = np.linalg.norm(descriptors, axis=1, keepdims=True)
            descriptors /= np.where(norms > 0, norms, 1.0)
        else:
            raise ValueError(f"descriptors must be float or uint8, got {raw.dtype}")
        if features.points_cam is None:
            points = np.zeros((n, 3), np.float32)
        else:
            points = np.array(features.points_cam.to_numpy(), dtype=np.float32)
        if features.has_depth is not None:
            has_depth = features.has_depth.to_numpy().astype(bool)
        elif features.points_cam is not None:
            has_depth = points[:, 2] > 0  # the schema leaves rows without depth at zero
        else:
            has_depth = np.zeros(n, bool)
        has_depth &= np.isfinite(points).all(axis=1)
        for a in (keypoints, descriptors, points, has_depth):
            a.flags.writeable = False
        return cls(keypoints, descriptors, points, has_depth, intrinsics)


@dataclass(frozen=True, eq=False)
class Verification:
    """Outcome of one candidate; ``T_query_match`` and ``covariance`` are set exactly when accepted."""

    accepted: bool
    reason: str
    """Empty when accepted, else a short human reason with the numbers ("12 inliers < 15")."""
    method: VerifyMethod
    matches: int
    """Putative matches after the ratio test and the mutual check."""
    inliers: int
    inlier_ratio: float
    """Inliers over the putative matches the method could use (those with the depth it needs)."""
    T_query_match: np.ndarray | None
    """4x4, maps match-camera points into the query camera frame."""
    covariance: np.ndarray | None
    """6x6 [rot, trans] of T_query_match for a right perturbation, SPD."""
    residual_rms: float
    """Over inliers: metres (3D-3D) or pixels (PnP); NaN when no pose was fitted."""


class _Kind(enum.Enum):
    """Which geometry a candidate is verified with; the value names the matches it can use."""

    RIGID = "with depth in both keyframes"
    PNP = "with depth in the match keyframe"
    """Match points projected into the query image."""
    PNP_INV = "with depth in the query keyframe"
    """Query points projected into the match image; the fit is T_match_query."""


# -- descriptor matching ---------------------------------------------------------------------------------


def match_descriptors(query: np.ndarray, match: np.ndarray, ratio: float) -> np.ndarray:
    """(M, 2) index pairs [query row, match row]: mutual nearest neighbours passing Lowe's ratio test.

    Float rows are compared by L2 distance (cosine ranking for unit rows), uint8 rows by Hamming distance.
    """
    if query.ndim != 2 or match.ndim != 2 or query.shape[1] != match.shape[1]:
        raise ValueError(f"descriptor shapes {query.shape} and {match.shape} do not match")
    if (query.dtype == np.uint8) != (match.dtype == np.uint8):
        raise ValueError(f"cannot match {query.dtype} descriptors against {match.dtype}")
    n, m = len(query), len(match)
    if n == 0 or m == 0:
        return np.empty((0, 2), np.int64)
    binary = query.dtype == np.uint8
    # Hamming distance as a matrix product of bits: |a| + |b| - 2 a.b, exact in float32 for <= 2^24 bits.
    a = np.unpackbits(query, axis=1).astype(np.float32) if binary else np.asarray(query, np.float32)
    b = np.unpackbits(match, axis=1).astype(np.float32) if binary else np.asarray(match, np.float32)
    aa, bb = (a * a).sum(1), (b * b).sum(1)
    best = np.empty(n, np.int64)
    ok = np.empty(n, bool)
    col_d = np.full(m, np.inf)
    col_i = np.zeros(m, np.int64)
    rows = max(1, _BLOCK // m)
    for s in range(0, n, rows):
        d = (aa[s : s + rows, None] + bb[None, :] - 2.0 * (a[s : s + rows] @ b.T)).astype(np.float64)
        d = np.round(d) if binary else np.sqrt(np.maximum(d, 0.0))
        best[s : s + rows] = d.argmin(1)
        if m > 1:
            two = np.partition(d, 1, axis=1)
            ok[s : s + rows] = two[:, 0] < ratio * two[:, 1]  # equal distances (ties) fail
        else:
            ok[s : s + rows] = True
        c_min, c_arg = d.min(0), d.argmin(0) + s
        better = c_min < col_d  # strict: the first row keeps a tie, as argmin does within a block
        col_d[better], col_i[better] = c_min[better], c_arg[better]
    rows_q = np.arange(n)
    keep = ok & (col_i[best] == rows_q)
    return np.stack([rows_q[keep], best[keep]], axis=1)


# -- verification ----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Fit:
    """A pose with its inliers among the usable matches, before the acceptance checks."""

    T: np.ndarray
    inliers: np.ndarray
    """(M,) bool over the usable matches."""
    information: np.ndarray
    """6x6 information matrix (inverse covariance) of T from the inliers, noise scale and floors applied."""
    residual_rms: float


def verify(query: FeatureSet, match: FeatureSet, cfg: LoopConfig, seed: int) -> Verification:
    """Match local features, fit T_query_match robustly and accept it only if the inliers pin it down."""
    if query.binary != match.binary or query.descriptors.shape[1] != match.descriptors.shape[1]:
        why = f"descriptors differ: {_desc_kind(query)} vs {_desc_kind(match)}"
        return _rejected(VerifyMethod.NONE, why)
    can_3d3d = bool(query.has_depth.any() and match.has_depth.any())
    can_pnp = bool(match.has_depth.any() and query.intrinsics is not None)  # match points into query image
    can_pnp_inv = bool(query.has_depth.any() and match.intrinsics is not None)  # query points into match image
    if not (can_3d3d or can_pnp or can_pnp_inv):
        return _rejected(VerifyMethod.NONE, _no_geometry_reason(query, match))

    pairs = match_descriptors(query.descriptors, match.descriptors, cfg.match_ratio)
    n_matches = len(pairs)
    qd, md = query.has_depth[pairs[:, 0]], match.has_depth[pairs[:, 1]]
    none = np.zeros(n_matches, bool)
    usable = {
        _Kind.RIGID: (qd & md) if can_3d3d else none,
        _Kind.PNP: md if can_pnp else none,
        _Kind.PNP_INV: qd if can_pnp_inv else none,
    }
    # 3D-3D is the more accurate where it has enough matches; otherwise the PnP direction with more.
    pnp_kind = max((_Kind.PNP, _Kind.PNP_INV), key=lambda k: int(usable[k].sum()))
    rigid = can_3d3d and (usable[_Kind.RIGID].sum() >= cfg.min_matches or usable[pnp_kind].sum() < cfg.min_matches)
    kind = _Kind.RIGID if rigid else pnp_kind
    method = VerifyMethod.RIGID_3D3D if kind is _Kind.RIGID else VerifyMethod.PNP
    if n_matches < cfg.min_matches:
        return _rejected(method, f"{n_matches} matches < {cfg.min_matches}", n_matches)
    use = pairs[usable[kind]]
    n_use = len(use)
    if n_use < max(cfg.min_matches, 6):
        return _rejected(method, f"{n_use} matches {kind.value} < {max(cfg.min_matches, 6)}", n_matches)

    rng = np.random.default_rng(seed)
    if kind is _Kind.RIGID:
        P = match.points_cam[use[:, 1]].astype(np.float64)
        Q = query.points_cam[use[:, 0]].astype(np.float64)
        fit = _fit_3d3d(P, Q, cfg, rng)
    elif kind is _Kind.PNP:
        P = match.points_cam[use[:, 1]].astype(np.float64)
        fit = _fit_pnp(P, query.keypoints[use[:, 0]].astype(np.float64), query.intrinsics, cfg, rng)
    else:
        P = query.points_cam[use[:, 0]].astype(np.float64)
        fit = _fit_pnp(P, match.keypoints[use[:, 1]].astype(np.float64), match.intrinsics, cfg, rng)
    if isinstance(fit, str):
        return _rejected(method, fit, n_matches)

    n_in = int(fit.inliers.sum())
    ratio = n_in / n_use

    def rejected(why: str) -> Verification:
        return _rejected(method, why, n_matches, n_in, ratio, fit.residual_rms)

    if n_in < cfg.min_inliers:
        return rejected(f"{n_in} inliers < {cfg.min_inliers}")
    if ratio < cfg.min_inlier_ratio:
        return rejected(f"inlier ratio {ratio:.2f} < {cfg.min_inlier_ratio:.2f} ({n_in} of {n_use})")
    cov = _covariance(fit.information)
    if isinstance(cov, str):
        return rejected(f"degenerate geometry: {cov}")
    T = fit.T
    if kind is _Kind.PNP_INV:  # the fit is T_match_query; invert the pose and carry the covariance over
        Ad = _adjoint(T)
        T, cov = _inverse(T), Ad @ cov @ Ad.T
        cov = 0.5 * (cov + cov.T)
    return Verification(True, "", method, n_matches, n_in, ratio, T, cov, fit.residual_rms)


def _desc_kind(f: FeatureSet) -> str:
    return f"{f.descriptors.dtype}x{f.descriptors.shape[1]}"


def _no_geometry_reason(query: FeatureSet, match: FeatureSet) -> str:
    if not query.has_depth.any() and not match.has_depth.any():
        return "neither keyframe has depth"
    if match.has_depth.any():
        return "only the match keyframe has depth and the query keyframe has no intrinsics for PnP"
    return "only the query keyframe has depth and the match keyframe has no intrinsics for PnP"


def _rejected(
    method: VerifyMethod, reason: str, matches: int = 0, inliers: int = 0, ratio: float = 0.0, rms: float = math.nan
) -> Verification:
    return Verification(False, reason, method, matches, inliers, ratio, None, None, rms)


# -- 3D-3D -----------------------------------------------------------------------------------------------


def _kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R (..., 3, 3) with det +1 and t (..., 3) minimising sum |R p + t - q|^2 over the second-last axis."""
    cp, cq = P.mean(-2), Q.mean(-2)
    C = np.swapaxes(P - cp[..., None, :], -1, -2) @ (Q - cq[..., None, :])  # sum of p q^T
    U, _, Vt = np.linalg.svd(C)
    V = np.swapaxes(Vt, -1, -2)
    D = np.ones(C.shape[:-1])
    D[..., 2] = np.where(np.linalg.det(V) * np.linalg.det(U) < 0, -1.0, 1.0)  # a proper rotation, not a mirror
    R = (V * D[..., None, :]) @ np.swapaxes(U, -1, -2)
    t = cq - (R @ cp[..., None])[..., 0]
    return R, t


def _fit_3d3d(P: np.ndarray, Q: np.ndarray, cfg: LoopConfig, rng: np.random.Generator) -> _Fit | str:
    """RANSAC over 3-point samples, all hypotheses scored at once; refit on inliers, re-score, refit, gate, refit;
    then a refit weighted by the range-dependent noise the inliers show, whose covariance the loop factor gets."""
    m = len(P)
    thr = cfg.ransac_inlier_m + cfg.ransac_inlier_rel * np.linalg.norm(Q, axis=1)
    sample = np.argpartition(rng.random((cfg.ransac_iterations, m)), 2, axis=1)[:, :3]
    Ps, Qs = P[sample], Q[sample]  # (H, 3, 3)
    area = np.minimum(_triangle_area(Ps), _triangle_area(Qs))
    valid = area > MIN_SAMPLE_AREA_M2
    if not valid.any():
        return "degenerate geometry: every 3-point sample is collinear"
    R, t = _kabsch(Ps[valid], Qs[valid])
    best_score, best = -np.inf, np.zeros(m, bool)
    block = max(1, _BLOCK // (3 * m))
    F, C = _score_terms(P, Q, thr**2), _hypothesis_terms(R, t)
    for s in range(0, len(R), block):
        u = C[s : s + block] @ F  # (h, m) squared residual over squared threshold, one GEMM
        inl = u < 1.0
        # Most inliers first; ties go to the smaller truncated cost (MSAC), which is < 1 per point.
        score = inl.sum(1) - np.minimum(u, 1.0).sum(1) / (m + 1)
        h = int(score.argmax())
        if score[h] > best_score:
            best_score, best = float(score[h]), inl[h]
    inliers = best
    for step in range(3):
        if inliers.sum() < 3:
            return f"{int(inliers.sum())} inliers, too few to fit a pose"
        R1, t1 = _kabsch(P[inliers], Q[inliers])
        res = np.linalg.norm(P @ R1.T + t1 - Q, axis=1)
        if step == 2:
            break
        nxt = res < thr if step == 0 else inliers & (res < _tight_gate(res, thr, inliers, 3, SIGMA_FLOOR_M))
        if step == 1 and np.array_equal(nxt, inliers):
            break
        inliers = nxt  # the last set fitted on is the one reported, so pose, residuals and covariance agree
    Pi, Qi = P[inliers], Q[inliers]
    R1, t1, var = _weighted_refit(Pi, Qi, R1, t1)
    n = len(Pi)
    r = Pi @ R1.T + t1 - Qi
    r2 = (r * r).sum(1)
    # The residual scale the variance model leaves, ~1 when it fits; floored per match, so that near-perfect
    # data cannot yield absurdly tight loop covariances.
    scale = float((r2 / var).sum()) / max(3 * n - 6, 1)
    w = 1.0 / np.maximum(scale * var, SIGMA_FLOOR_M**2)
    A = np.concatenate([-_skew(Pi), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)  # R drops out of J^T J
    Aw = (A * np.sqrt(w)[:, None, None]).reshape(-1, 6)
    return _Fit(_pose(R1, t1), inliers, Aw.T @ Aw, math.sqrt(float(r2.sum()) / n))


def _weighted_refit(
    P: np.ndarray, Q: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refit on the inliers weighted by a range-dependent noise model estimated from their own residuals.

    Depth sensors measure far points worse (stereo, RGB-D, lidar alike), and far points carry most of the
    rotation: an unweighted fit lets the noisiest points steer the rotation, and its covariance (one pooled
    sigma) is then too tight about some axes and too loose about others. Returns R, t and the per-match
    residual variance (m^2 per axis) of the model, up to the scale the caller estimates.
    """
    for _ in range(VARIANCE_REFITS):
        r = P @ R.T + t - Q
        var = _residual_variance(P, Q, (r * r).sum(1))
        R, t = _kabsch_weighted(P, Q, 1.0 / var)
    r = P @ R.T + t - Q
    return R, t, _residual_variance(P, Q, (r * r).sum(1))


def _residual_variance(P: np.ndarray, Q: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Per-axis variance of each residual R p + t - q as a fitted function of the two points' ranges.

    Each side's noise sigma is modelled as a + b * range, so the residual's variance per axis is
    sum over both sides of a^2 + 2ab range + b^2 range^2: linear in (a^2, ab, b^2), fitted by non-negative
    least squares to |r|^2 / 3. Clipped to at most MAX_WEIGHT_RATIO between the best and the worst match, so
    a poorly determined model (few inliers) cannot hand one match all the weight.
    """
    rp, rq = np.linalg.norm(P, axis=1), np.linalg.norm(Q, axis=1)
    X = np.stack([np.full_like(rp, 2.0), rp + rq, rp * rp + rq * rq], axis=1)
    scale = X.max(0)  # column scaling keeps NNLS well conditioned
    c, _ = nnls(X / scale, r2 / 3.0)
    var = X @ (c / scale)
    top = float(var.max())
    if not top > 0:
        return np.ones_like(r2)
    return np.maximum(var, top / MAX_WEIGHT_RATIO)


def _kabsch_weighted(P: np.ndarray, Q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R (det +1) and t minimising sum w_i |R p_i + t - q_i|^2."""
    w = w / w.sum()
    cp, cq = w @ P, w @ Q
    C = ((P - cp) * w[:, None]).T @ (Q - cq)
    U, _, Vt = np.linalg.svd(C)
    V = Vt.T
    D = np.array([1.0, 1.0, -1.0 if np.linalg.det(V) * np.linalg.det(U) < 0 else 1.0])
    R = (V * D) @ U.T
    return R, cq - R @ cp


def _score_terms(P: np.ndarray, Q: np.ndarray, thr2: np.ndarray) -> np.ndarray:
    """(17, m) per-match terms of |R p + t - q|^2 / thr^2, expanded so that scoring all hypotheses is a GEMM.

    |R p + t - q|^2 = |p|^2 + |q|^2 + |t|^2 + 2 (R^T t).p - 2 t.q - 2 vec(R).vec(q p^T).
    """
    qp = (Q[:, :, None] * P[:, None, :]).reshape(-1, 9)
    F = np.concatenate([P, Q, qp, np.ones((len(P), 1)), ((P * P).sum(1) + (Q * Q).sum(1))[:, None]], axis=1)
    return (F / thr2[:, None]).T


def _hypothesis_terms(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(H, 17) per-hypothesis coefficients matching :func:`_score_terms`."""
    Rt_t = (np.swapaxes(R, -1, -2) @ t[..., None])[..., 0]
    tt = (t * t).sum(1, keepdims=True)
    return np.concatenate([2.0 * Rt_t, -2.0 * t, -2.0 * R.reshape(-1, 9), tt, np.ones_like(tt)], axis=1)


def _triangle_area(S: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(S[:, 1] - S[:, 0], S[:, 2] - S[:, 0]), axis=1)


def _tight_gate(res: np.ndarray, thr: np.ndarray, inliers: np.ndarray, dof: int, sigma_floor: float) -> np.ndarray:
    """Per-match residual bound: the 99.9% quantile of the noise the inliers show, at most the configured one.

    The configured thresholds are loose so that RANSAC finds the motion at all; a wrong match that happens
    to land inside one still drags the refit by centimetres. The noise scale comes from the median residual
    relative to each match's threshold, so a threshold that grows with range keeps its shape.
    """
    median_chi, q999_chi = _CHI[dof]
    scale = float(np.median(res[inliers] / thr[inliers])) / median_chi
    return np.minimum(thr, np.maximum(q999_chi * scale * thr, q999_chi * sigma_floor))


_CHI = {2: (1.1774, 3.7169), 3: (1.5382, 4.0331)}
"""Median and 99.9% quantile of the norm of a 2D / 3D standard normal vector (chi distribution)."""


# -- PnP -------------------------------------------------------------------------------------------------


def _fit_pnp(
    P: np.ndarray, uv: np.ndarray, intrinsics: Intrinsics, cfg: LoopConfig, rng: np.random.Generator
) -> _Fit | str:
    """T mapping P's frame into the camera that saw ``uv``: OpenCV RANSAC, then LM on inliers, re-score, gate, LM."""
    K = np.array([[intrinsics.fx, 0.0, intrinsics.cx], [0.0, intrinsics.fy, intrinsics.cy], [0.0, 0.0, 1.0]])
    # OpenCV's RANSAC has a fixed internal seed; shuffling with ours makes the seed mean something.
    perm = rng.permutation(len(P))
    ok, rvec, tvec, idx = cv2.solvePnPRansac(
        P[perm],
        uv[perm],
        K,
        None,
        iterationsCount=cfg.ransac_iterations,
        reprojectionError=cfg.pnp_inlier_px,
        confidence=PNP_CONFIDENCE,
        flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or idx is None or len(idx) < 6:
        return "PnP RANSAC found no pose"
    inliers = np.zeros(len(P), bool)
    inliers[perm[idx.ravel()]] = True
    thr = np.full(len(P), cfg.pnp_inlier_px)
    for step in range(3):
        if inliers.sum() < 6:
            return f"{int(inliers.sum())} inliers, too few to fit a pose"
        rvec, tvec = cv2.solvePnPRefineLM(P[inliers], uv[inliers], K, None, rvec, tvec)
        R = cv2.Rodrigues(rvec)[0]
        err = _reprojection(P, uv, R, tvec.ravel(), intrinsics)
        if step == 2:
            break
        nxt = err < thr if step == 0 else inliers & (err < _tight_gate(err, thr, inliers, 2, SIGMA_FLOOR_PX))
        if step == 1 and np.array_equal(nxt, inliers):
            break
        inliers = nxt
    n = int(inliers.sum())
    t = tvec.ravel()
    Pi = P[inliers]
    pc = Pi @ R.T + t
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    if (z <= 0).any():
        return "PnP inliers behind the camera"
    zero = np.zeros_like(z)
    d_proj = np.stack(  # d(u, v) / d(camera point), (n, 2, 3)
        [
            np.stack([intrinsics.fx / z, zero, -intrinsics.fx * x / z**2], axis=1),
            np.stack([zero, intrinsics.fy / z, -intrinsics.fy * y / z**2], axis=1),
        ],
        axis=1,
    )
    d_point = R @ np.concatenate([-_skew(Pi), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)  # (n, 3, 6)
    J = d_proj @ d_point
    H = J.reshape(-1, 6).T @ J.reshape(-1, 6)
    sse = float((err[inliers] ** 2).sum())
    sigma2 = max(sse / max(2 * n - 6, 1), SIGMA_FLOOR_PX**2)
    return _Fit(_pose(R, t), inliers, H / sigma2, math.sqrt(sse / n))


def _reprojection(P: np.ndarray, uv: np.ndarray, R: np.ndarray, t: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Pixel error per point; points at or behind the camera get infinity."""
    pc = P @ R.T + t
    z = pc[:, 2]
    safe = np.where(z > 1e-9, z, 1.0)
    proj = np.stack([k.fx * pc[:, 0] / safe + k.cx, k.fy * pc[:, 1] / safe + k.cy], axis=1)
    return np.where(z > 1e-9, np.linalg.norm(proj - uv, axis=1), np.inf)


# -- covariance and SE(3) helpers ------------------------------------------------------------------------


def _covariance(H: np.ndarray) -> np.ndarray | str:
    """H^-1 of an information matrix, symmetric positive definite, or why the inliers do not constrain the pose."""
    d = np.sqrt(np.diag(H))
    if not np.all(d > 0):
        return "Hessian is rank-deficient"
    Hs = H / d[:, None] / d[None, :]  # Jacobi scaling: radians and metres on one footing
    ev = np.linalg.eigvalsh(Hs)
    if ev[0] <= 0 or ev[-1] / ev[0] > MAX_CONDITION:
        return f"Hessian condition number {ev[-1] / max(ev[0], 1e-300):.2g} > {MAX_CONDITION:.0e} (collinear inliers?)"
    cov = np.linalg.inv(Hs) / d[:, None] / d[None, :]
    cov = 0.5 * (cov + cov.T)
    rot_sigma = math.sqrt(float(np.linalg.eigvalsh(cov[:3, :3])[-1]))
    if rot_sigma > MAX_ROT_SIGMA_RAD:
        return f"rotation sigma {math.degrees(rot_sigma):.1f} deg > {math.degrees(MAX_ROT_SIGMA_RAD):.1f} deg"
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return "covariance is not positive definite"
    return cov


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices, [v]x w = v x w."""
    S = np.zeros((*v.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _inverse(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return _pose(R.T, -R.T @ t)


def _adjoint(T: np.ndarray) -> np.ndarray:
    """Ad_T in [rot, trans] order: T Exp(xi) T^-1 = Exp(Ad_T xi), as gtsam.Pose3.AdjointMap."""
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3], Ad[3:, 3:] = R, R
    Ad[3:, :3] = _skew(t[None])[0] @ R
    return Ad
