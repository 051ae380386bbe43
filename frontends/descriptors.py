"""Place-recognition descriptors and local features for keyframes, in the form the backend's loop closer reads.

- Global descriptors (:class:`DescriptorExtractor`): one L2-normalised float32 vector per image; the backend ranks
  keyframes by cosine similarity (``msn_backend.loops.index``). ``vlad`` (default) needs no network and no download:
  VLAD over RootSIFT with a small k-means vocabulary shipped in ``frontends/data/vlad_vocab.npz`` (train another
  with ``msn-frontend vocab train IMAGES... --output PATH``). ``salad`` is DINOv2 + SALAD and needs its checkpoint
  on disk (``--weights PATH``); nothing is ever downloaded.
- Local features (:func:`extract_local_features`): keypoints, descriptors and camera-frame points where depth is
  known, sent as ``Keyframe.features`` for the backend's RANSAC verification (``loops.verify.FeatureSet.from_msg``).
"""

from __future__ import annotations

import abc
import enum
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import cv2
import msgspec
import numpy as np

from frontends.datasets import Frame, backproject
from msn_backend.schema import Array, Intrinsics, Keyframe, LocalFeatures

DEFAULT_VOCABULARY = Path(__file__).resolve().parent / "data" / "vlad_vocab.npz"
MAX_SIDE_PX = 640
"""Images are resized so their longer side is at most this before SIFT: descriptors then do not depend on the
camera's resolution, and a 1920-px photo costs what a VGA frame does."""
VOCAB_FORMAT = 1


class DescriptorError(ValueError):
    """An image that yields no descriptor (blank, too small) or an extractor that cannot be built."""


def _gray(rgb: np.ndarray, max_side: int = MAX_SIDE_PX) -> tuple[np.ndarray, float]:
    """Grey uint8 image with its longer side <= max_side, and the scale applied (new / old)."""
    gray = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    s = min(1.0, max_side / max(gray.shape[:2]))
    if s < 1.0:
        gray = cv2.resize(gray, (round(gray.shape[1] * s), round(gray.shape[0] * s)), interpolation=cv2.INTER_AREA)
    return gray, s


