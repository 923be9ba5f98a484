"""Object rotations of a whole sequence from TOPNet: sliding windows averaged on SO(3).

Every window of ``window`` frames (stride 1 by default, as the release) is predicted, and each
frame's rotation is the chordal L2 mean (:func:`~intertrack.ops.rotations.chordal_mean`) of the
predictions of all windows that cover it (up to ``window`` of them). The release averages the raw
6D outputs and applies one Gram-Schmidt; the chordal mean is better because it averages rotations
rather than network outputs: it ignores the (meaningless) length of each 6D column, which would
otherwise weight windows unequally, treats all three axes alike (Gram-Schmidt keeps the first
column's direction and bends the second), and is the proper least-squares mean on SO(3).
Sequences shorter than the window use one window of all their frames. Per-frame image and human
features are computed once per frame, not once per window.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from intertrack.models.topnet import TOPNet, TOPNetConfig, category_index
from intertrack.object.topnet_data import TOPNetInputs, render_crops, sequence_inputs
from intertrack.ops.rotations import chordal_mean, rotation_6d_to_matrix
from intertrack.structures.body import BodyParams

__all__ = ["estimate_rotations", "load_topnet", "predict_rotations", "window_starts"]

log = logging.getLogger(__name__)


def window_starts(num_frames: int, window: int, stride: int = 1) -> list[int]:
    """Starts of the sliding windows (the last window always ends at the last frame)."""
    if window < 1 or stride < 1:
        raise ValueError(f"window and stride must be >= 1, got {window}, {stride}")
    w = min(window, num_frames)
    starts = list(range(0, num_frames - w + 1, stride))
    if starts[-1] != num_frames - w:
        starts.append(num_frames - w)
    return starts


@torch.no_grad()
def predict_rotations(
    model: TOPNet,
    inputs: TOPNetInputs,
    *,
    window: int = 64,
    stride: int = 1,
    batch: int = 16,
    progress: bool = False,
) -> Float[Tensor, "T 3 3"]:
    """``R_obj_to_cam`` (T, 3, 3) of every frame: windows of ``window`` frames (shrunk to T for a
    shorter sequence; 1 for a per-frame model), each frame the chordal mean of all windows that
    cover it. ``batch`` windows go through the transformer at once."""
    from tqdm import tqdm

    cfg = model.config
    was_training = model.training
    model.eval()
    t = len(inputs)
    if t == 0:
        raise ValueError("no frames to predict")
    if not cfg.temporal:
        window = 1
    feats = []
    cat = torch.tensor([category_index(cfg, inputs.category)])
    human = torch.as_tensor(inputs.human, dtype=torch.float32)
    if cfg.use_human and human.shape[-1] != cfg.human_dim:
        raise ValueError(f"human features have {human.shape[-1]} values per frame, the model expects {cfg.human_dim} "
                         f"(body model {cfg.body_model!r})")  # fmt: skip
    vis = torch.as_tensor(inputs.visibility, dtype=torch.float32)
    chunk = 64
    for a in range(0, t, chunk):
        sl = slice(a, min(a + chunk, t))
        imgs = render_crops(torch.as_tensor(inputs.rgb[sl])[None], torch.as_tensor(inputs.mask[sl])[None],
                            cfg.image_size, inputs.context)  # fmt: skip
        feats.append(model.encode_frames(imgs, human[sl][None], vis[sl][None], cat)[0])
    feats = torch.cat(feats)  # (T, F)
    w = min(window, t)
    starts = window_starts(t, w, stride)
    # every frame: the predictions of the windows covering it, padded to w slots with zero weight
    slots = torch.zeros(t, w, 3, 3)
    weights = torch.zeros(t, w)
    fill = torch.zeros(t, dtype=torch.long)
    for i in tqdm(range(0, len(starts), batch), desc="topnet windows", disable=not progress, unit="batch"):
        s = torch.tensor(starts[i : i + batch])
        idx = s[:, None] + torch.arange(w)  # (B, w)
        R = rotation_6d_to_matrix(model.decode(feats[idx]))  # (B, w, 3, 3)
        for b in range(idx.shape[0]):
            frames = idx[b]
            k = fill[frames]
            slots[frames, k] = R[b]
            weights[frames, k] = 1.0
            fill[frames] += 1
    model.train(was_training)
    return chordal_mean(slots, weights, dim=-3)


def load_topnet(path: str | os.PathLike | None = None) -> TOPNet:
    """TOPNet from a weights file written by ``intertrack train topnet`` (default: the packaged
    ``intertrack/weights/topnet.safetensors``), in eval mode."""
    from intertrack.models.weights import WEIGHTS_DIR, load_state

    if path is None:
        path = WEIGHTS_DIR / "topnet.safetensors"
        if not path.is_file():
            raise FileNotFoundError(
                f"packaged TOPNet weights {path} not found: train them with `intertrack train topnet --data DS "
                "--val-data VAL --out runs/train/topnet` (see intertrack/weights/topnet.md) and copy "
                "topnet.safetensors there, or pass the path of your own weights"
            )
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"TOPNet weights file {path} not found (written by `intertrack train topnet` as "
                                "<out>/topnet.safetensors)")  # fmt: skip
    state, meta = load_state(path)
    if meta.get("model") != "topnet":
        raise ValueError(f"{path}: not TOPNet weights (model = {meta.get('model')!r})")
    model = TOPNet(TOPNetConfig.from_json(meta["config"]))
    model.load_state_dict(state)
    return model.eval()


def estimate_rotations(
    seq,
    body_params_cam: BodyParams,
    visibility: np.ndarray | Tensor,
    *,
    weights: str | os.PathLike | TOPNet | None = None,
    window: int = 64,
    progress: bool = False,
) -> np.ndarray:
    """The object stage's call: ``R_obj_to_cam`` (T, 3, 3) float32 for sequence ``seq`` (an
    :class:`~intertrack.data.IntertrackSequence` or its folder) from camera-space body parameters
    (tracking topology, T frames), the per-frame object visibility (T,) and TOPNet weights (a path,
    a loaded model, or the packaged default)."""
    model = weights if isinstance(weights, TOPNet) else load_topnet(weights)
    inputs = sequence_inputs(seq, body_params_cam, visibility, image_size=model.config.image_size,
                             body_model=model.config.body_model, progress=progress)  # fmt: skip
    return predict_rotations(model, inputs, window=window, progress=progress).numpy().astype(np.float32)
