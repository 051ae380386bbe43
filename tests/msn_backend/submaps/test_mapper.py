"""The progressive mapper on a synthetic RGB-D scene (small planes, few rays)."""

import dataclasses

import pytest
import torch

from msn_backend.storage.submaps import SubmapStore
from msn_backend.submaps.allocation import AllocationReason
from msn_backend.submaps.config import FieldConfig, MapperConfig
from msn_backend.submaps.mapper import MapKeyframe, Mapper, TrainingSet
from msn_backend.submaps.render import camera_rays, pixel_grid
from msn_backend.submaps.submap import SubmapState, field_nbytes
from tests.msn_backend.submaps.test_submaps import CAM, pose, sphere_scene

# A toy scene learnt in a hundred steps: small planes, few rays, and the fast (if noisier) learning rate and
# depth weight that the living room's defaults trade for colour detail.
SMALL = MapperConfig(
    field=FieldConfig(resolution=32, channels=8, frequencies=2),
    rays=256,
    samples=16,
    far_m=6.0,
    half_extent_m=2.5,
    lr=1e-2,
    depth_weight=1.0,
)


def rgbd(T_world_cam: torch.Tensor) -> MapKeyframe:
    """Ray-cast the sphere scene: colour and camera-z depth images."""
    pix = pixel_grid(CAM)
    o, d = camera_rays(T_world_cam.float(), CAM, pix)
    rgb, t = sphere_scene(o, d)
    z = t * (d @ T_world_cam[:3, :3].float())[:, 2]  # distance along the ray -> camera z
    return rgb.reshape(CAM.height, CAM.width, 3), z.reshape(CAM.height, CAM.width)


def keyframe(i, T):
    rgb, depth = rgbd(T)
    return MapKeyframe(kf_id=i, rgb=rgb, depth=depth, T_world_cam=T, cam=CAM)


def test_a_new_submap_opens_past_delta_dist_and_the_old_one_freezes():
    mapper = Mapper(SMALL)
    assert mapper.add_keyframe(keyframe(0, pose())) is AllocationReason.FIRST
    assert mapper.add_keyframe(keyframe(1, pose(0.0, (0.5, 0.0, 0.0)))) is None
    assert mapper.add_keyframe(keyframe(2, pose(0.0, (1.9, 0.0, 0.0)))) is None
    assert mapper.add_keyframe(keyframe(3, pose(0.0, (2.1, 0.0, 0.0)))) is AllocationReason.DISTANCE
    first, second = mapper.submaps
    assert first.state is SubmapState.FROZEN and second.state is SubmapState.ACTIVE
    assert first.keyframes == [0, 1, 2] and second.keyframes == [3]
    assert not any(p.requires_grad for p in first.field.parameters())
    assert all(mapper.keyframes[k].rgb is None for k in first.keyframes)  # training images go with the freeze
    assert mapper.keyframes[3].rgb is not None


def test_the_graph_nodes_allocation_is_followed():
    mapper = Mapper(SMALL)
    assert mapper.add_keyframe(keyframe(0, pose()), submap_id=0) is AllocationReason.GRAPH
    assert mapper.add_keyframe(keyframe(1, pose(0.0, (5.0, 0.0, 0.0))), submap_id=0) is None  # not its own call
    assert mapper.add_keyframe(keyframe(2, pose(0.0, (0.1, 0.0, 0.0))), submap_id=1) is AllocationReason.GRAPH
    assert [s.keyframes for s in mapper.submaps] == [[0, 1], [2]]
    assert [s.anchor_key for s in mapper.submaps] == [0, 2]


def flat_keyframe(i: int, value: float) -> MapKeyframe:
    """A keyframe whose every pixel holds ``value`` (colour) and ``1 + value`` (depth): easy to tell apart."""
    rgb = torch.full((CAM.height, CAM.width, 3), value)
    return MapKeyframe(kf_id=i, rgb=rgb, depth=1.0 + rgb[..., 0], T_world_cam=pose(), cam=CAM)


