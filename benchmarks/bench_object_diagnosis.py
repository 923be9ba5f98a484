"""What limits the tracked object: its pose or its shape? On every test sequence, from a recon
source's per-frame points (``--runs RUNS``: ``RUNS/<seq>/recon/points.npz``, e.g. HDM's):

- **stage**: the object stage as ``intertrack track`` runs it (TOPNet rotations, the defaults);
- **(a) template**: template mode with the GT mesh (the GT shape, the poses tracked): the score the
  poses allow;
- **(b) shape**: the stage's canonical shape against the GT mesh after the best similarity (ICP from
  24 rotations): Chamfer (cm) and F@1cm of the shape alone;
- **(c) GT poses**: the stage's shape, aligned as in (b), placed by the GT poses: the score the shape
  allows.

Object F@1cm per frame (normalized protocol, the tracker's), rotation error (the paper's, cm), and
the mean IoU of the tracked object's projection with its mask where visible (outside the human
mask; ``object_mask_iou``). ``--depth gt`` scales each frame's points about the camera from the
source's learned depth to its GT reference depth first, which is what the source's ``depth="gt"``
gives (the shape-and-layout setting of HDM's numbers). Resumable (``--out``/results.json per
sequence); writes results.md and the mean rows into docs/results.md.

Run: ``python benchmarks/bench_object_diagnosis.py --dataset DS --runs RUNS [--depth learned|gt]``
with DS from ``intertrack synth --out DS --split test --sequences 10 --seed 1``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from intertrack.data.sequence import find_sequences, read_sequence
from intertrack.eval.protocols import Part, evaluate_sequence
from intertrack.eval.track import rotation_errors
from intertrack.object.optimize import ObjectOptConfig, crop_masks, object_mask_iou, optimize_object
from intertrack.object.rotation import estimate_rotations
from intertrack.object.visibility import visibility_sequence
from intertrack.ops.align import Similarity, apply_similarity, icp_similarity
from intertrack.ops.knn import chamfer_distance
from intertrack.ops.mesh import sample_surface
from intertrack.pipeline import DEFAULT_OBJECT_SILHOUETTE_WEIGHT, object_source_defaults
from intertrack.recon.points import PointsSeq
from intertrack.structures.body import BodyParams

from common import gt_reference_depths, record


def load_points(runs: Path, seq, depth: str) -> PointsSeq:
    p = PointsSeq.load(runs / seq.root.name / "recon" / "points.npz")
    if depth == "learned":
        return p
    q = p.at_depths(gt_reference_depths(p.source, seq))  # what the source's depth="gt" gives
    return PointsSeq(q.human_points, q.object_points, p.source + "-gt-depth", q.info)


def object_fscore(seq, human: np.ndarray, obj: np.ndarray) -> float:
    gh, go = seq.gt_human(), seq.gt_object()
    s = evaluate_sequence(Part(human), Part(obj), Part(gh.vertices, gh.faces), Part(go.vertices_cam(), go.faces),
                          protocol="normalized", thresholds=(0.01,))  # fmt: skip
    return float(s.per_frame["object"]["fscore@0.01"].mean())


def cube_rotations() -> list[torch.Tensor]:
    """The 24 rotations of the cube (signed permutation matrices with determinant +1)."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = torch.zeros(3, 3, dtype=torch.float64)
            for i, j in enumerate(perm):
                R[i, j] = signs[i]
            if torch.linalg.det(R) > 0:
                out.append(R)
    return out


