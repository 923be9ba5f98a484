"""HDM's networks (Xie et al., CVPR 2024), sized for a CPU: an image encoder, PC^2-style projection
conditioning, a PVCNN2-style point denoiser and the two-branch stage-2 model with geometric
cross-attention.

Frames. A *view* is a square crop with intrinsics ``K`` (crop pixels) and a normalised frame given by
``centre`` (B, 3) and ``radius`` (B,): network coordinates ``x`` map to the camera as
``p = centre + x * 2 * radius / SCALE`` (HDM's x7 scaling, so a cloud of radius ``radius`` spans about
+-3.5 units). Projection is scale-invariant, so the camera may be metric or the "unit-depth" frame of
:mod:`intertrack.recon.hdm_data`.

Per-point conditioning (recomputed at each denoising step from the image features, which are computed
once per image): xyz (3), image feature (``feat_dim``), RGB (3) and an ownership flag (1), all zero
unless the point owns a pixel of a hard z-buffer (HDM's visibility-aware projection), plus the human and
object masks and their distance transforms (4) at the point's pixel (sampled for every point; outside the
crop masks read 0 and distance transforms 1).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from intertrack.models.pvcnn import PVConv
from intertrack.ops.pointnet2 import farthest_point_sample, gather, group_knn, three_nn_interpolate
from intertrack.ops.splat import owned_points, zbuffer_owners

__all__ = [
    "SCALE",
    "GeoCrossAttention",
    "HDMNetConfig",
    "HDMStage1",
    "HDMStage2",
    "ImageEncoder",
    "PointDenoiser",
    "View",
    "project_conditioning",
]  # fmt: skip

SCALE = 7.0  # HDM's scale_factor: network units per (2 x radius)


@dataclass(frozen=True)
class HDMNetConfig:
    image_size: int = 112
    """side of the square input crops (pixels)."""
    feat_dim: int = 32
    """channels of the pixel-aligned image features."""
    width: int = 32
    """channels at full resolution; levels 1-3 have 2x, 4x, 8x."""
    time_dim: int = 64
    """sinusoidal timestep embedding size."""
    centres: tuple[int, int, int] = (512, 128, 32)
    """set-abstraction centres per level (fixed, whatever the number of input points)."""
    k: int = 16
    """neighbours per group."""
    radii: tuple[float, float, float] = (1.0, 2.0, 4.0)
    """group radius cap per level (network units)."""
    resolutions: tuple[int, int, int] = (12, 8, 4)
    """voxel grid of the PVConvs at levels 0, 1, 2."""
    group_points: int = 2048
    """the first set abstraction groups from at most this many points (a random subset when a cloud is
    larger), so neighbourhoods look the same when sampling more points than were trained on."""
    cross_dim: int = 32
    """stage 2: channels of each cross-attention output."""
    seg_width: int = 32
    """stage 1: width of the (non-diffused) human/object segmentation network."""
    train_points: int = 2048
    """points per cloud during training (sets the z-buffer resolution for larger clouds)."""
    image_encoder: str = "unet"
    """``unet`` (:class:`ImageEncoder`, trained from scratch) or ``dinov2`` (:class:`DinoFeatureEncoder`:
    a frozen DINOv2 from ``dinov2_path`` with a trained head; needs ``pip install 'intertrack[dinov2]'``)."""
    dinov2_path: str | None = None
    """folder of a Hugging Face DINOv2 checkpoint for ``image_encoder="dinov2"`` (never downloaded)."""
    dinov2_size: int = 224
    """side the crop is resized to for DINOv2 (a multiple of its patch size; HDM's ViT sees 224)."""

    @property
    def cond_dim(self) -> int:
        return 3 + self.feat_dim + 3 + 1 + 4

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> HDMNetConfig:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in cls.__dataclass_fields__})


