"""Wire schema shared by the backend and every front-end (DESIGN 3.2).

Messages are ``msgspec.Struct``s encoded as MessagePack. Arrays travel as raw bytes with dtype and shape.
Covariances are 6x6, row-major, in GTSAM tangent order ``[rot, trans]``. Poses are translation
``[x, y, z]`` plus a unit quaternion ``[qx, qy, qz, qw]``. ``T_a_b`` maps points of frame b into frame a.

Schema evolution: append fields with defaults only; anything else bumps ``SCHEMA_MAJOR``.
Decoding is strict: msgspec checks types, :func:`validate` checks values, and both raise
:class:`SchemaError` naming the field and the reason.
"""

from __future__ import annotations

import enum
import math
import re
from typing import Any

import msgspec
import numpy as np

SCHEMA_MAJOR = 1
QUATERNION_NORM_TOL = 1e-6
SYMMETRY_TOL = 1e-9
ALLOWED_DTYPES = ("uint8", "uint16", "int32", "int64", "float16", "float32", "float64")


class SchemaError(ValueError):
    """A message that does not follow the schema; ``field`` is a JSON-path-like location."""

    def __init__(self, field: str, reason: str, message_type: str = ""):
        self.field = field
        self.reason = reason
        self.message_type = message_type
        where = f"{message_type}.{field}" if message_type else field
        super().__init__(f"{where}: {reason}")


class RelativeKind(enum.StrEnum):
    ODOMETRY = "odometry"
    LOOP = "loop"


class EventKind(enum.StrEnum):
    INPUT_REJECTED = "input_rejected"
    LOOP_ACCEPTED = "loop_accepted"
    LOOP_REJECTED = "loop_rejected"
    LOOP_RETRACTED = "loop_retracted"
    """An accepted loop taken out again (the consistency check found it disagrees with the rest)."""
    LOOP_HELD = "loop_held"
    """A loop that passed the incremental layers waits for the consistency check (the map disagrees with it)."""
    SUBMAP_CREATED = "submap_created"
    SUBMAP_FROZEN = "submap_frozen"
    RECOVERY = "recovery"
    REFINEMENT = "refinement"
    FRONTEND_ONLINE = "frontend_online"
    FRONTEND_OFFLINE = "frontend_offline"
    ROBOT_JOINED = "robot_joined"
    STORAGE = "storage"
    """The run directory cannot be written (new input is refused, unacknowledged) or can be again."""


class Pose(msgspec.Struct, frozen=True):
    t: list[float]
    """Translation [x, y, z] in metres."""
    q: list[float]
    """Unit quaternion [qx, qy, qz, qw]."""


class Array(msgspec.Struct, frozen=True):
    """An n-d array as raw little-endian bytes."""

    dtype: str
    shape: list[int]
    data: bytes

    @classmethod
    def from_numpy(cls, a: np.ndarray) -> Array:
        a = np.ascontiguousarray(a)
        return cls(dtype=a.dtype.name, shape=list(a.shape), data=a.astype(a.dtype.newbyteorder("<")).tobytes())

    def to_numpy(self) -> np.ndarray:
        return np.frombuffer(self.data, dtype=np.dtype(self.dtype).newbyteorder("<")).reshape(self.shape)


class Intrinsics(msgspec.Struct, frozen=True):
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


class LocalFeatures(msgspec.Struct, frozen=True):
    """Local features for geometric verification; ``points_cam`` rows are NaN-free, ``has_depth`` marks them."""

    keypoints: Array
    """(N, 2) float32 pixel coordinates."""
    descriptors: Array
    """(N, D) descriptors (float32 or uint8)."""
    points_cam: Array | None = None
    """(N, 3) float32 points in the camera frame where depth is known, zeros elsewhere."""
    has_depth: Array | None = None
    """(N,) uint8 mask of rows of points_cam that hold a real point."""


