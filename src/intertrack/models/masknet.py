"""The mask network: from a square crop around the person and the object (RGB, the pose model's
person probability, and the person and object masks that ``intertrack prepare``'s classical steps
made), a U-Net decides each pixel again: background, person or object (the visible masks, which do
not overlap). It learns what the colour models cannot: the hand over a held object is the person,
a dark chair leg on a dark floor is the chair, the legs behind a table are the person.

The trunk is the depth-map network's (:func:`intertrack.models.depthmaps.unet_modules`: a stride-2
stem, so the U-Net works at half the crop's resolution); a small full-resolution head sees its
upsampled logits beside the inputs, so edges land on the crop's pixels. The input masks enter as
logit offsets too (:attr:`MaskNetConfig.prior`): an untrained network returns the classical masks.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from intertrack.models.depthmaps import unet_forward, unet_modules

__all__ = ["MaskNet", "MaskNetConfig"]


@dataclass(frozen=True)
class MaskNetConfig:
    image_size: int = 128
    width: int = 16
    """channels of the first level (doubled per level, capped at 8 x width)."""
    levels: int = 4
    """resolution levels below the stride-2 stem."""
    prior: float = 2.0
    """logit offset the input masks give their class (the network's output is added to it)."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> MaskNetConfig:
        return cls(**{k: type(getattr(cls, k))(v) for k, v in d.items() if k in cls.__dataclass_fields__})


class MaskNet(nn.Module):
    IN_CHANNELS = 3 + 3  # RGB; person probability, person mask, object mask
    CLASSES = ("background", "person", "object")

    def __init__(self, cfg: MaskNetConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or MaskNetConfig()
        if cfg.image_size % (1 << cfg.levels) or cfg.levels < 2:
            raise ValueError(f"image_size {cfg.image_size} must be divisible by 2^levels = {1 << cfg.levels} (levels >= 2)")
        self.stem, self.enc, self.dec = unet_modules(self.IN_CHANNELS, cfg.width, cfg.levels)
        self.head = nn.Conv2d(cfg.width, 3, 1)
        self.fine = nn.Sequential(nn.Conv2d(3 + self.IN_CHANNELS, 16, 3, padding=1), nn.SiLU(), nn.Conv2d(16, 3, 3, padding=1))
        for m in (self.head, self.fine[-1]):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, rgb: torch.Tensor, prob: torch.Tensor, human: torch.Tensor, obj: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) logits of background / person / object from ``rgb`` (B, 3, S, S) in [0, 1]
        and ``prob``, ``human``, ``obj`` (B, S, S) in [0, 1]."""
        s = self.cfg.image_size
        if rgb.shape[-1] != s or rgb.shape[-2] != s:
            raise ValueError(f"the network takes {s}-px crops, got {tuple(rgb.shape[-2:])}")
        x = torch.cat([rgb * 2 - 1, torch.stack([prob, human, obj], 1) * 2 - 1], 1)
        feats, _ = unet_forward(self.stem, self.enc, self.dec, x)
        coarse = F.interpolate(self.head(feats), size=(s, s), mode="bilinear", align_corners=False)
        logits = coarse + self.fine(torch.cat([coarse, x], 1))
        bg = torch.clamp(1 - human - obj, min=0)
        return logits + self.cfg.prior * torch.stack([bg, human, obj], 1)
