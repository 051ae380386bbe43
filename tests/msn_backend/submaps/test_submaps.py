"""Invariants of the submap core on small planes (256 rays x 16 samples)."""

import math

import pytest
import torch

from msn_backend.submaps.allocation import AllocationReason, Allocator, allocation_needed, visible_share
from msn_backend.submaps.config import FieldConfig
from msn_backend.submaps.field import TriPlaneField, contract, plane_coordinates
from msn_backend.submaps.losses import free_space, normalized_depth, photometric_l2
from msn_backend.submaps.render import (
    Pinhole,
    camera_rays,
    composite,
    pixel_grid,
    render_rays,
    sample_depths,
    surface_depth,
)
from msn_backend.submaps.submap import Submap, distill_step, render_view

CAM = Pinhole(fx=40.0, fy=40.0, cx=32.0, cy=24.0, width=64, height=48)
SMALL = FieldConfig(resolution=32, channels=8, hidden=32, layers=2, frequencies=2)


def pose(yaw=0.0, t=(0.0, 0.0, 0.0)) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)  # about y (down)
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def random_pose(g: torch.Generator) -> torch.Tensor:
    w = torch.randn(3, generator=g, dtype=torch.float64)
    K = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.linalg.matrix_exp(K)
    T[:3, 3] = 5.0 * torch.randn(3, generator=g, dtype=torch.float64)
    return T


def make_submap(anchor=None, seed=0) -> Submap:
    torch.manual_seed(seed)
    f = TriPlaneField(SMALL, center=torch.tensor([0.0, 0.0, 2.0]), half_extent=2.0)
    return Submap(
        id=0, anchor_key=0, T_world_submap=anchor if anchor is not None else torch.eye(4, dtype=torch.float64), field=f
    )


def test_contraction_keeps_the_unit_cube_and_bounds_the_rest():
    x = torch.tensor([[0.5, -0.2, 0.9], [3.0, 0.0, 0.0], [-100.0, 50.0, 1.0]])
    c = contract(x)
    assert torch.equal(c[0], x[0])
    assert c.abs().amax() < 2.0 and c[1, 0] == pytest.approx(2.0 - 1.0 / 3.0)


def test_moving_anchor_and_camera_together_leaves_every_pixel_unchanged():
    g = torch.Generator().manual_seed(1)
    pixels = pixel_grid(CAM, 16, 16)
    submap = make_submap()
    T_world_cam = pose(0.2, (0.3, -0.1, -1.0))
    before = render_view(submap, T_world_cam, CAM, pixels, near=0.1, far=6.0, n_samples=16)
    for _ in range(3):  # a loop closure moves the anchor (and with it every camera of the submap)
        delta = random_pose(g)
        submap.reanchor(delta @ submap.T_world_submap)
        T_world_cam = delta @ T_world_cam
        after = render_view(submap, T_world_cam, CAM, pixels, near=0.1, far=6.0, n_samples=16)
        assert torch.allclose(after.rgb, before.rgb, atol=1e-5)
        assert torch.allclose(after.depth, before.depth, atol=1e-4)
    moved = render_view(submap, pose(0.5, (1.0, 0.0, 0.0)) @ T_world_cam, CAM, pixels, 0.1, 6.0, 16)
    assert not torch.allclose(moved.rgb, before.rgb, atol=1e-3)  # the check can fail: moving only the camera


def sphere_scene(origins, dirs, center=(0.0, 0.0, 2.5), radius=1.0):
    """Ground truth for a red sphere in front of a blue backdrop plane at z = 4."""
    c = torch.tensor(center)
    oc = origins - c
    b = (oc * dirs).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - radius**2)
    t_sphere = torch.where(disc > 0, -b - torch.sqrt(disc.clamp_min(0)), torch.full_like(b, float("inf")))
    t_plane = (4.0 - origins[:, 2]) / dirs[:, 2]
    hit = t_sphere < t_plane
    depth = torch.where(hit, t_sphere, t_plane)
    rgb = torch.where(hit[:, None], torch.tensor([0.9, 0.1, 0.1]), torch.tensor([0.1, 0.2, 0.8]))
    return rgb, depth


