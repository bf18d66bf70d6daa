"""`python -m tools.bench --backend gpu` on a small frame: every GPU pass timed, transfers counted."""
import math

from tools import bench_gpu


def test_bench_gpu_small(gpu, capsys):
    r = bench_gpu.bench_size(gpu, 64, 48, 1)
    g = r["gpu"]
    assert set(g["pass_ms"]) >= {"classify", "depth_pyramid", "blue_noise", "intersect", "spatial", "temporal",
                                 "blur", "composite"}
    if gpu.timestamps:
        assert all(v is not None and v >= 0 and math.isfinite(v) for v in g["pass_ms"].values())
    assert g["frame_wall_ms"] > 0 and g["upload_bytes"] > 40 * 64 * 48 and g["readback_bytes"] > 0
    assert g["readback_format"] == "float16" and r["rays"] == g["rays"] > 0
    assert r["gpu_chain_stages_ms"]["temporal"] > 0 and r["cpu_chain_ms"] > 0
    bench_gpu.report(r, gpu)
    out = capsys.readouterr().out
    assert "GPU passes" in out and "temporal" in out
