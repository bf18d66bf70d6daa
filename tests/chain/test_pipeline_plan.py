"""The per-frame plan (core/pipeline.py) runs only the stages the content calls for, and says why."""
import numpy as np
import pytest

from core.io.camera import look_at_camera
from core.config import SSSRConfig
from core.errors import SSSRInputError
from core.io.frame import Frame
from core.pipeline import DEBUG_LAYERS as DEBUG, SequenceState, check_sequence, run_frame


def floor_frame(w=48, h=32, roughness=0.2, sky_above=True, frame_number=1, eye=(0, -6, 2.0), motion=False):
    """A floor plane z = 0 (normal +Z) seen from above, the sky above the horizon."""
    cam = look_at_camera(eye, (0, 0, 0), width=w, height=h, fov_x_deg=60)
    px, py = cam.pixel_centres()
    dirs_view = cam.unproject(px, py, np.ones_like(px))
    dirs = cam.view_to_world(dirs_view) - cam.position
    t = np.where(dirs[..., 2] < -1e-9, -cam.position[2] / np.where(dirs[..., 2] < -1e-9, dirs[..., 2], -1), np.inf)
    hit = np.isfinite(t) if sky_above else np.ones((h, w), bool)
    p = cam.position + dirs * np.where(hit, t, 1.0)[..., None]
    depth = np.where(hit, -cam.world_to_view(p)[..., 2], 1e10)
    normal = np.zeros((h, w, 3))
    normal[hit] = (0, 0, 1)
    checker = ((np.floor(p[..., 0]) + np.floor(p[..., 1])) % 2)[..., None]
    radiance = np.where(hit[..., None], 0.2 + 0.6 * checker * np.array([1.0, 0.5, 0.2]), 0.3)
    rough = np.full((h, w), roughness)
    kw = {}
    if motion:
        kw["motion"] = np.zeros((h, w, 2))
    return Frame.from_arrays(depth=depth, normal=normal, roughness=rough, radiance=radiance, camera=cam,
                             glossy_color=np.full((h, w, 3), 0.5), glossy_indirect=np.full((h, w, 3), 0.1),
                             glossy_direct=np.zeros((h, w, 3)), environment=(0.3, 0.4, 0.6),
                             frame_number=frame_number, **kw)


def stages(res):
    return res.report["stages"]


def test_diffuse_only_frame_traces_nothing_and_says_why():
    res = run_frame(floor_frame(roughness=0.9), SSSRConfig())
    assert res.report["rays_traced"] == 0
    for s in ("depth_pyramid", "intersect", "spatial", "temporal", "blur"):
        assert not stages(res)[s]["ran"]
        assert "rougher than the roughness threshold" in stages(res)[s]["reason"]
    assert stages(res)["composite"]["ran"]
    comp = res.layers["Composite"]
    assert np.all(np.isfinite(comp))


def test_all_sky_frame_costs_nothing():
    f = floor_frame()
    sky = Frame.from_arrays(depth=np.full(f.depth.shape, 1e10), normal=np.zeros(f.normal.shape),
                            roughness=np.zeros(f.depth.shape), radiance=np.full(f.radiance.shape, 0.3),
                            camera=f.camera, glossy_color=np.zeros(f.radiance.shape),
                            glossy_indirect=np.zeros(f.radiance.shape))
    res = run_frame(sky, SSSRConfig())
    assert res.report["rays_traced"] == 0 and "all sky" in stages(res)["intersect"]["reason"]
    np.testing.assert_array_equal(res.layers["Reflection"], 0)
    np.testing.assert_allclose(res.layers["Composite"], sky.radiance)


def test_mirror_only_frame_runs_no_denoiser():
    res = run_frame(floor_frame(roughness=0.0), SSSRConfig())
    assert stages(res)["intersect"]["ran"] and res.report["rays_traced"] > 0
    for s in ("spatial", "temporal", "blur"):
        assert not stages(res)[s]["ran"] and "only mirrors" in stages(res)[s]["reason"]


def test_first_frame_then_history_then_camera_cut():
    cfg = SSSRConfig()
    r1 = run_frame(floor_frame(frame_number=1), cfg)
    assert "first frame" in stages(r1)["temporal"]["reason"]
    r2 = run_frame(floor_frame(frame_number=2), cfg, r1.state)
    assert stages(r2)["temporal"]["reason"] == "ran" and r2.report["camera_cut"] is None
    r3 = run_frame(floor_frame(frame_number=3, eye=(6, 0, 2.0)), cfg, r2.state)
    assert r3.report["camera_cut"] and "camera cut" in stages(r3)["temporal"]["reason"]


