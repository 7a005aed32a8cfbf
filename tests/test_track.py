"""The fold stage: published and recovering variants driven frame by frame as the engine does."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dancestream.engine.stage import Context
from dancestream.evaluate import joint_scores, label_scores
from dancestream.grid import Grid
from dancestream.model import phantom
from dancestream.model.skeleton import JOINTS
from dancestream.stages.track import EllipsoidTracker

N_FRAMES = 12


def _context(grid, joints0, n):
    return Context(cameras=[], grid=grid, background=np.zeros((1, 4, 4, 3), np.uint8), n_frames=n, fps=30.0,
                   joints_t0={k: joints0[i] for i, k in enumerate(JOINTS)})


def _check_declared(stage, ctx, out):
    decl = stage.outputs(ctx)
    assert set(out) == set(decl)
    sizes = {"x": ctx.grid.shape[0], "y": ctx.grid.shape[1], "z": ctx.grid.shape[2], "joint": 16, "part": 11, "xyz": 3}
    for k, v in decl.items():
        shape = tuple(v.sizes.get(d, sizes.get(d)) for d in v.dims)
        assert out[k].shape == shape and out[k].dtype == np.dtype(v.dtype), k


def drive(stage, ctx, frames):
    """init then step with prev = the last outputs; returns the outputs per frame and the model."""
    static = stage.setup(ctx)
    outs = []
    for f, fr in enumerate(frames):
        if f == 0:
            model, out = stage.init(static, fr)
        else:
            out = stage.step(static, model, outs[-1], fr)
        outs.append(out)
    return static, model, outs


@pytest.fixture(scope="module")
def phantom_take():
    g = Grid(voxel=0.015)
    mot = phantom.phantom_motion(N_FRAMES, seed=2)
    frames, truth = [], []
    for f in range(N_FRAMES):
        fr = phantom.phantom_frame(g, mot[f], dilate=2)
        truth.append(fr.pop("truth"))
        frames.append(fr)
    return g, mot, frames, truth


def test_recover_tracks_capsule_body(phantom_take):
    g, mot, frames, truth = phantom_take
    ctx = _context(g, mot[0], N_FRAMES)
    st = EllipsoidTracker()
    static, model, outs = drive(st, ctx, frames)
    _check_declared(st, ctx, outs[0])
    _check_declared(st, ctx, outs[-1])
    js = joint_scores(np.array([o["pose/joint_position"] for o in outs]), mot)
    assert js["mpjpe_m"] < 0.02 and js["failure_frames"] == 0 and js["pcp"] == 1.0
    acc = [label_scores(o["labels/part"], t, f["hull/occupancy"])["accuracy"] for o, t, f in zip(outs, truth, frames)]
    assert min(acc) > 0.8
    # face and both hands are found and followed
    assert np.all(outs[-1]["pose/skin_size"] > 0)
    assert np.all(np.linalg.norm(outs[-1]["pose/skin_position"] - outs[0]["pose/skin_position"], axis=1) < 0.5)


def test_step_is_deterministic_from_stored_state(phantom_take):
    g, mot, frames, _ = phantom_take
    ctx = _context(g, mot[0], N_FRAMES)
    for recover in (True, False):
        st = EllipsoidTracker(recover=recover)
        static, model, outs = drive(st, ctx, frames[:3])
        # what the engine reads back from the store is a copy of what was returned
        prev = {k: np.array(v, copy=True) for k, v in outs[1].items()}
        again = st.step(static, {k: np.array(v) for k, v in model.items()}, prev, frames[2])
        for k in outs[2]:
            assert np.array_equal(outs[2][k], again[k], equal_nan=True), k


def test_published_variant_runs_and_labels(phantom_take):
    g, mot, frames, truth = phantom_take
    ctx = _context(g, mot[0], N_FRAMES)
    st = EllipsoidTracker(recover=False)
    _, _, outs = drive(st, ctx, frames[:4])
    _check_declared(st, ctx, outs[-1])
    occ = frames[3]["hull/occupancy"]
    lab = outs[-1]["labels/part"]
    assert np.array_equal(lab > 0, occ)  # every hull voxel labelled, nothing else
    assert set(np.unique(outs[-1]["labels/provisional"][occ])) == set(range(1, 12))
    assert label_scores(lab, truth[3], occ)["accuracy"] > 0.7


@pytest.mark.parametrize("skin_model,loose_skin", [(False, False), (True, False), (False, True)])
def test_static_outputs_match_model(phantom_take, skin_model, loose_skin):
    g, mot, frames, _ = phantom_take
    ctx = _context(g, mot[0], N_FRAMES)
    st = EllipsoidTracker(skin_model=skin_model, loose_skin=loose_skin)
    static = st.setup(ctx)
    model, out0 = st.init(static, frames[0])
    decl = st.static_outputs(ctx)
    assert ("model/skin_model" in decl) == (skin_model or loose_skin)
    if not skin_model and loose_skin:  # the phantom wears no loose clothes: no skin model learned
        assert np.all(np.isnan(model["model/skin_model"]))
        del model["model/skin_model"], decl["model/skin_model"]
    out1 = st.step(static, model, out0, frames[1])  # the stored skin model (if any) is used
    assert np.linalg.norm(out1["pose/joint_position"] - mot[1], axis=1).max() < 0.1
    assert set(model) == set(decl)
    for k, v in decl.items():
        if k == "model/skin_model":  # one flat vector (the take's skin colours), not per part
            assert model[k].shape == (v.sizes["skin_value"],) and np.all(np.isfinite(model[k])), k
            continue
        assert model[k].shape[0] == 11 and v.dims[0] == "part" and len(v.dims) == model[k].ndim, k


@pytest.fixture(scope="module")
def tracked3(phantom_take):
    """The default tracker over the phantom's first three frames: stage, static, model, last outputs."""
    g, mot, frames, _ = phantom_take
    st = EllipsoidTracker()
    static, model, outs = drive(st, _context(g, mot[0], N_FRAMES), frames[:3])
    return st, static, model, outs[-1]


@pytest.fixture(scope="module")
def coarse3(phantom_take, tracked3):
    """The tracked model and the phantom's frame-3 hull as the fit's block-averaged points: m, cpts, cw."""
    from dancestream.model.body import BodyModel
    from dancestream.stages import labelling as lb
    from dancestream.stages.track import coarse_with_inverse

    g, _, frames, _ = phantom_take
    _, static, model, _ = tracked3
    idx = lb.occupied_voxels(frames[3]["hull/occupancy"])
    cpts, cw, _ = coarse_with_inverse(idx, g.centres(idx), static.coarse)
    return BodyModel.from_store(model), cpts, cw


def test_lost_limb_is_reseeded(phantom_take, tracked3):
    from dancestream.model import kinematics as kin

    _, mot, frames, _ = phantom_take
    st, static, model, last = tracked3
    prev = dict(last)
    a = prev["pose/joint_angle"].copy()
    i = 4  # L-UpperArm thrown 70 degrees off
    a[i] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(a[i]) @ kin.rotvec_to_matrix(np.array([0.0, 1.2, 0.0])))
    prev["pose/joint_angle"] = a
    out = st.step(static, model, prev, frames[3])
    assert out["pose/reseeded"][i] == 1
    err = np.linalg.norm(out["pose/joint_position"] - mot[3], axis=1)
    assert err.max() < 0.06


def test_lost_body_is_reseeded_from_the_hull(phantom_take, tracked3):
    from dancestream.model import kinematics as kin

    _, mot, frames, _ = phantom_take
    st, static, model, last = tracked3
    prev = dict(last)
    a = prev["pose/joint_angle"].copy()  # the whole body turned 90 degrees and slid 25 cm away
    a[0] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2])) @ kin.rotvec_to_matrix(a[0]))
    jp = prev["pose/joint_position"].copy()
    jp[0] += [0.25, 0.0, 0.0]
    prev["pose/joint_angle"], prev["pose/joint_position"] = a, jp
    out = st.step(static, model, prev, frames[3])
    assert np.all(out["pose/reseeded"] == 1)
    assert np.all(out["pose/angle_velocity"] == 0) and np.all(out["pose/root_velocity"] == 0)
    assert np.linalg.norm(out["pose/joint_position"] - mot[3], axis=1).max() < 0.06
    nxt = st.step(static, model, out, frames[4])  # and it keeps the body
    assert np.linalg.norm(nxt["pose/joint_position"] - mot[4], axis=1).max() < 0.06


def test_blocked_labels_match_the_exhaustive_rule(phantom_take, tracked3):
    from dancestream.model.body import BodyModel
    from dancestream.stages import labelling as lb
    from dancestream.stages.track import coarse_with_inverse

    g, _, frames, _ = phantom_take
    _, static, model, last = tracked3
    m = BodyModel.from_store(model)
    idx = lb.occupied_voxels(frames[3]["hull/occupancy"])
    pts = g.centres(idx)
    cpts, _, inv = coarse_with_inverse(idx, pts, static.coarse)
    W, o = m.frames(last["pose/joint_angle"], last["pose/joint_position"][0])
    full = lb.key_labels(pts, W, o, m.section)
    assert np.array_equal(lb.key_labels_blocked(pts, inv, cpts, W, o, m.section, n_cand=11), full)
    assert np.mean(lb.key_labels_blocked(pts, inv, cpts, W, o, m.section, n_cand=2) == full) > 0.98


def test_capped_limb_score_does_not_reward_a_swallowing_part(tracked3):
    from dancestream.model.body import BodyModel
    from dancestream.stages.reseed import limb_score

    _, _, model, _ = tracked3
    m = BodyModel.from_store(model)
    a, c = 4, 5  # left upper arm, forearm
    lost = m.core_weight.copy()
    lost[a], lost[c] = 0.2 * m.core_weight[a], 1.6 * m.core_weight[c]  # forearm on the chest
    good = m.core_weight.copy()
    good[a], good[c] = 0.9 * m.core_weight[a], 0.9 * m.core_weight[c]
    assert limb_score(m, lost, a, c) == pytest.approx(0.2 * m.core_weight[a] + m.core_weight[c])
    assert limb_score(m, good, a, c) > limb_score(m, lost, a, c)
    assert limb_score(m, lost, a, c, capped=False) == pytest.approx(0.2 * m.core_weight[a] + 1.6 * m.core_weight[c])


