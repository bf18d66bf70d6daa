"""`python -m tools.bench --backend gpu` on a small frame: every GPU pass timed, transfers counted,
and the core run loop's frames per second on both backends."""
import math

from tools import bench_gpu


def test_bench_gpu_small(gpu, capsys):
    r = bench_gpu.bench_size(gpu, 64, 48, 1)
    g = r["gpu"]
    assert set(g["pass_ms"]) >= {"classify", "depth_pyramid", "blue_noise", "intersect", "spatial", "temporal",
                                 "blur", "composite"}
    if gpu.timestamps:
        assert all(v is not None and v >= 0 and math.isfinite(v) for v in g["pass_ms"].values())
    px = 64 * 48
    # depth as float32, the 15 other channels (normal, roughness, Combined, Glossy Color and
    # Indirect, motion) as float16
    assert g["upload_bytes"] == (4 + 2 * 15) * px and g["upload_bytes_float32"] == (4 + 4 * 15) * px
    assert g["inputs_as"]["depth"] == "float32" and g["inputs_as"]["radiance"] == "float16"
    # the layers (24 B/px), the trace's two float16 planes (4 B/px), the flags (1 B/px) and counters
    assert g["readback_bytes"] >= 29 * px and g["frame_wall_ms"] > 0
    # the GPU passes trace the frame's float16 inputs (gpu_half_inputs), the Numba chain its float32
    # ones: a roughness or variance at a threshold may flip a ray
    assert g["readback_format"] == "float16" and g["rays"] > 0 and abs(r["rays"] - g["rays"]) <= 0.01 * r["rays"]
    assert r["gpu_chain_stages_ms"]["temporal"] > 0 and r["cpu_chain_ms"] > 0
    assert set(r["gpu_chain_transfers_ms"]) == {"upload_ms", "wait_ms", "readback_ms"}
    # without the diagnostics: the trace's float16 planes with their flags and the variance codes stay
    assert r["gpu_chain_bytes"]["readback"] - r["gpu_chain_lean_readback_bytes"] == 2 * (2 * px + 4) + 2 * px
    assert r["gpu_chain_lean_ms"] > 0
    bench_gpu.report(r, gpu)
    out = capsys.readouterr().out
    assert "GPU passes" in out and "temporal" in out and "run_frame backend=gpu" in out
    assert "debug_layers=false" in out


def test_bench_sequence_small(gpu):
    s = bench_gpu.bench_sequence(32, 24, 3)
    assert s["frames"] == 3 and s["gpu_fps"] > 0 and s["cpu_fps"] > 0
