"""The command overview ``intertrack`` and ``intertrack --help`` print, without importing the
commands (their settings import torch; the overview answers at once). ``tests/test_cli_overview.py``
keeps it in step with :data:`intertrack.cli.commands.COMMANDS`."""

from __future__ import annotations

__all__ = ["GROUPS", "overview"]

GROUPS: dict[str, dict[str, str]] = {
    "your videos": {
        "prepare": "a video -> a sequence folder: masks from one box, intrinsics, body landmarks",
        "import-video": "a video with your own per-frame masks -> a sequence folder",
        "import-behave": "one camera of a BEHAVE sequence -> a sequence folder",
        "validate": "check sequence folders and report every problem",
    },
    "tracking": {
        "track": "track the human and the object of a sequence (recon, pose, human, object, joint)",
        "track-dataset": "track every sequence of a dataset (local processes or Ray)",
        "recon": "only the per-frame points of a sequence (hdm, depthmaps or noisy-gt)",
    },
    "evaluation": {
        "eval": "score a run against its sequence's GT (F-scores, Chamfer, rotation error)",
        "explain-metrics": "what an F-score means under each protocol, on a built-in example",
    },
    "synthetic data (ProciGen-Video)": {
        "synth": "generate interaction videos with full 3D GT",
        "synth-summary": "statistics and physical checks of a generated dataset",
        "synth-preview": "contact sheet and GIF of a sequence with its masks",
        "synth-mocap": "retarget the bundled motion capture to Anny",
    },
    "training": {
        "train-depthmaps": "the depth-map model (per-frame points)",
        "train-hdm": "HDM stage 1 or 2 (per-frame points)",
        "train-corrae": "CorrAE (human correspondences)",
        "train-topnet": "TOPNet (object rotations)",
        "train-masks": "the mask network of prepare (person and object masks)",
    },
    "set-up": {
        "info": "versions, caches and available body models",
        "setup-body": "build Anny's caches",
    },
}


def overview() -> str:
    width = max(len(c) for g in GROUPS.values() for c in g)
    lines = ["usage: intertrack COMMAND [OPTIONS]   (two words work too: `intertrack train hdm`)", "",
             "Template-free human-object tracking from one RGB video.", ""]  # fmt: skip
    for group, cmds in GROUPS.items():
        lines.append(f"{group}:")
        lines += [f"  {name:<{width}}  {text}" for name, text in cmds.items()]
        lines.append("")
    lines += ["`intertrack COMMAND --help` lists a command's options. --debug: tracebacks; --verbose: more output.",
              "Docs: the README and docs/ of the source tree."]  # fmt: skip
    return "\n".join(lines)
