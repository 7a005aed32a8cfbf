"""Reading and validating a take folder (DESIGN section 2: the EasyMocap layout).

Everything here is checked before anything is written, so a bad take never leaves a store.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from dancestream.errors import TakeError
from dancestream.model.skeleton import JOINTS
from dancestream.take.calibration import Camera, read_calibration

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


@dataclass
class Take:
    """A validated take: cameras, per-camera frame sources, background images."""

    root: Path
    cameras: list[Camera]
    n_frames: int
    height: int
    width: int
    fps: float
    sources: dict[str, list[Path] | Path] = field(repr=False)  # image list, or a video path
    background: dict[str, Path] = field(repr=False)
    joints_t0: dict[str, np.ndarray] | None = None

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def fingerprint(self) -> str:
        """Identity of the take: calibration, camera names, frame count, size, first frames."""
        h = hashlib.sha256()
        for f in ("intri.yml", "extri.yml"):
            h.update((self.root / f).read_bytes())
        h.update(json.dumps([self.names, self.n_frames, self.height, self.width]).encode())
        for n in self.names:
            src = self.sources[n]
            first = src[0] if isinstance(src, list) else src
            h.update(Path(first).read_bytes()[:65536])
        return h.hexdigest()[:16]

    def frames(self, camera: str) -> Iterator[np.ndarray]:
        """RGB frames of one camera, in order; a bad frame raises :class:`TakeError` naming it."""
        src = self.sources[camera]
        if isinstance(src, list):
            for i, p in enumerate(src):
                yield _read_image(p, (self.height, self.width))
            return
        cap = cv2.VideoCapture(str(src))
        try:
            for i in range(self.n_frames):
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    raise TakeError(f"{src}: frame {i} could not be decoded")
                if bgr.shape[:2] != (self.height, self.width):
                    raise TakeError(f"{src}: frame {i} is {bgr.shape[1]}x{bgr.shape[0]}, expected {self.width}x{self.height}")
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        finally:
            cap.release()


def _read_image(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    if not path.is_file():
        raise TakeError(f"{path}: image missing")
    if path.stat().st_size == 0:
        raise TakeError(f"{path}: image file is empty")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise TakeError(f"{path}: image could not be decoded")
    if size is not None and bgr.shape[:2] != size:
        raise TakeError(f"{path}: image is {bgr.shape[1]}x{bgr.shape[0]}, expected {size[1]}x{size[0]} like the other images")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _image_size(path: Path) -> tuple[int, int]:
    return _read_image(path).shape[:2]


def _video_info(path: Path) -> tuple[int, int, int, float]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise TakeError(f"{path}: video could not be opened")
    n = 0
    size = None
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        if size is None:
            size = frame.shape[:2]
        n += 1
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    cap.release()
    if n == 0 or size is None:
        raise TakeError(f"{path}: video has no readable frames")
    return n, size[0], size[1], fps


def _read_joints(path: Path) -> dict[str, np.ndarray]:
    try:
        doc = json.loads(path.read_text())
        joints = doc["joints"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise TakeError(f"{path}: not a joints file ({type(e).__name__}: {e})") from None
    scale = {"m": 1.0, "cm": 0.01, "mm": 0.001}.get(str(doc.get("units", "m")))
    if scale is None:
        raise TakeError(f"{path}: unknown units {doc.get('units')!r} (m, cm or mm)")
    missing = [j for j in JOINTS if j not in joints]
    if missing:
        raise TakeError(f"{path}: missing joints {', '.join(missing)}")
    out = {}
    for j in JOINTS:
        v = np.asarray(joints[j], dtype=np.float64).reshape(-1)
        if v.size != 3 or not np.all(np.isfinite(v)):
            raise TakeError(f"{path}: joint {j} is not three finite numbers")
        out[j] = v * scale
    return out


def open_take(root: Path, fps: float | None = None) -> Take:
    """Read and validate a take folder.

    Parameters
    ----------
    root : Path
        The take folder (``intri.yml``, ``extri.yml``, ``images/`` or ``videos/``, ``background/``).
    fps : float, optional
        Frame rate for image folders (videos carry their own); 30 when not given.

    Raises
    ------
    TakeError
        With a one-line message naming the file, camera or frame at fault.
    """
    root = Path(root)
    if not root.is_dir():
        raise TakeError(f"{root}: take folder not found")
    cams = read_calibration(root)
    sources: dict[str, list[Path] | Path] = {}
    counts: dict[str, int] = {}
    sizes: dict[str, tuple[int, int]] = {}
    video_fps = []
    for c in cams:
        img_dir, video = root / "images" / c.name, root / "videos" / f"{c.name}.mp4"
        if img_dir.is_dir():
            files = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise TakeError(f"{img_dir}: no images for camera {c.name}")
            _check_numbering(files, img_dir)
            for p in files:
                if p.stat().st_size == 0:
                    raise TakeError(f"{p}: image file is empty")
            sources[c.name], counts[c.name] = files, len(files)
            sizes[c.name] = _image_size(files[0])
        elif video.is_file():
            n, h, w, vf = _video_info(video)
            sources[c.name], counts[c.name], sizes[c.name] = video, n, (h, w)
            video_fps.append(vf)
        else:
            raise TakeError(f"{root}: camera {c.name} has neither images/{c.name}/ nor videos/{c.name}.mp4")
    if len(set(counts.values())) != 1:
        detail = ", ".join(f"{n}: {k}" for n, k in counts.items())
        raise TakeError(f"{root}: cameras have different frame counts ({detail})")
    if len(set(sizes.values())) != 1:
        detail = ", ".join(f"{n}: {w}x{h}" for n, (h, w) in sizes.items())
        raise TakeError(f"{root}: cameras have different image sizes ({detail})")
    h, w = next(iter(sizes.values()))
    background = {}
    for c in cams:
        found = [root / "background" / f"{c.name}{s}" for s in IMAGE_SUFFIXES]
        found = [p for p in found if p.exists()]
        if not found:
            raise TakeError(f"{root / 'background'}: no background image for camera {c.name}")
        _read_image(found[0], (h, w))
        background[c.name] = found[0]
    cams = [Camera(c.name, c.K, c.dist, c.R, c.T, w, h) for c in cams]
    if fps is None:
        fps = video_fps[0] if video_fps and video_fps[0] > 0 else 30.0
    if not (math.isfinite(fps) and fps > 0):
        raise TakeError(f"{root}: frame rate must be positive, got {fps}")
    jpath = root / "init" / "joints_t0.json"
    joints = _read_joints(jpath) if jpath.exists() else None
    return Take(root, cams, next(iter(counts.values())), h, w, float(fps), sources, background, joints)


def _check_numbering(files: list[Path], folder: Path) -> None:
    """Image names that are numbers must be consecutive from the first: a gap is a missing image."""
    try:
        nums = [int(p.stem) for p in files]
    except ValueError:
        return
    expected = range(nums[0], nums[0] + len(nums))
    for want, got, p in zip(expected, nums, files):
        if want != got:
            width = len(p.stem)
            raise TakeError(f"{folder / (str(want).zfill(width) + p.suffix)}: image missing (frame {want - nums[0]})")


def read_background(take: Take) -> np.ndarray:
    """``(C, H, W, 3)`` RGB background images."""
    return np.stack([_read_image(take.background[n], (take.height, take.width)) for n in take.names])
