"""GPU ClassifyTiles against the CPU pass: every per-pixel flag and alpha equal, the ray list equal
as a set (the GPU's is in subgroup order), both compactions (subgroup ballot, workgroup memory)."""
import numpy as np
import pytest

from core.config import SSSRConfig
from core.gpu import classify as gpu_classify
from core.io.frame import Frame
from core.passes import classify as cpu_classify
from tests.support.hard_guarantees import check_classification, floor_arrays, make_frame

FIELDS = ("glossy", "mirror", "needs_ray", "needs_denoiser", "copy_h", "copy_v", "copy_d", "tile_needs_denoiser",
          "alpha")


def in_tile_order(cls, w):
    """cls with its ray list sorted tile by tile, raster order inside a tile (the CPU pass's order)."""
    import dataclasses
    rl = cls.ray_list
    key = ((rl[:, 0] // 8) * ((w + 7) // 8) + rl[:, 1] // 8) * 64 + (rl[:, 0] % 8) * 8 + rl[:, 1] % 8
    return dataclasses.replace(cls, ray_list=rl[np.argsort(key, kind="stable")])


def assert_same(a, b):
    for k in FIELDS:
        assert np.array_equal(getattr(a, k), getattr(b, k)), f"GPU classification differs in {k}"
    ra = {tuple(r) for r in a.ray_list.tolist()}
    rb = [tuple(r) for r in b.ray_list.tolist()]
    assert len(rb) == len(set(rb)) == len(ra) and set(rb) == ra, "ray lists differ as sets"
    assert a.variance_rays == b.variance_rays and a.stats == b.stats


@pytest.mark.parametrize("subgroups", [True, False], ids=["subgroup-ballot", "workgroup-memory"])
@pytest.mark.parametrize("spq", [1, 2, 4])
def test_classify_equals_cpu(gpu, spq, subgroups):
    if subgroups and not gpu.subgroups:
        pytest.skip("the adapter has no subgroup operations")
    f = Frame.from_arrays(**floor_arrays(161, 91))
    cfg = SSSRConfig(samples_per_quad=spq)
    var = np.random.default_rng(spq).uniform(0.0, 0.004, (91, 161)).astype(np.float16)
    for v in (None, var):
        a = cpu_classify.classify_tiles(f, cfg, v)
        b = gpu_classify.classify_tiles(f, cfg, v, ctx=gpu, subgroups=subgroups)
        assert_same(a, b)
        if v is not None and spq != 4:
            assert b.variance_rays > 0  # the variance path was exercised
        check_classification(f, cfg, in_tile_order(b, f.width), v)  # the hard-case invariants


@pytest.mark.parametrize("subgroups", [True, False], ids=["subgroup-ballot", "workgroup-memory"])
def test_rays_within_a_subgroup_stay_in_raster_order(gpu, subgroups):
    """Each compaction writes its rays in raster order inside a tile's run of the list."""
    f = Frame.from_arrays(**floor_arrays(64, 48))
    b = gpu_classify.classify_tiles(f, SSSRConfig(samples_per_quad=4), ctx=gpu, subgroups=subgroups)
    rl = b.ray_list
    tile = (rl[:, 0] // 8) * 8 + rl[:, 1] // 8
    inside = (rl[:, 0] % 8) * 8 + rl[:, 1] % 8
    same = tile[1:] == tile[:-1]
    assert np.all(inside[1:][same] > inside[:-1][same])


@pytest.mark.parametrize("rough", [0.0, 0.3, 1.0, np.nan, -1e30, np.inf])
def test_hard_roughness(gpu, rough):
    f = make_frame(9, 13, roughness=rough)
    cfg = SSSRConfig()
    assert_same(cpu_classify.classify_tiles(f, cfg), gpu_classify.classify_tiles(f, cfg, ctx=gpu))


def test_all_sky_and_nan_variance(gpu):
    f = make_frame(16, 24, depth=1e10)
    var = np.full((16, 24), np.nan, np.float32)
    var[::3] = np.inf  # the CPU pass gives these a ray, NaN none
    cfg = SSSRConfig()
    b = gpu_classify.classify_tiles(f, cfg, var, ctx=gpu)
    assert b.ray_count == 0 and not b.glossy.any()
    f = make_frame(16, 24, roughness=0.2)
    assert_same(cpu_classify.classify_tiles(f, cfg, var), gpu_classify.classify_tiles(f, cfg, var, ctx=gpu))