def rootsift(gray: np.ndarray, max_features: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) float32 keypoints and (N, 128) float32 RootSIFT descriptors (unit L2 rows).

    RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, square root; Euclidean distance then compares like the
    Hellinger kernel, which matches and clusters better than raw SIFT.
    """
    sift = cv2.SIFT_create(nfeatures=max_features)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or not kps:
        return np.empty((0, 2), np.float32), np.empty((0, 128), np.float32)
    desc = desc.astype(np.float32)
    desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
    desc = np.sqrt(desc)
    return np.array([k.pt for k in kps], np.float32), desc


# -- registry --------------------------------------------------------------------------------------------


class DescriptorExtractor(abc.ABC):
    """Global image descriptor: ``extractor(rgb)`` -> (dim,) float32 with unit L2 norm."""

    name: ClassVar[str]

    @property
    @abc.abstractmethod
    def dim(self) -> int: ...

    @abc.abstractmethod
    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """``rgb``: (H, W, 3) uint8 RGB. Raises :class:`DescriptorError` when the image gives nothing to describe."""


DESCRIPTORS: dict[str, type[DescriptorExtractor]] = {}


def register_descriptor(name: str) -> Callable[[type[DescriptorExtractor]], type[DescriptorExtractor]]:
    def add(cls: type[DescriptorExtractor]) -> type[DescriptorExtractor]:
        if name in DESCRIPTORS:
            raise ValueError(f"descriptor {name!r} is already registered by {DESCRIPTORS[name].__name__}")
        cls.name = name
        DESCRIPTORS[name] = cls
        return cls

    return add


def make_descriptor(name: str = "vlad", **options: Any) -> DescriptorExtractor:
    """The registered extractor ``name`` built with ``options`` (e.g. ``weights=`` for salad)."""
    if name not in DESCRIPTORS:
        raise DescriptorError(f"unknown descriptor {name!r}; registered: {', '.join(sorted(DESCRIPTORS))}")
    return DESCRIPTORS[name](**options)


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n == 0.0:
        raise DescriptorError("descriptor is zero or not finite")
    return (v / n).astype(np.float32)


# -- VLAD ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class VladVocabulary:
    """k-means centres in RootSIFT space, optionally a PCA of the VLAD vectors, and where they came from."""

    centres: np.ndarray
    """(K, 128) float32."""
    pca_mean: np.ndarray | None = None
    """(K * 128,) float32."""
    pca_components: np.ndarray | None = None
    """(P, K * 128) float32, orthonormal rows."""
    meta: dict[str, Any] = field(default_factory=dict)
    """Training images, seed, counts: for the record, never used to compute."""

    @property
    def dim(self) -> int:
        return self.centres.size if self.pca_components is None else self.pca_components.shape[0]

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {"centres": self.centres.astype(np.float32)}
        if self.pca_components is not None and self.pca_mean is not None:
            arrays["pca_mean"] = self.pca_mean.astype(np.float32)
            arrays["pca_components"] = self.pca_components.astype(np.float32)
        meta = json.dumps({"format": VOCAB_FORMAT, **self.meta}).encode()
        with path.open("wb") as fh:
            np.savez_compressed(fh, meta=np.frombuffer(meta, np.uint8), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> VladVocabulary:
        path = Path(path)
        if not path.is_file():
            raise DescriptorError(
                f"{path}: no VLAD vocabulary; train one with `msn-frontend vocab train IMAGES... --output {path}`"
            )
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                centres = np.array(z["centres"], np.float32)
                mean = np.array(z["pca_mean"], np.float32) if "pca_mean" in z else None
                comps = np.array(z["pca_components"], np.float32) if "pca_components" in z else None
        except (OSError, KeyError, ValueError) as exc:
            raise DescriptorError(f"{path}: not a VLAD vocabulary ({exc})") from None
        if meta.get("format") != VOCAB_FORMAT or centres.ndim != 2 or centres.shape[1] != 128:
            raise DescriptorError(f"{path}: vocabulary format {meta.get('format')} / centres {centres.shape} unknown")
        return cls(centres, mean, comps, meta)


def kmeans(x: np.ndarray, k: int, seed: int = 0, iters: int = 25) -> np.ndarray:
    """(k, D) Lloyd centres with k-means++ seeding; deterministic for a seed (no OpenCV RNG state involved)."""
    if len(x) < k:
        raise DescriptorError(f"{len(x)} descriptors cannot make {k} clusters; give more or richer images")
    rng = np.random.default_rng(seed)
    x = np.asarray(x, np.float32)
    xx = (x * x).sum(1)
    centres = [x[rng.integers(len(x))]]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        c = x[rng.choice(len(x), p=d2 / d2.sum())]
        centres.append(c)
        d2 = np.minimum(d2, ((x - c) ** 2).sum(1))
    C = np.stack(centres)
    for _ in range(iters):
        assign = (xx[:, None] - 2 * x @ C.T + (C * C).sum(1)[None]).argmin(1)
        new = np.stack([x[assign == j].mean(0) if (assign == j).any() else C[j] for j in range(k)])
        if np.allclose(new, C, atol=1e-6):
            break
        C = new
    return C.astype(np.float32)


def vlad(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Raw normalised VLAD (K * D,): residual sums per nearest centre, intra-normalised, signed sqrt, L2.

    Intra-normalisation (Arandjelovic & Zisserman 2013) stops a few bursty clusters (repeated texture) from
    dominating; the power norm damps the rest.
    """
    if len(descriptors) == 0:
        raise DescriptorError("no local features to aggregate (blank or tiny image)")
    d = np.asarray(descriptors, np.float32)
    assign = ((d * d).sum(1)[:, None] - 2 * d @ centres.T + (centres * centres).sum(1)[None]).argmin(1)
    v = np.zeros_like(centres)
    np.add.at(v, assign, d - centres[assign])
    norms = np.linalg.norm(v, axis=1, keepdims=True)
    v = np.where(norms > 0, v / np.where(norms > 0, norms, 1.0), 0.0)
    v = np.sign(v) * np.sqrt(np.abs(v))
    return _unit(v.ravel())


