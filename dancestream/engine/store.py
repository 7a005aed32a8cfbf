"""Every Zarr read and write of the engine: group templates, frame writes, done flags.

Layout (DESIGN section 4): one Zarr v3 store, one group per stage output, each an xarray
Dataset with a leading ``frame`` dimension and a ``done(frame)`` flag written after the data.
Templates are written once with xarray (lazy arrays, ``compute=False``); frames are then filled
by direct writes to the zarr arrays xarray created, one frame (= one chunk along ``frame``) at a
time, which is what ``to_zarr(region=...)`` does underneath, minus its per-call overhead.
"""
from __future__ import annotations

import hashlib
import json
from typing import Any, Iterable, Mapping

import dask.array as da
import numpy as np
import xarray as xr
import zarr
from zarr.codecs import ZstdCodec

from dancestream.engine.stage import Context, Var
from dancestream.errors import StoreError
from dancestream.grid import Grid
from dancestream.model.skeleton import JOINTS, PARTS

FORMAT = "dancestream-store/1"
VOXEL_CHUNK = 50
COMPRESSORS = [ZstdCodec(level=3)]


def store_path(store: Any) -> Any:
    """Normalise a store argument (path-like or fsspec URL string) for zarr/xarray."""
    return str(store) if hasattr(store, "__fspath__") else store


def open_group(store: Any, mode: str = "r") -> zarr.Group:
    """The root group, always from the real metadata (never a possibly stale consolidated copy)."""
    return zarr.open_group(store_path(store), mode=mode, use_consolidated=False)


def consolidate(store: Any) -> None:
    """Refresh the consolidated metadata, so plain ``xr.open_datatree(store)`` opens it fast."""
    import warnings

    with warnings.catch_warnings():  # "consolidated metadata is not part of the v3 spec (yet)"
        warnings.simplefilter("ignore", category=UserWarning)
        zarr.consolidate_metadata(store_path(store))


def open_root(store: Any, mode: str = "r") -> zarr.Group:
    """Open the store's root group; one-line :class:`StoreError` when it is not a store."""
    try:
        root = open_group(store, mode=mode)
    except (FileNotFoundError, zarr.errors.GroupNotFoundError, KeyError, ValueError) as e:
        raise StoreError(f"{store}: not a dancestream store ({type(e).__name__})") from None
    if root.attrs.get("format") != FORMAT:
        raise StoreError(f"{store}: not a dancestream store (no '{FORMAT}' format attribute)")
    return root


def fingerprint(obj: Any) -> str:
    """Stable short hash of a JSON-able object."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- coordinates


def _coords(ctx: Context, dims: Iterable[str]) -> dict[str, Any]:
    grid: Grid = ctx.grid
    known = {
        "camera": np.array(ctx.camera_names, dtype=object),
        "channel": np.array(["r", "g", "b"], dtype=object),
        "xyz": np.array(["x", "y", "z"], dtype=object),
        "joint": np.array(JOINTS, dtype=object),
        "part": np.array(PARTS, dtype=object),
        "x": grid.axis(0),
        "y": grid.axis(1),
        "z": grid.axis(2),
    }
    return {d: known[d] for d in dims if d in known}


def dim_sizes(ctx: Context, var: Var) -> tuple[int, ...]:
    h, w = ctx.image_size
    known = {
        "camera": len(ctx.cameras),
        "row": h,
        "col": w,
        "channel": 3,
        "xyz": 3,
        "joint": len(JOINTS),
        "part": len(PARTS),
        "x": ctx.grid.shape[0],
        "y": ctx.grid.shape[1],
        "z": ctx.grid.shape[2],
    }
    known.update(var.sizes)
    try:
        return tuple(int(known[d]) for d in var.dims)
    except KeyError as e:
        raise StoreError(f"dimension {e.args[0]!r} has no known size; declare it in Var.sizes") from None


def _chunks(var: Var, shape: tuple[int, ...]) -> tuple[int, ...]:
    out = []
    for d, n in zip(var.dims, shape):
        c = var.chunks.get(d, VOXEL_CHUNK if d in ("x", "y", "z") else n)
        out.append(max(1, min(int(c), n)))
    return tuple(out)


UNITS = {"x": "m", "y": "m", "z": "m", "time": "s"}


def _lazy_zeros(shape: tuple[int, ...], dtype: Any) -> da.Array:
    """Never-computed placeholder data in one Dask chunk.

    The zarr chunks come from the encoding; one Dask chunk keeps the graph ``to_zarr`` builds
    (and then drops) at one task per variable. Per-frame Dask chunks made it one task per zarr
    chunk: tens of thousands for a long take, and a peak memory that grew with its length.
    """
    return da.zeros(shape, dtype=dtype, chunks=shape or -1)


def template(ctx: Context, variables: Mapping[str, Var], per_frame: bool = True) -> tuple[xr.Dataset, dict]:
    """A lazy Dataset over the whole take for one group's variables, and its zarr encoding."""
    data, encoding, dims_used = {}, {}, set()
    n = ctx.n_frames
    for name, var in variables.items():
        shape = dim_sizes(ctx, var)
        chunks = _chunks(var, shape)
        dims = (("frame",) if per_frame else ()) + tuple(var.dims)
        if per_frame:
            shape, chunks = (n,) + shape, (1,) + chunks
        data[name] = xr.Variable(dims, _lazy_zeros(shape, var.dtype), attrs=dict(var.attrs))
        encoding[name] = {"chunks": chunks, "compressors": COMPRESSORS}
        dims_used.update(dims)
    if per_frame:
        data["done"] = xr.Variable(("frame",), _lazy_zeros((n,), bool), attrs={"long_name": "frame complete for this group"})
        encoding["done"] = {"chunks": (1,)}
    coords: dict[str, Any] = _coords(ctx, dims_used)
    if per_frame:
        coords["frame"] = np.arange(n)
        coords["time"] = ("frame", np.arange(n) / float(ctx.fps))
    ds = xr.Dataset(data, coords=coords)
    for c in ds.coords:
        if c in UNITS:
            ds[c].attrs["units"] = UNITS[c]
    return ds, encoding


