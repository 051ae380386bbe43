"""PNG plots of a session, headless (matplotlib's Agg backend): trajectory (against aligned ground truth when
given), the graph error over the session, and the loop-closure decisions."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: never a window, also where a display exists

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from evo.core.trajectory import PosePath3D, PoseTrajectory3D  # noqa: E402
from matplotlib.ticker import FuncFormatter, NullFormatter  # noqa: E402

from factors.records import FactorKind  # noqa: E402
from msn_backend.evaluation import Alignment, TrajectoryFormat, align, associate, read_trajectory  # noqa: E402
from msn_backend.export import _stamps_s  # noqa: E402
from msn_backend.inspect import GraphView, HistoryPoint  # noqa: E402

FIGSIZE_IN = (15.0, 5.0)
DPI = 100
"""1500 x 500 pixels: the size is fixed (no tight bounding box), so a PNG's size says which layout made it."""

LAYER_MARKERS = {"verification": "x", "mahalanobis": "v", "pcm": "s", "post_check": "D", "none": "o"}


@dataclass
class GroundTruth:
    path: Path
    fmt: TrajectoryFormat = TrajectoryFormat.AUTO
    alignment: Alignment = Alignment.SE3


def estimate_trajectory(view: GraphView, robot: str | None = None) -> PoseTrajectory3D:
    """One robot's keyframes as an evo trajectory (stamps in seconds, as the TUM export writes them)."""
    _, stamps, rows = view.trajectory(robot)
    wxyz = rows[:, [6, 3, 4, 5]]
    return PoseTrajectory3D(positions_xyz=rows[:, :3], orientations_quat_wxyz=wxyz, timestamps=_stamps_s(stamps))


def aligned_pair(est: PoseTrajectory3D, gt: GroundTruth) -> tuple[PosePath3D, PosePath3D, float]:
    """(ground truth, estimate aligned to it, scale), on the poses both have (by stamp, else by index)."""
    ref = read_trajectory(gt.path, gt.fmt)
    try:
        ref_m, est_m = associate(ref, est)
    except ValueError:  # estimate stamped by index: pair by index where the lengths agree
        ref_m, est_m = associate(PosePath3D(poses_se3=ref.poses_se3), PosePath3D(poses_se3=est.poses_se3))
    aligned, scale = align(ref_m, est_m, gt.alignment)
    return ref_m, aligned, scale


def plot_session(
    view: GraphView,
    path: str | Path,
    history: list[HistoryPoint] | None = None,
    gt: GroundTruth | None = None,
    robot: str | None = None,
) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax_traj, ax_err, ax_loops) = plt.subplots(1, 3, figsize=FIGSIZE_IN, dpi=DPI)
    try:
        est = estimate_trajectory(view, robot)
        if gt is not None:
            ref, aligned, scale = aligned_pair(est, gt)
            ax_traj.plot(ref.positions_xyz[:, 0], ref.positions_xyz[:, 1], "k--", lw=1, label="ground truth")
            label = f"estimate ({gt.alignment.value}" + (f", s={scale:.3g})" if gt.alignment is Alignment.SIM3 else ")")
            ax_traj.plot(aligned.positions_xyz[:, 0], aligned.positions_xyz[:, 1], "C0", lw=1.2, label=label)
        else:
            ax_traj.plot(est.positions_xyz[:, 0], est.positions_xyz[:, 1], "C0", lw=1.2, label="estimate")
        title = "trajectory (x-y)"
        if gt is not None:
            ate = np.sqrt(np.mean(np.sum((aligned.positions_xyz - ref.positions_xyz) ** 2, axis=1)))
            title += f", ATE rmse {ate:.3g} m"
        ax_traj.set(title=title, xlabel="x [m]", ylabel="y [m]", aspect="equal")
        ax_traj.legend(loc="best", fontsize=8)

        if history:
            commits = [h.commit for h in history]
            ax_err.plot(commits, [h.error for h in history], "C1", lw=1.2, label="graph error")
            ref_pts = [h for h in history if h.refinement]
            if ref_pts:
                ax_err.plot([h.commit for h in ref_pts], [h.error for h in ref_pts], "g^",
                            label="refinement applied")  # fmt: skip
            ax_err.set_yscale("symlog", linthresh=1.0)  # errors span decades, and start at zero
            # Plain numbers on the error axis (symlog's default labels read 8.32833x10^-1).
            ax_err.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:,.3g}"))
            ax_err.yaxis.set_minor_formatter(NullFormatter())
            ax_err.legend(loc="best", fontsize=8)
        else:
            ax_err.text(0.5, 0.5, "no history", ha="center", va="center", transform=ax_err.transAxes)
        ax_err.set(title="graph error over the session", xlabel="commit", ylabel="error (0.5 sum of chi2)")

        plotted = set()
        for lp in view.snapshot.loops:
            accepted = lp.status == "accepted"
            label = "accepted" if accepted else f"rejected: {lp.layer}"
            ax_loops.scatter([lp.id_from], [lp.id_to], c="tab:green" if accepted else "tab:red", s=18,
                             marker="o" if accepted else LAYER_MARKERS.get(lp.layer, "x"),
                             label=None if label in plotted else label)  # fmt: skip
            plotted.add(label)
        if plotted:
            ax_loops.legend(loc="best", fontsize=8)
        else:
            n_loops = sum(r.kind is FactorKind.LOOP for r in view.snapshot.records)
            note = f"no loop decisions\n({n_loops} loop factors from trusted front-ends)" if n_loops else "no loops"
            ax_loops.text(0.5, 0.5, note, ha="center", va="center", transform=ax_loops.transAxes)
        ax_loops.set(title=f"loop decisions ({len(view.snapshot.loops)})", xlabel="query keyframe id",
                     ylabel="match keyframe id")  # fmt: skip
        fig.tight_layout()
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    return path
