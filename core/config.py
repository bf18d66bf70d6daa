"""Every SSSR and denoiser setting in one place (the NRD "settings header" / FFX host struct).

`SSSRConfig` is frozen: a run is described completely by one value of it. Each field carries its
default, its valid range and what it does in `field.metadata`; `describe()` prints them and `--set
key=value` on the command line goes through `with_overrides`, which checks types and ranges.

Defaults are FidelityFX's (the samples' and the SDK's default parameters; the version keys a field's
doc cites, such as DN1.0 or SDK, are defined in docs/references.md) unless the field's doc says why
another value is better here.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from .errors import SSSRConfigError

# GGX alpha below which a surface is a mirror (FFX: roughness < 0.0001 on alpha).
MIRROR_ALPHA = 1e-4
# Blender's Depth pass reads 1e10 for the background; anything this far or farther is sky.
SKY_DEPTH = 1e10
SKY_DEPTH_TEST = 1e9


def _f(default, lo, hi, doc, choices=None):
    meta = {"range": (lo, hi), "doc": doc}
    if choices is not None:
        meta["choices"] = tuple(choices)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class SSSRConfig:
    # ---- tile classification -------------------------------------------------------------
    roughness_threshold: float = _f(
        0.45, 0.0, 1.0,
        "Perceptual (Blender slider) roughness below which a pixel gets SSSR rays; rougher "
        "surfaces keep Cycles' own glossy light. FFX's 0.2 applies to GGX alpha = r^2, so its "
        "equivalent here is sqrt(0.2) = 0.447. Test is strict (r < threshold), as in FFX.")
    samples_per_quad: int = _f(
        1, 1, 4, "Rays per 2x2 quad for glossy (non-mirror) pixels: 1, 2 or 4. Mirrors always "
        "trace one ray per pixel.", choices=(1, 2, 4))
    variance_guided_tracing: bool = _f(
        True, False, True, "Give a pixel its own ray when last frame's temporal variance "
        "exceeds temporal_variance_threshold (FFX 'temporal variance guided tracing').")
    temporal_variance_threshold: float = _f(
        0.002, 0.0, 1.0, "Variance above which variance-guided tracing adds a ray "
        "(DN1.0's relative-luminance threshold 0.002).")
    # ---- Hi-Z traversal --------------------------------------------------------------------
    max_traversal_iterations: int = _f(
        128, 1, 1024, "Cap on Hi-Z steps per ray (FFX 128; most rays stop after ~20).")
    most_detailed_mip: int = _f(
        0, 0, 6, "Finest depth mip a glossy ray descends to (SDK 0; SSSR1.0 used 1). Mirrors "
        "always use mip 0.")
    depth_thickness: float = _f(
        0.05, 0.0, 100.0,
        "Assumed thickness of the depth buffer in metres (view-space units) for the hit "
        "confidence (1 - smoothstep(0, thickness, distance))^2. FFX's 0.015 is for its sample's "
        "scene scale; Blender scenes are in metres, where 5 cm keeps grazing hits.")
    silhouette_steps: int = _f(
        16, 0, 1024,
        "Mip-0 texels a mirror ray may walk behind an occluder (further behind it than depth_thickness) "
        "before it gives up; where it comes out in front the Hi-Z march resumes (twice at most). "
        "FFX stops at the first texel the ray passes behind, so rays passing just behind a "
        "silhouette miss. 0 = FFX.")
    silhouette_glossy_steps: int = _f(
        128, 0, 4096,
        "Mip-0 texels a glossy ray may walk behind an occluder, as silhouette_steps for mirror rays: "
        "a glossy lobe aimed past a sphere or a box then finds what lies beyond the silhouette on "
        "screen instead of the environment. An occluder wider than this many pixels still hides what "
        "is behind it. Costs up to that many texel loads on each glossy ray that stops behind an "
        "occluder. 0 = glossy rays stop there (FFX).")
    screen_edge_fade: float = _f(
        0.0, 0.0, 0.5,
        "Width of FFX's screen-edge fade of the hit confidence, as a share of the frame height on "
        "each side (FFX 0.05). 0 = no fade: a hit near the border is as valid as any other (the march "
        "stops at the border, it never clamps onto it), and FFX's 5 % turned 2.6x the screen-space "
        "limit's error on mirrors into the environment (docs/accuracy.md).")
    hit_refinement: bool = _f(
        True, False, True,
        "Refine each mirror ray's hit inside its texel (the ray cut with the texel's tangent plane) and "
        "fetch the hit radiance bilinearly there, with no weight across a depth discontinuity (FFX "
        "samples the lit frame bilinearly); off, and for glossy rays (the denoiser blends many): the hit "
        "texel's own radiance.")
    environment_intensity: float = _f(
        1.0, 0.0, 1000.0, "Multiplier on the environment (world colour or captured map) used where a ray misses "
        "or has low confidence (SDK iblFactor).")
    environment_ray_prefilter: float = _f(
        0.5, 0.0, 1.0,
        "Where a traced ray falls back to a captured world map (core/passes/environment.py), its "
        "lookup at the ray's jittered direction is prefiltered by this fraction of the pixel's GGX "
        "alpha. The rays already sample the lobe, so 1 (FFX: mip by roughness) blurs about twice, "
        "0 reads the raw map (a bright sun then turns into fireflies); 0.5 widens the lobe by ~12 %.")
    environment_mirror_fallback: bool = _f(
        False, False, True,
        "Where a traced ray falls back to a captured world map: read it along the pixel's mirror "
        "direction, prefiltered by the whole GGX lobe (the lobe's expected light, no sampling noise "
        "from a bright sun), instead of at the ray's jittered direction (FFX).")
    seed: int = _f(0, 0, 2**31 - 1, "Added to the frame number before the golden-ratio "
                   "blue-noise shift; same seed and frame give the same rays.")
    radiance_clamp: float = _f(
        65504.0, 1.0, 3.0e38,
        "Input radiance is clamped to [0, radiance_clamp] after NaN/Inf replacement. FFX keeps "
        "radiance in RGBA16F (max 65504); SDK issue #186 shows fp16 overflow turning into NaN, so "
        "results stay writable as half float.")
    # ---- denoiser: which stages run -------------------------------------------------------
    spatial_enabled: bool = _f(True, False, True, "Run the spatial resolve (16 Halton taps in 7x7).")
    temporal_enabled: bool = _f(True, False, True, "Run temporal reprojection and accumulation.")
    blur_enabled: bool = _f(True, False, True, "Run the 5x5 edge-aware blur.")
    # ---- denoiser: spatial ----------------------------------------------------------------
    spatial_normal_sigma: float = _f(
        64.0, 1.0, 4096.0, "Exponent of the spatial normal edge stop pow(max(n.n', 0), sigma) "
        "(DN1.0: 64).")
    spatial_depth_sigma: float = _f(
        0.02, 1e-6, 10.0, "Sigma of the spatial Gaussian on relative view-depth difference "
        "|d_c - d_q| / d_c. DN1.0 uses 0.02 on raw device depth, which depends on the clip range; "
        "relative depth is scale-free.")
    spatial_full_roughness: float = _f(
        0.3, 0.0, 1.0, "Perceptual roughness from which the spatial resolve and the blur share "
        "neighbours at full weight; below it neighbour weights scale with alpha / alpha_full "
        "(a shinier lobe covers fewer pixels, so a fixed 7x7 / 5x5 kernel would blur mirror-like "
        "reflections; the role of DN1.2's variance-scaled prefilter weight). 0 = always full.")
    # ---- denoiser: temporal ---------------------------------------------------------------
    temporal_stability: float = _f(
        0.95, 0.0, 0.999, "History weight of the temporal blend for a fully converged pixel "
        "(DN1.0 default 0.99, UI 0.8-0.99); the effective weight also ramps with sample count.")
    max_history_samples: int = _f(
        32, 1, 256, "Cap on accumulated samples per pixel (DN1.2: 32).")
    clip_box_scale: float = _f(
        2.2, 0.0, 16.0, "Neighbourhood clip box half-size in standard deviations of the 3x3 "
        "neighbourhood (DN1.0: 2.2).")
    hit_reprojection_roughness: float = _f(
        0.2, 0.0, 1.0, "Perceptual roughness below which hit (parallax) reprojection is preferred "
        "over surface reprojection (DN1.0 used alpha < 0.05, i.e. perceptual 0.22).")
    temporal_variance_luminance_floor: float = _f(
        0.5, 1e-6, 1e6, "Luminance floor of the temporal variance (|L_new - L_hist| / max(L_new, "
        "L_hist, floor))^2 (DN1.2: 0.5), so noise in near-black reflections does not read as change.")
    # ---- denoiser: blur -------------------------------------------------------------------
    blur_roughness_sigma_min: float = _f(
        0.001, 0.0, 1.0, "Blur roughness edge stop: full weight below this |r_c - r_q|.")
    blur_roughness_sigma_max: float = _f(
        0.01, 0.0, 1.0, "Blur roughness edge stop: zero weight above this |r_c - r_q|.")
    # ---- composite -----------------------------------------------------------------------
    cycles_agreement: float = _f(
        3.0, 0.0, 100.0,
        "In a user render, how many standard errors of Cycles' own estimate of the same light SSSR's "
        "reflected light may differ from it over 5x5 pixels before SSSR gives way to Cycles there "
        "(core/passes/glossy_indirect.py agreement): catches wrong hits (a ray leaving the screen beside "
        "an object at the border) that the hit validation passes. Lower trusts Cycles more; 0 = no test.")
    frame_fusion: float = _f(
        0.5, 0.0, 1.0,
        "In a user render whose light is denoised, the weight of SSSR's finished frame against Blender's "
        "own (Cycles' denoised Combined, or Open Image Denoise on it) in the Composite (core/passes/glossy_indirect.py fuse): two "
        "estimates of one frame whose errors are of a size and partly independent, so their mean beats "
        "either. 1: SSSR's frame alone; 0: Blender's own frame. On the finished-frame study's scenes "
        "(docs/accuracy.md) 0.5 beats Cycles + OIDN on every case; 1 loses up to 0.6 dB.")
    fusion_clip: float = _f(
        0.05, 1e-4, 1.0,
        "Where SSSR's finished frame differs from Blender's own by more than this (tone-mapped x/(1+x), "
        "largest channel) its weight falls as fusion_clip / difference: a gross disagreement (an edge "
        "misregistered by a pixel, a wrong hit) is far outside either estimate's noise.")
    reflection_gathers: int = _f(
        2, 1, 8,
        "How often a user render's reflections fetch their hits' radiance (core/passes/glossy_indirect.py). "
        "1: from the frame as Cycles lit it (reflections seen in reflections are Cycles' own, with its "
        "noise); each more: the same hits again from the previous gather's Composite (no new trace; the "
        "denoiser runs again from the same history), so a mirror seen in a mirror shows SSSR's reflection "
        "too. Each costs one hit fetch, the denoiser and the composite.")
    light_denoiser: str = _f(
        "scene", None, None,
        "Intel Open Image Denoise on the Composite's light that SSSR does not supply (diffuse, "
        "emission, lamp highlights; the reflections have their own denoiser): 'scene' as the "
        "scene's own render does (Cycles' denoiser on or off, its quality), 'oidn' always, 'off' "
        "never. Needs the pyoidn package; the Reflection layer never changes.",
        choices=("scene", "oidn", "off"))
    # ---- output ----------------------------------------------------------------------------
    debug_layers: bool = _f(
        True, False, True, "Write the diagnostic layers beside Reflection and Composite: TileClass, "
        "RaysPerPixel, Confidence, HitDistance and Variance (the add-on's Show menu views them). "
        "Off, a frame writes only what the finished frame needs: its EXR is about a quarter smaller "
        "and faster to write, and the GPU backend neither builds nor reads back the diagnostics.")
    # ---- backend ---------------------------------------------------------------------------
    backend: str = _f(
        "auto", None, None, "Where the chain runs: 'cpu' (Numba), 'gpu' (WGSL compute shaders through "
        "wgpu: Vulkan, D3D12 or Metal; an error if no adapter opens), 'auto' (a GPU adapter when wgpu "
        "finds one, else Numba, with the reason in the report). docs/gpu.md lists the passes the GPU "
        "runs; the report says where each stage ran.", choices=("auto", "cpu", "gpu"))
    gpu_allow_cpu_adapter: bool = _f(
        False, False, True, "Let backend=auto/gpu use a CPU Vulkan adapter (Mesa's lavapipe, a "
        "software rasteriser slower than Numba; for tests and CI).")
    gpu_half_inputs: bool = _f(
        True, False, True, "backend=gpu: the frame's passes but depth cross to the GPU as float16 "
        "(half the bytes of float32; FFX and NRD take these inputs as half floats). An EXR saved as "
        "half loses nothing; float32 passes are rounded to float16's 11 bits (a plane with a value "
        "beyond +-65504 crosses as float32). docs/gpu.md, Transfers.")

    # ------------------------------------------------------------------------------------------
    def __post_init__(self):
        for f in dataclasses.fields(self):
            _check(f, getattr(self, f.name))
        if self.blur_roughness_sigma_max < self.blur_roughness_sigma_min:
            raise SSSRConfigError("blur_roughness_sigma_max must be >= blur_roughness_sigma_min.")

    def with_overrides(self, **values: Any) -> "SSSRConfig":
        """Copy with fields replaced; string values (from --set) are parsed by the field's type."""
        names = {f.name: f for f in dataclasses.fields(self)}
        parsed = {}
        for key, value in values.items():
            if key not in names:
                raise SSSRConfigError(
                    f"Unknown setting '{key}'; run 'python -m core settings' for the list.")
            parsed[key] = _parse(names[key], value) if isinstance(value, str) else value
        return dataclasses.replace(self, **parsed)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def roughness_threshold_alpha(self) -> float:
        return self.roughness_threshold ** 2


