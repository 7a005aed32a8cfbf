"""Skin detection against the synthetic ground truth: which hull surface voxels show skin.

The truth is rebuilt from the take's seed (the generator's figure of each frame): a true surface
voxel is skin when the solid it lies on (the one whose boundary it is nearest) is skin-coloured
there (hands, neck, the face part of the head). A hull surface voxel is skin when its nearest
true surface voxel (within 3 cm) is.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from dancestream.cli import main
from dancestream.engine.graph import default_graph_path
from dancestream.grid import Grid
from dancestream.model.skeleton import PARTS
from dancestream.stages import labelling as lb
from dancestream.stages import skin as sk

VOXEL = 0.015
FRAMES = 3
FPS = 2.0  # frames 0.5 s apart: the dancer has moved and turned
SEED = 52  # dark skin and a pinkish kimono: the YCrCb box takes the robe for skin


def true_skin(take, f: int, hull_surface: np.ndarray, max_d: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Skin flag and anchor code (0 face, 1 right hand, 2 left hand, -1 none) of hull surface
    voxels ``(N, 3)`` of frame ``f``."""
    from dancestream.synth import read_ground_truth
    from dancestream.synth.body import build_figure, proportions, support
    from dancestream.synth.materials import make_look
    from dancestream.synth.motion import dance, keep_inside
    from dancestream.synth.take import _RADIUS, _rng

    gt = read_ground_truth(take)
    a = gt.attrs
    seed, kimono, fps, n = int(a["seed"]), bool(a["kimono"]), float(a["fps"]), int(a["frames"])
    rb = _rng(seed, 1)
    props = proportions(rb, float(a["size"]))
    look = make_look(rb, props.scale)
    poses = dance(n + int(math.ceil(2.0 * fps)), fps, seed, props)
    pose = keep_inside(poses, lambda p, e: support(p, props, look, kimono, e), _RADIUS, fps)[f]
    grid = Grid.from_dict(json.loads(a["grid"]))
    lab = np.asarray(gt["labels"][f].values)
    person = (lab > 0) | np.asarray(gt["garment"][f].values)
    idx = np.argwhere(person & ~ndimage.binary_erosion(person))
    pts = grid.centres(idx)
    L = lab[idx[:, 0], idx[:, 1], idx[:, 2]]
    best = np.full(len(idx), -np.inf)
    skin = np.zeros(len(idx), bool)
    for s in build_figure(pose, props, look, kimono).body:
        v = s.implicit(pts[:, 0], pts[:, 1], pts[:, 2])
        upd = (v <= 1.0) & (L > 0) & (v > best)
        best[upd] = v[upd]
        if s.material is look.skin:
            skin[upd] = True
        elif s.material is look.head:
            skin[upd] = np.all(np.abs(s.material.albedo(s.local(pts[upd])) - np.asarray(look.skin.a)) < 1e-6, axis=1)
        else:
            skin[upd] = False
    anchor = np.full(len(idx), -1)
    for code, part in enumerate(("Head", "R-ForeArm", "L-ForeArm")):
        anchor[skin & (L == PARTS.index(part) + 1)] = code
    d, j = cKDTree(pts).query(grid.centres(hull_surface))
    ok = d <= max_d
    return skin[j] & ok, np.where(ok, anchor[j], -1)


@pytest.fixture(scope="module")
def kimono_take(tmp_path_factory):
    from dancestream.synth import make_take

    tmp = tmp_path_factory.mktemp("skin")
    take = make_take(tmp / "take", frames=FRAMES, cameras=8, seed=SEED, kimono=True, heldout=0, fps=FPS,
                     grid=Grid(voxel=VOXEL))
    text = default_graph_path().read_text().replace("voxel = 0.01", f"voxel = {VOXEL}")
    stages = text.split("[[stage]]")
    graph = tmp / "frames.toml"
    graph.write_text("[[stage]]".join(s for s in stages if "track." not in s))
    store = tmp / "store.zarr"
    assert main(["ingest", str(take), str(store)]) == 0
    assert main(["run", str(store), "--graph", str(graph), "--quiet"]) == 0
    import zarr

    root = zarr.open_group(str(store), mode="r")
    frames = []
    for f in range(FRAMES):
        surf = np.asarray(root["colour/surface"][f])
        rgb = np.asarray(root["colour/rgb"][f])
        occ = lb.occupied_voxels(np.asarray(root["hull/occupancy"][f]))
        sidx, _ = sk._surface_colours(surf, rgb, occ)
        frames.append((surf, rgb, occ, sidx, *true_skin(take, f, sidx)))
    from dancestream.synth import read_ground_truth

    joints = np.asarray(read_ground_truth(take)["joints"].values)
    return Grid(voxel=VOXEL), frames, joints


def _anchor_errors(regions: sk.SkinRegions, grid, sidx, anchor) -> np.ndarray:
    """Distance from each true anchor's skin centroid to the nearest region (inf when none)."""
    out = np.full(3, np.inf)
    for a in range(3):
        sel = anchor == a
        if sel.any() and len(regions.size):
            out[a] = np.min(np.linalg.norm(regions.centroid - grid.centres(sidx[sel]).mean(axis=0), axis=1))
    return out


