"""One rendered frame as the core sees it, read from the add-on's multilayer EXR.

Sanitising rule (applied to every frame, analytic or read from disk; counts are reported):
- depth: NaN, +-Inf, <= 0 or denormal (< 1.2e-38, whose reciprocal overflows float32), or >= 1e9
  (Blender's background reads 1e10) -> sky (SKY_DEPTH, sky mask).
- normal: a pixel with any non-finite component or length < 1e-6 -> (0, 0, 0), not reflective;
  otherwise renormalised to unit length.
- roughness: NaN -> 1 (not reflective); clipped to [0, 1].
- radiance-like passes (Combined, Glossy *): NaN -> 0, negative -> 0, +Inf and anything above
  radiance_clamp -> radiance_clamp.
- motion: non-finite -> 1e9 px (off screen: that pixel's history is rejected); clipped to +-1e9.
- denoising guides: NaN -> 0; albedo clipped to [0, 1], normal to [-1, 1] (what OIDN accepts).
"""
from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from .camera import Camera
from ..errors import SSSRInputError
from .exr import read_channels
from .header import check_header, frame_number
from .sanitize import (count, sanitize_depth, sanitize_guide, sanitize_motion, sanitize_normal,
                       sanitize_radiance, sanitize_roughness)


# pass key -> (names Blender has used for it, channels, how to get it)
PASSES = {
    "combined": (("Combined", "Image", "RenderLayer"), ("R", "G", "B"), "it is always rendered; the file may be from another tool"),
    "depth": (("Depth", "Z"), ("Z",), "enable View Layer > Passes > Data > Z"),
    "normal": (("Normal",), ("X", "Y", "Z"), "enable View Layer > Passes > Data > Normal"),
    "roughness": (("Roughness",), ("X",), "render with the SSSR add-on, which adds the Roughness AOV (a value AOV named 'Roughness') to every material"),
    "vector": (("Vector",), ("X", "Y", "Z", "W"), "enable View Layer > Passes > Data > Vector (with motion blur off)"),
    "glossy_color": (("Glossy Color", "GlossCol"), ("R", "G", "B"), "enable View Layer > Passes > Light > Glossy > Color"),
    "glossy_direct": (("Glossy Direct", "GlossDir"), ("R", "G", "B"), "enable View Layer > Passes > Light > Glossy > Direct"),
    "glossy_indirect": (("Glossy Indirect", "GlossInd"), ("R", "G", "B"), "enable View Layer > Passes > Light > Glossy > Indirect"),
    # what a hit surface emits itself, taken off the hit radiance (passes/glossy_indirect.py)
    "emission": (("Emission", "Emit"), ("R", "G", "B"), "enable View Layer > Passes > Light > Emission"),
    # guides of the non-SSSR light's denoiser (passes/light_denoise.py); Cycles writes them with
    # View Layer > Passes > Data > Denoising Data
    "denoise_albedo": (("Denoising Albedo",), ("R", "G", "B"), "enable View Layer > Passes > Data > Denoising Data"),
    "denoise_normal": (("Denoising Normal",), ("X", "Y", "Z"), "enable View Layer > Passes > Data > Denoising Data"),
    # Combined before Cycles' denoiser, written beside the denoised Combined (the user's own frame)
    # when the denoiser is on and Denoising Data is stored
    "noisy_image": (("Noisy Image",), ("R", "G", "B"), "render with Cycles' denoiser on and View Layer > Passes > Data > Denoising Data"),
}
REQUIRED = ("combined", "depth", "normal", "roughness")


