"""Intel Open Image Denoise on the light SSSR does not supply, so the Composite is a finished frame.

The pass render keeps Cycles' own denoiser off (a denoised Combined would not carry the noise of the
Glossy passes the composite subtracts: docs/conventions.md). Left like that, the diffuse, emission,
transmission and lamp-highlight light of the Composite is as noisy as the pass render's samples.
This pass splits the Composite into what SSSR supplies and everything else, and denoises only the
latter with OIDN (the denoiser Cycles uses), guided by Cycles' Denoising Albedo and Normal passes:

    sssr      = GlossyColor * Reflection    on SSSR's glossy pixels
              = GlossyColor * environment   on reflective pixels rougher than the threshold
              = 0                           elsewhere (sky, no surface)
    base      = Combined - GlossyColor * GlossyIndirect on SSSR's glossy pixels, Combined elsewhere
    Composite = OIDN(base) + sssr

Without the denoiser `base + sssr` is exactly passes/composite.py's formula; the reflections
themselves never pass through OIDN (they have their own denoiser, and OIDN would smear the
sub-pixel detail SSSR resolves).

Which frames are denoised (`light_denoiser` setting): "scene" follows the user's own render (the
add-on writes header `sssrDenoise` = 1 when the scene had Cycles' denoiser on, with the quality in
`sssrDenoiseQuality`), "oidn" always, "off" never. OIDN comes from the `pyoidn` package; without it
the stage is skipped and says so.

Numerics: inputs are the sanitised frame's (finite, >= 0, <= radiance_clamp). OIDN's HDR mode
takes any non-negative float; its output is checked anyway: a non-finite or negative denoised value
falls back to the noisy `base` at that pixel (the count is reported), and no denoised value exceeds
the brightest `base` value of the frame (a denoiser redistributes light, it does not make more), so
the Composite stays within max(base) + sssr at every pixel.
"""
from __future__ import annotations

import numpy as np

from ..buffers import Classification
from ..io.frame import Frame
from .composite import F32_MAX

QUALITIES = ("high", "balanced", "fast")


def oidn_module():
    """The pyoidn module, or None when it is not installed (or its library does not load)."""
    try:
        import pyoidn
    except (ImportError, OSError):
        return None
    return pyoidn


def wanted(frame: Frame, mode: str) -> tuple[bool, str]:
    """(denoise this frame?, reason) for light_denoiser = mode."""
    if mode == "off":
        return False, "switched off (light_denoiser=off)"
    if mode == "scene" and not frame.scene_denoise:
        return False, "the scene renders without Cycles' denoiser (light_denoiser=scene)"
    return True, "ran"


