"""Descriptors on real images: VLAD (vocabulary trained on the fox photos only) must find living-room revisits,
local features must pass the backend's own decoding and geometric verification, SALAD must refuse to run without
its checkpoint."""

from __future__ import annotations

import numpy as np
import pytest

from frontends.datasets import Frame, RGBDFolder, keyframe_from_frame
from frontends.descriptors import (
    DEFAULT_VOCABULARY,
    DESCRIPTORS,
    DescriptorError,
    LocalFeatureConfig,
    LocalFeatureKind,
    SaladConfig,
    VladExtractor,
    VladVocabulary,
    _build_salad,
    describe_keyframe,
    extract_local_features,
    make_descriptor,
    train_vocabulary,
)
from msn_backend import schema
from msn_backend.loops.index import DescriptorIndex
from msn_backend.loops.verify import FeatureSet, verify
from tests.conftest import data_file

LIVINGROOM = "rgbd/open3d_livingroom1_clean_micro"


@pytest.fixture(scope="module")
def livingroom() -> RGBDFolder:
    return RGBDFolder(data_file(f"{LIVINGROOM}/test_scene/trajectory.log").parent.parent)


@pytest.fixture(scope="module")
def vlad() -> VladExtractor:
    return make_descriptor("vlad")


def test_registry_and_shipped_vocabulary(vlad):
    assert {"vlad", "salad"} <= set(DESCRIPTORS)
    with pytest.raises(DescriptorError, match="unknown descriptor 'nope'; registered: salad, vlad"):
        make_descriptor("nope")
    assert DEFAULT_VOCABULARY.is_file() and DEFAULT_VOCABULARY.stat().st_size < 64_000
    voc = VladVocabulary.load(DEFAULT_VOCABULARY)
    assert voc.centres.shape == (32, 128) and voc.meta["images"] == 50
    assert all("instant_ngp_fox" in s for s in voc.meta["sources"])  # held out from the living room below
    assert vlad.dim == 4096 and vlad.name == "vlad"


def test_vlad_finds_revisits(livingroom, vlad):
    """Living room 1 passes the same spots twice (frames ~25 and ~90): a revisit must outrank other places."""
    T = livingroom.T_world_cam
    sel = np.arange(0, len(livingroom), 4)
    pos, axis = T[sel, :3, 3], T[sel, :3, 2]
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    angle = np.degrees(np.arccos(np.clip(axis @ axis.T, -1.0, 1.0)))
    gap = np.abs(sel[:, None] - sel[None])
    desc = np.stack([vlad(livingroom[int(i)].rgb) for i in sel])
    assert desc.dtype == np.float32 and desc.shape == (len(sel), 4096)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)

    sims = desc @ desc.T
    queries = hits = margins_ok = 0
    for a in range(len(sel)):
        older = gap[a] > 40  # what the backend may match: not the recent past
        true = older & (dist[a] < 0.3) & (angle[a] < 20)
        if not true.any():
            continue
        far = older & ((dist[a] > 0.8) | (angle[a] > 45))
        queries += 1
        best = int(np.flatnonzero(older)[np.argmax(sims[a, older])])
        hits += dist[a, best] < 0.5 and angle[a, best] < 30
        margins_ok += sims[a, true].max() > sims[a, far].max()
    assert queries >= 10, queries
    assert hits == queries, (hits, queries)
    assert margins_ok >= 0.9 * queries, (margins_ok, queries)

    # Streamed into the backend's own index (the recent 40 frames excluded), the second pass finds the first.
    index, found = DescriptorIndex(), []
    for a, i in enumerate(sel):
        older = np.flatnonzero(gap[a, :a] > 40)
        if older.size and (dist[a, older] < 0.3).any():
            top = index.query("r0", desc[a], k=1, min_score=0.0, temporal_gap=10)
            b = int(np.flatnonzero(sel == top[0].kf_id)[0])
            found.append(dist[a, b] < 0.5 and angle[a, b] < 30)
        index.add("r0", int(i), desc[a])
    assert len(found) >= 5 and all(found), found


def test_vlad_blank_image_and_training(tmp_path, livingroom):
    blank = np.full((120, 160, 3), 128, np.uint8)
    vlad = VladExtractor()
    with pytest.raises(DescriptorError, match="no local features"):
        vlad(blank)
    voc = train_vocabulary([livingroom[i].rgb for i in (0, 60, 120, 180)], k=8, per_image=300, pca_dim=3)
    back = VladVocabulary.load(voc.save(tmp_path / "v.npz"))
    np.testing.assert_array_equal(back.centres, voc.centres)
    small = VladExtractor(back)
    d = small(livingroom[30].rgb)
    assert d.shape == (3,) and abs(np.linalg.norm(d) - 1) < 1e-5
    with pytest.raises(DescriptorError, match="no VLAD vocabulary; train one with `msn-frontend vocab train"):
        VladExtractor(tmp_path / "none.npz")


def test_vocab_cli(tmp_path):
    from frontends.cli import main

    fox = data_file("images/instant_ngp_fox/transforms.json").parent / "images"
    out = tmp_path / "voc.npz"
    assert main(["vocab", "train", str(fox), "--stride", "10", "--k", "8", "--output", str(out)]) == 0
    voc = VladVocabulary.load(out)
    assert voc.centres.shape == (8, 128) and voc.meta["images"] == 5
    assert main(["vocab", "train", str(tmp_path / "nothing"), "--output", str(out)]) == 1