class _Inbound(msgspec.Struct, frozen=True, kw_only=True):
    """Fields every inbound message carries; the backend de-duplicates on (source, seq)."""

    version: int = SCHEMA_MAJOR
    source: str
    seq: int
    stamp_ns: int
    robot: str


class Keyframe(_Inbound, frozen=True, kw_only=True):
    id: int
    T_world_cam: Pose
    """Tracking pose guess in the front-end's world frame."""
    intrinsics: Intrinsics | None = None
    rgb: bytes | None = None
    """JPEG or PNG bytes."""
    depth: bytes | None = None
    """16-bit PNG, millimetres."""
    inv_depth: Array | None = None
    """(H, W) float32 inverse-depth prior, instead of depth."""
    descriptor: Array | None = None
    """Global place-recognition descriptor, float32 (D,)."""
    descriptor_name: str = ""
    features: LocalFeatures | None = None


class RelativePose(_Inbound, frozen=True, kw_only=True):
    """``T_from_to`` between two keyframes; the robots default to the sender's ``robot``."""

    kind: RelativeKind
    from_id: int
    to_id: int
    T_from_to: Pose
    covariance: list[float]
    """6x6 row-major, GTSAM order [rot, trans]."""
    from_robot: str = ""
    to_robot: str = ""


class LoopCandidate(_Inbound, frozen=True, kw_only=True):
    """A place-recognition match for the backend to verify."""

    query_id: int
    match_id: int
    score: float
    match_robot: str = ""
    T_query_match: Pose | None = None


class PosePrior(_Inbound, frozen=True, kw_only=True):
    """An absolute pose measurement (GNSS, fiducial, known start)."""

    id: int
    T_world_cam: Pose
    covariance: list[float]


class PoseUpdate(msgspec.Struct, frozen=True, kw_only=True):
    version: int = SCHEMA_MAJOR
    graph_version: int
    robot: str
    ids: list[int]
    poses: Array
    """(N, 7) float64 ``T_world_cam`` rows [x y z qx qy qz qw] of each id, in the backend's world frame
    (one array instead of N structs: a loop closure can move every pose of a long trajectory)."""

    def pose_of(self) -> dict[int, np.ndarray]:
        return dict(zip(self.ids, self.poses.to_numpy(), strict=True))


class SubmapAnchors(msgspec.Struct, frozen=True, kw_only=True):
    version: int = SCHEMA_MAJOR
    graph_version: int
    robot: str
    submap_ids: list[int]
    T_world_submap: list[Pose]
    anchor_ids: list[int] = []
    """Anchor keyframe of each submap: a keyframe belongs to the submap with the latest anchor at or before it."""


class Event(msgspec.Struct, frozen=True, kw_only=True):
    version: int = SCHEMA_MAJOR
    stamp_ns: int
    kind: EventKind
    message: str
    robot: str = ""
    source: str = ""
    seq: int = -1
    details: dict[str, float | int | str] = {}


class Ack(msgspec.Struct, frozen=True, kw_only=True):
    version: int = SCHEMA_MAJOR
    source: str
    seq: int
    """Highest contiguous sequence number journaled for this source."""


MAX_RENDER_PIXELS = 4096 * 4096


class RenderRequest(msgspec.Struct, frozen=True, kw_only=True):
    """Query of the mapping node's render queryable: a view of the map from any pose."""

    version: int = SCHEMA_MAJOR
    T_world_cam: Pose
    intrinsics: Intrinsics
    """The image size of the reply is ``intrinsics.width x intrinsics.height``."""
    robot: str = ""
    """Whose map (empty: the first robot that has one)."""


class RenderReply(msgspec.Struct, frozen=True, kw_only=True):
    version: int = SCHEMA_MAJOR
    robot: str
    submap_id: int
    """The submap that rendered the view."""
    rgb: Array
    """(H, W, 3) uint8."""
    depth: Array
    """(H, W) float32 camera-z depth in metres."""
    opacity_mean: float = 0.0


