"""A frozen DINOv2 backbone from a folder the user supplies (Hugging Face ``transformers``; never
downloaded): the optional pretrained image encoder of TOPNet and HDM.

The backbone is held outside the module tree (:class:`FrozenDinoV2` keeps it in a list), so it is
neither a parameter nor in the state dict: saved weights hold only what was trained, and loading
them needs the same DINOv2 folder again (its path travels in the network config)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "FrozenDinoV2"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_LOADED: dict = {}
"""Loaded backbones by resolved folder."""


class FrozenDinoV2(nn.Module):
    """``FrozenDinoV2(path)(x) -> (B, C, H/14, W/14)`` patch-token grid of ImageNet-normalised
    images ``x`` (B, 3, H, W) (sides multiples of the patch size), without gradients; the CLS token
    is dropped. ``hidden_size`` / ``patch_size``: the backbone's."""

    def __init__(self, path: str | Path | None):
        super().__init__()
        if not path:
            raise ValueError("the dinov2 image encoder needs dinov2_path: a folder with a Hugging Face DINOv2 "
                             "checkpoint (config.json + model.safetensors); it is never downloaded")  # fmt: skip
        try:
            from transformers import Dinov2Model
        except ImportError:
            raise ImportError("the DINOv2 image encoder needs transformers: pip install 'intertrack[dinov2]'") from None
        if not (Path(path) / "config.json").is_file():
            raise FileNotFoundError(f"{path}: no config.json of a DINOv2 checkpoint (save one with Dinov2Model.save_pretrained)")
        key = str(Path(path).resolve())
        backbone = _LOADED.get(key)
        if backbone is None:  # one copy per folder: HDM's two stage-2 encoders share it (frozen)
            backbone = _LOADED[key] = Dinov2Model.from_pretrained(str(path)).eval()
            for p in backbone.parameters():
                p.requires_grad_(False)
        self._backbone = [backbone]  # a list: not a submodule, so not in state_dict / parameters()
        self.hidden_size = int(backbone.config.hidden_size)
        self.patch_size = int(backbone.config.patch_size)

    def __deepcopy__(self, memo):
        """A copy (an EMA model) shares the frozen backbone instead of copying it."""
        import copy

        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        for k, v in self.__dict__.items():
            new.__dict__[k] = v if k == "_backbone" else copy.deepcopy(v, memo)
        return new

    def _apply(self, fn, *args, **kwargs):
        self._backbone[0]._apply(fn, *args, **kwargs)  # .to(device) / .half() reach the backbone too
        return super()._apply(fn, *args, **kwargs)

    def train(self, mode: bool = True):
        super().train(mode)
        self._backbone[0].eval()  # frozen: dropout and the like stay off
        return self

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size
        with torch.no_grad():
            tokens = self._backbone[0](pixel_values=x).last_hidden_state[:, 1:]  # drop CLS
        return tokens[:, -h * w :].transpose(1, 2).reshape(x.shape[0], -1, h, w)
