"""The whole chain with backend=gpu against backend=cpu on a moving-camera sequence (history carried
from frame to frame), the hard-case guarantees on the GPU path, the report and the command line."""
import dataclasses
import json

import numpy as np
import pytest

import tools.analytic as A
from core.__main__ import main
from core.config import FFX_TRACE, SSSRConfig
from core.io.camera import look_at_camera
from core.io.frame import Frame
from core.pipeline import SequenceState, run_frame
from tests.support.exr_fixtures import blender_like_passes, write_blender_like_exr
from tests.support.hard_guarantees import check_report, floor_arrays, make_frame, within

CPU = SSSRConfig(backend="cpu")
# the parity tests give both backends the same float32 inputs; the float16 upload (the default) is
# tested by test_half_inputs_* below against this one
GPU = SSSRConfig(backend="gpu", gpu_allow_cpu_adapter=True, gpu_half_inputs=False)
HALF = GPU.with_overrides(gpu_half_inputs=True)


def sequence(w=160, h=90, n=3):
    cams = [look_at_camera((0.3 + 0.02 * k, -6.5, 2.3), (0.02 * k, 2.5, 0.9), width=w, height=h, fov_x_deg=55.0,
                           clip_start=0.1, clip_end=100.0) for k in range(n)]
    scene = A.demo_scene()
    return [A.render(scene, c, prev_camera=cams[k - 1] if k else None, frame_number=k + 1) for k, c in enumerate(cams)]


def test_sequence_matches_cpu(gpu):
    sc, sg = SequenceState(), SequenceState()
    for i, f in enumerate(sequence()):
        a, b = run_frame(f, CPU, sc), run_frame(f, GPU, sg)
        sc, sg = a.state, b.state
        assert set(a.layers) == set(b.layers)
        assert np.array_equal(a.layers["TileClass"], b.layers["TileClass"])
        # The GPU's float32 arithmetic moves last frame's variance by its rounding, so variance-guided
        # rays can flip where it sits at the threshold: equal on frame 1, nearly after.
        same_rays = a.layers["RaysPerPixel"] == b.layers["RaysPerPixel"]
        assert same_rays.all() if i == 0 else same_rays.mean() >= 0.995, f"frame {i + 1}: {(~same_rays).sum()} rays differ"
        assert b.trace.stats["readback"] == "float16"  # the GPU's trace (the CPU's stats have no readback)
        resumed = a.report["trace"]["resumed_behind_silhouettes"]
        assert resumed > 0 and b.report["trace"]["resumed_behind_silhouettes"] == resumed
        for k, tol in (("Reflection", 2e-3), ("Composite", 2e-3), ("Confidence", 2e-3), ("Variance", 2e-3)):
            x, y = a.layers[k], b.layers[k]
            assert np.isfinite(y).all()
            err = np.abs(x - y) / (1.0 + np.abs(x))
            assert np.mean(err <= tol) >= 0.995, f"{k}: {np.mean(err > tol):.2%} of pixels off"
        rel = np.abs(a.layers["HitDistance"] - b.layers["HitDistance"]) / np.maximum(a.layers["HitDistance"], 1e-3)
        assert np.mean(rel <= 2e-3) >= 0.995
    back = check_report(b.report)
    be = back["backend"]
    assert be["name"] == "gpu" and be["adapter"] == gpu.adapter_name
    assert {k: v["device"] for k, v in back["stages"].items()} == {
        "depth_pyramid": "gpu", "classify": "gpu", "intersect": "gpu", "spatial": "gpu", "temporal": "gpu",
        "blur": "gpu", "gather": "gpu", "composite": "gpu", "light_denoise": "cpu"}
    if gpu.timestamps:
        assert all(be["gpu_ms"][k] >= 0 for k in ("classify", "depth_pyramid", "intersect", "spatial", "temporal", "blur",
                                                  "composite"))
    assert a.report["backend"]["name"] == "cpu"