def test_sweep_reseeds_a_lost_arm_without_its_own_candidates(phantom_take, tracked3, coarse3):
    from dancestream.model import kinematics as kin
    from dancestream.stages import fitting as ft
    from dancestream.stages import reseed as rs

    g, mot, frames, _ = phantom_take
    _, static, model, last = tracked3
    m, cpts, cw = coarse3
    ang, root = last["pose/joint_angle"].copy(), last["pose/joint_position"][0]
    ang[4] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(ang[4]) @ kin.rotvec_to_matrix(np.array([0.0, 2.5, 0.0])))
    W, o = m.frames(ang, root)
    part, dist, _ = ft.assign(cpts, W, o, m)
    info = {"assign": part, "dist": dist}
    down, out, fwd = rs._sweep_directions(W, o, 4)[:3]
    assert abs(down @ out) < 1e-9 and abs(np.linalg.norm(fwd) - 1) < 1e-9 and out @ (o[4] - o[1]) > 0
    # no own candidates (max_fits=0): only the sweep can find the arm again
    for sweep, found, share in ((0, False, 0.0), (6, True, 0.0), (6, True, 1.0)):  # share: the gain is new points
        a2, r2, _, mask = rs.reseed_limbs(m, cpts, cw, ang, root, info, None, static.fit, max_fits=0, sweep=sweep, new_share=share)
        err = np.linalg.norm(kin.joints_from_frames(*m.frames(a2, r2), m.bone_length) - mot[3], axis=1)
        assert bool(mask[4]) == found and (err.max() < 0.06) == found


def test_limb_reseed_must_gain_points_nobody_explained():
    from dancestream.stages import reseed as rs

    before = np.array([0.0, 5.0, 1.0, 1.0, 1.0, 0.2, 4.0, 0, 0, 0, 0])
    stolen = before.copy()
    stolen[5], stolen[2] = 1.0, 0.3  # the forearm takes the other arm's points
    found = before.copy()
    found[5] = 1.0  # the forearm takes points nobody explained
    assert rs.new_weight(before, stolen) == pytest.approx(0.1) and rs.new_weight(before, found) == pytest.approx(0.8)
    # p57 f65 (in forearm weights): the limb 1.97 -> 2.20 with 0.05 new, a forearm folded onto
    # the other arm: refused; p43 f162: 1.63 -> 1.96 with 0.25 new, the arm found again: kept
    assert not rs.gain_is_new(1.97, 0.05, 1.1, 1.0) and rs.gain_is_new(1.97, 0.05, 1.1, 0.0)
    assert rs.gain_is_new(1.63, 0.25, 1.1, 1.0)


def test_a_face_region_low_on_the_head_is_no_anchor(phantom_take, tracked3):
    from dancestream.model.body import BodyModel
    from dancestream.stages.track import face_on_head

    _, _, frames, _ = phantom_take
    st, static, model, last = tracked3
    m = BodyModel.from_store(model)
    off = m.skin_offset.copy()
    for share, on in ((0.62, True), (0.79, False)):  # plain tuning faces; p51's face and neck
        off[0, 0] = share * m.bone_length[0]
        assert face_on_head(replace(m, skin_offset=off.copy()), 0.7) == on
    off[0] = np.nan
    assert face_on_head(replace(m, skin_offset=off), 0.7)  # no face model: nothing to drop
    # the phantom's face centroid sits 1 cm below its head top: kept at the default reach, left
    # out of the fit (and of the outputs) with a reach below it
    kept = st.step(static, model, last, frames[3])
    low = st.step(replace(static, face_reach=0.02), model, last, frames[3])
    assert kept["pose/skin_size"][0] > 0 and np.all(np.isfinite(kept["pose/skin_position"][0]))
    assert low["pose/skin_size"][0] == 0 and np.all(np.isnan(low["pose/skin_position"][0]))
    assert np.array_equal(low["pose/skin_size"][1:], kept["pose/skin_size"][1:])


def test_loose_clothes_reseed_limbs_from_feet_and_hull_only(phantom_take, tracked3):
    """In loose clothes a limb is re-seeded only on what the cloth cannot fake: a leg thrown
    off comes back to the foot seen near the floor, an arm to the hull it lies outside of; with
    neither (no feet, no hull) nothing is re-seeded, whatever the weight the limbs explain."""
    from dancestream.model import kinematics as kin
    from dancestream.model.body import BodyModel
    from dancestream.stages import reseed as rs

    g, mot, frames, _ = phantom_take
    ctx = _context(g, mot[0], N_FRAMES)
    _, _, model, last = tracked3
    m = BodyModel.from_store(model)
    assert not rs.loose_limbs(m, 1.6)  # the capsule body wears nothing loose
    assert rs.loose_limbs(m, 0.5) == set(rs.LIMBS)
    st = EllipsoidTracker(loose_ratio=0.5, loose_arm_outside=True)  # every limb taken as loosely clothed; arms re-seeded off the hull too
    static = st.setup(ctx)
    prev = dict(last)
    a = prev["pose/joint_angle"].copy()
    turn = kin.rotvec_to_matrix(np.array([0.0, 1.4, 0.0]))
    for i in (7, 4):  # R-Thigh and L-UpperArm thrown 80 degrees off
        a[i] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(a[i]) @ turn)
    prev["pose/joint_angle"] = a
    out = st.step(static, model, prev, frames[3])
    assert np.all(out["pose/reseeded"][[4, 5, 7, 8]] == 1)
    assert np.linalg.norm(out["pose/joint_position"] - mot[3], axis=1).max() < 0.06
    # the same lost limbs, told by nothing bare: left alone in loose clothes, re-seeded in tight ones
    from dancestream.stages import fitting as ft
    from dancestream.stages.track import coarse_with_inverse

    idx = np.argwhere(frames[3]["hull/occupancy"])
    cp, cw, _ = coarse_with_inverse(idx, g.centres(idx), static.coarse)
    root = prev["pose/joint_position"][0]
    W, o = m.frames(a, root)
    part, dist, _ = ft.assign(cp, W, o, m)
    info = {"assign": part, "dist": dist}
    *_, loose = rs.reseed_limbs(m, cp, cw, a, root, info, None, static.fit, loose_ratio=0.5)
    *_, tight = rs.reseed_limbs(m, cp, cw, a, root, info, None, static.fit)
    assert not loose.any() and tight[[4, 5]].all()


def test_hand_check_rejects_a_false_hand(phantom_take, tracked3, coarse3):
    from dancestream.stages import fitting as ft
    from dancestream.stages import hand_check as hc
    from dancestream.stages.track import anchor_positions, fit_checking_hands

    g, mot, frames, _ = phantom_take
    st, static, model, last = tracked3
    m, cpts, cw = coarse3
    ang0, root0 = last["pose/joint_angle"], last["pose/joint_position"][0]
    W0, o0 = m.frames(ang0, root0)
    anchors = anchor_positions(m, W0, o0)  # where the hands are (the phantom moves little per frame)
    assert hc.HAND_ROWS == (1, 2)
    bad = anchors.copy()
    bad[2] += [0.0, 0.15, -0.25]  # the left hand taken 29 cm away (a skin-like stripe, the other hand)
    ang_b, root_b, _ = ft.fit_articulated(m, cpts, cw, ang0, root0, bad, static.fit)
    ang_c, root_c, _, kept = fit_checking_hands(m, cpts, cw, ang0, root0, bad, static.fit, 0.04, 3)
    assert np.all(np.isfinite(kept[:2])) and np.all(np.isnan(kept[2]))  # face and right hand kept
    wrist = 9  # l_wrist
    err_b = np.linalg.norm(kin_joints(m, ang_b, root_b)[wrist] - mot[3][wrist])
    err_c = np.linalg.norm(kin_joints(m, ang_c, root_c)[wrist] - mot[3][wrist])
    assert err_c < 0.04 and err_b > err_c + 0.03
    # right hands are all kept
    _, _, _, kept = fit_checking_hands(m, cpts, cw, ang0, root0, anchors, static.fit, 0.04, 3)
    assert np.all(np.isfinite(kept))
    # and the tracker with hand_check follows the phantom as the default does
    st2 = EllipsoidTracker(hand_check=0.04)
    _, _, outs = drive(st2, _context(g, mot[0], N_FRAMES), frames[:6])
    assert joint_scores(np.array([o["pose/joint_position"] for o in outs]), mot[:6])["max_m"] < 0.06


def kin_joints(m, ang, root):
    from dancestream.model import kinematics as kin

    W, o = m.frames(ang, root)
    return kin.joints_from_frames(W, o, m.bone_length)


def test_hand_regions_must_lie_at_the_arm_end(tracked3):
    from dancestream.model.body import BodyModel
    from dancestream.stages import hand_check as hc
    from dancestream.stages import skin as sk
    from dancestream.stages.track import anchor_positions

    _, _, model, last = tracked3
    m = BodyModel.from_store(model)
    W, o = m.frames(last["pose/joint_angle"], last["pose/joint_position"][0])
    hands = anchor_positions(m, W, o)
    neck, l_elbow, l_shoulder = o[1], o[5], o[4]
    far = l_shoulder + 1.5 * (hands[2] - l_shoulder)  # beyond the arm's reach
    cents = np.array([hands[1], hands[2], neck + [0.0, 0.0, -0.08], l_elbow + [0.0, 0.0, 0.03], far])
    ok = hc.hand_allowed(m, W, o, cents)
    assert ok.shape == (3, 5) and ok[0].all()  # the face may take any region
    assert ok[1, 0] and ok[2, 1]  # each hand its own
    assert not ok[2, 2:].any() and not ok[1, 2]  # the neck, the elbow, out of reach
    # and track_robust obeys the mask: the left hand's only region nearby is the elbow stripe
    regions = sk.SkinRegions(cents[[0, 3]], np.array([50.0, 50.0]), np.full((2, 3), 200.0), [])
    pred = hands.copy()
    pred[2] = l_elbow + [0.0, 0.0, 0.08]
    size0, colour0 = np.full(3, 50.0), np.full((3, 3), 200.0)
    assert sk.track_robust(regions, pred, size0, colour0)[2] == 1
    assert sk.track_robust(regions, pred, size0, colour0, allowed=hc.hand_allowed(m, W, o, regions.centroid))[2] == -1


