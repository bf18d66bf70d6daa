"""Reflection denoiser over sequences of analytic frames, with the real trace (core/passes/intersect.py):
convergence, beats-the-raw-trace per roughness, flicker, ghosting, hit vs surface reprojection and
the temporal-variance feedback into classification.

Reference ("truth") for glossy pixels: the expectation of the trace the denoiser is given, i.e. the
mean of many traces of the same frame (the denoiser cannot remove the tracer's own bias, e.g. a
quad sharing its base pixel's ray at 1 sample per quad). Mirror reflections: the analytic truth.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import tools.analytic as analytic
from core.io.camera import look_at_camera
from core.passes.classify import classify_tiles
from core.config import SSSRConfig
from tools.metrics import flicker
from tests.support.denoise_chain import reference_mean, rmse, run_sequence, trace

W, H = 128, 72
CFG = SSSRConfig().with_overrides(variance_guided_tracing=False)  # strictly 1 sample per quad


def _soft_demo_scene():
    """demo scene with its emitters at 1/5: the RMSE figures are then not one lamp's fireflies."""
    sc = analytic.demo_scene()
    objs = [dataclasses.replace(o, material=dataclasses.replace(o.material, emission=tuple(np.asarray(o.material.emission) * 0.2)))
            if o.name in ("lamp_sphere", "emissive_panel") else o for o in sc.objects]
    return dataclasses.replace(sc, objects=objs)


def _trace_mean(frame, cfg, n, start=5000):
    acc = np.zeros((frame.height, frame.width, 3))
    for k in range(n):
        acc += trace(frame, cfg, start + k)[1].radiance
    return (acc / n).astype(np.float32)


@pytest.fixture(scope="module")
def static_run():
    f = analytic.render(_soft_demo_scene(), analytic.demo_camera(W, H))
    ref = _trace_mean(f, CFG, 96)
    seq = run_sequence([f] * 16, CFG)
    return f, ref, seq