@dataclass
class Frame:
    depth: np.ndarray          # (H, W) view depth, sky = SKY_DEPTH
    normal: np.ndarray         # (H, W, 3) world, unit or 0
    roughness: np.ndarray      # (H, W) perceptual [0, 1]
    radiance: np.ndarray       # (H, W, 3) Combined as the samples give it (the Noisy Image where there is one)
    camera: Camera
    frame_number: int = 0
    motion: Optional[np.ndarray] = None          # (H, W, 2) to previous frame, px, x right y down
    glossy_color: Optional[np.ndarray] = None
    glossy_direct: Optional[np.ndarray] = None
    glossy_indirect: Optional[np.ndarray] = None
    emission: Optional[np.ndarray] = None        # (H, W, 3) Cycles' Emission pass
    environment: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))  # world colour
    # (h, w, 3) float32 equirect of the world (core/passes/environment.py), sanitised; None: flat world
    environment_map: Optional[np.ndarray] = None
    environment_key: str = ""     # content hash of environment_map ("" = computed when needed)
    environment_source: str = ""  # the file the map was read from
    path: str = ""
    glossy_split: str = ""
    alpha: Optional[np.ndarray] = None  # (H, W) Combined's alpha (film transparent), [0, 1]; None: opaque
    denoise_albedo: Optional[np.ndarray] = None  # (H, W, 3) Cycles' Denoising Albedo, [0, 1]
    denoise_normal: Optional[np.ndarray] = None  # (H, W, 3) Cycles' Denoising Normal, [-1, 1]
    # (H, W, 3) Blender's own denoised frame: a file with a Noisy Image pass has Cycles' denoised
    # Combined here and the Noisy Image as radiance (what the light passes add up to); else None
    own_frame: Optional[np.ndarray] = None
    scene_denoise: bool = False   # the scene's own render denoises (header sssrDenoise)
    denoise_quality: str = ""     # its Cycles denoising quality, lower case (header sssrDenoiseQuality)
    # layers copied unchanged into the result (header sssrPassThrough: the scene's AOVs and light
    # groups, Vector and Depth for a Vector Blur): name -> (channel letters, (H, W, C) float32)
    pass_through: dict = field(default_factory=dict)
    view_layer: str = ""          # the file's view layer this frame was read from ('' if unnamed)
    sanitized: dict = field(default_factory=dict)  # pass -> {"nonfinite": n, "replaced": n}
    sky: np.ndarray = None     # (H, W) bool, derived

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @functools.cached_property
    def reflective(self) -> np.ndarray:
        """Pixels with a surface and a usable normal (FFX IsReflectiveSurface, plus the normal).
        Computed once: a frame is not changed after construction."""
        return ~self.sky & np.any(self.normal != 0, axis=-1)

    def environment_light(self, intensity: float, radiance_clamp: float) -> np.ndarray:
        """(3,) float32 world colour x environment_intensity, clamped to [0, radiance_clamp] like every
        radiance input (the scaled colour could otherwise overflow float32): a flat world's
        environment (core/passes/environment.py for_frame)."""
        env = np.asarray(self.environment, np.float64).reshape(3) * float(intensity)
        return np.clip(np.nan_to_num(env, nan=0.0), 0.0, float(radiance_clamp)).astype(np.float32)

    @classmethod
    def from_arrays(cls, *, depth, normal, roughness, radiance, camera: Camera, radiance_clamp: float = 65504.0,
                    **kw) -> "Frame":
        """Build a frame from raw arrays, applying the sanitising rule in the module docstring."""
        report: dict = {}
        depth = np.asarray(depth)
        if depth.ndim != 2 or depth.shape[0] < 1 or depth.shape[1] < 1:
            raise SSSRInputError(f"{kw.get('path', 'frame')}: depth must be a non-empty (H, W) image, got shape {depth.shape}.")
        shape = depth.shape
        d, sky = sanitize_depth(depth, report)
        n = sanitize_normal(_shaped(normal, shape, 3, "normal"), report)
        r = sanitize_roughness(_shaped(roughness, shape, None, "roughness"), report)
        rad = sanitize_radiance(_shaped(radiance, shape, 3, "combined"), radiance_clamp, report, "combined")
        for key in ("glossy_color", "glossy_direct", "glossy_indirect", "emission", "own_frame"):
            if kw.get(key) is not None:
                kw[key] = sanitize_radiance(_shaped(kw[key], shape, 3, key), radiance_clamp, report, key)
        if kw.get("motion") is not None:
            kw["motion"] = sanitize_motion(_shaped(kw["motion"], shape, 2, "motion"), report)
        for key, lo in (("denoise_albedo", 0.0), ("denoise_normal", -1.0)):
            if kw.get(key) is not None:
                kw[key] = sanitize_guide(_shaped(kw[key], shape, 3, key), lo, report, key)
        if kw.get("alpha") is not None:  # NaN -> opaque, clipped to [0, 1]
            a = _shaped(kw["alpha"], shape, None, "alpha")
            bad = ~np.isfinite(a)
            if bad.any():
                report["alpha"] = {"nonfinite": int(bad.sum()), "replaced": int(bad.sum())}
            kw["alpha"] = np.clip(np.where(bad, 1.0, a), 0.0, 1.0).astype(np.float32)
        if kw.get("environment_map") is not None:
            from ..passes.environment import sanitize_map
            try:
                kw["environment_map"], bad = sanitize_map(kw["environment_map"])
            except ValueError as e:
                raise SSSRInputError(f"{kw.get('path') or 'frame'}: {e}.") from None
            count(report, "environment_map", bad, bad)
        env = np.asarray(kw.pop("environment", np.zeros(3)), np.float64).reshape(-1)[:3]
        env = np.clip(np.nan_to_num(env, nan=0.0, posinf=radiance_clamp, neginf=0.0), 0.0, radiance_clamp)
        camera.check(kw.get('path') or 'frame')
        if camera.width != shape[1] or camera.height != shape[0]:
            raise SSSRInputError(
                f"{kw.get('path', 'frame')}: the camera is for {camera.width}x{camera.height} but the passes are "
                f"{shape[1]}x{shape[0]}.")
        return cls(depth=d, normal=n, roughness=r, radiance=rad, camera=camera, environment=env.astype(np.float32),
                   sanitized=report, sky=sky, **kw)


