"""The simulated range sensor: a fixed pinhole grid of rays cast into a MuJoCo scene.

A frame is always a ``(H·W, 3)`` float32 array in the sensor frame (x forward, y left, z up); rays that
return nothing inside ``max_range`` take the sentinel ``-1`` in all three coordinates (docs/scenes.md).

Speed comes from what the sensor knows about its scene, never from approximation: the sensor does not
move, so the static geometry is cast once and cached; each frame then recasts only the rays whose
pixels the bounding spheres of moving geoms can cover, against moving geoms only (primitives through
MuJoCo, meshes through :mod:`torchrl_pcjepa.meshcast`). The result equals a plain
``mujoco.mj_multiRay`` over all rays (``RangeSensor.cast_plain``, kept for tests and benchmarks).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import mujoco
import numpy as np

from envs.scene import Mount
from torchrl_pcjepa.meshcast import MeshSet, cast_meshes, pixel_rects

__all__ = ["RangeSensor", "SENTINEL", "pinhole_directions"]

SENTINEL = -1.0
_HIDDEN_GROUP = 5  # geoms the sensor must not see are moved to this group in its private model copy
MAX_RESOLUTION = 2048


def pinhole_directions(width: int, height: int, fovy_deg: float) -> np.ndarray:
    """Unit ray directions through the pixel centres, in MuJoCo camera axes (x right, y up, −z forward).

    Rows run top to bottom, columns left to right, so ray ``j * W + i`` is pixel (row j, column i).

    Examples:
        >>> d = pinhole_directions(100, 100, 45.0)
        >>> d.shape, bool(np.allclose(np.linalg.norm(d, axis=1), 1))
        ((10000, 3), True)
    """
    tan_y = np.tan(np.radians(fovy_deg) / 2)
    tan_x = tan_y * width / height
    x = ((np.arange(width) + 0.5) / width * 2 - 1) * tan_x
    y = (1 - (np.arange(height) + 0.5) / height * 2) * tan_y
    xx, yy = np.meshgrid(x, y)
    d = np.stack([xx, yy, -np.ones_like(xx)], -1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _look_at(eye, lookat) -> np.ndarray:
    """World←camera rotation (columns: camera x right, y up, z back) for an eye looking at a point."""
    f = np.asarray(lookat, float) - np.asarray(eye, float)
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-9:  # looking straight down or up: any horizontal right vector works
        r = np.array([1.0, 0.0, 0.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    return np.stack([r, u, -f], axis=1)


@dataclass
class ScanResult:
    """Per-ray hit distance (m, -1 for misses) and geom id (-1 for misses)."""

    dist: np.ndarray
    geom: np.ndarray


class RangeSensor:
    """A 100×100 (by default) raycast range sensor mounted in a MuJoCo scene.

    Args:
        model: the scene's geometry model.
        mount: eye/look-at/fovy, or a camera name of ``model`` (docs/scenes.md), and the max range.
        width, height: the ray grid (1…2048 each).
        geomgroup: geom groups the sensor sees (default 0–2, the groups a camera renders).
        min_alpha: geoms more transparent than this are invisible (goal markers, glass walls).

    Examples:
        >>> from envs import make_scene
        >>> scene = make_scene("tworoom")
        >>> sensor = RangeSensor(scene.model, scene.mount)
        >>> cloud = sensor.scan(scene.pose(np.array([100.0, 100.0])))
        >>> cloud.shape, cloud.dtype
        ((10000, 3), dtype('float32'))
    """

    def __init__(self, model: mujoco.MjModel, mount: Mount, width: int = 100, height: int = 100,
                 geomgroup=(1, 1, 1, 0, 0, 0), min_alpha: float = 0.5) -> None:
        for name, v in (("width", width), ("height", height)):
            if not isinstance(v, (int, np.integer)) or not 1 <= v <= MAX_RESOLUTION:
                raise ValueError(f"sensor {name} must be an integer in [1, {MAX_RESOLUTION}], got {v!r}")
        if not mount.max_range > 0:
            raise ValueError(f"sensor max_range must be positive, got {mount.max_range}")
        self.width, self.height, self.max_range = int(width), int(height), float(mount.max_range)
        self.mount, self.geomgroup, self.min_alpha = mount, tuple(geomgroup), float(min_alpha)
        self.exclude_body = -1
        fovy = mount.fovy_deg
        if mount.camera is not None:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, mount.camera)
            if cid < 0:
                raise ValueError(f"model has no camera named {mount.camera!r}")
            body = int(model.cam_bodyid[cid])
            if model.body_weldid[body] != 0:
                raise ValueError(f"camera {mount.camera!r} is on a moving body; the sensor must be static")
            data = mujoco.MjData(model)
            mujoco.mj_forward(model, data)  # kinematics alone does not place cameras
            self.origin = data.cam_xpos[cid].copy()
            self.cam_rot = data.cam_xmat[cid].reshape(3, 3).copy()
            fovy = float(model.cam_fovy[cid])
            self.exclude_body = body if body != 0 else -1
        else:
            self.origin = np.asarray(mount.eye, float)
            self.cam_rot = _look_at(mount.eye, mount.lookat)
        if not 0 < fovy < 180:
            raise ValueError(f"sensor fovy must be in (0, 180) degrees, got {fovy}")
        self.fovy_deg = fovy
        # Sensor frame (x forward, y left, z up) from camera axes (x right, y up, z back).
        self.rotation = np.stack([-self.cam_rot[:, 2], -self.cam_rot[:, 0], self.cam_rot[:, 1]], axis=1)
        self._dirs_cam = pinhole_directions(self.width, self.height, fovy)
        self.directions = self._dirs_cam @ self.cam_rot.T  # world frame, (N, 3)
        self._dirs_flat = np.ascontiguousarray(self.directions.reshape(-1))
        self.directions_sensor = (self.directions @ self.rotation).astype(np.float32)

        rgba = model.geom_rgba[:, 3].copy()
        has_mat = model.geom_matid >= 0
        rgba[has_mat] = model.mat_rgba[model.geom_matid[has_mat], 3]
        groups = np.clip(model.geom_group, 0, 5)
        self.visible = (rgba >= min_alpha) & (np.asarray(geomgroup, bool)[groups])
        self.moving = self.visible & (model.body_weldid[model.geom_bodyid] != 0)
        self._model = copy.deepcopy(model)
        self._model.geom_group[:] = np.where(self.visible, 0, _HIDDEN_GROUP)
        self._group = np.array([1, 0, 0, 0, 0, 0], np.uint8)
        self._static = self._cast_static(model)
        self._aabb = model.geom_aabb.copy()
        self._tan_y = np.tan(np.radians(fovy) / 2)
        self._tan_x = self._tan_y * self.width / self.height
        # Moving meshes go through our pruned BVH traversal, moving primitives through MuJoCo.
        is_mesh = model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
        self._mesh_ids = np.flatnonzero(self.moving & is_mesh)
        self._prim_ids = np.flatnonzero(self.moving & ~is_mesh)
        self._meshes = MeshSet(model, self._mesh_ids) if self._mesh_ids.size else None
        self._prim_model = copy.deepcopy(self._model)
        self._prim_model.geom_group[self._mesh_ids] = _HIDDEN_GROUP

    @property
    def num_rays(self) -> int:
        return self.width * self.height

    def _cast(self, model, data, dirs_flat, flg_static) -> ScanResult:
        n = dirs_flat.size // 3
        geom = np.empty(n, np.int32)
        dist = np.empty(n, np.float64)
        mujoco.mj_multiRay(model, data, self.origin, dirs_flat, self._group, flg_static,
                           self.exclude_body, geom, dist, None, n, self.max_range)
        miss = (geom < 0) | (dist < 0) | (dist > self.max_range)
        dist[miss], geom[miss] = -1.0, -1
        return ScanResult(dist, geom)

    def _cast_static(self, model) -> ScanResult:
        static_model = copy.deepcopy(self._model)
        static_model.geom_group[self.moving] = _HIDDEN_GROUP
        data = mujoco.MjData(static_model)
        mujoco.mj_kinematics(static_model, data)
        return self._cast(static_model, data, self._dirs_flat, True)

    def _rects(self, data: mujoco.MjData, ids: np.ndarray) -> np.ndarray:
        return pixel_rects(self.origin, self.cam_rot, data.geom_xpos[ids], data.geom_xmat[ids],
                           self._aabb[ids], self._tan_x, self._tan_y, self.width, self.height)

    def cast(self, data: mujoco.MjData) -> ScanResult:
        """Hit distance and geom id per ray for a geometry posed in ``data``."""
        dist, geom = self._static.dist.copy(), self._static.geom.copy()
        if self._prim_ids.size:
            mask = np.zeros((self.height, self.width), bool)
            for r0, r1, c0, c1 in self._rects(data, self._prim_ids):
                mask[r0:r1, c0:c1] = True
            idx = np.flatnonzero(mask.reshape(-1))
            hit = self._cast(self._prim_model, data,
                             np.ascontiguousarray(self.directions[idx].reshape(-1)), False)
            closer = (hit.geom >= 0) & ((dist[idx] < 0) | (hit.dist < dist[idx]))
            dist[idx[closer]], geom[idx[closer]] = hit.dist[closer], hit.geom[closer]
        if self._meshes is not None:
            ms, ids = self._meshes, self._mesh_ids
            best = np.where(geom >= 0, dist, self.max_range)
            cast_meshes(self.origin, self.directions, self.width, self._rects(data, ids),
                        data.geom_xpos[ids], data.geom_xmat[ids], ids, ms.root, ms.box, ms.left,
                        ms.right, ms.first, ms.count, ms.tris, best, geom)
            dist = np.where(geom >= 0, best, -1.0)
        return ScanResult(dist, geom)

    def static_scan(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the cached static-scene ``(dist, geom)`` per ray: what the sensor sees with no
        moving entity in the way."""
        return self._static.dist.copy(), self._static.geom.copy()

    def cast_plain(self, data: mujoco.MjData) -> ScanResult:
        """The same scan as :meth:`cast` by one plain ``mj_multiRay`` over all rays (the reference)."""
        return self._cast(self._model, data, self._dirs_flat, True)

    def to_points(self, dist: np.ndarray) -> np.ndarray:
        """Ranges → sensor-frame points, misses at the sentinel."""
        pts = self.directions_sensor * dist[:, None].astype(np.float32)
        pts[dist < 0] = SENTINEL
        return pts

    def scan(self, data: mujoco.MjData) -> np.ndarray:
        """The point cloud ``(H·W, 3)`` float32 in the sensor frame for a geometry posed in ``data``."""
        return self.to_points(self.cast(data).dist)

    def ground_plane(self, model: mujoco.MjModel, geom: int) -> tuple[float, float, float, float]:
        """The plane of the ``plane``-type ``geom`` in the sensor frame as ``(n, d)``: a point ``p``
        lies ``n·p + d`` metres above it (``n`` the unit normal, up), the form of
        :attr:`EncoderConfig.ground <torchrl_pcjepa.models.config.EncoderConfig.ground>`.

        Examples:
            >>> from envs import make_scene
            >>> scene = make_scene("pusht")
            >>> sensor = RangeSensor(scene.model, scene.mount)
            >>> n_d = np.array(sensor.ground_plane(scene.model, scene.ground_geoms[0]))
            >>> above = sensor.world_to_sensor(np.array([0.3, -0.2, 0.15]))  # 15 cm over the table
            >>> round(float(n_d[:3] @ above + n_d[3]), 6)
            0.15
        """
        if model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_PLANE:
            raise ValueError(f"geom {geom} is not a plane; the ground must be a MuJoCo plane geom")
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        point, normal = data.geom_xpos[geom], data.geom_xmat[geom].reshape(3, 3)[:, 2]
        n = normal @ self.rotation  # a direction: rotate only
        d = -float(n @ self.world_to_sensor(point))
        return (*(float(x) for x in n), d)

    def world_to_sensor(self, points: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` into the sensor frame."""
        return (np.asarray(points) - self.origin) @ self.rotation

    def sensor_to_world(self, points: np.ndarray) -> np.ndarray:
        """Sensor-frame points ``(..., 3)`` back into the world frame."""
        return np.asarray(points) @ self.rotation.T + self.origin