class MapCloud(msgspec.Struct, frozen=True, kw_only=True):
    """Reply of the mapping node's cloud queryable: points on the submaps' surfaces, in the world frame."""

    version: int = SCHEMA_MAJOR
    robots: list[str]
    """The robot of each point, by ``robot_of``."""
    robot_of: Array
    """(N,) uint8 index into ``robots``."""
    points: Array
    """(N, 3) float32 metres, world frame."""
    colours: Array
    """(N, 3) uint8 RGB."""


INBOUND_TYPES: tuple[type[_Inbound], ...] = (Keyframe, RelativePose, LoopCandidate, PosePrior)
OUTBOUND_TYPES: tuple[type[msgspec.Struct], ...] = (PoseUpdate, SubmapAnchors, Event, Ack)
QUERY_TYPES: tuple[type[msgspec.Struct], ...] = (RenderRequest, RenderReply, MapCloud)
MESSAGE_TYPES: dict[str, type[msgspec.Struct]] = {t.__name__: t for t in INBOUND_TYPES + OUTBOUND_TYPES + QUERY_TYPES}
InboundMessage = Keyframe | RelativePose | LoopCandidate | PosePrior


def _numpy_hook(obj: Any) -> Any:
    """numpy scalars and arrays wherever the schema takes numbers or lists (``np.float64`` sigmas, an
    ``np.ndarray`` translation): they encode as the plain values they hold."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise NotImplementedError(f"cannot encode objects of type {type(obj).__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_numpy_hook)
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {t: msgspec.msgpack.Decoder(t) for t in MESSAGE_TYPES.values()}
_AT_RE = re.compile(r"^(?P<reason>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)


def encoding_of(msg_type: type[msgspec.Struct] | str) -> str:
    """Zenoh encoding string, e.g. ``application/msgpack;msn.Keyframe/1``."""
    name = msg_type if isinstance(msg_type, str) else msg_type.__name__
    return f"application/msgpack;msn.{name}/{SCHEMA_MAJOR}"


def parse_encoding(encoding: str) -> tuple[str, int]:
    m = re.fullmatch(r"application/msgpack;msn\.(\w+)/(\d+)", encoding.strip())
    if not m:
        raise SchemaError("encoding", f"not an msn encoding: {encoding!r}")
    return m.group(1), int(m.group(2))


def encode(msg: msgspec.Struct) -> bytes:
    return _ENCODER.encode(msg)


def canonical(msg: msgspec.Struct) -> msgspec.Struct:
    """The message as the wire would deliver it (plain ints, floats and lists; types checked, values not): a
    message built in-process with numpy values becomes the same message a front-end's would be."""
    name = type(msg).__name__
    try:
        return _DECODERS[type(msg)].decode(encode(msg))
    except (NotImplementedError, TypeError, OverflowError, msgspec.ValidationError) as exc:
        raise SchemaError("payload", f"not a valid {name}: {exc}", name) from exc


def decode(data: bytes, msg_type: type[msgspec.Struct] | str, *, max_bytes: int | None = None) -> Any:
    """Decode and validate one message; raises :class:`SchemaError` on anything wrong."""
    cls = MESSAGE_TYPES.get(msg_type) if isinstance(msg_type, str) else msg_type
    if cls is None:
        raise SchemaError("type", f"unknown message type {msg_type!r}")
    name = cls.__name__
    if max_bytes is not None and len(data) > max_bytes:
        raise SchemaError("payload", f"{len(data)} bytes exceeds the limit of {max_bytes}", name)
    try:
        msg = _DECODERS[cls].decode(data)
    except msgspec.ValidationError as exc:
        m = _AT_RE.match(str(exc))
        path = (m.group("path") or "").lstrip(".") if m else ""
        raise SchemaError(path or "payload", m.group("reason") if m else str(exc), name) from exc
    except msgspec.DecodeError as exc:
        raise SchemaError("payload", f"not valid MessagePack: {exc}", name) from exc
    except UnicodeDecodeError as exc:  # msgspec lets it through: a string field that is not UTF-8
        raise SchemaError("payload", f"a string field is not valid UTF-8: {exc}", name) from exc
    try:
        validate(msg)
    except SchemaError:
        raise
    except (ValueError, TypeError, IndexError, OverflowError) as exc:  # a check tripped on its own input
        raise SchemaError("payload", f"invalid {name}: {type(exc).__name__}: {exc}", name) from exc
    return msg


