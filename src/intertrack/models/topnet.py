"""TOPNet (InterTrack, Sec. 3.3): a temporal object-rotation network.

For each frame of a window of ``W`` frames the network sees

- the **object crop** (square box of the object mask x 1.5, background zeroed outside person ∪
  object), encoded to a vector by a small CNN trained from scratch (default: 64 px input, four
  stride-2 conv blocks with GroupNorm, 4 x 4 x 128 -> 128), or, optionally, by a frozen DINOv2 from
  a folder the user supplies (``image_encoder="dinov2"``; needs ``pip install intertrack[dinov2]``)
  followed by the paper's trainable conv compressor;
- the **human feature** (:func:`human_feature_dim`): the 25 shared joints relative to the pelvis in
  camera space and their velocities, ``[x, y, z, vx, vy, vz]`` per joint (150), then the global
  orientation (camera space) and every body-pose rotation as 6D. For Anny (35 pose joints) that is
  150 + 36 x 6 = 366 values; the paper's 294 (= 150 + 24 x 6) is SMPL-H's layout (global orientation,
  21 body joints, the first joint of each hand). Two MLPs (366 -> 128 -> 128);
- the **object visibility** (visible / unoccluded object pixels, one scalar);
- the **category** (a learned embedding; one model for all ProciGen-Video categories, with an
  ``unknown`` entry used for category dropout in training and for unknown categories at test time);
- a **sinusoidal position** of the frame inside the window.

The concatenated token is projected to ``d_model`` (LayerNorm; batch norm is unreliable for the
small batches of CPU training), passed through a transformer encoder (3 layers, 4 heads,
feed-forward 256, pre-LN, GELU) and an MLP head 128 -> 64 -> 6 gives the rotation of every frame
as 6D (the first two columns of ``R_obj_to_cam``, :mod:`intertrack.ops.rotations`): the rotation
of the object's category-canonical frame into the camera, the ``R`` of ``gt/object.npz``.

Variants (config): ``use_human=False`` (TOPNet w/o human features, the paper's ablation),
``temporal=False`` (a per-frame estimator: every frame is its own window of one, so attention
sees only the frame itself and no information flows across time) and ``body_relative=True``
(the head predicts the rotation relative to the body's global orientation, ``R = R_body @
R_net``: a residual on the body heading instead of the paper's absolute rotation).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor, nn

from intertrack.ops.rotations import matrix_to_rotation_6d, rotation_6d_to_matrix

__all__ = [
    "CATEGORIES",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "TOPNet",
    "TOPNetConfig",
    "category_index",
    "human_feature_dim",
]

CATEGORIES: tuple[str, ...] = (
    "chair", "table", "monitor", "stool", "box", "backpack", "suitcase", "trashbin", "ball", "toolbox",
)  # fmt: skip
"""ProciGen-Video's categories (``intertrack.synth.objects.canonical.CATEGORIES``), in that order."""

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

NUM_SHARED_JOINTS = 25


def human_feature_dim(num_pose_joints: int, num_joints: int = NUM_SHARED_JOINTS) -> int:
    """Size of the human feature: ``6 * num_joints`` (positions + velocities) + ``6 * (1 + P)``
    (global orientation + pose rotations as 6D). Anny (P = 35): 366; SMPL-H in the paper: 294."""
    return 6 * num_joints + 6 * (1 + num_pose_joints)


