"""Trajectory evaluation on the field's tools: evo for ATE/RPE, pycolmap for a COLMAP reference trajectory.

The COLMAP reference follows the paper's real-world protocol: where no ground truth exists, structure from
motion on the RGB frames gives the reference trajectory (up to a similarity), and the estimate is aligned to
it with Sim(3) before the error is taken.
"""

from __future__ import annotations

import copy
import enum
import logging
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from evo.core import metrics, sync
from evo.core.trajectory import PosePath3D, PoseTrajectory3D
from evo.core.units import Unit
from evo.tools import file_interface

from msn_backend.errors import first_line


class TrajectoryFormat(enum.StrEnum):
    AUTO = "auto"
    """By the file: ``.log``, ``.json``, ``.csv``, else 8 numbers a line (TUM) or 12 (KITTI)."""
    TUM = "tum"
    """``stamp tx ty tz qx qy qz qw``."""
    KITTI = "kitti"
    """3x4 row-major per line, no stamps: poses are paired by index, or by ``i / fps`` where fps is given."""
    EUROC = "euroc"
    """EuRoC ground-truth CSV (stamps in ns)."""
    LOG = "log"
    """Open3D / Redwood ``.log`` (the RGB-D folders' ``trajectory.log``): frame ``i`` at ``i / fps``, as the
    dataset reader stamps its frames."""
    NERF = "nerf"
    """NeRF / instant-ngp ``transforms.json`` (OpenCV cameras, frames in the reader's order, at ``i / fps``)."""


def detect_trajectory_format(path: Path) -> TrajectoryFormat:
    suffix = path.suffix.lower()
    by_suffix = {".log": TrajectoryFormat.LOG, ".json": TrajectoryFormat.NERF, ".csv": TrajectoryFormat.EUROC}
    if suffix in by_suffix:
        return by_suffix[suffix]
    with open(path) as f:
        for line in f:
            toks = line.split()
            if toks and not toks[0].startswith("#"):
                if len(toks) in (8, 12):
                    return TrajectoryFormat.TUM if len(toks) == 8 else TrajectoryFormat.KITTI
                break
    raise ValueError(f"{path}: cannot tell the trajectory format (8 numbers a line: tum, 12: kitti); give --format")


class Alignment(enum.StrEnum):
    SE3 = "se3"
    SIM3 = "sim3"
    """SE(3) plus scale: monocular estimates, or a COLMAP reference (known only up to scale)."""
    NONE = "none"


class Metric(enum.StrEnum):
    ATE = "ate"
    RPE = "rpe"


class PoseRelation(enum.StrEnum):
    TRANSLATION = "trans"
    ROTATION_ANGLE = "angle_deg"
    FULL = "full"

    def evo(self) -> metrics.PoseRelation:
        return {
            PoseRelation.TRANSLATION: metrics.PoseRelation.translation_part,
            PoseRelation.ROTATION_ANGLE: metrics.PoseRelation.rotation_angle_deg,
            PoseRelation.FULL: metrics.PoseRelation.full_transformation,
        }[self]


@dataclass
class EvalResult:
    metric: Metric
    pose_relation: PoseRelation
    alignment: Alignment
    estimate: str
    reference: str
    poses_estimate: int
    poses_reference: int
    poses_matched: int
    stats: dict[str, float]
    """rmse, mean, median, std, min, max, sse (metres for translation, degrees for angles)."""
    scale: float = 1.0
    """Sim(3) scale that took the estimate onto the reference (1 for SE(3) and none)."""
    delta: int | None = None
    """RPE: pose pairs ``delta`` frames apart."""

    def to_json(self) -> dict:
        return {k: (v.value if isinstance(v, enum.Enum) else v) for k, v in asdict(self).items()}


