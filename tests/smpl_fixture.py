"""A synthetic model file in SMPL's format (random numbers on a plausible skeleton), made by the tests."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
SMPL_JOINT_POS = np.array([
    [0, 0, 0], [0.08, -0.08, 0], [-0.08, -0.08, 0], [0, 0.1, 0], [0.1, -0.45, 0], [-0.1, -0.45, 0],
    [0, 0.25, 0], [0.1, -0.85, -0.03], [-0.1, -0.85, -0.03], [0, 0.3, 0], [0.12, -0.9, 0.1],
    [-0.12, -0.9, 0.1], [0, 0.5, 0], [0.07, 0.42, 0], [-0.07, 0.42, 0], [0, 0.6, 0.02],
    [0.17, 0.43, 0], [-0.17, 0.43, 0], [0.43, 0.43, 0], [-0.43, 0.43, 0], [0.68, 0.43, 0],
    [-0.68, 0.43, 0], [0.76, 0.43, 0], [-0.76, 0.43, 0],
])  # fmt: skip


def _hand(side: float, wrist: int) -> tuple[list[int], np.ndarray]:
    parents, pos = [], []
    for finger in range(5):
        for k in range(3):
            parents.append(wrist if k == 0 else 22 + (0 if side > 0 else 15) + finger * 3 + k - 1)
            pos.append([side * (0.72 + 0.03 * k + 0.02), 0.43, 0.02 * (finger - 2)])
    return parents, np.array(pos)


def make_smpl_file(path: Path, kind: str = "smpl", *, num_vertices: int = 6890, chumpy: bool = False, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    parents, joints = list(SMPL_PARENTS), SMPL_JOINT_POS.astype(np.float64)
    if kind == "smplh":
        pl, jl = _hand(1.0, 20)
        pr, jr = _hand(-1.0, 21)
        parents = parents[:22] + pl + pr
        joints = np.concatenate([joints[:22], jl, jr])
    nj = len(parents)
    owner = np.arange(num_vertices) % nj
    v = joints[owner] + rng.normal(scale=0.03, size=(num_vertices, 3))
    v[332] = [0.0, 0.62, 0.12]  # the nose
    weights = np.zeros((num_vertices, nj))
    weights[np.arange(num_vertices), owner] = 1.0
    jreg = weights.T / weights.T.sum(1, keepdims=True)
    faces = np.stack([np.arange(num_vertices - 2), np.arange(1, num_vertices - 1), np.arange(2, num_vertices)], 1)
    data = {
        "v_template": v,
        "shapedirs": rng.normal(scale=0.01, size=(num_vertices, 3, 10)),
        "posedirs": rng.normal(scale=1e-4, size=(num_vertices, 3, (nj - 1) * 9)),
        "J_regressor": jreg,
        "weights": weights,
        "kintree_table": np.stack([np.array(parents, dtype=np.int64) % (2**32), np.arange(nj)]),
        "f": faces.astype(np.uint32),
    }
    if kind == "smplh":
        data.update(hands_componentsl=np.eye(45), hands_componentsr=np.eye(45), hands_meanl=np.zeros(45), hands_meanr=np.zeros(45))
    path.parent.mkdir(parents=True, exist_ok=True)
    if chumpy:
        _dump_with_fake_chumpy(data, path)
    elif path.suffix == ".npz":
        np.savez(path, **data)
    else:
        with open(path, "wb") as f:
            pickle.dump(data, f)
    return path


def _dump_with_fake_chumpy(data: dict, path: Path) -> None:
    """Pickle the arrays the way the official files do: wrapped in ``chumpy.ch.Ch`` objects."""
    import sys
    import types

    mod = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x

        def __reduce__(self):
            return (Ch, (None,), {"x": self.x})

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    mod.Ch = Ch
    pkg = types.ModuleType("chumpy")
    pkg.ch = mod
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = pkg, mod
    try:
        wrapped = {k: Ch(v) if k in ("shapedirs", "posedirs", "v_template") else v for k, v in data.items()}
        with open(path, "wb") as f:
            pickle.dump(wrapped, f)
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]
