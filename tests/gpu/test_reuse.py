"""What the chain reuses from frame to frame (core/gpu/runtime.py): the BufferPool hands a buffer
out again only when nothing refers to it and clears it first; the BindGroupCache returns a group
only while every buffer it binds is alive; parameter blocks are shared by contents. And the chain's
results do not depend on the reuse: a frame run again on the same history gives the same layers
bit for bit, and a frame run after another gives what it gives on fresh buffers."""
import gc

import numpy as np

from core.gpu.device import open_device
from core.gpu.runtime import BindGroupCache, BufferPool, Recorder, bind, pipeline, read, uniform, upload, zeros


def test_pool_reuses_only_unreferenced_buffers_and_clears_them(gpu):
    rec = Recorder(gpu, timing=False)
    a = zeros(gpu, 256, "a", rec=rec)
    b = zeros(gpu, 256, "b", rec=rec)
    assert a is not b  # a is still held: not handed out again
    keep_id = id(b)
    rec.encoder.copy_buffer_to_buffer(upload(gpu, np.arange(64, dtype=np.uint32)), 0, b, 0, 256)
    rec.submit()
    del b
    rec = Recorder(gpu, timing=False)
    c = zeros(gpu, 256, "c", rec=rec)  # b is free now: reused, and cleared in rec
    assert id(c) == keep_id
    rec.submit()
    assert not read(gpu, c, np.uint32, (64,)).any()
    assert zeros(gpu, 260, "other size", rec=rec) is not c


def test_pool_trim_lets_go_of_buffers_not_taken_since_the_last_trim():
    pool = BufferPool()
    held, idle = object(), object()
    pool.keep(held, 16, 1)
    pool.keep(idle, 16, 1)
    del idle
    pool.trim()  # both were taken since the last trim (made this frame): kept
    assert len(pool.free[(16, 1)]) == 2
    pool.trim()  # the idle one was not taken again, the held one is in use: only it stays
    assert pool.free[(16, 1)] == [held]
    assert pool.take(16, 1) is None  # the one left is held
    del held
    assert pool.take(16, 1) is not None


def test_bind_groups_are_reused_while_their_buffers_live():
    class Buf:
        pass
    cache, pipe = BindGroupCache(), Buf()
    a, b = Buf(), Buf()
    cache.put(pipe, [(0, a), (1, b)], "group ab")
    assert cache.get(pipe, [(0, a), (1, b)]) == "group ab"
    assert cache.get(pipe, [(0, b), (1, a)]) is None  # other slots
    del b
    gc.collect()
    c = Buf()  # may take b's id: the dead reference still makes it a miss
    assert cache.get(pipe, [(0, a), (1, c)]) is None
    cache.purge()
    assert not cache.groups


def test_bind_and_uniform_share_what_is_the_same(gpu):
    pipe = pipeline(gpu, "unpack_half.wgsl", "unpack")
    p1 = uniform(gpu, "unpack_half.wgsl", {"count": 4, "first": 0})
    assert uniform(gpu, "unpack_half.wgsl", {"count": 4, "first": 0}) is p1
    assert uniform(gpu, "unpack_half.wgsl", {"count": 5, "first": 0}) is not p1
    src, out = zeros(gpu, 64), zeros(gpu, 64)
    g = bind(gpu, pipe, p=p1, packed=src, out=out)
    assert bind(gpu, pipe, p=p1, packed=src, out=out) is g
    assert bind(gpu, pipe, p=p1, packed=out, out=src) is not g


class _Never(dict):
    """A cache that never holds anything (uniform's blocks made anew)."""
    def __contains__(self, key):
        return False


def test_chain_results_do_not_depend_on_reuse(monkeypatch):
    """Frames 1-3 of the bench's camera move and frame 3 again on the same history, on one context
    that reuses buffers, bind groups and parameter blocks, against the same on a context that makes
    every one anew: the same layers bit for bit (and frame 3 run twice gives the same)."""
    import core.pipeline as pl
    from core.gpu.device import BackendChoice
    from core.config import SSSRConfig
    from core.gpu.chain import GpuPasses
    from tools.bench_gpu import _frames
    frames = _frames(64, 40)
    cfg = SSSRConfig(backend="gpu", gpu_allow_cpu_adapter=True)

    def run(reuse: bool):
        ctx = open_device(allow_cpu_adapter=True)
        if not reuse:
            ctx.pool.take = lambda size, usage: None
            ctx.bind_groups.get = lambda pipe, used: None
            ctx.uniforms = _Never()
        passes = GpuPasses(BackendChoice("gpu", "test", ctx))
        monkeypatch.setattr(pl, "select_passes", lambda c: passes)
        out, state = [], pl.SequenceState()
        for k, f in enumerate(frames + [frames[2]]):
            res = pl.run_frame(f, cfg, state)
            if k < 2:
                state = res.state
            out.append({n: np.array(v) for n, v in res.layers.items()})
        return out
    reused, fresh = run(True), run(False)
    assert all(np.array_equal(reused[2][n], reused[3][n], equal_nan=True) for n in reused[2])
    for k in range(4):
        assert reused[k].keys() == fresh[k].keys()
        for n in reused[k]:
            assert np.array_equal(reused[k][n], fresh[k][n], equal_nan=True), (k, n)