def read_trajectory(path: str | Path, fmt: TrajectoryFormat | str, fps: float | None = None) -> PosePath3D:
    """A trajectory file through evo's readers (and the dataset readers for ``.log`` and ``transforms.json``);
    a clear error naming the file when it is missing or malformed. ``fps``: stamps ``i / fps`` for a format
    without stamps (``log`` and ``nerf`` default to 30, the readers' rate; ``kitti`` stays unstamped without)."""
    path, fmt = Path(path), TrajectoryFormat(fmt)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: trajectory file not found")
    if fmt is TrajectoryFormat.AUTO:
        fmt = detect_trajectory_format(path)
    try:
        if fmt is TrajectoryFormat.TUM:
            return file_interface.read_tum_trajectory_file(str(path))
        if fmt is TrajectoryFormat.KITTI:
            kitti = file_interface.read_kitti_poses_file(str(path))
            return kitti if fps is None else _at_rate(list(kitti.poses_se3), fps)
        if fmt is TrajectoryFormat.EUROC:
            return file_interface.read_euroc_csv_trajectory(str(path))
        if fmt is TrajectoryFormat.LOG:
            from frontends.datasets import read_log_trajectory

            return _at_rate(list(read_log_trajectory(path)), fps or 30.0)
        from frontends.datasets import MissingImage, NerfTransforms

        scene = NerfTransforms(path, missing=MissingImage.SKIP, fps=fps or 30.0)
        return _at_rate([scene.reference(i)[1] for i in range(len(scene))], fps or 30.0)
    except Exception as exc:  # evo raises its own FileInterfaceException and numpy errors
        raise ValueError(f"{path}: not a {fmt.value} trajectory: {first_line(exc)}") from None


def _at_rate(poses: list[np.ndarray], fps: float) -> PoseTrajectory3D:
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    return PoseTrajectory3D(poses_se3=poses, timestamps=np.arange(len(poses)) / fps)


def associate(ref: PosePath3D, est: PosePath3D, max_diff_s: float = 0.01) -> tuple[PosePath3D, PosePath3D]:
    """Pairs of poses: by stamp where both have stamps, else by index (KITTI: both must have the same length)."""
    if isinstance(ref, PoseTrajectory3D) and isinstance(est, PoseTrajectory3D):
        try:
            return sync.associate_trajectories(ref, est, max_diff=max_diff_s)
        except sync.SyncException as exc:
            raise ValueError(f"no poses with matching stamps (max difference {max_diff_s} s): {exc}") from None
    if ref.num_poses != est.num_poses:
        raise ValueError(
            f"without stamps poses pair by index, but the reference has {ref.num_poses} and the estimate "
            f"{est.num_poses} (use a format with stamps)"
        )
    return ref, est


def align(ref: PosePath3D, est: PosePath3D, alignment: Alignment) -> tuple[PosePath3D, float]:
    """A copy of ``est`` aligned to ``ref`` (Umeyama through evo), and the Sim(3) scale."""
    est = copy.deepcopy(est)
    if alignment is Alignment.NONE:
        return est, 1.0
    _, _, s = est.align(ref, correct_scale=alignment is Alignment.SIM3)
    return est, float(s)


def _stats(metric: metrics.PE) -> dict[str, float]:
    return {k: float(v) for k, v in metric.get_all_statistics().items()}


def evaluate(
    metric: Metric,
    est_path: str | Path,
    ref_path: str | Path,
    fmt: TrajectoryFormat | str = TrajectoryFormat.AUTO,
    alignment: Alignment | str = Alignment.SE3,
    pose_relation: PoseRelation | str = PoseRelation.TRANSLATION,
    ref_format: TrajectoryFormat | str | None = None,
    delta: int = 1,
    max_diff_s: float = 0.01,
    fps: float | None = None,
) -> EvalResult:
    """ATE or RPE of an estimate against a reference (the same format unless ``ref_format`` says otherwise).
    ``fps``: the reference's frame rate where its format has no stamps, so that a keyframe estimate (a subset of
    the frames, at their stamps) pairs with its frames by stamp."""
    metric, alignment, relation = Metric(metric), Alignment(alignment), PoseRelation(pose_relation)
    est = read_trajectory(est_path, fmt)
    ref = read_trajectory(ref_path, ref_format or fmt, fps)
    ref_m, est_m = associate(ref, est, max_diff_s)
    return evaluate_paths(metric, ref_m, est_m, alignment, relation, str(est_path), str(ref_path), delta,
                          n_est=est.num_poses, n_ref=ref.num_poses)  # fmt: skip


