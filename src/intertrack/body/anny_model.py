"""Anny (NAVER Labs, Apache-2.0; MakeHuman CC0 assets) as an intertrack ``BodyModel``.

Topologies: ``full`` (13,718 vertices, for rendering) and ``tracking`` (Anny's 1,229-vertex
``notoes_collapse10pc`` mesh, the CorrAE correspondence template). Anny works Z-up with -Y the
body's front; this wrapper exposes it in the shared canonical frame (Y up, +Z front) and turns the
shared axis-angle pose convention into Anny's ``local-ref`` bone deltas.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.body.cache import anny_cache_dir
from intertrack.body.joints import JOINT_NAMES
from intertrack.body.topology import TopologyMap

__all__ = ["ANNY_TOPOLOGIES", "AnnyBody"]

log = logging.getLogger(__name__)

ANNY_TOPOLOGIES = {"full": "anny", "tracking": "notoes_collapse10pc"}

# canonical (Y up, +Z front) from Anny (Z up, -Y front): (x, y, z) -> (x, z, -y)
C_FROM_ANNY = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]], dtype=torch.float64)

_SIDE_BONES = ["pelvis", "upperleg01", "upperleg02", "lowerleg01", "lowerleg02", "foot"]
_ARM_BONES = ["clavicle", "shoulder01", "upperarm01", "upperarm02", "lowerarm01", "lowerarm02", "wrist"]
POSE_BONES: tuple[str, ...] = (
    *[f"{b}.L" for b in _SIDE_BONES],
    *[f"{b}.R" for b in _SIDE_BONES],
    "spine05", "spine04", "spine03", "spine02", "spine01",
    *[f"{b}.L" for b in _ARM_BONES],
    *[f"{b}.R" for b in _ARM_BONES],
    "neck01", "neck02", "neck03", "head",
)  # fmt: skip
"""Anny bones that ``body_pose`` drives (fingers, toes, eyes stay at rest)."""

_JOINT_BONES = {
    "pelvis": "root", "spine1": "spine03", "spine2": "spine02", "spine3": "spine01",
    "neck": "neck01", "head": "head",
    **{f"{s}_{j}": f"{b}.{s[0].upper()}" for s in ("left", "right") for j, b in [
        ("collar", "clavicle"), ("shoulder", "upperarm01"), ("elbow", "lowerarm01"),
        ("wrist", "wrist"), ("hand", "finger3-1"), ("hip", "upperleg01"),
        ("knee", "lowerleg01"), ("ankle", "foot"), ("foot", "toe3-1")]},
}  # fmt: skip

_POSE_TARGETS = {
    "spine": ["spine05", "spine04", "spine03", "spine02", "spine01"],
    "neck": ["neck01", "neck02", "neck03", "head"],
    **{f"{s}_{j}": [f"{b}.{s[0].upper()}"] for s in ("left", "right") for j, b in [
        ("collar", "clavicle"), ("shoulder", "upperarm01"), ("elbow", "lowerarm01"), ("wrist", "wrist"),
        ("hip", "upperleg01"), ("knee", "lowerleg01"), ("ankle", "foot")]},
}  # fmt: skip


def _quiet_warp() -> None:
    """Anny skins with NVIDIA Warp, which prints a banner on start-up and, on a machine without an
    NVIDIA driver, a line from its C library saying so: initialise Warp here with its log level at
    warnings and that one line filtered out of stderr (everything else it prints is passed on)."""
    try:
        import warp

        warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)
    except (ImportError, AttributeError):
        return
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            warp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        text = tmp.read().decode(errors="replace")
    for line in text.splitlines():
        if "Could not find or load the NVIDIA CUDA driver" not in line:
            print(line, file=sys.stderr)


def _build_anny(anny_topology: str):
    _quiet_warp()
    import anny
    import anny.paths

    cache = anny_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    anny.paths.set_anny_cache_path(cache)
    if not any(cache.rglob("build_compact_model_data_*.safetensors")):
        log.warning(
            "Building Anny's model data in %s (first use only: about a minute and 800 MB; "
            "set ANNY_CACHE_DIR to put it elsewhere)", cache,
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return anny.Anny(topology=anny_topology, pose_parameterization="local-ref")


ADULT_QUANTILE = 0.005
"""``fit_bounds("adult")`` holds the height phenotype between this quantile of adults and its complement."""


class AnnyBody(BodyModel):
    """Anny in the shared ``BodyModel`` interface. ``shape``: Anny's phenotypes in [0, 1]."""

    name = "anny"
    shape_bounds = (0.0, 1.0)
    share_rest_model = True
    """build the rest model once per pass when every frame has the same shape (no gradient to it):
    the same bodies to ~1e-7 m, faster; ProciGen-Video's generator turns it off, so that its output
    stays bit-identical to what the generator made before (its motion solve amplifies 1e-7)."""

    def __init__(self, topology: str = "full", *, dtype: torch.dtype = torch.float32):
        super().__init__()
        if topology not in ANNY_TOPOLOGIES:
            raise ValueError(f"anny topology must be one of {sorted(ANNY_TOPOLOGIES)}, got {topology!r}")
        self.topology = topology
        self.anny = _build_anny(ANNY_TOPOLOGIES[topology]).to(dtype)
        labels = list(self.anny.bone_labels)
        self.pose_joint_names = POSE_BONES
        self.shape_names = tuple(self.anny.phenotype_labels)
        self.register_buffer("faces", self.anny.faces.long().clone(), persistent=False)
        self.register_buffer("_pose_idx", torch.tensor([labels.index(b) for b in POSE_BONES]), persistent=False)
        self.register_buffer("_C", C_FROM_ANNY.to(dtype), persistent=False)
        self._num_vertices = int(self.anny.template_vertices.shape[-2])
        self._num_bones = len(labels)
        self.register_buffer(
            "_joint_bones", torch.tensor([labels.index(_JOINT_BONES[n]) for n in JOINT_NAMES[:-1]]), persistent=False
        )
        self._shape_dist = None
        self._adult_bounds: dict[str, tuple[float, float]] | None = None
        self._targets = {k: [POSE_BONES.index(b) for b in v] for k, v in _POSE_TARGETS.items()}
        self._anchor = self._anchor.to(dtype)
        with torch.no_grad():
            rest = self._anny_forward(torch.eye(3, dtype=dtype)[None], torch.eye(3, dtype=dtype).expand(1, len(POSE_BONES), 3, 3), self.mean_shape(1))
            v = rest["vertices"][0] @ self._C.T
            head_y = (rest["bone_poses"][0, labels.index("head"), :3, 3] @ self._C.T)[1]
            # nose tip: the most forward vertex above the base of the head
            fwd = torch.where(v[:, 1] > head_y, v[:, 2], torch.full_like(v[:, 2], -1e9))
            self.nose_vertex = int(fwd.argmax())

    def _anny_forward(self, root_R: Tensor, pose_R: Tensor, shape: Tensor) -> dict[str, Tensor]:
        b = max(root_R.shape[0], pose_R.shape[0], shape.shape[0])
        C = self._C
        rots = torch.eye(3, dtype=C.dtype, device=C.device).repeat(b, self._num_bones, 1, 1)
        rots[:, 0] = C.T @ root_R @ C
        rots[:, self._pose_idx] = C.T @ pose_R @ C
        delta = torch.zeros(b, self._num_bones, 4, 4, dtype=C.dtype, device=C.device)
        delta = delta + torch.nn.functional.pad(rots, (0, 1, 0, 1))
        delta[..., 3, 3] = 1.0
        if self.share_rest_model and shape.shape[0] > 1 and (
                shape.stride(0) == 0 or (not shape.requires_grad and torch.equal(shape, shape[:1].expand_as(shape)))):  # fmt: skip
            # one body shape for every frame (a sequence's; an expanded view of one row is one by
            # construction, with or without a gradient): Anny builds its rest model once
            shape = shape[:1]
        return self.anny(delta, shape.expand(b, -1) if shape.shape[0] > 1 else shape)

    def _canonical(self, root_R: Tensor, pose_R: Tensor, shape: Tensor) -> tuple[Tensor, Tensor]:
        out = self._anny_forward(root_R, pose_R, shape)
        v = out["vertices"] @ self._C.T
        j = out["bone_poses"][:, self._joint_bones, :3, 3] @ self._C.T
        j = torch.cat([j, v[:, self.nose_vertex : self.nose_vertex + 1]], dim=1)
        return v, j

    def mean_shape(self, batch_size: int) -> Tensor:
        return torch.full((batch_size, len(self.shape_names)), 0.5, dtype=self.dtype, device=self.device)

    ADULT_AGES = (18.0, 65.0)
    """the ages (years) of ``random_shape``'s bodies and of ``fit_bounds("adult")``."""

    def _distribution(self):
        from anny.shape_distribution import SimpleShapeDistribution

        if self._shape_dist is None:
            f64 = torch.float64
            ages = torch.distributions.Uniform(torch.tensor(self.ADULT_AGES[0], dtype=f64), torch.tensor(self.ADULT_AGES[1], dtype=f64))
            spec = SimpleNamespace(dtype=f64, device=torch.device("cpu"), phenotype_labels=list(self.shape_names))
            self._shape_dist = SimpleShapeDistribution(spec, morphological_age_distribution=ages)
        return self._shape_dist

    def fit_bounds(self, population: str = "any") -> tuple[Tensor, Tensor] | None:
        """``adult``: Anny's age phenotype held to ``ADULT_AGES`` (through Anny's morphological age
        mapping: about 0.77 to 0.83) and its height phenotype to the central 99% of adults' (the
        0.5% and 99.5% quantiles of ``random_shape``: about 0.18 to 0.58, 1.48 to 1.91 m at the mean
        phenotype); the other phenotypes free in [0, 1]."""
        bounds = super().fit_bounds(population)
        if population == "adult":
            if self._adult_bounds is None:
                years = torch.tensor(self.ADULT_AGES, dtype=torch.float64)
                age = self._distribution().morphological_age_mapping.morphological_to_anny_age(years)
                drawn = self.random_shape(20000, generator=torch.Generator().manual_seed(0)).double()
                k = self.shape_names.index("height")
                height = torch.quantile(drawn[:, k], torch.tensor([ADULT_QUANTILE, 1 - ADULT_QUANTILE], dtype=torch.float64))
                self._adult_bounds = {"age": (float(age[0]), float(age[1])), "height": (float(height[0]), float(height[1]))}
            for name, (lo, hi) in self._adult_bounds.items():
                k = self.shape_names.index(name)
                bounds[0][k], bounds[1][k] = lo, hi
        return bounds

    def random_shape(self, batch_size: int, *, generator: torch.Generator | None) -> Tensor:
        """Anny's calibrated phenotype distribution (WHO height/weight statistics) for adults of
        ``ADULT_AGES``, seeded from ``generator``."""
        seed = int(torch.randint(0, 2**62, (1,), generator=generator))
        with torch.random.fork_rng(devices=[]):  # the distribution samples from the global RNG
            torch.manual_seed(seed)
            _, sample = self._distribution().sample(batch_size)
        cols = [torch.as_tensor(sample[n], dtype=torch.float64).reshape(batch_size) for n in self.shape_names]
        return torch.stack(cols, dim=-1).clamp(0, 1).to(self.dtype)

    def _pose_targets(self) -> dict[str, list[int]]:
        return self._targets

    def skinning_groups(self) -> tuple[Tensor, list[int]]:
        """Bones that ``body_pose`` does not drive (toes, fingers) move with their nearest posed
        ancestor; the root, which skins no vertex, takes its direct children's vertices."""
        a = self.anny
        labels = list(a.bone_labels)
        parents = list(a.bone_parents)
        col = {labels.index(b): i + 1 for i, b in enumerate(POSE_BONES)}
        col[0] = 0

        def group(bone: int) -> int:
            while bone not in col:
                bone = parents[bone]
            return col[bone]

        per_bone = torch.zeros(self.num_vertices, len(labels), dtype=torch.float64)
        per_bone.scatter_add_(1, a.vertex_bone_indices.cpu(), a.vertex_bone_weights.cpu().double())
        w = torch.zeros(self.num_vertices, 1 + len(POSE_BONES), dtype=torch.float64)
        for bone in range(len(labels)):
            w[:, group(bone)] += per_bone[:, bone]
        root_children = [col[b] for b, p in enumerate(parents) if p == 0]
        w[:, 0] = w[:, root_children].sum(-1)
        parent_cols = [group(parents[labels.index(b)]) for b in POSE_BONES]
        return w.to(self.dtype), parent_cols

    def topology_map(self, to: str) -> TopologyMap:
        """Barycentric map from this topology's vertices to topology ``to``'s (cached on disk)."""
        if to not in ANNY_TOPOLOGIES:
            raise ValueError(f"anny topology must be one of {sorted(ANNY_TOPOLOGIES)}, got {to!r}")
        path = Path(anny_cache_dir()) / f"intertrack_topology_map_{self.topology}_to_{to}.npz"
        if path.exists():
            return TopologyMap.from_numpy(np.load(path))
        other = AnnyBody(to, dtype=torch.float64)
        with torch.no_grad():
            src = self(self.rest_params(1)).vertices[0].double()
            dst = other(other.rest_params(1)).vertices[0]
        tmap = TopologyMap.between(src, self.faces, dst)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **tmap.to_numpy())
        tmp.replace(path)
        return tmap

    def keypoint_weights(self) -> dict[str, Tensor]:
        """Anny's bundled COCO-WholeBody-style keypoint regressor (23 keypoints, weights over the full
        mesh's vertices) on this topology: for the tracking mesh, composed with the barycentric map
        that gives the full mesh from it (cached on disk beside the topology maps)."""
        if getattr(self, "_keypoints", None) is not None:
            return self._keypoints
        path = Path(anny_cache_dir()) / f"intertrack_keypoints_{self.topology}.npz"
        if not path.exists():
            import anny

            full = self if self.topology == "full" else AnnyBody("full")
            reg = anny.KeypointsRegressor.coco(full.anny)
            w_full = reg.regression_weights.double()  # (K, V_full)
            if self.topology == "full":
                w = w_full
            else:  # full = map(this): full[i] = sum_c bary[i, c] * this[faces[face_idx[i], c]]
                tmap = self.topology_map("full")
                cols = tmap.faces_src[tmap.face_idx]  # (V_full, 3)
                w = torch.zeros(w_full.shape[0], self.num_vertices, dtype=torch.float64)
                for c in range(3):
                    w.index_add_(1, cols[:, c], w_full * tmap.bary[:, c].double()[None])
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, labels=np.array(reg.labels), weights=w.numpy())
            tmp.replace(path)
        with np.load(path) as d:
            self._keypoints = {str(n): torch.as_tensor(w) for n, w in zip(d["labels"], d["weights"], strict=True)}
        return self._keypoints
