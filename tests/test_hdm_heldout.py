"""The packaged HDM on unseen frames: frame 32 of each of eight ProciGen-Video test sequences (the
three crops and 1,024 GT surface samples per part, tests/data/hdm_heldout.npz, 0.45 MB), so that CI
checks the committed weights with the current code against an untrained model of the same layout."""

from pathlib import Path

import numpy as np
import pytest
import torch

from intertrack.models.hdm import HDMNetConfig, HDMStage1, HDMStage2
from intertrack.models.weights import WEIGHTS_DIR
from intertrack.recon.hdm import load_hdm
from intertrack.recon.hdm_data import HDMCache
from intertrack.recon.hdm_sample import refine_stage2, sample_stage1, split_parts
from intertrack.recon.hdm_train import _fscores

DATA = Path(__file__).parent / "data" / "hdm_heldout.npz"
N = 2048


def _stage1(model, cache, idx):
    view = cache.view(idx, "union")
    gh, go = cache.points(idx, None, None)
    d = torch.cat([gh, go], 1)[..., 2].mean(1)[:, None, None]
    g = torch.Generator().manual_seed(0)
    x, logits, _ = sample_stage1(model, view, N, 10, generator=g)
    ph, po = split_parts(view.to_camera(x), logits, N // 2, g)
    return view, (ph, po), d, (gh, go)


@pytest.fixture(scope="module")
def held_out():
    for stage in (1, 2):
        assert (WEIGHTS_DIR / f"hdm_stage{stage}.safetensors").is_file(), "the packaged HDM weights are missing"
    return HDMCache(DATA)


@pytest.fixture(scope="module")
def packaged_stage1(held_out):
    """The packaged stage 1's weights header and its samples of every held-out frame (:func:`_stage1`:
    seeded), which both tests score: sampled once."""
    model, meta = load_hdm(None, 1)
    return meta, _stage1(model, held_out, np.arange(len(held_out)))


def test_packaged_stage1_beats_an_untrained_model(held_out, packaged_stage1):
    idx = np.arange(len(held_out))
    meta, trained = packaged_stage1
    torch.manual_seed(0)
    untrained = HDMStage1(HDMNetConfig.from_dict(meta["net"])).eval()
    scores = {}
    for name, run in (("trained", trained), ("untrained", _stage1(untrained, held_out, idx))):
        _, (ph, po), d, (gh, go) = run
        scores[name] = _fscores(ph * d, po * d, gh, go)
    assert scores["trained"]["combined"] > scores["untrained"]["combined"] + 0.05, scores
    assert scores["trained"]["human"] > scores["untrained"]["human"] + 0.03, scores


def test_packaged_stage2_improves_on_an_untrained_one(held_out, packaged_stage1):
    idx = np.arange(len(held_out))
    trained, meta = load_hdm(None, 2)
    torch.manual_seed(0)
    untrained = HDMStage2(HDMNetConfig.from_dict(meta["net"])).eval()
    view, parts, d, (gh, go) = packaged_stage1[1]
    views = (held_out.view(idx, "human"), held_out.view(idx, "object"))
    # the mean of three sampler seeds: one seed's combined F scatters by ~0.0035 on these 8 frames
    # (0.102-0.119 over ten seeds; trained ~0.11, untrained ~0.06), too much for one draw against a
    # 0.05 margin
    scores = {}
    for name, model in (("trained", trained), ("untrained", untrained)):
        runs = [_fscores(*(p * d for p in refine_stage2(model, views, view, parts, steps=5,
                                                        generator=torch.Generator().manual_seed(seed))), gh, go)
                for seed in range(3)]  # fmt: skip
        scores[name] = {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}
    assert scores["trained"]["combined"] > scores["untrained"]["combined"] + 0.04, scores
    assert scores["trained"]["combined"] > 1.5 * scores["untrained"]["combined"], scores
