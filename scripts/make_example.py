"""Build a bundled example clip (what `make demo` tracks) from a generated ProciGen-Video sequence:
its frames as an H.264 video, its ground truth for scoring, and the box and intrinsics a user
would give `intertrack prepare`.

    intertrack synth --out DS --sequences 2 --categories box,backpack --frames 48 --seed 5
    python scripts/make_example.py DS/train/00001_backpack_carry --out examples/backpack_carry \
        --synth-command "intertrack synth --out DS --sequences 2 --categories box,backpack --frames 48 --seed 5"

Writes OUT/clip.mp4, OUT/gt/*.npz (the sequence's GT arrays, compressed), OUT/example.json (box of the
object's mask on frame 0 with a margin, K, fps, category, how it was made, licences).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from intertrack.data.sequence import read_sequence
from intertrack.ops.crop import mask_box


def object_box(mask: np.ndarray, margin: float) -> list[int]:
    """x, y, w, h of ``mask``'s bounding box grown by ``margin`` of its size on every side, inside the image."""
    box = mask_box(mask, min_pixels=1)
    if box is None:
        raise SystemExit("the object is not visible on frame 0: pick another sequence")
    x0, y0, x1, y1 = (float(b) for b in box)
    mx, my = margin * (x1 - x0), margin * (y1 - y0)
    h, w = mask.shape
    x0, y0 = max(0.0, x0 - mx), max(0.0, y0 - my)
    x1, y1 = min(float(w), x1 + mx), min(float(h), y1 + my)
    return [round(x0), round(y0), round(x1 - x0), round(y1 - y0)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path, help="a generated sequence folder (intertrack synth)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--margin", type=float, default=0.1, help="box margin, a fraction of the mask's box")
    ap.add_argument("--crf", type=int, default=18, help="H.264 quality (lower: better, larger)")
    ap.add_argument("--synth-command", default="", help="the intertrack synth command that made the sequence")
    args = ap.parse_args()
    import imageio.v3 as iio

    seq = read_sequence(args.sequence)
    if not seq.has_gt:
        raise SystemExit(f"{args.sequence}: no ground truth (gt/human.npz, gt/object.npz)")
    args.out.mkdir(parents=True, exist_ok=True)
    frames = np.stack([seq.frame(i).rgb for i in range(len(seq))])
    # macro_block_size 1: keep the frame size (K and the GT refer to it); yuv420p needs even sides
    iio.imwrite(args.out / "clip.mp4", frames, fps=seq.meta.fps, codec="libx264", macro_block_size=1,
                output_params=["-crf", str(args.crf)])  # fmt: skip
    gt = args.out / "gt"
    if gt.exists():
        shutil.rmtree(gt)
    gt.mkdir()
    for f in sorted((seq.root / "gt").glob("*.npz")):  # the same arrays, compressed
        with np.load(f) as z:
            np.savez_compressed(gt / f.name, **{k: z[k] for k in z.files})
    meta = json.loads((seq.root / "sequence.json").read_text())
    K = np.asarray(seq.camera.K, np.float64)
    example = {
        "video": "clip.mp4",
        "frames": len(seq),
        "fps": seq.meta.fps,
        "size": [seq.meta.width, seq.meta.height],
        "K": f"{K[0, 0]:.4f},{K[1, 1]:.4f},{K[0, 2]:.4f},{K[1, 2]:.4f}",
        "box": ",".join(str(v) for v in object_box(seq.frame(0).object_mask, args.margin)),
        "category": meta.get("category", "unknown"),
        "made_by": [args.synth_command, f"python scripts/make_example.py SEQ --out {args.out}"],
        "generator_version": meta.get("generator"),
        "object": {"id": meta.get("object_id"), "licence": meta.get("licence"), "attribution": meta.get("attribution")},
        "mocap": meta.get("mocap"),
        "light": meta.get("light"),
        "room": (meta.get("room") or {}).get("licences"),
    }
    (args.out / "example.json").write_text(json.dumps(example, indent=1) + "\n")
    size = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
    print(f"wrote {args.out} ({size / 1e6:.1f} MB): box {example['box']}, K {example['K']}")


if __name__ == "__main__":
    main()
