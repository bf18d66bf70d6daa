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

QUALITIES = ("high", "balanced", "fast")
_F32_MAX = float(np.finfo(np.float32).max)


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
    return (np.clip(base, 0.0, _F32_MAX).astype(np.float32),
            np.clip(sssr, 0.0, _F32_MAX).astype(np.float32))


def _guides(frame: Frame):
    """(albedo, normal) for OIDN: Cycles' denoising passes when the file has them. OIDN takes a
    normal only beside an albedo."""
    if frame.denoise_albedo is None:
        return None, None
    return frame.denoise_albedo, frame.denoise_normal


def denoise_composite(frame: Frame, reflection: np.ndarray, cls: Classification, environment: np.ndarray,
                      quality: str = "high") -> tuple[np.ndarray | None, dict]:
    """(Composite RGB with the non-SSSR light denoised, or None when OIDN is not available; stats).

    stats: {"guides": which guide images were used, "fallback_pixels": pixels where OIDN's output was
    unusable and the noisy light was kept, "reason": why None}."""
    oidn = oidn_module()
    if oidn is None:
        return None, {"reason": "pyoidn is not installed (pip install pyoidn): the non-SSSR light is left as rendered"}
    base, sssr = split_sssr_light(frame, reflection, cls, environment)
    albedo, normal = _guides(frame)
    try:
        out = oidn.denoise(base, albedo=albedo, normal=normal, hdr=True, quality=quality)
    except (RuntimeError, ValueError, TypeError) as exc:
        return None, {"reason": f"Open Image Denoise failed ({exc}): the non-SSSR light is left as rendered"}
    out = np.asarray(out, np.float32)
    bad = ~np.isfinite(out) | (out < 0.0)
    if bad.any():
        out = np.where(bad, base, out)
    out = np.minimum(out, base.max(initial=0.0))
    comp = np.minimum(out.astype(np.float64) + sssr, _F32_MAX).astype(np.float32)
    guides = [name for name, g in (("albedo", albedo), ("normal", normal)) if g is not None]
    return comp, {"guides": guides, "fallback_pixels": int(np.count_nonzero(bad.any(axis=-1))), "quality": quality}
