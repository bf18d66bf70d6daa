"""Intersect: Hi-Z against a linear march, mirror floor vs analytic reflection, robustness."""
import dataclasses

import numpy as np
import pytest

import tools.analytic as A
from core.io.camera import look_at_camera
from core.passes.classify import classify_tiles
from core.config import SKY_DEPTH, SSSRConfig
from core.passes.depth_pyramid import build_depth_pyramid
from core.io.frame import Frame
from core.passes.intersect import intersect


def trace(frame, cfg, frame_index=0, debug=False):
    pyr = build_depth_pyramid(frame)
    cls = classify_tiles(frame, cfg)
    return pyr, cls, intersect(frame, pyr, cls, cfg, frame_index, debug=debug)


def linear_march(zm0, sky_test, o, d):
    """Slow reference: walk each screen-space ray pixel by pixel (exact DDA from the edge of its own
    pixel). Each depth texel is a slab of constant zm reaching to infinity behind it, so the ray hits
    the first pixel where its zm between entering and leaving the pixel drops to the texel's
    (zm_ray <= zm_surf). Returns (N, 2) int hit pixel (col, row), or -1 for a miss (left the screen,
    or the texel hit is sky)."""
    h, w = zm0.shape
    n = o.shape[0]
    out = np.full((n, 2), -1, np.int64)
    ok = np.maximum(np.abs(d[:, 0]), np.abs(d[:, 1])) > 1e-9
    sx = np.where(d[:, 0] >= 0, 1, 0)
    sy = np.where(d[:, 1] >= 0, 1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_x = np.where(d[:, 0] != 0, 1.0 / d[:, 0], np.inf)
        inv_y = np.where(d[:, 1] != 0, 1.0 / d[:, 1], np.inf)

    def exit_t(cx, cy, idx):
        tx = np.where(np.isfinite(inv_x[idx]), (cx + sx[idx] - o[idx, 0]) * inv_x[idx], np.inf)
        ty = np.where(np.isfinite(inv_y[idx]), (cy + sy[idx] - o[idx, 1]) * inv_y[idx], np.inf)
        return np.minimum(tx, ty)

    idx0 = np.arange(n)
    t = exit_t(np.floor(o[:, 0]), np.floor(o[:, 1]), idx0)  # leave the origin pixel
    active = ok.copy()
    for _ in range(2 * (w + h) + 4):
        if not active.any():
            break
        idx = np.nonzero(active)[0]
        te = t[idx]
        # the pixel entered at te: nudge by a tiny fraction of a pixel along the ray
        span = np.maximum(np.abs(d[idx, 0]), np.abs(d[idx, 1]))
        p = o[idx] + (te + 1e-6 / span)[:, None] * d[idx]
        on = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        active[idx[~on]] = False
        idx, p, te = idx[on], p[on], te[on]
        cx, cy = np.floor(p[:, 0]), np.floor(p[:, 1])
        tl = exit_t(cx, cy, idx)
        z_in = o[idx, 2] + te * d[idx, 2]
        z_out = o[idx, 2] + tl * d[idx, 2]
        s = zm0[cy.astype(np.int64), cx.astype(np.int64)]
        hit = s >= np.minimum(z_in, z_out)
        good = hit & (s > sky_test)
        out[idx[good], 0] = cx[good]
        out[idx[good], 1] = cy[good]
        active[idx[hit]] = False
        t[idx] = tl
    return out


def hiz_outcome(res, zm0, sky_test, max_iter):
    h, w = zm0.shape
    p = res.ray_hit.astype(np.float64)
    on = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h) & (res.iterations > 0)
    out = np.full((p.shape[0], 2), -1, np.int64)
    cx = np.clip(p[:, 0], 0, w - 1).astype(np.int64)
    cy = np.clip(p[:, 1], 0, h - 1).astype(np.int64)
    hit = on & (zm0[cy, cx] > sky_test)
    out[hit, 0], out[hit, 1] = cx[hit], cy[hit]
    return out


