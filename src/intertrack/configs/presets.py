"""Presets of ``intertrack track``: ``fast`` (the defaults: the human, object and joint stages of
a 64-frame sequence in about a minute and a half on noisy-gt's points, about four minutes on HDM's,
on one core of a 2-core CPU) and ``paper`` (the paper's and the release's step counts, point
counts, batch sizes and learning rates: hours on a CPU, as the paper's take hours on an A40).

| setting | fast | paper |
|---|---|---|
| per-frame points (``--recon``) | depthmaps | hdm (the paper's point diffusion) |
| human optimisation steps | at most 200 on the depth maps' and noisy-gt's points, 1,000 on HDM's (``pipeline.DEFAULT_HUMAN_STEPS``), fewer once the loss flattens (``stop_tol``) | 5,000 (release: main_humopt), all of them |
| object steps / window / canonical points / lr | 300 / 64 / 2,048 / 3e-3 | 16,000 / 64 / 8,192 / 6e-4 |
| object silhouette size | 112 px | 224 px (release: 224) |
| object silhouette weight | 3e-2 on the depth maps' points, 1e-3 on HDM's and noisy-gt's (``pipeline.DEFAULT_OBJECT_SILHOUETTE_WEIGHT``) | 1e-3 |
| joint steps / lr human / lr object | 100 / 3e-3 / 2e-3 | 2,500 / 1e-3 / 6e-4 |
| ours, not in the paper: human silhouette term, HDM silhouette snapping | on | off |
| ours, not in the paper: human scale prior (``pipeline.DEFAULT_SCALE_WEIGHT``) | 100 on HDM's points, 0 on noisy-gt's | 0 |
| ours, not in the paper: MediaPipe heading cue (``--heading mediapipe``) | off | off |
| ours, not in the paper: MediaPipe body landmarks (``--landmarks``) | mediapipe | off |
| ours, not in the paper: the body shape optimised with the poses (``--human.fit-shape``) | on | off |
| ours, not in the paper: population height prior on a learned depth (``--height-prior-weight``) | 0 on the depth maps' points, 0.5 on HDM's (``pipeline.DEFAULT_HEIGHT_PRIOR_WEIGHT``) | 0 |
| ours, not in the paper: the canonical object fused from every visible frame's points (``--object.fuse-support``) | 0.1 | 0 (the most visible frame's points) |
| ours, not in the paper: the canonical object carved by the masks (``--object.carve-outside``) | 0.1 | 0 |

A preset applies first and every option given explicitly wins over it, an option set to the fast
preset's value too: ``intertrack track SEQ --out RUN --preset paper --object.steps 300`` runs 300
object steps with the paper's other settings. The command line does it by reading ``--preset`` first
and making the preset's values the defaults of the other options
(:meth:`intertrack.cli.commands.TrackOptions.from_preset`); from Python, :func:`apply_preset` first,
then change what you want (``dataclasses.replace``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["PRESETS", "apply_preset"]

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "fast": {},
    "paper": {
        "": {"recon": "hdm", "height_prior_weight": 0.0},
        "human": {"landmarks": "off"},
        "human.opt": {"steps": 5000, "stop_tol": 0.0, "silhouette_weight": 0.0, "scale_weight": 0.0, "fit_shape": False},
        "hdm": {"snap": False},
        "object.opt": {"steps": 16000, "window": 64, "num_points": 8192, "target_points": 8192, "lr": 6e-4,
                       "render_size": 224, "silhouette_weight": 1e-3, "fuse_support": 0.0, "carve_outside": 0.0},
        "joint": {"steps": 2500, "lr_human": 1e-3, "lr_object": 6e-4},
    },
}


def _replace_path(obj, path: list[str], values: dict[str, Any]):
    if not path:
        return dataclasses.replace(obj, **values)
    head, *rest = path
    return dataclasses.replace(obj, **{head: _replace_path(getattr(obj, head), rest, values)})


def apply_preset(cfg, name: str):
    """``cfg`` (a :class:`~intertrack.pipeline.TrackConfig`) with every setting that preset ``name``
    names set to the preset's value, whatever ``cfg`` had there; the other settings are ``cfg``'s.
    Apply it first and change settings afterwards: ``dataclasses.replace(apply_preset(TrackConfig(),
    "paper"), recon="noisy-gt")`` is the paper preset on noisy-gt's points. ``fast`` (the defaults)
    changes nothing."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    for path, values in PRESETS[name].items():
        cfg = _replace_path(cfg, [p for p in path.split(".") if p], values)  # "": TrackConfig's own fields
    return cfg
