"""Neural networks: PVCNN point encoder, CorrAE (and later TOPNet, HDM)."""

from intertrack.models.corrae import CorrAE, CorrAEConfig
from intertrack.models.pvcnn import PVCNNEncoder, PVConv, devoxelize, voxelize

__all__ = ["CorrAE", "CorrAEConfig", "PVCNNEncoder", "PVConv", "devoxelize", "voxelize"]
