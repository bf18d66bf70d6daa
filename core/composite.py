"""Composite the SSSR reflections into the frame, every light path counted once.

The add-on renders with emissive meshes and the world invisible to glossy rays (docs/conventions.md),
so Combined holds lamp highlights (Glossy Direct) and the reflected lit scene (Glossy Indirect), and
misses the reflections of emitters and sky. SSSR's Reflection replaces Glossy Indirect and supplies
the missing part:

    Composite = Combined + GlossyColor * (Reflection - GlossyIndirect)

- glossy pixels (roughness < threshold): Reflection = the traced, denoised result;
- reflective pixels rougher than the threshold: Reflection = GlossyIndirect + environment, i.e.
  Cycles keeps its indirect glossy light and the world adds what the invisible-to-glossy render
  left out (FFX classify does the same environment fallback for non-glossy pixels);
- sky and pixels without a surface: Reflection = 0, Composite = Combined.
"""
from __future__ import annotations

import numpy as np

from .buffers import Classification
from .frame import Frame


def reflection_layer(frame: Frame, traced: np.ndarray | None, classification: Classification | None,
                     environment: np.ndarray) -> np.ndarray:
    """The Reflection layer over the whole frame (H, W, 3), in glossy-light units (before x Color)."""
    h, w = frame.depth.shape
    refl = np.zeros((h, w, 3), np.float32)
    rough = frame.reflective
    if classification is not None:
        rough = rough & ~classification.glossy
    gi = frame.glossy_indirect if frame.glossy_indirect is not None else 0.0
    # float64 sum, kept within float32 (both terms may sit at a radiance_clamp near the float32 limit)
    rough_light = np.broadcast_to(gi, (h, w, 3))[rough].astype(np.float64) + np.asarray(environment, np.float64)[None, :]
    refl[rough] = np.minimum(rough_light, float(np.finfo(np.float32).max)).astype(np.float32)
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
    # Noise in Cycles' glossy passes can make the subtraction dip just below zero; a sum beyond
    # float32 is stored as the largest float32, not as Inf (or 0).
    out = np.clip(np.nan_to_num(out, nan=0.0), 0.0, float(np.finfo(np.float32).max))
    return out.astype(np.float32), "ran"