def write_template(store: Any, group: str, ds: xr.Dataset, encoding: dict, attrs: Mapping[str, Any]) -> None:
    """(Re)create ``group`` from a lazy template; only metadata and coordinates are written."""
    ds = ds.assign_attrs(**attrs)
    ds.to_zarr(store_path(store), group=group, mode="w", compute=False, encoding=encoding, consolidated=False)


# --------------------------------------------------------------------------- frame I/O


class ArrayCache:
    """A zarr group whose arrays are each opened once.

    Every ``group[key]`` lookup re-reads metadata and, in zarr 3.1, leaves a little memory
    behind (measured: +6 MB per 1,800 lookups): the frame loops look each array up once.
    """

    def __init__(self, group: zarr.Group) -> None:
        self.group = group
        self._arrays: dict[str, Any] = {}

    def __getitem__(self, key: str) -> Any:
        arr = self._arrays.get(key)
        if arr is None:
            arr = self._arrays[key] = self.group[key]
        return arr

    def __contains__(self, key: str) -> bool:
        return key in self._arrays or key in self.group


def read_frame(root: zarr.Group, key: str, frame: int) -> np.ndarray:
    """One frame of variable ``"group/var"``."""
    return np.asarray(root[key][frame])


def write_frame(root: zarr.Group, key: str, frame: int, value: np.ndarray) -> None:
    arr = root[key]
    value = np.asarray(value)
    if value.shape != arr.shape[1:] or value.dtype != arr.dtype:
        raise StoreError(f"{key}: frame {frame} has shape {value.shape} {value.dtype}, store expects {arr.shape[1:]} {arr.dtype}")
    arr[frame] = value


def mark_done(root: zarr.Group, group: str, frame: int) -> None:
    root[f"{group}/done"][frame] = True


def done(root: zarr.Group, group: str) -> np.ndarray:
    """Done flags of a group (all False when the group does not exist)."""
    if group not in root or "done" not in root[group]:
        n = int(root.attrs.get("n_frames", 0))
        return np.zeros(n, dtype=bool)
    return np.asarray(root[f"{group}/done"][:], dtype=bool)


# --------------------------------------------------------------------------- take context


def context(store: Any, grid: Grid | None = None) -> Context:
    """The static take facts (cameras, background, frame count, ...) read from ``frames``."""
    from dancestream.take.calibration import Camera

    root = open_root(store)
    if "frames" not in root or not bool(np.all(done(root, "frames"))):
        raise StoreError(f"{store}: the take was not ingested completely (run `dancestream ingest`)")
    fr = root["frames"]
    names = [str(n) for n in fr["camera"][:]]
    bg = np.asarray(fr["background"][:])
    h, w = bg.shape[1:3]
    K, dist, R, T = (np.asarray(fr[k][:]) for k in ("K", "dist", "R", "T"))
    cams = [Camera(n, K[i], dist[i], R[i], T[i], w, h) for i, n in enumerate(names)]
    joints = None
    if "joints_t0" in fr:
        jt = np.asarray(fr["joints_t0"][:])
        joints = {j: jt[i] for i, j in enumerate(JOINTS)}
    if grid is None:
        grid = Grid.from_dict(root.attrs.get("grid", {}))
    return Context(cams, grid, bg, int(root.attrs["n_frames"]), float(root.attrs["fps"]), joints)