def test_learned_model_beats_the_box_on_a_pink_kimono(kimono_take):
    grid, frames, joints = kimono_take
    surf, rgb, occ = frames[0][:3]
    model = sk.learn_skin_model(surf, rgb, grid, joints[0], occupied=occ)
    assert model.face_size > 0 and model.hand_size > 0
    for f, (surf, rgb, occ, sidx, truth, anchor) in enumerate(frames):
        col = rgb[sidx[:, 0], sidx[:, 1], sidx[:, 2]]
        box, learned = sk.skin_mask(col), sk.skin_mask(col, model)
        prec_box = np.sum(box & truth) / max(box.sum(), 1)
        prec = np.sum(learned & truth) / max(learned.sum(), 1)
        rec = np.sum(learned & truth) / truth.sum()
        assert prec > 0.6 and prec > prec_box + 0.3, (f, prec, prec_box)
        assert rec > 0.5, (f, rec)
        # regions: every true face and hand found within 5 cm, at most one region elsewhere
        regions = sk.skin_regions(surf, rgb, grid, occupied=occ, model=model)
        err = _anchor_errors(regions, grid, sidx, anchor)
        assert np.all(err < 0.05), (f, err)
        true_cent = np.array([grid.centres(sidx[anchor == a]).mean(axis=0) for a in range(3)])
        far = [np.min(np.linalg.norm(true_cent - c, axis=1)) > 0.08 for c in regions.centroid]
        assert sum(far) <= 1, (f, regions.size)
        # the box makes many false regions on this take
        boxed = sk.skin_regions(surf, rgb, grid, occupied=occ)
        assert sum(np.min(np.linalg.norm(true_cent - c, axis=1)) > 0.08 for c in boxed.centroid) > 3


def test_regions_near_expected_skin(kimono_take):
    """Gated around where skin is expected (here the true anchors moved by 5 cm, as a
    prediction would be off), every face and hand is found and nothing else."""
    grid, frames, joints = kimono_take
    model = sk.learn_skin_model(*frames[0][:2], grid, joints[0], occupied=frames[0][2])
    for f, (surf, rgb, occ, sidx, truth, anchor) in enumerate(frames):
        true_cent = np.array([grid.centres(sidx[anchor == a]).mean(axis=0) for a in range(3)])
        near = true_cent + np.array([0.05, 0.0, 0.0])
        regions = sk.skin_regions(surf, rgb, grid, occupied=occ, model=model, near=near)
        assert np.all(_anchor_errors(regions, grid, sidx, anchor) < 0.05), f
        assert all(np.min(np.linalg.norm(true_cent - c, axis=1)) < 0.08 for c in regions.centroid), (f, regions.centroid)
        only_face = sk.skin_regions(surf, rgb, grid, occupied=occ, model=model, near=np.array([true_cent[0], [np.nan] * 3]), near_radius=0.1)
        assert len(only_face.size) == 1 and np.linalg.norm(only_face.centroid[0] - true_cent[0]) < 0.05


def test_model_round_trip_and_size_bound(kimono_take):
    grid, frames, joints = kimono_take
    surf, rgb, occ, sidx, truth, anchor = frames[1]
    model = sk.learn_skin_model(*frames[0][:2], grid, joints[0], occupied=frames[0][2])
    again = sk.SkinModel.from_array(model.to_array())
    col = rgb[sidx[:, 0], sidx[:, 1], sidx[:, 2]]
    assert np.array_equal(sk.skin_mask(col, model), sk.skin_mask(col, again))
    assert again.size_range() == model.size_range()
    assert len(sk.skin_regions(surf, rgb, grid, occupied=occ, model=model, max_size=1).size) == 0


def test_skin_zones_find_the_face_and_hands_of_the_t_pose(kimono_take):
    grid, frames, joints = kimono_take
    sidx, truth, anchor = frames[0][3:]
    face, hand = sk.skin_zones(grid.centres(sidx), joints[0])
    for code in range(3):
        inside = face if code == 0 else hand == code
        share = np.mean(inside[anchor == code])
        purity = np.mean(truth[inside])
        assert share > (0.75 if code == 0 else 0.9) and purity > 0.45, (code, share, purity)


@pytest.mark.parametrize("seed", [0, 1])
def test_components26_number_as_ndimage_label(seed):
    rng = np.random.default_rng(seed)
    dense = rng.random((23, 17, 29)) < 0.12  # many small 26-connected pieces
    idx = np.argwhere(dense)
    comp, n = ndimage.label(dense, structure=np.ones((3, 3, 3), dtype=bool))
    shuffled = rng.permutation(len(idx))  # any voxel order
    got, m = sk.components26(idx[shuffled] + 40)
    assert m == n > 20
    assert np.array_equal(got, comp[tuple(idx[shuffled].T)])
