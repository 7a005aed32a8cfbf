"""Surface colours: skin, hair, patterned cloth, and the seeded choice of a dancer's look.

Albedos are RGB in [0, 1]. Patterns are functions of a part's local coordinates, so stripes and
checks move with the body. Cloth colours are never green (hue kept out of 55-190 degrees).
"""
from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    """A two-colour pattern in a part's local frame.

    Parameters
    ----------
    a, b : tuple of float
        The two albedos (RGB, 0..1).
    pattern : str
        ``plain``, ``stripes`` (along local x), ``checks`` (3-D checkerboard), ``dots`` or
        ``head`` (skin ``a`` with hair ``b`` on the top and back; local x runs down from the
        crown, y forward).
    period : float
        Pattern period in metres (for ``head``: the head height).
    phase : tuple of float
        Offset of the pattern lattice in metres.
    """

    a: tuple[float, float, float]
    b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pattern: str = "plain"
    period: float = 0.06
    phase: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def albedo(self, local: np.ndarray) -> np.ndarray:
        """Albedo ``(N, 3)`` at local points ``(N, 3)``."""
        a, b = np.asarray(self.a), np.asarray(self.b)
        q = (local + np.asarray(self.phase)) / self.period
        if self.pattern == "plain":
            w = np.zeros(len(local))
        elif self.pattern == "stripes":
            w = np.floor(q[:, 0]) % 2
        elif self.pattern == "checks":
            w = np.floor(q).sum(axis=1) % 2
        elif self.pattern == "dots":
            f = q - np.round(q)
            w = (np.einsum("ij,ij->i", f, f) < 0.09).astype(float)
        elif self.pattern == "head":
            h = self.period  # head height; x from the crown down, y forward
            x, y = local[:, 0], local[:, 1]
            w = ((x < 0.36 * h) | ((y < -0.1 * h) & (x < 0.8 * h)) | ((y < 0.25 * h) & (x < 0.5 * h))).astype(float)
        else:  # pragma: no cover - programming error
            raise ValueError(f"unknown pattern {self.pattern!r}")
        return a[None, :] * (1 - w[:, None]) + b[None, :] * w[:, None]


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    return colorsys.hsv_to_rgb((h / 360.0) % 1.0, s, v)


def cloth_colour(rng: np.random.Generator, sat=(0.35, 0.85), val=(0.3, 0.9)) -> tuple[float, float, float]:
    """A non-green cloth colour: hue in 190..410 degrees (blue, violet, magenta, red, orange)."""
    h = rng.uniform(190.0, 410.0)
    return _hsv(h, rng.uniform(*sat), rng.uniform(*val))


def _contrast(rng: np.random.Generator, base) -> tuple[float, float, float]:
    """A second pattern colour clearly different from ``base`` (white, black or another hue)."""
    k = rng.integers(3)
    if k == 0:
        return tuple(float(v) for v in rng.uniform(0.82, 0.95) * np.array([1.0, 0.98, 0.95]))
    if k == 1:
        return tuple(float(v) for v in rng.uniform(0.06, 0.14) * np.ones(3))
    h, s, v = colorsys.rgb_to_hsv(*base)
    hue = (h * 360 + rng.uniform(120, 240)) % 360
    if 55 <= hue <= 190:  # keep off the green band (and yellow-green, green-leaning cyan)
        hue = (hue + 150) % 360
    return _hsv(hue, rng.uniform(0.4, 0.8), 1.0 - 0.6 * v + rng.uniform(0, 0.2))


def skin_tone(rng: np.random.Generator) -> tuple[float, float, float]:
    light, dark = np.array([0.92, 0.74, 0.62]), np.array([0.46, 0.31, 0.23])
    t = rng.uniform()
    c = light * (1 - t) + dark * t
    return tuple(float(v) for v in np.clip(c * rng.uniform(0.97, 1.03, 3), 0, 1))


@dataclass(frozen=True)
class Look:
    """The materials of one dancer."""

    skin: Material
    head: Material
    top: Material
    bottom: Material
    shoes: Material
    jacket: Material
    robe: Material
    sleeve: Material
    obi: Material


def make_look(rng: np.random.Generator, size: float = 1.0) -> Look:
    """Seeded colours and patterns: skin, dark hair, patterned top and trousers, a kimono.

    Kimono colours include pinkish, skin-like tones on some seeds (a trap for skin detectors).
    """
    skin = skin_tone(rng)
    hair = tuple(float(v) for v in rng.uniform(0.04, 0.14) * np.array([1.0, 0.85, 0.7]))
    head = Material(skin, hair, "head", 0.23 * size)
    c1 = cloth_colour(rng)
    top = Material(c1, _contrast(rng, c1), str(rng.choice(["stripes", "checks", "stripes"])), float(rng.uniform(0.04, 0.08)) * size, tuple(rng.uniform(0, 0.1, 3)))
    c2 = cloth_colour(rng, val=(0.2, 0.6))
    bottom = Material(c2, _contrast(rng, c2), str(rng.choice(["checks", "plain", "stripes"])), float(rng.uniform(0.05, 0.09)) * size, tuple(rng.uniform(0, 0.1, 3)))
    shoes = Material(tuple(float(v) for v in rng.uniform(0.05, 0.25) * np.ones(3)))
    if rng.uniform() < 0.4:  # pinkish / peach, close to skin
        k1 = _hsv(rng.uniform(-15, 25), rng.uniform(0.2, 0.45), rng.uniform(0.8, 0.95))
    else:
        k1 = cloth_colour(rng, sat=(0.45, 0.9), val=(0.35, 0.85))
    k2 = _contrast(rng, k1)
    pat = str(rng.choice(["checks", "stripes", "dots"]))
    per = float(rng.uniform(0.05, 0.1)) * size
    ph = tuple(rng.uniform(0, 0.1, 3))
    robe = Material(k1, k2, pat, per, ph)
    jacket = Material(k1, k2, pat, per, ph)
    sleeve = Material(k1, k2, pat, per, ph)
    obi = Material(cloth_colour(rng, val=(0.3, 0.8)), _contrast(rng, k1), "stripes", 0.03 * size)
    return Look(Material(skin), head, top, bottom, shoes, jacket, robe, sleeve, obi)
