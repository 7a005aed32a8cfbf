"""Pictures of a store, drawn with OpenCV only: the per-frame sheet and the plots over time.

* :func:`write_sheet` -- the input views with silhouette outlines, the coloured hull and the
  part labels from two virtual viewpoints, the fitted skeleton over all of them, a legend.
* :func:`write_plots` -- joint trajectories, per-part volume ratios and fit scores over time,
  with failures (fit score under a threshold) marked.

Both work with whatever groups a store has: a panel whose group is missing or not done at that
frame says so instead of failing. All images are RGB in memory and written as PNG.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

import dancestream.query  # noqa: F401  (registers the .dance accessor)
from dancestream.errors import StoreError
from dancestream.model.skeleton import BONES, JOINTS, PARTS

#: One RGB colour per part (label 1..11), distinct and readable on dark and light grounds.
PART_COLOURS: dict[str, tuple[int, int, int]] = {
    "Head": (255, 215, 0),
    "Body": (230, 25, 75),
    "R-UpperArm": (0, 130, 200),
    "R-ForeArm": (70, 240, 240),
    "L-UpperArm": (60, 180, 75),
    "L-ForeArm": (170, 255, 120),
    "Waist": (245, 130, 48),
    "R-Thigh": (145, 30, 180),
    "R-Shin": (240, 50, 230),
    "L-Thigh": (128, 128, 0),
    "L-Shin": (250, 190, 212),
}
LABEL_LUT = np.array([(40, 40, 40)] + [PART_COLOURS[p] for p in PARTS], dtype=np.uint8)

#: Lines of the skeleton drawing: the bones, plus the shoulders and hips fixed in Body and Waist.
SKELETON_LINES: tuple[tuple[str, str], ...] = tuple(BONES.values()) + (
    ("neck", "r_shoulder"), ("neck", "l_shoulder"), ("pelvis", "r_hip"), ("pelvis", "l_hip"),
)

#: Part each joint is drawn in (the part whose bone starts there; pelvis ends the Waist).
JOINT_PART: dict[str, str] = {**{b[0]: p for p, b in BONES.items()}, "pelvis": "Waist",
                              "r_wrist": "R-ForeArm", "l_wrist": "L-ForeArm", "r_ankle": "R-Shin", "l_ankle": "L-Shin"}

FONT = cv2.FONT_HERSHEY_SIMPLEX
WHITE, BLACK, GREY, RED, ORANGE = (255, 255, 255), (0, 0, 0), (120, 120, 120), (220, 30, 30), (240, 140, 0)


def write_png(image: np.ndarray, out: Path) -> Path:
    """Write an RGB image as PNG (creating folders)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise StoreError(f"{out}: could not write the image")
    return out


def text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.45, colour=WHITE, thick: int = 1,
         shadow: bool = True) -> None:
    """Anti-aliased text with a dark shadow for legibility."""
    x, y = int(org[0]), int(org[1])
    if shadow:
        cv2.putText(img, s, (x + 1, y + 1), FONT, scale, BLACK, thick, cv2.LINE_AA)
    cv2.putText(img, s, (x, y), FONT, scale, colour, thick, cv2.LINE_AA)