def test_the_ffx_trace_runs_on_the_gpu(gpu):
    """FFX's trace (core/config.py FFX_TRACE: no silhouette walks, no hit refinement) traces on the
    GPU too."""
    f = sequence(64, 36, 1)[0]
    res, ref = run_frame(f, GPU.with_overrides(**FFX_TRACE)), run_frame(f, CPU.with_overrides(**FFX_TRACE))
    assert res.report["backend"]["name"] == "gpu" and res.report["stages"]["intersect"]["device"] == "gpu"
    assert res.report["trace"]["resumed_behind_silhouettes"] == 0
    err = np.abs(res.layers["Reflection"] - ref.layers["Reflection"]) / (1.0 + np.abs(ref.layers["Reflection"]))
    assert np.mean(err <= 2e-3) >= 0.995


def test_a_frame_with_a_world_map_runs_on_the_gpu(gpu):
    """A frame whose world is a captured map traces on the GPU (the prefiltered levels uploaded
    once: the second frame uploads less) and its rough pixels take the CPU's rough fill; the
    layers match backend=cpu."""
    from tests.passes.test_environment import floor_frame
    from tests.support.hdri import procedural_hdri
    from core.gpu.intersect import ENV_ON_DEVICE
    gpu.pipelines.pop("intersect.environment", None)
    assert ENV_ON_DEVICE >= 1
    rough = np.tile(np.linspace(0.0, 0.9, 40), (24, 1))  # mirrors, glossy and rough pixels
    f, _, _ = floor_frame(roughness=0.0, env_map=procedural_hdri(64, 32))
    f = Frame.from_arrays(depth=f.depth, normal=f.normal, roughness=rough, radiance=f.radiance, camera=f.camera,
                          glossy_color=f.glossy_color, glossy_indirect=f.glossy_indirect, environment=f.environment,
                          environment_map=f.environment_map)
    a, b = run_frame(f, CPU), run_frame(f, GPU)
    be = b.report["backend"]
    assert be["name"] == "gpu" and b.report["stages"]["intersect"]["device"] == "gpu"
    assert b.report["stages"]["composite"]["device"] == "gpu" and "readback" in b.trace.stats
    assert int(np.count_nonzero(f.reflective & ~a.classification.glossy)) > 100  # rough pixels read the fill
    for k in ("Reflection", "Composite"):
        err = np.abs(a.layers[k] - b.layers[k]) / (1.0 + np.abs(a.layers[k]))
        assert np.isfinite(b.layers[k]).all() and np.mean(err <= 2e-3) >= 0.995, k
    again = run_frame(f, GPU, b.state)
    assert again.report["backend"]["upload_bytes"] < be["upload_bytes"]  # the map stayed on the device
    # the rough fill is looked up on the GPU: only the frame's passes and, once, the map go up
    h, w = f.depth.shape
    assert be["upload_bytes_by_stage"]["frame"] == 56 * h * w and be["upload_bytes_by_stage"]["world map"] > 0
    assert set(again.report["backend"]["upload_bytes_by_stage"]) == {"frame"}
    assert "rough fill" not in be["readback_bytes_by_stage"]  # no light denoiser here: it stays there
    from core.passes.light_denoise import oidn_module
    if oidn_module() is None:
        pytest.skip("pyoidn is not installed: the light denoiser's read of the fill is not tested")
    # the light denoiser reads it on the CPU: it comes back once (12 B/px), and the Composite matches
    lit, lit_cpu = run_frame(f, GPU.with_overrides(light_denoiser="oidn")), run_frame(f, CPU.with_overrides(
        light_denoiser="oidn"))
    assert lit.report["backend"]["readback_bytes_by_stage"]["rough fill"] == 12 * h * w
    err = np.abs(lit.layers["Composite"] - lit_cpu.layers["Composite"]) / (1.0 + np.abs(lit_cpu.layers["Composite"]))
    assert np.mean(err <= 2e-3) >= 0.99
    flat = run_frame(floor_frame(roughness=0.0)[0], GPU)
    assert not np.allclose(flat.layers["Reflection"], b.layers["Reflection"], atol=1e-2)