@pytest.mark.parametrize("width,height,spq", [(240, 135, 4), (161, 97, 2)])
def test_hiz_agrees_with_linear_march(width, height, spq):
    frame = A.render(A.demo_scene(), A.demo_camera(width, height))
    # the Hi-Z march alone (silhouette_steps, silhouette_glossy_steps walk on behind occluders: tested below)
    cfg = SSSRConfig(samples_per_quad=spq, roughness_threshold=0.7, silhouette_steps=0, silhouette_glossy_steps=0)
    pyr, cls, res = trace(frame, cfg, frame_index=3, debug=True)
    assert cls.ray_count > 5000
    zm0 = pyr.mip(0)
    ref = linear_march(zm0, pyr.sky_test_zm, res.stats["ray_origin"], res.stats["ray_dir"])
    got = hiz_outcome(res, zm0, pyr.sky_test_zm, cfg.max_traversal_iterations)
    both_miss = (ref[:, 0] < 0) & (got[:, 0] < 0)
    both_hit = (ref[:, 0] >= 0) & (got[:, 0] >= 0)
    close = both_hit & (np.abs(ref - got).max(axis=1) <= 1)
    agree = (both_miss | close).mean()
    assert agree >= 0.99, agree
    # the scene must exercise both outcomes
    assert both_hit.mean() > 0.2 and both_miss.mean() > 0.05


def _neighbourhood_range(img, hp):
    h, w = img.shape[:2]
    ix = np.clip(np.floor(np.nan_to_num(hp[..., 0])).astype(int), 0, w - 1)
    iy = np.clip(np.floor(np.nan_to_num(hp[..., 1])).astype(int), 0, h - 1)
    lo = np.full(img.shape, np.inf)
    hi = np.full(img.shape, -np.inf)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            v = img[np.clip(iy + dy, 0, h - 1), np.clip(ix + dx, 0, w - 1)]
            lo, hi = np.minimum(lo, v), np.maximum(hi, v)
    return lo, hi


def test_mirror_floor_matches_analytic_reflection():
    w, h = 320, 180
    scene, cam = A.mirror_wall_scene(), A.mirror_wall_camera(w, h)
    frame = A.render(scene, cam)
    gt = A.mirror_ground_truth(scene, cam)
    cfg = SSSRConfig()
    _, cls, res = trace(frame, cfg)
    floor = frame.roughness == 0
    assert np.array_equal(cls.needs_ray, floor & frame.reflective)
    hp = gt["hit_pixel"]
    cx, cy = cam.pixel_centres()
    fx = 0.05 * h / w
    inner = ((hp[..., 0] / w > fx + 0.01) & (hp[..., 0] / w < 1 - fx - 0.01)
             & (hp[..., 1] / h > 0.06) & (hp[..., 1] / h < 0.94))  # vignette == 1
    far = np.maximum(np.abs(hp[..., 0] - cx), np.abs(hp[..., 1] - cy)) >= 3  # not the 2-px self-hit guard
    seen = floor & gt["on_screen"] & inner & far
    assert seen.sum() > 15000
    # the hit colour (the result with FFX's confidence blend to the environment undone) lies within
    # the 3x3 texels around the true reflected point: the hit is within one pixel
    conf = res.confidence[..., None]
    env = frame.environment
    hit_col = np.where(conf > 0, (res.radiance - env * (1 - conf)) / np.maximum(conf, 1e-6), np.nan)
    lo, hi = _neighbourhood_range(frame.radiance, hp)
    ok = np.all((hit_col >= lo - 1e-3) & (hit_col <= hi + 1e-3), axis=-1)
    assert ok[seen].mean() >= 0.995, ok[seen].mean()
    # inside a checker cell the hit colour is the analytic one
    flat = np.all(hi - lo < 1e-6, axis=-1) & seen
    err = np.abs(hit_col - gt["radiance"]).max(-1)
    assert flat.sum() > 10000 and np.mean(err[flat] < 1e-3) >= 0.995
    # the thickness confidence stays high on these hits, so the blended result is close too
    assert np.mean(res.confidence[seen] > 0.8) >= 0.99
    final_err = np.abs(res.radiance - gt["radiance"]).max(-1)
    assert np.mean(final_err[flat] < 0.05) >= 0.99
    assert np.median(res.confidence[seen]) > 0.99
    # reflected wall above the frame: environment
    off = floor & gt["hit"] & ~gt["on_screen"] & (hp[..., 1] < -3)
    assert off.sum() > 300
    np.testing.assert_allclose(res.radiance[off], np.broadcast_to(frame.environment, res.radiance[off].shape), atol=1e-6)
    assert np.all(res.confidence[off] == 0)
    # ray length: the distance to the reflected wall point where confident
    conf = seen & (res.confidence > 0.99) & flat
    rel = np.abs(res.ray_length[conf] - gt["distance"][conf]) / gt["distance"][conf]
    assert np.percentile(rel, 95) < 0.05


