"""Frame-0 initialisation: labelling the T-pose hull from joints, and the joints from the hull."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from dancestream.grid import Grid
from dancestream.model import phantom
from dancestream.model.skeleton import JOINTS, PARTS
from dancestream.stages import init as ini
from dancestream.stages import labelling as lb


def _accuracy(lab, idx, truth):
    t = truth[idx[:, 0], idx[:, 1], idx[:, 2]]
    m = t > 0
    return float(np.mean(lab[m] == t[m]))


@pytest.mark.parametrize("dilate", [1, 3])
def test_label_frame0_capsule_body(dilate):
    g = Grid(voxel=0.015)
    j = phantom.tpose_joints(yaw=0.7)
    truth = phantom.capsule_volume(g, j)
    occ = ndimage.binary_dilation(truth > 0, iterations=dilate)
    idx = lb.occupied_voxels(occ)
    lab, sec = ini.label_frame0(idx, g.centres(idx), j)
    assert set(np.unique(lab)) == set(range(1, 12))
    # the capsule truth is "nearest capsule surface", not a person's labelling: a loose bound
    assert _accuracy(lab, idx, truth) > 0.85
    # one connected piece per part
    box = lb.Box(idx)
    for p in range(1, 12):
        _, n = ndimage.label(box.dense(lab == p, dtype=bool))
        assert n == 1, PARTS[p - 1]


def _synth_frame0(tmp, kimono: bool):
    from dancestream.synth import make_take, read_ground_truth

    g = Grid(voxel=0.015)
    take = make_take(tmp / "take", frames=1, cameras=4, seed=11, heldout=0, grid=g, width=80, height=60, kimono=kimono)
    gt = read_ground_truth(take)
    labels = np.asarray(gt["labels"][0].values).astype(np.uint8)
    garment = np.asarray(gt["garment"][0].values) == 1
    joints = np.asarray(gt["joints"][0].values)
    return g, labels, garment, joints


@pytest.fixture(scope="module")
def synth_frame0(tmp_path_factory):
    return _synth_frame0(tmp_path_factory.mktemp("t0"), False)


@pytest.fixture(scope="module")
def kimono_frame0(tmp_path_factory):
    return _synth_frame0(tmp_path_factory.mktemp("k0"), True)


@pytest.mark.parametrize("kimono", [False, True])
def test_label_frame0_synthetic_take(kimono, request):
    # a loose hull (the person dilated by 3 voxels): re-fitted sections would swell with it
    g, labels, garment, joints = request.getfixturevalue("kimono_frame0" if kimono else "synth_frame0")
    occ = ndimage.binary_dilation((labels > 0) | garment, iterations=3)
    idx = lb.occupied_voxels(occ)
    lab, _ = ini.label_frame0(idx, g.centres(idx), joints)
    assert _accuracy(lab, idx, labels) > 0.975


def test_keep_largest_makes_parts_connected():
    idx = np.array([[x, 0, 0] for x in range(10)])
    box = lb.Box(idx)
    lab = np.array([1, 1, 1, 2, 2, 1, 2, 2, 2, 2], dtype=np.uint8)
    out = lb.keep_largest(box, lab)
    assert out[:3].tolist() == [1, 1, 1] and out[5:].tolist() == [2] * 5
    assert np.all(np.diff(out.astype(int)) >= 0)  # each label one run


def test_auto_joints_within_5cm(synth_frame0):
    from dancestream.stages.autoinit import auto_joints

    g, labels, garment, joints = synth_frame0
    occ = ndimage.binary_dilation((labels > 0) | garment, iterations=1)
    idx = lb.occupied_voxels(occ)
    found = auto_joints(idx, g.centres(idx))
    err = np.linalg.norm(found - joints, axis=1)
    assert err.max() < 0.05, dict(zip(JOINTS, np.round(err, 3)))
    # left and right are not swapped: the right wrist is nearer the true right wrist
    r, l = JOINTS.index("r_wrist"), JOINTS.index("l_wrist")
    assert np.linalg.norm(found[r] - joints[r]) < np.linalg.norm(found[r] - joints[l])


def test_auto_joints_hand_beyond_the_capture_volume(synth_frame0):
    """A hand reaching past the side of the grid: the wrist comes from the arm's proportions,
    not from the cut finger tips."""
    from dancestream.stages.autoinit import auto_joints

    g, labels, garment, joints = synth_frame0
    occ = ndimage.binary_dilation((labels > 0) | garment, iterations=1)
    idx = lb.occupied_voxels(occ)
    r = JOINTS.index("r_wrist")
    lateral = joints[r] - joints[JOINTS.index("r_shoulder")]
    ax = int(np.argmax(np.abs(lateral[:2])))
    sgn = np.sign(lateral[ax])
    # a grid whose side lies 6 cm past the right wrist (the hand is 18 cm long), on voxel lines
    edge = joints[r, ax] + sgn * 0.06
    k = int(np.floor((edge - g.lo[ax]) / g.voxel)) if sgn > 0 else int(np.ceil((edge - g.lo[ax]) / g.voxel))
    lo, hi = np.array(g.lo, float), np.array(g.hi, float)
    if sgn > 0:
        hi[ax] = g.lo[ax] + k * g.voxel
    else:
        lo[ax] = g.lo[ax] + k * g.voxel
    small = Grid(lo=tuple(lo), hi=tuple(hi), voxel=g.voxel)
    shift = np.round((lo - np.array(g.lo)) / g.voxel).astype(int)
    sub = idx - shift
    sub = sub[np.all((sub >= 0) & (sub < np.array(small.shape)), axis=1)]
    assert len(sub) < len(idx)  # the finger tips are cut
    found = auto_joints(sub, small.centres(sub), None, small)
    err = np.linalg.norm(found - joints, axis=1)
    assert err[r] < 0.04 and err.max() < 0.05, dict(zip(JOINTS, np.round(err, 3)))