@pytest.mark.parametrize("case", ["nan_roughness", "all_sky", "denormal_depth", "huge_clamp", "mirrors"])
def test_hard_cases_on_the_gpu(gpu, case):
    """Finite, non-negative, within the convex-combination bound (tests/support/hard_guarantees.py),
    as the CPU chain guarantees, on frames of tests/chain/test_hard_cases.py."""
    cfg = GPU
    if case == "nan_roughness":
        f = make_frame(9, 13, roughness=np.nan)
    elif case == "all_sky":
        f = make_frame(9, 13, depth=1e10, glossy_indirect=0.3)
    elif case == "denormal_depth":
        f = make_frame(9, 13, depth=1e-40)
    elif case == "huge_clamp":
        cfg = GPU.with_overrides(radiance_clamp=3e38, environment_intensity=1000.0)
        f = Frame.from_arrays(**{**floor_arrays(32, 20), "radiance_clamp": 3e38})
    else:
        f = make_frame(16, 24, roughness=0.0)
    state = SequenceState()
    for _ in range(2):
        res = run_frame(f, cfg, state)
        state = res.state
        ref = run_frame(f, CPU.with_overrides(radiance_clamp=cfg.radiance_clamp,
                                              environment_intensity=cfg.environment_intensity))
        for name, layer in res.layers.items():
            assert np.isfinite(layer).all(), name
        env = np.minimum(np.asarray(f.environment, np.float64) * cfg.environment_intensity, cfg.radiance_clamp)
        g = res.classification.glossy
        bound = np.maximum(f.radiance.reshape(-1, 3).max(0), env.astype(np.float32))
        if state.history is not None:  # on the GPU: read back for the bound
            bound = np.maximum(bound, state.history.numpy().radiance.reshape(-1, 3).max(0))
        within("GPU Reflection (glossy)", res.layers["Reflection"], bound, g)
        assert res.layers["Composite"].min() >= 0
        assert np.array_equal(res.layers["TileClass"], ref.layers["TileClass"])
        check_report(res.report)