@register_descriptor("vlad")
class VladExtractor(DescriptorExtractor):
    """VLAD over RootSIFT (weight-free, offline); ``vocabulary`` defaults to the shipped one."""

    def __init__(self, vocabulary: str | Path | VladVocabulary | None = None, max_features: int = 2000):
        self.vocabulary = (
            vocabulary
            if isinstance(vocabulary, VladVocabulary)
            else VladVocabulary.load(vocabulary or DEFAULT_VOCABULARY)
        )
        self.max_features = max_features

    @property
    def dim(self) -> int:
        return self.vocabulary.dim

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        _, desc = rootsift(_gray(rgb)[0], self.max_features)
        v = vlad(desc, self.vocabulary.centres)
        voc = self.vocabulary
        if voc.pca_components is not None and voc.pca_mean is not None:
            v = _unit(voc.pca_components @ (v - voc.pca_mean))
        return v


def train_vocabulary(
    images: Iterable[np.ndarray],
    k: int = 32,
    seed: int = 0,
    per_image: int = 1000,
    pca_dim: int = 0,
    meta: dict[str, Any] | None = None,
) -> VladVocabulary:
    """k-means vocabulary from RGB images (``per_image`` RootSIFT descriptors each); optional PCA to ``pca_dim``."""
    rng = np.random.default_rng(seed)
    grays = [_gray(im)[0] for im in images]
    per = []
    for g in grays:
        _, d = rootsift(g)
        if len(d) > per_image:
            d = d[rng.choice(len(d), per_image, replace=False)]
        per.append(d)
    all_desc = np.concatenate(per) if per else np.empty((0, 128), np.float32)
    centres = kmeans(all_desc, k, seed)
    mean = comps = None
    if pca_dim:
        vs = np.stack([vlad(d, centres) for d in per if len(d)])
        if pca_dim > min(vs.shape):
            raise DescriptorError(f"pca_dim {pca_dim} needs at least that many training images (have {len(vs)})")
        mean = vs.mean(0)
        _, _, vt = np.linalg.svd(vs - mean, full_matrices=False)
        comps = vt[:pca_dim]
    info = {"k": k, "seed": seed, "per_image": per_image, "descriptors": int(len(all_desc)), "images": len(grays)}
    return VladVocabulary(centres, mean, comps, {**info, **(meta or {})})


# -- SALAD / DINOv2 ---------------------------------------------------------------------------------------

SALAD_WEIGHTS_HELP = (
    "SALAD needs its DINOv2-B/14 + SALAD checkpoint on disk: `dino_salad.ckpt` (a few hundred MB) from "
    "https://github.com/serizba/salad/releases (v1.0.0). Download it yourself and pass --weights PATH "
    "(make_descriptor('salad', weights=PATH)); this program never downloads anything."
)


@dataclass(frozen=True)
class SaladConfig:
    """Network shape; the defaults are the released ``dino_salad.ckpt`` (DINOv2 ViT-B/14, 64 x 128 + 256)."""

    embed_dim: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    patch: int = 14
    pretrained_grid: int = 37
    """Patches per side of DINOv2's position embedding (518 px training size)."""
    num_clusters: int = 64
    cluster_dim: int = 128
    token_dim: int = 256
    image_size: int = 322
    """Square input side (multiple of ``patch``); SALAD is evaluated at 322 x 322."""

    @property
    def dim(self) -> int:
        return self.num_clusters * self.cluster_dim + self.token_dim