def test_torso_yaw_measures_a_turned_slice_and_pulls_the_fit(tracked3):
    from dancestream.model.body import BodyModel
    from dancestream.stages import torso_yaw as ty
    from dancestream.stages.fitting import apply_update

    _, _, model, last = tracked3
    m = BodyModel.from_store(model)
    W, o = m.frames(last["pose/joint_angle"], last["pose/joint_position"][0])
    rng = np.random.default_rng(0)
    true = {1: ty.line_yaw(o, 1) + 0.3, 6: ty.line_yaw(o, 6) - 0.25}  # the hull turned away from the pose
    pts = []
    for part, (r, l) in ty.YAW_LINES.items():  # an elliptic slab (30 x 18 cm) under each line
        mid = 0.5 * (o[r] + o[l])
        u = rng.uniform(-1, 1, (6000, 3))
        u = u[np.hypot(u[:, 0], u[:, 1]) < 1]
        c, s = np.cos(true[part]), np.sin(true[part])
        xy = np.stack([0.15 * u[:, 0], 0.09 * u[:, 1]], axis=1) @ np.array([[c, s], [-s, c]])
        pts.append(np.c_[mid[:2] + xy, mid[2] - 0.02 + 0.015 * u[:, 2]])
    yaw = ty.torso_yaws(np.concatenate(pts), m, W, o)
    for part in ty.YAW_LINES:
        assert abs(ty.wrap(yaw[part] - true[part])) < np.deg2rad(3)
    assert np.isnan(np.delete(yaw, list(ty.YAW_LINES))).all()
    flipped = ty.nearest_headings(yaw + np.pi, o)  # an axis has two headings: the pose's side is kept
    assert abs(ty.wrap(flipped[1] - true[1])) < np.deg2rad(3)
    # a round slice says nothing
    disc = rng.uniform(-0.15, 0.15, (5000, 3))
    disc = disc[np.hypot(disc[:, 0], disc[:, 1]) < 0.15] + 0.5 * (o[2] + o[4]) - [0, 0, 0.02]
    assert np.isnan(ty.torso_yaws(disc, m, W, o)[1])
    # the shoulders' slice at its own height (held_yaw): 10 cm above the slab it sees nothing,
    # and the hips' slice is the default one
    high = ty.torso_yaws(np.concatenate(pts), m, W, o, shoulder_drop=-0.08)
    assert np.isnan(high[1]) and high[6] == yaw[6]
    # Gauss-Newton on the yaw term alone: one step turns the shoulder line onto the measurement
    H, g = np.zeros((36, 36)), np.zeros(36)
    ty.add_yaw_term(H, g, o, np.where(np.arange(11) == 1, true[1], np.nan), 1.0)
    step = -np.linalg.lstsq(H, g, rcond=None)[0]
    a2, r2 = apply_update(last["pose/joint_angle"], last["pose/joint_position"][0], W, step[:3], step[3:].reshape(11, 3))
    _, o2 = m.frames(a2, r2)
    assert abs(ty.wrap(ty.line_yaw(o2, 1) - true[1])) < np.deg2rad(2) < abs(ty.wrap(ty.line_yaw(o, 1) - true[1]))
    # the whole pose turned about the shoulders' midpoint keeps its shape
    a3, r3 = ty.turn_pose(m, last["pose/joint_angle"], last["pose/joint_position"][0], 0.5)
    W3, o3 = m.frames(a3, r3)
    assert abs(ty.wrap(ty.line_yaw(o3, 1) - ty.line_yaw(o, 1) - 0.5)) < 1e-9
    assert np.allclose(0.5 * (o3[2] + o3[4]), 0.5 * (o[2] + o[4]))


def test_arms_held_in_gates_the_plain_shoulder_heading(phantom_take, tracked3):
    """Plain clothes: the hull's shoulder slice pulls the fit (``held_yaw``) only when both
    predicted wrists are near the neck; with the arms out the step is unchanged."""
    from dancestream.model import kinematics as kin
    from dancestream.model.body import BodyModel
    from dancestream.stages import torso_yaw as ty

    g, mot, frames, _ = phantom_take
    st, static, model, last = tracked3
    m = BodyModel.from_store(model)
    W, o = m.frames(last["pose/joint_angle"], last["pose/joint_position"][0])
    assert not ty.arms_held_in(m, W, o, 0.6)  # the phantom's arms hang at its sides
    assert ty.arms_held_in(m, W, o, 10.0)
    # both forearms turned so that their wrists end 3 cm from the neck: held in
    W2, o2 = W.copy(), o.copy()
    for i in (3, 5):
        u = o[1] - o[i]
        o2[i] = o[1] - u / np.linalg.norm(u) * (m.bone_length[i] + 0.03)
        x = u / np.linalg.norm(u)
        y = np.cross([0.0, 0.0, 1.0], x)
        y /= np.linalg.norm(y)
        W2[i] = np.column_stack([x, y, np.cross(x, y)])
    arm = m.bone_length[[2, 4]] + m.bone_length[[3, 5]]
    assert ty.arms_held_in(m, W2, o2, 0.04 / arm.min() + 1e-3)
    one = W.copy(), o.copy()
    one[0][3], one[1][3] = W2[3], o2[3]  # only the right arm in
    assert not ty.arms_held_in(m, *one, 0.04 / arm.min() + 1e-3)
    # the tracker: parsed, on by default, and a closed gate leaves the step as with it off
    from dancestream.stages.track import HELD_YAW
    ctx = _context(g, mot[0], N_FRAMES)
    off = EllipsoidTracker(held_yaw=[])
    assert off.setup(ctx).held_yaw == () and static.held_yaw == HELD_YAW
    _, _, outs = drive(st, ctx, frames[:3])
    _, _, outs_h = drive(off, ctx, frames[:3])
    for k in ("pose/joint_angle", "pose/joint_position", "labels/part"):
        assert np.array_equal(outs[-1][k], outs_h[-1][k]), k
    # an open gate (every wrist counts as held in) turns the fit's shoulder line toward the slice
    _, _, outs_o = drive(EllipsoidTracker(held_yaw=[100.0, 0.5, -0.04]), ctx, frames[:3])
    assert not np.array_equal(outs[-1]["pose/joint_angle"], outs_o[-1]["pose/joint_angle"])
    assert np.all(np.isfinite(kin.rotvec_to_matrix(outs_o[-1]["pose/joint_angle"])))


def test_fit_kernels_match_the_per_section_formulas(phantom_take, tracked3, coarse3):
    from dancestream.model import kinematics as kin
    from dancestream.model import shape as shp
    from dancestream.stages import fit_kernels as fk
    from dancestream.stages import fitting as ft

    g, _, frames, _ = phantom_take
    _, static, model, last = tracked3
    m, cpts, cw = coarse3
    W, o = m.frames(last["pose/joint_angle"], last["pose/joint_position"][0])
    parts, Ws, os_, secs, flags = ft.cores(m, W, o)
    d = fk.core_distances(cpts, Ws, os_, secs)
    ref = np.stack([shp.section_distance(cpts, Ws[s], os_[s], secs[s]) for s in range(len(secs))], axis=1)
    assert d.shape == ref.shape and np.array_equal(d, ref)
    # the normal equations against the per-point, per-row formulas of fitting._section_residuals
    sidx, cut = np.argmin(d, axis=1), 2.0
    dist = d[np.arange(len(cpts)), sidx]
    keep = dist < cut
    H, gv = np.zeros((36, 36)), np.zeros(36)
    fk.add_section_terms(H, gv, cpts, cw, dist, sidx, keep, cut, parts, Ws, os_, secs, flags, o, 1.0)
    H2, g2 = np.zeros((36, 36)), np.zeros(36)
    for k in range(len(secs)):
        sel = np.flatnonzero(keep & (sidx == k))
        if len(sel) == 0:
            continue
        i = parts[k]
        e, G = ft._section_residuals((cpts[sel] - os_[k]) @ Ws[k], secs[k], *flags[k])
        w = cw[sel] * (1.0 - (dist[sel] / cut) ** 2) ** 2
        for r in range(3):
            u = Ws[k] @ G[:, r].T  # (3, n): the residual's gradient wrt the point
            J = np.zeros((len(sel), 36))
            J[:, 0:3] = -u.T
            for a in kin.CHAIN[i]:
                J[:, 3 + 3 * a : 6 + 3 * a] = np.cross(u.T, cpts[sel] - o[a])
            H2 += (J * w[:, None]).T @ J
            g2 += (J * w[:, None]).T @ e[:, r]
    assert np.abs(H).max() > 0 and np.allclose(H, H2, rtol=1e-9, atol=1e-9 * np.abs(H).max())
    assert np.allclose(gv, g2, rtol=1e-9, atol=1e-9 * np.abs(gv).max())


def test_unreachable_voxels_take_the_nearest_label():
    from scipy.spatial import cKDTree

    from dancestream.stages import labelling as lb

    rng = np.random.default_rng(3)
    idx = np.argwhere(rng.random((30, 30, 30)) < 0.3) + 5
    box = lb.Box(idx)
    lab = rng.integers(1, 12, len(idx)).astype(np.uint8)
    left = rng.random(len(idx)) < 0.01
    lab[left] = 0
    got = lb._nearest_label_local(box, lab, left, margin=8)
    assert got is not None and got.dtype == np.uint8
    d, j = cKDTree(idx[~left]).query(idx[left], k=30)
    decided = got > 0
    assert decided.mean() > 0.3 and (~decided).any()  # random labels: many ties between parts
    for q in range(len(got)):
        near = lab[~left][j[q][d[q] == d[q, 0]]]
        assert d[q, 29] > d[q, 0]  # all equally near voxels were seen
        assert (got[q] == near[0] and np.all(near == near[0])) if decided[q] else len(set(near)) > 1
    full = lb.keep_largest(box, np.where(left, 0, lab).astype(np.uint8))
    assert np.all(full > 0)