def evaluate_paths(
    metric: Metric,
    ref: PosePath3D,
    est: PosePath3D,
    alignment: Alignment,
    relation: PoseRelation,
    est_name: str = "estimate",
    ref_name: str = "reference",
    delta: int = 1,
    n_est: int | None = None,
    n_ref: int | None = None,
) -> EvalResult:
    """The metric on already associated trajectories (pose i of one belongs to pose i of the other)."""
    if ref.num_poses < 2:
        raise ValueError(f"{ref_name}: only {ref.num_poses} pose(s) match the estimate; nothing to evaluate")
    aligned, scale = align(ref, est, alignment)
    if metric is Metric.ATE:
        m: metrics.PE = metrics.APE(relation.evo())
    else:
        m = metrics.RPE(relation.evo(), delta=delta, delta_unit=Unit.frames, all_pairs=False)
    m.process_data((ref, aligned))
    return EvalResult(
        metric=metric,
        pose_relation=relation,
        alignment=alignment,
        estimate=est_name,
        reference=ref_name,
        poses_estimate=n_est if n_est is not None else est.num_poses,
        poses_reference=n_ref if n_ref is not None else ref.num_poses,
        poses_matched=ref.num_poses,
        stats=_stats(m),
        scale=scale,
        delta=delta if metric is Metric.RPE else None,
    )


# -- COLMAP reference -----------------------------------------------------------------------------------


class Matching(enum.StrEnum):
    EXHAUSTIVE = "exhaustive"
    SEQUENTIAL = "sequential"
    """Each frame against its next ``overlap`` frames: video-like sequences, much cheaper than exhaustive."""


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


@dataclass
class ColmapOptions:
    max_image_size: int = 640
    """Images are downscaled to this many pixels on their long side before SIFT (0: full size)."""
    max_features: int = 2048
    matching: Matching = Matching.SEQUENTIAL
    overlap: int = 10
    threads: int = 2
    seed: int = 0


@dataclass
class ColmapReference:
    """Camera poses COLMAP recovered: in the frame and scale of its own reconstruction."""

    images: list[str]
    """Every image name, sorted: index i is the stamp of image i in :attr:`trajectory`."""
    registered: list[str]
    trajectory: PoseTrajectory3D
    """T_world_cam of the registered images (world: COLMAP's model frame), stamps are image indices."""
    models: int
    points3d: int
    duration_s: float
    options: ColmapOptions = field(default_factory=ColmapOptions)

    def summary(self) -> dict:
        return {
            "images": len(self.images),
            "registered": len(self.registered),
            "registered_ratio": len(self.registered) / max(1, len(self.images)),
            "models": self.models,
            "points3d": self.points3d,
            "duration_s": self.duration_s,
            "options": {k: (v.value if isinstance(v, enum.Enum) else v) for k, v in asdict(self.options).items()},
        }


def list_images(images_dir: Path) -> list[str]:
    if not images_dir.is_dir():
        raise FileNotFoundError(f"{images_dir}: image folder not found")
    names = sorted(p.name for p in images_dir.iterdir() if p.suffix in IMAGE_SUFFIXES)
    if len(names) < 3:
        raise ValueError(f"{images_dir}: {len(names)} images; COLMAP needs at least 3")
    return names


