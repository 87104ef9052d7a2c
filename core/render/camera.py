"""Cameras as Blender describes them: a world->camera view matrix and an OpenGL projection.

Taking the two matrices verbatim lets the add-on hand over `region_3d.view_matrix` and
`window_matrix` (or a scene camera's) without any conversion, so a render lines up with the
viewport pixel for pixel. Conventions: docs/rendering.md §1-2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import NeuvolError


def perspective_matrix(fov_deg: float, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenGL projection with the field of view across the larger image side (Blender's
    sensor fit "AUTO")."""
    if not 0 < fov_deg < 180:
        raise NeuvolError(f"field of view must be between 0 and 180 degrees, got {fov_deg}")
    if not 0 < near < far:
        raise NeuvolError(f"clip planes need 0 < near < far, got near={near}, far={far}")
    s = 1.0 / math.tan(math.radians(fov_deg) / 2)
    sx, sy = (s, s * width / height) if width >= height else (s * height / width, s)
    p = np.zeros((4, 4))
    p[0, 0], p[1, 1] = sx, sy
    p[2, 2] = (far + near) / (near - far)
    p[2, 3] = 2 * far * near / (near - far)
    p[3, 2] = -1.0
    return p


def orthographic_matrix(ortho_scale: float, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenGL orthographic projection; ortho_scale spans the larger image side (as in Blender)."""
    if not ortho_scale > 0:
        raise NeuvolError(f"orthographic scale must be positive, got {ortho_scale}")
    if not near < far:
        raise NeuvolError(f"clip planes need near < far, got near={near}, far={far}")
    w, h = (ortho_scale, ortho_scale * height / width) if width >= height else (ortho_scale * width / height, ortho_scale)
    p = np.eye(4)
    p[0, 0], p[1, 1] = 2 / w, 2 / h
    p[2, 2] = -2 / (far - near)
    p[2, 3] = -(far + near) / (far - near)
    return p


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """World->camera matrix of a camera at eye looking at target (camera −Z), up as close to
    `up` as the view direction allows."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    f = target - eye
    if np.linalg.norm(f) == 0:
        raise NeuvolError("camera position equals its target")
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-9:  # looking straight along `up`: any perpendicular will do
        r = np.cross(f, np.array([0.0, 1.0, 0.0]) if abs(f[1]) < 0.9 else np.array([1.0, 0.0, 0.0]))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    v = np.eye(4)
    v[0, :3], v[1, :3], v[2, :3] = r, u, -f
    v[:3, 3] = -v[:3, :3] @ eye
    return v


@dataclass
class Camera:
    """view_matrix: world->camera 4x4; projection_matrix: camera->clip 4x4 (OpenGL)."""

    view_matrix: np.ndarray
    projection_matrix: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        self.view_matrix = np.asarray(self.view_matrix, dtype=np.float64)
        self.projection_matrix = np.asarray(self.projection_matrix, dtype=np.float64)
        if self.view_matrix.shape != (4, 4) or self.projection_matrix.shape != (4, 4):
            raise NeuvolError("camera view and projection matrices must be 4x4")
        if int(self.width) < 1 or int(self.height) < 1:
            raise NeuvolError(f"image size must be at least 1x1, got {self.width}x{self.height}")
        self.width, self.height = int(self.width), int(self.height)
        pv = self.projection_matrix @ self.view_matrix
        if not np.all(np.isfinite(pv)) or abs(np.linalg.det(pv)) < 1e-300:
            raise NeuvolError("camera matrices are singular")
        self._inv_pv = np.linalg.inv(pv)

    @classmethod
    def orbit(cls, yaw_deg: float, pitch_deg: float, distance: float, fov_deg: float, width: int,
              height: int, target=(0.0, 0.0, 0.0), near: float | None = None, far: float | None = None,
              orthographic: bool = False, ortho_scale: float | None = None) -> "Camera":
        """A camera on a sphere around target, Z up (Blender). yaw 0 looks along +Y from −Y (the
        "front" view), positive yaw turns the camera anticlockwise seen from above, positive
        pitch raises it. near/far default to bracket a sphere of radius `distance` around target;
        ortho_scale defaults to what a perspective camera with fov_deg sees at the target."""
        if not distance > 0:
            raise NeuvolError(f"orbit distance must be positive, got {distance}")
        yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
        offset = np.array([math.sin(yaw) * math.cos(pitch), -math.cos(yaw) * math.cos(pitch), math.sin(pitch)])
        target = np.asarray(target, dtype=np.float64)
        view = look_at(target + distance * offset, target)
        near = distance * 1e-3 if near is None else near
        far = distance * 3.0 if far is None else far
        if orthographic:
            scale = ortho_scale if ortho_scale is not None else 2 * distance * math.tan(math.radians(fov_deg) / 2)
            proj = orthographic_matrix(scale, width, height, near, far)
        else:
            proj = perspective_matrix(fov_deg, width, height, near, far)
        return cls(view, proj, width, height)

    @property
    def orthographic(self) -> bool:
        return self.projection_matrix[3, 3] == 1.0 and self.projection_matrix[3, 2] == 0.0

    def depth_slab(self, near: float, far: float) -> "Camera":
        """The same view with its near and far planes at view depths `near` < `far`. Rays start
        on the near plane and end on the far one (`rays`), so a march with this camera covers just
        that slab of depth: how the final render lays a volume around the scene's surfaces
        (addon/render/final.py). The rows that place pixels (0, 1) are kept, so a window or a
        lens shift stays."""
        if not 0 <= near < far:
            raise NeuvolError(f"a depth slab needs 0 <= near < far, got {near}, {far}")
        p = self.projection_matrix.copy()
        if self.orthographic:
            p[2, 2], p[2, 3] = -2.0 / (far - near), -(far + near) / (far - near)
        else:
            if near <= 0:
                raise NeuvolError("a perspective camera's depth slab needs near > 0")
            p[2, 2], p[2, 3] = -(far + near) / (far - near), -2.0 * far * near / (far - near)
        return Camera(self.view_matrix, p, self.width, self.height)

    def near_depth(self) -> float:
        """The view depth of the near plane (the camera's clip start), where rays begin."""
        origin, _direction, _t_max = self.rays(np.array([0]), np.array([0]))
        return float(self.view_depth(origin)[0])

    def resized(self, width: int, height: int) -> "Camera":
        """Same matrices, other pixel count (for the low-resolution preview pass)."""
        return Camera(self.view_matrix, self.projection_matrix, width, height)

    def pixel_ndc(self, cols: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """NDC of pixel centres; row 0 is the top of the image."""
        x = 2.0 * (np.asarray(cols, dtype=np.float64) + 0.5) / self.width - 1.0
        y = 1.0 - 2.0 * (np.asarray(rows, dtype=np.float64) + 0.5) / self.height
        return x, y

    def rays(self, cols: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World rays through pixel centres: origins on the near plane (N, 3), unit directions
        (N, 3) and the far-plane distance t_max (N,), all float64."""
        x, y = self.pixel_ndc(cols, rows)
        n = x.shape[0]
        pts = np.empty((2, n, 4))
        pts[:, :, 0], pts[:, :, 1], pts[:, :, 3] = x, y, 1.0
        pts[0, :, 2], pts[1, :, 2] = -1.0, 1.0
        w = pts @ self._inv_pv.T
        w = w[..., :3] / w[..., 3:4]
        d = w[1] - w[0]
        t_max = np.linalg.norm(d, axis=1)
        return w[0], d / t_max[:, None], t_max

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> continuous image coordinates (N, 2) (x right, y down; pixel
        (c, r) covers [c, c+1) x [r, r+1)); NaN for points behind the camera."""
        p = np.c_[np.asarray(points, dtype=np.float64), np.ones(len(points))]
        clip = p @ (self.projection_matrix @ self.view_matrix).T
        w = np.where(clip[:, 3] > 0, clip[:, 3], np.nan)
        return np.stack([self.width / 2 * (1 + clip[:, 0] / w), self.height / 2 * (1 - clip[:, 1] / w)], axis=1)

    def view_depth(self, points: np.ndarray) -> np.ndarray:
        """−z in camera space: the depth a Z pass stores (docs/rendering.md §8)."""
        v = self.view_matrix[2]
        return -(np.asarray(points, dtype=np.float64) @ v[:3] + v[3])
