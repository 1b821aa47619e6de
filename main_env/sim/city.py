"""A deterministic, seeded procedural city: street grid, buildings, props and traffic.

The city is plain geometry plus per-face appearance: triangle soups with, for each face,
the object it belongs to, a material kind and a base colour; and, for each object, its
semantic class and material parameters. ``City.scene_at(t)`` poses the moving objects
(vehicles, pedestrians) at time ``t``; the renderer ray casts that soup with Embree.

World frame: x east, y north, z up, metres. Street centre lines run along x = i * pitch
and y = j * pitch for i, j in 0..blocks; block (bx, by) lies between them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from main_env.data.schema import (
    BUILDING,
    BUS,
    CAR,
    PERSON,
    POLE,
    ROAD,
    SIDEWALK,
    TRUCK,
    VEGETATION,
)

# Material kinds: how the renderer textures a face.
MAT_GROUND = 0  # label and colour from the world position (road, markings, sidewalk, grass)
MAT_FACADE = 1  # base colour with a per-building window grid
MAT_PLAIN = 2  # base colour with fine value noise
MAT_GLASS = 3  # dark, slightly reflective (vehicle windows)

#: Instance id of the ground (instance 0 is "no hit").
GROUND_INSTANCE = 1


@dataclass(frozen=True)
class CityConfig:
    """Layout of one procedural city. Distances in metres."""

    blocks: tuple[int, int] = (6, 6)
    flight_margin: int = 1  # rings of blocks around the area the swarm flies over
    block_size: float = 40.0
    road_width: float = 12.0
    sidewalk_width: float = 3.0
    park_prob: float = 0.12
    building_height: tuple[float, float] = (6.0, 24.0)
    tower_prob: float = 0.15
    tower_height: float = 26.0
    cars: int = 110
    buses: int = 14
    trucks: int = 20
    persons: int = 60
    trees_per_side: int = 3
    lamp_spacing: float = 18.0
    margin: float = 200.0

    @property
    def pitch(self) -> float:
        return self.block_size + self.road_width


@dataclass
class DynamicObject:
    """A rigid object that follows a closed polyline path at constant speed."""

    instance: int
    cls: int
    path: np.ndarray  # float64 (P, 2) closed polyline in the xy plane (last != first)
    speed: float  # m/s along the path
    s0: float  # arc length at t = 0
    lateral: float  # offset to the right of the direction of travel
    z: float  # height of the object's origin

    def __post_init__(self) -> None:
        seg = np.roll(self.path, -1, axis=0) - self.path
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self._dir = seg / self._seg_len[:, None]

    def pose(self, t: float) -> np.ndarray:
        """float64 (4, 4) world-from-object at time t (x forward, y left, z up)."""
        s = (self.s0 + self.speed * t) % self._cum[-1]
        i = int(np.searchsorted(self._cum, s, side="right") - 1)
        i = min(i, len(self._dir) - 1)
        d = self._dir[i]
        xy = self.path[i] + d * (s - self._cum[i])
        right = np.array([d[1], -d[0]])
        xy = xy + right * self.lateral
        m = np.eye(4)
        m[:2, 0] = d
        m[:2, 1] = [-d[1], d[0]]
        m[:3, 3] = [xy[0], xy[1], self.z]
        return m


@dataclass
class Parts:
    """A growing triangle soup with per-face attributes."""

    vertices: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    face_obj: list = field(default_factory=list)
    face_mat: list = field(default_factory=list)
    face_color: list = field(default_factory=list)
    count: int = 0

    def add(self, v: np.ndarray, f: np.ndarray, obj: int, mat, color) -> None:
        nf = len(f)
        self.vertices.append(v)
        self.faces.append(f + self.count)
        self.count += len(v)
        self.face_obj.append(np.full(nf, obj, np.int32))
        self.face_mat.append(np.broadcast_to(np.asarray(mat, np.uint8), (nf,)).copy())
        self.face_color.append(
            np.broadcast_to(np.asarray(color, np.float32), (nf, 3)).copy()
        )

    def arrays(self):
        return (
            np.concatenate(self.vertices).astype(np.float64),
            np.concatenate(self.faces).astype(np.int64),
            np.concatenate(self.face_obj),
            np.concatenate(self.face_mat),
            np.concatenate(self.face_color),
        )


_BOX = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
_BOX_V = np.asarray(_BOX.vertices) + [0.0, 0.0, 0.5]  # unit box standing on z = 0
_BOX_F = np.asarray(_BOX.faces)
_BOX_N = np.asarray(_BOX.face_normals)
_SPHERE = trimesh.creation.icosphere(subdivisions=1)
_SPHERE_V = np.asarray(_SPHERE.vertices)
_SPHERE_F = np.asarray(_SPHERE.faces)


def _box(center_xy, size, z0=0.0, yaw=0.0):
    """Vertices of an (optionally yawed) box with its base at height z0."""
    v = _BOX_V * np.asarray(size, dtype=np.float64)
    if yaw:
        c, s = np.cos(yaw), np.sin(yaw)
        v = v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])
    return v + [center_xy[0], center_xy[1], z0]


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, r = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, r, p), (q, v, p), (p, v, r), (p, q, v), (r, p, v), (v, p, q)][i]) * 255


class City:
    """A procedural city built from ``CityConfig`` and a seed.

    Attributes (static part, then dynamic objects appended):
      face_obj: int32 (F,) object index of each face; face_mat: uint8 (F,); face_color:
      float32 (F, 3) base RGB in 0..255; obj_class: uint8 (O,) AirSim-MAP class of each
      object; obj_params: float32 (O, 6) material parameters (facade: window spacing,
      floor height, window width and height fractions, window tint, lit fraction).
      Object index == instance id; index 0 is unused ("no hit"), 1 is the ground.
    """

    def __init__(self, config: CityConfig, seed: int) -> None:
        self.config = config
        self.seed = int(seed)
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(0xC1,)))
        self._obj_class: list[int] = [0, ROAD]
        self._obj_params: list[np.ndarray] = [np.zeros(6, np.float32)] * 2
        parts = Parts()
        nx, ny = config.blocks
        p, rw = config.pitch, config.road_width
        self.extent = np.array([[-rw / 2, -rw / 2], [nx * p + rw / 2, ny * p + rw / 2]])
        self.is_park = rng.random((nx, ny)) < config.park_prob
        # The ground: one large quad; its labels and colours come from the world position.
        m = config.margin
        (x0, y0), (x1, y1) = self.extent
        gv = np.array([[x0 - m, y0 - m, 0], [x1 + m, y0 - m, 0], [x1 + m, y1 + m, 0],
                       [x0 - m, y1 + m, 0]], dtype=np.float64)
        parts.add(gv, np.array([[0, 1, 2], [0, 2, 3]]), GROUND_INSTANCE, MAT_GROUND, (0, 0, 0))
        self.building_params: list[np.ndarray] = []
        for bx in range(nx):
            for by in range(ny):
                self._build_block(parts, rng, bx, by)
        self._build_street_props(parts, rng)
        (self.static_vertices, self.static_faces, so, sm, sc) = parts.arrays()
        self.num_static_objects = len(self._obj_class)
        self.dynamic: list[DynamicObject] = []
        dyn = Parts()
        self._dyn_templates: list[np.ndarray] = []
        self._build_traffic(dyn, rng)
        if self.dynamic:
            _, dyn_faces, do, dm, dc = dyn.arrays()
            self._dyn_vertex_counts = np.array([len(v) for v in self._dyn_templates])
            self._dyn_local = np.concatenate(self._dyn_templates)
        else:
            dyn_faces = np.zeros((0, 3), np.int64)
            do, dm, dc = (np.zeros(0, np.int32), np.zeros(0, np.uint8),
                          np.zeros((0, 3), np.float32))
            self._dyn_vertex_counts = np.zeros(0, np.int64)
            self._dyn_local = np.zeros((0, 3))
        self.faces = np.concatenate([self.static_faces, dyn_faces + len(self.static_vertices)])
        self.face_obj = np.concatenate([so, do])
        self.face_mat = np.concatenate([sm, dm])
        self.face_color = np.concatenate([sc, dc])
        self.obj_class = np.array(self._obj_class, np.uint8)
        self.obj_params = np.stack(self._obj_params).astype(np.float32)
        self.dynamic_ids = np.array([d.instance for d in self.dynamic], np.int32)
        self.dynamic_classes = self.obj_class[self.dynamic_ids]
        self._static_intersector = None  # built by the renderer on first use, then reused

    # ------------------------------------------------------------------ construction
    def _new_object(self, cls: int, params=None) -> int:
        self._obj_class.append(cls)
        self._obj_params.append(
            np.zeros(6, np.float32) if params is None else np.asarray(params, np.float32)
        )
        return len(self._obj_class) - 1

    def _build_block(self, parts: Parts, rng, bx: int, by: int) -> None:
        c = self.config
        p, rw, sw = c.pitch, c.road_width, c.sidewalk_width
        lo = np.array([bx * p + rw / 2 + sw, by * p + rw / 2 + sw])
        hi = np.array([(bx + 1) * p - rw / 2 - sw, (by + 1) * p - rw / 2 - sw])
        if self.is_park[bx, by]:
            for _ in range(int(rng.integers(5, 10))):
                self._tree(parts, rng, rng.uniform(lo + 2, hi - 2))
            return
        # Split the lot into a grid of 1-3 x 1-3 parcels, one building each.
        nsx, nsy = int(rng.integers(1, 4)), int(rng.integers(1, 4))
        xs = np.sort(np.concatenate([[lo[0], hi[0]], rng.uniform(lo[0] + 8, hi[0] - 8, nsx - 1)]))
        ys = np.sort(np.concatenate([[lo[1], hi[1]], rng.uniform(lo[1] + 8, hi[1] - 8, nsy - 1)]))
        for i in range(nsx):
            for j in range(nsy):
                a = np.array([xs[i], ys[j]])
                b = np.array([xs[i + 1], ys[j + 1]])
                if np.any(b - a < 5.0):
                    continue
                setback = rng.uniform(0.0, 2.5, size=4)
                a2 = a + setback[:2]
                b2 = b - setback[2:]
                size = b2 - a2
                if np.any(size < 4.0):
                    continue
                self._building(parts, rng, (a2 + b2) / 2, size)

    def _building(self, parts: Parts, rng, center, size) -> None:
        c = self.config
        if rng.random() < c.tower_prob:
            height = rng.uniform(c.building_height[1], c.tower_height)
        else:
            height = rng.uniform(*c.building_height)
        hue = rng.random()
        wall = _hsv_to_rgb(hue, rng.uniform(0.08, 0.55), rng.uniform(0.45, 0.95))
        roof = _hsv_to_rgb((hue + rng.uniform(-0.1, 0.1)) % 1.0, rng.uniform(0.0, 0.3),
                           rng.uniform(0.3, 0.7))
        params = np.array([
            rng.uniform(2.0, 4.5),  # window spacing along the facade
            rng.uniform(2.8, 4.2),  # floor height
            rng.uniform(0.3, 0.75),  # window width fraction
            rng.uniform(0.35, 0.7),  # window height fraction
            rng.uniform(0.0, 1.0),  # window tint (0 blue-grey .. 1 warm brown)
            rng.uniform(0.0, 0.35),  # fraction of lit windows
        ])
        obj = self._new_object(BUILDING, params)
        self.building_params.append(np.concatenate([params, wall, [height, *size]]))
        tiers = [(np.asarray(size, float), 0.0, height)]
        if height > 14 and rng.random() < 0.4:  # a set-back upper tier
            shrink = rng.uniform(0.55, 0.8)
            split = height * rng.uniform(0.5, 0.75)
            tiers = [(tiers[0][0], 0.0, split), (tiers[0][0] * shrink, split, height - split)]
        for tsize, z0, h in tiers:
            v = _box(center, (tsize[0], tsize[1], h), z0=z0)
            colors = np.where(np.abs(_BOX_N[:, 2:3]) > 0.5, roof, wall)
            parts.add(v, _BOX_F, obj, MAT_FACADE, colors)

    def _tree(self, parts: Parts, rng, xy) -> None:
        obj = self._new_object(VEGETATION)
        trunk_h = rng.uniform(2.0, 3.5)
        parts.add(_box(xy, (0.4, 0.4, trunk_h)), _BOX_F, obj, MAT_PLAIN,
                  _hsv_to_rgb(0.08, 0.5, rng.uniform(0.3, 0.45)))
        r = rng.uniform(1.8, 3.2)
        v = _SPHERE_V * [r, r, r * rng.uniform(0.8, 1.2)] + [xy[0], xy[1], trunk_h + r * 0.8]
        parts.add(v, _SPHERE_F, obj, MAT_PLAIN,
                  _hsv_to_rgb(rng.uniform(0.2, 0.33), rng.uniform(0.45, 0.8),
                              rng.uniform(0.35, 0.6)))

    def _pole(self, parts: Parts, rng, xy, yaw: float) -> None:
        obj = self._new_object(POLE)
        grey = _hsv_to_rgb(0.0, 0.0, rng.uniform(0.35, 0.6))
        h = rng.uniform(6.0, 8.0)
        parts.add(_box(xy, (0.3, 0.3, h)), _BOX_F, obj, MAT_PLAIN, grey)
        arm = np.array([np.cos(yaw), np.sin(yaw)]) * 1.2
        parts.add(_box(np.asarray(xy) + arm, (2.4, 0.2, 0.2), z0=h - 0.2, yaw=yaw), _BOX_F, obj,
                  MAT_PLAIN, grey)

    def _build_street_props(self, parts: Parts, rng) -> None:
        c = self.config
        nx, ny = c.blocks
        p, rw, sw = c.pitch, c.road_width, c.sidewalk_width
        edge = rw / 2 + sw * 0.5  # middle of the sidewalk, from the street centre line
        for bx in range(nx):
            for by in range(ny):
                x0, y0 = bx * p, by * p
                # Lamps along each side of the block, facing the street.
                for side in range(4):
                    length = c.block_size
                    n_lamps = max(1, int(length // c.lamp_spacing))
                    for k in range(n_lamps):
                        s = rw / 2 + (k + 0.5) * length / n_lamps + rng.uniform(-2, 2)
                        if side == 0:
                            xy, yaw = (x0 + s, y0 + edge), -np.pi / 2
                        elif side == 1:
                            xy, yaw = (x0 + s, y0 + p - edge), np.pi / 2
                        elif side == 2:
                            xy, yaw = (x0 + edge, y0 + s), np.pi
                        else:
                            xy, yaw = (x0 + p - edge, y0 + s), 0.0
                        if rng.random() < 0.7:
                            self._pole(parts, rng, xy, yaw)
                    for _ in range(c.trees_per_side):
                        s = rng.uniform(rw / 2 + 2, p - rw / 2 - 2)
                        off = edge + rng.uniform(-0.3, 0.3)
                        xy = [(x0 + s, y0 + off), (x0 + s, y0 + p - off),
                              (x0 + off, y0 + s), (x0 + p - off, y0 + s)][side]
                        if rng.random() < 0.6:
                            self._tree(parts, rng, xy)

    def _loop(self, rng, inset: float) -> np.ndarray:
        """A random rectangular loop of street centre lines, as a closed polyline."""
        nx, ny = self.config.blocks
        p = self.config.pitch
        i0, i1 = np.sort(rng.choice(nx + 1, 2, replace=False))
        j0, j1 = np.sort(rng.choice(ny + 1, 2, replace=False))
        pts = np.array([[i0 * p + inset, j0 * p + inset], [i1 * p - inset, j0 * p + inset],
                        [i1 * p - inset, j1 * p - inset], [i0 * p + inset, j1 * p - inset]])
        return pts[::-1].copy() if rng.random() < 0.5 else pts

    def _build_traffic(self, parts: Parts, rng) -> None:
        c = self.config
        kinds = [CAR] * c.cars + [BUS] * c.buses + [TRUCK] * c.trucks
        for cls in kinds:
            obj = self._new_object(cls)
            if cls == CAR:
                length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.95)
                body = _box((0, 0), (length, width, 0.8), z0=0.3)
                cabin = _box((-0.1 * length, 0), (length * 0.5, width * 0.9, 0.6), z0=1.1)
                paint = _hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.9), rng.uniform(0.2, 0.95))
                v = np.concatenate([body, cabin])
                f = np.concatenate([_BOX_F, _BOX_F + 8])
                colors = np.concatenate([np.tile(paint, (12, 1)), np.tile([40, 45, 55], (12, 1))])
                mats = np.r_[np.full(12, MAT_PLAIN), np.full(12, MAT_GLASS)]
                speed = rng.uniform(5.0, 10.0)
            elif cls == BUS:
                length, width = rng.uniform(10.5, 12.5), 2.5
                body = _box((0, 0), (length, width, 2.6), z0=0.35)
                band = _box((0.0, 0), (length * 0.96, width + 0.04, 0.9), z0=1.6)
                paint = _hsv_to_rgb(rng.choice([0.0, 0.12, 0.33, 0.6]), rng.uniform(0.5, 0.9),
                                    rng.uniform(0.6, 0.95))
                v = np.concatenate([body, band])
                f = np.concatenate([_BOX_F, _BOX_F + 8])
                colors = np.concatenate([np.tile(paint, (12, 1)), np.tile([35, 40, 50], (12, 1))])
                mats = np.r_[np.full(12, MAT_PLAIN), np.full(12, MAT_GLASS)]
                speed = rng.uniform(3.0, 6.0)
            else:
                length, width = rng.uniform(7.0, 9.0), 2.45
                cab = _box((length / 2 - 1.1, 0), (2.2, width, 2.2), z0=0.4)
                cargo = _box((-1.1, 0), (length - 2.4, width, 3.0), z0=0.5)
                paint = _hsv_to_rgb(rng.random(), rng.uniform(0.3, 0.9), rng.uniform(0.4, 0.9))
                box_c = _hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.3), rng.uniform(0.7, 0.95))
                v = np.concatenate([cab, cargo])
                f = np.concatenate([_BOX_F, _BOX_F + 8])
                colors = np.concatenate([np.tile(paint, (12, 1)), np.tile(box_c, (12, 1))])
                mats = np.full(24, MAT_PLAIN)
                speed = rng.uniform(4.0, 8.0)
            path = self._loop(rng, inset=0.0)
            self._add_dynamic(parts, obj, cls, v, f, mats, colors, path, speed,
                              lateral=c.road_width / 4, rng=rng)
        for _ in range(c.persons):
            obj = self._new_object(PERSON)
            body = _box((0, 0), (0.35, 0.5, 1.45))
            head = _box((0, 0), (0.25, 0.25, 0.28), z0=1.45)
            shirt = _hsv_to_rgb(rng.random(), rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9))
            v = np.concatenate([body, head])
            f = np.concatenate([_BOX_F, _BOX_F + 8])
            colors = np.concatenate([np.tile(shirt, (12, 1)), np.tile([200, 160, 130], (12, 1))])
            # Pedestrians walk around one block on its sidewalk.
            nx, ny = self.config.blocks
            bx, by = int(rng.integers(nx)), int(rng.integers(ny))
            p = self.config.pitch
            inset = c.road_width / 2 + c.sidewalk_width / 2
            lo, hi = np.array([bx, by]) * p + inset, np.array([bx + 1, by + 1]) * p - inset
            path = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
            if rng.random() < 0.5:
                path = path[::-1].copy()
            self._add_dynamic(parts, obj, PERSON, v, f, np.full(24, MAT_PLAIN), colors, path,
                              rng.uniform(0.8, 1.6), lateral=rng.uniform(-0.8, 0.8), rng=rng)

    def _add_dynamic(self, parts, obj, cls, v, f, mats, colors, path, speed, lateral, rng):
        total = float(np.sum(np.linalg.norm(np.roll(path, -1, 0) - path, axis=1)))
        self.dynamic.append(DynamicObject(obj, cls, path, speed, rng.uniform(0, total),
                                          lateral, 0.0))
        self._dyn_templates.append(v)
        parts.add(v, f, obj, 0, (0, 0, 0))
        parts.face_mat[-1] = mats.astype(np.uint8)
        parts.face_color[-1] = colors.astype(np.float32)

    # ------------------------------------------------------------------ queries
    @property
    def num_objects(self) -> int:
        return len(self.obj_class)

    def flight_grid(self) -> tuple[tuple[int, int], tuple[int, int]]:
        """``flight_grid(self.config)``."""
        return flight_grid(self.config)

    def dynamic_poses(self, t: float) -> np.ndarray:
        """float64 (O_dyn, 4, 4) world-from-object poses of the moving objects at time t."""
        if not self.dynamic:
            return np.zeros((0, 4, 4))
        return np.stack([d.pose(t) for d in self.dynamic])

    def scene_vertices(self, poses: np.ndarray) -> np.ndarray:
        """float64 (V, 3) all vertices with the moving objects at ``poses`` (O_dyn, 4, 4)."""
        if not self.dynamic:
            return self.static_vertices
        per_vertex = np.repeat(poses, self._dyn_vertex_counts, axis=0)
        moved = np.einsum("vij,vj->vi", per_vertex[:, :3, :3], self._dyn_local)
        moved += per_vertex[:, :3, 3]
        return np.concatenate([self.static_vertices, moved])

    def ground_appearance(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """xy: float64 (P, 2) ground points -> (labels uint8 (P,), colours float32 (P, 3))."""
        c = self.config
        p, rw, sw = c.pitch, c.road_width, c.sidewalk_width
        x, y = xy[:, 0], xy[:, 1]
        (x0, y0), (x1, y1) = self.extent
        inside = (x > x0 - sw) & (x < x1 + sw) & (y > y0 - sw) & (y < y1 + sw)
        # Signed offsets from the nearest N-S and E-W centre lines.
        ox = x - np.round(x / p) * p
        oy = y - np.round(y / p) * p
        within_x = (x > x0) & (x < x1)
        within_y = (y > y0) & (y < y1)
        road_ns = (np.abs(ox) < rw / 2) & within_y & inside
        road_ew = (np.abs(oy) < rw / 2) & within_x & inside
        road = road_ns | road_ew
        walk = inside & ~road & ((np.abs(ox) < rw / 2 + sw) | (np.abs(oy) < rw / 2 + sw))
        nx, ny = c.blocks
        bx = np.clip(np.floor(x / p).astype(int), 0, nx - 1)
        by = np.clip(np.floor(y / p).astype(int), 0, ny - 1)
        park = inside & ~road & ~walk & self.is_park[bx, by]
        lot = inside & ~road & ~walk & ~park

        labels = np.full(len(x), VEGETATION, np.uint8)
        labels[road] = ROAD
        labels[walk | lot] = SIDEWALK
        n1 = value_noise(x * 1.3, y * 1.3, self.seed)
        n2 = value_noise(x * 0.15, y * 0.15, self.seed + 1)
        col = np.empty((len(x), 3), np.float32)
        grass = np.array([78, 118, 48], np.float32)
        col[:] = grass * (0.75 + 0.35 * n1[:, None]) * (0.85 + 0.3 * n2[:, None])
        asphalt = (62 + 20 * n1 + 10 * n2)[:, None] * np.array([1.0, 1.0, 1.07], np.float32)
        col[road] = asphalt[road]
        # Lane markings: dashed centre lines away from intersections, and crosswalks.
        centre_ns = road_ns & ~road_ew & (np.abs(ox) < 0.15) & (np.mod(y, 6.0) < 3.0)
        centre_ew = road_ew & ~road_ns & (np.abs(oy) < 0.15) & (np.mod(x, 6.0) < 3.0)
        cross_ns = road_ns & ~road_ew & (np.abs(oy) > rw / 2 + 0.5) & (
            np.abs(oy) < rw / 2 + 3.0) & (np.mod(x, 1.2) < 0.6)
        cross_ew = road_ew & ~road_ns & (np.abs(ox) > rw / 2 + 0.5) & (
            np.abs(ox) < rw / 2 + 3.0) & (np.mod(y, 1.2) < 0.6)
        col[centre_ns | centre_ew] = (225, 200, 90)
        col[cross_ns | cross_ew] = (215, 215, 210)
        tiles = (np.mod(x, 1.5) < 0.08) | (np.mod(y, 1.5) < 0.08)
        paving = (150 + 35 * n2 + 10 * n1)[:, None] * np.array([1.0, 0.97, 0.92], np.float32)
        paving = np.where(tiles[:, None], paving * 0.75, paving)
        col[walk] = paving[walk]
        tint = value_noise(bx.astype(float) * 7.1, by.astype(float) * 3.3, self.seed + 2)
        courtyard = (120 + 40 * tint + 15 * n1)[:, None] * np.array([1.0, 0.9, 0.78], np.float32)
        col[lot] = courtyard[lot]
        return labels, col


def value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth deterministic 2-D value noise in [0, 1], bilinear between integer lattice points."""
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    ix = ix.astype(np.int64)
    iy = iy.astype(np.int64)
    a = hash01(ix, iy, seed)
    b = hash01(ix + 1, iy, seed)
    c = hash01(ix, iy + 1, seed)
    d = hash01(ix + 1, iy + 1, seed)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """A per-lattice-point pseudo-random value in [0, 1) (integer hash, no RNG state)."""
    h = (ix.astype(np.uint64) * np.uint64(374761393)
         + iy.astype(np.uint64) * np.uint64(668265263)
         + np.uint64(seed % (2**31)) * np.uint64(2654435761))
    h = (h ^ (h >> np.uint64(13))) * np.uint64(1274126177)
    h = h ^ (h >> np.uint64(16))
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(0x1000000)


def flight_grid(config: CityConfig) -> tuple[tuple[int, int], tuple[int, int]]:
    """Inclusive (lo, hi) grid indices of the intersections a swarm may fly to in a city
    of ``config``: the city keeps ``flight_margin`` rings of blocks around them, so views
    stay urban (it depends on the layout's size alone, not on the city's seed)."""
    nx, ny = config.blocks
    m = config.flight_margin
    lo = (min(m, nx // 2), min(m, ny // 2))
    return lo, (max(lo[0], nx - m), max(lo[1], ny - m))
