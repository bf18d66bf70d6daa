"""The Hi-Z traversal one ray at a time: the readable form of core/passes/intersect.py's lanes.

The trace marches TRAVERSAL_LANES rays together with every step written as selects; this loop takes
the same steps for one ray with plain branches, and tests/passes/test_intersect.py checks the two
agree bit for bit, ray by ray.
"""
from numba import njit

from core.passes.intersect import _BIG, _march_start, _on_screen


@njit(cache=True, error_model="numpy")
def hiz_traverse(pyr, offs, stride, ox, oy, oz, dx, dy, dz, md, max_mip, max_iter, width, height):
    """FFX Hi-Z march (ffx_sssr_intersect.h) of one ray from o along d (px, py, zm) over the stacked
    pyramid (pyr, offs, stride). Returns (x, y, z, iterations, on_screen)."""
    ix, iy, offx, offy, fox, foy, t = _march_start(ox, oy, dx, dy, md)
    iz = 1.0 / dz if dz != 0.0 else _BIG
    px = ox + t * dx
    py = oy + t * dy
    pz = oz + t * dz
    mip = md
    i = 0
    while mip >= md and i < max_iter:
        if not _on_screen(px, py, width, height):
            return px, py, pz, i, False
        icx = int(px) >> mip  # px >= 0: truncation == floor
        icy = int(py) >> mip
        s = pyr[offs[mip] + icy * stride + icx]
        cell = float(1 << mip)
        tx = ((icx + fox) * cell + offx - ox) * ix
        ty = ((icy + foy) * cell + offy - oy) * iy
        tz = (s - oz) * iz if dz < 0.0 else _BIG
        tmin = min(tx, ty, tz)
        above = s < pz
        t = tmin if above else t
        px = ox + t * dx
        py = oy + t * dy
        pz = oz + t * dz
        skipped = above and tmin != tz
        mip = min(mip + 1, max_mip) if skipped else mip - 1
        i += 1
    return px, py, pz, i, _on_screen(px, py, width, height)
