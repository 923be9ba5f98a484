"""The bundled example clip that `make demo` tracks: its video, box, intrinsics and GT agree."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "backpack_carry"


def test_the_example_clip_its_box_and_its_ground_truth_agree():
    import imageio.v3 as iio

    ex = json.loads((EXAMPLE / "example.json").read_text())
    frames = iio.imread(EXAMPLE / ex["video"])
    w, h = ex["size"]
    assert frames.shape == (ex["frames"], h, w, 3)
    fx, fy, cx, cy = (float(v) for v in ex["K"].split(","))
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    x, y, bw, bh = (int(v) for v in ex["box"].split(","))
    assert 0 <= x and 0 <= y and x + bw <= w and y + bh <= h and bw > 10 and bh > 10
    with np.load(EXAMPLE / "gt" / "human.npz") as hz, np.load(EXAMPLE / "gt" / "object.npz") as oz:
        hv = hz["vertices"]
        R, t, s, can = oz["R"], oz["t"], oz["scale"], oz["canonical_vertices"]
    assert hv.shape[0] == R.shape[0] == ex["frames"]
    assert (hv[..., 2] > 0.5).all()  # the person stands in front of the camera
    # the frame-0 object, projected with the clip's K, lies inside the box a user would draw ...
    obj0 = s[0] * can @ R[0].T + t[0]
    uv = obj0 @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    assert (uv[:, 0] > x - 2).all() and (uv[:, 0] < x + bw + 2).all() and (uv[:, 1] > y - 2).all() and (uv[:, 1] < y + bh + 2).all()
    # ... and fills most of it (the box is the mask's box with a 10% margin)
    assert np.ptp(uv[:, 0]) > 0.6 * bw and np.ptp(uv[:, 1]) > 0.6 * bh
    # the person projects into the image
    hu = hv[0] @ K.T
    hu = (hu[:, :2] / hu[:, 2:]).mean(0).round().astype(int)
    assert 0 <= hu[0] < w and 0 <= hu[1] < h
