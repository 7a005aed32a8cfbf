"""The studio: a ring of calibrated cameras, a green room and its lights.

Cameras stand on a ring (radius 3.2-3.6 m, heights 0.8-2.6 m) around the 2 m capture cube, all
looking at about (0, 0, 1). The focal length gives ~1 cm per pixel at the centre, reduced where
needed so the capture cylinder (radius 1 m, z 0..2 m) is in the image (~1.2 cm per pixel); lens distortion is small (|k1| <= 0.08).
The room is a green box (backdrop walls, floor and ceiling) with a softly varying texture, lit by
two directional lights and ambient light (Lambertian).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dancestream.synth.primitives import xt, xv
from dancestream.take.calibration import Camera, look_at

#: the capture cube
CUBE_LO = np.array([-1.0, -1.0, 0.0])
CUBE_HI = np.array([1.0, 1.0, 2.0])


def _volume_rim(radius: float = 1.0, n: int = 48) -> np.ndarray:
    """Points on the rims of the cylinder inscribed in the capture cube (where the dancer can be)."""
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    ring = np.column_stack([radius * np.cos(a), radius * np.sin(a)])
    return np.vstack([np.column_stack([ring, np.full(n, z)]) for z in (CUBE_LO[2], CUBE_HI[2])])


def _fit_camera(name: str, eye, target, width: int, height: int, dist: np.ndarray, pp: np.ndarray, margin: float = 3.0) -> Camera:
    """Camera with focal length ~D/0.01 px, shortened until the capture cylinder is inside.

    The cylinder inscribed in the cube (radius 1 m, z 0..2 m) is fully visible; the cube's
    vertical edges may be cut at their top or bottom (seeing them too would need ~1.6 cm pixels).
    """
    D = float(np.linalg.norm(np.asarray(target) - np.asarray(eye)))
    f = D / 0.01
    corners = _volume_rim()
    for _ in range(60):
        c = look_at(name, eye, target, f, width, height, dist)
        K = c.K.copy()
        K[:2, 2] += pp
        cam = Camera(name, K, dist, c.R, c.T, width, height)
        uv = cam.project(corners)
        if np.all(np.isfinite(uv)) and uv[:, 0].min() >= margin and uv[:, 0].max() <= width - 1 - margin and uv[:, 1].min() >= margin and uv[:, 1].max() <= height - 1 - margin:
            return cam
        f *= 0.99
    return cam


def make_cameras(rng: np.random.Generator, n: int, heldout: int, width: int = 320, height: int = 240) -> tuple[list[Camera], list[Camera]]:
    """``n`` ring cameras named ``01``.. and ``heldout`` extra ones ``H1``.. between them."""
    a0 = rng.uniform(0, 2 * math.pi)
    heights = rng.permutation(np.linspace(0.8, 2.6, max(n, 1)))

    def one(name, az, h):
        r = rng.uniform(3.2, 3.6)
        eye = np.array([r * math.cos(az), r * math.sin(az), h])
        target = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.05, 3)
        dist = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.02, 0.02), rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0])
        pp = rng.uniform(-4, 4, 2)
        return _fit_camera(name, eye, target, width, height, dist, pp)

    cams = [one(f"{i + 1:02d}", a0 + 2 * math.pi * i / n + math.radians(rng.uniform(-8, 8)), heights[i]) for i in range(n)]
    held = []
    for k in range(heldout):
        i = int(rng.integers(n))
        held.append(one(f"H{k + 1}", a0 + 2 * math.pi * (i + 0.5) / n, rng.uniform(1.2, 2.0)))
    return cams, held


@dataclass
class Lighting:
    """Directional lights (unit vectors towards the lights) with intensities, plus ambient."""

    directions: np.ndarray  # (L, 3)
    intensities: np.ndarray  # (L,)
    ambient: float

    def shade(self, normals: np.ndarray) -> np.ndarray:
        """Lambertian irradiance factor ``(N,)`` for unit normals ``(N, 3)``."""
        return self.ambient + xv(np.maximum(xt(normals, self.directions), 0.0), self.intensities)

    def spill(self, normals: np.ndarray) -> np.ndarray:
        """Green light bounced off the room onto the dancer ``(N, 3)``, strongest from the floor below."""
        w = 0.3 + 0.7 * np.maximum(-normals[:, 2], 0.0)
        return (self.ambient * w)[:, None] * np.array([0.01, 0.1, 0.02])


def make_lighting(rng: np.random.Generator) -> Lighting:
    az = rng.uniform(0, 2 * math.pi)
    el1, el2 = math.radians(rng.uniform(40, 60)), math.radians(rng.uniform(25, 45))
    az2 = az + math.radians(rng.uniform(120, 240))
    d = np.array([[math.cos(el1) * math.cos(az), math.cos(el1) * math.sin(az), math.sin(el1)], [math.cos(el2) * math.cos(az2), math.cos(el2) * math.sin(az2), math.sin(el2)]])
    return Lighting(d, np.array([rng.uniform(0.65, 0.75), rng.uniform(0.28, 0.36)]), float(rng.uniform(0.42, 0.5)))


@dataclass
class Room:
    """A green box ``[-half, half]^2 x [0, top]`` seen from inside."""

    half: float
    top: float
    albedo: np.ndarray  # (6, 3): walls -x, +x, -y, +y, floor, ceiling
    waves: np.ndarray  # (K, 4): kx, ky, kz, phase
    amps: np.ndarray  # (K,)
    tint: np.ndarray  # (K, 3) per-channel weight of each wave

    def hit(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the room's surface and the surface index (0..5) for rays from inside."""
        lo = np.array([-self.half, -self.half, 0.0])
        hi = np.array([self.half, self.half, self.top])
        with np.errstate(divide="ignore", invalid="ignore"):
            tl = (lo - o) / d
            th = (hi - o) / d
        t6 = np.concatenate([np.where(tl > 0, tl, np.inf), np.where(th > 0, th, np.inf)], axis=1)
        # order: -x, -y, floor, +x, +y, ceiling -> remap to (-x, +x, -y, +y, floor, ceiling)
        t6 = t6[:, [0, 3, 1, 4, 2, 5]]
        k = np.argmin(t6, axis=1)
        return t6[np.arange(len(d)), k], k

    def albedo_at(self, p: np.ndarray, k: np.ndarray) -> np.ndarray:
        base = self.albedo[k]
        phase = xt(p, self.waves[:, :3]) + self.waves[:, 3]
        var = np.sin(phase) * self.amps  # (N, K)
        return np.clip(base * (1.0 + xt(var, self.tint.T)), 0, 1)

    def normal(self, k: np.ndarray) -> np.ndarray:
        n = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
        return n[k]


def make_room(rng: np.random.Generator) -> Room:
    """A green room with slightly different shades per surface and a soft mottled texture."""
    base = np.array([0.16, 0.56, 0.24]) * rng.uniform(0.93, 1.07, 3)
    albedo = np.clip(base[None, :] * rng.uniform(0.92, 1.08, (6, 1)) * rng.uniform(0.96, 1.04, (6, 3)), 0, 1)
    albedo[4] *= rng.uniform(0.7, 0.8)  # the floor darker (it faces the lights)
    K = 6
    dirs = rng.normal(size=(K, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = dirs * (2 * math.pi / rng.uniform(0.25, 2.0, K))[:, None]
    waves = np.column_stack([k, rng.uniform(0, 2 * math.pi, K)])
    amps = rng.uniform(0.01, 0.025, K)
    tint = 1.0 + rng.uniform(-0.5, 0.5, (K, 3))
    return Room(5.0, 4.5, albedo, waves, amps, tint)
