import numpy as np
import pytest
import torch

from intertrack.body import BodyModelFileNotFound, load_body_model
from intertrack.body.smpl_model import find_model_file, load_model_file

from smpl_fixture import make_smpl_file


@pytest.fixture
def no_env(monkeypatch, tmp_path):
    monkeypatch.delenv("INTERTRACK_BODY_MODELS", raising=False)
    monkeypatch.setenv("INTERTRACK_CACHE_DIR", str(tmp_path / "cache"))


def test_missing_file_error_names_all_three_places_and_licence(no_env, tmp_path):
    with pytest.raises(BodyModelFileNotFound) as e:
        load_body_model("smpl", model_path=tmp_path / "nowhere")
    msg = str(e.value)
    assert "model_path" in msg and "INTERTRACK_BODY_MODELS" in msg and str(tmp_path / "cache") in msg
    assert "smpl.is.tue.mpg.de" in msg
    with pytest.raises(BodyModelFileNotFound, match=r"mano\.is\.tue\.mpg\.de"):
        load_body_model("smplh")


def test_lookup_order(no_env, tmp_path, monkeypatch):
    env_dir = tmp_path / "env"
    make_smpl_file(env_dir / "smpl" / "SMPL_NEUTRAL.pkl")
    monkeypatch.setenv("INTERTRACK_BODY_MODELS", str(env_dir))
    assert find_model_file("smpl") == env_dir / "smpl" / "SMPL_NEUTRAL.pkl"
    arg = make_smpl_file(tmp_path / "arg" / "SMPL_NEUTRAL.npz")
    assert find_model_file("smpl", model_path=tmp_path / "arg") == arg  # the argument wins
    assert find_model_file("smpl", model_path=arg) == arg  # a file path works too
    cache = tmp_path / "cache" / "body_models"
    make_smpl_file(cache / "SMPL_FEMALE.pkl")
    assert find_model_file("smpl", "female") == cache / "SMPL_FEMALE.pkl"


def test_chumpy_pickle_loads_without_chumpy(tmp_path):
    p = make_smpl_file(tmp_path / "SMPL_NEUTRAL.pkl", chumpy=True)
    d = load_model_file(p)
    assert isinstance(d["shapedirs"], np.ndarray) and d["shapedirs"].shape == (6890, 3, 10)


def test_not_a_model_file(tmp_path):
    p = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(p, v_template=np.zeros((10, 3)))
    with pytest.raises(ValueError, match="missing"):
        load_model_file(p)


@pytest.mark.parametrize("kind,num_pose", [("smpl", 23), ("smplh", 51)])
def test_smpl_forward(kind, num_pose, tmp_path, no_env):
    p = make_smpl_file(tmp_path / f"{kind.upper()}_NEUTRAL.pkl", kind)
    m = load_body_model(kind, model_path=p)
    assert m.num_vertices == 6890 and m.num_pose_joints == num_pose and len(m.joint_names) == 25
    params = m.rest_params(3)
    out = m(params)
    assert out.vertices.shape == (3, 6890, 3) and out.joints.shape == (3, 25, 3)
    # rest joints are the synthetic skeleton (J_regressor averages each joint's vertices)
    j = m.rest_joints()
    assert j[m.joint_names.index("left_hip"), 0] > 0 and j[m.joint_names.index("head"), 1] > j[0, 1]
    assert torch.allclose(j[-1], out.vertices[0, 332], atol=1e-6)  # nose vertex (float32 from two paths: 1 um)
    # random params are plausible and differentiable
    rp = m.random_params(4, generator=torch.Generator().manual_seed(1))
    rp.body_pose.requires_grad_(True)
    o = m(rp)
    o.vertices.square().sum().backward()
    assert torch.isfinite(rp.body_pose.grad).all() and rp.body_pose.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="body_pose"):
        m(m.rest_params(1).__class__(params.global_orient, params.body_pose[:, :5], params.shape, params.transl, params.scale))