def shape_alignment(shape: np.ndarray, gt_v: np.ndarray, gt_f: np.ndarray, n: int = 4096):
    """The best similarity taking ``shape`` (N, 3) onto the GT mesh (ICP from 24 rotations); returns
    (similarity, Chamfer cm, F@1cm) of the aligned shape against the GT surface."""
    from intertrack.eval.metrics import fscore

    g = torch.Generator().manual_seed(0)
    gt = sample_surface(torch.as_tensor(gt_v, dtype=torch.float64)[None], torch.as_tensor(gt_f), n, generator=g).points[0]
    src = torch.as_tensor(shape, dtype=torch.float64)
    src = src[torch.randperm(len(src), generator=g)[:n]]
    best = None
    c_src, c_gt = src.mean(0), gt.mean(0)
    scale = (gt - c_gt).norm(dim=1).pow(2).mean().sqrt() / (src - c_src).norm(dim=1).pow(2).mean().sqrt()
    for R in cube_rotations():
        init = Similarity(scale, R, c_gt - scale * (R @ c_src))
        sim = icp_similarity(src, gt, iters=30, init=init)
        moved = apply_similarity(sim, src)
        cd = float(chamfer_distance(moved[None].float(), gt[None].float())[0])
        if best is None or cd < best[1]:
            best = (sim, cd, moved)
    sim, cd, moved = best
    f = float(fscore(moved[None].float(), gt[None].float(), 0.01).fscore[0])
    return sim, 100 * cd, f


def run_sequence(seq, pts: PointsSeq, cfg: ObjectOptConfig, stage_only: bool = False) -> dict:
    go = seq.gt_object()
    m_obj, m_hum, _ = seq.masks()
    K = seq.camera.K
    vis = visibility_sequence(pts.human_points, pts.object_points, K, (seq.meta.width, seq.meta.height))
    body = BodyParams.from_numpy(dict(np.load(seq.root / "gt" / "human.npz")), "param_")  # TOPNet (no-human) ignores it
    R_init = estimate_rotations(seq, body, vis, weights=_nohuman(), window=64)
    masks = crop_masks(m_obj, m_hum, K, cfg.render_size)
    row: dict = {"topnet_rotation_cm": rotation_errors(R_init, go.R, go.canonical_vertices)["chamfer_cm"]}
    t0 = time.time()
    track = optimize_object(pts.object_points, pts.human_points, R_init, vis, masks, cfg)
    row["stage_seconds"] = time.time() - t0
    posed = track.points_cam()
    row["stage_object_f1"] = object_fscore(seq, pts.human_points, posed)
    row["stage_rotation_cm"] = rotation_errors(track.R, go.R, go.canonical_vertices)["chamfer_cm"]
    good = vis > 0.5
    row["stage_mask_iou"] = float(np.nanmean(object_mask_iou(posed, masks)[good])) if good.any() else float("nan")
    row["input_object_f1"] = object_fscore(seq, pts.human_points, pts.object_points)
    row["reinitialised_frames"] = len(track.log.get("reinitialised", []))
    if stage_only:
        return row
    # (a) the GT shape, poses tracked
    g = torch.Generator().manual_seed(0)
    tmpl = sample_surface(torch.as_tensor(go.canonical_vertices, dtype=torch.float64)[None], torch.as_tensor(go.faces),
                          2048, generator=g).points[0].numpy()  # fmt: skip
    tt = optimize_object(pts.object_points, pts.human_points, R_init, vis, masks, cfg, template=tmpl)
    dense = sample_surface(torch.as_tensor(go.canonical_vertices, dtype=torch.float64)[None], torch.as_tensor(go.faces),
                           8192, generator=g).points[0].numpy()  # fmt: skip
    # template mode keeps the template's own frame (no recentring): denser samples of it, posed alike
    posed_t = tt.scale[:, None, None] * np.einsum("tij,nj->tni", tt.R, dense) + tt.t[:, None]
    row["template_object_f1"] = object_fscore(seq, pts.human_points, posed_t)
    row["template_rotation_cm"] = rotation_errors(tt.R, go.R, go.canonical_vertices)["chamfer_cm"]
    # (b) the shape alone, (c) the shape under the GT poses
    sim, cd, f = shape_alignment(track.canonical, go.canonical_vertices, go.faces)
    row["shape_chamfer_cm"], row["shape_f1"] = cd, f
    aligned = apply_similarity(sim, torch.as_tensor(track.canonical, dtype=torch.float64)).numpy()
    posed_gt = go.scale[:, None, None] * np.einsum("tij,nj->tni", go.R, aligned) + go.t[:, None]
    row["gtpose_object_f1"] = object_fscore(seq, pts.human_points, posed_gt.astype(np.float32))
    return row


