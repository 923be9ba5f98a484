"""The human stage with and without the image landmarks, on ProciGen-Video test sequences.

Per sequence and per-frame point source (``noisy-gt``; ``hdm``: HDM's points with the learned depth,
from ``--hdm-runs``; ``depthmaps``: the depth-map model's points of those runs as they are, with the
depth-map source's defaults; ``hdm-gt``: the same points scaled per frame to the GT depth, which is what
``--hdm.depth gt`` gives, HDM sampling at unit depth), the human stage alone with
``--human.landmarks off`` and ``mediapipe``:

- human F@1cm (normalized protocol, the full body mesh against the GT mesh);
- MPJPE and PA-MPJPE (per-frame similarity Procrustes) of the 25 shared joints, cm;
- 2-D joint error (px; the tracked joints projected against the GT joints projected);
- heading error (degrees; the torso's facing direction against the GT body's, median over frames);
- the landmark map itself: MediaPipe's landmarks against the GT body's mapped points projected (px,
  and PCK at 5% of the person box's larger side);
- seconds of the human stage.

Run: ``python benchmarks/bench_human_evidence.py --dataset DS [--sources noisy-gt,hdm,hdm-gt]
[--hdm-runs RUNS] [--steps 200]`` (DS from ``intertrack synth --split test --sequences 10 --seed 1``;
RUNS/<sequence>/recon/points.npz from ``intertrack recon``). Writes ``runs/bench_human_evidence/``
(per-sequence rows in results.json, resumable; the table in results.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from intertrack.body import load_body_model
from intertrack.body.landmarks import landmark_map
from intertrack.data.sequence import find_sequences, read_sequence
from intertrack.eval.protocols import Part, evaluate_protocols
from intertrack.human.heading import body_forward, heading_angles
from intertrack.human.landmarks import landmark_evidence, sequence_landmarks
from intertrack.human.stage import HumanStageConfig, full_mesh, run_human_stage
from intertrack.ops.align import apply_similarity, similarity_align
from intertrack.pipeline import TrackConfig, with_source_defaults
from intertrack.recon.noisy_gt import noisy_gt_points
from intertrack.recon.points import PointsSeq
from intertrack.structures.body import BodyParams


def _project(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    p = x @ np.asarray(K, np.float64).T
    return p[..., :2] / p[..., 2:3]


def joint_metrics(joints: np.ndarray, gt_joints: np.ndarray, K: np.ndarray) -> dict[str, float]:
    """MPJPE / PA-MPJPE (cm), 2-D joint error (px) and median heading error (deg) of tracked joints
    (T, 25, 3) against the GT's."""
    j, g = np.asarray(joints, np.float64), np.asarray(gt_joints, np.float64)
    jt, gt = torch.as_tensor(j), torch.as_tensor(g)
    pa = apply_similarity(similarity_align(jt, gt), jt).numpy()  # per frame
    fwd, up = body_forward(g)
    ang = heading_angles(body_forward(j)[0], up, fwd)
    return {"mpjpe_cm": float(np.linalg.norm(j - g, axis=-1).mean() * 100),
            "pa_mpjpe_cm": float(np.linalg.norm(pa - g, axis=-1).mean() * 100),
            "joint_2d_px": float(np.linalg.norm(_project(j, K) - _project(g, K), axis=-1).mean()),
            "heading_deg": float(np.degrees(np.median(np.abs(ang))))}  # fmt: skip


