"""A small store that follows the store contract (DESIGN section 4), for the query/export tests.

The 'body' is a set of capsules around the bones of a skeleton posed by forward kinematics
(rigid parts, so bone lengths and the shoulder/hip offsets stay fixed). Images are drawn
independently of dancestream's renderer: every occupied voxel is painted as a filled circle,
far to near (painter's algorithm) with ``cv2.circle``.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import xarray as xr
import zarr
from scipy import ndimage
from scipy.spatial.transform import Rotation

from dancestream.grid import Grid
from dancestream.model.skeleton import BONES, JOINTS, PARENT, PARTS, label_attrs
from dancestream.take.calibration import Camera, look_at, write_calibration

GRID = Grid(lo=(-0.84, -0.6, 0.0), hi=(0.84, 0.6, 1.8), voxel=0.03)

REST = {
    "head_top": (0.0, 0.0, 1.72), "neck": (0.0, 0.0, 1.47), "spine": (0.0, 0.0, 1.17), "pelvis": (0.0, 0.0, 0.95),
    "r_shoulder": (-0.18, 0.0, 1.42), "r_elbow": (-0.43, 0.0, 1.42), "r_wrist": (-0.66, 0.0, 1.42),
    "l_shoulder": (0.18, 0.0, 1.42), "l_elbow": (0.43, 0.0, 1.42), "l_wrist": (0.66, 0.0, 1.42),
    "r_hip": (-0.10, 0.0, 0.93), "r_knee": (-0.10, 0.0, 0.52), "r_ankle": (-0.10, 0.0, 0.10),
    "l_hip": (0.10, 0.0, 0.93), "l_knee": (0.10, 0.0, 0.52), "l_ankle": (0.10, 0.0, 0.10),
}
RADIUS = {"Head": 0.11, "Body": 0.14, "R-UpperArm": 0.05, "R-ForeArm": 0.045, "L-UpperArm": 0.05, "L-ForeArm": 0.045,
          "Waist": 0.13, "R-Thigh": 0.075, "R-Shin": 0.06, "L-Thigh": 0.075, "L-Shin": 0.06}
COLOUR = {"Head": (230, 190, 160), "Body": (200, 40, 40), "R-UpperArm": (40, 90, 200), "R-ForeArm": (230, 190, 160),
          "L-UpperArm": (240, 140, 30), "L-ForeArm": (230, 190, 160), "Waist": (220, 200, 40), "R-Thigh": (60, 60, 70),
          "R-Shin": (120, 70, 150), "L-Thigh": (60, 60, 70), "L-Shin": (120, 70, 150)}


def fixed_joints(part: str) -> list[str]:
    """Joints fixed in a part's frame: its bone's two ends and its children's origins."""
    out = list(BONES[part])
    for c in PARTS:
        if PARENT[c] == part and BONES[c][0] not in out:
            out.append(BONES[c][0])
    return out


def local_rotations(t: int) -> dict[str, np.ndarray]:
    """Known motion: rotations of each part relative to its parent (world-aligned rest frames)."""
    a = float(t)
    rv = {p: np.zeros(3) for p in PARTS}
    rv["Head"] = np.array([0.0, 0.0, np.radians(6 * a)])        # whole body turns about z
    rv["L-UpperArm"] = np.array([0.0, np.radians(14 * a), 0.0])  # left arm goes down
    rv["R-ForeArm"] = np.array([0.0, 0.0, np.radians(-12 * a)])  # right elbow bends forward
    rv["L-Thigh"] = np.array([np.radians(-9 * a), 0.0, 0.0])     # left leg lifts forward
    rv["Waist"] = np.array([np.radians(3 * a), 0.0, 0.0])
    return {p: Rotation.from_rotvec(v).as_matrix() for p, v in rv.items()}


