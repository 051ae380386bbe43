"""Dense optical flow for the tracker, one interface: OpenCV DIS (the default, weight-free) or RAFT on local weights.

``calc(prev, next, init)`` takes two grayscale uint8 images and returns (H, W, 2) float32 flow from ``prev`` to
``next`` in pixels, as ``cv2.DISOpticalFlow.calc`` does, so the tracker never knows which one runs.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

RAFT_HELP = (
    "RAFT needs local weights: pass --flow-weights PATH (TrackerConfig.flow_weights) to a TorchScript export of "
    "RAFT that maps two (1, 3, H, W) float images in [-1, 1] to (1, 2, H, W) flow (or a list of refinements, the "
    "last one used), e.g. torchvision's raft_small with Raft_Small_Weights, exported once with torch.jit.script "
    "on a machine that has them. Nothing is downloaded."
)


class FlowMethod(enum.StrEnum):
    DIS = "dis"
    """OpenCV's dense inverse search: about 1 ms at 320x240, no weights."""
    RAFT = "raft"
    """RAFT from a local TorchScript file; slower on a CPU, more robust on large or textureless motion."""


class FlowError(ValueError):
    """A flow estimator that cannot run (missing or unusable weights)."""


class FlowEstimator(Protocol):
    def calc(self, prev: np.ndarray, nxt: np.ndarray, init: np.ndarray | None) -> np.ndarray: ...


def dis_flow(preset: int, finest_scale: int, variational_iterations: int) -> cv2.DISOpticalFlow:
    dis = cv2.DISOpticalFlow_create(preset)
    dis.setFinestScale(finest_scale)
    dis.setVariationalRefinementIterations(variational_iterations)
    return dis


class RaftFlow:
    """RAFT as a TorchScript module on local weights; ``init`` is ignored (RAFT starts from zero flow)."""

    def __init__(self, weights: str | Path | None, device: str = "cpu"):
        if not weights:
            raise FlowError(RAFT_HELP)
        path = Path(weights)
        if not path.is_file():
            raise FlowError(f"{path}: no such file. {RAFT_HELP}")
        import warnings

        import torch

        try:
            with warnings.catch_warnings():  # TorchScript is deprecated in favour of torch.export, still loads
                warnings.simplefilter("ignore", DeprecationWarning)
                self.model = torch.jit.load(str(path), map_location=device).eval()
        except (RuntimeError, ValueError) as exc:
            raise FlowError(f"{path}: not a TorchScript module ({exc}). {RAFT_HELP}") from None
        self.device = device
        self._torch = torch

    def calc(self, prev: np.ndarray, nxt: np.ndarray, init: np.ndarray | None) -> np.ndarray:
        torch = self._torch

        def tensor(gray: np.ndarray):
            t = torch.from_numpy(np.ascontiguousarray(gray)).float().div(127.5).sub(1.0)
            return t[None, None].expand(1, 3, *gray.shape).to(self.device)

        with torch.no_grad():
            out = self.model(tensor(prev), tensor(nxt))
        flow = out[-1] if isinstance(out, list | tuple) else out
        if flow.shape[-2:] != prev.shape or flow.shape[-3] != 2:
            raise FlowError(f"RAFT returned flow of shape {tuple(flow.shape)} for images of {prev.shape}")
        return flow[0].permute(1, 2, 0).cpu().numpy().astype(np.float32)
