"""Free-viewpoint pictures of the coloured voxels: a z-buffer splat renderer and an MP4 writer.

Each voxel is splatted as a square of its projected size (``f * voxel / depth`` pixels, at least
one) centred on the projection of its centre; the nearest voxel wins every pixel. Projection
goes through :meth:`Camera.project` (``cv2.projectPoints``), so any OpenCV camera, distorted or
not, can be a virtual camera.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

import dancestream.query  # noqa: F401  (registers the .dance accessor)
from dancestream.errors import DanceError, StoreError, TakeError
from dancestream.take.calibration import Camera, look_at

#: The codec that works with the opencv-contrib-python-headless wheels (avc1/H264 need an encoder they lack).
FOURCC = "mp4v"


@dataclass
class Splat:
    """A rendered view: RGB image, depth (inf where empty), index of the winning point (-1 where empty)."""

    image: np.ndarray
    depth: np.ndarray
    index: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.index >= 0


def splat(
    points: np.ndarray,
    colours: np.ndarray,
    voxel: float,
    camera: Camera,
    background: np.ndarray | tuple[int, int, int] = (0, 0, 0),
    near: float = 1e-3,
) -> Splat:
    """Render points as squares of their projected voxel size with a z-buffer.

    Parameters
    ----------
    points : (N, 3) float
        Voxel centres (world metres).
    colours : (N, 3) uint8
        RGB per point.
    voxel : float
        Voxel edge length (m); sets the splat size.
    camera : Camera
        The (virtual) camera; the output is ``camera.height x camera.width``.
    background : (H, W, 3) uint8 or RGB triple
        What empty pixels show.

    Returns
    -------
    Splat
    """
    h, w = camera.height, camera.width
    if isinstance(background, np.ndarray):
        image = background.copy()
    else:
        image = np.empty((h, w, 3), np.uint8)
        image[...] = np.asarray(background, np.uint8)
    depth = np.full((h, w), np.inf)
    index = np.full((h, w), -1, np.int64)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0:
        return Splat(image, depth, index)
    z = camera.to_camera(points)[:, 2]
    ids = np.flatnonzero(z > near)
    if len(ids) == 0:
        return Splat(image, depth, index)
    uv = camera.project(points[ids])
    ok = np.isfinite(uv).all(axis=1)
    ids, uv, zz = ids[ok], uv[ok], z[ids][ok]
    sx = np.maximum(1, np.ceil(camera.K[0, 0] * voxel / zz - 1e-9)).astype(np.int64)
    sy = np.maximum(1, np.ceil(camera.K[1, 1] * voxel / zz - 1e-9)).astype(np.int64)
    pix_all, dep_all, id_all = [], [], []
    for a, b in set(zip(sx.tolist(), sy.tolist())):
        sel = (sx == a) & (sy == b)
        c0 = np.rint(uv[sel, 0] - (a - 1) / 2).astype(np.int64)
        r0 = np.rint(uv[sel, 1] - (b - 1) / 2).astype(np.int64)
        dc, dr = np.meshgrid(np.arange(a), np.arange(b), indexing="xy")
        cc = (c0[:, None] + dc.ravel()[None]).ravel()
        rr = (r0[:, None] + dr.ravel()[None]).ravel()
        inside = (cc >= 0) & (cc < w) & (rr >= 0) & (rr < h)
        rep = a * b
        pix_all.append((rr * w + cc)[inside])
        dep_all.append(np.repeat(zz[sel], rep)[inside])
        id_all.append(np.repeat(ids[sel], rep)[inside])
    pix, dep, pid = (np.concatenate(v) for v in (pix_all, dep_all, id_all))
    if len(pix) == 0:
        return Splat(image, depth, index)
    order = np.lexsort((pid, dep, pix))  # by pixel, then nearest first (ties: lowest id)
    pix, dep, pid = pix[order], dep[order], pid[order]
    first = np.r_[True, pix[1:] != pix[:-1]]
    pix, dep, pid = pix[first], dep[first], pid[first]
    depth.ravel()[pix] = dep
    index.ravel()[pix] = pid
    image.reshape(-1, 3)[pix] = np.asarray(colours, np.uint8).reshape(-1, 3)[pid]
    return Splat(image, depth, index)


def shade(points: np.ndarray, base: np.ndarray, occupancy_normals: np.ndarray | None, light=(0.4, -0.6, 0.7)) -> np.ndarray:
    """Lambert-shade colours ``(N, 3)`` with per-point normals (ambient 0.35)."""
    base = np.asarray(base, np.float64)
    if occupancy_normals is None:
        return base.astype(np.uint8)
    lv = np.asarray(light, float)
    lv = lv / np.linalg.norm(lv)
    k = 0.35 + 0.65 * np.abs(occupancy_normals @ lv)
    return np.clip(base * k[:, None], 0, 255).astype(np.uint8)


def normals_from_occupancy(occ: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Outward unit normals at voxel indices ``(N, 3)`` from the smoothed occupancy's gradient."""
    from scipy import ndimage

    index = np.asarray(index, np.int64).reshape(-1, 3)
    if len(index) == 0:
        return np.zeros((0, 3))
    lo = np.maximum(index.min(axis=0) - 4, 0)
    hi = np.minimum(index.max(axis=0) + 5, occ.shape)
    sub = occ[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].astype(np.float32)  # only around the voxels asked for
    f = ndimage.gaussian_filter(sub, 1.0)
    local = tuple((index - lo).T)
    g = np.stack([ndimage.sobel(f, axis=a)[local] for a in range(3)], axis=1)
    n = -g
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(ln > 1e-9, n / np.maximum(ln, 1e-9), np.array([0.0, 0.0, 1.0]))


