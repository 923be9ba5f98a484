"""``intertrack recon`` (per-frame points of a sequence) and ``intertrack train hdm``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import tyro

from intertrack.cli.common import save_config
from intertrack.recon.hdm import HDMConfig
from intertrack.recon.hdm_train import HDMTrainConfig
from intertrack.recon.noisy_gt import NoisyGTConfig

__all__ = ["recon", "train_hdm"]

_HDM_DEFAULT = HDMConfig()
_NOISY_DEFAULT = NoisyGTConfig()


def recon(
    sequence: tyro.conf.Positional[Path],
    out: Path,
    source: Literal["hdm", "noisy-gt"] = "hdm",
    steps: int = _HDM_DEFAULT.steps,
    hdm: HDMConfig = _HDM_DEFAULT,
    noisy: NoisyGTConfig = _NOISY_DEFAULT,
    redo: bool = False,
) -> None:
    """Per-frame human and object points of a sequence, written to <out>/recon/points.npz exactly as
    the first stage of `intertrack track` writes them (so a later `intertrack track ... --out <out>`
    reuses them). Needs only the frames, the two masks and K (no GT) for --source hdm.

    Args:
        sequence: an intertrack-seq/1 folder.
        out: run folder.
        source: hdm (HDM from the frames and masks, the packaged weights) or noisy-gt (a benchmark
            source made from the GT).
        steps: stage-1 DDIM steps (same as --hdm.steps).
        hdm: HDM settings (stage 2, point counts, depth source, weights, seed).
        noisy: noisy-gt corruption.
        redo: recompute even when cached.
    """
    from intertrack.pipeline import TrackConfig, run_track

    if steps != _HDM_DEFAULT.steps:
        hdm = dataclasses.replace(hdm, steps=steps)
    cfg = TrackConfig(stages=("recon",), recon=source, hdm=hdm, noisy=noisy, redo=redo)
    save_config(out, "recon", sequence=sequence, source=source, hdm=dataclasses.asdict(hdm), noisy=dataclasses.asdict(noisy))
    run_track(sequence, out, cfg)
    print(f"wrote {out / 'recon' / 'points.npz'}")


def train_hdm(cfg: Annotated["HDMTrainConfig", tyro.conf.arg(name="")]) -> None:
    """Train HDM stage 1 (joint human+object cloud, labels, depth) or stage 2 (the two parts with
    cross-attention) on the train split of a ProciGen-Video dataset, with a held-out curve on the val
    split of --val-data. Resumable: rerun the same command to continue from
    <out>/stage<k>/checkpoint.pt (--minutes stops early and saves). Writes
    <out>/stage<k>/hdm_stage<k>.safetensors (fp16 EMA weights) and <out>/stage<k>/log.jsonl."""
    from intertrack.recon.hdm_train import train_hdm as run

    print(f"wrote {run(cfg)}")
