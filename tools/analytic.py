"""Analytic scenes for tests and benchmarks: planes, boxes and spheres ray-cast per pixel in NumPy
into a core.io.frame.Frame, with exact mirror-reflection ground truth.

Scene model
- Every object is a primitive in its own local space (Plane: z = 0 rectangle, normal +z; Box:
  axis-aligned [lo, hi]; Sphere: radius r at the origin) placed by a 4x4 object-to-world
  `transform` (any affine map: move/rotate/scale objects, build sequences by changing it).
- Shading is view independent: radiance = emission + albedo(p_local) * (ambient * world_color +
  sun_color * max(0, n . sun_dir)); no shadows, no reflections in Combined (so Glossy Indirect = 0).
  Hence the radiance a mirror shows at a point equals that point's pixel radiance in the frame,
  which is what SSSR reads: the ground truth is exact.
- Textures are in local coordinates (a checker moves with its object).
- Roughness: a float, or a callable of local points (N, 3) -> (N,) (e.g. a ramp across a floor).
- Normals face the camera ray (two-sided planes); sky pixels get infinite depth (Frame: sky).

Motion vectors (docs/conventions.md): pass `prev_camera` and/or `prev_scene` (same objects in the
same order, previous transforms): motion = (prev_px - px, prev_py - py) in pixels, y down, of the
same local surface point; sky pixels use the point 1e6 m along the view ray.

Entry points: render(scene, camera, ...) -> Frame (or (Frame, info)), mirror_ground_truth(...),
demo_scene(), demo_camera(), demo_frame(width=1920, height=1080), mirror_wall_scene().
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence, Union

import numpy as np

from core.io.camera import Camera, look_at_camera
from core.io.frame import Frame

_EPS_T = 1e-6


# ---- transforms ----------------------------------------------------------------------------------
def translate(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def scale(sx, sy=None, sz=None):
    return np.diag([sx, sx if sy is None else sy, sx if sz is None else sz, 1.0])


def rotate(axis, degrees):
    """Rotation about a world axis ('x', 'y', 'z' or a 3-vector) through the origin."""
    if isinstance(axis, str):
        axis = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}[axis]
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    th = np.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.eye(4)
    m[:3, :3] = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * (k @ k)
    return m


def frame_transform(origin, normal, u_axis):
    """Local z -> normal, local x -> u_axis (orthogonalised), local origin -> origin (for planes)."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    u = np.asarray(u_axis, np.float64)
    u = u - n * (u @ n)
    u = u / np.linalg.norm(u)
    v = np.cross(n, u)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = u, v, n, origin
    return m


# ---- scene description ----------------------------------------------------------------------------
@dataclass
class Material:
    albedo: Sequence[float] = (0.8, 0.8, 0.8)
    checker: Optional[tuple] = None        # (second albedo, cell size in local units)
    emission: Sequence[float] = (0.0, 0.0, 0.0)
    roughness: Union[float, Callable] = 1.0
    specular: Sequence[float] = (0.0, 0.0, 0.0)  # Glossy Color of the pass set


@dataclass
class Plane:
    half_u: float = np.inf
    half_v: float = np.inf


@dataclass
class Box:
    lo: Sequence[float] = (-0.5, -0.5, -0.5)
    hi: Sequence[float] = (0.5, 0.5, 0.5)


@dataclass
class Sphere:
    radius: float = 1.0


@dataclass
class Object:
    shape: Union[Plane, Box, Sphere]
    material: Material = field(default_factory=Material)
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    name: str = ""


@dataclass
class Scene:
    objects: list
    world_color: Sequence[float] = (0.25, 0.35, 0.55)
    sun_dir: Sequence[float] = (0.4, -0.3, 0.87)   # towards the sun (world)
    sun_color: Sequence[float] = (1.0, 1.0, 1.0)
    ambient: float = 0.5

    def moved(self, transforms: dict) -> "Scene":
        """Copy with some objects' transforms replaced ({index or name: 4x4})."""
        objs = []
        for i, o in enumerate(self.objects):
            t = transforms.get(i, transforms.get(o.name, o.transform)) if o.name or i in transforms else o.transform
            objs.append(dataclasses.replace(o, transform=np.asarray(t, np.float64)))
        return dataclasses.replace(self, objects=objs)


