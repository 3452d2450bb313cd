"""CPU ray-cast renderer with full BOP ground truth (Embree via embreex; no OpenGL, no GPU).

A ``SceneRenderer`` builds its BVHs once per scene (all surfaces together, and each object
alone for the amodal pass) and renders any number of views from them. Pixel (u, v) is the ray
through ``K^-1 [u, v, 1]``, so ``cv2.projectPoints`` of a model point lands on the pixel that
sees it; since that ray has z = 1 in the camera frame, its ray parameter is the z-depth.
"""
import time
from dataclasses import dataclass, field
from typing import List, Optional

import cv2
import numpy as np

from factory import shading
from factory.config import require, require_range
from factory.frame import MAX_INSTANCES, Frame, InstanceGT
from factory.gt import bbox_of, visib_fraction, visible_pixels
from factory.objects.model import ObjectModel
from factory.raycast import RayScene, sample_texture

SHADOW_EPS = 2e-4  # metres: shadow-ray origins step off the surface by this much


@dataclass
class RenderConfig:
    """Appearance and GT options of the renderer (one scene draws its lights from these ranges)."""

    n_lights: List[int] = field(default_factory=lambda: [1, 3])
    light_intensity: List[float] = field(default_factory=lambda: [0.6, 1.6])  # irradiance at 1 m
    light_height: List[float] = field(default_factory=lambda: [0.8, 2.0])  # metres above the floor
    light_radius: float = 1.2  # lights are drawn within this distance of the box centre (xy)
    light_tint: float = 0.25  # max deviation of each light's colour from white
    ambient: List[float] = field(default_factory=lambda: [0.15, 0.4])
    specular: List[float] = field(default_factory=lambda: [0.0, 0.5])
    shininess: List[float] = field(default_factory=lambda: [8.0, 64.0])
    shadows: bool = True
    normals: bool = False  # also output camera-frame normal maps
    visib_delta: float = 0.005  # metres, BOP'20 PBR value
    noise_std: List[float] = field(default_factory=lambda: [0.0, 0.02])  # sensor noise, fraction of 255
    blur_prob: float = 0.2
    blur_sigma: List[float] = field(default_factory=lambda: [0.3, 1.0])

    def __post_init__(self):
        require_range(self.n_lights, "n_lights", low=1, high=8)
        for key in ("light_intensity", "light_height", "ambient", "specular", "shininess", "noise_std", "blur_sigma"):
            require_range(getattr(self, key), key, low=0.0)
        require(self.visib_delta >= 0, "visib_delta", f"must be >= 0, got {self.visib_delta}")
        require(0.0 <= self.blur_prob <= 1.0, "blur_prob", f"must be in [0, 1], got {self.blur_prob}")
        require(self.light_radius >= 0, "light_radius", f"must be >= 0, got {self.light_radius}")
        require(0.0 <= self.light_tint <= 1.0, "light_tint", f"must be in [0, 1], got {self.light_tint}")


@dataclass(frozen=True)
class Surface:
    """One mesh placed in the world.

    model : geometry (its own frame) and appearance.  T_world_model : (4, 4) float64 pose.
    xyz_vertices : (V, 3) canonical-model coordinates per vertex (for a deformed variant: the
        undeformed model's vertices), or None for scenery.  instance_id 0 means scenery
        (floor, walls): it has depth but no instance.
    """

    model: ObjectModel
    T_world_model: np.ndarray
    instance_id: int = 0
    obj_id: int = 0
    variant_id: int = -1
    is_target: bool = False
    xyz_vertices: Optional[np.ndarray] = None
    specular: float = 0.2
    shininess: float = 32.0
    base_color: Optional[np.ndarray] = None  # (3,) in [0, 1] for models without texture or colours
    smooth: bool = True  # interpolate vertex normals; False: flat face normals (walls, floors)


@dataclass(frozen=True)
class Light:
    position: np.ndarray  # (3,) world, metres
    color: np.ndarray  # (3,) linear RGB scale, irradiance at 1 m


@dataclass
class _Placed:
    surface: Surface
    vertices: np.ndarray  # (V, 3) float32 world
    normals: np.ndarray  # (V, 3) float32 world unit vertex normals
    xyz: Optional[np.ndarray]  # (V, 3) float32 canonical coordinates
    face_normals: np.ndarray  # (F, 3) float32 world
    corner_uv: Optional[np.ndarray]  # (F, 3, 2) float32
    scene: Optional[RayScene] = None  # this object alone, for the amodal pass