def split_sssr_light(frame: Frame, reflection: np.ndarray, cls: Classification,
                     environment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(base, sssr) as in the module docstring, float32 (H, W, 3); base is clipped to >= 0 (noise in
    Cycles' glossy passes can make the subtraction dip below zero)."""
    gcol = frame.glossy_color.astype(np.float64)
    glossy = cls.glossy[..., None]
    rough = (frame.reflective & ~cls.glossy)[..., None]
    env = np.asarray(environment, np.float64)  # (3,) / (1, 1, 3) world colour or (H, W, 3) environment.rough_fill
    env = env.reshape(1, 1, 3) if env.size == 3 else env
    sssr = np.where(glossy, gcol * reflection, np.where(rough, gcol * env, 0.0))
    base = frame.radiance - np.where(glossy, gcol * frame.glossy_indirect, 0.0)
    return (np.clip(base, 0.0, F32_MAX).astype(np.float32),
            np.clip(sssr, 0.0, F32_MAX).astype(np.float32))


def _guides(frame: Frame):
    """(albedo, normal) for OIDN: Cycles' denoising passes when the file has them. OIDN takes a
    normal only beside an albedo."""
    if frame.denoise_albedo is None:
        return None, None
    return frame.denoise_albedo, frame.denoise_normal


_QUALITY_CONSTANTS = {"high": "OIDN_QUALITY_HIGH", "balanced": "OIDN_QUALITY_BALANCED", "fast": "OIDN_QUALITY_FAST"}


def _prefilter_guide(oidn, slot: str, image: np.ndarray, quality: str) -> np.ndarray:
    """One guide denoised alone (OIDN's RT filter with only `slot`, "albedo" or "normal", as input):
    the prefilter Blender's default denoiser runs (Denoising Prefilter = Accurate), so the colour
    filter can take its guides as noise-free (clean_aux). Cycles' guides of a few samples carry
    the same noise as the image: taken as they are, the denoised frame loses about 3 dB against
    Blender's own at 4 samples per pixel (tone-mapped PSNR, a product shot at 240x135)."""
    key = (slot, quality)
    if key not in _filters:  # one filter per guide and quality: a new one loads OIDN's weights again
        flt = oidn.Filter(_oidn_device(oidn), "RT")
        flt.set_int("quality", getattr(oidn, _QUALITY_CONSTANTS.get(quality, "OIDN_QUALITY_HIGH")))
        _filters[key] = flt
    flt = _filters[key]
    src = np.ascontiguousarray(image, np.float32)
    out = np.empty_like(src)
    flt.set_image(slot, src, oidn.OIDN_FORMAT_FLOAT3)
    flt.set_image("output", out, oidn.OIDN_FORMAT_FLOAT3)
    flt.commit()
    flt.execute()
    lo = 0.0 if slot == "albedo" else -1.0
    return np.clip(np.nan_to_num(out, nan=0.0), lo, 1.0).astype(np.float32)


_devices: dict = {}
_filters: dict = {}


def _oidn_device(oidn):
    """One committed CPU device per process for the guide prefilter."""
    if "cpu" not in _devices:
        device = oidn.Device()
        device.commit()
        _devices["cpu"] = device
    return _devices["cpu"]


def clean_guides(oidn, frame: Frame, quality: str, window=None):
    """(albedo, normal, clean): the frame's guides (within `window`, a (rows, cols) pair of slices,
    or whole) prefiltered by OIDN (clean = True), or as they are (clean = False) where this pyoidn
    has no filter API; (None, None, False) without guides."""
    albedo, normal = _guides(frame)
    if albedo is None:
        return None, None, False
    if window is not None:
        albedo = np.ascontiguousarray(albedo[window])
        normal = None if normal is None else np.ascontiguousarray(normal[window])
    if not hasattr(oidn, "Filter"):
        return albedo, normal, False
    albedo = _prefilter_guide(oidn, "albedo", albedo, quality)
    if normal is not None:
        normal = _prefilter_guide(oidn, "normal", normal, quality)
    return albedo, normal, True


def _run_oidn(oidn, image: np.ndarray, guides, quality: str):
    """OIDN on one (H, W, 3) image >= 0 with guides = clean_guides(...): (denoised float32, pixels where
    OIDN's output was unusable and the noisy value was kept). Raises what pyoidn raises."""
    albedo, normal, clean = guides
    out = np.asarray(oidn.denoise(image, albedo=albedo, normal=normal, hdr=True, clean_aux=clean,
                                  quality=quality), np.float32)
    bad = ~np.isfinite(out) | (out < 0.0)
    if bad.any():
        out = np.where(bad, image, out)
    out = np.minimum(out, image.max(initial=0.0))
    return out, int(np.count_nonzero(bad.any(axis=-1)))


def denoise_images(frame: Frame, images: dict, quality: str = "high", guides=None,
                   window=None) -> tuple[dict | None, dict]:
    """Each named (H, W, 3) image >= 0 denoised alone with OIDN and the frame's guides:
    ({name: denoised} or None when OIDN is not available or fails; stats as denoise_composite's, with
    "guide_set": the prefiltered guides, to pass as `guides` to a later call on the same frame and
    window). `window` ((rows, cols) slices): the images are that part of the frame (crop_window)."""
    oidn = oidn_module()
    if oidn is None:
        return None, {"reason": "pyoidn is not installed (pip install pyoidn): the non-SSSR light is left as rendered"}
    out, fallback = {}, 0
    try:
        guides = guides if guides is not None else clean_guides(oidn, frame, quality, window)
        for name, image in images.items():
            out[name], bad = _run_oidn(oidn, np.ascontiguousarray(image, np.float32), guides, quality)
            fallback += bad
    except (RuntimeError, ValueError, TypeError) as exc:
        return None, {"reason": f"Open Image Denoise failed ({exc}): the non-SSSR light is left as rendered"}
    used = [name for name, g in (("albedo", guides[0]), ("normal", guides[1])) if g is not None]
    return out, {"guides": used, "guides_prefiltered": bool(guides[2]), "fallback_pixels": fallback,
                 "quality": quality, "images": list(images), "guide_set": guides}


# Pixels OIDN's network reads around a pixel that matter to its output (its U-Net sees far, but
# beyond this the crop's edge changes the result by less than its own noise), and the margin inside a
# crop whose output is not used, where the crop's edge does change it.
CROP_CONTEXT = 48
CROP_KEEP = 16


def crop_window(changed: np.ndarray, context: int = CROP_CONTEXT, keep: int = CROP_KEEP):
    """(outer, inner, inner_in_crop) windows ((rows, cols) slices) around the pixels `changed` (H, W)
    bool: OIDN runs on `outer` (the bounding box grown by `context`), and its output is used on
    `inner` (the box grown by `keep`; `inner_in_crop` the same pixels as slices of the crop); None
    where nothing changed. The image outside the changed pixels is the one already denoised whole,
    so only this part needs OIDN again."""
    rows, cols = np.flatnonzero(changed.any(1)), np.flatnonzero(changed.any(0))
    if rows.size == 0:
        return None
    h, w = changed.shape

    def grow(lo, hi, by, n):
        return max(0, int(lo) - by), min(n, int(hi) + 1 + by)

    (r0, r1), (c0, c1) = grow(rows[0], rows[-1], context, h), grow(cols[0], cols[-1], context, w)
    (i0, i1), (j0, j1) = grow(rows[0], rows[-1], keep, h), grow(cols[0], cols[-1], keep, w)
    outer = (slice(r0, r1), slice(c0, c1))
    inner_in_crop = (slice(i0 - r0, i1 - r0), slice(j0 - c0, j1 - c0))
    inner = (slice(i0, i1), slice(j0, j1))
    return outer, inner, inner_in_crop


def denoise_composite(frame: Frame, reflection: np.ndarray, cls: Classification, environment: np.ndarray,
                      quality: str = "high") -> tuple[np.ndarray | None, dict]:
    """(Composite RGB with the non-SSSR light denoised, or None when OIDN is not available; stats).

    stats: {"guides": which guide images were used, "fallback_pixels": pixels where OIDN's output was
    unusable and the noisy light was kept, "reason": why None}."""
    base, sssr = split_sssr_light(frame, reflection, cls, environment)
    done, stats = denoise_images(frame, {"base": base}, quality)
    if done is None:
        return None, stats
    comp = np.minimum(done["base"].astype(np.float64) + sssr, F32_MAX).astype(np.float32)
    stats.pop("images")
    stats.pop("guide_set")
    return comp, stats