def test_training_lowers_the_loss_on_a_toy_scene():
    torch.manual_seed(0)
    field = TriPlaneField(SMALL, center=torch.tensor([0.0, 0.0, 2.5]), half_extent=2.0)
    opt = torch.optim.Adam(field.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(0)
    all_pixels = pixel_grid(CAM)
    losses = []
    for it in range(150):
        T = pose(0.1 * math.sin(it), (0.2 * math.cos(it), 0.0, 0.0)).to(torch.float32)
        pix = all_pixels[torch.randint(len(all_pixels), (256,), generator=g)]
        o, d = camera_rays(T, CAM, pix)
        rgb_gt, depth_gt = sphere_scene(o, d)
        t = sample_depths(256, 16, 0.5, 5.0, depth=depth_gt, generator=g)
        out = render_rays(field, o, d, t)
        loss = photometric_l2(out.rgb, rgb_gt) + 0.1 * ((out.depth - depth_gt) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-10:]) / 10 < 0.3 * sum(losses[:10]) / 10


def test_normalized_depth_ignores_scale_and_shift():
    d = torch.rand(100) * 3 + 0.5
    assert float(normalized_depth(2.0 * d + 0.7, d)) < 1e-10
    assert float(normalized_depth(torch.rand(100), d)) > 1e-2


def test_allocation_triggers_at_delta_dist_and_delta_vis():
    active = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).numpy()  # the anchor camera, its centre, at x = 1
    near_centre = pose(0.0, (1.0 + 1.99, 0.0, 0.0)).numpy()
    far_away = pose(0.0, (1.0, 0.0, -2.01)).numpy()
    assert allocation_needed(None, near_centre, 1.0, 2.0, 0.6) is AllocationReason.FIRST
    assert allocation_needed(active, near_centre, 1.0, 2.0, 0.6) is None
    assert allocation_needed(active, far_away, 1.0, 2.0, 0.6) is AllocationReason.DISTANCE
    assert allocation_needed(active, near_centre, 0.61, 2.0, 0.6) is None
    assert allocation_needed(active, near_centre, 0.59, 2.0, 0.6) is AllocationReason.VISIBILITY


def test_visible_share_counts_keyframes_whose_view_the_camera_sees():
    keyframes = torch.stack(
        [pose(0.0, (0.0, 0.0, 0.0)), pose(0.0, (0.5, 0.0, 0.0)), pose(math.pi / 2, (20.0, 0.0, 0.0))]
    ).numpy()
    assert visible_share(CAM, pose().numpy(), keyframes, look_at_m=2.0, far=10.0) == pytest.approx(2 / 3)
    assert visible_share(CAM, pose(math.pi).numpy(), keyframes, look_at_m=2.0, far=10.0) == 0.0


def test_the_allocator_opens_submaps_on_its_triggers_and_numbers_them():
    alloc = Allocator(delta_dist=2.0, delta_vis=0.6, look_at_m=2.0, far_m=10.0)
    first = alloc.add(0, CAM, pose().numpy())
    assert (first.submap_id, first.reason) == (0, AllocationReason.FIRST)
    assert alloc.add(1, CAM, pose(0.0, (0.0, 0.0, 1.0)).numpy()).reason is None
    turned = alloc.add(2, CAM, pose(math.pi, (0.0, 0.0, 1.0)).numpy())  # looking back: nothing of it in view
    assert (turned.submap_id, turned.reason) == (1, AllocationReason.VISIBILITY)
    moved = alloc.add(3, CAM, pose(math.pi, (0.0, 0.0, 3.5)).numpy())
    assert (moved.submap_id, moved.reason) == (2, AllocationReason.DISTANCE)
    assert alloc.active.anchor_kf == 3


def test_plane_coordinates_give_the_bounds_their_share_of_the_plane():
    x = torch.tensor([[1.0, 0.0, 0.0], [0.5, -0.5, 0.25], [1e6, 0.0, 0.0], [2.0, 2.0, 0.0]])
    for a in (0.5, 0.8):
        g = plane_coordinates(x, a)
        assert torch.allclose(g[0], torch.tensor([a, 0.0, 0.0]))
        assert torch.allclose(g[1], a * x[1])
        assert 0.999 < float(g[2, 0]) <= 1.0
        assert torch.allclose(g[3], torch.full((3,), a + (1 - a) * 0.5) * torch.tensor([1.0, 1.0, 0.0]))
    assert torch.allclose(plane_coordinates(x, 0.5), contract(x) / 2.0)