def draw_lights(cfg: RenderConfig, *, rng: np.random.Generator, center: np.ndarray) -> tuple[list[Light], float]:
    """Random point lights above the scene and an ambient level, per ``cfg``'s ranges."""
    count = int(rng.integers(cfg.n_lights[0], cfg.n_lights[1] + 1))
    lights = []
    for _ in range(count):
        angle, radius = rng.uniform(0, 2 * np.pi), cfg.light_radius * np.sqrt(rng.uniform())
        position = center + np.array([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(*cfg.light_height)])
        tint = 1.0 + rng.uniform(-cfg.light_tint, cfg.light_tint, size=3)
        lights.append(Light(position=position, color=tint * rng.uniform(*cfg.light_intensity) / count))
    return lights, float(rng.uniform(*cfg.ambient))


def rotate(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for (N, 3) rows; einsum, because BLAS matmul of (N, 3) x (3, 3) is slow here."""
    return np.einsum("ck,nk->nc", R, v)


def pixel_rays(K: np.ndarray, width: int, height: int, x0: int = 0, y0: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame rays ``K^-1 [u, v, 1]`` (z = 1) for the pixel block starting at (x0, y0).

    Returns (rays (h*w, 3), us (h*w,), vs (h*w,)) with row-major pixel order.
    """
    Kinv = np.linalg.inv(K).astype(np.float32)
    u = np.arange(x0, x0 + width, dtype=np.float32)
    v = np.arange(y0, y0 + height, dtype=np.float32)
    rays = (u[None, :, None] * Kinv[:, 0] + v[:, None, None] * Kinv[:, 1] + Kinv[:, 2]).reshape(-1, 3)
    us = np.broadcast_to(u[None, :], (height, width)).ravel()
    vs = np.broadcast_to(v[:, None], (height, width)).ravel()
    return rays, us, vs


class SceneRenderer:
    """Renders views of one fixed scene (surfaces, lights) with full ground truth."""

    def __init__(self, surfaces: list[Surface], lights: list[Light], ambient: float, cfg: RenderConfig):
        ids = [s.instance_id for s in surfaces if s.instance_id > 0]
        if len(ids) != len(set(ids)) or (ids and max(ids) > MAX_INSTANCES):
            raise ValueError(f"instance ids must be unique and in 1..{MAX_INSTANCES}, got {sorted(ids)}")
        self.cfg = cfg
        self.lights = lights
        self.ambient = ambient
        self.placed: list[_Placed] = []
        for surface in surfaces:
            R, t = surface.T_world_model[:3, :3], surface.T_world_model[:3, 3]
            vertices = (surface.model.vertices @ R.T + t).astype(np.float32)
            normals = (surface.model.vertex_normals @ R.T).astype(np.float32)
            xyz = None if surface.xyz_vertices is None else np.asarray(surface.xyz_vertices, np.float32)
            face_normals = (surface.model.trimesh.face_normals @ R.T).astype(np.float32)
            alone = RayScene([(vertices, surface.model.faces)]) if surface.instance_id > 0 else None
            uv = None if surface.model.corner_uv is None else surface.model.corner_uv.astype(np.float32)
            self.placed.append(_Placed(surface, vertices, normals, xyz, face_normals, uv, alone))
        self.scene = RayScene([(p.vertices, p.surface.model.faces) for p in self.placed])
        self.objects = [p for p in self.placed if p.surface.instance_id > 0]
        self._rays: dict = {}

    def _frame_rays(self, K: np.ndarray, width: int, height: int) -> np.ndarray:
        key = (np.asarray(K, np.float64).tobytes(), width, height)
        if key not in self._rays:
            self._rays = {key: pixel_rays(K, width, height)[0]}
        return self._rays[key]

    def _cast(self, T_w2c: np.ndarray, rays_cam: np.ndarray, scene: RayScene):
        R_c2w = T_w2c[:3, :3].T
        eye = -R_c2w @ T_w2c[:3, 3]
        dirs = rotate(R_c2w.astype(np.float32), rays_cam)
        origins = np.empty_like(dirs)
        origins[:] = eye
        return scene.first_hits(origins, dirs), eye, dirs

    def instances_seen(self, K: np.ndarray, T_w2c: np.ndarray, width: int, height: int, step: int = 8) -> set[int]:
        """Instance ids hit by a sparse grid of primary rays (a cheap visibility test for views)."""
        rays = self._frame_rays(K, width, height).reshape(height, width, 3)[step // 2::step, step // 2::step].reshape(-1, 3)
        hits, _, _ = self._cast(T_w2c, rays, self.scene)
        geoms = np.unique(hits.geom[hits.hit])
        return {self.placed[g].surface.instance_id for g in geoms if self.placed[g].surface.instance_id > 0}

    def render(self, K: np.ndarray, T_w2c: np.ndarray, width: int, height: int, *, rng: np.random.Generator,
               timings: Optional[dict] = None) -> Frame:
        """One view: rgb, depth, instance ids, canonical xyz, masks and the BOP GT of every object."""
        clock = time.perf_counter
        t0 = clock()
        hits, eye, dirs = self._cast(T_w2c, self._frame_rays(K, width, height), self.scene)
        t1 = clock()
        n = width * height
        depth = np.zeros(n, np.float32)
        instance = np.zeros(n, np.uint16)
        xyz = np.zeros((n, 3), np.float32)
        normal_cam = np.zeros((n, 3), np.float32) if self.cfg.normals else None
        R_w2c, t_w2c = T_w2c[:3, :3], T_w2c[:3, 3]
        lit = np.flatnonzero(hits.hit)
        lit = lit[np.argsort(hits.geom[lit], kind="stable")]  # rays grouped by surface
        geoms = hits.geom[lit]
        u_all, v_all = hits.u[lit], hits.v[lit]
        points = np.empty((len(lit), 3), np.float32)
        normals = np.empty((len(lit), 3), np.float32)
        albedo = np.empty((len(lit), 3), np.float32)
        spec = np.empty(len(lit), np.float32)
        shine = np.empty(len(lit), np.float32)
        bounds = np.searchsorted(geoms, np.arange(len(self.placed) + 1))
        for g in range(len(self.placed)):
            lo, hi = bounds[g], bounds[g + 1]
            if lo == hi:
                continue
            placed = self.placed[g]
            s = placed.surface
            idx = lit[lo:hi]
            prim, u, v = hits.prim[idx], u_all[lo:hi], v_all[lo:hi]
            faces = s.model.faces
            if s.smooth:
                nrm = shading.blend_vertices(placed.normals, faces, prim, u, v)
            else:
                nrm = placed.face_normals[prim]
            nrm = shading.facing_normals(nrm, dirs[idx])  # back faces shade like front faces
            normals[lo:hi] = nrm
            if placed.corner_uv is not None and s.model.texture is not None:
                albedo[lo:hi] = sample_texture(s.model.texture, shading.blend_corners(placed.corner_uv, prim, u, v))
            else:
                albedo[lo:hi] = s.model.albedo_at(prim, np.stack([1 - u - v, u, v], axis=1), default=s.base_color)
            spec[lo:hi], shine[lo:hi] = s.specular, s.shininess
            if s.instance_id > 0:
                instance[idx] = s.instance_id
                if placed.xyz is not None:
                    xyz[idx] = shading.blend_vertices(placed.xyz, faces, prim, u, v)
            if normal_cam is not None:
                normal_cam[idx] = rotate(R_w2c.astype(np.float32), nrm)
        depth[lit] = hits.t[lit]  # rays have z = 1 in the camera frame: the ray parameter is the z-depth
        points[:] = dirs[lit] * depth[lit, None] + eye.astype(np.float32)
        t2 = clock()
        color = np.zeros((n, 3), np.float32)
        color[lit], shadow_time = self._shade(points, normals, albedo, spec, shine, eye)
        rgb = self._sensor(color.reshape(height, width, 3), rng=rng)
        t3 = clock()
        depth_img = depth.reshape(height, width)
        instance_img = instance.reshape(height, width)
        amodal_bits = np.zeros((height, width), np.uint64)
        visib_bits = np.zeros((height, width), np.uint64)
        gts = [self._instance_gt(placed, K, T_w2c, width, height, depth_img, instance_img, amodal_bits, visib_bits)
               for placed in self.objects]
        t4 = clock()
        if timings is not None:
            for key, value in (("raycast", t1 - t0), ("surface", t2 - t1), ("shading", t3 - t2 - shadow_time),
                               ("shadows", shadow_time), ("amodal_gt", t4 - t3)):
                timings[key] = timings.get(key, 0.0) + value
        return Frame(rgb=rgb, depth=depth_img, instance=instance_img, xyz=xyz.reshape(height, width, 3),
                     amodal_bits=amodal_bits, visib_bits=visib_bits, K=np.array(K, np.float64),
                     T_w2c=np.array(T_w2c, np.float64), instances=gts,
                     normals=None if normal_cam is None else normal_cam.reshape(height, width, 3))

    def _shade(self, points, normals, albedo, spec, shine, eye) -> tuple[np.ndarray, float]:
        """Lambert + Blinn-Phong + ambient under the scene's point lights, with hard shadows.

        Returns ((N, 3) float32 linear colour, seconds spent on shadow rays).
        """
        lit_by = np.zeros((len(self.lights), len(points)), bool)
        shadow_time = 0.0
        for l, light in enumerate(self.lights):
            position = light.position.astype(np.float32)
            if self.cfg.shadows:
                start = time.perf_counter()
                origins, directions, index = shading.shadow_rays(points, normals, position, np.float32(SHADOW_EPS))
                lit_by[l, index[~self.scene.occluded(origins, directions, 0.999)]] = True
                shadow_time += time.perf_counter() - start
            else:
                lit_by[l] = True  # the kernel still skips points facing away
        positions = np.array([light.position for light in self.lights], np.float32).reshape(-1, 3)
        colors = np.array([light.color for light in self.lights], np.float32).reshape(-1, 3)
        color = shading.shade(points, normals, albedo, spec, shine, eye.astype(np.float32), positions, colors, lit_by,
                              np.float32(self.ambient))
        return color, shadow_time

    def _sensor(self, linear: np.ndarray, *, rng: np.random.Generator) -> np.ndarray:
        """Tone, noise and blur: (H, W, 3) float radiance -> uint8."""
        img = np.clip(linear, 0.0, 1.0).astype(np.float32)
        sigma = rng.uniform(*self.cfg.noise_std)
        if sigma > 0:
            img = img + np.float32(sigma) * rng.standard_normal(size=img.shape, dtype=np.float32)
        if rng.uniform() < self.cfg.blur_prob:
            img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(*self.cfg.blur_sigma)))
        return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def _instance_gt(self, placed: _Placed, K, T_w2c, width, height, depth, instance, amodal_bits, visib_bits) -> InstanceGT:
        """Amodal silhouette on BOP's 3x canvas, visible mask by the depth test, and the counts."""
        s = placed.surface
        k = s.instance_id
        T_m2c = T_w2c @ s.T_world_model
        cam = placed.vertices @ T_w2c[:3, :3].T + T_w2c[:3, 3]
        x_lo, y_lo, x_hi, y_hi = -width, -height, 2 * width - 1, 2 * height - 1
        if (cam[:, 2] > 1e-6).all():
            proj = cam[:, :2] / cam[:, 2:3] @ K[:2, :2].T + K[:2, 2]
            x_lo, y_lo = max(x_lo, int(np.floor(proj[:, 0].min())) - 1), max(y_lo, int(np.floor(proj[:, 1].min())) - 1)
            x_hi, y_hi = min(x_hi, int(np.ceil(proj[:, 0].max())) + 1), min(y_hi, int(np.ceil(proj[:, 1].max())) + 1)
        empty = (-1, -1, -1, -1)
        if x_hi < x_lo or y_hi < y_lo:
            return InstanceGT(k, s.obj_id, s.variant_id, s.is_target, T_m2c, empty, empty, 0, 0, 0, 0.0)
        bw, bh = x_hi - x_lo + 1, y_hi - y_lo + 1
        rays, us, vs = pixel_rays(K, bw, bh, x_lo, y_lo)
        ui, vi = us.astype(np.int64), vs.astype(np.int64)
        inside = (ui >= 0) & (ui < width) & (vi >= 0) & (vi < height)
        seen_in_scene = np.zeros(len(ui), bool)
        seen_in_scene[inside] = instance[vi[inside], ui[inside]] == k
        # Where the scene's surface lies beyond the object's farthest point, no ray can meet the
        # object (it would have been hit first): no amodal ray is needed there.
        beyond = np.zeros(len(ui), bool)
        beyond[inside] = depth[vi[inside], ui[inside]] > cam[:, 2].max() + 1e-6
        silhouette = seen_in_scene.copy()
        obj_depth = np.zeros(len(ui))
        obj_depth[seen_in_scene] = depth[vi[seen_in_scene], ui[seen_in_scene]]
        todo = np.flatnonzero(~seen_in_scene & ~beyond)
        hits, _, _ = self._cast(T_w2c, rays[todo], placed.scene)
        silhouette[todo[hits.hit]] = True
        obj_depth[todo[hits.hit]] = hits.t[hits.hit]  # ray z = 1: the parameter is the z-depth
        px_all = int(silhouette.sum())
        bbox_obj = bbox_of(vi[silhouette], ui[silhouette])
        in_img = silhouette & inside
        ys, xs, d_obj = vi[in_img], ui[in_img], obj_depth[in_img]
        d_scene = depth[ys, xs]
        visible = visible_pixels(ys, xs, d_obj, d_scene, K, self.cfg.visib_delta)
        bit = np.uint64(1) << np.uint64(k - 1)
        amodal_bits[ys, xs] |= bit
        visib_bits[ys[visible], xs[visible]] |= bit
        px_visib = int(visible.sum())
        return InstanceGT(k, s.obj_id, s.variant_id, s.is_target, T_m2c, bbox_obj, bbox_of(ys[visible], xs[visible]),
                          px_all, int((d_scene > 0).sum()), px_visib, visib_fraction(px_visib, px_all))
