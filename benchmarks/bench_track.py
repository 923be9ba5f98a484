"""The whole tracker on ProciGen-Video test sequences (noisy-gt per-frame points):

- object / combined / human F@1cm (normalized protocol) of the track vs its input points, per
  category and mean, and the same under the other protocols (means);
- object rotation error (cm, the paper's Chamfer form; degrees): TOPNet per frame (window 1, no
  attention), TOPNet without human features, TOPNet (each fed the tracked body), and the rotations
  after the object and joint stages;
- template mode (the GT mesh as the template) vs template-free;
- seconds per stage.

Run: ``python benchmarks/bench_track.py --dataset DS [--sequences N]`` with DS from
``intertrack synth --out DS --split test --sequences 10 --seed 1``. Writes
``runs/bench_track/results.{json,md}`` and writes the per-stage timings into docs/results.md.
``--recon hdm`` tracks HDM's per-frame points instead (runs in ``<out>/<seq>/hdm``; the "input" columns
are then HDM per frame: the paper's main comparison). ``--preset-sequence NAME`` also runs ``--preset paper`` on that sequence and reports the time ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np

from intertrack.configs import apply_preset
from intertrack.data.sequence import find_sequences, read_sequence
from intertrack.eval.protocols import PROTOCOLS
from intertrack.eval.track import rotation_errors
from intertrack.models.weights import WEIGHTS_DIR
from intertrack.pipeline import TrackConfig, height_prior_weight, run_track, write_recon_stage
from intertrack.recon.depthmaps import DepthMapsConfig
from intertrack.recon.hdm import HDMConfig
from intertrack.recon.points import PointsSeq

from common import gt_reference_depths, record

ABLATION = {"per-frame (window 1, no attention)": ("topnet_frame", 1), "w/o human features": ("topnet_nohuman", 64),
            "TOPNet": ("topnet", 64)}  # fmt: skip


def _template(seq_dir: Path, dest: Path) -> Path:
    import trimesh

    gt = read_sequence(seq_dir).gt_object()
    dest.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(gt.canonical_vertices, gt.faces, process=False).export(dest)
    return dest


def _rotation_ablation(seq_dir: Path, run: Path) -> dict:
    from intertrack.object.rotation import estimate_rotations
    from intertrack.structures.body import BodyParams

    seq = read_sequence(seq_dir)
    gt = seq.gt_object()
    with np.load(run / "human/track.npz") as h, np.load(run / "object/track.npz") as o:
        body = BodyParams.from_numpy(h, "param_")
        vis = o["visibility"]
    out = {}
    for name, (w, window) in ABLATION.items():
        path = WEIGHTS_DIR / f"{w}.safetensors"
        if path.is_file():
            R = estimate_rotations(seq, body, vis, weights=path, window=window)
            out[name] = rotation_errors(R, gt.R, gt.canonical_vertices)
    return out


def _rescaled_recon(seq: Path, learned_run: Path, run: Path, cfg: TrackConfig) -> None:
    """``run``'s recon stage: ``learned_run``'s points at the GT depth of every frame."""
    src = learned_run / "recon" / "points.npz"
    if not src.is_file():
        raise SystemExit(f"--rescale-from: {src} missing (run the learned-depth benchmark first)")
    points = PointsSeq.load(src)
    s = read_sequence(seq)
    write_recon_stage(run, seq, cfg, points.at_depths(gt_reference_depths(cfg.recon, s)))


def _run(seq: Path, run: Path, cfg: TrackConfig, reuse: bool) -> dict:
    if reuse and (run / "metrics.json").is_file() and (run / "joint" / "track.npz").is_file():
        return json.loads((run / "metrics.json").read_text())
    return run_track(seq, run, cfg)


def _f(m: dict, run: str, part: str, protocol: str = "normalized") -> float:
    return m[run][protocol][part]["fscore@0.01"]


def _overrides(settings, items: list[str], flag: str) -> dict:
    """``FIELD=VALUE`` items as typed overrides of the dataclass ``settings`` (booleans, integers for
    integer fields and for fields that default to None given an integer, floats otherwise)."""
    out = {}
    fields = {f.name for f in dataclasses.fields(settings)}
    for item in items:
        key, _, value = item.partition("=")
        if key not in fields:
            raise SystemExit(f"{flag}: {type(settings).__name__} has no field {key!r}")
        default = getattr(settings, key)
        integral = (isinstance(default, int) and not isinstance(default, bool)) or (default is None and value.lstrip("-").isdigit())
        out[key] = (value.lower() in ("1", "true", "yes") if isinstance(default, bool)
                    else int(value) if integral else float(value))  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--sequences", type=int, default=None)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_track"))
    ap.add_argument("--no-template", action="store_true", help="skip the template-mode runs")
    ap.add_argument("--preset-sequence", default=None, help="also run --preset paper on this sequence")
    ap.add_argument("--reuse", action="store_true", help="read the metrics.json of finished runs instead of re-running")
    ap.add_argument("--recon", choices=("noisy-gt", "hdm", "depthmaps"), default="noisy-gt", help="per-frame points to track")
    ap.add_argument("--hdm-depth", "--depth", choices=("learned", "gt"), default="learned", dest="hdm_depth",
                    help="the learned sources' metric depth (hdm, depthmaps): their learned head, or the GT's (the paper's "
                         "BEHAVE setting: GT centre and scale)")  # fmt: skip
    ap.add_argument("--human-steps", type=int, default=None, help="the human stage's steps (default: the source's default)")
    ap.add_argument("--skip", type=int, default=0, help="leave out the first K sequences (to split a run over processes)")
    ap.add_argument("--protocols", default=",".join(PROTOCOLS), help="comma-separated protocols to score (default: all four)")
    ap.add_argument("--rescale-from", default=None, metavar="RUN_NAME",
                    help="with --depth gt: the recon stage is <out>/<seq>/RUN_NAME's (a learned-depth run of the same "
                         "source and settings) moved to the GT depth per frame, which is what --depth gt computes "
                         "(tests/test_recon.py checks it), instead of reconstructing again")  # fmt: skip
    ap.add_argument("--person-height", default=None,
                    help="a known person height for every sequence: gt (each GT body's) or metres (docs/tracking.md, 'A known height')")
    ap.add_argument("--height-prior-weight", type=float, default=TrackConfig.height_prior_weight,
                    help="with no --person-height and a learned depth: the population height prior's weight (0: off; "
                         "default: the recon source's, intertrack.pipeline.DEFAULT_HEIGHT_PRIOR_WEIGHT)")
    ap.add_argument("--human-opt", action="append", default=[], metavar="FIELD=VALUE",
                    help="set a field of the human optimisation's settings (HumanOptConfig), e.g. fit_shape=true; repeatable")
    ap.add_argument("--object-opt", action="append", default=[], metavar="FIELD=VALUE",
                    help="set a field of the object optimisation's settings (ObjectOptConfig), e.g. silhouette_weight=0.01; "
                         "repeatable (the plain run's recon, pose and human stages are reused)")  # fmt: skip
    args = ap.parse_args()
    height = None if args.person_height is None else (args.person_height if args.person_height == "gt" else float(args.person_height))
    seqs = find_sequences(args.dataset, args.split)[: args.sequences][args.skip :]
    if not seqs:
        raise SystemExit(f"no {args.split} sequences in {args.dataset}")
    rows = []
    t_start = time.time()
    base = TrackConfig(recon=args.recon, overlay=False, recording=False, hdm=HDMConfig(depth=args.hdm_depth),
                       depthmaps=DepthMapsConfig(depth=args.hdm_depth), person_height=height,
                       height_prior_weight=args.height_prior_weight,
                       protocols=tuple(p for p in args.protocols.split(",") if p))  # fmt: skip
    if args.human_steps is not None:
        base = dataclasses.replace(base, human=dataclasses.replace(base.human, opt=dataclasses.replace(base.human.opt, steps=args.human_steps)))
    human_opt = _overrides(base.human.opt, args.human_opt, "--human-opt")
    if human_opt:
        base = dataclasses.replace(base, human=dataclasses.replace(base.human, opt=dataclasses.replace(base.human.opt, **human_opt)))
    object_opt = _overrides(base.object.opt, args.object_opt, "--object-opt")
    if object_opt:
        base = dataclasses.replace(base, object=dataclasses.replace(base.object, opt=dataclasses.replace(base.object.opt, **object_opt)))
    run_name = "default" if args.recon == "noisy-gt" else args.recon + ("-gtdepth" if args.hdm_depth == "gt" else "")
    run_name += "" if args.human_steps is None else f"-human{args.human_steps}"
    run_name += "".join(f"-{k}-{v}" for k, v in human_opt.items())
    plain_name = run_name  # the run without a height or object settings: its recon, pose and human stages are the same
    run_name += "".join(f"-object-{k}-{v}" for k, v in object_opt.items())
    run_name += "" if height is None else f"-height-{height}"
    prior = height is None and args.recon != "noisy-gt" and args.hdm_depth == "learned"  # the height prior applies
    run_name += f"-hpw{args.height_prior_weight:g}" if prior and args.height_prior_weight is not None else ""
    if args.rescale_from and (args.hdm_depth != "gt" or args.recon == "noisy-gt"):
        raise SystemExit("--rescale-from needs --depth gt and --recon hdm or depthmaps")
    for seq in seqs:
        run = args.out / seq.name / run_name
        if args.rescale_from and not (run / "recon" / "points.npz").is_file():
            _rescaled_recon(seq, args.out / seq.name / args.rescale_from, run, base)
        plain = args.out / seq.name / plain_name
        for stage in ("recon", "pose", "human") if run != plain and (plain / "human" / "stage.json").is_file() else ():
            if not (run / stage).exists():  # the same settings up to the height: the cached stages serve
                shutil.copytree(plain / stage, run / stage)
        m = _run(seq, run, base, args.reuse)
        row = {"seq": seq.name, "category": read_sequence(seq).meta.category, "metrics": m}
        if not args.no_template:
            trun = args.out / seq.name / "template"
            for stage in ("recon", "human"):  # same settings: reuse the cached stages
                if not (trun / stage).exists():
                    shutil.copytree(run / stage, trun / stage)
            tcfg = dataclasses.replace(base, object=dataclasses.replace(base.object, template=_template(seq, trun / "template.ply")),
                                       protocols=("normalized",))  # fmt: skip
            row["template"] = _run(seq, trun, tcfg, args.reuse)
        rows.append(row)
        print(f"{seq.name}: object F@1cm {_f(m, 'input_points', 'object'):.3f} -> {_f(m, 'tracked', 'object'):.3f}, "
              f"combined {_f(m, 'input_points', 'combined'):.3f} -> {_f(m, 'tracked', 'combined'):.3f}  "
              f"({time.time() - t_start:.0f} s)", flush=True)

    for seq, row in zip(seqs, rows, strict=True):  # after all runs: the ablation weights may have come meanwhile
        row["rotation_ablation"] = _rotation_ablation(seq, args.out / seq.name / run_name)

    def mean(key) -> float:
        return float(np.mean([key(r) for r in rows]))

    source = args.recon + (" (GT depth)" if args.recon != "noisy-gt" and args.hdm_depth == "gt" else "")
    source += "" if args.human_steps is None else f", {args.human_steps} human steps"
    source += "" if height is None else f", person height {height}"
    source += f", height prior weight {height_prior_weight(base):g}" if prior else ""
    source += "".join(f", human {k} {v}" for k, v in human_opt.items()) + "".join(f", object {k} {v}" for k, v in object_opt.items())
    lines = [f"Tracking {len(rows)} ProciGen-Video {args.split} sequences from {source} points (F@1cm, normalized protocol)", "",
             "| sequence | object input | object track | combined input | combined track | human input | human track |"
             + (" object template | combined template |" if not args.no_template else ""),
             "|---|---|---|---|---|---|---|" + ("---|---|" if not args.no_template else "")]  # fmt: skip
    for r in rows:
        m = r["metrics"]
        line = (f"| {r['seq']} | {_f(m, 'input_points', 'object'):.3f} | {_f(m, 'tracked', 'object'):.3f} | "
                f"{_f(m, 'input_points', 'combined'):.3f} | {_f(m, 'tracked', 'combined'):.3f} | "
                f"{_f(m, 'input_points', 'human'):.3f} | {_f(m, 'tracked', 'human'):.3f} |")  # fmt: skip
        if "template" in r:
            line += f" {_f(r['template'], 'tracked', 'object'):.3f} | {_f(r['template'], 'tracked', 'combined'):.3f} |"
        lines.append(line)
    cols = [("input_points", "object"), ("tracked", "object"), ("input_points", "combined"), ("tracked", "combined"),
            ("input_points", "human"), ("tracked", "human")]  # fmt: skip
    line = "| **mean** | " + " | ".join(f"{mean(lambda r, a=a, b=b: _f(r['metrics'], a, b)):.3f}" for a, b in cols) + " |"
    if not args.no_template:
        line += " " + " | ".join(f"{mean(lambda r, b=b: _f(r['template'], 'tracked', b)):.3f}" for b in ("object", "combined")) + " |"
    lines.append(line)
    lines += ["", "Means under every protocol (F@1cm; Procrustes and metric thresholds in metres):", "",
              "| protocol | object input | object track | combined input | combined track | human input | human track |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for p in base.protocols:
        lines.append(f"| {p} | " + " | ".join(f"{mean(lambda r, a=a, b=b, p=p: _f(r['metrics'], a, b, p)):.3f}" for a, b in cols) + " |")
    lines += ["", "Object rotation error (Chamfer cm / degrees, mean over frames and sequences; TOPNet rows fed the tracked body):", "",
              "| estimator | Chamfer (cm) | degrees |", "|---|---|---|"]  # fmt: skip
    for name in ABLATION:
        if all(name in r["rotation_ablation"] for r in rows):
            lines.append(f"| {name} | {mean(lambda r, n=name: r['rotation_ablation'][n]['chamfer_cm']):.2f} | "
                         f"{mean(lambda r, n=name: r['rotation_ablation'][n]['degrees']):.1f} |")
    for key, label in (("object_stage", "after the object stage"), ("tracked", "after the joint stage (final)")):
        if all(key in r["metrics"].get("rotation", {}) for r in rows):
            lines.append(f"| {label} | {mean(lambda r, k=key: r['metrics']['rotation'][k]['chamfer_cm']):.2f} | "
                         f"{mean(lambda r, k=key: r['metrics']['rotation'][k]['degrees']):.1f} |")
    stages = ("recon", "human", "object", "joint")
    secs = {s: mean(lambda r, s=s: r["metrics"]["stage_seconds"].get(s, 0.0)) for s in stages}
    lines += ["", "Seconds per stage (mean per sequence): " + ", ".join(f"{s} {secs[s]:.1f}" for s in stages)
              + f", total {sum(secs.values()):.1f}"]  # fmt: skip
    nf = rows[0]["metrics"]["num_frames"]
    rec = [(f"track stage {s}", f"{nf} frames, {source}, default preset, mean of {len(rows)} {args.split} seqs", secs[s] * 1000, None)
           for s in stages]  # fmt: skip
    if args.preset_sequence:
        seq = next(s for s in seqs if s.name == args.preset_sequence)
        prun = args.out / seq.name / "paper"
        for stage in ("recon",):
            if not (prun / stage).exists():
                shutil.copytree(args.out / seq.name / run_name / stage, prun / stage)
        t0 = time.time()
        pm = run_track(seq, prun, dataclasses.replace(apply_preset(base, "paper"), recon=base.recon, hdm=base.hdm))  # the same points
        paper_s = time.time() - t0
        dm = next(r for r in rows if r["seq"] == seq.name)["metrics"]
        fast_s = sum(dm["stage_seconds"].get(s, 0.0) for s in ("human", "object", "joint"))
        paper_s = sum(pm["stage_seconds"].get(s, 0.0) for s in ("human", "object", "joint"))
        lines += ["", f"`--preset paper` vs default on {seq.name} (human + object + joint stages):", "",
                  "| preset | seconds | object F@1cm | combined F@1cm | human F@1cm |", "|---|---|---|---|---|",
                  f"| default | {fast_s:.0f} | {_f(dm, 'tracked', 'object'):.3f} | {_f(dm, 'tracked', 'combined'):.3f} | {_f(dm, 'tracked', 'human'):.3f} |",
                  f"| paper | {paper_s:.0f} | {_f(pm, 'tracked', 'object'):.3f} | {_f(pm, 'tracked', 'combined'):.3f} | {_f(pm, 'tracked', 'human'):.3f} |",
                  "", f"time ratio paper / default: {paper_s / fast_s:.1f}x"]  # fmt: skip
        rec.append(("track human+object+joint: default vs --preset paper", f"{seq.name}", fast_s * 1000, paper_s * 1000))
    table = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.md").write_text(table + "\n")
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    print(table)
    record(rec)


if __name__ == "__main__":
    main()