# ---- ray casting ----------------------------------------------------------------------------------
def _hit_plane(shape, ro, rd, tmin):
    dz = rd[:, 2]
    ok = np.abs(dz) > 1e-15
    t = np.where(ok, -ro[:, 2] / np.where(ok, dz, 1.0), np.inf)
    p = ro + np.where(ok, t, 0.0)[:, None] * rd  # inf * 0 would be NaN where the ray is parallel
    ok &= (t > tmin) & (np.abs(p[:, 0]) <= shape.half_u) & (np.abs(p[:, 1]) <= shape.half_v)
    n = np.zeros_like(ro)
    n[:, 2] = 1.0
    return np.where(ok, t, np.inf), n


def _hit_box(shape, ro, rd, tmin):
    lo = np.asarray(shape.lo, np.float64)
    hi = np.asarray(shape.hi, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / rd
        t0 = (lo - ro) * inv
        t1 = (hi - ro) * inv
    t0 = np.where(np.isnan(t0), -np.inf, t0)
    t1 = np.where(np.isnan(t1), np.inf, t1)
    tn = np.minimum(t0, t1)
    tf = np.maximum(t0, t1)
    t_enter = tn.max(axis=1)
    t_exit = tf.min(axis=1)
    axis_enter = tn.argmax(axis=1)
    axis_exit = tf.argmin(axis=1)
    use_enter = t_enter > tmin
    t = np.where(use_enter, t_enter, t_exit)
    ok = (t_enter <= t_exit) & (t > tmin)
    axis = np.where(use_enter, axis_enter, axis_exit)
    n = np.zeros_like(ro)
    rows = np.arange(ro.shape[0])
    n[rows, axis] = -np.sign(rd[rows, axis])  # face the ray
    return np.where(ok, t, np.inf), n


def _hit_sphere(shape, ro, rd, tmin):
    a = np.sum(rd * rd, axis=1)
    b = np.sum(ro * rd, axis=1)
    c = np.sum(ro * ro, axis=1) - shape.radius ** 2
    disc = b * b - a * c
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    a_safe = np.where(a > 0, a, 1.0)
    t0 = (-b - sq) / a_safe
    t1 = (-b + sq) / a_safe
    t = np.where(t0 > tmin, t0, t1)
    ok &= t > tmin
    p = ro + t[:, None] * rd
    n = p / shape.radius
    return np.where(ok, t, np.inf), n


_HIT = {Plane: _hit_plane, Box: _hit_box, Sphere: _hit_sphere}


def cast(scene: Scene, ro, rd, tmin=_EPS_T):
    """Nearest hit of world rays ro + t rd (t > tmin). Returns dict t (inf = miss), obj (-1 = miss),
    p (world), p_local, n (world unit, facing the ray)."""
    ro = np.asarray(ro, np.float64).reshape(-1, 3)
    rd = np.asarray(rd, np.float64).reshape(-1, 3)
    n_r = ro.shape[0]
    best_t = np.full(n_r, np.inf)
    obj = np.full(n_r, -1, np.int64)
    p_local = np.zeros((n_r, 3))
    n_world = np.zeros((n_r, 3))
    for k, o in enumerate(scene.objects):
        m = np.asarray(o.transform, np.float64)
        minv = np.linalg.inv(m)
        lro = ro @ minv[:3, :3].T + minv[:3, 3]
        lrd = rd @ minv[:3, :3].T  # same t in local and world space
        t, nl = _HIT[type(o.shape)](o.shape, lro, lrd, tmin)
        closer = t < best_t
        if not np.any(closer):
            continue
        best_t = np.where(closer, t, best_t)
        obj[closer] = k
        p_local[closer] = lro[closer] + t[closer, None] * lrd[closer]
        nw = nl[closer] @ minv[:3, :3]  # inverse transpose
        nw /= np.maximum(np.linalg.norm(nw, axis=1, keepdims=True), 1e-30)
        n_world[closer] = nw
    hit = obj >= 0
    flip = np.sum(n_world * rd, axis=1) > 0
    n_world[flip] *= -1.0
    p = ro + np.where(hit, best_t, 0.0)[:, None] * rd
    return {"t": best_t, "obj": obj, "p": p, "p_local": p_local, "n": n_world, "hit": hit}


def _material_arrays(scene, hit):
    obj, pl = hit["obj"], hit["p_local"]
    n_r = obj.shape[0]
    albedo = np.zeros((n_r, 3))
    emission = np.zeros((n_r, 3))
    rough = np.ones(n_r)
    spec = np.zeros((n_r, 3))
    for k, o in enumerate(scene.objects):
        sel = obj == k
        if not np.any(sel):
            continue
        mat = o.material
        alb = np.broadcast_to(np.asarray(mat.albedo, np.float64), (int(sel.sum()), 3)).copy()
        if mat.checker is not None:
            second, size = mat.checker
            # planes: in-plane coordinates only (local z is ~0 with rounding noise that would flip
            # the parity); solids: offset so faces on cell boundaries do not flicker
            q = np.floor(pl[sel] / size + 1e-7).astype(np.int64)
            if isinstance(o.shape, Plane):
                q = q[:, :2]
            odd = (q.sum(axis=1) & 1).astype(bool)
            alb[odd] = np.asarray(second, np.float64)
        albedo[sel] = alb
        emission[sel] = np.asarray(mat.emission, np.float64)
        spec[sel] = np.asarray(mat.specular, np.float64)
        rough[sel] = mat.roughness(pl[sel]) if callable(mat.roughness) else float(mat.roughness)
    return albedo, emission, np.clip(rough, 0.0, 1.0), spec


def shade(scene: Scene, hit) -> np.ndarray:
    """View-independent radiance of hit points (world colour on a miss)."""
    albedo, emission, _, _ = _material_arrays(scene, hit)
    sun = np.asarray(scene.sun_dir, np.float64)
    sun = sun / np.linalg.norm(sun)
    lam = np.maximum(0.0, hit["n"] @ sun)
    light = scene.ambient * np.asarray(scene.world_color, np.float64) + lam[:, None] * np.asarray(scene.sun_color)
    rad = emission + albedo * light
    return np.where(hit["hit"][:, None], rad, np.asarray(scene.world_color, np.float64))


def camera_rays(camera: Camera):
    """World origins and unit directions through every pixel centre, (H*W, 3) each."""
    px, py = camera.pixel_centres()
    near = camera.unproject(px, py, np.full(px.shape, camera.clip_start)).reshape(-1, 3)
    far = camera.unproject(px, py, np.full(px.shape, camera.clip_start + 1.0)).reshape(-1, 3)
    ro = camera.view_to_world(near)
    rd = camera.view_to_world(far) - ro
    rd /= np.linalg.norm(rd, axis=1, keepdims=True)
    if not camera.is_orthographic:
        ro = np.broadcast_to(camera.position, ro.shape).copy()
    return ro, rd


def render(scene: Scene, camera: Camera, *, prev_camera: Camera = None, prev_scene: Scene = None,
           frame_number: int = 0, return_info: bool = False):
    """Rasterise the scene into a sanitised Frame (optionally with motion to the previous frame)."""
    h, w = camera.height, camera.width
    ro, rd = camera_rays(camera)
    hit = cast(scene, ro, rd, tmin=0.0)
    ok = hit["hit"]
    p_view = camera.world_to_view(hit["p"])
    depth = np.where(ok, -p_view[:, 2], np.inf)
    _, _, rough, spec = _material_arrays(scene, hit)
    normal = np.where(ok[:, None], hit["n"], 0.0)
    radiance = shade(scene, hit)
    motion = None
    if prev_camera is not None or prev_scene is not None:
        pc = prev_camera if prev_camera is not None else camera
        ps = prev_scene if prev_scene is not None else scene
        prev_world = ro + 1e6 * rd  # sky: far along the view ray
        for k, o in enumerate(ps.objects):
            sel = hit["obj"] == k
            if np.any(sel):
                m = np.asarray(o.transform, np.float64)
                prev_world[sel] = hit["p_local"][sel] @ m[:3, :3].T + m[:3, 3]
        ppx, ppy, _ = pc.world_to_pixel(prev_world)
        cx, cy = camera.pixel_centres()
        motion = np.stack([ppx - cx.reshape(-1), ppy - cy.reshape(-1)], axis=-1)
        motion = np.where(np.isfinite(motion), motion, np.nan).reshape(h, w, 2)
    frame = Frame.from_arrays(
        depth=depth.reshape(h, w), normal=normal.reshape(h, w, 3), roughness=np.where(ok, rough, 1.0).reshape(h, w),
        radiance=radiance.reshape(h, w, 3), camera=camera, frame_number=frame_number, motion=motion,
        glossy_color=spec.reshape(h, w, 3), glossy_direct=np.zeros((h, w, 3)), glossy_indirect=np.zeros((h, w, 3)),
        environment=np.asarray(scene.world_color, np.float32), path="analytic")
    if return_info:
        info = {"obj": hit["obj"].reshape(h, w), "p_world": hit["p"].reshape(h, w, 3),
                "p_local": hit["p_local"].reshape(h, w, 3)}
        return frame, info
    return frame


def mirror_ground_truth(scene: Scene, camera: Camera):
    """Exact mirror reflection seen at every pixel.

    Returns dict: radiance (H, W, 3) (reflected object's frame radiance, or the world colour on a
    miss), hit (H, W) bool (the mirror ray hits geometry), on_screen (H, W) bool (the reflected point
    is inside the frame, in front of the camera and not occluded from it: SSSR can see it),
    hit_pixel (H, W, 2) continuous (px, py) of the reflected point (NaN if none), distance (H, W)
    world length of the reflected ray (inf on a miss), valid (H, W) bool (the pixel has a surface).
    """
    h, w = camera.height, camera.width
    ro, rd = camera_rays(camera)
    prim = cast(scene, ro, rd, tmin=0.0)
    ok = prim["hit"]
    n = prim["n"]
    rr = rd - 2.0 * np.sum(rd * n, axis=1, keepdims=True) * n
    org = prim["p"] + 1e-6 * np.maximum(1.0, np.abs(prim["p"]).max(axis=1, keepdims=True)) * n
    sec = cast(scene, np.where(ok[:, None], org, 0.0), np.where(ok[:, None], rr, (0, 0, 1.0)))
    sec["hit"] &= ok
    rad = shade(scene, sec)
    hp = sec["p"]
    px, py, d = camera.world_to_pixel(hp)
    inside = sec["hit"] & np.isfinite(px) & (px >= 0) & (px < w) & (py >= 0) & (py < h) & (d > camera.clip_start)
    # visible from the camera: the camera ray towards the point hits it first
    cam_o = np.broadcast_to(camera.position, hp.shape) if not camera.is_orthographic else None
    if cam_o is None:
        vis = inside.copy()
        idx = np.nonzero(inside)[0]
        o2, d2 = camera_rays(camera)
        pix = np.clip(py[idx].astype(np.int64), 0, h - 1) * w + np.clip(px[idx].astype(np.int64), 0, w - 1)
        # orthographic: cast along the view direction from the near plane through the point
        dirn = d2[pix]
        start = hp[idx] - dirn * (d[idx, None] + 1.0)
        c = cast(scene, start, dirn)
        vis[idx] = c["t"] >= (d[idx] + 1.0) * (1 - 1e-6) - 1e-6
    else:
        vis = inside.copy()
        idx = np.nonzero(inside)[0]
        vec = hp[idx] - cam_o[idx]
        dist = np.linalg.norm(vec, axis=1)
        c = cast(scene, cam_o[idx], vec / dist[:, None], tmin=0.0)
        vis[idx] = c["t"] >= dist * (1 - 1e-6) - 1e-6
    hit_pixel = np.where(sec["hit"][:, None], np.stack([px, py], -1), np.nan)
    return {"radiance": rad.reshape(h, w, 3).astype(np.float32), "hit": sec["hit"].reshape(h, w),
            "on_screen": vis.reshape(h, w), "hit_pixel": hit_pixel.reshape(h, w, 2),
            "distance": np.where(sec["hit"], sec["t"], np.inf).reshape(h, w), "valid": ok.reshape(h, w)}


# ---- ready-made scenes ------------------------------------------------------------------------------
def floor_roughness_ramp(x0=-4.0, x1=4.0, r0=0.0, r1=0.6):
    """Roughness r0 at local x <= x0 rising linearly to r1 at x >= x1."""
    def f(p):
        return r0 + (r1 - r0) * np.clip((p[:, 0] - x0) / (x1 - x0), 0.0, 1.0)
    return f


def demo_scene() -> Scene:
    """demo.blend's layout: a floor whose roughness ramps 0..0.6 across the view, a mirror panel, a
    rough metal box and sphere, coloured diffuse boxes, an emissive sphere and panel, a back wall
    lower than the view so the sky fills the top of the frame."""
    objs = [
        Object(Plane(10.0, 10.0), Material((0.35, 0.35, 0.35), checker=((0.55, 0.55, 0.5), 1.0),
                                           roughness=floor_roughness_ramp(), specular=(0.9, 0.9, 0.9)),
               np.eye(4), "floor"),
        Object(Plane(4.0, 1.4), Material((0.7, 0.6, 0.5), checker=((0.2, 0.25, 0.4), 0.5), roughness=1.0),
               frame_transform((0.0, 6.0, 1.4), (0, -1, 0), (1, 0, 0)), "back_wall"),
        Object(Plane(1.0, 1.1), Material((0.05, 0.05, 0.05), roughness=0.0, specular=(1, 1, 1)),
               frame_transform((-2.6, 2.5, 1.1), (0.8, -0.6, 0.0), (0, 0, 1)), "mirror"),
        Object(Box((-0.6, -0.6, 0.0), (0.6, 0.6, 1.2)), Material((0.6, 0.55, 0.5), roughness=0.35,
                                                               specular=(0.9, 0.8, 0.7)),
               translate(1.8, 2.0, 0.0) @ rotate("z", 25), "metal_box"),
        Object(Sphere(0.7), Material((0.7, 0.7, 0.75), roughness=0.2, specular=(0.95, 0.95, 0.95)),
               translate(0.2, 1.0, 0.7), "metal_sphere"),
        Object(Box((-0.4, -0.4, 0.0), (0.4, 0.4, 0.8)), Material((0.8, 0.1, 0.1), roughness=0.8),
               translate(-1.2, 3.8, 0.0), "red_box"),
        Object(Box((-0.3, -0.3, 0.0), (0.3, 0.3, 1.6)), Material((0.1, 0.7, 0.15), roughness=0.9),
               translate(3.4, 4.2, 0.0), "green_box"),
        Object(Sphere(0.35), Material((1, 1, 1), emission=(6.0, 4.5, 2.0), roughness=1.0),
               translate(-0.9, 1.2, 0.35), "lamp_sphere"),
        Object(Plane(0.8, 0.3), Material((0, 0, 0), emission=(1.0, 3.0, 6.0), roughness=1.0),
               frame_transform((1.0, 5.9, 2.2), (0, -1, 0), (1, 0, 0)), "emissive_panel"),
    ]
    return Scene(objs, world_color=(0.3, 0.45, 0.7))


def demo_camera(width=1920, height=1080) -> Camera:
    return look_at_camera((0.3, -6.5, 2.3), (0.0, 2.5, 0.9), width=width, height=height, fov_x_deg=55.0,
                          clip_start=0.1, clip_end=100.0)


def demo_frame(width=1920, height=1080, frame_number=0) -> Frame:
    return render(demo_scene(), demo_camera(width, height), frame_number=frame_number)


def mirror_wall_scene(wall_height=6.0) -> Scene:
    """A mirror floor (roughness 0) in front of a tall checkered wall that reaches above the frame."""
    objs = [
        Object(Plane(), Material((0.1, 0.1, 0.1), roughness=0.0, specular=(1, 1, 1)), np.eye(4), "floor"),
        Object(Plane(20.0, wall_height / 2), Material((0.9, 0.2, 0.1), checker=((0.1, 0.3, 0.9), 0.5),
                                                      roughness=1.0),
               frame_transform((0.0, 5.0, wall_height / 2), (0, -1, 0), (1, 0, 0)), "wall"),
    ]
    return Scene(objs, world_color=(0.2, 0.6, 0.3), ambient=0.6)


def mirror_wall_camera(width=320, height=180) -> Camera:
    return look_at_camera((0.0, -3.0, 1.5), (0.0, 5.0, -0.5), width=width, height=height, fov_x_deg=60.0)