def map_metrics(landmarks: dict, gt_vertices: np.ndarray, gt_joints: np.ndarray, K: np.ndarray) -> dict[str, float]:
    """MediaPipe's landmarks against the GT body's mapped points, projected: mean px error and PCK at
    5% of the GT person box's larger side, over the landmarks MediaPipe found with visibility >= 0.5."""
    body = load_body_model("anny")  # the GT's (full) topology
    lmap = landmark_map(body)
    ev = landmark_evidence(landmarks, lmap)
    pts = lmap.body_points(torch.as_tensor(gt_vertices, dtype=torch.float64), torch.as_tensor(gt_joints, dtype=torch.float64))
    uv_gt = _project(pts.numpy(), K)
    box = np.stack([np.ptp(_project(v[::7], K), axis=0).max() for v in np.asarray(gt_vertices, np.float64)])
    err = np.linalg.norm(ev.uv - uv_gt, axis=-1)
    sel = ev.conf > 0
    if not sel.any():
        return {"map_2d_px": float("nan"), "map_pck5": float("nan"), "detected_frames": 0.0}
    return {"map_2d_px": float(err[sel].mean()), "map_pck5": float((err <= 0.05 * box[:, None])[sel].mean()),
            "detected_frames": float(np.asarray(landmarks["found"], bool).mean())}  # fmt: skip


def human_fscore(arrays: dict, seq) -> float:
    gh, go = seq.gt_human(), seq.gt_object()
    v, f = full_mesh(arrays)
    gt_h = Part(torch.as_tensor(gh.vertices), torch.as_tensor(gh.faces))
    gt_o = Part(torch.as_tensor(go.vertices_cam()), torch.as_tensor(go.faces))
    sc = evaluate_protocols(Part(torch.as_tensor(v), torch.as_tensor(f)), gt_o, gt_h, gt_o, protocols=("normalized",))
    return float(sc["normalized"].per_frame["human"]["fscore@0.01"].mean())


