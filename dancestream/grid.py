"""The voxel grid of the capture volume."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """An axis-aligned voxel grid; voxel ``(i, j, k)`` has its centre at ``lo + (ijk + 0.5) * voxel``.

    Parameters
    ----------
    lo, hi : tuple of float
        Corners of the capture volume in world metres (z up, floor at z = 0).
    voxel : float
        Edge length of a voxel in metres.
    """

    lo: tuple[float, float, float] = (-1.0, -1.0, 0.0)
    hi: tuple[float, float, float] = (1.0, 1.0, 2.0)
    voxel: float = 0.01

    def __post_init__(self) -> None:
        if self.voxel <= 0:
            raise ValueError(f"voxel size must be positive, got {self.voxel}")
        for a, b in zip(self.lo, self.hi):
            if not b > a:
                raise ValueError(f"capture volume is empty: lo={self.lo} hi={self.hi}")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(round((b - a) / self.voxel)) for a, b in zip(self.lo, self.hi))  # type: ignore[return-value]

    def axis(self, i: int) -> np.ndarray:
        """Voxel-centre coordinates along axis ``i`` (0 = x, 1 = y, 2 = z)."""
        n = self.shape[i]
        return self.lo[i] + (np.arange(n) + 0.5) * self.voxel

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.axis(0), self.axis(1), self.axis(2)

    def centres(self, index: np.ndarray) -> np.ndarray:
        """World coordinates of voxel indices ``(N, 3)`` -> ``(N, 3)`` float64."""
        return np.asarray(self.lo) + (np.asarray(index, dtype=np.float64) + 0.5) * self.voxel

    def index(self, points: np.ndarray) -> np.ndarray:
        """Voxel index containing each world point ``(N, 3)`` (may fall outside the grid)."""
        return np.floor((np.asarray(points) - np.asarray(self.lo)) / self.voxel).astype(np.int64)

    def to_dict(self) -> dict[str, object]:
        return {"lo": list(self.lo), "hi": list(self.hi), "voxel": self.voxel}

    @classmethod
    def from_dict(cls, d: dict) -> "Grid":
        return cls(tuple(map(float, d.get("lo", cls.lo))), tuple(map(float, d.get("hi", cls.hi))), float(d.get("voxel", cls.voxel)))
