"""Checks of the numerical guarantees (README "Numerical guarantees") on every stage.

`check_frame(frame, cfg, state)` runs each stage on its own (classify, depth pyramid, intersect,
spatial, temporal, blur, composite) and then the whole chain through `run_frame`, and asserts:
- every output is finite;
- radiance outputs are non-negative and within the convex-combination bound: per channel, at most
  max(that channel of the radiance the stage reads, the environment it falls back to, the history
  it blends with) (tolerance: float32 rounding only);
- classification is consistent (strict roughness threshold, mirrors, every denoised pixel traced or
  copied exactly once, ray list in bounds and tile ordered) and matches the NumPy spec;
- the report is JSON with no NaN/Inf, and the layers written as an EXR read back finite.
Returns the FrameResult of run_frame and the per-channel bound of everything it produced, for
sequences (the next frame's history is bounded by it).
"""
from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np

from core.io import exr
from core.denoiser.blur import resolve_blur
from core.io.camera import Camera, look_at_camera
from core.passes.classify import classify_tiles, classify_tiles_numpy
from core.config import MIRROR_ALPHA, SKY_DEPTH, SSSRConfig
from core.passes.depth_pyramid import build_depth_pyramid, march_depth
from core.io.frame import Frame
from core.passes.intersect import SILHOUETTE_ROUNDS, intersect
from core.pipeline import DEBUG_LAYERS, STAGES, SequenceState, camera_cut, run_frame
from core.io.files import json_default
from core.denoiser.spatial import resolve_spatial
from core.denoiser.temporal import resolve_temporal

RTOL = 1e-6  # float32 rounding of a convex combination computed in float64


def finite(name, a):
    a = np.asarray(a)
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a)
        assert not bad.any(), f"{name}: {int(bad.sum())} non-finite values, first at {np.argwhere(bad)[0].tolist()}"


def within(name, a, hi, mask=None):
    """a >= 0 and a[..., c] <= hi[c] (times 1 + RTOL) on mask."""
    a = np.asarray(a, np.float64)
    finite(name, a)
    if mask is not None:
        a = a[mask]
    if a.size == 0:
        return
    assert a.min() >= 0.0, f"{name}: negative value {a.min()}"
    hi = np.broadcast_to(np.asarray(hi, np.float64), (3,))
    top = a.reshape(-1, 3).max(axis=0)
    assert np.all(top <= hi * (1 + RTOL) + 1e-30), f"{name}: max per channel {top} above the bound {hi}"


def env_of(frame, cfg):
    env = np.minimum(np.asarray(frame.environment, np.float64) * cfg.environment_intensity, cfg.radiance_clamp)
    return env.astype(np.float32).astype(np.float64)


def channel_max(img, mask=None):
    a = np.asarray(img, np.float64)
    if mask is not None:
        a = a[mask]
    a = a.reshape(-1, 3)
    return a.max(axis=0) if a.size else np.zeros(3)


def check_frame_sanitised(f: Frame):
    """What Frame.from_arrays promises (core/io/frame.py docstring)."""
    for name in ("depth", "normal", "roughness", "radiance", "motion", "glossy_color", "glossy_direct",
                 "glossy_indirect", "environment"):
        a = getattr(f, name)
        if a is not None:
            finite(f"frame.{name}", a)
            assert a.dtype == np.float32, f"frame.{name} is {a.dtype}"
    assert np.all(f.depth > 0) and np.array_equal(f.sky, f.depth >= 1e9)
    assert np.all(f.depth[f.sky] == np.float32(SKY_DEPTH))
    n = np.linalg.norm(f.normal.astype(np.float64), axis=-1)
    assert np.all((n == 0) | (np.abs(n - 1) < 1e-5)), "normals are unit or zero"
    assert np.all((f.roughness >= 0) & (f.roughness <= 1))
    for name in ("radiance", "glossy_color", "glossy_direct", "glossy_indirect"):
        a = getattr(f, name)
        if a is not None:
            assert a.min() >= 0
    assert np.all(f.environment >= 0)


