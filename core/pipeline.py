"""The SSSR chain for one frame and for a sequence: plan, trace, denoise, composite, report.

`run_frame(frame, cfg, state)` is the single core entry point (the add-on and the CLI call it);
`state` carries the temporal history explicitly from frame to frame and is never mutated.

The plan decides per frame which stages the content calls for, so the cost follows the content
(docs/performance.md, "Cost follows content"): a frame with no glossy pixel traces nothing; mirrors
only means no denoiser; the first frame, a camera cut or a disabled stage skip temporal work. Each
stage appears in the report as ran / skipped with the reason.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from .backend import on_cpu as _on_cpu, select_passes
from .passes import environment
from .passes import glossy_indirect
from .buffers import Classification
from .config import SSSRConfig
from .kernels.float_codecs import f16_to_f32
from .kernels.jit import kernel
from .kernels.schedule import parallel_for
from .errors import SSSRInputError
from .io.frame import Frame

STAGES = ("depth_pyramid", "classify", "light_denoise", "intersect", "spatial", "temporal", "blur", "gather",
          "composite")

# Camera cut heuristic: history is dropped when the view turns more than this between frames...
CUT_ANGLE_DEG = 30.0
# ... or the camera moves by more than this fraction of the median scene depth.
CUT_MOVE_FRACTION = 0.25


@dataclass(frozen=True)
class SequenceState:
    """What one frame hands to the next: the denoiser history and last frame's variance. With
    backend=gpu both stay on the GPU (core/gpu/temporal.py GpuTemporalHistory, GpuVariance; their
    numpy() reads them back); a frame run by the other backend converts them (_on_cpu, GpuPasses)."""
    history: object = None   # core.denoiser.history.TemporalHistory, GpuTemporalHistory or None
    variance: object = None  # (H, W) final temporal variance (feeds classification): float16 array or GpuVariance
    # a user render's history of SSSR's share of each pixel's glossy light (glossy_indirect.py), denoised
    # beside the reflections so their weights stay consistent; None otherwise
    weight_history: object = None
    frame_number: Optional[int] = None
    camera: object = None
    frames_done: int = 0


@dataclass
class FrameResult:
    layers: dict                 # layer name -> array, written to the .sssr.exr
    report: dict
    state: SequenceState
    classification: Optional[Classification] = None
    trace: object = None


@dataclass
class _Timer:
    stages: dict = field(default_factory=dict)

    def skip(self, name, reason):
        self.stages[name] = {"ran": False, "reason": reason, "ms": 0.0}

    def run(self, name, fn, *args, pixels=None, **kw):
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        self.stages[name] = {"ran": True, "reason": "ran", "ms": round((time.perf_counter() - t0) * 1e3, 3)}
        if pixels is not None:
            self.stages[name]["pixels"] = int(pixels)
        return out


def camera_cut(frame: Frame, state: SequenceState) -> Optional[str]:
    """Reason string when the history cannot belong to this shot, else None."""
    if state.camera is None:
        return None
    prev, cam = state.camera, frame.camera
    if (prev.width, prev.height) != (cam.width, cam.height):
        return f"camera cut: history is {prev.width}x{prev.height}, frame is {cam.width}x{cam.height}"
    f0 = -prev.camera_to_world[:3, 2]
    f1 = -cam.camera_to_world[:3, 2]
    cosang = float(np.clip(np.dot(f0, f1) / max(np.linalg.norm(f0) * np.linalg.norm(f1), 1e-20), -1, 1))
    if np.degrees(np.arccos(cosang)) > CUT_ANGLE_DEG:
        return f"camera cut: the view turned {np.degrees(np.arccos(cosang)):.0f} degrees"
    # The scale is the (lower) median depth of a strided sample (every 4th pixel each way), for a
    # sixteenth of a full-frame median's cost. The test needs no sort: the move is beyond the
    # fraction of that median exactly when more than half the sampled surface, (n - 1) // 2 + 1
    # of n samples, lies nearer than move / fraction (a count, about a tenth of np.median's time).
    move = float(np.linalg.norm(cam.position - prev.position))
    if move > 0.0:
        surface = ~frame.sky[::4, ::4]
        n = int(np.count_nonzero(surface))
        nearer = int(np.count_nonzero(surface & (frame.depth[::4, ::4] < move / CUT_MOVE_FRACTION)))
        if n and nearer > (n - 1) // 2:
            return f"camera cut: the camera moved {move:.2f} m, more than {CUT_MOVE_FRACTION:.0%} of the median depth"
    return None


def run_frame(frame: Frame, cfg: SSSRConfig, state: SequenceState = SequenceState()) -> FrameResult:
    passes = select_passes(cfg)  # core/backend.py: chosen once per run
    t_start = time.perf_counter()
    passes.start_frame(frame)
    timer = _Timer()
    h, w = frame.depth.shape

    cut = camera_cut(frame, state)
    history = None if cut else state.history
    variance_history = None
    if not cut and state.variance is not None and state.variance.shape == (h, w) and cfg.variance_guided_tracing:
        variance_history = state.variance
    if passes.name == "cpu":  # last frame ran on the GPU: its history comes back once
        history, variance_history = _on_cpu(history), _on_cpu(variance_history)

    cls = timer.run("classify", passes.classify_tiles, frame, cfg, variance_history)
    n_glossy = int(np.count_nonzero(cls.glossy))
    n_denoise = int(np.count_nonzero(cls.needs_denoiser))
    user_render = glossy_indirect.applies(frame)
    trace = None
    radiance = None
    variance = None
    new_history = None
    new_weight_history = None
    if n_glossy == 0:
        why = ("all sky: no surface to reflect" if frame.sky.all() else
               "no glossy pixel: every surface is rougher than the roughness threshold or has no normal")
        for s in ("depth_pyramid", "intersect", "spatial", "temporal", "blur"):
            timer.skip(s, why)
        timer.skip("gather", why)
    if user_render:
        reflection, comp, share, trace, variance, new_history, new_weight_history = _user_render(
            timer, passes, frame, cfg, cls, state, history, cut, n_glossy, n_denoise)
    else:
        if n_glossy:
            pyramid = timer.run("depth_pyramid", passes.build_depth_pyramid, frame)
            trace = timer.run("intersect", passes.intersect, frame, pyramid, cls, cfg, frame.frame_number,
                              pixels=cls.ray_count)
            radiance, variance, new_history = _denoise(timer, passes, trace, frame, cls, cfg, history, cut,
                                                       n_denoise)
            timer.skip("gather", "the render hides emitters and the world from glossy rays: one gather")
        t0 = time.perf_counter()
        # the rough reflective pixels' share of the world (the sky the glossy split hides from them)
        env = passes.rough_fill(frame, environment.for_frame(frame, cfg), frame.reflective & ~cls.glossy)
        reflection, comp, why = passes.reflection_and_composite(frame, radiance, cls, env)
        timer.stages["composite"] = {"ran": comp is not None, "reason": why,
                                     "ms": round((time.perf_counter() - t0) * 1e3, 3)}
        if comp is not None:
            comp = _denoise_light(timer, frame, cfg, comp, reflection, cls, env)
        else:
            timer.skip("light_denoise", "no Composite to denoise")
    layers = {"Reflection": reflection}
    if comp is not None:
        # the finished frame keeps Combined's alpha (film transparent: sky and background at 0)
        layers["Composite"] = comp if frame.alpha is None else np.concatenate([comp, frame.alpha[..., None]], -1)
    if cfg.debug_layers:  # diagnostics only where asked for (settings: debug_layers)
        layers.update(debug_layers(frame, cls, trace, variance))
    if user_render:
        layers["Share"] = share

    tiles = cls.tile_needs_denoiser
    report = {
        "file": frame.path, "frame": frame.frame_number, "width": w, "height": h,
        "stages": {s: timer.stages.get(s, {"ran": False, "reason": "not reached", "ms": 0.0}) for s in STAGES},
        "rays_traced": cls.ray_count, "variance_rays": int(cls.variance_rays),
        "glossy_pixels": n_glossy, "denoised_pixels": n_denoise,
        "mirror_pixels": int(np.count_nonzero(cls.mirror)),
        "tiles_total": int(tiles.size), "tiles_needing_denoiser": int(np.count_nonzero(tiles)),
        "sanitized_inputs": frame.sanitized,
        "environment": environment.describe(frame),
        "camera_cut": cut,
        "backend": passes.describe(timer.stages),
        "total_ms": round((time.perf_counter() - t_start) * 1e3, 3),
    }
    if trace is not None and trace.stats:
        report["trace"] = trace.stats
    keep_history = new_history if new_history is not None else (None if cut else state.history)
    keep_weights = None
    if user_render:
        keep_weights = new_weight_history if new_weight_history is not None else \
            (None if cut else state.weight_history)
    new_state = SequenceState(history=keep_history, variance=variance, weight_history=keep_weights,
                              frame_number=frame.frame_number,
                              camera=frame.camera, frames_done=state.frames_done + 1)
    return FrameResult(layers, report, new_state, cls, trace)


def _denoise(timer, passes, trace, frame, cls, cfg, history, cut, n_denoise):
    """The reflection denoiser on one gather's trace: (radiance, variance, new history). Functional:
    the same history in gives the same result, so a later gather starts from it again."""
    radiance, ray_length = passes.trace_images(trace)
    variance = new_history = None
    if n_denoise == 0:
        for s in ("spatial", "temporal", "blur"):
            timer.skip(s, "only mirrors are glossy: their single exact ray needs no denoiser")
        return radiance, variance, new_history
    if cfg.spatial_enabled:
        # Last frame's history guides the spatial kernel's radiance edge stop (its noise estimate
        # and sample counts; in the role of DN1.2's variance-scaled prefilter weight).
        radiance, ray_length, _ = timer.run("spatial", passes.resolve_spatial, radiance, ray_length,
                                            frame, cls, cfg, pixels=n_denoise,
                                            history=history if cfg.temporal_enabled else None)
    else:
        timer.skip("spatial", "switched off (spatial_enabled=false)")
    if not cfg.temporal_enabled:
        timer.skip("temporal", "switched off (temporal_enabled=false)")
    else:
        reason = None
        if history is None:
            reason = cut or "first frame: no history yet"
        radiance, variance, new_history, _ = timer.run(
            "temporal", passes.resolve_temporal, radiance, ray_length, frame, cls, history, cfg,
            pixels=n_denoise)
        if reason:
            # The stage still runs to start the history, but reprojects nothing.
            timer.stages["temporal"]["reason"] = f"history started ({reason})"
    if cfg.blur_enabled:
        radiance, _ = timer.run("blur", passes.resolve_blur, radiance, frame, cls, cfg, pixels=n_denoise,
                                history=new_history)
    else:
        timer.skip("blur", "switched off (blur_enabled=false)")
    return radiance, variance, new_history


def _on_cpu_image(img):
    """A GPU image (core/gpu/chain.py GpuImage: it has numpy()) read back; an array as it is."""
    return None if img is None else _on_cpu(img)


def _trace_view(frame: Frame, hit_radiance: np.ndarray, cfg: SSSRConfig) -> Frame:
    """The frame as a user render's trace sees it: hits read `hit_radiance` (clamped like every
    radiance input), misses add nothing (the environment is zero: the sky is Cycles' Glossy Direct,
    and the unresolved share gets Cycles' glossy light afterwards)."""
    rad = np.minimum(hit_radiance, np.float32(cfg.radiance_clamp))
    return dataclasses.replace(frame, radiance=rad, environment=np.zeros(3, np.float32), environment_map=None,
                               environment_key="", environment_source="")


def _user_render(timer, passes, frame, cfg, cls, state, history, cut, n_glossy, n_denoise):
    """A user render's finished frame (passes/glossy_indirect.py): (Reflection, Composite, Share (SSSR's
    share of each pixel's glossy indirect light), trace, variance, new history, new share history).

    1. The frame's light, denoised where the light_denoiser setting and the scene ask for it:
       Blender's own denoised frame (Cycles' denoised Combined where the file has a Noisy Image, else
       Open Image Denoise on Combined), minus emission: what the rays read at hits.
    2. The trace reads v L at its hits (v: view_independence), so its radiance is c v L_hit; the same
       hits fetched from v give SSSR's share c v; both denoised (the share with its own history).
    3. rest = Combined - GlossyColor share GI: Cycles' glossy light stays in the share SSSR does not
       take; the rest denoised as the light of the whole frame is (the second OIDN call).
    4. SSSR's frame = rest + GlossyColor SSSR; each further gather fetches the same hits from it.
    5. With the light denoised, Composite = Blender's own frame (1.) fused with SSSR's frame
       (glossy_indirect.fuse, cfg.frame_fusion); the Share layer is SSSR's share times the fusion's
       weight: how much of each pixel's glossy light in the Composite is SSSR's."""
    from .passes import light_denoise
    want, why = light_denoise.wanted(frame, cfg.light_denoiser)
    quality = frame.denoise_quality if frame.denoise_quality in light_denoise.QUALITIES else "high"
    stats = {"ran": False, "reason": why, "ms": 0.0}
    denoiser_ms = [0.0]

    def denoised(image, window=None):
        if not stats.get("usable", want):
            return image
        t0 = time.perf_counter()
        guides = stats.get("guide_set")
        if guides is not None and window is not None:  # the whole frame's prefiltered guides, cropped
            guides = tuple(g if g is None or isinstance(g, bool) else np.ascontiguousarray(g[window])
                           for g in guides)
        done, info = light_denoise.denoise_images(frame, {"light": image}, quality, guides, window)
        denoiser_ms[0] += (time.perf_counter() - t0) * 1e3
        if done is None:
            stats.update(usable=False, reason=info["reason"])
            return image
        if window is not None:  # a crop's guides serve no later call
            info = {k: v for k, v in info.items() if k != "guide_set"}
        stats.update(info, ran=True, reason="ran", usable=True)
        stats["calls"] = stats.get("calls", 0) + 1
        return done["light"]

    glossy = cls.glossy
    if want and frame.own_frame is not None:  # Cycles denoised the pass render: its Combined is F12's
        light = frame.own_frame
        stats.update(ran=True, reason="ran", own_frame="Cycles' denoised Combined (the scene's own frame)")
    else:
        light = denoised(np.ascontiguousarray(frame.radiance, np.float32))
    own_denoised = bool(stats.get("ran"))
    trace = variance = new_history = new_weights = None
    sssr = share = None
    if n_glossy:
        pyramid = timer.run("depth_pyramid", passes.build_depth_pyramid, frame)
        source = glossy_indirect.hit_source(light, frame)
        vmap = glossy_indirect.view_independence(frame)[..., None]
        trace = timer.run("intersect", passes.intersect, _trace_view(frame, source * vmap, cfg), pyramid, cls, cfg,
                          frame.frame_number, pixels=cls.ray_count)
        t0 = time.perf_counter()
        vtrace = passes.regather(_trace_view(frame, np.repeat(vmap, 3, -1), cfg), trace, pyramid, cls, cfg,
                                 frame.frame_number)
        timer.stages["intersect"]["ms"] += round((time.perf_counter() - t0) * 1e3, 3)
        weight_history = None if cut else state.weight_history
        if passes.name == "cpu":
            weight_history = _on_cpu(weight_history)
        share, _, new_weights = _denoise(_Timer(), passes, vtrace, frame, cls, cfg, weight_history, cut, n_denoise)
        share = np.clip(_on_cpu_image(share)[..., 0], 0.0, 1.0)
        radiance, variance, new_history = _denoise(timer, passes, trace, frame, cls, cfg, history, cut, n_denoise)
        sssr = _on_cpu_image(radiance)
    t0 = time.perf_counter()
    if n_glossy:  # SSSR gives way to Cycles where the path tracer's own estimate says it is wrong
        trust = glossy_indirect.agreement(sssr, share, frame, glossy, cfg.cycles_agreement)
        share = share * trust
        sssr = sssr * trust[..., None]
    rest = _denoised_rest(frame, share, glossy, light, denoised, stats) if n_glossy else light
    comp = glossy_indirect.composite(rest, frame, sssr, glossy)
    if n_glossy and cfg.reflection_gathers > 1:
        comp, sssr, trace, variance, new_history = _gather_again(
            timer, passes, frame, cfg, cls, pyramid, vmap, trust, rest, comp, trace, history, cut, n_denoise)
    elif n_glossy:
        timer.skip("gather", "reflection_gathers = 1: hits read the frame as Cycles rendered it")
    reflection = glossy_indirect.reflection(frame, sssr, share, glossy)
    if n_glossy and own_denoised and stats.get("usable", want):  # both frames denoised; `light` is Blender's
        comp, fused = glossy_indirect.fuse(light, comp, cfg.frame_fusion, cfg.fusion_clip)
        share = share * np.where(glossy, fused, 1.0)
        stats["fusion"] = {"weight": cfg.frame_fusion, "clip": cfg.fusion_clip,
                           "mean_weight": round(float(fused[glossy].mean()), 4) if glossy.any() else 0.0}
    elif n_glossy and own_denoised:  # Blender's frame is denoised, SSSR's rest could not be: Blender's stands
        comp, share = np.asarray(light, np.float32), np.zeros_like(share)
        stats["fusion"] = {"weight": 0.0, "reason": "the rest could not be denoised (" + str(stats.get("reason"))
                           + "): the Composite is the scene's own denoised frame"}
    timer.stages["composite"] = {"ran": True, "reason": "ran", "ms": round((time.perf_counter() - t0) * 1e3, 3)}
    for key in ("usable", "images", "guide_set"):
        stats.pop(key, None)
    stats["ms"] = round(denoiser_ms[0], 3)
    timer.stages["light_denoise"] = stats
    if share is None:
        share = np.zeros(frame.depth.shape, np.float32)
    return reflection, comp, np.where(glossy, share, 0.0).astype(np.float32), trace, variance, new_history, \
        new_weights


def _gather_again(timer, passes, frame, cfg, cls, pyramid, vmap, trust, rest, comp, trace, history, cut,
                  n_denoise):
    """The further gathers of a user render (cfg.reflection_gathers - 1): the same hits fetched from
    the previous gather's Composite, denoised from the same history; (Composite, SSSR, trace,
    variance, new history) of the last one."""
    t1 = time.perf_counter()
    quiet = _Timer()  # the denoiser's stage times stay those of the first gather
    for _ in range(cfg.reflection_gathers - 1):
        source = glossy_indirect.hit_source(comp, frame) * vmap
        trace = passes.regather(_trace_view(frame, source, cfg), trace, pyramid, cls, cfg, frame.frame_number)
        radiance, variance, new_history = _denoise(quiet, passes, trace, frame, cls, cfg, history, cut, n_denoise)
        sssr = _on_cpu_image(radiance) * trust[..., None]
        comp = glossy_indirect.composite(rest, frame, sssr, cls.glossy)
    timer.stages["gather"] = {"ran": True, "reason": f"{cfg.reflection_gathers - 1} more gather(s) from the "
                              "Composite: reflections of reflections", "gathers": cfg.reflection_gathers,
                              "ms": round((time.perf_counter() - t1) * 1e3, 3)}
    return comp, sssr, trace, variance, new_history


def _denoised_rest(frame, share, glossy, light, denoised, stats):
    """rest_light denoised as the frame is. Outside the pixels whose glossy light SSSR takes (share
    above 1e-3) the rest is Combined, whose denoised form is `light` already: only the crop around
    them goes through OIDN again (light_denoise.crop_window), and a frame where SSSR takes nothing
    needs no second call. Without a denoised `light` the rest is denoised whole (or not at all)."""
    rest = glossy_indirect.rest_light(frame, share, glossy)
    if not stats.get("ran") or not stats.get("usable", True):
        return denoised(rest)
    from .passes.light_denoise import crop_window
    windows = crop_window(glossy & (share > 1e-3))
    if windows is None:
        stats["rest"] = "SSSR takes no glossy light: the rest is the denoised frame, no second call"
        return light
    outer, inner, inner_in_crop = windows
    done = denoised(np.ascontiguousarray(rest[outer]), outer)
    if not stats.get("usable", True):
        return rest
    out = np.array(light, np.float32, copy=True)
    out[inner] = done[inner_in_crop]
    h, w = glossy.shape
    stats["rest"] = (f"OIDN on the {outer[0].stop - outer[0].start}x{outer[1].stop - outer[1].start} crop "
                     f"(of {h}x{w}) around the pixels SSSR takes light from")
    return out


def _denoise_light(timer, frame, cfg, comp, reflection, cls, env):
    """The Composite with the light SSSR does not supply denoised (passes/light_denoise.py) where the
    light_denoiser setting and the scene ask for it; the stage is reported ran or skipped, with why."""
    from .passes import light_denoise
    want, why = light_denoise.wanted(frame, cfg.light_denoiser)
    if not want:
        timer.skip("light_denoise", why)
        return comp
    quality = frame.denoise_quality if frame.denoise_quality in light_denoise.QUALITIES else "high"
    out, stats = timer.run("light_denoise", light_denoise.denoise_composite, frame, reflection, cls,
                           _on_cpu(env),  # the GPU's rough fill read back (12 B/px), where it made one
                           quality, pixels=frame.width * frame.height)
    if out is None:
        timer.stages["light_denoise"].update(ran=False, reason=stats["reason"])
        return comp
    timer.stages["light_denoise"].update(stats)
    return out


@kernel()
def _class_and_rays_rows(y0, y1, reflective, needs_denoiser, mirror, needs_ray, tile_class, rays_per_pixel):
    """TileClass and RaysPerPixel of rows y0 .. y1 - 1 in one pass (from three boolean masks and
    one, not five passes); each row's loop runs over row slices from 0, so it vectorises."""
    w = reflective.shape[1]
    for y in range(y0, y1):
        refl, den, mir, ray = reflective[y], needs_denoiser[y], mirror[y], needs_ray[y]
        tc, rp = tile_class[y], rays_per_pixel[y]
        for x in range(w):
            # mirror and needs_denoiser are disjoint parts of reflective
            tc[x] = np.float32(refl[x] + den[x] + 2 * mir[x])
            rp[x] = np.float32(ray[x])


DEBUG_LAYERS = ("TileClass", "RaysPerPixel", "Confidence", "HitDistance", "Variance")  # cfg.debug_layers


def debug_layers(frame: Frame, cls: Classification, trace, variance) -> dict:
    h, w = frame.depth.shape
    # 0 sky/none, 1 rough (Cycles), 2 glossy denoised, 3 mirror
    tile_class = np.empty((h, w), np.float32)
    rays = np.empty((h, w), np.float32)
    parallel_for(_class_and_rays_rows, h, np.ascontiguousarray(frame.reflective), np.ascontiguousarray(cls.needs_denoiser),
                 np.ascontiguousarray(cls.mirror), np.ascontiguousarray(cls.needs_ray), tile_class, rays)
    out = {"TileClass": tile_class, "RaysPerPixel": rays}
    if trace is not None:  # float32 already: no copy (nothing writes to them afterwards)
        out["Confidence"] = np.asarray(trace.confidence, np.float32)
        out["HitDistance"] = np.asarray(trace.ray_length, np.float32)
    else:
        out["Confidence"] = np.zeros((h, w), np.float32)
        out["HitDistance"] = np.zeros((h, w), np.float32)
    if variance is not None:
        variance = _on_cpu(variance)  # a GpuVariance: its float16 codes read back (2 B/px), for this layer
        if variance.dtype == np.float16 and variance.ndim == 2 and variance.flags.c_contiguous:
            out["Variance"] = np.empty(variance.shape, np.float32)
            f16_to_f32(variance.view(np.uint16), out["Variance"])
        else:
            out["Variance"] = variance.astype(np.float32)
    return out


def check_sequence(frames_meta: list[tuple[str, int, int, int]]) -> None:
    """Frames must be in increasing frame order and of one size: [(path, frame, w, h), ...]."""
    for (p0, f0, w0, h0), (p1, f1, w1, h1) in zip(frames_meta, frames_meta[1:]):
        if (w0, h0) != (w1, h1):
            raise SSSRInputError(f"{p1} is {w1}x{h1} but {p0} is {w0}x{h0}; all frames of one run must have one size.")
        if f1 <= f0:
            raise SSSRInputError(
                f"{p1} is frame {f1} but follows frame {f0} ({p0}); give the frames in increasing order.")


def run_sequence(frames: list, cfg: SSSRConfig, on_frame: Callable[[FrameResult, int, int], None] = None,
                 state: SequenceState = SequenceState()) -> SequenceState:
    """Run frames in order (Frame objects, or callables returning one, so only one is in memory)."""
    n = len(frames)
    for i, item in enumerate(frames):
        frame = item() if callable(item) else item
        res = run_frame(frame, cfg, state)
        state = res.state
        if on_frame is not None:
            on_frame(res, i, n)
    return state


def warm_up(cfg: SSSRConfig, progress: Optional[Callable[[int, str], None]] = None) -> float:
    """Run every stage once on two tiny frames (the second with history and motion) so Numba has
    compiled, or loaded from its cache, every kernel before the real frames: their times are then
    the real cost, and the one-time compile is reported on its own. `progress(k, name)` is called as
    the k-th kernel starts compiling (cache misses only). Returns seconds."""
    from .kernels.jit import compile_progress
    with compile_progress(progress or (lambda k, name: None)):
        return _warm_up(cfg)


def _warm_up(cfg: SSSRConfig) -> float:
    from .io.camera import look_at_camera
    t0 = time.perf_counter()
    h, w = 16, 24
    cam = look_at_camera((0.0, -4.0, 1.5), (0.0, 0.0, 0.5), width=w, height=h)
    px, py = cam.pixel_centres()
    d = cam.view_to_world(cam.unproject(px, py, np.ones((h, w)))) - cam.position
    t = np.where(d[..., 2] < -1e-6, -cam.position[2] / np.minimum(d[..., 2], -1e-6), 1e10)
    depth = np.where(t < 1e9, -cam.world_to_view(cam.position + d * np.minimum(t, 1e3)[..., None])[..., 2], 1e10)
    normal = np.where((t < 1e9)[..., None], np.array([0.0, 0.0, 1.0]), 0.0)
    rough = np.tile(np.linspace(0.0, 0.4, w), (h, 1))  # mirrors and glossy pixels
    # float32, as the EXR reader hands passes over: the reader's kernels compile for what runs
    depth, normal, rough = (a.astype(np.float32) for a in (depth, normal, rough))
    state = SequenceState()
    for k in range(2):
        f = Frame.from_arrays(depth=depth, normal=normal, roughness=rough, radiance=np.full((h, w, 3), 0.5, np.float32),
                              camera=cam, glossy_color=np.full((h, w, 3), 0.5, np.float32),
                              glossy_indirect=np.zeros((h, w, 3), np.float32), motion=np.zeros((h, w, 2), np.float32),
                              environment=(0.2, 0.3, 0.5), frame_number=k + 1,
                              # the second frame with a world map: the prefilter and its lookups compile too
                              environment_map=np.full((4, 8, 3), 0.4) if k else None)
        state = run_frame(f, cfg, state).state
    return time.perf_counter() - t0
