"""Scores of a store against a synthetic take's ground truth (``gt.zarr``).

Every metric is a pure function over numpy arrays; :func:`evaluate_store` streams the store
frame by frame and scores only frames whose ``done`` flag is set, for whichever groups exist.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from dancestream.engine import store as st
from dancestream.errors import DanceError
from dancestream.model.skeleton import BONES, JOINTS, PARTS

FAIL_M = 0.10  # a frame is a tracking failure when any joint is further off than this


# --------------------------------------------------------------------------- pure metrics


def mask_scores(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """IoU, recall and precision of boolean masks."""
    inter = np.count_nonzero(pred & true)
    union = np.count_nonzero(pred | true)
    tp = np.count_nonzero(true)
    pp = np.count_nonzero(pred)
    return {"iou": inter / union if union else 1.0, "recall": inter / tp if tp else 1.0, "precision": inter / pp if pp else 1.0}


def hull_scores(hull: np.ndarray, body: np.ndarray, person: np.ndarray) -> dict[str, float]:
    """Recall of the true body, precision against body and garments, volume ratio."""
    nb, nh, npers = np.count_nonzero(body), np.count_nonzero(hull), np.count_nonzero(person)
    return {
        "recall": np.count_nonzero(hull & body) / nb if nb else 1.0,
        "precision": np.count_nonzero(hull & person) / nh if nh else 1.0,
        "volume_ratio": nh / npers if npers else float("nan"),
    }


def label_scores(pred: np.ndarray, true: np.ndarray, hull: np.ndarray) -> dict[str, Any]:
    """Accuracy on voxels in both the hull and the true body, and per-part IoU there."""
    sel = hull & (true > 0)
    p, t = pred[sel], true[sel]
    acc = float(np.mean(p == t)) if p.size else float("nan")
    iou = {}
    for i, name in enumerate(PARTS, start=1):
        a, b = p == i, t == i
        u = np.count_nonzero(a | b)
        iou[name] = np.count_nonzero(a & b) / u if u else float("nan")
    return {"accuracy": acc, "iou": iou}


def joint_scores(pred: np.ndarray, true: np.ndarray) -> dict[str, Any]:
    """Joint errors over frames: ``pred``/``true`` are ``(F, 16, 3)`` metres."""
    err = np.linalg.norm(pred - true, axis=-1)  # (F, J)
    jidx = {j: i for i, j in enumerate(JOINTS)}
    pcp = {}
    for part, (a, b) in BONES.items():
        length = np.linalg.norm(true[:, jidx[a]] - true[:, jidx[b]], axis=-1)
        ok = 0.5 * (err[:, jidx[a]] + err[:, jidx[b]]) <= 0.5 * length
        pcp[part] = float(np.mean(ok)) if len(ok) else float("nan")
    fail = np.any(err > FAIL_M, axis=1)
    longest = run = 0
    for x in fail:
        run = run + 1 if x else 0
        longest = max(longest, run)
    return {
        "mpjpe_m": float(np.mean(err)) if err.size else float("nan"),
        "per_joint_m": {j: float(np.mean(err[:, i])) for i, j in enumerate(JOINTS)},
        "max_m": float(np.max(err)) if err.size else float("nan"),
        "pcp": float(np.mean(list(pcp.values()))) if pcp else float("nan"),
        "pcp_per_part": pcp,
        "failure_frames": int(np.count_nonzero(fail)),
        "longest_failure_run": int(longest),
    }


def greenish(rgb: np.ndarray, margin: int = 20) -> np.ndarray:
    """Colours whose green exceeds both red and blue by ``margin`` (the backdrop's hue)."""
    c = rgb.astype(np.int16)
    return (c[..., 1] > c[..., 0] + margin) & (c[..., 1] > c[..., 2] + margin)


# --------------------------------------------------------------------------- store vs truth


def _gt_path(gt: Path) -> Path:
    gt = Path(gt)
    if (gt / "gt.zarr").exists():
        return gt / "gt.zarr"
    if gt.exists():
        return gt
    raise DanceError(f"{gt}: no ground truth (expected a take folder with gt.zarr, or a gt.zarr)")


def _resample(gt_axes: list[np.ndarray], axes: list[np.ndarray]) -> list[np.ndarray] | None:
    """Indices into the ground-truth grid of the store's voxel centres (None when identical)."""
    if all(len(a) == len(b) and np.allclose(a, b) for a, b in zip(gt_axes, axes)):
        return None
    out = []
    for g, a in zip(gt_axes, axes):
        step = g[1] - g[0]
        out.append(np.clip(np.round((a - g[0]) / step).astype(int), 0, len(g) - 1))
    return out


def evaluate_store(store: Any, gt: Path, frames: slice | None = None) -> dict[str, Any]:
    """Score every group of ``store`` that exists against the ground truth ``gt``."""
    root = st.open_root(store)
    truth = xr.open_zarr(str(_gt_path(gt)), consolidated=False)
    n = min(int(root.attrs["n_frames"]), truth.sizes["frame"])
    sel = np.arange(n)[frames] if frames is not None else np.arange(n)
    result: dict[str, Any] = {"frames": int(len(sel))}
    names = [str(c) for c in root["frames/camera"][:]]
    gt_cams = [str(c) for c in truth["camera"].values]
    cam_idx = [gt_cams.index(c) for c in names] if set(names) <= set(gt_cams) else None

    def ready(group: str) -> np.ndarray:
        d = st.done(root, group)[:n]
        return sel[d[sel]]

    if "silhouettes" in root and cam_idx is not None:
        fr = ready("silhouettes")
        scores = [mask_scores(np.asarray(root["silhouettes/mask"][f, c]), truth["mask"][f, gc].values) for f in fr for c, gc in enumerate(cam_idx)]
        if scores:
            result["silhouette"] = {
                "frames": int(len(fr)),
                "iou_mean": float(np.mean([s["iou"] for s in scores])),
                "iou_min": float(np.min([s["iou"] for s in scores])),
                "recall_mean": float(np.mean([s["recall"] for s in scores])),
                "recall_min": float(np.min([s["recall"] for s in scores])),
                "precision_mean": float(np.mean([s["precision"] for s in scores])),
            }
    gx = [truth[a].values for a in ("x", "y", "z")]
    idx = None
    if "hull" in root:
        idx = _resample(gx, [np.asarray(root[f"hull/{a}"][:]) for a in ("x", "y", "z")])

    def gt_vol(name: str, f: int) -> np.ndarray:
        v = truth[name][f].values
        return v if idx is None else v[np.ix_(*idx)]

    if "hull" in root:
        fr = ready("hull")
        hs = []
        for f in fr:
            body = gt_vol("labels", f) > 0
            person = body | (gt_vol("garment", f) if "garment" in truth else False)
            hs.append(hull_scores(np.asarray(root["hull/occupancy"][f]), body, person))
        if hs:
            result["hull"] = {k: float(np.mean([h[k] for h in hs])) for k in hs[0]} | {"recall_min": float(np.min([h["recall"] for h in hs])), "frames": int(len(fr))}
    if "colour" in root:
        fr = ready("colour")
        shares = []
        for f in fr:
            surf = np.asarray(root["colour/surface"][f])
            rgb = np.asarray(root["colour/rgb"][f])[surf]
            shares.append(float(np.mean(greenish(rgb))) if len(rgb) else 0.0)
        if shares:
            result["colour"] = {"greenish_share_mean": float(np.mean(shares)), "greenish_share_max": float(np.max(shares)), "frames": int(len(fr))}
    label_vars = [v for v in ("provisional", "part") if "labels" in root and v in root["labels"]]
    if label_vars:
        fr = ready("labels")
        scores: dict[str, list] = {v: [] for v in label_vars}
        for f in fr:  # hull and truth read once per frame for both label variables
            true = gt_vol("labels", f)
            hull = np.asarray(root["hull/occupancy"][f]) if "hull" in root else None
            for var in label_vars:
                pred = np.asarray(root[f"labels/{var}"][f])
                scores[var].append(label_scores(pred, true, pred > 0 if hull is None else hull))
        for var, ls in scores.items():
            if ls:
                accs = np.array([s["accuracy"] for s in ls])
                result[f"labels_{var}"] = {
                    "accuracy_mean": float(np.nanmean(accs)),
                    "accuracy_min": float(np.nanmin(accs)),
                    "worst_frame": int(fr[int(np.nanargmin(accs))]),
                    "iou": {p: float(np.nanmean([s["iou"][p] for s in ls])) for p in PARTS},
                    "frames": int(len(fr)),
                }
    take_dir = _gt_path(gt).parent
    if (take_dir / "heldout").is_dir() and "colour" in root and len(ready("colour")):
        from dancestream.export.render import heldout_error
        from dancestream.query import open_store

        result["heldout"] = heldout_error(open_store(store), take_dir)
        result["heldout"].pop("per_frame", None)
    if "pose" in root and "joint_position" in root["pose"]:
        fr = ready("pose")
        if len(fr):
            pred = np.asarray(root["pose/joint_position"][:])[fr]
            gj = [str(j) for j in truth["joint"].values]
            true = truth["joints"].values[fr][:, [gj.index(j) for j in JOINTS]]
            result["pose"] = joint_scores(pred, true) | {"frames": int(len(fr))}
    return result


def format_report(res: dict[str, Any]) -> str:
    """A short human-readable table of :func:`evaluate_store`'s result."""
    lines = [f"frames scored: {res.get('frames', 0)}"]
    if "silhouette" in res:
        s = res["silhouette"]
        lines.append(f"silhouette  IoU mean {s['iou_mean']:.4f} min {s['iou_min']:.4f}  recall mean {s['recall_mean']:.4f} min {s['recall_min']:.4f}")
    if "hull" in res:
        h = res["hull"]
        lines.append(f"hull        recall {h['recall']:.4f} (min {h['recall_min']:.4f})  precision {h['precision']:.3f}  volume ratio {h['volume_ratio']:.2f}")
    if "colour" in res:
        c = res["colour"]
        lines.append(f"colour      green-ish surface voxels {100 * c['greenish_share_mean']:.2f}% (max {100 * c['greenish_share_max']:.2f}%)")
    for var in ("provisional", "part"):
        k = f"labels_{var}"
        if k in res:
            r = res[k]
            lines.append(f"labels/{var:<11} accuracy mean {100 * r['accuracy_mean']:.1f}%  worst {100 * r['accuracy_min']:.1f}% (frame {r['worst_frame']})")
            lines.append("  IoU " + "  ".join(f"{p} {v:.2f}" for p, v in r["iou"].items()))
    if "pose" in res:
        p = res["pose"]
        lines.append(
            f"pose        MPJPE {100 * p['mpjpe_m']:.2f} cm  max {100 * p['max_m']:.1f} cm  PCP {100 * p['pcp']:.1f}%  "
            f"failures {p['failure_frames']} frames (longest run {p['longest_failure_run']})"
        )
        lines.append("  per joint (cm) " + "  ".join(f"{j} {100 * v:.1f}" for j, v in p["per_joint_m"].items()))
    if "heldout" in res:
        lines.append(f"free viewpoint  mean |RGB error| on the held-out camera: {res['heldout'].get('mae_rgb', float('nan')):.1f}")
    return "\n".join(lines)
