"""``intertrack train topnet``: train the temporal object-rotation network."""

from __future__ import annotations

from typing import Annotated

import tyro

from intertrack.object.topnet_train import TopNetTrainConfig

__all__ = ["train_topnet"]


def train_topnet(cfg: Annotated["TopNetTrainConfig", tyro.conf.arg(name="")]) -> None:
    """Train TOPNet (object crops + human pose + visibility -> per-frame object rotation) on the
    train split of a ProciGen-Video dataset, with a held-out curve on the val split of --val-data.
    Resumable: rerun the same command to continue from <out>/checkpoint.pt (--minutes stops early
    and saves). Writes <out>/topnet.safetensors (fp16) and <out>/log.jsonl."""
    from intertrack.object.topnet_train import train_topnet as run

    path = run(cfg)
    print(f"wrote {path}")
