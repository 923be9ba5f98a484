"""The heavy pose model's set-up (no tool environment needed): the npm tarball checked against its
pinned sha512 and unpacked into an environment's mediapipe package, and the errors on a wrong or
unreachable tarball; the ``--person-masks`` names."""

from __future__ import annotations

import base64
import hashlib
import io
import tarfile

import numpy as np
import pytest

from intertrack.body import mediapipe_pose as mpp
from intertrack.errors import UserError
from intertrack.prepare.run import PERSON_MASK_MODELS, person_mask_models


def _tarball(path, payload: bytes) -> str:
    """A .tgz laid out as the npm package is; returns its npm-style integrity string."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in (("package/package.json", b"{}"), (f"package/{mpp.HEAVY_FILE}", payload)):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    path.write_bytes(buf.getvalue())
    return "sha512-" + base64.b64encode(hashlib.sha512(buf.getvalue()).digest()).decode()


def _env(tmp_path):
    models = tmp_path / "env" / "lib" / "python3.11" / "site-packages" / "mediapipe" / "modules" / "pose_landmark"
    models.mkdir(parents=True)
    (models / "pose_landmark_full.tflite").write_bytes(b"full")
    return tmp_path / "env", models


def test_heavy_model_installed_from_a_checked_tarball(tmp_path, monkeypatch):
    env, models = _env(tmp_path)
    tgz = tmp_path / "pose.tgz"
    monkeypatch.setattr(mpp, "HEAVY_INTEGRITY", _tarball(tgz, b"heavy model bytes"))
    monkeypatch.setenv("INTERTRACK_MEDIAPIPE_POSE_TGZ", str(tgz))
    dest = mpp.install_heavy_model(env)
    assert dest == models / mpp.HEAVY_FILE and dest.read_bytes() == b"heavy model bytes"
    assert not list(models.glob("*.part"))
    assert mpp.install_heavy_model(env) == dest  # there already: nothing read again
    tgz.unlink()
    assert mpp.install_heavy_model(env) == dest


def test_heavy_model_refuses_a_tarball_with_another_hash(tmp_path, monkeypatch):
    env, models = _env(tmp_path)
    tgz = tmp_path / "pose.tgz"
    _tarball(tgz, b"something else")
    with pytest.raises(UserError, match="not @mediapipe/pose@"):
        mpp.install_heavy_model(env, tarball=tgz)
    assert not (models / mpp.HEAVY_FILE).exists()


def test_heavy_model_unreachable_registry_says_what_to_do(tmp_path, monkeypatch):
    env, _ = _env(tmp_path)
    monkeypatch.delenv("INTERTRACK_MEDIAPIPE_POSE_TGZ", raising=False)
    monkeypatch.setenv("INTERTRACK_NPM_REGISTRY", "http://127.0.0.1:9")  # the discard port: refused
    with pytest.raises(UserError, match="INTERTRACK_MEDIAPIPE_POSE_TGZ=FILE"):
        mpp.install_heavy_model(env)


def test_heavy_model_needs_a_mediapipe_environment(tmp_path):
    with pytest.raises(mpp.ToolEnvMissing, match="no mediapipe package"):
        mpp.install_heavy_model(tmp_path)


def test_person_mask_names():
    assert person_mask_models("full") == (1,) and person_mask_models("full+heavy") == (1, 2)
    with pytest.raises(UserError, match="full, full\\+heavy"):
        person_mask_models("heavy")
    assert set(PERSON_MASK_MODELS) == {"full", "full+heavy"}


def test_worker_options_checked_before_starting(tmp_path):
    with pytest.raises(ValueError, match="include model_complexity 1"):
        mpp.PoseWorker(python=tmp_path / "python", mask_models=(2,))
    with pytest.raises(ValueError, match="complexities 0-2"):
        mpp.PoseWorker(python=tmp_path / "python", mask_models=(1, 3))


def test_pose_frames_keeps_order_and_few_frames_pending():
    class Echo:
        def __init__(self):
            self.queue, self.most = [], 0

        def submit(self, rgb):
            self.queue.append(int(rgb[0, 0, 0]))
            self.most = max(self.most, len(self.queue))

        def result(self):
            return self.queue.pop(0)

    w = Echo()
    frames = (np.full((2, 2, 3), i, np.uint8) for i in range(20))
    assert list(mpp.pose_frames(w, frames, ahead=3)) == list(range(20))
    assert w.most == 4 and w.queue == []
    assert list(mpp.pose_frames(w, iter([]))) == []


def test_found_backwards_runs_each_gap_from_the_frame_after_it():
    """Gaps 1-2 and 5 of 8 frames (7 ends the clip: nothing after it): each gap is sent backwards after
    the found frame that follows it, that frame's answer is not yielded, and a frame the model still
    misses is left out; the image yielded is the one sent for that frame."""

    class Worker:
        def __init__(self):
            self.sent, self.queue = [], []

        def submit(self, img):
            self.sent.append(int(img))
            self.queue.append(mpp.PoseFrame(int(img) != 1, None, None, None))  # frame 1 stays hidden

        def result(self):
            return self.queue.pop(0)

    w = Worker()
    got = [(i, img) for i, _, img in mpp.found_backwards(w, [1, 2, 5, 7], 8, lambda i: np.int64(i))]
    assert w.sent == [6, 5, 3, 2, 1]
    assert got == [(5, 5), (2, 2)]