def decode_with_encoding(data: bytes, encoding: str, *, max_bytes: int | None = None) -> Any:
    name, major = parse_encoding(encoding)
    if major != SCHEMA_MAJOR:
        raise SchemaError("version", f"unknown schema major version {major} (this side speaks {SCHEMA_MAJOR})", name)
    return decode(data, name, max_bytes=max_bytes)


# -- validation ------------------------------------------------------------------------------------------


def _finite(values: list[float], field: str, name: str) -> None:
    if math.isfinite(sum(values)) or all(math.isfinite(v) for v in values):  # sum: one fast C loop
        return
    i = next(i for i, v in enumerate(values) if not math.isfinite(v))
    raise SchemaError(f"{field}[{i}]", f"must be finite, got {values[i]}", name)


def validate_pose(pose: Pose, field: str, name: str = "") -> None:
    if len(pose.t) != 3:
        raise SchemaError(f"{field}.t", f"expected 3 values, got {len(pose.t)}", name)
    if len(pose.q) != 4:
        raise SchemaError(f"{field}.q", f"expected 4 values [qx, qy, qz, qw], got {len(pose.q)}", name)
    _finite(pose.t, f"{field}.t", name)
    _finite(pose.q, f"{field}.q", name)
    norm = math.sqrt(sum(v * v for v in pose.q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise SchemaError(f"{field}.q", f"quaternion must have unit norm, got norm {norm:.9g}", name)


_VALID_COVARIANCES: set[tuple[float, ...]] = set()
_VALID_COVARIANCES_SIZE = 1024
_MIRRORED = [(i * 6 + j, j * 6 + i) for i in range(6) for j in range(i + 1, 6)]
_potrf = None


def _cholesky_info(c: np.ndarray) -> int:
    """LAPACK ``potrf`` status (0: positive definite); a tenth of ``np.linalg.cholesky``'s call overhead,
    which a stream of thousands of messages a second notices. SciPy is imported on first use only."""
    global _potrf
    if _potrf is None:
        from scipy.linalg.lapack import dpotrf

        _potrf = dpotrf
    return int(_potrf(c, lower=1, clean=0, overwrite_a=1)[1])


def validate_covariance(cov: list[float], field: str, name: str = "") -> None:
    if len(cov) != 36:
        raise SchemaError(field, f"expected 36 values (6x6 row-major), got {len(cov)}", name)
    key = tuple(cov)
    if key in _VALID_COVARIANCES:  # front-ends often repeat a few covariances: check each once
        return
    _finite(cov, field, name)
    asym = [abs(cov[a] - cov[b]) for a, b in _MIRRORED]
    worst = max(asym)
    if worst > SYMMETRY_TOL * max(1.0, max(map(abs, cov))):
        a, b = _MIRRORED[asym.index(worst)]
        raise SchemaError(field, f"covariance is not symmetric ({a // 6},{a % 6}): {cov[a]} vs {cov[b]}", name)
    if _cholesky_info(np.array(cov, dtype=float).reshape(6, 6)) != 0:
        eig = float(np.linalg.eigvalsh(np.array(cov, dtype=float).reshape(6, 6)).min())
        raise SchemaError(field, f"covariance is not positive definite (smallest eigenvalue {eig:.3g})", name)
    if len(_VALID_COVARIANCES) >= _VALID_COVARIANCES_SIZE:
        _VALID_COVARIANCES.clear()
    _VALID_COVARIANCES.add(key)


def validate_array(a: Array, field: str, name: str = "", ndim: int | None = None, cols: int | None = None) -> None:
    if a.dtype not in ALLOWED_DTYPES:
        raise SchemaError(f"{field}.dtype", f"dtype {a.dtype!r} not in {ALLOWED_DTYPES}", name)
    if any(s < 0 for s in a.shape):
        raise SchemaError(f"{field}.shape", f"negative dimension in {a.shape}", name)
    expected = math.prod(a.shape) * np.dtype(a.dtype).itemsize  # exact: an int64 product can wrap around
    if expected != len(a.data):
        raise SchemaError(
            f"{field}.data", f"shape {a.shape} of {a.dtype} needs {expected} bytes, got {len(a.data)}", name
        )
    if ndim is not None and len(a.shape) != ndim:
        raise SchemaError(f"{field}.shape", f"expected {ndim} dimensions, got shape {a.shape}", name)
    if cols is not None and (not a.shape or a.shape[-1] != cols):
        raise SchemaError(f"{field}.shape", f"expected {cols} columns, got shape {a.shape}", name)
    if a.dtype.startswith("float") and not np.isfinite(a.to_numpy()).all():
        raise SchemaError(field, "array holds NaN or Inf", name)


def _validate_header(msg: Any, name: str) -> None:
    if msg.version != SCHEMA_MAJOR:
        raise SchemaError("version", f"unknown schema version {msg.version} (this side speaks {SCHEMA_MAJOR})", name)
    if isinstance(msg, _Inbound):
        if not msg.source:
            raise SchemaError("source", "must not be empty", name)
        if not msg.robot:
            raise SchemaError("robot", "must not be empty", name)
        if not _NAME_RE.fullmatch(msg.robot):
            raise SchemaError("robot", f"robot names are [A-Za-z0-9_-]+, got {msg.robot!r}", name)
        if msg.seq < 0:
            raise SchemaError("seq", f"must be >= 0, got {msg.seq}", name)


_NAME_RE = re.compile(r"[A-Za-z0-9_\-]+")


def _nonneg(value: int, field: str, name: str) -> None:
    if value < 0:
        raise SchemaError(field, f"must be >= 0, got {value}", name)


def _validate_intrinsics(k: Intrinsics, name: str) -> None:
    _finite([k.fx, k.fy, k.cx, k.cy], "intrinsics", name)
    if k.fx <= 0 or k.fy <= 0 or k.width <= 0 or k.height <= 0:
        raise SchemaError("intrinsics", "focal lengths and image size must be positive", name)


def validate(msg: Any) -> None:
    """Semantic checks msgspec's type checks cannot express."""
    name = type(msg).__name__
    _validate_header(msg, name)
    if isinstance(msg, Keyframe):
        _nonneg(msg.id, "id", name)
        validate_pose(msg.T_world_cam, "T_world_cam", name)
        if msg.intrinsics is not None:
            _validate_intrinsics(msg.intrinsics, name)
        if msg.inv_depth is not None:
            validate_array(msg.inv_depth, "inv_depth", name, ndim=2)
        if msg.descriptor is not None:
            validate_array(msg.descriptor, "descriptor", name, ndim=1)
        if msg.features is not None:
            f = msg.features
            validate_array(f.keypoints, "features.keypoints", name, ndim=2, cols=2)
            validate_array(f.descriptors, "features.descriptors", name, ndim=2)
            n = f.keypoints.shape[0]
            if f.descriptors.shape[0] != n:
                raise SchemaError("features.descriptors", f"{f.descriptors.shape[0]} rows for {n} keypoints", name)
            if f.points_cam is not None:
                validate_array(f.points_cam, "features.points_cam", name, ndim=2, cols=3)
                if f.points_cam.shape[0] != n:
                    raise SchemaError("features.points_cam", f"{f.points_cam.shape[0]} rows for {n} keypoints", name)
            if f.has_depth is not None:
                validate_array(f.has_depth, "features.has_depth", name, ndim=1)
                if f.has_depth.shape[0] != n:
                    raise SchemaError("features.has_depth", f"{f.has_depth.shape[0]} rows for {n} keypoints", name)
    elif isinstance(msg, RelativePose):
        _nonneg(msg.from_id, "from_id", name)
        _nonneg(msg.to_id, "to_id", name)
        validate_pose(msg.T_from_to, "T_from_to", name)
        validate_covariance(msg.covariance, "covariance", name)
        for fld in ("from_robot", "to_robot"):
            value = getattr(msg, fld)
            if value and not _NAME_RE.fullmatch(value):
                raise SchemaError(fld, f"robot names are [A-Za-z0-9_-]+, got {value!r}", name)
        if (msg.from_robot or msg.robot, msg.from_id) == (msg.to_robot or msg.robot, msg.to_id):
            raise SchemaError("to_id", "a relative pose must join two different keyframes", name)
    elif isinstance(msg, LoopCandidate):
        _nonneg(msg.query_id, "query_id", name)
        _nonneg(msg.match_id, "match_id", name)
        _finite([msg.score], "score", name)
        if msg.T_query_match is not None:
            validate_pose(msg.T_query_match, "T_query_match", name)
    elif isinstance(msg, PosePrior):
        _nonneg(msg.id, "id", name)
        validate_pose(msg.T_world_cam, "T_world_cam", name)
        validate_covariance(msg.covariance, "covariance", name)
    elif isinstance(msg, PoseUpdate):
        validate_array(msg.poses, "poses", name, ndim=2, cols=7)
        if msg.poses.shape[0] != len(msg.ids):
            raise SchemaError("poses", f"{msg.poses.shape[0]} poses for {len(msg.ids)} ids", name)
        norms = np.linalg.norm(msg.poses.to_numpy()[:, 3:], axis=1)
        if norms.size and np.abs(norms - 1.0).max() > QUATERNION_NORM_TOL:
            raise SchemaError("poses", "quaternions must have unit norm", name)
    elif isinstance(msg, SubmapAnchors):
        if len(msg.submap_ids) != len(msg.T_world_submap):
            raise SchemaError("T_world_submap", f"{len(msg.T_world_submap)} poses for {len(msg.submap_ids)} ids", name)
        for i, p in enumerate(msg.T_world_submap):
            validate_pose(p, f"T_world_submap[{i}]", name)
        if msg.anchor_ids and len(msg.anchor_ids) != len(msg.submap_ids):
            raise SchemaError("anchor_ids", f"{len(msg.anchor_ids)} anchors for {len(msg.submap_ids)} ids", name)
    elif isinstance(msg, RenderRequest):
        validate_pose(msg.T_world_cam, "T_world_cam", name)
        _validate_intrinsics(msg.intrinsics, name)
        if msg.intrinsics.width * msg.intrinsics.height > MAX_RENDER_PIXELS:
            raise SchemaError("intrinsics", f"at most {MAX_RENDER_PIXELS} pixels per render", name)
    elif isinstance(msg, MapCloud):
        validate_array(msg.points, "points", name, ndim=2, cols=3)
        validate_array(msg.colours, "colours", name, ndim=2, cols=3)
        validate_array(msg.robot_of, "robot_of", name, ndim=1)
        n = msg.points.shape[0]
        if msg.colours.shape[0] != n or msg.robot_of.shape[0] != n:
            raise SchemaError("colours", f"{msg.colours.shape[0]} colours, {msg.robot_of.shape[0]} robots, {n} points")
        if n and int(msg.robot_of.to_numpy().max()) >= len(msg.robots):
            raise SchemaError("robot_of", f"an index beyond the {len(msg.robots)} robots", name)


def endpoints(msg: RelativePose) -> tuple[tuple[str, int], tuple[str, int]]:
    """((robot, id) of the 'from' keyframe, (robot, id) of the 'to' keyframe)."""
    return (msg.from_robot or msg.robot, msg.from_id), (msg.to_robot or msg.robot, msg.to_id)
