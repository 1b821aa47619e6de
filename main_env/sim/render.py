"""Ray casting the city with Intel Embree (trimesh + embreex), then shading on the CPU.

Embree finds the first triangle each ray hits; everything else (distance, label, instance,
texture, sun shading and shadows) is computed here from that triangle, its object and the
world position of the hit, vectorized over all pixels of a frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from main_env.data.schema import NO_INSTANCE, SKY
from main_env.errors import ConfigError
from main_env.sim.city import (
    MAT_FACADE,
    MAT_GLASS,
    MAT_GROUND,
    MAT_PLAIN,
    City,
    hash01,
    value_noise,
)


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera: image size in pixels and horizontal field of view in degrees."""

    height: int = 128
    width: int = 128
    fov_deg: float = 90.0
    stride: int = 4  # the feature-grid stride the image size must be a multiple of

    def __post_init__(self) -> None:
        for name in ("height", "width"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v <= 0 or v % self.stride:
                raise ConfigError(
                    f"camera {name} must be a positive multiple of the grid stride "
                    f"{self.stride}, got {v!r}"
                )
        if not 10.0 <= self.fov_deg <= 150.0:
            raise ConfigError(f"camera fov_deg must be in [10, 150], got {self.fov_deg}")

    def intrinsics(self) -> np.ndarray:
        """float64 (3, 3) K with square pixels and the principal point at the centre."""
        f = (self.width / 2) / np.tan(np.radians(self.fov_deg) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])