def pose(t: int, root_shift=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Joint positions ``(16, 3)``, world rotations and local rotations of frame ``t``."""
    local = local_rotations(t)
    world: dict[str, np.ndarray] = {}
    pos: dict[str, np.ndarray] = {"head_top": np.asarray(REST["head_top"]) + np.asarray(root_shift) * t}
    for p in PARTS:  # parents come before children in PARTS
        W = local[p] if PARENT[p] is None else world[PARENT[p]] @ local[p]
        world[p] = W
        o = BONES[p][0]
        for j in fixed_joints(p):
            if j != o:
                pos[j] = pos[o] + W @ (np.asarray(REST[j]) - np.asarray(REST[o]))
    return np.array([pos[j] for j in JOINTS]), world, local


def _capsule_dist(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    s = np.clip((points - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(points - (a + s[:, None] * ab), axis=1)


def body_voxels(joints: np.ndarray, grid: Grid = GRID) -> tuple[np.ndarray, np.ndarray]:
    """Label volume ``(X, Y, Z)`` uint8 and colour volume ``(X, Y, Z, 3)`` uint8 of a posed body."""
    j = {n: joints[i] for i, n in enumerate(JOINTS)}
    X, Y, Z = np.meshgrid(*grid.axes, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    score = np.empty((len(PARTS), len(pts)))
    for k, p in enumerate(PARTS):
        a, b = j[BONES[p][0]], j[BONES[p][1]]
        if p == "Head":
            a, b = a + 0.35 * (b - a), a + 0.6 * (b - a)
        if p == "Body":
            a = a + 0.15 * (b - a)
        score[k] = _capsule_dist(pts, a, b) / RADIUS[p]
    best = score.argmin(axis=0)
    inside = score.min(axis=0) <= 1.0
    lab = np.where(inside, best + 1, 0).astype(np.uint8).reshape(grid.shape)
    base = np.array([COLOUR[p] for p in PARTS], dtype=np.float64)
    shade = 0.75 + 0.25 * (pts[:, 2] / grid.hi[2])  # a vertical gradient, so colours vary
    rgb = np.clip(base[best] * shade[:, None], 0, 255).astype(np.uint8).reshape(grid.shape + (3,))
    rgb[lab == 0] = 0
    return lab, rgb


def cameras(n: int = 3, width: int = 320, height: int = 240, names=None, offset_deg: float = 0.0) -> list[Camera]:
    """``n`` cameras on a 3 m circle at 1.2 m height, looking at the body."""
    out = []
    for i in range(n):
        ang = np.radians(offset_deg + 360.0 * i / n - 90.0)
        eye = (3.0 * np.cos(ang), 3.0 * np.sin(ang), 1.2)
        name = names[i] if names else f"cam{i:02d}"
        out.append(look_at(name, eye, (0.0, 0.0, 0.9), fx=120.0 * width / 160.0, width=width, height=height))
    return out


def background(cam: Camera, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    bg = np.zeros((cam.height, cam.width, 3), np.uint8)
    bg[...] = (40, 150, 60)
    return np.clip(bg + rng.integers(-8, 9, bg.shape), 0, 255).astype(np.uint8)


def draw(cam: Camera, occupied_pts: np.ndarray, colours: np.ndarray, voxel: float, bg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Paint voxels as filled circles far to near: the RGB image and the foreground mask."""
    img = bg.copy()
    mask = np.zeros(bg.shape[:2], np.uint8)
    zc = cam.to_camera(occupied_pts)[:, 2]
    uv = cam.project(occupied_pts)
    order = np.argsort(-zc)
    f = cam.K[0, 0]
    for i in order:
        u, v = uv[i]
        r = max(1, int(round(0.6 * f * voxel / zc[i])))
        c = tuple(int(x) for x in colours[i])
        cv2.circle(img, (int(round(u)), int(round(v))), r, c, -1)
        cv2.circle(mask, (int(round(u)), int(round(v))), r, 1, -1)
    return img, mask.astype(bool)


def _obj(names) -> np.ndarray:
    return np.array(list(names), dtype=object)


def _enc(ds: xr.Dataset, voxel_chunk: int = 25) -> dict:
    enc = {}
    for k, v in ds.data_vars.items():
        ch = tuple(1 if d == "frame" else (min(voxel_chunk, n) if d in "xyz" else n) for d, n in zip(v.dims, v.shape))
        enc[k] = {"chunks": ch}
    return enc


def make_store(
    path: Path,
    n_frames: int = 4,
    n_cameras: int = 3,
    groups: tuple[str, ...] = ("frames", "silhouettes", "hull", "colour", "labels", "pose", "model"),
    not_done: dict[str, list[int]] | None = None,
    fps: float = 10.0,
    grid: Grid = GRID,
    take_dir: Path | None = None,
    root_shift=(0.0, 0.0, 0.0),
) -> dict:
    """Write a contract-conforming store; return the ground truth used.

    Parameters
    ----------
    not_done : dict
        ``group -> frames`` whose ``done`` flag stays False. Their data is still written
        (real-looking, shifted labels), so a reader that ignores ``done`` gets caught.
    take_dir : Path, optional
        Also write a take folder with a ``heldout/`` camera (calibration, images, background).

    Returns
    -------
    dict
        ``joints (F,16,3)``, ``labels (F,X,Y,Z)``, ``rgb``, ``surface``, ``cams``, ``heldout``, ``grid``.
    """
    path = Path(path)
    not_done = not_done or {}
    cams = cameras(n_cameras)
    held = cameras(1, names=["held"], offset_deg=45.0)[0]
    frames = np.arange(n_frames)
    time = frames / fps
    J, LAB, RGB, SURF, ROTV = [], [], [], [], []
    for t in frames:
        jp, world, local = pose(int(t), root_shift)
        lab, rgb = body_voxels(jp, grid)
        occ = lab > 0
        surf = occ & ~ndimage.binary_erosion(occ, border_value=0)
        rgb = rgb * surf[..., None]
        J.append(jp)
        LAB.append(lab)
        RGB.append(rgb)
        SURF.append(surf)
        ROTV.append(np.array([Rotation.from_matrix(local[p]).as_rotvec() for p in PARTS]))
    J, LAB, RGB, SURF, ROTV = map(np.array, (J, LAB, RGB, SURF, ROTV))
    occ_all = LAB > 0
    bgs = np.array([background(c, i) for i, c in enumerate(cams)])
    imgs = np.zeros((n_frames, len(cams)) + bgs.shape[1:], np.uint8)
    masks = np.zeros(imgs.shape[:-1], bool)
    base = np.array([COLOUR[p] for p in PARTS], np.uint8)

    def fill_colours(t: int) -> tuple[np.ndarray, np.ndarray]:
        idx = np.nonzero(occ_all[t])
        pts = grid.centres(np.stack(idx, 1))
        cols = RGB[t][idx]
        interior = ~SURF[t][idx]
        cols[interior] = base[LAB[t][idx][interior] - 1]
        return pts, cols

    for t in frames:
        pts, cols = fill_colours(int(t))
        for c, cam in enumerate(cams):
            imgs[t, c], masks[t, c] = draw(cam, pts, cols, grid.voxel, bgs[c])

    coords_vox = {"x": grid.axis(0), "y": grid.axis(1), "z": grid.axis(2)}
    fcoords = {"frame": frames, "time": ("frame", time)}

    def done_flags(g: str) -> np.ndarray:
        d = np.ones(n_frames, bool)
        d[[f for f in not_done.get(g, []) if f < n_frames]] = False
        return d

    def poison(g: str, arr: np.ndarray) -> np.ndarray:
        """Frames not done hold plausible but wrong data (as a crashed writer could leave)."""
        arr = arr.copy()
        for f in not_done.get(g, []):
            arr[f] = np.roll(arr[f], 3, axis=0)
        return arr

    root = zarr.open_group(str(path), mode="w")
    root.attrs.update({"format": "dancestream-store/1", "fps": float(fps), "n_frames": int(n_frames),
                       "grid": grid.to_dict(), "cameras": [c.name for c in cams]})
    dsets: dict[str, xr.Dataset] = {}
    if "frames" in groups:
        ds = xr.Dataset(
            {
                "image": (("frame", "camera", "row", "col", "channel"), imgs),
                "background": (("camera", "row", "col", "channel"), bgs),
                "K": (("camera", "i", "j"), np.array([c.K for c in cams])),
                "dist": (("camera", "coef"), np.array([c.dist for c in cams])),
                "R": (("camera", "i", "j"), np.array([c.R for c in cams])),
                "T": (("camera", "i"), np.array([c.T for c in cams])),
                "done": ("frame", done_flags("frames")),
            },
            coords={**fcoords, "camera": _obj(c.name for c in cams), "channel": _obj("rgb")},
        )
        dsets["frames"] = ds
    if "silhouettes" in groups:
        dsets["silhouettes"] = xr.Dataset(
            {"mask": (("frame", "camera", "row", "col"), masks), "done": ("frame", done_flags("silhouettes"))},
            coords={**fcoords, "camera": _obj(c.name for c in cams)},
        )
    if "hull" in groups:
        dsets["hull"] = xr.Dataset(
            {"occupancy": (("frame", "x", "y", "z"), poison("hull", occ_all)), "done": ("frame", done_flags("hull"))},
            coords={**fcoords, **coords_vox},
        )
    if "colour" in groups:
        dsets["colour"] = xr.Dataset(
            {"rgb": (("frame", "x", "y", "z", "channel"), poison("colour", RGB)),
             "surface": (("frame", "x", "y", "z"), poison("colour", SURF)), "done": ("frame", done_flags("colour"))},
            coords={**fcoords, **coords_vox, "channel": _obj("rgb")},
        )
    if "labels" in groups:
        la = label_attrs()
        dsets["labels"] = xr.Dataset(
            {"provisional": (("frame", "x", "y", "z"), poison("labels", LAB), la),
             "part": (("frame", "x", "y", "z"), poison("labels", LAB), la), "done": ("frame", done_flags("labels"))},
            coords={**fcoords, **coords_vox},
        )
    if "pose" in groups:
        score = np.full((n_frames, len(PARTS)), 0.9)
        score[-1, PARTS.index("L-Thigh")] = 0.3  # a failure to mark in the plots
        jpos = J.copy()
        for f in not_done.get("pose", []):
            jpos[f] += 0.5
        dsets["pose"] = xr.Dataset(
            {"joint_position": (("frame", "joint", "xyz"), jpos, {"units": "m"}),
             "joint_angle": (("frame", "part", "xyz"), ROTV, {"units": "rad"}),
             "fit_score": (("frame", "part"), score), "reseeded": (("frame", "part"), (score < 0.5).astype(np.uint8)),
             "done": ("frame", done_flags("pose"))},
            coords={**fcoords, "joint": _obj(JOINTS), "part": _obj(PARTS), "xyz": _obj("xyz")},
        )
    if "model" in groups:
        j0 = {n: J[0][i] for i, n in enumerate(JOINTS)}
        dsets["model"] = xr.Dataset(
            {"joint": (("part", "xyz"), np.array([j0[BONES[p][0]] for p in PARTS])),
             "bone": (("part", "xyz"), np.array([j0[BONES[p][1]] - j0[BONES[p][0]] for p in PARTS])),
             "volume_ratio": (("part",), np.bincount(LAB[0].ravel(), minlength=12)[1:] / occ_all[0].sum())},
            coords={"part": _obj(PARTS), "xyz": _obj("xyz")},
        )
    for g, ds in dsets.items():
        ds.to_zarr(str(path), group=g, mode="w", encoding=_enc(ds), consolidated=False)

    if take_dir is not None:
        take_dir = Path(take_dir)
        write_calibration(take_dir, cams)
        hd = take_dir / "heldout"
        write_calibration(hd, [held])
        hbg = background(held, 99)
        (hd / "background").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(hd / "background" / "held.jpg"), cv2.cvtColor(hbg, cv2.COLOR_RGB2BGR))
        (hd / "images" / "held").mkdir(parents=True, exist_ok=True)
        for t in frames:
            pts, cols = fill_colours(int(t))
            img, _ = draw(held, pts, cols, grid.voxel, hbg)
            cv2.imwrite(str(hd / "images" / "held" / f"{t:06d}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 95])
    return {"joints": J, "labels": LAB, "rgb": RGB, "surface": SURF, "cams": cams, "heldout": held, "grid": grid,
            "rotvec": ROTV, "masks": masks, "images": imgs}


def write_take(take_dir: Path, n_frames: int = 3, n_cameras: int = 4, width: int = 160, height: int = 120,
               grid: Grid = GRID) -> Path:
    """A take folder in the EasyMocap layout (DESIGN section 2) of the capsule body, PNG images."""
    take_dir = Path(take_dir)
    cams = cameras(n_cameras, width, height)
    write_calibration(take_dir, cams)
    base = np.array([COLOUR[p] for p in PARTS], np.uint8)
    (take_dir / "background").mkdir(parents=True, exist_ok=True)
    bgs = [background(c, i) for i, c in enumerate(cams)]
    for c, bg in zip(cams, bgs):
        cv2.imwrite(str(take_dir / "background" / f"{c.name}.png"), cv2.cvtColor(bg, cv2.COLOR_RGB2BGR))
        (take_dir / "images" / c.name).mkdir(parents=True, exist_ok=True)
    for t in range(n_frames):
        lab, _ = body_voxels(pose(t)[0], grid)
        idx = np.nonzero(lab)
        pts = grid.centres(np.stack(idx, 1))
        cols = base[lab[idx] - 1]
        for c, bg in zip(cams, bgs):
            img, _ = draw(c, pts, cols, grid.voxel, bg)
            cv2.imwrite(str(take_dir / "images" / c.name / f"{t:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return take_dir