def _shaped(a, shape, channels, name):
    with np.errstate(over="ignore", invalid="ignore"):  # beyond float32 -> +-Inf, sanitised below
        a = np.asarray(a, dtype=np.float32)
    want = shape if channels is None else (*shape, channels)
    if a.shape != want:
        if channels is not None and a.ndim == 3 and a.shape[:2] == shape and a.shape[2] > channels:
            return np.ascontiguousarray(a[..., :channels])
        raise SSSRInputError(f"pass '{name}' has shape {a.shape}, expected {want}.")
    return a


# ---- reading the add-on's EXR ----------------------------------------------------------------
def _parse_channels(channels) -> list[tuple[str, str, str, str]]:
    """(view layer, pass, channel letter, full name) of every '<layer>.<pass>.<c>' or '<pass>.<c>'."""
    parsed = []
    for full in channels:
        bits = full.split(".")
        if len(bits) >= 2:
            parsed.append((".".join(bits[:-2]), bits[-2], bits[-1], full))
    return parsed


def _passes_of_layer(parsed, layer) -> dict[str, dict[str, str]]:
    found: dict[str, dict[str, str]] = {}
    for key, (names, chans, _) in PASSES.items():
        for pname in names:
            sel = {c: full for (l, p, c, full) in parsed if l == layer and p.lower() == pname.lower()}
            if all(c in sel for c in chans):
                found[key] = {c: sel[c] for c in chans}
                break
    return found


def sssr_layers(channels: dict) -> list[str]:
    """The view layers of a file that hold every required pass, in the file's order (Blender writes
    the scene's; '' for a file whose channels carry no layer name). A scene that renders several
    view layers gets SSSR on each."""
    parsed = _parse_channels(channels)
    layers = list(dict.fromkeys(p[0] for p in parsed))
    return [l for l in layers if all(k in _passes_of_layer(parsed, l) for k in REQUIRED)]


def find_passes(channels: dict[str, np.ndarray], layer: Optional[str] = None) -> dict[str, dict[str, str]]:
    """Map pass key -> {channel letter: full channel name} in view layer `layer`; by default the
    file's first layer with every required pass (else the first with Depth, else the first)."""
    parsed = _parse_channels(channels)
    if layer is None:
        layers = list(dict.fromkeys(p[0] for p in parsed))
        complete = sssr_layers(channels)
        depth_layers = [l for l in layers if any(p[0] == l and p[1] in PASSES["depth"][0] for p in parsed)]
        layer = (complete or depth_layers or layers or [""])[0]
    return _passes_of_layer(parsed, layer)


def pass_through_layers(channels: dict, layer: str, header: dict, path: str) -> dict:
    """The layers the header's sssrPassThrough names for view layer `layer` (a JSON object
    {view layer: [pass names]}, or a list for every layer): name -> (channel letters, (H, W, C)
    float32). They are the user's data and are copied as they are (non-finite values too: the
    report counts them). A name the file lacks is an input error."""
    import json
    raw = header.get("sssrPassThrough", "")
    if not raw:
        return {}
    try:
        listed = json.loads(raw)
        names = [str(n) for n in (listed.get(layer, []) if isinstance(listed, dict) else listed)]
    except (TypeError, ValueError, AttributeError):
        raise SSSRInputError(f"{path}: header sssrPassThrough is neither a JSON object {{view layer: [pass names]}} nor "
                             "a JSON list of pass names; render it again with the SSSR add-on.") from None
    prefix = f"{layer}." if layer else ""
    out = {}
    for name in names:
        sel = sorted((full[len(prefix) + len(name) + 1:], full) for full in channels
                     if full.startswith(f"{prefix}{name}.") and "." not in full[len(prefix) + len(name) + 1:])
        if not sel:
            raise SSSRInputError(f"{path} names pass '{name}' to pass through but has no such layer; render it again "
                                 "with the SSSR add-on.")
        order = "RGBAXYZW"
        sel.sort(key=lambda lc: (order.index(lc[0]) if lc[0] in order else len(order), lc[0]))
        out[name] = (tuple(c for c, _ in sel), np.stack([channels[f] for _, f in sel], -1).astype(np.float32, copy=False))
    return out


