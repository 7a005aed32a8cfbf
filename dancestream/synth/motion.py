"""The dance: a T-pose at t = 0, then a seeded, time-based choreography.

Every channel (root yaw, torso twist and bends, head, both arms, knee bend, the travel path) is a
Catmull-Rom curve through seeded keys; the feet step alternately along the travel path (planted
between steps, pivoting with the body), the legs follow by two-bone inverse kinematics and the
pelvis height keeps the standing foot on the floor. A 360-degree spin (arms pulled in) comes
every 7-9 s, the first one 2.3-3 s in. Key streams have their own generators, so frame ``t`` of a
take does not depend on the number of frames.

World frame: metres, z up. Person frame at yaw 0: x = the dancer's right, y = forward.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from scipy import ndimage

from dancestream.model.skeleton import JOINTS
from dancestream.synth.body import Proportions

_J = {n: i for i, n in enumerate(JOINTS)}
_S = np.diag([-1.0, 1.0, 1.0])  # left/right mirror
#: local frame of a downward bone: x = down, y = forward, z = x cross y = right
_DOWN = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _mirror(A: np.ndarray) -> np.ndarray:
    """A right-arm frame (relative to the torso) turned into the matching left-arm frame."""
    return _S @ A @ _S @ rz(math.pi)


@dataclass
class Pose:
    """One frame of the body.

    Attributes
    ----------
    joints : (16, 3) ndarray
        World positions in ``skeleton.JOINTS`` order.
    frames : dict
        Part name -> (3, 3) rotation whose columns are the part's local axes (x along the bone,
        from its first joint); the origin is the bone's first joint.
    hands, feet : dict
        ``"r"``/``"l"`` -> (3, 3) rotations: hands like forearms (x along the hand, z out of the
        back of the hand); feet with columns (forward, lateral, up).
    """

    joints: np.ndarray
    frames: dict[str, np.ndarray]
    hands: dict[str, np.ndarray]
    feet: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.joints[_J[name]]

    def shifted(self, v: np.ndarray) -> "Pose":
        return replace(self, joints=self.joints + np.asarray(v, float))


# --------------------------------------------------------------------------- key curves


class Curve:
    """Uniform Catmull-Rom curve through ``keys`` (first axis) spaced ``dt`` seconds from t = 0."""

    def __init__(self, keys: np.ndarray, dt: float):
        self.keys = np.asarray(keys, float)
        self.dt = dt

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        k = self.keys
        n = len(k)
        x = np.clip(t / self.dt, 0, n - 1 - 1e-9)
        i = np.floor(x).astype(int)
        u = (x - i).reshape(-1, *([1] * (k.ndim - 1)))
        p0, p1 = k[np.maximum(i - 1, 0)], k[i]
        p2, p3 = k[np.minimum(i + 1, n - 1)], k[np.minimum(i + 2, n - 1)]
        return 0.5 * (2 * p1 + (p2 - p0) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2 + (3 * p1 - p0 - 3 * p2 + p3) * u**3)


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 7919, stream]))


@dataclass
class Choreography:
    """Seeded curves of the dance (angles in radians, lengths in metres at the dancer's size)."""

    yaw0: float
    yaw: Curve
    twist: Curve
    bend: Curve
    side: Curve
    head: Curve  # (turn, nod, tilt)
    arms: Curve  # (R az, el, flex, roll, wrist, L az, el, flex, roll, wrist)
    plie: Curve
    path: Curve  # (x, y) of the travel path
    spins: np.ndarray  # (n, 3): start, duration, direction
    step_period: float
    step_start: float


def choreography(seed: int, duration: float, scale: float = 1.0) -> Choreography:
    """The seeded choreography covering at least ``duration`` seconds."""
    D = math.radians

    def nk(dt):
        return int(math.ceil(duration / dt)) + 4

    r = _rng(seed, 0)
    yaw0 = float(r.uniform(0, 2 * math.pi))
    sgn = 1.0 if r.uniform() < 0.5 else -1.0
    n = nk(3.0)
    yaw = Curve([0.0] + [D(r.uniform(55, 90)) * sgn * (-1) ** k for k in range(n - 1)], 3.0)
    def uni(stream, lo, hi, dt, k0=0.0):
        # keys drawn one by one from their own stream: a longer take only appends keys
        g = _rng(seed, stream)
        return Curve(np.r_[k0, [g.uniform(lo, hi) for _ in range(nk(dt) - 1)]], dt)

    twist = uni(10, -D(30), D(30), 1.5)
    bend = uni(11, -D(5), D(20), 1.7)
    side = uni(12, -D(10), D(10), 1.9)
    hturn, hnod, htilt = uni(13, -D(35), D(35), 1.1), uni(14, -D(10), D(15), 1.1), uni(15, -D(8), D(8), 1.1)
    head = Curve(np.column_stack([hturn.keys, hnod.keys, htilt.keys]), 1.1)
    r = _rng(seed, 2)
    arm_dt = float(r.uniform(1.45, 1.7))
    keys = [np.zeros(10)]
    for k in range(1, nk(arm_dt)):
        def open_arm():
            return [D(r.uniform(-15, 45)), D(r.uniform(-55, 30)), D(r.uniform(5, 80)), D(r.uniform(-60, 60)), D(r.uniform(-25, 25))]

        def cross_arm(el):
            return [D(r.uniform(95, 118)), D(el), D(r.uniform(10, 50)), D(r.uniform(-30, 30)), D(r.uniform(-25, 25))]

        if k % 2 == 1:
            mode = int(r.integers(3))  # 0 right crosses, 1 left crosses, 2 both (one above the other)
            if mode == 2:
                lo, hi = r.uniform(-32, -15), r.uniform(0, 15)
                upper_right = r.uniform() < 0.5
                right, left = cross_arm(hi if upper_right else lo), cross_arm(lo if upper_right else hi)
            elif mode == 0:
                right, left = cross_arm(r.uniform(-25, 10)), open_arm()
            else:
                right, left = open_arm(), cross_arm(r.uniform(-25, 10))
        else:
            right, left = open_arm(), open_arm()
        keys.append(np.array(right + left))
    arms = Curve(np.array(keys), arm_dt)
    plie = uni(3, 0.0, 0.13 * scale, 1.0)
    r = _rng(seed, 4)
    p = r.uniform(-0.15, 0.15, 2)
    pts = [p.copy()]
    for _ in range(nk(1.2) - 1):
        a, L = r.uniform(0, 2 * math.pi), r.uniform(0.12, 0.32)
        p = p + L * np.array([math.cos(a), math.sin(a)])
        p = np.where(p > 0.45, 0.9 - p, np.where(p < -0.45, -0.9 - p, p))
        pts.append(p.copy())
    path = Curve(np.array(pts), 1.2)
    r = _rng(seed, 5)
    step_period = float(r.uniform(0.42, 0.55))
    spins, t = [], float(r.uniform(2.3, 3.0))
    while t < duration + 1:
        spins.append((t, float(r.uniform(1.8, 2.2)), 1.0 if r.uniform() < 0.5 else -1.0))
        t += float(r.uniform(7, 9))
    return Choreography(yaw0, yaw, twist, bend, side, head, arms, plie, path, np.array(spins).reshape(-1, 3), step_period, 0.25)


def _spin(ch: Choreography, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Accumulated spin angle and the arms' pull-in weight at times ``t``."""
    ang = np.zeros_like(t)
    w = np.zeros_like(t)
    for t0, d, sgn in ch.spins:
        ang += 2 * math.pi * sgn * _smooth((t - t0) / d)
        w = np.maximum(w, _smooth((t - t0 + 1.0) / 1.0) * (1 - _smooth((t - t0 - d) / 1.0)))
    return ang, w


def _feet_tracks(ch: Choreography, t: np.ndarray, scale: float):
    """Centre tracks (N, 2, 2) of the right and left foot and their lift heights (N, 2)."""
    T, sd = ch.step_period, 0.85 * ch.step_period
    tracks = np.zeros((len(t), 2, 2))
    lift = np.zeros((len(t), 2))
    for f in range(2):
        start = ch.step_start + f * T
        k = np.floor((t - start) / (2 * T)).astype(int)
        u = (t - start - k * 2 * T) / sd
        # target after window k: the path a half step ahead of the window's end
        def target(kk):
            tt = start + kk * 2 * T + sd + T
            return np.where((kk >= 0)[:, None], ch.path(np.maximum(tt, 0.0)), ch.path(np.zeros_like(tt)))

        prev, cur = target(k - 1), target(k)
        s = _smooth(u)[:, None]
        swing = (k >= 0) & (u < 1)
        tracks[:, f] = np.where(swing[:, None], prev * (1 - s) + cur * s, np.where((k >= 0)[:, None], cur, ch.path(np.zeros_like(t))))
        step = np.linalg.norm(cur - prev, axis=1)
        h = np.minimum(0.03 * scale + 0.4 * step, 0.1 * scale)
        lift[:, f] = np.where(swing, h * np.sin(np.pi * np.clip(u, 0, 1)) ** 2, 0.0)
    return tracks, lift


def _two_bone(hip, target, l1, l2, hint):
    """Knee position by two-bone IK (knee towards ``hint``); the reachable ankle position."""
    d = target - hip
    L = np.linalg.norm(d)
    L = min(max(L, abs(l1 - l2) + 1e-3), (l1 + l2) * 0.9999)
    u = d / np.linalg.norm(d)
    ankle = hip + u * L
    v = hint - (hint @ u) * u
    v /= np.linalg.norm(v)
    ca = (l1 * l1 + L * L - l2 * l2) / (2 * l1 * L)
    a = math.acos(max(-1.0, min(1.0, ca)))
    knee = hip + l1 * (math.cos(a) * u + math.sin(a) * v)
    return knee, ankle


def _frame_along(x: np.ndarray, hint: np.ndarray) -> np.ndarray:
    x = x / np.linalg.norm(x)
    y = hint - (hint @ x) * x
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def dance(frames: int, fps: float, seed: int, props: Proportions) -> list[Pose]:
    """Poses of ``frames`` frames at ``fps`` (frame 0 is the T-pose), before volume clamping."""
    t = np.arange(frames) / fps
    sc = props.scale
    ch = choreography(seed, float(t[-1]) if len(t) else 0.0, sc)
    spin, pull = _spin(ch, t)
    yaw = ch.yaw0 + ch.yaw(t) + spin
    twist, bend, side = ch.twist(t), ch.bend(t), ch.side(t)
    head = ch.head(t)
    arms = ch.arms(t)
    tuck = np.radians([88, -45, 115, 0, 0])
    arms = arms * (1 - pull[:, None]) + np.tile(tuck, 2)[None, :] * pull[:, None]
    plie = ch.plie(t)
    tracks, lift = _feet_tracks(ch, t, sc)
    P = props
    poses = []
    for i in range(frames):
        Rw = rz(yaw[i])
        fwd = Rw[:, 1]
        ankles = []
        foot_R = {}
        for f, (side_sign, key) in enumerate(((1.0, "r"), (-1.0, "l"))):
            out = math.radians(8.0) * side_sign  # toes turned out
            Rf = rz(yaw[i] - out)
            foot_R[key] = np.column_stack([Rf[:, 1], Rf[:, 0] * side_sign, Rf[:, 2]])
            a = np.r_[tracks[i, f], 0.0] + Rw @ np.array([side_sign * P.foot_dx, 0.0, 0.0])
            a[2] = P.ankle_h + lift[i, f]
            ankles.append(a)
        ankles = np.array(ankles)
        # pelvis over the feet, lowered by the knee bend but within reach of both ankles
        mid = ankles[:, :2].mean(axis=0)
        hip_off = np.array([Rw @ np.array([s * P.hip_dx, 0.0, P.hip_dz]) for s in (1.0, -1.0)])
        z = P.pelvis_h - plie[i]
        for f in range(2):
            hor = np.linalg.norm(mid + hip_off[f, :2] - ankles[f, :2])
            reach = 0.997 * (P.thigh + P.shin)
            z = min(z, ankles[f, 2] + math.sqrt(max(reach * reach - hor * hor, 0.0)) - P.hip_dz)
        pelvis = np.r_[mid, z]
        Rb = Rw @ rz(twist[i]) @ rx(-bend[i]) @ ry(side[i])
        Rh = Rb @ rz(head[i, 0]) @ rx(-head[i, 1]) @ ry(head[i, 2])
        spine = pelvis + Rw @ np.array([0.0, -0.01 * sc, P.waist_len])
        neck = spine + Rb @ np.array([0.0, 0.0, P.body_len])
        top = neck + Rh @ np.array([0.0, 0.01 * sc, P.head_len])
        J = {"pelvis": pelvis, "spine": spine, "neck": neck, "head_top": top}
        frames_ = {"Head": Rh @ _DOWN, "Body": Rb @ _DOWN, "Waist": Rw @ _DOWN}
        hands = {}
        for k, (side_sign, s) in enumerate(((1.0, "r"), (-1.0, "l"))):
            az, el, flex, roll, wrist = arms[i, 5 * k : 5 * k + 5]
            A_ua = rz(az) @ ry(-el) @ rx(roll)
            A_fa = A_ua @ rz(flex)
            A_h = A_fa @ rz(wrist)
            if side_sign < 0:
                A_ua, A_fa, A_h = _mirror(A_ua), _mirror(A_fa), _mirror(A_h)
            sh = neck + Rb @ np.array([side_sign * P.shoulder_dx, 0.0, P.shoulder_dz])
            el_ = sh + Rb @ A_ua[:, 0] * P.upper_arm
            wr = el_ + Rb @ A_fa[:, 0] * P.forearm
            S = "R" if s == "r" else "L"
            J[f"{s}_shoulder"], J[f"{s}_elbow"], J[f"{s}_wrist"] = sh, el_, wr
            frames_[f"{S}-UpperArm"], frames_[f"{S}-ForeArm"] = Rb @ A_ua, Rb @ A_fa
            hands[s] = Rb @ A_h
        for f, (side_sign, s) in enumerate(((1.0, "r"), (-1.0, "l"))):
            hip = pelvis + hip_off[f]
            hint = fwd + 0.15 * side_sign * Rw[:, 0]
            knee, ank = _two_bone(hip, ankles[f], P.thigh, P.shin, hint)
            S = "R" if s == "r" else "L"
            J[f"{s}_hip"], J[f"{s}_knee"], J[f"{s}_ankle"] = hip, knee, ank
            frames_[f"{S}-Thigh"] = _frame_along(knee - hip, hint)
            frames_[f"{S}-Shin"] = _frame_along(ank - knee, hint)
        poses.append(Pose(np.array([J[n] for n in JOINTS]), frames_, hands, foot_R))
    return poses


def keep_inside(poses: list[Pose], support: Callable[[Pose, np.ndarray], np.ndarray], radius: float, fps: float, n_dirs: int = 24) -> list[Pose]:
    """Shift poses horizontally, smoothly over time, so the body stays within ``radius`` of the z axis.

    ``support(pose, dirs)`` gives the body's horizontal support function (its extent along each
    unit direction ``dirs`` (K, 2)). The needed shift of every frame is widened by a running
    maximum (+-0.5 s) and smoothed (Gaussian, 0.2 s), so the correction never jerks.
    """
    if not poses:
        return poses
    a = np.linspace(0, 2 * math.pi, n_dirs, endpoint=False)
    E = np.column_stack([np.cos(a), np.sin(a)])
    need = np.zeros((len(poses), 2))
    for i, p in enumerate(poses):
        h = support(p, E)
        s = np.zeros(2)
        for _ in range(50):
            viol = h + E @ s - radius
            k = int(np.argmax(viol))
            if viol[k] <= 1e-4:
                break
            s -= viol[k] * E[k]
        need[i] = s
    win = max(1, int(round(fps * 1.0)) | 1)
    sig = 0.2 * fps
    shift = np.zeros_like(need)
    for k in range(2):
        pos = ndimage.maximum_filter1d(np.maximum(need[:, k], 0), win, mode="nearest")
        neg = ndimage.maximum_filter1d(np.maximum(-need[:, k], 0), win, mode="nearest")
        shift[:, k] = ndimage.gaussian_filter1d(pos, sig, mode="nearest") - ndimage.gaussian_filter1d(neg, sig, mode="nearest")
    return [p.shifted(np.r_[s, 0.0]) for p, s in zip(poses, shift)]
