"""A pose that fits a bent object: the bone chain of ``factory.deform`` fitted to 2D-3D correspondences.

A rigid pose is the wrong model for a deformed variant: its canonical coordinates lie on a
bent surface. ``fit_bend`` estimates the pose and the bend together: the unknowns are the
rotation vector and translation of T_m2c and the (n_S, 2) deflections of a bone chain along
the object's longest axis (``factory.deform.bend_vertices``, noise and dents ignored); a
canonical point p is seen at ``project(K, T_m2c bend(p))``. Robust non-linear least squares
(``scipy.optimize.least_squares``, soft-L1 or Huber on the pixel residuals) from the rigid
PnP pose and a straight chain, with a weak Gaussian prior on each deflection (``prior_deg``)
that keeps unobserved bones straight. With a depth image the observed 3D points join the
residuals (``camera_pts``): pixels alone leave the distance to the camera loose. Metres and
radians inside; T_m2c maps the variant's model frame (the canonical frame, bent) into the camera.
"""
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Optional

import cv2
import numpy as np
from scipy.optimize import least_squares

from factory.config import require, require_choice
from factory.deform import AXES, BoneChain, ChainFrame, bend_vertices, chain_frame
from factory.train.metrics import rotation_error_deg, translation_error_mm


@dataclass
class BendFitConfig:
    """enabled : fit deformed instances in forge-train's evaluation.  n_bones : n_S of the
    fitted chain (need not be the variant's: a smoothed chain of 6 bones follows bends of
    5-14).  smoothing, axis : as ``factory.deform.BendConfig`` (must match the generator's).
    loss, f_scale_px : the robust loss on pixel residuals and its inlier scale.
    prior_deg : standard deviation of the prior on each deflection.  max_points : a seeded
    subsample of the correspondences is fitted.  max_nfev : function evaluations.
    max_crops : at most this many deformed test crops are fitted (in order; 0 = all)."""

    enabled: bool = True
    n_bones: int = 6
    smoothing: float = 1.0
    axis: str = "longest"
    loss: str = "soft_l1"
    f_scale_px: float = 2.0
    prior_deg: float = 30.0
    max_points: int = 200
    max_nfev: int = 60
    max_crops: int = 100

    def __post_init__(self):
        require(1 <= self.n_bones <= 64, "n_bones", f"{self.n_bones} is outside 1..64")
        require(0.0 <= self.smoothing <= 10.0, "smoothing", f"{self.smoothing} is outside [0, 10]")
        require_choice(self.axis, "axis", AXES)
        require_choice(self.loss, "loss", ("soft_l1", "huber", "linear", "cauchy"))
        require(self.f_scale_px > 0, "f_scale_px", f"{self.f_scale_px} must be > 0")
        require(self.prior_deg > 0, "prior_deg", f"{self.prior_deg} must be > 0")
        require(self.max_points >= 8, "max_points", f"{self.max_points} must be >= 8")
        require(self.max_nfev >= 1, "max_nfev", f"{self.max_nfev} must be >= 1")
        require(self.max_crops >= 0, "max_crops", f"{self.max_crops} must be >= 0")


@dataclass(frozen=True)
class BendFit:
    """T_m2c (4, 4) metres, deflections (n_S, 2) radians, rms_px of the inlying residuals
    (|r| < 3 f_scale), the number of correspondences fitted, and the solver's success flag."""

    T_m2c: np.ndarray
    deflections: np.ndarray
    rms_px: float
    n_points: int
    success: bool

    @property
    def chain(self) -> BoneChain:
        return chain_of(self.deflections)


def chain_of(deflections: np.ndarray) -> BoneChain:
    """A ``BoneChain`` with these (n_S, 2) deflections (goal: their sums; limits: their maxima)."""
    b = np.asarray(deflections, np.float64).reshape(-1, 2)
    return BoneChain(n_bones=len(b), goal=b.sum(axis=0), limits=np.abs(b).max(axis=0), deflections=b,
                     single_axis=False)


def object_chain_frame(bbox_min: np.ndarray, bbox_size: np.ndarray, axis: str = "longest") -> ChainFrame:
    """The chain of an object with this canonical bbox (metres), as ``factory.deform.chain_frame``
    places it for the generator (it reads only the bbox)."""
    lo = np.asarray(bbox_min, np.float64)
    return chain_frame(SimpleNamespace(bbox=np.stack([lo, lo + np.asarray(bbox_size, np.float64)])), axis)


def bent_points(points: np.ndarray, deflections: np.ndarray, frame: ChainFrame, smoothing: float) -> np.ndarray:
    """(N, 3) canonical ``points`` bent by a chain of these deflections (model frame, metres)."""
    return bend_vertices(np.asarray(points, np.float64), chain_of(deflections), frame, smoothing=smoothing)[0]