def test_environment_intensity_and_copies():
    frame = A.render(A.demo_scene(), A.demo_camera(96, 54))
    cfg = SSSRConfig(environment_intensity=2.5, samples_per_quad=1)
    pyr, cls, res = trace(frame, cfg)
    env = frame.environment * 2.5
    miss = cls.needs_ray & (res.confidence == 0)
    assert miss.sum() > 0
    np.testing.assert_allclose(res.radiance[miss], np.broadcast_to(env, res.radiance[miss].shape), rtol=1e-6)
    for flag, dy, dx in ((cls.copy_h, 0, 1), (cls.copy_v, 1, 0), (cls.copy_d, 1, 1)):
        ys, xs = np.nonzero(flag)
        for arr in (res.radiance, res.ray_length, res.confidence):
            assert np.array_equal(arr[ys, xs], arr[ys ^ dy, xs ^ dx])
    untouched = ~cls.needs_ray & ~(cls.needs_denoiser)
    assert np.all(res.radiance[untouched] == 0) and np.all(res.ray_length[untouched] == 0)
    assert np.all(np.isnan(res.hit_pixel[untouched]))


def test_deterministic_per_frame_index():
    frame = A.render(A.demo_scene(), A.demo_camera(96, 54))
    cfg = SSSRConfig(samples_per_quad=4)
    _, _, a = trace(frame, cfg, 5)
    _, _, b = trace(frame, cfg, 5)
    _, _, c = trace(frame, cfg, 6)
    assert np.array_equal(a.radiance, b.radiance) and np.array_equal(a.ray_length, b.ray_length)
    assert not np.array_equal(a.ray_length, c.ray_length)
    _, _, d = trace(frame, cfg.with_overrides(seed=1), 5)
    assert not np.array_equal(a.ray_length, d.ray_length)


@pytest.mark.parametrize("seed", range(4))
def test_outputs_finite_for_hostile_frames(seed):
    rng = np.random.default_rng(seed)
    for h, w in ((1, 1), (1, 6), (5, 1), (23, 31)):
        cam = look_at_camera((0, -3, 1), (0, 0, 1), width=w, height=h, fov_x_deg=float(rng.uniform(10, 170)))
        depth = rng.choice([1e-7, 0.05, 0.1, 1.0, 50.0, 1e8, SKY_DEPTH, np.nan, np.inf, -1.0], size=(h, w))
        normal = rng.normal(size=(h, w, 3))
        normal[rng.random((h, w)) < 0.1] = 0.0
        normal[rng.random((h, w)) < 0.1] = (0.0, 1.0, 0.0)   # facing away from the camera
        normal[rng.random((h, w)) < 0.1] = (0.0, -1.0, 0.0)  # reflects straight back at the camera
        rough = rng.choice([0.0, 0.0, 0.2, 0.44, np.nan], size=(h, w))
        rad = rng.choice([0.0, 1.0, 1e30, np.inf, np.nan], size=(h, w, 3))
        f = Frame.from_arrays(depth=depth, normal=normal, roughness=rough, radiance=rad, camera=cam,
                              environment=np.array([0.3, 0.2, 0.1]))
        for spq in (1, 4):
            for md in (0, 3):
                cfg = SSSRConfig(samples_per_quad=spq, most_detailed_mip=md, depth_thickness=float(rng.choice([0.0, 0.05])))
                _, cls, res = trace(f, cfg)
                assert np.all(np.isfinite(res.radiance)) and np.all(np.isfinite(res.ray_length))
                assert np.all((res.confidence >= 0) & (res.confidence <= 1))
                assert np.all(res.ray_length >= 0)
                assert np.all(res.iterations <= cfg.max_traversal_iterations)


