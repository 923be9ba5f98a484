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
    assert seq.meta.extra["prepare"]["human_model"].endswith("(full+heavy)")  # the default person masks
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


def test_prepare_with_the_mask_network(tmp_path):
    """--learned-masks end to end: the real pose model, the classical steps, then a mask network
    on every frame (an untrained one, which returns its input: the masks stay right and disjoint)."""
    from intertrack.models.masknet import MaskNet, MaskNetConfig
    from intertrack.models.weights import save_state

    cfg = MaskNetConfig(image_size=64, width=8, levels=3)
    weights = save_state(tmp_path / "masknet.safetensors", MaskNet(cfg), {"net": cfg.to_dict()})
    gt_obj = [_mask(CLIP / f"{i:03d}_object.png") for i in range(6)]
    gt_hum = [_mask(CLIP / f"{i:03d}_human.png") for i in range(6)]
    ys, xs = np.nonzero(gt_obj[0])
    box = f"{xs.min() - 4},{ys.min() - 4},{xs.max() - xs.min() + 9},{ys.max() - ys.min() + 9}"
    prepare_video(str(CLIP / "[0-9][0-9][0-9].jpg"), tmp_path / "seq", box=box, fps=15.0, progress=False,
                  config=PrepareConfig(qc="warn", learned_masks=True, masks_weights=weights))  # fmt: skip
    seq = read_sequence(tmp_path / "seq")
    assert seq.meta.extra["prepare"]["mask_network"] == "masknet.safetensors"
    for i in range(6):
        f = seq.frame(i)
        assert _iou(f.human_mask, gt_hum[i]) > 0.8, i
        assert _iou(f.object_mask, gt_obj[i]) > 0.8, i
        assert not (f.human_mask & f.object_mask).any()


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


def test_heavy_masks_averaged_with_the_full_model(tmp_path):
    """``mask_models=(1, 2)``: the landmarks stay the full model's, the probability is the mean of
    both models' (so it differs from the full model's alone, and is as good a mask here)."""
    frames = [np.asarray(Image.open(CLIP / f"{i:03d}.jpg").convert("RGB")) for i in range(2)]
    out = {}
    for models in ((1,), (1, 2)):
        with PoseWorker(mask_models=models) as w:
            assert w.info["mask_models"] == list(models)
            for f in frames:
                w.submit(f)
            out[models] = [w.result() for _ in frames]
    for a, b, i in zip(out[(1,)], out[(1, 2)], range(2), strict=True):
        assert a.found and b.found
        np.testing.assert_array_equal(a.landmarks, b.landmarks)
        assert np.abs(a.prob.astype(int) - b.prob.astype(int)).max() > 20
        assert _iou(b.prob > 127, _mask(CLIP / f"{i:03d}_human.png")) > 0.85


def test_missing_heavy_model_refused_before_mediapipe_would_fetch_it(tmp_path):
    """A tool environment without the heavy model (one made before it was part of the set-up):
    asking for its masks stops with the set-up command and the flag that leaves it out, and
    mediapipe is never asked to build the heavy graph (it would download the model)."""
    site = next(TOOL_PYTHON.parent.parent.glob("lib/python3.*/site-packages"))
    fake = tmp_path / "site"

    def mirror(src: Path, dst: Path, skip: set[str]):
        dst.mkdir(parents=True)
        for p in src.iterdir():
            if p.name not in skip:
                (dst / p.name).symlink_to(p)

    mirror(site / "mediapipe", fake / "mediapipe", {"modules"})
    mirror(site / "mediapipe" / "modules", fake / "mediapipe" / "modules", {"pose_landmark"})
    mirror(site / "mediapipe" / "modules" / "pose_landmark", fake / "mediapipe" / "modules" / "pose_landmark",
           {"pose_landmark_heavy.tflite"})  # fmt: skip
    wrapper = tmp_path / "python"
    boot = f"import sys; sys.path.insert(0, {str(fake)!r}); exec(compile(open(sys.argv[-1]).read(), sys.argv[-1], 'exec'))"
    wrapper.write_text(f'#!/bin/sh\nexec "{TOOL_PYTHON}" -I -c "{boot}" "$@"\n')
    wrapper.chmod(0o755)
    with PoseWorker(python=wrapper) as w:  # the full model alone still starts from that tree
        assert "pose_landmark_heavy.tflite" not in w.info["models"]
    with pytest.raises(ToolEnvMissing, match=r"pose_landmark_heavy.tflite not in .*prepare --setup.*--person-masks full"):
        with PoseWorker(python=wrapper, mask_models=(1, 2)):
            pass


def test_the_hands_step_can_be_turned_off_from_the_command_line(tmp_path):
    """`intertrack prepare ... --no-hands-to-person` reaches the propagation's settings (recorded in
    the run's state) and the config it saves; the default keeps the step on."""
    import json

    from intertrack.cli.main import main

    ys, xs = np.nonzero(_mask(CLIP / "000_object.png"))
    box = f"{xs.min() - 4},{ys.min() - 4},{xs.max() - xs.min() + 9},{ys.max() - ys.min() + 9}"
    for flag, margin in (([], 2.0), (["--no-hands-to-person"], None)):
        out = tmp_path / f"seq{len(flag)}"
        assert main(["prepare", str(CLIP / "[0-9][0-9][0-9].jpg"), "--out", str(out), "--box", box, "--fps", "15",
                     "--qc", "warn", "--person-masks", "full", *flag]) == 0  # fmt: skip
        state = json.loads((out / ".prepare" / "state.json").read_text())
        assert state["settings"]["propagation"]["skin_margin"] == margin
        assert read_sequence(out).meta.num_frames == 6