def test_plain_labels_take_arm_containment_from_the_cores(tracked3):
    """An arm whose frame-0 labelling section is deeper than its core (the hand, sleeve folds)
    no longer takes the chest's voxels beyond its core when it lies on the chest."""
    from dancestream.model.body import BodyModel
    from dancestream.stages import label_key as lk
    from dancestream.stages import labelling as lb

    _, _, model, last = tracked3
    m = BodyModel.from_store(model)
    sec = m.section.copy()
    sec[lk.ARMS, 5] = 2.0 * m.core[lk.ARMS, 5]  # as the synthetic plain takes' arms: depth radius twice the core's
    ls = lk.label_sections(sec, m.core, 0.9, 1.2)
    assert np.allclose(ls[lk.ARMS, 4:6], 0.9 * m.core[lk.ARMS, 4:6]) and np.allclose(ls[[0, 1, 6], 4:6], 1.2 * sec[[0, 1, 6], 4:6])
    assert np.array_equal(np.delete(ls, [4, 5], axis=1), np.delete(sec, [4, 5], axis=1))
    W, o = m.frames(last["pose/joint_angle"], last["pose/joint_position"][0])
    i = 3  # R-ForeArm: points along its bone, offset on its local z beyond its core but inside the inflated section
    x = np.linspace(0.3, 0.7, 5) * m.bone_length[i]
    pts = o[i] + (np.stack([x, np.full(5, sec[i, 2]), np.full(5, sec[i, 3] + 1.4 * m.core[i, 5])], 1)) @ W[i].T
    # a trunk 12 cm behind them along the same axis: inside its section, farther from its bone
    W2, o2 = W.copy(), o.copy()
    W2[1], o2[1] = W[i], o[i] + W[i] @ np.array([0.0, sec[i, 2], sec[i, 3] + 1.4 * m.core[i, 5] + 0.12])
    assert sec[1, 5] > 0.12 and sec[1, 0] <= 0.3 * m.bone_length[i] and sec[1, 1] >= 0.7 * m.bone_length[i]
    assert np.all(lb.key_labels(pts, W2, o2, sec) == i + 1)  # the inflated section claims the chest
    assert np.all(lb.key_labels(pts, W2, o2, ls) == 2)  # the core's containment leaves it to the Body


def test_plain_labels_leave_the_flesh_below_the_hip_to_the_waist(tracked3):
    """Points on a thigh's bone just below the hip, inside the Waist's section too, went to the
    thigh (its section starts at the hip); with the thighs' containment starting later
    (label_key.later_starts) they are the Waist's, while the rest of the thigh stays the thigh's;
    the shins' start moves below the knee the same way."""
    from dancestream.model import shape as shp
    from dancestream.model.body import BodyModel
    from dancestream.stages import label_key as lk
    from dancestream.stages import labelling as lb

    _, static, model, last = tracked3
    assert static.label_starts == lk.LABEL_STARTS  # the tracker's default
    m = BodyModel.from_store(model)
    W, o = m.frames(last["pose/joint_angle"], last["pose/joint_position"][0])
    sec = lk.label_sections(m.section, m.core)
    later = lk.later_starts(sec, m.bone_length, 0.085, 0.06)
    assert np.array_equal(np.delete(later, 0, axis=1), np.delete(sec, 0, axis=1))
    assert np.allclose(later[list(lk.THIGHS), 0] - sec[list(lk.THIGHS), 0], 0.085 * m.bone_length[list(lk.THIGHS)])
    for thigh, shin in zip(lk.THIGHS, lk.SHINS):
        L = m.bone_length[thigh]
        # just below the hip, two thirds of the way from the thigh's bone to the Waist's (the groin)
        axis = o[6] + W[6][:, 0] * ((o[thigh] - o[6]) @ W[6][:, 0])
        near_hip = o[thigh] + (2 / 3) * (axis - o[thigh]) + np.outer(np.array([0.02, 0.04, 0.06]) * L, W[thigh][:, 0])
        for part in (6, thigh):  # inside both sections
            assert np.all(shp.section_key(near_hip, W[part], o[part], sec[part]) < 10.0)
        assert np.all(lb.key_labels(near_hip, W, o, sec) == thigh + 1)
        assert np.all(lb.key_labels(near_hip, W, o, later) == 7)  # Waist
        mid = o[thigh] + np.outer(np.array([0.3, 0.5, 0.7]) * L, W[thigh][:, 0])
        assert np.all(lb.key_labels(mid, W, o, later) == thigh + 1)
        # on the shin's bone just below the knee: now in the shin's overshoot (key + 1)
        below_knee = o[shin] + np.outer(np.array([0.01, 0.03]) * m.bone_length[shin], W[shin][:, 0])
        k0 = shp.section_key(below_knee, W[shin], o[shin], sec[shin])
        assert np.all(k0 < 1.0) and np.all(shp.section_key(below_knee, W[shin], o[shin], later[shin]) >= k0 + 1.0)


def test_feet_joined_by_a_hem_are_found_below_it():
    """Two feet on the floor joined by cloth at the slab's top: one blob for feet_observed, two
    for bare_ends.feet_at_levels, each within 2 cm of its foot's slab centroid and matched to
    the right shin."""
    from types import SimpleNamespace

    from dancestream.stages import bare_ends as be
    from dancestream.stages import init as ini

    g = Grid()
    ii, jj, kk = np.meshgrid(np.arange(200), np.arange(200), np.arange(16), indexing="ij")
    cen = g.centres(np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1))
    feet = [(np.abs(cen[:, 0] - 0.05) < 0.06) & (np.abs(cen[:, 1] - y) < 0.05) for y in (-0.12, 0.10)]
    hem = (np.abs(cen[:, 0] - 0.05) < 0.06) & (np.abs(cen[:, 1]) < 0.15) & (cen[:, 2] > 0.11)
    body = (feet[0] | feet[1] | hem) & (cen[:, 2] < 0.15)
    idx = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)[body]
    pts = g.centres(idx)
    true = [cen[f & (cen[:, 2] < 0.155)].mean(axis=0) for f in feet]
    P = 11
    slab = np.full(P, np.nan)
    slab[[8, 10]] = 0.155
    anchor = np.full((P, 3), np.nan)
    anchor[8], anchor[10] = true[1] + [0.03, 0.02, 0.0], true[0] + [-0.02, 0.03, 0.0]  # predicted: R-Shin on the +y foot
    m = SimpleNamespace(slab_top=slab, foot_anchor=anchor)
    W, o = np.repeat(np.eye(3)[None], P, axis=0), np.zeros((P, 3))
    assert ini.feet_observed(pts, idx, m, W, o) is None
    got = be.feet_at_levels(pts, idx, m, W, o)
    assert got is not None and np.isnan(got[[0, 1, 7, 9]]).all()
    assert np.linalg.norm(got[8] - true[1]) < 0.02 and np.linalg.norm(got[10] - true[0]) < 0.02
    assert np.isnan(be.feet_at_levels(pts, idx, m, W, o + [0.3, 0, 0], gate=0.15)).all()  # gated


def test_face_at_the_hull_top_reseeds_a_body_lost_in_it(phantom_take, tracked3, coarse3):
    """A pose slid down 30 cm and turned a quarter turn (its head in the torso's hull, as a lost
    pose sits in a robe): the face seen under the hull's top contradicts it, and the re-seed
    from the face brings every joint back within 6 cm; the true pose is not contradicted."""
    from dataclasses import replace

    from dancestream.model import kinematics as kin
    from dancestream.stages import fitting as ft
    from dancestream.stages import head_first as hf
    from dancestream.stages import hull_terms as ht
    from dancestream.stages import labelling as lb

    g, mot, frames, _ = phantom_take
    _, static, _, _ = tracked3
    m, cpts, cw = coarse3
    m = replace(m, skin_offset=m.skin_offset.copy())
    m.skin_offset[0] = [0.12, 0.09, 0.0]  # a face on the front of the head (head frame: x down the bone)
    W, o = kin.frames_from_joints(mot[3])
    ang, _ = kin.pose_from_frames(W, o)
    root = mot[3][0].copy()
    face = hf.face_position(m, *m.frames(ang, root))
    top = hf.hull_top(cpts, cw)
    assert top is not None and np.linalg.norm(top[:2] - root[:2]) < 0.05
    lost = ang.copy()
    lost[0] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2])) @ kin.rotvec_to_matrix(ang[0]))
    lroot = root - [0.0, 0.0, 0.3]
    assert hf.face_contradicts(m, *m.frames(lost, lroot), face) and not hf.face_contradicts(m, *m.frames(ang, root), face)
    back = ang.copy()  # turned a half turn in place: the face on the other side of the head
    back[0] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(np.array([0.0, 0.0, np.pi])) @ kin.rotvec_to_matrix(ang[0]))
    assert hf.face_turned(m, *m.frames(back, root), face, top) and not hf.face_turned(m, *m.frames(ang, root), face, top)
    idx = lb.occupied_voxels(frames[3]["hull/occupancy"])
    hull = ht.HullLookup.build(idx, g, cpts)
    part, dist, _ = ft.assign(cpts, *m.frames(lost, lroot), m)
    a2, r2, _, done = hf.reseed_from_face(m, cpts, cw, lost, lroot, {"assign": part, "dist": dist}, face, top, static.fit, hull=hull)
    assert done
    assert np.linalg.norm(m.joints(a2, r2) - mot[3], axis=1).max() < 0.06