@dataclass(frozen=True)
class TOPNetConfig:
    """TOPNet architecture."""

    image_encoder: str = "cnn"
    """``cnn`` (small, trained from scratch) or ``dinov2`` (frozen, from ``dinov2_path``)."""
    image_size: int = 64
    """side of the square object crop fed to the image encoder (DINOv2: a multiple of 14, e.g. 224)."""
    cnn_widths: tuple[int, ...] = (32, 64, 128, 128)
    """channels of the CNN's stride-2 conv blocks (each halves the crop side)."""
    cnn_double: tuple[bool, ...] = (False, False, True, True)
    """whether each CNN block has a second (stride-1) conv."""
    dinov2_path: str | None = None
    """folder of a Hugging Face DINOv2 checkpoint (``Dinov2Model.from_pretrained``); never downloaded."""
    image_dim: int = 128
    """image feature size per frame (paper: 768)."""
    human_dim: int = 366
    """human feature size (Anny: 366; :func:`human_feature_dim`)."""
    human_hidden: int = 128
    """width of the two human-feature MLP layers (paper: 128)."""
    use_human: bool = True
    """condition on the human feature (False: TOPNet w/o human features)."""
    temporal: bool = True
    """attend across the frames of a window (False: per-frame estimator)."""
    body_relative: bool = False
    """predict the rotation relative to the body's global orientation (``R = R_body @ R_net``;
    needs ``use_human``); False: the paper's absolute rotation."""
    categories: tuple[str, ...] = CATEGORIES
    """categories with an embedding (plus one ``unknown`` entry)."""
    category_dim: int = 16
    """size of the category embedding (0: no category conditioning)."""
    pos_dim: int = 32
    """size of the sinusoidal frame-position encoding."""
    max_period: float = 256.0
    """longest period (frames) of the position encoding."""
    d_model: int = 128
    """transformer width."""
    layers: int = 3
    """transformer encoder layers (paper: 3)."""
    heads: int = 4
    """attention heads (paper: 4)."""
    ff_dim: int = 256
    """feed-forward size (paper: 256)."""
    dropout: float = 0.1
    """dropout inside the transformer (PyTorch's default, as the release)."""
    body_model: str = "anny"
    """body model whose parameters make the human feature."""

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> TOPNetConfig:
        d = dict(d)
        for k in ("cnn_widths", "cnn_double", "categories"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


def category_index(config: TOPNetConfig, category: str) -> int:
    """Embedding index of ``category``; unknown names map to the ``unknown`` entry (the last)."""
    return config.categories.index(category) if category in config.categories else len(config.categories)


def _groups(c: int) -> int:
    return math.gcd(8, c)


class CNNEncoder(nn.Module):
    """Object crop (B, 3, S, S), normalised -> (B, out_dim): stride-2 conv blocks (GroupNorm,
    LeakyReLU 0.2) down to S/2^n, then a linear layer on the flattened grid (which keeps the spatial
    layout a rotation estimate needs)."""

    def __init__(self, image_size: int, widths: tuple[int, ...], double: tuple[bool, ...], out_dim: int):
        super().__init__()
        if len(double) != len(widths):
            raise ValueError(f"cnn_double {double} must have one entry per cnn_widths entry {widths}")
        grid = image_size // 2 ** len(widths)
        if grid < 1 or image_size % 2 ** len(widths):
            raise ValueError(f"image_size {image_size} must be divisible by 2^{len(widths)} (cnn_widths {widths})")
        layers: list[nn.Module] = []
        cin = 3
        for w, d in zip(widths, double, strict=True):
            layers += [nn.Conv2d(cin, w, 3, 2, 1, bias=False), nn.GroupNorm(_groups(w), w), nn.LeakyReLU(0.2)]
            if d:
                layers += [nn.Conv2d(w, w, 3, 1, 1, bias=False), nn.GroupNorm(_groups(w), w), nn.LeakyReLU(0.2)]
            cin = w
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Linear(cin * grid * grid, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(self.convs(x).flatten(1))


class DinoV2Encoder(nn.Module):
    """Frozen DINOv2 (:class:`~intertrack.models.dinov2.FrozenDinoV2`, from a local folder) ->
    patch-token grid -> the paper's trainable compressor (conv 4x4 stride 2, GroupNorm, LeakyReLU,
    twice; then a 4x4 conv to one vector), with fewer channels (256) than the paper's 768 to stay a
    few MB. The CLS token is not used (as the release). The saved weights hold only the compressor."""

    def __init__(self, path: str | None, out_dim: int, width: int = 256):
        super().__init__()
        from intertrack.models.dinov2 import FrozenDinoV2

        self.backbone = FrozenDinoV2(path)
        c = self.backbone.hidden_size
        self.compress = nn.Sequential(
            nn.Conv2d(c, width, 4, 2, 1, bias=False), nn.GroupNorm(_groups(width), width), nn.LeakyReLU(0.2),
            nn.Conv2d(width, width, 4, 2, 1, bias=False), nn.GroupNorm(_groups(width), width), nn.LeakyReLU(0.2),
            nn.AdaptiveAvgPool2d(4), nn.Conv2d(width, out_dim, 4, 1, 0),
        )  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        return self.compress(self.backbone(x)).flatten(1)


def sinusoidal_positions(positions: Float[Tensor, "*batch"], dim: int, max_period: float) -> Float[Tensor, "*batch dim"]:
    """Transformer sin/cos encoding of (fractional) frame positions, periods from 2 to ``max_period``."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period / 2) * torch.arange(half, dtype=torch.float32, device=positions.device) / max(half - 1, 1))
    ang = positions.float()[..., None] * (math.pi * freqs)  # period 2 / freq frames
    return torch.cat([ang.sin(), ang.cos()], -1)


class TOPNet(nn.Module):
    """``model(images, human, visibility, category) -> 6D rotations (B, W, 6)``.

    - ``images`` (B, W, 3, S, S) float, ImageNet-normalised object crops;
    - ``human`` (B, W, human_dim) human features (ignored when ``use_human=False``);
    - ``visibility`` (B, W) in [0, 1];
    - ``category`` (B,) long, :func:`category_index`;
    - ``positions`` (B, W) optional frame positions in the window (default ``0..W-1``).
    """

    def __init__(self, config: TOPNetConfig | None = None):
        super().__init__()
        self.config = cfg = config or TOPNetConfig()
        if cfg.body_relative and not cfg.use_human:
            raise ValueError("body_relative needs use_human (the body's orientation comes from the human features)")
        if cfg.image_encoder == "cnn":
            self.image_encoder: nn.Module = CNNEncoder(cfg.image_size, cfg.cnn_widths, cfg.cnn_double, cfg.image_dim)
        elif cfg.image_encoder == "dinov2":
            self.image_encoder = DinoV2Encoder(cfg.dinov2_path, cfg.image_dim)
        else:
            raise ValueError(f"image_encoder must be 'cnn' or 'dinov2', got {cfg.image_encoder!r}")
        self.image_norm = nn.LayerNorm(cfg.image_dim)
        token = cfg.image_dim + 1
        if cfg.use_human:
            self.human_mlp = nn.Sequential(
                nn.Linear(cfg.human_dim, cfg.human_hidden), nn.LeakyReLU(0.2), nn.Linear(cfg.human_hidden, cfg.human_hidden)
            )
            token += cfg.human_hidden
        if cfg.category_dim:
            self.category_embedding = nn.Embedding(len(cfg.categories) + 1, cfg.category_dim)
            token += cfg.category_dim
        if cfg.temporal:
            token += cfg.pos_dim
        self.input_proj = nn.Sequential(nn.Linear(token, cfg.d_model), nn.LayerNorm(cfg.d_model))
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.heads, cfg.ff_dim, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)  # fmt: skip
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, norm=nn.LayerNorm(cfg.d_model), enable_nested_tensor=False)
        self.head = nn.Sequential(
            nn.Linear(cfg.d_model, 128), nn.LeakyReLU(0.2), nn.Linear(128, 64), nn.LeakyReLU(0.2), nn.Linear(64, 6)
        )

    def image_features(self, images: Float[Tensor, "B W 3 S S"]) -> Float[Tensor, "B W F"]:
        b, w = images.shape[:2]
        return self.image_norm(self.image_encoder(images.flatten(0, 1))).reshape(b, w, -1)

    def encode_frames(
        self,
        images: Float[Tensor, "B W 3 S S"],
        human: Float[Tensor, "B W H"] | None,
        visibility: Float[Tensor, "B W"],
        category: Int[Tensor, " B"],
    ) -> Float[Tensor, "B W F"]:
        """The per-frame part of the token (everything but the position): computed once per frame
        at inference, however many windows cover the frame."""
        cfg = self.config
        b, w = images.shape[:2]
        if images.ndim != 5 or images.shape[2:] != (3, cfg.image_size, cfg.image_size):
            raise ValueError(f"images must be (B, W, 3, {cfg.image_size}, {cfg.image_size}), got {tuple(images.shape)}")
        parts = [self.image_features(images), visibility.reshape(b, w, 1).to(images.dtype)]
        if cfg.use_human:
            if human is None or tuple(human.shape) != (b, w, cfg.human_dim):
                got = None if human is None else tuple(human.shape)
                raise ValueError(f"human features must be (B={b}, W={w}, {cfg.human_dim}), got {got}")
            parts.append(self.human_mlp(human.to(images.dtype)))
        if cfg.category_dim:
            parts.append(self.category_embedding(category.reshape(b).long())[:, None].expand(b, w, -1))
        if cfg.body_relative:  # carried to decode (not a token input): the body's global orientation as 6D
            parts.append(human[..., 6 * NUM_SHARED_JOINTS : 6 * NUM_SHARED_JOINTS + 6].to(images.dtype))
        return torch.cat(parts, -1)

    def decode(self, frames: Float[Tensor, "B W F"], positions: Float[Tensor, "B W"] | None = None) -> Float[Tensor, "B W 6"]:
        """6D rotations of a window of per-frame features (:meth:`encode_frames`)."""
        cfg = self.config
        b, w = frames.shape[:2]
        if cfg.body_relative:
            frames, body6d = frames[..., :-6], frames[..., -6:]
        if cfg.temporal:
            if positions is None:
                positions = torch.arange(w, device=frames.device, dtype=torch.float32).expand(b, w)
            frames = torch.cat([frames, sinusoidal_positions(positions, cfg.pos_dim, cfg.max_period).to(frames.dtype)], -1)
        x = self.input_proj(frames)
        if cfg.temporal:
            x = self.encoder(x)
        else:  # every frame is its own window: no information across time
            x = self.encoder(x.reshape(b * w, 1, -1)).reshape(b, w, -1)
        out = self.head(x)
        if cfg.body_relative:
            out = matrix_to_rotation_6d(rotation_6d_to_matrix(body6d) @ rotation_6d_to_matrix(out))
        return out

    def forward(
        self,
        images: Float[Tensor, "B W 3 S S"],
        human: Float[Tensor, "B W H"] | None,
        visibility: Float[Tensor, "B W"],
        category: Int[Tensor, " B"],
        positions: Float[Tensor, "B W"] | None = None,
    ) -> Float[Tensor, "B W 6"]:
        return self.decode(self.encode_frames(images, human, visibility, category), positions)
