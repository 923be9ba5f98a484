"""Small synthetic sequences written by the tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from intertrack.data import SequenceMeta, SequenceWriter
from intertrack.ops.rotations import random_rotations
from intertrack.structures import ObjectGT

W, H = 40, 30
K = [[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]]


def disc(cx, cy, r, w=W, h=H):
    yy, xx = np.mgrid[:h, :w]
    return (xx - cx) ** 2 + (yy - cy) ** 2 < r**2


def write_seq(root: Path, t: int = 3, *, synthetic: bool = True, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    meta = SequenceMeta(fps=15, width=W, height=H, K=K, num_frames=t, category="box", object_id="proc-box-0",
                        body_model="anny", source="test")  # fmt: skip
    w = SequenceWriter(root, meta)
    for i in range(t):
        rgb = rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8)
        hm = disc(10 + i, 15, 6)
        full = disc(28, 15, 6)
        om = full & ~hm
        depth = rng.uniform(1, 4, size=(H, W)).astype(np.float32) if synthetic else None
        w.write_frame(i, rgb, hm, om, object_full_mask=full if synthetic else None, depth=depth)
    import torch

    R = random_rotations(t, generator=torch.Generator().manual_seed(seed)).numpy()
    w.write_gt_human(rng.normal(size=(t, 10, 3)).astype(np.float32), np.array([[0, 1, 2]]), rng.normal(size=(t, 25, 3)),
                     {"transl": rng.normal(size=(t, 3)), "body_pose": rng.normal(size=(t, 4, 3))})  # fmt: skip
    w.write_gt_object(ObjectGT(rng.normal(size=(8, 3)).astype(np.float32), np.array([[0, 1, 2], [2, 3, 4]]), R,
                               rng.normal(size=(t, 3)), np.full(t, 1.2)))  # fmt: skip
    return w.finish()


def push_gt_in_front(root: Path, dz: float = 3.0) -> Path:
    """Move a :func:`write_seq` sequence's GT human and object ``dz`` metres along the optical axis
    (its random GT sits around the camera centre; a depth needs it in front)."""
    for name, keys in (("human", ("vertices", "joints", "param_transl")), ("object", ("t",))):
        path = Path(root) / "gt" / f"{name}.npz"
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        for k in keys:
            arrays[k] = arrays[k] + np.array([0.0, 0.0, dz], arrays[k].dtype)
        np.savez(path, **arrays)
    return Path(root)


def tiny_track_weights(folder: Path) -> tuple[Path, Path]:
    """(CorrAE, TOPNet) weight files of untrained small models (seeded), for running the tracker fast."""
    import torch

    from intertrack.models.corrae import CorrAE
    from intertrack.models.topnet import TOPNet, TOPNetConfig
    from intertrack.models.weights import save_state

    torch.manual_seed(0)
    c = CorrAE()
    corrae = save_state(folder / "corrae.safetensors", c, {"model": "corrae", "config": c.config.to_json()})
    tcfg = TOPNetConfig(image_size=32, cnn_widths=(8, 16), cnn_double=(False, False), image_dim=16, d_model=32, ff_dim=32,
                        layers=1)  # fmt: skip
    topnet = save_state(folder / "topnet.safetensors", TOPNet(tcfg), {"model": "topnet", "config": tcfg.to_json()})
    return corrae, topnet


def tiny_track_config(weights: tuple[Path, Path], *, seed: int = 0, eval_samples: int = 500, **kw):
    """A :class:`~intertrack.pipeline.TrackConfig` that runs every stage in seconds on noisy-gt points (or ``recon``'s)
    with :func:`tiny_track_weights`: a few steps and a few hundred points per stage; ``object`` and
    ``human`` (stage configs) and any other TrackConfig field may be given."""
    from intertrack.human.optimize import HumanOptConfig
    from intertrack.human.stage import HumanStageConfig
    from intertrack.joint.optimize import JointOptConfig
    from intertrack.object.optimize import ObjectOptConfig
    from intertrack.object.stage import ObjectStageConfig
    from intertrack.pipeline import TrackConfig
    from intertrack.recon.noisy_gt import NoisyGTConfig

    corrae, topnet = weights
    obj = kw.pop("object", ObjectStageConfig(opt=ObjectOptConfig(steps=4, num_points=200, target_points=200, render_size=32),
                                             topnet_weights=topnet))  # fmt: skip
    human = kw.pop("human", HumanStageConfig(opt=HumanOptConfig(steps=3, num_points=200), corrae_weights=corrae))
    recon = kw.pop("recon", "noisy-gt")
    return TrackConfig(recon=recon, noisy=NoisyGTConfig(num_points=300, seed=seed), human=human, object=obj,
                       joint=JointOptConfig(steps=2), eval_samples=eval_samples, **kw)  # fmt: skip