def test_a_hand_seen_far_from_a_lost_arm_reseeds_it(phantom_take, tracked3, coarse3):
    """An arm lost while its hand was hidden: the hand seen again far from where the pose puts
    it (beyond the gate around the prediction) is found by hand_check.lost_hands (not the face,
    not a region of another size or out of the arm's reach) and re-seeds the arm bent toward
    it (reseed.bent_towards), though nothing else tells the arm is lost."""
    from dancestream.model import kinematics as kin
    from dancestream.model.body import ANCHOR_PART
    from dancestream.stages import fitting as ft
    from dancestream.stages import hand_check as hc
    from dancestream.stages import hull_terms as ht
    from dancestream.stages import reseed as rs
    from dancestream.stages import skin as sk

    g, mot, frames, _ = phantom_take
    _, static, model, last = tracked3
    m, cpts, cw = coarse3
    ang, root = last["pose/joint_angle"].copy(), last["pose/joint_position"][0]
    ang[4] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(ang[4]) @ kin.rotvec_to_matrix(np.array([0.0, 0.0, -1.3])))  # L-UpperArm swung 75 degrees
    ang[5] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(ang[5]) @ kin.rotvec_to_matrix(np.array([0.0, 1.0, 0.0])))  # elbow bent
    W, o = m.frames(ang, root)
    fr = frames[3]
    idx = np.argwhere(fr["hull/occupancy"])
    regions = sk.skin_regions(fr["colour/surface"], fr["colour/rgb"], g, occupied=idx)
    size0 = np.array([m.skin_size[i] for i in ANCHOR_PART])
    colour0 = np.array([m.skin_colour[i] for i in ANCHOR_PART])
    hand = mot[3][JOINTS.index("l_wrist")]
    true_r = int(np.argmin(np.linalg.norm(regions.centroid - hand, axis=1)))
    face_r = int(np.argmin(np.linalg.norm(regions.centroid - mot[3][JOINTS.index("head_top")], axis=1)))
    pred = hc.hand_offsets(m, W, o, regions.centroid[[true_r] * 3])
    assert pred[2] > 0.15  # beyond track_robust's gate around the predicted hand
    pick = np.array([face_r, -1, -1])
    lost = hc.lost_hands(m, W, o, regions.centroid, regions.size, regions.colour, pick, size0, colour0, 3.0, 35.0)
    assert lost[2] == true_r and lost[0] == -1
    # a region of another size, or the right colour out of the arm's reach, is no hand
    big = regions.size.copy()
    big[true_r] = 4 * size0[2]
    assert hc.lost_hands(m, W, o, regions.centroid, big, regions.colour, pick, size0, colour0, 3.0, 35.0)[2] != true_r
    away = regions.centroid.copy()
    away[true_r] = o[4] + [0.0, 1.0, 0.0]
    assert hc.lost_hands(m, W, o, away, regions.size, regions.colour, pick, size0, colour0, 3.0, 35.0)[2] != true_r
    # the arm bent toward the hand ends there
    d0 = float(np.linalg.norm(m.skin_offset[5] - [m.bone_length[5], 0.0, 0.0]))
    hull = ht.HullLookup.build(idx, g, cpts)
    target = regions.centroid[true_r]
    a_b = rs.bent_towards(m, ang, root, 4, 5, target, d0, hull)
    Wb, ob = m.frames(a_b, root)
    assert np.linalg.norm(ob[5] + Wb[5][:, 0] * (m.bone_length[5] + d0) - target) < 0.02
    assert np.allclose(ob[4], o[4]) and np.allclose(a_b[[0, 1, 2, 3, 6, 7, 8, 9, 10]], ang[[0, 1, 2, 3, 6, 7, 8, 9, 10]])
    # only the found hand tells the arm is lost (the weight tests switched off)
    part, dist, _ = ft.assign(cpts, W, o, m)
    info = {"assign": part, "dist": dist}
    anchors = np.full((3, 3), np.nan)
    anchors[0] = regions.centroid[face_r]
    kw = dict(lost_ratio=0.0, unexplained_ratio=np.inf, hull=hull)
    *_, none = rs.reseed_limbs(m, cpts, cw, ang, root, info, anchors, static.fit, **kw)
    assert not none.any()
    found = np.full((3, 3), np.nan)
    found[2] = target
    a2, r2, _, mask = rs.reseed_limbs(m, cpts, cw, ang, root, info, anchors, static.fit, **kw, found=found)
    assert mask[4] == 1 and mask[5] == 1 and not mask[[2, 3]].any()
    err = np.linalg.norm(kin.joints_from_frames(*m.frames(a2, r2), m.bone_length) - mot[3], axis=1)
    assert err.max() < 0.06
    # a found hand the hull's arm cannot reach is not taken (the fitted hand must land on it,
    # the arm inside the hull); the arm's own candidates still run, as it was told lost
    found[2] = target + [0.0, 0.0, 0.35]
    a3, r3, _, _ = rs.reseed_limbs(m, cpts, cw, ang, root, info, anchors, static.fit, **kw, found=found)
    W3, o3 = m.frames(a3, r3)
    assert hc.hand_offsets(m, W3, o3, found)[2] > 0.1
    assert np.linalg.norm(kin.joints_from_frames(W3, o3, m.bone_length) - mot[3], axis=1).max() < 0.06


def test_two_lost_hands_take_the_regions_nearest_their_own_arms(coarse3):
    """Both hands lost together (held in front of the chest, close to each other): two regions of
    a hand's colour, each where the prediction puts one hand, but each of the other hand's
    frame-0 size and colour. By size and colour alone each hand takes the other's region (p41
    f159-161); with the distance from the predicted hand (dist_scale) each takes its own."""
    from dancestream.model.body import ANCHOR_PART
    from dancestream.stages import hand_check as hc
    from dancestream.stages import reseed as rs
    from dancestream.stages.track import anchor_positions

    m, _, _ = coarse3
    ang, root = m.rest_angle.copy(), np.zeros(3)
    W, o = m.frames(ang, root)
    front = o[1] + 0.25 * W[1][:, 0]  # down the chest from the neck
    fwd = np.cross(W[1][:, 0], o[4] - o[2])
    fwd /= np.linalg.norm(fwd)
    side = (o[2] - o[4]) / np.linalg.norm(o[2] - o[4])
    for (a, c), s in (((2, 3), 1.0), ((4, 5), -1.0)):  # each hand 9 cm to its own side, in front
        target = front + 0.2 * fwd + s * 0.09 * side
        ang = rs.bent_towards(m, ang, root, a, c, target, hc.hand_distance(m, c))
    W, o = m.frames(ang, root)
    hands = anchor_positions(m, W, o)[1:]
    assert 0.08 < np.linalg.norm(hands[0] - hands[1]) < 0.3
    size0 = np.array([m.skin_size[i] for i in ANCHOR_PART], dtype=np.float64)
    size0[1:] = [200.0, 120.0]
    colour0 = np.array([[170.0, 140.0, 120.0], [180.0, 150.0, 130.0], [170.0, 140.0, 122.0]])
    # region 0 near the right hand looks like the left one, region 1 near the left like the right
    cents = hands + [0.0, 0.0, 0.01]
    sizes = size0[[2, 1]]
    cols = colour0[[2, 1]]
    pick = np.array([-1, -1, -1])
    swapped = hc.lost_hands(m, W, o, cents, sizes, cols, pick, size0, colour0, 3.0, 35.0)
    assert swapped[1:].tolist() == [1, 0]
    own = hc.lost_hands(m, W, o, cents, sizes, cols, pick, size0, colour0, 3.0, 35.0, dist_scale=0.2)
    assert own[1:].tolist() == [0, 1]


def test_lost_hands_may_shrink_but_not_grow(coarse3):
    """A hand pressed on the body shows fewer surface voxels (p61: 40-95 of 318): with ``shrink``
    6 a region five times smaller than the frame-0 hand is a lost hand, one five times larger
    is not (``size_ratio`` 3 still bounds growth); without ``shrink`` neither."""
    from dancestream.model.body import ANCHOR_PART
    from dancestream.stages import hand_check as hc
    from dancestream.stages.track import anchor_positions

    m, _, _ = coarse3
    W, o = m.frames(m.rest_angle, np.zeros(3))
    hand = anchor_positions(m, W, o)[2]
    size0 = np.array([400.0, 200.0, 200.0])
    colour0 = np.array([[170.0, 140.0, 120.0]] * 3)
    pick = np.array([-1, -1, -1])
    cents = (hand + [0.0, 0.0, 0.02])[None]
    for size, shrink, want in ((40.0, 6.0, 0), (40.0, 0.0, -1), (1000.0, 6.0, -1), (100.0, 0.0, 0)):
        got = hc.lost_hands(m, W, o, cents, np.array([size]), colour0[:1], pick, size0, colour0, 3.0, 35.0, shrink=shrink)
        assert got[2] == want, (size, shrink, got)
    assert ANCHOR_PART[2] == 5


def test_hands_are_alike_in_size():
    """A hand seen only in part at frame 0 (p59: 31 voxels, the other 181) is sized as the larger
    one; hands within 3x of each other (p57: 510, 1003), the face and a hand not seen at frame 0
    (0) keep theirs; with it a whole left hand (300
    voxels) is a lost hand's size, without it not."""
    from dancestream.stages import hand_check as hc

    assert hc.alike_hands(np.array([269.0, 181.0, 31.0])).tolist() == [269.0, 181.0, 181.0]
    assert hc.alike_hands(np.array([269.0, 0.0, 31.0])).tolist() == [269.0, 0.0, 31.0]
    assert hc.alike_hands(np.array([0.0, 510.0, 1003.0])).tolist() == [0.0, 510.0, 1003.0]  # within 3x: kept
    size0 = np.array([269.0, 181.0, 31.0])
    ratio = 3.0
    assert not abs(np.log(300.0 / size0[2])) <= np.log(ratio)
    assert abs(np.log(300.0 / hc.alike_hands(size0)[2])) <= np.log(ratio)