def test_orthographic_camera_mirror_floor():
    """zm = -d path: an orthographic camera sees the wall in the mirror floor exactly as well."""
    from core.io.camera import Camera
    w, h = 320, 180
    base = look_at_camera((0, -3, 2.5), (0, 5, 0.0), width=w, height=h)
    vw, vh, n, f = 8.0, 8.0 * h / w, 0.1, 100.0
    proj = np.array([[2 / vw, 0, 0, 0], [0, 2 / vh, 0, 0], [0, 0, -2 / (f - n), -(f + n) / (f - n)], [0, 0, 0, 1.0]])
    cam = Camera(base.world_to_camera, proj @ base.world_to_camera, w, h, n, f)
    assert cam.is_orthographic
    scene = A.mirror_wall_scene()
    frame = A.render(scene, cam)
    gt = A.mirror_ground_truth(scene, cam)
    pyr, _, res = trace(frame, SSSRConfig())
    assert pyr.orthographic
    hp = gt["hit_pixel"]
    cx, cy = cam.pixel_centres()
    fx = 0.05 * h / w
    seen = ((frame.roughness == 0) & gt["on_screen"]
            & (np.maximum(np.abs(hp[..., 0] - cx), np.abs(hp[..., 1] - cy)) >= 3)
            & (hp[..., 0] / w > fx + 0.01) & (hp[..., 0] / w < 1 - fx - 0.01)
            & (hp[..., 1] / h > 0.06) & (hp[..., 1] / h < 0.94))
    assert seen.sum() > 15000
    conf = res.confidence[..., None]
    hit_col = np.where(conf > 0, (res.radiance - frame.environment * (1 - conf)) / np.maximum(conf, 1e-6), np.nan)
    lo, hi = _neighbourhood_range(frame.radiance, hp)
    ok = np.all((hit_col >= lo - 1e-3) & (hit_col <= hi + 1e-3), axis=-1)
    assert ok[seen].mean() >= 0.995
    assert np.mean(res.confidence[seen] > 0.8) >= 0.99


def test_environment_times_intensity_is_clamped():
    frame = A.render(A.demo_scene(), A.demo_camera(48, 27))
    frame.environment = np.array([3e38, 1.0, 0.0], np.float32)
    cfg = SSSRConfig(environment_intensity=1000.0, radiance_clamp=3e38)
    _, cls, res = trace(frame, cfg)
    assert np.all(np.isfinite(res.radiance)) and res.radiance.max() <= np.float32(3e38)
    miss = cls.needs_ray & (res.confidence == 0)
    assert miss.any() and np.allclose(res.radiance[miss][:, 0], 3e38, rtol=1e-6)


def test_balanced_order_is_a_permutation_of_whole_chunks():
    from core.kernels.schedule import balanced_order
    for n, t in ((0, 2), (10, 2), (1000, 2), (1000, 3), (129, 4)):
        o = balanced_order(n, t, chunk=8)
        assert sorted(o.tolist()) == list(range(n))
        # chunks stay whole and in tile order: runs of consecutive indices start on a chunk boundary
        breaks = np.nonzero(np.diff(o) != 1)[0] + 1
        for run in (np.split(o, breaks) if n else []):
            assert run[0] % 8 == 0 and (len(run) % 8 == 0 or run[-1] == n - 1)