def test_distillation_moves_the_student_and_never_the_teacher():
    teacher = make_submap(seed=1)
    student = make_submap(anchor=pose(0.3, (0.5, 0.0, 0.2)), seed=2)
    frozen = {k: v.clone() for k, v in teacher.field.state_dict().items()}
    opt = torch.optim.Adam(student.field.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(3)
    points = torch.rand(512, 3, generator=g, dtype=torch.float64) * 2.0 + torch.tensor(
        [-1.0, -1.0, 1.0], dtype=torch.float64
    )
    first = distill_step(teacher, student, points, opt, w_g=1.0, w_c=1.0)
    for _ in range(60):
        last = distill_step(teacher, student, points, opt, w_g=1.0, w_c=1.0)
    assert last < 0.5 * first
    for k, v in teacher.field.state_dict().items():
        assert torch.equal(v, frozen[k]), k
    assert all(p.grad is None for p in teacher.field.parameters())


def test_surface_depth_finds_the_surface_behind_a_faint_floater():
    t = torch.linspace(0.1, 4.0, 40)[None]
    occupancy = torch.zeros(1, 40)
    occupancy[0, 5] = 0.3  # a faint floater near 0.6 m
    occupancy[0, 25:] = 1.0  # the wall from t[25] on
    out = composite(occupancy, torch.ones(1, 40, 3), t)
    mean = float(out.depth / out.opacity)
    surface = float(surface_depth(out, t))
    assert t[0, 24] <= surface <= t[0, 25]
    assert mean < t[0, 25] - 0.5  # the weighted mean lands 0.6 m in front of the wall


def test_free_space_loss_counts_only_samples_in_front_of_the_surface():
    t = torch.tensor([[0.5, 1.0, 1.9, 2.0, 3.0]])
    occupancy = torch.tensor([[0.5, 0.0, 0.9, 1.0, 1.0]], requires_grad=True)
    depth = torch.tensor([2.0])
    loss = free_space(occupancy, t, depth, band=0.1)  # in front: t < 1.8, so the first two samples
    assert loss.item() == pytest.approx((0.5**2 + 0.0) / 2)
    loss.backward()
    assert occupancy.grad[0, 2:].abs().sum() == 0.0
    assert free_space(occupancy, t, torch.tensor([0.0]), band=0.1).item() == 0.0  # no depth, no claim
    # Beyond the sensor's range, when the config says so: the whole ray is emptied.
    beyond = free_space(occupancy, t, torch.tensor([0.0]), band=0.1, empty_without_depth=True)
    assert beyond.item() == pytest.approx((0.5**2 + 0.9**2 + 1.0 + 1.0) / 5)


def test_rays_that_hit_nothing_see_the_background_by_direction():
    t = torch.linspace(0.1, 4.0, 8)[None].expand(2, 8)
    occupancy = torch.tensor([[0.0] * 8, [0.0] * 3 + [1.0] * 5])
    background = torch.tensor([[0.2, 0.4, 0.6], [0.9, 0.9, 0.9]])
    out = composite(occupancy, torch.zeros(2, 8, 3), t, background)
    assert torch.allclose(out.rgb[0], background[0]) and torch.allclose(out.rgb[1], torch.zeros(3))
    field = TriPlaneField(FieldConfig(resolution=8, channels=2, background_height=16), torch.zeros(3), 1.0)
    with torch.no_grad():
        field.background[:, :, :, :16] = 3.0  # the half of the sphere at negative azimuth (x < 0)
    dirs = torch.tensor([[-0.7, 0.0, 0.7], [0.7, 0.0, 0.7]])
    rgb = field.background_rgb(dirs)
    assert (rgb[0] > 0.9).all() and torch.allclose(rgb[1], torch.full((3,), 0.5), atol=1e-6)
    plain = TriPlaneField(FieldConfig(resolution=8, background_height=0), torch.zeros(3), 1.0)
    assert plain.background is None and plain.background_rgb(dirs) is None
