"""Re-seeding for the recovering fold: single limbs whose fit degrades, and the whole body when
it is lost (little of the hull explained, or the centre line outside the hull).

* :func:`reseed_limbs` — a limb that explains too little is re-fitted from turned starts.
* :func:`body_lost` / :func:`reseed_body` — lost-state test and re-seed from upright hull seeds
  and turned copies of the pose, scored on weight explained, parts outside the hull and skin.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np

from dancestream.model import kinematics as kin
from dancestream.model.body import ANCHOR_PART, BodyModel
from dancestream.stages.fitting import FitParams, apply_update, assign, fit_articulated
from dancestream.stages.hand_check import hand_distance, hand_offsets
from dancestream.stages.hull_terms import HullLookup, outside_share
from dancestream.stages.torso_yaw import line_yaw, nearest_headings, wrap

P = 11


#: Limb chains (root part, child part) that can be lost and re-seeded.
LIMBS: tuple[tuple[int, int], ...] = ((2, 3), (4, 5), (7, 8), (9, 10))
_HANDS = frozenset(int(i) for i in ANCHOR_PART[1:])  # the forearms (their ends are the hands)


def inlier_weight(part: np.ndarray, dist: np.ndarray, weight: np.ndarray, cutoff: float) -> np.ndarray:
    """Weight ``(11,)`` of the points each part explains (normalised core distance < cutoff)."""
    ok = dist < cutoff
    return np.bincount(part[ok], weights=weight[ok], minlength=P)


def _turn_towards(x: np.ndarray, d: np.ndarray) -> np.ndarray:
    """World rotation vector turning unit ``x`` onto unit ``d``."""
    ax = np.cross(x, d)
    s, c = np.linalg.norm(ax), float(np.clip(x @ d, -1.0, 1.0))
    if s < 1e-9:
        return np.zeros(3)
    return ax / s * np.arctan2(s, c)


def bent_towards(model: BodyModel, angles: np.ndarray, root: np.ndarray, a: int, c: int, target: np.ndarray, extra: float = 0.0,
                 hull: HullLookup | None = None, n: int = 12) -> np.ndarray:
    """Angles ``(11, 3)`` with limb ``(a, c)`` reaching ``target``: the child's bone extended by
    ``extra`` (m; e.g. the hand beyond the wrist) ends there (two-bone inverse kinematics; straight
    toward it when out of reach). Of the ``n`` elbows on the circle of solutions the one whose
    two bones lie most inside ``hull`` is taken (ties: nearest the current elbow), else the
    nearest the current elbow."""
    W, o = model.frames(angles, root)
    S = o[a]
    l1, l2 = float(model.bone_length[a]), float(model.bone_length[c]) + extra
    v = np.asarray(target, dtype=np.float64) - S
    dist = float(np.linalg.norm(v))
    if dist < 1e-6:
        return np.array(angles, dtype=np.float64, copy=True)
    u = v / dist
    x = (l1**2 - l2**2 + dist**2) / (2 * dist)
    r = np.sqrt(max(l1**2 - x**2, 0.0))
    p = np.cross(u, [0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.cross(u, [1.0, 0.0, 0.0])
    p /= np.linalg.norm(p)
    q = np.cross(u, p)
    t = 2 * np.pi * np.arange(n) / n
    elbows = S + x * u + r * (np.cos(t)[:, None] * p + np.sin(t)[:, None] * q)
    score = -np.linalg.norm(elbows - o[c], axis=1) * 1e-3  # ties: nearest the current elbow
    if hull is not None and r > 0:
        f = np.linspace(0.1, 0.9, 5)[:, None]
        for k, e in enumerate(elbows):
            seg = np.concatenate([S + f * (e - S), e + f * (target - e)])
            score[k] += hull.inside(seg).mean()
    e = elbows[int(np.argmax(score))]
    ang, rt = np.array(angles, dtype=np.float64, copy=True), np.asarray(root, dtype=np.float64)
    for part, d in ((a, e - S), (c, np.asarray(target) - e)):
        W, o = model.frames(ang, rt)
        delta = np.zeros((P, 3))
        delta[part] = _turn_towards(W[part][:, 0], d / max(float(np.linalg.norm(d)), 1e-9))
        ang, _ = apply_update(ang, rt, W, np.zeros(3), delta)
    return ang


def new_weight(before: np.ndarray, after: np.ndarray) -> float:
    """Weight the parts explain together ``after`` (per part, ``(11,)``) beyond ``before``: what
    a re-seeded limb gains less what the other parts lose to it."""
    return float(np.sum(after) - np.sum(before))


def gain_is_new(base: float, new: float, gain: float, new_share: float) -> bool:
    """Whether a limb re-seed candidate's ``new`` weight (:func:`new_weight`) makes at least
    ``new_share`` of the margin ``(gain - 1) * base`` it must beat its limb's current weight
    ``base`` by (always with ``new_share`` <= 0)."""
    return new_share <= 0 or new >= new_share * (gain - 1.0) * base


def limb_reach(model: BodyModel, a: int, c: int, cut: float) -> float:
    """Radius about the joint of limb ``(a, c)`` holding every point within normalised distance
    ``cut`` of its cores (and the child's extra core), whatever the limb's angles."""

    def section_reach(sec: np.ndarray) -> float:
        lo, hi, cy, cz, ry, rz, re, ty, tz, _, rb = sec
        x = max(abs(lo) + cut * re, abs(hi) + cut * rb)
        return x + np.hypot(abs(cy) + abs(ty) * x, abs(cz) + abs(tz) * x) + cut * max(ry, rz)

    r = max(section_reach(model.core[a]), model.bone_length[a] + section_reach(model.core[c]))
    if np.isfinite(model.extra_core[c, 0]):
        r = max(r, model.bone_length[a] + np.linalg.norm(model.extra_offset[c]) + section_reach(model.extra_core[c]))
    return float(r)


def limb_score(model: BodyModel, have: np.ndarray, a: int, c: int, capped: bool = True) -> float:
    """Weight limb ``(a, c)`` explains (``have`` per part); with ``capped`` each part counts at
    most its frame-0 weight."""
    h = np.asarray(have, dtype=np.float64)[[a, c]]
    if capped:
        h = np.minimum(h, model.core_weight[[a, c]])
    return float(h.sum())


def reseed_limbs(
    model: BodyModel,
    pts: np.ndarray,
    weight: np.ndarray,
    angles: np.ndarray,
    root: np.ndarray,
    info: dict,
    anchors: np.ndarray | None,
    params: FitParams = FitParams(),
    lost_ratio: float = 0.5,
    gain: float = 1.1,
    feet: np.ndarray | None = None,
    unexplained_ratio: float = 0.3,
    max_fits: int = 4,
    hull: HullLookup | None = None,
    lines: np.ndarray | None = None,
    capped: bool = False,
    veto: bool = False,
    sweep: int = 0,
    feet_seen: np.ndarray | None = None,
    loose_ratio: float = 0.0,
    far_foot: float = 0.15,
    loose_keep: float = 0.6,
    loose_outside: float = 0.3,
    outside_arms: bool = True,
    loose_bent: bool = False,
    found: np.ndarray | None = None,
    found_tol: float = 0.05,
    found_keep: float = 0.9,
    new_share: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, dict, np.ndarray]:
    """Detect limbs whose fit degraded and re-seed them.

    A limb (upper arm + forearm, thigh + shin) is *lost* when one of its parts explains less
    than ``lost_ratio`` of the point weight it explained at frame 0 (``model.core_weight``), when
    hull points nobody explains within the child's reach of its joint weigh more than
    ``unexplained_ratio`` of the child's frame-0 weight (a forearm stuck folded while the arm
    unfolds), or when its hand is seen away from the model's wrist. At most ``max_fits``
    candidate fits are tried per frame (the most deficient limbs first), bounding the cost.
    It is then re-seeded from the points nobody explains within its reach (the direction from
    its joint to their centroid) and from the principal axis of the points currently assigned
    to it (the paper found the PCA of a part's voxels robust), straightened, and re-fitted with
    only that limb free. A candidate is kept when the limb explains ``gain`` times more weight;
    with ``capped`` each part counts at most its frame-0 weight (:func:`limb_score`), so a part
    swallowing its neighbour's points (a forearm lying on the chest) does not pay for the other
    part being lost. With ``veto``, a lost limb (a part below ``lost_ratio``) whose hand was
    seen is first re-fitted from where it is without that hand: a skin region taken for the
    hand by mistake (cloth, the other hand, the face) drags the wrist away from the limb's
    voxels, and the limb explaining clearly more without it tells the mistake. With ``sweep``
    > 0, a lost limb whose own candidates find nothing better also tries up to ``sweep`` (at
    most 6) straightened starts along the body's axes (down, out, forward, back, up, across),
    beyond the ``max_fits`` budget: a limb whose voxels another part explains has neither
    unexplained points nor a principal axis to be re-seeded from.

    With ``loose_ratio`` > 0, a limb in loose clothes (:func:`loose_limbs`) is re-seeded only on
    what is bare, from that alone: its hand, or its foot (``feet_seen`` (11, 3): the feet seen
    near the floor matched to the shins without a gate) seen more than ``far_foot`` m away from
    the model's, or when more than ``loose_outside`` of a part's centre line lies outside the hull; not on the weight it explains (the
    cloth's points mislead those tests); the
    candidate turned toward a seen foot is fitted to it and kept when the foot lands within
    ``far_foot`` of it and the limb explains at least ``loose_keep`` of its current weight.

    With ``outside_arms`` False a loose arm is not re-seeded for lying outside the hull alone
    (only for a hand seen away from its wrist): under a wide sleeve the points nobody explains
    near the elbow are the sleeve's bag, and the forearm re-seeded toward them hangs in it
    (k50 f46: the wrist 12 -> 33 cm off); the fit's inside term pulls the arm back instead.

    With ``loose_bent`` a loose arm re-seeded toward its hand starts bent toward it
    (:func:`bent_towards`: the elbow on the circle of solutions nearest the current one, as
    the sleeve fills the hull around every one), not straight along the shoulder-hand line.

    ``found`` ``(A, 3)``: hands seen away from the predicted ones that are not anchors
    (:func:`dancestream.stages.hand_check.lost_hands`; NaN rows: none). Such a hand also tells
    a lost arm; its candidate (the arm bent toward it, :func:`bent_towards`, and fitted with it
    as the hand's anchor) is tried first and kept only when the fitted hand lands within ``found_tol`` m of it
    (:func:`~dancestream.stages.hand_check.hand_offsets`), no part of the arm lies mostly outside
    the hull, and the arm explains at least ``found_keep`` of its current weight.

    With ``new_share`` > 0, a candidate other than a found hand's is kept only when the weight
    new to the body (explained by no part before, :func:`new_weight`: the limb's gain less what
    the other parts lose to it) is at least ``new_share`` times the margin ``(gain - 1)`` times
    the limb's current weight: the gain must be made of points nobody explained, not of the
    neighbours'. With the hands unseen, a forearm turned toward what nobody explains near its
    elbow folded onto the other arm's upper arm, explaining 1.12 times its weight with 0.05 of
    it new (p57 f65: the wrist 4 -> 30 cm off for 16 frames).

    Returns angles, root, info and a ``(11,)`` uint8 mask of the re-seeded parts.
    """
    ang, rt = angles.copy(), root.copy()
    loose = loose_limbs(model, loose_ratio) if loose_ratio > 0 else set()
    part, dist = info["assign"], info["dist"]
    have = inlier_weight(part, dist, weight, params.cutoff)
    ratio = have / np.maximum(model.core_weight, 1e-9)
    out = np.zeros(P, dtype=np.uint8)
    W, o = model.frames(ang, rt)
    far = {}
    if anchors is not None:  # a hand seen away from the model's wrist also tells a lost arm
        for k, i in enumerate(ANCHOR_PART):
            if np.all(np.isfinite(anchors[k])) and np.all(np.isfinite(model.skin_offset[i])):
                wrist = o[i] + W[i][:, 0] * model.bone_length[i]
                hand = hand_distance(model, i)
                if np.linalg.norm(anchors[k] - wrist) > hand + 0.12:
                    far[int(i)] = anchors[k]
    seen_hand = {}  # part -> anchors with the found hand (for its candidate's fit)
    if found is not None:
        for k, i in enumerate(ANCHOR_PART):
            plain = not any(int(i) == c_ for _, c_ in loose)
            if plain and np.all(np.isfinite(found[k])) and int(i) not in far and (anchors is None or not np.all(np.isfinite(anchors[k]))):
                far[int(i)] = found[k]
                anc_k = np.full((len(ANCHOR_PART), 3), np.nan) if anchors is None else np.array(anchors, dtype=np.float64, copy=True)
                anc_k[k] = found[k]
                seen_hand[int(i)] = (k, anc_k)
    seen_foot = set()
    if feet_seen is not None:
        for i in {c for _, c in loose}:
            if np.all(np.isfinite(feet_seen[i])) and np.all(np.isfinite(model.foot_anchor[i])):
                seen_foot.add(i)
                if np.linalg.norm(o[i] + W[i] @ model.foot_anchor[i] - feet_seen[i]) > far_foot:
                    far[i] = feet_seen[i]
    outside = set()
    if loose and hull is not None:
        share = outside_share(model, W, o, hull)
        outside = {(a, c) for a, c in loose if max(share[a], share[c]) > loose_outside and (outside_arms or c not in _HANDS)}
    fits = 0
    order = sorted(LIMBS, key=lambda l: min(ratio[l[0]], ratio[l[1]]))
    cut = max(params.cutoff, params.cutoff_start)
    for a, c in order:
        if fits >= max_fits and sweep <= 0:  # a lost limb may still be swept
            break
        W, o = model.frames(ang, rt)
        joint, elbow = o[a], o[c]
        # only the points the limb can reach matter to a fit with only the limb free
        sub = np.flatnonzero(np.linalg.norm(pts - joint, axis=1) <= limb_reach(model, a, c, cut))
        reach = model.bone_length[a] + model.section[c, 1]
        near = np.linalg.norm(pts - joint, axis=1) < reach
        free = near & (dist > params.cutoff)
        near_c = np.linalg.norm(pts - elbow, axis=1) < model.section[c, 1]
        free_c = near_c & (dist > params.cutoff)
        unexplained = weight[free_c].sum() > unexplained_ratio * model.core_weight[c]
        if (a, c) in loose:  # in loose clothes only what is bare (hand, foot) tells a lost limb,
            if c not in far and not (a, c) in outside:  # or the limb lying outside the hull
                continue
        elif min(ratio[a], ratio[c]) >= lost_ratio and c not in far and not unexplained:
            continue
        cands = []  # (part to turn, direction, straighten the child, without the hand)
        k_hand = [k for k, i in enumerate(ANCHOR_PART) if i == c]
        seen = anchors is not None and bool(k_hand) and bool(np.all(np.isfinite(anchors[k_hand[0]])))
        if veto and seen and min(ratio[a], ratio[c]) < lost_ratio:
            cands.append((None, None, False, True))
        if c in far:  # try the seen hand first; keep it unless it explains clearly less
            cands.append((a, far[c] - joint, True, False))
        n_hand = len(cands)  # cands[n_hand - 1]: the seen hand's
        if weight[free_c].sum() > 0:  # the child alone, toward what nobody explains near it
            cands.append((c, np.average(pts[free_c], axis=0, weights=weight[free_c]) - elbow, False, False))
        if weight[free].sum() > 0:
            cands.append((a, np.average(pts[free], axis=0, weights=weight[free]) - joint, True, False))
        mine = near & ((part == a) | (part == c))
        if mine.sum() >= 4:
            q = pts[mine] - np.average(pts[mine], axis=0, weights=weight[mine])
            ev = np.linalg.eigh((q * weight[mine, None]).T @ q)[1][:, -1]
            ctr = np.average(pts[mine], axis=0, weights=weight[mine]) - joint
            cands.append((a, ev if ev @ ctr >= 0 else -ev, True, False))
        if (a, c) in loose and c in far:  # what is bare decides: only the seen hand's candidate
            cands = [(a, far[c] - joint, True, False)]
        n_own = len(cands)
        if sweep > 0 and min(ratio[a], ratio[c]) < lost_ratio:
            for d in _sweep_directions(W, o, a)[:sweep]:
                cands.append((a, d, True, False))
        base = limb_score(model, have, a, c, capped)
        best = (base * (0.9 / gain if c in far and c not in seen_hand else 1.0), ang, rt, info)
        if (a, c) in loose and c in far:  # the cloth may prefer the wrong pose
            best = (limb_score(model, have, a, c, capped) * loose_keep / gain, ang, rt, info)
        active = np.zeros(P, dtype=bool)
        active[[a, c]] = True
        have_sub = inlier_weight(part[sub], dist[sub], weight[sub], params.cutoff) if new_share > 0 else None
        for n_c, (turn, d, straight, unseen) in enumerate(cands):
            swept = n_c >= n_own
            if swept and best[1] is not ang:
                break  # the limb's own candidates found it
            if (fits >= max_fits and not swept) or (turn is not None and np.linalg.norm(d) < 1e-6):
                continue
            fits += 1
            a2, r2 = ang.copy(), rt.copy()
            by_found = c in seen_hand and n_c == n_hand - 1
            bent = loose_bent and (a, c) in loose and c in far and c in _HANDS  # the only candidate: the seen hand's
            if bent or by_found:  # bent toward its hand (loose: the elbow nearest where it was, a
                # sleeve fills the hull; a found hand: the elbow where the hull is)
                a2 = bent_towards(model, ang, rt, a, c, far[c] if bent else found[seen_hand[c][0]],
                                  hand_distance(model, c), hull)
            elif turn is not None:
                delta = np.zeros((P, 3))
                delta[turn] = _turn_towards(W[turn][:, 0], d / np.linalg.norm(d))
                a2, r2 = apply_update(ang, rt, W, np.zeros(3), delta)
            if straight and not (by_found or bent):
                a2[c] = model.rest_angle[c]
            anc = anchors
            if by_found:
                anc = seen_hand[c][1]
            if unseen:
                anc = anchors.copy()
                anc[k_hand[0]] = np.nan
            feet2 = feet
            if c in far and c in seen_foot:  # fitted to the foot that told the lost leg
                feet2 = np.full((P, 3), np.nan) if feet is None else feet.copy()
                feet2[c] = feet_seen[c]
            a2, r2, inf2 = fit_articulated(model, pts[sub], weight[sub], a2, r2, anc, replace(params, n_iter=4), active=active, feet=feet2, hull=hull, lines=lines)
            h2 = inlier_weight(inf2["assign"], inf2["dist"], weight[sub], params.cutoff)
            if c in seen_foot and c in far:  # the foot must land where it is seen
                W2, o2 = model.frames(a2, r2)
                if np.linalg.norm(o2[c] + W2[c] @ model.foot_anchor[c] - feet_seen[c]) > far_foot:
                    continue
            if by_found:  # a hand not checked by the fit: the arm must reach it, inside the hull
                W2, o2 = model.frames(a2, r2)
                if not hand_offsets(model, W2, o2, anc)[seen_hand[c][0]] <= found_tol:
                    continue
                if hull is not None and outside_share(model, W2, o2, hull)[[a, c]].max() > 0.5:
                    continue
            s2 = limb_score(model, h2, a, c, capped)
            if new_share > 0 and not by_found and not gain_is_new(base, new_weight(have_sub, h2), gain, new_share):
                continue  # the limb's gain is mostly its neighbours' points
            if s2 > (found_keep * base if by_found else gain * best[0]):
                best = (s2, a2, r2, inf2)
        if best[1] is not ang:
            _, ang, rt, _ = best
            W, o = model.frames(ang, rt)
            part, dist, _ = assign(pts, W, o, model, params.torso_guard)
            info = {"assign": part, "dist": dist}
            have = inlier_weight(part, dist, weight, params.cutoff)
            out[[a, c]] = 1
    return ang, rt, info, out


def _sweep_directions(W: np.ndarray, o: np.ndarray, a: int) -> list[np.ndarray]:
    """World directions to re-seed limb root ``a`` along: down the body, out (away from the
    body's centre line at the joint), forward, back, up, across."""
    down = W[1][:, 0]  # the Body's bone runs from the neck down the trunk
    out = o[a] - o[1]
    out = out - down * float(out @ down)
    n = float(np.linalg.norm(out))
    out = W[1][:, 1] if n < 1e-6 else out / n
    fwd = np.cross(down, out)
    return [down, out, fwd, -fwd, -down, -out]


def loose_limbs(model: BodyModel, ratio: float) -> set[tuple[int, int]]:
    """Limbs in loose clothes: one of its parts' frame-0 labelling section (fitted to all its
    voxels, garment included) is more than ``ratio`` times wider than its core (the body)."""
    wide = model.section[:, 4] > ratio * model.core[:, 4]
    return {(a, c) for a, c in LIMBS if wide[a] or wide[c]}


def hull_seeds(model: BodyModel, pts: np.ndarray, weight: np.ndarray, angles: np.ndarray, n_yaw: int = 8) -> list[tuple[np.ndarray, np.ndarray]]:
    """Whole-body starting poses from the hull alone: the head top at the top of the trunk (the
    highest points near the hull's vertical axis), the torso upright as at frame 0 and turned
    to ``n_yaw`` headings, the limbs as in ``angles``."""
    c = np.average(pts[:, :2], axis=0, weights=weight)
    near = np.linalg.norm(pts[:, :2] - c, axis=1) < 0.25
    if near.sum() < 4:
        return []
    top = float(pts[near, 2].max())
    cap = near & (pts[:, 2] > top - 0.1)
    # the head's core reaches -a above the head-top joint (the top of the frame-0 head voxels)
    root = np.r_[np.average(pts[cap, :2], axis=0, weights=weight[cap]), top + min(float(model.core[0, 0]), 0.0)]
    R0 = kin.rotvec_to_matrix(model.rest_angle[0])
    out = []
    for k in range(n_yaw):
        a = np.asarray(angles, dtype=np.float64).copy()
        a[0] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(np.array([0.0, 0.0, 2 * np.pi * k / n_yaw])) @ R0)
        a[1], a[6] = model.rest_angle[1], model.rest_angle[6]
        out.append((a, root.copy()))
    return out


def body_lost(model: BodyModel, W: np.ndarray, o: np.ndarray, have: np.ndarray, hull: HullLookup | None, lost_ratio: float = 0.75) -> bool:
    """Whether the body as a whole is lost: its cores explain less than ``lost_ratio`` of their
    frame-0 weight, the head explains less than a third of its own, or the head, body or waist
    centre line lies mostly outside the hull."""
    if have.sum() < lost_ratio * model.core_weight.sum() or have[0] < model.core_weight[0] / 3:
        return True
    return hull is not None and bool(outside_share(model, W, o, hull)[[0, 1, 6]].max() > 0.5)


def body_score(model: BodyModel, ang: np.ndarray, rt: np.ndarray, info: dict, weight: np.ndarray, params: FitParams, hull: HullLookup | None) -> float:
    """Weight the cores explain, less the frame-0 weight of the parts lying outside the hull."""
    h = inlier_weight(info["assign"], info["dist"], weight, params.cutoff)
    if hull is None:
        return float(h.sum())
    W, o = model.frames(ang, rt)
    return float(h.sum() - (outside_share(model, W, o, hull) * model.core_weight).sum())


def reseed_body(
    model: BodyModel,
    pts: np.ndarray,
    weight: np.ndarray,
    angles: np.ndarray,
    root: np.ndarray,
    info: dict,
    anchors: np.ndarray | None,
    params: FitParams = FitParams(),
    feet: np.ndarray | None = None,
    lost_ratio: float = 0.75,
    n_yaw: int = 8,
    gain: float = 1.1,
    hull: HullLookup | None = None,
    lines: np.ndarray | None = None,
    skin: "Callable[[np.ndarray, np.ndarray], float] | None" = None,
    seed_angles: np.ndarray | None = None,
    yaw: np.ndarray | None = None,
    yaw_gate: float = np.pi / 4,
) -> tuple[np.ndarray, np.ndarray, dict, bool]:
    """Re-seed the whole body when it is lost (:func:`body_lost`): candidates are the pose
    turned about the vertical through the pelvis by ``n_yaw`` angles (a spin the fit did not
    follow) and upright poses seeded from the hull (:func:`hull_seeds`, limbs from
    ``seed_angles``, default ``angles``: pass the pose before the fit), each re-fitted; the
    best (weight explained, less the parts outside the hull, plus ``skin(W, o)``: the share
    of the skin anchors seen where the pose puts them, times a tenth of the frame-0 weight) is
    kept when it scores ``gain`` times better. With ``yaw`` (the torso's headings measured in
    the hull, :func:`dancestream.stages.torso_yaw.torso_yaws`; axes, modulo a half turn) the
    candidates are fitted with them too, each to the heading nearest its own, and those whose
    shoulder line ends more than ``yaw_gate`` from the measured axis are dropped; a candidate
    turned by a half turn stays (the skin term tells front from back). Returns angles, root,
    info and whether the body was re-seeded."""
    have = inlier_weight(info["assign"], info["dist"], weight, params.cutoff)
    W, o = model.frames(angles, root)
    if not body_lost(model, W, o, have, hull, lost_ratio):
        return angles, root, info, False
    pelvis = o[6] + W[6][:, 0] * model.bone_length[6]
    cands = []
    for k in range(1, n_yaw):
        delta = np.zeros((P, 3))
        delta[0] = np.array([0.0, 0.0, 2 * np.pi * k / n_yaw])
        # turning the root about the pelvis: rotate about the head top, then shift back
        Rz = kin.rotvec_to_matrix(delta[0])
        a2, r2 = apply_update(angles, root, W, np.zeros(3), delta)
        cands.append((a2, pelvis + Rz @ (root - pelvis)))
    cands += hull_seeds(model, pts, weight, angles if seed_angles is None else seed_angles, n_yaw)
    bonus = 0.1 * float(model.core_weight.sum())

    def score(a_, r_, inf_):
        sc = body_score(model, a_, r_, inf_, weight, params, hull)
        return sc if skin is None else sc + bonus * skin(*model.frames(a_, r_))

    s0 = score(angles, root, info)
    best = (s0 + (gain - 1.0) * abs(s0), angles, root, info)
    for a2, r2 in cands:
        y2 = None if yaw is None else nearest_headings(yaw, model.frames(a2, r2)[1])
        a2, r2, inf2 = fit_articulated(model, pts, weight, a2, r2, None, replace(params, n_iter=4, inside_chain=True, inside_weight=params.reseed_inside_weight), feet=feet, hull=hull, lines=lines, yaw=y2)
        if y2 is not None and np.isfinite(y2[1]):
            d = abs(float(wrap(line_yaw(model.frames(a2, r2)[1], 1) - y2[1])))
            if min(d, np.pi - d) > yaw_gate:
                continue
        s2 = score(a2, r2, inf2)
        if s2 > best[0]:
            best = (s2, a2, r2, inf2)
    if best[1] is angles:
        return angles, root, info, False
    return best[1], best[2], best[3], True
