"""The environment fallback: the world as an equirectangular map, prefiltered for GGX by roughness.

FidelityFX SSSR falls back to a prefiltered environment cube, sampled along the (jittered)
reflection direction at a mip chosen by roughness, where a ray misses or has low confidence
(SDK ffx_sssr_intersect.h, FFX_SSSR_SampleEnvironment). Here the world is the equirect the add-on
captures (sssr_addon/scene/world.py), or one colour for a flat world (a 1x1 map; every lookup is
that colour without any direction math).

Equirect convention (Cycles' Environment Texture and the capture's): row 0 = up (+Z), column u of
direction d = (x, y, z): u = 0.5 - atan2(y, x) / 2 pi (u = 0.5 looks along +X, u = 0.25 along +Y),
v = acos(z) / pi; texel centres at ((col + 0.5) / w, (row + 0.5) / h).

Prefilter (Karis 2013, "Real Shading in Unreal Engine 4", split-sum environment prefilter, N = V = R;
filtered importance sampling, Krivanek and Colbert 2008, GPU Gems 3 ch. 20): LEVELS roughness
levels, level k at perceptual roughness k / (LEVELS - 1) and resolution (w >> (k + 1), h >> (k + 1))
(at least 32 x 16, at most the map's own; level 1's lobe, alpha 0.04, spans about 3 of its
texels). Level 0 is the map itself. Level k > 0 at direction N averages max(PREFILTER_SAMPLES x
2^(k-1), SAMPLE_BUDGET / its texel count) (at most MAX_SAMPLES) GGX samples L (Hammersley points,
half vectors from the GGX distribution of alpha = roughness^2), weight N.L, each fetched from a mip
of the source whose texel solid angle matches the sample's share of the lobe
(0.5 log2(omega_sample / omega_texel)), so a one-texel
sun is integrated, not hit or missed. The source mips are area averages weighted by the solid
angle of the equirect rows (sin theta).

Lookup (``sample``): bilinear in the level, wrapping across the seam (u = 0 / 1), and towards the
pole value (the solid-angle mean of the first / last row) within half a row of each pole, so
directions around a pole agree whatever their u; linear between the two levels around the
roughness. One or two bilinear fetches. The result x scale (environment_intensity) is clamped to
[0, clamp] (radiance_clamp: half-float safe); NaN never comes out (a non-finite direction reads
the map's +X horizon).

Map texels are sanitised once (``sanitize_map``): NaN and negative -> 0, +Inf and anything above
TEXEL_MAX -> TEXEL_MAX (a 1e6 sun keeps its energy for the rough levels; the clamp applies to what a
lookup returns). Prefiltered levels are cached by content hash in memory and on disk
(``cache_dir``), never in the repository.
"""
from __future__ import annotations

import hashlib
import math
import os
from collections import OrderedDict
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np

from ..io.camera import rotate3, unproject_point
from ..kernels.jit import helper, inlined, kernel
from ..kernels.schedule import parallel_for

LEVELS = 6                 # roughness levels 0, 0.2, ..., 1.0
PREFILTER_SAMPLES = 64     # GGX samples per texel of level 1, doubling per level (level k: 64 2^(k-1)) ...
SAMPLE_BUDGET = 1 << 20    # ... or this many per level over its texels, up to MAX_SAMPLES per texel
MAX_SAMPLES = 4096
MIN_LEVEL_SIZE = (32, 16)  # smallest (w, h) of a prefiltered level (or the map's own size)
TEXEL_MAX = 1.0e30         # sanitised texels stay below this: float64 sums of a map never overflow
CACHE_VERSION = 1          # part of the disk cache key: bump when the prefilter changes
_MEMORY_ENTRIES = 4


class EnvironmentMap(NamedTuple):
    """Prefiltered levels as the kernels read them (``prefilter`` / ``constant`` build one)."""
    data: np.ndarray     # flat float32 RGB texels, level k at offs[k], rows of widths[k] texels
    offs: np.ndarray     # (L,) int64 start of each level in data
    widths: np.ndarray   # (L,) int64
    heights: np.ndarray  # (L,) int64
    poles: np.ndarray    # (L, 2, 3) float32 the top (+Z) and bottom (-Z) pole values per level
    scale: float         # multiplier on every lookup (environment_intensity)
    clamp: float         # lookups are clamped to [0, clamp] (radiance_clamp)
    ray_prefilter: float  # fraction of a ray's GGX alpha its lookup is prefiltered by
    constant: bool       # one colour: lookups return data[0:3] x scale
    mirror_fallback: bool  # rays fall back along the mirror direction (ray_sample)


