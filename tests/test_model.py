"""Body model: forward kinematics (eq. 1), shape statistics (eq. 2-5), the stored model."""
from __future__ import annotations

import numpy as np
import pytest

from dancestream.model import kinematics as kin
from dancestream.model import phantom
from dancestream.model import shape as shp
from dancestream.model.body import BodyModel, model_from_labels
from dancestream.model.skeleton import JOINTS, PARTS


def test_tree_chains_start_at_the_head():
    assert all(c[0] == 0 for c in kin.CHAIN)
    assert kin.CHAIN[PARTS.index("L-Shin")] == [PARTS.index(p) for p in ("Head", "Body", "Waist", "L-Thigh", "L-Shin")]


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_eq1_round_trip_joints_frames_pose(yaw):
    j = phantom.tpose_joints(yaw=yaw, centre=(0.1, -0.2))
    W, o = kin.frames_from_joints(j)
    # frames are rotations with x along each bone
    assert np.allclose(np.einsum("pji,pjk->pik", W, W), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(W), 1.0)
    bone = j[kin.BONE_END] - j[kin.BONE_ORIGIN]
    assert np.allclose(W[:, :, 0], bone / np.linalg.norm(bone, axis=1)[:, None])
    r, J = kin.pose_from_frames(W, o)
    W2, o2 = kin.forward_kinematics(r, o[0], J)
    assert np.allclose(W2, W, atol=1e-10) and np.allclose(o2, o, atol=1e-12)
    assert np.allclose(kin.pose_joints(r, o[0], J, kin.bone_lengths(j)), j, atol=1e-12)
    # children's joints are fixed in their parent's frame: the Body starts at the Head's end
    assert np.allclose(J[PARTS.index("Body")], [kin.bone_lengths(j)[0], 0, 0])


def test_moving_a_joint_moves_only_its_subtree():
    j = phantom.tpose_joints()
    W, o = kin.frames_from_joints(j)
    r, J = kin.pose_from_frames(W, o)
    L = kin.bone_lengths(j)
    r2 = r.copy()
    i = PARTS.index("R-UpperArm")
    r2[i] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(r[i]) @ kin.rotvec_to_matrix(np.array([0.0, 0.0, 0.7])))
    j2 = kin.pose_joints(r2, o[0], J, L)
    moved = np.linalg.norm(j2 - j, axis=1) > 1e-9
    assert [JOINTS[k] for k in np.flatnonzero(moved)] == ["r_elbow", "r_wrist"]
    assert np.allclose(kin.bone_lengths(j2), L)


def test_eq2_pca_shape_local_world_round_trip():
    rng = np.random.default_rng(3)
    R = kin.rotvec_to_matrix(np.array([0.3, -0.5, 1.1]))
    sig = np.array([0.12, 0.05, 0.03])
    pts = rng.normal(size=(20000, 3)) * sig @ R.T + np.array([0.2, -0.1, 1.0])
    g, axes, var = shp.pca_shape(pts)
    assert np.allclose(g, [0.2, -0.1, 1.0], atol=3e-3)
    assert np.allclose(np.sqrt(var), sig, rtol=0.05)
    assert np.allclose(np.abs(axes.T @ R), np.eye(3), atol=0.05) and np.linalg.det(axes) > 0
    W = kin.rotvec_to_matrix(np.array([0.0, 1.0, 0.2]))[None]
    o = np.array([[0.1, 0.1, 0.9]])
    gl, al = shp.shape_to_local(g, axes, W[0], o[0])
    gw, Rw = shp.world_ellipsoids(W, o, gl[None], al[None])
    assert np.allclose(gw[0], g) and np.allclose(Rw[0], axes)
    # eq. 3/5: 2-sigma ellipsoid holds ~74% of a 3-D Gaussian; covariance eq. 4 matches
    inside = shp.inside_ellipsoid(pts, g, axes, var).mean()
    assert 0.70 < inside < 0.78
    K = shp.covariance(Rw, var[None])[0]
    assert np.allclose(K, np.cov(pts.T), atol=2e-4)


def test_model_store_round_trip():
    j = phantom.tpose_joints()
    from dancestream.grid import Grid

    g = Grid(voxel=0.02)
    truth = phantom.capsule_volume(g, j)
    idx = np.argwhere(truth > 0)
    model, r, root = model_from_labels(j, g.centres(idx), truth[truth > 0])
    d = model.to_store()
    assert all(k.startswith("model/") and v.dtype == np.float64 for k, v in d.items())
    dims = BodyModel.store_dims()
    for k, v in d.items():
        name = k.split("/", 1)[1]
        assert v.shape[0] == len(PARTS) and len(v.shape) == len(dims[name][0])
    back = BodyModel.from_store(d)
    assert np.allclose(back.joints(r, root), j)
    assert np.isclose(model.volume_ratio.sum(), 1.0)
