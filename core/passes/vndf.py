"""GGX visible-normal sampling (Heitz 2018, JCGT 7(4)) and the FFX tangent frame (SDK
ffx_sssr_intersect.h SampleGGXVNDF; SSSR1.0 intersect.hlsl; keys in docs/references.md).

Isotropic alpha = perceptual roughness^2. All vectors in view space. `sample_reflection_np` is the
plain NumPy oracle used by the tests; `sample_reflection` is the scalar @njit form the trace kernel
calls. Both: V = direction from the camera to the surface point (normalised view position), N the
view-space normal; returns the reflected direction L (unit) and the microfacet normal.
Alpha < MIRROR_ALPHA takes the microfacet normal = N exactly (FFX PERFECT_REFLECTIONS path for mirrors).
Guards (not in FFX): a zero normal is replaced by -V; a view from below the surface (N.V >= 0, i.e.
Ve.z <= 0) is lifted to Ve.z = 1e-4 so the stretch stays defined; results are always finite.
No horizon check on L, as in FFX.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..config import MIRROR_ALPHA
from ..kernels.jit import inlined

_MIN_VZ = 1e-4


# ---- analytic GGX (for tests and documentation) ----------------------------------------------
def ggx_d(cos_m, alpha):
    """GGX normal distribution D(m) for cos(theta_m)."""
    a2 = alpha * alpha
    c2 = cos_m * cos_m
    return a2 / (np.pi * (c2 * (a2 - 1.0) + 1.0) ** 2)


def smith_g1(cos_v, alpha):
    c2 = np.clip(cos_v * cos_v, 1e-12, 1.0)
    tan2 = (1.0 - c2) / c2
    lam = 0.5 * (-1.0 + np.sqrt(1.0 + alpha * alpha * tan2))
    return 1.0 / (1.0 + lam)


def vndf_density(m, v, alpha):
    """D_V(m) = G1(v) max(0, v.m) D(m) / v.z, with tangent-space unit vectors m (..., 3), v (3,)."""
    return smith_g1(v[2], alpha) * np.maximum(0.0, m @ v) * ggx_d(m[..., 2], alpha) / v[2]


# ---- NumPy oracle ------------------------------------------------------------------------------
def _normalize_np(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 1e-30, n, 1.0)


def sample_ggx_vndf_np(ve, alpha, u1, u2):
    """Microfacet normals Ne (..., 3) in tangent space; ve (..., 3) unit with ve.z > 0."""
    ve = np.asarray(ve, np.float64)
    alpha = np.asarray(alpha, np.float64)[..., None]
    vh = _normalize_np(np.concatenate([alpha * ve[..., :2], ve[..., 2:]], axis=-1))
    lensq = vh[..., 0] ** 2 + vh[..., 1] ** 2
    inv = np.where(lensq > 0, 1.0 / np.sqrt(np.where(lensq > 0, lensq, 1.0)), 0.0)
    t1 = np.where((lensq > 0)[..., None],
                  np.stack([-vh[..., 1] * inv, vh[..., 0] * inv, np.zeros_like(inv)], -1),
                  np.array([1.0, 0.0, 0.0]))
    t2 = np.cross(vh, t1)
    r = np.sqrt(u1)
    phi = 2.0 * np.pi * u2
    p1 = r * np.cos(phi)
    p2 = r * np.sin(phi)
    s = 0.5 * (1.0 + vh[..., 2])
    p2 = (1.0 - s) * np.sqrt(np.maximum(0.0, 1.0 - p1 * p1)) + s * p2
    nh = (p1[..., None] * t1 + p2[..., None] * t2
          + np.sqrt(np.maximum(0.0, 1.0 - p1 * p1 - p2 * p2))[..., None] * vh)
    ne = np.concatenate([alpha * nh[..., :2], np.maximum(0.0, nh[..., 2:])], axis=-1)
    return _normalize_np(ne)


def tangent_frame_np(n):
    """Rows U, B, N of FFX's TBN for view-space normals n (..., 3)."""
    n = np.asarray(n, np.float64)
    yz = np.sqrt(n[..., 1] ** 2 + n[..., 2] ** 2)
    xy = np.sqrt(n[..., 0] ** 2 + n[..., 1] ** 2)
    use_z = np.abs(n[..., 2]) > 0
    u = np.where(use_z[..., None],
                 np.stack([np.zeros_like(yz), -n[..., 2], n[..., 1]], -1) / np.where(yz > 0, yz, 1.0)[..., None],
                 np.stack([n[..., 1], -n[..., 0], np.zeros_like(xy)], -1) / np.where(xy > 0, xy, 1.0)[..., None])
    b = np.cross(n, u)
    return u, b, n


def sample_reflection_np(view_dir, normal, alpha, u1, u2):
    """(L, Ne_view) for arrays of view directions, normals, alphas and noise values (NumPy oracle)."""
    v = _normalize_np(np.asarray(view_dir, np.float64))
    n = np.asarray(normal, np.float64)
    bad = np.linalg.norm(n, axis=-1) < 1e-12
    n = _normalize_np(np.where(bad[..., None], -v, n))
    t, b, nn = tangent_frame_np(n)
    ve = -np.stack([np.sum(t * v, -1), np.sum(b * v, -1), np.sum(nn * v, -1)], -1)
    ve[..., 2] = np.maximum(ve[..., 2], _MIN_VZ)
    ve = _normalize_np(ve)
    alpha = np.broadcast_to(np.asarray(alpha, np.float64), ve.shape[:-1])
    ne = sample_ggx_vndf_np(ve, np.maximum(alpha, 0.0), u1, u2)
    ne = np.where((alpha < MIRROR_ALPHA)[..., None], np.array([0.0, 0.0, 1.0]), ne)
    l_t = 2.0 * np.sum(ve * ne, -1, keepdims=True) * ne - ve
    to_view = lambda x: x[..., :1] * t + x[..., 1:2] * b + x[..., 2:3] * nn  # transpose(TBN) @ x
    return _normalize_np(to_view(l_t)), to_view(ne)


