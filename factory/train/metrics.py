"""Pose and coordinate errors as in the thesis (§5.2) and BOP, and their aggregation.

- te : translation error, ``|t_est - t_gt|`` in mm (BOP's te; the thesis' Eq. 5.2 averages
  signed components, which cancel, so the Euclidean norm is used).
- re : rotation error, the angle of ``R_est^T R_gt S`` in degrees, minimised over the object's
  symmetries S (discrete exactly; continuous ones in closed form).
- ADD / ADD-S : mean distance of model points under the two poses (ADD-S: to the closest
  point, for symmetric objects); recall at 10 % of the diameter.
- coordinate error : per channel mean |pred - gt| over the ground-truth visible pixels, in
  0-255 units (the thesis' Eq. 5.5 colouring; its printed formula, a root of a signed sum,
  is not well defined, so the mean absolute difference is used), symmetry-aware.
"""
from collections.abc import Iterable, Sequence
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from factory.train.dataset import ObjectEntry


def translation_error_mm(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_gt)[:3, 3]) * 1000.0)


def _angle_from_trace(trace: float) -> float:
    return float(np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray, symmetries_discrete: Optional[np.ndarray] = None,
                       symmetries_continuous: Sequence[dict] = ()) -> float:
    """Symmetry-aware rotation error in degrees.

    R_est, R_gt : (3, 3) (or (4, 4), the rotation block is used), model -> camera.
    symmetries_discrete : (K, 4, 4); the identity is always included.
    symmetries_continuous : at most one axis is handled in closed form
        (``max_theta tr(M R_a(theta)) = sqrt(A^2 + B^2) + C``); with two or more continuous
        axes (a sphere) every rotation is a symmetry and the error is 0.
    """
    R_est, R_gt = np.asarray(R_est, np.float64)[:3, :3], np.asarray(R_gt, np.float64)[:3, :3]
    syms = [np.eye(3)] + [np.asarray(S, np.float64)[:3, :3] for S in (symmetries_discrete if symmetries_discrete is not None else [])]
    if len(symmetries_continuous) >= 2:
        return 0.0
    best = 180.0
    for S in syms:
        M = R_est.T @ R_gt @ S
        if symmetries_continuous:
            a = np.asarray(symmetries_continuous[0]["axis"], np.float64)
            a = a / np.linalg.norm(a)
            c = float(a @ M @ a)
            A = float(np.trace(M)) - c
            skew = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
            B = float(np.trace(M @ skew))
            trace = np.hypot(A, B) + c
        else:
            trace = float(np.trace(M))
        best = min(best, _angle_from_trace(trace))
    return best


def _transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]