def _build_salad(cfg: SaladConfig):  # noqa: C901 - one network, kept together so its keys read like the checkpoint
    """DINOv2 (torch.hub-free re-implementation, state-dict keys as ``facebookresearch/dinov2``) + SALAD head.

    Keys match the released checkpoint: ``backbone.model.*`` and ``aggregator.*`` (``serizba/salad`` VPRModel).
    """
    import torch
    from torch import nn

    class Attention(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.qkv = nn.Linear(cfg.embed_dim, 3 * cfg.embed_dim)
            self.proj = nn.Linear(cfg.embed_dim, cfg.embed_dim)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            b, n, c = x.shape
            q, k, v = self.qkv(x).reshape(b, n, 3, cfg.heads, c // cfg.heads).permute(2, 0, 3, 1, 4)
            y = nn.functional.scaled_dot_product_attention(q, k, v)
            return self.proj(y.transpose(1, 2).reshape(b, n, c))

    class LayerScale(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.gamma = nn.Parameter(torch.ones(cfg.embed_dim))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x * self.gamma

    class Mlp(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            hidden = int(cfg.embed_dim * cfg.mlp_ratio)
            self.fc1 = nn.Linear(cfg.embed_dim, hidden)
            self.fc2 = nn.Linear(hidden, cfg.embed_dim)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.fc2(nn.functional.gelu(self.fc1(x)))

    class Block(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.norm1 = nn.LayerNorm(cfg.embed_dim, eps=1e-6)
            self.attn = Attention()
            self.ls1 = LayerScale()
            self.norm2 = nn.LayerNorm(cfg.embed_dim, eps=1e-6)
            self.mlp = Mlp()
            self.ls2 = LayerScale()

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            x = x + self.ls1(self.attn(self.norm1(x)))
            return x + self.ls2(self.mlp(self.norm2(x)))

    class PatchEmbed(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.proj = nn.Conv2d(3, cfg.embed_dim, cfg.patch, cfg.patch)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.proj(x).flatten(2).transpose(1, 2)

    class ViT(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.patch_embed = PatchEmbed()
            self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.embed_dim))
            self.pos_embed = nn.Parameter(torch.zeros(1, cfg.pretrained_grid**2 + 1, cfg.embed_dim))
            self.mask_token = nn.Parameter(torch.zeros(1, cfg.embed_dim))
            self.blocks = nn.ModuleList(Block() for _ in range(cfg.depth))
            self.norm = nn.LayerNorm(cfg.embed_dim, eps=1e-6)

        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            b, _, h, w = x.shape
            gh, gw = h // cfg.patch, w // cfg.patch
            tokens = self.patch_embed(x)
            g = cfg.pretrained_grid
            pos = self.pos_embed[:, 1:].reshape(1, g, g, -1).permute(0, 3, 1, 2)
            if (gh, gw) != (g, g):
                pos = nn.functional.interpolate(pos, size=(gh, gw), mode="bicubic", align_corners=False)
            pos = pos.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
            x = torch.cat([self.cls_token.expand(b, -1, -1) + self.pos_embed[:, :1], tokens + pos], dim=1)
            for blk in self.blocks:
                x = blk(x)
            x = self.norm(x)
            return x[:, 1:].transpose(1, 2).reshape(b, -1, gh, gw), x[:, 0]

    class Backbone(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = ViT()

    def log_optimal_transport(scores: torch.Tensor, alpha: torch.Tensor, iters: int) -> torch.Tensor:
        """SuperGlue's log-space Sinkhorn with a dustbin row, as SALAD uses it."""
        b, m, n = scores.shape
        one = scores.new_tensor(1.0)
        ms, ns = m * one, n * one
        couplings = torch.cat([scores, alpha.expand(b, 1, n)], 1)
        norm = -(ms + ns).log()
        log_mu = torch.cat([norm.expand(m), ((n - m) * one).log()[None] + norm])[None].expand(b, -1)
        log_nu = norm.expand(n)[None].expand(b, -1)
        u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
        for _ in range(iters):
            u = log_mu - torch.logsumexp(couplings + v.unsqueeze(1), dim=2)
            v = log_nu - torch.logsumexp(couplings + u.unsqueeze(2), dim=1)
        return couplings + u.unsqueeze(2) + v.unsqueeze(1) - norm

    class Salad(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            c = cfg.embed_dim
            self.token_features = nn.Sequential(nn.Linear(c, 512), nn.ReLU(), nn.Linear(512, cfg.token_dim))
            self.cluster_features = nn.Sequential(
                nn.Conv2d(c, 512, 1), nn.Identity(), nn.ReLU(), nn.Conv2d(512, cfg.cluster_dim, 1)
            )
            self.score = nn.Sequential(
                nn.Conv2d(c, 512, 1), nn.Identity(), nn.ReLU(), nn.Conv2d(512, cfg.num_clusters, 1)
            )
            self.dust_bin = nn.Parameter(torch.tensor(1.0))

        def forward(self, f: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            feats = self.cluster_features(f).flatten(2)  # (B, l, N)
            p = torch.exp(log_optimal_transport(self.score(f).flatten(2), self.dust_bin, 3))[:, :-1]  # (B, m, N)
            agg = torch.einsum("bln,bmn->blm", feats, p)
            out = torch.cat(
                [
                    nn.functional.normalize(self.token_features(t), dim=-1),
                    nn.functional.normalize(agg, dim=1).flatten(1),
                ],
                dim=-1,
            )
            return nn.functional.normalize(out, dim=-1)

    class Model(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.backbone = Backbone()
            self.aggregator = Salad()

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.aggregator(*self.backbone.model(x))

    return Model()


@register_descriptor("salad")
class SaladExtractor(DescriptorExtractor):
    """DINOv2 + SALAD (Izquierdo & Civera, CVPR 2024) from a local checkpoint; CPU by default.

    ``weights``: the released ``dino_salad.ckpt`` (a state dict with ``backbone.model.*`` and ``aggregator.*``), or
    one saved from :func:`_build_salad` with another :class:`SaladConfig`. The backbone is rebuilt here rather than
    through torch.hub, so outputs are close to, not bit-identical with, the reference implementation (position
    embeddings are resized with bicubic interpolation, as DINOv2 does).
    """

    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, weights: str | Path | None = None, config: SaladConfig | None = None, device: str = "cpu"):
        if weights is None:
            raise DescriptorError(f"no SALAD weights given. {SALAD_WEIGHTS_HELP}")
        path = Path(weights)
        if not path.is_file():
            raise DescriptorError(f"SALAD weights {path} not found. {SALAD_WEIGHTS_HELP}")
        import torch

        self.config = config or SaladConfig()
        if self.config.image_size % self.config.patch:
            raise DescriptorError(f"image_size {self.config.image_size} is not a multiple of {self.config.patch}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - pickle, zip and torch errors alike mean "not a checkpoint"
            raise DescriptorError(f"{path}: cannot load as a torch checkpoint ({exc}). {SALAD_WEIGHTS_HELP}") from None
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]  # a Lightning checkpoint
        if not isinstance(state, dict):
            raise DescriptorError(f"{path}: holds a {type(state).__name__}, not a state dict. {SALAD_WEIGHTS_HELP}")
        self.model = _build_salad(self.config)
        # Training-only modules of the VPR model (loss, miner) may add keys; only the two networks must match.
        state = {k: v for k, v in state.items() if k.startswith(("backbone.", "aggregator."))}
        result = self.model.load_state_dict(state, strict=False)
        if result.missing_keys or result.unexpected_keys:
            raise DescriptorError(
                f"{path}: does not fit the SALAD network ({len(result.missing_keys)} missing keys, e.g. "
                f"{result.missing_keys[:3]}; {len(result.unexpected_keys)} unexpected, e.g. "
                f"{result.unexpected_keys[:3]}). {SALAD_WEIGHTS_HELP}"
            )
        self.device = torch.device(device)
        self.model.eval().to(self.device)

    @property
    def dim(self) -> int:
        return self.config.dim

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        import torch

        s = self.config.image_size
        img = cv2.resize(rgb, (s, s), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        img = (img - np.float32(self.MEAN)) / np.float32(self.STD)
        x = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None].to(self.device)
        with torch.inference_mode():
            out = self.model(x)[0].cpu().numpy()
        return _unit(out.astype(np.float32))


# -- local features --------------------------------------------------------------------------------------


class LocalFeatureKind(enum.StrEnum):
    ROOTSIFT = "rootsift"
    """Float descriptors (unit rows), matched by L2; robust to scale and viewpoint, the default."""
    ORB = "orb"
    """uint8 binary descriptors, matched by Hamming; faster, weaker across viewpoint changes."""


@dataclass(frozen=True)
class LocalFeatureConfig:
    kind: LocalFeatureKind = LocalFeatureKind.ROOTSIFT
    max_features: int = 500
    wire_dtype: str = "float16"
    """Float descriptors travel as float16 (half the bytes; the backend re-normalises in float32)."""


@dataclass(frozen=True, eq=False)
class LocalFeatureSet:
    """Local features of one frame, in the image the backend's intrinsics describe (undistorted pixels)."""

    keypoints: np.ndarray
    """(N, 2) float32 pixels, distortion removed when the frame had any."""
    descriptors: np.ndarray
    """(N, D) float32 unit rows, or uint8."""
    points_cam: np.ndarray
    """(N, 3) float32 camera-frame points; zeros where ``has_depth`` is False."""
    has_depth: np.ndarray
    """(N,) bool."""

    def __len__(self) -> int:
        return len(self.keypoints)

    def to_msg(self, wire_dtype: str = "float16") -> LocalFeatures:
        desc = self.descriptors if self.descriptors.dtype == np.uint8 else self.descriptors.astype(wire_dtype)
        return LocalFeatures(
            keypoints=Array.from_numpy(self.keypoints.astype(np.float32)),
            descriptors=Array.from_numpy(desc),
            points_cam=Array.from_numpy(self.points_cam.astype(np.float32)),
            has_depth=Array.from_numpy(self.has_depth.astype(np.uint8)),
        )


def _undistort(uv: np.ndarray, k: Intrinsics, distortion: np.ndarray | None) -> np.ndarray:
    if distortion is None or len(uv) == 0:
        return uv
    K = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]])
    return cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), K, distortion, P=K).reshape(-1, 2)


def extract_local_features(frame: Frame, config: LocalFeatureConfig | None = None) -> LocalFeatureSet:
    """Keypoints + descriptors of ``frame.rgb``, with camera-frame points from ``frame.depth_m`` where valid.

    Depth is sampled at the nearest pixel of the detected (distorted) keypoint, the pixel it was registered to;
    the point is then back-projected through the undistorted keypoint so it agrees with pinhole intrinsics.
    """
    cfg = config or LocalFeatureConfig()
    gray = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
    if cfg.kind is LocalFeatureKind.ROOTSIFT:
        uv, desc = rootsift(gray, cfg.max_features)
    else:
        kps, d = cv2.ORB_create(nfeatures=cfg.max_features).detectAndCompute(gray, None)
        uv = np.array([kp.pt for kp in kps], np.float32).reshape(-1, 2)
        desc = d if d is not None else np.empty((0, 32), np.uint8)
    n = len(uv)
    has_depth = np.zeros(n, bool)
    points = np.zeros((n, 3), np.float32)
    und = _undistort(uv, frame.intrinsics, frame.distortion).astype(np.float32)
    if frame.depth_m is not None and n:
        h, w = frame.depth_m.shape
        u = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
        v = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
        z = frame.depth_m[v, u]
        has_depth = np.isfinite(z) & (z > 0)
        points[has_depth] = backproject(frame.intrinsics, und[has_depth], z[has_depth]).astype(np.float32)
    return LocalFeatureSet(und, desc, points, has_depth)


def describe_keyframe(
    keyframe: Keyframe,
    frame: Frame,
    descriptor: DescriptorExtractor | None = None,
    features: LocalFeatureConfig | None = LocalFeatureConfig(),  # noqa: B008 - frozen, shared safely
) -> Keyframe:
    """``keyframe`` with ``descriptor`` / ``descriptor_name`` and ``features`` filled from ``frame``.

    A frame with nothing to describe (blank image) keeps ``descriptor=None``: the backend then skips place
    recognition for it instead of rejecting the keyframe.
    """
    changes: dict[str, Any] = {}
    if descriptor is not None:
        try:
            changes["descriptor"] = Array.from_numpy(descriptor(frame.rgb))
            changes["descriptor_name"] = descriptor.name
        except DescriptorError:
            pass
    if features is not None:
        fs = extract_local_features(frame, features)
        if len(fs):
            changes["features"] = fs.to_msg(features.wire_dtype)
            if keyframe.intrinsics is None:
                changes["intrinsics"] = frame.intrinsics
    return msgspec.structs.replace(keyframe, **changes)


__all__ = [
    "DEFAULT_VOCABULARY",
    "DESCRIPTORS",
    "DescriptorError",
    "DescriptorExtractor",
    "LocalFeatureConfig",
    "LocalFeatureKind",
    "LocalFeatureSet",
    "SaladConfig",
    "SaladExtractor",
    "VladExtractor",
    "VladVocabulary",
    "describe_keyframe",
    "extract_local_features",
    "kmeans",
    "make_descriptor",
    "register_descriptor",
    "rootsift",
    "train_vocabulary",
    "vlad",
]
