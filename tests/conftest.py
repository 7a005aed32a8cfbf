"""Shared fixtures: a tiny hand-made take (fast, for layout/engine tests) and test-only stages."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dancestream.engine.registry import register
from dancestream.engine.stage import FoldStage, FrameStage, Var
from dancestream.model.skeleton import JOINTS
from dancestream.take.calibration import look_at, write_calibration


def write_tiny_take(root: Path, frames: int = 4, cameras: int = 3, size=(32, 24), joints: bool = True) -> Path:
    """A take of a bright square moving over a grey background; cameras on a ring."""
    w, h = size
    cams = []
    for i in range(cameras):
        a = 2 * np.pi * i / cameras
        cams.append(look_at(f"{i + 1:02d}", (3 * np.cos(a), 3 * np.sin(a), 1.5), (0, 0, 1), fx=w, width=w, height=h, dist=[0.01, 0, 0, 0, 0]))
    write_calibration(root, cams)
    rng = np.random.default_rng(0)
    (root / "background").mkdir(parents=True, exist_ok=True)
    for c in cams:
        bg = np.full((h, w, 3), (40, 160, 50), np.uint8)
        cv2.imwrite(str(root / "background" / f"{c.name}.png"), bg[..., ::-1])
        d = root / "images" / c.name
        d.mkdir(parents=True, exist_ok=True)
        for f in range(frames):
            img = bg.copy()
            img[5:15, 5 + f : 15 + f] = rng.integers(150, 255, 3)
            cv2.imwrite(str(d / f"{f:06d}.png"), img[..., ::-1])
    if joints:
        (root / "init").mkdir(exist_ok=True)
        (root / "init" / "joints_t0.json").write_text(json.dumps({"units": "m", "joints": {j: [0.0, 0.0, 1.0 + 0.01 * k] for k, j in enumerate(JOINTS)}}))
    return root


@pytest.fixture
def tiny_take(tmp_path: Path) -> Path:
    return write_tiny_take(tmp_path / "take")


class BrightMask(FrameStage):
    """Test stage: pixels brighter than the background's mean."""

    name = "test.bright"
    inputs = ("frames/image",)

    def outputs(self, ctx):
        return {"tmask/mask": Var(("camera", "row", "col"), "bool")}

    def setup(self, ctx):
        return {"level": float(ctx.background.mean()) + float(self.params.get("offset", 30))}

    def compute(self, static, inputs):
        if self.params.get("sleep"):
            import time

            time.sleep(float(self.params["sleep"]))
        return {"tmask/mask": inputs["frames/image"].mean(axis=-1) > static["level"]}


class CountFold(FoldStage):
    """Test fold: running sum of mask pixels (each frame depends on the previous one)."""

    name = "test.count"
    inputs = ("tmask/mask",)

    def outputs(self, ctx):
        return {"tcount/total": Var((), "int64"), "tcount/per_camera": Var(("camera",), "int64")}

    def static_outputs(self, ctx):
        return {"tmodel/first": Var(("camera",), "int64")}

    def init(self, static, inputs):
        per = inputs["tmask/mask"].sum(axis=(1, 2)).astype(np.int64)
        return {"tmodel/first": per}, {"tcount/total": np.int64(per.sum()), "tcount/per_camera": per}

    def step(self, static, model, prev, inputs):
        per = prev["tcount/per_camera"] + inputs["tmask/mask"].sum(axis=(1, 2)).astype(np.int64)
        return {"tcount/total": np.int64(per.sum()), "tcount/per_camera": per}


register("test.bright", BrightMask)
register("test.count", CountFold)
