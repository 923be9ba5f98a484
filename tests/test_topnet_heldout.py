"""The packaged TOPNet on held-out frames: 32 frames each of a chair and a box sequence of the
ProciGen-Video val split (TOPNet's inputs as `sequence_inputs` makes them from the GT body, stored
in tests/data/topnet_heldout.npz, 0.6 MB), so that CI checks the committed weights with the
current code."""

from pathlib import Path

import numpy as np
import pytest
import torch

from intertrack.models.weights import WEIGHTS_DIR, load_state
from intertrack.object.rotation import load_topnet, predict_rotations
from intertrack.object.topnet_data import TOPNetInputs
from intertrack.ops.rotations import geodesic_distance

DATA = Path(__file__).parent / "data" / "topnet_heldout.npz"


@pytest.mark.parametrize("category", ["chair", "box"])
def test_packaged_topnet_beats_the_constant_predictor_on_held_out_frames(category):
    path = WEIGHTS_DIR / "topnet.safetensors"
    assert path.is_file(), "the packaged TOPNet weights are missing"
    model = load_topnet(path)
    _, meta = load_state(path)
    with np.load(DATA) as d:
        inp = TOPNetInputs(d[f"{category}_rgb"], d[f"{category}_mask"], d[f"{category}_human"].astype(np.float32),
                           d[f"{category}_visibility"], category, context=float(d[f"{category}_context"]))  # fmt: skip
        R_gt = torch.from_numpy(d[f"{category}_R"]).double()
    R = predict_rotations(model, inp).double()
    const = torch.tensor(meta["category_mean_rotation"][category], dtype=torch.float64).expand_as(R_gt)
    err = torch.rad2deg(geodesic_distance(R, R_gt)).mean()
    err_const = torch.rad2deg(geodesic_distance(const, R_gt)).mean()
    # measured when the weights were committed: chair 2.9 deg, box 5.9 deg; constant 49 and 22 deg
    assert err < 20.0 and err < 0.5 * err_const, (float(err), float(err_const))
