"""Write a stage plugin, register it at run time and run a graph that uses it.

The stage is another silhouette method: the RGB distance to the empty-scene background, cleaned
with a morphological opening. It writes ``silhouettes/mask`` like the built-in
``silhouette.chroma``, so the built-in hull and colour stages run on it unchanged.

    python examples/custom_stage.py TAKE STORE [--threshold 40] [--voxel 0.03]

A package would register the class with an entry point instead, in its pyproject.toml::

    [project.entry-points."dancestream.stages"]
    "silhouette.rgbdiff" = "mypackage.stages:RgbDiffSilhouette"

and graph files name it as ``[[stage]] plugin = "silhouette.rgbdiff"``.
"""
from __future__ import annotations

import argparse
import tomllib

import cv2
import numpy as np

import dancestream
from dancestream.engine.graph import parse_graph
from dancestream.engine.registry import register
from dancestream.engine.runner import run_graph
from dancestream.engine.stage import Context, FrameStage, Var
from dancestream.take.ingest import ingest


class RgbDiffSilhouette(FrameStage):
    """``silhouette.rgbdiff``: foreground where the RGB L1 distance to the background exceeds ``threshold``."""

    name = "silhouette.rgbdiff"
    inputs = ("frames/image",)  # (camera, row, col, channel) uint8 of one frame
    version = "1"  # bump when results change: it is part of the stored fingerprint

    def outputs(self, ctx: Context) -> dict[str, Var]:
        return {"silhouettes/mask": Var(("camera", "row", "col"), "bool", attrs={"long_name": "foreground (RGB difference)"})}

    def setup(self, ctx: Context) -> dict:
        # once per take; must be picklable (it is sent to the workers)
        return {"background": ctx.background.astype(np.int16),
                "threshold": float(self.params.get("threshold", 40.0)),
                "kernel": np.ones((3, 3), np.uint8)}

    def compute(self, static: dict, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        diff = np.abs(inputs["frames/image"].astype(np.int16) - static["background"]).sum(axis=-1)
        masks = [cv2.morphologyEx((d > static["threshold"]).astype(np.uint8), cv2.MORPH_OPEN, static["kernel"]) for d in diff]
        return {"silhouettes/mask": np.stack(masks).astype(bool)}


GRAPH = """
name = "rgbdiff"
[volume]
lo = [-1.0, -1.0, 0.0]
hi = [1.0, 1.0, 2.0]
voxel = {voxel}

[[stage]]
plugin = "silhouette.rgbdiff"
[stage.params]
threshold = {threshold}

[[stage]]
plugin = "hull.carve"

[[stage]]
plugin = "colour.closest_to_mean"
"""


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("take")
    ap.add_argument("store")
    ap.add_argument("--threshold", type=float, default=40.0)
    ap.add_argument("--voxel", type=float, default=0.03)
    args = ap.parse_args(argv)

    register("silhouette.rgbdiff", RgbDiffSilhouette)  # run-time registration, for this process
    graph = parse_graph(tomllib.loads(GRAPH.format(voxel=args.voxel, threshold=args.threshold)), "custom_stage.py")
    ingest(args.take, args.store)
    report = run_graph(args.store, graph)
    print(f"computed: {report.stage_frames}")

    tree = dancestream.open(args.store)
    masks = tree["silhouettes"]["mask"]
    for f in tree.dance.done_frames("hull"):
        share = float(masks.isel(frame=int(f)).mean())
        n = int(tree.dance.voxels(int(f)).points.shape[0])
        print(f"frame {int(f)}: foreground {100 * share:.1f}% of pixels, hull {n} voxels")


if __name__ == "__main__":
    main()