def load_points(source: str, seq, hdm_runs: Path | None) -> PointsSeq:
    if source == "noisy-gt":
        return noisy_gt_points(seq, progress=False)
    if hdm_runs is None:
        raise SystemExit("--hdm-runs is needed for the hdm sources")
    path = hdm_runs / seq.root.name / "recon" / "points.npz"
    with np.load(path) as z:
        pts = PointsSeq.from_arrays({k: z[k] for k in z.files}, str(path))
    if source in ("hdm", "depthmaps"):  # depthmaps: the runs' points as they are (learned or GT depth)
        return pts
    gh, go = seq.gt_human(), seq.gt_object()  # hdm-gt: each frame scaled about the camera to the GT depth
    gt_depth = np.concatenate([gh.vertices, go.vertices_cam()], axis=1)[..., 2].mean(1)
    k = gt_depth / np.asarray(pts.info["depth_m"], np.float64)
    return PointsSeq((pts.human_points * k[:, None, None]).astype(np.float32),
                     (pts.object_points * k[:, None, None]).astype(np.float32), pts.source + "-gt-depth", pts.info)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--sequences", type=int, default=None, help="first N sequences of the split (default: all)")
    ap.add_argument("--skip", type=int, default=0, help="leave out the first K of them (to split a run over processes)")
    ap.add_argument("--sources", default="noisy-gt")
    ap.add_argument("--hdm-runs", type=Path, default=None)
    ap.add_argument("--settings", default="off,mediapipe", help="--human.landmarks values to compare")
    ap.add_argument("--steps", type=int, default=None, help="human optimisation steps (default: the source's)")
    ap.add_argument("--opt", action="append", default=[], metavar="FIELD=VALUE",
                    help="a HumanOptConfig field for the landmark runs, e.g. pose3d_weight=0 (repeatable)")
    ap.add_argument("--tag", default="", help="appended to the setting's name in the rows (for --opt variants)")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_human_evidence"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    seqs = find_sequences(args.dataset, args.split)[: args.sequences][args.skip :]
    if not seqs:
        raise SystemExit(f"no {args.split} sequences in {args.dataset}")
    args.out.mkdir(parents=True, exist_ok=True)
    res_path = args.out / "results.json"
    rows = json.loads(res_path.read_text()) if res_path.is_file() else []
    done = {(r["seq"], r["source"], r["setting"]) for r in rows}
    tracking = load_body_model("anny", topology="tracking")
    sources = [s.strip() for s in args.sources.split(",")]
    settings = [s.strip() for s in args.settings.split(",")]
    for path in seqs:
        seq = read_sequence(path)
        lm_path = args.out / seq.root.name / "pose.npz"
        if lm_path.is_file():
            with np.load(lm_path) as z:
                lm = {k: z[k] for k in z.files}
        else:
            t0 = time.time()
            lm = sequence_landmarks(seq, progress=False)
            lm_path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(lm_path, **lm, seconds=np.array(time.time() - t0))
        gh = seq.gt_human()
        K = seq.camera.K
        mm = map_metrics(lm, gh.vertices, gh.joints, K)
        for source in sources:
            points = None
            for setting in settings:
                name = setting + (args.tag if setting != "off" else "")
                if (seq.root.name, source, name) in done:
                    continue
                points = points if points is not None else load_points(source, seq, args.hdm_runs)
                recon = {"noisy-gt": "noisy-gt", "depthmaps": "depthmaps"}.get(source, "hdm")
                cfg = TrackConfig(recon=recon, human=HumanStageConfig(landmarks=setting))
                if args.steps is not None:
                    cfg = dataclasses.replace(cfg, human=dataclasses.replace(cfg.human, opt=dataclasses.replace(cfg.human.opt, steps=args.steps)))
                hcfg = with_source_defaults(cfg).human
                if setting != "off" and args.opt:
                    kv = dict(o.split("=", 1) for o in args.opt)
                    hcfg = dataclasses.replace(hcfg, opt=dataclasses.replace(hcfg.opt, **{k: float(v) for k, v in kv.items()}))
                t0 = time.time()
                arrays = run_human_stage(hcfg, points, seq=seq, landmarks=lm, progress=False)
                secs = time.time() - t0
                with torch.no_grad():
                    joints = tracking(BodyParams.from_numpy(arrays, "param_")).joints.double().numpy()
                row = {"seq": seq.root.name, "source": source, "setting": name, "steps": hcfg.opt.steps,
                       "human_f1": human_fscore(arrays, seq), **joint_metrics(joints, gh.joints, K), **mm,
                       "seconds": secs, "landmark_s_per_frame": float(lm.get("seconds", np.nan)) / len(seq)}  # fmt: skip
                rows.append(row)
                res_path.write_text(json.dumps(rows, indent=1))
                print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    table = summary_table(rows)
    (args.out / "results.md").write_text(table + "\n")
    print(table)


def summary_table(rows: list[dict]) -> str:
    keys = ("human_f1", "mpjpe_cm", "pa_mpjpe_cm", "joint_2d_px", "heading_deg", "seconds")
    out = ["| sequence | source | landmarks | human F@1cm | MPJPE cm | PA-MPJPE cm | 2-D px | heading deg | s | map px | map PCK@5% |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        out.append(f"| {r['seq']} | {r['source']} | {r['setting']} | " + " | ".join(f"{r[k]:.3f}" if k == "human_f1" else f"{r[k]:.1f}" for k in keys)
                   + f" | {r['map_2d_px']:.1f} | {r['map_pck5']:.2f} |")  # fmt: skip
    groups = sorted({(r["source"], r["setting"]) for r in rows})
    for source, setting in groups:
        sel = [r for r in rows if r["source"] == source and r["setting"] == setting]
        out.append(f"| **mean of {len(sel)}** | {source} | {setting} | "
                   + " | ".join(f"{np.mean([r[k] for r in sel]):.3f}" if k == "human_f1" else f"{np.mean([r[k] for r in sel]):.1f}" for k in keys)
                   + f" | {np.mean([r['map_2d_px'] for r in sel]):.1f} | {np.mean([r['map_pck5'] for r in sel]):.2f} |")  # fmt: skip
    return "\n".join(out)


if __name__ == "__main__":
    main()