def _type_of(f) -> type:
    return {"float": float, "int": int, "bool": bool, "str": str}.get(f.type, f.type) if isinstance(f.type, str) else f.type


def _parse(f, text: str):
    t = _type_of(f)
    s = text.strip().lower()
    try:
        if t is str:
            return s
        if t is bool:
            if s in ("1", "true", "yes", "on"):
                return True
            if s in ("0", "false", "no", "off"):
                return False
            raise ValueError
        return t(float(s)) if t is int and float(s).is_integer() else t(s)
    except ValueError:
        kind = {bool: "true or false", int: "an integer", float: "a number"}.get(t, f"a {t.__name__}")
        raise SSSRConfigError(f"Setting '{f.name}' needs {kind}, got '{text}'.") from None


def _check(f, value):
    t = _type_of(f)
    if t is str:
        if value not in f.metadata["choices"]:
            raise SSSRConfigError(f"Setting '{f.name}' must be one of {', '.join(f.metadata['choices'])}, got {value!r}.")
        return
    if t is bool:
        if not isinstance(value, (bool,)):
            raise SSSRConfigError(f"Setting '{f.name}' must be true or false, got {value!r}.")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SSSRConfigError(f"Setting '{f.name}' must be a number, got {value!r}.")
    if t is int and not float(value).is_integer():
        raise SSSRConfigError(f"Setting '{f.name}' must be an integer, got {value!r}.")
    lo, hi = f.metadata["range"]
    if not (lo <= value <= hi):  # also rejects NaN
        raise SSSRConfigError(f"Setting '{f.name}' = {value} is outside its range [{lo}, {hi}].")
    choices = f.metadata.get("choices")
    if choices and value not in choices:
        raise SSSRConfigError(f"Setting '{f.name}' must be one of {list(choices)}, got {value}.")


