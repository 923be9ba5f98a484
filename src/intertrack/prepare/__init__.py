"""Own videos into ``intertrack-seq/1`` sequences (``intertrack prepare``): person masks and
body landmarks from MediaPipe Pose in a tool environment (:mod:`intertrack.body.mediapipe_pose`,
:mod:`.masks_human`), object masks from one box by GrabCut and optical-flow propagation with checks
(:mod:`.masks_object`), intrinsics with their provenance (:mod:`.intrinsics`), previews
(:mod:`.preview`), the run that ties them together with resume from keyframes (:mod:`.run`), and
the page that takes clicks on its masks (:mod:`.interactive`, ``--interactive``).
Needs OpenCV (``pip install intertrack[video]``)."""

from intertrack.body.mediapipe_pose import PoseWorker, ToolEnvMissing, setup_tool_env
from intertrack.prepare.intrinsics import Intrinsics, resolve_intrinsics
from intertrack.prepare.masks_object import ObjectPropagator, PropagationConfig, segment_from_box
from intertrack.prepare.run import PrepareConfig, PrepareQCError, PrepareResult, prepare_video

__all__ = [
    "Intrinsics",
    "ObjectPropagator",
    "PoseWorker",
    "PrepareConfig",
    "PrepareQCError",
    "PrepareResult",
    "PropagationConfig",
    "ToolEnvMissing",
    "prepare_video",
    "resolve_intrinsics",
    "segment_from_box",
    "setup_tool_env",
]