def _pose(x: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(x[:3])[0]
    T[:3, 3] = x[3:6]
    return T


def fit_bend(model_pts: np.ndarray, image_pts: np.ndarray, K: np.ndarray, frame: ChainFrame, T_init: np.ndarray,
             config: BendFitConfig = BendFitConfig(), *, rng: np.random.Generator,
             camera_pts: Optional[np.ndarray] = None) -> BendFit:
    """Pose and bend from correspondences: canonical ``model_pts`` (N, 3) metres seen at
    ``image_pts`` (N, 2) pixels of a camera ``K`` (3, 3); ``T_init`` (4, 4) the start pose
    (e.g. the rigid PnP pose); the chain starts straight. ``rng`` picks the subsample.
    ``camera_pts`` (N, 3) metres, the points a depth image puts at those pixels (z <= 0: none),
    add 3D residuals (the bent, posed point against the observed one, in pixels at its depth: as
    a reprojection error, so one robust scale serves both), which fix the distance that pixels
    alone leave loose."""
    P = np.asarray(model_pts, np.float64).reshape(-1, 3)
    x_img = np.asarray(image_pts, np.float64).reshape(-1, 2)
    seen = None if camera_pts is None else np.asarray(camera_pts, np.float64).reshape(-1, 3)
    if len(P) > config.max_points:
        keep = np.sort(rng.choice(len(P), config.max_points, replace=False))
        P, x_img = P[keep], x_img[keep]
        seen = None if seen is None else seen[keep]
    K = np.asarray(K, np.float64)
    n = config.n_bones
    prior = np.radians(config.prior_deg)
    if seen is not None:
        has_depth = seen[:, 2] > 0
        seen, px_per_m = seen[has_depth], np.sqrt(K[0, 0] * K[1, 1]) / seen[has_depth, 2:3]

    def residuals(x: np.ndarray) -> np.ndarray:
        bent = bent_points(P, x[6:].reshape(n, 2), frame, config.smoothing)
        proj, _ = cv2.projectPoints(bent, x[:3], x[3:6], K, None)
        parts = [(proj[:, 0] - x_img).ravel()]
        if seen is not None:
            posed = bent[has_depth] @ cv2.Rodrigues(x[:3])[0].T + x[3:6]
            parts.append(((posed - seen) * px_per_m).ravel())
        return np.concatenate(parts + [x[6:] / prior])

    T0 = np.asarray(T_init, np.float64)
    x0 = np.concatenate([cv2.Rodrigues(T0[:3, :3])[0].ravel(), T0[:3, 3], np.zeros(2 * n)])
    result = least_squares(residuals, x0, loss=config.loss, f_scale=config.f_scale_px, max_nfev=config.max_nfev,
                           x_scale="jac", method="trf")
    r = np.linalg.norm(result.fun[:2 * len(P)].reshape(-1, 2), axis=1)
    inl = r[r < 3 * config.f_scale_px]
    return BendFit(T_m2c=_pose(result.x), deflections=result.x[6:].reshape(n, 2),
                   rms_px=float(np.sqrt(np.mean(inl ** 2))) if len(inl) else float("nan"), n_points=len(P),
                   success=bool(result.success))


def vertex_errors_mm(T_est: np.ndarray, est_vertices: np.ndarray, T_gt: np.ndarray, true_vertices: np.ndarray
                     ) -> np.ndarray:
    """(V,) mm: per-vertex distance in the camera frame between an estimated model (its vertices
    (V, 3) under T_est) and the true variant (corresponding vertices under T_gt)."""
    est = np.asarray(est_vertices) @ np.asarray(T_est)[:3, :3].T + np.asarray(T_est)[:3, 3]
    gt = np.asarray(true_vertices) @ np.asarray(T_gt)[:3, :3].T + np.asarray(T_gt)[:3, 3]
    return np.linalg.norm(est - gt, axis=1) * 1000.0


@dataclass(frozen=True, eq=False)
class VariantShape:
    """The truth a bend fit is scored against: ``canonical`` (V, 3) and ``vertices`` (V, 3) of the
    variant (metres, corresponding rows), and its chain's summed bend per axis (2,) degrees
    where the source records it (else None)."""

    canonical: np.ndarray
    vertices: np.ndarray
    total_deg: Optional[np.ndarray] = None


def bend_record(model_pts: np.ndarray, image_pts: np.ndarray, K: np.ndarray, frame: ChainFrame, T_init: np.ndarray,
                T_gt: np.ndarray, shape: VariantShape, config: BendFitConfig, *, rng: np.random.Generator,
                camera_pts: Optional[np.ndarray] = None) -> dict:
    """Fit one deformed instance and score it: te_mm, re_deg of the fitted pose; vertex_mm, the
    median per-vertex error (camera frame) of the fitted bent model against the true variant,
    and rigid_vertex_mm, the same for the canonical model at ``T_init``; total_err_deg, the
    largest per-axis error of the fitted chain's summed bend (None without ``total_deg``).
    ``camera_pts``: depth for the fit (``fit_bend``)."""
    fit = fit_bend(model_pts, image_pts, K, frame, T_init, config, rng=rng, camera_pts=camera_pts)
    fitted = bent_points(shape.canonical, fit.deflections, frame, config.smoothing)
    total = np.degrees(fit.deflections.sum(axis=0))
    return {"te_mm": translation_error_mm(fit.T_m2c, T_gt), "re_deg": rotation_error_deg(fit.T_m2c, T_gt),
            "vertex_mm": float(np.median(vertex_errors_mm(fit.T_m2c, fitted, T_gt, shape.vertices))),
            "rigid_vertex_mm": float(np.median(vertex_errors_mm(T_init, shape.canonical, T_gt, shape.vertices))),
            "total_err_deg": None if shape.total_deg is None else float(np.abs(total - shape.total_deg).max()),
            "rms_px": fit.rms_px}