def check_classification(f: Frame, cfg: SSSRConfig, cls, variance=None):
    h, w = f.depth.shape
    thr = np.float32(cfg.roughness_threshold)
    glossy = f.reflective & (f.roughness < thr)
    assert np.array_equal(cls.glossy, glossy), "glossy = reflective & roughness < threshold (strict)"
    alpha = f.roughness * f.roughness
    finite("alpha", cls.alpha)
    assert np.array_equal(cls.alpha, alpha)
    assert np.array_equal(cls.mirror, glossy & (alpha < np.float32(MIRROR_ALPHA)))
    assert np.array_equal(cls.needs_denoiser, glossy & ~cls.mirror)
    assert not np.any(cls.needs_ray & ~glossy) and not np.any(cls.mirror & ~cls.needs_ray)
    rl = cls.ray_list
    assert rl.ndim == 2 and rl.shape[1] == 2 and rl.shape[0] == int(cls.needs_ray.sum()) == cls.ray_count
    if rl.shape[0]:
        assert rl[:, 0].min() >= 0 and rl[:, 0].max() < h and rl[:, 1].min() >= 0 and rl[:, 1].max() < w
        assert len({(int(a), int(b)) for a, b in rl}) == rl.shape[0], "ray list has duplicates"
        assert np.all(cls.needs_ray[rl[:, 0], rl[:, 1]])
        tile = (rl[:, 0] // 8) * ((w + 7) // 8) + rl[:, 1] // 8
        assert np.all(np.diff(tile) >= 0), "ray list is tile by tile"
    # every denoised pixel is traced or receives exactly one copy, from a traced pixel, inside the image
    received = np.zeros((h, w), np.int64)
    ys, xs = np.nonzero(cls.copy_h | cls.copy_v | cls.copy_d)
    assert np.all(cls.needs_ray[ys, xs]), "only traced pixels copy"
    for flag, dy, dx in ((cls.copy_h, 0, 1), (cls.copy_v, 1, 0), (cls.copy_d, 1, 1)):
        ys, xs = np.nonzero(flag)
        ty, tx = ys ^ dy, xs ^ dx
        assert np.all((ty < h) & (tx < w)), "a copy points outside the image"
        np.add.at(received, (ty, tx), 1)
    assert np.all(received[cls.needs_ray] == 0), "a traced pixel is overwritten by a copy"
    need = cls.needs_denoiser & ~cls.needs_ray
    assert np.all(received[need] == 1), "a denoised pixel has neither a ray nor exactly one copy"
    assert np.all(received[~need] == 0)
    th, tw = (h + 7) // 8, (w + 7) // 8
    gt = np.zeros((th * 8, tw * 8), bool)
    gt[:h, :w] = glossy
    assert np.array_equal(cls.tile_needs_denoiser, gt.reshape(th, 8, tw, 8).any(axis=(1, 3)))
    assert 0 <= cls.variance_rays <= cls.ray_count
    spec = classify_tiles_numpy(f, cfg, variance)
    for k in ("glossy", "mirror", "needs_ray", "needs_denoiser", "copy_h", "copy_v", "copy_d", "ray_list",
              "tile_needs_denoiser"):
        assert np.array_equal(getattr(spec, k), getattr(cls, k)), f"classify kernel != NumPy spec in {k}"
    assert spec.variance_rays == cls.variance_rays


def check_pyramid(f: Frame, pyr):
    assert pyr.widths[-1] == 1 and pyr.heights[-1] == 1
    for m in range(pyr.levels):
        finite(f"pyramid mip {m}", pyr.mip(m))
    mip0 = pyr.mip(0)
    assert np.array_equal(mip0, march_depth(f.depth, pyr.orthographic))
    assert np.all(mip0[f.sky] == np.float32(pyr.sky_zm)) and np.all(mip0[~f.sky] > pyr.sky_test_zm)


def check_trace(f: Frame, cfg, cls, tr, env):
    h, w = f.depth.shape
    bound = np.maximum(channel_max(f.radiance), env)
    within("intersect radiance", tr.radiance, bound)
    assert np.all(tr.radiance[~cls.glossy] == 0), "untraced pixels hold 0"
    finite("ray_length", tr.ray_length)
    assert np.all(tr.ray_length >= 0)
    finite("confidence", tr.confidence)
    assert np.all((tr.confidence >= 0) & (tr.confidence <= 1))
    hp = tr.hit_pixel
    ok = np.isfinite(hp).all(-1)
    assert np.array_equal(ok, np.isfinite(hp).any(-1)), "hit pixel is both NaN or neither"
    assert np.array_equal(ok, tr.confidence > 0)
    assert np.all((hp[ok, 0] >= 0) & (hp[ok, 0] < w) & (hp[ok, 1] >= 0) & (hp[ok, 1] < h))
    assert tr.iterations.shape == (cls.ray_count,)
    # a ray resumed after the silhouette walk adds its resumed marches' steps
    # (core/passes/intersect.py _pass_behind): up to 1 + SILHOUETTE_ROUNDS marches of the cap
    marches = 1 + (SILHOUETTE_ROUNDS if cfg.silhouette_steps > 0 or cfg.silhouette_glossy_steps > 0 else 0)
    assert np.all((tr.iterations >= 0) & (tr.iterations <= marches * cfg.max_traversal_iterations))
    finite("ray_hit", tr.ray_hit)  # raw traversal end: a NaN here would mean NaN arithmetic
    for k, v in tr.stats.items():
        if isinstance(v, float):
            assert math.isfinite(v), f"trace stat {k} = {v}"
    return bound


def check_report(report, res_layers=None):
    text = json.dumps(report, allow_nan=False, default=json_default)  # raises on NaN/Inf
    back = json.loads(text)
    assert set(back["stages"]) == set(STAGES)
    for s in back["stages"].values():
        assert isinstance(s["ran"], bool) and isinstance(s["reason"], str) and s["reason"]
        assert s["ms"] >= 0
    return back


def check_exr(layers, header=None):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "out.sssr.exr"
        exr.write_layers(p, layers, header)
        ch, _ = exr.read_channels(p)
        for name, a in ch.items():
            finite(f"written {name}", a)
        # the same layers stored as half float must not overflow to Inf either
        exr.write_layers(p, layers, header, half=tuple(layers))
        ch, _ = exr.read_channels(p)
        for name, a in ch.items():
            finite(f"written half {name}", a)
        assert [x.name for x in Path(d).iterdir()] == ["out.sssr.exr"]
    return ch


def check_frame(f: Frame, cfg: SSSRConfig = SSSRConfig(), state: SequenceState = SequenceState(),
                history_bound=None, write=True):
    """Every stage on its own, then run_frame; returns (FrameResult, per-channel bound of its output)."""
    check_frame_sanitised(f)
    h, w = f.depth.shape
    env = env_of(f, cfg)
    finite("environment", env)
    cut = camera_cut(f, state)
    history = None if cut else state.history
    var_hist = None
    if not cut and state.variance is not None and state.variance.shape == (h, w) and cfg.variance_guided_tracing:
        var_hist = state.variance
    cls = classify_tiles(f, cfg, var_hist)
    check_classification(f, cfg, cls, var_hist)
    pyr = build_depth_pyramid(f)
    check_pyramid(f, pyr)
    hb = np.zeros(3) if history_bound is None else np.asarray(history_bound, np.float64)
    bound = np.maximum(np.maximum(channel_max(f.radiance), env), hb)
    traced = None
    if cls.ray_count:
        tr = intersect(f, pyr, cls, cfg, f.frame_number + cfg.seed)
        check_trace(f, cfg, cls, tr, env)
        # as run_frame calls them (spatial and blur read the sample counts of the history)
        s, rl, _ = resolve_spatial(tr.radiance, tr.ray_length, f, cls, cfg,
                                   history=history if cfg.temporal_enabled else None)
        within("spatial", s, channel_max(tr.radiance))
        assert np.array_equal(s[~cls.needs_denoiser], tr.radiance[~cls.needs_denoiser])
        t, var, hist, tstats = resolve_temporal(s, rl, f, cls, history, cfg)
        tb = channel_max(s)
        if history is not None:
            finite("history radiance", history.radiance)
            tb = np.maximum(tb, channel_max(history.radiance))
        within("temporal", t, tb)
        finite("temporal variance", var)
        assert np.all((var >= 0) & (var <= 1))
        for k in ("radiance", "depth", "variance"):
            finite(f"new history {k}", getattr(hist, k))
        assert np.all(hist.samples() <= cfg.max_history_samples + 1 / 64)
        b, _ = resolve_blur(t, f, cls, cfg, history=hist)
        within("blur", b, channel_max(t))
        assert np.array_equal(b[~cls.needs_denoiser], t[~cls.needs_denoiser])
        traced = b
    # the whole chain
    res = run_frame(f, cfg, state)
    refl = res.layers["Reflection"]
    finite("Reflection", refl)
    g = res.classification.glossy
    within("Reflection (glossy)", refl, bound, g)
    if traced is not None and cfg.spatial_enabled and cfg.temporal_enabled and cfg.blur_enabled:
        # run_frame ran exactly the stages checked above
        assert np.array_equal(refl[g], traced[g]), "run_frame's Reflection differs from the stages run one by one"
    assert np.array_equal(res.classification.needs_ray, cls.needs_ray)
    rough = f.reflective & ~g
    gi = f.glossy_indirect if f.glossy_indirect is not None else np.zeros((h, w, 3), np.float32)
    within("Reflection (rough)", refl, channel_max(gi, rough) + env, rough)
    assert np.all(refl[~f.reflective] == 0)
    if "Composite" in res.layers:
        comp = res.layers["Composite"]
        finite("Composite", comp)
        assert comp.min() >= 0
        if res.report["stages"]["light_denoise"]["ran"]:
            # OIDN moves the non-SSSR light between pixels (sky and diffuse ones too): every pixel
            # within the frame's brightest such light plus what SSSR adds there, exactly that added
            # light where nothing else is
            from core.passes.light_denoise import split_sssr_light
            base, sssr = split_sssr_light(f, refl, res.classification, env)
            top = base.max(initial=0.0) + sssr.astype(np.float64)
            assert np.all(comp[..., :3] <= top * (1 + 1e-5) + 1e-30), "Composite above max(base) + SSSR's light"
            assert np.all(comp[..., :3] >= sssr * (1 - 1e-6)), "Composite below the light SSSR supplies"
        else:
            top = f.radiance.astype(np.float64) + f.glossy_color.astype(np.float64) * refl.astype(np.float64)
            assert np.all(comp <= top * (1 + 1e-5) + 1e-30), "Composite above Combined + GlossyColor x Reflection"
            # sky and pixels without a usable normal keep Combined; where SSSR adds light it never darkens
            assert np.array_equal(comp[~f.reflective], f.radiance[~f.reflective])
            adds = f.reflective[..., None] & (refl >= gi)
            assert np.all(comp[adds] >= f.radiance[adds] * (1 - 1e-6)), "Composite darker than Combined where light is added"
    for name, a in res.layers.items():
        finite(name, a)
        assert a.shape[:2] == (h, w)
    diagnostics = set(DEBUG_LAYERS)
    if not cfg.debug_layers:
        assert not diagnostics & set(res.layers), f"debug_layers=false, yet {sorted(diagnostics & set(res.layers))}"
    else:
        assert np.all(res.layers["Confidence"] >= 0) and np.all(res.layers["Confidence"] <= 1)
        assert np.all(res.layers["HitDistance"] >= 0)
        assert set(np.unique(res.layers["TileClass"])) <= {0, 1, 2, 3}
        assert set(np.unique(res.layers["RaysPerPixel"])) <= {0, 1}
        if "Variance" in res.layers:
            assert np.all((res.layers["Variance"] >= 0) & (res.layers["Variance"] <= 1))
    rep = check_report(res.report)
    assert rep["rays_traced"] == cls.ray_count and rep["glossy_pixels"] == int(g.sum())
    assert rep["width"] == w and rep["height"] == h
    if res.state.variance is not None:
        finite("state variance", res.state.variance)
    if write:
        header = f.camera.to_header()
        check_exr(res.layers, header)
    out_bound = np.maximum(bound, channel_max(res.state.history.radiance) if res.state.history is not None else 0)
    return res, out_bound


def check_sequence(frames, cfg: SSSRConfig = SSSRConfig(), write=False):
    """Run frames in order through check_frame, carrying the state; returns the results."""
    state, hb, out = SequenceState(), None, []
    for f in frames:
        res, hb = check_frame(f, cfg, state, hb, write=write)
        state = res.state
        out.append(res)
    return out


# ---- frame builders ------------------------------------------------------------------------------
def camera(w, h, eye=(0.0, -5.0, 0.0), target=(0.0, 0.0, 0.0), **kw) -> Camera:
    return look_at_camera(eye, target, width=w, height=h, **kw)


def ortho_camera(w, h, scale=4.0, clip_start=0.1, clip_end=100.0) -> Camera:
    """An orthographic camera at (0, -5, 0) looking along +Y (Blender's ortho projection)."""
    persp = camera(w, h)
    n, f_ = clip_start, clip_end
    sx, sy = 2.0 / scale, 2.0 / scale * w / h
    proj = np.array([[sx, 0, 0, 0], [0, sy, 0, 0], [0, 0, -2 / (f_ - n), -(f_ + n) / (f_ - n)], [0, 0, 0, 1]])
    return Camera(persp.world_to_camera, proj @ persp.world_to_camera, w, h, n, f_)


def facing_normal(cam: Camera, h, w):
    """World normals facing the camera along its axis (view-space +Z)."""
    n = cam.direction_to_world(np.array([0.0, 0.0, 1.0]))
    return np.broadcast_to(n, (h, w, 3)).copy()


def make_frame(h, w, *, cam=None, depth=5.0, normal=None, roughness=0.2, radiance=0.5, env=(0.3, 0.4, 0.6),
               motion=None, glossy_color=0.5, glossy_indirect=0.1, glossy_direct=0.0, frame_number=1,
               radiance_clamp=65504.0, dtype=np.float64) -> Frame:
    cam = cam or camera(w, h)

    def full(v, c):
        a = np.asarray(v, dtype)
        shape = (h, w) if c is None else (h, w, c)
        return np.broadcast_to(a if a.ndim != 1 or c is None else a, shape).astype(dtype)

    return Frame.from_arrays(
        depth=full(depth, None), normal=full(facing_normal(cam, h, w) if normal is None else normal, 3),
        roughness=full(roughness, None), radiance=full(radiance, 3), camera=cam,
        glossy_color=None if glossy_color is None else full(glossy_color, 3),
        glossy_indirect=None if glossy_indirect is None else full(glossy_indirect, 3),
        glossy_direct=None if glossy_direct is None else full(glossy_direct, 3),
        motion=None if motion is None else full(motion, 2), environment=np.asarray(env, np.float64),
        frame_number=frame_number, radiance_clamp=radiance_clamp)


def floor_arrays(w, h, eye=(0.0, -6.0, 2.0), seed=0):
    """Raw (unsanitised) arrays of a checkered floor z = 0 under sky, seen from eye, as a dict."""
    cam = look_at_camera(eye, (0, 0, 0), width=w, height=h, fov_x_deg=60)
    px, py = cam.pixel_centres()
    dirs = cam.view_to_world(cam.unproject(px, py, np.ones_like(px))) - cam.position
    down = dirs[..., 2] < -1e-9
    t = np.where(down, -cam.position[2] / np.where(down, dirs[..., 2], -1.0), np.inf)
    p = cam.position + dirs * np.where(down, t, 1.0)[..., None]
    depth = np.where(down, -cam.world_to_view(p)[..., 2], 1e10)
    normal = np.where(down[..., None], np.array([0.0, 0.0, 1.0]), 0.0)
    checker = ((np.floor(p[..., 0]) + np.floor(p[..., 1])) % 2)[..., None]
    rng = np.random.default_rng(seed)
    radiance = np.where(down[..., None], 0.2 + 0.6 * checker * np.array([1.0, 0.5, 0.2]), 0.3)
    rough = np.where(down, rng.uniform(0.0, 0.6, (h, w)), 1.0)
    return dict(depth=depth, normal=normal, roughness=rough, radiance=radiance, camera=cam,
                glossy_color=np.full((h, w, 3), 0.5), glossy_indirect=np.full((h, w, 3), 0.1),
                glossy_direct=np.zeros((h, w, 3)), environment=np.array([0.3, 0.4, 0.6]), frame_number=1)
