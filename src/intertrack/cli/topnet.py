"""``intertrack train topnet``: train the temporal object-rotation network."""

from __future__ import annotations

from typing import Annotated

import tyro

from intertrack.models.training import LoopConfig
from intertrack.object.topnet_train import TOPNET_LOOP, TopNetTrainConfig

__all__ = ["train_topnet"]


def train_topnet(cfg: Annotated["TopNetTrainConfig", tyro.conf.arg(name="")],
                 loop: Annotated["LoopConfig", tyro.conf.arg(name="")] = TOPNET_LOOP) -> None:  # fmt: skip
    """Train TOPNet (object crops + human pose + visibility -> per-frame object rotation) on the
    train split of a ProciGen-Video dataset, with a held-out curve on the val split of --val-data,
    with the shared training loop. Resumable: rerun the same command to continue from
    <out>/checkpoint.pt (--minutes stops early and saves). Data-parallel with
    `torchrun --nproc_per_node N --no-python intertrack train topnet ...`. Writes <out>/topnet.safetensors
    (fp16) and <out>/log.jsonl."""
    from intertrack.object.topnet_train import train_topnet as run

    path = run(cfg, loop)
    print(f"wrote {path}")
