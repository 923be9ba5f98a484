"""``intertrack recon`` (per-frame points of a sequence), ``intertrack train hdm`` and ``intertrack train depthmaps``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import tyro

from intertrack.cli.common import save_config
from intertrack.models.training import LoopConfig
from intertrack.recon.depthmaps import DepthMapsConfig
from intertrack.recon.depthmaps_train import DepthMapTrainConfig
from intertrack.recon.hdm import HDMConfig
from intertrack.recon.hdm_train import HDM_LOOP, HDMTrainConfig
from intertrack.recon.noisy_gt import NoisyGTConfig

__all__ = ["recon", "train_depthmaps", "train_hdm"]

_HDM_DEFAULT = HDMConfig()
_NOISY_DEFAULT = NoisyGTConfig()
_DEPTHMAPS_DEFAULT = DepthMapsConfig()


def recon(
    sequence: tyro.conf.Positional[Path],
    out: Path,
    recon: Literal["hdm", "depthmaps", "noisy-gt"] = "depthmaps",
    steps: int = _HDM_DEFAULT.steps,
    hdm: HDMConfig = _HDM_DEFAULT,
    depthmaps: DepthMapsConfig = _DEPTHMAPS_DEFAULT,
    noisy: NoisyGTConfig = _NOISY_DEFAULT,
    redo: bool = False,
) -> None:
    """Per-frame human and object points of a sequence, written to <out>/recon/points.npz exactly as
    the first stage of `intertrack track` writes them (so a later `intertrack track ... --out <out>`
    reuses them). Needs only the frames, the two masks and K (no GT) for --recon hdm and depthmaps.

    Args:
        sequence: an intertrack-seq/1 folder.
        out: run folder.
        recon: hdm (HDM from the frames and masks, the packaged weights), depthmaps (front and back
            depth maps from the frames and masks, two network passes a frame) or noisy-gt (a benchmark
            source made from the GT); as `intertrack track --recon`.
        steps: stage-1 DDIM steps (same as --hdm.steps).
        hdm: HDM settings (stage 2, point counts, depth source, weights, seed).
        depthmaps: depth-map model settings (point counts, depth source, amodal pixels, weights).
        noisy: noisy-gt corruption.
        redo: recompute even when cached.
    """
    from intertrack.pipeline import TrackConfig, run_track

    if steps != _HDM_DEFAULT.steps:
        hdm = dataclasses.replace(hdm, steps=steps)
    cfg = TrackConfig(stages=("recon",), recon=recon, hdm=hdm, depthmaps=depthmaps, noisy=noisy, redo=redo)
    save_config(out, "recon", sequence=sequence, recon=recon, hdm=dataclasses.asdict(hdm),
                depthmaps=dataclasses.asdict(depthmaps), noisy=dataclasses.asdict(noisy))  # fmt: skip
    run_track(sequence, out, cfg)
    print(f"wrote {out / 'recon' / 'points.npz'}")


def train_hdm(cfg: Annotated["HDMTrainConfig", tyro.conf.arg(name="")],
              loop: Annotated["LoopConfig", tyro.conf.arg(name="")] = HDM_LOOP) -> None:  # fmt: skip
    """Train HDM stage 1 (joint human+object cloud, labels, depth) or stage 2 (the two parts with
    cross-attention) on the train split of a ProciGen-Video dataset, with a held-out curve on the val
    split of --val-data, with the shared training loop. Resumable: rerun the same command to continue
    from <out>/stage<k>/checkpoint.pt (--minutes stops early and saves). Data-parallel with
    `torchrun --nproc_per_node N --no-python intertrack train hdm ...`. Writes
    <out>/stage<k>/hdm_stage<k>.safetensors (fp16 EMA weights) and <out>/stage<k>/log.jsonl."""
    from intertrack.recon.hdm_train import train_hdm as run

    print(f"wrote {run(cfg, loop)}")


def train_depthmaps(cfg: Annotated["DepthMapTrainConfig", tyro.conf.arg(name="")],
                    loop: Annotated["LoopConfig", tyro.conf.arg(name="")]) -> None:  # fmt: skip
    """Train the depth-map model (front and back depth maps of the human and the object, their amodal
    silhouettes, the crop's depth) on the train split of a ProciGen-Video dataset, with a held-out
    curve on the val split of --val-data. Resumable: rerun the same command to continue from
    <out>/checkpoint.pt (--minutes stops early and saves). Data-parallel with
    `torchrun --nproc_per_node N --no-python intertrack train depthmaps ...` (the same model as one process
    with the same --batch). Writes <out>/depthmaps.safetensors (fp16 EMA weights) and <out>/log.jsonl."""
    from intertrack.recon.depthmaps_train import train_depthmaps as run

    print(f"wrote {run(cfg, loop)}")
