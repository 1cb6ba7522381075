"""Per-image figures of a mask method (IoU, mask-histogram O, c_in error, ground
objects marked cloud, the sky region's errors for a composite, overcast / clear flags) and
their summary over the suite."""
from __future__ import annotations

import numpy as np

from ..analysis import cloud_histogram
from .specs import N_LEVELS, BenchImage

def iou(pred: np.ndarray, truth: np.ndarray) -> float:
    """|pred ∧ truth| / |pred ∨ truth| (1.0 when both are empty)."""
    p, t = np.asarray(pred, bool), np.asarray(truth, bool)
    u = int((p | t).sum())
    return 1.0 if u == 0 else float((p & t).sum()) / u


def mask_histogram_O(linear: np.ndarray, pred: np.ndarray, truth: np.ndarray, n_levels: int = N_LEVELS) -> float:
    """O (eq. 2, L1) between h_usr of the photo under ``pred`` and under ``truth``: the
    project's own cloud_histogram and objective, so it is what the estimate would see.
    2.0 (the maximum) when exactly one of the masks is empty."""
    from ...model.objective import objective
    p, t = np.asarray(pred, bool), np.asarray(truth, bool)
    if not p.any() and not t.any():
        return 0.0
    if not p.any() or not t.any():
        return 2.0
    return objective(cloud_histogram(linear, p, n_levels), cloud_histogram(linear, t, n_levels), "l1")


def c_in_error(c_in, light) -> list[float]:
    """|c_in − light| per channel, both normalised to max 1."""
    a = np.asarray(c_in, np.float64)
    b = np.asarray(light, np.float64)
    a, b = a / max(a.max(), 1e-12), b / max(b.max(), 1e-12)
    return [float(v) for v in np.abs(a - b)]


def ground_marked(pred: np.ndarray, objects: np.ndarray) -> float | None:
    """Share of the ground objects' pixels marked cloud (None: no object)."""
    o = np.asarray(objects, bool)
    return None if not o.any() else float((np.asarray(pred, bool) & o).sum()) / float(o.sum())


def region_errors(region: np.ndarray, ground: np.ndarray, truth: np.ndarray) -> tuple[float | None, float | None]:
    """What the composite gets wrong of the sky region (H, W) bool: (share of the true
    ground pixels inside it: filled with sky in the clean plate and drawn over by the
    synthetic cloud; share of the true cloud pixels outside it: kept from the photo and
    holding the synthetic cloud out); None where there is no ground / no cloud."""
    r, gr, tr = (np.asarray(a, bool) for a in (region, ground, truth))
    gin = None if not gr.any() else float((r & gr).sum()) / float(gr.sum())
    cout = None if not tr.any() else float((~r & tr).sum()) / float(tr.sum())
    return gin, cout


def score(image: BenchImage, result: dict, linear: np.ndarray | None = None) -> dict:
    """The per-image figures of one method's result (see module doc)."""
    lin = image.linear if linear is None else linear
    row = {"image": image.name, "kind": image.kind, "overcast_flag": bool(result["overcast"]),
           "clear_flag": bool(result["clear"]), "seconds": round(float(result["seconds"]), 4)}
    if image.kind in ("cloud", "ground_object"):
        row["iou"] = round(iou(result["mask"], image.truth), 4)
        row["hist_O"] = round(mask_histogram_O(lin, result["mask"], image.truth), 4)
    if image.light is not None and image.kind in ("cloud", "ground_object"):
        err = c_in_error(result["c_in"], image.light)
        row["c_in_err"] = [round(e, 4) for e in err]
        row["c_in_err_max"] = round(max(err), 4)
    gm = ground_marked(result["mask"], image.objects)
    if gm is not None:
        row["ground_marked"] = round(gm, 4)
    if result.get("region") is not None and not (image.overcast or image.clear):
        gin, cout = region_errors(result["region"], image.ground, image.truth)
        if gin is not None:
            row["ground_in_region"] = round(gin, 4)
        if cout is not None:
            row["cloud_outside_region"] = round(cout, 4)
    row["flags_ok"] = (row["overcast_flag"] == image.overcast) and (row["clear_flag"] == image.clear)
    return row


def summarise(rows: list[dict]) -> dict:
    """Summary over images: composites (cloud + ground_object kinds) mean / worst IoU,
    mean hist_O, c_in errors; ground objects' marked share; flags per kind."""
    comp = [r for r in rows if "iou" in r]
    out: dict = {"n_images": len(rows)}
    if comp:
        ious = [r["iou"] for r in comp]
        out.update(iou_mean=round(float(np.mean(ious)), 4), iou_worst=round(float(np.min(ious)), 4),
                   iou_worst_image=comp[int(np.argmin(ious))]["image"],
                   hist_O_mean=round(float(np.mean([r["hist_O"] for r in comp])), 4),
                   hist_O_worst=round(float(np.max([r["hist_O"] for r in comp])), 4))
        side = [r["iou"] for r in comp if r["image"].startswith("side_lit_plain")]
        if side:
            out["side_lit_iou"] = round(float(min(side)), 4)
        cerr = [r["c_in_err_max"] for r in comp if "c_in_err_max" in r]
        if cerr:
            out["c_in_err_max_mean"] = round(float(np.mean(cerr)), 4)
            out["c_in_err_max_worst"] = round(float(np.max(cerr)), 4)
            out["c_in_within_0.05"] = f"{sum(e <= 0.05 for e in cerr)}/{len(cerr)}"
    gm = [r["ground_marked"] for r in rows if "ground_marked" in r]
    if gm:
        out["ground_marked_mean"] = round(float(np.mean(gm)), 4)
        out["ground_marked_worst"] = round(float(np.max(gm)), 4)
    for key in ("ground_in_region", "cloud_outside_region"):
        v = [r[key] for r in rows if key in r]
        if v:
            out[f"{key}_mean"] = round(float(np.mean(v)), 4)
            out[f"{key}_worst"] = round(float(np.max(v)), 4)
    ov = [r for r in rows if r["kind"] == "overcast"]
    out["overcast_flagged"] = f"{sum(r['overcast_flag'] for r in ov)}/{len(ov)}"
    cl = [r for r in rows if r["kind"] in ("cloud", "ground_object")]
    out["overcast_false_on_clouds"] = f"{sum(r['overcast_flag'] for r in cl)}/{len(cl)}"
    clr = [r for r in rows if r["kind"] == "clear"]
    out["clear_flagged"] = f"{sum(r['clear_flag'] for r in clr)}/{len(clr)}"
    out["clear_false_on_clouds"] = f"{sum(r['clear_flag'] for r in cl)}/{len(cl)}"
    out["seconds_mean"] = round(float(np.mean([r["seconds"] for r in rows])), 4)
    by_kind = {}
    for k in ("cloud", "ground_object"):
        rs = [r for r in rows if r["kind"] == k]
        if rs:
            by_kind[k] = {"n": len(rs), "iou_mean": round(float(np.mean([r["iou"] for r in rs])), 4),
                          "iou_worst": round(float(np.min([r["iou"] for r in rs])), 4),
                          "hist_O_mean": round(float(np.mean([r["hist_O"] for r in rs])), 4)}
    for k in ("overcast", "clear"):
        rs = [r for r in rows if r["kind"] == k]
        if rs:
            by_kind[k] = {"n": len(rs), "flagged": sum(r[f"{k}_flag"] for r in rs)}
    out["by_kind"] = by_kind
    return out
