"""Training of the mask network (``intertrack train masks``) with the shared loop
(:mod:`intertrack.models.training`: resumable, EMA, held-out curve, data-parallel with ``torchrun``).

Data: each ProciGen-Video clip of the train split is run through ``intertrack prepare`` as a user's
video would be (the defaults, ``--qc warn``, one box around the GT object mask of frame 0 as a user
would draw it, :func:`~intertrack.prepare.hints.box_around`), keeping the pose model's probability
of every frame (:func:`prepare_clip`). So the network learns from the classical steps' real
mistakes: the hand carried along with a held object, thin dark legs lost on a dark floor, a person's
legs behind a table. Each frame's square crop (:func:`~intertrack.prepare.masks_learned.crop_box`
of the prepared masks) gives the inputs and, from the GT masks cropped the same way, the target
class of every crop pixel (:func:`build_mask_cache`).

Loss: cross-entropy of the three classes plus the soft Dice losses of the person and the object.
Augmentation per frame from its seed: left-right mirror, colour gain and offset, grey frames.
Validation (held-out clips of the val split, prepared the same way; EMA weights): the person and
object IoU of the network's masks against the GT in the crop, and of the prepared masks it started
from (``input_iou_*``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from intertrack.data.files import atomic_path
from intertrack.data.sequence import datasets, find_sequences
from intertrack.models.masknet import MaskNet, MaskNetConfig
from intertrack.models.training import LoopConfig, main_process_first, run_training
from intertrack.prepare.masks_learned import crop, crop_box, crop_inputs

__all__ = ["MaskTask", "MaskTrainConfig", "build_mask_cache", "prepare_clip", "train_masks"]

log = logging.getLogger(__name__)

CACHE_VERSION = 1


@dataclass(frozen=True)
class MaskTrainConfig:
    """``intertrack train masks`` settings."""

    data: tuple[Path, ...]
    """ProciGen-Video folder(s) with a train split (``intertrack synth --split train``)."""
    out: Path
    """run folder (prepared clips, crop caches, checkpoint, log.jsonl, masknet.safetensors)."""
    val_data: Path | None = None
    """folder with a val split (default: the first of ``data``)."""
    image_size: int = 128
    """crop size in pixels (the network's input)."""
    width: int = 16
    """channels of the network's first level."""
    levels: int = 4
    """resolution levels of the network below its stride-2 stem."""
    margin: float = 0.12
    """the square crop grown by this fraction of its side on each side (as prepare crops)."""
    person_masks: str = "full+heavy"
    """the pose models of the prepared person masks (``prepare --person-masks``)."""
    colour_aug: bool = True
    """random colour gain and offset per frame."""
    grey_aug: float = 0.2
    """share of frames made grey."""
    flip: bool = True
    """mirror half the frames left-right."""
    dice_weight: float = 0.5
    """weight of each soft Dice loss (person, object) beside the cross-entropy."""


def prepare_clip(seq: Path, dest: Path, person_masks: str = "full+heavy") -> bool:
    """Run ``intertrack prepare`` on the GT sequence ``seq`` (one box around frame 0's object mask,
    ``--qc warn``) and write ``dest`` (.npz): the prepared ``human`` and ``object`` masks (T, H, W)
    bool and the pose model's ``prob`` (T, H, W) uint8 at full size. False (and nothing written)
    where prepare cannot run it (no object in frame 0, nobody found)."""
    from intertrack.body.mediapipe_pose import PoseWorker
    from intertrack.data import read_sequence
    from intertrack.errors import UserError
    from intertrack.prepare.frames import resize_prob
    from intertrack.prepare.hints import box_around
    from intertrack.prepare.masks_human import RecordingSegmenter
    from intertrack.prepare.run import PrepareConfig, person_mask_models, prepare_video

    gt = read_sequence(seq, validate=False)
    m0 = gt.frame(0).object_mask
    if m0.sum() < 30:
        return False
    cfg = PrepareConfig(qc="warn", person_masks=person_masks, learned_masks=False)  # type: ignore[arg-type]
    seg = RecordingSegmenter(PoseWorker(min_detection_confidence=cfg.person_confidence,
                                        mask_models=person_mask_models(cfg.person_masks)))  # fmt: skip
    work = dest.parent / ".work" / dest.stem
    shutil.rmtree(work, ignore_errors=True)
    quiet = logging.getLogger("intertrack.prepare")  # its per-frame warnings are the data here, not news
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        prepare_video(f"{seq}/frames/*/rgb.png", work, box=",".join(map(str, box_around(m0))), fps=gt.meta.fps, K=gt.meta.K,
                      segmenter=seg, config=cfg, progress=False)  # fmt: skip
    except UserError as e:
        log.info("%s: not prepared (%s)", seq, e)
        shutil.rmtree(work, ignore_errors=True)
        return False
    finally:
        quiet.setLevel(level)
    p = read_sequence(work, validate=False)
    W, H = gt.meta.width, gt.meta.height
    arrays = {"human": np.stack([p.frame(i).human_mask for i in range(len(p))]),
              "object": np.stack([p.frame(i).object_mask for i in range(len(p))]),
              "prob": np.stack([resize_prob(f.prob, (W, H)) for f in seg.frames[: len(p)]])}  # fmt: skip
    with atomic_path(dest) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, src=np.array(str(seq)), **arrays)
    shutil.rmtree(work, ignore_errors=True)
    return True


