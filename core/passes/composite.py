"""Composite the SSSR reflections into the frame, every light path counted once.

The add-on renders with emissive meshes and the world invisible to glossy rays (docs/conventions.md),
so Combined holds lamp highlights (Glossy Direct) and the reflected lit scene (Glossy Indirect), and
misses the reflections of emitters and sky. SSSR's Reflection replaces Glossy Indirect and supplies
the missing part:

    Composite = Combined + GlossyColor * (Reflection - GlossyIndirect)

- glossy pixels (roughness < threshold): Reflection = the traced, denoised result;
- reflective pixels rougher than the threshold: Reflection = GlossyIndirect + environment, i.e.
  Cycles keeps its indirect glossy light and the world adds what the invisible-to-glossy render
  left out (FFX classify does the same environment fallback for non-glossy pixels); the environment
  is the prefiltered world along the pixel's mirror direction at its roughness
  (core/passes/environment.py rough_fill), or the world colour;
- sky and pixels without a surface: Reflection = 0, Composite = Combined.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..buffers import Classification
from ..io.frame import Frame
from ..kernels.jit import kernel
from ..kernels.schedule import parallel_for


def reflection_layer(frame: Frame, traced: np.ndarray | None, classification: Classification | None,
                     environment: np.ndarray) -> np.ndarray:
    """The Reflection layer over the whole frame (H, W, 3), in glossy-light units (before x Color);
    environment: (3,) or (H, W, 3) world light of the rough pixels."""
    h, w = frame.depth.shape
    refl = np.zeros((h, w, 3), np.float32)
    rough = frame.reflective
    if classification is not None:
        rough = rough & ~classification.glossy
    gi = frame.glossy_indirect if frame.glossy_indirect is not None else 0.0
    # float64 sum, kept within float32 (both terms may sit at a radiance_clamp near the float32 limit)
    env = np.broadcast_to(np.asarray(environment, np.float64), (h, w, 3))[rough]
    rough_light = np.broadcast_to(gi, (h, w, 3))[rough].astype(np.float64) + env
    refl[rough] = np.minimum(rough_light, F32_MAX).astype(np.float32)
    if traced is not None and classification is not None:
        g = classification.glossy
        refl[g] = traced[g]
    return refl


def composite(frame: Frame, reflection: np.ndarray) -> tuple[np.ndarray | None, str]:
    """(Composite image or None, reason). Needs Glossy Color and Glossy Indirect."""
    if frame.glossy_color is None or frame.glossy_indirect is None:
        missing = "Glossy Color" if frame.glossy_color is None else "Glossy Indirect"
        return None, f"no {missing} pass in the input, so the reflections cannot replace Cycles' own"
    # Only surfaces SSSR is responsible for change: sky and pixels without a usable normal keep
    # Combined as it is (their Glossy Indirect, if any, is not replaced by anything).
    # float64: with radiance_clamp near the float32 limit the product overflows float32.
    delta = frame.glossy_color.astype(np.float64) * (reflection.astype(np.float64) - frame.glossy_indirect)
    out = frame.radiance + np.where(frame.reflective[..., None], delta, 0.0)
    return light_f32(out), "ran"


F32_MAX = float(np.finfo(np.float32).max)  # where float32 light saturates (composite, light_denoise)


def light_f32(a) -> np.ndarray:
    """A light image summed in float64 stored as float32 light: NaN -> 0; noise in Cycles' glossy
    passes can make a subtraction dip just below zero (-> 0); a sum beyond float32 is stored as the
    largest float32, not as Inf."""
    return np.clip(np.nan_to_num(a, nan=0.0), 0.0, F32_MAX).astype(np.float32)


class CompositeInputs(NamedTuple):
    """The composite's inputs, (H, W, 3) float32 or (H, W) bool; (1, 1, 3) stand-ins where absent."""
    radiance: np.ndarray    # Combined
    gcol: np.ndarray        # Glossy Color
    gind: np.ndarray        # Glossy Indirect
    reflective: np.ndarray  # (H, W) bool: has a surface
    glossy: np.ndarray      # (H, W) bool: SSSR's pixels
    traced: np.ndarray      # the denoised trace


class CompositeFlags(NamedTuple):
    has_traced: bool
    has_gind: bool
    has_comp: bool  # Glossy Color and Indirect present: write the Composite


@kernel()
def _composite_kernel(y0, y1, inp, flags, env, refl_out, comp_out):
    """Rows y0 .. y1 - 1 of Reflection (refl_out) and, with flags.has_comp, Composite (comp_out);
    env: (H, W, 3) float32 world light of reflective pixels rougher than the threshold
    (environment.rough_fill), or (1, 1, 3) for every such pixel."""
    w = inp.reflective.shape[1]
    per_pixel = env.shape[0] > 1 or env.shape[1] > 1
    for y in range(y0, y1):
        for x in range(w):
            ey, ex = (y, x) if per_pixel else (0, 0)
            refl_px = inp.reflective[y, x]
            g = inp.glossy[y, x]
            for c in range(3):
                gi = inp.gind[y, x, c] if flags.has_gind else 0.0
                if g:
                    r = inp.traced[y, x, c] if flags.has_traced else 0.0
                elif refl_px:
                    r = min(float(gi) + float(env[ey, ex, c]), F32_MAX)  # float64 sum kept within float32
                else:
                    r = 0.0
                refl_out[y, x, c] = r
                if flags.has_comp:
                    out = float(inp.radiance[y, x, c])
                    if refl_px:
                        out += float(inp.gcol[y, x, c]) * (float(refl_out[y, x, c]) - gi)
                    if not out >= 0.0:  # also NaN
                        out = 0.0
                    comp_out[y, x, c] = min(out, F32_MAX)


def reflection_and_composite(frame: Frame, traced: np.ndarray | None, classification: Classification,
                             environment: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Both layers in one fused pass (the NumPy functions above are its oracle in the tests):
    (Reflection, Composite or None, reason)."""
    h, w = frame.depth.shape
    dummy = np.zeros((1, 1, 3), np.float32)
    has_comp = frame.glossy_color is not None and frame.glossy_indirect is not None
    refl = np.empty((h, w, 3), np.float32)
    comp = np.empty((h, w, 3), np.float32) if has_comp else dummy
    inp = CompositeInputs(frame.radiance, frame.glossy_color if has_comp else dummy,
                          frame.glossy_indirect if frame.glossy_indirect is not None else dummy,
                          frame.reflective, classification.glossy, traced if traced is not None else dummy)
    flags = CompositeFlags(traced is not None, frame.glossy_indirect is not None, has_comp)
    env = np.asarray(environment, np.float32)  # world light is float32 (Frame.environment_light)
    env = np.ascontiguousarray(env.reshape(1, 1, 3) if env.size == 3 else env)
    parallel_for(_composite_kernel, h, inp, flags, env, refl, comp)
    if not has_comp:
        return refl, *composite(frame, refl)
    return refl, comp, "ran"
