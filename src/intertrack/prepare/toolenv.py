"""Moved: the mediapipe tool environment and the pose worker are :mod:`intertrack.body.mediapipe_pose`
(the human stage runs MediaPipe Pose too, and stages do not import the video front-end). Re-exported
here for ``intertrack prepare``'s own code and its tests, which read ``PoseWorker`` from this name."""

from intertrack.body.mediapipe_pose import (
    MEDIAPIPE_VERSION,
    TOOL_REQUIREMENTS,
    PoseFrame,
    PoseWorker,
    ToolEnvMissing,
    find_tool_env,
    setup_tool_env,
    tool_env_dir,
)

__all__ = [
    "MEDIAPIPE_VERSION",
    "TOOL_REQUIREMENTS",
    "PoseFrame",
    "PoseWorker",
    "ToolEnvMissing",
    "find_tool_env",
    "setup_tool_env",
    "tool_env_dir",
]
