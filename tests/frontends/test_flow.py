"""The tracker's flow stage: DIS by default, RAFT only on local TorchScript weights."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from frontends.flow import FlowError, FlowMethod, RaftFlow
from frontends.tracking import Tracker, TrackerConfig
from msn_backend.schema import Intrinsics

K = Intrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)


class ConstantFlow(torch.nn.Module):
    """Stands in for an exported RAFT (the real network needs weights this machine does not have)."""

    def forward(self, image1: torch.Tensor, image2: torch.Tensor) -> list[torch.Tensor]:
        flow = torch.zeros(1, 2, image1.shape[2], image1.shape[3])
        flow[:, 0] = 4.0
        return [flow * 0.5, flow]  # RAFT returns its refinements; the last one counts


def test_raft_without_weights_says_what_to_pass():
    with pytest.raises(FlowError, match="--flow-weights PATH"):
        RaftFlow(None)
    with pytest.raises(FlowError, match="missing.pt: no such file"):
        RaftFlow("missing.pt")
    with pytest.raises(FlowError, match="--flow-weights"):
        Tracker(K, TrackerConfig(flow=FlowMethod.RAFT))


def test_raft_weights_drive_the_trackers_keyframe_decision(tmp_path):
    path = tmp_path / "raft.pt"
    with warnings.catch_warnings():  # TorchScript is deprecated in torch 2.13 but still how RAFT exports travel
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(ConstantFlow()).save(str(path))
    raft = RaftFlow(path)
    gray = np.random.default_rng(0).integers(0, 255, (60, 80), dtype=np.uint8)
    flow = raft.calc(gray, gray, None)
    assert flow.shape == (60, 80, 2) and np.allclose(flow[..., 0], 4.0) and np.allclose(flow[..., 1], 0.0)
    not_a_model = tmp_path / "junk.pt"
    not_a_model.write_bytes(b"not torchscript")
    with pytest.raises(FlowError, match="not a TorchScript module"):
        RaftFlow(not_a_model)

    tracker = Tracker(K, TrackerConfig(flow=FlowMethod.RAFT, flow_weights=str(path)))
    rgb = np.repeat(gray.repeat(4, 0).repeat(4, 1)[..., None], 3, axis=2)[:240, :320].copy()
    depth = np.full((240, 320), 2.0, np.float32)
    assert tracker.track(rgb, depth, 0).is_keyframe
    second = tracker.track(rgb, depth, 1)  # identical images, but the model says 4 px at half size: 8 px
    assert second.mean_flow_px == pytest.approx(8.0, rel=1e-3) and second.is_keyframe