def test_bare_feet_below_a_robe_outweigh_its_cloth(tracked3, coarse3):
    """Cloth hanging in front of the shins (a robe pulled forward by a lifted knee) drags the
    feet off the floor blobs; with the points below the frame-0 feet slab weighted up
    (``FitParams.foot_gain``) the fitted feet stay where the fit without the cloth puts them."""
    from dataclasses import replace

    from dancestream.stages import fitting as ft

    m, cpts, cw = coarse3
    _, static, _, last = tracked3
    ang, root = last["pose/joint_angle"], last["pose/joint_position"][0]
    slab = float(np.nanmax(m.slab_top))
    assert np.isfinite(slab) and np.sum(cpts[:, 2] < slab) >= 10
    W, o = m.frames(ang, root)
    cloth = []
    for i in (8, 10):  # a sheet 9 cm in front of each shin, from its knee down to the slab
        t = np.linspace(0.0, 1.0, 12)[:, None]
        line = o[i] + t * (W[i][:, 0] * m.bone_length[i])
        fwd = W[i][:, 2] - W[i][:, 0] * (W[i][:, 2] @ W[i][:, 0])
        cloth.append((line + 0.09 * fwd / np.linalg.norm(fwd))[line[:, 2] > slab])
    cloth = np.concatenate(cloth)
    pts, w = np.r_[cpts, cloth], np.r_[cw, np.full(len(cloth), 8.0 * np.median(cw))]

    def feet(params, p, wt):
        a, r, _ = ft.fit_articulated(m, p, wt, ang, root, None, params)
        Wf, of = m.frames(a, r)
        return np.array([of[i] + Wf[i] @ m.foot_anchor[i] for i in (8, 10)])

    ref = feet(static.fit, cpts, cw)
    plain = np.linalg.norm(feet(static.fit, pts, w) - ref, axis=1).max()
    gained = np.linalg.norm(feet(replace(static.fit, foot_gain=3.0), pts, w) - ref, axis=1).max()
    assert plain > 0.04 and gained < 0.65 * plain  # 6.6 -> 3.5 cm
    # weights: only the points below the slab are scaled
    wf = ft.foot_weighted(m, pts, w, 3.0)
    low = pts[:, 2] < slab
    assert np.allclose(wf[low], 3.0 * w[low]) and np.array_equal(wf[~low], w[~low])
    assert ft.foot_weighted(m, pts, w, 1.0) is w


def test_loose_labels_leave_the_sleeve_bag_to_the_trunk(tracked3):
    """In loose clothes the final labels come from the cores: points hanging 1.5 core radii
    below a forearm (inside its frame-0 labelling section, which holds the T-pose's sleeve bag)
    next to a trunk go to the trunk, not to the arm."""
    from dancestream.model.body import BodyModel
    from dancestream.stages import label_key as lk
    from dancestream.stages import labelling as lb

    _, _, model, last = tracked3
    m = BodyModel.from_store(model)
    sec = m.section.copy()
    i = 3  # R-ForeArm, with a sleeve bag reaching 4 core radii down its local z
    sec[i, 5] = 4.0 * m.core[i, 5]
    cs = lk.core_sections(m.core, 1.0)
    assert np.array_equal(cs, m.core) and np.allclose(lk.core_sections(m.core, 1.2)[:, 4:6], 1.2 * m.core[:, 4:6])
    W, o = m.frames(last["pose/joint_angle"], last["pose/joint_position"][0])
    x = np.linspace(0.3, 0.7, 5) * m.bone_length[i]
    off = m.core[i, 3] + 1.5 * m.core[i, 5]
    pts = o[i] + np.stack([x, np.full(5, m.core[i, 2]), np.full(5, off)], 1) @ W[i].T
    # a trunk 10 cm beyond them along the same axis
    W2, o2 = W.copy(), o.copy()
    W2[1], o2[1] = W[i], o[i] + W[i] @ np.array([0.0, m.core[i, 2], off + 0.10])
    sec2, core2 = sec.copy(), cs.copy()
    sec2[1, 0], sec2[1, 1] = core2[1, 0], core2[1, 1] = 0.0, m.bone_length[i]
    assert np.all(lb.key_labels(pts, W2, o2, sec2) == i + 1)  # the bag's section claims them
    assert np.all(lb.key_labels(pts, W2, o2, core2) == 2)  # the cores leave them to the Body


def test_feet_follow_the_hip_line_when_the_legs_crossed():
    """Legs that crossed under a robe (each shin's predicted foot over the other foot) take
    each other's feet when matched by distance; matched by their order along the hip line, the
    right foot goes to the right shin, unless the feet lie too close along that line."""
    from types import SimpleNamespace

    from dancestream.stages import init as ini

    g = Grid()
    ii, jj, kk = np.meshgrid(np.arange(200), np.arange(200), np.arange(12), indexing="ij")
    idx_all = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)
    cen = g.centres(idx_all)
    # right hip on -y: the right foot at y = -0.10, the left at +0.08, apart
    feet = [(np.abs(cen[:, 0] - 0.05) < 0.06) & (np.abs(cen[:, 1] - y) < 0.04) for y in (-0.10, 0.08)]
    body = feet[0] | feet[1]
    idx, pts = idx_all[body], cen[body]
    true = [cen[f].mean(axis=0) for f in feet]
    P = 11
    slab = np.full(P, np.nan)
    slab[[8, 10]] = 0.2
    anchor = np.full((P, 3), np.nan)
    anchor[8], anchor[10] = true[1] + [0.0, 0.02, 0.0], true[0] + [0.0, -0.02, 0.0]  # crossed: R-Shin over the left foot
    m = SimpleNamespace(slab_top=slab, foot_anchor=anchor)
    W, o = np.repeat(np.eye(3)[None], P, axis=0), np.zeros((P, 3))
    o[7], o[9] = [0.05, -0.09, 0.9], [0.05, 0.09, 0.9]  # hips: R-Thigh's and L-Thigh's joints
    by_dist = ini.feet_observed(pts, idx, m, W, o, gate=np.inf)
    assert np.linalg.norm(by_dist[8] - true[1]) < 0.01  # swapped
    by_hips = ini.feet_observed(pts, idx, m, W, o, gate=np.inf, lateral=0.05)
    assert np.linalg.norm(by_hips[8] - true[0]) < 0.01 and np.linalg.norm(by_hips[10] - true[1]) < 0.01
    o2 = o.copy()
    o2[7], o2[9] = [-0.09, 0.0, 0.9], [0.09, 0.0, 0.9]  # hip line across the feet's line: too close along it
    assert np.linalg.norm(ini.feet_observed(pts, idx, m, W, o2, gate=np.inf, lateral=0.05)[8] - true[1]) < 0.01


def _right_arm_turned_down(phantom_take):
    """Frame 3 of the phantom take after 4 tracked frames, and the pose with the right arm turned
    70 deg down (its predicted hand far from the seen one): ``(grid, model, skin model, frame,
    occupied voxels, seen anchors, W, o)``."""
    from dancestream.model.body import BodyModel
    from dancestream.stages import labelling as lb
    from dancestream.stages.fitting import apply_update
    from dancestream.stages.skin import SkinModel

    g, mot, frames, _ = phantom_take
    st = EllipsoidTracker(skin_model=True)
    _, model, outs = drive(st, _context(g, mot[0], N_FRAMES), frames[:4])
    m, skm = BodyModel.from_store(model), SkinModel.from_array(model["model/skin_model"])
    last, fr = outs[-1], frames[3]
    idx = lb.occupied_voxels(fr["hull/occupancy"])
    seen = last["pose/skin_position"]
    ang, root = last["pose/joint_angle"], last["pose/joint_position"][0]
    W, o = m.frames(ang, root)
    delta = np.zeros((11, 3))
    delta[2] = W[1][:, 2] * np.deg2rad(70.0)
    a2, r2 = apply_update(ang, root, W, np.zeros(3), delta)
    W2, o2 = m.frames(a2, r2)
    return g, m, skm, fr, idx, seen, W2, o2


def test_lost_hands_are_found_within_the_arms_reach(phantom_take):
    """A hand not found near its prediction (its forearm sunk into a sleeve) is found again
    anywhere within its arm's reach by size and colour, for the limb re-seeds; seen hands are
    left alone, and the face is not taken for a hand."""
    from dancestream.stages import lost_hands as lh
    from dancestream.stages.skin import NEAR_PRIOR

    # the right arm turned 70 degrees down about the body's forward axis: its hand is far from the pose's wrist
    g, m, skm, fr, idx, seen, W2, o2 = _right_arm_turned_down(phantom_take)
    assert np.isfinite(seen).all()
    wrist2 = o2[3] + W2[3][:, 0] * m.bone_length[3]
    assert np.linalg.norm(wrist2 - seen[1]) > 0.25
    lost = seen.copy()
    lost[1:] = np.nan  # both hands lost, the face seen
    kw = dict(prior=NEAR_PRIOR)  # the phantom's flat colours: the model's own prior takes none
    found = lh.far_hands(m, W2, o2, lost, fr["colour/surface"], fr["colour/rgb"], g, idx, skm, **kw)
    assert np.isnan(found[0]).all()
    assert np.linalg.norm(found[1] - seen[1]) < 0.03 and np.linalg.norm(found[2] - seen[2]) < 0.03
    # seen hands: nothing to find
    assert np.isnan(lh.far_hands(m, W2, o2, seen, fr["colour/surface"], fr["colour/rgb"], g, idx, skm, **kw)).all()
    # a hand lost while only the face's region is in reach: not taken for it
    gone = fr["colour/surface"].copy()
    for k in (1, 2):
        near = np.linalg.norm(g.centres(idx) - seen[k], axis=1) < 0.12
        gone[tuple(idx[near].T)] = False
    assert np.isnan(lh.far_hands(m, W2, o2, lost, gone, fr["colour/rgb"], g, idx, skm, **kw)[1:]).all()