# ---- scalar @njit form (used in the trace kernel) -------------------------------------------------
@njit(cache=True, error_model="numpy")
def sample_reflection(vx, vy, vz, nx, ny, nz, alpha, u1, u2):
    """Reflected view-space direction (lx, ly, lz), unit. v = camera->point (any length), n normal."""
    r = math.sqrt(u1)
    phi = 2.0 * math.pi * u2
    return sample_reflection_disk(vx, vy, vz, nx, ny, nz, alpha, r * math.cos(phi), r * math.sin(phi))


def disk_table(noise):
    """Heitz step 3 (concentric-free polar map r = sqrt(u1), phi = 2 pi u2) of a noise tile, done once
    per frame so the trace kernel skips sqrt/sin/cos per ray: (..., 2) float64 (t1, t2)."""
    u = np.asarray(noise, np.float64)
    r = np.sqrt(u[..., 0])
    phi = 2.0 * np.pi * u[..., 1]
    return np.ascontiguousarray(np.stack([r * np.cos(phi), r * np.sin(phi)], -1))


@inlined()
def sample_reflection_disk(vx, vy, vz, nx, ny, nz, alpha, p1, p2):
    """sample_reflection with the unit-disk point (p1, p2) of Heitz step 3 given."""
    vl = math.sqrt(vx * vx + vy * vy + vz * vz)
    if vl < 1e-30:
        vx, vy, vz, vl = 0.0, 0.0, -1.0, 1.0
    r = 1.0 / vl  # one division per normalisation: the trace kernel is divider-bound here
    vx *= r
    vy *= r
    vz *= r
    nl = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nl < 1e-12:
        nx, ny, nz, nl = -vx, -vy, -vz, 1.0
    r = 1.0 / nl
    nx *= r
    ny *= r
    nz *= r
    # FFX tangent frame: rows U, B, N
    if nz != 0.0:
        r = 1.0 / math.sqrt(ny * ny + nz * nz)
        ux, uy, uz = 0.0, -nz * r, ny * r
    else:
        r = 1.0 / math.sqrt(nx * nx + ny * ny)
        ux, uy, uz = ny * r, -nx * r, 0.0
    bx = ny * uz - nz * uy
    by = nz * ux - nx * uz
    bz = nx * uy - ny * ux
    # Ve = TBN (-v), lifted above the horizon for grazing/back-facing views
    ex = -(ux * vx + uy * vy + uz * vz)
    ey = -(bx * vx + by * vy + bz * vz)
    ez = max(-(nx * vx + ny * vy + nz * vz), _MIN_VZ)
    r = 1.0 / math.sqrt(ex * ex + ey * ey + ez * ez)
    ex *= r
    ey *= r
    ez *= r
    if alpha < MIRROR_ALPHA:
        mx, my, mz = 0.0, 0.0, 1.0
    else:
        # Heitz 2018: stretch, basis, disk, warp, lift, unstretch
        hx, hy, hz = alpha * ex, alpha * ey, ez
        r = 1.0 / math.sqrt(hx * hx + hy * hy + hz * hz)
        hx *= r
        hy *= r
        hz *= r
        lensq = hx * hx + hy * hy
        if lensq > 0.0:
            il = 1.0 / math.sqrt(lensq)
            t1x, t1y, t1z = -hy * il, hx * il, 0.0
        else:
            t1x, t1y, t1z = 1.0, 0.0, 0.0
        t2x = hy * t1z - hz * t1y
        t2y = hz * t1x - hx * t1z
        t2z = hx * t1y - hy * t1x
        sw = 0.5 * (1.0 + hz)
        p2 = (1.0 - sw) * math.sqrt(max(0.0, 1.0 - p1 * p1)) + sw * p2
        p3 = math.sqrt(max(0.0, 1.0 - p1 * p1 - p2 * p2))
        nhx = p1 * t1x + p2 * t2x + p3 * hx
        nhy = p1 * t1y + p2 * t2y + p3 * hy
        nhz = p1 * t1z + p2 * t2z + p3 * hz
        mx, my, mz = alpha * nhx, alpha * nhy, max(0.0, nhz)
        ml = math.sqrt(mx * mx + my * my + mz * mz)
        if ml < 1e-30:
            mx, my, mz = 0.0, 0.0, 1.0
        else:
            r = 1.0 / ml
            mx *= r
            my *= r
            mz *= r
    d = 2.0 * (ex * mx + ey * my + ez * mz)
    ltx, lty, ltz = d * mx - ex, d * my - ey, d * mz - ez
    lx = ltx * ux + lty * bx + ltz * nx
    ly = ltx * uy + lty * by + ltz * ny
    lz = ltx * uz + lty * bz + ltz * nz
    ll = math.sqrt(lx * lx + ly * ly + lz * lz)
    if ll < 1e-30:
        return nx, ny, nz
    r = 1.0 / ll
    return lx * r, ly * r, lz * r


@njit(cache=True, error_model="numpy")
def sample_reflection_batch(v, n, alpha, u):
    """Vectorised wrapper of sample_reflection over (N, 3) arrays (for tests)."""
    out = np.empty_like(v)
    for i in range(v.shape[0]):
        lx, ly, lz = sample_reflection(v[i, 0], v[i, 1], v[i, 2], n[i, 0], n[i, 1], n[i, 2],
                                       alpha[i], u[i, 0], u[i, 1])
        out[i, 0] = lx
        out[i, 1] = ly
        out[i, 2] = lz
    return out