def crop_frame(rgb: np.ndarray, prob: np.ndarray, human: np.ndarray, obj: np.ndarray, size: int, margin: float,
               gt: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray] | None:  # fmt: skip
    """One frame's network inputs (``rgb`` (S, S, 3) uint8, ``masks`` (3, S, S) uint8: probability,
    person, object) and, with ``gt`` (person, object masks), its ``target`` (S, S) uint8 classes;
    None when the frame has no mask at all."""
    box = crop_box(human, obj, prob, margin)
    if box is None:
        return None
    x, masks = crop_inputs(rgb, prob, human, obj, box, size)
    q = lambda a: np.clip(np.round(a), 0, 255).astype(np.uint8)  # noqa: E731
    out = {"rgb": q(x), "masks": q(masks * 255)}
    if gt is not None:
        gh, go = (crop(a.astype(np.float32), box, size) for a in gt)
        out["target"] = np.stack([np.clip(1 - gh - go, 0, 1), gh, go]).argmax(0).astype(np.uint8)
    return out


def build_mask_cache(dataset, split: str, out: str | os.PathLike, *, image_size: int = 128, margin: float = 0.12,
                     person_masks: str = "full+heavy", progress: bool = True) -> list[Path]:  # fmt: skip
    """Prepare every finished sequence of ``dataset/split`` (:func:`prepare_clip`, into
    ``out/prepared``) and cache its crops (:func:`crop_frame`, into ``out/crops<size>``), one file
    per sequence each (``NAME-KEY``, the key from the sequence's path); a file is made once (a
    rerun, or a dataset that grows, costs only the new sequences). Returns the crop files in order."""
    from tqdm import tqdm

    from intertrack.data import read_sequence

    seqs = find_sequences(dataset, split)
    if not seqs:
        raise FileNotFoundError(f"{', '.join(map(str, datasets(dataset)))} ({split} split): no finished sequences")
    out = Path(out)
    (out / "prepared").mkdir(parents=True, exist_ok=True)
    (out / f"crops{image_size}").mkdir(parents=True, exist_ok=True)
    files = []
    for s in tqdm(seqs, desc=f"masks {split}: prepare and crop", disable=not progress, unit="clip"):
        # the key in every name: two datasets may hold a sequence of the same name, and a clip
        # prepared once keeps its file whatever datasets are given with it later
        key = hashlib.sha1(json.dumps({"sequence": str(s.resolve()), "person_masks": person_masks}).encode()).hexdigest()[:12]
        stem = f"{s.name}-{key}"
        prep = out / "prepared" / f"{stem}.npz"
        skip = out / "prepared" / f"{stem}.skip"
        if not prep.is_file() and not skip.is_file():
            if not prepare_clip(s, prep, person_masks):
                skip.write_text("prepare could not run this clip\n")
        if not prep.is_file():
            continue
        ckey = f"{key}-{CACHE_VERSION}-{image_size}-{margin}"
        f = out / f"crops{image_size}" / f"{stem}.npz"
        if f.is_file():
            with np.load(f) as z:
                if str(z["key"]) == ckey:
                    files.append(f)
                    continue
        gt = read_sequence(s, validate=False)
        rows: dict[str, list] = {"rgb": [], "masks": [], "target": []}
        with np.load(prep) as z:
            hum, obj, prob = z["human"], z["object"], z["prob"]
        for i in range(min(len(gt), len(hum))):
            fr = gt.frame(i)
            c = crop_frame(fr.rgb, prob[i] / 255.0, hum[i], obj[i], image_size, margin, (fr.human_mask, fr.object_mask))
            if c is not None:
                for k in rows:
                    rows[k].append(c[k])
        if not rows["rgb"]:
            continue
        with atomic_path(f) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, key=np.array(ckey), name=np.array(s.name), **{k: np.stack(v) for k, v in rows.items()})
        files.append(f)
    return files