def _nohuman():
    from intertrack.models.weights import packaged_weights
    from intertrack.pipeline import DEFAULT_TOPNET

    return packaged_weights(DEFAULT_TOPNET["hdm"])


COLS = [("input_object_f1", "input F@1cm"), ("stage_object_f1", "stage F@1cm"), ("template_object_f1", "(a) template F@1cm"),
        ("shape_chamfer_cm", "(b) shape Chamfer cm"), ("shape_f1", "(b) shape F@1cm"), ("gtpose_object_f1", "(c) GT poses F@1cm"),
        ("topnet_rotation_cm", "TOPNet rot. cm"), ("stage_rotation_cm", "stage rot. cm"),
        ("template_rotation_cm", "(a) rot. cm"), ("stage_mask_iou", "mask IoU"), ("stage_seconds", "stage s")]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True, help="RUNS/<seq>/recon/points.npz of the source to diagnose")
    ap.add_argument("--split", default="test")
    ap.add_argument("--depth", choices=("learned", "gt"), default="learned")
    ap.add_argument("--sequences", type=int, default=None)
    ap.add_argument("--opt", action="append", default=[], help="FIELD=VALUE of ObjectOptConfig (repeatable)")
    ap.add_argument("--tag", default="", help="a name for this setting in the tables")
    ap.add_argument("--stage-only", action="store_true", help="only the object stage's scores (to choose its settings)")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_object_diagnosis"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = ObjectOptConfig()
    for kv in args.opt:
        k, v = kv.split("=", 1)
        cfg = replace(cfg, **{k: float(v) if getattr(cfg, k) is None else type(getattr(cfg, k))(v)})
    seqs = find_sequences(args.dataset, args.split)[: args.sequences]
    out = args.out / f"{args.runs.name}-{args.depth}{'-' + args.tag if args.tag else ''}"
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "results.json"
    res = json.loads(res_path.read_text()) if res_path.exists() else {}
    for sd in seqs:
        if sd.name in res:
            continue
        seq = read_sequence(sd)
        pts = load_points(args.runs, seq, args.depth)
        source = next((k for k in DEFAULT_OBJECT_SILHOUETTE_WEIGHT if pts.source.startswith(k)), None)
        scfg = cfg if source is None else object_source_defaults(cfg, source)  # as intertrack track does
        res[sd.name] = run_sequence(seq, pts, scfg, args.stage_only)
        print(sd.name, json.dumps({k: round(v, 3) for k, v in res[sd.name].items()}), flush=True)
        res_path.write_text(json.dumps(res, indent=1))
    cols = [c for c in COLS if all(c[0] in r for r in res.values())]
    lines = [f"Object diagnosis: points of {args.runs.name}, depth {args.depth}{', ' + args.tag if args.tag else ''}, "
             f"{len(res)} {args.split} sequences of {args.dataset.name}", "",
             "| sequence | " + " | ".join(c[1] for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]  # fmt: skip
    for name, r in res.items():
        lines.append(f"| {name} | " + " | ".join(f"{r[c]:.3f}" if "f1" in c or "iou" in c else f"{r[c]:.1f}" for c, _ in cols) + " |")
    mean = {c: float(np.nanmean([r[c] for r in res.values()])) for c, _ in cols}
    lines.append("| **mean** | " + " | ".join(f"**{mean[c]:.3f}**" if "f1" in c or "iou" in c else f"**{mean[c]:.1f}**" for c, _ in cols) + " |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if args.stage_only:
        return
    record([("object diagnosis", f"{args.runs.name} points, depth {args.depth}{', ' + args.tag if args.tag else ''}: "
             f"stage {mean['stage_object_f1']:.3f} / template {mean['template_object_f1']:.3f} / GT poses "
             f"{mean['gtpose_object_f1']:.3f} F@1cm, shape {mean['shape_chamfer_cm']:.1f} cm, mask IoU {mean['stage_mask_iou']:.2f} "
             f"({len(res)} seqs)", 1000 * mean["stage_seconds"], None)])  # fmt: skip


if __name__ == "__main__":
    main()
