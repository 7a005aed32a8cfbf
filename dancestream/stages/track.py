"""The fold stage: frame-0 model, then labels and pose frame by frame.

``EllipsoidTracker(recover=False)`` is the published method (METHOD.md): provisional labels by
nearest neighbour from t-1 with skin regions forced, connectivity clean-up and the volume step;
tree-ordered ellipsoid-count pose search; final labels by Mahalanobis distance.

``EllipsoidTracker(recover=True)`` (default) fits the whole skeleton to the hull at once
(:func:`dancestream.stages.fitting.fit_articulated`): Gauss-Newton on the parts' *core*
sections (calibrated at frame 0 so that the frame-0 pose is a fixed point), starting from a damped
constant-velocity prediction that is also the prior; the twist of round parts comes from the
children because the tree is solved jointly; neck/spine springs, hinge knees and elbows; skin
anchors (face point, hand-to-wrist distance) gated around the prediction and scored by size and
colour, a hand's region only at its arm's end and only where a fit without the hands puts it
(:mod:`~dancestream.stages.hand_check`); the feet seen near the floor anchor the shins, and under a robe the lower legs seen
below its hem give each shin a line (:func:`~dancestream.stages.hull_terms.shin_lines`); the knees
bend forward only (under a robe, where a thigh's twist is unseen, a knee left behind its
hip-ankle line is turned to the front: :mod:`~dancestream.stages.knee_side`). Limbs whose fit degrades are re-seeded
(:func:`~dancestream.stages.reseed.reseed_limbs`; in plain clothes also an arm whose hand is seen
again far from the prediction, :func:`~dancestream.stages.hand_check.lost_hands`); when the body is lost (little of the hull
explained, head lost, or head/body/waist outside the hull) it is re-seeded from the hull and
from turned copies of the pose (:func:`~dancestream.stages.reseed.reseed_body`), and the
velocities of re-seeded parts are zeroed. Labels are not copied from frame to frame:
they follow from the fitted pose (a person's rule: containing section, then bone projection,
then distance), then the connectivity clean-up. ``labels/provisional`` holds the labels of the
predicted pose.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial
from typing import Any

import numpy as np

from dancestream.engine.stage import Context, FoldStage, Var
from dancestream.errors import DanceError
from dancestream.model import kinematics as kin
from dancestream.model import shape as shp
from dancestream.model.body import ANCHOR_PART, ANCHORS, BodyModel, model_from_labels
from dancestream.model.skeleton import JOINTS, PARTS, label_attrs
from dancestream.stages import bare_ends as be
from dancestream.stages import fitting as ft
from dancestream.stages import hand_check as hc
from dancestream.stages.hand_check import anchor_positions
from dancestream.stages import head_first as hf
from dancestream.stages import hull_terms as ht
from dancestream.stages import reseed as rs
from dancestream.stages import init as ini
from dancestream.stages import label_key as lk
from dancestream.stages import knee_side as ks
from dancestream.stages import lost_hands as lh
from dancestream.stages import labelling as lb
from dancestream.stages import skin as sk
from dancestream.stages import torso_yaw as ty

P = len(PARTS)
_TRUNK = (0, 1, 6)  # Head, Body, Waist
_POOL: Any = None


def single_thread():
    """Context limiting BLAS to one thread: the fold's small matrix products are slower, not
    faster, with several threads on a busy machine (threadpoolctl when installed)."""
    global _POOL
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - optional
        import contextlib

        return contextlib.nullcontext()
    if _POOL is None:
        _POOL = ThreadpoolController()
    return _POOL.limit(limits=1, user_api="blas")


#: Hand anchors (recover=True): gate (neck, elbow, reach) of hand_check.hand_allowed, check
#: against a fit without the hands (m), hands near the predicted ones kept unchecked (m).
HAND_GATE = hc.GATE
HAND_CHECK = 0.05
HAND_TRUST = 0.02
#: Lost hands (plain clothes): (size ratio, RGB distance) of hand_check.lost_hands.
HAND_RESEED = (3.0, 35.0)
#: Plain clothes: distance scale (m) of a lost hand's region from its predicted hand
#: (hand_check.lost_hands' dist_scale; 0: size and colour only).
LOST_HAND_SCALE = 0.2
#: Plain clothes: share of its current weight an arm re-seeded onto a found hand must explain
#: (reseed.reseed_limbs' found_keep).
FOUND_KEEP = 0.9
#: Plain clothes: a lost hand's region may be this many times smaller than the frame-0 hand
#: (hand_check.lost_hands' shrink; at most hand_reseed's size ratio: symmetric).
LOST_HAND_SHRINK = 6.0
#: Plain clothes: smallest frame-0 skin region (voxels at 1 cm) taken for a hand model; plain
#: tuning takes' frame-0 hands have 58-407 voxels, a 16-voxel speckle once made p43's.
HAND_MIN = 30.0
#: Fit overrides in plain clothes (not loose): hull points deep in the torso's core are not the arms'.
PLAIN_FIT = {"torso_guard": 1.0}
#: Damping of the torso's prediction in plain clothes (not loose): a spin with the arms held on
#: the chest leaves the torso's heading weakly seen, and 0.6 let it lag (see ``plain_velocity``).
PLAIN_VELOCITY = 0.8
#: Plain clothes: (share, weight, drop) of ``held_yaw``: with both predicted wrists within share
#: of the arm's length of the neck, the shoulder and hip lines follow the hull's slices
#: (fit.yaw_weight = weight; the shoulder slice ``drop`` m below the shoulder joints).
HELD_YAW = (0.6, 0.02, -0.04)
#: Plain clothes: the face anchor is left out of the fit when the frame-0 face region's centroid
#: lies further than this share of the head's bone below the head top (``face_on_head``).
FACE_REACH = 0.7
#: Plain clothes: a re-seeded limb's gain margin must be this much new to the body (reseed_limbs'
#: new_share; 0: off). Off: at 1.0 p57 f65-80 is fixed, but the arms held differently later then
#: stick in three other folded-arm runs (failures 27 (16) -> 40 (19)); p47 17 (9) -> 14 (7).
PLAIN_NEW = 0.0
#: Loose clothes: (skin share, max cost) of the hands searched within the arm's reach (``far_hands``; share 0: the skin model's own).
FAR_HANDS = (0.5, 0.5)
#: Loose clothes: the far-hands search guarded against the other arm's hand (``far_cross``).
FAR_CROSS = True
#: Loose clothes: a far hand lies within the forearm and hand's length plus this (m) of its predicted elbow (``far_elbow``; inf: off).
FAR_ELBOW = 0.05
#: Loose clothes: the far-hands cross guard tests a seen other hand too (``far_cross_seen``).
FAR_CROSS_SEEN = False
#: Loose clothes: the strict far-hands search (the model's skin share, cost 2.5) first, the ``far_hands`` one for the hands it leaves lost (``far_strict``).
FAR_STRICT = True

@dataclass
class TrackerStatic:
    """What ``setup`` precomputes (picklable)."""

    grid: Any
    joints_t0: np.ndarray | None
    init: str
    recover: bool
    fit: ft.FitParams
    coarse: int
    velocity: float = 0.6
    reacquire: bool = False
    feet: bool = True
    skin_model: bool = False
    anchor_veto: bool = False
    limb_capped: bool = False
    limb_unexplained: float = 0.5
    limb_lost: float = 0.5  # a limb with a part explaining less than this share of its frame-0 weight is re-seeded (lost_ratio of reseed.reseed_limbs)
    limb_sweep: int = 0
    anchor_gate: tuple = ()  # overrides of skin.track_robust (gate, sigma_dist, sigma_size, sigma_colour, max_cost)
    loose_ratio: float = 0.0  # 0: off
    velocity_torso: float | None = None  # damping of the head's, body's and waist's prediction (None: velocity)
    loose_fit: dict | None = None  # FitParams overrides for takes in loose clothes
    plain_fit: dict | None = None  # FitParams overrides for takes in plain clothes (not loose)
    plain_velocity: float | None = None  # velocity_torso for takes in plain clothes (not loose); None: velocity_torso
    plain_capped: bool = False  # plain clothes (not loose): limb re-seeds scored as with limb_capped
    limb_new: float = 0.0  # new_share of reseed.reseed_limbs (0: off)
    plain_new: float = 0.0  # plain clothes (not loose): limb_new
    face_reach: float = 0.0  # plain clothes (not loose): face_on_head's reach; the face anchor left out of the fit beyond it (0: off)
    hand_min: float = 0.0  # plain clothes (not loose): frame-0 skin regions below this many voxels (at 1 cm) are no hand model
    loose_velocity: float | None = None  # velocity_torso for takes in loose clothes
    hand_check: float = HAND_CHECK  # > 0: hand anchors kept only within this of the hands of a fit without them (m)
    hand_gate: tuple = HAND_GATE  # (neck, elbow, reach) of hand_check.hand_allowed; (): off
    hand_trust: float = HAND_TRUST  # with hand_check: hands this near the predicted ones are kept unchecked (m)
    hand_refit: int = 0  # iterations of the fit with the kept hands from the fit without them (0: the whole fit from the prediction)
    yaw_start: float = 0.0  # share of the measured torso heading's error the prediction is turned by (fit.yaw_weight > 0)
    label_radii: tuple = lk.LABEL_RADII  # (arm core, other section) radius scales of the final labels' containment (plain clothes); (): off
    label_starts: tuple = lk.LABEL_STARTS  # (thigh, shin) shares of their bone by which their final labels' containment starts past the hip / knee (plain clothes); (): off
    loose_feet: bool = False  # loose clothes: the feet searched below lower slabs too (bare_ends.feet_at_levels)
    loose_skin: bool = True  # loose clothes: learn the take's skin model at frame 0 even without skin_model
    face_tol: float = 0.15  # with face_reseed: the seen face this far (m) from the pose's tells a lost body
    face_flip: bool = False  # with face_reseed: a face seen on another side of the head than the pose's also tells a lost body
    face_turn: bool = False  # with face_reseed: seeds also with the torso turned onto the shoulder heading seen in the hull
    loose_arm_outside: bool = False  # loose clothes: an arm lying outside the hull is re-seeded without a hand seen (reseed_limbs' outside_arms)
    loose_bent: bool = True  # loose clothes: an arm re-seeded toward its hand starts bent toward it, its elbow nearest the current one (reseed_limbs' loose_bent)
    face_split: float = 0.1  # with face_reseed: no re-seed when the face tracked near the prediction lies this far (m) from the face at the hull's top (two faces seen; 0: off)
    hand_reseed: tuple = HAND_RESEED  # plain clothes: (size ratio, colour distance) of hand_check.lost_hands, hands seen far from the prediction re-seed their arm; (): off
    lost_hand_shrink: float = LOST_HAND_SHRINK  # plain clothes: lost hands' regions may be this many times smaller than the frame-0 hand (hand_check.lost_hands' shrink; below hand_reseed's size ratio: symmetric)
    hands_alike: bool = True  # plain clothes: a hand's frame-0 skin size under a third of the other's raised to the other's (hand_check.alike_hands)
    found_keep: float = FOUND_KEEP  # plain clothes: an arm re-seeded onto a found hand is kept explaining at least this share of its current weight (reseed_limbs' found_keep)
    lost_hand_scale: float = LOST_HAND_SCALE  # plain clothes: lost hands' regions scored by their distance from the predicted hands too (m; hand_check.lost_hands' dist_scale; 0: off)
    loose_hands: bool = True  # loose clothes: hands not found near their prediction searched within the arm's reach for the limb re-seeds (lost_hands)
    feet_lateral: float = 0.05  # loose clothes: the two feet seen are matched to the shins by their order along the hip line when this far apart along it (m; 0: by distance)
    loose_label_core: float = 1.0  # loose clothes: final labels' containment from the cores with radii x this (0: the frame-0 labelling sections)
    face_reseed: float = 0.8  # loose clothes: re-seed the body from the face at the hull's top when the pose's face is elsewhere, kept at this share of the pose's score (0: off)
    far_hands: tuple = FAR_HANDS  # loose clothes, with loose_hands: (skin share, max cost) of lost_hands.far_hands (share 0: the skin model's own)
    far_cross: bool = FAR_CROSS  # loose clothes, with loose_hands: lost_hands.far_hands' cross guard (a region better explained by the other arm is not taken)
    far_elbow: float = FAR_ELBOW  # loose clothes, with loose_hands: lost_hands.far_hands' elbow_reach (m; inf: off)
    far_cross_seen: bool = FAR_CROSS_SEEN  # loose clothes, with far_cross: the cross guard also tests the other hand when it is seen (lost_hands.far_hands' cross_seen)
    far_strict: bool = FAR_STRICT  # loose clothes, with loose_hands: main's far-hands search first, the far_hands one only for the hands it leaves lost (lost_hands.strict_then_loose)
    knee_fold: float = 0.02  # loose clothes: a knee this far (m) behind its hip-ankle line is turned to the front of it (knee_side); negative: off
    held_yaw: tuple = HELD_YAW  # plain clothes: (share, weight, drop): arms held in (both predicted wrists within share of the arm's length of the neck), the shoulder and hip lines follow the hull's slices (torso_yaw; fit.yaw_weight = weight, the shoulder slice drop m below the shoulders); (): off


#: Loose-clothes mode (see ``EllipsoidTracker``): section/core width ratio, fit overrides, torso velocity.
LOOSE_RATIO = 1.6
LOOSE_FIT = {"inside_weight": 0.02, "yaw_weight": 0.05, "foot_gain": 3.0, "face_scale": 0.04}
LOOSE_VELOCITY = 0.9

SKIN_VALUES = int(np.prod(sk.BINS)) + 9  # length of skin.SkinModel.to_array()


def _joint_anchors(joints: np.ndarray) -> np.ndarray:
    """Where the face and hands are for joints ``(16, 3)``: head centre and wrists (ANCHORS order)."""
    j = {n: joints[JOINTS.index(n)] for n in ("head_top", "neck", "r_wrist", "l_wrist")}
    return np.array([(j["head_top"] + j["neck"]) / 2, j["r_wrist"], j["l_wrist"]])


def _learn_skin(static: "TrackerStatic", inputs: dict[str, np.ndarray], idx: np.ndarray, joints: np.ndarray, loose: bool = False) -> "sk.SkinModel | None":
    """The take's skin model from frame 0, or None (switched off, or no skin found); ``loose``:
    the frame-0 model is in loose clothes (then ``static.loose_skin`` switches it on too)."""
    if not ((static.skin_model or (loose and static.loose_skin)) and static.recover):
        return None
    try:
        return sk.learn_skin_model(inputs["colour/surface"], inputs["colour/rgb"], static.grid, joints, occupied=idx)
    except DanceError:
        return None


def _stored_skin(model: dict) -> "sk.SkinModel | None":
    a = model.get("model/skin_model")
    if a is None or not np.all(np.isfinite(a)):
        return None
    return sk.SkinModel.from_array(a)


def _frame_inputs(grid, inputs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    occ = np.asarray(inputs["hull/occupancy"], dtype=bool)
    idx = lb.occupied_voxels(occ)
    if len(idx) < 100:
        raise DanceError(f"the hull has only {len(idx)} voxels: no body to track")
    return idx, grid.centres(idx)


def _dense(grid, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    out = np.zeros(grid.shape, dtype=np.uint8)
    out.reshape(-1)[np.ravel_multi_index(idx.T, grid.shape)] = values  # flat: cheaper than 3-d indices
    return out


def fit_scores(model: BodyModel, W: np.ndarray, o: np.ndarray, pts: np.ndarray, labels: np.ndarray, stride: int = 1) -> np.ndarray:
    """Share of each part's voxels inside its 2-sigma ellipsoid (eq. 3); NaN for empty parts.

    ``stride`` > 1 estimates it from every ``stride``-th voxel."""
    pts, labels = pts[::stride], labels[::stride]
    g_w, R_w = model.ellipsoids(W, o)
    out = np.full(P, np.nan)
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(1, P + 2))
    for i in range(P):
        sel = np.take(pts, order[starts[i] : starts[i + 1]], axis=0)
        if len(sel):
            out[i] = shp.inside_ellipsoid(sel, g_w[i], R_w[i], model.shape_variance[i]).mean()
    return out


def skin_agreement(model: BodyModel, W: np.ndarray, o: np.ndarray, regions: sk.SkinRegions, radius: float = 0.08) -> float:
    """Share of the skin anchors (with a frame-0 region) that have a skin region of a similar
    size (within a factor 3) within ``radius`` of where the pose puts them."""
    pos = anchor_positions(model, W, o)
    n = hit = 0
    for k, i in enumerate(ANCHOR_PART):
        if not (np.all(np.isfinite(pos[k])) and model.skin_size[i] > 0):
            continue
        n += 1
        if len(regions.size):
            d = np.linalg.norm(regions.centroid - pos[k], axis=1)
            ok = (d < radius) & (np.abs(np.log(regions.size / model.skin_size[i])) < np.log(3.0))
            hit += int(ok.any())
    return hit / n if n else 0.0


def frame0_anchors(regions: sk.SkinRegions, idx: np.ndarray, labels: np.ndarray, grid, joints: np.ndarray, min_hand: float = 0.0) -> np.ndarray:
    """Region index of each anchor at frame 0: the largest skin region mostly labelled with the
    anchor's part, nearest the head centre (face) or the wrist (hands); -1 when none. Regions
    of fewer than ``min_hand`` voxels are not taken for a hand (a speckle made a hand model
    that later took other speckles for the hand)."""
    out = np.full(len(ANCHORS), -1, dtype=np.int64)
    if len(regions.size) == 0:
        return out
    shape = grid.shape
    flat = np.ravel_multi_index(idx.T, shape)
    order = np.argsort(flat, kind="stable")
    ref = {
        "face": 0.5 * (joints[JOINTS.index("head_top")] + joints[JOINTS.index("neck")]),
        "r_hand": joints[JOINTS.index("r_wrist")],
        "l_hand": joints[JOINTS.index("l_wrist")],
    }
    for k, a in enumerate(ANCHORS):
        best, best_d = -1, np.inf
        for r, vox in enumerate(regions.voxels):
            f = np.ravel_multi_index(vox.T, shape)
            pos = np.minimum(np.searchsorted(flat[order], f), len(order) - 1)
            hit = flat[order][pos] == f
            lab = labels[order][pos[hit]]
            if len(lab) == 0 or np.mean(lab == ANCHOR_PART[k] + 1) < 0.5 or (k > 0 and regions.size[r] < min_hand):
                continue
            d = np.linalg.norm(regions.centroid[r] - ref[a])
            if d < best_d and d < 0.25 and r not in out:
                best, best_d = r, d
        out[k] = best
    return out


class EllipsoidTracker(FoldStage):
    """Body-part labelling and pose tracking (fold).

    Parameters
    ----------
    init : {"auto", "joints"} or None
        Frame-0 joints from ``init/joints_t0.json`` ("joints") or found from the hull ("auto");
        default: joints when the take has them.
    recover : bool
        True (default): articulated fit with re-seeding; False: the published method.
    coarse : int
        Block size (voxels) of the points used by the articulated fit (default: about 4 cm).
    velocity : float
        Damping of the constant-velocity prediction (0: start from the previous pose).
    skin_model : bool
        Learn the take's skin colour at frame 0 (:func:`dancestream.stages.skin.learn_skin_model`,
        stored as ``model/skin_model``) and search the face and hands with it near their
        predicted positions only (recover=True); else the fixed YCrCb box everywhere. Off by
        default: it finds the anchors far more often (98-100% vs 65-79% of frames) but the fit's
        anchor weights are not tuned for it yet (300-frame plain seed 5: 28 -> 21 failure frames;
        seed 7: 43 -> 123). With ``fit={"anchor_weight": 0.01}, limb_capped=True`` (300-frame
        plain takes, failure frames, default -> skin): tuning seeds 31 / 32: 0 -> 14, 121 -> 14;
        validation seeds 5 / 7: 28 -> 24, 43 -> 88 (seed 7 loses both arms for frames 100-140).
    anchor_veto : bool
        Re-fit a lost limb without its hand anchor too (a skin region wrongly taken for the
        hand drags the arm off its voxels): :func:`~dancestream.stages.reseed.reseed_limbs`.
    limb_capped : bool
        Limb re-seeds score each part's explained weight at most at its frame-0 weight.
    limb_unexplained : float
        Unexplained hull weight near a forearm (share of its frame-0 weight) that makes its limb
        a re-seed candidate (``unexplained_ratio`` of :func:`~dancestream.stages.reseed.reseed_limbs`);
        0.5 (0.3 before): at 0.3 healthy arms (both parts explaining 80-110% of their frame-0
        weight) triggered 3-4 futile re-seed fits in over half the frames of plain takes, the
        accepted re-seeds all came with more than 0.5 or a part below ``lost_ratio``.
    limb_sweep : int
        Straightened starts along the body's axes tried for a lost limb (``sweep``).
    anchor_gate : dict
        Overrides of :func:`~dancestream.stages.skin.track_robust`'s gate and scales.
    feet : bool
        Use the feet (the two blobs near the floor) as anchors of the shins.
    reacquire : bool
        Search lost skin anchors far from their prediction (by size and colour); off by
        default: skin-coloured cloth is then taken for hands too often.
    fit : dict
        Overrides of :class:`dancestream.stages.fitting.FitParams`.
    hand_gate : (neck, elbow, reach)
        A hand's skin region must lie at its arm's end for the predicted pose
        (:func:`~dancestream.stages.hand_check.hand_allowed`): not within ``neck`` m of the neck
        (its skin), not within ``elbow`` forearm lengths of the elbow (a skin-like stripe of the
        sleeve), within the arm's reach + ``reach`` m of the shoulder; () switches it off.
    hand_check : float
        > 0: fit without the hands first and keep a hand only within ``hand_check`` m of where
        that fit puts it (:func:`fit_checking_hands`); wrong hands otherwise drag the arm and
        the gate follows the drifting prediction. ``hand_refit``: iterations of the fit with the
        kept hands from the fit without them (0: the whole fit again from the prediction);
        ``hand_trust``: hands within this (m) of the predicted ones skip the check (one fit).
    hand_reseed : (size ratio, colour distance)
        Plain clothes (not loose): a hand lost while hidden (held on the chest) is far from the
        prediction when it is seen again, beyond the gate around it. A skin region of a hand's
        size (within ``size ratio`` of the frame-0 hand's) and colour (within ``colour distance``
        RGB) at the arm's end, not taken by an anchor (:func:`~dancestream.stages.hand_check.lost_hands`),
        then re-seeds its arm bent toward it (:func:`~dancestream.stages.reseed.reseed_limbs`,
        ``found``), kept when the fitted hand lands on it, the arm inside the hull, explaining at
        least 0.9 of its current weight; the hand is then an anchor of the frame. Default
        (3.0, 35.0); () switches it off. 300-frame plain p41 (with ``plain_fit``): the right arm
        lost f159-169 (hand seen 2-4 cm from the truth, the fit 26-51 cm away) taken back at f162.
    lost_hand_scale : float
        Plain clothes (not loose): the lost hands' regions are also scored by their distance
        from where the prediction puts each hand, ``(r / lost_hand_scale)^2`` (default 0.2 m;
        0: size and colour only): two hands lost together (held close on the chest) took each
        other's regions, and the arms re-seeded across the chest were rejected (p41 f159-161).
    lost_hand_shrink : float
        Plain clothes (not loose): a lost hand's region may be up to this many times smaller
        than the frame-0 hand (default 6; growth stays bounded by ``hand_reseed``'s size
        ratio): a hand pressed on the body shows few surface voxels (p61's folded right hand
        40-95 of 318), and the arm stuck forward and low was never re-seeded onto it.
    hands_alike : bool
        Plain clothes (not loose): a hand's frame-0 size under a third of the other's is
        raised to the other's (:func:`~dancestream.stages.hand_check.alike_hands`; default True), for the hand
        search and the lost hands: with 6 cameras p59's left hand showed 31 voxels at frame 0
        (the right 181), and then the whole left hand (270-410 voxels) was no hand by its size.
    found_keep : float
        Plain clothes (not loose): the share of its current weight an arm re-seeded onto a found
        hand must explain (default 0.9, as before).
        300-frame plain tuning takes, failure frames (longest) main 3c91f0d -> with
        ``lost_hand_scale``, ``lost_hand_shrink`` and ``hands_alike``: p41 6 (5) -> 4 (4), p47 9 (6)
        -> 3 (3), p57 26 (11) -> 25 (11), p59 11 (5) -> 10 (6), p61 13 (4) -> 0; MPJPE 1.86 ->
        1.78, 1.79 -> 1.79, 2.55 -> 2.56, 2.64 -> 2.49, 2.06 -> 2.02 cm. Tried and dropped: lost
        hands' colours compared after a brightness gain within [1/1.5, 1.5] (a hand in its shade),
        without ``hands_alike``: p41 3 (3), p47 1 (1) but MPJPE 2.07, p59 16 (4), p61 5 (5); it
        took shaded cloth for a hand (p61 f68-72).
    plain_fit : dict
        :class:`~dancestream.stages.fitting.FitParams` overrides in plain clothes (not loose);
        default ``{"torso_guard": 1.0}``: hull points deep in the Body/Waist core are not the
        arms' (an arm held against the torso otherwise takes the chest's points and drifts while
        explaining as much as the true arm). p41 failure frames 77 -> 43 (with ``hand_reseed``
        34), p43 25 -> 24.
    velocity_torso : float, optional
        Damping of the head's, body's and waist's (and the root's) prediction; default
        ``velocity``.
    plain_velocity : float, optional
        ``velocity_torso`` in plain clothes (not loose; default 0.8, or ``velocity_torso`` when
        that is given and this is not).
        A spin with the arms held on the chest leaves the torso's heading weakly seen in the
        hull (the arms round it off); with 0.6 the prediction lags the turn by 40 % per frame,
        the fit follows only part of it and the folded arms drift 11-19 cm (p41 f111-135).
        300-frame plain tuning takes, failure frames main -> 0.8 with ``plain_capped`` and
        ``hand_min``: p41 34 -> 3, p43 24 -> 10, p45 8 -> 4, p47 27 -> 14 (0.7: 29, 12, 1, 22;
        the limbs at 0.8 too: 2, 19, 11, 9); validation p49 27 -> 0, p51 69 -> 56.
    held_yaw : (share, weight, drop)
        In plain clothes (not loose), when both predicted wrists lie within ``share`` of their
        arm's length of the neck (arms held in, :func:`~dancestream.stages.torso_yaw.arms_held_in`),
        the fit's shoulder and hip lines are pulled onto the headings of the hull's horizontal
        slices (:func:`~dancestream.stages.torso_yaw.torso_yaws`, ``fit.yaw_weight`` = ``weight``,
        the shoulder slice ``drop`` m below the shoulder joints): with the arms folded on the
        chest the fit's arms explain the hull in front of it with the chest turned either way, and
        the spine's twist is lost (p53, a spin with the chest turned 20-31 degrees ahead of the
        hips, f62-130: the fit's shoulder line 20-33 degrees behind, the left elbow up to 24 cm
        off), while the slice gives the line within a few degrees (p41, p51, p53: median 0.7-1.4,
        max 6.3 degrees at ``drop`` -0.04). With the arms held out their points tilt the slice
        (10-30 degrees), so it is not used then. Default :data:`HELD_YAW`; () off.
        300-frame plain takes, failure frames (longest) without -> with: tuning p53 63 (59) ->
        12 (8), p43 10 (10) -> 10 (10), p41 3 (2) -> 5 (3), p47 14 (6) -> 17 (9), p51 56 (37)
        -> 76 (37); validation p57 51 (27) -> 27 (16), p55 0 -> 1 (1) (one frame at 10.5 cm).
        The shoulder line is right in every take's spin (p47 -15, p51 +15 degrees -> within 5),
        but a folded forearm fitted too far forward and low (p51's left wrist 8-10 cm, hands
        unseen) ends about 1 cm further off with the chest turned right, over the 10 cm line.
    hand_min : float
        In plain clothes (not loose) a frame-0 skin region of fewer than ``hand_min`` voxels
        (at 1 cm; scaled with 1 / voxel^2) is not taken for a hand (default 30; 0: off): in
        p43, whose shirt is skin-coloured, the only left-hand region at frame 0 was a 16-voxel
        speckle, and that hand model later took 8-18-voxel speckles 12-29 cm from the wrist
        for the hand, dragging the arm (f52-57). Such a hand is then tracked without skin.
    plain_capped : bool
        In plain clothes (not loose) score limb re-seeds as with ``limb_capped`` (default
        True): uncapped, a forearm folded back onto its upper arm and swallowing its points
        out-scored the good fit of an arm whose hand was briefly unseen (p47 f202, 36 cm).
    plain_new : float
        In plain clothes (not loose) the ``new_share`` of limb re-seeds
        (:func:`dancestream.stages.reseed.reseed_limbs`; default 0: off; ``limb_new`` sets it
        for every take): a candidate's gain margin must be made of points no part explained
        (p57 f65: a forearm folded onto the other arm's upper arm, 0.05 of the 0.2 margin new).
        At 1.0, 300-frame plain tuning takes: p47 failures 17 (9) -> 14 (7), p57 27 (16) -> 40
        (19) (f65-80 fixed, three later folded-arm runs stuck instead), p51 76 (37) -> 72 (37)
        (with ``face_reach`` unchanged, 19 (9)), the others unchanged.
    face_reach : float
        In plain clothes (not loose) the face anchor is left out (the fit, the re-seeds and
        ``pose/skin_position``) when the frame-0 face region's centroid lies more than
        ``face_reach`` (default 0.7; 0: off) of the head's bone below the head top
        (:func:`face_on_head`): such a region takes in the bare neck, and its centroid does
        not follow a leaning head (p51 f194-230).
    loose_ratio : float
        Loose-clothes mode when a limb's frame-0 labelling section (all its voxels, garment
        included) is more than ``loose_ratio`` (default 1.6; 0: never) times wider than its core
        (:func:`dancestream.stages.reseed.loose_limbs`; plain takes stay below 1.3): the torso
        is predicted with ``loose_velocity`` (default 0.9: under a robe the hull's torso is round
        and a spin is only followed by its momentum and the face), the fit uses ``loose_fit``
        (default ``{"inside_weight": 0.02, "yaw_weight": 0.05, "foot_gain": 3.0, "face_scale": 0.04}``: the model
        stays inside the hull; the shoulder and hip lines follow the headings measured in
        horizontal slices of the hull, :mod:`dancestream.stages.torso_yaw`, which also gate
        whole-body re-seeds: the obi's slice gives the hip line within 1-2 degrees, and on
        300-frame kimono seed 42 the fitted shoulder / hip headings' mean error goes from 14 / 18
        to 7 / 2 degrees (off before: validation seed 6 got worse with the session-4 fold); the
        points below the frame-0 feet slab, bare below the robe, weigh 3 times more
        (:func:`~dancestream.stages.fitting.foot_weighted`): the cloth a lifted knee pulls
        forward otherwise drags the standing leg with it; the face anchor weighs
        ``1 / (1 + (r / 0.04 m)^2)`` of its full weight for its distance r to the predicted face,
        :func:`~dancestream.stages.fitting.face_pull`: robe stripes of the face's colour merge
        with the face region and drag its centroid, k48 f3-10 joint error 7.3 -> 3.6 cm), and limbs are
        re-seeded only on what the cloth cannot fake: a hand or a foot seen away from the
        model's, or a centre line outside the hull. Use it with ``skin_model=True`` (the face).
    label_radii : (arm, other)
        Final labels of plain clothes (not loose): the arms' containment from their cores times
        ``arm``, the other parts' sections times ``other`` (:func:`~dancestream.stages.label_key.label_sections`;
        default (0.9, 1.2)); () keeps the frame-0 labelling sections.
    label_starts : (thigh, shin)
        Final labels of plain clothes (not loose): the thighs' containment starts ``thigh`` times
        their bone below the hip and the shins' ``shin`` times theirs below the knee
        (:func:`~dancestream.stages.label_key.later_starts`; default (0.085, 0.06); () off):
        the waist's flesh lies around the hip joint. Six plain tuning takes' final labels from
        the same poses: 95.22 -> 95.95 % mean.
    yaw_start : float
        Share of the measured shoulder heading's disagreement by which the prediction is turned
        before the fit (when ``fit.yaw_weight`` > 0; default 0: turning it fully, 1.0, lost the
        body of kimono seed 33 at frame 57: the measurement's noise enters the velocity).
    loose_skin : bool
        In loose clothes (seen in the frame-0 model) learn and use the take's skin model as
        with ``skin_model`` (default True; ``model/skin_model`` is then declared for every
        take, NaN when the dancer is not in loose clothes). 300-frame kimono seeds 33 / 34:
        labels 41.0 -> 73.4 % / 35.2 -> 50.5 %.
    loose_feet : bool
        In loose clothes search the two feet below lower slabs too
        (:func:`~dancestream.stages.bare_ends.feet_at_levels`: a low hem or the hull between close
        feet joins them at the frame-0 slab). Default False: seed 33 got worse (73.4 -> 62.4 %).
    loose_hands : bool
        In loose clothes, hands not found near their prediction are searched within the arm's
        reach by size and colour (:func:`~dancestream.stages.lost_hands.far_hands`) and given to
        the loose-limb re-seeds (not to the fit): once a forearm has sunk into its sleeve bag its
        hand lies beyond the gate and the hand check, and was never taken again (default True;
        seed 42, frames 165-240: 6.7 -> 4.3 cm).
    far_hands, far_cross, far_elbow : tuple, bool, float
        That search's (skin share, max cost) (default (0.5, 0.5); share 0: the skin model's
        own, 0.1, main's search before session 10 ran at (0.0, 2.5)) and its guards (default on:
        ``far_cross`` True, ``far_elbow`` 0.05). At the model's share a hand plainly seen makes
        no region (k46 f164-289 the left hand 6-10 cm from its wrist, of the frame-0 hand's size
        and colour, the arm 20-40 cm off); (0.5, 0.5) takes it, and other skin-like regions too,
        hence the guards: ``far_cross`` True takes no region nearer the other hand's predicted
        position or anchor than the lost hand's own, and gives two lost hands their regions
        jointly; ``far_elbow`` (m) takes none beyond the forearm and hand's length plus this of
        the predicted elbow (k54 f173, f182: cloth 19 and 46 cm beyond it re-seeded the arms onto
        it). With (0.5, 0.5), True, 0.10 the 300-frame kimono takes (c9 stores, colour 2),
        MPJPE (failure frames, longest run) main -> guarded: k46 5.23 (221, 117) -> 4.42 (153, 75),
        k50 5.03 (240, 219) -> 4.52 (212, 135), k54 5.38 (221, 167) -> 4.69 (220, 143), but k42
        5.42 (220, 107) -> 9.75 (248, 142) cm (f164, f166: cloth 22 and 33 cm from the true left
        wrist, within 1 and 8 cm of the elbow's reach, re-seeded the arm; both arms lost from
        f158); without ``far_elbow`` k54 got worse too (6.40 (262, 170)). With ``far_elbow``
        0.05: k42 5.13 (202, 82), k46 4.42 (153, 75), k54 4.69 (220, 143) cm (k50, k52 not run).
    far_strict, far_cross_seen : bool
        With ``far_strict`` the far-hands search runs at the model's skin share, max cost 2.5,
        unguarded (main's) first, and the ``far_hands`` one only for the hands that leaves lost
        (:func:`~dancestream.stages.lost_hands.strict_then_loose`); ``far_cross_seen`` False: the
        cross guard tests only other hands lost too (a seen hand's region is kept off by the gap).
        With (0.5, 0.5), ``far_cross``, ``far_elbow`` 0.05 alone k58 got worse, 4.59 (195, 122) ->
        5.76 (248, 224) cm: it missed hands main's search took (f30, hands held together: the
        true right hand rejected by the cross guard as nearer the seen left one; f32-33, f155,
        f164: at share 0.5 the hand regions grow into the cloth, costs over 0.5; f155 both hands
        lost, each true hand nearer the other's prediction), so the arms were not re-seeded. Both
        on with those, 300-frame kimono takes (c10 stores), MPJPE (failure frames, longest run)
        main -> both: k46 5.58 (217, 117) -> 4.39 (146, 75), k52 5.27 (201, 85) -> 5.21 (196,
        85), k60 5.02 (250, 232) -> 3.97 (148, 92) cm; k42 5.67 (235, 124), k54 4.80 (203, 129),
        k58 4.59 (195, 122) bit-identical (22 arrays each). ``far_strict`` alone: k58, k54 as
        main, k60 4.14 (160, 117) (f160-183 the left hand, 8 cm from its true wrist and 39 from
        the predicted one, rejected for lying nearer the seen right hand; ``far_cross_seen``
        False takes it at f160). On by default (``far_strict`` True, ``far_cross_seen`` False):
        better on three of the six tuning takes, the same on the others; on the fresh takes (colour
        3) k62 the same, k64 4.58 -> 4.53 cm (144 (107) -> 142 (107)); plain clothes never run it.
    loose_arm_outside, loose_bent : bool
        In loose clothes ``loose_arm_outside`` False: an arm is not re-seeded for lying partly
        outside the hull alone, only for its hand seen away from the wrist (the points nobody
        explains near the elbow are the sleeve's bag: k50 f46 the forearm re-seeded into it,
        wrist 12 -> 33 cm off); ``loose_bent``: an arm re-seeded toward its hand starts bent
        toward it, the elbow nearest the current one, not straight along the shoulder-hand line
        (:func:`~dancestream.stages.reseed.reseed_limbs`). Defaults False, True.
    knee_fold : float
        In loose clothes a knee lying more than ``knee_fold`` m behind its hip-ankle line (a
        thigh twisted half round under the robe carries the knee's hinge with it) is turned
        about that line to straight in front of it, the thigh's twist rebuilt
        (:func:`~dancestream.stages.knee_side.fold_knees_forward`; default 0.02; negative: off;
        kimono 46: the left knee behind its line in 75 % of the frames, knees' mean error
        18.0 -> 6.2 cm; failing frames with a knee behind its line, main -> this, tuning k42 /
        k44 / k46 5 / 12 / 225 -> 0, validation k48 / k50 27 / 1 -> 0. The takes' scores move
        both ways, mostly by where lost tracks diverge: MPJPE k42 4.86 -> 5.03, k44 15.8 ->
        15.8, k46 8.54 -> 6.72, k48 13.3 -> 14.9 (lost from frame 9 either way), k50 5.47 -> 5.20 cm).
    feet_lateral : float
        In loose clothes the two feet seen below the slab are matched to the shins by their
        order along the predicted hip line when they lie more than ``feet_lateral`` m apart
        along it (default 0.05; 0: by distance to the predicted feet, which lets legs that
        crossed under the robe keep each other's feet: seed 44, frames 24-120, 8.6 -> 5.0 cm).
    loose_label_core : float
        In loose clothes the final labels' containment comes from the cores with their radii
        times ``loose_label_core`` (default 1.0; 0: the frame-0 labelling sections, which hold
        the T-pose's sleeve bags and the robe; :func:`~dancestream.stages.label_key.core_sections`).
    face_reseed, face_tol : float
        In loose clothes (with a skin model), when the face seen just under the hull's top lies
        more than ``face_tol`` m from the pose's face, re-seed the whole body from it
        (:mod:`~dancestream.stages.head_first`), kept at ``face_reseed`` times the pose's score
        (0: off): a lost pose sits in the robe's torso and explains as much of the hull.
        ``face_split`` (m; default 0.1; 0: off): no such re-seed when the face tracked near the predicted
        one (the fit's face anchor) lies farther than this from the face at the hull's top
        (:func:`~dancestream.stages.head_first.faces_split`): two skin regions each taken for
        the face, and the one followed from frame to frame is no worse a witness than the top's
        (robe stripes of the face's colour touch the collar). Over the 300-frame kimono tuning
        takes such re-seeds mostly started the long failures (k46 f42, k48 f9).
        ``face_turn``: also seeds with the torso turned onto the shoulder heading seen in the
        hull (:func:`~dancestream.stages.head_first.torso_turned`); off by default (one lost
        frame of seed 34: shoulders 16 -> 5 cm, but over 300 frames 72.2 -> 67.4 %).
    """

    name = "track.ellipsoids"
    inputs = ("hull/occupancy", "colour/rgb", "colour/surface")
    version = "10"  # 2: limb re-seed trigger 0.5, loose-clothes mode; 3: hand anchors gated and checked; 4: plain labels from arm cores (label_key); 5: skin model and face re-seeds in loose clothes; 6: plain: lost hands re-seed their arm, torso guard; loose: headings, feet weights, hip-line feet, core labels, hands within reach; 7: plain: torso damping 0.8, capped limb re-seeds, no speckle hand models; loose: knees turned to the front; 8: plain: thighs' and shins' label starts, shoulder heading from the hull with the arms held in; loose: face anchor weighted by its residual, two faces block the face re-seed, arms re-seeded only toward a seen hand, bent; 9: plain: no face anchor from a face region low on the head (face_on_head), limb re-seed gain check (plain_new, off); 10: plain: lost hands scored by distance, shrunken and alike hands; loose: the guarded far-hands search after the strict one

    def outputs(self, ctx: Context) -> dict[str, Var]:
        lab = dict(label_attrs())
        an = {"anchor": len(ANCHORS)}
        return {
            "labels/provisional": Var(("x", "y", "z"), "uint8", attrs={**lab, "long_name": "provisional part label"}),
            "labels/part": Var(("x", "y", "z"), "uint8", attrs=lab),
            "pose/joint_position": Var(("joint", "xyz"), "float64", attrs={"units": "m"}),
            "pose/joint_angle": Var(("part", "xyz"), "float64", attrs={"units": "rad", "long_name": "rotation vector relative to the parent"}),
            "pose/fit_score": Var(("part",), "float64", attrs={"long_name": "share of the part's voxels inside its 2-sigma ellipsoid"}),
            "pose/skin_position": Var(("anchor", "xyz"), "float64", attrs={"units": "m", "anchors": " ".join(ANCHORS)}, sizes=an),
            "pose/skin_size": Var(("anchor",), "float64", attrs={"units": "voxels"}, sizes=an),
            "pose/reseeded": Var(("part",), "uint8", attrs={"long_name": "1 where the part was re-seeded this frame"}),
            "pose/angle_velocity": Var(("part", "xyz"), "float64", attrs={"units": "rad/frame", "long_name": "joint rotation since the previous frame (in the joint's frame)"}),
            "pose/root_velocity": Var(("xyz",), "float64", attrs={"units": "m/frame"}),
        }

    def static_outputs(self, ctx: Context) -> dict[str, Var]:
        out = {f"model/{k}": Var(dims, "float64", sizes=sizes) for k, (dims, sizes) in BodyModel.store_dims().items()}
        if self._skin_model():
            out["model/skin_model"] = Var(("skin_value",), "float64", attrs={"long_name": "skin colour model (skin.SkinModel.to_array; NaN: none)"}, sizes={"skin_value": SKIN_VALUES})
        return out

    def _skin_model(self) -> bool:
        on = bool(self.params.get("skin_model", False)) or (bool(self.params.get("loose_skin", True)) and float(self.params.get("loose_ratio", LOOSE_RATIO)) > 0)
        return on and bool(self.params.get("recover", True))

    def setup(self, ctx: Context) -> TrackerStatic:
        mode = self.params.get("init")
        if mode is None:
            mode = "joints" if ctx.joints_t0 is not None else "auto"
        if mode not in ("auto", "joints"):
            raise DanceError(f"track.ellipsoids: init must be 'auto' or 'joints', got {mode!r}")
        if mode == "joints" and ctx.joints_t0 is None:
            raise DanceError("track.ellipsoids: init='joints' but the take has no init/joints_t0.json")
        j0 = None if ctx.joints_t0 is None else ini.joints_array(ctx.joints_t0)
        fit = replace(ft.FitParams(), **dict(self.params.get("fit", {})))
        coarse = self.params.get("coarse") or max(1, int(round(0.04 / ctx.grid.voxel)))
        g = self.params.get
        return TrackerStatic(
            grid=ctx.grid, joints_t0=j0, init=mode, recover=bool(g("recover", True)), fit=fit, coarse=int(coarse),
            velocity=float(g("velocity", 0.6)), reacquire=bool(g("reacquire", False)), feet=bool(g("feet", True)),
            skin_model=bool(g("skin_model", False)), anchor_veto=bool(g("anchor_veto", False)),
            limb_capped=bool(g("limb_capped", False)), limb_unexplained=float(g("limb_unexplained", 0.5)), limb_lost=float(g("limb_lost", 0.5)),
            limb_sweep=int(g("limb_sweep", 0)), anchor_gate=tuple(sorted(dict(g("anchor_gate", {})).items())),
            loose_ratio=float(g("loose_ratio", LOOSE_RATIO)),
            velocity_torso=None if g("velocity_torso") is None else float(g("velocity_torso")),
            loose_fit=dict(g("loose_fit", LOOSE_FIT)), plain_fit=dict(g("plain_fit", PLAIN_FIT)), loose_velocity=float(g("loose_velocity", LOOSE_VELOCITY)),
            plain_velocity=_plain_velocity(g("plain_velocity"), g("velocity_torso")),
            plain_capped=bool(g("plain_capped", True)), limb_new=float(g("limb_new", 0.0)), plain_new=float(g("plain_new", PLAIN_NEW)),
            face_reach=float(g("face_reach", FACE_REACH)), hand_min=float(g("hand_min", HAND_MIN)),
            hand_check=float(g("hand_check", HAND_CHECK)), hand_refit=int(g("hand_refit", 0)),
            hand_trust=float(g("hand_trust", HAND_TRUST)),
            hand_gate=tuple(float(v) for v in g("hand_gate", HAND_GATE)),
            yaw_start=float(g("yaw_start", 0.0)),
            label_radii=tuple(float(v) for v in g("label_radii", lk.LABEL_RADII)),
            label_starts=tuple(float(v) for v in g("label_starts", lk.LABEL_STARTS)),
            loose_feet=bool(g("loose_feet", False)), loose_skin=bool(g("loose_skin", True)),
            face_reseed=float(g("face_reseed", 0.8)), face_tol=float(g("face_tol", 0.15)),
            face_turn=bool(g("face_turn", False)), face_flip=bool(g("face_flip", False)), face_split=float(g("face_split", 0.1)),
            loose_arm_outside=bool(g("loose_arm_outside", False)), loose_bent=bool(g("loose_bent", True)),
            hand_reseed=tuple(float(v) for v in g("hand_reseed", HAND_RESEED)),
            lost_hand_scale=float(g("lost_hand_scale", LOST_HAND_SCALE)),
            found_keep=float(g("found_keep", FOUND_KEEP)),
            hands_alike=bool(g("hands_alike", True)),
            lost_hand_shrink=float(g("lost_hand_shrink", LOST_HAND_SHRINK)),
            loose_label_core=float(g("loose_label_core", 1.0)), feet_lateral=float(g("feet_lateral", 0.05)),
            loose_hands=bool(g("loose_hands", True)), knee_fold=float(g("knee_fold", 0.02)),
            held_yaw=tuple(float(v) for v in g("held_yaw", HELD_YAW)),
            far_hands=tuple(float(v) for v in g("far_hands", FAR_HANDS)), far_cross=bool(g("far_cross", FAR_CROSS)),
            far_elbow=float(g("far_elbow", FAR_ELBOW)), far_strict=bool(g("far_strict", FAR_STRICT)),
            far_cross_seen=bool(g("far_cross_seen", FAR_CROSS_SEEN)),
        )

    # ------------------------------------------------------------------------------------ frame 0
    def init(self, static: TrackerStatic, inputs: dict[str, np.ndarray]) -> tuple[dict, dict]:
        grid = static.grid
        idx, pts = _frame_inputs(grid, inputs)
        regions = sk.skin_regions(inputs["colour/surface"], inputs["colour/rgb"], grid, occupied=idx)
        if static.init == "joints":
            joints = static.joints_t0
        else:
            from dancestream.stages.autoinit import auto_joints

            joints = auto_joints(idx, pts, regions, grid)
        labels, _ = ini.label_frame0(idx, pts, joints)
        model, ang, root = model_from_labels(joints, pts, labels)
        model.core = ini.core_sections(pts, labels, joints)
        model.extra_core, model.extra_axes, model.extra_offset = ini.foot_cores(pts, labels, joints)
        model.foot_anchor, model.slab_top = ini.foot_anchors0(pts, labels, joints)
        cpts, cw, _ = coarse_with_inverse(idx, pts, static.coarse)
        model.core, model.extra_core = ft.calibrate_sections(model, cpts, cw, ang, root, static.fit)
        W, o = model.frames(ang, root)
        part0, dist0, _ = ft.assign(cpts, W, o, model)
        model.core_weight = rs.inlier_weight(part0, dist0, cw, static.fit.cutoff)
        loose = static.loose_ratio > 0 and bool(rs.loose_limbs(model, static.loose_ratio))
        skm = _learn_skin(static, inputs, idx, joints, loose=loose)
        if skm is not None:
            regions = sk.skin_regions(inputs["colour/surface"], inputs["colour/rgb"], grid, occupied=idx, model=skm, near=_joint_anchors(joints))
        min_hand = 0.0 if loose else static.hand_min * (0.01 / grid.voxel) ** 2  # surface voxels scale with 1 / voxel^2
        pick = frame0_anchors(regions, idx, labels, grid, joints, min_hand)
        skin_pos = np.full((len(ANCHORS), 3), np.nan)
        skin_size = np.zeros(len(ANCHORS))
        for k, r in enumerate(pick):
            if r < 0:
                continue
            i = ANCHOR_PART[k]
            model.skin_offset[i] = W[i].T @ (regions.centroid[r] - o[i])
            model.skin_size[i] = regions.size[r]
            model.skin_colour[i] = regions.colour[r]
            skin_pos[k], skin_size[k] = regions.centroid[r], regions.size[r]
        dense = _dense(grid, idx, labels)
        out = {
            "labels/provisional": dense,
            "labels/part": dense.copy(),
            "pose/joint_position": kin.joints_from_frames(W, o, model.bone_length),
            "pose/joint_angle": ang,
            "pose/fit_score": fit_scores(model, W, o, pts, labels),
            "pose/skin_position": skin_pos,
            "pose/skin_size": skin_size,
            "pose/reseeded": np.zeros(P, dtype=np.uint8),
            "pose/angle_velocity": np.zeros((P, 3)),
            "pose/root_velocity": np.zeros(3),
        }
        stored = model.to_store()
        if (static.skin_model or (static.loose_skin and static.loose_ratio > 0)) and static.recover:
            stored["model/skin_model"] = np.full(SKIN_VALUES, np.nan) if skm is None else skm.to_array()
        return stored, out

    # ---------------------------------------------------------------------------------- frame t
    def step(self, static: TrackerStatic, model: dict, prev: dict, inputs: dict) -> dict:
        m = BodyModel.from_store(model)
        with single_thread():
            if static.recover:
                return self._step_recover(static, m, prev, inputs, _stored_skin(model) if static.skin_model or static.loose_skin else None)
            return self._step_published(static, m, prev, inputs)

    def _step_published(self, static: TrackerStatic, m: BodyModel, prev: dict, inputs: dict) -> dict:
        grid = static.grid
        idx, pts = _frame_inputs(grid, inputs)
        box = lb.Box(idx)
        prev_lab = np.asarray(prev["labels/part"])
        prev_idx = lb.occupied_voxels(prev_lab > 0)
        prov = lb.nearest_labels(prev_idx, prev_lab[prev_idx[:, 0], prev_idx[:, 1], prev_idx[:, 2]], idx, grid.shape)
        # face and hands forced from the skin regions nearest their t-1 positions
        regions = sk.skin_regions(inputs["colour/surface"], inputs["colour/rgb"], grid, occupied=idx)
        pick = sk.track_nearest(regions, np.asarray(prev["pose/skin_position"]))
        fixed = np.zeros(len(idx), dtype=bool)
        skin_pos = np.full((len(ANCHORS), 3), np.nan)
        skin_size = np.zeros(len(ANCHORS))
        for k, r in enumerate(pick):
            if r < 0:
                continue
            mask = sk.region_voxels_mask(box, regions.voxels[r])
            prov[mask] = ANCHOR_PART[k] + 1
            fixed |= mask
            skin_pos[k], skin_size[k] = regions.centroid[r], regions.size[r]
        prov = lb.keep_largest(box, prov, fixed)
        prov, _ = lb.volume_step(box, prov, m.volume_ratio, fixed)
        ang, root = ft.fit_published(m, pts, prov, np.asarray(prev["pose/joint_angle"]), np.asarray(prev["pose/joint_position"])[0])
        W, o = m.frames(ang, root)
        g_w, R_w = m.ellipsoids(W, o)
        final = lb.mahalanobis_labels(pts, g_w, R_w, m.shape_variance)
        final = lb.keep_largest(box, final)
        return {
            "labels/provisional": _dense(grid, idx, prov),
            "labels/part": _dense(grid, idx, final),
            "pose/joint_position": kin.joints_from_frames(W, o, m.bone_length),
            "pose/joint_angle": ang,
            "pose/fit_score": fit_scores(m, W, o, pts, final),
            "pose/skin_position": skin_pos,
            "pose/skin_size": skin_size,
            "pose/reseeded": np.zeros(P, dtype=np.uint8),
            **velocities(np.asarray(prev["pose/joint_angle"]), np.asarray(prev["pose/joint_position"])[0], ang, root),
        }

    def _step_recover(self, static: TrackerStatic, m: BodyModel, prev: dict, inputs: dict, skm: "sk.SkinModel | None" = None) -> dict:
        loose = static.loose_ratio > 0 and bool(rs.loose_limbs(m, static.loose_ratio))
        if loose:
            # loose clothes (seen in the frame-0 model): the hull's torso is round and its limbs
            # are cloth, so follow turns with less damping and keep the model inside the hull
            static = replace(static, fit=replace(static.fit, **(static.loose_fit or {})),
                             velocity_torso=static.velocity_torso if static.loose_velocity is None else static.loose_velocity)
        else:
            static = plain_static(static)
        grid = static.grid
        idx, pts = _frame_inputs(grid, inputs)
        box = lb.Box(idx)
        ang1 = np.asarray(prev["pose/joint_angle"], dtype=np.float64)
        root1 = np.asarray(prev["pose/joint_position"], dtype=np.float64)[0]
        # constant-velocity prediction (damped): the fit starts there and its prior is centred there
        ang0, root0 = predict_pose(static, prev)
        W0, o0 = m.frames(ang0, root0)
        yaw = None
        if static.fit.yaw_weight > 0:  # the torso's heading seen in the hull (loose clothes)
            yaw = ty.torso_yaws(pts, m, W0, o0)
            if static.yaw_start > 0 and np.isfinite(yaw[1]):
                ang0, root0 = ty.turn_pose(m, ang0, root0, static.yaw_start * float(ty.wrap(yaw[1] - ty.line_yaw(o0, 1))))
                W0, o0 = m.frames(ang0, root0)
        elif not loose and static.held_yaw and ty.arms_held_in(m, W0, o0, static.held_yaw[0]):
            # plain clothes, arms held in: the hull's shoulder slice is the chest's; the fit's
            # arms no longer tell the shoulder line
            yaw = ty.torso_yaws(pts, m, W0, o0, shoulder_drop=static.held_yaw[2])
            static = replace(static, fit=replace(static.fit, yaw_weight=static.held_yaw[1]))
        # skin anchors: gate around the predicted positions, score size and colour
        predicted = anchor_positions(m, W0, o0)
        prev_skin = np.asarray(prev["pose/skin_position"])
        predicted = np.where(np.isfinite(predicted), predicted, prev_skin)
        regions = sk.skin_regions(inputs["colour/surface"], inputs["colour/rgb"], grid, occupied=idx, model=skm, near=None if skm is None else predicted)
        size0 = np.array([m.skin_size[i] for i in ANCHOR_PART])
        if not loose and static.hands_alike:
            size0 = hc.alike_hands(size0)
        colour0 = np.array([m.skin_colour[i] for i in ANCHOR_PART])
        allowed = hc.hand_allowed(m, W0, o0, regions.centroid, *static.hand_gate) if static.hand_gate else None
        pick = sk.track_robust(regions, predicted, size0, colour0, **dict(static.anchor_gate), allowed=allowed)
        if static.reacquire and np.any(pick < 0):
            # a hand lost by the gate is searched within the arm's reach of its shoulder, by
            # size and colour only (strict: skin-like cloth makes false hands)
            used = set(pick[pick >= 0].tolist())
            for k in np.flatnonzero(pick < 0):
                i = ANCHOR_PART[k]
                if kin.PARENT_INDEX[i] < 0 or not np.isfinite(size0[k]) or size0[k] <= 0:
                    continue
                a = kin.PARENT_INDEX[i]
                reach = m.bone_length[a] + m.section[i, 1] + 0.05
                best, best_c = -1, 2.5
                for r in range(len(regions.size)):
                    if r in used or np.linalg.norm(regions.centroid[r] - o0[a]) > reach:
                        continue
                    c = (np.log(regions.size[r] / size0[k]) / 0.4) ** 2 + (np.linalg.norm(regions.colour[r] - colour0[k]) / 20.0) ** 2
                    if c < best_c:
                        best, best_c = r, c
                if best >= 0:
                    pick[k] = best
                    used.add(best)
        anchors = np.full((len(ANCHORS), 3), np.nan)
        skin_size = np.zeros(len(ANCHORS))
        for k, r in enumerate(pick):
            if r >= 0:
                anchors[k], skin_size[k] = regions.centroid[r], regions.size[r]
        if not loose and static.face_reach > 0 and not face_on_head(m, static.face_reach):
            anchors[0], skin_size[0] = np.nan, 0.0  # the face region is mostly the neck's: no face anchor
        found = np.full((len(ANCHORS), 3), np.nan)  # hands seen far from the prediction: re-seed candidates
        lost = -np.ones(len(ANCHORS), dtype=np.int64)
        if static.hand_reseed and not loose:
            lost = hc.lost_hands(m, W0, o0, regions.centroid, regions.size, regions.colour, pick, size0, colour0, *static.hand_reseed,
                                  dist_scale=static.lost_hand_scale, shrink=static.lost_hand_shrink)
            found[lost >= 0] = regions.centroid[lost[lost >= 0]]
        # articulated fit on block-averaged hull points
        cpts, cw, inv = coarse_with_inverse(idx, pts, static.coarse)
        prov_c, _, _ = ft.assign(cpts, W0, o0, m)
        find_feet = be.feet_at_levels if loose and static.loose_feet else ini.feet_observed
        if loose and not static.loose_feet and static.feet_lateral > 0:  # under a robe: right foot on the right hip's side
            find_feet = partial(ini.feet_observed, lateral=static.feet_lateral)
        feet = find_feet(pts, idx, m, W0, o0) if static.feet else None
        hull = ht.HullLookup.build(idx, grid, cpts)
        lines = ht.shin_lines(pts, idx, m, W0, o0) if static.feet else None
        kw = dict(feet=feet, hull=hull, lines=lines)
        if static.hand_check > 0 and hc.hands_seen(anchors):
            ang, root, info, anchors = fit_checking_hands(m, cpts, cw, ang0, root0, anchors, static.fit, static.hand_check, static.hand_refit, static.hand_trust, **kw, yaw=yaw)
            skin_size[~np.isfinite(anchors).all(axis=1)] = 0.0
        else:
            ang, root, info = ft.fit_articulated(m, cpts, cw, ang0, root0, anchors, static.fit, **kw, yaw=yaw)
        whole = False
        if not np.all(np.asarray(prev["pose/reseeded"]) == 1):  # at most every other frame
            ang, root, info, whole = rs.reseed_body(m, cpts, cw, ang, root, info, anchors, static.fit, **kw,
                                                    skin=lambda W, o: skin_agreement(m, W, o, regions), seed_angles=ang0, yaw=yaw)
        if loose and static.face_reseed > 0 and skm is not None and not whole and not np.all(np.asarray(prev["pose/reseeded"]) == 1):
            # the head is never clothed: a face seen below the hull's top away from the pose's
            # face tells a lost body (head_first)
            top = hf.hull_top(cpts, cw)
            face = None if top is None else hf.face_at_top(inputs["colour/surface"], inputs["colour/rgb"], grid, idx, top, m.skin_size[0], skm)
            Wf, of = m.frames(ang, root)
            if static.face_split > 0 and hf.faces_split(anchors[0], face, static.face_split):
                face = None  # the face followed from the last frame is elsewhere: the top's may be cloth
            if hf.face_contradicts(m, Wf, of, face, static.face_tol) or (static.face_flip and hf.face_turned(m, Wf, of, face, top)):
                ang, root, info, whole = hf.reseed_from_face(m, cpts, cw, ang, root, info, face, top, static.fit, **kw,
                                                             skin=lambda W, o: skin_agreement(m, W, o, regions), keep=static.face_reseed,
                                                             fine=pts if static.face_turn else None)
        seen = find_feet(pts, idx, m, W0, o0, gate=np.inf) if static.feet and loose else None  # only loose limbs use it
        limb_anchors = anchors
        if loose and static.loose_hands and skm is not None:  # hands lost to a sunk forearm, searched within reach
            Wl, ol = m.frames(ang, root)
            search = lh.strict_then_loose if static.far_strict else lh.far_hands
            in_reach = search(m, Wl, ol, anchors, inputs["colour/surface"], inputs["colour/rgb"], grid, idx, skm,
                              max_cost=static.far_hands[1], prior=static.far_hands[0] if static.far_hands[0] > 0 else None,
                              cross=static.far_cross, elbow_reach=static.far_elbow, cross_seen=static.far_cross_seen)
            if np.isfinite(in_reach).all(axis=1).any():
                limb_anchors = np.where(np.isfinite(in_reach), in_reach, anchors)
        ang, root, info, reseeded = rs.reseed_limbs(m, cpts, cw, ang, root, info, limb_anchors, static.fit, **kw,
                                                    capped=static.limb_capped, veto=static.anchor_veto,
                                                    unexplained_ratio=static.limb_unexplained, sweep=static.limb_sweep, lost_ratio=static.limb_lost,
                                                    feet_seen=seen, loose_ratio=static.loose_ratio, found=found,
                                                    outside_arms=static.loose_arm_outside, loose_bent=static.loose_bent, new_share=static.limb_new,
                                                    found_keep=static.found_keep)
        for k in np.flatnonzero(lost >= 0):  # a found hand whose arm was re-seeded onto it is seen
            if reseeded[ANCHOR_PART[k]] and not np.all(np.isfinite(anchors[k])):
                anchors[k], skin_size[k] = regions.centroid[lost[k]], regions.size[lost[k]]
        folded = None
        if loose and static.knee_fold >= 0:  # a thigh turned half round under the robe folds its knee backwards
            ang, folded = ks.fold_knees_forward(m, ang, root, static.knee_fold)
        if whole:
            reseeded[:] = 1
        vel = velocities(ang1, root1, ang, root)
        if folded is not None:  # a fold is a jump, not motion
            vel["pose/angle_velocity"][folded] = 0.0
        # a re-seed is a jump, not motion: it must not be extrapolated into the next frame
        vel["pose/angle_velocity"][reseeded > 0] = 0.0
        if whole:
            vel["pose/root_velocity"][:] = 0.0
        W, o = m.frames(ang, root)
        if loose:
            sec = lk.core_sections(m.core, static.loose_label_core) if static.loose_label_core > 0 else m.section
        else:
            sec = lk.label_sections(m.section, m.core, *static.label_radii) if static.label_radii else m.section
            if static.label_starts:
                sec = lk.later_starts(sec, m.bone_length, *static.label_starts)
        final = lb.key_labels_blocked(pts, inv, cpts, W, o, sec, n_cand=2)
        final = lb.keep_largest(box, final)
        return {
            "labels/provisional": _dense(grid, idx, (prov_c[inv] + 1).astype(np.uint8)),
            "labels/part": _dense(grid, idx, final),
            "pose/joint_position": kin.joints_from_frames(W, o, m.bone_length),
            "pose/joint_angle": ang,
            "pose/fit_score": fit_scores(m, W, o, pts, final, stride=4),
            "pose/skin_position": anchors,
            "pose/skin_size": skin_size,
            "pose/reseeded": reseeded,
            **vel,
        }


def face_on_head(m: BodyModel, reach: float) -> bool:
    """Whether the frame-0 face region's centroid (``m.skin_offset`` of the Head) lies within
    ``reach`` of the head's bone below the head top. Plain tuning takes' faces sit at 0.60-0.63;
    p51's region (1118 voxels, 2-4 times the others') takes in the bare neck, its centroid at 0.79
    and 2.6 cm forward (others 5-6 cm): when the head leans, that centroid stays with the
    neck, and the anchor held the head 15 degrees too upright (f194-230, the head top 11-20 cm
    off; without the anchor 0 of 47 frames over 10 cm)."""
    off = m.skin_offset[0]
    if not np.all(np.isfinite(off)) or m.bone_length[0] <= 0:
        return True
    return bool(off[0] <= reach * m.bone_length[0])


def _plain_velocity(plain: float | None, torso: float | None) -> float | None:
    """The torso's damping in plain clothes: ``plain`` when given, else None (``velocity_torso``
    applies) when ``torso`` is given, else :data:`PLAIN_VELOCITY`."""
    if plain is not None:
        return float(plain)
    return None if torso is not None else PLAIN_VELOCITY


def plain_static(static: TrackerStatic) -> TrackerStatic:
    """The settings of a frame in plain clothes (not loose): ``plain_fit`` overrides the fit
    (an arm held against the torso must not swallow it), ``plain_velocity``, when set, is the
    torso's damping (``velocity_torso``) and ``plain_capped`` scores limb re-seeds capped
    (``limb_capped``)."""
    if static.plain_fit:
        static = replace(static, fit=replace(static.fit, **static.plain_fit))
    if static.plain_velocity is not None:
        static = replace(static, velocity_torso=static.plain_velocity)
    if static.plain_capped:
        static = replace(static, limb_capped=True)
    if static.plain_new > 0:
        static = replace(static, limb_new=static.plain_new)
    return static


def predict_pose(static: TrackerStatic, prev: dict) -> tuple[np.ndarray, np.ndarray]:
    """Damped constant-velocity prediction ``(angles (11, 3), root (3,))`` from the previous
    frame's outputs: each joint turns on by ``static.velocity`` times its last rotation, the
    head, body and waist (and the root's motion) by ``static.velocity_torso`` (default
    ``velocity``)."""
    ang1 = np.asarray(prev["pose/joint_angle"], dtype=np.float64)
    root1 = np.asarray(prev["pose/joint_position"], dtype=np.float64)[0]
    k = np.full((P, 1), static.velocity)
    kt = static.velocity if static.velocity_torso is None else static.velocity_torso
    k[list(_TRUNK)] = kt
    ang0 = kin.matrix_to_rotvec(kin.rotvec_to_matrix(ang1) @ kin.rotvec_to_matrix(k * np.asarray(prev["pose/angle_velocity"])))
    root0 = root1 + kt * np.asarray(prev["pose/root_velocity"])
    return ang0, root0


def fit_checking_hands(m: BodyModel, cpts: np.ndarray, cw: np.ndarray, ang0: np.ndarray, root0: np.ndarray, anchors: np.ndarray,
                       params: ft.FitParams, tol: float, refit: int, trust: float = 0.0, **kw) -> tuple[np.ndarray, np.ndarray, dict, np.ndarray]:
    """Articulated fit whose hand anchors must agree with the hull (:mod:`~dancestream.stages.hand_check`):
    fit without the hands, keep the hands within ``tol`` of where it puts them, and (when any is
    kept) fit again with those: ``refit`` iterations from the fit without them, or (``refit`` 0)
    the whole fit from the prediction. With ``trust`` > 0, hands all within ``trust`` of where the
    prediction ``(ang0, root0)`` puts them are kept without the check (one fit). Returns angles,
    root, info and the kept anchors."""
    if trust > 0:  # hands where the prediction puts them need no check
        W0, o0 = m.frames(ang0, root0)
        off = hc.hand_offsets(m, W0, o0, anchors)
        if np.all(off[np.isfinite(off)] <= trust):
            return (*ft.fit_articulated(m, cpts, cw, ang0, root0, anchors, params, **kw), anchors)
    ang, root, info = ft.fit_articulated(m, cpts, cw, ang0, root0, hc.without_hands(anchors), params, **kw)
    W, o = m.frames(ang, root)
    kept, _ = hc.check_hands(m, W, o, anchors, tol)
    if hc.hands_seen(kept):
        if refit > 0:
            ang, root, info = ft.fit_articulated(m, cpts, cw, ang, root, kept, replace(params, n_iter=refit), **kw)
        else:
            ang, root, info = ft.fit_articulated(m, cpts, cw, ang0, root0, kept, params, **kw)
    return ang, root, info, kept


def velocities(ang1: np.ndarray, root1: np.ndarray, ang: np.ndarray, root: np.ndarray) -> dict[str, np.ndarray]:
    """Joint rotations (in each joint's frame) and root motion from frame t-1 to t."""
    R1, R = kin.rotvec_to_matrix(ang1), kin.rotvec_to_matrix(ang)
    return {
        "pose/angle_velocity": kin.matrix_to_rotvec(np.einsum("pji,pjk->pik", R1, R)),
        "pose/root_velocity": np.asarray(root, dtype=np.float64) - np.asarray(root1, dtype=np.float64),
    }


def coarse_with_inverse(idx: np.ndarray, pts: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block-averaged points, their voxel counts, and the block of every voxel."""
    key = idx // factor
    span = key.max(axis=0) + 1
    if int(np.prod(span)) <= max(1 << 22, 4 * len(idx)):
        # blocks numbered in C order through a dense occupancy of the block grid (what
        # np.unique's sort of the block keys gives, without the sort)
        flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
        occ = np.zeros(int(np.prod(span)), dtype=bool)
        occ[flat] = True
        inv = (np.cumsum(occ) - 1)[flat]
    else:
        flat = (key[:, 0] * 4096 + key[:, 1]) * 4096 + key[:, 2]
        _, inv = np.unique(flat, return_inverse=True)
    cnt = np.bincount(inv).astype(np.float64)
    c = np.stack([np.bincount(inv, weights=pts[:, k]) for k in range(3)], axis=1) / cnt[:, None]
    return c, cnt, inv


def bench_fold(n_frames: int = 6, recover: bool = True, dilate: int = 3, voxel: float = 0.01, seed: int = 0) -> dict[str, float]:
    """Time the fold on a capsule body (no take needed): init, then ``n_frames - 1`` steps.

    The hull is the body dilated by ``dilate`` voxels (3 at 1 cm gives ~1.3e5 voxels, a loose
    8-camera hull). Returns milliseconds per step (CPU time of this process and wall clock),
    the init time and the mean number of hull voxels.
    """
    import time

    from dancestream.grid import Grid
    from dancestream.model import phantom

    grid = Grid(voxel=voxel)
    mot = phantom.phantom_motion(n_frames, seed=seed)
    frames = []
    for f in range(n_frames):
        fr = phantom.phantom_frame(grid, mot[f], dilate=dilate)
        fr.pop("truth")
        frames.append(fr)
    ctx = Context(cameras=[], grid=grid, background=np.zeros((1, 2, 2, 3), np.uint8), n_frames=n_frames, fps=30.0,
                  joints_t0={k: mot[0][i] for i, k in enumerate(JOINTS)})
    st = EllipsoidTracker(recover=recover)
    static = st.setup(ctx)
    t0 = time.perf_counter()
    model, prev = st.init(static, frames[0])
    t_init = time.perf_counter() - t0
    cpu, wall = [], []
    for fr in frames[1:]:
        c, w = time.process_time(), time.perf_counter()
        prev = st.step(static, model, prev, fr)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return {
        "step_ms_cpu": 1000 * float(np.mean(cpu)),
        "step_ms_wall": 1000 * float(np.mean(wall)),
        "init_s": t_init,
        "voxels": float(np.mean([f["hull/occupancy"].sum() for f in frames])),
    }