# ---- direction <-> equirect --------------------------------------------------------------------
# atan(t) on [0, 1]: odd least-squares polynomial of degree 17 on Chebyshev nodes, within 7e-9 rad
# (a millionth of a texel of a 1024-wide map); libm's atan2 and acos are most of a lookup's cost
_ATAN = (0.9999998711420851, -0.33332523886426335, 0.1998488289610951, -0.14154793771253737,
         0.10477494888114912, -0.0719429431010612, 0.03934437200548147, -0.014151713435117693,
         0.0023979803622544496)


@inlined()
def _atan2(y, x):
    """atan2(y, x) within 7e-9 rad for finite y, x (0 for (0, 0))."""
    ax = abs(x)
    ay = abs(y)
    hi = max(ax, ay)
    if not hi > 0.0:
        return 0.0
    t = min(ax, ay) / hi
    t2 = t * t
    c = _ATAN
    a = t * (c[0] + t2 * (c[1] + t2 * (c[2] + t2 * (c[3] + t2 * (c[4] + t2 * (c[5] + t2 * (c[6] + t2 * (
        c[7] + t2 * c[8]))))))))
    if ay > ax:
        a = 0.5 * math.pi - a
    if x < 0.0:
        a = math.pi - a
    return -a if y < 0.0 else a


@inlined()
def direction_to_uv(dx, dy, dz):
    """Equirect (u, v) in [0, 1) x [0, 1] of a world direction (any length); a zero or non-finite
    direction gives the +X horizon (0.5, 0.5)."""
    rxy = math.sqrt(dx * dx + dy * dy)
    if not (rxy + abs(dz) > 1e-30 and rxy + abs(dz) < 1e300):
        return 0.5, 0.5
    u = 0.5 - _atan2(dy, dx) * (0.5 / math.pi)
    u -= math.floor(u)
    if not u < 1.0:  # u just below 0 rounds to 1.0 after the floor
        u = 0.0
    return u, _atan2(rxy, dz) * (1.0 / math.pi)


def uv_to_direction(u, v):
    """World unit direction(s) at equirect (u, v) (NumPy; the inverse of direction_to_uv)."""
    u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
    phi = (0.5 - u) * 2.0 * np.pi
    theta = v * np.pi
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


@inlined()
def _bilinear(env, k, u, v):
    """Level k at (u, v): bilinear, wrapped in u, towards the pole value within half a row of a pole."""
    w = env.widths[k]
    h = env.heights[k]
    base = env.offs[k]
    x = u * w - 0.5
    fx0 = math.floor(x)
    fx = x - fx0
    x0 = int(fx0)  # in [-1, w - 1] for u in [0, 1): wrapped without a division
    x0 = x0 + w if x0 < 0 else (x0 - w if x0 >= w else x0)
    x1 = x0 + 1 if x0 + 1 < w else 0
    y = v * h - 0.5
    pole = 0
    t = 0.0    # weight of the pole value: 1 at the pole, 0 from the first / last row's centre on
    fy = 0.0
    if y < 0.0:
        r0 = 0
        r1 = 0
        t = min(1.0, -2.0 * y)
    elif y > h - 1.0:
        r0 = h - 1
        r1 = h - 1
        pole = 1
        t = min(1.0, 2.0 * (y - (h - 1.0)))
    else:
        r0 = min(int(y), h - 1)
        r1 = min(r0 + 1, h - 1)
        fy = y - r0
    d = env.data
    a0 = base + (r0 * w + x0) * 3
    a1 = base + (r0 * w + x1) * 3
    b0 = base + (r1 * w + x0) * 3
    b1 = base + (r1 * w + x1) * 3
    top = d[a0] + (d[a1] - d[a0]) * fx
    val = top + (d[b0] + (d[b1] - d[b0]) * fx - top) * fy
    r = val + (env.poles[k, pole, 0] - val) * t
    top = d[a0 + 1] + (d[a1 + 1] - d[a0 + 1]) * fx
    val = top + (d[b0 + 1] + (d[b1 + 1] - d[b0 + 1]) * fx - top) * fy
    g = val + (env.poles[k, pole, 1] - val) * t
    top = d[a0 + 2] + (d[a1 + 2] - d[a0 + 2]) * fx
    val = top + (d[b0 + 2] + (d[b1 + 2] - d[b0 + 2]) * fx - top) * fy
    b = val + (env.poles[k, pole, 2] - val) * t
    return r, g, b