@dataclass(frozen=True)
class LightConfig:
    """Directional sun: azimuth/elevation in degrees, ambient share, shadows on or off."""

    azimuth_deg: float = 35.0
    elevation_deg: float = 50.0
    ambient: float = 0.42
    shadows: bool = True

    def direction(self) -> np.ndarray:
        az, el = np.radians(self.azimuth_deg), np.radians(self.elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


class PosedScene:
    """The city frozen at one instant: Embree intersectors plus per-face geometry.

    The static city's BVH is built once per city and reused; only the moving objects
    (a few thousand triangles) get a fresh BVH per instant. A ray's hit is the nearer of
    the two scenes' first hits; triangle indices follow ``city.faces`` (static first).
    """

    def __init__(self, city: City, t: float) -> None:
        self.city = city
        self.t = float(t)
        self.object_poses = city.dynamic_poses(t)
        vertices = city.scene_vertices(self.object_poses)
        n_static = len(city.static_faces)
        self._n_static = n_static
        self.static = _static_intersector(city)
        n_static_v = len(city.static_vertices)
        dyn_faces = city.faces[n_static:] - n_static_v
        self.dynamic = None
        if len(dyn_faces):
            self.dynamic = RayMeshIntersector(trimesh.Trimesh(
                vertices=vertices[n_static_v:], faces=dyn_faces, process=False))
        tri = vertices[city.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self.face_origin = tri[:, 0]
        # Inverse poses of the moving objects, for textures that move with them.
        self._inv = np.linalg.inv(self.object_poses) if len(self.object_poses) else None
        self._dyn_index = np.full(city.num_objects, -1, np.int64)
        self._dyn_index[city.dynamic_ids] = np.arange(len(city.dynamic_ids))

    def _distance(self, tri: np.ndarray, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        hit = tri >= 0
        dist = np.full(len(dirs), np.inf)
        n = self.face_normals[tri[hit]]
        num = np.einsum("ij,ij->i", self.face_origin[tri[hit]] - origins[hit], n)
        den = np.einsum("ij,ij->i", dirs[hit], n)
        dist[hit] = num / np.where(np.abs(den) < 1e-12, 1e-12, den)
        return dist

    def first_hits(self, origins: np.ndarray, dirs: np.ndarray):
        """Unit ``dirs`` (P, 3) -> (triangle index (P,), -1 on a miss; distance (P,))."""
        tri = self.static.intersects_first(origins, dirs)
        dist = self._distance(tri, origins, dirs)
        if self.dynamic is not None:
            dtri = self.dynamic.intersects_first(origins, dirs)
            dtri = np.where(dtri >= 0, dtri + self._n_static, -1)
            ddist = self._distance(dtri, origins, dirs)
            nearer = ddist < dist
            tri = np.where(nearer, dtri, tri)
            dist = np.where(nearer, ddist, dist)
        return tri, dist

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """bool (P,): does the ray hit anything at all (shadow rays)."""
        blocked = self.static.intersects_first(origins, dirs) >= 0
        if self.dynamic is not None:
            rest = ~blocked
            blocked[rest] = self.dynamic.intersects_first(origins[rest], dirs[rest]) >= 0
        return blocked


def _static_intersector(city: City) -> RayMeshIntersector:
    cached = city._static_intersector
    if cached is None:
        mesh = trimesh.Trimesh(vertices=city.static_vertices, faces=city.static_faces,
                               process=False)
        cached = RayMeshIntersector(mesh)
        city._static_intersector = cached
    return cached


class Renderer:
    """Renders frames of a city: rgb, z-depth, semantic labels and instance ids."""

    def __init__(self, camera: CameraConfig, light: LightConfig | None = None) -> None:
        self.camera = camera
        self.light = light or LightConfig()
        self.K = camera.intrinsics()
        h, w = camera.height, camera.width
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        # Camera-frame ray directions with z = 1, so z-depth = distance / |ray|.
        rays = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                         np.ones_like(u)], axis=-1).reshape(-1, 3)
        self._ray_norm = np.linalg.norm(rays, axis=1)
        self._rays_unit = rays / self._ray_norm[:, None]
        self._sun = self.light.direction()

    def render(self, scene: PosedScene, pose: np.ndarray) -> dict[str, np.ndarray]:
        """pose: float64 (4, 4) world-from-camera (OpenCV axes).

        Returns rgb uint8 (H, W, 3), depth float32 (H, W) (inf on sky), semantic uint8
        (H, W) and instance int32 (H, W).
        """
        h, w = self.camera.height, self.camera.width
        city = scene.city
        dirs = self._rays_unit @ pose[:3, :3].T
        origins = np.broadcast_to(pose[:3, 3], dirs.shape)
        tri, dist = scene.first_hits(np.ascontiguousarray(origins), dirs)
        hit = tri >= 0
        obj = np.where(hit, city.face_obj[np.maximum(tri, 0)], NO_INSTANCE).astype(np.int32)
        semantic = np.full(h * w, SKY, np.uint8)
        depth = np.full(h * w, np.inf, np.float32)
        depth[hit] = (dist[hit] / self._ray_norm[hit]).astype(np.float32)
        rgb = self._sky(dirs)

        ht = tri[hit]
        hobj = obj[hit]
        pts = origins[hit] + dirs[hit] * dist[hit, None]
        normals = scene.face_normals[ht]
        # Shade the side facing the camera.
        flip = np.einsum("ij,ij->i", normals, dirs[hit]) > 0
        normals[flip] *= -1
        mat = city.face_mat[ht]
        base = city.face_color[ht].astype(np.float64)
        labels = city.obj_class[hobj].copy()

        g = mat == MAT_GROUND
        if g.any():
            glab, gcol = city.ground_appearance(pts[g, :2])
            labels[g] = glab
            base[g] = gcol
        f = mat == MAT_FACADE
        if f.any():
            base[f] = _facade(base[f], pts[f], normals[f], city.obj_params[hobj[f]], hobj[f])
        pl = (mat == MAT_PLAIN) | (mat == MAT_GLASS)
        if pl.any():
            local = _local_points(scene, pts[pl], hobj[pl])
            grain = value_noise(local[:, 0] * 4.0 + local[:, 2] * 3.0,
                                local[:, 1] * 4.0 - local[:, 2] * 2.0, int(city.seed))
            base[pl] *= (0.88 + 0.24 * grain)[:, None]
        gl = mat == MAT_GLASS
        if gl.any():
            sky_ref = self._sky(np.where(normals[gl, 2:3] > 0.5, [[0, 0, 1.0]], normals[gl]))
            base[gl] = 0.75 * base[gl] + 0.25 * sky_ref

        lambert = np.clip(normals @ self._sun, 0.0, 1.0)
        if self.light.shadows:
            lit = lambert > 0
            idx = np.flatnonzero(lit)
            if len(idx):
                shadow_o = pts[idx] + normals[idx] * 0.05
                blocked = scene.occluded(shadow_o, np.broadcast_to(self._sun, shadow_o.shape))
                lambert[idx[blocked]] = 0.0
        a = self.light.ambient
        shade = a + (1.0 - a) * lambert
        # Ambient occlusion-ish darkening near the ground makes edges readable.
        shade *= np.where(mat == MAT_GROUND, 1.0, 0.85 + 0.15 * np.clip(pts[:, 2] / 6.0, 0, 1))
        rgb[hit] = base * shade[:, None]
        semantic[hit] = labels
        return {
            "rgb": np.clip(rgb, 0, 255).astype(np.uint8).reshape(h, w, 3),
            "depth": depth.reshape(h, w),
            "semantic": semantic.reshape(h, w),
            "instance": obj.reshape(h, w),
        }

    @staticmethod
    def _sky(dirs: np.ndarray) -> np.ndarray:
        up = np.clip(dirs[:, 2], 0.0, 1.0)[:, None]
        horizon = np.array([205.0, 215.0, 228.0])
        zenith = np.array([95.0, 140.0, 205.0])
        return horizon * (1 - up) + zenith * up


def _local_points(scene: PosedScene, pts: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """World points on objects -> object-local points (identity for static objects)."""
    out = pts.copy()
    if scene._inv is None:
        return out
    di = scene._dyn_index[obj]
    moving = di >= 0
    if moving.any():
        inv = scene._inv[di[moving]]
        out[moving] = np.einsum("pij,pj->pi", inv[:, :3, :3], pts[moving]) + inv[:, :3, 3]
    return out


def _facade(base: np.ndarray, pts: np.ndarray, normals: np.ndarray, params: np.ndarray,
            obj: np.ndarray) -> np.ndarray:
    """Window grids on walls (per-building spacing, size, tint and lit windows)."""
    spacing, floor_h, wfrac, hfrac, tint, lit_frac = params.T
    wall = np.abs(normals[:, 2]) < 0.5
    along = np.where(np.abs(normals[:, 0]) > np.abs(normals[:, 1]), pts[:, 1], pts[:, 0])
    z = pts[:, 2]
    col_i = np.floor(along / spacing)
    row_i = np.floor(z / floor_h)
    fs = along / spacing - col_i
    fz = z / floor_h - row_i
    window = wall & (np.abs(fs - 0.5) < wfrac / 2) & (fz > 0.25) & (fz < 0.25 + hfrac) & (
        row_i >= 1)
    glass_cool = np.array([55.0, 70.0, 90.0])
    glass_warm = np.array([90.0, 70.0, 50.0])
    glass = glass_cool * (1 - tint[:, None]) + glass_warm * tint[:, None]
    rnd = hash01(col_i.astype(np.int64) * 31 + obj, row_i.astype(np.int64), 7)
    lit = rnd < lit_frac
    glass = np.where(lit[:, None], [235.0, 215.0, 150.0], glass * (0.8 + 0.4 * rnd[:, None]))
    # Ground floor: a darker band of shop fronts.
    shop = wall & (row_i < 1) & (fz > 0.15) & (fz < 0.85) & (np.abs(fs - 0.5) < 0.42)
    out = base.copy()
    out[window] = glass[window]
    out[shop] = 0.55 * base[shop] + 0.45 * glass[shop]
    # Floor lines keep facades matchable even between windows.
    ledge = wall & (fz < 0.06)
    out[ledge] *= 0.8
    return out
