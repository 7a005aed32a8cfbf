"""Query one body part over a frame range and plot its centroid (an OpenCV plot, no matplotlib).

    python examples/part_centroid.py STORE [--part L-ForeArm] [--frames 0:30] [--out centroid.png]
"""
from __future__ import annotations

import argparse

import numpy as np

import dancestream
from dancestream.export.pictures import Axes, tile, write_png
from dancestream.query import parse_frames


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("--part", default="L-ForeArm")
    ap.add_argument("--frames", default=None, help="a:b (half-open); default: all")
    ap.add_argument("--out", default="centroid.png")
    args = ap.parse_args(argv)

    tree = dancestream.open(args.store)  # lazy: nothing is read yet
    frames = parse_frames(args.frames, tree.dance.frames)

    # one part, frame by frame: voxel centres and colours (frames not done are skipped)
    done = set(tree.dance.done_frames("labels").tolist())
    centroids = np.full((len(frames), 3), np.nan)
    for k, f in enumerate(frames):
        if int(f) in done:
            arm = tree.dance.part(args.part, frame=int(f))
            centroids[k] = arm.centroid
            print(f"frame {int(f):4d}: {len(arm.points):6d} voxels, centroid {np.round(arm.centroid, 3)}")

    # the same over the whole take in one call: a DataArray (frame, part, xyz), NaN where not done
    cen = tree.dance.centroid(frames=frames).sel(part=args.part)
    assert np.allclose(cen.values, centroids, equal_nan=True)

    panels = []
    for a, name in enumerate("xyz"):
        v = centroids[:, a]
        lo, hi = (np.nanmin(v), np.nanmax(v)) if np.isfinite(v).any() else (0.0, 1.0)
        pad = max(hi - lo, 0.02) * 0.1
        ax = Axes(420, 260, f"{args.part} centroid {name}", "frame", "m",
                  (float(frames.min()), float(max(frames.max(), frames.min() + 1))), (lo - pad, hi + pad))
        ax.line(frames, v, (0, 90, 200), 2)
        panels.append(ax.img)
    print(write_png(tile(panels, 3), args.out))


if __name__ == "__main__":
    main()