@inlined()
def _between_levels(env, t, u, v):
    """Linear between levels floor(t) and floor(t) + 1 at (u, v); t clamped to the levels (NaN: 0)."""
    top = env.offs.shape[0] - 1
    t = min(t, float(top)) if t > 0.0 else 0.0
    k = int(t)
    f = t - k
    r, g, b = _bilinear(env, k, u, v)
    if f > 0.0 and k < top:
        r1, g1, b1 = _bilinear(env, k + 1, u, v)
        r += (r1 - r) * f
        g += (g1 - g) * f
        b += (b1 - b) * f
    return r, g, b


@inlined()
def sample(env, dx, dy, dz, roughness):
    """Environment light along world direction d for a lobe of perceptual `roughness` (module doc):
    one or two bilinear fetches, x env.scale, clamped to [0, env.clamp]."""
    if env.constant:
        r, g, b = env.data[0], env.data[1], env.data[2]
    else:
        u, v = direction_to_uv(dx, dy, dz)
        r, g, b = _between_levels(env, roughness * (env.offs.shape[0] - 1), u, v)
    s = env.scale
    hi = env.clamp
    r = min(max(r * s, 0.0), hi)  # NaN (0 x an infinite scale cannot occur: scale <= 1000) -> 0
    g = min(max(g * s, 0.0), hi)
    b = min(max(b * s, 0.0), hi)
    return r, g, b


@inlined()
def mirror_direction(view, ortho, px, py, nx, ny, nz):
    """World mirror direction of the view ray through continuous pixel (px, py) about world normal
    n (unit). view: any tuple with proj (view -> clip), c2w (camera -> world 3x3), width, height."""
    if ortho:
        vx, vy, vz = 0.0, 0.0, -1.0
    else:
        vx, vy, vz = unproject_point(view.proj, px, py, 1.0, view.width, view.height)
    dx, dy, dz = rotate3(view.c2w, vx, vy, vz)
    dn = dx * nx + dy * ny + dz * nz
    return dx - 2.0 * dn * nx, dy - 2.0 * dn * ny, dz - 2.0 * dn * nz


@inlined()
def ray_sample(env, view, ortho, px, py, nx, ny, nz, lx, ly, lz, alpha):
    """The environment light one traced ray of GGX `alpha` falls back to. With env.mirror_fallback
    (``mirror``): the map prefiltered by the whole lobe along the pixel's (px, py, world normal n)
    mirror direction, the lobe's expected light without sampling noise. Otherwise (FFX): at the
    ray's jittered world direction l, prefiltered by env.ray_prefilter x alpha (the ray already
    samples the lobe)."""
    if env.constant:
        return sample(env, lx, ly, lz, 0.0)
    if env.mirror_fallback:
        rx, ry, rz = mirror_direction(view, ortho, px, py, nx, ny, nz)
        return sample(env, rx, ry, rz, math.sqrt(max(alpha, 0.0)))
    return sample(env, lx, ly, lz, math.sqrt(max(alpha, 0.0) * env.ray_prefilter))


@kernel()
def _lookup_rows(i0, i1, env, dirs, roughness, out):
    """Lookups i0 .. i1 - 1: out[i] = sample(env, dirs[i], roughness[i]) ((N, 3) float64 dirs,
    (N,) float64 roughness, (N, 3) float32 out)."""
    for i in range(i0, i1):
        r, g, b = sample(env, dirs[i, 0], dirs[i, 1], dirs[i, 2], roughness[i])
        out[i, 0] = r
        out[i, 1] = g
        out[i, 2] = b


