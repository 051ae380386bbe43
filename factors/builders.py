"""Builders: messages -> factor records -> GTSAM factors (and back, for round-trip checks)."""

from __future__ import annotations

import math

import gtsam
import numpy as np

from factors.records import NO_ORIGIN, FactorKind, FactorRecord, Origin, RobustKernelKind
from msn_backend.schema import Pose, PosePrior, RelativePose

# -- poses -----------------------------------------------------------------------------------------------


def pose3_from_msg(p: Pose) -> gtsam.Pose3:
    qx, qy, qz, qw = p.q
    return gtsam.Pose3(gtsam.Rot3.Quaternion(qw, qx, qy, qz), np.asarray(p.t, dtype=float))


def msg_from_pose3(T: gtsam.Pose3) -> Pose:
    q = T.rotation().toQuaternion()
    qv = np.array([q.x(), q.y(), q.z(), q.w()])
    qv /= np.linalg.norm(qv)
    if qv[3] < 0:  # one canonical sign, so equal poses encode equally
        qv = -qv
    return Pose(t=[float(v) for v in T.translation()], q=[float(v) for v in qv])


def pose3_from_array(a: np.ndarray) -> gtsam.Pose3:
    """[x, y, z, qx, qy, qz, qw] -> Pose3."""
    return gtsam.Pose3(gtsam.Rot3.Quaternion(a[6], a[3], a[4], a[5]), np.asarray(a[:3], dtype=float))


def array_from_pose3(T: gtsam.Pose3) -> np.ndarray:
    p = msg_from_pose3(T)
    return np.array(p.t + p.q)


def quaternions_xyzw(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions [qx, qy, qz, qw] with qw >= 0 (Shepperd)."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    t = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1)
    k = np.argmax(t, axis=1)
    s = 2.0 * np.sqrt(np.maximum(t[np.arange(len(R)), k], 1e-300))
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    cases = [  # (x, y, z, w) for each choice of the largest diagonal term
        (d21 / s, d02 / s, d10 / s, s / 4),
        (s / 4, s01 / s, s02 / s, d21 / s),
        (s01 / s, s / 4, s12 / s, d02 / s),
        (s02 / s, s12 / s, s / 4, d10 / s),
    ]
    q = np.empty((len(R), 4))
    for case, comps in enumerate(cases):
        rows = k == case
        q[rows] = np.stack(comps, axis=1)[rows]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q


def compose_rows(T_a_b: gtsam.Pose3, rows_b: np.ndarray) -> np.ndarray:
    """``T_a_b * T_b_i`` for every [x y z qx qy qz qw] row of ``rows_b`` (vectorized; quaternions renormalized,
    qw >= 0): one Pose3 per row costs seconds at tens of thousands of poses."""
    rows_b = np.asarray(rows_b, dtype=float).reshape(-1, 7)
    t = rows_b[:, :3] @ T_a_b.rotation().matrix().T + T_a_b.translation()
    q_b = rows_b[:, 3:] / np.linalg.norm(rows_b[:, 3:], axis=1, keepdims=True)
    qa = T_a_b.rotation().toQuaternion()
    a_v, a_w = np.array([qa.x(), qa.y(), qa.z()]), qa.w()
    b_v, b_w = q_b[:, :3], q_b[:, 3:]
    q = np.hstack([a_w * b_v + b_w * a_v + np.cross(a_v, b_v), a_w * b_w - b_v @ a_v[:, None]])  # Hamilton
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return np.hstack([t, q])


def pose_rows(values: gtsam.Values) -> tuple[list[int], np.ndarray]:
    """Keys and (N, 7) [x y z qx qy qz qw] rows of every Pose3 in ``values``, in key order (vectorized)."""
    keys = [int(k) for k in values.keys()]
    if not keys:
        return keys, np.zeros((0, 7))
    m = np.asarray(gtsam.utilities.extractPose3(values))
    return keys, np.hstack([m[:, 9:12], quaternions_xyzw(m[:, :9].reshape(-1, 3, 3))])


# -- noise -----------------------------------------------------------------------------------------------


def gaussian_noise(covariance: list[float] | np.ndarray) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float).reshape(6, 6))


def robust_estimator(kind: RobustKernelKind, param: float):
    if kind is RobustKernelKind.HUBER:
        return gtsam.noiseModel.mEstimator.Huber.Create(param)
    if kind is RobustKernelKind.CAUCHY:
        return gtsam.noiseModel.mEstimator.Cauchy.Create(param)
    if kind is RobustKernelKind.DCS:
        return gtsam.noiseModel.mEstimator.DCS.Create(param)
    raise ValueError(f"no estimator for kernel {kind}")


_NOISE_CACHE: dict[tuple, gtsam.noiseModel.Base] = {}
_NOISE_CACHE_SIZE = 1024


def noise_model(record: FactorRecord) -> gtsam.noiseModel.Base:
    """The record's noise model; equal covariances and kernels share one (immutable) GTSAM model.

    Building a Gaussian model factors its covariance. Some sources repeat one covariance for every edge
    (smallGrid3D, a simulator); for them sharing, as GTSAM's own examples do, makes that a dictionary lookup.
    """
    key = (*record.covariance, record.kernel, record.kernel_param)
    model = _NOISE_CACHE.get(key)
    if model is None:
        model = gaussian_noise(record.covariance)
        if record.kernel is not RobustKernelKind.NONE:
            model = gtsam.noiseModel.Robust.Create(robust_estimator(record.kernel, record.kernel_param), model)
        if len(_NOISE_CACHE) >= _NOISE_CACHE_SIZE:
            _NOISE_CACHE.clear()
        _NOISE_CACHE[key] = model
    return model


