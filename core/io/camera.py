"""Camera of one frame: matrices from the EXR header and the few transforms every pass needs.

Conventions (docs/conventions.md): view space is Blender camera space (looks down -Z, +Y up); view
depth d = -z_view > 0; NDC is Blender's OpenGL-style projection (+y up); pixel coordinates are
continuous, (col + 0.5, row + 0.5) is a pixel centre, row 0 at the top.

The header stores Imath row-vector matrices (p' = p . M); here everything is column-vector
(p' = M @ p), i.e. the transpose.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ..errors import SSSRInputError
from ..kernels.jit import inlined


@inlined()
def unproject_point(p, px, py, d, w, h):
    """Camera.unproject for one point, for Numba kernels: view-space (x, y, z) at continuous pixel
    coords (px, py) and view depth d, with p the view -> clip projection (column form)."""
    nx = px * (2.0 / w) - 1.0  # 2 / w is loop-invariant in the kernels: hoisted
    ny = 1.0 - py * (2.0 / h)
    z = -d
    a00 = p[0, 0] - nx * p[3, 0]
    a01 = p[0, 1] - nx * p[3, 1]
    a10 = p[1, 0] - ny * p[3, 0]
    a11 = p[1, 1] - ny * p[3, 1]
    b0 = nx * (p[3, 2] * z + p[3, 3]) - (p[0, 2] * z + p[0, 3])
    b1 = ny * (p[3, 2] * z + p[3, 3]) - (p[1, 2] * z + p[1, 3])
    det = a00 * a11 - a01 * a10
    if abs(det) <= 1e-30:
        return 0.0, 0.0, z
    r = 1.0 / det
    return (b0 * a11 - a01 * b1) * r, (a00 * b1 - b0 * a10) * r, z


@inlined()
def pixel_ray(p, px, py, w, h):
    """The view ray through continuous pixel coords (px, py) as (ox, oy, oz, ex, ey, ez): its point
    at depth 0 and its change per unit of view depth, so unproject_point(p, px, py, d) =
    o + d e for perspective and orthographic projections alike (the 2x2 solve is linear in the
    depth). One division for every depth, where unproject_point takes one per call; without branches,
    so lane loops vectorise. A singular projection gives (0, 0, 0, 0, 0, -1), as unproject_point."""
    nx = px * (2.0 / w) - 1.0
    ny = 1.0 - py * (2.0 / h)
    a00 = p[0, 0] - nx * p[3, 0]
    a01 = p[0, 1] - nx * p[3, 1]
    a10 = p[1, 0] - ny * p[3, 0]
    a11 = p[1, 1] - ny * p[3, 1]
    b0 = nx * p[3, 3] - p[0, 3]   # right-hand side at z = 0 ...
    b1 = ny * p[3, 3] - p[1, 3]
    c0 = p[0, 2] - nx * p[3, 2]   # ... and its change per unit depth (z = -d)
    c1 = p[1, 2] - ny * p[3, 2]
    det = a00 * a11 - a01 * a10
    ok = abs(det) > 1e-30
    r = 1.0 / (det if ok else 1.0)
    r = r if ok else 0.0
    return ((b0 * a11 - a01 * b1) * r, (a00 * b1 - b0 * a10) * r, 0.0,
            (c0 * a11 - a01 * c1) * r, (a00 * c1 - c0 * a10) * r, -1.0)


@inlined()
def rotate3(m, x, y, z):
    """The 3x3 part of m applied to (x, y, z), for Numba kernels (directions, normals)."""
    return (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z,
            m[1, 0] * x + m[1, 1] * y + m[1, 2] * z,
            m[2, 0] * x + m[2, 1] * y + m[2, 2] * z)


@dataclass(frozen=True)
class Camera:
    world_to_camera: np.ndarray  # (4, 4) float64, column-vector form
    world_to_ndc: np.ndarray     # (4, 4) float64, column-vector form = projection @ world_to_camera
    width: int
    height: int
    clip_start: float = 0.1
    clip_end: float = 1000.0

    # ---- derived matrices (computed once: a Camera's matrices are never changed) ---------------
    @functools.cached_property
    def camera_to_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_to_camera)

    @functools.cached_property
    def projection(self) -> np.ndarray:
        """View -> clip (column form)."""
        return self.world_to_ndc @ self.camera_to_world

    @property
    def position(self) -> np.ndarray:
        return self.camera_to_world[:3, 3].copy()

    @property
    def is_orthographic(self) -> bool:
        p = self.projection
        return abs(p[3, 2]) < 1e-9 and abs(p[3, 3]) > 1e-9

    @classmethod
    def from_header(cls, header: dict, path: str = "") -> "Camera":
        try:
            w2c = np.asarray(header["worldToCamera"], dtype=np.float64).reshape(4, 4).T
            w2n = np.asarray(header["worldToNDC"], dtype=np.float64).reshape(4, 4).T
        except KeyError as e:
            raise SSSRInputError(
                f"{path}: the EXR header has no camera ({e.args[0]}); render it with the SSSR "
                "add-on (Render SSSR or the batch command), which writes the camera into each frame."
            ) from None
        _check_matrices(w2c, w2n, f"{path}: the camera matrices in the EXR header")
        res = header.get("sssrResolution")
        disp = header.get("dataWindow")
        if res is not None:
            width, height = int(res[0]), int(res[1])
        elif disp is not None:
            width, height = int(disp[1][0] - disp[0][0] + 1), int(disp[1][1] - disp[0][1] + 1)
        else:
            raise SSSRInputError(f"{path}: the EXR header gives no resolution.")
        clip = header.get("sssrClipRange", (0.1, 1000.0))
        return cls(w2c, w2n, width, height, float(clip[0]), float(clip[1]))

    def check(self, what: str = "frame") -> "Camera":
        """Raise SSSRInputError (one sentence) unless the matrices are finite and invertible."""
        _check_matrices(self.world_to_camera, self.world_to_ndc, f"{what}: the camera matrices")
        return self

    def to_header(self) -> dict:
        return {
            # The binding ignores strides: a transposed view would be written untransposed.
            "worldToCamera": np.ascontiguousarray(self.world_to_camera.T, dtype=np.float32),
            "worldToNDC": np.ascontiguousarray(self.world_to_ndc.T, dtype=np.float32),
            "sssrResolution": (int(self.width), int(self.height)),
            "sssrClipRange": (float(self.clip_start), float(self.clip_end)),
        }

    # ---- transforms ---------------------------------------------------------------------------
    def pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(px, py) continuous pixel coordinates of every pixel centre, each (H, W) float64."""
        px = np.arange(self.width, dtype=np.float64) + 0.5
        py = np.arange(self.height, dtype=np.float64) + 0.5
        return np.broadcast_to(px[None, :], (self.height, self.width)), np.broadcast_to(py[:, None], (self.height, self.width))

    def unproject(self, px, py, depth) -> np.ndarray:
        """View-space points (..., 3) at continuous pixel coords (px, py) and view depth d.

        Solves P @ (x, y, -d, 1) = w * (ndc_x, ndc_y, ., 1) for x, y; works for perspective and
        orthographic projections alike. A singular system (never for a real camera) gives 0.
        """
        p = self.projection
        nx = 2.0 * np.asarray(px, np.float64) / self.width - 1.0
        ny = 1.0 - 2.0 * np.asarray(py, np.float64) / self.height
        z = -np.asarray(depth, np.float64)
        a00 = p[0, 0] - nx * p[3, 0]
        a01 = p[0, 1] - nx * p[3, 1]
        a10 = p[1, 0] - ny * p[3, 0]
        a11 = p[1, 1] - ny * p[3, 1]
        b0 = nx * (p[3, 2] * z + p[3, 3]) - (p[0, 2] * z + p[0, 3])
        b1 = ny * (p[3, 2] * z + p[3, 3]) - (p[1, 2] * z + p[1, 3])
        det = a00 * a11 - a01 * a10
        safe = np.where(np.abs(det) > 1e-30, det, 1.0)
        x = np.where(np.abs(det) > 1e-30, (b0 * a11 - a01 * b1) / safe, 0.0)
        y = np.where(np.abs(det) > 1e-30, (a00 * b1 - b0 * a10) / safe, 0.0)
        return np.stack(np.broadcast_arrays(x, y, z), axis=-1)

    def view_positions(self, depth: np.ndarray) -> np.ndarray:
        """(H, W, 3) view-space position of every pixel centre at the given view depth."""
        px, py = self.pixel_centres()
        return self.unproject(px, py, depth)

    def view_to_pixel(self, p_view: np.ndarray):
        """Continuous pixel coords and view depth of view-space points: (px, py, d).

        Points on or behind the camera plane (clip w <= 0) get px = py = NaN so callers can reject
        them explicitly rather than wrap around.
        """
        p = np.asarray(p_view, np.float64)
        clip = p @ self.projection[:, :3].T + self.projection[:, 3]
        w = clip[..., 3]
        ok = w > 1e-12
        inv_w = np.where(ok, 1.0 / np.where(ok, w, 1.0), np.nan)
        px = (clip[..., 0] * inv_w + 1.0) * 0.5 * self.width
        py = (1.0 - clip[..., 1] * inv_w) * 0.5 * self.height
        return px, py, -p[..., 2]

    def world_to_view(self, p_world: np.ndarray) -> np.ndarray:
        m = self.world_to_camera
        return np.asarray(p_world, np.float64) @ m[:3, :3].T + m[:3, 3]

    def view_to_world(self, p_view: np.ndarray) -> np.ndarray:
        m = self.camera_to_world
        return np.asarray(p_view, np.float64) @ m[:3, :3].T + m[:3, 3]

    def world_to_pixel(self, p_world: np.ndarray):
        return self.view_to_pixel(self.world_to_view(p_world))

    def direction_to_view(self, d_world: np.ndarray) -> np.ndarray:
        """Rotate world directions (normals) into view space (inverse-transpose, renormalised)."""
        m = np.linalg.inv(self.world_to_camera[:3, :3]).T
        v = np.asarray(d_world, np.float64) @ m.T
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        return np.where(n > 1e-20, v / np.where(n > 1e-20, n, 1.0), 0.0)

    def direction_to_world(self, d_view: np.ndarray) -> np.ndarray:
        m = np.linalg.inv(self.camera_to_world[:3, :3]).T
        v = np.asarray(d_view, np.float64) @ m.T
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        return np.where(n > 1e-20, v / np.where(n > 1e-20, n, 1.0), 0.0)

    def same_view(self, other: "Camera", tol: float = 1e-6) -> bool:
        return (self.width == other.width and self.height == other.height
                and np.allclose(self.world_to_ndc, other.world_to_ndc, atol=tol)
                and np.allclose(self.world_to_camera, other.world_to_camera, atol=tol))


