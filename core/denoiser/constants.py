"""The reflection denoiser's tuning constants, in one place (FidelityFX's config header).

The user-facing settings (sigmas, stability, caps) are SSSRConfig fields (core/config.py); these are
the constants of the method itself, each with the FidelityFX version it comes from
(docs/references.md) or the reason for its value.
"""
from __future__ import annotations

import numpy as np

# The 15 Halton(2,3) points stretched to [-3, 3] (DN1.0/DN1.2 resolve_spatial / prefilter), as
# (dx, dy); the centre tap is added separately: 16 taps inside a 7x7 region.
HALTON_OFFSETS = np.array(
    [(0, 1), (-2, 1), (2, -3), (-3, 0), (1, 2), (-1, -2), (3, 0), (-3, 3), (0, -3), (-1, -1),
     (2, 1), (-2, -2), (1, 0), (0, 2), (3, -1)], dtype=np.int32)

# Rec.601 luma as FidelityFX uses it.
LUMA = (0.299, 0.587, 0.114)

SAMPLE_SCALE = 64.0  # sample count fixed point: n * 64 in uint16 (max 1023 samples > cfg cap 256)

# Cap of the relative noise variance estimate (core/denoiser/temporal.py step 7): a relative std of 4.
NOISE_MAX = 16.0


# ---- temporal resolve (core/denoiser/temporal.py) ------------------------------------------
DISOCCLUSION_NORMAL_WEIGHT = 1.4   # DN1.2
DISOCCLUSION_DEPTH_WEIGHT = 1.0    # DN1.2
DISOCCLUSION_THRESHOLD = 0.9       # DN1.2
TEXEL_THRESHOLD = 0.45             # DN1.2 edge path: texels below this F get no bilinear weight
TEXEL_EXPONENT = float(-np.log(TEXEL_THRESHOLD))
NORMAL_SIMILARITY_THRESHOLD = 0.9999  # DN1.2 parallax choice
ROUGHNESS_STOP = (0.01, 0.1)       # SSSR1.0 temporal roughness weight, on perceptual roughness
INV_SAMPLE_SCALE = 1.0 / SAMPLE_SCALE

# ---- spatial resolve (core/denoiser/spatial.py) --------------------------------------------
# Width of the history-guided radiance edge stop, in expected errors of the history.
SPATIAL_GUIDE_K = 0.7

# ---- blur (core/denoiser/blur.py) ---------------------------------------------------------
BINOMIAL5 = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0  # DN1.0 blur, per axis
# Width of the luminance edge stop in expected errors of the accumulated value (SVGF uses 4 on a
# per-frame variance; measured here on tests/denoiser/test_denoiser_sequences.py's static sequence: 1-2 best).
BLUR_LUMINANCE_K = 1.0
