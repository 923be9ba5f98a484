"""How the scores of each protocol respond to known errors (`intertrack explain-metrics`: what an F@1cm means in centimetres).

A GT sequence is made from a body model in a smooth random motion holding a box in front of a
camera; predictions are the GT surfaces resampled with Gaussian noise of known size and with the
per-frame scale and translation jitter typical of per-frame reconstructions. Each protocol then
scores every prediction, which tells a researcher what an F@1cm number means in centimetres.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import torch
import trimesh

from intertrack.body import load_body_model
from intertrack.eval.protocols import PROTOCOLS, Part, evaluate_protocols
from intertrack.ops.mesh import sample_surface
from intertrack.ops.rotations import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["example_sequence", "metric_sensitivity", "noisy_prediction"]

log = logging.getLogger(__name__)


def example_sequence(num_frames: int = 16, *, seed: int = 0, body_model: str = "anny") -> tuple[Part, Part]:
    """GT human and object meshes (camera space, OpenCV) of a short synthetic clip."""
    g = torch.Generator().manual_seed(seed)
    model = load_body_model(body_model)
    keys = model.random_params(2, generator=g, orientation="identity")
    w = torch.linspace(0, 1, num_frames)[:, None, None]
    pose = (1 - w) * keys.body_pose[:1] + w * keys.body_pose[1:]
    params = model.rest_params(num_frames)
    params.body_pose = pose
    params.shape = keys.shape[:1].expand(num_frames, -1).clone()
    # face the camera (canonical +Z front -> camera -Z), turning slowly; 2.6 m away
    yaw = torch.linspace(-0.4, 0.4, num_frames)
    flip = axis_angle_to_matrix(torch.tensor([math.pi, 0.0, 0.0]))
    R = flip @ axis_angle_to_matrix(torch.stack([torch.zeros_like(yaw), yaw, torch.zeros_like(yaw)], -1))
    params.global_orient = matrix_to_axis_angle(R)
    params.transl = torch.stack([0.1 * torch.sin(yaw * 3), torch.zeros_like(yaw), 2.6 + 0.2 * yaw], -1)
    with torch.no_grad():
        out = model(params)
    human = Part(out.vertices, model.faces)
    box = trimesh.creation.box(extents=(0.45, 0.3, 0.3))
    j = out.joints
    hands = 0.5 * (j[:, model.joint_names.index("left_wrist")] + j[:, model.joint_names.index("right_wrist")])
    centre = hands + torch.tensor([0.0, 0.0, -0.2])  # in front of the hands (towards the camera)
    verts = torch.tensor(box.vertices, dtype=torch.float32)
    obj_v = verts[None] @ R.transpose(-1, -2) + centre[:, None]
    return human, Part(obj_v, torch.tensor(box.faces))


def noisy_prediction(
    human: Part, obj: Part, sigma: float, n: int, *, frame_jitter: bool, seed: int
) -> tuple[Part, Part]:
    """Per-frame point clouds like a per-frame reconstruction's: each GT surface resampled (``n``
    points), Gaussian noise ``sigma`` (m), and optionally one per-frame similarity of the whole
    scene (3% scale about its centroid, 2 cm translation), as reconstructions made in a normalised
    space have. The same ``seed`` gives the same samples and jitter for every ``sigma``."""
    g = torch.Generator().manual_seed(seed)
    parts = []
    for part in (human, obj):
        pts = sample_surface(part.vertices, part.faces, n, generator=g).points
        parts.append(pts + sigma * torch.randn(pts.shape, generator=g, dtype=pts.dtype))
    if frame_jitter:
        t_frames, dt = parts[0].shape[0], parts[0].dtype
        c = torch.cat(parts, 1).mean(1, keepdim=True)
        s = 1 + 0.03 * torch.randn(t_frames, 1, 1, generator=g, dtype=dt)
        t = 0.02 * torch.randn(t_frames, 1, 3, generator=g, dtype=dt)
        parts = [(p - c) * s + c + t for p in parts]
    return Part(parts[0]), Part(parts[1])


def metric_sensitivity(
    out: str | Path,
    *,
    num_frames: int = 16,
    noise_levels: tuple[float, ...] = (0.0, 0.005, 0.01, 0.02),
    num_points: int = 8192,
    seed: int = 0,
    body_model: str = "anny",
) -> dict:
    """Score noisy copies of an example sequence with every protocol; writes ``metrics.json`` and
    ``metrics.md`` under ``out`` and returns the scores."""
    from tqdm import tqdm

    from intertrack.data.files import write_json_atomic

    out = Path(out)
    human, obj = example_sequence(num_frames, seed=seed, body_model=body_model)
    rows = []
    cases = [(s, j) for s in noise_levels for j in (False, True)]
    for sigma, jitter in tqdm(cases, desc="scoring", unit="case"):
        ph, po = noisy_prediction(human, obj, sigma, num_points, frame_jitter=jitter, seed=seed + 1)
        for protocol, sc in evaluate_protocols(ph, po, human, obj, protocols=PROTOCOLS, seed=seed).items():
            m = sc.mean
            rows.append({"noise_m": sigma, "frame_jitter": jitter, "protocol": protocol,
                         **{f"{p}_fscore@0.01": m[p]["fscore@0.01"] for p in ("human", "object", "combined")},
                         "combined_chamfer": m["combined"]["chamfer"], "chamfer_units": "normalised" if protocol == "normalized" else "cm"})  # fmt: skip
    result = {"num_frames": num_frames, "num_points": num_points, "seed": seed, "body_model": body_model, "rows": rows}
    write_json_atomic(out / "metrics.json", result)
    lines = ["| noise (cm) | per-frame jitter | protocol | F@1cm human | object | combined | Chamfer (combined) |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {100 * r['noise_m']:.1f} | {'yes' if r['frame_jitter'] else 'no'} | {r['protocol']} | "
            f"{r['human_fscore@0.01']:.3f} | {r['object_fscore@0.01']:.3f} | {r['combined_fscore@0.01']:.3f} | "
            f"{r['combined_chamfer']:.3f} {r['chamfer_units']} |"
        )
    (out / "metrics.md").write_text("\n".join(lines) + "\n")
    result["table"] = "\n".join(lines)
    return result