def placeholder(width: int, height: int, message: str) -> np.ndarray:
    img = np.full((height, width, 3), 30, np.uint8)
    (tw, th), _ = cv2.getTextSize(message, FONT, 0.45, 1)
    text(img, message, ((width - tw) // 2, (height + th) // 2), colour=(200, 200, 200))
    return img


def draw_skeleton(img: np.ndarray, camera, joints: np.ndarray, thickness: int = 2) -> np.ndarray:
    """Draw the 16 joints ``(16, 3)`` (order of JOINTS) projected by ``camera``, in place."""
    uv = camera.project(np.asarray(joints, float))
    pos = {j: uv[i] for i, j in enumerate(JOINTS)}
    for a, b in SKELETON_LINES:
        pa, pb = pos[a], pos[b]
        if np.isfinite(pa).all() and np.isfinite(pb).all():
            part = JOINT_PART.get(a, "Body") if (a, b) in BONES.values() else "Body"
            cv2.line(img, tuple(np.rint(pa).astype(int)), tuple(np.rint(pb).astype(int)), BLACK, thickness + 2, cv2.LINE_AA)
            cv2.line(img, tuple(np.rint(pa).astype(int)), tuple(np.rint(pb).astype(int)), PART_COLOURS[part], thickness, cv2.LINE_AA)
    for j, p in pos.items():
        if np.isfinite(p).all():
            cv2.circle(img, tuple(np.rint(p).astype(int)), thickness + 1, WHITE, -1, cv2.LINE_AA)
    return img


def draw_outline(img: np.ndarray, mask: np.ndarray, colour=(255, 255, 0), thickness: int = 1) -> np.ndarray:
    """Draw the outline of a boolean mask, in place."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, colour, thickness, cv2.LINE_AA)
    return img


def tile(panels: Sequence[np.ndarray], columns: int, pad: int = 4, bg: int = 15) -> np.ndarray:
    """Panels (resized to the first one's size) in a grid."""
    if not panels:
        return np.full((10, 10, 3), bg, np.uint8)
    h, w = panels[0].shape[:2]
    rows = math.ceil(len(panels) / columns)
    out = np.full((rows * (h + pad) + pad, columns * (w + pad) + pad, 3), bg, np.uint8)
    for k, p in enumerate(panels):
        if p.shape[:2] != (h, w):
            p = cv2.resize(p, (w, h), interpolation=cv2.INTER_AREA)
        r, c = divmod(k, columns)
        out[pad + r * (h + pad): pad + r * (h + pad) + h, pad + c * (w + pad): pad + c * (w + pad) + w] = p
    return out


def legend(width: int, items: Sequence[tuple[str, tuple[int, int, int]]], columns: int | None = None,
           title: str | None = None) -> np.ndarray:
    """A strip with coloured squares and names."""
    columns = columns or max(1, width // 150)
    rows = math.ceil(len(items) / columns)
    top = 26 if title else 6
    img = np.full((top + rows * 22 + 6, width, 3), 15, np.uint8)
    if title:
        text(img, title, (8, 18), 0.5)
    cw = width // columns
    for k, (name, col) in enumerate(items):
        r, c = divmod(k, columns)
        x, y = 8 + c * cw, top + r * 22
        cv2.rectangle(img, (x, y + 3), (x + 14, y + 17), col, -1)
        text(img, name, (x + 20, y + 15), 0.45, shadow=False)
    return img


# --------------------------------------------------------------------------- the sheet


def _joints(acc, frame: int) -> np.ndarray | None:
    if acc.has("pose", "joint_position") and acc.done("pose")[acc.index(frame)]:
        return acc.joint_positions(frame)
    return None


def input_views(tree, frame: int, joints: np.ndarray | None) -> list[np.ndarray]:
    """The input images of ``frame`` with silhouette outlines and the skeleton."""
    acc = tree.dance
    i = acc.index(frame)
    if not (acc.has("frames", "image") and acc.done("frames")[i]):
        return []
    cams = acc.cameras()
    images = np.asarray(acc.frame("frames", frame)["image"].values)
    masks = None
    if acc.has("silhouettes", "mask") and acc.done("silhouettes")[i]:
        masks = np.asarray(acc.frame("silhouettes", frame)["mask"].values).astype(bool)
    out = []
    for c, cam in enumerate(cams):
        img = np.ascontiguousarray(images[c])
        if masks is not None:
            draw_outline(img, masks[c])
        if joints is not None:
            draw_skeleton(img, cam, joints, 1)
        text(img, cam.name, (6, 16))
        out.append(img)
    return out


def voxel_views(tree, frame: int, joints: np.ndarray | None, width: int, height: int,
                azimuths: Sequence[float] = (-90.0, 0.0)) -> list[np.ndarray]:
    """The coloured hull (or the shaded hull) and the part labels from virtual viewpoints."""
    from dancestream.export.render import fit_camera, normals_from_occupancy, shade, splat

    acc = tree.dance
    i = acc.index(frame)
    has_vox = (acc.has("hull", "occupancy") and acc.done("hull")[i]) or (acc.has("labels") and acc.done("labels")[i])
    if not has_vox:
        return [placeholder(width, height, f"no hull at frame {frame}") for _ in range(2 * len(azimuths))]
    full = acc.voxels(frame)
    vox = full.select(full.surface)
    grid = acc.grid
    idx = grid.index(vox.points)
    occ = np.zeros(grid.shape, bool)
    occ[tuple(grid.index(full.points).T)] = True
    normals = normals_from_occupancy(occ, idx) if len(idx) else None
    colour_panels, label_panels = [], []
    for az in azimuths:
        cam = fit_camera(full.points, az, width, height, name=f"az{az:+.0f}")
        if vox.has_colour:
            img = splat(vox.points, vox.colours, vox.voxel, cam, (25, 25, 25)).image
            title = "colour"
        else:
            grey = shade(vox.points, np.full((len(vox.points), 3), 210.0), normals)
            img = splat(vox.points, grey, vox.voxel, cam, (25, 25, 25)).image
            title = "hull"
        if joints is not None:
            draw_skeleton(img, cam, joints, 1)
        text(img, f"{title}, az {az:+.0f}", (6, 16))
        colour_panels.append(img)
        if vox.has_labels:
            cols = shade(vox.points, LABEL_LUT[vox.labels].astype(float), normals)
            img = splat(vox.points, cols, vox.voxel, cam, (25, 25, 25)).image
            if joints is not None:
                draw_skeleton(img, cam, joints, 1)
            text(img, f"labels, az {az:+.0f}", (6, 16))
        else:
            img = placeholder(width, height, f"no labels at frame {frame}")
        label_panels.append(img)
    return colour_panels + label_panels


def sheet(tree, frame: int, columns: int = 4) -> np.ndarray:
    """The sheet of one frame as an RGB image (see :func:`write_sheet`)."""
    acc = tree.dance
    i = acc.index(frame)
    done = [g for g in ("frames", "silhouettes", "hull", "colour", "labels", "pose") if acc.done(g)[i]]
    if not done:
        raise StoreError(f"frame {frame} is not done for any group (nothing to show)")
    joints = _joints(acc, frame)
    views = input_views(tree, frame, joints)
    if views:
        h, w = views[0].shape[:2]
    else:
        cams = acc.cameras() if acc.has("frames", "K") else []
        w, h = (cams[0].width, cams[0].height) if cams else (320, 240)
    vw, vh = max(h, 200) * 3 // 4, max(h, 200)  # portrait panels for the standing dancer
    rows = []
    if views:
        rows.append(tile([cv2.resize(v, (int(vh * w / h), vh)) for v in views], min(columns, len(views))))
    rows.append(tile(voxel_views(tree, frame, joints, vw, vh), 4))
    width = max(r.shape[1] for r in rows)
    t = acc.frames[i] / acc.fps
    head = np.full((30, width, 3), 15, np.uint8)
    text(head, f"frame {frame}  (t = {t:.2f} s)   done: {', '.join(done)}", (8, 21), 0.55)
    leg = legend(width, [(p, PART_COLOURS[p]) for p in PARTS] + [("silhouette", (255, 255, 0))], title="parts")
    body = [head] + rows + [leg]
    return np.concatenate([np.pad(b, ((0, 0), (0, width - b.shape[1]), (0, 0)), constant_values=15) for b in body], axis=0)


def write_sheet(tree, frame: int, out: Path) -> Path:
    """Write the sheet of ``frame`` as a PNG; returns its path.

    Input views with silhouette outlines and the skeleton; the coloured hull and the part labels
    from two virtual viewpoints with the skeleton; a legend of part colours. Panels whose groups
    are missing at that frame say so.
    """
    return write_png(sheet(tree, int(frame)), out)


# --------------------------------------------------------------------------- plots


def nice_ticks(lo: float, hi: float, n: int = 5, integer: bool = False) -> np.ndarray:
    """Round tick values covering ``[lo, hi]`` (whole numbers only with ``integer``)."""
    if not np.isfinite(lo) or not np.isfinite(hi):
        return np.array([0.0, 1.0])
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw)
    if integer:
        step = max(1.0, float(round(step))) if step >= 1 else 1.0
    return np.arange(math.floor(lo / step) * step, math.ceil(hi / step - 1e-9) * step + step * 0.5, step)


class Axes:
    """A minimal line plot on an OpenCV canvas (RGB)."""

    def __init__(self, width: int, height: int, title: str, xlabel: str, ylabel: str, xlim, ylim):
        self.img = np.full((height, width, 3), 250, np.uint8)
        self.l, self.r, self.t, self.b = 58, width - 12, 26, height - 36
        self.integer_x = xlabel == "frame"
        xt, yt = nice_ticks(*xlim, integer=self.integer_x), nice_ticks(*ylim)
        self.xlim = (min(xlim[0], xt[0]), max(xlim[1], xt[-1])) if xlim[1] > xlim[0] else (xlim[0] - 0.5, xlim[0] + 0.5)
        self.ylim = (yt[0], yt[-1])
        cv2.rectangle(self.img, (self.l, self.t), (self.r, self.b), (60, 60, 60), 1)
        for v in yt:
            y = self._y(v)
            cv2.line(self.img, (self.l, y), (self.r, y), (225, 225, 225), 1)
            s = f"{v:g}"
            (tw, _), _ = cv2.getTextSize(s, FONT, 0.38, 1)
            cv2.putText(self.img, s, (self.l - tw - 4, y + 4), FONT, 0.38, (40, 40, 40), 1, cv2.LINE_AA)
        for v in nice_ticks(*self.xlim, integer=self.integer_x):
            if self.xlim[0] - 1e-9 <= v <= self.xlim[1] + 1e-9:
                x = self._x(v)
                cv2.line(self.img, (x, self.b), (x, self.b + 4), (60, 60, 60), 1)
                s = f"{v:g}"
                (tw, _), _ = cv2.getTextSize(s, FONT, 0.38, 1)
                cv2.putText(self.img, s, (x - tw // 2, self.b + 16), FONT, 0.38, (40, 40, 40), 1, cv2.LINE_AA)
        cv2.putText(self.img, title, (self.l, 18), FONT, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
        (tw, _), _ = cv2.getTextSize(xlabel, FONT, 0.4, 1)
        cv2.putText(self.img, xlabel, ((self.l + self.r - tw) // 2, height - 6), FONT, 0.4, (40, 40, 40), 1, cv2.LINE_AA)
        cv2.putText(self.img, ylabel, (4, 18), FONT, 0.38, (40, 40, 40), 1, cv2.LINE_AA)

    def _x(self, v):
        return np.rint(self.l + (np.asarray(v, float) - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (self.r - self.l)).astype(int)

    def _y(self, v):
        return np.rint(self.b - (np.asarray(v, float) - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * (self.b - self.t)).astype(int)

    def line(self, x, y, colour, thickness: int = 1) -> None:
        """A polyline, broken at NaNs; single valid points become dots."""
        x, y = np.asarray(x, float), np.clip(np.asarray(y, float), self.ylim[0], self.ylim[1])
        ok = np.isfinite(x) & np.isfinite(y)
        runs = np.split(np.arange(len(x)), np.flatnonzero(np.diff(ok.astype(int)) != 0) + 1)
        for run in runs:
            if len(run) and ok[run[0]]:
                pts = np.stack([self._x(x[run]), self._y(y[run])], axis=1).astype(np.int32)
                if len(pts) == 1:
                    cv2.circle(self.img, tuple(pts[0]), 2, colour, -1, cv2.LINE_AA)
                else:
                    cv2.polylines(self.img, [pts], False, colour, thickness, cv2.LINE_AA)

    def hline(self, y: float, colour, dash: int = 6) -> None:
        yy = int(self._y(y))
        for x in range(self.l, self.r, 2 * dash):
            cv2.line(self.img, (x, yy), (min(x + dash, self.r), yy), colour, 1, cv2.LINE_AA)

    def vband(self, x0: float, x1: float, colour) -> None:
        a, b = int(self._x(x0)), int(self._x(x1))
        over = self.img.copy()
        cv2.rectangle(over, (max(a, self.l), self.t + 1), (min(max(b, a + 2), self.r), self.b - 1), colour, -1)
        self.img[:] = cv2.addWeighted(over, 0.25, self.img, 0.75, 0)

    def crosses(self, x, y, colour, size: int = 4) -> None:
        for xi, yi in zip(self._x(x), self._y(np.clip(y, self.ylim[0], self.ylim[1]))):
            cv2.line(self.img, (xi - size, yi - size), (xi + size, yi + size), colour, 2, cv2.LINE_AA)
            cv2.line(self.img, (xi - size, yi + size), (xi + size, yi - size), colour, 2, cv2.LINE_AA)


def _range(a: np.ndarray, pad: float = 0.05, fallback=(0.0, 1.0)) -> tuple[float, float]:
    v = a[np.isfinite(a)]
    if v.size == 0:
        return fallback
    lo, hi = float(v.min()), float(v.max())
    d = (hi - lo) or max(abs(hi), 1.0) * 0.1
    return lo - pad * d, hi + pad * d


def hull_volume(tree) -> np.ndarray:
    """Hull volume per frame (m^3), NaN on frames whose hull is not done."""
    acc = tree.dance
    out = np.full(len(acc.frames), np.nan)
    occ = tree["hull"]["occupancy"]
    for i in np.flatnonzero(acc.done("hull")):
        out[i] = float(np.count_nonzero(occ.isel(frame=int(i)).values)) * acc.grid.voxel**3
    return out


def plots(tree, threshold: float = 0.5, width: int = 560, height: int = 300) -> np.ndarray:
    """The plots over time as an RGB image (see :func:`write_plots`)."""
    acc = tree.dance
    frames = acc.frames
    xlim = (float(frames.min()), float(max(frames.max(), frames.min() + 1)))
    panels = []
    if acc.has("pose", "joint_position") and acc.done("pose").any():
        traj = np.asarray(acc.trajectories().values)  # (F, 16, 3)
        for a, name in enumerate("xyz"):
            ax = Axes(width, height, f"joint trajectories: {name}", "frame", "m", xlim, _range(traj[:, :, a]))
            for j, jn in enumerate(JOINTS):
                ax.line(frames, traj[:, j, a], PART_COLOURS[JOINT_PART[jn]], 1)
            panels.append(ax.img)
    else:
        panels += [placeholder(width, height, "no pose: joint trajectories unavailable")]
    fails = None
    if acc.has("pose", "fit_score") and acc.done("pose").any():
        fs = np.asarray(acc.fit_scores().values)
        fails = fs < threshold
    if acc.has("labels") and acc.done("labels").any():
        vr = np.asarray(acc.volume_ratio().values)
        lo, hi = _range(vr, fallback=(0.5, 1.5))
        ax = Axes(width, height, "volume share / share at first frame", "frame", "ratio", xlim, (min(lo, 0.8), max(hi, 1.2)))
        ax.hline(1.0, GREY)
        for k, p in enumerate(PARTS):
            ax.line(frames, vr[:, k], PART_COLOURS[p], 2)
        panels.append(ax.img)
    elif acc.has("hull", "occupancy") and acc.done("hull").any():
        vol = hull_volume(tree)
        ax = Axes(width, height, "hull volume (no labels yet)", "frame", "litres", xlim, _range(vol * 1e3))
        ax.line(frames, vol * 1e3, (60, 60, 60), 2)
        panels.append(ax.img)
    else:
        panels.append(placeholder(width, height, "no labels: volume ratios unavailable"))
    if fails is not None:
        ax = Axes(width, height, f"fit score (failures: < {threshold:g}, marked x)", "frame", "score", xlim, (0.0, 1.0))
        bad_frames = frames[np.nan_to_num(fails, nan=0).astype(bool).any(axis=1)]
        for f in bad_frames:
            ax.vband(f - 0.5, f + 0.5, RED)
        ax.hline(threshold, RED)
        for k, p in enumerate(PARTS):
            ax.line(frames, fs[:, k], PART_COLOURS[p], 2)
        fk = np.argwhere(fails)
        if len(fk):
            ax.crosses(frames[fk[:, 0]], fs[fk[:, 0], fk[:, 1]], RED)
        if acc.has("pose", "reseeded"):
            rs = np.asarray(tree["pose"]["reseeded"].values) > 0
            rs &= acc.done("pose")[:, None]
            for fi, k in np.argwhere(rs):
                x, y = int(ax._x(frames[fi])), int(ax._y(np.clip(np.nan_to_num(fs[fi, k]), 0, 1)))
                tri = np.array([[x, y - 6], [x - 5, y + 4], [x + 5, y + 4]], np.int32)
                cv2.polylines(ax.img, [tri], True, ORANGE, 2, cv2.LINE_AA)
            if rs.any():
                text(ax.img, "triangle: part re-seeded", (ax.r - 190, ax.t + 16), 0.4, ORANGE, shadow=False)
        panels.append(ax.img)
        n_bad = int(fails.any(axis=1).sum())
        first = {p: int(frames[np.argmax(fails[:, k])]) for k, p in enumerate(PARTS) if fails[:, k].any()}
        summary = f"{n_bad} frame(s) with a failed part" + (": " + ", ".join(f"{p} from {f}" for p, f in first.items()) if first else "")
    else:
        panels.append(placeholder(width, height, "no pose: fit scores unavailable"))
        summary = "no fit scores"
    leg = legend(width, [(p, PART_COLOURS[p]) for p in PARTS], columns=3, title="parts (joints in the colour of their part)")
    note = np.full((height - leg.shape[0], width, 3), 15, np.uint8) if leg.shape[0] < height else None
    cell = leg if note is None else np.concatenate([leg, note])[:height]
    text(cell, summary[:80], (8, height - 12), 0.42, RED if fails is not None and fails.any() else WHITE)
    panels.append(cell)
    return tile(panels, 2)


def write_plots(tree, out: Path, threshold: float = 0.5) -> Path:
    """Write the plots over time as a PNG; returns its path.

    Joint trajectories (x, y, z per joint), each part's volume share relative to its share at
    the first done frame, and fit scores with failures (score < ``threshold``) marked.
    """
    return write_png(plots(tree, threshold), out)