def test_a_lost_hand_does_not_take_the_other_arms_hand(phantom_take):
    """Where the arms cross, the other hand may lie within a lost hand's reach: with ``cross``
    the far-hands search does not take a region better explained by the other arm (nearer its
    predicted hand, or its anchor) for the lost one, and two lost hands share the regions out
    jointly; without it the first lost hand took the other's."""
    from dancestream.stages import lost_hands as lh
    from dancestream.stages.skin import NEAR_PRIOR

    g, m, skm, fr, idx, seen, W2, o2 = _right_arm_turned_down(phantom_take)
    # ... and predicted across the body (the arms crossing): the left hand lies within its reach
    o2[2:4] += (seen[2] - o2[2]) * [0.0, 0.6, 0.0]
    assert np.linalg.norm(seen[2] - o2[2]) < m.bone_length[2] + m.bone_length[3]
    # the right hand unseen (hidden in its sleeve): only the left hand's region is left
    surf = fr["colour/surface"].copy()
    near = np.linalg.norm(g.centres(idx) - seen[1], axis=1) < 0.12
    surf[tuple(idx[near].T)] = False
    lost = seen.copy()
    lost[1:] = np.nan
    kw = dict(prior=NEAR_PRIOR, max_cost=50.0)  # loose: any region of about a hand's size and colour
    loose = lh.far_hands(m, W2, o2, lost, surf, fr["colour/rgb"], g, idx, skm, **kw)
    assert np.linalg.norm(loose[1] - seen[2]) < 0.03 and np.isnan(loose[2]).all()  # the failure guarded against
    safe = lh.far_hands(m, W2, o2, lost, surf, fr["colour/rgb"], g, idx, skm, cross=True, **kw)
    assert np.isnan(safe[1]).all() and np.linalg.norm(safe[2] - seen[2]) < 0.03
    # a region beyond the forearm and hand's reach of the lost arm's predicted elbow is not its hand
    d0 = np.linalg.norm(m.skin_offset[3] - [m.bone_length[3], 0.0, 0.0])
    beyond = np.linalg.norm(seen[2] - o2[3]) - m.bone_length[3] - d0
    assert beyond > 0.05
    assert np.isnan(lh.far_hands(m, W2, o2, lost, surf, fr["colour/rgb"], g, idx, skm, elbow_reach=beyond - 0.05, **kw)[1]).all()
    assert np.isfinite(lh.far_hands(m, W2, o2, lost, surf, fr["colour/rgb"], g, idx, skm, elbow_reach=beyond + 0.05, **kw)[1]).all()
    # the left hand seen at its anchor, its arm predicted elsewhere: the anchor alone keeps the
    # right hand off its region (the gap around other anchors off: face_gap -1)
    one = lost.copy()
    one[2] = seen[2]
    W3, o3 = W2.copy(), o2.copy()
    o3[4:6] += [0.0, 1.0, 0.0]
    kw.update(face_gap=-1.0)
    assert np.isfinite(lh.far_hands(m, W3, o3, one, surf, fr["colour/rgb"], g, idx, skm, **kw)[1]).all()
    assert np.isnan(lh.far_hands(m, W3, o3, one, surf, fr["colour/rgb"], g, idx, skm, cross=True, **kw)[1]).all()


def test_strict_far_hands_first_keep_a_hand_the_guarded_search_rejects(phantom_take):
    """Hands held together, the lost right hand's prediction further off than the seen left
    hand: the guarded (cross) search rejects the true right hand as nearer the left one (k58
    f30); searched strictly first (unguarded) and loosely only for what that leaves lost, it is
    taken, and a hand the strict search misses is still found by the loose one."""
    from dancestream.stages import lost_hands as lh
    from dancestream.stages.skin import NEAR_PRIOR

    g, m, skm, fr, idx, seen, W2, o2 = _right_arm_turned_down(phantom_take)
    pred = o2[3] + W2[3] @ m.skin_offset[3]
    # the left hand seen 0.15 m from the right one (held together; outside the 0.12 m gap)
    toward = (pred - seen[1]) / np.linalg.norm(pred - seen[1])
    side = np.cross(toward, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    lost = seen.copy()
    lost[1] = np.nan
    lost[2] = seen[1] + 0.15 * side
    assert np.linalg.norm(seen[1] - pred) > np.linalg.norm(seen[1] - lost[2])
    args = (m, W2, o2, lost, fr["colour/surface"], fr["colour/rgb"], g, idx, skm)
    kw = dict(prior=NEAR_PRIOR, max_cost=50.0)
    assert np.linalg.norm(lh.far_hands(*args, **kw)[1] - seen[1]) < 0.03  # unguarded: taken
    assert np.isnan(lh.far_hands(*args, cross=True, **kw)[1]).all()  # the cross guard rejects it
    both = lh.strict_then_loose(*args, strict=kw, cross=True, **kw)
    assert np.linalg.norm(both[1] - seen[1]) < 0.03
    # the strict search misses it (max cost 0): the loose one finds it (unguarded), or, guarded, not
    assert np.linalg.norm(lh.strict_then_loose(*args, strict=dict(prior=NEAR_PRIOR, max_cost=0.0), **kw)[1] - seen[1]) < 0.03
    assert np.isnan(lh.strict_then_loose(*args, strict=dict(prior=NEAR_PRIOR, max_cost=0.0), cross=True, **kw)[1]).all()
    # a seen other hand's region is kept off by the gap already: with cross_seen False the cross
    # guard tests only the other hands that are lost too, and the right hand is taken (k60 f160)
    assert np.linalg.norm(lh.far_hands(*args, cross=True, cross_seen=False, **kw)[1] - seen[1]) < 0.03
    # ... but a lost other hand is still tested: nearer the left arm's prediction, not taken
    both_lost = lost.copy()
    both_lost[2] = np.nan
    o4 = o2.copy()
    o4[4:6] += seen[1] + 0.05 * side - (o2[5] + W2[5] @ m.skin_offset[5])  # the left arm predicted 5 cm from the right hand
    assert np.isnan(lh.far_hands(m, W2, o4, both_lost, fr["colour/surface"], fr["colour/rgb"], g, idx, skm, cross=True, cross_seen=False, **kw)[1]).all()


def test_knee_folded_backwards_under_a_robe_is_turned_to_the_front(tracked3):
    """A thigh twisted half round about its bone (invisible under a robe) carries the knee's
    hinge with it: a positive flexion then puts the knee behind the hip-ankle line.
    ``knee_side.fold_knees_forward`` turns it about that line to straight in front, keeps hip,
    ankle and bone lengths, leaves the shin a pure positive hinge, and leaves legs whose knees
    are in front alone (bit-identical)."""
    from scipy.spatial.transform import Rotation

    from dancestream.model.body import BodyModel
    from dancestream.model import kinematics as kin
    from dancestream.stages import knee_side as ks

    _, _, model, last = tracked3
    m = BodyModel.from_store(model)
    ang, root = np.array(last["pose/joint_angle"]), np.array(last["pose/joint_position"][0])
    lt, ls = ks.LEGS[1]
    # the left knee bent forward by 1 rad: in front of its line, left alone
    bent = ang.copy()
    bent[ls] = [0.0, 1.0, 0.0]
    W, o = m.frames(bent, root)
    assert ks.knee_bends(W, o, m.bone_length)[1] > 0.1
    same, folded = ks.fold_knees_forward(m, bent, root, 0.02)
    assert not folded.any() and np.array_equal(same, bent)
    # the same flexion on a thigh twisted half round: the knee behind the line
    back = bent.copy()
    back[lt] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(bent[lt]) @ Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix())
    W, o = m.frames(back, root)
    j_back = m.joints(back, root)
    assert ks.knee_bends(W, o, m.bone_length)[1] < -0.1
    fixed, folded = ks.fold_knees_forward(m, back, root, 0.02)
    assert folded[[lt, ls]].all() and folded.sum() == 2
    W2, o2 = m.frames(fixed, root)
    j = m.joints(fixed, root)
    knee, hip, ankle = (JOINTS.index(n) for n in ("l_knee", "l_hip", "l_ankle"))
    assert np.allclose(j[[hip, ankle]], j_back[[hip, ankle]], atol=1e-9)
    assert np.linalg.norm(j[knee] - j_back[knee]) > 0.1
    assert np.allclose(np.delete(j, knee, axis=0), np.delete(j_back, knee, axis=0), atol=1e-9)  # nothing else moved
    assert np.isclose(ks.knee_bends(W2, o2, m.bone_length)[1], -ks.knee_bends(W, o, m.bone_length)[1], atol=0.02)
    assert np.allclose(fixed[ls][[0, 2]], 0.0, atol=1e-9) and fixed[ls][1] > 0.5  # a pure forward hinge
    # in front of the line means the body's forward: the same side as the bent knee's
    jb = m.joints(bent, root)
    fwd = kin.body_forward(jb)
    assert (j[knee] - j[hip]) @ fwd > 0 and (jb[knee] - jb[hip]) @ fwd > 0 and (j_back[knee] - j_back[hip]) @ fwd < (j[knee] - j[hip]) @ fwd


def test_loose_step_folds_a_backward_knee_forward(phantom_take, tracked3):
    """A tracker in loose clothes stepping from a pose whose left thigh is twisted half round
    (its bent knee behind the hip-ankle line) returns the knee in front of the line; with
    ``knee_fold`` off the fit keeps it behind (the knee limit works in the twisted thigh's frame)."""
    from scipy.spatial.transform import Rotation

    from dancestream.model import kinematics as kin
    from dancestream.model.body import BodyModel
    from dancestream.stages import knee_side as ks

    g, mot, frames, _ = phantom_take
    ctx = _context(g, mot[0], N_FRAMES)
    _, _, model, last = tracked3
    m = BodyModel.from_store(model)
    lt, ls = ks.LEGS[1]
    prev = dict(last)
    a = prev["pose/joint_angle"].copy()
    a[lt] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(a[lt]) @ Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix())
    a[ls] = [0.0, 1.0, 0.0]
    prev["pose/joint_angle"] = a
    prev["pose/angle_velocity"] = np.zeros_like(prev["pose/angle_velocity"])
    W, o = m.frames(a, prev["pose/joint_position"][0])
    assert ks.knee_bends(W, o, m.bone_length)[1] < -0.1

    def left_bend(**kw):
        st = EllipsoidTracker(loose_ratio=0.5, **kw)  # every limb taken as loosely clothed
        out = st.step(st.setup(ctx), model, prev, frames[3])
        W2, o2 = m.frames(out["pose/joint_angle"], out["pose/joint_position"][0])
        return ks.knee_bends(W2, o2, m.bone_length)[1]

    assert left_bend(knee_fold=-1.0) < -0.02
    assert left_bend() > 0.02