def parse_assignments(items) -> dict[str, str]:
    """['key=value', ...] from --set options -> {key: value} (values parsed later by with_overrides)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise SSSRConfigError(f"--set '{item}' must be KEY=VALUE (see 'python -m core settings').")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def describe() -> list[dict]:
    """Name, default, range and doc of every setting (for --help, the add-on and the docs)."""
    out = []
    for f in dataclasses.fields(SSSRConfig):
        out.append({"name": f.name, "type": _type_of(f).__name__, "default": f.default,
                    "range": list(f.metadata["range"]), "choices": list(f.metadata.get("choices", ())),
                    "doc": f.metadata["doc"]})
    return out


# FidelityFX's own trace: the settings that switch off the trace's deviations from the SDK that the
# screen-space limit study measured (the silhouette walks, the mirror hit refinement; docs/accuracy.md).
# `make bench` times it beside the defaults; the tests trace with it on both backends.
FFX_TRACE: dict[str, Any] = {"silhouette_steps": 0, "silhouette_glossy_steps": 0, "hit_refinement": False}


# Named presets: points on the Pareto front (time vs on-screen RMSE, analytic demo scene 480x270,
# candidates with at least 128 traversal iterations) chosen by the accuracy study run 20261221-1629
# (docs/accuracy.md; `python -m tools.study` re-derives them and writes their error band and time to
# core/data/preset_expectations.json). The front had no point more accurate than high's, so
# reference is the same point.
PRESETS: dict[str, dict[str, Any]] = {
    "fast": {},
    "balanced": {"samples_per_quad": 2},
    "high": {"samples_per_quad": 4, "max_traversal_iterations": 256},
    "reference": {"samples_per_quad": 4, "max_traversal_iterations": 256},
}


# What each preset does, one line each (the add-on's preset tooltips and `python -m core settings`).
# The reflection's own error and time are the accuracy study's (analytic demo scene); on the finished
# frame (tools/study_frame.py: product_sky, interior, mirror_hall at 480x270, 1- and 4-spp passes)
# fast, balanced and high gave the same Composite to 0.1 dB and times within the machine's drift
# (4.1-7.2 s a frame each): the fused Composite is bounded by Cycles' own frame there, not the trace.
_FRAME_NOTE = ("; finished frame (the frame study's scenes): the same as the other presets to 0.1 dB, in "
               "the same time within the machine's drift")
PRESET_DOCS: dict[str, str] = {
    "fast": "The defaults: FidelityFX's chain, one ray per quad, spatial, temporal and blur: the least time "
            "per frame" + _FRAME_NOTE,
    "balanced": "Two rays per quad: a little less noise in the reflection for about a tenth more time" + _FRAME_NOTE,
    "high": "A ray per pixel and 256 Hi-Z steps: the least noise, fewer misses on long reflections" + _FRAME_NOTE,
    "reference": "A ray per pixel and 256 Hi-Z steps, as high (the study found nothing more accurate): for "
                 "comparisons",
}


def preset(name: str, **overrides: Any) -> SSSRConfig:
    if name not in PRESETS:
        raise SSSRConfigError(f"Unknown preset '{name}'; choose one of {', '.join(PRESETS)}.")
    return SSSRConfig(**PRESETS[name]).with_overrides(**overrides)