class MaskCache:
    """Crop files of :func:`build_mask_cache` in memory."""

    def __init__(self, files: list[Path]):
        if not files:
            raise ValueError("no cache files")
        cols: dict[str, list] = {"rgb": [], "masks": [], "target": []}
        self.names = []
        for f in files:
            with np.load(f) as z:
                for k in cols:
                    cols[k].append(z[k])
                self.names.append(str(z["name"]))
        self.rgb, self.masks, self.target = (np.concatenate(cols[k]) for k in ("rgb", "masks", "target"))

    def __len__(self) -> int:
        return len(self.rgb)

    def batch(self, idx: np.ndarray, flip: np.ndarray | None = None) -> tuple[torch.Tensor, ...]:
        """(rgb (B, 3, S, S) in [0, 1], masks (B, 3, S, S) in [0, 1], target (B, S, S) long)."""
        rgb = torch.from_numpy(self.rgb[idx]).permute(0, 3, 1, 2).float() / 255
        masks = torch.from_numpy(self.masks[idx]).float() / 255
        target = torch.from_numpy(self.target[idx]).long()
        if flip is not None and flip.any():
            f = torch.from_numpy(flip)
            rgb[f], masks[f], target[f] = rgb[f].flip(-1), masks[f].flip(-1), target[f].flip(-1)
        return rgb, masks, target


