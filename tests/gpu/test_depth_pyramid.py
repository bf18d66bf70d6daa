"""The GPU depth pyramid equals the CPU pass's buffer bit for bit (max of exact values; 1/d
rounded once in both)."""
import numpy as np
import pytest

from core.gpu import depth_pyramid as gpu_pyramid
from core.io.frame import Frame
from core.passes import depth_pyramid as cpu_pyramid
from tests.support.hard_guarantees import floor_arrays, make_frame, ortho_camera


@pytest.mark.parametrize("w,h", [(64, 48), (160, 90), (13, 7), (257, 129), (1921, 1081), (2, 1)])
def test_pyramid_equals_cpu(gpu, w, h):
    f = Frame.from_arrays(**floor_arrays(w, h))
    a = cpu_pyramid.build_depth_pyramid(f)
    b = gpu_pyramid.build_depth_pyramid(f, gpu)
    assert b.levels == a.levels and np.array_equal(b.offsets, a.offsets)
    assert np.array_equal(a.data, b.data)
    assert np.isfinite(b.data).all()


def test_orthographic_pyramid_equals_cpu(gpu):
    rng = np.random.default_rng(3)
    depth = rng.uniform(1.0, 9.0, (37, 53))
    depth[:5] = 1e10  # sky rows
    f = make_frame(37, 53, cam=ortho_camera(53, 37), depth=depth)
    a = cpu_pyramid.build_depth_pyramid(f)
    b = gpu_pyramid.build_depth_pyramid(f, gpu)
    assert b.orthographic and np.array_equal(a.data, b.data)
