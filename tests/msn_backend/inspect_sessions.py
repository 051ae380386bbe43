"""Small real sessions for the inspection, export and plot tests: a real Backend writing a run directory."""

from __future__ import annotations

from pathlib import Path

import gtsam
import msgspec
import numpy as np

from msn_backend.backend import Backend
from msn_backend.config import Config, load_config
from msn_backend.schema import RelativeKind
from tests.msn_backend.loops.test_closer import LOOP_SIGMA, ODO_SIGMA, Robot, circle, noisy

FALSE_LOOP = (45, 5)
"""Query and match keyframe of the planted false loop: 50 m away from where the odometry puts them."""
TRUE_LOOPS = range(70, 80)


def session_config(loop_kernel_none: bool = False) -> Config:
    cfg = load_config()
    cfg.loops.trust_frontend_loops = False  # the loop closer decides on every front-end loop (and audits it)
    cfg.refinement.enabled = False
    if loop_kernel_none:
        cfg.graph.loop_kernel = cfg.graph.loop_kernel.NONE
    return cfg


def circle_session(run_dir: Path, *, false_loop: bool = True, loop_kernel_none: bool = False) -> list[gtsam.Pose3]:
    """One lap of a circle (80 keyframes) with 10 true loops at the end and, optionally, one false loop.

    Returns the ground truth. Keyframe stamps are 0.1 s apart, so exported TUM files carry real stamps.
    """
    cfg = session_config(loop_kernel_none)
    gt = circle()
    rng = np.random.default_rng(5)
    loops = {i: [(i - 70, noisy(gt[i].between(gt[i - 70]), LOOP_SIGMA, rng))] for i in TRUE_LOOPS}
    if false_loop:
        q, m = FALSE_LOOP
        loops[q] = [(m, gtsam.Pose3(gtsam.Rot3(), np.array([50.0, 0.0, 0.0])).compose(gt[q].between(gt[m])))]
    robot = Robot(seed=0)
    backend = Backend.create(cfg, run_dir, workers=False)
    T = gt[0]

    def keyframe(i: int, T: gtsam.Pose3):
        return msgspec.structs.replace(robot.keyframe(i, T), stamp_ns=10**9 + i * 10**8)

    backend.submit(keyframe(0, T))
    backend.commit()
    for i in range(1, len(gt)):
        z = noisy(gt[i - 1].between(gt[i]), ODO_SIGMA, robot.rng)
        T = T.compose(z)
        backend.submit(keyframe(i, T))
        backend.submit(robot.relative(i - 1, i, z, ODO_SIGMA, RelativeKind.ODOMETRY))
        for j, T_ij in loops.get(i, []):
            backend.submit(robot.relative(i, j, T_ij, LOOP_SIGMA, RelativeKind.LOOP))
        backend.commit()
    backend.close()
    return gt


def write_tum(path: Path, stamps_s: np.ndarray, T_world: list[gtsam.Pose3]) -> Path:
    lines = []
    for s, T in zip(stamps_s, T_world, strict=True):
        q = T.rotation().toQuaternion()
        t = T.translation()
        lines.append(f"{s:.9f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {q.x():.9f} {q.y():.9f} {q.z():.9f} {q.w():.9f}")
    path.write_text("\n".join(lines) + "\n")
    return path
