"""The depth-map network: from HDM's union crop (RGB with the background removed, the human and object
masks, their distance transforms, the crop's rays), a convolutional encoder-decoder predicts per
pixel and per part (human, object) the depth where the pixel's ray enters the part (front) and where
it leaves it (back), the part's amodal silhouette (where the part is, seen or hidden), and one
depth per crop (the scale head).

Depths are relative: ``z / d - 1`` with ``d`` the crop's reference depth (the mean depth of the two
parts' surfaces, as HDM's unit-depth frame; :mod:`intertrack.recon.hdm_data`), so the maps do not
depend on how far the interaction is. The scale head regresses ``log(d * radius)`` (``radius``: half
the crop's width at ``z = 1``), the metric half-size of the crop, which people's typical sizes make
learnable from the image; with a known depth it is not used. ``back >= front`` by construction
(``back = front + softplus``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from intertrack.models.hdm import View

__all__ = ["DEPTH_SCALE", "DepthMapNet", "DepthMapNetConfig", "DepthMapOutput", "crop_rays", "unet_forward", "unet_modules"]

DEPTH_SCALE = 0.1
"""network output units of relative depth (one unit = 10% of the reference depth)."""


@dataclass(frozen=True)
class DepthMapNetConfig:
    image_size: int = 112
    width: int = 32
    """channels of the first level (doubled per level, capped at 8 x width)."""
    levels: int = 4
    """resolution levels below the stride-2 stem (112 -> 56 -> 28 -> 14 -> 7 px with 4)."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DepthMapNetConfig:
        return cls(**{k: type(getattr(cls, k))(v) for k, v in d.items() if k in cls.__dataclass_fields__})


@dataclass
class DepthMapOutput:
    """``front``, ``back`` (B, 2, S, S) relative depths ``z / d - 1`` of the human (0) and object (1);
    ``amodal`` (B, 2, S, S) logits of each part's amodal silhouette; ``log_scale`` (B,)."""

    front: torch.Tensor
    back: torch.Tensor
    amodal: torch.Tensor
    log_scale: torch.Tensor


def crop_rays(K: torch.Tensor, size: int) -> torch.Tensor:
    """(B, 2, S, S): ``x / z`` and ``y / z`` of every pixel centre's ray under crop intrinsics (B, 3, 3)."""
    ar = torch.arange(size, dtype=K.dtype, device=K.device)
    u = (ar[None, None, :] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    v = (ar[None, :, None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    return torch.stack([u.expand(-1, size, size), v.expand(-1, size, size)], 1)


def _block(cin: int, cout: int) -> nn.Sequential:
    g = min(8, cout // 4)
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(g, cout), nn.SiLU(),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(g, cout), nn.SiLU())  # fmt: skip


def unet_modules(in_channels: int, width: int, levels: int) -> tuple[nn.Conv2d, nn.ModuleList, nn.ModuleList]:
    """The stride-2 stem, the encoder's and the decoder's blocks of the project's U-Nets: ``levels``
    resolutions below the stem, ``width`` channels at the first, doubled per level (at most 8 x
    ``width``); the network works at half its input's resolution (:func:`unet_forward`)."""
    ch = [min(width * (1 << i), 8 * width) for i in range(levels)]
    stem = nn.Conv2d(in_channels, ch[0], 4, stride=2, padding=1)
    enc = nn.ModuleList([_block(ch[0], ch[0])] + [_block(ch[i], ch[i + 1]) for i in range(levels - 1)])
    dec = nn.ModuleList([_block(ch[i + 1] + ch[i], ch[i]) for i in reversed(range(levels - 1))])
    return stem, enc, dec


def unet_forward(stem: nn.Module, enc: nn.ModuleList, dec: nn.ModuleList, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The U-Net of :func:`unet_modules` on ``x`` (B, C, S, S): (features (B, width, S/2, S/2), the
    bottom level's features)."""
    skips = []
    x = stem(x)
    for i, blk in enumerate(enc):
        x = blk(x if i == 0 else F.avg_pool2d(x, 2))
        skips.append(x)
    bottom = x
    for blk, skip in zip(dec, reversed(skips[:-1]), strict=True):
        x = blk(torch.cat([F.interpolate(x, scale_factor=2.0, mode="nearest"), skip], 1))
    return x, bottom


class DepthMapNet(nn.Module):
    IN_CHANNELS = 3 + 2 + 2 + 4  # RGB, masks, distance transforms, rays (absolute, and relative to the crop)

    def __init__(self, cfg: DepthMapNetConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or DepthMapNetConfig()
        if cfg.image_size % (1 << cfg.levels) or cfg.levels < 2:
            raise ValueError(f"image_size {cfg.image_size} must be divisible by 2^levels = {1 << cfg.levels} (levels >= 2)")
        ch = [min(cfg.width * (1 << i), 8 * cfg.width) for i in range(cfg.levels)]
        self.stem, self.enc, self.dec = unet_modules(self.IN_CHANNELS, cfg.width, cfg.levels)
        self.head = nn.Conv2d(ch[0], 6, 1)
        self.scale = nn.Sequential(nn.Linear(ch[-1] + 2, 128), nn.SiLU(), nn.Linear(128, 1))
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, view: View) -> DepthMapOutput:
        s = self.cfg.image_size
        if view.image.shape[-1] != s:
            raise ValueError(f"the network takes {s}-px crops, got {view.image.shape[-1]}")
        rays = crop_rays(view.K, s)
        rel = (rays - view.centre[:, :2, None, None]) / view.radius[:, None, None, None]
        x = torch.cat([view.image, view.masks * 2 - 1, view.dist * 4 - 1, rays * 2, rel / 2], 1)
        x, bottom = unet_forward(self.stem, self.enc, self.dec, x)
        out = F.interpolate(self.head(x), size=(s, s), mode="bilinear", align_corners=False)
        front = DEPTH_SCALE * out[:, 0:2]
        back = front + DEPTH_SCALE * F.softplus(out[:, 2:4] - 1.0)
        pooled = torch.cat([bottom.mean((2, 3)), view.centre[:, :2]], 1)
        return DepthMapOutput(front, back, out[:, 4:6], self.scale(pooled)[:, 0] - 0.3)