def colmap_reference(
    images_dir: str | Path, options: ColmapOptions | None = None, work_dir: str | Path | None = None
) -> ColmapReference:
    """SIFT extraction, matching and incremental mapping with pycolmap on the CPU; the largest model wins."""
    import pycolmap

    opts = options or ColmapOptions()
    images_dir = Path(images_dir)
    names = list_images(images_dir)
    t0 = time.perf_counter()
    tmp = None
    if work_dir is None:
        tmp = tempfile.mkdtemp(prefix="msn-colmap-")
        work_dir = tmp
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    db.unlink(missing_ok=True)
    # COLMAP logs hundreds of INFO lines through glog; only its warnings and errors reach the user (-v: all).
    pycolmap.logging.minloglevel = 0 if logging.getLogger().isEnabledFor(logging.DEBUG) else 1
    try:
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = opts.max_image_size if opts.max_image_size > 0 else -1
        extraction.sift.max_num_features = opts.max_features
        extraction.num_threads = opts.threads
        pycolmap.extract_features(
            db, images_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
            extraction_options=extraction, device=pycolmap.Device.cpu,
        )  # fmt: skip
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = opts.threads
        if opts.matching is Matching.EXHAUSTIVE:
            pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = opts.overlap
            pycolmap.match_sequential(
                db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
            )
        pipeline = pycolmap.IncrementalPipelineOptions()
        pipeline.num_threads = opts.threads
        pipeline.random_seed = opts.seed
        models = pycolmap.incremental_mapping(db, images_dir, work / "sparse", options=pipeline)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    if not models:
        raise RuntimeError(f"{images_dir}: COLMAP registered no images (no model could be initialized)")
    best = max(models.values(), key=lambda r: r.num_reg_images())
    index = {n: i for i, n in enumerate(names)}
    posed = []
    for image in best.images.values():
        if image.has_pose:
            T_cam_world = np.eye(4)
            T_cam_world[:3, :] = image.cam_from_world().matrix()
            posed.append((index[image.name], image.name, np.linalg.inv(T_cam_world)))
    posed.sort()
    traj = PoseTrajectory3D(
        poses_se3=[p[2] for p in posed], timestamps=np.array([float(p[0]) for p in posed]), meta={"source": "colmap"}
    )
    return ColmapReference(
        images=names,
        registered=[p[1] for p in posed],
        trajectory=traj,
        models=len(models),
        points3d=int(best.num_points3D()),
        duration_s=time.perf_counter() - t0,
        options=opts,
    )


def evaluate_against_colmap(
    ref: ColmapReference,
    est_path: str | Path,
    fmt: TrajectoryFormat | str = TrajectoryFormat.TUM,
    alignment: Alignment | str = Alignment.SIM3,
) -> EvalResult:
    """ATE of an estimate against the COLMAP reference; pose i of the estimate belongs to image i (sorted by
    name), so the estimate must have one pose per image. Images COLMAP did not register are left out."""
    est = read_trajectory(est_path, fmt)
    if est.num_poses != len(ref.images):
        raise ValueError(
            f"{est_path}: {est.num_poses} poses, but {len(ref.images)} images; the estimate needs one pose per "
            "image, in the images' name order"
        )
    picks = ref.trajectory.timestamps.astype(int)
    est_m = PosePath3D(poses_se3=[est.poses_se3[i] for i in picks])
    ref_m = PosePath3D(poses_se3=list(ref.trajectory.poses_se3))
    return evaluate_paths(Metric.ATE, ref_m, est_m, Alignment(alignment), PoseRelation.TRANSLATION, str(est_path),
                          "colmap", n_est=est.num_poses, n_ref=len(ref.registered))  # fmt: skip


# -- terminal rendering ---------------------------------------------------------------------------------


def render_result(res: EvalResult, console) -> None:
    from rich.table import Table

    unit = "deg" if res.pose_relation is PoseRelation.ROTATION_ANGLE else ""
    title = f"{res.metric.value.upper()} ({res.pose_relation.value}, align {res.alignment.value}"
    title += f", delta {res.delta} frames)" if res.delta is not None else ")"
    t = Table(title=title)
    for col in ("rmse", "mean", "median", "std", "min", "max"):
        t.add_column(f"{col} {unit}".strip(), justify="right")
    t.add_row(*[f"{res.stats[c]:.6g}" for c in ("rmse", "mean", "median", "std", "min", "max")])
    t.caption = (
        f"{res.poses_matched} matched poses (estimate {res.poses_estimate}, reference {res.poses_reference})"
        + (f", scale {res.scale:.6g}" if res.alignment is Alignment.SIM3 else "")
    )
    console.print(t)