def test_the_training_set_grows_in_place_and_keeps_every_image():
    kfs = [flat_keyframe(i, i / 20) for i in range(20)]  # past two doublings of the buffer (8, 16, 32)
    ts = TrainingSet(0, CAM, kfs[0].depth.shape)
    for kf in kfs:
        ts.append(kf)
    assert len(ts) == 20 and ts.kf_ids == list(range(20))
    assert ts.rgb.shape == (20, CAM.height * CAM.width, 3) and ts.depth.shape == (20, CAM.height * CAM.width)
    for i, kf in enumerate(kfs):
        assert torch.equal(ts.rgb[i], kf.rgb.reshape(-1, 3)) and torch.equal(ts.depth[i], kf.depth.reshape(-1))
    other = MapKeyframe(kf_id=99, rgb=kfs[0].rgb[:4], depth=kfs[0].depth[:4], T_world_cam=pose(), cam=CAM)
    with pytest.raises(ValueError, match="share intrinsics and image size"):
        ts.append(other)


def test_catch_up_draws_bring_a_late_keyframe_to_its_fair_share():
    g = torch.Generator().manual_seed(0)
    ts = TrainingSet(0, CAM, (CAM.height, CAM.width))
    for i in range(4):
        ts.append(flat_keyframe(i, 0.1 * i))
    for _ in range(50):
        ts.draw(256, 0.25, g)
    assert float(ts.rays_drawn.sum()) == 50 * 256
    ts.append(flat_keyframe(4, 0.9))  # arrives late, with nothing drawn from it yet
    first = ts.draw(256, 0.25, g)
    assert int((first == 4).sum()) >= 64  # every catch-up ray goes to the one keyframe behind its share
    uniform = TrainingSet(0, CAM, (CAM.height, CAM.width))
    for i in range(5):
        uniform.append(flat_keyframe(i, 0.1 * i))
    uniform.rays_drawn[:4] = ts.rays_drawn[:4] - torch.bincount(first, minlength=5)[:4]
    for _ in range(200):
        ts.draw(256, 0.25, g)
        uniform.draw(256, 0.0, g)
    share = ts.rays_drawn / ts.rays_drawn.sum()
    assert abs(float(share[4]) - 0.2) < 0.02  # caught up: as many rays as the others
    assert float(uniform.rays_drawn[4] / uniform.rays_drawn.sum()) < 0.17  # uniform draws alone stay behind


def test_training_lowers_the_loss_and_a_reanchored_submap_renders_the_same():
    mapper = Mapper(SMALL)
    for i, x in enumerate([0.0, 0.2, 0.4]):
        mapper.add_keyframe(keyframe(i, pose(0.05 * i, (x, 0.0, 0.0))))
    losses = [mapper.train_step() for _ in range(120)]
    assert sum(losses[-10:]) < 0.5 * sum(losses[:10])
    T_cam = pose(0.1, (0.3, 0.0, 0.0))
    rgb, depth = mapper.render(T_cam, CAM)
    delta = pose(0.7, (3.0, -1.0, 2.0))  # a loop closure moves the anchor keyframe and everything on it
    mapper.follow_keyframes({0: delta @ mapper.keyframes[0].T_world_cam})
    assert len(mapper.submaps) == 1
    rgb2, depth2 = mapper.render(delta @ T_cam, CAM)
    assert torch.allclose(rgb, rgb2, atol=1e-4) and torch.allclose(depth, depth2, atol=1e-3)