def lookup(env: EnvironmentMap, directions, roughness) -> np.ndarray:
    """(..., 3) float32: ``sample`` for every direction (..., 3) at roughness (scalar or (...))."""
    d = np.asarray(directions, np.float64)
    shape = d.shape[:-1]
    d = np.ascontiguousarray(d.reshape(-1, 3))
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(roughness, np.float64), shape).reshape(-1))
    out = np.empty((d.shape[0], 3), np.float32)
    parallel_for(_lookup_rows, d.shape[0], env, d, r, out)
    return out.reshape(*shape, 3)


# ---- the map: sanitising, source mips, prefiltered levels ---------------------------------------
def sanitize_map(texels, name: str = "environment map") -> tuple[np.ndarray, int]:
    """(h, w, 3) float32 texels in [0, TEXEL_MAX] and how many were not finite (module doc).
    Raises ValueError (one sentence) for an empty or wrongly shaped map."""
    a = np.asarray(texels)
    if a.ndim != 3 or a.shape[0] < 1 or a.shape[1] < 1 or a.shape[2] < 3:
        raise ValueError(f"{name} must be an (h, w, 3) image, got shape {a.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        a = np.asarray(a[..., :3], np.float32)
    bad = int(np.count_nonzero(~np.isfinite(a)))
    out = np.nan_to_num(a, nan=0.0, posinf=TEXEL_MAX, neginf=0.0)
    return np.ascontiguousarray(np.clip(out, 0.0, TEXEL_MAX), np.float32), bad


def _row_weights(h: int) -> np.ndarray:
    """Solid angle of each equirect row, up to the constant 2 pi^2 / (w h): sin of the row centre's
    polar angle."""
    return np.sin((np.arange(h) + 0.5) / h * np.pi)


def downsample(img: np.ndarray) -> np.ndarray:
    """One source mip: (max(1, h // 2), max(1, w // 2)) area averages, rows weighted by their solid
    angle; every source texel falls in exactly one target texel (odd sizes included)."""
    h, w, _ = img.shape
    ho, wo = max(1, h // 2), max(1, w // 2)
    wt = _row_weights(h)
    rows = np.arange(h) * ho // h
    cols = np.arange(w) * wo // w
    acc = np.zeros((ho, wo, 3))
    np.add.at(acc, (rows[:, None], cols[None, :]), img.astype(np.float64) * wt[:, None, None])
    norm = np.zeros((ho, wo))
    np.add.at(norm, (rows[:, None], cols[None, :]), np.broadcast_to(wt[:, None], (h, w)))
    return (acc / np.maximum(norm, 1e-300)[..., None]).astype(np.float32)


def _pole_values(img: np.ndarray) -> np.ndarray:
    """(2, 3) the mean of the first and of the last row: the value a lookup reaches at each pole."""
    return np.stack([img[0].astype(np.float64).mean(0), img[-1].astype(np.float64).mean(0)]).astype(np.float32)


def pack(levels: list, scale=1.0, clamp=3.0e38, ray_prefilter=1.0, constant=False,
         mirror_fallback=False) -> EnvironmentMap:
    """Levels ((h_k, w_k, 3) arrays, roughness k / (len - 1)) as the kernels read them."""
    sizes = [lv.shape[0] * lv.shape[1] * 3 for lv in levels]
    offs = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    data = np.concatenate([np.ascontiguousarray(lv, np.float32).reshape(-1) for lv in levels])
    return EnvironmentMap(data, offs, np.array([lv.shape[1] for lv in levels], np.int64),
                          np.array([lv.shape[0] for lv in levels], np.int64),
                          np.stack([_pole_values(lv) for lv in levels]), float(scale), float(clamp),
                          float(ray_prefilter), bool(constant), bool(mirror_fallback))


def level_roughness(k: int) -> float:
    return k / (LEVELS - 1)


def level_size(w: int, h: int, k: int) -> tuple[int, int]:
    """(w, h) of prefiltered level k of a w x h map (module doc)."""
    return max(min(w, MIN_LEVEL_SIZE[0]), w >> (k + 1)), max(min(h, MIN_LEVEL_SIZE[1]), h >> (k + 1))


@inlined()
def _source_fetch(src, lod, dx, dy, dz):
    """The source mip chain at fractional mip lod (linear between two mips)."""
    u, v = direction_to_uv(dx, dy, dz)
    return _between_levels(src, lod, u, v)


def _hammersley(n: int) -> tuple[np.ndarray, np.ndarray]:
    i = np.arange(n, dtype=np.uint32)
    bits = (i << 16) | (i >> 16)
    bits = ((bits & 0x55555555) << 1) | ((bits & 0xAAAAAAAA) >> 1)
    bits = ((bits & 0x33333333) << 2) | ((bits & 0xCCCCCCCC) >> 2)
    bits = ((bits & 0x0F0F0F0F) << 4) | ((bits & 0xF0F0F0F0) >> 4)
    bits = ((bits & 0x00FF00FF) << 8) | ((bits & 0xFF00FF00) >> 8)
    return (np.arange(n) + 0.5) / n, bits.astype(np.float64) * 2.0 ** -32


def sample_table(alpha: float, n: int, texel_omega: float) -> np.ndarray:
    """(m, 5) float64 per GGX sample with N.L > 0, the same for every texel: the half vector in the
    texel's tangent frame (hx, hy, hz = N.H), the source mip (0.5 log2(omega_sample / texel_omega),
    omega_sample = 1 / (n pdf), pdf = D(h) / 4 with N = V) and the weight N.L = 2 hz^2 - 1."""
    e1, e2 = _hammersley(n)
    a2 = alpha * alpha
    cos_h = np.sqrt((1.0 - e1) / (1.0 + (a2 - 1.0) * e1))
    sin_h = np.sqrt(np.maximum(0.0, 1.0 - cos_h * cos_h))
    den = (a2 - 1.0) * cos_h * cos_h + 1.0
    pdf = a2 / (np.pi * den * den) * 0.25
    lod = 0.5 * np.log2(np.maximum(1.0 / (n * np.maximum(pdf, 1e-30)) / texel_omega, 1e-30))
    table = np.stack([sin_h * np.cos(2 * np.pi * e2), sin_h * np.sin(2 * np.pi * e2), cos_h, lod,
                      2.0 * cos_h * cos_h - 1.0], -1)
    return np.ascontiguousarray(table[table[:, 4] > 0.0])


@helper()
def _prefilter_texel(src, table, nx, ny, nz):
    """GGX-prefiltered radiance around unit direction n (N = V = R) from the sample table (module doc)."""
    if abs(nz) < 0.999:  # tangent frame around n
        tx, ty, tz = -ny, nx, 0.0
    else:
        tx, ty, tz = 0.0, -nz, ny
    tl = math.sqrt(tx * tx + ty * ty + tz * tz)
    tx, ty, tz = tx / tl, ty / tl, tz / tl
    bx, by, bz = ny * tz - nz * ty, nz * tx - nx * tz, nx * ty - ny * tx
    acc_r = acc_g = acc_b = 0.0
    wsum = 0.0
    for i in range(table.shape[0]):
        hx, hy, hz = table[i, 0], table[i, 1], table[i, 2]
        wx = tx * hx + bx * hy + nx * hz
        wy = ty * hx + by * hy + ny * hz
        wz = tz * hx + bz * hy + nz * hz
        r, g, b = _source_fetch(src, table[i, 3], 2.0 * hz * wx - nx, 2.0 * hz * wy - ny, 2.0 * hz * wz - nz)
        wt = table[i, 4]
        acc_r += r * wt
        acc_g += g * wt
        acc_b += b * wt
        wsum += wt
    inv = 1.0 / wsum if wsum > 0.0 else 0.0
    return acc_r * inv, acc_g * inv, acc_b * inv


@kernel()
def _prefilter_rows(y0, y1, src, table, out):
    """Rows y0 .. y1 - 1 of one prefiltered level out ((h, w, 3) float32) from the source mip chain
    src (EnvironmentMap) with the level's GGX sample table (sample_table)."""
    h, w = out.shape[0], out.shape[1]
    for y in range(y0, y1):
        theta = (y + 0.5) / h * math.pi
        st, ct = math.sin(theta), math.cos(theta)
        for x in range(w):
            phi = (0.5 - (x + 0.5) / w) * 2.0 * math.pi
            r, g, b = _prefilter_texel(src, table, st * math.cos(phi), st * math.sin(phi), ct)
            out[y, x, 0] = r
            out[y, x, 1] = g
            out[y, x, 2] = b


def prefilter_levels(texels: np.ndarray, samples: int = PREFILTER_SAMPLES) -> list[np.ndarray]:
    """The LEVELS prefiltered levels of a sanitised (h, w, 3) map (module doc), level 0 = the map."""
    h, w, _ = texels.shape
    chain = [texels]
    while chain[-1].shape[0] > 1 or chain[-1].shape[1] > 1:
        chain.append(downsample(chain[-1]))
    src = pack(chain)
    texel_omega = 2.0 * math.pi * math.pi / (w * h)
    levels = [texels]
    for k in range(1, LEVELS):
        lw, lh = level_size(w, h, k)
        out = np.empty((lh, lw, 3), np.float32)
        # wider lobes on smaller levels; small levels get more samples for the same cost
        n = max(int(samples) << min(k - 1, 4), min(MAX_SAMPLES, SAMPLE_BUDGET // (lw * lh)))
        parallel_for(_prefilter_rows, lh, src, sample_table(level_roughness(k) ** 2, n, texel_omega), out)
        levels.append(out)
    return levels


# ---- caching and the per-frame entry point ------------------------------------------------------
_memory: "OrderedDict[str, list]" = OrderedDict()


def cache_dir() -> Path:
    """Where prefiltered maps are kept: $SSSR_ENVIRONMENT_CACHE, else
    $XDG_CACHE_HOME/blender-sssr/environment (~/.cache/...)."""
    if os.environ.get("SSSR_ENVIRONMENT_CACHE"):
        return Path(os.environ["SSSR_ENVIRONMENT_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "blender-sssr" / "environment"


def content_hash(texels: np.ndarray) -> str:
    a = np.ascontiguousarray(texels, np.float32)
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{a.shape}|{CACHE_VERSION}|{LEVELS}|{PREFILTER_SAMPLES}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _load_cached(path: Path) -> Optional[list]:
    try:
        with np.load(path) as z:
            levels = [np.asarray(z[f"level{k}"], np.float32) for k in range(LEVELS)]
    except (OSError, ValueError, KeyError):
        return None
    return levels if all(lv.ndim == 3 and lv.shape[2] == 3 and np.isfinite(lv).all() for lv in levels) else None


def _store_cached(path: Path, levels: list) -> None:
    from ..io.files import atomic_output
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(path, suffix=".tmp.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **{f"level{k}": lv for k, lv in enumerate(levels)})
    except OSError:
        pass  # a cache that cannot be written only costs the prefilter again next time


def prefiltered(texels: np.ndarray, key: Optional[str] = None) -> tuple[list, str]:
    """(levels, how): the map's prefiltered levels from memory, the disk cache or computed now
    (how is "memory", "disk" or "computed"). texels must be sanitised (sanitize_map)."""
    key = key or content_hash(texels)
    if key in _memory:
        _memory.move_to_end(key)
        return _memory[key], "memory"
    path = cache_dir() / f"{key}.npz"
    levels = _load_cached(path)
    how = "disk"
    if levels is None or levels[0].shape != texels.shape:
        levels = prefilter_levels(texels)
        how = "computed"
        _store_cached(path, levels)
    _memory[key] = levels
    while len(_memory) > _MEMORY_ENTRIES:
        _memory.popitem(last=False)
    return levels, how


def constant(colour, scale: float = 1.0, clamp: float = 65504.0) -> EnvironmentMap:
    """A flat world: every lookup is colour x scale, clamped."""
    big = float(np.finfo(np.float32).max)  # a colour is never summed: it may reach the float32 limit
    c = np.nan_to_num(np.asarray(colour, np.float64).reshape(-1)[:3], nan=0.0, posinf=big, neginf=0.0)
    c = np.clip(c, 0.0, big).astype(np.float32).reshape(1, 1, 3)
    return pack([c], scale, clamp, 1.0, True)


def describe(frame) -> dict:
    """The frame's environment for its report: the captured map (file name, size, content hash) or
    the world colour."""
    if getattr(frame, "environment_map", None) is None:
        return {"world_colour": [float(c) for c in np.asarray(frame.environment).reshape(-1)[:3]]}
    h, w = frame.environment_map.shape[:2]
    return {"map": os.path.basename(frame.environment_source) or "(in memory)", "size": [int(w), int(h)],
            "content_hash": frame.environment_key or content_hash(frame.environment_map)}


def for_frame(frame, cfg) -> EnvironmentMap:
    """The frame's environment as the passes sample it: its prefiltered map (frame.environment_map)
    or its world colour, x cfg.environment_intensity, clamped to cfg.radiance_clamp."""
    scale, clamp = float(cfg.environment_intensity), float(cfg.radiance_clamp)
    if getattr(frame, "environment_map", None) is None:
        return constant(frame.environment_light(scale, clamp), 1.0, clamp)
    levels, _ = prefiltered(frame.environment_map, getattr(frame, "environment_key", None) or None)
    return pack(levels, scale, clamp, float(cfg.environment_ray_prefilter), False, bool(cfg.environment_mirror_fallback))


# ---- the fill of reflective pixels the trace does not cover -------------------------------------
class FillInputs(NamedTuple):
    """What the fill reads per pixel, and the camera."""
    normal: np.ndarray     # (H, W, 3) float32 world normal
    roughness: np.ndarray  # (H, W) float32 perceptual
    mask: np.ndarray       # (H, W) bool: pixels to fill
    proj: np.ndarray       # (4, 4) float64 view -> clip
    c2w: np.ndarray        # (3, 3) float64 camera -> world rotation
    width: float
    height: float
    ortho: bool


@kernel()
def _fill_rows(y0, y1, inp, env, out):
    """Rows y0 .. y1 - 1 of out ((H, W, 3) float32): for inp.mask pixels, the environment along the
    mirror direction of the view ray about the normal, at the pixel's roughness; 0 elsewhere.
    inp: FillInputs; env: EnvironmentMap."""
    h, w = inp.mask.shape
    for y in range(y0, y1):
        for x in range(w):
            if not inp.mask[y, x]:
                out[y, x, 0] = 0.0
                out[y, x, 1] = 0.0
                out[y, x, 2] = 0.0
                continue
            rx, ry, rz = mirror_direction(inp, inp.ortho, x + 0.5, y + 0.5, inp.normal[y, x, 0], inp.normal[y, x, 1],
                                          inp.normal[y, x, 2])
            r, g, b = sample(env, rx, ry, rz, inp.roughness[y, x])
            out[y, x, 0] = r
            out[y, x, 1] = g
            out[y, x, 2] = b


def mirror_fill(frame, env: EnvironmentMap, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32: the prefiltered environment along each mask pixel's mirror direction at
    its roughness (FFX classify's environment fill for reflective pixels it does not trace), 0
    elsewhere. A flat world gives its colour on every mask pixel."""
    h, w = frame.depth.shape
    out = np.empty((h, w, 3), np.float32)
    cam = frame.camera
    inp = FillInputs(frame.normal, frame.roughness, np.ascontiguousarray(mask, np.bool_),
                     np.ascontiguousarray(cam.projection, np.float64),
                     np.ascontiguousarray(cam.camera_to_world[:3, :3], np.float64), float(w), float(h),
                     bool(cam.is_orthographic))
    parallel_for(_fill_rows, h, inp, env, out)
    return out


def rough_fill(frame, env: EnvironmentMap, mask: np.ndarray) -> np.ndarray:
    """What composite.py adds for the rough reflective pixels: mirror_fill, or for a flat world its
    colour as one (1, 1, 3) texel (no per-pixel work)."""
    if env.constant:
        c = np.clip(np.nan_to_num(env.data[:3].astype(np.float64) * env.scale, nan=0.0), 0.0, env.clamp)
        return c.astype(np.float32).reshape(1, 1, 3)
    return mirror_fill(frame, env, mask)
