"""Reading a store: open it as a DataTree and select by frame and body part.

``dancestream.open(store)`` returns the store as an :class:`xarray.DataTree` with the ``.dance``
accessor registered::

    tree = dancestream.open("storage/take.zarr")
    arm = tree.dance.part("L-ForeArm", frame=10)     # PartVoxels: points (N, 3), colours (N, 3)
    vol = tree.dance.volume()                          # DataArray (frame, part), m^3
    cen = tree.dance.centroid()                        # DataArray (frame, part, xyz), m

Every read honours the groups' ``done`` flags (DESIGN section 4): a frame that is not done for a
group is an error when asked for directly, and NaN in quantities over time. Reads are lazy: one
frame of one variable is read with ``isel(frame=i)``, never the whole store.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np
import xarray as xr

from dancestream.errors import StoreError
from dancestream.grid import Grid
from dancestream.model.skeleton import JOINTS, PARTS, label_of

#: Groups with a leading ``frame`` dimension and a ``done`` flag.
FRAME_GROUPS: tuple[str, ...] = ("frames", "silhouettes", "hull", "colour", "labels", "pose")


def _store_arg(store: Any) -> Any:
    return str(store) if hasattr(store, "__fspath__") else store


def open_store(store: Any, **kwargs: Any) -> xr.DataTree:
    """Open a dancestream store as a lazily loaded :class:`xarray.DataTree`.

    Parameters
    ----------
    store : str or path-like
        Local path or any fsspec URL zarr accepts.
    **kwargs
        Passed to :func:`xarray.open_datatree` (``engine="zarr"`` is the default).

    Returns
    -------
    xarray.DataTree
        With the ``.dance`` accessor (:class:`DanceAccessor`).

    Raises
    ------
    StoreError
        When the path is not a readable Zarr store.
    """
    kwargs.setdefault("engine", "zarr")
    kwargs.setdefault("consolidated", False)
    path = _store_arg(store)
    if isinstance(path, str) and "://" not in path:
        from pathlib import Path

        if not Path(path).exists():
            raise StoreError(f"{path}: no such store")
    try:
        tree = xr.open_datatree(path, **kwargs)
    except (FileNotFoundError, KeyError, ValueError, OSError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise StoreError(f"{path}: not a readable Zarr store ({first})") from None
    if not any(g in tree.children for g in FRAME_GROUPS):
        raise StoreError(f"{path}: not a dancestream store (no groups among {', '.join(FRAME_GROUPS)})")
    return tree


def cameras_from_tree(tree: xr.DataTree) -> list:
    """The calibrated cameras stored in ``frames`` (K, dist, R, T; image size from ``frames/image``).

    This is the one place that knows the names of the calibration variables.
    """
    from dancestream.take.calibration import Camera

    if "frames" not in tree.children:
        raise StoreError("store has no 'frames' group: no cameras")
    fr = tree["frames"].to_dataset()
    missing = [k for k in ("K", "dist", "R", "T") if k not in fr]
    if missing:
        raise StoreError(f"frames group lacks calibration variables {', '.join(missing)}")
    if "image" in fr:
        h, w = int(fr.sizes["row"]), int(fr.sizes["col"])
    elif "background" in fr:
        h, w = (int(s) for s in fr["background"].shape[1:3])
    else:
        h, w = 240, 320
    names = [str(n) for n in fr["camera"].values]
    K, dist, R, T = (np.asarray(fr[k].values, dtype=np.float64) for k in ("K", "dist", "R", "T"))
    return [Camera(n, K[i], dist[i], R[i], T[i], w, h) for i, n in enumerate(names)]


def grid_from_tree(tree: xr.DataTree) -> Grid:
    """The voxel grid, from the ``x``, ``y``, ``z`` voxel-centre coordinates (or the root ``grid`` attr)."""
    for g in ("hull", "colour", "labels"):
        if g in tree.children:
            ds = tree[g].to_dataset()
            if all(a in ds.coords for a in "xyz"):
                ax = [np.asarray(ds[a].values, dtype=np.float64) for a in "xyz"]
                v = float(ax[0][1] - ax[0][0]) if len(ax[0]) > 1 else float(tree.attrs.get("grid", {}).get("voxel", 0.01))
                lo = tuple(float(a[0] - v / 2) for a in ax)
                hi = tuple(float(a[-1] + v / 2) for a in ax)
                return Grid(lo, hi, v)  # type: ignore[arg-type]
    if "grid" in tree.attrs:
        return Grid.from_dict(tree.attrs["grid"])
    raise StoreError("store has no voxel groups (hull, colour, labels) and no 'grid' attribute")


@dataclass
class PartVoxels:
    """The voxels of one part at one frame.

    Attributes
    ----------
    part : str
    frame : int
    points : (N, 3) float64
        Centres (world metres) of *all* the part's voxels (interior included).
    surface : (N,) bool
        Which of them are surface voxels, the only voxels whose colour was observed.
    colours : (N, 3) uint8
        RGB: ``colour/rgb`` on surface voxels; interior voxels take the colour of the nearest
        surface voxel of the same part (zeros when the frame has no colour).
    voxel : float
        Voxel edge length (m).
    """

    part: str
    frame: int
    points: np.ndarray
    surface: np.ndarray
    colours: np.ndarray
    voxel: float

    @property
    def volume(self) -> float:
        """Volume in m^3 (voxel count times voxel volume)."""
        return float(len(self.points) * self.voxel**3)

    @property
    def centroid(self) -> np.ndarray:
        """Mean voxel centre (3,), NaN when the part is empty."""
        return self.points.mean(axis=0) if len(self.points) else np.full(3, np.nan)

    def to_dataset(self) -> xr.Dataset:
        """As an :class:`xarray.Dataset` along a ``voxel`` dimension (``position``, ``colour``, ``surface``)."""
        return xr.Dataset(
            {"position": (("voxel", "xyz"), self.points, {"units": "m"}),
             "colour": (("voxel", "channel"), self.colours),
             "surface": (("voxel",), self.surface)},
            coords={"xyz": np.array(["x", "y", "z"], dtype=object), "channel": np.array(["r", "g", "b"], dtype=object)},
            attrs={"part": self.part, "frame": self.frame, "voxel_size_m": self.voxel},
        )


@dataclass
class FrameVoxels:
    """All occupied voxels of one frame: centres, labels (0 where unlabelled), surface flags, colours."""

    frame: int
    points: np.ndarray
    labels: np.ndarray
    surface: np.ndarray
    colours: np.ndarray
    voxel: float
    has_colour: bool
    has_labels: bool

    def select(self, keep: np.ndarray) -> "FrameVoxels":
        return FrameVoxels(self.frame, self.points[keep], self.labels[keep], self.surface[keep], self.colours[keep],
                           self.voxel, self.has_colour, self.has_labels)


def _fill_interior(points: np.ndarray, surface: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """Interior voxels take the colour of their nearest surface voxel."""
    from scipy.spatial import cKDTree

    out = colours.copy()
    if surface.all() or not surface.any():
        return out
    _, idx = cKDTree(points[surface]).query(points[~surface])
    out[~surface] = colours[surface][idx]
    return out


def _surface_of(occ: np.ndarray) -> np.ndarray:
    """Occupied voxels with an empty 6-neighbour (the grid border counts as empty)."""
    from scipy import ndimage

    return occ & ~ndimage.binary_erosion(occ, border_value=0)


def parse_frames(spec: str | None, frames: np.ndarray) -> np.ndarray:
    """Frames selected by ``"a:b"`` (half-open, like Python), ``"a:b:s"``, ``"n"`` or ``None`` (all)."""
    if spec is None or spec == "" or spec == ":":
        return frames
    try:
        if ":" in spec:
            parts = [int(p) if p.strip() else None for p in spec.split(":")]
            sl = slice(*parts)
            lo = frames.min() if sl.start is None else sl.start
            hi = frames.max() + 1 if sl.stop is None else sl.stop
            step = sl.step or 1
            sel = np.arange(lo, hi, step)
        else:
            sel = np.array([int(spec)])
    except ValueError:
        raise StoreError(f"frames {spec!r}: expected 'a:b', 'a:b:step' or a frame number") from None
    sel = sel[np.isin(sel, frames)]
    if len(sel) == 0:
        raise StoreError(f"frames {spec!r} select nothing; the store has frames {frames.min()}..{frames.max()}")
    return sel


def _ranges(frames: Iterable[int]) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"``."""
    fs = sorted(int(f) for f in frames)
    if not fs:
        return "none"
    out, start, prev = [], fs[0], fs[0]
    for f in fs[1:] + [None]:  # type: ignore[list-item]
        if f is not None and f == prev + 1:
            prev = f
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if f is not None:
            start = prev = f
    return ", ".join(out)


