"""Exposure of the cameras, measured on the dancer the cameras share.

Every camera sees the same Lambertian surfaces, so the colours two cameras give a voxel they
both see differ mostly by their exposure. :func:`view_gains` finds per camera the gain that
makes them agree (robust pairwise log-ratios over the shared voxels, then least squares); the
backgrounds cannot give this, since cameras see different parts of the room (more floor, more
wall) and a difference in what they see is not a difference in exposure. :func:`frame_exposure`
tracks each camera's exposure over time against its own background image, which shows the same
room in every frame.
"""
from __future__ import annotations

import cv2
import numpy as np

#: BT.601 luma weights (what cv2.COLOR_RGB2YCrCb uses)
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def view_gains(vox: np.ndarray, cols: np.ndarray, cams: np.ndarray, n_cameras: int, n_voxels: int,
               bin_width: float = 0.04, span: float = 1.0, min_pairs: int = 30,
               min_share: float = 0.25, lo: float = 40.0, tolerance: float = 0.1) -> np.ndarray:
    """Per-camera exposure gains ``(C,)`` that make the cameras agree on the voxels they share.

    For every two cameras the log-ratio of their colours of a shared voxel peaks at the ratio of
    their gains (voxels whose colours differ because the cameras see different parts of them
    scatter around it): the peak of its histogram, refined by a mean shift (+-2 bins), is
    the pair's offset; the gains are the least-squares solution of all offsets, weighted by the
    pairs' counts near their peaks.

    Parameters
    ----------
    vox, cams : (P,) int
        Voxel and camera of each candidate colour (a sample of the voxels is plenty: the colour
        stage passes every 3rd).
    cols : (P, 3) float
        The candidates' RGB.
    n_cameras, n_voxels : int
    bin_width : float
        Histogram bin of the log-ratios.
    span : float
        Log-ratios beyond +-span are not counted (gains differ by less than e).
    min_pairs : int
        Two cameras with fewer shared voxels near their peak give no offset.
    min_share : float
        Nor do two cameras whose peak holds less than this share of their shared voxels (cameras
        on opposite sides see different sides of their shared voxels).
    lo : float
        Channel levels below this do not count (coarse and noisy), nor those above 250 (clipped).
    tolerance : float
        While the solution misses a pair's offset by more than this (log), the worst such pair
        is dropped and the solution repeated (cameras far apart share voxels whose sides they
        see differ).

    Returns
    -------
    (C,) float32
        Gains with geometric mean 1 over the cameras; 1 for cameras linked to no other. One
        gain for the three channels (pooled: white balance differs far less than exposure, and
        per channel the dark levels leave too few samples).
    """
    C = n_cameras
    order = np.argsort(vox, kind="stable")
    v, c, cols = vox[order], cams[order], cols[order]
    logs = np.log(np.maximum(cols, 1.0))
    usable = (cols >= lo) & (cols <= 250)  # per channel: dark levels are coarse and noisy
    ia, ib = [], []
    for s in range(1, C):  # every two candidates of one voxel (at most C per voxel)
        same = np.flatnonzero(v[s:] == v[:-s]) if len(v) > s else np.empty(0, int)
        if len(same) == 0:
            break
        ia.append(same)
        ib.append(same + s)
    if not ia:
        return np.ones(C, np.float32)
    ia, ib = np.concatenate(ia), np.concatenate(ib)
    a, b = c[ia], c[ib]
    swap = a > b
    ia, ib = np.where(swap, ib, ia), np.where(swap, ia, ib)
    pair = np.minimum(a, b) * C + np.maximum(a, b)
    d = logs[ia] - logs[ib]  # log(colour of the lower camera / the higher one)
    # one exposure per camera: the channels' log-ratios pooled (white balance differs far less)
    ok = (np.abs(d) < span) & usable[ia] & usable[ib]
    x, pair = d[ok], np.broadcast_to(pair[:, None], d.shape)[ok]
    nb = int(round(2 * span / bin_width))
    bins = np.minimum(((x + span) / bin_width).astype(int), nb - 1)
    hist = np.bincount(pair * nb + bins, minlength=C * C * nb).reshape(C * C, nb).astype(float)
    smooth = hist.copy()
    smooth[:, 1:] += hist[:, :-1]
    smooth[:, :-1] += hist[:, 1:]
    peak = (np.argmax(smooth, axis=1) + 0.5) * bin_width - span  # (C*C,)
    off = peak
    for _ in range(3):  # mean shift from the histogram's peak to the mode
        near = np.abs(x - off[pair]) < 2 * bin_width
        cnt = np.bincount(pair[near], minlength=C * C)
        off = np.where(cnt > 0, np.bincount(pair[near], weights=x[near], minlength=C * C) / np.maximum(cnt, 1), off)
    links = np.flatnonzero((cnt >= min_pairs) & (cnt >= min_share * np.bincount(pair, minlength=C * C)))
    out = np.zeros(C)
    if len(links):
        i, j = np.divmod(links, C)
        wt = cnt[links].astype(float)
        while True:  # least squares, then again without the pair it contradicts most
            sol = _solve_offsets(i, j, -off[links], wt, C)
            miss = np.where(wt > 0, np.abs(sol[i] - sol[j] + off[links]), 0.0)
            worst = int(np.argmax(miss))
            if miss[worst] <= tolerance:
                break
            wt[worst] = 0.0
        linked = np.zeros(C, bool)
        linked[i[wt > 0]] = linked[j[wt > 0]] = True
        if linked.any():
            out = np.where(linked, sol - sol[linked].mean(), 0.0)
    return np.exp(out).astype(np.float32)


def _solve_offsets(i: np.ndarray, j: np.ndarray, target: np.ndarray, weight: np.ndarray, n: int) -> np.ndarray:
    """Weighted least squares ``x_i - x_j = target`` with ``sum(x) = 0``."""
    M = np.zeros((len(i) + 1, n))
    M[np.arange(len(i)), i] = 1.0
    M[np.arange(len(i)), j] = -1.0
    M[-1] = 1.0
    w = np.sqrt(np.append(weight, max(weight.sum(), 1.0)))
    return np.linalg.lstsq(M * w[:, None], np.append(target, 0.0) * w, rcond=None)[0]


def frame_exposure(images: np.ndarray, masks: np.ndarray, background_luma: np.ndarray) -> np.ndarray:
    """Exposure ``(C,)`` of each camera's frame relative to its background image, from the backdrop
    outside the silhouette (a 1-in-16 sample; the upper quartile of the ratios, since shadows only
    darken).

    Parameters
    ----------
    images : (C, H, W, 3) uint8
    masks : (C, H, W) bool
    background_luma : (C, H*W) float32
    """
    C, H, W = masks.shape
    if H % 4 == 0 and W % 4 == 0:  # every 4th pixel (cv2.resize: a strided numpy copy is slower)
        sub = np.stack([cv2.resize(images[c], (W // 4, H // 4), interpolation=cv2.INTER_NEAREST) for c in range(C)])
    else:
        sub = images[:, ::4, ::4]
    y = sub.reshape(C, -1, 3).astype(np.float32) @ _LUMA
    yb = background_luma.reshape(C, H, W)[:, ::4, ::4].reshape(C, -1)
    keep = ~masks[:, ::4, ::4].reshape(C, -1) & (yb > 20)
    out = np.ones(C, np.float32)
    for c in range(C):
        r = y[c][keep[c]] / yb[c][keep[c]]
        if len(r) >= 50:
            q = (3 * len(r)) // 4
            out[c] = np.clip(np.partition(r, q)[q], 0.25, 4.0)
    return out
