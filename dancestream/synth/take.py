"""Writing a synthetic take (DESIGN section 2 layout) and its ground truth ``gt.zarr``.

``gt.zarr`` is an xarray Dataset (zarr v3, zstd, one frame per chunk) with
``mask`` (frame, camera, row, col), ``heldout_mask`` (frame, heldout, row, col) when there are
held-out cameras, ``labels`` and ``garment`` (frame, x, y, z) on the take's grid and ``joints``
(frame, joint, xyz). Its template is written first and each frame is then filled by a region
write, so memory does not grow with the number of frames.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import xarray as xr

from dancestream.errors import DanceError, TakeError
from dancestream.grid import Grid
from dancestream.model.skeleton import JOINTS, label_attrs
from dancestream.synth.body import build_figure, proportions, support
from dancestream.synth.materials import make_look
from dancestream.synth.motion import dance, keep_inside
from dancestream.synth.render import expose, make_shadow, make_view, render
from dancestream.synth.volume import volumes
from dancestream.synth.scene import make_cameras, make_lighting, make_room
from dancestream.take.calibration import write_calibration

VERSION = "dancestream.synth 1.0"
#: the dancer stays within this distance of the z axis (inside the cube and every camera view)
_RADIUS = 0.95
_JPEG = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]
_SHADOW_JOINTS = [JOINTS.index(n) for n in ("r_ankle", "l_ankle", "r_knee", "l_knee", "r_hip", "l_hip", "pelvis")]


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), stream]))


def _write_jpeg(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]), _JPEG):
        raise TakeError(f"{path}: could not write image")


_FRAME_JPG = "[0-9][0-9][0-9][0-9][0-9][0-9].jpg"


def _clear_stale(out: Path, cams, held) -> None:
    """Remove frames and cameras an earlier take wrote into ``out`` (only files this module writes)."""
    for base, keep in ((out, {c.name for c in cams}), (out / "heldout", {c.name for c in held})):
        for d in (base / "images").glob("*") if (base / "images").is_dir() else []:
            if d.is_dir():
                for f in d.glob(_FRAME_JPG):
                    f.unlink()
                if d.name not in keep and not any(d.iterdir()):
                    d.rmdir()
        for f in (base / "background").glob("*.jpg") if (base / "background").is_dir() else []:
            if f.stem not in keep:
                f.unlink()
    if not held:
        for name in ("intri.yml", "extri.yml"):
            (out / "heldout" / name).unlink(missing_ok=True)


def _chunk(n: int, c: int = 50) -> int:
    return min(n, c)


def _template(path: Path, frames: int, names: list[str], held: list[str], grid: Grid, width: int, height: int, attrs: dict, fps: float) -> None:
    import dask.array as da
    from zarr.codecs import ZstdCodec

    nx, ny, nz = grid.shape
    vchunks = (1, _chunk(nx), _chunk(ny), _chunk(nz))
    v = {
        "mask": (("frame", "camera", "row", "col"), da.zeros((frames, len(names), height, width), dtype=bool, chunks=(1, len(names), height, width)), {"long_name": "true silhouette (pixel-centre ray hits the person)"}),
        "labels": (("frame", "x", "y", "z"), da.zeros((frames, nx, ny, nz), dtype=np.uint8, chunks=vchunks), label_attrs()),
        "garment": (("frame", "x", "y", "z"), da.zeros((frames, nx, ny, nz), dtype=bool, chunks=vchunks), {"long_name": "inside a garment and not inside the body"}),
        "joints": (("frame", "joint", "xyz"), da.zeros((frames, len(JOINTS), 3), dtype=np.float64, chunks=(1, len(JOINTS), 3)), {"units": "m"}),
    }
    if held:
        v["heldout_mask"] = (("frame", "heldout", "row", "col"), da.zeros((frames, len(held), height, width), dtype=bool, chunks=(1, len(held), height, width)), {"long_name": "true silhouette in the held-out cameras"})
    coords = {
        "frame": np.arange(frames),
        "time": ("frame", np.arange(frames) / fps, {"units": "s"}),
        "camera": np.array(names, dtype=object),
        "joint": np.array(JOINTS, dtype=object),
        "xyz": np.array(["x", "y", "z"], dtype=object),
        "x": ("x", grid.axis(0), {"units": "m"}),
        "y": ("y", grid.axis(1), {"units": "m"}),
        "z": ("z", grid.axis(2), {"units": "m"}),
    }
    if held:
        coords["heldout"] = np.array(held, dtype=object)
    ds = xr.Dataset(v, coords=coords, attrs=attrs)
    zstd = (ZstdCodec(level=3),)
    enc = {name: {"compressors": zstd, "chunks": ds[name].data.chunksize} for name in v}
    ds.to_zarr(str(path), mode="w", compute=False, encoding=enc, zarr_format=3, consolidated=False)


def _write_frame(path: Path, f: int, data: dict[str, tuple[tuple[str, ...], np.ndarray]]) -> None:
    ds = xr.Dataset({k: (("frame",) + dims, arr[None]) for k, (dims, arr) in data.items()}, coords={"frame": [f]})
    ds.to_zarr(str(path), region={"frame": slice(f, f + 1)}, mode="r+", consolidated=False)


def make_take(
    out: Path,
    frames: int = 60,
    cameras: int = 8,
    seed: int = 0,
    kimono: bool = False,
    size: float = 1.0,
    width: int = 320,
    height: int = 240,
    heldout: int = 1,
    fps: float = 30.0,
    grid: Grid = Grid(),
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Write a synthetic take of a dancer in a green room, with its ground truth.

    Parameters
    ----------
    out : Path
        Take folder to write (created; existing files are overwritten).
    frames, cameras : int
        Number of frames and of input cameras (named ``01``..).
    seed : int
        Seed of everything random (body, look, motion, cameras, room, noise).
    kimono : bool
        Dress the dancer in loose garments (wide sleeves, a robe).
    size : float
        Body size factor (1.0 = about 1.7 m).
    width, height : int
        Image size in pixels.
    heldout : int
        Extra cameras ``H1``.. written under ``out/heldout`` only.
    fps : float
        Frame rate; the motion is defined in seconds.
    grid : Grid
        Voxel grid of the ground-truth volumes.
    progress : callable, optional
        Called as ``progress(done_frames, frames)``.

    Returns
    -------
    Path
        ``out``.
    """
    if frames < 1 or cameras < 1 or heldout < 0:
        raise DanceError(f"make_take: need frames >= 1, cameras >= 1, heldout >= 0 (got {frames}, {cameras}, {heldout})")
    if not (size > 0 and fps > 0 and width > 0 and height > 0):
        raise DanceError(f"make_take: size, fps, width and height must be positive (got {size}, {fps}, {width}, {height})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rb = _rng(seed, 1)
    props = proportions(rb, size)
    look = make_look(rb, props.scale)
    cams, held = make_cameras(_rng(seed, 2), cameras, heldout, width, height)
    rr = _rng(seed, 3)
    room, light = make_room(rr), make_lighting(rr)
    drift_amp, drift_period, drift_phase = rr.uniform(0.02, 0.04), rr.uniform(6.0, 12.0), rr.uniform(0, 2 * math.pi)
    # motion over a padded time span, so frame t never depends on the number of frames
    pad = int(math.ceil(2.0 * fps))
    poses = dance(frames + pad, fps, seed, props)
    poses = keep_inside(poses, lambda p, e: support(p, props, look, kimono, e), _RADIUS, fps)[:frames]

    rv = _rng(seed, 4)
    views = [make_view(c, room, light, rv) for c in cams + held]
    _clear_stale(out, cams, held)
    write_calibration(out, cams)
    if held:
        write_calibration(out / "heldout", held)
    noise = _rng(seed, 5)
    for v in views:
        base = out / ("heldout" if v.cam in held else "") / "background"
        base.mkdir(parents=True, exist_ok=True)
        rad, _ = render(v, None, light, None)
        _write_jpeg(base / f"{v.cam.name}.jpg", expose(v, rad, 1.0, noise))
        img_dir = out / ("heldout" if v.cam in held else "") / "images" / v.cam.name
        img_dir.mkdir(parents=True, exist_ok=True)
    (out / "init").mkdir(exist_ok=True)
    (out / "init" / "joints_t0.json").write_text(json.dumps({"units": "m", "joints": {n: [float(x) for x in poses[0].joints[i]] for i, n in enumerate(JOINTS)}}, indent=1))

    attrs = {
        "fps": float(fps), "seed": int(seed), "kimono": int(bool(kimono)), "size": float(size), "width": int(width), "height": int(height),
        "generator": VERSION, "frames": int(frames), "grid": json.dumps(grid.to_dict()), "height_m": float(props.height),
    }
    gt = out / "gt.zarr"
    _template(gt, frames, [c.name for c in cams], [c.name for c in held], grid, width, height, attrs, fps)
    nin = len(cams)
    for f, pose in enumerate(poses):
        fig = build_figure(pose, props, look, kimono)
        pts = np.vstack([pose.joints[_SHADOW_JOINTS]] + [s.c[None] for s in fig.body if s.material is look.shoes])
        shadow = make_shadow(pts, light.directions[0], props.scale)
        drift = 1.0 + drift_amp * math.sin(2 * math.pi * (f / fps) / drift_period + drift_phase)
        masks = []
        for k, v in enumerate(views):
            rad, m = render(v, fig, light, shadow)
            sub = "heldout/images" if k >= nin else "images"
            _write_jpeg(out / sub / v.cam.name / f"{f:06d}.jpg", expose(v, rad, drift, noise))
            masks.append(m)
        labels, garment = volumes(fig, grid)
        data = {
            "mask": (("camera", "row", "col"), np.stack(masks[:nin])),
            "labels": (("x", "y", "z"), labels),
            "garment": (("x", "y", "z"), garment),
            "joints": (("joint", "xyz"), pose.joints),
        }
        if held:
            data["heldout_mask"] = (("heldout", "row", "col"), np.stack(masks[nin:]))
        _write_frame(gt, f, data)
        if progress is not None:
            progress(f + 1, frames)
    return out


def read_ground_truth(path: Path) -> xr.Dataset:
    """Open a take's ground truth (the take folder or its ``gt.zarr``) as a lazy Dataset."""
    p = Path(path)
    if (p / "gt.zarr").exists():
        p = p / "gt.zarr"
    if not p.exists():
        raise TakeError(f"{path}: no ground truth (expected a take folder with gt.zarr, or a gt.zarr)")
    try:
        return xr.open_zarr(str(p), consolidated=False)
    except Exception as e:  # noqa: BLE001 - report any backend failure on one line
        raise TakeError(f"{p}: unreadable ground truth ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None

