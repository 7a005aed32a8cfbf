"""Synthetic takes with ground truth: an articulated dancer in a green room, ray cast exactly.

>>> from dancestream.synth import make_take, read_ground_truth  # doctest: +SKIP
>>> take = make_take(Path("storage/demo-take"), frames=60, cameras=8)  # doctest: +SKIP
"""
from __future__ import annotations

from dancestream.synth.take import VERSION, make_take, read_ground_truth

__all__ = ["VERSION", "make_take", "read_ground_truth"]