def fit_camera(points: np.ndarray, azimuth_deg: float, width: int, height: int, elevation_deg: float = 10.0,
               distance: float = 3.5, name: str = "virtual", fill: float = 0.85, target=None) -> Camera:
    """A virtual camera at ``azimuth`` (degrees from +x, counter-clockwise seen from above) framing ``points``."""
    pts = np.asarray(points, float).reshape(-1, 3)
    if len(pts) == 0:
        pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.8]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2 if target is None else np.asarray(target, float)
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    eye = centre + distance * d
    probe = look_at(name, eye, centre, fx=1.0, width=width, height=height)
    pc = probe.to_camera(pts)
    zc = np.maximum(pc[:, 2], 1e-3)
    spread_x = np.max(np.abs(pc[:, 0] / zc)) + 1e-6
    spread_y = np.max(np.abs(pc[:, 1] / zc)) + 1e-6
    fx = fill * min(width / 2 / spread_x, height / 2 / spread_y)
    return look_at(name, eye, centre, fx=fx, width=width, height=height)


def orbit(points: np.ndarray, n: int, width: int, height: int, turns: float = 1.0, start_deg: float = -90.0,
          elevation_deg: float = 10.0, distance: float = 3.5) -> list[Camera]:
    """``n`` virtual cameras circling the points (``turns`` full turns), all with the same focal length."""
    first = fit_camera(points, start_deg, width, height, elevation_deg, distance, fill=0.75)
    pts = np.asarray(points, float).reshape(-1, 3)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2 if len(pts) else np.array([0.0, 0.0, 0.9])
    cams = []
    for i in range(n):
        az = np.radians(start_deg + 360.0 * turns * i / max(n, 1))
        el = np.radians(elevation_deg)
        eye = centre + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cams.append(look_at(f"orbit{i:04d}", eye, centre, fx=first.K[0, 0], width=width, height=height))
    return cams


# --------------------------------------------------------------------------- video


def write_video(frames: Iterable[np.ndarray], out: Path, fps: float) -> int:
    """Write RGB frames to an MP4 (OpenCV, fourcc ``mp4v``); returns the number written.

    Raises
    ------
    DanceError
        When OpenCV cannot open a writer for ``out``.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    n = 0
    try:
        for rgb in frames:
            if writer is None:
                h, w = rgb.shape[:2]
                writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*FOURCC), float(fps), (w, h))
                if not writer.isOpened():
                    raise DanceError(f"{out}: OpenCV cannot write MP4 ({FOURCC}) here")
            writer.write(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
            n += 1
    finally:
        if writer is not None:
            writer.release()
    if n == 0:
        raise StoreError(f"{out}: nothing to render (no frames done for colour or hull)")
    return n


def frame_points(tree, frame: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Surface voxel centres and their colours at ``frame`` (shaded grey from the hull if colour is not done)."""
    acc = tree.dance
    vox = acc.voxels(frame, labels=None, surface_only=True)
    if vox.has_colour:
        return vox.points, vox.colours, vox.voxel
    occ = np.zeros(acc.grid.shape, bool)
    occ[tuple(acc.grid.index(acc.voxels(frame, labels=None).points).T)] = True
    idx = acc.grid.index(vox.points)
    grey = np.full((len(vox.points), 3), 200.0)
    return vox.points, shade(vox.points, grey, normals_from_occupancy(occ, idx)), vox.voxel