def test_command_line_backend_gpu(gpu, tmp_path, capsys):
    p = tmp_path / "f_0001.exr"
    write_blender_like_exr(p, blender_like_passes(24, 40, moving=False))
    out = tmp_path / "out"
    assert main(["run", str(p), "--out", str(out), "--backend", "gpu", "--set", "gpu_allow_cpu_adapter=true"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("backend=gpu: GPU adapter") and "temporal" in first and "not yet ported" not in first
    rep = json.loads((out / "f_0001.sssr.json").read_text())
    assert rep["backend"]["adapter"] == gpu.adapter_name and rep["config"]["backend"] == "gpu"


def test_command_line_gpu_without_an_allowed_adapter(gpu, tmp_path, capsys):
    if gpu.adapter_type != "CPU":
        pytest.skip("a real GPU is present")
    p = tmp_path / "f_0001.exr"
    write_blender_like_exr(p, blender_like_passes(8, 8, moving=False))
    assert main(["run", str(p), "--out", str(tmp_path / "o"), "--backend", "gpu"]) == 2
    err = capsys.readouterr().err
    assert "backend=gpu but wgpu found only a CPU adapter" in err and not (tmp_path / "o" / "f_0001.sssr.exr").exists()


def half_exact(f: Frame, scale_radiance: float = 1.0) -> Frame:
    """f with every plane the GPU sends as float16 (transfer.py HALF_PLANES) rounded to float16
    first (an EXR saved as half): the float16 upload then carries it exactly."""
    from core.gpu.transfer import HALF_PLANES
    kw = {k: getattr(f, k).astype(np.float16).astype(np.float32) for k in HALF_PLANES if getattr(f, k) is not None}
    kw["radiance"] = kw["radiance"] * np.float32(scale_radiance)
    return dataclasses.replace(f, **kw)


def test_half_inputs_lose_nothing_on_a_half_exact_frame(gpu):
    """The float16 upload (gpu_half_inputs, the default) of a float16-exact sequence gives every
    layer bit for bit as the float32 upload, in about half the bytes: depth 4 B/px, the other
    planes 2 B a channel (normal 3, roughness 1, Combined 3, Glossy Color 3, Glossy Indirect 3,
    motion 2 from the second frame)."""
    frames = [half_exact(f) for f in sequence(64, 36, 3)]
    sa, sb = SequenceState(), SequenceState()
    for k, f in enumerate(frames):
        a, b = run_frame(f, GPU, sa), run_frame(f, HALF, sb)
        sa, sb = a.state, b.state
        for name in a.layers:
            assert np.array_equal(a.layers[name], b.layers[name], equal_nan=True), (k, name)
        be = b.report["backend"]
        px = f.width * f.height
        channels = 3 + 1 + 3 + 3 + 3 + (2 if f.motion is not None else 0)
        assert be["upload_bytes_by_stage"]["frame"] == (4 + 2 * channels) * px
        assert a.report["backend"]["upload_bytes_by_stage"]["frame"] == (4 + 4 * channels) * px
        assert be["inputs_as"]["depth"] == "float32" and be["inputs_as"]["normal"] == "float16"


def test_half_inputs_beyond_float16_cross_as_float32(gpu):
    """A plane with a value float16 cannot hold (Combined above 65504 with radiance_clamp 3e38)
    crosses as float32, the others as float16: the layers are still those of the float32 upload."""
    f = half_exact(sequence(48, 32, 1)[0], scale_radiance=1e6)
    cfg = GPU.with_overrides(radiance_clamp=3e38)
    a, b = run_frame(f, cfg), run_frame(f, cfg.with_overrides(gpu_half_inputs=True))
    assert b.report["backend"]["inputs_as"]["radiance"] == "float32"
    assert b.report["backend"]["inputs_as"]["glossy_color"] == "float16"
    for name in a.layers:
        assert np.array_equal(a.layers[name], b.layers[name], equal_nan=True), name


def test_user_render_matches_cpu(gpu):
    """A user render (core/passes/glossy_indirect.py): the GPU traces, fetches the share and gathers
    again (its regather is the intersect run again) as the CPU does; the finished frame, the share
    and the reflection agree within the float32 tolerance of the sequence test."""
    from tests.passes.test_glossy_indirect import _scene, user_render
    cam = A.mirror_wall_camera(160, 90)
    frame, _, _ = user_render(_scene(emitter=True), cam, noise=0.3)
    cpu = CPU.with_overrides(light_denoiser="off", reflection_gathers=2)
    gpu_cfg = GPU.with_overrides(light_denoiser="off", reflection_gathers=2)
    a, b = run_frame(frame, cpu), run_frame(frame, gpu_cfg)
    assert b.report["backend"]["name"] == "gpu" and b.report["stages"]["gather"]["ran"]
    for k in ("Composite", "Reflection", "Share"):
        x, y = a.layers[k], b.layers[k]
        assert np.isfinite(y).all()
        err = np.abs(x - y) / (1.0 + np.abs(x))
        assert np.mean(err <= 2e-3) >= 0.995, f"{k}: {np.mean(err > 2e-3):.2%} of pixels off"


def test_debug_layers_off_reads_back_only_the_finished_layers(gpu):
    """debug_layers=false on the GPU: the same finished layers bit for bit (frames 2 and 3 on the
    history each way made), no diagnostics; what comes back per frame is smaller by exactly the
    diagnostics' planes: the trace's ray length and confidence (float16, 2 B/px each, with their
    4-byte overflow flags) and the variance's codes (2 B/px), and the rest by stage is unchanged."""
    half = HALF.with_overrides(radiance_clamp=1000.0)  # the trace's planes come back as float16
    states = {True: SequenceState(), False: SequenceState()}
    for k, f in enumerate(sequence(96, 54)):
        res = {}
        for on in (True, False):
            res[on] = run_frame(f, half.with_overrides(debug_layers=on), states[on])
            states[on] = res[on].state
        on, off = res[True].layers, res[False].layers
        assert {"TileClass", "Confidence", "HitDistance", "Variance"} <= set(on)
        assert set(off) == {"Reflection", "Composite"}
        for n in off:
            assert np.array_equal(np.asarray(on[n]), np.asarray(off[n]), equal_nan=True), (k, n)
        b_on, b_off = (res[x].report["backend"] for x in (True, False))
        px = f.width * f.height
        trace_planes = 2 * (2 * px + 4)
        assert b_on["readback_bytes"] - b_off["readback_bytes"] == trace_planes + 2 * px
        by_on, by_off = b_on["readback_bytes_by_stage"], b_off["readback_bytes_by_stage"]
        assert by_on.pop("variance layer") == 2 * px
        assert by_on.pop("intersect") - by_off.pop("intersect") == trace_planes
        assert by_on == by_off