@dataclass
class View:
    """One crop of a frame as the networks see it (batched)."""

    image: Float[Tensor, "B 3 S S"]
    """RGB in [-1, 1], zero outside the union of the two masks."""
    masks: Float[Tensor, "B 2 S S"]
    """human, object masks in {0, 1}."""
    dist: Float[Tensor, "B 2 S S"]
    """distance transforms of the two masks, fraction of half the crop, clipped to [0, 1]."""
    K: Float[Tensor, "B 3 3"]
    centre: Float[Tensor, "B 3"]
    radius: Float[Tensor, " B"]

    def to_camera(self, x: Tensor) -> Tensor:
        return self.centre[:, None] + x * (2 * self.radius / SCALE)[:, None, None]

    def from_camera(self, p: Tensor) -> Tensor:
        return (p - self.centre[:, None]) / (2 * self.radius / SCALE)[:, None, None]

    def index(self, idx) -> View:
        return View(*(getattr(self, k)[idx] for k in ("image", "masks", "dist", "K", "centre", "radius")))

    def to(self, device) -> View:
        return View(*(getattr(self, k).to(device) for k in ("image", "masks", "dist", "K", "centre", "radius")))

    def jitter_colour(self, gain: Tensor, bias: Tensor) -> View:
        """The view with its foreground's colours scaled by ``gain`` (B, 3) and offset by ``bias``
        (B,) in [0, 2] units (training's colour augmentation); the removed background stays 0."""
        fg = (self.masks.amax(1, keepdim=True) > 0).to(self.image.dtype)
        g, b = gain.to(self.image)[..., None, None], bias.to(self.image)[:, None, None, None]
        return dataclasses.replace(self, image=(((self.image + 1) * g - 1 + b).clamp(-1, 1)) * fg)


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c), c)


def _conv_block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1), _norm(c_out), nn.SiLU(),
                         nn.Conv2d(c_out, c_out, 3, 1, 1), _norm(c_out), nn.SiLU())  # fmt: skip