def render_frames(tree, cameras: list[Camera] | Camera, frames=None, background=(0, 0, 0)) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(frame, RGB image)`` for each renderable frame; one camera, or one camera per frame."""
    acc = tree.dance
    done = acc.done("colour") | acc.done("hull")
    avail = acc.frames[done]
    frames = avail if frames is None else np.asarray([f for f in frames if f in set(avail.tolist())])
    for k, f in enumerate(frames):
        cam = cameras[k % len(cameras)] if isinstance(cameras, list) else cameras
        pts, cols, voxel = frame_points(tree, int(f))
        yield int(f), splat(pts, cols, voxel, cam, background).image


def render_video(tree, out: Path, cameras: list[Camera] | Camera | None = None, frames=None, size=(480, 360),
                 fps: float | None = None, turns: float = 1.0) -> int:
    """Render the take to an MP4: an orbit around the dancer (``cameras=None``) or fixed camera(s)."""
    acc = tree.dance
    done = acc.done("colour") | acc.done("hull")
    avail = acc.frames[done]
    sel = avail if frames is None else np.asarray([f for f in frames if f in set(avail.tolist())])
    if len(sel) == 0:
        raise StoreError(f"nothing to render: no selected frame is done for colour or hull (done: {len(avail)} frames)")
    if cameras is None:  # frame the dancer at the first, middle and last frames
        probe = sorted({int(sel[0]), int(sel[len(sel) // 2]), int(sel[-1])})
        pts = np.concatenate([acc.voxels(f, labels=None, surface_only=True).points for f in probe])
        cameras = orbit(pts, len(sel), size[0], size[1], turns=turns)
    return write_video((img for _, img in render_frames(tree, cameras, sel)), out, fps or acc.fps)


# --------------------------------------------------------------------------- real cameras


def read_cameras(path: Path) -> list[Camera]:
    """Cameras from a take folder, a folder with intri.yml/extri.yml, or one of those two files.

    Image sizes come from ``images/<name>/`` next to the calibration when present.
    """
    from dancestream.take.calibration import read_calibration

    path = Path(path)
    folder = path.parent if path.is_file() else path
    if not (folder / "intri.yml").is_file():
        raise TakeError(f"{path}: no intri.yml/extri.yml there")
    cams = read_calibration(folder)
    sizes = {}
    for c in cams:
        first = _first_image(folder, c.name)
        if first is not None:
            im = cv2.imread(str(first))
            if im is not None:
                sizes[c.name] = (im.shape[1], im.shape[0])
    return read_calibration(folder, sizes) if sizes else cams


def _first_image(folder: Path, name: str) -> Path | None:
    d = folder / "images" / name
    if not d.is_dir():
        return None
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    return files[0] if files else None


def _images(folder: Path, name: str) -> list[Path]:
    d = folder / "images" / name
    return sorted(p for p in d.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")) if d.is_dir() else []


def person_mask(image: np.ndarray, background: np.ndarray, threshold: float = 40.0) -> np.ndarray:
    """Foreground of a real image by difference to its empty-scene background (RGB, L1 over channels)."""
    diff = np.abs(image.astype(np.int16) - background.astype(np.int16)).sum(axis=2)
    m = (diff > threshold).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return m.astype(bool)


def _true_masks(take_dir: Path, name: str):
    """The held-out camera's true silhouettes from a synthetic take's ``gt.zarr`` (None if absent)."""
    gt = take_dir / "gt.zarr"
    if not gt.exists():
        return None
    import xarray as xr

    try:
        ds = xr.open_zarr(str(gt), consolidated=False)
    except Exception:  # noqa: BLE001 - a foreign or partial gt.zarr: fall back to the background
        return None
    if "heldout_mask" not in ds or "heldout" not in ds.coords or name not in [str(v) for v in ds["heldout"].values]:
        return None
    return ds["heldout_mask"].sel(heldout=name)


def heldout_error(tree, take_dir: Path, camera: str | None = None, frames=None, max_frames: int | None = 30) -> dict:
    """Render the store from the take's left-out camera and compare with its real images.

    The take's ``heldout/`` folder holds that camera's ``intri.yml``/``extri.yml`` and
    ``images/<name>/``. The person's pixels are the true silhouette from the take's ``gt.zarr``
    (``heldout_mask``) on synthetic takes; else those that differ from
    ``heldout/background/<name>.jpg``; else the rendered pixels.

    ``max_frames`` caps the frames compared (evenly spaced over the colour-done frames; None: all).

    Returns
    -------
    dict
        ``camera``, ``person_pixels`` (their source), ``frames`` (count compared), ``mae_rgb`` (mean absolute RGB error, 0-255, on
        person pixels the render covers), ``mask_iou`` (rendered vs real person pixels),
        ``coverage`` (share of person pixels the render covers), ``per_frame`` (MAE per frame).
    """
    folder = Path(take_dir) / "heldout"
    if not folder.is_dir():
        raise TakeError(f"{take_dir}: no heldout/ camera folder")
    cams = read_cameras(folder)
    cam = cams[0] if camera is None else next((c for c in cams if c.name == camera), None)
    if cam is None:
        raise TakeError(f"{folder}: no camera {camera!r} (cameras: {', '.join(c.name for c in cams)})")
    files = _images(folder, cam.name)
    if not files:
        raise TakeError(f"{folder}/images/{cam.name}: no images")
    bg = None
    for ext in (".jpg", ".png", ".jpeg"):
        p = folder / "background" / f"{cam.name}{ext}"
        if p.is_file():
            bg = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
            break
    truth = _true_masks(Path(take_dir), cam.name)
    acc = tree.dance
    done = acc.done("colour")
    want = acc.frames[done] if frames is None else [f for f in frames if f in set(acc.frames[done].tolist())]
    if max_frames is not None and len(want) > max_frames:  # evenly spaced, first and last included
        want = [want[int(round(k))] for k in np.linspace(0, len(want) - 1, max_frames)]
    abs_sum, n_px, inter, union, covered, person = 0.0, 0, 0, 0, 0, 0
    per_frame = {}
    for f in want:
        i = acc.index(int(f))
        if i >= len(files):
            continue
        real = cv2.imread(str(files[i]))
        if real is None:
            raise TakeError(f"{files[i]}: unreadable image")
        real = cv2.cvtColor(real, cv2.COLOR_BGR2RGB)
        if real.shape[:2] != (cam.height, cam.width):
            raise TakeError(f"{files[i]}: image is {real.shape[1]}x{real.shape[0]}, calibration says {cam.width}x{cam.height}")
        pts, cols, voxel = frame_points(tree, int(f))
        r = splat(pts, cols, voxel, cam)
        if truth is not None and i < truth.sizes["frame"]:
            pm = np.asarray(truth.isel(frame=i).values, bool)
        else:
            pm = person_mask(real, bg) if bg is not None else r.mask
        both = pm & r.mask
        err = np.abs(r.image.astype(np.int16) - real.astype(np.int16))[both]
        if both.any():
            per_frame[int(f)] = float(err.mean())
        abs_sum += float(err.sum())
        n_px += int(both.sum()) * 3
        inter += int(both.sum())
        union += int((pm | r.mask).sum())
        covered += int(both.sum())
        person += int(pm.sum())
    if not per_frame:
        raise StoreError(f"heldout camera {cam.name}: no frame to compare (colour done frames: {int(done.sum())})")
    return {
        "camera": cam.name,
        "person_pixels": "ground truth" if truth is not None else ("background difference" if bg is not None else "rendered"),
        "frames": len(per_frame),
        "mae_rgb": abs_sum / max(n_px, 1),
        "mask_iou": inter / max(union, 1),
        "coverage": covered / max(person, 1),
        "per_frame": per_frame,
    }
