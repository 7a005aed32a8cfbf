"""Ingest a take folder into the ``frames`` group of a new store.

The store is built in a temporary sibling folder and renamed into place only when complete, so
a failed ingest leaves nothing a later run could mistake for a good store.
"""
from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path
from typing import Callable

import numpy as np
import xarray as xr
import zarr

from dancestream import __version__
from dancestream.engine import store as st
from dancestream.engine.stage import Context, Var
from dancestream.errors import StoreError
from dancestream.grid import Grid
from dancestream.model.skeleton import JOINTS
from dancestream.take.layout import Take, open_take, read_background


#: Frames per image write (a few frames of all cameras at a time: bounded memory).
INGEST_BLOCK = 4


def ingest(take_dir: Path, store: Path, fps: float | None = None, progress: Callable[[int, int], None] | None = None) -> str:
    """Validate ``take_dir`` and write it as the ``frames`` group of ``store``.

    Returns
    -------
    str
        ``"written"``, or ``"unchanged"`` when the store already holds this take.

    Raises
    ------
    TakeError
        The take is malformed (nothing is written).
    StoreError
        ``store`` exists and holds another take, or is not a dancestream store.
    """
    take = open_take(Path(take_dir), fps=fps)
    store = Path(store)
    fp = take.fingerprint()
    if store.exists():
        try:
            root = st.open_root(store)
        except StoreError:
            raise StoreError(f"{store}: exists and is not a dancestream store; choose another path") from None
        if root.attrs.get("take_fingerprint") != fp:
            raise StoreError(f"{store}: holds another take ({root.attrs.get('take')}); choose another store path")
        if bool(np.all(st.done(root, "frames"))):
            return "unchanged"
        raise StoreError(f"{store}: holds an incomplete ingest of this take; delete it and ingest again")
    tmp = store.with_name(f"{store.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        _write(take, tmp, fp, progress)
        os.replace(tmp, store)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return "written"


def _write(take: Take, path: Path, fp: str, progress: Callable[[int, int], None] | None) -> None:
    bg = read_background(take)
    ctx = Context(take.cameras, Grid(), bg, take.n_frames, take.fps, take.joints_t0)
    root = zarr.open_group(str(path), mode="w")
    root.attrs.update(
        {
            "format": st.FORMAT,
            "dancestream_version": __version__,
            "take": str(take.root.name),
            "take_fingerprint": fp,
            "n_frames": take.n_frames,
            "fps": take.fps,
            "cameras": take.names,
            "image_size": [take.height, take.width],
        }
    )
    ds, enc = st.template(ctx, {"image": Var(("camera", "row", "col", "channel"), "uint8", {"long_name": "RGB image"})})
    ds["image"] = ds["image"].chunk({"camera": -1})
    cams = take.cameras
    static = {
        "background": (("camera", "row", "col", "channel"), bg, {"long_name": "empty-scene RGB image"}),
        "K": (("camera", "i", "j"), np.stack([c.K for c in cams]), {"long_name": "intrinsic matrix"}),
        "dist": (("camera", "coef"), np.stack([c.dist for c in cams]), {"long_name": "distortion k1 k2 p1 p2 k3"}),
        "R": (("camera", "i", "j"), np.stack([c.R for c in cams]), {"long_name": "world-to-camera rotation"}),
        "T": (("camera", "i"), np.stack([c.T for c in cams]), {"long_name": "world-to-camera translation", "units": "m"}),
    }
    if take.joints_t0 is not None:
        static["joints_t0"] = (("joint", "xyz"), np.stack([take.joints_t0[j] for j in JOINTS]), {"units": "m", "long_name": "joints at frame 0 (init/joints_t0.json)"})
        ds = ds.assign_coords(joint=np.array(JOINTS, dtype=object), xyz=np.array(["x", "y", "z"], dtype=object))
    for k, (dims, val, attrs) in static.items():
        ds[k] = xr.Variable(dims, val, attrs=attrs)
    ds = ds.assign_coords(channel=np.array(["r", "g", "b"], dtype=object))
    ds.attrs.update({"fps": take.fps, "source": str(take.root.name)})
    ds.to_zarr(str(path), group="frames", mode="w", compute=False, encoding=enc, consolidated=False)
    # numpy-backed variables (background, calibration, coordinates) are written by to_zarr
    # eagerly; only the dask-backed image template is left to fill frame by frame.
    st.consolidate(path)
    # A block of frames per write (one chunk per frame, written concurrently by zarr): a write
    # call costs a few ms whatever its size.
    g = st.ArrayCache(st.open_group(path, mode="r+"))
    readers = [take.frames(n) for n in take.names]
    image = g["frames/image"]
    n = take.n_frames
    for f0 in range(0, n, INGEST_BLOCK):
        f1 = min(n, f0 + INGEST_BLOCK)
        image[f0:f1] = np.stack([np.stack([next(r) for r in readers]) for _ in range(f0, f1)])
        g["frames/done"][f0:f1] = True
        if progress:
            for f in range(f0, f1):
                progress(f + 1, n)
