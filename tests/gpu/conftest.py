"""The GPU tests' device: any adapter wgpu opens, lavapipe (Mesa's CPU Vulkan driver) included.
Without one they skip with the reason; on CI (CI=true, where .ci/run installs lavapipe) they fail
instead, so the parity tests cannot silently stop running there."""
import os

import pytest

from core.gpu import device


@pytest.fixture(scope="session")
def gpu():
    why = device.gpu_unavailable_reason(allow_cpu_adapter=True)
    if why:
        msg = f"no wgpu adapter ({why}); install mesa-vulkan-drivers for lavapipe"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return device.open_device(allow_cpu_adapter=True)
