"""Reader of a BEHAVE-layout sequence (Bhatnagar et al., CVPR 2022), one camera.

```
<root>/sequences/<Date>_<Sub>_<obj>[_action]/info.json
    t0003.000/k1.color.jpg  k1.person_mask.jpg  k1.obj_rend_mask.jpg   (masks .jpg or .png)
              person/fit02/person_fit.pkl        (SMPL-H: pose 156, betas 10, trans)
              <obj>/fit01/<obj>_fit.pkl          (angle: axis-angle, trans)
<root>/objects/<obj>/<obj>.obj                  (template; centred on its vertex mean)
<root>/calibs/intrinsics/<k>/calibration.json   (optional: {"color": {"fx","fy","cx","cy"}})
<root>/calibs/<Date>/config/<k>/config.json     (optional: {"rotation": 9, "translation": 3}, camera k -> world)
```
The world frame is camera k1's OpenCV frame. Without calibration files, camera 1 uses BEHAVE's
published k1 colour intrinsics (2048x1536) and no other camera can be read.
GT meshes need SMPL-H model files the user supplies (see :mod:`intertrack.body.smpl_model`).
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
from PIL import Image

from intertrack.data.files import FormatError, read_mask, read_rgb
from intertrack.data.sequence import SequenceMeta
from intertrack.structures.camera import Camera
from intertrack.structures.sequence import Frame, HumanGT, ObjectGT

__all__ = ["BEHAVE_K1_INTRINSICS", "BehaveSequence"]

BEHAVE_K1_INTRINSICS = {"fx": 979.7844, "fy": 979.840, "cx": 1018.952, "cy": 779.486, "width": 2048, "height": 1536}
BEHAVE_FPS = 30.0


def _first(d: Path, stem: str) -> Path | None:
    for ext in (".jpg", ".png", ".jpeg"):
        if (d / f"{stem}{ext}").is_file():
            return d / f"{stem}{ext}"
    return None


class BehaveSequence:
    """One camera of a BEHAVE sequence, with the same interface as ``IntertrackSequence``.

    ``image_scale`` resizes frames (and the intrinsics) on reading, e.g. 0.25 for 512x384.
    """

    def __init__(
        self,
        seq_dir: str | os.PathLike,
        *,
        camera: int = 1,
        image_scale: float = 1.0,
        behave_root: str | os.PathLike | None = None,
        object_template: str | os.PathLike | None = None,
        body_model_path: str | os.PathLike | None = None,
    ):
        self.seq_dir = Path(seq_dir)
        if not self.seq_dir.is_dir():
            raise FormatError(f"{self.seq_dir}: not a folder")
        self.root = Path(behave_root) if behave_root else self.seq_dir.parent.parent
        self.name = self.seq_dir.name
        parts = self.name.split("_")
        if len(parts) < 3:
            raise FormatError(f"{self.seq_dir}: BEHAVE sequence names are <Date>_<Sub>_<obj>[_action], got {self.name!r}")
        self.date, self.object_name = parts[0], parts[2]
        info_path = self.seq_dir / "info.json"
        self.info = json.loads(info_path.read_text()) if info_path.is_file() else {}
        self.k = camera
        self.image_scale = float(image_scale)
        self.body_model_path = body_model_path
        self.object_template = Path(object_template) if object_template else self.root / "objects" / self.object_name / f"{self.object_name}.obj"
        self.frame_dirs = sorted(p for p in self.seq_dir.iterdir() if p.is_dir() and p.name.startswith("t"))
        if not self.frame_dirs:
            raise FormatError(f"{self.seq_dir}: no frame folders (t*.*)")
        first = _first(self.frame_dirs[0], f"k{camera}.color")
        if first is None:
            raise FormatError(f"{self.frame_dirs[0]}: no k{camera}.color.jpg (is camera {camera} in this sequence?)")
        with Image.open(first) as im:
            w0, h0 = im.size
        K, self.R_cam_from_world, self.t_cam_from_world = self._calibration(w0, h0)
        cam = Camera(K, w0, h0).scaled(self.image_scale) if self.image_scale != 1.0 else Camera(K, w0, h0)
        self.camera = cam
        self.meta = SequenceMeta(
            fps=BEHAVE_FPS,
            width=cam.width,
            height=cam.height,
            K=cam.K.tolist(),
            num_frames=len(self.frame_dirs),
            category=str(self.info.get("cat", self.object_name)),
            object_id=self.object_name,
            body_model="smplh",
            source=f"behave:{self.name}:k{camera}",
        )

    def _calibration(self, w: int, h: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        intr = self.root / "calibs" / "intrinsics" / str(self.k) / "calibration.json"
        if intr.is_file():
            c = json.loads(intr.read_text())["color"]
            K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])
        elif self.k == 1:
            d = BEHAVE_K1_INTRINSICS
            s = w / d["width"]
            K = np.array([[d["fx"] * s, 0, d["cx"] * s], [0, d["fy"] * s, d["cy"] * s], [0, 0, 1.0]])
        else:
            raise FormatError(f"{intr}: missing; camera {self.k} needs BEHAVE's calibration files (only k1 has built-in intrinsics)")
        R, t = np.eye(3), np.zeros(3)
        if self.k != 1:
            ext = self.root / "calibs" / self.date / "config" / str(self.k) / "config.json"
            if not ext.is_file():
                raise FormatError(f"{ext}: missing; camera {self.k} needs its extrinsics (camera k1 does not)")
            c = json.loads(ext.read_text())
            R_w_c = np.asarray(c["rotation"], dtype=float).reshape(3, 3)
            t_w_c = np.asarray(c["translation"], dtype=float).reshape(3)
            R, t = R_w_c.T, -R_w_c.T @ t_w_c
        return K, R, t

    def __len__(self) -> int:
        return len(self.frame_dirs)

    def _resize(self, a: np.ndarray, resample) -> np.ndarray:
        if self.image_scale == 1.0:
            return a
        im = Image.fromarray(a)
        return np.asarray(im.resize((self.camera.width, self.camera.height), resample))

    def frame(self, i: int) -> Frame:
        d = self.frame_dirs[i]
        rgb_p = _first(d, f"k{self.k}.color")
        hm_p = _first(d, f"k{self.k}.person_mask")
        om_p = _first(d, f"k{self.k}.obj_rend_mask")
        for p, what in [(rgb_p, "color"), (hm_p, "person_mask"), (om_p, "obj_rend_mask")]:
            if p is None:
                raise FormatError(f"{d}: missing k{self.k}.{what}.jpg/png")
        rgb = self._resize(read_rgb(rgb_p), Image.BILINEAR)
        hm = self._resize(read_mask(hm_p, strict=False).astype(np.uint8) * 255, Image.NEAREST) > 127
        om = self._resize(read_mask(om_p, strict=False).astype(np.uint8) * 255, Image.NEAREST) > 127
        if rgb.shape[:2] != hm.shape or hm.shape != om.shape:
            raise FormatError(f"{d}: image and masks of camera {self.k} differ in size")
        return Frame(rgb=rgb, human_mask=hm, object_mask=om)

    def __iter__(self):
        return (self.frame(i) for i in range(len(self)))

    def _load_pkl(self, p: Path) -> dict:
        if not p.is_file():
            raise FormatError(f"{p}: missing")
        with open(p, "rb") as f:
            return pickle.load(f, encoding="latin1")

    def _to_cam(self, v: np.ndarray) -> np.ndarray:
        return v @ self.R_cam_from_world.T + self.t_cam_from_world

    def gt_human(self) -> HumanGT:
        """SMPL-H meshes of every frame in this camera's frame (needs the SMPL-H model file)."""
        import torch

        from intertrack.body import load_body_model
        from intertrack.structures.body import BodyParams

        fits = [self._load_pkl(d / "person" / "fit02" / "person_fit.pkl") for d in self.frame_dirs]
        pose = np.stack([np.asarray(f["pose"], dtype=np.float32).reshape(-1) for f in fits])
        if pose.shape[1] != 156:
            raise FormatError(f"{self.frame_dirs[0]}/person/fit02/person_fit.pkl: pose has {pose.shape[1]} values, expected 156 (SMPL-H)")
        betas = np.stack([np.asarray(f["betas"], dtype=np.float32).reshape(-1)[:10] for f in fits])
        trans = np.stack([np.asarray(f["trans"], dtype=np.float32).reshape(3) for f in fits])
        gender = str(self.info.get("gender", "neutral"))
        model = load_body_model("smplh", model_path=self.body_model_path, gender=gender)
        n = len(fits)
        params = BodyParams(
            global_orient=torch.from_numpy(pose[:, :3]),
            body_pose=torch.from_numpy(pose[:, 3:]).reshape(n, 51, 3),
            shape=torch.from_numpy(betas[:, : len(model.shape_names)]),
            transl=torch.from_numpy(trans),
            scale=torch.ones(n),
        )
        with torch.no_grad():
            out = model(params)
        v = self._to_cam(out.vertices.numpy().astype(np.float64)).astype(np.float32)
        j = self._to_cam(out.joints.numpy().astype(np.float64)).astype(np.float32)
        return HumanGT(v, model.faces.numpy(), j, "smplh", params.to_numpy())

    def gt_object(self) -> ObjectGT:
        """The object template (centred on its vertex mean) and its per-frame pose in this camera."""
        import trimesh

        from intertrack.ops.rotations import axis_angle_to_matrix

        if not self.object_template.is_file():
            raise FormatError(f"{self.object_template}: missing object template (pass object_template=...)")
        mesh = trimesh.load(self.object_template, force="mesh", process=False)
        verts = np.asarray(mesh.vertices, dtype=np.float64)
        verts = verts - verts.mean(0)
        fits = [self._load_pkl(d / self.object_name / "fit01" / f"{self.object_name}_fit.pkl") for d in self.frame_dirs]
        import torch

        angle = torch.tensor(np.stack([np.asarray(f["angle"], dtype=np.float64).reshape(3) for f in fits]))
        R_w = axis_angle_to_matrix(angle).numpy()
        t_w = np.stack([np.asarray(f["trans"], dtype=np.float64).reshape(3) for f in fits])
        R = np.einsum("ij,tjk->tik", self.R_cam_from_world, R_w)
        t = t_w @ self.R_cam_from_world.T + self.t_cam_from_world
        return ObjectGT(verts.astype(np.float32), np.asarray(mesh.faces, dtype=np.int64), R.astype(np.float32), t.astype(np.float32), np.ones(len(fits), dtype=np.float32))