def _synthetic_errors():
    from core.denoiser.blur import resolve_blur
    from core.denoiser.spatial import resolve_spatial
    from core.denoiser.temporal import resolve_temporal
    f = analytic.render(_soft_demo_scene(), analytic.demo_camera(W, H))
    cls = classify_tiles(f, CFG)
    # the synthetic truth is the trace's image with glossy rays stopping at silhouettes (FFX), the
    # image the convergence target was measured on; the glossy silhouette walk (test_intersect)
    # finds more of the wall behind the box and sphere, a busier image for the same noise model
    truth = reference_mean(f, CFG.with_overrides(silhouette_glossy_steps=0), 12)
    rng = np.random.default_rng(3)
    sigma = (0.1 + 1.5 * f.roughness)[..., None]
    hist, errs, raw_errs = None, [], []
    m = cls.needs_denoiser
    for k in range(8):
        noise = rng.normal(0, 1, (H // 2, W // 2, 3)).repeat(2, 0).repeat(2, 1)  # one sample per quad
        noisy = np.where(cls.glossy[..., None], np.maximum(truth * (1 + sigma * noise), 0), 0).astype(np.float32)
        s, rl, _ = resolve_spatial(noisy, np.ones((H, W), np.float32), f, cls, CFG, history=hist)
        t, var, hist, _ = resolve_temporal(s, rl, f, cls, hist, CFG)
        b, _ = resolve_blur(t, f, cls, CFG, history=hist)
        errs.append(rmse(b, truth, m))
        raw_errs.append(rmse(noisy, truth, m))
    print("synthetic RMSE per frame", np.round(errs, 4), "raw", np.round(raw_errs, 4))
    return errs, raw_errs


def test_static_error_falls_with_synthetic_noise():
    """Noise-dominated input (truth + roughness-dependent noise, one value per quad): the error
    falls frame by frame and every frame beats the raw input (the 0.5x convergence target is the
    test below)."""
    errs, raw_errs = _synthetic_errors()
    assert errs[7] <= 0.7 * errs[0] and errs[7] < errs[3] < errs[0]
    assert all(e < r for e, r in zip(errs, raw_errs))


def test_issue4_target_frame8_at_most_half_of_frame1():
    """Convergence target on the static synthetic sequence at 1 sample per quad: frame 8 RMSE <= 0.5 x
    frame 1's. Measured 0.489 (0.1046 -> 0.0511). DN1.0's 3x3 clip box with a max(0.1, 1/n) shrink of
    the spatial and blur weights reaches 0.63 here; the noise-widened clip box and the history-guided
    edge stops that meet the target are described in core/denoiser/temporal.py step 4,
    core/denoiser/spatial.py and core/denoiser/blur.py."""
    errs, _ = _synthetic_errors()
    assert errs[7] <= 0.5 * errs[0]


def test_static_real_trace_converges_and_beats_raw_per_roughness(static_run):
    f, ref, seq = static_run
    m = seq[0].cls.needs_denoiser
    errs = [rmse(s.out, ref, m) for s in seq]
    raw = [rmse(s.raw, ref, m) for s in seq]
    print("real-trace RMSE per frame", np.round(errs, 4), "raw", np.round(raw, 4))
    # the spatial+blur result of frame 1 is already close to the spatial filters' bias, so the real
    # trace's ratio is smaller than the synthetic one's; it must still fall and stay below raw
    assert errs[7] < 0.95 * errs[0] and errs[15] < 0.95 * errs[0]
    bins = np.arange(0.0, CFG.roughness_threshold, 0.05)
    for lo in bins:
        sel = m & (f.roughness >= lo) & (f.roughness < lo + 0.05)
        if sel.sum() < 30:
            continue
        e_out, e_raw = rmse(seq[7].out, ref, sel), rmse(seq[7].raw, ref, sel)
        print(f"roughness [{lo:.2f}, {lo + 0.05:.2f}): denoised {e_out:.4f} raw {e_raw:.4f} ({sel.sum()} px)")
        assert e_out < e_raw or (lo < 0.05 and e_out <= e_raw + 2e-3), lo


def test_static_flicker_over_16_frames(static_run):
    f, ref, seq = static_run
    m = seq[0].cls.needs_denoiser
    fl_out = flicker([s.out for s in seq[1:]], m)
    fl_raw = flicker([s.raw for s in seq[1:]], m)
    print(f"flicker (mean relative frame-to-frame luminance change), 16 static frames: denoised {fl_out:.4f}, raw {fl_raw:.4f}")
    assert fl_out < 0.25 * fl_raw and fl_out < 0.08


def test_moving_object_no_ghosting():
    """The metal sphere slides across the floor: floor pixels it uncovers reject its history and
    are near the truth within a few frames."""
    scene = _soft_demo_scene()
    idx = [o.name for o in scene.objects].index("metal_sphere")
    cam = analytic.demo_camera(W, H)
    frames, infos = [], []
    for k in range(8):
        sc = scene.moved({idx: analytic.translate(0.2 + 0.12 * k, 1.0, 0.7)})
        prev = scene.moved({idx: analytic.translate(0.2 + 0.12 * (k - 1), 1.0, 0.7)})
        f, info = analytic.render(sc, cam, prev_scene=prev, frame_number=k, return_info=True)
        frames.append(f)
        infos.append(info)
    seq = run_sequence(frames, CFG)
    floor = 0
    k = 4
    disocc = (infos[k]["obj"] == floor) & (infos[k - 1]["obj"] == idx) & seq[k].cls.needs_denoiser
    assert disocc.sum() >= 10
    assert np.all(seq[k].variance[disocc] == 1.0)  # history rejected there
    # after three more frames of the final position, those pixels are as good as a fresh static run
    last = frames[-1]
    ref = _trace_mean(last, CFG, 48)
    gone = (infos[7]["obj"] == floor) & seq[7].cls.needs_denoiser
    gone &= np.any([(infos[j]["obj"] == idx) for j in range(4, 7)], axis=0)
    fresh = run_sequence([last] * 4, CFG, seed_offset=4)
    e_moving = rmse(seq[7].out, ref, gone)
    e_fresh = rmse(fresh[3].out, ref, gone)
    e_raw = rmse(seq[7].raw, ref, gone)
    print(f"uncovered by the sphere in the last 3 frames ({gone.sum()} px): moving {e_moving:.4f}, "
          f"fresh static {e_fresh:.4f}, raw {e_raw:.4f}")
    assert gone.sum() >= 10
    assert e_moving <= 1.5 * e_fresh + 1e-3 and e_moving < e_raw


def _glossy_wall_scene(roughness=0.08):
    sc = analytic.mirror_wall_scene()
    floor = dataclasses.replace(sc.objects[0], material=dataclasses.replace(sc.objects[0].material, roughness=roughness))
    return dataclasses.replace(sc, objects=[floor] + sc.objects[1:])


def test_hit_reprojection_keeps_reflections_sharp():
    """Camera slides sideways over a shiny floor reflecting a checkered wall: the reflection moves
    with parallax unlike the floor. Hit reprojection follows it; surface reprojection smears it."""
    scene = _glossy_wall_scene()
    cams = [look_at_camera((0.25 * k, -3.0, 1.5), (0.25 * k, 5.0, 0.6), width=W, height=H, fov_x_deg=60.0)
            for k in range(8)]
    frames = [analytic.render(scene, c, prev_camera=cams[max(k - 1, 0)], frame_number=k) for k, c in enumerate(cams)]
    truth = analytic.mirror_ground_truth(scene, cams[-1])
    res = {}
    for name, hr in (("hit", 0.2), ("surface", 0.0)):
        seq = run_sequence(frames, CFG.with_overrides(hit_reprojection_roughness=hr))
        m = seq[-1].cls.needs_denoiser & truth["on_screen"]
        out = seq[-1].out
        sharp = float(np.mean(np.abs(np.diff(out, axis=1)).sum(-1)[m[:, 1:]]))
        res[name] = (rmse(out, truth["radiance"], m), sharp, seq[-1].stats["temporal"])
    t_sharp = float(np.mean(np.abs(np.diff(truth["radiance"], axis=1)).sum(-1)[m[:, 1:]]))
    print(f"hit: RMSE {res['hit'][0]:.4f} sharpness {res['hit'][1]:.4f}; surface: RMSE {res['surface'][0]:.4f} "
          f"sharpness {res['surface'][1]:.4f}; truth sharpness {t_sharp:.4f}")
    assert res["hit"][2]["hit_reprojected"] > 0.5 * res["hit"][2]["pixels"]
    # measured: hit RMSE ~6% lower and slightly sharper; a modest margin (see the report)
    assert res["hit"][0] < 0.97 * res["surface"][0]
    assert res["hit"][1] > res["surface"][1]


def test_variance_feedback_adds_rays_where_the_reflection_changes():
    cfg = SSSRConfig()  # variance-guided tracing on
    scene = _soft_demo_scene()
    names = [o.name for o in scene.objects]
    cam = analytic.demo_camera(W, H)
    f_before = analytic.render(scene, cam)
    lamp = names.index("lamp_sphere")
    changed_scene = dataclasses.replace(scene, objects=[
        dataclasses.replace(o, material=dataclasses.replace(o.material, emission=(0.0, 3.0, 0.0))) if i == lamp else o
        for i, o in enumerate(scene.objects)])
    f_after = dataclasses.replace(analytic.render(changed_scene, cam), frame_number=12)
    seq = run_sequence([f_before] * 12 + [f_after], cfg)
    t_before = analytic.mirror_ground_truth(scene, cam)["radiance"]
    t_after = analytic.mirror_ground_truth(changed_scene, cam)["radiance"]
    dl = np.abs(t_after - t_before).sum(-1)
    # What the tracer itself sees change (its converged mean): pixels whose rays miss the changed
    # lamp are the tracer's accuracy, not the variance feedback this test is about.
    dtrace = np.abs(reference_mean(f_after, cfg, 8) - reference_mean(f_before, cfg, 8)).sum(-1)
    m = seq[-1].cls.needs_denoiser
    changed = m & (dl > 0.5) & (dtrace > 0.25)
    yy, xx = np.mgrid[0:H, 0:W]
    near = np.zeros_like(changed)
    for y, x in zip(*np.nonzero(dl > 0.01)):
        near |= (np.abs(yy - y) <= 8) & (np.abs(xx - x) <= 8)
    static = m & ~near
    var = seq[-1].variance
    print(f"changed {changed.sum()} px: variance > threshold {np.mean(var[changed] > cfg.temporal_variance_threshold):.2f}; "
          f"static {static.sum()} px: {np.mean(var[static] > cfg.temporal_variance_threshold):.3f}")
    assert changed.sum() >= 10 and static.sum() > 500
    assert np.mean(var[changed] > cfg.temporal_variance_threshold) >= 0.8
    assert np.mean(var[static] > cfg.temporal_variance_threshold) <= 0.05
    nxt = classify_tiles(f_after, cfg, var)
    base = ((yy & 1) == 0) & ((xx & 1) == 0)
    extra = nxt.needs_ray & ~base & m
    assert np.mean(extra[changed & ~base]) >= 0.7  # the changed pixels get their own ray
    assert np.mean(extra[static & ~base]) <= 0.05   # converged static pixels do not