def mask_loss(logits: torch.Tensor, target: torch.Tensor, dice_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """Cross-entropy of the classes plus ``dice_weight`` x the soft Dice loss of the person and the object."""
    ce = F.cross_entropy(logits, target)
    p = logits.softmax(1)
    parts = {"ce": ce.item()}
    total = ce
    for c, name in ((1, "person"), (2, "object")):
        t = (target == c).float()
        inter, denom = (p[:, c] * t).sum((1, 2)), (p[:, c] + t).sum((1, 2))
        dice = (1 - (2 * inter + 1) / (denom + 1)).mean()
        parts[f"dice_{name}"] = dice.item()
        total = total + dice_weight * dice
    return total, parts


class MaskTask:
    """The mask network as a :class:`intertrack.models.training.TrainTask`."""

    name = "masknet"

    def __init__(self, cfg: MaskTrainConfig, *, progress: bool = True):
        self.cfg = cfg
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        data = datasets(cfg.data)
        kw = {"image_size": cfg.image_size, "margin": cfg.margin, "person_masks": cfg.person_masks, "progress": progress}
        self.train = MaskCache(build_mask_cache(data, "train", out / "train", **kw))
        self.val = MaskCache(build_mask_cache(cfg.val_data or data[0], "val", out / "val", **kw))
        self.net_cfg = MaskNetConfig(image_size=cfg.image_size, width=cfg.width, levels=cfg.levels)

    def build_model(self) -> MaskNet:
        return MaskNet(self.net_cfg)

    def train_size(self) -> int:
        return len(self.train)

    def make_batch(self, indices: np.ndarray, seeds: np.ndarray):
        rngs = [np.random.default_rng(int(s)) for s in seeds]
        flip = np.array([self.cfg.flip and r.random() < 0.5 for r in rngs])
        rgb, masks, target = self.train.batch(indices, flip)
        if self.cfg.colour_aug:
            gain = torch.as_tensor(np.stack([r.uniform(0.75, 1.25, 3) for r in rngs]), dtype=torch.float32)
            bias = torch.as_tensor(np.array([r.uniform(-0.1, 0.1) for r in rngs]), dtype=torch.float32)
            rgb = (rgb * gain[:, :, None, None] + bias[:, None, None, None]).clamp(0, 1)
        grey = torch.as_tensor(np.array([r.random() < self.cfg.grey_aug for r in rngs]))
        if grey.any():
            w = torch.tensor([0.299, 0.587, 0.114])
            rgb[grey] = (rgb[grey] * w[None, :, None, None]).sum(1, keepdim=True).expand(-1, 3, -1, -1)
        return rgb, masks, target

    def loss(self, model, batch, device: str):
        rgb, masks, target = (t.to(device) for t in batch)
        logits = model(rgb, masks[:, 0], masks[:, 1], masks[:, 2])
        return mask_loss(logits, target, self.cfg.dice_weight)

    @torch.no_grad()
    def validate(self, model, device: str) -> dict[str, float]:
        model = model.to(device).eval()
        inter, union, inter0, union0 = (np.zeros((len(self.val), 2)) for _ in range(4))
        for a in range(0, len(self.val), 32):
            idx = np.arange(a, min(a + 32, len(self.val)))
            rgb, masks, target = self.val.batch(idx)
            pred = model(rgb.to(device), *(masks[:, k].to(device) for k in range(3))).argmax(1).cpu()
            for c in (1, 2):
                t, p, p0 = target == c, pred == c, masks[:, c] > 0.5
                inter[idx, c - 1], union[idx, c - 1] = (t & p).sum((1, 2)).numpy(), (t | p).sum((1, 2)).numpy()
                inter0[idx, c - 1], union0[idx, c - 1] = (t & p0).sum((1, 2)).numpy(), (t | p0).sum((1, 2)).numpy()
        res = {}
        for c, name in enumerate(("person", "object")):
            ok = union[:, c] > 0
            res[f"iou_{name}"] = round(float(np.mean(inter[ok, c] / union[ok, c])), 4)
            ok0 = union0[:, c] > 0
            res[f"input_iou_{name}"] = round(float(np.mean(inter0[ok0, c] / union0[ok0, c])), 4)
        return res

    def metadata(self) -> dict:
        return {"model": "masknet", "net": self.net_cfg.to_dict(), "train_frames": len(self.train),
                "sequences": self.train.names, "data": {k: str(v) for k, v in asdict(self.cfg).items()}}  # fmt: skip


def train_masks(cfg: MaskTrainConfig, loop: LoopConfig | None = None, *, progress: bool = True) -> Path:
    """Train the mask network with the shared loop's settings ``loop``; returns the path of its EMA weights."""
    loop = loop or LoopConfig()
    with main_process_first(loop.device) as ctx:  # rank 0 prepares and caches, the others then read them
        task = MaskTask(cfg, progress=progress and ctx.main)
    return run_training(task, loop, cfg.out, progress=progress)
