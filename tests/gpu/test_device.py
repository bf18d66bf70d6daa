"""Backend selection and the shader loader."""
import pytest

from core.config import SSSRConfig
from core.errors import SSSRConfigError
from core.gpu import device
from core.gpu.chain import backend_line
from core.gpu.runtime import preprocess


def test_preprocess_keeps_the_defined_branch():
    src = "a\n//#if X\nb {{V}}\n//#else\nc\n//#endif\nd"
    assert preprocess(src, {"X": 1, "V": 7}).split("\n") == ["a", "b 7", "d"]
    assert preprocess(src, {"V": 7}).split("\n") == ["a", "c", "d"]
    with pytest.raises(ValueError):
        preprocess("//#if X\nb", {})


def test_cpu_is_always_the_numba_chain():
    assert device.select_backend("cpu").name == "cpu"


def test_unknown_backend_is_refused():
    with pytest.raises(SSSRConfigError):
        device.select_backend("cuda")
    with pytest.raises(SSSRConfigError):
        SSSRConfig(backend="cuda")
    assert SSSRConfig().with_overrides(backend="gpu").backend == "gpu"


def test_gpu_names_the_adapter(gpu):
    ch = device.select_backend("gpu", allow_cpu_adapter=True)
    assert ch.name == "gpu" and gpu.adapter_name in ch.reason
    # the default settings (silhouette walk, hit refinement) trace on the GPU
    line = backend_line(SSSRConfig(backend="gpu", gpu_allow_cpu_adapter=True))
    assert "on the GPU: classify, depth_pyramid, intersect" in line and "Numba" not in line


def test_auto_takes_a_cpu_adapter_only_when_asked(gpu, monkeypatch):
    monkeypatch.setattr(device, "AUTO_LOOKS_FOR_GPU", True)
    if gpu.adapter_type != "CPU":
        assert device.select_backend("auto").name == "gpu"
        return
    ch = device.select_backend("auto")
    assert ch.name == "cpu" and "only a CPU adapter" in ch.reason
    assert device.select_backend("auto", allow_cpu_adapter=True).name == "gpu"
    with pytest.raises(SSSRConfigError, match="backend=gpu but"):
        device.select_backend("gpu")


def test_auto_without_wgpu_falls_back_with_the_reason(monkeypatch):
    monkeypatch.setattr(device, "AUTO_LOOKS_FOR_GPU", True)
    monkeypatch.setattr(device, "_wgpu", lambda: (None, "the wgpu package cannot be loaded (test)"))
    device._open.cache_clear()
    try:
        ch = device.select_backend("auto")
        assert ch.name == "cpu" and "wgpu package cannot be loaded" in ch.reason
        with pytest.raises(SSSRConfigError):
            device.select_backend("gpu")
    finally:
        device._open.cache_clear()