def test_camera_cut_move_test_is_the_lower_median_of_the_sample():
    """camera_cut's count test equals `move > fraction x the lower median` of the every-4th-pixel
    sample, computed here by sorting, for random depths and sky, moves on both sides of it."""
    from core.pipeline import CUT_MOVE_FRACTION, SequenceState, camera_cut
    rng = np.random.default_rng(5)
    f = floor_frame(w=61, h=37)
    for trial in range(40):
        depth = rng.uniform(0.5, 50.0, f.depth.shape).astype(np.float32)
        sky = rng.random(f.depth.shape) < rng.uniform(0.0, 0.9)
        frame = Frame.from_arrays(depth=np.where(sky, 1e10, depth), normal=np.where(sky[..., None], 0.0, f.normal),
                                  roughness=f.roughness, radiance=f.radiance, camera=f.camera)
        sample = np.sort(frame.depth[::4, ::4][~frame.sky[::4, ::4]])
        lower_median = sample[(sample.size - 1) // 2]
        for move in (CUT_MOVE_FRACTION * lower_median * k for k in (0.5, 0.999, 1.001, 2.0)):
            prev = look_at_camera((-move, -6, 2.0), (-move, 0, 0), width=61, height=37, fov_x_deg=60)
            cut = camera_cut(frame, SequenceState(camera=prev))
            assert (cut is not None) == (move > CUT_MOVE_FRACTION * lower_median), (trial, move)
            assert cut is None or "moved" in cut


def test_switched_off_stages_are_reported():
    cfg = SSSRConfig(spatial_enabled=False, temporal_enabled=False, blur_enabled=False)
    res = run_frame(floor_frame(), cfg)
    for s in ("spatial", "temporal", "blur"):
        assert not stages(res)[s]["ran"] and "switched off" in stages(res)[s]["reason"]


def test_reflection_layer_and_composite_count_each_path_once():
    f = floor_frame(roughness=0.9)  # all rough: Reflection = Cycles' indirect + environment
    res = run_frame(f, SSSRConfig())
    refl = res.layers["Reflection"]
    floor = f.reflective
    np.testing.assert_allclose(refl[floor], (0.1 + np.array([0.3, 0.4, 0.6]))[None].repeat(floor.sum(), 0), rtol=1e-6)
    np.testing.assert_allclose(res.layers["Composite"][floor],
                               f.radiance[floor] + 0.5 * np.array([0.3, 0.4, 0.6]), rtol=1e-5)


def test_sequence_order_and_size_checks():
    check_sequence([("a", 1, 8, 8), ("b", 2, 8, 8)])
    with pytest.raises(SSSRInputError, match="increasing order"):
        check_sequence([("a", 2, 8, 8), ("b", 1, 8, 8)])
    with pytest.raises(SSSRInputError, match="one size"):
        check_sequence([("a", 1, 8, 8), ("b", 2, 16, 8)])


def test_the_chain_draws_the_noise_of_its_frame_number_plus_the_seed(monkeypatch):
    """cfg.seed shifts the blue noise once: frame n with seed s traces with noise frame n + s, the
    rays intersect(frame, ..., frame_index=n) draws with the same config."""
    import core.passes.intersect as intersect_pass
    drawn = []
    real = intersect_pass.blue_noise_for_frame
    monkeypatch.setattr(intersect_pass, "blue_noise_for_frame", lambda k: drawn.append(k) or real(k))
    run_frame(floor_frame(frame_number=7), SSSRConfig(backend="cpu", seed=3))
    assert drawn == [10]



def run_both_ways(frames, cfg):
    """Frames in sequence with debug_layers on and off: [(layers on, layers off, report on, report
    off)] per frame, each way carrying its own history."""
    out, states = [], {True: None, False: None}
    for f in frames:
        row = {}
        for on in (True, False):
            res = run_frame(f, cfg.with_overrides(debug_layers=on), states[on] or SequenceState())
            states[on] = res.state
            row[on] = ({n: np.array(v) for n, v in res.layers.items()}, res.report)
        out.append((row[True][0], row[False][0], row[True][1], row[False][1]))
    return out


def test_debug_layers_off_writes_only_the_finished_layers_and_changes_nothing_else():
    """debug_layers=false: the diagnostics are not made; the finished layers, the reports' counts
    and the history (frames 2 and 3 run on it) are the same bit for bit."""
    from tools.bench_gpu import _frames
    for k, (on, off, rep_on, rep_off) in enumerate(run_both_ways(_frames(64, 40), SSSRConfig(backend="cpu"))):
        assert set(DEBUG) <= set(on) and not set(DEBUG) & set(off), (k, sorted(on), sorted(off))
        assert set(off) == set(on) - set(DEBUG)
        for n in off:
            assert np.array_equal(on[n], off[n], equal_nan=True), (k, n)
        for key in ("rays_traced", "glossy_pixels", "denoised_pixels", "mirror_pixels", "camera_cut"):
            assert rep_on[key] == rep_off[key], (k, key)
        assert rep_on["stages"]["temporal"]["ran"] and (k == 0 or not rep_on["camera_cut"])