def test_balanced_block_starts_bound_each_threads_chunks():
    """Block b of balanced_block_starts holds exactly the chunks dealt to thread b (b, b + T, ...)."""
    from core.kernels.schedule import balanced_block_starts, balanced_order
    for n in (0, 1, 5, 63, 64, 65, 1000, 12345):
        for t in (1, 2, 3, 4):
            for c in (1, 8, 64):
                o, s = balanced_order(n, t, c), balanced_block_starts(n, t, c)
                assert s[0] == 0 and s[-1] == n and np.all(np.diff(s) >= 0)
                if t > 1 and n > c:
                    assert len(s) == t + 1
                    for b in range(t):
                        assert np.all((o[s[b]:s[b + 1]] // c) % t == b), (n, t, c, b)
                else:
                    assert len(s) == 2


def test_trace_is_identical_whatever_the_thread_count():
    import numba
    from core.passes.intersect import intersect
    f = A.demo_frame(160, 90)
    cfg = SSSRConfig()
    cls = classify_tiles(f, cfg)
    pyr = build_depth_pyramid(f)
    was = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a = intersect(f, pyr, cls, cfg, 3)
        numba.set_num_threads(was)
        b = intersect(f, pyr, cls, cfg, 3)
    finally:
        numba.set_num_threads(was)
    np.testing.assert_array_equal(a.radiance, b.radiance)
    np.testing.assert_array_equal(a.iterations, b.iterations)
    np.testing.assert_array_equal(a.ray_hit, b.ray_hit)


def _scalar_reference_trace(pyr, cls, cfg, res):
    """The one-ray march (tests/reference/hiz.py) on every ray of a debug trace."""
    from core.config import MIRROR_ALPHA
    from core.passes.depth_pyramid import MAX_TRAVERSAL_MIP
    from tests.reference.hiz import hiz_traverse
    max_mip = min(MAX_TRAVERSAL_MIP, pyr.levels - 1)
    o, d = res.stats["ray_origin"], res.stats["ray_dir"]
    h, w = cls.alpha.shape
    out = []
    for k, (row, col) in enumerate(cls.ray_list):
        md = 0 if cls.alpha[row, col] < MIRROR_ALPHA else min(cfg.most_detailed_mip, max_mip)
        if abs(d[k, 0]) < 1e-9 and abs(d[k, 1]) < 1e-9:
            out.append((o[k, 0], o[k, 1], o[k, 2], 0))
            continue
        x, y, z, it, _ = hiz_traverse(pyr.data, pyr.offsets, pyr.row_stride, o[k, 0], o[k, 1], o[k, 2],
                                      d[k, 0], d[k, 1], d[k, 2], md, max_mip,
                                      cfg.max_traversal_iterations, float(w), float(h))
        out.append((x, y, z, it))
    return np.array(out)


@pytest.mark.parametrize("width, height, spq, iters, ortho", [(161, 97, 4, 128, False), (96, 54, 1, 7, False),
                                                               (5, 3, 4, 128, False), (90, 60, 2, 128, True)])
def test_lane_traversal_is_identical_to_the_scalar_loop(width, height, spq, iters, ortho):
    """The vectorised lanes (core/passes/intersect.py _traverse_kernel) against the one-ray march, ray by ray:
    same end point and iteration count, bit for bit (odd sizes, a low iteration cap, orthographic)."""
    if ortho:
        from core.io.camera import Camera
        base = look_at_camera((0, -3, 2.5), (0, 5, 0.0), width=width, height=height)
        vw, vh, n, fa = 8.0, 8.0 * height / width, 0.1, 100.0
        proj = np.array([[2 / vw, 0, 0, 0], [0, 2 / vh, 0, 0], [0, 0, -2 / (fa - n), -(fa + n) / (fa - n)],
                         [0, 0, 0, 1.0]])
        cam = Camera(base.world_to_camera, proj @ base.world_to_camera, width, height, n, fa)
        f = A.render(A.demo_scene(), cam)
    else:
        f = A.demo_frame(width, height)
    cfg = SSSRConfig().with_overrides(samples_per_quad=spq, max_traversal_iterations=iters, silhouette_steps=0,
                                      silhouette_glossy_steps=0)
    pyr, cls, res = trace(f, cfg, 2, debug=True)
    assert cls.ray_count > 0
    ref = _scalar_reference_trace(pyr, cls, cfg, res)
    np.testing.assert_array_equal(res.iterations, ref[:, 3].astype(np.int32))
    np.testing.assert_array_equal(res.ray_hit, ref[:, :3].astype(np.float32))
    if iters == 7:
        assert np.any(res.iterations == 7)  # the cap is exercised


# ---- hit refinement, validation and silhouettes (measured against tools/limit_tracer.py) ----------
def _mirror_wall(w=320, h=180, scene=None):
    scene = scene or A.mirror_wall_scene()
    cam = A.mirror_wall_camera(w, h)
    return A.render(scene, cam), A.mirror_ground_truth(scene, cam), cam


def _bilinear(img, px, py):
    h, w = img.shape[:2]
    gx, gy = px - 0.5, py - 0.5
    x0, y0 = np.floor(gx).astype(int), np.floor(gy).astype(int)
    fx, fy = (gx - x0)[..., None], (gy - y0)[..., None]
    at = lambda x, y: img[np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)]
    return ((1 - fx) * (1 - fy) * at(x0, y0) + fx * (1 - fy) * at(x0 + 1, y0)
            + (1 - fx) * fy * at(x0, y0 + 1) + fx * fy * at(x0 + 1, y0 + 1))


def test_hits_at_the_screen_edge_keep_full_confidence():
    """The march stops at the border (it never clamps onto it), so a hit near the edge is as valid as
    any: no fade by default; screen_edge_fade = 0.05 gives FFX's."""
    frame, gt, cam = _mirror_wall()
    hp = gt["hit_pixel"]
    band = (frame.roughness == 0) & gt["on_screen"] & (hp[..., 1] > 1.0) & (hp[..., 1] < 0.04 * cam.height)
    assert band.sum() > 500
    _, _, res = trace(frame, SSSRConfig())
    assert np.mean(res.confidence[band] > 0.95) > 0.99
    _, _, faded = trace(frame, SSSRConfig(screen_edge_fade=0.05))
    assert np.mean(faded.confidence[band] < 0.9) > 0.9


def test_hits_at_the_base_of_a_wall_are_not_self_hits():
    """Floor pixels just below the wall reflect its base within FFX's 2-pixel self-hit guard: the
    guard now rejects only hits on the origin's own plane (at 480x270 the first floor row reflects
    the wall 0.64 px above its centre)."""
    frame, gt, cam = _mirror_wall(480, 270)
    hp = gt["hit_pixel"]
    cx, cy = cam.pixel_centres()
    near = ((frame.roughness == 0) & gt["on_screen"] & (np.abs(hp[..., 0] - cx) < 2) & (np.abs(hp[..., 1] - cy) < 2)
            & (np.abs(hp[..., 1] - cy) > 0.6))
    assert near.sum() >= 400
    _, _, res = trace(frame, SSSRConfig())
    assert np.mean(res.confidence[near] > 0.9) > 0.95
    err = np.abs(res.radiance - gt["radiance"]).max(-1)[near]
    assert np.median(err) < 0.05


def test_subpixel_hit_and_bilinear_radiance():
    """The hit is refined inside its texel (exact on planes) and its radiance is the bilinear
    interpolation of the lit frame there; hit_refinement=False gives the march's end and the texel."""
    frame, gt, cam = _mirror_wall()
    hp = gt["hit_pixel"]
    fx = 0.05 * cam.height / cam.width
    seen = ((frame.roughness == 0) & gt["on_screen"] & (hp[..., 0] > 2) & (hp[..., 0] < cam.width - 2)
            & (hp[..., 1] > 2) & (hp[..., 1] < cam.height - 2))
    _, _, res = trace(frame, SSSRConfig())
    seen &= res.confidence > 0.99
    assert seen.sum() > 10000 and fx > 0
    err = np.abs(res.hit_pixel - hp).max(-1)[seen]
    assert np.percentile(err, 99) < 0.005, np.percentile(err, 99)
    # on the wall (one plane) the depth-aware weights are all bilinear ones
    wall = seen & (hp[..., 1] < 0.55 * cam.height)
    want = _bilinear(frame.radiance, np.nan_to_num(hp[..., 0]), np.nan_to_num(hp[..., 1]))

    def hit_colour(r):  # FFX's blend to the environment undone
        conf = r.confidence[..., None]
        return (r.radiance - frame.environment * (1 - conf)) / np.maximum(conf, 1e-6)
    assert np.mean(np.abs(hit_colour(res) - want).max(-1)[wall] < 1e-3) > 0.99
    _, _, plain = trace(frame, SSSRConfig(hit_refinement=False))
    assert np.percentile(np.abs(plain.hit_pixel - hp).max(-1)[seen], 99) > 0.01
    assert np.mean(np.abs(hit_colour(plain) - want).max(-1)[wall] < 1e-3) < 0.9


def test_bilinear_radiance_takes_no_weight_across_a_depth_edge():
    """A white panel before the wall: reflections of the wall right beside the panel's silhouette
    keep the wall's colour (plain bilinear weights would blend the panel in)."""
    base = A.mirror_wall_scene()
    wall = base.objects[1]
    wall = dataclasses.replace(wall, material=dataclasses.replace(wall.material, checker=None, albedo=(0.1, 0.2, 0.9)))
    panel = A.Object(A.Plane(0.5, 3.0), A.Material((1.0, 1.0, 1.0), roughness=1.0),
                     A.frame_transform((0.0, 3.0, 3.0), (0, -1, 0), (1, 0, 0)), "panel")
    scene = dataclasses.replace(base, objects=[base.objects[0], wall, panel])
    frame, gt, cam = _mirror_wall(scene=scene)
    _, _, res = trace(frame, SSSRConfig())
    wall_colour = gt["radiance"][(frame.roughness == 0) & gt["on_screen"]]
    wall_colour = wall_colour[np.argmin(wall_colour.sum(-1))]
    hp = res.hit_pixel
    ok = (frame.roughness == 0) & (res.confidence > 0.99) & np.all(np.isfinite(hp), -1)
    hx = np.clip(np.nan_to_num(hp[..., 0]), 0, cam.width - 1).astype(int)
    hy = np.clip(np.nan_to_num(hp[..., 1]), 0, cam.height - 1).astype(int)
    on_wall = ok & np.all(np.abs(frame.radiance[hy, hx] - wall_colour) < 1e-4, -1)
    ppx, ppy, _ = cam.world_to_pixel(np.array([[0.0, 3.0, 0.3]]))
    assert 0 <= ppx[0] < cam.width and 0 <= ppy[0] < cam.height
    panel_colour = frame.radiance[int(ppy[0]), int(ppx[0])]
    assert np.abs(panel_colour - wall_colour).max() > 0.1
    beside = np.zeros_like(ok)
    for d in (-1, 1):
        beside |= np.all(np.abs(frame.radiance[hy, np.clip(hx + d, 0, cam.width - 1)] - panel_colour) < 1e-4, -1)
    edge = on_wall & beside
    assert edge.sum() >= 30
    conf = res.confidence[..., None]
    hit_col = (res.radiance - frame.environment * (1 - conf)) / np.maximum(conf, 1e-6)
    assert np.abs(hit_col[edge] - wall_colour).max() < 1e-4


def test_rays_passing_behind_a_silhouette_go_on_to_the_wall():
    """A floating panel between mirror floor and wall: mirror rays pass under it in 3D while their
    screen path crosses its texels far behind them; the march walks on behind it and finds the wall
    (silhouette_steps = 0, FFX: they stop at the panel and miss)."""
    base = A.mirror_wall_scene()
    panel = A.Object(A.Plane(0.6, 0.25), A.Material((1.0, 1.0, 1.0), roughness=1.0),
                     A.frame_transform((0.0, 2.0, 1.0), (0, -1, 0), (1, 0, 0)), "panel")
    scene = dataclasses.replace(base, objects=base.objects + [panel])
    frame, gt, cam = _mirror_wall(scene=scene)
    px, py, _ = cam.world_to_pixel(np.array([[0.0, 2.0, 1.0]]))
    cx, cy = cam.pixel_centres()
    hp = gt["hit_pixel"]
    crosses = ((frame.roughness == 0) & gt["on_screen"] & (np.abs(cx - px[0]) < 10) & (cy > py[0] + 40)
               & (hp[..., 1] < py[0] - 25) & (hp[..., 1] > 0.1 * cam.height))
    assert crosses.sum() > 50
    _, _, res = trace(frame, SSSRConfig(silhouette_steps=64))   # the panel is ~25 texels tall here
    assert np.mean(res.confidence[crosses] > 0.9) > 0.95
    assert np.median(np.abs(res.hit_pixel - hp).max(-1)[crosses]) < 0.1
    _, _, ffx = trace(frame, SSSRConfig(silhouette_steps=0))
    assert np.mean(ffx.confidence[crosses] > 0.9) < 0.5


def test_glossy_rays_passing_behind_a_silhouette_go_on_to_the_wall():
    """The floating panel of the test above over a glossy floor (roughness 0.2): the lobe's rays
    pass under the panel too, and walk on behind it (silhouette_glossy_steps) to the wall as the
    screen-space limit's do (tools/limit_tracer.py: the same passes, exact rays); with the walk off
    (0, FFX) they stop at the panel and fall back to the environment."""
    from tools import limit_tracer
    base = A.mirror_wall_scene()
    floor = base.objects[0]
    floor = dataclasses.replace(floor, material=dataclasses.replace(floor.material, roughness=0.2))
    panel = A.Object(A.Plane(0.6, 0.25), A.Material((1.0, 1.0, 1.0), roughness=1.0),
                     A.frame_transform((0.0, 2.0, 1.0), (0, -1, 0), (1, 0, 0)), "panel")
    scene = dataclasses.replace(base, objects=[floor] + base.objects[1:] + [panel])
    frame, gt, cam = _mirror_wall(scene=scene)
    px, py, _ = cam.world_to_pixel(np.array([[0.0, 2.0, 1.0]]))
    cx, cy = cam.pixel_centres()
    hp = gt["hit_pixel"]     # the mirror direction: the lobe's centre
    crosses = ((frame.roughness == 0.2) & gt["on_screen"] & (np.abs(cx - px[0]) < 6) & (cy > py[0] + 40)
               & (hp[..., 1] < py[0] - 25) & (hp[..., 1] > 0.1 * cam.height))
    assert crosses.sum() > 50
    lim = limit_tracer.trace_frame(frame, crosses, samples=32)["on_screen_fraction"][crosses].mean()
    assert lim > 0.75

    def hit_share(cfg):   # every pixel its own ray (4 per quad), over 4 frames of the noise
        return np.mean([trace(frame, cfg, k)[2].confidence[crosses] for k in range(4)])
    walk = hit_share(SSSRConfig(samples_per_quad=4, silhouette_glossy_steps=64))   # the panel: ~25 texels
    ffx = hit_share(SSSRConfig(samples_per_quad=4, silhouette_glossy_steps=0))
    assert walk > lim - 0.1, (walk, lim)
    assert ffx < lim - 0.3, (ffx, lim)
