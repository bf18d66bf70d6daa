"""Depth hierarchy: every mip texel is the closest (max 1/d) surface of the pixels it covers."""
import numpy as np
import pytest

from core.config import SKY_DEPTH
from core.passes.depth_pyramid import build_depth_pyramid, march_depth


def brute_force_mip(zm0, m):
    h, w = zm0.shape
    c = 1 << m
    hm, wm = -(-h // c), -(-w // c)
    out = np.empty((hm, wm), np.float32)
    for y in range(hm):
        for x in range(wm):
            out[y, x] = zm0[y * c:(y + 1) * c, x * c:(x + 1) * c].max()
    return out


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (7, 1), (5, 9), (33, 17), (64, 64), (3, 130)])
def test_every_level_is_block_max(shape):
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    depth = rng.uniform(0.2, 50.0, shape).astype(np.float32)
    depth[rng.random(shape) < 0.2] = SKY_DEPTH
    pyr = build_depth_pyramid(depth=depth, orthographic=False)
    zm0 = march_depth(depth)
    assert np.array_equal(pyr.mip(0), zm0)
    assert (pyr.widths[-1], pyr.heights[-1]) == (1, 1)
    assert pyr.levels == 1 + int(np.ceil(np.log2(max(shape)))) if max(shape) > 1 else pyr.levels == 1
    for m in range(pyr.levels):
        np.testing.assert_array_equal(pyr.mip(m), brute_force_mip(zm0, m), err_msg=f"mip {m}")


def test_march_depth_is_reciprocal_and_sky_is_far_plane():
    depth = np.array([[0.5, 2.0, SKY_DEPTH, np.inf]], np.float32)
    zm = march_depth(depth)
    np.testing.assert_allclose(zm, [[2.0, 0.5, 0.0, 0.0]])
    pyr = build_depth_pyramid(depth=depth, orthographic=False)
    assert pyr.mip(0)[0, 2] <= pyr.sky_test_zm and pyr.mip(0)[0, 1] > pyr.sky_test_zm
    # all-sky frame: every level is the far plane
    sky = build_depth_pyramid(depth=np.full((9, 5), SKY_DEPTH, np.float32), orthographic=False)
    assert all(np.all(sky.mip(m) <= sky.sky_test_zm) for m in range(sky.levels))
    assert np.all(np.isfinite(sky.data))  # the stacked layout's padding is initialised too


def test_orthographic_march_depth():
    depth = np.array([[1.0, 3.0], [SKY_DEPTH, 2.0]], np.float32)
    pyr = build_depth_pyramid(depth=depth, orthographic=True)
    np.testing.assert_allclose(pyr.mip(0), [[-1.0, -3.0], [-SKY_DEPTH, -2.0]])
    assert pyr.mip(1)[0, 0] == -1.0  # closest wins
    assert pyr.mip(0)[1, 0] <= pyr.sky_test_zm < pyr.mip(0)[1, 1]


def test_from_frame_uses_camera_kind():
    from core.io.camera import look_at_camera
    from core.io.frame import Frame
    cam = look_at_camera((0, -5, 1), (0, 0, 1), width=6, height=4)
    depth = np.full((4, 6), 4.0, np.float32)
    f = Frame.from_arrays(depth=depth, normal=np.zeros((4, 6, 3)), roughness=np.zeros((4, 6)),
                          radiance=np.zeros((4, 6, 3)), camera=cam)
    pyr = build_depth_pyramid(f)
    assert not pyr.orthographic
    np.testing.assert_allclose(pyr.mip(0), 0.25)


@pytest.mark.parametrize("h, w", [(1, 1), (3, 7), (64, 64), (65, 130), (1080, 1920), (200, 3)])
def test_stacked_layout_rows_follow_the_cell_size(h, w):
    """Mips <= MAX_TRAVERSAL_MIP start at row stack_rows (1 - 2^-m) (what the vectorised trace
    computes from the cell size), and no two mips overlap."""
    from core.passes.depth_pyramid import MAX_TRAVERSAL_MIP
    pyr = build_depth_pyramid(depth=np.ones((h, w), np.float32), orthographic=False)
    rows = pyr.offsets // pyr.row_stride
    assert np.all(pyr.offsets % pyr.row_stride == 0)
    for m in range(min(pyr.levels, MAX_TRAVERSAL_MIP + 1)):
        assert rows[m] == pyr.stack_rows - pyr.stack_rows * 2.0 ** -m
    assert np.all(rows[1:] >= rows[:-1] + pyr.heights[:-1])
    assert rows[-1] + pyr.heights[-1] <= pyr.data.shape[0] // pyr.row_stride