# -- SALAD -----------------------------------------------------------------------------------------------


def test_salad_needs_local_weights(tmp_path, capsys):
    with pytest.raises(DescriptorError, match="no SALAD weights given") as exc:
        make_descriptor("salad")
    assert "--weights PATH" in str(exc.value) and "dino_salad.ckpt" in str(exc.value)
    with pytest.raises(DescriptorError, match=r"SALAD weights .*missing\.ckpt not found.*--weights PATH"):
        make_descriptor("salad", weights=tmp_path / "missing.ckpt")
    from frontends.cli import main

    root = data_file(f"{LIVINGROOM}/test_scene/trajectory.log").parent.parent
    assert main(["dataset", str(root), "--descriptor", "salad"]) == 1
    assert "--weights PATH" in capsys.readouterr().err
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(DescriptorError, match="cannot load as a torch checkpoint"):
        make_descriptor("salad", weights=junk)


def test_salad_tiny_network_loads_and_describes(tmp_path, livingroom):
    torch = pytest.importorskip("torch")
    cfg = SaladConfig(
        embed_dim=32, depth=2, heads=2, pretrained_grid=4, num_clusters=4, cluster_dim=8, token_dim=16, image_size=70
    )
    torch.manual_seed(0)
    net = _build_salad(cfg)
    assert any(k.startswith("backbone.model.blocks.1.attn.qkv") for k in net.state_dict())
    assert "aggregator.dust_bin" in net.state_dict()
    path = tmp_path / "tiny.ckpt"
    torch.save({"state_dict": net.state_dict()}, path)
    ex = make_descriptor("salad", weights=path, config=cfg)
    a, b = ex(livingroom[0].rgb), ex(livingroom[4].rgb)
    assert a.shape == (cfg.dim,) == (4 * 8 + 16,) and a.dtype == np.float32
    assert abs(np.linalg.norm(a) - 1) < 1e-5 and not np.allclose(a, b)
    torch.save({"other.weight": torch.zeros(2)}, path)
    with pytest.raises(DescriptorError, match="does not fit the SALAD network"):
        make_descriptor("salad", weights=path, config=cfg)


# -- local features --------------------------------------------------------------------------------------


def test_local_features_backproject_depth(livingroom):
    f = livingroom[100]
    fs = extract_local_features(f, LocalFeatureConfig(max_features=400))
    assert 200 <= len(fs) <= 400 and fs.descriptors.shape == (len(fs), 128)
    assert fs.has_depth.mean() > 0.8
    u, v = np.rint(fs.keypoints[fs.has_depth]).astype(int).T
    np.testing.assert_allclose(fs.points_cam[fs.has_depth, 2], f.depth_m[v, u], rtol=1e-6)
    assert (fs.points_cam[~fs.has_depth] == 0).all()
    orb = extract_local_features(f, LocalFeatureConfig(kind=LocalFeatureKind.ORB, max_features=300))
    assert orb.descriptors.dtype == np.uint8 and orb.descriptors.shape[1] == 32

    rgb_only = Frame(0, f.rgb, None, None, f.intrinsics, 0)
    assert not extract_local_features(rgb_only).has_depth.any()

    # A distorted camera's keypoints come out undistorted (pinhole pixels, as the backend's PnP assumes).
    dist = np.array([-0.28, 0.07, 0.0, 0.0])
    bent = extract_local_features(Frame(0, f.rgb, f.depth_m, None, f.intrinsics, 0, distortion=dist))
    raw = extract_local_features(rgb_only)
    r_raw = np.linalg.norm(raw.keypoints - [f.intrinsics.cx, f.intrinsics.cy], axis=1)
    r_bent = np.linalg.norm(bent.keypoints - [f.intrinsics.cx, f.intrinsics.cy], axis=1)
    assert (r_bent >= r_raw - 1e-3).all() and (r_bent - r_raw).max() > 5  # barrel distortion undone: pushed out


def test_describe_keyframe_passes_backend_verification(livingroom, vlad):
    """Filled keyframes survive the wire, decode with the backend's FeatureSet, and verify a true revisit only."""
    from msn_backend.config import load_config

    cfg = load_config().loops

    def wire(i: int) -> schema.Keyframe:
        kf = describe_keyframe(keyframe_from_frame(livingroom[i], "r0", "t", i, i), livingroom[i], vlad)
        return schema.decode(schema.encode(kf), "Keyframe")

    q, m, far = wire(25), wire(93), wire(150)
    assert q.descriptor_name == "vlad" and q.descriptor.to_numpy().shape == (4096,)
    assert q.features.descriptors.dtype == "float16"
    fq, fm, ff = (FeatureSet.from_msg(k.features, k.intrinsics) for k in (q, m, far))
    res = verify(fq, fm, cfg, seed=0)
    assert res.accepted, res.reason
    T_q, T_m = livingroom.T_world_cam[25], livingroom.T_world_cam[93]
    T_ref = np.linalg.inv(T_q) @ T_m
    assert np.linalg.norm(res.T_query_match[:3, 3] - T_ref[:3, 3]) < 0.05
    assert not verify(fq, ff, cfg, seed=0).accepted

    blank = Frame(0, np.zeros_like(livingroom[0].rgb), None, np.eye(4), livingroom[0].intrinsics, 0)
    kf = describe_keyframe(keyframe_from_frame(blank, "r0", "t", 0, 0), blank, vlad)
    assert kf.descriptor is None and kf.features is None