def read_frame(path, *, radiance_clamp: float = 65504.0, require_motion: bool = False,
               layer: Optional[str] = None) -> Frame:
    """Read one frame (view layer `layer`, default find_passes'); raises SSSRInputError with one
    sentence on any problem."""
    path = str(path)
    channels, header = read_channels(path)
    return frame_from_channels(channels, header, path, radiance_clamp=radiance_clamp,
                               require_motion=require_motion, layer=layer)


def read_layers(path, *, radiance_clamp: float = 65504.0, require_motion: bool = False) -> list[Frame]:
    """Every SSSR view layer of one file as a Frame (the file is read once); at least one, or the
    SSSRInputError that names the missing pass."""
    path = str(path)
    channels, header = read_channels(path)
    layers = sssr_layers(channels) or [None]
    return [frame_from_channels(channels, header, path, radiance_clamp=radiance_clamp,
                                require_motion=require_motion, layer=l) for l in layers]


def frame_from_channels(channels, header, path, *, radiance_clamp, require_motion, layer) -> Frame:
    check_header(header, path)
    found = find_passes(channels, layer)
    for key in REQUIRED + (("vector",) if require_motion else ()):
        if key not in found:
            names, _, how = PASSES[key]
            where = f" in view layer '{layer}'" if layer else ""
            raise SSSRInputError(f"{path} has no {names[0]} pass{where}; {how}.")
    depth_channel = found["depth"]["Z"]
    layer = depth_channel.rsplit(".", 2)[0] if depth_channel.count(".") >= 2 else ""

    def stack(key):
        if key not in found:
            return None
        return np.stack([channels[found[key][c]] for c in PASSES[key][1]], axis=-1).astype(np.float32, copy=False)  # np.stack made a new array

    camera = Camera.from_header(header, path)
    motion = None
    vec = stack("vector")
    if vec is not None:
        # Blender: X, Y = previous minus current position, raster y up -> our dy (y down) = -Y.
        motion = np.stack([vec[..., 0], -vec[..., 1]], axis=-1)
    env = header.get("sssrWorldColor", (0.0, 0.0, 0.0))
    world = world_map_for(path)
    alpha_name = found.get("combined", {}).get("R", "")[:-1] + "A" if "combined" in found else ""
    alpha = channels[alpha_name] if alpha_name in channels else None  # Blender writes Combined as RGBA
    noisy = stack("noisy_image")  # Cycles' denoiser was on: Combined is its denoised frame
    return Frame.from_arrays(
        depth=stack("depth")[..., 0], normal=stack("normal"), roughness=stack("roughness")[..., 0],
        radiance=stack("combined") if noisy is None else noisy,
        own_frame=None if noisy is None else stack("combined"), camera=camera, radiance_clamp=radiance_clamp, frame_number=frame_number(header),
        motion=motion, glossy_color=stack("glossy_color"), glossy_direct=stack("glossy_direct"),
        glossy_indirect=stack("glossy_indirect"), emission=stack("emission"), environment=np.asarray(env, np.float32), path=path,
        glossy_split=str(header.get("sssrGlossySplit", "")), alpha=alpha,
        denoise_albedo=stack("denoise_albedo"), denoise_normal=stack("denoise_normal"),
        scene_denoise=bool(int(header.get("sssrDenoise", 0) or 0)),
        denoise_quality=str(header.get("sssrDenoiseQuality", "") or "").lower(),
        pass_through=pass_through_layers(channels, layer, header, path), view_layer=layer,
        environment_map=None if world is None else world[0], environment_key="" if world is None else world[1],
        environment_source="" if world is None else world[2])