def _kernel_from_estimator(est) -> tuple[RobustKernelKind, float]:
    """Recover kernel and parameter from a GTSAM m-estimator through its weight function."""
    M = gtsam.noiseModel.mEstimator
    if isinstance(est, M.Huber):
        x = 1e6  # far in the linear region: w(x) = k / |x|
        return RobustKernelKind.HUBER, est.weight(x) * x
    if isinstance(est, M.Cauchy):
        x = 1.0  # w(x) = 1 / (1 + (x/k)^2)
        return RobustKernelKind.CAUCHY, x / math.sqrt(1.0 / est.weight(x) - 1.0)
    if isinstance(est, M.DCS):
        x = 1e3  # w(e) = (2c / (c + e^2))^2 for e^2 > c
        s = math.sqrt(est.weight(x))
        return RobustKernelKind.DCS, s * x * x / (2.0 - s)
    raise ValueError(f"unsupported robust estimator {type(est).__name__}")


def _covariance_of(model) -> np.ndarray:
    if isinstance(model, gtsam.noiseModel.Unit):
        return np.eye(model.dim())
    return np.asarray(model.covariance())


# -- records ---------------------------------------------------------------------------------------------


def _flat36(covariance: list[float] | np.ndarray) -> list[float]:
    if isinstance(covariance, list):
        return [float(v) for v in covariance]
    return np.asarray(covariance, dtype=float).ravel().tolist()


def between_record(
    record_id: int,
    kind: FactorKind,
    key_from: int,
    key_to: int,
    T_from_to: Pose,
    covariance: list[float] | np.ndarray,
    kernel: RobustKernelKind = RobustKernelKind.NONE,
    kernel_param: float = 0.0,
    origin: Origin = NO_ORIGIN,
) -> FactorRecord:
    return FactorRecord(
        id=record_id,
        kind=kind,
        keys=[key_from, key_to],
        measurement=T_from_to,
        covariance=_flat36(covariance),
        kernel=kernel,
        kernel_param=float(kernel_param),
        origin=origin,
    )


def prior_record(
    record_id: int,
    key: int,
    T_world_x: Pose,
    covariance: list[float] | np.ndarray,
    kind: FactorKind = FactorKind.PRIOR,
    origin: Origin = NO_ORIGIN,
) -> FactorRecord:
    return FactorRecord(
        id=record_id,
        kind=kind,
        keys=[key],
        measurement=T_world_x,
        covariance=_flat36(covariance),
        origin=origin,
    )


def record_from_relative(
    record_id: int,
    msg: RelativePose,
    key_from: int,
    key_to: int,
    loop_kernel: RobustKernelKind,
    loop_kernel_param: float,
) -> FactorRecord:
    """Odometry gets no kernel (it is the backbone); loop closures get the configured one."""
    is_loop = msg.kind == "loop"
    return between_record(
        record_id,
        FactorKind.LOOP if is_loop else FactorKind.ODOMETRY,
        key_from,
        key_to,
        msg.T_from_to,
        msg.covariance,
        kernel=loop_kernel if is_loop else RobustKernelKind.NONE,
        kernel_param=loop_kernel_param if is_loop else 0.0,
        origin=Origin(msg.source, msg.seq, "RelativePose", msg.robot),
    )


def record_from_prior(record_id: int, msg: PosePrior, key: int) -> FactorRecord:
    return prior_record(
        record_id, key, msg.T_world_cam, msg.covariance, origin=Origin(msg.source, msg.seq, "PosePrior", msg.robot)
    )


def anchor_record(
    record_id: int, key_kf: int, key_submap: int, T_kf_submap: Pose, covariance, origin: Origin = NO_ORIGIN
) -> FactorRecord:
    """Submap anchor: BetweenFactorPose3(x_k, s_m, T_k_m), tight."""
    return between_record(
        record_id, FactorKind.SUBMAP_ANCHOR, key_kf, key_submap, T_kf_submap, covariance, origin=origin
    )


def relation_record(record_id: int, key_i: int, key_j: int, T_i_j: Pose, covariance) -> FactorRecord:
    """Inter-submap relation from overlap registration: BetweenFactorPose3(s_i, s_j, T_i_j)."""
    return between_record(record_id, FactorKind.SUBMAP_RELATION, key_i, key_j, T_i_j, covariance)


def to_gtsam(record: FactorRecord) -> gtsam.NonlinearFactor:
    T = pose3_from_msg(record.measurement)
    model = noise_model(record)
    if record.is_between:
        return gtsam.BetweenFactorPose3(record.keys[0], record.keys[1], T, model)
    return gtsam.PriorFactorPose3(record.keys[0], T, model)


def graph_from_records(records) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    for r in records:
        graph.add(to_gtsam(r))
    return graph


def from_gtsam(
    factor: gtsam.NonlinearFactor, record_id: int, kind: FactorKind, origin: Origin = NO_ORIGIN
) -> FactorRecord:
    """GTSAM factor -> record (the inverse of :func:`to_gtsam`)."""
    model = factor.noiseModel()
    kernel, param = RobustKernelKind.NONE, 0.0
    if isinstance(model, gtsam.noiseModel.Robust):
        kernel, param = _kernel_from_estimator(model.robust())
        model = model.noise()
    cov = _covariance_of(model)
    T = msg_from_pose3(factor.prior() if isinstance(factor, gtsam.PriorFactorPose3) else factor.measured())
    keys = list(factor.keys())
    if isinstance(factor, gtsam.BetweenFactorPose3):
        return between_record(record_id, kind, keys[0], keys[1], T, cov, kernel, param, origin)
    if isinstance(factor, gtsam.PriorFactorPose3):
        return FactorRecord(record_id, kind, keys, T, [float(v) for v in cov.ravel()], kernel, float(param), origin)
    raise TypeError(f"unsupported factor type {type(factor).__name__}")