@xr.register_datatree_accessor("dance")
class DanceAccessor:
    """``tree.dance``: frame- and part-wise access to a dancestream store."""

    parts: tuple[str, ...] = PARTS
    joints: tuple[str, ...] = JOINTS

    def __init__(self, tree: xr.DataTree) -> None:
        self._tree = tree
        self._grid: Grid | None = None

    # ----------------------------------------------------------------- basics
    @property
    def tree(self) -> xr.DataTree:
        return self._tree

    @property
    def groups(self) -> list[str]:
        """Names of the groups present in the store."""
        return list(self._tree.children)

    def has(self, group: str, var: str | None = None) -> bool:
        """Whether ``group`` (and ``group/var``) exists."""
        if group not in self._tree.children:
            return False
        return var is None or var in self._tree[group].to_dataset(inherit=False).variables

    @property
    def frames(self) -> np.ndarray:
        """All frame numbers of the take (from the first per-frame group present)."""
        for g in FRAME_GROUPS:
            if g in self._tree.children and "frame" in self._tree[g].to_dataset().coords:
                return np.asarray(self._tree[g]["frame"].values, dtype=np.int64)
        raise StoreError("store has no per-frame group")

    @property
    def fps(self) -> float:
        """Frame rate (root attribute ``fps``; from the ``time`` coordinate otherwise, else 25)."""
        if "fps" in self._tree.attrs:
            return float(self._tree.attrs["fps"])
        for g in FRAME_GROUPS:
            if g in self._tree.children and "time" in self._tree[g].to_dataset().coords:
                t = np.asarray(self._tree[g]["time"].values, dtype=float)
                if len(t) > 1 and t[1] > t[0]:
                    return float(1.0 / (t[1] - t[0]))
        return 25.0

    @property
    def grid(self) -> Grid:
        if self._grid is None:
            self._grid = grid_from_tree(self._tree)
        return self._grid

    def cameras(self) -> list:
        """The input cameras (:func:`cameras_from_tree`)."""
        return cameras_from_tree(self._tree)

    def done(self, group: str) -> np.ndarray:
        """Done flags ``(n_frames,)`` of ``group``; all False when the group is absent."""
        n = len(self.frames)
        if group not in self._tree.children or "done" not in self._tree[group].to_dataset(inherit=False):
            return np.zeros(n, dtype=bool)
        return np.asarray(self._tree[group]["done"].values, dtype=bool)

    def done_frames(self, group: str) -> np.ndarray:
        """Frame numbers done for ``group``."""
        return self.frames[self.done(group)]

    def index(self, frame: int, group: str | None = None) -> int:
        """Position of ``frame`` along the frame dimension, checking range and (optionally) done.

        Raises
        ------
        StoreError
            When the frame does not exist, or is not done for ``group``; the message lists
            the frames that exist / are done.
        """
        frames = self.frames
        hit = np.flatnonzero(frames == int(frame))
        if len(hit) == 0:
            raise StoreError(f"frame {frame} is out of range; the store has frames {frames.min()}..{frames.max()}")
        i = int(hit[0])
        if group is not None:
            if group not in self._tree.children:
                raise StoreError(f"frame {frame}: the store has no '{group}' group (groups: {', '.join(self.groups)})")
            if not self.done(group)[i]:
                raise StoreError(f"frame {frame} is not done for '{group}' (done frames: {_ranges(self.done_frames(group))})")
        return i

    def frame(self, group: str, frame: int) -> xr.Dataset:
        """One done frame of ``group`` as a lazy Dataset (``isel(frame=i)``; nothing read yet)."""
        i = self.index(frame, group)
        return self._tree[group].to_dataset().isel(frame=i)

    def read(self, key: str, frame: int) -> np.ndarray:
        """One done frame of ``"group/var"`` as a numpy array (reads only that frame's chunks)."""
        group, var = key.split("/", 1)
        ds = self.frame(group, frame)
        if var not in ds:
            raise StoreError(f"frame {frame}: '{group}' has no variable '{var}' (has: {', '.join(map(str, ds.data_vars))})")
        return np.asarray(ds[var].values)

    def part_label(self, part: str) -> int:
        """Label value of a part name; :class:`StoreError` listing the part names otherwise."""
        try:
            return label_of(part)
        except KeyError:
            raise StoreError(f"unknown part {part!r}; parts are: {', '.join(PARTS)}") from None

    # ----------------------------------------------------------------- voxels
    def labels_group_var(self, labels: str = "part") -> str:
        if labels not in ("part", "provisional"):
            raise StoreError(f"labels must be 'part' or 'provisional', got {labels!r}")
        return f"labels/{labels}"

    def voxels(self, frame: int, labels: str | None = "part", surface_only: bool = False) -> FrameVoxels:
        """All occupied voxels of a frame (hull, with colours and labels where those are done).

        The occupancy is ``hull/occupancy``; when the hull is not done but labels are, the
        labelled voxels. Surface flags come from ``colour/surface`` when colour is done, else
        from the occupancy (voxels with an empty 6-neighbour). ``labels=None`` skips reading
        labels (all 0).
        """
        key = self.labels_group_var(labels or "part")
        i = self.index(frame)
        has_labels = labels is not None and self.has("labels", key.split("/")[1]) and bool(self.done("labels")[i])
        has_colour = self.has("colour", "rgb") and bool(self.done("colour")[i])
        lab = self.read(key, frame) if has_labels else None
        if self.has("hull", "occupancy") and self.done("hull")[i]:
            occ = self.read("hull/occupancy", frame).astype(bool)
        elif self.has("labels", key.split("/")[1]) and self.done("labels")[i]:
            lab = lab if lab is not None else self.read(key, frame)
            occ = lab > 0
        else:
            self.index(frame, "hull")  # raises the clear "not done" error
            raise AssertionError("unreachable")
        if has_colour:
            surf = self.read("colour/surface", frame).astype(bool) & occ
        else:
            surf = _surface_of(occ)
        mask = surf if surface_only else occ
        idx = np.nonzero(mask)
        points = self.grid.centres(np.stack(idx, axis=1)) if len(idx[0]) else np.zeros((0, 3))
        lv = lab[idx].astype(np.uint8) if (lab is not None and has_labels) else np.zeros(len(points), np.uint8)
        sv = surf[idx]
        if has_colour:
            rgb = self.frame("colour", frame)["rgb"]
            cols = np.asarray(rgb.values)[idx].astype(np.uint8)
        else:
            cols = np.zeros((len(points), 3), np.uint8)
        return FrameVoxels(int(frame), points, lv, sv, cols, self.grid.voxel, has_colour, has_labels)

    def part(self, part: str, frame: int, labels: str = "part") -> PartVoxels:
        """The voxels of ``part`` at ``frame``.

        Parameters
        ----------
        part : str
            One of :data:`dancestream.model.skeleton.PARTS`.
        frame : int
            Frame number; must be done for ``labels``.
        labels : {"part", "provisional"}
            Which label array to select by.

        Returns
        -------
        PartVoxels
            ``points`` are the centres of all the part's voxels; ``colours`` are observed only
            on ``surface`` voxels (interior voxels: colour of the nearest surface voxel).
        """
        lv = self.part_label(part)
        key = self.labels_group_var(labels)
        if not self.has("labels", key.split("/")[1]):
            raise StoreError(f"the store has no {key} (run the pipeline's labelling stages first)")
        self.index(frame, "labels")
        lab = self.read(key, frame)
        sel = lab == lv
        idx = np.nonzero(sel)
        points = self.grid.centres(np.stack(idx, axis=1)) if len(idx[0]) else np.zeros((0, 3))
        i = self.index(frame)
        if self.has("colour", "rgb") and self.done("colour")[i]:
            c = self.frame("colour", frame)
            surf = np.asarray(c["surface"].values)[idx].astype(bool)
            cols = np.asarray(c["rgb"].values)[idx].astype(np.uint8)
            cols[~surf] = 0
            cols = _fill_interior(points, surf, cols)
        else:
            surf = _surface_of(sel)[idx]
            cols = np.zeros((len(points), 3), np.uint8)
        return PartVoxels(part, int(frame), points, surf, cols, self.grid.voxel)

    # ----------------------------------------------------------------- over time
    def _selection(self, frames: Any) -> np.ndarray:
        """Positions along ``frame`` of a selection: None (all), ``"a:b"``, a slice or frame numbers."""
        all_frames = self.frames
        if frames is None:
            return np.arange(len(all_frames))
        if isinstance(frames, slice):
            frames = f"{'' if frames.start is None else frames.start}:{'' if frames.stop is None else frames.stop}" + (
                f":{frames.step}" if frames.step else "")
        if isinstance(frames, str):
            sel = parse_frames(frames, all_frames)
        else:
            sel = np.atleast_1d(np.asarray(frames, dtype=np.int64))
        return np.array([self.index(int(f)) for f in sel], dtype=np.int64)

    def _label_stats(self, labels: str, frames: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per selected frame and part: voxel counts ``(F, 11)``, coordinate sums ``(F, 11, 3)`` (voxel
        index units) and the frame positions; NaN where not done. Frames are read in a few threads
        (zarr decompression releases the GIL), one frame at a time each."""
        from concurrent.futures import ThreadPoolExecutor

        key = self.labels_group_var(labels)
        pos = self._selection(frames)
        counts = np.full((len(pos), len(PARTS)), np.nan)
        sums = np.full((len(pos), len(PARTS), 3), np.nan)
        if not self.has("labels", key.split("/")[1]):
            return counts, sums, pos
        done = self.done("labels")
        da = self._tree["labels"][key.split("/")[1]]
        n = len(PARTS) + 1

        def stats(i: int) -> tuple[np.ndarray, np.ndarray]:
            lab = np.asarray(da.isel(frame=int(i)).values)
            idx = np.nonzero(lab)
            lv = lab[idx].astype(np.int64)
            c = np.bincount(lv, minlength=n)[1:n]
            sm = np.stack([np.bincount(lv, weights=idx[a].astype(np.float64), minlength=n)[1:n] for a in range(3)], axis=1)
            return c, sm

        todo = [k for k, i in enumerate(pos) if done[i]]
        with ThreadPoolExecutor(max_workers=4) as ex:
            for k, (c, sm) in zip(todo, ex.map(stats, [int(pos[k]) for k in todo])):
                counts[k], sums[k] = c, sm
        return counts, sums, pos

    def _frame_coords(self, pos: np.ndarray) -> dict[str, Any]:
        frames = self.frames[pos]
        return {"frame": frames, "time": ("frame", frames / self.fps), "part": np.array(PARTS, dtype=object)}

    def volume(self, labels: str = "part", frames: Any = None) -> xr.DataArray:
        """Volume of each part over time, ``(frame, part)`` in m^3; NaN on frames not done.

        ``frames`` selects: None (all), ``"a:b"``, a slice of frame numbers or a list of them.
        """
        counts, _, pos = self._label_stats(labels, frames)
        return xr.DataArray(counts * self.grid.voxel**3, dims=("frame", "part"), coords=self._frame_coords(pos),
                            name="volume", attrs={"units": "m3", "long_name": f"part volume ({labels} labels)"})

    def volume_ratio(self, labels: str = "part", frames: Any = None) -> xr.DataArray:
        """Each part's share of the labelled volume, divided by its share at the first done frame
        of the selection.

        1.0 means the part kept its frame-0 proportion (constraint 2 of the method); NaN on
        frames not done.
        """
        v = self.volume(labels, frames)
        share = v / v.sum("part", min_count=1)
        ok = np.flatnonzero(np.isfinite(share.values).all(axis=1))
        if len(ok) == 0:
            return share.rename("volume_ratio")
        ref = share.isel(frame=int(ok[0]))
        out = share / ref.where(ref > 0)
        return out.rename("volume_ratio").assign_attrs(units="1", long_name="volume share / share at first done frame")

    def centroid(self, labels: str = "part", frames: Any = None) -> xr.DataArray:
        """Centroid of each part's voxels over time, ``(frame, part, xyz)`` in m; NaN on frames not done
        (and for parts without voxels)."""
        counts, sums, pos = self._label_stats(labels, frames)
        with np.errstate(invalid="ignore", divide="ignore"):
            idx = sums / counts[..., None]
        lo = np.asarray(self.grid.lo)
        cen = lo + (idx + 0.5) * self.grid.voxel
        coords = self._frame_coords(pos)
        coords["xyz"] = np.array(["x", "y", "z"], dtype=object)
        return xr.DataArray(cen, dims=("frame", "part", "xyz"), coords=coords, name="centroid",
                            attrs={"units": "m", "long_name": f"part centroid ({labels} labels)"})

    def joint_positions(self, frame: int) -> np.ndarray:
        """``pose/joint_position`` of a done frame, ``(16, 3)`` in the order of JOINTS."""
        return self.read("pose/joint_position", frame).astype(np.float64)

    def trajectories(self) -> xr.DataArray:
        """``pose/joint_position`` over time ``(frame, joint, xyz)``, NaN on frames not done."""
        if not self.has("pose", "joint_position"):
            raise StoreError("the store has no pose/joint_position (run the pipeline's fitting stage first)")
        jp = self._tree["pose"]["joint_position"].astype(np.float64)
        return jp.where(xr.DataArray(self.done("pose"), dims="frame"))

    def fit_scores(self) -> xr.DataArray:
        """``pose/fit_score`` over time ``(frame, part)``, NaN on frames not done."""
        if not self.has("pose", "fit_score"):
            raise StoreError("the store has no pose/fit_score (run the pipeline's fitting stage first)")
        fs = self._tree["pose"]["fit_score"].astype(np.float64)
        return fs.where(xr.DataArray(self.done("pose"), dims="frame"))