def test_plain_prediction_keeps_up_with_a_spin(phantom_take):
    """In plain clothes the torso's prediction carries at least 3/4 of its last turn (a spin
    with the arms on the chest is followed mostly by its momentum); the limbs keep ``velocity``
    and loose clothes their own ``loose_velocity``."""
    from dancestream.model import kinematics as kin
    from dancestream.stages import track as tk

    g, mot, _, _ = phantom_take
    static = EllipsoidTracker().setup(_context(g, mot[0], N_FRAMES))
    turn = np.zeros((11, 3))
    turn[:, 2] = 0.1  # every joint turned 0.1 rad about z in the last frame
    prev = {"pose/joint_angle": np.zeros((11, 3)), "pose/joint_position": np.zeros((16, 3)),
            "pose/angle_velocity": turn, "pose/root_velocity": np.array([0.02, 0.0, 0.0])}
    ang0, root0 = tk.predict_pose(tk.plain_static(static), prev)
    carried = np.linalg.norm(ang0, axis=1) / 0.1
    trunk = [0, 1, 6]  # Head, Body, Waist
    assert np.all(carried[trunk] >= 0.75) and np.all(carried[trunk] <= 1.0)
    limbs = [i for i in range(11) if i not in trunk]
    assert np.allclose(carried[limbs], static.velocity)
    assert 0.015 <= root0[0] <= 0.02
    # off: the torso is damped like the limbs
    ang_off, _ = tk.predict_pose(tk.plain_static(replace(static, plain_velocity=None)), prev)
    assert np.allclose(np.linalg.norm(ang_off, axis=1) / 0.1, static.velocity)
    assert np.allclose(kin.rotvec_to_matrix(ang0)[trunk, 2, 2], 1.0)  # still a turn about z
    # an explicit velocity_torso wins over the plain default; an explicit plain_velocity over both
    ctx = _context(g, mot[0], N_FRAMES)
    for kw, want in (({"velocity_torso": 0.3}, 0.3), ({"velocity_torso": 0.3, "plain_velocity": 0.9}, 0.9)):
        a, _ = tk.predict_pose(tk.plain_static(EllipsoidTracker(**kw).setup(ctx)), prev)
        assert np.allclose(np.linalg.norm(a, axis=1)[trunk] / 0.1, want)


def test_frame0_speckles_are_no_hand_model(phantom_take):
    """A frame-0 skin region below ``hand_min`` voxels is not taken for a hand in plain clothes
    (the face is kept), and the hand model is then empty."""
    from dancestream.stages import init as ini
    from dancestream.stages import labelling as lb
    from dancestream.stages import skin as sk
    from dancestream.stages.track import frame0_anchors

    g, mot, frames, _ = phantom_take
    idx = lb.occupied_voxels(np.asarray(frames[0]["hull/occupancy"], dtype=bool))
    pts = g.centres(idx)
    regions = sk.skin_regions(frames[0]["colour/surface"], frames[0]["colour/rgb"], g, occupied=idx)
    labels, _ = ini.label_frame0(idx, pts, mot[0])
    pick = frame0_anchors(regions, idx, labels, g, mot[0])
    assert np.all(pick >= 0)
    hands = regions.size[pick[1:]]
    floor = float(hands.min()) + 1.0  # just above the smaller hand
    pick2 = frame0_anchors(regions, idx, labels, g, mot[0], min_hand=floor)
    assert pick2[0] == pick[0]  # the face whatever its size
    small = 1 + int(np.argmin(hands))
    assert pick2[small] == -1 and pick2[3 - small] == pick[3 - small]
    # through the tracker: the floor in voxels at 1 cm, scaled to the grid's voxel
    ctx = _context(g, mot[0], N_FRAMES)
    st = EllipsoidTracker(hand_min=floor * (g.voxel / 0.01) ** 2)
    model, out = st.init(st.setup(ctx), frames[0])
    part = (3, 5)[small - 1]  # the hand's forearm
    assert model["model/skin_size"][part] == 0 and out["pose/skin_size"][small] == 0
    assert model["model/skin_size"][(3, 5)[2 - small]] > 0


def test_face_anchor_far_off_fades_with_face_scale(phantom_take, tracked3, coarse3):
    """A face centroid dragged 10 cm sideways (skin-like cloth merged with it) pulls the head
    after it with the full-weight anchor, less with ``face_scale``; a face on the head is
    followed alike."""
    from dancestream.stages import fitting as ft
    from dancestream.stages.track import anchor_positions

    g, mot, frames, _ = phantom_take
    st, static, model, last = tracked3
    m, cpts, cw = coarse3
    ang0, root0 = last["pose/joint_angle"], last["pose/joint_position"][0]
    anchors = anchor_positions(m, *m.frames(ang0, root0))
    assert ft.face_pull(0.1, 0.0) == 1.0 and ft.face_pull(0.0, 0.04) == 1.0 and ft.face_pull(0.08, 0.04) == pytest.approx(0.2)
    bad = anchors.copy()
    bad[0] += [0.1, 0.0, 0.0]
    head = 0  # head_top
    err = {}
    for scale in (0.0, 0.04):
        params = replace(static.fit, face_scale=scale)
        a, r, _ = ft.fit_articulated(m, cpts, cw, ang0, root0, bad, params)
        err[scale] = np.linalg.norm(kin_joints(m, a, r)[head] - mot[3][head])
        a, r, _ = ft.fit_articulated(m, cpts, cw, ang0, root0, anchors, params)
        assert np.linalg.norm(kin_joints(m, a, r)[head] - mot[3][head]) < 0.03
    assert err[0.0] > 0.08 and err[0.04] < err[0.0] - 0.02


def test_two_faces_seen_split_the_face_reseed_evidence():
    """The face followed near its prediction and the face seen at the hull's top: two regions
    15 cm apart split (no re-seed on the top's word alone), 5 cm apart or a missing one do not."""
    from dancestream.stages import head_first as hf

    top_face = np.array([0.1, 0.2, 1.5])
    assert hf.faces_split(top_face + [0.15, 0.0, 0.0], top_face, 0.1)
    assert not hf.faces_split(top_face + [0.05, 0.0, 0.0], top_face, 0.1)
    assert not hf.faces_split(np.full(3, np.nan), top_face, 0.1)  # nothing followed: the top decides
    assert not hf.faces_split(top_face + [0.15, 0.0, 0.0], None, 0.1)


def test_loose_arm_outside_the_hull_waits_for_its_hand(phantom_take, tracked3):
    """In loose clothes a limb lying outside the hull is re-seeded; with ``outside_arms`` False
    an arm is not on that alone (its sleeve's bag misleads the re-seed), a leg still is."""
    from dancestream.model import kinematics as kin
    from dancestream.model.body import BodyModel
    from dancestream.stages import fitting as ft
    from dancestream.stages import hull_terms as ht
    from dancestream.stages import reseed as rs
    from dancestream.stages.track import coarse_with_inverse

    g, mot, frames, _ = phantom_take
    st, static, model, last = tracked3
    m = BodyModel.from_store(model)
    a = last["pose/joint_angle"].copy()
    turn = kin.rotvec_to_matrix(np.array([0.0, 1.4, 0.0]))
    for i in (7, 4):  # R-Thigh and L-UpperArm thrown 80 degrees off, out of the hull
        a[i] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(a[i]) @ turn)
    idx = np.argwhere(frames[3]["hull/occupancy"])
    cp, cw, _ = coarse_with_inverse(idx, g.centres(idx), static.coarse)
    hull = ht.HullLookup.build(idx, g, cp)
    root = last["pose/joint_position"][0]
    part, dist, _ = ft.assign(cp, *m.frames(a, root), m)
    info = {"assign": part, "dist": dist}
    *_, out = rs.reseed_limbs(m, cp, cw, a, root, info, None, static.fit, loose_ratio=0.5, hull=hull)
    assert out[[4, 5, 7, 8]].all()
    *_, out = rs.reseed_limbs(m, cp, cw, a, root, info, None, static.fit, loose_ratio=0.5, hull=hull, outside_arms=False)
    assert out[[7, 8]].all() and not out[[2, 3, 4, 5]].any()


def test_loose_arm_reseeded_bent_toward_its_hand(phantom_take, tracked3):
    """In loose clothes an arm thrown 80 degrees off with its hand seen where it truly is: with
    ``loose_bent`` the re-seed starts bent toward the hand and ends with wrist and elbow on the
    truth."""
    from dancestream.model import kinematics as kin
    from dancestream.model.body import BodyModel
    from dancestream.stages import fitting as ft
    from dancestream.stages import hull_terms as ht
    from dancestream.stages import reseed as rs
    from dancestream.stages.track import anchor_positions, coarse_with_inverse

    g, mot, frames, _ = phantom_take
    st, static, model, last = tracked3
    m = BodyModel.from_store(model)
    ang, root = last["pose/joint_angle"], last["pose/joint_position"][0]
    anchors = anchor_positions(m, *m.frames(ang, root))  # the phantom moves little per frame
    anchors[1] = np.nan
    a = ang.copy()
    a[4] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(a[4]) @ kin.rotvec_to_matrix(np.array([0.0, 1.4, 0.0])))
    idx = np.argwhere(frames[3]["hull/occupancy"])
    cp, cw, _ = coarse_with_inverse(idx, g.centres(idx), static.coarse)
    hull = ht.HullLookup.build(idx, g, cp)
    part, dist, _ = ft.assign(cp, *m.frames(a, root), m)
    a2, r2, _, out = rs.reseed_limbs(m, cp, cw, a, root, {"assign": part, "dist": dist}, anchors, static.fit, loose_ratio=0.5,
                                     hull=hull, loose_bent=True)
    assert out[[4, 5]].all() and not out[[2, 3, 7, 8, 9, 10]].any()
    err = np.linalg.norm(kin_joints(m, a2, r2) - mot[3], axis=1)
    assert err[[8, 9]].max() < 0.05  # l_elbow, l_wrist
