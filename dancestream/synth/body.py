"""The dancer's geometry: seeded proportions and the solids of the 11 parts and the garments.

Each part is a union of capsules and ellipsoids laid on its bone (DESIGN section 3): a head
ellipsoid with the neck, torso ``Body`` (neck..spine, with the shoulders) and ``Waist``
(spine..pelvis, with the hips) as flattened ellipsoids wider than deep, limbs as capsules with
a muscle ellipsoid, hands on the forearms and feet on the shins. Garments (``kimono=True``) are
wide sleeves hanging from the arms with gravity, a loose jacket, an obi, and a robe: an elliptic
frustum from the waist to the shins whose axis and width follow the legs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from dancestream.model.skeleton import BONES, JOINTS
from dancestream.synth.materials import Look
from dancestream.synth.primitives import Capsule, Ellipsoid, Frustum, Solid

_J = {n: i for i, n in enumerate(JOINTS)}


@dataclass(frozen=True)
class Proportions:
    """Lengths and girths in metres (defaults: a 1.71 m adult at ``scale`` 1)."""

    scale: float = 1.0
    hip_dx: float = 0.09
    hip_dz: float = -0.05
    waist_len: float = 0.20
    body_len: float = 0.32
    head_len: float = 0.24
    shoulder_dx: float = 0.18
    shoulder_dz: float = -0.04
    upper_arm: float = 0.29
    forearm: float = 0.25
    hand: float = 0.18
    thigh: float = 0.41
    shin: float = 0.41
    ankle_h: float = 0.08
    foot_dx: float = 0.09
    chest_w: float = 0.165
    chest_d: float = 0.115
    waist_w: float = 0.155
    waist_d: float = 0.105
    head_w: float = 0.078
    head_d: float = 0.10
    neck_r: float = 0.05
    upper_arm_r: float = 0.043
    forearm_r: float = 0.035
    thigh_r: float = 0.062
    shin_r: float = 0.045
    foot_len: float = 0.25
    foot_w: float = 0.045

    @property
    def pelvis_h(self) -> float:
        """Standing pelvis height (legs straight)."""
        return self.ankle_h + self.shin + self.thigh - self.hip_dz

    @property
    def height(self) -> float:
        return self.pelvis_h + self.waist_len + self.body_len + self.head_len


_GROUPS = {
    "torso": ("waist_len", "body_len"),
    "arms": ("upper_arm", "forearm", "hand"),
    "legs": ("thigh", "shin"),
    "shoulders": ("shoulder_dx",),
    "hips": ("hip_dx", "foot_dx"),
    "girth": ("chest_w", "chest_d", "waist_w", "waist_d", "neck_r", "upper_arm_r", "forearm_r", "thigh_r", "shin_r"),
    "head": ("head_len", "head_w", "head_d"),
    "feet": ("foot_len", "foot_w"),
}


def proportions(rng: np.random.Generator, size: float = 1.0) -> Proportions:
    """Seeded proportions: each group of measures varies by up to +-5 %, the whole by ``size``."""
    base = Proportions()
    vals = {f.name: getattr(base, f.name) for f in fields(base) if f.name != "scale"}
    for names in _GROUPS.values():
        k = rng.uniform(0.95, 1.05)
        for n in names:
            vals[n] *= k
    s = size * rng.uniform(0.98, 1.02)
    return replace(base, scale=s, **{n: v * s for n, v in vals.items()})


@dataclass
class Figure:
    """The solids of one frame: ``body`` (parts) and ``garments``; ``segments`` per part for labelling."""

    body: list[Solid]
    garments: list[Solid]
    segments: dict[str, list[tuple[np.ndarray, np.ndarray]]]

    @property
    def solids(self) -> list[Solid]:
        return self.body + self.garments

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        boxes = [s.aabb() for s in self.solids]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)


def _ell(axes, semi) -> np.ndarray:
    """``M`` of an ellipsoid with orthonormal ``axes`` (columns) and semi-axes ``semi``."""
    return np.asarray(axes) * np.asarray(semi)[None, :]


def _perp(u: np.ndarray) -> np.ndarray:
    a = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    v = np.cross(u, a)
    return v / np.linalg.norm(v)


def build_figure(pose, P: Proportions, look: Look, kimono: bool = False) -> Figure:
    """Solids of ``pose`` (a :class:`dancestream.synth.motion.Pose`)."""
    J = pose.joints
    j = lambda n: J[_J[n]]  # noqa: E731
    F = pose.frames
    body: list[Solid] = []
    segs: dict[str, list] = {p: [(j(a), j(b))] for p, (a, b) in BONES.items()}

    def add(solid: Solid, part: str) -> None:
        solid.part = part
        a, _ = BONES[part]
        solid.origin, solid.R = j(a), F[part]
        body.append(solid)

    # head and neck
    Rh = F["Head"]
    hc = j("head_top") + Rh @ np.array([0.47 * P.head_len, 0.1 * P.head_d, 0.0])
    add(Ellipsoid(c=hc, M=_ell(Rh, [0.48 * P.head_len, P.head_d, P.head_w]), material=look.head), "Head")
    add(Capsule(a=j("head_top") + Rh @ np.array([0.72 * P.head_len, -0.15 * P.head_d, 0]), b=j("neck") + Rh @ np.array([0.05 * P.head_len, -0.05 * P.head_d, 0]), r=P.neck_r, material=look.skin), "Head")
    # torso
    Rb = F["Body"]
    bc = j("neck") + Rb @ np.array([0.53 * P.body_len, 0.0, 0.0])
    add(Ellipsoid(c=bc, M=_ell(Rb, [0.66 * P.body_len, P.chest_d, P.chest_w]), material=look.top), "Body")
    sh = Rb @ np.array([0.16 * P.body_len, -0.1 * P.chest_d, 0.0])
    add(Capsule(a=j("neck") + sh - Rb[:, 2] * 0.85 * P.shoulder_dx, b=j("neck") + sh + Rb[:, 2] * 0.85 * P.shoulder_dx, r=0.36 * P.body_len * 0.52, material=look.top), "Body")
    Rw = F["Waist"]
    wc = j("spine") + Rw @ np.array([0.6 * P.waist_len, -0.05 * P.waist_d, 0.0])
    add(Ellipsoid(c=wc, M=_ell(Rw, [0.85 * P.waist_len, P.waist_d, P.waist_w]), material=look.bottom), "Waist")
    # arms
    for s, S in (("r", "R"), ("l", "L")):
        sh_, el, wr = j(f"{s}_shoulder"), j(f"{s}_elbow"), j(f"{s}_wrist")
        Ru, Rf, Rhd = F[f"{S}-UpperArm"], F[f"{S}-ForeArm"], pose.hands[s]
        add(Capsule(a=sh_, b=el, r=P.upper_arm_r, material=look.top), f"{S}-UpperArm")
        mc = sh_ + 0.42 * (el - sh_)
        add(Ellipsoid(c=mc, M=_ell(Ru, [0.45 * P.upper_arm, 1.2 * P.upper_arm_r, 1.2 * P.upper_arm_r]), material=look.top), f"{S}-UpperArm")
        add(Capsule(a=el, b=wr, r=P.forearm_r, material=look.top), f"{S}-ForeArm")
        fc = el + 0.3 * (wr - el)
        add(Ellipsoid(c=fc, M=_ell(Rf, [0.4 * P.forearm, 1.22 * P.forearm_r, 1.22 * P.forearm_r]), material=look.top), f"{S}-ForeArm")
        hcen = wr + Rhd[:, 0] * 0.46 * P.hand
        add(Ellipsoid(c=hcen, M=_ell(Rhd, [0.54 * P.hand, 1.3 * P.forearm_r, 0.6 * P.forearm_r]), material=look.skin), f"{S}-ForeArm")
        segs[f"{S}-ForeArm"] = [(el, wr + Rhd[:, 0] * P.hand)]
    # legs
    for s, S in (("r", "R"), ("l", "L")):
        hip, kn, an = j(f"{s}_hip"), j(f"{s}_knee"), j(f"{s}_ankle")
        Rt, Rs, Rft = F[f"{S}-Thigh"], F[f"{S}-Shin"], pose.feet[s]
        add(Capsule(a=hip, b=kn, r=P.thigh_r, material=look.bottom), f"{S}-Thigh")
        tc = hip + 0.36 * (kn - hip)
        add(Ellipsoid(c=tc, M=_ell(Rt, [0.52 * P.thigh, 1.3 * P.thigh_r, 1.3 * P.thigh_r]), material=look.bottom), f"{S}-Thigh")
        add(Capsule(a=kn, b=an, r=P.shin_r, material=look.bottom), f"{S}-Shin")
        cc = kn + 0.32 * (an - kn)
        add(Ellipsoid(c=cc, M=_ell(Rs, [0.36 * P.shin, 1.25 * P.shin_r, 1.25 * P.shin_r]), material=look.bottom), f"{S}-Shin")
        foot_c = an + Rft @ np.array([0.24 * P.foot_len, 0.0, -0.5 * P.ankle_h])
        foot = Ellipsoid(c=foot_c, M=_ell(Rft, [0.5 * P.foot_len, P.foot_w, 0.5 * P.ankle_h]), material=look.shoes)
        add(foot, f"{S}-Shin")
        foot.origin, foot.R = an, Rft
        toe = foot_c + Rft[:, 0] * 0.5 * P.foot_len
        segs[f"{S}-Shin"] = [(kn, an), (an, toe)]
    garments = _kimono(pose, P, look) if kimono else []
    return Figure(body, garments, segs)


def _kimono(pose, P: Proportions, look: Look) -> list[Solid]:
    """Loose garments: jacket, sleeves hanging with gravity, obi and a robe following the legs."""
    J = pose.joints
    j = lambda n: J[_J[n]]  # noqa: E731
    F = pose.frames
    out: list[Solid] = []
    sc = P.scale

    def g(solid: Solid, origin, R) -> None:
        solid.origin, solid.R = origin, R
        out.append(solid)

    Rb, Rw = F["Body"], F["Waist"]
    bc = j("neck") + Rb @ np.array([0.55 * P.body_len, 0.0, 0.0])
    g(Ellipsoid(c=bc, M=_ell(Rb, [0.66 * P.body_len + 0.01 * sc, P.chest_d + 0.03 * sc, P.chest_w + 0.03 * sc]), material=look.jacket), j("neck"), Rb)
    sh = Rb @ np.array([0.16 * P.body_len, -0.1 * P.chest_d, 0.0])
    g(Capsule(a=j("neck") + sh - Rb[:, 2] * 0.9 * P.shoulder_dx, b=j("neck") + sh + Rb[:, 2] * 0.9 * P.shoulder_dx, r=0.36 * P.body_len * 0.52 + 0.025 * sc, material=look.jacket), j("neck"), Rb)
    # sleeves: a loose tube on the upper arm and a bag hanging from the forearm
    down = np.array([0.0, 0.0, -1.0])
    for s, S in (("r", "R"), ("l", "L")):
        sh_, el, wr = j(f"{s}_shoulder"), j(f"{s}_elbow"), j(f"{s}_wrist")
        g(Capsule(a=sh_, b=el, r=P.upper_arm_r + 0.035 * sc, material=look.sleeve), sh_, F[f"{S}-UpperArm"])
        fdir = (wr - el) / np.linalg.norm(wr - el)
        g(Capsule(a=el, b=wr - 0.02 * sc * fdir, r=P.forearm_r + 0.03 * sc, material=look.sleeve), el, F[f"{S}-ForeArm"])
        pa, pb = el + 0.35 * (sh_ - el), wr - 0.03 * sc * fdir
        u = (pb - pa) / np.linalg.norm(pb - pa)
        gp = down - (down @ u) * u
        ng = np.linalg.norm(gp)
        v = gp / ng if ng > 1e-3 else _perp(u)
        depth = (0.06 + 0.30 * ng) * sc
        w = np.cross(u, v)
        semi_v = depth / 2 + 0.05 * sc
        cen = 0.5 * (pa + pb) + v * (semi_v - 0.07 * sc)
        M = np.column_stack([u * (0.5 * np.linalg.norm(pb - pa) + 0.04 * sc), v * semi_v, w * 0.055 * sc])
        g(Ellipsoid(c=cen, M=M, material=look.sleeve), el, F[f"{S}-ForeArm"])
    # obi and robe, horizontal cross-sections aligned with the pelvis
    lat = Rw[:, 2].copy()
    lat[2] = 0
    lat /= np.linalg.norm(lat)
    fwd = np.cross(np.array([0.0, 0.0, 1.0]), lat)
    top = j("spine") + Rw @ np.array([0.05 * P.waist_len, -0.05 * P.waist_d, 0.0])
    a0, b0 = P.waist_w + 0.03 * sc, P.waist_d + 0.035 * sc
    obi_h = 0.16 * sc
    g(Frustum(c=top, M=np.column_stack([lat * a0, fwd * b0, np.array([0, 0, -obi_h])]), s=0.02, material=look.obi), j("spine"), Rw)
    rtop = top + np.array([0.0, 0.0, -0.6 * obi_h])
    hem_z = max(0.28 * sc, 0.0)
    pts = []
    for s in ("r", "l"):
        kn, an = j(f"{s}_knee"), j(f"{s}_ankle")
        if kn[2] <= hem_z:
            pts.append(kn)
        else:
            f = (kn[2] - hem_z) / max(kn[2] - an[2], 1e-6)
            pts.append(kn + min(f, 1.0) * (an - kn))
    pts = np.array(pts)
    bot = np.r_[pts[:, :2].mean(axis=0), min(hem_z, rtop[2] - 0.2 * sc)]
    # flare so that the shins at the hem, and the knees and thighs above it, stay inside
    # (up to a limit: in deep knee bends and high steps the knees push through the front)
    axis = bot - rtop
    flare = 0.3
    for s in ("r", "l"):
        hip, kn = j(f"{s}_hip"), j(f"{s}_knee")
        for p, r in [(pts[0 if s == "r" else 1], P.shin_r)] + [(hip + f * (kn - hip), P.thigh_r) for f in (0.5, 0.75, 1.0)]:
            z = (rtop[2] - p[2]) / (rtop[2] - bot[2])
            if z < 0.25:
                continue
            d = p[:2] - (rtop[:2] + min(z, 1.0) * axis[:2])
            rho = math.hypot((d @ lat[:2]) / a0, (d @ fwd[:2]) / b0) + (r + 0.03 * sc) / min(a0, b0)
            flare = max(flare, (rho - 1.0) / min(z, 1.0))
    flare = float(min(flare, 1.3))
    M = np.column_stack([lat * a0, fwd * b0, axis])
    g(Frustum(c=rtop, M=M, s=flare, material=look.robe), j("spine"), Rw)
    return out


def support(pose, P: Proportions, look: Look, kimono: bool, dirs: np.ndarray) -> np.ndarray:
    """Horizontal support function of everything in ``pose`` along unit directions ``dirs`` (K, 2)."""
    fig = build_figure(pose, P, look, kimono)
    return np.max([s.support(dirs) for s in fig.solids], axis=0)
