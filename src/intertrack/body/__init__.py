"""Body models behind one interface: Anny (default, free), SMPL / SMPL-H (user files)."""

from intertrack.body.base import BodyModel
from intertrack.body.joints import JOINT_NAMES, NUM_JOINTS
from intertrack.body.registry import BODY_MODELS, load_body_model
from intertrack.body.smpl_model import BodyModelFileNotFound
from intertrack.body.topology import TopologyMap
from intertrack.structures.body import BodyOutput, BodyParams

__all__ = [
    "BODY_MODELS",
    "JOINT_NAMES",
    "NUM_JOINTS",
    "BodyModel",
    "BodyModelFileNotFound",
    "BodyOutput",
    "BodyParams",
    "TopologyMap",
    "load_body_model",
]