def test_the_surface_points_lie_on_the_scene_and_move_with_a_reanchored_submap():
    mapper = Mapper(SMALL)
    for i, x in enumerate([0.0, 0.2, 0.4]):
        mapper.add_keyframe(keyframe(i, pose(0.05 * i, (x, 0.0, 0.0))))
    for _ in range(150):
        mapper.train_step()
    s = mapper.submaps[0]
    p_submap, colours = mapper.surface_points(s.id, 0.5)
    assert len(p_submap) > 0.5 * (CAM.width // 2) * (CAM.height // 2) and colours.shape == p_submap.shape
    # In the world, the points are where the keyframe's own depth measured the scene (the field learnt it).
    T = s.T_world_submap
    p_world = p_submap @ T[:3, :3].T + T[:3, 3]
    rgb, depth = rgbd(mapper.keyframes[s.anchor_key].T_world_cam)
    T_cam = mapper.keyframes[s.anchor_key].T_world_cam
    z_cam = ((p_world - T_cam[:3, 3]) @ T_cam[:3, :3])[:, 2]
    assert float(z_cam.min()) > SMALL.near_m and float(z_cam.median()) == pytest.approx(float(depth.median()), rel=0.2)
    delta = pose(0.7, (3.0, -1.0, 2.0))
    mapper.follow_keyframes({0: delta @ mapper.keyframes[0].T_world_cam})
    p2, _ = mapper.surface_points(s.id, 0.5)
    assert torch.allclose(p2, p_submap, atol=1e-3)  # the same in the submap's frame: only the anchor moved


def test_a_depth_guide_renders_the_measured_surface_and_an_empty_one_changes_nothing():
    mapper = Mapper(SMALL)
    for i, x in enumerate([0.0, 0.2, 0.4]):
        mapper.add_keyframe(keyframe(i, pose(0.05 * i, (x, 0.0, 0.0))))
    for _ in range(150):
        mapper.train_step()
    T_cam = pose(0.1, (0.3, 0.0, 0.0))
    target, measured = rgbd(T_cam)
    searched, _ = mapper.render(T_cam, CAM)
    unguided, _ = mapper.render(T_cam, CAM, depth_guide=torch.zeros_like(measured))
    assert torch.equal(searched, unguided)  # no measurement anywhere: the coarse search, bit for bit
    guided, depth = mapper.render(T_cam, CAM, depth_guide=measured)
    assert ((guided - target) ** 2).mean() <= ((searched - target) ** 2).mean()
    valid = measured > 0
    assert (depth[valid] - measured[valid]).abs().mean() < 0.2
    with pytest.raises(ValueError, match="depth_guide"):
        mapper.render(T_cam, CAM, depth_guide=measured[:-1])


def test_offloaded_submaps_reload_to_the_same_render_and_memory_stays_bounded(tmp_path):
    one_field_mb = field_nbytes(Mapper(SMALL)._new_field()) / 2**20
    cfg = dataclasses.replace(SMALL, max_resident_mb=1.5 * one_field_mb)  # room for one frozen field
    mapper = Mapper(cfg, store=SubmapStore(tmp_path))
    for i in range(5):  # five submaps, 3 m apart: each keyframe opens a new one
        mapper.add_keyframe(keyframe(i, pose(0.0, (3.0 * i, 0.0, 0.0))))
        for _ in range(5):
            mapper.train_step()
        assert mapper.resident_frozen_mb() <= cfg.max_resident_mb
    assert len(mapper.submaps) == 5
    states = [s.state for s in mapper.submaps]
    assert states == [SubmapState.OFFLOADED] * 3 + [SubmapState.FROZEN, SubmapState.ACTIVE]
    assert sum(s.field is not None for s in mapper.submaps) == 2  # the budget, whatever the map's length
    assert sorted(p.name for p in (tmp_path / "submaps").iterdir()) == ["000000", "000001", "000002"]

    into_3 = pose(0.0, (9.1, 0.0, 0.0))  # looks into submap 3, frozen and still in memory
    rgb, depth = mapper.render(into_3, CAM)
    mapper.render(pose(0.0, (0.1, 0.0, 0.0)), CAM)  # submap 0 comes back from disk; 3 makes room for it
    assert mapper.submaps[0].state is SubmapState.FROZEN and mapper.submaps[3].state is SubmapState.OFFLOADED
    rgb2, depth2 = mapper.render(into_3, CAM)  # submap 3 reloaded from its files
    assert torch.equal(rgb, rgb2) and torch.equal(depth, depth2)


def test_the_previous_submap_teaches_the_active_one_and_never_changes():
    mapper = Mapper(SMALL)
    mapper.add_keyframe(keyframe(0, pose()))
    for _ in range(30):
        mapper.train_step()
    mapper.add_keyframe(keyframe(1, pose(0.8)))  # turned: a new submap, overlapping the first
    teacher, student = mapper.submaps
    assert student.state is SubmapState.ACTIVE
    frozen = {k: v.clone() for k, v in teacher.field.state_dict().items()}
    for _ in range(10):
        mapper.train_step()
    assert mapper.distill_steps == 10
    assert all(torch.equal(v, teacher.field.state_dict()[k]) for k, v in frozen.items())
    no_distill = Mapper(dataclasses.replace(SMALL, distill=False))
    no_distill.add_keyframe(keyframe(0, pose()))
    no_distill.add_keyframe(keyframe(1, pose(0.8)))
    no_distill.train_step()
    assert no_distill.distill_steps == 0