# ---- the world capture the add-on writes beside a frame ----------------------------------------
WORLD_SIDECAR_SUFFIX = ".world.json"
_world_maps: dict = {}  # (path, mtime_ns, size) -> (texels, content hash): a static world is read once


def world_sidecar(path) -> Path:
    """The sidecar naming frame `path`'s world capture: frame_0001.exr -> frame_0001.world.json."""
    p = Path(path)
    return p.with_name(p.stem + WORLD_SIDECAR_SUFFIX)


def read_world_sidecar(path) -> Optional[dict]:
    """The sidecar's content ({"map": file name relative to the sidecar, ...}) or None without one."""
    side = world_sidecar(path)
    if not side.is_file():
        return None
    try:
        data = json.loads(side.read_text())
        if not isinstance(data, dict) or not isinstance(data.get("map"), str) or not data["map"]:
            raise ValueError
    except (OSError, ValueError):
        raise SSSRInputError(f"{side} (the world capture of {path}) is unreadable; render the frame again.") from None
    return data


def read_world_map(map_path) -> tuple[np.ndarray, str]:
    """(texels, content hash) of an equirect EXR (any R, G, B channels), sanitised."""
    from ..passes.environment import content_hash, sanitize_map
    st = os.stat(map_path)
    key = (str(map_path), st.st_mtime_ns, st.st_size)
    if key in _world_maps:
        return _world_maps[key]
    channels, _ = read_channels(map_path)
    pick = {}
    for name in sorted(channels):
        c = name.rsplit(".", 1)[-1]
        if c in "RGB" and len(c) == 1 and c not in pick:
            pick[c] = channels[name]
    if len(pick) < 3:
        raise SSSRInputError(f"{map_path} (a world capture) has no R, G and B channels; render the frame again.")
    try:
        texels, _ = sanitize_map(np.stack([pick[c] for c in "RGB"], -1))
    except ValueError as e:
        raise SSSRInputError(f"{map_path}: {e}.") from None
    value = (texels, content_hash(texels))
    _world_maps.clear()  # one map held: frames come in order, each world state once
    _world_maps[key] = value
    return value


def world_map_for(path) -> Optional[tuple[np.ndarray, str, str]]:
    """(texels, hash, map path) of frame `path`'s world capture, or None (flat world: no sidecar)."""
    data = read_world_sidecar(path)
    if data is None:
        return None
    map_path = world_sidecar(path).parent / data["map"]
    if not map_path.is_file():
        raise SSSRInputError(f"{path}: its world capture {map_path} is missing; render the frame again "
                             f"(or delete the sidecar {world_sidecar(path).name} to use the world colour).")
    texels, key = read_world_map(map_path)
    return texels, key, str(map_path)


def info(path) -> dict:
    """What `python -m core info` prints: size, passes, camera, non-finite counts per pass."""
    channels, header = read_channels(path)
    check_header(header, path)
    found = find_passes(channels)
    nonfinite = {}
    for key, chans in found.items():
        nonfinite[key] = int(sum(np.count_nonzero(~np.isfinite(channels[c])) for c in chans.values()))
    any_ch = next(iter(channels.values()))
    out = {"file": str(path), "width": int(any_ch.shape[1]), "height": int(any_ch.shape[0]),
           "passes": {k: list(v.values()) for k, v in found.items()},
           "missing_required": [PASSES[k][0][0] for k in REQUIRED if k not in found],
           "view_layers": sssr_layers(channels),
           "nonfinite": nonfinite,
           "frame": frame_number(header)}
    try:
        cam = Camera.from_header(header, str(path))
        out["camera"] = {"worldToCamera": cam.world_to_camera.tolist(), "worldToNDC": cam.world_to_ndc.tolist(),
                         "position": cam.position.tolist(), "clip_range": [cam.clip_start, cam.clip_end],
                         "orthographic": bool(cam.is_orthographic)}
    except SSSRInputError as e:
        out["camera"] = None
        out["camera_error"] = str(e)
    side = read_world_sidecar(path)
    if side is not None:
        out["world_map"] = dict(side, path=str(world_sidecar(path).parent / side["map"]))
    for k in ("sssrWorldColor", "sssrGlossySplit", "sssrSceneMoves", "sssrCameraType", "sssrDenoise",
              "sssrDenoiseQuality", "sssrPassThrough"):
        if k in header:
            v = header[k]
            out[k] = v.tolist() if hasattr(v, "tolist") else v
    return out