class ImageEncoder(nn.Module):
    """A small U-Net trained from scratch: masked RGB + the two masks (5 channels, S x S) -> a
    ``feat_dim`` feature map at S/2 and a global vector (the coarsest level, pooled)."""

    def __init__(self, feat_dim: int = 32, widths: tuple[int, ...] = (32, 64, 96, 128)):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(5, widths[0], 4, 2, 1), _norm(widths[0]), nn.SiLU())
        self.down = nn.ModuleList([_conv_block(widths[0], widths[0])] +
                                  [_conv_block(a, b, 2) for a, b in itertools.pairwise(widths)])  # fmt: skip
        self.lateral = nn.ModuleList(nn.Conv2d(w, feat_dim, 1) for w in widths)
        self.out = nn.Sequential(nn.Conv2d(feat_dim, feat_dim, 3, 1, 1), _norm(feat_dim), nn.SiLU(),
                                 nn.Conv2d(feat_dim, feat_dim, 1))  # fmt: skip
        self.global_dim = widths[-1]

    def forward(self, image: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
        x = self.stem(torch.cat([image, masks * 2 - 1], 1))
        levels = []
        for d in self.down:
            x = d(x)
            levels.append(x)
        y = self.lateral[-1](levels[-1])
        for lat, lev in zip(reversed(self.lateral[:-1]), reversed(levels[:-1]), strict=True):
            y = F.interpolate(y, size=lev.shape[-2:], mode="bilinear", align_corners=False) + lat(lev)
        return self.out(y), levels[-1].mean((-2, -1))


def _grid(uv: Tensor, size: int) -> Tensor:
    """Crop pixel coordinates (pixel centres at integers) -> grid_sample coordinates (align_corners=False)."""
    return ((uv + 0.5) / size * 2 - 1)[:, :, None]


def project_conditioning(
    points: Float[Tensor, "B N 3"],
    view: View,
    fmap: Float[Tensor, "B C h w"],
    *,
    others: Float[Tensor, "B M 3"] | None = None,
    zbuffer_size: int | None = None,
) -> Float[Tensor, "B D N"]:
    """Per-point conditioning of camera-frame ``points`` (see the module docstring) without the xyz
    channels: feature (C), RGB (3), owned (1), masks (2), distance transforms (2). ``others`` are
    points of the other part that take part in the z-buffer (they can hide ``points``) but get nothing."""
    b, n, _ = points.shape
    s = view.image.shape[-1]
    z = points[..., 2].clamp_min(1e-6)
    uvw = points @ view.K.transpose(1, 2)
    uv = uvw[..., :2] / z[..., None]
    zs = int(zbuffer_size or s)
    a = zs / s
    A = torch.tensor([[a, 0, 0.5 * a - 0.5], [0, a, 0.5 * a - 0.5], [0, 0, 1]], dtype=points.dtype, device=points.device)
    allp = points if others is None else torch.cat([points, others], 1)
    owners = zbuffer_owners(allp.detach(), A @ view.K, (zs, zs), radius_px=1.0)
    owned = owned_points(owners, n).to(points.dtype)[:, None]  # (B, 1, N)
    g = _grid(uv, s)
    inside = ((g[:, :, 0].abs() <= 1).all(-1) & (points[..., 2] > 1e-6)).reshape(b, 1, n).to(points.dtype)
    feat = F.grid_sample(fmap, g, mode="bilinear", padding_mode="zeros", align_corners=False)[..., 0]
    rgb = F.grid_sample(view.image, g, mode="bilinear", padding_mode="zeros", align_corners=False)[..., 0]
    masks = F.grid_sample(view.masks, g, mode="bilinear", padding_mode="zeros", align_corners=False)[..., 0]
    dist = F.grid_sample(view.dist, g, mode="bilinear", padding_mode="border", align_corners=False)[..., 0]
    own = owned * inside
    return torch.cat([feat * own, rgb * own, own, masks * inside, dist * inside + (1 - inside)], 1)


def timestep_embedding(t: Tensor, dim: int) -> Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([a.sin(), a.cos()], -1)


def positional_encoding(x: Tensor, freqs: int = 10) -> Tensor:
    """NeRF encoding: x, sin/cos(2^k pi x) for k < freqs -> (..., 3 + 6 freqs)."""
    k = (2.0 ** torch.arange(freqs, dtype=x.dtype, device=x.device)) * math.pi
    a = x[..., None] * k
    return torch.cat([x, a.sin().flatten(-2), a.cos().flatten(-2)], -1)


class GeoCrossAttention(nn.Module):
    """HDM's stage-2 cross-attention: geometry only. Queries are positional encodings of a branch's
    level points, keys and values those of the other part's points (+ the other part's one-hot id),
    all in the shared human+object frame. Output (B, out_dim, M) is concatenated to the features.
    Invariant to the order of the other set, equivariant to the order of the own set."""

    def __init__(self, out_dim: int = 32, dim: int = 64, freqs: int = 10):
        super().__init__()
        pe = 3 + 6 * freqs
        self.freqs = freqs
        self.q, self.k = nn.Linear(pe, dim), nn.Linear(pe, dim)
        self.v = nn.Linear(pe + 2, out_dim)
        self.scale = dim**-0.5

    def forward(self, own: Tensor, other: Tensor, other_id: int) -> Tensor:
        po, pk = positional_encoding(own, self.freqs), positional_encoding(other, self.freqs)
        onehot = torch.zeros(*pk.shape[:-1], 2, dtype=pk.dtype, device=pk.device)
        onehot[..., other_id] = 1
        att = torch.softmax(self.q(po) @ self.k(pk).transpose(1, 2) * self.scale, -1)
        return (att @ self.v(torch.cat([pk, onehot], -1))).transpose(1, 2)


def _mlp(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(c_in, c_out, 1), _norm(c_out), nn.SiLU())


class PointDenoiser(nn.Module):
    """PVCNN2-style U-Net on points: a PVConv at full resolution, three set abstractions (FPS +
    kNN grouping + shared MLP + max; PVConvs at levels 1 and 2, global self-attention at level 3), three
    feature propagations back (3-NN interpolation + skip + MLP, PVConvs at levels 1 and 0) and a head.
    The timestep embedding is added at every level. With ``cross`` the levels 1-3 and the decoder
    levels 2 and 1 also take a :class:`GeoCrossAttention` output."""

    def __init__(self, cfg: HDMNetConfig, in_ch: int, out_ch: int, *, width: int | None = None, cross: bool = False):
        super().__init__()
        w = width or cfg.width
        self.cfg, self.cross = cfg, cross
        ws = (w, 2 * w, 4 * w, 8 * w)
        cx = cfg.cross_dim if cross else 0
        self.t_mlp = nn.Sequential(nn.Linear(cfg.time_dim, cfg.time_dim), nn.LeakyReLU(0.1), nn.Linear(cfg.time_dim, cfg.time_dim))
        self.t_proj = nn.ModuleList(nn.Linear(cfg.time_dim, c) for c in ws)
        self.inp = _mlp(in_ch, w)
        self.pv0 = PVConv(w, w, cfg.resolutions[0])
        self.sa = nn.ModuleList(_mlp(ws[i] + cx * (i > 0) + 3, ws[i + 1]) for i in range(3))
        self.sa_pv = nn.ModuleList(PVConv(ws[i + 1], ws[i + 1], cfg.resolutions[i + 1]) for i in range(2))
        self.attn = nn.MultiheadAttention(ws[3] + cx, 4, batch_first=True)
        c3 = ws[3] + cx
        self.fp = nn.ModuleList([_mlp(c3 + ws[2] + cx, ws[2]), _mlp(ws[2] + cx + ws[1] + cx, ws[1]), _mlp(ws[1] + cx + ws[0], ws[0])])
        self.fp_pv = nn.ModuleList([PVConv(ws[1], ws[1], cfg.resolutions[1]), PVConv(ws[0], ws[0], cfg.resolutions[0])])
        if cross:
            self.xattn = nn.ModuleList(GeoCrossAttention(cx) for _ in range(5))
        self.head = nn.Sequential(_mlp(w, w), nn.Conv1d(w, out_ch, 1))
        nn.init.normal_(self.head[-1].weight, std=1e-4)
        nn.init.zeros_(self.head[-1].bias)

    def forward(
        self,
        x: Float[Tensor, "B N 3"],
        cond: Float[Tensor, "B D N"],
        t: Tensor,
        *,
        other: Tensor | None = None,
        to_shared: tuple[Tensor, Tensor] | None = None,
        other_id: int = 1,
        generator: torch.Generator | None = None,
    ) -> Float[Tensor, "B O N"]:
        """``x`` network coordinates, ``cond`` per-point conditioning (without xyz), ``t`` (B,) steps.
        Stage 2: ``other`` (B, M, 3) the other part's points in the shared frame, ``to_shared`` =
        (a (B,), b (B, 3)) mapping own coordinates to it (``a x + b``)."""
        b, n, _ = x.shape
        cfg = self.cfg
        te = self.t_mlp(timestep_embedding(t, cfg.time_dim))
        tb = [p(te)[..., None] for p in self.t_proj]
        # voxel grids see each cloud re-normalised into [-1, 1]^3 (as PVCNN2 does)
        mu = x.mean(1, keepdim=True)
        span = (x - mu).norm(dim=-1).amax(1).clamp_min(1e-6)[:, None, None]

        def vox(p):
            return (p - mu) / span

        def xatt(i, p):
            if not self.cross:
                return None
            a, c = to_shared
            return self.xattn[i](a[:, None, None] * p + c[:, None], other, other_id)

        f0 = self.inp(torch.cat([x.transpose(1, 2), cond], 1)) + tb[0]
        f0 = self.pv0(f0, vox(x))
        # level-1 candidates: a random subset when the cloud is larger than group_points
        if n > cfg.group_points:
            sub = torch.randperm(n, generator=generator)[: cfg.group_points]
            x_c, f_c = x[:, sub], f0[:, :, sub]
        else:
            x_c, f_c = x, f0
        xyz, feats = [x], [f0]
        for i in range(3):
            m = min(cfg.centres[i], x_c.shape[1])
            ci = farthest_point_sample(x_c.detach(), m)
            centres = torch.gather(x_c, 1, ci[..., None].expand(-1, -1, 3))
            gi = group_knn(centres.detach(), x_c.detach(), cfg.k, radius=cfg.radii[i])
            rel = gather(x_c.transpose(1, 2), gi) - centres.transpose(1, 2)[..., None]  # (B, 3, M, K)
            grouped = torch.cat([gather(f_c, gi), rel], 1)
            g = self.sa[i](grouped.flatten(2)).reshape(b, -1, m, gi.shape[-1]).amax(-1) + tb[i + 1]
            if i < 2:
                g = self.sa_pv[i](g, vox(centres))
            e = xatt(i, centres)
            if e is not None:
                g = torch.cat([g, e], 1)
            if i == 2:
                h = g.transpose(1, 2)
                g = g + self.attn(h, h, h, need_weights=False)[0].transpose(1, 2)
            x_c, f_c = centres, g
            xyz.append(centres)
            feats.append(g)
        # decoder
        f = feats[3]
        for j, lvl in enumerate((2, 1, 0)):
            up = three_nn_interpolate(xyz[lvl], xyz[lvl + 1], f)
            f = self.fp[j](torch.cat([up, feats[lvl]], 1)) + tb[lvl]
            if lvl < 2:
                f = self.fp_pv[j - 1](f, vox(xyz[lvl]))
            if lvl > 0:
                e = xatt(3 + j, xyz[lvl])
                if e is not None:
                    f = torch.cat([f, e], 1)
        return self.head(f)


class PointSegmenter(nn.Module):
    """Human/object labels of clean points: a point MLP on the conditioning with one PVConv for
    context (HDM uses a one-block point transformer over PVCNN; the label is mostly the mask at the
    point's pixel, so a light network suffices). Output logits (B, 1, N)."""

    def __init__(self, cfg: HDMNetConfig, in_ch: int, width: int):
        super().__init__()
        self.inp = _mlp(in_ch, width)
        self.pv = PVConv(width, width, cfg.resolutions[0])
        self.head = nn.Sequential(_mlp(2 * width, width), nn.Conv1d(width, 1, 1))

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        mu = x.mean(1, keepdim=True)
        span = (x - mu).norm(dim=-1).amax(1).clamp_min(1e-6)[:, None, None]
        f = self.inp(torch.cat([x.transpose(1, 2), cond], 1))
        return self.head(torch.cat([f, self.pv(f, (x - mu) / span)], 1))


class DinoFeatureEncoder(nn.Module):
    """The pretrained option of :class:`ImageEncoder` (as HDM conditions on a frozen ViT's patch
    features): the masked crop, resized to ``size`` and ImageNet-normalised, through a frozen DINOv2
    (:class:`~intertrack.models.dinov2.FrozenDinoV2`) -> its patch grid, projected to ``feat_dim``
    together with the two masks at that grid, upsampled to S/2 and refined (trained); the global
    vector is the mean patch token. Same outputs as :class:`ImageEncoder`."""

    def __init__(self, feat_dim: int, path: str | None, size: int = 224):
        super().__init__()
        from intertrack.models.dinov2 import IMAGENET_MEAN, IMAGENET_STD, FrozenDinoV2

        self.backbone = FrozenDinoV2(path)
        if size % self.backbone.patch_size:
            raise ValueError(f"dinov2_size {size} must be a multiple of the patch size {self.backbone.patch_size}")
        self.size = size
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        c = self.backbone.hidden_size
        self.proj = nn.Sequential(nn.Conv2d(c + 2, feat_dim * 2, 1), _norm(feat_dim * 2), nn.SiLU())
        self.out = nn.Sequential(nn.Conv2d(feat_dim * 2, feat_dim, 3, 1, 1), _norm(feat_dim), nn.SiLU(),
                                 nn.Conv2d(feat_dim, feat_dim, 1))  # fmt: skip
        self.global_dim = c

    def forward(self, image: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
        s = image.shape[-1]
        x = F.interpolate((image + 1) / 2, size=(self.size, self.size), mode="bilinear", align_corners=False)
        grid = self.backbone((x - self.mean) / self.std)  # (B, C, g, g)
        m = F.interpolate(masks, size=grid.shape[-2:], mode="area") * 2 - 1
        y = F.interpolate(self.proj(torch.cat([grid, m], 1)), size=(s // 2, s // 2), mode="bilinear", align_corners=False)
        return self.out(y), grid.mean((-2, -1))


def make_image_encoder(cfg: HDMNetConfig) -> nn.Module:
    """The image encoder ``cfg.image_encoder`` names."""
    if cfg.image_encoder == "unet":
        return ImageEncoder(cfg.feat_dim)
    if cfg.image_encoder == "dinov2":
        return DinoFeatureEncoder(cfg.feat_dim, cfg.dinov2_path, cfg.dinov2_size)
    raise ValueError(f"image_encoder must be 'unet' or 'dinov2', got {cfg.image_encoder!r}")


class HDMStage1(nn.Module):
    """Stage 1: one cloud of human + object points. ``denoiser`` predicts eps; ``segmenter`` (not
    diffused) labels clean points human (1) / object (0); ``scale_head`` regresses the log of the
    crop's metric half-size at the interaction's depth (see :mod:`intertrack.recon.hdm_data`)."""

    def __init__(self, cfg: HDMNetConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = make_image_encoder(cfg)
        self.denoiser = PointDenoiser(cfg, cfg.cond_dim, 3)
        self.segmenter = PointSegmenter(cfg, cfg.cond_dim, cfg.seg_width)
        self.scale_head = nn.Sequential(nn.Linear(self.encoder.global_dim, 64), nn.SiLU(), nn.Linear(64, 1))

    def encode(self, view: View) -> tuple[Tensor, Tensor]:
        return self.encoder(view.image, view.masks)

    def condition(self, x: Tensor, view: View, fmap: Tensor) -> Tensor:
        zs = _zbuffer_size(self.cfg, x.shape[1])
        return project_conditioning(view.to_camera(x), view, fmap, zbuffer_size=zs)

    def eps(self, x: Tensor, t: Tensor, view: View, fmap: Tensor, generator=None) -> Tensor:
        return self.denoiser(x, self.condition(x, view, fmap), t, generator=generator).transpose(1, 2)

    def segment(self, x: Tensor, view: View, fmap: Tensor) -> Tensor:
        """Logits (B, N): > 0 means human."""
        return self.segmenter(x, self.condition(x, view, fmap))[:, 0]

    def forward(self, view: View, xt: Tensor, t: Tensor, x_seg: Tensor, generator=None) -> tuple[Tensor, Tensor, Tensor]:
        """The training pass (one call, so that data-parallel training averages its gradients): eps
        of the noised cloud ``xt`` at steps ``t``, segmentation logits of ``x_seg`` and the log scale."""
        fmap, glob = self.encode(view)
        return self.eps(xt, t, view, fmap, generator=generator), self.segment(x_seg, view, fmap), self.scale_head(glob)[:, 0]


def _zbuffer_size(cfg: HDMNetConfig, n: int) -> int:
    """A z-buffer whose pixels per point match training (denser clouds get a finer buffer)."""
    return max(cfg.image_size, round(cfg.image_size * math.sqrt(n / cfg.train_points)))


class HDMStage2(nn.Module):
    """Stage 2: two branches (human 0, object 1), each with its own image encoder (its own crop) and
    denoiser, exchanging geometry through :class:`GeoCrossAttention`. Each branch works in its part's
    own normalised frame; the z-buffer of each branch includes the other part's points."""

    def __init__(self, cfg: HDMNetConfig):
        super().__init__()
        self.cfg = cfg
        self.encoders = nn.ModuleList(make_image_encoder(cfg) for _ in range(2))
        self.denoisers = nn.ModuleList(PointDenoiser(cfg, cfg.cond_dim, 3, cross=True) for _ in range(2))

    def encode(self, views: tuple[View, View]) -> list[Tensor]:
        return [enc(v.image, v.masks)[0] for enc, v in zip(self.encoders, views, strict=True)]

    def eps(self, xs: tuple[Tensor, Tensor], t: Tensor, views: tuple[View, View], fmaps: list[Tensor],
            shared: View, generator=None) -> tuple[Tensor, Tensor]:  # fmt: skip
        """eps of both parts. ``shared`` gives the human+object frame of the cross-attention (its
        centre and radius; coordinates there are ``(p - centre) / (2 radius)``)."""
        cams = [v.to_camera(x) for v, x in zip(views, xs, strict=True)]
        sh_r = 2 * shared.radius
        out = []
        for i in range(2):
            j = 1 - i
            v, x = views[i], xs[i]
            zs = _zbuffer_size(self.cfg, x.shape[1] + xs[j].shape[1])
            cond = project_conditioning(cams[i], v, fmaps[i], others=cams[j], zbuffer_size=zs)
            other = (cams[j] - shared.centre[:, None]) / sh_r[:, None, None]
            if other.shape[1] > 512:
                other = other[:, torch.randperm(other.shape[1], generator=generator)[:512]]
            a = (2 * v.radius / SCALE) / sh_r
            c = (v.centre - shared.centre) / sh_r[:, None]
            out.append(self.denoisers[i](x, cond, t, other=other, to_shared=(a, c), other_id=j,
                                         generator=generator).transpose(1, 2))  # fmt: skip
        return out[0], out[1]

    def forward(self, xs: tuple[Tensor, Tensor], t: Tensor, views: tuple[View, View], shared: View,
                generator=None) -> tuple[Tensor, Tensor]:  # fmt: skip
        """The training pass (one call, so that data-parallel training averages its gradients): eps
        of both noised parts ``xs`` at steps ``t``."""
        return self.eps(xs, t, views, self.encode(views), shared, generator=generator)
