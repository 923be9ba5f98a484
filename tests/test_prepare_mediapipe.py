"""`intertrack prepare` with the real person segmenter: MediaPipe Pose in the tool environment
(`intertrack prepare --setup`, run by scripts/setup.sh). Skipped where that environment is
missing, except in CI (CI=true), where its absence is a failure."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from intertrack.body.mediapipe_pose import PoseWorker, ToolEnvMissing, find_tool_env
from intertrack.data import read_sequence
from intertrack.prepare.run import PrepareConfig, prepare_video

CLIP = Path(__file__).parent / "data" / "prepare_clip"

try:
    TOOL_PYTHON = find_tool_env()
except ToolEnvMissing as e:
    if os.environ.get("CI"):
        raise RuntimeError(f"CI runs the mediapipe tests: {e}") from None
    pytest.skip(f"mediapipe tool environment not set up ({e})", allow_module_level=True)


def _mask(p):
    return np.asarray(Image.open(p)) > 127


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_prepare_with_mediapipe(tmp_path):
    gt_obj = [_mask(CLIP / f"{i:03d}_object.png") for i in range(6)]
    gt_hum = [_mask(CLIP / f"{i:03d}_human.png") for i in range(6)]
    ys, xs = np.nonzero(gt_obj[0])
    box = f"{xs.min() - 4},{ys.min() - 4},{xs.max() - xs.min() + 9},{ys.max() - ys.min() + 9}"
    r = prepare_video(str(CLIP / "[0-9][0-9][0-9].jpg"), tmp_path / "seq", box=box, fps=15.0, progress=False,
                      config=PrepareConfig(qc="warn"))  # fmt: skip
    assert r.num_frames == 6 and not r.person_missing
    seq = read_sequence(tmp_path / "seq")
    assert seq.meta.extra["prepare"]["human_model"].startswith("mediapipe 0.10.21")
    for i in range(6):
        f = seq.frame(i)
        assert _iou(f.human_mask, gt_hum[i]) > 0.85, i
        assert _iou(f.object_mask, gt_obj[i]) > 0.85, i
        assert not (f.human_mask & f.object_mask).any()
    pose = np.load(tmp_path / "seq" / "pose" / "mediapipe.npz")
    assert pose["found"].all() and pose["world"].shape == (6, 33, 4)
    assert np.isfinite(pose["t_hips_cam"]).all() and (pose["t_hips_cam"][:, 2] > 0).all()
    # image landmarks land on the person (most of them inside its GT mask, dilated a little)
    from scipy import ndimage

    inside = []
    for i in range(6):
        u, v = np.round(pose["image"][i, :, :2]).astype(int).T
        ok = (u >= 0) & (u < 480) & (v >= 0) & (v < 360)
        inside.append(ndimage.binary_dilation(gt_hum[i], iterations=4)[v[ok], u[ok]].mean())
    assert np.mean(inside) > 0.8


@pytest.mark.skipif(shutil.which("unshare") is None or os.geteuid() != 0, reason="needs unshare -n as root")
def test_worker_runs_with_no_network(tmp_path):
    if subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode != 0:
        pytest.skip("unshare -n not permitted here")
    wrapper = tmp_path / "python"
    wrapper.write_text(f'#!/bin/sh\nexec unshare -n "{TOOL_PYTHON}" "$@"\n')
    wrapper.chmod(0o755)
    rgb = np.asarray(Image.open(CLIP / "000.jpg").convert("RGB"))
    with PoseWorker(python=wrapper) as w:
        assert "pose_landmark_full.tflite" in w.info["models"]
        w.submit(rgb)
        w.submit(np.asarray(Image.open(CLIP / "001.jpg").convert("RGB")))
        a, b = w.result(), w.result()
    assert a.found and b.found and a.prob.shape == rgb.shape[:2]
    assert _iou(a.prob > 127, _mask(CLIP / "000_human.png")) > 0.85
