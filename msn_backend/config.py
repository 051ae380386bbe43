"""Typed configuration loaded from YAML presets.

Every field carries a one-line ``doc`` in its metadata so that ``msn-backend config`` and the tests can
check that nothing is undocumented. Unknown or mistyped keys are errors that name the key and the file:
a silently ignored typo in a robustness threshold is how SLAM systems break in the field.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from factors.records import RobustKernelKind
from msn_backend.configfields import doc, section
from msn_backend.submaps.config import MapperConfig

PRESETS = Path(__file__).resolve().parent / "configs"
"""The presets ship inside the package (``configs/`` in the repository is a link to them), so an installed
backend has them too; ``--config NAME`` finds ``NAME.yaml`` there."""
DEFAULT_CONFIG_PATH = PRESETS / "default.yaml"


class FsyncPolicy(enum.StrEnum):
    ALWAYS = "always"
    """fsync after every journal append."""
    COMMIT = "commit"
    """fsync once per graph update, before anything of that batch is acknowledged."""
    NEVER = "never"
    """Leave flushing to the OS (tests and throw-away runs only)."""


class Initialization(enum.StrEnum):
    ESTIMATE = "estimate"
    """From the values given (the current estimate, or in the benchmark the odometry chain)."""
    CHORDAL = "chordal"
    """Chordal relaxation of the rotations (``gtsam.InitializePose3``), then translations."""
    TREE = "tree"
    """Composed along a spanning tree of the graph that prefers consecutive ids and well-conditioned edges."""
    GUESS = "guess"
    """The front-ends' own poses (each keyframe's ``T_world_cam``), the rest composed along the tree."""
    BEST = "best"
    """Every start above; the lowest error wins."""


class Factorization(enum.StrEnum):
    CHOLESKY = "CHOLESKY"
    QR = "QR"


@dataclass
class ISAM2Config:
    relinearize_threshold: float = doc(0.1, "iSAM2 relinearization threshold on the tangent delta (GTSAM default).")
    relinearize_skip: int = doc(10, "Check relinearization every this many updates (GTSAM default).")
    factorization: Factorization = doc(Factorization.CHOLESKY, "Linear solver inside iSAM2: CHOLESKY or QR.")
    wildfire_threshold: float = doc(0.001, "Back-substitution stops below this change (GTSAM default).")
    reorder_factor: float = doc(
        20.0,
        "Rebuild with a fresh ordering once updates re-eliminated this many times the graph's keys more than just"
        " after the last rebuild; 0 never.",
    )


@dataclass
class GraphConfig:
    isam2: ISAM2Config = section(ISAM2Config, "Incremental solver parameters.")
    prior_sigma_rot: float = doc(1e-6, "Sigma (rad) of the prior that fixes the first pose of the first robot.")
    prior_sigma_trans: float = doc(1e-6, "Sigma (m) of the prior that fixes the first pose of the first robot.")
    other_robot_prior_sigma: float = doc(
        1e-3,
        "Sigma (rad, m) of the prior fixing a later robot's first pose until loops join it to the map (it is"
        " removed then). Loose, it makes iSAM2's Cholesky fail: at 1.0, 8 robots of 800 poses had 44"
        " indeterminant systems, at 1e-2 and below none.",
    )
    loop_kernel: RobustKernelKind = doc(RobustKernelKind.HUBER, "Robust kernel on loop-closure factors.")
    loop_kernel_param: float = doc(
        4.1,
        "Kernel parameter (Huber/Cauchy k, DCS phi), whitened units; it bounds the norm of the whole 6-DoF"
        " error, so 4.1 = sqrt(chi2_6 at 0.99) leaves ~99% of calibrated true loops at full weight.",
    )
    damping_sigma: float = doc(1e3, "Sigma of the damping prior added near a key after an indeterminant system.")
    change_tolerance: float = doc(1e-6, "A key counts as changed (and is published) when it moved more than this.")
    planar_lift_scale: float = doc(
        1.0,
        "2D pose graphs lifted to 3D: out-of-plane sigmas relative to each edge's in-plane ones (roll, pitch: its"
        " heading sigma; z: its smaller position sigma). They change no planar estimate, only the conditioning.",
    )


@dataclass
class RefinementConfig:
    enabled: bool = doc(True, "Run batch refinement of the whole graph in a worker process.")
    initialization: Initialization = doc(
        Initialization.ESTIMATE,
        "Background refinements: LM from the current estimate, chordal, a spanning tree, the front-ends' guesses,"
        " or best (all of them, the lowest error wins).",
    )
    final_initialization: Initialization = doc(
        Initialization.BEST, "The refinement at shutdown: the same choice (one start can end in a local minimum)."
    )
    large_loop_event: int = doc(
        50,
        "A background refinement after at least this many new loops tries every start (best); 0 never.",
    )
    starts_budget_s: float = doc(
        120.0, "Seconds for the starts after the estimate's, together; a start cut at it keeps what it reached."
    )
    max_iterations: int = doc(100, "Levenberg-Marquardt iteration limit.")
    relative_error_tol: float = doc(1e-7, "Levenberg-Marquardt relative error tolerance.")
    min_interval_s: float = doc(2.0, "At most one refinement is started per this many seconds...")
    min_interval_updates: int = doc(
        100,
        "... or per this many graph updates, whichever comes first (both back off alike): a replay faster than real"
        " time gets its checks as a robot does, per measurement; 0: seconds only.",
    )
    backoff: float = doc(
        2.0, "A refinement that improves nothing multiplies the wait before the next by this (one applied resets it)."
    )
    max_interval_s: float = doc(60.0, "Upper bound of the backed-off wait between background refinements.")
    min_new_loops: int = doc(1, "Loop closures that must arrive before another refinement is triggered.")
    min_improvement: float = doc(
        1e-4, "Apply a background refinement only if it lowers the error this much (relative); the final one if lower."
    )
    on_shutdown: bool = doc(True, "Run a final refinement when the session closes.")
    worker_nice: int = doc(
        10,
        "Niceness the worker process adds to its own (Unix nice, 0-19): on a busy machine its batch work yields the"
        " CPU to the graph node's intake, updates and acks; on an idle one it runs at full speed.",
    )


@dataclass
class StorageConfig:
    fsync: FsyncPolicy = doc(FsyncPolicy.COMMIT, "When the journal is fsynced: always, commit or never.")
    fsync_interval_ms: float = doc(
        10.0, "Group commit: at most one journal fsync per this interval; acks wait for it (commit policy)."
    )
    snapshot_every_updates: int = doc(500, "Write a snapshot (records + estimate) every this many updates.")
    snapshots_kept: int = doc(2, "How many snapshots to keep in the session directory.")
    max_message_bytes: int = doc(64 * 1024 * 1024, "Inbound payloads larger than this are rejected.")


@dataclass
class LoopConfig:
    tau_co: float = doc(0.75, "Cosine similarity a place-recognition candidate needs (paper: tau_co).")
    top_k: int = doc(5, "Candidates taken from the descriptor index per keyframe.")
    temporal_gap: int = doc(30, "Most recent own keyframes excluded from place recognition.")
    trust_frontend_loops: bool = doc(
        False, "Opt-in: front-ends' RelativePose loops skip every layer (robust kernel only); by default all are gated."
    )
    # Geometric verification (msn_backend.loops.verify)
    match_ratio: float = doc(0.8, "Lowe ratio test on local descriptor matches (best / second best distance).")
    min_matches: int = doc(12, "Putative descriptor matches needed before RANSAC runs.")
    ransac_iterations: int = doc(300, "RANSAC hypotheses per candidate (3D-3D and PnP).")
    ransac_inlier_m: float = doc(0.3, "3D-3D inlier distance at zero range (m); grows with ransac_inlier_rel.")
    ransac_inlier_rel: float = doc(0.02, "3D-3D inlier distance added per metre of point range.")
    pnp_inlier_px: float = doc(3.0, "PnP inlier reprojection error (px).")
    min_inliers: int = doc(15, "Inliers a verified loop needs.")
    min_inlier_ratio: float = doc(0.3, "Inliers / putative matches a verified loop needs.")
    # Layered outlier rejection (msn_backend.loops.gates)
    mahalanobis: bool = doc(True, "Gate each loop against the current estimate and its marginal covariance.")
    mahalanobis_p: float = doc(0.999, "Chi-square (6 DoF) quantile of the Mahalanobis gate.")
    joint_gate_max_span: int = doc(
        200,
        "Loops spanning more keyframes of one chain skip the joint-marginal gate (costly there) for PCM and the"
        " consistency check, unless the chain's own uncertainty already refuses them; 0: never skip.",
    )
    noise_scale: bool = doc(
        True,
        "Scale the loop layers' thresholds (and the loop kernel) up when the loops' errors are clearly larger than"
        " their covariances say, by the loops' a-posteriori variance factor (gates.variance_factor).",
    )
    pcm: bool = doc(True, "Pairwise consistency (PCM): accept loops only in a mutually consistent group.")
    pcm_p: float = doc(0.99, "Chi-square (6 DoF) quantile of the pairwise consistency test.")
    pcm_min_group: int = doc(3, "Mutually consistent loops needed before a group is accepted.")
    pcm_window: int = doc(20, "Keyframes along either trajectory within which two loops are compared.")
    pcm_max_votes: int = doc(5, "Accepted loops nearest to a new one that vote on it (PCM), at most.")
    post_check: bool = doc(True, "After an update, remove the newest loops if the graph cannot agree with them.")
    post_check_chi2: float = doc(
        100.0, "Mean chi-square (6 DoF) residual of the newest loops after the update above which they are removed."
    )
    post_check_iterations: int = doc(
        3, "Extra Gauss-Newton steps (forced relinearization) the graph gets to agree before loops are removed."
    )
    consistency: bool = doc(
        True,
        "Refinements weigh every measured loop against all others (robust solve): they retract and reinstate loops.",
    )
    consistency_phi: float = doc(1.0, "DCS phi (whitened units) of the consistency check's robust solve.")
    consistency_fence: float = doc(
        50.0,
        "Consistency check: a loop disagrees beyond this many times the 90th percentile of the plausible loops'"
        " residual d2 (as well as beyond the gate's quantile); 0 turns it off.",
    )
    consistency_budget_s: float = doc(
        120.0, "Seconds a consistency check may take; the starts it has not reached by then are skipped (reported)."
    )


@dataclass
class TrackingConfig:
    tau_flow: float = doc(2.5, "Mean optical flow (px) that makes a new keyframe (paper: tau_flow).")
    n_local: int = doc(15, "Keyframes in the tracker's local window (paper: N_local).")


@dataclass
class ZenohConfig:
    prefix: str = doc("msn", "First segment of every key expression.")
    mode: str = doc("router", "Session mode of the backend: router (embedded) or client (existing routers).")
    listen: list[str] = doc(["tcp/127.0.0.1:7447"], "Endpoints the backend listens on (loopback by default).")
    connect: list[str] = doc([], "Routers to connect to instead of (or besides) listening.")
    multicast_scouting: bool = doc(False, "Zenoh multicast scouting; must stay off on shared machines.")
    gossip_scouting: bool = doc(False, "Zenoh gossip scouting; must stay off on shared machines.")
    moved_poses_max_delay_s: float = doc(
        1.0,
        "New poses go out at once; moved poses and housekeeping wait while input keeps coming, at most this long.",
    )


@dataclass
class Ros2Input:
    """One robot's ROS 2 topics that the bridge turns into the backend's messages ('' leaves a stream out)."""

    robot: str = doc("robot", "The backend's robot name for what comes in on these topics.")
    odometry: str = doc("", "nav_msgs/msg/Odometry topic: keyframes by distance/angle, odometry between them.")
    prior: str = doc("", "geometry_msgs/msg/PoseWithCovarianceStamped topic (e.g. GNSS): a prior on the keyframe"
                     " nearest in stamp.")  # fmt: skip
    image: str = doc("", "sensor_msgs/msg/Image colour topic: with depth_image and camera_info, the RGB-D tracker.")
    depth_image: str = doc("", "sensor_msgs/msg/Image depth topic (16UC1 millimetres or 32FC1 metres, REP 118).")
    camera_info: str = doc("", "sensor_msgs/msg/CameraInfo topic of the colour camera.")
    keyframe_translation_m: float = doc(0.25, "Odometry: a new keyframe after this much translation ...")
    keyframe_rotation_deg: float = doc(10.0, "... or this much rotation since the last keyframe.")
    odometry_sigma_rot: float = doc(
        0.01, "Sigma (rad) of a keyframe step when the Odometry message's covariance is zero or not positive definite."
    )
    odometry_sigma_trans: float = doc(
        0.05, "Sigma (m) of a keyframe step when the Odometry message's covariance is zero or not positive definite."
    )
    sync_tolerance_s: float = doc(0.02, "Colour, depth and a prior pair with what lies this close in stamp.")


@dataclass
class Ros2Config:
    domain: int = doc(0, "ROS_DOMAIN_ID: the first segment of every rmw_zenoh key.")
    namespace: str = doc("/msn", "Namespace of the bridge's node and of its per-robot topics (<ns>/<robot>/path).")
    node: str = doc("msn_backend", "ROS node name the bridge declares (ros2 node list).")
    map_frame: str = doc("map", "frame_id of the optimized poses, the path, the loops and the map cloud.")
    odom_frame: str = doc("{robot}/odom", "A robot's odometry frame (child of map_frame on /tf); {robot} is replaced.")
    depth: int = doc(10, "QoS history depth of every publisher and subscription (KEEP_LAST).")
    path_period_s: float = doc(0.2, "A robot's Path and the loop markers go out at most this often (and last state).")
    cloud_period_s: float = doc(5.0, "The map's PointCloud2 goes out this often while the mapping node runs; 0 never.")
    cloud_scale: float = doc(0.125, "Image scale of the renders the map cloud is sampled from (one per submap).")
    inputs: list[Ros2Input] = doc([], "ROS 2 topics coming in, one entry per robot.")


@dataclass
class Config:
    graph: GraphConfig = section(GraphConfig, "Factor graph and iSAM2.")
    refinement: RefinementConfig = section(RefinementConfig, "Local-to-global batch refinement.")
    storage: StorageConfig = section(StorageConfig, "Journal, snapshots and session directory.")
    loops: LoopConfig = section(LoopConfig, "Loop closure: place recognition, verification, outlier rejection.")
    tracking: TrackingConfig = section(TrackingConfig, "Front-end tracking thresholds.")
    submaps: MapperConfig = section(MapperConfig, "Neural submaps: allocation, fields, training, memory, distillation.")
    zenoh: ZenohConfig = section(ZenohConfig, "Zenoh transport (loopback only by default).")
    ros2: Ros2Config = section(Ros2Config, "The ROS 2 bridge (serve --ros2, msn-backend ros2-bridge).")


class ConfigError(ValueError):
    """A configuration file that does not match the typed schema."""


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{key}' must be a mapping, got {type(value).__name__}")
        return _build(tp, value, key, source)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        allowed = [m.value for m in tp]
        if value not in allowed:
            raise ConfigError(f"{source}: '{key}' must be one of {allowed}, got {value!r}")
        return tp(value)
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{source}: '{key}' must be a list, got {type(value).__name__}")
        return [_coerce(v, item_tp, f"{key}[{i}]", source) for i, v in enumerate(value)]
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{source}: '{key}' has an unsupported union type")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' must be true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{source}: '{key}' must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{key}' must be an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a string, got {value!r}")
        return value
    raise ConfigError(f"{source}: '{key}' has unsupported type {_type_name(tp)}")


def _build(cls: type, data: dict[str, Any], prefix: str, source: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        full = f"{prefix}.{key}" if prefix else str(key)
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"{source}: unknown key '{full}'{hint}")
        kwargs[key] = _coerce(value, hints[key], full, source)
    return cls(**kwargs)


def config_from_dict(data: dict[str, Any] | None, source: str = "<dict>") -> Config:
    return _build(Config, data or {}, "", source)


def load_config(path: str | Path | None = None) -> Config:
    """Load a preset (a path, or the name of one in :data:`PRESETS`); keys it leaves out keep their documented
    defaults. Without a path: ``default.yaml`` of the presets, else the same defaults from the dataclasses (a
    test keeps the two equal)."""
    if path is None and not DEFAULT_CONFIG_PATH.is_file():
        return Config()
    path = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    if not path.is_file() and path.parent == Path(".") and (PRESETS / f"{path.stem}.yaml").is_file():
        path = PRESETS / f"{path.stem}.yaml"  # a preset's name: --config trust-frontend-loops
    if not path.is_file():
        names = ", ".join(sorted(p.stem for p in PRESETS.glob("*.yaml")))
        raise ConfigError(f"{path}: config file not found (presets: {names})")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    return config_from_dict(data, str(path))


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain YAML-ready dict (enums as their values)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = config_to_dict(value)
        elif isinstance(value, enum.Enum):
            out[f.name] = value.value
        elif isinstance(value, list):
            out[f.name] = [config_to_dict(v) if dataclasses.is_dataclass(v) else v for v in value]
        else:
            out[f.name] = value
    return out


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def iter_field_docs(cls: type = Config, prefix: str = "") -> typing.Iterator[tuple[str, str]]:
    """Yield (dotted key, docstring) for every field, nested sections included."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        yield key, f.metadata.get("doc", "")
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from iter_field_docs(tp, key)
        elif typing.get_origin(tp) is list and dataclasses.is_dataclass(item := typing.get_args(tp)[0]):
            yield from iter_field_docs(item, f"{key}[]")