def _check_matrices(w2c, w2n, what: str) -> None:
    """Finite, worldToCamera invertible, and worldToNDC not singular (a zero or NaN projection would
    turn every ray into NaN). det(worldToNDC) = det(projection) for a rigid camera: about fx fy times
    2 f n / (f - n) for Blender's cameras, far above 1e-30."""
    w2c = np.asarray(w2c, np.float64)
    w2n = np.asarray(w2n, np.float64)
    if (not (np.all(np.isfinite(w2c)) and np.all(np.isfinite(w2n))) or abs(np.linalg.det(w2c)) < 1e-12
            or not abs(np.linalg.det(w2n)) > 1e-30):
        raise SSSRInputError(f"{what} are not finite or not invertible; render the frame again with the SSSR add-on.")


def look_at_camera(eye, target, up=(0.0, 0.0, 1.0), *, width: int, height: int, fov_x_deg: float = 60.0,
                   clip_start: float = 0.1, clip_end: float = 1000.0) -> Camera:
    """A perspective Camera like Blender's (sensor fit horizontal), for analytic scenes and tests."""
    eye = np.asarray(eye, np.float64)
    fwd = np.asarray(target, np.float64) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(up, np.float64))
    if np.linalg.norm(right) < 1e-9:  # looking straight along up: pick any right vector
        right = np.cross(fwd, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, -fwd, eye
    w2c = np.linalg.inv(c2w)
    aspect = width / height
    fx = 1.0 / np.tan(np.radians(fov_x_deg) / 2.0)
    fy = fx * aspect
    n, f = clip_start, clip_end
    proj = np.array([[fx, 0, 0, 0], [0, fy, 0, 0],
                     [0, 0, (f + n) / (n - f), 2 * f * n / (n - f)], [0, 0, -1, 0]], np.float64)
    return Camera(w2c, proj @ w2c, int(width), int(height), float(n), float(f))
