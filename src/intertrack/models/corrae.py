"""CorrAE (InterTrack, Sec. 3.2): unordered human points -> body-model vertices in correspondence.

A PVCNN encoder compresses the points to a latent code (1024-d); an MLP decoder (one layer to 512,
six residual blocks of 256/256/512 with LeakyReLU, one layer to 3 x V) outputs the vertices of the
body template (Anny's 1,229-vertex tracking mesh by default). The input is normalised per cloud
(centre = mean, scale = max radius) and the output is mapped back, so the network sees bodies of
any size and place in the unit ball; it is trained with random orientations, which is what lets
it handle any orientation (the paper's key).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from jaxtyping import Float
from torch import Tensor, nn

from intertrack.models.pvcnn import PVCNNEncoder

__all__ = ["CorrAE", "CorrAEConfig", "load_corrae", "normalize_points"]


@dataclass(frozen=True)
class CorrAEConfig:
    """CorrAE architecture."""

    num_vertices: int = 1229
    """Vertices of the output template (Anny tracking mesh: 1229; SMPL: 6890)."""
    latent_dim: int = 1024
    """Size of the latent code (paper: 1024)."""
    widths: tuple[int, ...] = (32, 64, 128)
    """PVConv channels per layer."""
    resolutions: tuple[int, ...] = (12, 8, 4)
    """Voxel grid resolution per PVConv layer."""
    blocks: int = 6
    """Residual MLP blocks of the decoder (paper: 6)."""

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> CorrAEConfig:
        d = dict(d)
        for k in ("widths", "resolutions"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


def normalize_points(points: Float[Tensor, "B N 3"]) -> tuple[Tensor, Tensor, Tensor]:
    """(points in the unit ball, centre (B, 1, 3), scale (B, 1, 1)) with centre = mean, scale = max radius."""
    c = points.mean(1, keepdim=True)
    s = (points - c).norm(dim=-1).amax(1).clamp_min(1e-6)[:, None, None]
    return (points - c) / s, c, s


class _ResBlock(nn.Module):
    def __init__(self, dim: int = 512):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(dim, 256), nn.LeakyReLU(0.1), nn.Linear(256, 256), nn.LeakyReLU(0.1), nn.Linear(256, dim)
        )
        self.act = nn.LeakyReLU(0.1)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(x + self.net(x))


class CorrAE(nn.Module):
    """``model(points (B, N, 3)) -> vertices (B, V, 3)`` in the input's frame and units."""

    def __init__(self, config: CorrAEConfig | None = None):
        super().__init__()
        self.config = cfg = config or CorrAEConfig()
        self.encoder = PVCNNEncoder(widths=cfg.widths, resolutions=cfg.resolutions, latent_dim=cfg.latent_dim)
        self.decoder = nn.Sequential(
            nn.Linear(cfg.latent_dim, 512), nn.LeakyReLU(0.1),
            *[_ResBlock(512) for _ in range(cfg.blocks)],
            nn.Linear(512, 3 * cfg.num_vertices),
        )  # fmt: skip

    def encode(self, points_normalized: Float[Tensor, "B N 3"]) -> Float[Tensor, "B L"]:
        return self.encoder(points_normalized)

    def decode(self, latent: Float[Tensor, "B L"]) -> Float[Tensor, "B V 3"]:
        """Vertices in the normalised frame."""
        return self.decoder(latent).reshape(latent.shape[0], self.config.num_vertices, 3)

    def forward_normalized(self, points_normalized: Tensor) -> Tensor:
        return self.decode(self.encode(points_normalized))

    def forward(self, points: Float[Tensor, "B N 3"]) -> Float[Tensor, "B V 3"]:
        if points.ndim != 3 or points.shape[-1] != 3 or points.shape[1] < 16:
            raise ValueError(f"points must be (B, N >= 16, 3), got {tuple(points.shape)}")
        x, c, s = normalize_points(points)
        return self.forward_normalized(x) * s + c


def load_corrae(path: str | None = None) -> CorrAE:
    """CorrAE from a weights file written by ``intertrack train corrae`` (default: the packaged
    ``corrae_anny`` weights), in eval mode."""
    from intertrack.models.weights import load_state, packaged_weights

    state, meta = load_state(path or packaged_weights("corrae_anny"))
    if meta.get("model") != "corrae":
        raise ValueError(f"{path}: not CorrAE weights (model = {meta.get('model')!r})")
    model = CorrAE(CorrAEConfig.from_json(meta["config"]))
    model.load_state_dict(state)
    return model.eval()
