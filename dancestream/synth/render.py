"""Image formation: exact ray casting of the figure in the room, shading, shadow, exposure, noise.

Per camera, the rays of every pixel (2x2 sub-pixel samples for the colour, plus the pixel
centre for the true mask) are computed once through the lens model (``Camera.rays``), and so is
the empty room's radiance. Per frame only the rays inside each solid's projected bounding box
are intersected with it (nearest hit wins); hit points are shaded (Lambertian, two lights and
ambient, plus a little green spill from the room) with the part's patterned albedo; floor
pixels near the feet get a soft shadow that scales RGB. A camera's image is the sub-pixel mean times its exposure gain and white balance
and the global lighting drift, plus Gaussian sensor noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dancestream.synth.body import Figure
from dancestream.synth.scene import Lighting, Room
from dancestream.take.calibration import Camera

#: sub-pixel sample offsets (x, y) in pixels; the 5th ray is the pixel centre
SUBPIXELS = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25], [0.0, 0.0]])


@dataclass
class View:
    """Everything per camera that does not change over time."""

    cam: Camera
    origin: np.ndarray  # (3,)
    dirs: np.ndarray  # (H, W, 5, 3) float32 unit ray directions
    room: np.ndarray  # (H, W, 4, 3) float32 radiance of the empty room per sub-pixel
    room_mean: np.ndarray  # (H, W, 3) float32 its pixel means
    floor_xy: np.ndarray  # (H, W, 4, 2) float32 floor point of each sub-pixel ray
    on_floor: np.ndarray  # (H, W, 4) bool
    gain: np.ndarray  # (3,) exposure x white balance (levels per unit radiance)
    sigma: float  # sensor noise (levels)


def make_view(cam: Camera, room: Room, light: Lighting, rng: np.random.Generator) -> View:
    """Precompute the rays and the empty room for ``cam``; draw its exposure and noise level."""
    H, W = cam.height, cam.width
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([xx[..., None] + SUBPIXELS[:, 0], yy[..., None] + SUBPIXELS[:, 1]], axis=-1)  # (H, W, 5, 2)
    d = cam.rays(pix.reshape(-1, 2))
    o = cam.centre
    dsub = d.reshape(H, W, 5, 3)[:, :, :4].reshape(-1, 3)
    t, k = room.hit(o, dsub)
    p = o + t[:, None] * dsub
    rad = room.albedo_at(p, k) * light.shade(room.normal(k))[:, None]
    gain = 255.0 * rng.uniform(0.85, 1.15) * (1.0 + rng.uniform(-0.02, 0.02, 3))
    return View(
        cam,
        o,
        d.reshape(H, W, 5, 3).astype(np.float32),
        rad.reshape(H, W, 4, 3).astype(np.float32),
        rad.reshape(H, W, 4, 3).mean(axis=2).astype(np.float32),
        p[:, :2].reshape(H, W, 4, 2).astype(np.float32),
        (k == 4).reshape(H, W, 4),
        gain,
        float(rng.uniform(2.0, 3.0)),
    )


@dataclass
class Shadow:
    """A soft floor shadow: Gaussian blobs ``(x, y, sigma, strength)`` multiplied together."""

    blobs: np.ndarray  # (B, 4)

    def factor(self, xy: np.ndarray) -> np.ndarray:
        f = np.ones(len(xy), np.float32)
        for x, y, s, a in self.blobs:
            d2 = (xy[:, 0] - x) ** 2 + (xy[:, 1] - y) ** 2
            f *= 1.0 - a * np.exp(-d2 / (2 * s * s))
        return f

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        b = self.blobs
        return b[:, :2].min(axis=0) - 3 * b[:, 2].max(), b[:, :2].max(axis=0) + 3 * b[:, 2].max()


def make_shadow(points: np.ndarray, light_dir: np.ndarray, scale: float = 1.0) -> Shadow:
    """Shadow of body points ``(N, 3)`` cast along the key light: softer and weaker with height."""
    L = light_dir / np.linalg.norm(light_dir)
    h = np.maximum(points[:, 2], 0.0)
    xy = points[:, :2] - (h / L[2])[:, None] * L[:2]
    sigma = (0.05 + 0.12 * h) * scale
    amp = 0.5 * np.exp(-h / 0.35)
    return Shadow(np.column_stack([xy, sigma, amp]))


def _pixel_box(uv: np.ndarray, W: int, H: int, pad: int = 2):
    """Integer (r0, r1, c0, c1) of projected points, or None when off the image."""
    if not np.all(np.isfinite(uv)):
        return 0, H, 0, W
    c0, r0 = np.floor(uv.min(axis=0)).astype(int) - pad
    c1, r1 = np.ceil(uv.max(axis=0)).astype(int) + pad + 1
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1, H), min(c1, W)
    if r0 >= r1 or c0 >= c1:
        return None
    return r0, r1, c0, c1


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _union(boxes):
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        return None
    b = np.array(boxes)
    return int(b[:, 0].min()), int(b[:, 1].max()), int(b[:, 2].min()), int(b[:, 3].max())


def render(view: View, fig: Figure | None, light: Lighting, shadow: Shadow | None) -> tuple[np.ndarray, np.ndarray]:
    """Radiance image ``(H, W, 3)`` float32 (sub-pixel mean) and the true mask ``(H, W)`` bool.

    Only the region covered by the projected bounding boxes of the solids and the shadow is
    recomposed; the rest is the precomputed empty room.
    """
    cam = view.cam
    H, W = cam.height, cam.width
    out = view.room_mean.copy()
    mask = np.zeros((H, W), bool)
    solids = fig.solids if fig is not None else []
    boxes = []
    if solids:
        corners = np.concatenate([_box_corners(*s.aabb()) for s in solids])
        uv = cam.project(corners).reshape(len(solids), 8, 2)
        boxes = [_pixel_box(uv[i], W, H) for i in range(len(solids))]
    sbox = None
    if shadow is not None:
        lo, hi = shadow.box()
        uv = cam.project(np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [lo[0], hi[1], 0], [hi[0], hi[1], 0]], float))
        sbox = _pixel_box(uv, W, H)
    region = _union(boxes + [sbox])
    if region is None:
        return out, mask
    R0, R1, C0, C1 = region
    rad = view.room[R0:R1, C0:C1].copy()
    if sbox is not None:
        r0, r1, c0, c1 = sbox[0] - R0, sbox[1] - R0, sbox[2] - C0, sbox[3] - C0
        fl = view.on_floor[R0:R1, C0:C1][r0:r1, c0:c1]
        if fl.any():
            f = shadow.factor(view.floor_xy[R0:R1, C0:C1][r0:r1, c0:c1][fl])
            blk = rad[r0:r1, c0:c1]
            blk[fl] *= f[:, None]
    if solids:
        dirs = view.dirs[R0:R1, C0:C1]
        tbuf = np.full((R1 - R0, C1 - C0, 5), np.inf)
        pid = np.full((R1 - R0, C1 - C0, 5), -1, np.int32)
        local = [None if b is None else (b[0] - R0, b[1] - R0, b[2] - C0, b[3] - C0) for b in boxes]
        o = view.origin
        for i, (s, box) in enumerate(zip(solids, local)):
            if box is None:
                continue
            r0, r1, c0, c1 = box
            d = dirs[r0:r1, c0:c1].reshape(-1, 3).astype(np.float64)
            t = s.intersect(o, d).reshape(r1 - r0, c1 - c0, 5)
            tb = tbuf[r0:r1, c0:c1]
            closer = t < tb
            tb[closer] = t[closer]
            pid[r0:r1, c0:c1][closer] = i
        mask[R0:R1, C0:C1] = pid[:, :, 4] >= 0
        sub = pid[:, :, :4]
        for i, (s, box) in enumerate(zip(solids, local)):
            if box is None:
                continue
            r0, r1, c0, c1 = box
            sel = sub[r0:r1, c0:c1] == i
            if not sel.any():
                continue
            d = dirs[r0:r1, c0:c1, :4][sel].astype(np.float64)
            p = o + tbuf[r0:r1, c0:c1, :4][sel][:, None] * d
            n = s.normal(p)
            col = s.material.albedo(s.local(p)) * (light.shade(n)[:, None] + light.spill(n))
            rad[r0:r1, c0:c1][sel] = col
    out[R0:R1, C0:C1] = rad.mean(axis=2)
    return out, mask


def expose(view: View, radiance: np.ndarray, drift: float, rng: np.random.Generator) -> np.ndarray:
    """RGB uint8 image from a radiance image: gain, drift, Gaussian noise, rounding and clipping."""
    img = radiance * (view.gain * drift).astype(np.float32)
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(view.sigma)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