def add_error(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD in metres: mean |T_est p - T_gt p| over ``points`` (P, 3)."""
    return float(np.linalg.norm(_transform(T_est, points) - _transform(T_gt, points), axis=1).mean())


def adds_error(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD-S in metres: mean distance from each estimated point to the closest true point."""
    tree = cKDTree(_transform(T_gt, points))
    return float(tree.query(_transform(T_est, points), k=1)[0].mean())


def coordinate_error_255(pred_xyz: np.ndarray, gt_xyz: np.ndarray, mask: np.ndarray,
                         sym_A: Optional[np.ndarray] = None, sym_b: Optional[np.ndarray] = None) -> np.ndarray:
    """(3,) per-channel mean |pred - gt| * 255 over ``mask`` pixels (nan where the mask is empty).

    pred_xyz, gt_xyz (N, N, 3) normalised; mask (N, N) bool (ground-truth visible pixels);
    sym_A (S, 3, 3), sym_b (S, 3): the object's symmetries in normalised coordinates (the
    alternative with the smallest total error is used).
    """
    m = np.asarray(mask, bool)
    if not m.any():
        return np.full(3, np.nan)
    p, g = np.asarray(pred_xyz, np.float64)[m], np.asarray(gt_xyz, np.float64)[m]
    if sym_A is None:
        alts = g[None]
    else:
        alts = np.einsum("sij,pj->spi", np.asarray(sym_A, np.float64), g) + np.asarray(sym_b, np.float64)[:, None]
    per_channel = np.abs(p[None] - alts).mean(axis=1)
    return per_channel[int(per_channel.sum(axis=1).argmin())] * 255.0


def pose_record(T_est: Optional[np.ndarray], T_gt: np.ndarray, entry: ObjectEntry, *,
                threshold: float = 0.1) -> dict:
    """Errors of one estimate: te_mm, re_deg, add_mm (ADD-S for symmetric objects), add_ok
    (error < threshold * diameter). A missing estimate gives found False, NaN errors, add_ok False."""
    if T_est is None:
        return {"found": False, "te_mm": float("nan"), "re_deg": float("nan"), "add_mm": float("nan"),
                "add_ok": False, "add_kind": "ADD-S" if entry.is_symmetric else "ADD"}
    err = adds_error(T_est, T_gt, entry.points) if entry.is_symmetric else add_error(T_est, T_gt, entry.points)
    return {"found": True, "te_mm": translation_error_mm(T_est, T_gt),
            "re_deg": rotation_error_deg(T_est, T_gt, entry.symmetries_discrete, entry.symmetries_continuous),
            "add_mm": err * 1000.0, "add_ok": bool(err < threshold * entry.diameter),
            "add_kind": "ADD-S" if entry.is_symmetric else "ADD"}


def _stats(values: Iterable[float]) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], np.float64)
    if len(v) == 0:
        return {"n": 0, "median": None, "mean": None, "q1": None, "q3": None, "min": None, "max": None}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"n": int(len(v)), "median": float(med), "mean": float(v.mean()), "q1": float(q1), "q3": float(q3),
            "min": float(v.min()), "max": float(v.max())}


def _group(records: Sequence[dict]) -> dict:
    n = len(records)
    found = [r for r in records if r["found"]]
    coord = np.array([r["coord_err"] for r in records if "coord_err" in r], np.float64).reshape(-1, 3)
    return {
        "n": n,
        "pose_found": len(found) / n if n else 0.0,
        "add_recall": sum(r["add_ok"] for r in records) / n if n else 0.0,
        "te_mm": _stats(r["te_mm"] for r in found),
        "re_deg": _stats(r["re_deg"] for r in found),
        "add_mm": _stats(r["add_mm"] for r in found),
        "coord_err_255": {ch: _stats(coord[:, k]) for k, ch in enumerate("RGB")} | {"RGB": _stats(coord.mean(axis=1))},
    } | ({f"pnp_{key}": _stats(r[f"pnp_{key}"] for r in found if f"pnp_{key}" in r) for key in ("te_mm", "add_mm")}
         if any("pnp_te_mm" in r for r in found) else {})


def summarize(records: Sequence[dict], names: Optional[dict] = None) -> dict:
    """Overall and per-object aggregation of ``pose_record`` dicts (each with obj_id and
    optionally coord_err (3,)). Medians are over crops where a pose was found; ``pose_found``
    is that fraction, and ADD(-S) recall counts a missing pose as a miss.

    Top-level ``median_te_mm`` / ``median_re_deg`` repeat the overall medians (None when no
    pose was found at all). Records with PnP's own translation (``pnp_te_mm``, from a model
    whose translation comes from the SITE head) add ``pnp_te_mm`` / ``pnp_add_mm`` statistics.
    """
    overall = _group(records)
    per_object = {}
    for obj_id in sorted({r["obj_id"] for r in records}):
        group = _group([r for r in records if r["obj_id"] == obj_id])
        if names and obj_id in names:
            group["name"] = names[obj_id]
        per_object[str(obj_id)] = group
    return {"median_te_mm": overall["te_mm"]["median"], "median_re_deg": overall["re_deg"]["median"],
            "add_recall": overall["add_recall"], "pose_found": overall["pose_found"], "n": overall["n"],
            "overall": overall, "per_object": per_object}
